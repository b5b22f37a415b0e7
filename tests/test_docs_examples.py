"""Every Python example of the documentation runs.

* every ```python block of README.md and docs/*.md runs as a script in a temporary working
  directory with the repository's examples/ and certificates/ linked into it, unless the last
  non-blank line before its fence is ``<!-- no-run: REASON -->`` (the reason is required); a
  block preceded by ``<!-- continue -->`` runs after the blocks before it on the same page (one
  script), for listings that build on each other; the scripts run with ``LPVCERT_KERNEL=numpy``
  (the portable engine: no kernel compile inside the docs tests);
* every docstring example (``>>>``) of lpvcert runs as a doctest, in such a directory too.
"""
from __future__ import annotations

import doctest
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
PAGES = [ROOT / "README.md"] + sorted(DOCS.glob("*.md"))
FENCE = re.compile(r"^```(\w*)\s*$")
NO_RUN = re.compile(r"^<!--\s*no-run:(.*?)-->$")
CONTINUE = "<!-- continue -->"


def _python_blocks(path):
    """(line of the fence, code, marker) of every ```python block; marker is the last non-blank
    line before the fence."""
    lines, out, i = path.read_text().splitlines(), [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        j = i + 1
        while j < len(lines) and lines[j].strip() != "```":
            j += 1
        if m.group(1) == "python":
            k = i - 1
            while k >= 0 and not lines[k].strip():
                k -= 1
            out.append((i + 1, "\n".join(lines[i + 1:j]) + "\n", lines[k].strip() if k >= 0 else ""))
        i = j + 1
    return out


def _scripts():
    """pytest params of the runnable scripts (continued blocks joined) and the list of no-run
    markers as (where, reason)."""
    scripts, skipped = [], []
    for path in PAGES:
        chain = None
        for line, code, marker in _python_blocks(path):
            where = f"{path.relative_to(ROOT)}:{line}"
            m = NO_RUN.match(marker)
            if m:
                skipped.append((where, m.group(1).strip()))
                chain = None
                continue
            if marker == CONTINUE and chain is not None:
                chain[1] += code
                continue
            chain = [where, code]
            scripts.append(chain)
    return [pytest.param(code, id=where) for where, code in scripts], skipped


SCRIPTS, SKIPPED = _scripts()


def _workdir(tmp_path):
    for name in ("examples", "certificates"):
        (tmp_path / name).symlink_to(ROOT / name, target_is_directory=True)
    return tmp_path


def test_examples_are_found_and_no_run_markers_give_reasons():
    ids = [p.id for p in SCRIPTS]
    for page in ("README.md", "docs/index.md", "docs/internals.md", "docs/campaign.md"):
        assert any(i.startswith(page.replace("/", os.sep) + ":") for i in ids), f"no runnable example in {page}"
    for where, reason in SKIPPED:
        assert len(reason.split()) >= 3, f"{where}: a no-run marker must say why the block cannot run"
    assert len(SKIPPED) <= len(SCRIPTS), "most examples should run"


def test_a_block_without_marker_is_collected(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("text\n\n```python\nx = 1\n```\n\n<!-- no-run: needs a lab plant -->\n```python\nboom\n```\n"
                    "\n<!-- continue -->\n```python\ny = x + 1\n```\n")
    blocks = _python_blocks(page)
    assert [b[2] for b in blocks] == ["text", "<!-- no-run: needs a lab plant -->", CONTINUE]
    assert NO_RUN.match(blocks[1][2]).group(1).strip() == "needs a lab plant"


@pytest.mark.parametrize("code", SCRIPTS)
def test_documented_example_runs(code, tmp_path):
    cwd = _workdir(tmp_path)
    (cwd / "example.py").write_text(code)
    # the numpy engine: the examples check the API, the compiled kernel (a compile of tens of
    # seconds on a fresh cache) is tested by the runtime tests
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
               MPLBACKEND="Agg", LPVCERT_KERNEL="numpy")
    r = subprocess.run([sys.executable, "example.py"], cwd=cwd, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]


def _docstring_examples():
    """One doctest per docstring with ``>>>`` examples, in every lpvcert module that has some."""
    import importlib

    out, finder = [], doctest.DocTestFinder(exclude_empty=True)
    for path in sorted((ROOT / "lpvcert").rglob("*.py")):
        if ">>>" not in path.read_text():
            continue
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        module = importlib.import_module(name)
        for test in finder.find(module, name):
            if test.examples and test.name.startswith(name):
                out.append(pytest.param(test.name, test.docstring, id=test.name))
    return out


EXAMPLES = _docstring_examples()


def test_entry_points_have_examples():
    names = {p.values[0] for p in EXAMPLES}
    for must in ("lpvcert.model.load_model", "lpvcert.pipeline.certify", "lpvcert.certificate.schema.Certificate.read",
                 "lpvcert.methods.get", "lpvcert.methods.verify_file", "lpvcert.verify.check",
                 "lpvcert.campaign.run", "lpvcert.report.make"):
        assert must in names, f"{must} has no Examples section"


@pytest.mark.parametrize("qual,text", EXAMPLES)
def test_docstring_example_runs(qual, text, tmp_path, monkeypatch):
    monkeypatch.chdir(_workdir(tmp_path))
    test = doctest.DocTestParser().get_doctest(text, {}, qual, None, 0)
    assert test.examples, f"{qual}: its Examples section has no '>>>' lines"
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    out = []
    runner.run(test, out=out.append)
    assert runner.failures == 0, "".join(out)[-3000:]
