"""Theorem 3.2: terminal ingredients with an invariant (not contractive) terminal region.

The BMIs (3.12)-(3.13) are solved by the sequential route of Section 3.2 (after Figure 3.4):

  1. feasibility problem (3.12) with the change of variable X = F Y: max t s.t.
     [Y, *, *, *; A Y + B X, Y(rho+dr), *, *; L Y, 0, I, *; R^{1/2} X, 0, 0, I] >= 0, Y >= t I
     (shared with Corollary 3.1's decrease LMI, objective "max-t");
  2. F(rho) = X(rho) Y(rho)^-1;
  3. terminal region problem (3.13) with F fixed, an LMI in Z(rho):
     (3.13b) [Z, Z Phi'; Phi Z, Z(rho+dr)] >= 0,  Phi = A + B F
     (3.13c) [u_i,max^2, e_i F Z; *, Z] >= 0,   (3.13d) Z_jj <= xbar_j^2,
     objective (Remark 3.4): max log det Z for a constant Z, max min_k log det Z(rho_k) otherwise
     (log det is a monotone function of the geometric mean of the eigenvalues);
  4. alternating refinement (akin to D-K iteration): (a) with Y and Z fixed, re-choose F(rho) on
     the basis to maximize the margin gamma of (3.12b), (3.13b), (3.13c) (all linear in F then);
     (b) with F fixed, re-solve (3.12) for Y and (3.13) for Z.  The previous Z stays feasible in
     (b), so the volume never decreases; stop when it grows by less than ``tol`` (relative).

The certificate stores Y, Z, the final F explicitly, and X = F Y on the product basis, so that
F = X Y^-1 holds exactly.

Assembly.  Every LMI problem of the route is assembled natively (lpvcert.synthesis._conic,
vectorized over the grid, no cvxpy compilation) and solved by Clarabel, then SCS, each failure
announced with the fallback notice and a one-line conditioning diagnosis; the log det of
Remark 3.4 is encoded exactly with exponential cones (so the objective is the thesis's, and the
geometric mean gives the same maximizer).  The terminal region problem is written in the
coordinates x = S x' with S = Z^1/2 (at the box centre) of the 3-per-axis grid's solution, then
of the previous pass (an exact change of variables and congruences; without it Clarabel stops
on the ADIP).  For an affine basis only the vertices of (rho + V) intersected with P are
imposed as rate pairs (the LMIs are affine in rho+, as in Corollary 3.1).  When the native path
gives no point (and the solvers do not report a clean infeasibility) the cvxpy formulation of
the same problem is tried, with a notice; ``NATIVE = False`` keeps to the cvxpy path.
"""
from __future__ import annotations

import time

import cvxpy as cp
import numpy as np

from ..certificate import encode_pd
from ..params import Basis, grid as make_grid, make_basis, param_box, rate_pairs
from . import SynthesisError, SynthesisOutcome
from ._conic import ConicProblem, Layout, diagnose_conic, fallback_notice, model_conditioning
from ._lmi import chol_factor, ok_status, scaling, solve, sym
from .corollary_3_1 import _is_affine, ellipsoid_volume, synthesize as corollary_synthesize, vertex_pairs

NATIVE = True              # the native assembly (_conic) first; False: the cvxpy path only


def _pd_expr(coeffs, b):
    out = None
    for bi, C in zip(b, coeffs):
        if bi == 0.0:
            continue
        term = C if bi == 1.0 else float(bi) * C
        out = term if out is None else out + term
    return out if out is not None else 0 * coeffs[0]


# ------------------------------------------------------------------ native assembly (_conic)
def _stack(v, name, nb):
    return np.array([v[f"{name}{i}"] for i in range(nb)])


def _at(b, C):
    """sum_i b_i(rho) C_i at many points: (P, nb) x (nb, r, c) -> (P, r, c)."""
    return np.einsum("pi,irc->prc", b, C)


def _T(M):
    return np.swapaxes(M, -1, -2)


def _decrease(ctx, Y, Yn, X):
    """(3.12b) at the rate pairs with X = F Y: [Y, *, *, *; A Y + B X, Y(rho+dr), *, *;
    L Y, 0, I, *; R^1/2 X, 0, 0, I] (Q = L'L, never Q^-1), Y, Yn (P, n, n), X (P, m, n)."""
    idx = ctx["idx"]
    n, m, r, P = ctx["n"], ctx["m"], ctx["L"].shape[0], len(Y)
    AYBX = ctx["As"][idx] @ Y + ctx["Bs"][idx] @ X
    LY, RX = ctx["L"] @ Y, ctx["Rh"] @ X
    Z = lambda a, b: np.zeros((P, a, b))  # noqa: E731
    I = lambda a: np.broadcast_to(np.eye(a), (P, a, a))  # noqa: E731
    return np.block([[Y, _T(AYBX), _T(LY), _T(RX)],
                     [AYBX, Yn, Z(n, r), Z(n, m)],
                     [LY, Z(r, n), I(r), Z(r, m)],
                     [RX, Z(m, n), Z(m, r), I(m)]])


def _invariance(Z, Zn, PhiZ):
    """(3.13b): [Z, (Phi Z)'; Phi Z, Z(rho+dr)]."""
    return np.block([[Z, _T(PhiZ)], [PhiZ, Zn]])


def _bound(a, g, Z):
    """(3.13c): [a, g; g', Z] with a (P, 1, 1), g = e_i F Z (P, 1, n)."""
    return np.block([[a, g], [_T(g), Z]])


def _region_native(ctx, F_pts, margin, S=None):
    """(3.13) with F fixed, natively: max s s.t. (3.13b) at the rate pairs, (3.13c), (3.13d)
    and log det Z(rho_k) >= s at the grid points (exponential cones, _conic.add_logdet).

    ``S`` (invertible): the problem is written in the coordinates x = S x', i.e. for Z = S Z' S'
    with every LMI multiplied by a congruence: (3.13b) by blockdiag(S^-1, S^-1) (Phi' = S^-1
    Phi S, the margin term becomes margin blockdiag(W, W), W = S^-1 S^-T), (3.13c) by
    diag(1, S^-1), and log det Z = log det Z' + 2 log |det S|.  Congruences and the change of
    variables are exact (the same constraints, the same optimum); with S = Z^1/2 of a nearby
    solution Z' is near I, which the interior-point method needs on the ADIP.  Returns
    (problem, values -> Z coefficients in lpvcert's scaled coordinates)."""
    n, nb, K, idx = ctx["n"], ctx["bas"].size, len(ctx["pts"]), ctx["idx"]
    S = np.eye(n) if S is None else np.asarray(S, float)
    Si = np.linalg.inv(S)
    W = Si @ Si.T
    lay = Layout()
    zs = [lay.sym(f"Z{i}", n) for i in range(nb)]
    lay.scalar("s")
    lay.logdet("terminal region", n, K)
    Phi = Si @ (ctx["As"] + ctx["Bs"] @ F_pts) @ S            # S^-1 (A + B F) S at the grid points
    FS = F_pts @ S
    Zk = lambda v: _at(ctx["bv"], _stack(v, "Z", nb))  # noqa: E731   Z'(rho_k)
    margin_block = margin * np.kron(np.eye(2), W)
    prob = ConicProblem(lay)

    def invariance(v):                                         # (3.13b)
        Z = Zk(v)[idx]
        return _invariance(Z, _at(ctx["bn"], _stack(v, "Z", nb)), Phi[idx] @ Z) - margin_block
    prob.add_psd("invariance (3.13b)", invariance, ctx["wp"], uses=zs)
    for i in ctx["inputs"]:
        def inp(v, i=i):                                       # (3.13c)
            Z = Zk(v)
            return _bound(np.full((K, 1, 1), ctx["umax"][i] ** 2), FS[:, i:i + 1, :] @ Z, Z)
        prob.add_psd(f"input bound (3.13c) {ctx['input_names'][i]}", inp, ctx["wk"], uses=zs)
    if ctx["xbar"]:                                            # (3.13d): xbar_j^2 - e_j Z e_j' >= 0
        prob.add_nonneg("state bound (3.13d)",
                        lambda v: np.concatenate([xb ** 2 - np.einsum("c,kcd,d->k", S[j], Zk(v), S[j])
                                                  for j, xb in ctx["xbar"].items()]),
                        [{**w, "state": ctx["state_names"][j]} for j in ctx["xbar"] for w in ctx["wk"]], uses=zs)
    # Remark 3.4: max min_k log det Z(rho_k) (geomean = exp(log det / n): the same maximizer)
    shift = 2.0 * np.linalg.slogdet(S)[1]
    prob.add_logdet("terminal region", Zk, lambda v: np.full(K, v["s"] - shift), ctx["wk"], uses=zs + ["s"])
    prob.set_objective(lambda v: -v["s"], uses=["s"])
    return prob, lambda v: list(S @ _stack(v, "Z", nb) @ S.T)


def _region_objective(ctx, Zc):
    """min_k log det Z(rho_k): the objective of (3.13) at the Z coefficients Zc."""
    return float(min(np.linalg.slogdet(Zk)[1] for Zk in _at(ctx["bv"], np.array(Zc))))


def _sqrt_pair(M):
    """Symmetric M^1/2 and M^-1/2 of a stack of positive definite matrices (..., n, n)."""
    w, V = np.linalg.eigh(0.5 * (M + _T(M)))
    w = np.maximum(w, 1e-300)
    return (V * np.sqrt(w)[..., None, :]) @ _T(V), (V / np.sqrt(w)[..., None, :]) @ _T(V)


def _gain_native(ctx, Yc, Zc, margin):
    """Refinement step (a) natively (see :func:`_gain_cvxpy`): min eta over F_i with Y, Z
    fixed.  Y and Z are data here, so every LMI is multiplied by the congruence that turns
    them into I at its own point (exact, the margin term transformed with it):
    (3.12b) by blockdiag(Y^-1/2, Y(rho+)^-1/2, I, I), (3.13b) by blockdiag(Z^-1/2, Z(rho+)^-1/2),
    (3.13c) by diag(1, Z^-1/2); on the ADIP Clarabel stops on the untransformed data.
    Returns (problem, values -> (F coefficients, eta))."""
    n, m, nb, K, idx = ctx["n"], ctx["m"], ctx["bas"].size, len(ctx["pts"]), ctx["idx"]
    r, P = ctx["L"].shape[0], len(idx)
    lay = Layout()
    fs = [lay.full(f"F{i}", (m, n)) for i in range(nb)]
    lay.scalar("eta")
    (Yh, Yi), (Ynh, Yni) = _sqrt_pair(_at(ctx["bv"], np.array(Yc))), _sqrt_pair(_at(ctx["bn"], np.array(Yc)))
    (Zh, Zi), (Znh, Zni) = _sqrt_pair(_at(ctx["bv"], np.array(Zc))), _sqrt_pair(_at(ctx["bn"], np.array(Zc)))
    Fk = lambda v: _at(ctx["bv"], _stack(v, "F", nb))  # noqa: E731
    A, B = ctx["As"][idx], ctx["Bs"][idx]
    O = lambda a, b: np.zeros((P, a, b))  # noqa: E731
    I = lambda a: np.broadcast_to(np.eye(a), (P, a, a))  # noqa: E731
    mY = margin * np.block([[Yi[idx] @ Yi[idx], O(n, n), O(n, r), O(n, m)], [O(n, n), Yni @ Yni, O(n, r), O(n, m)],
                            [O(r, n), O(r, n), I(r), O(r, m)], [O(m, n), O(m, n), O(m, r), I(m)]])
    mZ = margin * np.block([[Zi[idx] @ Zi[idx], O(n, n)], [O(n, n), Zni @ Zni]])
    prob = ConicProblem(lay)

    def decrease(v):                                           # (3.12b), Y fixed, congruence
        G = Yh[idx]
        F = Fk(v)[idx]
        PhiG, LG, RG = Yni @ (A @ G + B @ F @ G), ctx["L"] @ G, ctx["Rh"] @ F @ G
        return np.block([[I(n), _T(PhiG), _T(LG), _T(RG)], [PhiG, I(n), O(n, r), O(n, m)],
                         [LG, O(r, n), I(r), O(r, m)], [RG, O(m, n), O(m, r), I(m)]]) - mY

    def invariance(v):                                         # (3.13b), Z fixed, congruence
        PhiG = Zni @ (A + B @ Fk(v)[idx]) @ Zh[idx]
        return np.block([[I(n), _T(PhiG)], [PhiG, I(n)]]) - mZ
    prob.add_psd("decrease (3.12b)", decrease, ctx["wp"], uses=fs)
    prob.add_psd("invariance (3.13b)", invariance, ctx["wp"], uses=fs)
    for i in ctx["inputs"]:
        def inp(v, i=i):                                       # (3.13c) scaled by eta, congruence
            return _bound(np.full((K, 1, 1), v["eta"] * ctx["umax"][i] ** 2), Fk(v)[:, i:i + 1, :] @ Zh,
                          np.broadcast_to(np.eye(n), (K, n, n)))
        prob.add_psd(f"input bound (3.13c) {ctx['input_names'][i]}", inp, ctx["wk"], uses=fs + ["eta"])
    prob.set_objective(lambda v: v["eta"], uses=["eta"])
    return prob, lambda v: ([v[f"F{i}"] for i in range(nb)], float(v["eta"]))


def _lyapunov_native(ctx, Fp, margin):
    """(3.12) with F fixed natively (see :func:`_lyapunov_cvxpy`): max gamma with (3.12b) >=
    (gamma + margin) I and Y >= gamma I.  Returns (problem, values -> Y coefficients or None
    when gamma <= 0)."""
    n, nb, K, idx = ctx["n"], ctx["bas"].size, len(ctx["pts"]), ctx["idx"]
    lay = Layout()
    ys = [lay.sym(f"Y{i}", n) for i in range(nb)]
    lay.scalar("t")
    Yk = lambda v: _at(ctx["bv"], _stack(v, "Y", nb))  # noqa: E731
    prob = ConicProblem(lay)

    def decrease(v):                                           # (3.12b), F fixed
        Y = Yk(v)[idx]
        M = _decrease(ctx, Y, _at(ctx["bn"], _stack(v, "Y", nb)), Fp[idx] @ Y)
        return M - v["t"] * np.eye(M.shape[-1])
    prob.add_psd("decrease (3.12b)", decrease, ctx["wp"], margin=margin, uses=ys + ["t"])
    prob.add_psd("Y >= gamma I (3.12c)", lambda v: Yk(v) - v["t"] * np.eye(n), ctx["wk"], uses=ys + ["t"])
    prob.add_nonneg("gamma cap", lambda v: np.atleast_1d(1e6 - v["t"]), [{"cap": 1e6}], uses=["t"])
    prob.set_objective(lambda v: -v["t"], uses=["t"])
    return prob, lambda v: [v[f"Y{i}"] for i in range(nb)] if v["t"] > 0 else None


def _sqrt_psd(M):
    """Symmetric square root of a positive semidefinite matrix (eigenvalues clipped at 1e-12 of
    the largest)."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    w = np.maximum(w, 1e-12 * max(w.max(), 1e-300))
    return (V * np.sqrt(w)) @ V.T


def _center_scaling(ctx, Zc):
    """S = Z(rho_c)^1/2 at the box centre: the change of variables Z = S Z' S' of
    :func:`_region_native` that makes Z' of order one."""
    c = np.asarray(ctx["center"], float)[None]
    return _sqrt_psd(np.einsum("i,irc->rc", ctx["bas"](c)[0], np.array(Zc)))


def _coarse_scaling(model, ctx, Ys, Xs, margin, bound_margin):
    """The region problem (3.13) on the 3-per-axis grid with F = X Y^-1 of step 1 there, for
    the scaling S of the full-grid problem (None when it fails or the grid is not finer)."""
    box = param_box(model)
    pts = make_grid(box, 3)
    if len(pts) >= len(ctx["pts"]):
        return None
    cc = context(model, pts, ctx["bas"], solver=ctx["solver"], bound_margin=bound_margin)
    Yp, Xp = _at(cc["bv"], np.array(Ys)), _at(cc["bv"], np.array(Xs))
    F = _T(np.linalg.solve(Yp, _T(Xp)))
    try:
        prob, unpack = _region_native(cc, F, margin)
        z, _ = prob.solve(solver=ctx["solver"], fallback=False)
    except (ValueError, np.linalg.LinAlgError, ImportError):
        return None
    return None if z is None else _center_scaling(ctx, unpack(prob.values(z)))


def _step(ctx, native_build, cvxpy_solve, *args):
    """One LMI problem of the route: assembled natively and solved by Clarabel, then SCS
    (with the fallback notice and the conditioning line); by cvxpy when the native path gives
    no point (a clean infeasibility is final).  Returns (values or None, provenance, the native
    problem or None)."""
    say, prob = ctx["say"], None
    if ctx["native"]:
        try:
            prob, unpack = native_build(ctx, *args)
            prob.describe(**ctx["describe"])
            z, info = prob.solve(solver=ctx["solver"], say=say, stop_on_infeasible=True)
            info = {**{k: info[k] for k in ("name", "version", "status", "time_s", "iterations", "assembly_time_s",
                                            "attempts", "size")}, "backend": "native"}
            if z is not None or info["status"] == "infeasible":
                return (None if z is None else unpack(prob.values(z))), info, prob
        except (ValueError, np.linalg.LinAlgError, ImportError) as exc:   # assembly trouble: the cvxpy path
            info = {"name": ctx["solver"], "status": f"solver error: {str(exc)[:160]}", "backend": "native"}
        say("  native assembly: " + fallback_notice(info["name"], info["status"], "the cvxpy path"))
    vals, cinfo = cvxpy_solve(ctx, *args)
    return vals, cinfo, prob


def _region_cvxpy(ctx, F_pts, margin, S=None):
    """(3.13) with F fixed at the grid points, by cvxpy (the fallback path): returns the Z
    coefficients (scaled) and the solver's provenance (``S`` is the native path's)."""
    n, nb = ctx["n"], ctx["bas"].size
    Zc = [cp.Variable((n, n), symmetric=True, name=f"Z{i}") for i in range(nb)]
    s = cp.Variable(name="s")
    cons = []
    Zk = [_pd_expr(Zc, b) for b in ctx["bv"]]
    for p in range(len(ctx["rho"])):
        k = ctx["idx"][p]
        Phi = ctx["As"][k] + ctx["Bs"][k] @ F_pts[k]
        Zn = _pd_expr(Zc, ctx["bn"][p])
        cons.append(sym(cp.bmat([[Zk[k], Zk[k] @ Phi.T], [Phi @ Zk[k], Zn]])) >> margin * np.eye(2 * n))
    for k in range(len(ctx["pts"])):
        for i in ctx["inputs"]:
            FZ = F_pts[k][i:i + 1, :] @ Zk[k]
            cons.append(sym(cp.bmat([[ctx["umax"][i] ** 2 * np.ones((1, 1)), FZ], [FZ.T, Zk[k]]])) >> 0)
        for j, xb in ctx["xbar"].items():
            cons.append(Zk[k][j, j] <= xb ** 2)
        cons.append(cp.log_det(Zk[k]) >= s)
    prob = cp.Problem(cp.Maximize(s), cons)
    info = solve(prob, solver=ctx["solver"], say=ctx.get("say"), fallback=ctx.get("cvxpy_fallback", True))
    if not ok_status(info["status"]):
        return None, info
    return [np.asarray(Z.value) for Z in Zc], info


def _gain_cvxpy(ctx, Yc, Zc, margin):
    """Refinement step (a) by cvxpy (the fallback path): F(rho) = sum_i b_i F_i with Y and Z fixed, so (3.12b), (3.13b) and
    (3.13c) are linear in F.  Minimize eta with F_i Z F_i' <= eta u_i,max^2: the least aggressive
    gain that keeps Z invariant and P = Y^-1 decreasing; eta < 1 leaves room for a larger Z."""
    n, m, nb = ctx["n"], ctx["m"], ctx["bas"].size
    L, Rh = ctx["L"], ctx["Rh"]
    r = L.shape[0]
    Fc = [cp.Variable((m, n), name=f"F{i}") for i in range(nb)]
    eta = cp.Variable(name="eta")
    cons = []
    Yk = [sum(b * C for b, C in zip(bb, Yc)) for bb in ctx["bv"]]
    Zk = [sum(b * C for b, C in zip(bb, Zc)) for bb in ctx["bv"]]
    Fk = [_pd_expr(Fc, b) for b in ctx["bv"]]
    for p in range(len(ctx["rho"])):
        k = ctx["idx"][p]
        A, B = ctx["As"][k], ctx["Bs"][k]
        Yn = sum(b * C for b, C in zip(ctx["bn"][p], Yc))
        Zn = sum(b * C for b, C in zip(ctx["bn"][p], Zc))
        PhiY = A @ Yk[k] + B @ Fk[k] @ Yk[k]
        FY = Fk[k] @ Yk[k]
        M = cp.bmat([[Yk[k], PhiY.T, (L @ Yk[k]).T, (Rh @ FY).T],
                     [PhiY, Yn, np.zeros((n, r)), np.zeros((n, m))],
                     [L @ Yk[k], np.zeros((r, n)), np.eye(r), np.zeros((r, m))],
                     [Rh @ FY, np.zeros((m, n)), np.zeros((m, r)), np.eye(m)]])
        cons.append(sym(M) >> margin * np.eye(M.shape[0]))            # (3.12b), Y fixed
        PhiZ = A @ Zk[k] + B @ Fk[k] @ Zk[k]
        cons.append(sym(cp.bmat([[Zk[k], PhiZ.T], [PhiZ, Zn]])) >> margin * np.eye(2 * n))   # (3.13b), Z fixed
    for k in range(len(ctx["pts"])):
        for i in ctx["inputs"]:
            FZ = Fk[k][i:i + 1, :] @ Zk[k]
            cons.append(sym(cp.bmat([[cp.reshape(eta * ctx["umax"][i] ** 2, (1, 1), order="C"), FZ],
                                     [FZ.T, Zk[k]]])) >> 0)              # (3.13c) scaled by eta
    prob = cp.Problem(cp.Minimize(eta), cons)
    info = solve(prob, solver=ctx["solver"], say=ctx.get("say"), fallback=ctx.get("cvxpy_fallback", True))
    if not ok_status(info["status"]) or eta.value is None:
        return None, info
    info["eta"] = float(eta.value)
    return ([np.asarray(F.value) for F in Fc], float(eta.value)), info


def _volume(ctx, Zc_s):
    Tx = np.diag(ctx["tx"])
    Z = np.einsum("ki,irc->krc", ctx["bv"], np.array([Tx @ Z @ Tx for Z in Zc_s]))
    return float(np.min(ellipsoid_volume(Z)))


def context(model, pts, bas, solver="CLARABEL", say=None, bound_margin=1e-6):
    """The data every LMI problem of the route shares, in lpvcert's scaled coordinates
    x = Tx x_s, u = Tu u_s (lpvcert.synthesis._lmi.scaling).

    Parameters
    ----------
    model : StateSpaceModel
        The qLPV model.
    pts : ndarray
        Synthesis points (K, n_rho).
    bas : Basis
        The basis of Y, Z, F.
    solver : str
        The first solver.
    say : callable, optional
        Progress lines.
    bound_margin : float
        Relative shrink of u_max and xbar.

    Returns
    -------
    dict
        Scaled A, B at the points, the rate pairs (rho, rho_next, idx), basis values, the cost
        factors L, R^1/2, the bounds, names and the conditioning context.
    """
    n, m = model.n, model.m
    box = param_box(model)
    tx, tu = scaling(model, box.center)
    Tx, Tu = np.diag(tx), np.diag(tu)
    if not bas.is_constant and box.dim and _is_affine(bas):
        # (3.12b), (3.13b) are affine in Y(rho+), Z(rho+), hence in rho+: the vertices of
        # (rho + V) intersected with P cover every admissible rho+ (as in Corollary 3.1)
        rho, rho_next, idx = vertex_pairs(pts, box, model.rate_set)
    else:
        rho, rho_next, idx = rate_pairs(pts, box, model.rate_set, constant=bas.is_constant)
    A, B = model.AB(pts)
    umax = model.symmetric_input_bounds()
    return {"n": n, "m": m, "bas": bas, "pts": pts, "rho": rho, "idx": idx, "solver": solver,
            "say": say or (lambda s: None), "bv": bas(pts), "bn": bas(rho_next), "tx": tx, "tu": tu,
            "As": A / tx[None, :, None] * tx[None, None, :], "Bs": B / tx[None, :, None] * tu[None, None, :],
            "L": chol_factor(model.Q) @ Tx, "Rh": np.linalg.cholesky(model.R).T @ Tu,
            # bounds imposed with a relative shrink (strictness by explicit margins)
            "umax": umax / tu * (1 - bound_margin), "inputs": [i for i in range(m) if np.isfinite(umax[i])],
            "xbar": {j: xb / tx[j] * (1 - bound_margin) for j, xb in model.scheduled_state_bounds().items()},
            "input_names": list(model.inputs), "state_names": list(model.states), "native": NATIVE,
            "wp": [{"rho": rho[p].tolist(), "rho_next": rho_next[p].tolist()} for p in range(len(rho))],
            "wk": [{"rho": q.tolist()} for q in pts], "center": box.center,
            "describe": {"model": model, "points": pts, "state_scale": tx},
            # the native path tries both solvers itself: its cvxpy fallback then only Clarabel
            "cvxpy_fallback": not NATIVE}


def synthesize(model, grid=5, basis="constant", points=None, margin=1e-7, bound_margin=1e-6,
               solver="CLARABEL", progress=None, refine=True, max_passes=8, tol=1e-3, **unused):
    """Theorem 3.2 by the sequential route and the alternating refinement (module doc).

    Parameters
    ----------
    model : StateSpaceModel
        The qLPV model.
    grid : int
        Points per parameter axis (vertices included), unless ``points`` are given.
    basis : str or list of str
        Basis of Y, X, Z, F ("constant", "affine" or expressions).
    points : array_like, optional
        Explicit synthesis points (K, n_rho).
    margin : float
        Absolute margin of the LMIs (3.12b), (3.13b) (scaled coordinates).
    bound_margin : float
        Relative shrink of u_max and xbar in (3.13c), (3.13d).
    solver : {"CLARABEL", "SCS"}
        The first solver (the other is the fallback).
    progress : callable, optional
        Receives progress lines, fallback notices and conditioning lines.
    refine : bool
        Run the alternating refinement after the sequential route.
    max_passes : int
        Refinement passes at most.
    tol : float
        Stop refining when the volume grows by less than this (relative).

    Returns
    -------
    SynthesisOutcome
        settings, result (Y, X, Z, F, volumes, refinement history), solver provenance (one
        entry per LMI problem in ``steps``, with its backend).
    """
    if unused:
        raise TypeError(f"Theorem 3.2: unknown option(s) {', '.join(unused)}")
    t0 = time.perf_counter()
    say = progress or (lambda s: None)
    n, m = model.n, model.m
    box = param_box(model)
    pts = np.atleast_2d(np.asarray(points, float)) if points is not None else make_grid(box, grid)
    bas = make_basis(basis, model.parameters, box)

    # an unstable mode the input cannot reach makes (3.12b) infeasible at that point, but max t
    # then returns a Y that is singular to the solver's tolerance: say so before step 1
    mc = model_conditioning(model, pts)
    if mc["stab_margin"] is not None and mc["stab_margin"] < 1e-9:
        where = {"rho": list(mc["stab_at"])}
        raise SynthesisError(
            f"Theorem 3.2: (A, B) is not stabilizable at rho = {mc['stab_at']} (PBH margin {mc['stab_margin']:.1e}): "
            "the feasibility problem (3.12) cannot hold there",
            diagnosis=f"decrease (3.12b) infeasible at {where}: an unstable mode is not reachable from the input "
                      "(PBH test); shrink the parameter box or change the model")
    # 1. feasibility problem (3.12), X = F Y
    say("Theorem 3.2: step 1, feasibility problem (3.12)")
    feas = corollary_synthesize(model, points=pts, basis=basis, objective="max-t", margin=margin, solver=solver)
    for att in feas.solver.get("attempts", []):      # Corollary 3.1's solve keeps its lines: show them
        shown = att.get("status") not in ("optimal", "optimal_inaccurate") or att.get("residual", 0.0) > 1e-6
        if att.get("conditioning") and shown:
            say("  " + att["conditioning"])
    Y_basis, Yc = feas.result["Y"]["basis"], np.array(feas.result["Y"]["coefficients"])
    Xc = np.array(feas.result["X"]["coefficients"])

    ctx = context(model, pts, bas, solver=solver, say=say, bound_margin=bound_margin)
    tx, tu, rho = ctx["tx"], ctx["tu"], ctx["rho"]
    Tx, Tu = np.diag(tx), np.diag(tu)
    umax = model.symmetric_input_bounds()
    Tx_inv, Tu_inv = np.diag(1 / tx), np.diag(1 / tu)
    Ys = [Tx_inv @ Y @ Tx_inv for Y in Yc]                    # scaled coordinates
    Xs = [Tu_inv @ X @ Tx_inv for X in Xc]

    # 2. F(rho) = X(rho) Y(rho)^-1 at the grid points (scaled)
    def F_from_XY(Ys, Xs):
        Yp = np.einsum("ki,irc->krc", ctx["bv"], np.array(Ys))
        Xp = np.einsum("ki,irc->krc", ctx["bv"], np.array(Xs))
        return np.swapaxes(np.linalg.solve(Yp, np.swapaxes(Xp, 1, 2)), 1, 2)

    F_pts = F_from_XY(Ys, Xs)
    # 3. terminal region problem (3.13)
    say("Theorem 3.2: step 2, terminal region problem (3.13)")
    S0 = _coarse_scaling(model, ctx, Ys, Xs, margin, bound_margin) if ctx["native"] else None
    Zs, info, region = _step(ctx, _region_native, _region_cvxpy, F_pts, margin, S0)
    if Zs is None:
        say("  infeasible or failed: diagnosing with a slack-relaxed re-solve")
        diagnosis = (diagnose_conic(region, solver) if region is not None else
                     "with F from (3.12) no invariant ellipsoid satisfies the input and state bounds on this grid; "
                     "try Corollary 3.1 or a smaller parameter box")
        raise SynthesisError(f"Theorem 3.2: the terminal region problem (3.13) is {info['status']}",
                             diagnosis=diagnosis)
    vol = _volume(ctx, Zs)
    log = [f"sequential: volume {vol:.6g}"]
    say(f"  sequential result: terminal-region volume {vol:.6g}")
    history = [{"pass": 0, "volume": vol}]
    Fc_s = None        # F on the basis (scaled), once refinement has chosen one
    solve_info = [feas.solver, info]

    # 4. alternating refinement
    if refine:
        Yint, yinfo, _ = _step(ctx, _lyapunov_native, _lyapunov_cvxpy, F_pts, margin)
        solve_info.append(yinfo)
        Ywork = Yint if Yint is not None else Ys
        for it in range(1, max_passes + 1):
            gain_eta, finfo, _ = _step(ctx, _gain_native, _gain_cvxpy, Ywork, Zs, margin)
            if gain_eta is None or gain_eta[1] > 1 - 1e-6:
                log.append(f"pass {it}: the gain step finds no less aggressive F ({finfo['status']}); stop")
                break
            Fnew = gain_eta[0]
            Fp = np.einsum("ki,irc->krc", ctx["bv"], np.array(Fnew))
            # (b) re-solve (3.12) for Y with F fixed (feasibility only: keep the old Y if it fails)
            Ynew, yinfo, _ = _step(ctx, _lyapunov_native, _lyapunov_cvxpy, Fp, margin)
            Znew, zinfo, _ = _step(ctx, _region_native, _region_cvxpy, Fp, margin, _center_scaling(ctx, Zs))
            if Znew is None or Ynew is None:
                log.append(f"pass {it}: re-solve with the new F failed; stop")
                break
            vnew = _volume(ctx, Znew)
            history.append({"pass": it, "volume": vnew})
            log.append(f"pass {it}: volume {vnew:.6g}")
            say(f"  refinement pass {it}: volume {vnew:.6g}")
            solve_info += [finfo, yinfo, zinfo]
            if vnew < vol * (1 - 1e-6):
                log.append(f"pass {it}: volume decreased numerically; keeping the previous pass")
                break
            gain = (vnew - vol) / max(vol, 1e-300)
            Ys, Zs, Fc_s, vol = Ynew, Znew, Fnew, vnew
            Ywork = Ynew
            if gain < tol:
                break

    # back to the original coordinates
    Yc_o = [Tx @ Y @ Tx for Y in Ys]
    Zc_o = [Tx @ Z @ Tx for Z in Zs]
    if Fc_s is None:
        # F = X Y^-1 exactly from the feasibility problem
        F_field = None
        X_field = encode_pd(Y_basis, [Tu @ X @ Tx for X in Xs])
    else:
        Fc_o = [Tu @ F @ Tx_inv for F in Fc_s]
        F_field = encode_pd(bas.strings, Fc_o)
        prod_basis, prod_coeffs = _product_basis(bas, Fc_o, Yc_o)
        X_field = encode_pd(prod_basis, prod_coeffs)
    Yp = np.einsum("ki,irc->krc", ctx["bv"], np.array(Yc_o))
    ev = np.linalg.eigvalsh(Yp)
    Zp = np.einsum("ki,irc->krc", ctx["bv"], np.array(Zc_o))
    vols = ellipsoid_volume(Zp)
    xb = model.scheduled_state_bounds()
    result = {"Y": encode_pd(bas.strings, Yc_o), "X": X_field, "Z": encode_pd(bas.strings, Zc_o),
              "u_max": umax.tolist(), "xbar": {"states": sorted(xb), "values": [xb[j] for j in sorted(xb)]},
              "sigma_max_P": float((1 / ev[:, 0]).max()), "cond_P": float((ev[:, -1] / ev[:, 0]).max()),
              "volume_min": float(vols.min()), "volume_at": pts[int(np.argmin(vols))].tolist(),
              "volume_sequential": history[0]["volume"], "refinement": history,
              "rate_pairs": not bas.is_constant}
    if F_field is not None:
        result["F"] = F_field
    settings = {"grid": None if points is not None else int(grid), "grid_points": pts.tolist(),
                "basis": basis if isinstance(basis, str) else list(basis), "margin": margin, "solver": solver,
                "bound_margin": bound_margin, "refine": refine, "max_passes": max_passes, "tol": tol, "rate_set": model.rate_set.tolist(),
                "scaling": {"Tx": tx.tolist(), "Tu": tu.tolist()}}
    total = time.perf_counter() - t0
    solver_info = {"name": solve_info[-1]["name"], "version": solve_info[-1].get("version"),
                   "status": solve_info[-1]["status"], "time_s": total,
                   "iterations": solve_info[-1].get("iterations"), "steps": [
                       {k: s.get(k) for k in ("name", "status", "time_s", "iterations", "backend") if k in s}
                       for s in solve_info]}
    if all(s.get("backend") == "native" for s in solve_info[1:]):
        solver_info["backend"] = "native"
    summary = {"volume_min": result["volume_min"], "volume_sequential": result["volume_sequential"],
               "passes": len(history) - 1, "sigma_max_P": result["sigma_max_P"], "cond_P": result["cond_P"],
               "time_s": total, "points": len(pts), "pairs": len(rho)}
    return SynthesisOutcome(None, settings, result, solver_info, summary, log)


def _lyapunov_cvxpy(ctx, Fp, margin):
    """By cvxpy (the fallback path): (3.12) with F fixed, an LMI in Y(rho): maximize the common margin gamma of (3.12b) and of
    Y >= gamma I (scaled coordinates), i.e. a Y in the interior, which leaves the next gain step
    room to move F (a Y at max t pins F to the LQR-like gain)."""
    n, m, nb = ctx["n"], ctx["m"], ctx["bas"].size
    L, Rh = ctx["L"], ctx["Rh"]
    r = L.shape[0]
    Yc = [cp.Variable((n, n), symmetric=True) for _ in range(nb)]
    t = cp.Variable()
    Yk = [_pd_expr(Yc, b) for b in ctx["bv"]]
    cons = [t <= 1e6]
    for p in range(len(ctx["rho"])):
        k = ctx["idx"][p]
        Phi = ctx["As"][k] + ctx["Bs"][k] @ Fp[k]
        Yn = _pd_expr(Yc, ctx["bn"][p])
        FY = Fp[k] @ Yk[k]
        M = cp.bmat([[Yk[k], (Phi @ Yk[k]).T, (L @ Yk[k]).T, (Rh @ FY).T],
                     [Phi @ Yk[k], Yn, np.zeros((n, r)), np.zeros((n, m))],
                     [L @ Yk[k], np.zeros((r, n)), np.eye(r), np.zeros((r, m))],
                     [Rh @ FY, np.zeros((m, n)), np.zeros((m, r)), np.eye(m)]])
        cons.append(sym(M) >> (t + margin) * np.eye(M.shape[0]))
    for k in range(len(ctx["pts"])):
        cons.append(Yk[k] >> t * np.eye(n))
    prob = cp.Problem(cp.Maximize(t), cons)
    info = solve(prob, solver=ctx["solver"], say=ctx.get("say"), fallback=ctx.get("cvxpy_fallback", True))
    if not ok_status(info["status"]) or t.value is None or t.value <= 0:
        return None, info
    return [np.asarray(Y.value) for Y in Yc], info


def _product_basis(bas: Basis, Fc, Yc):
    """X(rho) = F(rho) Y(rho) = sum_{i<=j} b_i b_j (F_i Y_j + F_j Y_i for i<j) on the product basis."""
    import sympy as sp
    strings, coeffs = [], []
    nb = bas.size
    for i in range(nb):
        for j in range(i, nb):
            e = sp.expand(bas.exprs[i] * bas.exprs[j])
            C = Fc[i] @ Yc[j] if i == j else Fc[i] @ Yc[j] + Fc[j] @ Yc[i]
            strings.append(sp.sstr(e, full_prec=True))
            coeffs.append(C)
    return strings, coeffs
