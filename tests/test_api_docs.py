"""The Python API page and the runnable examples of the documentation.

* docs/api.md is what ``python docs/make_api.py`` writes now (regenerated in a temp dir);
* every object the page lists (lpvcert's public API) has a docstring with a summary line;
* the page is generated from this checkout (not from an installed copy).

The examples of the documentation (README.md, docs/*.md and the docstrings' Examples sections)
are run by tests/test_docs_examples.py.
"""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def _make_api():
    spec = importlib.util.spec_from_file_location("make_api", DOCS / "make_api.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_api_page_is_up_to_date(tmp_path):
    out = tmp_path / "api.md"
    subprocess.run([sys.executable, str(DOCS / "make_api.py"), str(out)], check=True, cwd=tmp_path,
                   capture_output=True, timeout=120)
    assert (DOCS / "api.md").read_text() == out.read_text(), \
        "docs/api.md is stale: run python docs/make_api.py"


def test_every_listed_object_has_a_summary_line():
    A = _make_api()
    listed = A.objects()
    assert len(listed) > 50
    missing = [q for q, obj, kind in listed if kind != "constant" and not A.summary(A.doc_of(obj, kind))]
    assert not missing, f"no docstring: {missing}"
    names = {q for q, _, _ in listed}
    for must in ("lpvcert.pipeline.certify", "lpvcert.verify.check", "lpvcert.runtime.Controller.step",
                 "lpvcert.certificate.Certificate.read", "lpvcert.methods.verify_file", "lpvcert.report.make"):
        assert must in names


def test_readme_links_the_api_page():
    assert "](docs/api.md)" in (ROOT / "README.md").read_text()


def test_the_page_documents_this_checkout(tmp_path):
    """make_api.py imports lpvcert from the repository it lives in, whatever is installed."""
    A = _make_api()
    import lpvcert.model

    assert Path(A.objects()[0][1].__file__).resolve().is_relative_to(ROOT)
    assert Path(lpvcert.model.__file__).resolve().is_relative_to(ROOT)
