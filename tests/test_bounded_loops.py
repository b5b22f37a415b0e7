"""Bounded time by construction: every ``while`` loop of the online runtime (its Python modules
and the compiled templates, including the exact step's source text) is listed here with the
reason it ends.  A new or changed ``while`` loop fails this test until it is audited and its
reason written down; a loop whose exit depends on a floating-point value reaching a limit is
not accepted (NaN never reaches one: the session-5 hang).  ``for`` loops over ``range`` of a
size fixed before the loop need no audit."""
import ast
import pathlib

from lpvcert.runtime import _numba_exact

from conftest import ROOT

RUNTIME = pathlib.Path(ROOT) / "lpvcert" / "runtime"

# (source, enclosing function, loop condition, k-th such loop in it) -> why the loop ends
AUDITED = {
    ("_numba.py", "_chol_sub", "k < nf", 0):
        "k grows by kb = min(4, nf - k) >= 1 per pass",
    ("_numba.py", "_tpl_steps", "True", 0):
        "every pass runs POST, which increments IV_IT (post: iv[0] += 1), and leaves at "
        "IV_IT >= IV_L; every other branch returns",
    ("_numba.py", "_resolve", "True", 0):
        "each NEED_TERM resumes at BUILD, i.e. one more POST (IV_IT + 1) before the kernel can ask "
        "again; NEED_TERM_FINISH resumes at FINISH2, which returns DONE",
    ("_numba_velocity.py", "gi_qp", "True", 0):
        "each pass either breaks (no violated row) or enters the inner loop, whose first "
        "statement is it += 1 with a return at it > maxit",
    ("_numba_velocity.py", "gi_qp", "True", 1):
        "it += 1 first, return QP_MAXIT at it > maxit",
    ("controller.py", "_complete", "True", 0):
        "each pass solves one external QP and resumes at POST (IV_IT + 1), bounded by IV_L; every "
        "failure returns the fallback",
    ("engine.py", "step", "True", 0):
        "the straight-line step made by _make_lean_step: each pass ends in its post "
        "(IV_IT + 1) and leaves at IV_IT >= IV_L or returns NEED_QP/FAIL",
    ("engine.py", "run", "True", 0):
        "each pass through POST increments IV_IT and leaves at IV_IT >= IV_L",
    ("exact.py", "post", "True", 0):
        "Armijo: t halves each pass and the loop breaks at t < 1e-6 (a comparison that NaN "
        "cannot defeat: t itself is never NaN)",
    ("io.py", "_solve", "it < self.L", 0):
        "it += 1 on every pass that does not break",
    ("prediction.py", "condense", "L < N", 0):
        "the doubling L *= 2 from L = 1",
    ("prediction.py", "__init__", "L < N1", 0):
        "the doubling L *= 2 from L = 1",
    ("_numba_exact.STEP_SOURCE", "terminal_rf", "True", 0):
        "the bracket search returns at nev > 16 (nev += 1 per pass) or on a non-finite t",
    ("_numba_exact.STEP_SOURCE", "_exact_core", "it < iv[IV_L]", 0):
        "it += 1 at the end of every pass that does not break or return",
    ("_numba_exact.STEP_SOURCE", "_exact_core", "True", 0):
        "Armijo: t halves each pass, break at t < 1e-6",
}


def _own_nodes(fn):
    """The nodes of a function's body, not descending into functions defined inside it."""
    stack = list(fn.body)
    while stack:
        node = stack.pop()
        yield node
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            stack.extend(ast.iter_child_nodes(node))


def _loops(tree, label):
    """{(source, function, condition, k): line}: k numbers the loops of one condition within one
    function in source order."""
    found = {}
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            loops = sorted((node.lineno, ast.unparse(node.test)) for node in _own_nodes(fn)
                           if isinstance(node, ast.While))
            for line, cond in loops:
                k = sum(1 for key in found if key[:3] == (label, fn.name, cond))
                found[(label, fn.name, cond, k)] = line
    return found


def runtime_loops():
    loops = {}
    for path in sorted(RUNTIME.glob("*.py")):
        loops.update(_loops(ast.parse(path.read_text()), path.name))
    loops.update(_loops(ast.parse(_numba_exact.STEP_SOURCE), "_numba_exact.STEP_SOURCE"))
    return loops


def test_every_runtime_while_loop_is_audited():
    loops = runtime_loops()
    new = sorted(k for k in loops if k not in AUDITED)
    gone = sorted(k for k in AUDITED if k not in loops)
    assert not new, f"while loops without an audited reason to end (add them to AUDITED): {new}"
    assert not gone, f"audited loops that no longer exist (remove them): {gone}"


def test_the_audit_finds_loops():
    # the scanner itself: a source with a bounded and an unbounded loop yields both
    src = "def f(x):\n    while x > 0:\n        x -= 1\n    while True:\n        break\n"
    got = _loops(ast.parse(src), "s")
    assert set(got) == {("s", "f", "x > 0", 0), ("s", "f", "True", 0)}
    assert len(runtime_loops()) == len(AUDITED) >= 10
