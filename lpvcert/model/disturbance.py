"""Integrating disturbance models (Section 3.3, 3.5.2) declared in a model file's ``[disturbance]``.

The state is augmented with constant (integrating) disturbances d, d(k+1) = d(k) (+ white
noise for the estimator), giving the disturbance-augmented model (3.23)

    [x(k+1)]   [A(rho_k)  B_d(rho_k)] [x(k)]   [B(rho_k)]
    [d(k+1)] = [   0          I     ] [d(k)] + [   0    ] u(k),
    y(k) = C(rho_k) x(k) + C_d d(k).

d = [d_in; d_out]: the ``input`` disturbances enter the state equation through B_d (n x n_in,
expressions like A and B; continuous-time models: the continuous-time matrix, discretized with
the model), the ``output`` disturbances enter the measured outputs through C_d (p x n_out,
numbers); so B_d(rho) = [B_d,in(rho)  0] and C_d = [0  C_d,out] as in the two ADIP models of
Section 3.5.2.  ``Qe`` and ``Re`` are the covariances of the qLPV Kalman filter (Section
4.4.1) on the augmented state and on the measurement; ``Qs``, ``Rs`` the weights of the target
selector (3.19).  ``[disturbance.simulation]`` declares what the *simulated plant* adds (a
constant input bias, a constant sensor bias): it is never seen by the controller.

The table does not change the model that is certified: :func:`base_spec` is the model file
without it, and a certificate of that model certifies the terminal ingredients an offset-free
controller uses around its target (lpvcert.runtime.offset_free).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import sympy as sp

from .errors import ModelError, clip, echo
from .expr import ExpressionError, MatrixFunction, parse_expression

KEYS = ("input", "output", "Bd", "Cd", "Qe", "Re", "Qs", "Rs", "simulation")
SIM_KEYS = ("input_bias", "output_bias")
MAX_DISTURBANCES = 100


@dataclass(frozen=True)
class DisturbanceModel:
    """The parsed ``[disturbance]`` table of a state-space model (see the module docstring).

    Parameters
    ----------
    input, output : tuple of str
        The names of the input disturbances (columns of B_d) and the output disturbances
        (columns of C_d).
    Bd_expr : sympy.Matrix
        B_d,in(rho), n x n_in (continuous-time models: before discretization).
    Bd_text : tuple
        The entries of B_d as written (rows of strings).
    Cd_out : numpy.ndarray
        C_d,out, p x n_out.
    Qe, Re : numpy.ndarray
        The Kalman filter covariances on the augmented state and on the measurement.
    Qs, Rs : numpy.ndarray
        The weights of the target selector (3.19).
    input_bias, output_bias : numpy.ndarray
        What the simulated plant adds (``[disturbance.simulation]``); never seen by the controller.
    """

    input: tuple                 # names of the input disturbances (columns of B_d)
    output: tuple                # names of the output disturbances (columns of C_d)
    Bd_expr: sp.Matrix           # n x n_in, in the parameters (continuous models: continuous time)
    Bd_text: tuple               # the entries as written (rows of strings), for the augmented spec
    Cd_out: np.ndarray           # p x n_out
    Qe: np.ndarray               # (n + nd) x (n + nd)
    Re: np.ndarray               # p x p
    Qs: np.ndarray               # p x p, target selector weight on the output error (3.19)
    Rs: np.ndarray               # m x m, target selector weight on u_s (3.19)
    input_bias: np.ndarray       # (m,) simulation only: added to the plant input
    output_bias: np.ndarray      # (p,) simulation only: added to the measured outputs

    @property
    def names(self):
        """The names of all disturbances, the input ones first.
        """
        return list(self.input) + list(self.output)

    @property
    def nd(self):
        """The number of disturbances n_d = n_in + n_out.
        """
        return len(self.input) + len(self.output)

    def Cd(self):
        """C_d of (3.23), p x nd: [0  C_d,out].

        Returns
        -------
        numpy.ndarray
            The p x n_d matrix C_d.
        """
        p = self.Cd_out.shape[0]
        return np.hstack([np.zeros((p, len(self.input))), self.Cd_out])


# ------------------------------------------------------------------------------ parsing
def _number(v, src, where):
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise ModelError(src, where, f"must be a number, got {echo(v, 30)}")
    try:
        e = parse_expression(v, {}, where)
    except ExpressionError as exc:
        raise exc.at(src) from None
    if e.free_symbols:
        raise ModelError(src, where, f"{echo(v)} is not a number")
    try:
        out = float(e)
    except (TypeError, ValueError, OverflowError):
        raise ModelError(src, where, f"{echo(v)} is not a real number") from None
    if not math.isfinite(out):
        raise ModelError(src, where, f"{echo(v)} is not finite")
    return out


def _weight(v, size, src, where, definite, default=None):
    """A covariance or weight: a number (times I), a list (the diagonal) or a matrix."""
    if v is None:
        if default is None:
            raise ModelError(src, where, f"missing (a number, a list of {size} numbers or a {size}x{size} matrix)")
        return np.array(default, float)
    if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
        if len(v) != size or any(len(r) != size for r in v):
            raise ModelError(src, where, f"must be {size}x{size}")
        M = np.array([[_number(e, src, f"{where}[{i + 1}][{j + 1}]") for j, e in enumerate(r)]
                      for i, r in enumerate(v)])
        if not np.allclose(M, M.T, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(M).max())):
            raise ModelError(src, where, "must be symmetric")
        M = 0.5 * (M + M.T)
    elif isinstance(v, list):
        if len(v) != size:
            raise ModelError(src, where, f"a diagonal needs {size} numbers, got {len(v)}")
        M = np.diag([_number(e, src, f"{where}[{i + 1}]") for i, e in enumerate(v)])
    else:
        M = _number(v, src, where) * np.eye(size)
    lam = float(np.linalg.eigvalsh(M).min()) if size else 1.0
    scale = max(1.0, float(np.abs(M).max())) if size else 1.0
    if definite and lam <= 0:
        raise ModelError(src, where, f"must be positive definite (smallest eigenvalue {lam:.3g})")
    if not definite and lam < -1e-10 * scale:
        raise ModelError(src, where, f"must be positive semidefinite (smallest eigenvalue {lam:.3g})")
    return M


def _names(v, src, where, taken):
    if v is None:
        return []
    if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
        raise ModelError(src, where, "must be a list of names (strings)")
    if len(v) > MAX_DISTURBANCES:
        raise ModelError(src, where, f"{len(v)} disturbances, the limit is {MAX_DISTURBANCES}")
    for s in v:
        if not s.isidentifier():
            raise ModelError(src, where, f"{echo(s)} is not a valid name")
        if s in taken:
            raise ModelError(src, where, f"'{clip(s)}' is already declared (a state, input, output, parameter, "
                             "definition or another disturbance)")
        taken.add(s)
    return list(v)


def _bias(tab, names, src, where):
    out = np.zeros(len(names))
    if tab is None:
        return out
    if not isinstance(tab, dict):
        raise ModelError(src, where, f"must be a table: one number per name ({', '.join(names[:8])})")
    for k, v in tab.items():
        if k not in names:
            raise ModelError(src, f"{where}.{clip(k)}", f"'{clip(k)}' is not one of {', '.join(names[:8])}")
        out[names.index(k)] = _number(v, src, f"{where}.{k}")
    return out


def parse_disturbance(tab, model, names, src):
    """Parse the ``[disturbance]`` table of a model file.

    The :class:`DisturbanceModel` of a ``[disturbance]`` table (None when absent); ``names``
    maps the parameters and definitions usable in B_d.  Every problem is one ModelError line
    naming the file and the field.

    Parameters
    ----------
    tab : dict or None
        The ``[disturbance]`` table of the model file.
    model : StateSpaceModel
        The model without the table.
    names : mapping of str to sympy.Expr
        The identifiers usable in B_d.
    src : str
        The file name, for error messages.

    Returns
    -------
    DisturbanceModel or None
        None when the table is absent.

    Raises
    ------
    ModelError
        When a key or an entry of the table is bad.
    """
    if tab is None:
        return None
    if not isinstance(tab, dict):
        raise ModelError(src, "disturbance", "must be a table (input, output, Bd, Cd, Qe, Re, ...)")
    for k in tab:
        if k not in KEYS:
            raise ModelError(src, f"disturbance.{clip(k)}", f"unknown field ({', '.join(KEYS)})")
    n, m = model.n, model.m
    if model.C_expr is None:
        raise ModelError(src, "disturbance", "needs the measured outputs: give [matrices] C (y = C x + C_d d, (3.23))")
    p = model.C_expr.shape[0]
    taken = set(model.states) | set(model.inputs) | set(model.parameters) | set(model.outputs) | set(names)
    d_in = _names(tab.get("input"), src, "disturbance.input", taken)
    d_out = _names(tab.get("output"), src, "disturbance.output", taken)
    nd = len(d_in) + len(d_out)
    if nd == 0:
        raise ModelError(src, "disturbance", "declares no disturbance (give input = [...] and/or output = [...])")
    if nd > p:
        raise ModelError(src, "disturbance", f"{nd} disturbances but {p} measured outputs: at most {p} integrating "
                         "disturbances can be estimated (detectability of (3.23))")

    # B_d (n x n_in): default B when there is one input disturbance per input (B_d = B, Section 3.5.2)
    if d_in:
        raw = tab.get("Bd")
        if raw is None:
            if len(d_in) != m:
                raise ModelError(src, "disturbance.Bd", f"missing (an {n}x{len(d_in)} matrix; it defaults to B only "
                                 f"with one input disturbance per input, {m})")
            raw = model.spec["matrices"]["B"]
        if not isinstance(raw, list) or len(raw) != n or not all(isinstance(r, list) and len(r) == len(d_in)
                                                                   for r in raw):
            raise ModelError(src, "disturbance.Bd", f"must be an {n}x{len(d_in)} matrix (rows of expressions)")
        rows = []
        for i, r in enumerate(raw):
            row = []
            for j, e in enumerate(r):
                if isinstance(e, bool) or not isinstance(e, (int, float, str)):
                    raise ModelError(src, f"disturbance.Bd[{i + 1}][{j + 1}]", f"must be an expression, got {echo(e, 30)}")
                try:
                    row.append(parse_expression(e, names, f"disturbance.Bd[{i + 1}][{j + 1}]"))
                except ExpressionError as exc:
                    raise exc.at(src) from None
            rows.append(row)
        Bd = sp.Matrix(rows)
        text = tuple(tuple(str(e) for e in r) for r in raw)
    else:
        if "Bd" in tab:
            raise ModelError(src, "disturbance.Bd", "given but there are no input disturbances (input = [...])")
        Bd, text = sp.zeros(n, 0), tuple(() for _ in range(n))

    if d_out:
        raw = tab.get("Cd")
        if raw is None:
            raise ModelError(src, "disturbance.Cd", f"missing (a {p}x{len(d_out)} matrix of numbers)")
        if not isinstance(raw, list) or len(raw) != p or not all(isinstance(r, list) and len(r) == len(d_out)
                                                                   for r in raw):
            raise ModelError(src, "disturbance.Cd", f"must be a {p}x{len(d_out)} matrix of numbers")
        Cd = np.array([[_number(e, src, f"disturbance.Cd[{i + 1}][{j + 1}]") for j, e in enumerate(r)]
                       for i, r in enumerate(raw)])
    else:
        if "Cd" in tab:
            raise ModelError(src, "disturbance.Cd", "given but there are no output disturbances (output = [...])")
        Cd = np.zeros((p, 0))

    Qe = _weight(tab.get("Qe"), n + nd, src, "disturbance.Qe", definite=False)
    Re = _weight(tab.get("Re"), p, src, "disturbance.Re", definite=True)
    Qs = _weight(tab.get("Qs"), p, src, "disturbance.Qs", definite=False, default=np.eye(p))
    Rs = _weight(tab.get("Rs"), m, src, "disturbance.Rs", definite=False, default=np.zeros((m, m)))
    if p and np.linalg.eigvalsh(Qs).max() <= 0:
        raise ModelError(src, "disturbance.Qs", "must not be zero (the target selector weighs the output error)")

    sim = tab.get("simulation", {})
    if not isinstance(sim, dict):
        raise ModelError(src, "disturbance.simulation", "must be a table (input_bias, output_bias)")
    for k in sim:
        if k not in SIM_KEYS:
            raise ModelError(src, f"disturbance.simulation.{clip(k)}", f"unknown field ({', '.join(SIM_KEYS)})")
    outs = list(model.outputs) if len(model.outputs) == p else [f"y{i + 1}" for i in range(p)]
    ubias = _bias(sim.get("input_bias"), list(model.inputs), src, "disturbance.simulation.input_bias")
    ybias = _bias(sim.get("output_bias"), outs, src, "disturbance.simulation.output_bias")

    dist = DisturbanceModel(input=tuple(d_in), output=tuple(d_out), Bd_expr=Bd, Bd_text=text, Cd_out=Cd,
                            Qe=Qe, Re=Re, Qs=Qs, Rs=Rs, input_bias=ubias, output_bias=ybias)
    _check_detectable(model, dist, src)
    return dist


def _box_points(model):
    box = np.asarray(model.parameter_set, float).reshape(-1, 2)
    if not len(box):
        return np.zeros((1, 0))
    return np.array(np.meshgrid(*[np.linspace(lo, hi, 3) for lo, hi in box])).reshape(len(box), -1).T


def Bd_function(model, dist):
    """rho (K, n_rho) -> B_d,in(rho) (K, n, n_in) as written (continuous models: continuous time)."""
    return MatrixFunction(dist.Bd_expr, model.rho_symbols)


def _check_detectable(model, dist, src):
    """(3.23) must be detectable for the disturbances to be estimated: rank [[I - A, -B_d], [C, C_d]]
    = n + nd (the condition of [98], Pannocchia and Rawlings), checked on the 3^n_rho grid of P."""
    rho = _box_points(model)
    with np.errstate(all="ignore"):
        try:
            Bd_in = Bd_function(model, dist)(rho) if dist.input else np.zeros((len(rho), model.n, 0))
        except Exception as exc:
            raise ModelError(src, "disturbance.Bd", f"cannot be evaluated numerically: {exc}") from None
        if not np.all(np.isfinite(Bd_in)):
            raise ModelError(src, "disturbance.Bd", "is not finite somewhere on the parameter box")
        Ac, Bc = model.Ac(rho), model.Bc(rho)
        C = model.C(rho) if model.C_expr.free_symbols else np.broadcast_to(model.C(), (len(rho),) + model.C_expr.shape)
    n, nd = model.n, dist.nd
    Cd = dist.Cd()
    for k in range(len(rho)):
        Bd = np.hstack([Bd_in[k], np.zeros((n, len(dist.output)))])
        if model.time == "continuous":       # at s = 0: [[-Ac, -Bd_c], [C, Cd]] (d/dt d = 0)
            top = np.hstack([-Ac[k], -Bd])
        else:
            top = np.hstack([np.eye(n) - Ac[k], -Bd])
        M = np.vstack([top, np.hstack([C[k], Cd])])
        s = np.linalg.svd(M, compute_uv=False)
        if s[-1] <= 1e-9 * max(1.0, s[0]) or len(s) < n + nd:
            where = ", ".join(f"{p}={v:.4g}" for p, v in zip(model.parameters, rho[k]))
            raise ModelError(src, "disturbance", f"the augmented model (3.23) is not detectable at {where or 'rho'} "
                             f"(rank [[I - A, -B_d], [C, C_d]] < n + nd = {n + nd}): the disturbances cannot be "
                             "estimated; choose B_d, C_d differently")


# ------------------------------------------------------------------------------ derived models
def base_spec(spec):
    """The model file without ``[disturbance]``: the model a certificate certifies.

    Parameters
    ----------
    spec : dict
        A model file's spec.

    Returns
    -------
    dict
        The same spec without its ``disturbance`` key.
    """
    return {k: v for k, v in spec.items() if k != "disturbance"}


def augmented_spec(model):
    """The spec of the disturbance-augmented model (3.23) on the state [x; d]: A_aug = [[A, B_d],
    [0, 0 | I]], B_aug = [B; 0], C_aug = [C, C_d], stage weight diag(Q, 0) (the disturbance is
    not penalized, Section 3.5.2), the same scheduling, sets and discretization.  It has no
    [nonlinear] plant and no [synthesis]: it is the prediction model of the offset-free
    controller only."""
    dist = model.disturbance
    if dist is None:
        raise ModelError(model.source, "disturbance", "the model has no [disturbance] table")
    spec = model.spec
    n, nd, n_in = model.n, dist.nd, len(dist.input)
    mats = spec["matrices"]
    cont = model.time == "continuous"
    A = [list(mats["A"][i]) + list(dist.Bd_text[i]) + ["0"] * len(dist.output) for i in range(n)]
    # discrete time: d(k+1) = d(k); continuous time: dd/dt = 0 (its discretization is exactly I)
    for j in range(nd):
        row = ["0"] * (n + nd)
        if not cont:
            row[n + j] = "1"
        A.append(row)
    B = [list(r) for r in mats["B"]] + [["0"] * model.m for _ in range(nd)]
    Cd = dist.Cd()
    C = [list(r) + ["0"] * n_in + [repr(float(v)) for v in Cd[i, n_in:]] for i, r in enumerate(mats["C"])]
    Q = np.zeros((n + nd, n + nd))
    Q[:n, :n] = model.Q
    cost = {"Q": Q.tolist(), "R": np.asarray(model.R, float).tolist()}
    if model.P_cost is not None:
        P = np.zeros((n + nd, n + nd))
        P[:n, :n] = model.P_cost
        cost["P"] = P.tolist()
    out = {k: v for k, v in spec.items() if k not in ("disturbance", "nonlinear", "synthesis", "matrices", "cost",
                                                     "states", "name", "description")}
    out.update({"name": f"{model.name}+disturbance", "states": list(model.states) + dist.names,
                "matrices": {"A": A, "B": B, "C": C}, "cost": cost,
                "description": "disturbance-augmented model (3.23) of " + model.name})
    return out


def augmented_model(model):
    """The disturbance-augmented model (3.23) as a StateSpaceModel (cached on the model).

    Parameters
    ----------
    model : StateSpaceModel
        A model with a ``[disturbance]`` table.

    Returns
    -------
    StateSpaceModel
        The model of the augmented state [x; d].
    """
    from .statespace import StateSpaceModel

    cache = model._cache
    if "augmented" not in cache:
        cache["augmented"] = StateSpaceModel.from_dict(augmented_spec(model),
                                                       source=f"{model.source} (augmented, (3.23))")
    return cache["augmented"]
