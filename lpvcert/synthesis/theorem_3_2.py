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
"""
from __future__ import annotations

import time

import cvxpy as cp
import numpy as np

from ..certificate import encode_pd
from ..params import Basis, grid as make_grid, make_basis, param_box, rate_pairs
from . import SynthesisError, SynthesisOutcome
from ._lmi import chol_factor, ok_status, scaling, solve, sym
from .corollary_3_1 import ellipsoid_volume, synthesize as corollary_synthesize


def _pd_expr(coeffs, b):
    out = None
    for bi, C in zip(b, coeffs):
        if bi == 0.0:
            continue
        term = C if bi == 1.0 else float(bi) * C
        out = term if out is None else out + term
    return out if out is not None else 0 * coeffs[0]


def _region_problem(ctx, F_pts, margin):
    """(3.13) with F fixed at the grid points: returns Z coefficients (scaled) and the objective."""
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
    info = solve(prob, solver=ctx["solver"], say=ctx.get("say"))
    if not ok_status(info["status"]):
        return None, info
    return [np.asarray(Z.value) for Z in Zc], info


def _gain_problem(ctx, Yc, Zc, margin):
    """Refinement step (a): F(rho) = sum_i b_i F_i with Y and Z fixed, so (3.12b), (3.13b) and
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
    info = solve(prob, solver=ctx["solver"], say=ctx.get("say"))
    if not ok_status(info["status"]) or eta.value is None:
        return None, info
    info["eta"] = float(eta.value)
    return [np.asarray(F.value) for F in Fc], info


def _volume(ctx, Zc_s):
    Tx = np.diag(ctx["tx"])
    Z = np.einsum("ki,irc->krc", ctx["bv"], np.array([Tx @ Z @ Tx for Z in Zc_s]))
    return float(np.min(ellipsoid_volume(Z)))


def synthesize(model, grid=5, basis="constant", points=None, margin=1e-7, bound_margin=1e-6,
               solver="CLARABEL", progress=None, refine=True, max_passes=8, tol=1e-3, **unused):
    if unused:
        raise TypeError(f"theorem-3.2: unknown option(s) {', '.join(unused)}")
    t0 = time.perf_counter()
    say = progress or (lambda s: None)
    n, m = model.n, model.m
    box = param_box(model)
    pts = np.atleast_2d(np.asarray(points, float)) if points is not None else make_grid(box, grid)
    bas = make_basis(basis, model.parameters, box)

    # 1. feasibility problem (3.12), X = F Y
    say("theorem-3.2: step 1, feasibility problem (3.12)")
    feas = corollary_synthesize(model, points=pts, basis=basis, objective="max-t", margin=margin, solver=solver)
    Y_basis, Yc = feas.result["Y"]["basis"], np.array(feas.result["Y"]["coefficients"])
    Xc = np.array(feas.result["X"]["coefficients"])

    tx, tu = scaling(model, box.center)
    Tx, Tu = np.diag(tx), np.diag(tu)
    rho, rho_next, idx = rate_pairs(pts, box, model.rate_set, constant=bas.is_constant)
    A, B = model.AB(pts)
    umax = model.symmetric_input_bounds()
    ctx = {"n": n, "m": m, "bas": bas, "pts": pts, "rho": rho, "idx": idx, "solver": solver, "say": say,
           "bv": bas(pts), "bn": bas(rho_next), "tx": tx,
           "As": A / tx[None, :, None] * tx[None, None, :], "Bs": B / tx[None, :, None] * tu[None, None, :],
           "L": chol_factor(model.Q) @ Tx, "Rh": np.linalg.cholesky(model.R).T @ Tu,
           # bounds imposed with a relative shrink (strictness by explicit margins)
           "umax": umax / tu * (1 - bound_margin), "inputs": [i for i in range(m) if np.isfinite(umax[i])],
           "xbar": {j: xb / tx[j] * (1 - bound_margin) for j, xb in model.scheduled_state_bounds().items()}}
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
    say("theorem-3.2: step 2, terminal region problem (3.13)")
    Zs, info = _region_problem(ctx, F_pts, margin)
    if Zs is None:
        raise SynthesisError(f"theorem-3.2: the terminal region problem (3.13) is {info['status']}",
                             diagnosis="with F from (3.12) no invariant ellipsoid satisfies the input and state "
                                       "bounds on this grid; try corollary-3.1 or a smaller parameter box")
    vol = _volume(ctx, Zs)
    log = [f"sequential: volume {vol:.6g}"]
    say(f"  sequential result: terminal-region volume {vol:.6g}")
    history = [{"pass": 0, "volume": vol}]
    Fc_s = None        # F on the basis (scaled), once refinement has chosen one
    solve_info = [feas.solver, info]

    # 4. alternating refinement
    if refine:
        Yint = _lyapunov_for_F(ctx, F_pts, margin)
        Ywork = Yint if Yint is not None else Ys
        for it in range(1, max_passes + 1):
            Fnew, finfo = _gain_problem(ctx, Ywork, Zs, margin)
            if Fnew is None or finfo["eta"] > 1 - 1e-6:
                log.append(f"pass {it}: the gain step finds no less aggressive F ({finfo['status']}); stop")
                break
            Fp = np.einsum("ki,irc->krc", ctx["bv"], np.array(Fnew))
            # (b) re-solve (3.12) for Y with F fixed (feasibility only: keep the old Y if it fails)
            Ynew = _lyapunov_for_F(ctx, Fp, margin)
            Znew, zinfo = _region_problem(ctx, Fp, margin)
            if Znew is None or Ynew is None:
                log.append(f"pass {it}: re-solve with the new F failed; stop")
                break
            vnew = _volume(ctx, Znew)
            history.append({"pass": it, "volume": vnew})
            log.append(f"pass {it}: volume {vnew:.6g}")
            say(f"  refinement pass {it}: volume {vnew:.6g}")
            solve_info += [finfo, zinfo]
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
                       {k: s.get(k) for k in ("name", "status", "time_s", "iterations")} for s in solve_info]}
    summary = {"volume_min": result["volume_min"], "volume_sequential": result["volume_sequential"],
               "passes": len(history) - 1, "sigma_max_P": result["sigma_max_P"], "cond_P": result["cond_P"],
               "time_s": total, "points": len(pts), "pairs": len(rho)}
    return SynthesisOutcome(None, settings, result, solver_info, summary, log)


def _lyapunov_for_F(ctx, Fp, margin):
    """(3.12) with F fixed, an LMI in Y(rho): maximize the common margin gamma of (3.12b) and of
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
    info = solve(prob, solver=ctx["solver"], say=ctx.get("say"))
    if not ok_status(info["status"]) or t.value is None or t.value <= 0:
        return None
    return [np.asarray(Y.value) for Y in Yc]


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
