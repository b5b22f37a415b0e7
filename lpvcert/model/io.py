"""Input-output quasi-LPV models (Definition 2.20, (5.1)) and their latent state (5.14).

The recursion, with A0 on the left as in DESIGN.md,

    A0(rho_k) y(k) = sum_{i=1..ndy} A_i(rho_k) y(k-i) + sum_{j=1..ndu} B_j(rho_k) u(k-j),

    rho_k = varrho(y(k-1), ..., y(k-ndy), u(k-1), ..., u(k-ndu)).

Scheduling convention.  The parameter of the recursion for y(k) is a function of the past
values only, i.e. of the latent state (5.14)

    x(k) = [y(k-1); ...; y(k-ndy); u(k-1); ...; u(k-ndu)]   (n = l*ndy + m*ndu),

so that x(k+1) = A_hat(rho(x(k))) x(k) + B_hat u(k) is an ordinary state-space qLPV model.
In ``[scheduling]`` the past value of a signal is written ``<name>_<lag>``: ``theta1_1`` is
theta1(k-1) and ``tau2_1`` is tau2(k-1) in the recursion for y(k).  For (5.22), where the
matrices of the equation for theta(k+1) are evaluated at theta(k), this is ``rho1 =
"theta1_1"``.  The same names are the latent state's names (``model.states``).

Normalization (Section 5.4, in the sign convention of (5.1)): A_tilde_i = A0^-1 A_i and
B_tilde_j = A0^-1 B_j, because A_i, B_j are already on the right-hand side here (a model written
with all terms on the left, as (5.22), enters the file with A_i negated).  A0 is kept for the
prediction (5.10): it sits on the block diagonal of A_f.

Optional ``[nonlinear]`` plant (for simulation), a state-space plant of its own:

    [nonlinear]
    time = "continuous"        # dz/dt = f(z, u), RK4 with `substeps` per sample; or "discrete"
    states = ["q1", "q2", "w1", "w2"]
    substeps = 10
    [nonlinear.definitions]    # names in plant states and model inputs (and Ts)
    [nonlinear.equations]      # one expression per plant state
    [nonlinear.outputs]        # one expression per model output, in plant states
    [nonlinear.at_rest]        # plant state at rest, one expression per plant state in the
                               # model outputs (default: a state named like an output takes
                               # that output, any other state 0)
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import sympy as sp

from . import register_model_type
from ._names import ModelNames
from .errors import ModelError, ResourceLimit, clip, echo
from .expr import ExpressionError, MatrixFunction, check_total, parse_definitions, parse_expression
from .statespace import (_box, _check_model_total, _check_synthesis, _contains_origin, _names, _numeric_matrix, _symbolic_matrix, _text,
                         canonical_json, clean_spec, spec_sha256)

IO_KEYS = {"name", "type", "time", "outputs", "inputs", "parameters", "definitions", "matrices",
           "scheduling", "parameter_set", "rate_set", "input_bounds", "reference_set", "cost",
           "synthesis", "nonlinear", "description", "simulation"}
NL_KEYS = {"time", "states", "substeps", "definitions", "equations", "outputs", "at_rest"}
_MATRIX_NAME = re.compile(r"^([AB])(\d+)$")
MAX_REFERENCE_POINTS = 729     # references checked for an admissible steady state (vertices + grid)
MAX_LAGS = 64                  # largest lag index of A_i / B_j


def _vec(v):
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"


# ------------------------------------------------------------------------------ small helpers
def lag_name(signal, lag):
    """The name of signal(k - lag) in scheduling expressions and latent-state names."""
    return f"{signal}_{lag}"


def _matrix_keys(mats, src):
    """Split [matrices] into A0, A1..A_ndy, B1..B_ndu; consecutive indices, no B0."""
    idx = {"A": [], "B": []}
    for k in mats:
        mt = _MATRIX_NAME.match(k)
        if not mt:
            raise ModelError(src, f"matrices.{clip(k, 20)}", "unknown matrix (input-output models take A0, A1, A2, ..., B1, B2, ...)")
        if len(mt.group(2)) > 3 or int(mt.group(2)) > MAX_LAGS:
            raise ResourceLimit(f"matrices.{clip(k, 20)}", f"lag index above the limit {MAX_LAGS} (MAX_LAGS)",
                                mt.group(2)[:20], MAX_LAGS, "MAX_LAGS").at(src)
        letter, i = mt.group(1), int(mt.group(2))
        if str(i) != mt.group(2):
            raise ModelError(src, f"matrices.{k}", "write the index without leading zeros")
        if letter == "B" and i == 0:
            raise ModelError(src, "matrices.B0", "no direct feedthrough: the inputs enter as u(k-1), u(k-2), ... (B1, B2, ...)")
        if letter == "A" and i == 0:
            continue
        idx[letter].append(i)
    for letter, what in (("A", "past outputs"), ("B", "past inputs")):
        if not idx[letter]:
            raise ModelError(src, f"matrices.{letter}1", f"missing (at least one matrix on the {what})")
        top = max(idx[letter])
        missing = sorted(set(range(1, top + 1)) - set(idx[letter]))
        if missing:
            raise ModelError(src, f"matrices.{letter}{missing[0]}",
                             f"missing: {letter}1..{letter}{top} must all be given (write zeros for a lag without effect)")
    return max(idx["A"]), max(idx["B"])


def _expr_table(tab, keys, names, src, where, what):
    """One expression per key of ``keys`` from a table; unknown keys and parse errors named."""
    if not isinstance(tab, dict):
        raise ModelError(src, where, f"must be a table: one expression per {what}")
    for k in tab:
        if k not in keys:
            raise ModelError(src, f"{where}.{k}", f"'{k}' is not a {what} ({', '.join(keys)})")
    out = []
    for k in keys:
        if k not in tab:
            raise ModelError(src, f"{where}.{k}", f"missing (one expression per {what})")
        try:
            out.append(parse_expression(tab[k], names, f"{where}.{k}"))
        except ExpressionError as exc:
            raise exc.at(src) from None
    try:
        check_total(out, where)
    except ExpressionError as exc:
        raise exc.at(src) from None
    return out


def _psd(M, src, where, strict=False):
    ev = np.linalg.eigvalsh(M).min()
    if (strict and ev <= 0) or ev < -1e-10 * max(1.0, np.abs(M).max()):
        raise ModelError(src, where, f"must be positive {'definite' if strict else 'semidefinite'} "
                         f"(smallest eigenvalue {ev:.3g})")


# ------------------------------------------------------------------------------ the plant
@dataclass
class IOPlant:
    """The ``[nonlinear]`` plant of an input-output model, with its own state z.

    The [nonlinear] plant of an IO model: its own state z, z+ = f(z, u) or dz/dt = f(z, u),
    outputs y = h(z), and the state at rest for a given output.

    Parameters
    ----------
    time : str
        ``"discrete"`` or ``"continuous"``.
    states : list of str
        The names of the plant's state z.
    substeps : int
        RK4 sub-steps per sample (continuous time).
    f : MatrixFunction
        (z, u) -> the next z, or dz/dt.
    h : MatrixFunction
        z -> y.
    rest : MatrixFunction
        y -> the plant state at rest with that output.
    m : int
        The number of inputs.
    """

    time: str
    states: list
    substeps: int
    f: MatrixFunction          # (z, u) -> next z or dz/dt
    h: MatrixFunction          # z -> y
    rest: MatrixFunction       # y -> z at rest
    m: int

    @property
    def nz(self):
        """The dimension of the plant state z.
        """
        return len(self.states)

    def rhs(self, z, u):
        """f(z, u): the next plant state (discrete) or dz/dt (continuous).

        Parameters
        ----------
        z : array-like
            Plant state(s), (nz,) or (K, nz).
        u : array-like
            Input(s), (m,) or (K, m).

        Returns
        -------
        numpy.ndarray
            Shaped like ``z``.
        """
        z2, u2 = np.atleast_2d(z), np.atleast_2d(u)
        u2 = np.broadcast_to(u2, (z2.shape[0], self.m))
        out = self.f(np.hstack([z2, u2]))[..., 0]
        return out[0] if np.ndim(z) == 1 else out

    def step(self, z, u, Ts):
        """One sample: the discrete map, or RK4 sub-steps over Ts with u held.

        Parameters
        ----------
        z : array-like
            Plant state(s), (nz,) or (K, nz).
        u : array-like
            Input(s), (m,) or (K, m), held over the sample.
        Ts : float
            The sampling time.

        Returns
        -------
        numpy.ndarray
            The plant state one sample later, shaped like ``z``.
        """
        if self.time == "discrete":
            return self.rhs(z, u)
        h = Ts / self.substeps
        z = np.asarray(z, dtype=float)
        for _ in range(self.substeps):
            k1 = self.rhs(z, u)
            k2 = self.rhs(z + 0.5 * h * k1, u)
            k3 = self.rhs(z + 0.5 * h * k2, u)
            k4 = self.rhs(z + h * k3, u)
            z = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return z

    def output(self, z):
        """The plant output y = h(z).

        Parameters
        ----------
        z : array-like
            Plant state(s), (nz,) or (K, nz).

        Returns
        -------
        numpy.ndarray
            (l,) or (K, l).
        """
        z2 = np.atleast_2d(z)
        out = self.h(z2)[..., 0]
        return out[0] if np.ndim(z) == 1 else out

    def at_rest(self, y):
        """The plant state at rest with output y.

        Parameters
        ----------
        y : array-like
            Output(s), (l,) or (K, l).

        Returns
        -------
        numpy.ndarray
            (nz,) or (K, nz).
        """
        y2 = np.atleast_2d(y)
        out = self.rest(y2)[..., 0]
        return out[0] if np.ndim(y) == 1 else out


def _parse_plant(nl, outputs, inputs, Ts_names, src):
    if not isinstance(nl, dict):
        raise ModelError(src, "nonlinear", "must be a table (time, states, equations, outputs)")
    for k in nl:
        if k not in NL_KEYS:
            raise ModelError(src, f"nonlinear.{k}", f"unknown field ({', '.join(sorted(NL_KEYS))})")
    time = nl.get("time", "continuous")
    if time not in ("discrete", "continuous"):
        raise ModelError(src, "nonlinear.time", f"'{time}' must be 'discrete' or 'continuous'")
    try:
        zs = _names(nl, "states", src)
    except ModelError as exc:
        raise ModelError(src, "nonlinear.states", exc.problem) from None
    if not zs:
        raise ModelError(src, "nonlinear.states", "must not be empty")
    if set(zs) & set(inputs):
        raise ModelError(src, "nonlinear.states", "a plant state has the name of an input")
    sub = nl.get("substeps", 10)
    if isinstance(sub, bool) or not isinstance(sub, int) or not 1 <= sub <= 1000:
        raise ModelError(src, "nonlinear.substeps", "must be an integer from 1 to 1000")
    zu = {s: sp.Symbol(s) for s in zs + inputs}
    defs_tab = nl.get("definitions", {})
    if not isinstance(defs_tab, dict):
        raise ModelError(src, "nonlinear.definitions", "must be a table of expressions")
    try:
        defs = parse_definitions(defs_tab, {**zu, **Ts_names}, "nonlinear.definitions")
    except ExpressionError as exc:
        raise exc.at(src) from None
    names = {**zu, **Ts_names, **defs}
    eqs = _expr_table(nl.get("equations"), zs, names, src, "nonlinear.equations", "plant state")
    znames = {s: sp.Symbol(s) for s in zs}
    hdefs = {k: v for k, v in defs.items() if not (v.free_symbols - set(znames.values()))}
    outs = _expr_table(nl.get("outputs"), outputs, {**znames, **Ts_names, **hdefs}, src, "nonlinear.outputs", "model output")
    ynames = {o: sp.Symbol(o) for o in outputs}
    if "at_rest" in nl:
        rest = _expr_table(nl["at_rest"], zs, {**ynames, **Ts_names}, src, "nonlinear.at_rest", "plant state")
    else:
        rest = [ynames[s] if s in ynames else sp.Integer(0) for s in zs]
    zsym = [sp.Symbol(s) for s in zs]
    usym = [sp.Symbol(s) for s in inputs]
    return IOPlant(time=time, states=zs, substeps=sub,
                   f=MatrixFunction(sp.Matrix(eqs), zsym + usym),
                   h=MatrixFunction(sp.Matrix(outs), zsym),
                   rest=MatrixFunction(sp.Matrix(rest), [ynames[o] for o in outputs]), m=len(inputs))


# ------------------------------------------------------------------------------ the model
@dataclass
class IOModel(ModelNames):
    """An input-output quasi-LPV model (5.1).

    An input-output quasi-LPV model; build it with :meth:`from_dict`, :func:`load_model` or
    :func:`io_model`.  Evaluations are vectorized over parameter points (K, n_rho).

    Parameters
    ----------
    name : str
        The model's name.
    outputs, inputs, parameters : list of str
        The names of the outputs y, inputs u and scheduling parameters.
    ndy, ndu : int
        The numbers of past outputs and inputs in the recursion (5.1).
    A0_expr : sympy.Matrix or None
        A0(rho) (None: the identity).
    A_exprs, B_exprs : list of sympy.Matrix
        A_1..A_ndy and B_1..B_ndu in the parameters.
    scheduling : list of sympy.Expr
        varrho_i(x) in the latent-state names (past values ``<signal>_<lag>``).
    parameter_set, rate_set : numpy.ndarray
        (n_rho, 2); the rate set is +-inf where unbounded.
    input_bounds : numpy.ndarray
        (m, 2).
    reference_set : numpy.ndarray or None
        (l, 2): the admissible set points R (Section 5.3.1).
    Q, R : numpy.ndarray
        The weights on outputs (l, l) and inputs (m, m) of (5.7).
    P_cost : numpy.ndarray or None
        The output terminal weight P_y (Section 5.4.2).
    Ts : float
        The sampling time.
    plant : IOPlant or None
        The ``[nonlinear]`` plant.
    synthesis_defaults : dict
        The ``[synthesis]`` table.
    spec : dict
        The canonical spec the model was built from.
    source : str, optional
        The file name, for error messages.
    """

    name: str
    outputs: list
    inputs: list
    parameters: list
    ndy: int
    ndu: int
    A0_expr: sp.Matrix | None       # None: identity
    A_exprs: list                   # [A1, ..., A_ndy], sympy in the parameters
    B_exprs: list                   # [B1, ..., B_ndu]
    scheduling: list                # varrho_i(x), sympy in the latent-state names
    parameter_set: np.ndarray       # (n_rho, 2)
    rate_set: np.ndarray            # (n_rho, 2), +-inf where unbounded
    input_bounds: np.ndarray        # (m, 2)
    reference_set: np.ndarray | None  # (l, 2): the admissible set points R (Section 5.3.1)
    Q: np.ndarray                   # (l, l) weight on outputs (5.7)
    R: np.ndarray                   # (m, m)
    P_cost: np.ndarray | None       # (l, l) output terminal weight P_y (Section 5.4.2)
    Ts: float
    plant: IOPlant | None
    synthesis_defaults: dict
    spec: dict
    source: str = "<dict>"
    _cache: dict = field(default_factory=dict, repr=False)

    type = "input-output"
    time = "discrete"

    # ---- sizes and names
    @property
    def l(self):
        """The number of outputs l.
        """
        return len(self.outputs)

    @property
    def n(self):
        """Size of the latent state (5.14): l*ndy + m*ndu."""
        return self.l * self.ndy + self.m * self.ndu

    @property
    def states(self):
        """Latent-state names in the order of (5.14): outputs lag 1..ndy, then inputs lag 1..ndu."""
        return ([lag_name(o, i) for i in range(1, self.ndy + 1) for o in self.outputs]
                + [lag_name(u, j) for j in range(1, self.ndu + 1) for u in self.inputs])

    @property
    def state_bounds(self):
        """(n, 2) bounds of the latent state: unbounded (+-inf) for input-output models.
        """
        return np.tile([-np.inf, np.inf], (self.n, 1))

    @property
    def nonlinear(self):
        """The ``[nonlinear]`` plant (an :class:`IOPlant`), or None.
        """
        return self.plant

    # ---- construction
    @classmethod
    def from_dict(cls, spec: Mapping[str, Any], source: str = "<dict>") -> "IOModel":
        """Build an input-output model from a parsed model file.

        Parameters
        ----------
        spec : mapping
            The parsed model file (``type = "input-output"``).
        source : str, optional
            The file name, for error messages.

        Returns
        -------
        IOModel
            The model.

        Raises
        ------
        ModelError
            When a table or key is missing, unknown or invalid.
        """
        src = source
        spec = clean_spec(spec, src)
        if "states" in spec:
            raise ModelError(src, "states", "input-output models have no states: declare outputs")
        unknown = set(spec) - IO_KEYS
        if unknown:
            raise ModelError(src, clip(sorted(unknown)[0], 40), "unknown field")
        name = _text(spec, "name", src, required=True)
        _text(spec, "description", src)
        if spec.get("type") != "input-output":
            raise ModelError(src, "type", f"{echo(spec.get('type'), 40)} is not 'input-output'")
        if spec.get("time", "discrete") != "discrete":
            raise ModelError(src, "time", "input-output models are discrete-time (time = \"discrete\")")
        outputs = _names(spec, "outputs", src)
        inputs = _names(spec, "inputs", src)
        params = _names(spec, "parameters", src)
        if not outputs or not inputs:
            raise ModelError(src, "outputs" if not outputs else "inputs", "must not be empty")
        declared = outputs + inputs + params
        if len(set(declared)) != len(declared):
            raise ModelError(src, "outputs/inputs/parameters", "a name is declared twice")
        l, m = len(outputs), len(inputs)

        Ts, Ts_names = cls._parse_Ts(spec, declared, src)
        rho_syms = {p: sp.Symbol(p) for p in params}
        defs_tab = spec.get("definitions", {})
        if not isinstance(defs_tab, dict):
            raise ModelError(src, "definitions", "must be a table of expressions")
        try:
            defs = parse_definitions(defs_tab, {**rho_syms, **Ts_names}, "definitions")
        except ExpressionError as exc:
            raise exc.at(src) from None
        names = {**rho_syms, **Ts_names, **defs}

        mats = spec.get("matrices")
        if not isinstance(mats, dict):
            raise ModelError(src, "matrices", "missing (a table with A1, ..., B1, ...)")
        ndy, ndu = _matrix_keys(mats, src)
        A0 = _symbolic_matrix(mats["A0"], names, src, "matrices.A0", (l, l)) if "A0" in mats else None
        As = [_symbolic_matrix(mats[f"A{i}"], names, src, f"matrices.A{i}", (l, l)) for i in range(1, ndy + 1)]
        Bs = [_symbolic_matrix(mats[f"B{j}"], names, src, f"matrices.B{j}", (l, m)) for j in range(1, ndu + 1)]

        lagged = ([lag_name(o, i) for i in range(1, ndy + 1) for o in outputs]
                  + [lag_name(u, j) for j in range(1, ndu + 1) for u in inputs])
        clash = (set(lagged) & (set(declared) | set(defs))) or (len(set(lagged)) != len(lagged))
        if clash:
            raise ModelError(src, "outputs/inputs", "the past-value names <signal>_<lag> "
                             f"({', '.join(lagged)}) clash with each other or with a declared name")
        sched = cls._parse_scheduling(spec, params, outputs, inputs, lagged, src)

        pset = _box(spec, "parameter_set", params, src)
        rset = _box(spec, "rate_set", params, src, required=False, fill=(-np.inf, np.inf))
        for i, p in enumerate(params):
            if np.isfinite(rset[i]).all() and not (rset[i, 0] <= 0 <= rset[i, 1]):
                raise ModelError(src, f"rate_set.{p}", "must contain 0")
        ubox = _box(spec, "input_bounds", inputs, src, required=False, fill=(-np.inf, np.inf), what="input")
        rbox = _box(spec, "reference_set", outputs, src, what="output") if "reference_set" in spec else None
        _contains_origin(ubox, inputs, src, "input_bounds", "input")

        Q, R, Pc = cls._parse_cost(spec, l, m, src)
        _check_model_total([e for M in ([A0] if A0 is not None else []) + As + Bs for e in M] + sched, src)
        plant = _parse_plant(spec["nonlinear"], outputs, inputs, Ts_names, src) if "nonlinear" in spec else None
        synth = _check_synthesis(spec.get("synthesis", {}), src)

        model = cls(name=name, outputs=outputs, inputs=inputs, parameters=params, ndy=ndy, ndu=ndu,
                    A0_expr=A0, A_exprs=As, B_exprs=Bs, scheduling=sched, parameter_set=pset,
                    rate_set=rset, input_bounds=ubox, reference_set=rbox, Q=Q, R=R, P_cost=Pc,
                    Ts=Ts, plant=plant, synthesis_defaults=dict(synth), spec=spec, source=source)
        model._check_numeric(src)
        model._check_equilibria(src)
        return model

    def _reference_points(self):
        """The reference set's vertices and a modest grid (at most about MAX_REFERENCE_POINTS)."""
        box = self.reference_set
        l = box.shape[0]
        k = 2
        while (k + 1) ** l <= MAX_REFERENCE_POINTS and k < 9:
            k += 1
        if 2 ** l <= MAX_REFERENCE_POINTS:
            axes = [np.linspace(lo, hi, k) for lo, hi in box]
            return np.array(np.meshgrid(*axes, indexing="ij")).reshape(l, -1).T
        rng = np.random.default_rng(0)                    # many outputs: centre + random points
        return np.vstack([box.mean(axis=1), rng.uniform(box[:, 0], box[:, 1], (MAX_REFERENCE_POINTS, l))])

    def _check_equilibria(self, src):
        """At rest (y = 0, u = 0) the scheduling lies in P; for every reference of the
        reference set (vertices and a grid), the steady-state input v(r) (Section 5.3.1) lies
        strictly inside the input bounds and the steady-state scheduling in P."""
        tol = lambda lo, hi: 1e-12 * max(1.0, abs(lo), abs(hi))  # noqa: E731
        with np.errstate(all="ignore"):
            rho0 = self.schedule(np.zeros(self.n))
        for i, p in enumerate(self.parameters):
            lo, hi = self.parameter_set[i]
            if not (np.isfinite(rho0[i]) and lo - tol(lo, hi) <= rho0[i] <= hi + tol(lo, hi)):
                raise ModelError(src, f"parameter_set.{p}", f"[{lo:.6g}, {hi:.6g}] does not contain the scheduling at "
                                 f"rest (y = 0, u = 0): varrho = {rho0[i]:.6g} (scheduling.{p})")
        if self.reference_set is None:
            return
        r = self._reference_points()
        try:
            with np.errstate(all="ignore"):
                u_s, rho_s = self.steady_input(r)
        except np.linalg.LinAlgError:
            raise ModelError(src, "reference_set", "the steady-state input v(r) is not defined for every reference "
                             "(sum_j B_j(rho) singular)") from None
        bad = ~np.all(np.isfinite(u_s), axis=1) | ~np.all(np.isfinite(rho_s), axis=1)
        if bad.any():
            k = int(np.argmax(bad))
            raise ModelError(src, "reference_set", f"the steady-state input v(r) at r = {_vec(r[k])} is not finite")
        lo, hi = self.input_bounds[:, 0], self.input_bounds[:, 1]
        out = (u_s <= lo) | (u_s >= hi)
        if out.any():
            k, j = np.argwhere(out)[0]
            raise ModelError(src, "reference_set", f"the steady-state input at r = {_vec(r[k])} is "
                             f"{self.inputs[j]} = {u_s[k, j]:.6g}, not strictly inside input_bounds.{self.inputs[j]} "
                             f"[{lo[j]:.6g}, {hi[j]:.6g}]: every admissible reference needs an admissible input at rest")
        plo, phi = self.parameter_set[:, 0], self.parameter_set[:, 1]
        t = 1e-12 * np.maximum(1.0, np.maximum(np.abs(plo), np.abs(phi)))
        out = (rho_s < plo - t) | (rho_s > phi + t)
        if out.any():
            k, i = np.argwhere(out)[0]
            raise ModelError(src, "reference_set", f"at the reference r = {_vec(r[k])} the steady-state scheduling "
                             f"{self.parameters[i]} = {rho_s[k, i]:.6g} is outside parameter_set.{self.parameters[i]} "
                             f"[{plo[i]:.6g}, {phi[i]:.6g}]")

    @staticmethod
    def _parse_Ts(spec, declared, src):
        """[simulation] Ts (seconds, default 1); when given, the name Ts is usable in expressions."""
        sim = spec.get("simulation", {})
        if not isinstance(sim, dict):
            raise ModelError(src, "simulation", "must be a table (Ts = sampling time)")
        for k in sim:
            if k != "Ts":
                raise ModelError(src, f"simulation.{k}", "unknown field (Ts)")
        if "Ts" not in sim:
            return 1.0, {}
        Ts = sim["Ts"]
        if isinstance(Ts, bool) or not isinstance(Ts, (int, float)) or not (Ts > 0 and math.isfinite(Ts)):
            raise ModelError(src, "simulation.Ts", "must be a positive number (seconds)")
        if "Ts" in declared:
            raise ModelError(src, "simulation.Ts", "the name Ts is also declared as a signal or parameter")
        return float(Ts), {"Ts": sp.Float(float(Ts), 17)}

    @staticmethod
    def _parse_scheduling(spec, params, outputs, inputs, lagged, src):
        tab = spec.get("scheduling")
        if params and not isinstance(tab, dict):
            raise ModelError(src, "scheduling", "missing (an expression in past outputs/inputs for each parameter)")
        xs = {s: sp.Symbol(s) for s in lagged}
        out = []
        for p in params:
            if p not in tab:
                raise ModelError(src, f"scheduling.{p}", f"missing: how is '{p}' computed from past outputs and inputs?")
            try:
                out.append(parse_expression(tab[p], xs, f"scheduling.{p}"))
            except ExpressionError as exc:
                hint = ""
                if any(f"'{s}'" in exc.problem for s in outputs + inputs):
                    hint = (" (a parameter is scheduled on past values: write <name>_1 for its value "
                            "at k-1, <name>_2 at k-2, ...)")
                raise ModelError(src, exc.field, exc.problem + hint) from None
        for k in (tab or {}):
            if k not in params:
                raise ModelError(src, f"scheduling.{k}", f"'{k}' is not a declared parameter")
        return out

    @staticmethod
    def _parse_cost(spec, l, m, src):
        cost = spec.get("cost")
        if not isinstance(cost, dict):
            raise ModelError(src, "cost", "missing (a table with Q on the outputs and R)")
        for k in cost:
            if k not in ("Q", "R", "P"):
                raise ModelError(src, f"cost.{k}", "unknown weight (Q, R, P)")
        for k in ("Q", "R"):
            if k not in cost:
                raise ModelError(src, f"cost.{k}", "missing")
        Q = _numeric_matrix(cost["Q"], src, "cost.Q", (l, l), symmetric=True)
        R = _numeric_matrix(cost["R"], src, "cost.R", (m, m), symmetric=True)
        _psd(Q, src, "cost.Q")
        _psd(R, src, "cost.R", strict=True)
        Pc = None
        if "P" in cost:
            Pc = _numeric_matrix(cost["P"], src, "cost.P", (l, l), symmetric=True)
            _psd(Pc, src, "cost.P")
        return Q, R, Pc

    def _check_numeric(self, src):
        """On the box corners and centre: every matrix finite, A0 invertible."""
        box = self.parameter_set
        pts = (np.array(np.meshgrid(*[np.linspace(lo, hi, 3) for lo, hi in box])).reshape(len(box), -1).T
               if self.n_rho else np.zeros((1, 0)))
        named = ([("A0", self.A0_expr)] if self.A0_expr is not None else []) + \
            [(f"A{i + 1}", M) for i, M in enumerate(self.A_exprs)] + [(f"B{j + 1}", M) for j, M in enumerate(self.B_exprs)]
        for label, M in named:
            with np.errstate(all="ignore"):
                try:
                    val = MatrixFunction(M, self.rho_symbols)(pts)
                except Exception as exc:  # a lambdified expression that cannot be evaluated
                    raise ModelError(src, f"matrices.{label}", f"cannot be evaluated numerically: {exc}") from None
            if not np.all(np.isfinite(val)):
                raise ModelError(src, f"matrices.{label}", "is not finite somewhere on the parameter box "
                                 "(division by zero? use sinc(x) for sin(x)/x)")
        cond = np.linalg.cond(self._f("A0")(pts))
        if not np.all(np.isfinite(cond)) or cond.max() > 1e12:
            raise ModelError(src, "matrices.A0", "is singular (or nearly) somewhere on the parameter box")

    # ---- compiled coefficient maps
    def _f(self, key):
        if key not in self._cache:
            syms = self.rho_symbols
            if key == "A0":
                M = self.A0_expr if self.A0_expr is not None else sp.eye(self.l)
            elif key == "A":
                M = sp.Matrix.hstack(*self.A_exprs)
            elif key == "B":
                M = sp.Matrix.hstack(*self.B_exprs)
            elif key == "sched":
                self._cache[key] = MatrixFunction(sp.Matrix(self.scheduling), self.x_symbols) if self.scheduling else None
                return self._cache[key]
            else:
                raise KeyError(key)
            self._cache[key] = MatrixFunction(M, syms)
        return self._cache[key]

    @staticmethod
    def _rho2(rho):
        rho = np.asarray(rho, dtype=float)
        if rho.ndim == 0:
            rho = rho.reshape(1)
        return rho.ndim == 1, np.atleast_2d(rho)

    def coefficients(self, rho):
        """(A0, A, B) as written: A0 (K, l, l), A (K, ndy, l, l), B (K, ndu, l, m).

        Parameters
        ----------
        rho : array-like
            A parameter point (n_rho,) or K points (K, n_rho).

        Returns
        -------
        tuple of numpy.ndarray
            A0, A, B; without the K axis for a 1-D rho.
        """
        single, r = self._rho2(rho)
        K, l, m = r.shape[0], self.l, self.m
        A0 = self._f("A0")(r)
        A = self._f("A")(r).reshape(K, l, self.ndy, l).transpose(0, 2, 1, 3)
        B = self._f("B")(r).reshape(K, l, self.ndu, m).transpose(0, 2, 1, 3)
        return (A0[0], A[0], B[0]) if single else (A0, A, B)

    def A0(self, rho):
        """A0(rho) of (5.1): (l, l), or (K, l, l) at K points.

        Parameters
        ----------
        rho : array-like
            A parameter point (n_rho,) or K points (K, n_rho).

        Returns
        -------
        numpy.ndarray
            A0(rho).
        """
        return self.coefficients(rho)[0]

    def normalized(self, rho):
        """A_tilde_i = A0^-1 A_i, B_tilde_j = A0^-1 B_j (Section 5.4, convention of (5.1)).

        Parameters
        ----------
        rho : array-like
            A parameter point (n_rho,) or K points (K, n_rho).

        Returns
        -------
        tuple of numpy.ndarray
            A_tilde (K, ndy, l, l) and B_tilde (K, ndu, l, m); without the K axis for a 1-D rho.
        """
        single, r = self._rho2(rho)
        A0, A, B = self.coefficients(r)
        At = np.linalg.solve(A0[:, None], A)
        Bt = np.linalg.solve(A0[:, None], B)
        return (At[0], Bt[0]) if single else (At, Bt)

    def AB(self, rho):
        """The latent-state matrices A_hat(rho), B_hat of Section 5.3.

        Latent-state matrices A_hat(rho) (K, n, n) and B_hat (K, n, m) of Section 5.3:
        x(k+1) = A_hat(rho_k) x(k) + B_hat u(k) with x as in (5.14).

        Parameters
        ----------
        rho : array-like
            A parameter point (n_rho,) or K points (K, n_rho).

        Returns
        -------
        tuple of numpy.ndarray
            A_hat(rho) and B_hat; without the K axis for a 1-D rho.
        """
        single, r = self._rho2(rho)
        K, l, m, ndy, ndu = r.shape[0], self.l, self.m, self.ndy, self.ndu
        At, Bt = self.normalized(r)
        ny = l * ndy
        Ah = np.zeros((K, self.n, self.n))
        Ah[:, :l, :ny] = At.transpose(0, 2, 1, 3).reshape(K, l, ny)
        Ah[:, :l, ny:] = Bt.transpose(0, 2, 1, 3).reshape(K, l, m * ndu)
        Ah[:, l:ny, :ny - l] = np.eye(ny - l)                  # y(k-i) moves to lag i+1
        Ah[:, ny + m:, ny:self.n - m] = np.eye(m * (ndu - 1))  # u(k-j) moves to lag j+1
        Bh = np.zeros((K, self.n, m))
        Bh[:, ny:ny + m, :] = np.eye(m)
        return (Ah[0], Bh[0]) if single else (Ah, Bh)

    def A_hat(self, rho):
        """The latent-state A_hat(rho) of Section 5.3 (see :meth:`AB`).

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

    def B_hat(self, rho=None):
        """The latent-state B_hat of Section 5.3 (see :meth:`AB`).

        Parameters
        ----------
        rho : array-like, optional
            A parameter point (default: rho = 0).

        Returns
        -------
        numpy.ndarray
            (n, m) or (K, n, m).
        """
        return self.AB(np.zeros(self.n_rho) if rho is None else rho)[1]

    # ---- the latent state and the recursion
    def latent_state(self, y_past, u_past):
        """The latent state x of (5.14) from past outputs and inputs.

        x (5.14) from y_past (ndy, l) = [y(k-1), ..., y(k-ndy)] and u_past (ndu, m) =
        [u(k-1), ..., u(k-ndu)] (most recent first); leading axes are batch axes.

        Parameters
        ----------
        y_past : array-like
            (..., ndy, l), most recent first.
        u_past : array-like
            (..., ndu, m), most recent first.

        Returns
        -------
        numpy.ndarray
            The latent state x, (..., n).
        """
        y_past, u_past = np.asarray(y_past, float), np.asarray(u_past, float)
        lead = y_past.shape[:-2]
        return np.concatenate([y_past.reshape(*lead, -1), u_past.reshape(*lead, -1)], axis=-1)

    def split_latent(self, x):
        """Inverse of latent_state: (y_past (..., ndy, l), u_past (..., ndu, m)).

        Parameters
        ----------
        x : array-like
            Latent state(s), (..., n).

        Returns
        -------
        tuple of numpy.ndarray
            y_past and u_past.
        """
        x = np.asarray(x, float)
        ny = self.l * self.ndy
        lead = x.shape[:-1]
        return x[..., :ny].reshape(*lead, self.ndy, self.l), x[..., ny:].reshape(*lead, self.ndu, self.m)

    def schedule(self, x, u=None):
        """The scheduling rho = varrho(x) on latent states.

        rho = varrho(x) on latent states x (K, n) or (n,) (``u`` is ignored: the parameter
        depends on past values only).

        Parameters
        ----------
        x : array-like
            Latent state(s), (n,) or (K, n).
        u : array-like, optional
            Ignored.

        Returns
        -------
        numpy.ndarray
            rho, (n_rho,) or (K, n_rho).
        """
        x = np.asarray(x, dtype=float)
        single = x.ndim == 1
        x2 = np.atleast_2d(x)
        f = self._f("sched")
        out = np.zeros((x2.shape[0], 0)) if f is None else f(x2)[..., 0]
        return out[0] if single else out

    def output_step(self, y_past, u_past):
        """y(k) from the recursion A0 y(k) = sum A_i y(k-i) + sum B_j u(k-j), rho = varrho(x(k)).

        Parameters
        ----------
        y_past : array-like
            (ndy, l) or (K, ndy, l), most recent first.
        u_past : array-like
            (ndu, m) or (K, ndu, m), most recent first (u(k-1) first).

        Returns
        -------
        numpy.ndarray
            y(k), (l,) or (K, l).
        """
        x = self.latent_state(y_past, u_past)
        single = x.ndim == 1
        x2 = np.atleast_2d(x)
        yp, up = self.split_latent(x2)
        A0, A, B = self.coefficients(self.schedule(x2))
        rhs = np.einsum("kiab,kib->ka", A, yp) + np.einsum("kjab,kjb->ka", B, up)
        y = np.linalg.solve(A0, rhs[..., None])[..., 0]
        return y[0] if single else y

    def latent_step(self, x, u):
        """x(k+1) = A_hat(rho(x)) x + B_hat u (the qLPV form of the recursion).

        Parameters
        ----------
        x : array-like
            Latent state(s), (n,) or (K, n).
        u : array-like
            Input(s), (m,) or (K, m).

        Returns
        -------
        numpy.ndarray
            x(k+1), shaped like ``x``.
        """
        x2, u2 = np.atleast_2d(x), np.atleast_2d(u)
        Ah, Bh = self.AB(self.schedule(x2))
        out = np.einsum("kij,kj->ki", Ah, x2) + np.einsum("kij,kj->ki", Bh, np.broadcast_to(u2, (x2.shape[0], self.m)))
        return out[0] if np.ndim(x) == 1 else out

    def qlpv_rhs(self, x, u):
        """The qLPV map of the latent state, x(k+1) = A_hat(rho(x)) x + B_hat u (see :meth:`latent_step`).

        Parameters
        ----------
        x : array-like
            Latent state(s), (n,) or (K, n).
        u : array-like
            Input(s), (m,) or (K, m).

        Returns
        -------
        numpy.ndarray
            x(k+1), shaped like ``x``.
        """
        return self.latent_step(x, u)

    def simulate(self, y_init, u_init, u_seq):
        """Run the input-output recursion (5.1) from given past values.

        Run the recursion: y_init (ndy, l) = [y(-1), ..., y(-ndy)], u_init (ndu, m) =
        [u(-1), ..., u(-ndu)], u_seq (K, m) = u(0..K-1).  Returns y (K+1, l) = y(0..K).

        Parameters
        ----------
        y_init : array-like
            (ndy, l), most recent first.
        u_init : array-like
            (ndu, m), most recent first.
        u_seq : array-like
            (K, m), the inputs u(0..K-1).

        Returns
        -------
        numpy.ndarray
            (K+1, l), the outputs y(0..K).
        """
        yp, up = np.array(y_init, float), np.array(u_init, float)
        ys = []
        for u in list(np.atleast_2d(u_seq)) + [None]:
            y = self.output_step(yp, up)
            ys.append(y)
            if u is None:
                break
            yp = np.vstack([y, yp[:-1]])
            up = np.vstack([u, up[:-1]])
        return np.array(ys)

    # ---- prediction (5.10)-(5.11), A0 on the diagonal of A_f
    def prediction_matrices(self, rho_seq):
        """The stacked prediction of the outputs along a frozen parameter sequence.

        For parameters rho_seq (N, n_rho) = rho_k..rho_{k+N-1} (rho_{k+t} in the equation
        for y(k+t+1)): A_f Y = A_p Y_p + B_p U_p + B_f U with Y = [y(k+1); ...; y(k+N)],
        U = [u(k); ...; u(k+N-1)], Y_p = [y(k); ...; y(k-ndy+1)], U_p = [u(k-1); ...;
        u(k-ndu+1)].  Returns dict Af, Ap, Bp, Bf, Phi, Phi_u, Gamma (Y = Phi Y_p + Phi_u U_p
        + Gamma U, (5.11)).

        Parameters
        ----------
        rho_seq : array-like
            (N, n_rho), the frozen parameters along the horizon.

        Returns
        -------
        dict
            ``Af``, ``Ap``, ``Bp``, ``Bf`` of the stacked recursion and ``Phi``, ``Phi_u``, ``Gamma``
            with Y = Phi Y_p + Phi_u U_p + Gamma U.
        """
        rho_seq = np.atleast_2d(np.asarray(rho_seq, float))
        N, l, m, ndy, ndu = rho_seq.shape[0], self.l, self.m, self.ndy, self.ndu
        A0, A, B = self.coefficients(rho_seq)
        Af = np.zeros((N * l, N * l))
        Ap = np.zeros((N * l, ndy * l))
        Bf = np.zeros((N * l, N * m))
        Bp = np.zeros((N * l, max(ndu - 1, 0) * m))
        for t in range(N):                       # row of y(k+t+1)
            rows = slice(t * l, (t + 1) * l)
            Af[rows, rows] = A0[t]
            for i in range(1, ndy + 1):          # y(k+t+1-i)
                s = t + 1 - i                    # >= 1: future y(k+s); <= 0: past y(k+s)
                if s >= 1:
                    Af[rows, (s - 1) * l:s * l] -= A[t, i - 1]
                else:
                    Ap[rows, -s * l:(-s + 1) * l] += A[t, i - 1]
            for j in range(1, ndu + 1):          # u(k+t+1-j)
                s = t + 1 - j
                if s >= 0:
                    Bf[rows, s * m:(s + 1) * m] += B[t, j - 1]
                else:
                    Bp[rows, (-s - 1) * m:-s * m] += B[t, j - 1]
        Phi = np.linalg.solve(Af, Ap)
        Phi_u = np.linalg.solve(Af, Bp) if Bp.size else Bp
        Gamma = np.linalg.solve(Af, Bf)
        return {"Af": Af, "Ap": Ap, "Bp": Bp, "Bf": Bf, "Phi": Phi, "Phi_u": Phi_u, "Gamma": Gamma}

    # ---- structure used by Theorem 5.1
    def scheduling_map(self):
        """The affine scheduling rho = Cmat x + d on the latent state, when it is affine.

        (Cmat (n_rho, n), d (n_rho,)) with rho = Cmat x + d when varrho is affine in the
        latent state (Theorem 5.1, footnote a), else None.

        Returns
        -------
        tuple of numpy.ndarray or None
            Cmat and d, or None when varrho is not affine in the latent state.
        """
        if "sched_map" not in self._cache:
            xs = self.x_symbols
            C = np.zeros((self.n_rho, self.n))
            d = np.zeros(self.n_rho)
            ok = True
            for i, e in enumerate(self.scheduling):
                poly = sp.Poly(e, *xs) if e.is_polynomial(*xs) else None
                if poly is None or poly.total_degree() > 1:
                    ok = False
                    break
                for j, s in enumerate(xs):
                    C[i, j] = float(sp.diff(e, s))
                d[i] = float(e.subs({s: 0 for s in xs}))
            self._cache["sched_map"] = (C, d) if ok else None
        return self._cache["sched_map"]

    def steady_latent(self, r, u_s):
        """x_r = [r; ...; r; u_s; ...; u_s] (the augmented reference of Section 5.3.1).

        Parameters
        ----------
        r : array-like
            Set point(s), (l,) or (K, l).
        u_s : array-like
            The steady input(s), (m,) or (K, m).

        Returns
        -------
        numpy.ndarray
            x_r, (n,) or (K, n).
        """
        r, u_s = np.asarray(r, float), np.asarray(u_s, float)
        return np.concatenate([np.repeat(r[..., None, :], self.ndy, -2).reshape(*r.shape[:-1], -1),
                               np.repeat(u_s[..., None, :], self.ndu, -2).reshape(*u_s.shape[:-1], -1)], -1)

    def steady_input(self, r, iterations=50):
        """u_s = v(r) (Section 5.3.1): the input holding y = r at rest, for r (K, l) or (l,).

        sum_j B_j(rho_s) u_s = (A0 - sum_i A_i)(rho_s) r with rho_s = varrho(x_r): solved
        exactly when square and invertible, else the minimum u'Ru solution (input bounds are not
        imposed here: a v(r) outside U shows as a non-positive tightened bound in (5.19)).  When
        varrho depends on past inputs the fixed point in u_s is iterated.  Returns (u_s, rho_s).

        Parameters
        ----------
        r : array-like
            Set point(s), (l,) or (K, l).
        iterations : int, optional
            Fixed-point iterations on rho_s = varrho(x_r).

        Returns
        -------
        tuple of numpy.ndarray
            u_s and rho_s, (m,) and (n_rho,) (or with a K axis).
        """
        r = np.asarray(r, float)
        single = r.ndim == 1
        r2 = np.atleast_2d(r)
        K = r2.shape[0]
        u = np.zeros((K, self.m))
        uses_u = any(s.name in {lag_name(v, j) for v in self.inputs for j in range(1, self.ndu + 1)}
                     for e in self.scheduling for s in e.free_symbols)
        Rinv = np.linalg.inv(self.R)
        for _ in range(iterations if uses_u else 1):
            rho = self.schedule(self.steady_latent(r2, u))
            A0, A, B = self.coefficients(rho)
            lhs = np.einsum("kab,kb->ka", A0 - A.sum(axis=1), r2)
            Bs = B.sum(axis=1)
            if self.l == self.m:
                u_new = np.linalg.solve(Bs, lhs[..., None])[..., 0]
            else:                                        # min u'Ru s.t. Bs u = lhs
                G = Bs @ Rinv @ Bs.transpose(0, 2, 1)
                lam = np.stack([np.linalg.lstsq(G[k], lhs[k], rcond=None)[0] for k in range(K)])
                u_new = np.einsum("ab,kcb,kc->ka", Rinv, Bs, lam)
            done = np.max(np.abs(u_new - u)) < 1e-13 * max(1.0, np.abs(u_new).max())
            u = u_new
            if done:
                break
        rho = self.schedule(self.steady_latent(r2, u))
        return (u[0], rho[0]) if single else (u, rho)

    def permutation(self):
        """The permutation T of Remark 5.4 (oldest past values first).

        T of Remark 5.4: reverses the block order within the past outputs and within the past
        inputs, so that T x = [y(k-ndy); ...; y(k-1); u(k-ndu); ...; u(k-1)] (oldest first, the
        order of Y_k, U_k); P_tilde = T' P T.

        Returns
        -------
        numpy.ndarray
            T, (n, n).
        """
        n, l, m, ndy, ndu = self.n, self.l, self.m, self.ndy, self.ndu
        T = np.zeros((n, n))
        for i in range(ndy):
            T[i * l:(i + 1) * l, (ndy - 1 - i) * l:(ndy - i) * l] = np.eye(l)
        o = l * ndy
        for j in range(ndu):
            T[o + j * m:o + (j + 1) * m, o + (ndu - 1 - j) * m:o + (ndu - j) * m] = np.eye(m)
        return T

    # ---- bounds and the plant
    def symmetric_input_bounds(self):
        """u_max per input (the smaller of the two bounds), inf where unbounded.

        Returns
        -------
        numpy.ndarray
            u_max, (m,).
        """
        lo, hi = self.input_bounds[:, 0], self.input_bounds[:, 1]
        return np.minimum(np.abs(lo), np.abs(hi))

    def _need_plant(self):
        if self.plant is None:
            raise ModelError(self.source, "nonlinear", "the model has no [nonlinear] plant")
        return self.plant

    def plant_step(self, z, u):
        """One sample of the [nonlinear] plant (plant state z, input held over Ts).

        Parameters
        ----------
        z : array-like
            The plant state, (nz,) or (K, nz).
        u : array-like
            The input, (m,) or (K, m).

        Returns
        -------
        numpy.ndarray
            The plant state one sample later.

        Raises
        ------
        ModelError
            When the model has no ``[nonlinear]`` plant.
        """
        return self._need_plant().step(z, u, self.Ts)

    def plant_output(self, z):
        """The output y = h(z) of the ``[nonlinear]`` plant.

        Parameters
        ----------
        z : array-like
            The plant state, (nz,) or (K, nz).

        Returns
        -------
        numpy.ndarray
            (l,) or (K, l).
        """
        return self._need_plant().output(z)

    def plant_at_rest(self, y):
        """The ``[nonlinear]`` plant's state at rest with output y.

        Parameters
        ----------
        y : array-like
            The output, (l,) or (K, l).

        Returns
        -------
        numpy.ndarray
            (nz,) or (K, nz).
        """
        return self._need_plant().at_rest(y)

    def nonlinear_rhs(self, z, u):
        """f(z, u) of the ``[nonlinear]`` plant: its next state, or dz/dt.

        Parameters
        ----------
        z : array-like
            The plant state, (nz,) or (K, nz).
        u : array-like
            The input, (m,) or (K, m).

        Returns
        -------
        numpy.ndarray
            Shaped like ``z``.
        """
        return self._need_plant().rhs(z, u)

    def check_embedding(self, steps=200, seed=0, amplitude=None):
        """Compare the input-output model with its ``[nonlinear]`` plant along a trajectory.

        One-step prediction error of the IO model along a plant trajectory driven from rest
        (at the centre of the reference set, or 0) by random inputs inside the input bounds held
        for 10 samples.  Returns {'max_abs_error', 'max_rel_error', 'rms_error', 'steps'}.

        Parameters
        ----------
        steps : int, optional
            The length of the trajectory.
        seed : int, optional
            The seed of the random inputs.
        amplitude : float or array-like, optional
            The amplitude of the random inputs, per input (default: a fifth of the half-width of
            the input bounds).

        Returns
        -------
        dict
            ``max_abs_error``, ``max_rel_error``, ``rms_error``, ``steps``.
        """
        plant = self._need_plant()
        rng = np.random.default_rng(seed)
        y0 = self.reference_set.mean(axis=1) if self.reference_set is not None else np.zeros(self.l)
        ub = np.where(np.isfinite(self.input_bounds), self.input_bounds, np.array([-1.0, 1.0]))
        u_s = self.steady_input(y0)[0]
        amp = 0.2 * (ub[:, 1] - ub[:, 0]) / 2 if amplitude is None else np.broadcast_to(amplitude, (self.m,))
        z = plant.at_rest(y0)
        ys, us = [plant.output(z)], []
        for k in range(steps):
            if k % 10 == 0:
                u = np.clip(u_s + rng.uniform(-amp, amp), ub[:, 0], ub[:, 1])
            z = self.plant_step(z, u)
            ys.append(plant.output(z))
            us.append(u)
        ys, us = np.array(ys), np.array(us)
        k0 = max(self.ndy, self.ndu)
        yp = np.stack([ys[k0 - i:len(ys) - i] for i in range(1, self.ndy + 1)], axis=1)
        up = np.stack([us[k0 - j:len(us) + 1 - j] for j in range(1, self.ndu + 1)], axis=1)
        pred = self.output_step(yp, up)
        err = np.abs(pred - ys[k0:]).max(axis=1)
        scale = max(np.abs(np.diff(ys, axis=0)).max(), 1e-12)
        return {"steps": steps, "max_abs_error": float(err.max()), "rms_error": float(np.sqrt(np.mean(err ** 2))),
                "max_rel_error": float(err.max() / scale)}

    def summary(self):
        """One line describing the model (sizes, lags, latent dimension).

        Returns
        -------
        str
            The line.
        """
        return (f"{self.name}: input-output qLPV, l={self.l}, m={self.m}, ndy={self.ndy}, ndu={self.ndu}, "
                f"latent n={self.n}, n_rho={self.n_rho} ({', '.join(self.parameters)})")


def io_model(name, outputs, inputs, parameters, matrices, scheduling, parameter_set, Q, R, **kw):
    """Build an input-output model from Python with the vocabulary of the model file:
    ``matrices`` maps "A0"/"A1"/.../"B1"/... to nested lists of expression strings or numbers;
    boxes are dicts name -> [lo, hi]; further keywords as in the file (``definitions``,
    ``rate_set``, ``input_bounds``, ``reference_set``, ``P``, ``Ts``, ``nonlinear``,
    ``synthesis``, ``description``).

    Parameters
    ----------
    name : str
        The model's name.
    outputs, inputs, parameters : list of str
        The names of the outputs, inputs and scheduling parameters.
    matrices : dict
        ``"A0"``, ``"A1"``, ..., ``"B1"``, ... -> nested lists of expressions or numbers.
    scheduling : dict
        parameter name -> expression in past values ``<signal>_<lag>``.
    parameter_set : dict
        parameter name -> [lo, hi].
    Q, R : array-like
        The weights on outputs and inputs.
    **kw
        Further model-file keys.

    Returns
    -------
    IOModel
        The model, as if read from the equivalent model file.

    Raises
    ------
    ModelError
        When an entry is invalid.
    """
    tolist = lambda M: M if isinstance(M, list) else np.asarray(M, dtype=float).tolist()  # noqa: E731
    spec = {"name": name, "type": "input-output", "time": "discrete", "outputs": list(outputs),
            "inputs": list(inputs), "parameters": list(parameters),
            "matrices": {k: tolist(v) for k, v in matrices.items()}, "scheduling": dict(scheduling),
            "parameter_set": {k: list(v) for k, v in parameter_set.items()},
            "cost": {"Q": tolist(Q), "R": tolist(R)}}
    if "P" in kw:
        spec["cost"]["P"] = tolist(kw.pop("P"))
    if "Ts" in kw:
        spec["simulation"] = {"Ts": float(kw.pop("Ts"))}
    for key in ("definitions", "rate_set", "input_bounds", "reference_set", "nonlinear", "synthesis", "description"):
        if key in kw:
            spec[key] = kw.pop(key)
    if kw:
        raise TypeError(f"unknown keyword(s): {', '.join(kw)}")
    return IOModel.from_dict(spec, source=f"<io_model {name}>")


register_model_type("input-output", IOModel.from_dict)
