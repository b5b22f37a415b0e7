"""Interval jets of sympy expressions: A(rho), B(rho), basis functions, scheduling maps.

``ExprJets(exprs, symbols)`` walks each sympy tree once per evaluation (shared subexpressions
are evaluated once) with the interval operations of lpvcert.verify._interval.  Numbers are
enclosed exactly (integers, rationals, 53-bit floats) or to one unit in the last place (pi, E,
wider floats).  Functions outside the closed list raise :class:`Unsupported`: the proof then
reports the condition as not covered instead of guessing.
"""
from __future__ import annotations

import math

import numpy as np
import sympy as sp

from ._interval import U, Jet, const, i_div, stack


class Unsupported(ValueError):
    """An expression the interval evaluator cannot enclose rigorously."""


_FUNC_NAMES = {sp.sin: "sin", sp.cos: "cos", sp.tan: "tan", sp.exp: "exp", sp.log: "log",
               sp.atan: "atan", sp.asin: "asin", sp.acos: "acos", sp.sinh: "sinh",
               sp.cosh: "cosh", sp.tanh: "tanh", sp.sinc: "sinc", sp.Abs: "Abs"}


def number(e):
    """Enclosure (m, r) of a sympy number."""
    if e.is_Integer:
        v = int(e)
        if abs(v) < 2 ** 53:
            return float(v), 0.0
        return float(v), U * abs(float(v))
    if e.is_Rational:
        return i_div(const(float(e.p)) if abs(e.p) < 2 ** 53 else (float(e.p), U * abs(float(e.p))),
                     const(float(e.q)) if abs(e.q) < 2 ** 53 else (float(e.q), U * abs(float(e.q))))
    if e.is_Float:
        v = float(e)
        exact = getattr(e, "_prec", 54) <= 53 and math.isfinite(v)
        return v, 0.0 if exact else 2 * U * abs(v)
    if e is sp.pi or e is sp.E or e.is_number:
        try:
            v = float(e.evalf(30))
        except (TypeError, ValueError):
            raise Unsupported(f"cannot enclose the number {e}") from None
        return v, 4 * U * abs(v) + 1e-300
    raise Unsupported(f"{e} is not a number")


class ExprJets:
    """Jets of a list of sympy expressions in ``symbols`` (evaluated on variable jets)."""

    def __init__(self, exprs, symbols):
        self.exprs = [sp.sympify(e) for e in exprs]
        self.symbols = list(symbols)
        free = set().union(*[e.free_symbols for e in self.exprs]) if self.exprs else set()
        unknown = free - set(self.symbols)
        if unknown:
            raise Unsupported(f"symbols {sorted(map(str, unknown))} are not variables here")
        for e in self.exprs:
            self._check(e)

    def _check(self, e):
        for node in sp.preorder_traversal(e):
            if node.is_Function and node.func not in _FUNC_NAMES:
                raise Unsupported(f"function {node.func} has no interval enclosure here")
            if isinstance(node, sp.Piecewise) or node.is_Relational:
                raise Unsupported(f"{node} is not smooth")

    def __call__(self, jets):
        env = dict(zip(self.symbols, jets))
        cache = {}
        return [self._eval(e, env, cache) for e in self.exprs]

    def _eval(self, e, env, cache):
        if e in env:
            return env[e]
        hit = cache.get(e)
        if hit is not None:
            return hit
        if e.is_number:
            m, r = number(e)
            out = Jet(np.array([m]), np.array([r]))
        elif e.is_Add:
            out = None
            for a in e.args:
                v = self._eval(a, env, cache)
                out = v if out is None else out + v
        elif e.is_Mul:
            out = None
            for a in e.args:
                v = self._eval(a, env, cache)
                out = v if out is None else out * v
        elif e.is_Pow:
            out = self._pow(e, env, cache)
        elif e.is_Function and e.func in _FUNC_NAMES:
            out = self._eval(e.args[0], env, cache).func(_FUNC_NAMES[e.func])
        else:
            raise Unsupported(f"cannot enclose {e}")
        cache[e] = out
        return out

    def _pow(self, e, env, cache):
        base, ex = e.args
        if ex.is_Integer:
            return self._eval(base, env, cache).ipow(int(ex))
        if ex.is_Rational and ex.q == 2:
            root = self._eval(base, env, cache).func("sqrt")
            return root.ipow(int(ex.p))
        if ex.is_number:
            b = self._eval(base, env, cache)
            return (b.func("log") * self._eval(ex, env, cache)).func("exp")
        b = self._eval(base, env, cache)
        return (b.func("log") * self._eval(ex, env, cache)).func("exp")


def matrix_jet(matrix, symbols, jets):
    """Jet of a sympy matrix (r, c) evaluated on variable jets."""
    M = sp.Matrix(matrix)
    entries = ExprJets(list(M), symbols)(jets)
    return stack(entries, M.shape)


class MatrixJets:
    """A sympy matrix compiled once for repeated jet evaluation."""

    def __init__(self, matrix, symbols):
        M = sp.Matrix(matrix)
        self.shape = M.shape
        self.f = ExprJets(list(M), symbols)

    def __call__(self, jets):
        return stack(self.f(jets), self.shape)


def discretize_jet(Ac, Bc, Ts, method="taylor", order=4):
    """The discretization of StateSpaceModel.discretize on jets:
    A = sum_{i<=k} (Ts Ac)^i / i!,  B = sum_{1<=i<=k} Ts^i Ac^{i-1} Bc / i!  (Section 3.5.1)."""
    if method == "euler":
        order = 1
    n = Ac.shape[0]
    eye = Jet.constant(np.eye(n))
    A, B, term = eye, None, eye
    for i in range(1, order + 1):
        h = Jet(*[np.array([v]) for v in i_div(const(float(Ts)), const(float(i)))])
        TB = (term @ Bc) * h
        B = TB if B is None else B + TB
        term = (term @ Ac) * h
        A = A + term
    return A, B
