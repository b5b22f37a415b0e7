"""Sampled checks of the terminal controller's own closed loop (state space).

The grid conditions of Theorem 3.1 hold "for all rho in P, drho in V".  Whether the closed loop
x+ = (A(rho) + B(rho) F(rho)) x, rho = varrho(x, u), actually keeps rho in P and its parameter
changes in V is a property of the trajectories, which the LMIs do not see (INDEX.md, last
rough edge).  Here states are sampled in and on the terminal ellipsoids and mapped forward:

* containment (condition 6, every parameter): x in X(rho) for a grid rho  =>  varrho(x, u) in P;
* rate consistency: for terminal states (rho(x) in P and x in X(rho(x))) the realized change
  rho(x+) - rho(x) lies in the rate set V;
* closed loop: along the same steps, the realized decrease V(x) - V(x+) >= l(x, u) and the
  realized contraction x+' W(rho+) x+ <= x' W(rho) x, with rho+ = rho(x+) in P.
"""
from __future__ import annotations

import numpy as np
import sympy as sp

from ._linalg import quad, safe_cholesky, tr


# ------------------------------------------------------------------ sampling
def base_directions(n, count=None, seed=0):
    """Unit vectors: equi-angular for n = 2, +-e_i and seeded random ones otherwise."""
    if n == 1:
        return np.array([[1.0], [-1.0]])
    if n == 2:
        k = count or 36
        th = 2 * np.pi * np.arange(k) / k
        return np.column_stack([np.cos(th), np.sin(th)])
    eye = np.eye(n)
    rng = np.random.default_rng(seed)
    v = rng.standard_normal((count or 48, n))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return np.vstack([eye, -eye, v])


def extreme_directions(L, F):
    """Per point, the v (|v| = 1) for which x = L v maximizes |x_j| or |F_i x| on the
    ellipsoid {x : x' (L L')^-1 x <= 1}: v = L' c / |L' c| (Lemma 3.2), both signs."""
    n = L.shape[-1]
    C = np.concatenate([np.broadcast_to(np.eye(n), L.shape), tr(F)], axis=2)   # columns c
    V = tr(L) @ C                                                               # (G, n, n+m)
    V = V / np.maximum(np.linalg.norm(V, axis=1, keepdims=True), 1e-300)
    V = tr(V)
    return np.concatenate([V, -V], axis=1)                                      # (G, 2(n+m), n)


def ellipsoid_samples(L, F, scales, directions):
    """x = s L v for every point, direction and scale.  Returns x (N, n), point index,
    scale per sample."""
    G, n = L.shape[0], L.shape[-1]
    D = np.concatenate([np.broadcast_to(directions, (G,) + directions.shape),
                        extreme_directions(L, F)], axis=1)                      # (G, nd, n)
    U = np.einsum("gij,gdj->gdi", L, D)                                         # on the boundary
    s = np.asarray(scales, float)
    X = U[:, :, None, :] * s[None, None, :, None]                               # (G, nd, ns, n)
    gi = np.broadcast_to(np.arange(G)[:, None, None], X.shape[:3]).ravel()
    si = np.broadcast_to(s[None, None, :], X.shape[:3]).ravel()
    return X.reshape(-1, n), gi, si


# ------------------------------------------------------------------ scheduling
def uses_inputs(model):
    us = set(model.u_symbols)
    return any(e.free_symbols & us for e in model.scheduling if isinstance(e, sp.Basic))


def safe_gain(ing, rho):
    """F(rho); where Y(rho) is not positive definite F is 0 and ok is False."""
    if ing.F is not None:
        return ing.F(rho), np.ones(len(rho), bool)
    Y = ing.Y(rho)
    _, ok = safe_cholesky(Y)
    Y = np.where(ok[:, None, None], Y, np.eye(Y.shape[-1]))
    F = tr(np.linalg.solve(Y, tr(ing.X(rho))))
    return np.where(ok[:, None, None], F, 0.0), ok


def scheduled(model, ing, x, iters=50):
    """rho = varrho(x, u) with u = F(rho) x: one evaluation when the scheduling uses states only,
    a fixed-point iteration otherwise.  Returns rho, u, resolved mask."""
    K = x.shape[0]
    rho = model.schedule(x, np.zeros((K, model.m)))
    F, ok = safe_gain(ing, rho)
    u = np.einsum("kij,kj->ki", F, x)
    if not uses_inputs(model):
        return rho, u, ok
    done = np.zeros(K, bool)
    for _ in range(iters):
        new = model.schedule(x, u)
        done = np.all(np.abs(new - rho) <= 1e-12 * (1 + np.abs(rho)), axis=1)
        rho = new
        F, ok = safe_gain(ing, rho)
        u = np.einsum("kij,kj->ki", F, x)
        if done.all():
            break
    return rho, u, ok & done


def box_margin(rho, box, tol=0.0):
    """min_i 1 - |rho_i - c_i| / h_i: 1 at the centre of P, 0 on its boundary, < 0 outside."""
    if box.dim == 0:
        return np.ones(len(rho))
    return np.min(1 - np.abs(rho - box.center) / box.halfwidth, axis=1)


def rate_ratio(drho, rate_set):
    """|drho_i| / bound_i with the bound of the sign of drho_i (0 on unbounded axes).
    Returns (K, n_rho)."""
    if drho.shape[1] == 0:
        return np.zeros_like(drho)
    lo, hi = rate_set[:, 0], rate_set[:, 1]
    pos, neg = np.maximum(drho, 0.0), np.maximum(-drho, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rp = np.where(pos > 0, pos / hi, 0.0)
        rn = np.where(neg > 0, neg / -lo, 0.0)
    return np.where(np.isnan(rp), np.inf, rp) + np.where(np.isnan(rn), np.inf, rn)


# ------------------------------------------------------------------ the checks
def closed_loop_checks(ing, model, box, rho_grid, tol, scales=None, directions=None, seed=0):
    """Sampled containment, rate consistency and closed-loop decrease/contraction.

    Returns {"containment": raw, "rate_consistency": raw, "closed_loop": raw} where each raw
    entry has the per-sample margins and where-dicts (the caller turns them into conditions)."""
    n = model.n
    Zg = ing.Z_at(rho_grid)
    Lg, okg = safe_cholesky(Zg)
    Fg, okf = safe_gain(ing, rho_grid)
    keep = okg & okf
    Lg, Fg, rho_grid = Lg[keep], Fg[keep], rho_grid[keep]
    if scales is None:
        scales = (0.25, 0.5, 0.75, 0.9, 1.0) + (() if ing.is_constant else (1.1, 1.25, 1.5))
    dirs = base_directions(n, directions, seed)
    x, gi, si = ellipsoid_samples(Lg, Fg, scales, dirs)

    rho_x, u, resolved = scheduled(model, ing, x)
    inside_P = box_margin(rho_x, box)

    # containment: x in X(rho_g) (s <= 1) must map into P
    c = (si <= 1.0) & resolved
    contain = {"margin": inside_P[c], "x": x[c], "rho": rho_grid[gi[c]], "rho_x": rho_x[c],
               "grid_points": int(len(rho_grid)), "unresolved": int(np.sum((si <= 1.0) & ~resolved))}

    # terminal states: rho(x) in P and x in X(rho(x))
    cand = resolved & (inside_P >= -tol)
    Lx, okx = safe_cholesky(ing.Z_at(rho_x[cand]))
    qx = np.full(len(x), np.inf)
    qx[np.flatnonzero(cand)[okx]] = quad(x[cand][okx], Lx[okx])
    term = cand & (qx <= 1.0 + tol)
    x, rho, u, q = x[term], rho_x[term], u[term], qx[term]
    nonzero = q > 0
    x, rho, u, q = x[nonzero], rho[nonzero], u[nonzero], q[nonzero]

    A, B = model.AB(rho)
    xp = np.einsum("kij,kj->ki", A, x) + np.einsum("kij,kj->ki", B, u)
    rho_p, _, res_p = scheduled(model, ing, xp)
    drho = rho_p - rho
    ratio = rate_ratio(drho, model.rate_set)
    rates = {"ratio": ratio, "drho": drho, "x": x, "rho": rho, "rho_next": rho_p,
             "samples": int(len(x)), "unresolved": int(np.sum(~res_p))}

    # realized decrease (condition 4) and contraction (condition 2) along x -> x+
    Ly, oky = safe_cholesky(ing.Y(rho))
    Lyp, okyp = safe_cholesky(ing.Y(rho_p))
    V, Vp = quad(x, Ly), quad(xp, Lyp)
    stage = np.einsum("ki,ij,kj->k", x, model.Q, x) + np.einsum("ki,ij,kj->k", u, model.R, u)
    dec = np.where(oky & okyp, (V - Vp - stage) / V, -np.inf)
    Lzp, okzp = safe_cholesky(ing.Z_at(rho_p))
    qp = quad(xp, Lzp)
    contr = np.where(okzp, (q - qp) / q, -np.inf)
    in_P = box_margin(rho_p, box)
    loop = {"decrease": dec, "contraction": contr, "next_in_P": in_P,
            "x": x, "rho": rho, "rho_next": rho_p, "samples": int(len(x))}
    return {"containment": contain, "rate_consistency": rates, "closed_loop": loop}
