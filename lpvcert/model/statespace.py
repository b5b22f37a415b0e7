"""State-space quasi-LPV models (Definition 2.18, (3.1)).

    x(k+1) = A(rho_k) x_k + B(rho_k) u_k,   rho_k = varrho(x_k, u_k) in P,   rho_{k+1} - rho_k in V

Continuous-time models  dx/dt = Ac(rho) x + Bc(rho) u  are discretized numerically, point by
point, by Euler or by the order-k Taylor series of the matrix exponential (Section 3.5.1).
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import sympy as sp

from .errors import ModelError, ResourceLimit, clip, echo
from ._names import ModelNames
from .expr import (MAX_MODEL_NODES, ExpressionError, MatrixFunction, check_total, parse_definitions,
                   parse_expression)

SS_KEYS = {"name", "type", "time", "states", "inputs", "outputs", "parameters", "definitions",
           "matrices", "scheduling", "parameter_set", "rate_set", "input_bounds", "state_bounds",
           "cost", "synthesis", "discretization", "nonlinear", "description", "simulation", "disturbance"}


def canonical_json(obj) -> str:
    """The canonical JSON text of a spec: sorted keys, no blanks, ASCII only (what is hashed).

    Parameters
    ----------
    obj : object
        JSON data.

    Returns
    -------
    str
        The canonical text.
    """
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def spec_sha256(spec: Mapping) -> str:
    """The SHA-256 of a model spec's canonical JSON: the model hash a certificate records.

    Parameters
    ----------
    spec : mapping
        The model spec (JSON data).

    Returns
    -------
    str
        64 hexadecimal digits.
    """
    return hashlib.sha256(canonical_json(spec).encode()).hexdigest()


# ------------------------------------------------------------------------------ small parsers
MAX_SPEC_DEPTH = 32          # nesting of tables/arrays in a model file
MAX_SPEC_ITEMS = 200_000     # values in a model file (tables, arrays and scalars)
MAX_NAMES = 1000             # entries of states / inputs / outputs / parameters
MAX_HORIZON = 10_000         # [synthesis] horizon, min_horizon


def clean_spec(spec, src):
    """A bounded JSON-data copy of a parsed model table.

    A private JSON-data copy of a model table, built iteratively: only tables with string
    keys, arrays, strings, numbers and booleans; anything else (a TOML date, a Python object) is
    refused naming its field.  Nesting and size are bounded (MAX_SPEC_DEPTH, MAX_SPEC_ITEMS).

    Parameters
    ----------
    spec : mapping
        The parsed model file.
    src : str
        The file name, for error messages.

    Returns
    -------
    dict
        The copy.

    Raises
    ------
    ModelError
        When the spec is not a table or holds a value of another type.
    ResourceLimit
        When the nesting or the number of items exceeds its limit.
    """
    if not isinstance(spec, dict):
        raise ModelError(src, None, "a model must be a table")
    root = {}
    stack = [(spec, root, "", 1)]
    count = 0
    while stack:
        obj, out, path, depth = stack.pop()
        if depth > MAX_SPEC_DEPTH:
            raise ResourceLimit(path or "<top>", f"tables/arrays nest {depth} deep, the limit is {MAX_SPEC_DEPTH} "
                                "(MAX_SPEC_DEPTH)", depth, MAX_SPEC_DEPTH, "MAX_SPEC_DEPTH").at(src)
        items = obj.items() if isinstance(obj, dict) else enumerate(obj)
        for k, v in items:
            count += 1
            if count > MAX_SPEC_ITEMS:
                raise ResourceLimit(path or "<top>", f"more than {MAX_SPEC_ITEMS} values (MAX_SPEC_ITEMS)",
                                    count, MAX_SPEC_ITEMS, "MAX_SPEC_ITEMS").at(src)
            if isinstance(obj, dict):
                if not isinstance(k, str):
                    raise ModelError(src, path or "<top>", f"key {echo(k, 30)} is not a string")
                sub = f"{path}.{k}" if path else k
            else:
                sub = f"{path}[{k + 1}]"
            if isinstance(v, dict):
                new = {}
                stack.append((v, new, sub, depth + 1))
            elif isinstance(v, (list, tuple)):
                new = [None] * len(v)
                stack.append((v, new, sub, depth + 1))
            elif v is None or isinstance(v, (str, bool, int, float)):
                new = v
            elif isinstance(v, np.generic) and isinstance(v.item(), (bool, int, float)):
                new = v.item()
            else:
                what = ("a TOML date/time" if type(v).__module__ == "datetime" else f"a {type(v).__name__}")
                raise ModelError(src, sub, f"{what} is not allowed here (write a string or a number)")
            if isinstance(obj, dict):
                out[k] = new
            else:
                out[k] = new
    return root


def _names(spec, key, src, required=True):
    v = spec.get(key)
    if v is None:
        if required:
            raise ModelError(src, key, "missing (a list of names)")
        return []
    if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
        raise ModelError(src, key, "must be a list of names (strings)")
    if len(v) > MAX_NAMES:
        raise ResourceLimit(key, f"{len(v)} names, the limit is {MAX_NAMES} (MAX_NAMES)", len(v), MAX_NAMES,
                            "MAX_NAMES").at(src)
    for s in v:
        if not s.isidentifier():
            raise ModelError(src, key, f"{echo(s)} is not a valid name")
    if len(set(v)) != len(v):
        raise ModelError(src, key, "names must be unique")
    return list(v)


def _text(spec, key, src, required=False):
    v = spec.get(key)
    if v is None:
        if required:
            raise ModelError(src, key, "missing (a string)")
        return None
    if not isinstance(v, str) or (required and not v):
        raise ModelError(src, key, f"must be a{' non-empty' if required else ''} string, got {echo(v, 30)}")
    if len(v) > 10_000:
        raise ModelError(src, key, f"is {len(v)} characters long, the limit is 10000")
    return v


def _number(e, src, where):
    """A finite real number from a TOML number or an expression string (no names)."""
    try:
        v = parse_expression(e, {}, where)
    except ExpressionError as exc:
        raise exc.at(src) from None
    if v.free_symbols:
        raise ModelError(src, where, f"{echo(e)} is not a number")
    try:
        out = float(v)
    except (TypeError, ValueError, OverflowError):
        raise ModelError(src, where, f"{echo(e)} is not a real number") from None
    if not math.isfinite(out):
        raise ModelError(src, where, f"{echo(e)} is not finite")
    return out


def _interval(v, src, where, allow_inf=False):
    if not isinstance(v, list) or len(v) != 2:
        raise ModelError(src, where, f"must be an interval [lower, upper], got {echo(v, 40)}")
    lo, hi = (_number(e, src, f"{where}[{i + 1}]") for i, e in enumerate(v))
    if not lo < hi:
        raise ModelError(src, where, f"lower bound {lo:.6g} must be below upper bound {hi:.6g}")
    return lo, hi


def _box(spec, key, names, src, required=True, fill=None, what="parameter"):
    tab = spec.get(key)
    if tab is None:
        if required:
            raise ModelError(src, key, f"missing (an interval for each {what})")
        tab = {}
    if not isinstance(tab, dict):
        raise ModelError(src, key, "must be a table of intervals")
    for k in tab:
        if k not in names:
            raise ModelError(src, f"{key}.{k}", f"'{k}' is not a declared {what} ({', '.join(names[:12])})")
    out = np.empty((len(names), 2))
    for i, n in enumerate(names):
        if n in tab:
            out[i] = _interval(tab[n], src, f"{key}.{n}")
        elif fill is not None:
            out[i] = fill
        else:
            raise ModelError(src, f"{key}.{n}", f"missing interval for {what} '{n}'")
    return out


def _numeric_matrix(v, src, where, shape=None, symmetric=False):
    if not isinstance(v, list) or not v or not all(isinstance(r, list) for r in v):
        raise ModelError(src, where, "must be a matrix (a list of rows of numbers)")
    if len({len(r) for r in v}) != 1:
        raise ModelError(src, where, "rows must have equal length")
    if shape is not None and (len(v), len(v[0])) != shape:
        raise ModelError(src, where, f"has shape {len(v)}x{len(v[0])}, expected {shape[0]}x{shape[1]}")
    M = np.array([[_number(e, src, f"{where}[{i + 1}][{j + 1}]") for j, e in enumerate(row)]
                  for i, row in enumerate(v)], dtype=float)
    if symmetric and not np.allclose(M, M.T, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(M).max())):
        raise ModelError(src, where, "must be symmetric")
    return M


def _symbolic_matrix(v, names, src, where, shape, memo=None):
    if not isinstance(v, list) or not v or not all(isinstance(r, list) for r in v):
        raise ModelError(src, where, "must be a matrix (a list of rows)")
    if len(v) != shape[0]:
        raise ModelError(src, where, f"has {len(v)} rows, expected {shape[0]}")
    rows = []
    for i, row in enumerate(v):
        if len(row) != shape[1]:
            raise ModelError(src, where, f"row {i + 1} has {len(row)} entries, expected {shape[1]}")
        try:
            rows.append([parse_expression(e, names, f"{where}[{i + 1}][{j + 1}]") for j, e in enumerate(row)])
        except ExpressionError as exc:
            raise exc.at(src) from None
    try:
        check_total([e for r in rows for e in r], where)
    except ExpressionError as exc:
        raise exc.at(src) from None
    return sp.Matrix(rows)


def _check_synthesis(synth, src):
    """Types of the [synthesis] defaults the tools read (unknown keys: scalars only)."""
    if not isinstance(synth, dict):
        raise ModelError(src, "synthesis", "must be a table")
    posint = lambda v: isinstance(v, int) and not isinstance(v, bool)  # noqa: E731
    for k, v in synth.items():
        f = f"synthesis.{k}"
        if k in ("method", "plant_parameter", "factorization"):
            if not isinstance(v, str) or not v or len(v) > 100:
                raise ModelError(src, f, f"must be a name (a string), got {echo(v, 40)}")
        elif k == "grid":
            vals = v if isinstance(v, list) else [v]
            if not vals or not all(posint(g) and 2 <= g <= 10_000 for g in vals):
                raise ModelError(src, f, f"must be an integer >= 2 (points per axis) or a list of them, got {echo(v, 40)}")
        elif k in ("horizon", "min_horizon"):
            if not posint(v) or not 1 <= v <= MAX_HORIZON:
                raise ModelError(src, f, f"must be an integer from 1 to {MAX_HORIZON}, got {echo(v, 40)}")
        elif k == "basis":
            ok = (isinstance(v, str) and v) or (isinstance(v, list) and v and all(isinstance(b, str) for b in v))
            if not ok:
                raise ModelError(src, f, f"must be 'constant', 'affine' or a list of expression strings, got {echo(v, 40)}")
        elif k == "objective":
            if isinstance(v, list):
                if len(v) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool)
                                          and math.isfinite(a) and a > 0 for a in v):
                    raise ModelError(src, f, f"must be two positive numbers [a1, a2] or 'pmax', got {echo(v, 40)}")
            elif not isinstance(v, str):
                raise ModelError(src, f, f"must be 'pmax', 'a1,a2' or [a1, a2], got {echo(v, 40)}")
        elif k == "pmax":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
                raise ModelError(src, f, f"must be a positive number, got {echo(v, 40)}")
        elif isinstance(v, dict) or (isinstance(v, list) and any(isinstance(a, (dict, list)) for a in v)):
            raise ModelError(src, f, "must be a number, a string or a list of them")
    return dict(synth)


def _check_model_total(exprs, src):
    try:
        check_total(exprs, "matrices/scheduling/nonlinear", MAX_MODEL_NODES, "MAX_MODEL_NODES")
    except ExpressionError as exc:
        raise exc.at(src) from None


def _contains_origin(box, names, src, key, what):
    """Admissible sets must contain the equilibrium they certify: lo < 0 < hi."""
    for i, n in enumerate(names):
        lo, hi = box[i]
        if not lo < 0 < hi:
            raise ModelError(src, f"{key}.{n}", f"[{lo:.6g}, {hi:.6g}] does not contain the equilibrium {what} 0 "
                             "strictly inside (the certificate is about the origin; shift the model so the "
                             "equilibrium is at 0)")


# ------------------------------------------------------------------------------ the model
@dataclass
class StateSpaceModel(ModelNames):
    """A state-space quasi-LPV model (3.1).

    A state-space quasi-LPV model; build it with :meth:`from_dict`, :func:`load_model` or
    :func:`ss_model`.  All numeric evaluations are vectorized over parameter points.

    Parameters
    ----------
    name : str
        The model's name.
    states, inputs, parameters, outputs : list of str
        The names of the states, inputs, scheduling parameters and outputs.
    time : str
        ``"discrete"`` or ``"continuous"``.
    A_expr, B_expr : sympy.Matrix
        A(rho), B(rho) as written (continuous time: Ac(rho), Bc(rho)).
    C_expr : sympy.Matrix or None
        The output matrix C(rho), when the model has outputs.
    scheduling : list of sympy.Expr
        varrho_i(x, u), one per parameter.
    parameter_set : numpy.ndarray
        The box P, (n_rho, 2) rows [lo, hi].
    rate_set, input_bounds, state_bounds : numpy.ndarray
        (n_rho, 2), (m, 2), (n, 2); +-inf where unbounded.
    Q, R : numpy.ndarray
        The stage-cost weights.
    P_cost : numpy.ndarray or None
        The terminal weight of the uncertified runtime, when given.
    Ts : float or None
        The sampling time.
    discretization : dict
        ``method`` and ``order`` of a continuous-time model (Section 3.5.1).
    nonlinear : list of sympy.Expr or None
        The ``[nonlinear]`` plant: next state (discrete) or dx/dt (continuous).
    synthesis_defaults : dict
        The ``[synthesis]`` table.
    spec : dict
        The canonical spec (JSON data) the model was built from.
    source : str, optional
        The file name, for error messages.
    """

    name: str
    states: list
    inputs: list
    parameters: list
    outputs: list
    time: str                       # "discrete" | "continuous"
    A_expr: sp.Matrix               # A(rho) (continuous: Ac(rho))
    B_expr: sp.Matrix
    C_expr: sp.Matrix | None
    scheduling: list                # varrho_i(x, u), sympy
    parameter_set: np.ndarray       # (n_rho, 2)
    rate_set: np.ndarray            # (n_rho, 2), +-inf where unbounded
    input_bounds: np.ndarray        # (m, 2), +-inf where unbounded
    state_bounds: np.ndarray        # (n, 2), +-inf where unbounded
    Q: np.ndarray
    R: np.ndarray
    P_cost: np.ndarray | None
    Ts: float | None
    discretization: dict
    nonlinear: list | None          # next state (discrete) or dx/dt (continuous), sympy in x, u
    synthesis_defaults: dict
    spec: dict
    source: str = "<dict>"
    _cache: dict = field(default_factory=dict, repr=False)

    type = "state-space"
    disturbance = None              # [disturbance] (lpvcert.model.disturbance.DisturbanceModel) or None

    # ---- sizes and symbols
    @property
    def n(self):
        """The number of states."""
        return len(self.states)

    # ---- construction
    @classmethod
    def from_dict(cls, spec: Mapping[str, Any], source: str = "<dict>") -> "StateSpaceModel":
        """Build a model from a spec (the data of a model file, already parsed).

        Parameters
        ----------
        spec : mapping
            The tables and keys of docs/model-file.md.
        source : str
            Where the spec came from, named in error messages.

        Returns
        -------
        StateSpaceModel

        Raises
        ------
        ModelError
            When a table or key is missing, malformed or out of its limits.
        """
        src = source
        spec = clean_spec(spec, src)  # a private, JSON-clean copy (dates etc. refused by field)
        unknown = set(spec) - SS_KEYS
        if unknown:
            raise ModelError(src, clip(sorted(unknown)[0], 40), "unknown field")
        name = _text(spec, "name", src, required=True)
        _text(spec, "description", src)
        if spec.get("type", "state-space") != "state-space":
            raise ModelError(src, "type", f"{echo(spec.get('type'), 40)} is not 'state-space'")
        time = spec.get("time", "discrete")
        if time not in ("discrete", "continuous"):
            raise ModelError(src, "time", f"{echo(time, 40)} must be 'discrete' or 'continuous'")
        states = _names(spec, "states", src)
        inputs = _names(spec, "inputs", src)
        params = _names(spec, "parameters", src)
        outputs = _names(spec, "outputs", src, required=False)
        allnames = states + inputs + params + outputs
        if len(set(allnames)) != len(allnames):
            raise ModelError(src, "states/inputs/parameters", "a name is declared twice")
        n, m = len(states), len(inputs)
        if n == 0 or m == 0:
            raise ModelError(src, "states" if n == 0 else "inputs", "must not be empty")

        rho_syms = {p: sp.Symbol(p) for p in params}
        defs_tab = spec.get("definitions", {})
        if not isinstance(defs_tab, dict):
            raise ModelError(src, "definitions", "must be a table of expressions")
        try:
            defs = parse_definitions(defs_tab, rho_syms, "definitions")
        except ExpressionError as exc:
            raise exc.at(src) from None
        names = {**rho_syms, **defs}

        mats = spec.get("matrices")
        if not isinstance(mats, dict):
            raise ModelError(src, "matrices", "missing (a table with A and B)")
        for k in mats:
            if k not in ("A", "B", "C"):
                raise ModelError(src, f"matrices.{k}", "unknown matrix (state-space models take A, B, C)")
        for k in ("A", "B"):
            if k not in mats:
                raise ModelError(src, f"matrices.{k}", "missing")
        A = _symbolic_matrix(mats["A"], names, src, "matrices.A", (n, n))
        B = _symbolic_matrix(mats["B"], names, src, "matrices.B", (n, m))
        C = None
        if "C" in mats:
            rows = mats["C"]
            ny = len(outputs) if outputs else (len(rows) if isinstance(rows, list) else 0)
            C = _symbolic_matrix(rows, names, src, "matrices.C", (ny, n))

        # scheduling map varrho(x, u)
        xu = {s: sp.Symbol(s) for s in states + inputs}
        sched_tab = spec.get("scheduling")
        if params and not isinstance(sched_tab, dict):
            raise ModelError(src, "scheduling", "missing (an expression in states/inputs for each parameter)")
        sched = []
        for p in params:
            if p not in sched_tab:
                raise ModelError(src, f"scheduling.{p}", f"missing: how is '{p}' computed from states and inputs?")
            try:
                sched.append(parse_expression(sched_tab[p], xu, f"scheduling.{p}"))
            except ExpressionError as exc:
                raise exc.at(src) from None
        for k in (sched_tab or {}):
            if k not in params:
                raise ModelError(src, f"scheduling.{k}", f"'{k}' is not a declared parameter")

        pset = _box(spec, "parameter_set", params, src)
        rset = _box(spec, "rate_set", params, src, required=False, fill=(-np.inf, np.inf))
        for i, p in enumerate(params):
            if np.isfinite(rset[i]).all() and not (rset[i, 0] <= 0 <= rset[i, 1]):
                raise ModelError(src, f"rate_set.{p}", "must contain 0")
        ubox = _box(spec, "input_bounds", inputs, src, required=False, fill=(-np.inf, np.inf), what="input")
        xbox = _box(spec, "state_bounds", states, src, required=False, fill=(-np.inf, np.inf), what="state")
        # the admissible sets must contain the equilibrium (the origin) they certify
        _contains_origin(ubox, inputs, src, "input_bounds", "input")
        _contains_origin(xbox, states, src, "state_bounds", "state")

        cost = spec.get("cost")
        if not isinstance(cost, dict):
            raise ModelError(src, "cost", "missing (a table with Q and R)")
        for k in cost:
            if k not in ("Q", "R", "P"):
                raise ModelError(src, f"cost.{k}", "unknown weight (Q, R, P)")
        for k in ("Q", "R"):
            if k not in cost:
                raise ModelError(src, f"cost.{k}", "missing")
        Q = _numeric_matrix(cost["Q"], src, "cost.Q", (n, n), symmetric=True)
        R = _numeric_matrix(cost["R"], src, "cost.R", (m, m), symmetric=True)
        if np.linalg.eigvalsh(Q).min() < -1e-10 * max(1.0, np.abs(Q).max()):
            raise ModelError(src, "cost.Q", f"must be positive semidefinite (smallest eigenvalue {np.linalg.eigvalsh(Q).min():.3g})")
        if np.linalg.eigvalsh(R).min() <= 0:
            raise ModelError(src, "cost.R", "must be positive definite")
        Pc = None
        if "P" in cost:
            Pc = _numeric_matrix(cost["P"], src, "cost.P", (n, n), symmetric=True)
            if np.linalg.eigvalsh(Pc).min() < -1e-10 * max(1.0, np.abs(Pc).max()):
                raise ModelError(src, "cost.P", "must be positive semidefinite")

        Ts, disc = None, {}
        if time == "continuous":
            method, order, Ts = parse_discretization(spec, src, default="taylor")
            disc = {"method": method, "order": order, "Ts": Ts}
        elif "discretization" in spec:
            raise ModelError(src, "discretization", "only continuous-time models are discretized")
        else:
            sim = spec.get("simulation", {})
            if not isinstance(sim, dict):
                raise ModelError(src, "simulation", "must be a table (Ts = sampling time)")
            Ts = sim.get("Ts", 1.0)
            if isinstance(Ts, bool) or not isinstance(Ts, (int, float)) or not (Ts > 0 and math.isfinite(Ts)):
                raise ModelError(src, "simulation.Ts", f"must be a positive number (seconds), got {echo(Ts, 30)}")
            Ts = float(Ts)

        nonlinear = None
        if "nonlinear" in spec:
            nl = spec["nonlinear"]
            if not isinstance(nl, dict):
                raise ModelError(src, "nonlinear", "must be a table: one expression per state")
            nl = dict(nl)
            ndefs_tab = nl.pop("definitions", {})
            if not isinstance(ndefs_tab, dict):
                raise ModelError(src, "nonlinear.definitions", "must be a table of expressions")
            try:
                ndefs = parse_definitions(ndefs_tab, xu, "nonlinear.definitions")
            except ExpressionError as exc:
                raise exc.at(src) from None
            nnames = {**xu, **ndefs}
            for k in nl:
                if k not in states:
                    raise ModelError(src, f"nonlinear.{k}", f"'{k}' is not a state")
            nonlinear = []
            for s in states:
                if s not in nl:
                    raise ModelError(src, f"nonlinear.{s}", "missing (one equation per state)")
                try:
                    nonlinear.append(parse_expression(nl[s], nnames, f"nonlinear.{s}"))
                except ExpressionError as exc:
                    raise exc.at(src) from None

        synth = _check_synthesis(spec.get("synthesis", {}), src)

        model = cls(name=name, states=states, inputs=inputs, parameters=params, outputs=outputs,
                    time=time, A_expr=A, B_expr=B, C_expr=C, scheduling=sched, parameter_set=pset,
                    rate_set=rset, input_bounds=ubox, state_bounds=xbox, Q=Q, R=R, P_cost=Pc, Ts=Ts,
                    discretization=disc, nonlinear=nonlinear, synthesis_defaults=dict(synth),
                    spec=spec, source=source)
        _check_model_total(list(A) + list(B) + (list(C) if C is not None else []) + sched + (nonlinear or []), src)
        model._check_numeric(src)
        model._check_equilibrium(src)
        if "disturbance" in spec:                 # (3.23), lpvcert.model.disturbance
            from .disturbance import parse_disturbance
            model.disturbance = parse_disturbance(spec["disturbance"], model, names, src)
        return model

    def _check_equilibrium(self, src):
        """The scheduling at the origin, varrho(0, 0), must lie in the parameter set P."""
        if not self.n_rho:
            return
        with np.errstate(all="ignore"):
            rho0 = self.schedule(np.zeros(self.n), np.zeros(self.m))
        for i, p in enumerate(self.parameters):
            lo, hi = self.parameter_set[i]
            tol = 1e-12 * max(1.0, abs(lo), abs(hi))
            if not (np.isfinite(rho0[i]) and lo - tol <= rho0[i] <= hi + tol):
                raise ModelError(src, f"parameter_set.{p}", f"[{lo:.6g}, {hi:.6g}] does not contain the scheduling "
                                 f"at the equilibrium, varrho(0, 0) = {rho0[i]:.6g} (scheduling.{p} at x = 0, u = 0)")

    def _check_numeric(self, src):
        """Evaluate the matrices on the parameter box corners and centre: every entry finite."""
        box = self.parameter_set
        pts = np.array(np.meshgrid(*[np.linspace(lo, hi, 3) for lo, hi in box])).reshape(len(box), -1).T \
            if self.n_rho else np.zeros((1, 0))
        for nm, f in (("A", self._fA), ("B", self._fB)):
            with np.errstate(all="ignore"):
                try:
                    val = f(pts)
                except Exception as exc:  # a lambdified expression that cannot be evaluated
                    raise ModelError(src, f"matrices.{nm}", f"cannot be evaluated numerically: {exc}") from None
            if not np.all(np.isfinite(val)):
                raise ModelError(src, f"matrices.{nm}", "is not finite somewhere on the parameter box "
                                 "(division by zero? use sinc(x) for sin(x)/x)")

    # ---- compiled numeric maps
    def _compiled(self, key, builder):
        if key not in self._cache:
            self._cache[key] = builder()
        return self._cache[key]

    @property
    def _fA(self):
        return self._compiled("A", lambda: MatrixFunction(self.A_expr, self.rho_symbols))

    @property
    def _fB(self):
        return self._compiled("B", lambda: MatrixFunction(self.B_expr, self.rho_symbols))

    def Ac(self, rho):
        """Continuous-time A_c(rho) (the matrix written in the model), vectorized.

        Parameters
        ----------
        rho : array-like
            A parameter point (n_rho,) or K points (K, n_rho).

        Returns
        -------
        numpy.ndarray
            (n, n) at one point, (K, n, n) at K points.
        """
        return self._fA(rho)

    def Bc(self, rho):
        """B(rho) as written in the model file (continuous time: before discretization).

        Parameters
        ----------
        rho : array-like
            A parameter point (n_rho,) or K points (K, n_rho).

        Returns
        -------
        numpy.ndarray
            (n, m) at one point, (K, n, m) at K points.
        """
        return self._fB(rho)

    def AB(self, rho):
        """Discrete-time (A(rho), B(rho)); rho of shape (K, n_rho) gives (K, n, n), (K, n, m).

        Parameters
        ----------
        rho : array-like
            A parameter point (n_rho,) or K points (K, n_rho).

        Returns
        -------
        tuple of numpy.ndarray
            A(rho) (K, n, n) and B(rho) (K, n, m); (n, n) and (n, m) for a 1-D rho.

        Examples
        --------
        >>> from lpvcert.model import load_model
        >>> m = load_model("examples/example_3_2.toml")
        >>> A, B = m.AB([[0.0, 0.0], [0.1, -0.1]])
        >>> A.shape, B.shape
        ((2, 2, 2), (2, 2, 1))
        """
        rho = np.asarray(rho, dtype=float)
        A, B = self._fA(rho), self._fB(rho)
        if self.time == "discrete":
            return A, B
        return discretize(A, B, self.Ts, self.discretization["method"], self.discretization["order"])

    def A(self, rho):
        """The discrete-time A(rho) (see :meth:`AB`).

        Parameters
        ----------
        rho : array-like
            A parameter point (n_rho,) or K points (K, n_rho).

        Returns
        -------
        numpy.ndarray
            (n, n) or (K, n, n).
        """
        return self.AB(rho)[0]

    def B(self, rho):
        """The discrete-time B(rho) (see :meth:`AB`).

        Parameters
        ----------
        rho : array-like
            A parameter point (n_rho,) or K points (K, n_rho).

        Returns
        -------
        numpy.ndarray
            (n, m) or (K, n, m).
        """
        return self.AB(rho)[1]

    def C(self, rho=None):
        """The output matrix C(rho) of the model's ``[outputs]``, or None when it has none.

        Parameters
        ----------
        rho : array-like, optional
            A parameter point (default: rho = 0).

        Returns
        -------
        numpy.ndarray or None
            (p, n) (or (K, p, n)); None when the model has no outputs.
        """
        if self.C_expr is None:
            return None
        f = self._compiled("C", lambda: MatrixFunction(self.C_expr, self.rho_symbols))
        return f(np.zeros(self.n_rho) if rho is None else rho)

    def schedule(self, x, u=None):
        """rho = varrho(x, u); x (K, n) or (n,), u (K, m) or (m,).

        Parameters
        ----------
        x : array-like
            A state (n,) or K states (K, n).
        u : array-like
            An input (m,) or K inputs (K, m).
            Optional when the scheduling does not depend on the inputs.

        Returns
        -------
        numpy.ndarray
            rho, (n_rho,) for one state, (K, n_rho) for K states.
        """
        f = self._compiled("sched", lambda: MatrixFunction(sp.Matrix(self.scheduling), self.x_symbols + self.u_symbols)
                           if self.scheduling else None)
        x = np.asarray(x, dtype=float)
        single = x.ndim == 1
        x2 = np.atleast_2d(x)
        u2 = np.zeros((x2.shape[0], self.m)) if u is None else np.broadcast_to(np.atleast_2d(u), (x2.shape[0], self.m))
        if not self.scheduling:
            out = np.zeros((x2.shape[0], 0))
        else:
            out = f(np.hstack([x2, u2]))[..., 0]
        return out[0] if single else out

    def qlpv_rhs(self, x, u):
        """A(rho) x + B(rho) u with rho = varrho(x, u) (continuous: Ac x + Bc u).

        Parameters
        ----------
        x : array-like
            A state (n,) or K states (K, n).
        u : array-like
            An input (m,) or K inputs (K, m).

        Returns
        -------
        numpy.ndarray
            The next state (discrete) or dx/dt (continuous), shaped like ``x``.
        """
        x2, u2 = np.atleast_2d(x), np.atleast_2d(u)
        rho = self.schedule(x2, u2)
        A, B = (self._fA(rho), self._fB(rho)) if self.time == "continuous" else self.AB(rho)
        out = np.einsum("kij,kj->ki", A, x2) + np.einsum("kij,kj->ki", B, u2)
        return out[0] if np.ndim(x) == 1 else out

    def nonlinear_rhs(self, x, u):
        """The [nonlinear] equations: next state (discrete) or dx/dt (continuous).

        Parameters
        ----------
        x : array-like
            A state (n,) or K states (K, n).
        u : array-like
            An input (m,) or K inputs (K, m).

        Returns
        -------
        numpy.ndarray
            Shaped like ``x``.

        Raises
        ------
        ModelError
            When the model has no ``[nonlinear]`` table.
        """
        if self.nonlinear is None:
            raise ModelError(self.source, "nonlinear", "the model has no [nonlinear] section")
        f = self._compiled("nl", lambda: MatrixFunction(sp.Matrix(self.nonlinear), self.x_symbols + self.u_symbols))
        x2, u2 = np.atleast_2d(x), np.atleast_2d(u)
        out = f(np.hstack([x2, np.broadcast_to(u2, (x2.shape[0], self.m))]))[..., 0]
        return out[0] if np.ndim(x) == 1 else out

    def plant_step(self, x, u, substeps=10, use_nonlinear=None):
        """One sample of the plant.

        One sample of the plant: the [nonlinear] equations if present (else the qLPV model
        with its scheduling); continuous-time plants are integrated by RK4 sub-steps.

        Parameters
        ----------
        x : array-like
            A state (n,) or K states (K, n).
        u : array-like
            An input (m,) or K inputs (K, m).
        substeps : int, optional
            RK4 sub-steps per sample (continuous-time plants).
        use_nonlinear : bool, optional
            Force (True) or skip (False) the ``[nonlinear]`` equations; default: use them when present.

        Returns
        -------
        numpy.ndarray
            The state one sample later, shaped like ``x``.
        """
        use_nl = (self.nonlinear is not None) if use_nonlinear is None else use_nonlinear
        rhs = self.nonlinear_rhs if use_nl else self.qlpv_rhs
        if self.time == "discrete":
            return rhs(x, u)
        h = self.Ts / substeps
        x = np.asarray(x, dtype=float)
        for _ in range(substeps):
            k1 = rhs(x, u)
            k2 = rhs(x + 0.5 * h * k1, u)
            k3 = rhs(x + 0.5 * h * k2, u)
            k4 = rhs(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    # ---- derived bounds
    def scheduled_state_bounds(self):
        """The state bounds xbar_j of (3.8) implied by the parameter set.

        xbar_j of (3.8) for each state that some parameter is an affine function of:
        returns {state index: symmetric bound}; also includes finite [state_bounds].

        Returns
        -------
        dict of int to float
            state index -> xbar_j.
        """
        out = {}
        for i, e in enumerate(self.scheduling):
            free = e.free_symbols
            if len(free) != 1:
                continue
            (s,) = free
            if s.name not in self.states:
                continue
            d = sp.diff(e, s)
            if d.free_symbols or d == 0:
                continue  # not affine: (3.8) needs the inverse map; give [state_bounds] instead
            c0 = float(e.subs(s, 0))
            d = float(d)
            lo, hi = sorted(((self.parameter_set[i, 0] - c0) / d, (self.parameter_set[i, 1] - c0) / d))
            j = self.states.index(s.name)
            b = min(abs(lo), abs(hi)) if lo < 0 < hi else 0.0
            out[j] = float(min(out.get(j, np.inf), b))
        for j, (lo, hi) in enumerate(self.state_bounds):
            if np.isfinite(lo) or np.isfinite(hi):
                b = min(abs(lo), abs(hi)) if lo < 0 < hi else 0.0
                out[j] = float(min(out.get(j, np.inf), b))
        return out

    def symmetric_input_bounds(self):
        """u_max per input (Remark 3.6: the smaller of the two bounds), inf where unbounded.

        Returns
        -------
        numpy.ndarray
            u_max, (m,).
        """
        lo, hi = self.input_bounds[:, 0], self.input_bounds[:, 1]
        return np.minimum(np.abs(lo), np.abs(hi))

    def state_sampling_box(self):
        """A box of states for sampling: scheduled/state bounds where known, else [-1, 1].

        Returns
        -------
        numpy.ndarray
            (n, 2), rows [lo, hi].
        """
        box = np.tile([-1.0, 1.0], (self.n, 1))
        for j, b in self.scheduled_state_bounds().items():
            box[j] = (-b, b)
        return box

    # ---- embedding check
    def check_embedding(self, samples=2000, seed=0, box=None):
        """Compare the [nonlinear] equations with the qLPV form at random states and inputs.

        Returns {'max_abs_error', 'max_rel_error', 'worst_x', 'worst_u', 'samples'}.

        Parameters
        ----------
        samples : int, optional
            How many random (x, u) to compare.
        seed : int, optional
            The seed of the samples.
        box : array-like, optional
            (n, 2) bounds of the sampled states (default: the state box implied by the parameter set
            and ``[state_bounds]``).

        Returns
        -------
        dict
            ``max_abs_error``, ``max_rel_error``, ``worst_x``, ``worst_u``, ``samples``.

        Raises
        ------
        ModelError
            When the model has no ``[nonlinear]`` table.
        """
        if self.nonlinear is None:
            raise ModelError(self.source, "nonlinear", "the model has no [nonlinear] section to check against")
        rng = np.random.default_rng(seed)
        box = self.state_sampling_box() if box is None else np.asarray(box, float)
        x = rng.uniform(box[:, 0], box[:, 1], size=(samples, self.n))
        ub = np.where(np.isfinite(self.input_bounds), self.input_bounds, np.array([-1.0, 1.0]))
        u = rng.uniform(ub[:, 0], ub[:, 1], size=(samples, self.m))
        f_nl = self.nonlinear_rhs(x, u)
        f_lpv = self.qlpv_rhs(x, u)
        err = np.abs(f_nl - f_lpv).max(axis=1)
        scale = np.maximum(np.abs(f_nl).max(axis=1), 1e-12)
        k = int(np.argmax(err))
        return {"samples": samples, "max_abs_error": float(err.max()),
                "max_rel_error": float((err / scale).max()),
                "worst_x": x[k].tolist(), "worst_u": u[k].tolist()}

    # ---------------------------------------------------------------- python-control interop
    def frozen(self, rho):
        """The frozen model at one parameter value as a ``control.StateSpace``.

        The frozen (LTI) model at one parameter value as a ``control.StateSpace``: the
        discrete-time A(rho), B(rho) the synthesis and the runtime use (continuous-time models
        discretized as in Section 3.5.1), C(rho) (identity when the model has no outputs),
        D = 0, dt = Ts (True when the model has no sampling time).

        Parameters
        ----------
        rho : array-like
            One parameter point (n_rho,).

        Returns
        -------
        control.StateSpace
            The frozen discrete-time model.
        """
        import control
        rho = np.asarray(rho, float).reshape(self.n_rho)
        A, B = self.AB(rho[None, :])
        C = self.C(rho) if self.C_expr is not None else np.eye(self.n)
        C = np.asarray(C, float).reshape(-1, self.n)
        return control.ss(A[0], B[0], C, np.zeros((C.shape[0], self.m)), self.Ts if self.Ts else True)

    def frozen_closed_loop(self, rho, F):
        """The terminal loop Phi = A + B F at one parameter value as a ``control.StateSpace``.

        x+ = (A(rho) + B(rho) F) x + B(rho) v at one rho, as a ``control.StateSpace`` with
        the state as output: the terminal controller's loop Phi = A + B F of Theorem 3.1.

        Parameters
        ----------
        rho : array-like
            One parameter point (n_rho,).
        F : array-like
            A state feedback (m, n), e.g. a certificate's F(rho).

        Returns
        -------
        control.StateSpace
            The closed loop with input v and output x.
        """
        import control
        rho = np.asarray(rho, float).reshape(self.n_rho)
        A, B = self.AB(rho[None, :])
        F = np.asarray(F, float).reshape(self.m, self.n)
        return control.ss(A[0] + B[0] @ F, B[0], np.eye(self.n), np.zeros((self.n, self.m)),
                          self.Ts if self.Ts else True)

    def summary(self):
        """One line for people: name, kind, time, sizes and parameters.

        Returns
        -------
        str
            The line.
        """
        return (f"{self.name}: state-space qLPV, {self.time}-time, n={self.n}, m={self.m}, "
                f"n_rho={self.n_rho} ({', '.join(self.parameters)})")


def parse_discretization(spec, src, default):
    """Read the ``[discretization]`` table of a continuous-time model.

    (method, order, Ts) of a continuous-time model's [discretization] table (Section 3.5.1:
    Euler = order 1, Taylor of order 1..12), every field checked; ``default`` method when absent.

    Parameters
    ----------
    spec : mapping
        The model spec.
    src : str
        The file name, for error messages.
    default : str
        The method used when the table names none.

    Returns
    -------
    tuple of (str, int, float)
        The method (``"euler"`` or ``"taylor"``), its order and the sampling time Ts.

    Raises
    ------
    ModelError
        When the table is missing or a field is invalid.
    """
    disc = spec.get("discretization")
    if not isinstance(disc, dict):
        raise ModelError(src, "discretization", "continuous-time models need [discretization] with method and Ts")
    for k in disc:
        if k not in ("method", "order", "Ts"):
            raise ModelError(src, f"discretization.{k}", "unknown field (method, order, Ts)")
    method = disc.get("method", default)
    if method not in ("euler", "taylor"):
        raise ModelError(src, "discretization.method", f"{echo(method, 30)} must be 'euler' or 'taylor'")
    order = disc.get("order", 4 if method == "taylor" else 1)
    if not isinstance(order, int) or isinstance(order, bool) or not 1 <= order <= 12:
        raise ModelError(src, "discretization.order", "must be an integer from 1 to 12")
    if method == "euler" and order != 1:
        raise ModelError(src, "discretization.order", "Euler discretization has order 1")
    Ts = disc.get("Ts")
    if isinstance(Ts, bool) or not isinstance(Ts, (int, float)) or not (Ts > 0 and math.isfinite(Ts)):
        raise ModelError(src, "discretization.Ts", f"must be a positive number (seconds), got {echo(Ts, 30)}")
    return method, order, float(Ts)


def discretize(Ac, Bc, Ts, method="taylor", order=4):
    """Discretize (Ac, Bc) by the Taylor series of order k (Section 3.5.1).

    A = sum_{i<=k} (Ts Ac)^i / i!,  B = sum_{1<=i<=k} Ts^i Ac^{i-1} Bc / i!  (Section 3.5.1);
    Euler is order 1.  Works on stacks (K, n, n).

    Parameters
    ----------
    Ac, Bc : numpy.ndarray
        The continuous-time matrices, (n, n) and (n, m) or stacks (K, n, n) and (K, n, m).
    Ts : float
        The sampling time.
    method : str, optional
        ``"taylor"`` or ``"euler"``.
    order : int, optional
        The order k of the Taylor series (Euler: 1).

    Returns
    -------
    tuple of numpy.ndarray
        The discrete-time A and B, shaped like ``Ac`` and ``Bc``.
    """
    if method == "euler":
        order = 1
    n = Ac.shape[-1]
    eye = np.broadcast_to(np.eye(n), Ac.shape)
    A = eye.copy()
    B = np.zeros_like(Bc)
    term = eye.copy()                  # (Ts Ac)^(i-1) / (i-1)!
    for i in range(1, order + 1):
        B = B + Ts / i * term @ Bc     # Ts^i Ac^{i-1} Bc / i!
        term = Ts / i * term @ Ac      # (Ts Ac)^i / i!
        A = A + term
    return A, B
