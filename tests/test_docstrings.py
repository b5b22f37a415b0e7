"""numpydoc docstrings on lpvcert's public API, read with ast (no module is imported).

Public, in a covered module (a module file without a leading underscore, or a package
``__init__``):

* a top-level function or class whose name has no leading underscore and that is defined in a
  package ``__init__`` or a top-level module (lpvcert/pipeline.py, lpvcert/campaign.py), or is
  used by another lpvcert module (imported by name, read as ``module.name``, named as
  ``"lpvcert.module:name"`` in the method registry, or exported lazily by a package ``__init__``
  through its ``_EXPORTS`` string table), or is a class (its instances are handed out);
* every method and property of such a class whose name has no leading underscore.

Each must have a one-line summary (followed by a blank line or nothing); a function or method with parameters (besides self/cls), and a
class whose constructor or dataclass fields take some, must have a ``Parameters`` section,
and a function or method that returns a value a ``Returns`` (or ``Yields``) section (numpydoc: a
title line, then a line of dashes).  Properties need a summary only.
"""
from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PKG = ROOT / "lpvcert"

COVERED = ["model", "params", "certificate", "verify", "methods", "pipeline.py", "campaign.py",
           "report/__init__.py", "report/content.py", "report/campaign.py", "report/examples.py", "cli", "synthesis",
           "report/doc.py", "report/html.py", "report/ingredients.py", "report/pdf.py", "report/margins.py",
           "report/mathfmt.py", "report/runs.py", "report/figures.py", "runtime", "report/velocity.py"]

# Pending: other sessions are writing numpydoc for these folders while they edit them; the lead
# moves each entry to COVERED when its docstrings are complete (the test below then checks it).
PENDING = []

SECTION = re.compile(r"^\s*{}\s*\n\s*-{{3,}}\s*$")


def _module_name(path):
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _files(entries):
    out = []
    for entry in entries:
        p = PKG / entry
        if p.is_dir():
            out += [f for f in sorted(p.glob("*.py")) if f.name == "__init__.py" or not f.name.startswith("_")]
        else:
            out.append(p)
    return out


REGISTRY_NAME = re.compile(r"^(lpvcert(?:\.\w+)+):(\w+)$")


def _lazy_exports(tree):
    """{name: submodule} of a package ``__init__`` that exports names lazily through a
    top-level ``_EXPORTS = {"name": "submodule", ...}`` table (its module ``__getattr__``
    imports ``.submodule`` on first access)."""
    out = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "_EXPORTS" for t in node.targets) \
                and isinstance(node.value, ast.Dict):
            for k, v in zip(node.value.keys, node.value.values):
                if isinstance(k, ast.Constant) and isinstance(k.value, str) and \
                        isinstance(v, ast.Constant) and isinstance(v.value, str):
                    out[k.value] = v.value
    return out


@functools.lru_cache(maxsize=1)
def _uses():
    """{(module, name)} of the names other lpvcert modules import from a module, read from it as
    an attribute, name in a "module:function" string or export lazily (a package's
    ``_EXPORTS`` table), with the modules that do."""
    uses = {}
    for path in PKG.rglob("*.py"):
        me = _module_name(path)
        pkg = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
        tree = ast.parse(path.read_text())
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                base = pkg[:len(pkg) - node.level + 1] if node.level else []
                mod = ".".join(base + ([node.module] if node.module else []))
                for a in node.names:
                    uses.setdefault((mod, a.name), set()).add(me)
                    aliases[a.asname or a.name] = f"{mod}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    aliases[a.asname or a.name.split(".")[0]] = a.asname and a.name or a.name.split(".")[0]
        if path.name == "__init__.py":
            for name, sub in _lazy_exports(tree).items():
                uses.setdefault((f"{me}.{sub}", name), set()).add(me)
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and REGISTRY_NAME.match(node.value):
                uses.setdefault(REGISTRY_NAME.match(node.value).groups(), set()).add(me)
            if isinstance(node, ast.Attribute):
                parts, v = [node.attr], node.value
                while isinstance(v, ast.Attribute):
                    parts.append(v.attr)
                    v = v.value
                if isinstance(v, ast.Name) and v.id in aliases:
                    full = aliases[v.id].split(".") + parts[::-1]
                    uses.setdefault((".".join(full[:-1]), full[-1]), set()).add(me)
    return uses


def _params(fn):
    a = fn.args
    names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
    names += [x.arg for x in (a.vararg, a.kwarg) if x]
    return [n for n in names if n not in ("self", "cls")]


def _has(doc, title):
    return re.search(SECTION.pattern.format(title), doc, flags=re.M) is not None


def _is_property(fn):
    return any(isinstance(d, ast.Name) and d.id in ("property", "cached_property") or
               isinstance(d, ast.Attribute) and d.attr in ("setter", "cached_property") for d in fn.decorator_list)


def _returns_value(fn):
    """Whether a function returns a value itself (returns of nested functions do not count)."""
    todo = list(fn.body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Return) and node.value is not None:
            return True
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
            todo.extend(ast.iter_child_nodes(node))
    return False


def _class_takes_parameters(cls):
    init = next((s for s in cls.body if isinstance(s, ast.FunctionDef) and s.name == "__init__"), None)
    if init is not None:
        return bool(_params(init)), ast.get_docstring(init) or ""
    dataclass = any("dataclass" in ast.unparse(d) for d in cls.decorator_list)
    fields = [s for s in cls.body if isinstance(s, ast.AnnAssign) and "ClassVar" not in ast.unparse(s.annotation)]
    return dataclass and bool(fields), ""


def public_api(entries, uses=None):
    """(where, qualified name, node) of the public functions, classes, methods and properties of
    the modules under ``entries`` (paths relative to lpvcert/)."""
    uses = _uses() if uses is None else uses
    out = []
    for path in _files(entries):
        mod = _module_name(path)
        pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
        top = path.name == "__init__.py" or path.parent == PKG
        for node in ast.parse(path.read_text()).body:
            if not isinstance(node, (ast.FunctionDef, ast.ClassDef)) or node.name.startswith("_"):
                continue
            users = (uses.get((mod, node.name), set()) | uses.get((pkg, node.name), set())) - {mod}
            if not (top or users or isinstance(node, ast.ClassDef)):
                continue
            where = f"{path.relative_to(ROOT)}:{node.lineno}"
            out.append((where, f"{mod}.{node.name}", node))
            if isinstance(node, ast.ClassDef):
                out += [(f"{path.relative_to(ROOT)}:{s.lineno}", f"{mod}.{node.name}.{s.name}", s)
                        for s in node.body if isinstance(s, ast.FunctionDef) and not s.name.startswith("_")]
    return out


def problems(api):
    """One line per public object whose docstring lacks a summary or a needed Parameters section."""
    out = []
    for where, qual, node in api:
        doc = ast.get_docstring(node) or ""
        if not doc.strip() or not doc.strip().splitlines()[0].strip():
            out.append(f"{where} {qual}: no summary line")
            continue
        if "\n" in doc.strip().split("\n\n")[0]:
            out.append(f"{where} {qual}: the summary is not one line (a blank line must follow it)")
        if isinstance(node, ast.FunctionDef) and not _is_property(node) and _params(node) and not _has(doc, "Parameters"):
            out.append(f"{where} {qual}: parameters {_params(node)} but no Parameters section")
        if isinstance(node, ast.FunctionDef) and not _is_property(node) and _returns_value(node) \
                and not (_has(doc, "Returns") or _has(doc, "Yields")):
            out.append(f"{where} {qual}: returns a value but has no Returns section")
        if isinstance(node, ast.ClassDef):
            takes, init_doc = _class_takes_parameters(node)
            if takes and not (_has(doc, "Parameters") or _has(init_doc, "Parameters")):
                out.append(f"{where} {qual}: its constructor takes parameters but there is no Parameters section")
    return out


def test_covered_and_pending_are_disjoint_and_exist():
    assert not set(COVERED) & set(PENDING)
    for entry in COVERED + PENDING:
        assert (PKG / entry).exists(), entry


def test_the_walk_finds_the_public_api():
    names = {q for _, q, _ in public_api(COVERED)}
    for must in ("lpvcert.model.load_model", "lpvcert.model.statespace.StateSpaceModel.AB",
                 "lpvcert.certificate.schema.Certificate.read", "lpvcert.verify.check", "lpvcert.pipeline.certify",
                 "lpvcert.methods.Method", "lpvcert.verify.proof.prove", "lpvcert.campaign.run",
                 # exported lazily through lpvcert/runtime/__init__.py's _EXPORTS table only
                 "lpvcert.runtime.controller.controller_for", "lpvcert.runtime.closedloop.closed_loop_cost",
                 "lpvcert.runtime.closedloop.run_csv_text"):
        assert must in names, must
    assert len(names) > 250


def test_lazy_exports_are_read_from_the_table():
    """Names a package exports through its ``_EXPORTS`` table count as public, even when no
    other module imports them (only that table is read)."""
    tree = ast.parse('_EXPORTS = {"f": "sub", "C": "other"}\nOTHER = {"g": "sub"}\n')
    assert _lazy_exports(tree) == {"f": "sub", "C": "other"}


def test_the_check_catches_a_missing_section(tmp_path):
    bad = ast.parse('def f(x):\n    """Summary only."""\n\n'
                    'def h():\n    """A summary\n    on two lines."""\n\n'
                    'class C:\n    """A class."""\n\n    def __init__(self, a):\n        pass\n\n'
                    '    def m(self):\n        """A method without parameters."""\n\n'
                    '    @property\n    def p(self):\n        """A property."""\n\n'
                    'def g():\n    pass\n\n'
                    'def r():\n    """Returns without a section."""\n    def inner():\n        return 2\n    return 1\n\n'
                    'def s():\n    """Only a nested function returns."""\n    def inner():\n        return 2\n')
    api = [("x.py", n.name, n) for n in bad.body]
    api += [("x.py", f"C.{s.name}", s) for s in bad.body[2].body if isinstance(s, ast.FunctionDef)]
    found = problems(api)
    assert any(line.startswith("x.py f:") for line in found)
    assert any(line.startswith("x.py C:") for line in found)
    assert any(line.startswith("x.py g:") for line in found)
    assert any(line.startswith("x.py h:") and "one line" in line for line in found)
    assert any(line.startswith("x.py r:") and "Returns" in line for line in found)
    assert not any(line.startswith("x.py s:") for line in found)
    assert not any("C.m" in line or "C.p" in line for line in found)


@pytest.mark.parametrize("entry", COVERED)
def test_public_api_has_numpydoc(entry):
    found = problems(public_api([entry]))
    assert not found, f"{len(found)} docstrings to complete:\n" + "\n".join(found)
