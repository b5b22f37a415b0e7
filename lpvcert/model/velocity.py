"""Velocity-based linearization (Section 4.2) of a nonlinear model: the model-file type "velocity".

From the plant's own equations (sympy, parsed safely like every model expression)

    continuous time (4.2):  dx/dt = f(x, u),   y = h(x)
    discrete time (4.6):    x(k+1) = f(x_k, u_k),  y_k = h(x_k)

lpvcert builds the velocity form by differentiating symbolically, (4.3) / (4.7):

    continuous:  d/dt xdot = Fx(rho) xdot + Fu(rho) udot,   ydot = Hx(rho) xdot
    discrete:    Dx(k+1) ~ Fx(rho_k) Dx_k + Fu(rho_k) Du_k,  Dy_k ~ Hx(rho_k) Dx_k

(Fx = df/dx, Fu = df/du, Hx = dh/dx), and the augmented model (4.10)

    xi(k+1) = A(rho_k) xi_k + B(rho_k) Du_k,   y_k = C(rho_k) xi_k,   xi = [y; delta x],

scheduled on rho = the states and inputs the Jacobians depend on (a subset of [x; u], 4.2;
ordered as states, then inputs).  Sampling and discretization (documented in docs/velocity.md):

* continuous time, delta x_k = f(x_k, u_{k-1}), the plant's velocity just before the input
  u_k is applied (zero-order hold).  The input step changes the velocity by Fu Du_k (exactly when
  f is affine in u), and then xi flows with Ac = [[0, Hx], [0, Fx]] of (4.4) frozen at rho_k:
    "euler"      A = I + Ts Ac,   B = [0; Fu]                        (4.20), as in the thesis
    "taylor" k   A = sum_{i<=k} (Ts Ac)^i / i!,   B = A [0; Fu]      (jump, then the flow)
  Both are first-order accurate along a trajectory (rho is frozen over a sample; the Taylor
  order sets the accuracy of the frozen flow only).
* discrete time, delta x_k = x_k - x_{k-1}.  A linear output h = Hbar x gives (4.8):
    A = [[I, Hbar Fx], [0, Fx]],  B = [[Hbar Fu], [Fu]],  C = [I 0];
  a nonlinear output gives (4.9) on xi = [y_{k-1}; Dx_k]:
    A = [[I, Hx], [0, Fx]],  B = [[0], [Fu]],  C(rho) = [I, Hx(rho)].

The absolute state, which the scheduling and the state constraints (4.16c) need along the
prediction, is carried as x(k+1) = x_k + Ax(rho_k) xi_k + Bx(rho_k) Du_k: the same discretization
applied to the output h(x) = x (continuous: Ax = [0, S], S = Ts I (Euler) or
sum_{i<=k} Ts^i Fx^(i-1) / i!, Bx = S Fu (Taylor; 0 for Euler); discrete: Ax = [0, Fx], Bx = Fu).

Theorem 4.1's assumptions on the box ``scheduling_set`` (A.1: (4.10) stabilizable at every rho;
A.2: l <= m) are certified by the theorem-4.1 method (lpvcert.synthesis.theorem_4_1 proposes
per-cell gains, lpvcert.verify.velocity proves them on every cell; docs/velocity.md says what
the certificate proves and what it does not).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import sympy as sp

from ._names import ModelNames
from .errors import ModelError, clip, echo
from .expr import ExpressionError, MatrixFunction, parse_definitions, parse_expression
from .statespace import (parse_discretization, _box, _check_model_total, _check_synthesis, _interval, _names, _number, _numeric_matrix,
                         _text, clean_spec, spec_sha256)

_NUMPY = [{"sinc": lambda x: np.sinc(np.asarray(x) / np.pi)}, "numpy"]   # sympy's sinc(x) = sin(x)/x
VELOCITY_KEYS = {"name", "type", "time", "states", "inputs", "outputs", "description", "definitions", "equations",
                 "output_equations", "discretization", "simulation", "scheduling_set", "input_bounds",
                 "state_bounds", "constraints", "cost", "synthesis"}
CONSTRAINT_KEYS = {"expr", "upper", "on", "active", "description"}


@dataclass(frozen=True)
class NonlinearConstraint:
    """A nonlinear constraint h_c(v) <= upper on predicted states or outputs.

    h_c(v) <= upper on the predicted states (on = "states", v = x) or outputs (on = "outputs",
    v = y), brought to qLPV form by (3.21)/(3.22) at the previous iteration's prediction.

    Parameters
    ----------
    name : str
        The constraint's name in the model file.
    expr : sympy.Expr
        h_c(v).
    upper : float
        The bound h_c(v) <= upper.
    on : str
        ``"states"`` or ``"outputs"``.
    active : bool
        Whether the runtime imposes it.
    variables : tuple of sympy.Symbol
        The symbols of v.
    """

    name: str
    expr: sp.Expr
    upper: float
    on: str
    active: bool
    variables: tuple

    def functions(self):
        """(h, jac) vectorized: (K, nv) -> (K, 1), (K, 1, nv).

        Returns
        -------
        tuple of callable
            h and its Jacobian.
        """
        syms = [sp.Symbol(v) for v in self.variables]
        fh = MatrixFunction(sp.Matrix([self.expr]), syms)
        fj = MatrixFunction(sp.Matrix([self.expr]).jacobian(syms), syms)
        return (lambda V: fh(np.atleast_2d(V))[..., 0]), (lambda V: fj(np.atleast_2d(V)))


@dataclass
class VelocityModel(ModelNames):
    """A nonlinear model and its velocity-based qLPV form (4.10).

    A nonlinear model and its velocity-based qLPV form (module docstring).  Sizes: ``nx``
    plant states, ``m`` inputs, ``l`` outputs, ``n = l + nx`` the augmented state xi of (4.10),
    ``n_rho`` scheduled variables (``parameters``: their names, states first).

    Parameters
    ----------
    name : str
        The model's name.
    time : str
        ``"discrete"`` or ``"continuous"``.
    states, inputs, outputs : list of str
        The names of the plant states x, inputs u and outputs y.
    f_expr, h_expr : list of sympy.Expr
        f(x, u) (dx/dt or x(k+1)) and h(x).
    Ts : float
        The sampling time.
    discretization : dict
        ``method`` and ``order`` (continuous time).
    parameters : list of str
        The scheduled states and inputs.
    parameter_set : numpy.ndarray
        (n_rho, 2).
    input_bounds, state_bounds : numpy.ndarray
        (m, 2) and (nx, 2).
    constraints : list of NonlinearConstraint
        Nonlinear constraints on predicted states or outputs.
    Q, R : numpy.ndarray
        Q = blkdiag(Q1, Q2) (n, n) of (4.11) and R (m, m).
    alpha : float
        The terminal weight P = alpha Q1 (Theorem 4.1).
    substeps : int
        RK4 sub-steps of the simulated plant.
    simulation : dict
        The ``[simulation]`` table.
    synthesis_defaults : dict
        The ``[synthesis]`` table.
    spec : dict
        The canonical spec the model was built from.
    source : str, optional
        The file name, for error messages.
    """

    name: str
    time: str
    states: list
    inputs: list
    outputs: list
    f_expr: list                    # f(x, u): dx/dt (continuous) or x(k+1) (discrete)
    h_expr: list                    # h(x)
    Ts: float
    discretization: dict            # {"method": "euler"|"taylor", "order": k} (continuous)
    parameters: list                # the scheduled states/inputs
    parameter_set: np.ndarray       # (n_rho, 2)
    input_bounds: np.ndarray        # (m, 2)
    state_bounds: np.ndarray        # (nx, 2)
    constraints: list               # NonlinearConstraint
    Q: np.ndarray                   # (n, n) = blkdiag(Q1, Q2) of (4.11)
    R: np.ndarray
    alpha: float                    # P = alpha Q1 (Theorem 4.1)
    substeps: int
    simulation: dict
    synthesis_defaults: dict
    spec: dict
    source: str = "<dict>"
    _cache: dict = field(default_factory=dict, repr=False)

    type = "velocity"

    # ---- sizes and symbols
    @property
    def nx(self):
        """The number of plant states nx.
        """
        return len(self.states)

    @property
    def l(self):  # noqa: E743  (the thesis's name for the number of outputs)
        """The number of outputs l.
        """
        return len(self.outputs)

    @property
    def n(self):
        """The dimension n = l + nx of the velocity state xi of (4.10).
        """
        return self.l + self.nx

    @property
    def Q1(self):
        """The output block Q1 (l, l) of Q = blkdiag(Q1, Q2) (4.11).
        """
        return self.Q[:self.l, :self.l]

    @property
    def Q2(self):
        """The state-increment block Q2 (nx, nx) of Q = blkdiag(Q1, Q2) (4.11).
        """
        return self.Q[self.l:, self.l:]

    @property
    def P_terminal(self):
        """P = alpha Q1, the terminal offset weight of (4.16a) (Theorem 4.1)."""
        return self.alpha * self.Q1

    @property
    def linear_output(self):
        """Whether h(x) is linear in x (then C of (4.10) is constant).
        """
        return self._cache.setdefault("linout", all(not sp.Matrix([e]).jacobian(self.x_symbols).free_symbols
                                                    for e in self.h_expr))

    # ---- construction
    @classmethod
    def from_dict(cls, spec: Mapping[str, Any], source: str = "<dict>") -> "VelocityModel":
        """Build a velocity-form model from a parsed model file.

        Parameters
        ----------
        spec : mapping
            The parsed model file (``type = "velocity"``).
        source : str, optional
            The file name, for error messages.

        Returns
        -------
        VelocityModel
            The model.

        Raises
        ------
        ModelError
            When a table or key is missing, unknown or invalid.
        """
        src = source
        spec = clean_spec(spec, src)
        unknown = set(spec) - VELOCITY_KEYS
        if unknown:
            raise ModelError(src, clip(sorted(unknown)[0], 40), "unknown field")
        name = _text(spec, "name", src, required=True)
        _text(spec, "description", src)
        if spec.get("type") != "velocity":
            raise ModelError(src, "type", f"{echo(spec.get('type'), 40)} is not 'velocity'")
        time = spec.get("time", "continuous")
        if time not in ("discrete", "continuous"):
            raise ModelError(src, "time", f"{echo(time, 40)} must be 'discrete' or 'continuous'")
        states, inputs = _names(spec, "states", src), _names(spec, "inputs", src)
        outputs = _names(spec, "outputs", src)
        names_all = states + inputs + outputs
        if len(set(states + inputs)) != len(states + inputs) or set(outputs) & set(inputs):
            raise ModelError(src, "states/inputs/outputs", "a name is declared twice")
        if not states or not inputs or not outputs:
            raise ModelError(src, "states" if not states else "inputs" if not inputs else "outputs", "must not be empty")
        del names_all
        xu = {s: sp.Symbol(s) for s in states + inputs}
        defs_tab = spec.get("definitions", {})
        if not isinstance(defs_tab, dict):
            raise ModelError(src, "definitions", "must be a table of expressions")
        Ts_sym = {}
        try:
            defs = parse_definitions(defs_tab, {**xu, **Ts_sym}, "definitions")
        except ExpressionError as exc:
            raise exc.at(src) from None
        names = {**xu, **defs}
        f = _table(spec, "equations", states, names, src, "state")
        hnames = {k: v for k, v in names.items() if k not in inputs}
        h = _table(spec, "output_equations", outputs, hnames, src, "output")
        for i, e in enumerate(h):
            bad = {str(s) for s in e.free_symbols} & set(inputs)
            if bad:
                raise ModelError(src, f"output_equations.{outputs[i]}", f"uses inputs {sorted(bad)} (no feedthrough, 4.2)")
        _check_model_total(f + h, src)

        disc, Ts = {}, None
        if time == "continuous":
            method, order, Ts = parse_discretization(spec, src, default="euler")     # (4.20) by default
            disc = {"method": method, "order": order}
        elif "discretization" in spec:
            raise ModelError(src, "discretization", "only continuous-time models are discretized")
        sim = spec.get("simulation", {})
        if not isinstance(sim, dict):
            raise ModelError(src, "simulation", "must be a table")
        for k in sim:
            if k not in ("Ts", "substeps", "x0", "u0", "y_sp", "steps"):
                raise ModelError(src, f"simulation.{k}", "unknown field (Ts, substeps, x0, u0, y_sp, steps)")
        if time == "discrete":
            Ts = sim.get("Ts", 1.0)
        if isinstance(Ts, bool) or not isinstance(Ts, (int, float)) or not (Ts > 0 and math.isfinite(Ts)):
            raise ModelError(src, "discretization.Ts" if time == "continuous" else "simulation.Ts",
                             f"must be a positive number (seconds), got {echo(Ts, 30)}")
        substeps = sim.get("substeps", 10)
        if not isinstance(substeps, int) or isinstance(substeps, bool) or not 1 <= substeps <= 1000:
            raise ModelError(src, "simulation.substeps", "must be an integer from 1 to 1000")
        simulation = {}
        for k, size in (("x0", len(states)), ("u0", len(inputs)), ("y_sp", len(outputs))):
            if k in sim:
                v = sim[k]
                if not isinstance(v, list) or len(v) != size:
                    raise ModelError(src, f"simulation.{k}", f"must be a list of {size} numbers")
                simulation[k] = [_number(e, src, f"simulation.{k}[{i + 1}]") for i, e in enumerate(v)]
        if "steps" in sim:
            if not isinstance(sim["steps"], int) or isinstance(sim["steps"], bool) or not 1 <= sim["steps"] <= 10 ** 6:
                raise ModelError(src, "simulation.steps", "must be a positive integer")
            simulation["steps"] = sim["steps"]

        ubox = _box(spec, "input_bounds", inputs, src, required=False, fill=(-np.inf, np.inf), what="input")
        xbox = _box(spec, "state_bounds", states, src, required=False, fill=(-np.inf, np.inf), what="state")

        # scheduling: the states and inputs the Jacobians depend on (states first)
        X, U = sp.Matrix([xu[s] for s in states]), sp.Matrix([xu[s] for s in inputs])
        F, H = sp.Matrix(f), sp.Matrix(h)
        free = set().union(*(M.free_symbols for M in (F.jacobian(X), F.jacobian(U), H.jacobian(X))))
        params = [s for s in states + inputs if xu[s] in free]
        sset = spec.get("scheduling_set", {})
        if not isinstance(sset, dict):
            raise ModelError(src, "scheduling_set", "must be a table of intervals")
        for k in sset:
            if k not in params:
                raise ModelError(src, f"scheduling_set.{k}", f"'{k}' is not a scheduled variable "
                                 f"(the Jacobians depend on {', '.join(params) or 'nothing'})")
        pset = np.empty((len(params), 2))
        for i, p in enumerate(params):
            if p in sset:
                pset[i] = _interval(sset[p], src, f"scheduling_set.{p}")
            elif p in inputs and np.isfinite(ubox[inputs.index(p)]).all():
                pset[i] = ubox[inputs.index(p)]
            elif p in states and np.isfinite(xbox[states.index(p)]).all():
                pset[i] = xbox[states.index(p)]
            else:
                raise ModelError(src, f"scheduling_set.{p}", f"missing: the velocity model is scheduled on '{p}' "
                                 "(give its interval, the parameter box P of Theorem 4.1)")

        cons = []
        ctab = spec.get("constraints", {})
        if not isinstance(ctab, dict):
            raise ModelError(src, "constraints", "must be a table of named constraints")
        ynames = {o: sp.Symbol(o) for o in outputs}
        for cname, c in ctab.items():
            where = f"constraints.{clip(cname, 40)}"
            if not isinstance(c, dict):
                raise ModelError(src, where, "must be a table (expr, upper, on, active)")
            for k in c:
                if k not in CONSTRAINT_KEYS:
                    raise ModelError(src, f"{where}.{k}", f"unknown field ({', '.join(sorted(CONSTRAINT_KEYS))})")
            on = c.get("on", "states")
            if on not in ("states", "outputs"):
                raise ModelError(src, f"{where}.on", "must be 'states' or 'outputs'")
            active = c.get("active", True)
            if not isinstance(active, bool):
                raise ModelError(src, f"{where}.active", "must be true or false")
            if "expr" not in c or "upper" not in c:
                raise ModelError(src, where, "needs expr and upper (expr <= upper)")
            base = ({**{s: xu[s] for s in states}, **{k: v for k, v in defs.items()
                                                      if not ({str(a) for a in v.free_symbols} & set(inputs))}}
                    if on == "states" else ynames)
            try:
                e = parse_expression(c["expr"], base, f"{where}.expr")
            except ExpressionError as exc:
                raise exc.at(src) from None
            upper = _number(c["upper"], src, f"{where}.upper")
            cons.append(NonlinearConstraint(str(cname), e, upper, on, active,
                                            tuple(states if on == "states" else outputs)))

        cost = spec.get("cost")
        if not isinstance(cost, dict):
            raise ModelError(src, "cost", "missing (a table with Q, R and alpha)")
        for k in cost:
            if k not in ("Q", "R", "alpha"):
                raise ModelError(src, f"cost.{k}", "unknown weight (Q on [y; delta x], R on Du, alpha: P = alpha Q1)")
        for k in ("Q", "R", "alpha"):
            if k not in cost:
                raise ModelError(src, f"cost.{k}", "missing")
        n = len(outputs) + len(states)
        Q = _numeric_matrix(cost["Q"], src, "cost.Q", (n, n), symmetric=True)
        R = _numeric_matrix(cost["R"], src, "cost.R", (len(inputs), len(inputs)), symmetric=True)
        l = len(outputs)
        if np.any(Q[:l, l:] != 0):
            raise ModelError(src, "cost.Q", "must be block diagonal diag(Q1, Q2) on [y; delta x] (stage cost 4.11)")
        if np.linalg.eigvalsh(Q).min() < -1e-10 * max(1.0, np.abs(Q).max()):
            raise ModelError(src, "cost.Q", "must be positive semidefinite")
        if np.linalg.eigvalsh(Q[:l, :l]).min() <= 0:
            raise ModelError(src, "cost.Q", "its output block Q1 must be positive definite (P = alpha Q1 > 0)")
        if np.linalg.eigvalsh(R).min() <= 0:
            raise ModelError(src, "cost.R", "must be positive definite")
        alpha = _number(cost["alpha"], src, "cost.alpha")
        if not alpha > 0:
            raise ModelError(src, "cost.alpha", "must be positive (Theorem 4.1: P = alpha Q1, alpha > 0)")
        synth = _check_synthesis(spec.get("synthesis", {}), src)
        model = cls(name=name, time=time, states=states, inputs=inputs, outputs=outputs, f_expr=f, h_expr=h,
                    Ts=float(Ts), discretization=disc, parameters=params, parameter_set=pset, input_bounds=ubox,
                    state_bounds=xbox, constraints=cons, Q=Q, R=R, alpha=float(alpha), substeps=substeps,
                    simulation=simulation, synthesis_defaults=dict(synth), spec=spec, source=source)
        model._check_numeric(src)
        return model

    def _check_numeric(self, src):
        box = self.parameter_set
        pts = np.array(np.meshgrid(*[np.linspace(lo, hi, 3) for lo, hi in box])).reshape(len(box), -1).T
        with np.errstate(all="ignore"):
            try:
                vals = [v for v in self.jacobians(pts)]
            except Exception as exc:
                raise ModelError(src, "equations", f"the Jacobians cannot be evaluated numerically: {exc}") from None
        if not all(np.all(np.isfinite(v)) for v in vals):
            raise ModelError(src, "equations", "a Jacobian is not finite somewhere on the scheduling set")

    # ---- compiled evaluation: one generated function per map, with common subexpressions
    # eliminated (the expressions come from the safe parser; sympy prints them to numpy code)
    def _compiled(self, key, exprs, variables, scalar=False):
        """``exprs``/``variables``: callables giving them (evaluated on the first call only)."""
        k = (key, scalar)
        fn = self._cache.get(k)
        if fn is None:
            fn = self._cache[k] = sp.lambdify(list(variables()), list(exprs()),
                                              modules=["math"] if scalar else _NUMPY, cse=True)
        return fn

    # ---- symbolic Jacobians (4.3)/(4.7)
    def _get(self, key, make):
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    @property
    def jacobian_exprs(self):
        """(Fx, Fu, Hx) as sympy matrices in the scheduled variables."""
        def make():
            X, U = sp.Matrix(self.x_symbols), sp.Matrix(self.u_symbols)
            F, H = sp.Matrix(self.f_expr), sp.Matrix(self.h_expr)
            return F.jacobian(X), F.jacobian(U), H.jacobian(X)
        return self._get("jac", make)

    def jacobians(self, rho):
        """(Fx (K, nx, nx), Fu (K, nx, m), Hx (K, l, nx)) at rho (K, n_rho).

        Parameters
        ----------
        rho : array-like
            Scheduled values, (n_rho,) or (K, n_rho).

        Returns
        -------
        tuple of numpy.ndarray
            Fx, Fu and Hx.
        """
        shapes = self._get("jshapes", lambda: [M.shape for M in self.jacobian_exprs])
        exprs = lambda: [e for M in self.jacobian_exprs for e in M]  # noqa: E731
        ne = sum(r * c for r, c in shapes)
        rho = np.atleast_2d(np.asarray(rho, float))
        K = rho.shape[0]
        if K == 1:
            fn = self._compiled("jac", exprs, lambda: self.rho_symbols, scalar=True)
            try:
                flat = np.array([fn(*rho[0].tolist())], float)
            except (ValueError, ZeroDivisionError, OverflowError):
                flat = np.full((1, ne), np.nan)
        else:
            fn = self._compiled("jac", exprs, lambda: self.rho_symbols)
            with np.errstate(all="ignore"):
                vals = fn(*rho.T)
            flat = np.empty((K, ne))
            for i, v in enumerate(vals):
                flat[:, i] = v
        out, o = [], 0
        for r, c in shapes:
            out.append(flat[:, o:o + r * c].reshape(K, r, c))
            o += r * c
        return tuple(out)

    @property
    def Ac_expr(self):
        """Continuous-time Ac(rho) = [[0, Hx], [0, Fx]] of (4.4) (sympy)."""
        Fx, Fu, Hx = self.jacobian_exprs
        return sp.BlockMatrix([[sp.zeros(self.l, self.l), Hx], [sp.zeros(self.nx, self.l), Fx]]).as_explicit()

    @property
    def Bbar_expr(self):
        """B of (4.10) as a sympy matrix: [0; df/du].
        """
        Fx, Fu, Hx = self.jacobian_exprs
        return sp.Matrix.vstack(sp.zeros(self.l, self.m), Fu)

    # ---- the augmented model (4.10)
    def schedule(self, x, u):
        """rho = the scheduled entries of [x; u]; x (K, nx), u (K, m).

        Parameters
        ----------
        x : array-like
            Plant states, (K, nx).
        u : array-like
            Inputs, (K, m) or (m,).

        Returns
        -------
        numpy.ndarray
            rho, (K, n_rho).
        """
        x, u = np.atleast_2d(np.asarray(x, float)), np.atleast_2d(np.asarray(u, float))
        idx = self._get("sidx", lambda: [(self.states + self.inputs).index(p) for p in self.parameters])
        return np.hstack([x, np.broadcast_to(u, (x.shape[0], self.m))])[:, idx]

    def matrices(self, rho):
        """The matrices of the velocity form (4.10) and of the absolute-state update.

        A (K, n, n), B (K, n, m), C (K, l, n), Ax (K, nx, n), Bx (K, nx, m) of (4.10) and of the
        absolute-state update x(k+1) = x_k + Ax xi_k + Bx Du_k (module docstring).

        Parameters
        ----------
        rho : array-like
            Scheduled values, (n_rho,) or (K, n_rho).

        Returns
        -------
        tuple of numpy.ndarray
            A, B, C, Ax and Bx.
        """
        Fx, Fu, Hx = self.jacobians(rho)
        K, l, nx, m = Fx.shape[0], self.l, self.nx, self.m
        n = l + nx
        I_l = np.broadcast_to(np.eye(l), (K, l, l))
        C = np.zeros((K, l, n))
        C[:, :, :l] = I_l
        Ax = np.zeros((K, nx, n))
        if self.time == "continuous":
            Ts = self.Ts
            order = 1 if self.discretization["method"] == "euler" else self.discretization["order"]
            # S = sum_{i=1..k} Ts^i Fx^(i-1) / i!  (top-right block of the series of exp(Ts Ac))
            S = np.zeros((K, nx, nx))
            term = np.broadcast_to(np.eye(nx), (K, nx, nx)).copy()      # Ts^(i-1) Fx^(i-1)/(i-1)!
            for i in range(1, order + 1):
                S = S + Ts / i * term
                term = Ts / i * term @ Fx
            Phi = np.broadcast_to(np.eye(nx), (K, nx, nx)) + S @ Fx    # sum_{i<=k} (Ts Fx)^i / i!
            A = np.zeros((K, n, n))
            A[:, :l, :l] = I_l
            A[:, :l, l:] = Hx @ S
            A[:, l:, l:] = Phi
            Bbar = np.concatenate([np.zeros((K, l, m)), Fu], axis=1)
            Ax[:, :, l:] = S
            if self.discretization["method"] == "euler":
                B, Bx = Bbar, np.zeros((K, nx, m))                       # (4.20)
            else:
                B, Bx = A @ Bbar, S @ Fu                                 # jump, then the flow
        else:
            A = np.zeros((K, n, n))
            A[:, :l, :l] = I_l
            A[:, l:, l:] = Fx
            B = np.zeros((K, n, m))
            B[:, l:] = Fu
            Ax[:, :, l:] = Fx
            Bx = Fu.copy()
            if self.linear_output:                                       # (4.8)
                A[:, :l, l:] = Hx @ Fx
                B[:, :l] = Hx @ Fu
            else:                                                        # (4.9): xi = [y_{k-1}; Dx_k]
                A[:, :l, l:] = Hx
                C[:, :, l:] = Hx
        return A, B, C, Ax, Bx

    def AB(self, rho):
        """A(rho), B(rho) of the velocity form (4.10) (see :meth:`matrices`).

        Parameters
        ----------
        rho : array-like
            Scheduled values, (n_rho,) or (K, n_rho).

        Returns
        -------
        tuple of numpy.ndarray
            A (K, n, n) and B (K, n, m).
        """
        A, B = self.matrices(rho)[:2]
        return A, B

    # ---- the nonlinear plant
    def f(self, x, u):
        """f(x, u) of (4.2)/(4.6); x (nx,) or (K, nx).

        Parameters
        ----------
        x : array-like
            Plant state(s), (nx,) or (K, nx).
        u : array-like
            Input(s), (m,) or (K, m).

        Returns
        -------
        numpy.ndarray
            dx/dt (continuous) or x(k+1) (discrete), shaped like ``x``.
        """
        if np.ndim(x) == 1 and np.ndim(u) == 1:
            fn = self._compiled("f", lambda: self.f_expr, lambda: self.x_symbols + self.u_symbols, scalar=True)
            return np.array(fn(*np.asarray(x, float).tolist(), *np.asarray(u, float).tolist()), float)
        fn = self._compiled("f", lambda: self.f_expr, lambda: self.x_symbols + self.u_symbols)
        x2 = np.atleast_2d(np.asarray(x, float))
        u2 = np.broadcast_to(np.atleast_2d(u), (x2.shape[0], self.m))
        vals = fn(*x2.T, *u2.T)
        return np.column_stack([np.broadcast_to(v, (x2.shape[0],)) for v in vals])

    def h(self, x):
        """h(x); x (nx,) or (K, nx).

        Parameters
        ----------
        x : array-like
            Plant state(s), (nx,) or (K, nx).

        Returns
        -------
        numpy.ndarray
            (l,) or (K, l).
        """
        if np.ndim(x) == 1:
            fn = self._compiled("h", lambda: self.h_expr, lambda: self.x_symbols, scalar=True)
            return np.array(fn(*np.asarray(x, float).tolist()), float)
        fn = self._compiled("h", lambda: self.h_expr, lambda: self.x_symbols)
        x2 = np.atleast_2d(np.asarray(x, float))
        vals = fn(*x2.T)
        return np.column_stack([np.broadcast_to(v, (x2.shape[0],)) for v in vals])

    def plant_trajectory(self, x, u, substeps=None):
        """The plant over one sample with the input held.

        The plant over one sample with u held: (substeps + 1, nx) states (RK4 sub-steps;
        discrete time: [x, f(x, u)]).

        Parameters
        ----------
        x : array-like
            The plant state (nx,).
        u : array-like
            The input (m,), held over the sample.
        substeps : int, optional
            RK4 sub-steps (default: the model's).

        Returns
        -------
        numpy.ndarray
            (substeps + 1, nx), from x to the state one sample later.
        """
        x = np.asarray(x, float)
        if self.time == "discrete":
            return np.vstack([x, self.f(x, u)])
        k = substeps or self.substeps
        hs = self.Ts / k
        out = [x]
        for _ in range(k):
            k1 = self.f(x, u)
            k2 = self.f(x + 0.5 * hs * k1, u)
            k3 = self.f(x + 0.5 * hs * k2, u)
            k4 = self.f(x + hs * k3, u)
            x = x + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            out.append(x)
        return np.array(out)

    def plant_step(self, x, u, substeps=None):
        """The plant state one sample later (the last row of :meth:`plant_trajectory`).

        Parameters
        ----------
        x : array-like
            The plant state (nx,).
        u : array-like
            The input (m,), held over the sample.
        substeps : int, optional
            RK4 sub-steps (default: the model's).

        Returns
        -------
        numpy.ndarray
            (nx,).
        """
        return self.plant_trajectory(x, u, substeps)[-1]

    def velocity_state(self, x, u_prev, x_prev=None, y_prev=None):
        """The velocity state xi_k of (4.10) from the plant.

        xi_k of (4.10) from the plant: continuous [h(x_k); f(x_k, u_{k-1})]; discrete
        [h(x_k); x_k - x_{k-1}] (4.8) or [h(x_{k-1}); x_k - x_{k-1}] (4.9).

        Parameters
        ----------
        x : array-like
            x_k (nx,).
        u_prev : array-like
            u_{k-1} (m,).
        x_prev : array-like, optional
            x_{k-1}; needed in discrete time.
        y_prev : array-like, optional
            y_{k-1} (the form (4.9)).

        Returns
        -------
        numpy.ndarray
            xi_k (n,).

        Raises
        ------
        ValueError
            When a discrete-time model is given no ``x_prev``.
        """
        x = np.asarray(x, float)
        if self.time == "continuous":
            return np.concatenate([self.h(x), self.f(x, u_prev)])
        if x_prev is None:
            raise ValueError("a discrete-time velocity state needs x_{k-1}")
        dx = x - np.asarray(x_prev, float)
        y = self.h(x) if self.linear_output else self.h(np.asarray(x_prev, float))
        return np.concatenate([y, dx])

    def equilibrium_input(self, x, u0=None, iterations=50):
        """u with f(x, u) = 0 (continuous) or f(x, u) = x (discrete): Gauss-Newton in u.

        Parameters
        ----------
        x : array-like
            The state (nx,).
        u0 : array-like, optional
            The starting guess (default: 0).
        iterations : int, optional
            Gauss-Newton iterations.

        Returns
        -------
        numpy.ndarray
            u (m,).
        """
        x = np.asarray(x, float)
        u = np.zeros(self.m) if u0 is None else np.asarray(u0, float).copy()
        target = np.zeros(self.nx) if self.time == "continuous" else x
        for _ in range(iterations):
            r = self.f(x, u) - target
            Fu = self.jacobians(self.schedule(x, u))[1][0] if self.n_rho else None
            if Fu is None:
                Fu = np.asarray(sp.Matrix(self.f_expr).jacobian(sp.Matrix(self.u_symbols)), float)
            step = np.linalg.lstsq(Fu, -r, rcond=None)[0]
            u = u + step
            if np.linalg.norm(step) < 1e-13 * (1 + np.linalg.norm(u)):
                break
        return u

    def summary(self):
        """One line describing the model (kind, time, sizes).

        Returns
        -------
        str
            The line.
        """
        return (f"{self.name}: velocity-form qLPV (4.10) of a {self.time}-time nonlinear model, n_x={self.nx}, "
                f"m={self.m}, l={self.l}, n_rho={self.n_rho} ({', '.join(self.parameters)})")


def _table(spec, key, names, base, src, what):
    tab = spec.get(key)
    if not isinstance(tab, dict):
        raise ModelError(src, key, f"missing (one expression per {what})")
    for k in tab:
        if k not in names:
            raise ModelError(src, f"{key}.{clip(k, 40)}", f"'{clip(k, 40)}' is not a declared {what}")
    out = []
    for s in names:
        if s not in tab:
            raise ModelError(src, f"{key}.{s}", f"missing (one equation per {what})")
        try:
            out.append(parse_expression(tab[s], base, f"{key}.{s}"))
        except ExpressionError as exc:
            raise exc.at(src) from None
    return out


def velocity_model(spec, source="<dict>"):
    return VelocityModel.from_dict(spec, source=source)


from . import register_model_type  # noqa: E402

register_model_type("velocity", VelocityModel.from_dict)
