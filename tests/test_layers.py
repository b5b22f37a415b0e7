"""The architecture holds: imports follow the layers, method names live in the registry only,
the runtime stays free of cvxpy and synthesis code."""
from __future__ import annotations

import ast
import io
import pathlib
import subprocess
import sys
import tokenize

import pytest

PKG = pathlib.Path(__file__).resolve().parents[1] / "lpvcert"

# bottom to top (docs/internals.md): a module may import only its own layer and those below it
LAYERS = ["model", "params", "certificate", "verify", "synthesis", "methods", "runtime", "report",
          "campaign", "pipeline", "cli"]
RANK = {name: i for i, name in enumerate(LAYERS)}


def _layer(path):
    rel = path.relative_to(PKG)
    top = rel.parts[0]
    if top.endswith(".py"):
        top = top[:-3]
    return top if top in RANK else None


def _imports(path):
    """(line, imported lpvcert layer) for every import in the file, top-level or inside functions."""
    tree = ast.parse(path.read_text())
    rel = path.relative_to(PKG)
    pkg_parts = ["lpvcert", *rel.parts[:-1]]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("lpvcert."):
                    out.append((node.lineno, a.name.split(".")[1]))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[:len(pkg_parts) - node.level + 1]
                mod = base + (node.module.split(".") if node.module else [])
            else:
                mod = (node.module or "").split(".")
            if mod and mod[0] == "lpvcert":
                if len(mod) > 1:
                    out.append((node.lineno, mod[1]))
                else:                       # from lpvcert import methods, ...
                    out += [(node.lineno, a.name) for a in node.names]
    return out


def _files():
    return sorted(p for p in PKG.rglob("*.py"))


def test_imports_follow_the_layers():
    bad = []
    for f in _files():
        me = _layer(f)
        if me is None:
            continue
        for line, target in _imports(f):
            if target in RANK and RANK[target] > RANK[me]:
                bad.append(f"{f.relative_to(PKG.parent)}:{line}: {me} imports {target}")
    assert not bad, "layer violations:\n" + "\n".join(bad)


def test_synthesis_never_imports_verify():
    bad = [f"{f.relative_to(PKG.parent)}:{line}" for f in (PKG / "synthesis").glob("*.py")
           for line, t in _imports(f) if t == "verify"]
    assert not bad


def _string_literals(path):
    toks = tokenize.generate_tokens(io.StringIO(path.read_text()).readline)
    for tok in toks:
        if tok.type == tokenize.STRING:
            try:
                yield tok.start[0], ast.literal_eval(tok.string)
            except (ValueError, SyntaxError):
                continue


def test_method_names_only_in_the_registry():
    from lpvcert import methods
    names = set(methods.names())
    assert {"corollary-3.1", "theorem-3.2", "theorem-5.1", "theorem-5.1-tracking", "theorem-7.1"} <= names
    bad = []
    for f in _files():
        if f.is_relative_to(PKG / "methods"):
            continue
        for line, value in _string_literals(f):
            if isinstance(value, str) and value in names:
                bad.append(f"{f.relative_to(PKG.parent)}:{line}: {value!r}")
    assert not bad, "method names outside lpvcert/methods:\n" + "\n".join(bad)


def test_runtime_imports_no_cvxpy_and_no_synthesis():
    code = ("import sys, lpvcert.runtime as r; r.Controller; r.IOController; r.DissipativeController; "
            "import lpvcert.runtime.controller, lpvcert.runtime.io, lpvcert.runtime.dissipative; "
            "bad = [m for m in sys.modules if m.startswith('cvxpy') or m.startswith('lpvcert.synthesis')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.mark.parametrize("method", ["corollary-3.1", "theorem-3.2", "theorem-5.1", "theorem-5.1-tracking",
                                    "theorem-7.1"])
def test_every_method_resolves_its_parts(method):
    from lpvcert import methods
    from lpvcert.methods import _resolve
    M = methods.get(method)
    for target in (M.synthesis, M.grid_check, M.controller_factory):
        assert _resolve(target) is not None, target
    assert M.claim and M.title and M.model_type in ("state-space", "input-output")


def _code_strings(path):
    """(line, text) of every string constant of a file that is not a docstring (f-string parts
    included)."""
    tree = ast.parse(path.read_text())
    docs = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docs.add(id(first.value))
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            yield node.lineno, node.value


def test_method_names_not_even_inside_messages():
    """Messages outside the registry name the thesis's result ("Corollary 3.1"), or take the
    method's name from the certificate or the registry; no string spells a method name."""
    from lpvcert import methods
    names = sorted(methods.names(), key=len, reverse=True)
    bad = []
    for f in _files():
        if f.is_relative_to(PKG / "methods"):
            continue
        for line, text in _code_strings(f):
            hit = next((n for n in names if n in text), None)
            if hit:
                bad.append(f"{f.relative_to(PKG.parent)}:{line}: {hit!r} in {text[:60]!r}")
    assert not bad, "method names inside strings outside lpvcert/methods:\n" + "\n".join(bad)


def test_the_message_check_catches_an_f_string(tmp_path):
    p = tmp_path / "m.py"
    p.write_text('"""Doc naming corollary-3.1 is fine."""\nx = 3\nmsg = f"corollary-3.1: {x} points"\n')
    assert [t for _, t in _code_strings(p) if "corollary-3.1" in t] == ["corollary-3.1: "]
