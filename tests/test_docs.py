"""The documentation in docs/ is executed and cross-checked against the code.

* every ```toml block of docs/model-file.md preceded by ``<!-- model -->`` is a complete model
  file and loads with lpvcert.model;
* every relative link in docs/*.md points to an existing file (anchors are not checked);
* every top-level key documented in docs/model-file.md is a key the parsers accept (and
  appears in their source), and every key the parsers accept is documented;
* every explicit resource limit (a ``MAX_...`` constant of lpvcert/model or lpvcert/params) is
  in the limits table of docs/model-file.md with its value, and those of lpvcert/certificate
  in docs/certificate.md.
"""
from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
MODEL_DOC = DOCS / "model-file.md"
PARSERS = [ROOT / "lpvcert" / "model" / "statespace.py", ROOT / "lpvcert" / "model" / "io.py"]

FENCE = re.compile(r"^```(\w*)\s*$")
MARK = "<!-- model -->"


def _blocks(path):
    """(language, text, marked, line) for every fenced block of a markdown file; ``marked``
    when the last non-blank line before the fence is the model marker."""
    lines = path.read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        lang, start = m.group(1), i
        j = i + 1
        while j < len(lines) and lines[j].strip() != "```":
            j += 1
        k = start - 1
        while k >= 0 and not lines[k].strip():
            k -= 1
        marked = k >= 0 and lines[k].strip() == MARK
        out.append((lang, "\n".join(lines[start + 1:j]) + "\n", marked, start + 1))
        i = j + 1
    return out


def _model_blocks():
    return [(line, text) for lang, text, marked, line in _blocks(MODEL_DOC) if marked and lang == "toml"]


def test_model_doc_has_complete_examples():
    blocks = _model_blocks()
    assert len(blocks) >= 3, "docs/model-file.md should keep its complete state-space and IO examples"
    for lang, _, marked, line in _blocks(MODEL_DOC):
        if marked:
            assert lang == "toml", f"docs/model-file.md:{line}: the model marker precedes a non-toml block"


@pytest.mark.parametrize("line,text", _model_blocks(), ids=lambda v: f"line{v}" if isinstance(v, int) else "")
def test_model_examples_load(line, text, tmp_path):
    from lpvcert.model import load_model

    path = tmp_path / f"model-file-line{line}.toml"
    path.write_text(text)
    model = load_model(path)
    assert model.name
    if model.nonlinear is not None:
        emb = model.check_embedding()
        assert emb["max_abs_error"] < 1e-8, f"docs/model-file.md:{line}: [nonlinear] does not match the qLPV form"


def test_all_toml_blocks_parse():
    """Fragments need not be complete models, but they must be valid TOML."""
    for doc in sorted(DOCS.glob("*.md")):
        for lang, text, _, line in _blocks(doc):
            if lang == "toml":
                try:
                    tomllib.loads(text)
                except tomllib.TOMLDecodeError as exc:
                    pytest.fail(f"{doc.name}:{line}: not valid TOML: {exc}")


LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _strip_code(text):
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    return re.sub(r"`[^`\n]*`", "", text)


def test_relative_links_exist():
    docs = sorted(DOCS.glob("*.md"))
    assert docs
    bad = []
    for doc in docs:
        for target in LINK.findall(_strip_code(doc.read_text())):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                continue                       # external link, or an anchor on the same page
            path = target.split("#", 1)[0]
            if not (doc.parent / path).exists():
                bad.append(f"{doc.name}: {target}")
    assert not bad, f"links to missing files: {bad}"


def test_docs_do_not_reference_outside_the_repository():
    for doc in sorted(DOCS.glob("*.md")):
        if doc.name == "internals.md":         # owned by the lead; not checked here
            continue
        text = doc.read_text()
        assert "../shared" not in text and "/work/shared" not in text, doc.name


def _documented_top_level_keys():
    """The backticked names in the first column of the table under '## Top-level keys'."""
    text = MODEL_DOC.read_text()
    m = re.search(r"^## Top-level keys\s*$(.*?)^## ", text, flags=re.S | re.M)
    assert m, "docs/model-file.md has no '## Top-level keys' section"
    keys = re.findall(r"^\|\s*`([A-Za-z_][A-Za-z0-9_]*)`\s*\|", m.group(1), flags=re.M)
    assert keys, "the top-level key table is empty"
    return keys


def test_documented_keys_are_parsed():
    from lpvcert.model.io import IO_KEYS
    from lpvcert.model.statespace import SS_KEYS

    source = "\n".join(p.read_text() for p in PARSERS)
    documented = _documented_top_level_keys()
    for key in documented:
        assert f'"{key}"' in source, f"docs/model-file.md documents '{key}', which the parsers never mention"
        assert key in SS_KEYS | IO_KEYS, f"docs/model-file.md documents '{key}', which no model type accepts"
    missing = sorted((SS_KEYS | IO_KEYS) - set(documented))
    assert not missing, f"model-file keys accepted by the parsers but not documented: {missing}"


def test_documented_subtable_keys_are_parsed():
    """Keys of [discretization], [cost], the IO [nonlinear] and [synthesis] tables."""
    from lpvcert.model.io import NL_KEYS

    text = MODEL_DOC.read_text()
    source = "\n".join(p.read_text() for p in PARSERS)
    readers = [ROOT / "lpvcert" / "cli" / "synthesize.py", ROOT / "lpvcert" / "cli" / "options.py",
               *sorted((ROOT / "lpvcert" / "methods").glob("*.py"))]
    cli = "\n".join(p.read_text() for p in readers if p.exists())

    def table_keys(heading):
        m = re.search(rf"^#+ {re.escape(heading)}\s*$(.*?)^#+ ", text, flags=re.S | re.M)
        assert m, f"docs/model-file.md has no section '{heading}'"
        return re.findall(r"^\|\s*`([A-Za-z_][A-Za-z0-9_]*)`\s*\|", m.group(1), flags=re.M)

    for key in table_keys("Discretization") + table_keys("Cost"):
        assert f'"{key}"' in source, f"documented key '{key}' is not in the parser source"
    nl = _io_nonlinear_keys(text)
    assert set(nl) == set(NL_KEYS), f"IO [nonlinear] keys: documented {sorted(nl)}, parsed {sorted(NL_KEYS)}"
    for key in table_keys("Synthesis defaults"):
        assert f'"{key}"' in cli or f"'{key}'" in cli, f"documented [synthesis] key '{key}' is not read by lpvcert synthesize"


def _io_nonlinear_keys(text):
    m = re.search(r"^### Input-output models\s*$(.*?)^## ", text[text.index("## Nonlinear plant"):], flags=re.S | re.M)
    assert m, "docs/model-file.md: no '### Input-output models' under '## Nonlinear plant'"
    return re.findall(r"^\|\s*`([A-Za-z_][A-Za-z0-9_]*)`\s*\|", m.group(1), flags=re.M)


def _limit_problems(doc, folders):
    """MAX_... constants of the given lpvcert sub-packages that have no row (with the current
    value) in a limits table of ``doc``."""
    import importlib

    text = doc.read_text()
    rows = {m.group(1): m.group(2) for m in
            re.finditer(r"^\|\s*`(MAX_[A-Z0-9_]+)`\s*\|\s*([^|]*?)\s*\|", text, flags=re.M)}
    problems = []
    for folder in folders:
        for path in sorted((ROOT / "lpvcert" / folder).glob("*.py")):
            names = re.findall(r"^(MAX_[A-Z0-9_]+)\s*(?::[^=]*)?=", path.read_text(), flags=re.M)
            if not names:
                continue
            mod = f"lpvcert.{folder}" + ("" if path.stem == "__init__" else f".{path.stem}")
            module = importlib.import_module(mod)
            for name in names:
                if name not in rows:
                    problems.append(f"{name} ({mod}) is not in the limits table")
                    continue
                try:
                    same = float(rows[name].replace(",", "").replace(" ", "")) == float(getattr(module, name))
                except (TypeError, ValueError):
                    same = False
                if not same:
                    problems.append(f"{name}: documented {rows[name]!r}, code {getattr(module, name, None)!r}")
    return problems


def test_resource_limits_are_documented():
    """Every MAX_... constant of lpvcert/model and lpvcert/params is in docs/model-file.md."""
    problems = _limit_problems(MODEL_DOC, ("model", "params"))
    assert not problems, "docs/model-file.md resource limits out of date: " + "; ".join(problems)


def test_certificate_limits_are_documented():
    """Every MAX_... constant of lpvcert/certificate is in docs/certificate.md."""
    problems = _limit_problems(DOCS / "certificate.md", ("certificate",))
    assert not problems, "docs/certificate.md reading limits out of date: " + "; ".join(problems)


def test_cli_limits_are_documented():
    """Every MAX_... constant of lpvcert/cli is in docs/cli.md."""
    problems = _limit_problems(DOCS / "cli.md", ("cli",))
    assert not problems, "docs/cli.md argument limits out of date: " + "; ".join(problems)
