"""The Python API page and the runnable examples of the documentation.

* docs/api.md is what ``python docs/make_api.py`` writes now (regenerated in a temp dir);
* every object the page lists (lpvcert's public API) has a docstring with a summary line;
* every ```python block of README.md and docs/*.md marked ``<!-- run -->`` (the line right
  before the fence) runs without error in a temporary working directory, with the
  repository's examples/ and certificates/ linked into it.
"""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
MARK = "<!-- run -->"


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


def _runnable():
    out = []
    for path in [ROOT / "README.md"] + sorted(DOCS.glob("*.md")):
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            if line.strip() == "```python" and i > 0 and lines[i - 1].strip() == MARK:
                j = i + 1
                while j < len(lines) and lines[j].strip() != "```":
                    j += 1
                out.append(pytest.param("\n".join(lines[i + 1:j]) + "\n",
                                        id=f"{path.relative_to(ROOT)}:{i + 1}"))
    return out


RUNNABLE = _runnable()


def test_the_readme_and_internals_have_runnable_examples():
    ids = [p.id for p in RUNNABLE]
    assert any(i.startswith("README.md:") for i in ids)
    assert any(i.startswith(os.path.join("docs", "internals.md") + ":") for i in ids)


@pytest.mark.parametrize("code", RUNNABLE)
def test_runnable_example_executes(code, tmp_path):
    for name in ("examples", "certificates"):
        (tmp_path / name).symlink_to(ROOT / name, target_is_directory=True)
    script = tmp_path / "example.py"
    script.write_text(code)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    r = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
