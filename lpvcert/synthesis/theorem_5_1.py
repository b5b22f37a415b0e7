"""Theorem 5.1: terminal ingredients of input-output qLMPC on the latent state (5.14), and the
set-point tracking variant (5.19) of Section 5.3.1.

Latent state x = [y(k-1); ...; y(k-ndy); u(k-1); ...; u(k-ndu)], x+ = A_hat(rho) x + B_hat u
(lpvcert.model.io).  Variables: a constant Y = P^-1 (Theorem 5.1; Remark 5.2 leaves a
parameter-dependent Y out), X(rho) = K(rho) Y on a basis, alpha_tilde = 1/alpha, t.
Implemented at every grid point rho (in the positive convention, Q = L_Q'L_Q, R = L_R'L_R):

  (5.18b)  [ Y                *  *  * ]
           [ A_hat Y + B_hat X  Y  *  * ]  >= eps blkdiag(Y, Y, I, I)
           [ L_Q C_y Y          0  I  * ]       C_y x = y(k-1),  C_u x = u(k-1)
           [ L_R C_u Y          0  0  I ]
  (5.18c)  [ alpha_tilde ubar_i^2  e_i X(rho) ; * Y ] >= 0      every bounded input i
  (5.18d)  c Y c' <= alpha_tilde rhobar_j^2   rho_j = c x + d_j (linear scheduling, footnote a),
           c shifted over the output lags when it reads y(k-1) only (k = 0..ndy-1 in (5.18d))
  (5.18e)  e Y e' <= alpha_tilde ubar_j^2     past input j at every lag
  (5.18f)  Y >= t I,  alpha_tilde >= 0

Tracking (5.19): the same LMIs with the bounds tightened over the reference set R (grid of R,
u_s = v(r) from lpvcert.model.io.IOModel.steady_input): ubar_i = min_r min(u_hi - u_s,i(r),
u_s,i(r) - u_lo) ((5.19a) with its index and absolute value, (5.19c)) and rhobar_j = min_r
min(rho_hi - rho_s,j(r), rho_s,j(r) - rho_lo) ((5.19b), rho_{j,max} the bound of the box).
Since X(rho) does not depend on r, (5.19a) for all r is (5.18c) with the tightest ubar.
The bounds are evaluated on a grid 4x denser than ``reference_grid`` (they are scalars, cheap),
then backed off by ``reference_backoff``.

Objectives.  min alpha_tilde alone has no minimizer (scaling down keeps feasibility).  Offered:
  * "pmax" (default): min alpha_tilde s.t. lambda_max(P) <= p_max, i.e. t = 1/p_max, with
    p_max = 100 lambda_max(P_LQR) of the latent system at the box centre (or the first grid
    point where the Riccati equation is solvable) unless given;
  * "remark-5.3" (objective = [a1, a2]): min a1 alpha_tilde - a2 t.  Well posed only when
    a2/a1 exceeds a* = inf alpha_tilde/lambda_min(Y) (computed here from the cost-free
    problem); below a* the optimum is the degenerate point 0: we raise SynthesisError.
    (The thesis's a = 5 for the robot is below a* ~ 58.)
The problem is solved in scaled coordinates x = S x_s, u = T_u u_s, which makes the optimum well
conditioned: S = Y^1/2 of the same problem on a 3-per-axis grid (itself solved with
S = P_LQR^-1/2), falling back to P_LQR^-1/2, then a second pass with S = Y^1/2 of the first
solution.  SCS is the last resort; points with an indefinite Y are rejected.

Assembly.  With Clarabel (the default) the LMIs are first assembled natively, vectorized over
the grid (:func:`_build_native`, lpvcert.synthesis._conic: no cvxpy compilation, and a t fixed
by the objective is a constant rather than an equality); when that path fails (every scaling,
either pass), the progress callback says so and the cvxpy path (:func:`_build`: Clarabel,
then SCS, and the per-family diagnosis of an infeasible problem) solves the same problem
from the start.  ``NATIVE = False`` keeps to the cvxpy path.
"""
from __future__ import annotations

import time
import warnings

import cvxpy as cp
import numpy as np
import scipy.linalg as sla

from ..params import Box, grid as make_grid, make_basis, param_box
from . import SynthesisError, SynthesisOutcome
from ._conic import ConicProblem, Layout
from ._lmi import LMIFamily, chol_factor, diagnose, fallback_notice, ok_status, sym

METHOD = "Theorem 5.1"             # label in messages (the registry names the method)
METHOD_TRACKING = "Theorem 5.1 with (5.19)"
NATIVE = True              # the native assembly (_conic) first; False: the cvxpy path only
REFINE = 4                 # reference grid refinement for the tightened bounds


# ------------------------------------------------------------------ model structure
def _check_model(model, method):
    if getattr(model, "type", None) != "input-output":
        raise SynthesisError(f"{method}: needs an input-output model (type = \"input-output\")")
    if model.scheduling_map() is None and model.n_rho:
        raise SynthesisError(f"{method}: the scheduling map must be affine in the past outputs/inputs "
                             "(Theorem 5.1, footnote a: rho = varrho x); it is not",
                             diagnosis={"text": "write [scheduling] as linear combinations of <name>_<lag>"})


def selectors(model):
    """C_y, C_u with C_y x = y(k-1), C_u x = u(k-1) (Pi_y M, Pi_u M of Section 5.3)."""
    n, l, m = model.n, model.l, model.m
    Cy = np.zeros((l, n))
    Cy[:, :l] = np.eye(l)
    Cu = np.zeros((m, n))
    o = l * model.ndy
    Cu[:, o:o + m] = np.eye(m)
    return Cy, Cu


def parameter_rows(model):
    """Rows c (latent coordinates) with their parameter index j for (5.18d)/(5.19b)."""
    if not model.n_rho:
        return []
    C, _ = model.scheduling_map()
    l = model.l
    rows = []
    for j, c in enumerate(C):
        if not np.any(c):
            continue
        if np.all(c[l:] == 0):                 # reads y(k-1) only: every output lag (5.18d)
            for k in range(model.ndy):
                s = np.zeros(model.n)
                s[k * l:(k + 1) * l] = c[:l]
                rows.append((j, k + 1, s))
        else:
            rows.append((j, None, c))
    return rows


def past_input_rows(model):
    """Unit rows for every past input at every lag (5.18e)/(5.19c)."""
    o = model.l * model.ndy
    out = []
    for k in range(model.ndu):
        for i in range(model.m):
            e = np.zeros(model.n)
            e[o + k * model.m + i] = 1.0
            out.append((i, k + 1, e))
    return out


# ------------------------------------------------------------------ bounds (5.18c-e) / (5.19)
def reference_points(model, k):
    if model.reference_set is None:
        raise SynthesisError(f"{METHOD_TRACKING}: the model has no [reference_set] (the admissible set points R)")
    return make_grid(Box(np.asarray(model.reference_set, float)), k)


def steady_states(model, refs):
    """u_s = v(r) and rho_s on reference points; (u_s (K, m), rho_s (K, n_rho))."""
    return model.steady_input(refs)


def tightened_bounds(model, refs=None):
    """ubar (m,) and rhobar (n_rho,): half-widths of the largest symmetric intervals around the
    steady state that stay inside U and P, minimized over the reference points (regulation:
    the origin, u_s = 0, rho_s = d).  Also returns where each bound binds."""
    lo_u, hi_u = model.input_bounds[:, 0], model.input_bounds[:, 1]
    lo_p, hi_p = model.parameter_set[:, 0], model.parameter_set[:, 1]
    if refs is None:
        u_s = np.zeros((1, model.m))
        rho_s = np.atleast_2d(model.schedule(np.zeros(model.n))) if model.n_rho else np.zeros((1, 0))
        refs = np.zeros((1, model.l))
    else:
        u_s, rho_s = steady_states(model, refs)
    du = np.minimum(hi_u - u_s, u_s - lo_u)          # (K, m)
    dp = np.minimum(hi_p - rho_s, rho_s - lo_p)      # (K, n_rho)
    ku, kp = np.argmin(du, axis=0), np.argmin(dp, axis=0) if model.n_rho else np.zeros(0, int)
    return {"u": du.min(axis=0), "rho": dp.min(axis=0) if model.n_rho else np.zeros(0),
            "u_at": [refs[k].tolist() for k in ku], "rho_at": [refs[k].tolist() for k in kp],
            "u_s_max_abs": np.abs(u_s).max(axis=0), "refs": refs, "u_s": u_s, "rho_s": rho_s}


def _bound_rows(model, bounds, backoff):
    """(kind, label, row c, bound b) for the scalar projection constraints c Y c' <= at b^2."""
    out = []
    for j, k, c in parameter_rows(model):
        b = bounds["rho"][j] * (1 - backoff)
        out.append(("parameter", {"parameter": model.parameters[j], "lag": k}, c, b))
    for i, k, e in past_input_rows(model):
        if np.isfinite(bounds["u"][i]):
            out.append(("past_input", {"input": model.inputs[i], "lag": k}, e, bounds["u"][i] * (1 - backoff)))
    return out


def _check_bounds(model, bounds, method):
    bad = [f"input {model.inputs[i]}: {v:.4g} at r = {bounds['u_at'][i]}" for i, v in enumerate(bounds["u"]) if not v > 0]
    bad += [f"parameter {model.parameters[j]}: {v:.4g} at r = {bounds['rho_at'][j]}"
            for j, v in enumerate(bounds["rho"]) if not v > 0]
    if bad:
        raise SynthesisError(f"{method}: the steady state leaves no room inside U x P ((5.19): "
                             "u_max - |v(r)| and rho_max - varrho(r) must be positive): " + "; ".join(bad),
                             diagnosis={"text": "shrink the reference set R or enlarge the parameter box / input bounds",
                                        "bounds": {"u": bounds["u"].tolist(), "rho": bounds["rho"].tolist()}})


# ------------------------------------------------------------------ scaling
def latent_lqr(model, rho):
    """P of the discrete LQR of the latent system at rho with the stage cost of (5.15)."""
    A, B = model.AB(rho)
    Cy, Cu = selectors(model)
    Qx = Cy.T @ model.Q @ Cy + Cu.T @ model.R @ Cu
    try:
        P = sla.solve_discrete_are(A, B, Qx + 1e-9 * max(1.0, np.abs(Qx).max()) * np.eye(model.n), model.R)
    except (ValueError, np.linalg.LinAlgError):
        return None
    return 0.5 * (P + P.T) if np.all(np.isfinite(P)) and np.linalg.eigvalsh(P).min() > 0 else None


def _sqrtm(M):
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return (V * np.sqrt(w)) @ V.T


def _input_scale(model):
    umax = model.symmetric_input_bounds()
    return np.where(np.isfinite(umax) & (umax > 0), umax, 1.0 / np.sqrt(np.diag(model.R)))


# ------------------------------------------------------------------ the LMI problem
def _scaled(data, S):
    """Data in coordinates x = S x_s, u = diag(tu) u_s; sigma = lambda_max(S^-T S^-1) scales
    alpha_tilde = at_s / sigma and t = t_s / sigma to O(1)."""
    Si = np.linalg.inv(S)
    Pref = Si.T @ Si
    sigma = float(np.linalg.eigvalsh(Pref).max())
    return {"A": Si @ data["A"] @ S, "B": Si @ data["B"] * data["tu"][None, None, :],
            "LQ": data["LQ"] @ S, "LR": data["LR"] @ S, "Pref": Pref, "sigma": sigma}


def _decrease_lmi(Y, AYBX, LQ, LR, margin, cost):
    """(5.18b) in the positive convention, minus margin * blkdiag(Y, Y, I, I); without the cost
    rows (the homogeneous problem of the Remark 5.3 threshold) when ``cost`` is False."""
    n = Y.shape[0]
    if not cost:
        return sym(cp.bmat([[Y, AYBX.T], [AYBX, Y]]))
    rq, rr = LQ.shape[0], LR.shape[0]
    Z = np.zeros
    M = cp.bmat([[Y, AYBX.T, (LQ @ Y).T, (LR @ Y).T],
                 [AYBX, Y, Z((n, rq)), Z((n, rr))],
                 [LQ @ Y, Z((rq, n)), np.eye(rq), Z((rq, rr))],
                 [LR @ Y, Z((rr, n)), Z((rr, rq)), np.eye(rr)]])
    D = cp.bmat([[Y, Z((n, n + rq + rr))], [Z((n, n)), Y, Z((n, rq + rr))], [Z((rq + rr, 2 * n)), np.eye(rq + rr)]])
    return sym(M - margin * D)


def _goal(obj, at, t, sigma):
    """Objective and the constraint fixing or bounding t."""
    if obj["kind"] == "threshold":
        return at, t == 1.0
    if obj["kind"] == "pmax":
        return at, t == sigma / obj["p_max"]
    return obj["a1"] * at - obj["a2"] * t, t >= 0


def _build(data, S, obj, margin, cost=True):
    """The cvxpy problem (5.18) in the scaling S: (problem, families, extra constraints, unpack)."""
    n, m, nb, tu = data["n"], data["m"], data["bv"].shape[1], data["tu"]
    sc = _scaled(data, S)
    Y = cp.Variable((n, n), symmetric=True, name="Y")
    X = [cp.Variable((m, n), name=f"X{i}") for i in range(nb)]
    at, t = cp.Variable(name="alpha_tilde"), cp.Variable(name="t")
    fam_dec = LMIFamily("decrease (5.18b)")
    fam_in = LMIFamily("input bound (5.18c)")
    fam_row = LMIFamily("projection bound (5.18d)/(5.18e)", scalar=True)
    shrink = (1 - data["backoff"]) ** 2 / sc["sigma"]
    for k, rho in enumerate(data["pts"]):
        Xk = sum(float(data["bv"][k, i]) * X[i] for i in range(nb))
        fam_dec.add(_decrease_lmi(Y, sc["A"][k] @ Y + sc["B"][k] @ Xk, sc["LQ"], sc["LR"], margin, cost),
                    {"rho": rho.tolist()})
        for i in np.flatnonzero(np.isfinite(data["ubar"])):      # (5.18c)
            a = cp.reshape(at * (data["ubar"][i] ** 2 * shrink / tu[i] ** 2), (1, 1), order="C")
            fam_in.add(sym(cp.bmat([[a, Xk[i:i + 1, :]], [Xk[i:i + 1, :].T, Y]])),
                       {"rho": rho.tolist(), "input": data["inputs"][i]})
    for kind, label, c, b in data["rows"]:                       # (5.18d), (5.18e)
        cs = S.T @ c
        fam_row.add(at * (b ** 2 / sc["sigma"]) - cs @ Y @ cs, {"kind": kind, **label})
    goal, t_con = _goal(obj, at, t, sc["sigma"])
    extra = [sym(Y - t * (sc["Pref"] / sc["sigma"])) >> 0, at >= 0, t_con]   # (5.18f), Y >= t I
    fams = [f for f in (fam_dec, fam_in, fam_row) if f.matrices]
    cons = [c for f in fams for c in f.constraints()] + extra
    unpack = lambda: {"Y": S @ Y.value @ S.T,  # noqa: E731
                      "X": [(tu[:, None] * Xi.value) @ S.T for Xi in X],
                      "alpha_tilde": float(at.value) / sc["sigma"], "t": float(t.value) / sc["sigma"]}
    return cp.Problem(cp.Minimize(goal), cons), fams, extra, unpack


def _build_native(data, S, obj, margin, cost=True):
    """The same problem as :func:`_build`, assembled natively (lpvcert.synthesis._conic): every
    LMI family vectorized over the grid.  A t fixed by the objective (pmax, threshold) is a
    constant, not a variable with an equality.  Returns (run(solver) -> info, unpack)."""
    n, m, nb, tu = data["n"], data["m"], data["bv"].shape[1], data["tu"]
    sc = _scaled(data, S)
    bv, P = data["bv"], len(data["pts"])
    lay = Layout()
    lay.sym("Y", n)
    for i in range(nb):
        lay.full(f"X{i}", (m, n))
    lay.scalar("alpha_tilde")
    t_fixed = {"threshold": 1.0, "pmax": sc["sigma"] / obj["p_max"] if obj["kind"] == "pmax" else None}.get(obj["kind"])
    if t_fixed is None:
        lay.scalar("t")
    tval = (lambda v: t_fixed) if t_fixed is not None else (lambda v: v["t"])  # noqa: E731
    Xs = lambda v: np.einsum("pi,irc->prc", bv, np.array([v[f"X{i}"] for i in range(nb)]))  # noqa: E731
    shrink = (1 - data["backoff"]) ** 2 / sc["sigma"]
    LQ, LR = sc["LQ"], sc["LR"]
    rq, rr = LQ.shape[0], LR.shape[0]

    def decrease(v):                                              # (5.18b)
        Y = np.broadcast_to(v["Y"], (P, n, n))
        AYBX = sc["A"] @ Y + sc["B"] @ Xs(v)
        T = lambda M: np.swapaxes(M, 1, 2)  # noqa: E731
        if not cost:
            return np.block([[Y, T(AYBX)], [AYBX, Y]])
        Z = lambda a, b: np.zeros((P, a, b))  # noqa: E731
        I = lambda a: np.broadcast_to(np.eye(a), (P, a, a))  # noqa: E731
        LY, RY = LQ @ Y, LR @ Y
        k = 1.0 - margin
        return np.block([[k * Y, T(AYBX), T(LY), T(RY)],
                         [AYBX, k * Y, Z(n, rq), Z(n, rr)],
                         [LY, Z(rq, n), k * I(rq), Z(rq, rr)],
                         [RY, Z(rr, n), Z(rr, rq), k * I(rr)]])

    def input_bound(i):                                           # (5.18c)
        def f(v):
            Xi = Xs(v)[:, i:i + 1, :]
            a = np.broadcast_to(v["alpha_tilde"] * (data["ubar"][i] ** 2 * shrink / tu[i] ** 2), (P, 1, 1))
            return np.block([[a, Xi], [np.swapaxes(Xi, 1, 2), np.broadcast_to(v["Y"], (P, n, n))]])
        return f

    rows = [(S.T @ c, b ** 2 / sc["sigma"]) for _, _, c, b in data["rows"]]
    prob = ConicProblem(lay)
    wk = [{"rho": rho.tolist()} for rho in data["pts"]]
    prob.add_psd("decrease (5.18b)", decrease, wk)
    for i in np.flatnonzero(np.isfinite(data["ubar"])):
        prob.add_psd("input bound (5.18c)", input_bound(i), [{**w, "input": data["inputs"][i]} for w in wk])
    if rows:                                                      # (5.18d), (5.18e)
        prob.add_nonneg("projection bound (5.18d)/(5.18e)",
                        lambda v: np.array([v["alpha_tilde"] * q - cs @ v["Y"] @ cs for cs, q in rows]),
                        [{"kind": kind, **label} for kind, label, _, _ in data["rows"]])
    prob.add_psd("Y >= t I (5.18f)", lambda v: (v["Y"] - tval(v) * (sc["Pref"] / sc["sigma"]))[None], [{}])
    prob.add_nonneg("alpha_tilde >= 0", lambda v: np.atleast_1d(v["alpha_tilde"]), [{}])
    if t_fixed is None:
        prob.add_nonneg("t >= 0", lambda v: np.atleast_1d(v["t"]), [{}])
        prob.set_objective(lambda v: obj["a1"] * v["alpha_tilde"] - obj["a2"] * v["t"])
    else:
        prob.set_objective(lambda v: v["alpha_tilde"])
    held = {}

    def run(solver):
        t0 = time.perf_counter()
        z, info = prob.solve(solver=solver, fallback=False, **SOLVER_OPTIONS_NATIVE.get(solver, {}))
        held["z"] = z
        cond = [a["conditioning"] for a in info.get("attempts") or [] if a.get("conditioning")]
        return {"name": solver, "status": info["status"], "time_s": time.perf_counter() - t0,
                "iterations": info["iterations"], "backend": "native",
                "assembly_time_s": info["assembly_time_s"], "size": info["size"],
                **({"conditioning": cond[-1]} if cond else {})}

    def unpack():
        v = lay.unpack(held["z"])
        return {"Y": S @ v["Y"] @ S.T, "X": [(tu[:, None] * v[f"X{i}"]) @ S.T for i in range(nb)],
                "alpha_tilde": float(v["alpha_tilde"]) / sc["sigma"], "t": float(tval(v)) / sc["sigma"]}
    return run, unpack


SOLVER_OPTIONS = {"CLARABEL": {"max_iter": 400}, "SCS": {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iters": 50000}}
SOLVER_OPTIONS_NATIVE = {"CLARABEL": {"max_iter": 400}}


def _solve(prob, solver):
    """One solver, its options from SOLVER_OPTIONS; provenance like lpvcert.synthesis._lmi.solve."""
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():       # "inaccurate" is reported in the status
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=solver, **SOLVER_OPTIONS.get(solver, {}))
        status = prob.status
    except cp.error.SolverError as exc:
        status = f"solver error: {str(exc)[:160]}"
    stats = prob.solver_stats
    return {"name": solver, "status": status, "time_s": time.perf_counter() - t0,
            "iterations": getattr(stats, "num_iters", None) if stats else None, "cvxpy_version": cp.__version__}


def _valid(vals):
    """A solver point worth keeping: Y positive definite, alpha_tilde >= 0, all finite."""
    Y = vals["Y"]
    if not (np.all(np.isfinite(Y)) and np.isfinite(vals["alpha_tilde"]) and vals["alpha_tilde"] >= 0):
        return False
    w = np.linalg.eigvalsh(0.5 * (Y + Y.T))
    return bool(w.min() > 1e-14 * w.max())


def _attempt(data, scalings, obj, margin, solver, cost, say, tag, fallback=True, native=False):
    """``solver`` in each scaling in turn (a scaling may be a callable giving one, or None, on
    demand), then SCS in the first; returns (values, info, attempts, (families, extra) of the
    last build).  Points with an indefinite Y are rejected.  ``native``: the problem assembled
    by :func:`_build_native` (no SCS, no families: the cvxpy path is the fallback)."""
    attempts, last, first = [], None, None
    fallback = fallback and not native
    plan = [(solver, S) for S in scalings] + ([("SCS", None)] if fallback and solver != "SCS" else [])
    for name, S in plan:
        if attempts and name != attempts[-1]["name"]:
            say(f"  {tag}: " + fallback_notice(attempts[-1]["name"], attempts[-1]["status"], name))
        S = first if S is None else (S() if callable(S) else S)
        if S is None:
            continue
        first = S if first is None else first
        if native:
            run, unpack = _build_native(data, S, obj, margin, cost)
            info = run(name)
        else:
            prob, fams, extra, unpack = _build(data, S, obj, margin, cost)
            info = _solve(prob, name)
            last = (fams, extra)
        attempts.append(info)
        if info.get("conditioning") and not (ok_status(info["status"]) and info["status"] == "optimal"):
            say(f"  {tag}: {info['conditioning']}")        # the likely cause, before any fallback
        if ok_status(info["status"]):
            vals = unpack()
            if not _valid(vals):
                info["status"] = f"{info['status']} (rejected: Y not positive definite)"
                say(f"  {tag}: {name} {info['status']} in {info['time_s']:.2f} s")
                continue
            say(f"  {tag}: {name} {info['status']} in {info['time_s']:.2f} s")
            vals["objective"] = (obj["a1"] * vals["alpha_tilde"] - obj["a2"] * vals["t"]
                                 if obj["kind"] == "remark-5.3" else vals["alpha_tilde"])
            return vals, info, attempts, last
        say(f"  {tag}: {name} {info['status']} in {info['time_s']:.2f} s")
        if info["status"] in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE) and name == solver:
            break                                   # a clean infeasibility: no use in rescaling
    return None, None, attempts, last


def _solve_passes(data, scalings, obj, margin, solver, say, cost=True, fallback=True, native=False):
    """Pass 1 in the given scalings (LQR first, then e.g. a coarse-grid solution's Y^1/2), pass 2
    rescaled by the first solution's Y^1/2 (a pass-2 'infeasible' in the better scaling
    overrules pass 1).  Returns (values, info of the kept pass, all attempts, (families, extra)
    of a failure)."""
    vals, info, attempts, last = _attempt(data, scalings, obj, margin, solver, cost, say, "pass 1", fallback,
                                          native)
    if vals is None:
        return None, None, attempts, last
    v2, i2, a2, last2 = _attempt(data, [_sqrtm(vals["Y"])], obj, margin, solver, cost, say, "pass 2", False,
                                 native)
    attempts += a2
    if v2 is None and any(a["status"] in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE) for a in a2):
        return None, None, attempts, last2
    if v2 is not None and (i2["status"] == cp.OPTIMAL or info["status"] != cp.OPTIMAL):
        vals, info = v2, i2
    return vals, info, attempts, None


def _coarse_scaling(model, box, bas, bounds, backoff, obj, margin, solver, S0, say, npts, native=False):
    """A callable: Y^1/2 of the same problem on the 3-per-axis grid (None when that fails or
    the grid is no coarser)."""
    def get():
        pts = make_grid(box, 3)
        if len(pts) >= npts:
            return None
        say("  rescaling from a coarse grid (3 points per axis)")
        data = _problem_data(model, pts, bas, bounds, backoff)
        vals, _, _, _ = _solve_passes(data, [S0], obj, margin, solver, lambda s: say("  " + s), fallback=False,
                                      native=native)
        return _sqrtm(vals["Y"]) if vals is not None else None
    return get


def _objective_spec(objective, pmax, P_lqr):
    if objective is None or objective == "pmax":
        lam = float(np.linalg.eigvalsh(P_lqr).max()) if P_lqr is not None else 1e6
        return {"kind": "pmax", "p_max": float(pmax) if pmax is not None else 100.0 * lam}
    if isinstance(objective, dict):
        objective = dict(objective)
        if objective.get("kind") == "pmax":
            return {"kind": "pmax", "p_max": float(objective["p_max"])}
        objective = [objective.get("a1", 1.0), objective.get("a2", objective.get("a"))]
    if isinstance(objective, str):
        objective = [float(p) for p in objective.replace(";", ",").split(",") if p.strip()]
    if np.ndim(objective) == 0:
        objective = [1.0, float(objective)]
    a1, a2 = (float(v) for v in objective)
    if not (a1 > 0 and a2 > 0):
        raise ValueError("objective weights a1, a2 must be positive")
    return {"kind": "remark-5.3", "a1": a1, "a2": a2}


# ------------------------------------------------------------------ entry points
def synthesize(model, grid=5, basis="affine", objective=None, pmax=None, margin=1e-3, backoff=1e-4,
               solver="CLARABEL", progress=None, points=None, tracking=False, reference_grid=5,
               reference_backoff=1e-3, horizon=None, **unused):
    """Theorem 5.1 (5.18); with ``tracking`` the set-point variant (5.19) over a grid of R.

    Solves the LMIs (5.18b-f) on the latent state (5.14) at the grid points for a constant
    Y = P^-1, X(rho) = K(rho) Y on a basis and alpha_tilde = 1/alpha (module doc: scaling,
    native assembly with a cvxpy fallback).

    Parameters
    ----------
    model : IOModel
        An input-output qLPV model (5.1) with its latent realization.
    grid : int, optional
        Points per axis of the parameter box P (ignored when ``points`` is given).
    basis : str or list of str, optional
        Basis of X(rho): "constant", "affine" or expressions.
    objective : None, "pmax", float or sequence of two floats, optional
        None/"pmax": min alpha_tilde with lambda_max(P) <= ``pmax``; ``[a1, a2]`` (or a2
        alone, a1 = 1): Remark 5.3's min a1 alpha_tilde - a2 t.
    pmax : float, optional
        Bound on lambda_max(P) (default 100 lambda_max(P_LQR) of the latent system).
    margin : float, optional
        Relative decrease margin eps of (5.18b).
    backoff : float, optional
        Relative tightening of the bounds (5.18c-e).
    solver : str, optional
        "CLARABEL" (default; native assembly first) or another cvxpy solver.
    progress : callable, optional
        Called with progress lines.
    points : array_like, shape (K, d), optional
        Explicit grid points instead of ``grid``.
    tracking : bool, optional
        Tighten the bounds over the reference set R (5.19).
    reference_grid : int, optional
        Points per axis of R (tracking).
    reference_backoff : float, optional
        Relative back-off of the tightened bounds (tracking).
    horizon : int, optional
        The horizon N stored in the settings (default: the model's synthesis default).
    **unused
        Refused: any other option raises TypeError.

    Returns
    -------
    SynthesisOutcome
        ``result`` holds Y (constant), X (on the basis), alpha, t, the bounds used, the
        permutation of Remark 5.4, lambda_min/max and cond of P, and ``tracking`` data.

    Raises
    ------
    TypeError
        On an unknown option.
    ValueError
        If the objective weights are not positive.
    SynthesisError
        If the model does not fit, the latent system is not stabilizable at a grid point,
        the Remark 5.3 objective is below its threshold, or (5.18)/(5.19) is infeasible.
    """
    method = METHOD_TRACKING if tracking else METHOD
    if unused:
        raise TypeError(f"{method}: unknown option(s) {', '.join(unused)}")
    t_start = time.perf_counter()
    say = progress or (lambda s: None)
    _check_model(model, method)
    box = param_box(model)
    pts = np.atleast_2d(np.asarray(points, float)) if points is not None else make_grid(box, grid)
    bas = make_basis(basis, model.parameters, box)
    bounds = _bounds(model, tracking, reference_grid, reference_backoff, method)
    P_lqr = next((P for P in (latent_lqr(model, r) for r in [box.center, *pts]) if P is not None), None)
    obj = _objective_spec(objective, pmax, P_lqr)
    data = _problem_data(model, pts, bas, bounds, backoff)
    _check_stabilizable(data, method)
    S0 = _sqrtm(np.linalg.inv(P_lqr)) if P_lqr is not None else np.eye(model.n)
    say(f"{method}: {len(pts)} grid points, basis {bas.strings}, latent n = {model.n}, "
        f"{2 * model.n + model.l + model.m}x{2 * model.n + model.l + model.m} LMIs, objective {obj}")

    def run(native):
        threshold, scalings = None, [S0]
        if obj["kind"] == "remark-5.3":
            threshold, scalings = _well_posed(data, S0, obj, solver, say, method, native)
        scalings.insert(0, _coarse_scaling(model, box, bas, bounds, backoff, obj, margin, solver, scalings[0], say,
                                           len(pts), native))
        return (threshold, *_solve_passes(data, scalings, obj, margin, solver, say, native=native))

    # the native assembly first (lpvcert.synthesis._conic: no cvxpy compilation); the cvxpy path
    # (Clarabel, then SCS, and its per-family diagnosis) when that fails
    native = NATIVE and solver == "CLARABEL"
    threshold, vals, info, attempts, failed = None, None, None, [], None
    if native:
        try:
            threshold, vals, info, attempts, failed = run(True)
        except (ValueError, np.linalg.LinAlgError, ImportError) as exc:   # assembly trouble: the cvxpy path
            attempts = [{"name": solver, "status": f"solver error: {str(exc)[:160]}", "backend": "native"}]
    if vals is None:
        if native:
            last = attempts[-1] if attempts else {"name": solver, "status": "no solution"}
            say("  native assembly: " + fallback_notice(last["name"], last["status"], "the cvxpy path"))
        threshold, vals, info, more, failed = run(False)
        attempts = attempts + more
    if vals is None:
        say("  infeasible or failed: diagnosing with a slack-relaxed re-solve")
        fams, extra = failed
        raise SynthesisError(f"{method}: the LMI problem (5.18){' with (5.19)' if tracking else ''} is "
                             f"{attempts[0]['status']}", diagnosis=diagnose(fams, extra, solver=solver))
    log = []
    if obj["kind"] == "remark-5.3" and not vals["objective"] < -1e-6 * obj["a1"] * vals["alpha_tilde"]:
        log.append("warning: the Remark 5.3 objective is not negative at the optimum: degenerate")
    result = _result(model, bas, vals, bounds, data, tracking, reference_grid, threshold)
    settings = {"grid": None if points is not None else int(grid), "grid_points": pts.tolist(),
                "basis": basis if isinstance(basis, str) else list(basis), "objective": obj,
                "margin": margin, "backoff": backoff, "solver": solver,
                "horizon": horizon if horizon is not None else model.synthesis_defaults.get("horizon"),
                "rate_set": model.rate_set.tolist(), "lyapunov": "constant (Theorem 5.1)"}
    if tracking:
        settings.update({"reference_grid": int(reference_grid),
                         "reference_bound_grid": REFINE * (int(reference_grid) - 1) + 1,
                         "reference_backoff": reference_backoff})
    solver_info = {**info, "version": _solver_version(info["name"]), "attempts": attempts,
                   "total_time_s": time.perf_counter() - t_start}
    summary = {k: result[k] for k in ("alpha", "lambda_min_P", "lambda_max_P", "cond_P")}
    summary.update({"objective_value": vals["objective"], "time_s": solver_info["total_time_s"],
                    "points": len(pts), "threshold": threshold})
    return SynthesisOutcome(method, settings, result, solver_info, summary, log)


def _bounds(model, tracking, reference_grid, reference_backoff, method):
    """ubar, rhobar of (5.18c-e), tightened over R for (5.19)."""
    if tracking:
        refs = reference_points(model, REFINE * (int(reference_grid) - 1) + 1)
        bounds = tightened_bounds(model, refs)
        bounds["u"] = bounds["u"] * (1 - reference_backoff)
        bounds["rho"] = bounds["rho"] * (1 - reference_backoff)
    else:
        bounds = tightened_bounds(model)
    _check_bounds(model, bounds, method)
    return bounds


def unstabilizable_points(A, B, tol=1e-9):
    """Indices of the grid points where (A_hat, B_hat) is not stabilizable (PBH test on the
    eigenvalues |lambda| >= 1): no Y, X can satisfy (5.18b) there."""
    from ..model.stabilizability import pbh_margin, pbh_scale
    bad = [k for k, (Ak, Bk) in enumerate(zip(A, B)) if pbh_margin(Ak, Bk) < tol * pbh_scale(Ak, Bk)]
    return bad


def _check_stabilizable(data, method):
    bad = unstabilizable_points(data["A"], data["B"])
    if bad:
        where = [{"rho": data["pts"][k].tolist()} for k in bad]
        raise SynthesisError(
            f"{method}: the latent system (A_hat, B_hat) is not stabilizable at {len(bad)} of "
            f"{len(data['pts'])} grid points (first at rho = {where[0]['rho']}): (5.18b) cannot hold there",
            diagnosis={"text": "decrease (5.18b) infeasible: an unstable mode is not reachable from the input "
                               "(PBH test); shrink the parameter box or change the model",
                       "families": {"decrease (5.18b)": {"where": where[0], "violated": len(bad),
                                                         "of": len(data["pts"]), "points": where}}})


def _problem_data(model, pts, bas, bounds, backoff):
    A, B = model.AB(pts)
    Cy, Cu = selectors(model)
    return {"n": model.n, "m": model.m, "l": model.l, "pts": pts, "bv": bas(pts), "A": A, "B": B,
            "LQ": chol_factor(model.Q) @ Cy, "LR": np.linalg.cholesky(model.R).T @ Cu,
            "tu": _input_scale(model), "ubar": bounds["u"], "inputs": model.inputs, "backoff": backoff,
            "rows": _bound_rows(model, bounds, backoff)}


def _well_posed(data, S0, obj, solver, say, method, native=False):
    """The Remark 5.3 threshold a*; raise when a2/a1 <= a*.  Returns (a*, scalings to try)."""
    threshold, S_t = _threshold(data, S0, solver, say, native)
    ratio = obj["a2"] / obj["a1"]
    obj["threshold"] = threshold
    if threshold is not None and not ratio > threshold * (1 + 1e-3):
        raise SynthesisError(
            f"{method}: the Remark 5.3 objective a1*alpha_tilde - a2*t degenerates: a2/a1 = {ratio:.4g} is "
            f"not above the threshold a* = inf alpha_tilde/lambda_min(Y) = {threshold:.4g} on this grid "
            "(the infimum 0 is approached by alpha_tilde -> 0, P -> infinity, and solvers return points "
            f"that violate the LMIs); use a2/a1 > {threshold:.4g} or the default 'pmax' objective",
            diagnosis={"text": "objective below its well-posedness threshold", "threshold": threshold,
                       "a2_over_a1": ratio})
    return threshold, ([S_t, S0] if S_t is not None else [S0])


def synthesize_tracking(model, **options):
    """(5.19): Theorem 5.1 for piecewise-constant set points in the reference set R.

    Parameters
    ----------
    model : IOModel
        The input-output model, with its reference set.
    **options
        The options of :func:`synthesize` (``tracking`` is forced to True).

    Returns
    -------
    SynthesisOutcome
        As :func:`synthesize` with ``tracking=True``.

    Raises
    ------
    TypeError, ValueError, SynthesisError
        As :func:`synthesize`.
    """
    options.pop("tracking", None)
    return synthesize(model, tracking=True, **options)


def _threshold(data, S0, solver, say, native=False):
    """a* = inf alpha_tilde / lambda_min(Y) over the cost-free problem (homogeneous: t = 1);
    also the scaling Y^1/2 of its solution (a good start for the Remark 5.3 problem)."""
    vals, _, _, _ = _solve_passes(data, [S0], {"kind": "threshold"}, 0.0, solver, say, cost=False, native=native)
    if vals is None:
        return None, None
    return vals["alpha_tilde"] / vals["t"], _sqrtm(vals["Y"])


def _solver_version(name):
    try:
        mod = __import__(name.lower())
        return getattr(mod, "__version__", None)
    except ImportError:
        return None


def _result(model, bas, vals, bounds, data, tracking, reference_grid, threshold):
    from ..certificate import encode_const, encode_pd
    Y = 0.5 * (vals["Y"] + vals["Y"].T)
    evP = 1.0 / np.linalg.eigvalsh(Y)[::-1]
    at = vals["alpha_tilde"]
    T = model.permutation()
    res = {
        "Y": encode_const(Y),
        "X": encode_pd(bas.strings, vals["X"]),
        "alpha": 1.0 / at if at > 0 else float("inf"),
        "alpha_tilde": at,
        "t": vals["t"],
        "latent_state": model.states,
        "permutation": {"T": T.tolist(), "order": [model.states[i] for i in np.argmax(T, axis=1)],
                        "note": "Remark 5.4: T x orders the latent state oldest first, as Y_k, U_k; "
                                "P_tilde = T' P T"},
        "u_max": model.symmetric_input_bounds().tolist(),
        "bounds": {"u": bounds["u"].tolist(), "rho": bounds["rho"].tolist(),
                   "rows": [{"kind": k, **lab, "row": c.tolist(), "bound": float(b)} for k, lab, c, b in data["rows"]]},
        "lambda_min_P": float(evP.min()), "lambda_max_P": float(evP.max()), "cond_P": float(evP.max() / evP.min()),
        "objective_value": vals["objective"],
        "rate_pairs": False,
    }
    if threshold is not None:
        res["threshold"] = threshold
    if tracking:
        res["tracking"] = {"reference_set": np.asarray(model.reference_set).tolist(),
                           "reference_grid": int(reference_grid),
                           "steady_state": "inverse" if model.l == model.m else "minimum u'Ru",
                           "u_bar": bounds["u"].tolist(), "rho_bar": bounds["rho"].tolist(),
                           "u_bar_at": bounds["u_at"], "rho_bar_at": bounds["rho_at"],
                           "u_s_max_abs": bounds["u_s_max_abs"].tolist()}
    return res
