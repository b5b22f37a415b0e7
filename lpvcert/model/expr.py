"""Safe expression parsing and vectorized numeric evaluation.

A model file can never execute code: expressions are parsed with Python's ``ast`` module and
translated node by node into sympy objects.  Only numbers, declared names, the arithmetic
operators ``+ - * / **`` and a closed list of elementary functions are accepted; attribute
access, subscripts, keyword arguments, lambdas, comprehensions etc. are rejected.  Nothing is
passed to ``eval``.
"""
from __future__ import annotations

import ast
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
import sympy as sp


class ExpressionError(ValueError):
    """An expression in a model could not be parsed (the message says where and why)."""


# Closed function namespace: name -> (sympy function, number of arguments).
FUNCTIONS: dict[str, tuple[Callable, int]] = {
    "sin": (sp.sin, 1), "cos": (sp.cos, 1), "tan": (sp.tan, 1),
    "asin": (sp.asin, 1), "acos": (sp.acos, 1), "atan": (sp.atan, 1), "atan2": (sp.atan2, 2),
    "sinh": (sp.sinh, 1), "cosh": (sp.cosh, 1), "tanh": (sp.tanh, 1),
    "exp": (sp.exp, 1), "log": (sp.log, 1), "sqrt": (sp.sqrt, 1), "abs": (sp.Abs, 1),
    "sinc": (sp.sinc, 1), "sign": (sp.sign, 1),
}
CONSTANTS = {"pi": sp.pi, "E": sp.E}

_BINOPS = {
    ast.Add: lambda a, b: a + b,
    ast.Sub: lambda a, b: a - b,
    ast.Mult: lambda a, b: a * b,
    ast.Div: lambda a, b: a / b,
    ast.Pow: lambda a, b: a ** b,
}


def parse_expression(text, names: Mapping[str, sp.Expr], where: str = "expression") -> sp.Expr:
    """Parse ``text`` (a string or a number) into a sympy expression.

    ``names`` maps every admissible identifier (symbols and definitions) to its sympy value.
    ``where`` names the place in the model file for error messages.
    """
    if isinstance(text, bool):
        raise ExpressionError(f"{where}: expected a number or an expression string, got {text!r}")
    if isinstance(text, (int, float)):
        if isinstance(text, float) and not np.isfinite(text):
            raise ExpressionError(f"{where}: number {text!r} is not finite")
        return sp.Integer(text) if isinstance(text, int) else sp.Float(text)
    if not isinstance(text, str):
        raise ExpressionError(f"{where}: expected a number or an expression string, got {type(text).__name__}")
    if len(text) > 20000:
        raise ExpressionError(f"{where}: expression is too long ({len(text)} characters)")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"{where}: cannot parse {text!r}: {exc.msg}") from None
    return _build(tree.body, names, where, text)


def _build(node, names, where, text):
    rec = lambda n: _build(n, names, where, text)  # noqa: E731
    if isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ExpressionError(f"{where}: {text!r}: only numeric constants are allowed")
        return sp.Integer(v) if isinstance(v, int) else sp.Float(v)
    if isinstance(node, ast.Name):
        if node.id in names:
            return names[node.id]
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        raise ExpressionError(f"{where}: {text!r}: unknown symbol '{node.id}' "
                              f"(known: {', '.join(sorted(names)) or 'none'})")
    if isinstance(node, ast.BinOp):
        if isinstance(node.op, ast.BitXor):
            raise ExpressionError(f"{where}: {text!r}: '^' is not a power, write '**'")
        op = _BINOPS.get(type(node.op))
        if op is None:
            raise ExpressionError(f"{where}: {text!r}: operator {type(node.op).__name__} is not allowed")
        return op(rec(node.left), rec(node.right))
    if isinstance(node, ast.UnaryOp):
        if isinstance(node.op, ast.USub):
            return -rec(node.operand)
        if isinstance(node.op, ast.UAdd):
            return rec(node.operand)
        raise ExpressionError(f"{where}: {text!r}: operator {type(node.op).__name__} is not allowed")
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            fname = node.func.id if isinstance(node.func, ast.Name) else ast.dump(node.func)[:40]
            raise ExpressionError(f"{where}: {text!r}: function '{fname}' is not allowed "
                                  f"(allowed: {', '.join(sorted(FUNCTIONS))})")
        if node.keywords:
            raise ExpressionError(f"{where}: {text!r}: keyword arguments are not allowed")
        fn, nargs = FUNCTIONS[node.func.id]
        if len(node.args) != nargs:
            raise ExpressionError(f"{where}: {text!r}: {node.func.id} takes {nargs} argument(s)")
        return fn(*[rec(a) for a in node.args])
    raise ExpressionError(f"{where}: {text!r}: {type(node).__name__} is not allowed in an expression")


def parse_definitions(defs: Mapping[str, object], base: Mapping[str, sp.Expr], where: str) -> dict:
    """Parse a table of named definitions; each may use the others (resolved in dependency
    order, so the order of the table does not matter; cycles are an error)."""
    for key in defs:
        if not isinstance(key, str) or not key.isidentifier():
            raise ExpressionError(f"{where}.{key}: not a valid name")
        if key in base or key in FUNCTIONS or key in CONSTANTS:
            raise ExpressionError(f"{where}.{key}: name clashes with a symbol, function or constant")
    deps = {}
    for key, value in defs.items():
        used = set()
        if isinstance(value, str):
            try:
                used = {n.id for n in ast.walk(ast.parse(value.strip(), mode="eval")) if isinstance(n, ast.Name)}
            except SyntaxError:
                used = set()
        deps[key] = used & set(defs)
    names = dict(base)
    out = {}
    pending = list(defs)
    while pending:
        ready = [k for k in pending if deps[k] <= set(out)]
        if not ready:
            raise ExpressionError(f"{where}: definitions {', '.join(sorted(pending))} depend on each other in a cycle")
        for key in ready:
            expr = parse_expression(defs[key], names, f"{where}.{key}")
            names[key] = expr
            out[key] = expr
            pending.remove(key)
    return out


# ---------------------------------------------------------------------------------------------
# Numeric evaluation

# sympy's sinc is sin(x)/x (unnormalized); its numpy printer already emits numpy.sinc(x/pi)
# (numpy's sinc is normalized), so no override is needed (tests/test_model.py checks the values)
_NUMPY_MODULE = ["numpy"]


class MatrixFunction:
    """A matrix of sympy expressions compiled once for vectorized evaluation.

    ``f(values)`` with ``values`` of shape (K, nvars) returns an array of shape (K, r, c);
    a 1-D ``values`` of length nvars returns (r, c).
    """

    def __init__(self, matrix: sp.Matrix, variables: Sequence[sp.Symbol]):
        self.matrix = sp.Matrix(matrix)
        self.variables = list(variables)
        self.shape = self.matrix.shape
        entries = list(self.matrix)
        self._const = np.zeros(len(entries))
        self._funcs = []
        for idx, e in enumerate(entries):
            free = e.free_symbols
            unknown = free - set(self.variables)
            if unknown:
                raise ExpressionError(f"expression {e} uses symbols {sorted(map(str, unknown))} "
                                      f"that are not variables here")
            if not free:
                self._const[idx] = float(e)
            else:
                self._funcs.append((idx, sp.lambdify(self.variables, e, modules=_NUMPY_MODULE)))

    def __call__(self, values) -> np.ndarray:
        v = np.asarray(values, dtype=float)
        single = v.ndim == 1
        v = np.atleast_2d(v)
        K = v.shape[0]
        out = np.broadcast_to(self._const, (K, self._const.size)).copy()
        cols = [v[:, i] for i in range(v.shape[1])]
        for idx, f in self._funcs:
            out[:, idx] = np.broadcast_to(f(*cols), (K,))
        out = out.reshape(K, *self.shape)
        return out[0] if single else out


def lambdify_vector(exprs: Iterable[sp.Expr], variables: Sequence[sp.Symbol]) -> MatrixFunction:
    return MatrixFunction(sp.Matrix(list(exprs)), variables)
