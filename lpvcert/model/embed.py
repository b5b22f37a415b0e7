"""Build quasi-LPV embeddings of nonlinear equations with sympy (Section 2.4).

``factorize(f, states, inputs)`` writes  f(x, u) = A(x, u) x + B(x, u) u  exactly for any smooth
f with f(0, 0) = 0, by the integral form of the mean-value theorem

    f(x, u) = [ int_0^1 df/dx(s x, s u) ds ] x + [ int_0^1 df/du(s x, s u) ds ] u,

which is the systematic version of the ad-hoc substitutions of Example 2.2 (for the pendulum,
int_0^1 cos(s theta) ds = sin(theta)/theta = sinc(theta)).  The entries are then functions of
the states (and inputs) they depend on; each such signal becomes a scheduling parameter
rho_i = signal.  Where sympy cannot do the integral in closed form the entry is reported.

``embedding_spec(...)`` returns a model-file dictionary (the DESIGN.md contract), ready for
:func:`lpvcert.model.model_from_dict`, with the nonlinear equations in ``[nonlinear]`` so that
``check_embedding`` can confirm the factorization numerically.
"""
from __future__ import annotations

import sympy as sp

from .errors import ModelError
from .expr import parse_expression


def _integrate_unit(expr, s):
    """int_0^1 expr(s) ds, with a closed form where sympy finds one."""
    expr = sp.simplify(expr)
    if not expr.has(s):
        return expr
    res = sp.integrate(expr, (s, 0, 1))
    if res.has(sp.Integral) or res.has(sp.Piecewise):
        # sympy returns Piecewise for cases like int cos(s a) ds (a = 0 vs a != 0): take the
        # generic branch and write sin(a)/a as sinc(a), which is also right at a = 0
        if isinstance(res, sp.Piecewise):
            res = res.args[0][0]
        if res.has(sp.Integral):
            raise ModelError("<embedding>", "factorize", f"no closed form for int_0^1 {expr} ds")
    return _to_sinc(sp.simplify(res))


def _to_sinc(expr):
    """Rewrite sin(a)/a as sinc(a) (finite at a = 0), inside products."""
    def fix(e):
        if not isinstance(e, sp.Mul):
            return e
        factors = list(e.args)
        for k, fct in enumerate(factors):
            if isinstance(fct, sp.sin):
                a = fct.args[0]
                inv = sp.Pow(a, -1)
                if inv in factors:
                    rest = [g for j, g in enumerate(factors) if j != k]
                    rest.remove(inv)
                    return sp.Mul(*rest) * sp.sinc(a)
        return e
    return expr.replace(lambda e: isinstance(e, sp.Mul), fix)


def factorize(f_exprs, states, inputs):
    """f(x, u) = A x + B u exactly; returns (A, B) as sympy matrices in the states/inputs."""
    xs = [sp.Symbol(v) for v in states]
    us = [sp.Symbol(v) for v in inputs]
    s = sp.Symbol("_s", real=True)
    f = sp.Matrix(f_exprs)
    at0 = f.subs({**{x: 0 for x in xs}, **{u: 0 for u in us}})
    if any(sp.simplify(v) != 0 for v in at0):
        raise ModelError("<embedding>", "nonlinear", "f(0, 0) must be 0 for a factorization f = A x + B u "
                         "(shift the equilibrium to the origin first)")
    scale = {**{x: s * x for x in xs}, **{u: s * u for u in us}}
    J_x = f.jacobian(xs).subs(scale, simultaneous=True)
    J_u = f.jacobian(us).subs(scale, simultaneous=True)
    A = J_x.applyfunc(lambda e: _integrate_unit(e, s))
    B = J_u.applyfunc(lambda e: _integrate_unit(e, s))
    return A, B


def embedding_spec(name, nonlinear, states, inputs, parameter_set, cost, time="discrete",
                   input_bounds=None, discretization=None, rate_set=None, schedule_on=None):
    """A model-file dictionary with an exact factorization of ``nonlinear`` (dict state -> expr
    string: next state for discrete time, dx/dt for continuous time).

    Every state or input that A or B depend on becomes a parameter ``rho_<name>`` scheduled by
    that signal; ``parameter_set`` gives its box (keyed by the signal's name)."""
    names = {v: sp.Symbol(v) for v in list(states) + list(inputs)}
    f = [parse_expression(nonlinear[v], names, f"nonlinear.{v}") for v in states]
    A, B = factorize(f, states, inputs)
    used = sorted({str(sym) for M in (A, B) for e in M for sym in e.free_symbols},
                  key=lambda v: (list(states) + list(inputs)).index(v))
    if schedule_on is not None:
        used = list(schedule_on)
    params = [f"rho_{v}" for v in used]
    sub = {sp.Symbol(v): sp.Symbol(p) for v, p in zip(used, params)}
    missing = [v for v in used if v not in parameter_set]
    if missing:
        raise ModelError("<embedding>", "parameter_set", f"needs a box for the scheduled signal(s) {', '.join(missing)}")
    mat = lambda M: [[sp.sstr(M[i, j].subs(sub), full_prec=True) for j in range(M.shape[1])] for i in range(M.shape[0])]  # noqa: E731
    spec = {"name": name, "type": "state-space", "time": time, "states": list(states), "inputs": list(inputs),
            "parameters": params, "matrices": {"A": mat(A), "B": mat(B)},
            "scheduling": {p: v for v, p in zip(used, params)},
            "parameter_set": {p: list(parameter_set[v]) for v, p in zip(used, params)},
            "cost": cost, "nonlinear": dict(nonlinear)}
    if input_bounds:
        spec["input_bounds"] = input_bounds
    if discretization:
        spec["discretization"] = discretization
    if rate_set:
        spec["rate_set"] = {f"rho_{v}": list(b) for v, b in rate_set.items()}
    return spec
