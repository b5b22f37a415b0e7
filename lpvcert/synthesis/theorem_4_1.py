"""Theorem 4.1's assumptions on the scheduling set P: per-cell stabilizing gains (A.1) and l <= m (A.2).

A.1 asks that the velocity model (4.10), xi+ = A(rho) xi + B(rho) Du, be stabilizable at every
frozen rho in P.  That is a pointwise property; a common gain and Lyapunov matrix for the whole
box is far stronger than needed (and infeasible for the robot of 4.4).  Here P is covered by a
bisection tree of cells; each cell c gets a gain K_c and a Lyapunov matrix L_c designed at its
centre and a contraction gamma_c < 1 such that, on the whole cell,

    A_cl(rho)' L_c A_cl(rho) < gamma_c^2 L_c,   A_cl(rho) = A(rho) + B(rho) K_c,          (1)

so every rho in P has a gain with spectral radius rho(A_cl) <= gamma_c < 1 (stabilizable, with
the decay margin -ln(gamma_c) / Ts per second).  This module only *proposes*: K_c by pole
placement at the centre (poles exp(-r Ts (1 + 0.05 i)), DLQR when placement fails), L_c from the
Lyapunov equation of the centre's closed loop scaled by gamma0 = (rho_c + 1)/2, and gamma_c from
the largest sampled L_c-norm contraction on the cell (vertices, face centres, random points)
plus 70% of the room to 1.  A cell whose samples do not contract enough is split along the axis
that hurts most.  Nothing here is trusted: lpvcert.verify.velocity re-checks every cell (1) with
interval enclosures on the whole cell, and the coverage of P by the cells.

Returns plain data; never imports lpvcert.verify.
"""
from __future__ import annotations

import itertools
import math
import time

import numpy as np
import scipy.linalg as sla
from scipy.signal import place_poles

from . import SynthesisError, SynthesisOutcome

DIGITS = 7                   # stored significant digits of K, L (the verifier checks the stored values)
ACCEPT = 0.5                 # a cell is kept when its samples use at most this share of the room
                             # between the centre's contraction and 1
MAX_DEPTH = 40
ROOM = 0.7                   # gamma_c = sampled contraction + this share of the room to 1 (slack for the proof)


def _round(M):
    return np.array([[float(f"{v:.{DIGITS}g}") for v in row] for row in np.atleast_2d(M)])


def _gain(A, B, Ts, rate):
    """K with A + B K Schur at a point: poles exp(-rate Ts (1 + 0.05 i)), else DLQR."""
    n = A.shape[0]
    poles = np.exp(-rate * Ts * (1.0 + 0.05 * np.arange(n)))
    try:
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            K = -place_poles(A, B, poles).gain_matrix
        if np.all(np.isfinite(K)) and np.max(np.abs(np.linalg.eigvals(A + B @ K))) < 1:
            return K
    except (ValueError, np.linalg.LinAlgError):
        pass
    try:
        X = sla.solve_discrete_are(A, B, np.eye(n), np.eye(B.shape[1]))
        return -np.linalg.solve(np.eye(B.shape[1]) + B.T @ X @ B, B.T @ X @ A)
    except (ValueError, np.linalg.LinAlgError):
        return None


def _lyapunov(Acl):
    rc = float(np.max(np.abs(np.linalg.eigvals(Acl))))
    if not rc < 1:
        return None
    g0 = 0.5 * (rc + 1.0)
    L = sla.solve_discrete_lyapunov((Acl / g0).T, np.eye(Acl.shape[0]))
    L = 0.5 * (L + L.T)
    return L / np.max(np.linalg.eigvalsh(L))


def _contraction(As, Bs, K, L):
    """||L^1/2 A_cl L^-1/2||_2 at each sample (L^1/2 from scipy's symmetric eigensolver)."""
    w, V = sla.eigh(L)
    T, Ti = (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T
    return np.linalg.norm(T @ (As + Bs @ K) @ Ti, 2, axis=(1, 2))


def _samples(lo, hi, rng, extra):
    d = len(lo)
    c = 0.5 * lo + 0.5 * hi
    pts = [c]
    if d <= 8:
        pts += [np.where(np.array(s), hi, lo) for s in itertools.product((0, 1), repeat=d)]
    for i in range(d):
        for v in (lo[i], hi[i]):
            p = c.copy()
            p[i] = v
            pts.append(p)
    pts = np.array(pts)
    return np.vstack([pts, lo + (hi - lo) * rng.random((extra, d))])


def _split(lo, hi, k):
    mid = 0.5 * lo[k] + 0.5 * hi[k]          # the verifier rebuilds the cells with this midpoint
    h1, l2 = hi.copy(), lo.copy()
    h1[k], l2[k] = mid, mid
    return (lo, h1), (l2, hi)


def synthesize(model, horizon=None, rate=None, accept=None, min_depth=0, max_cells=20_000, samples=48, seed=0, time_budget_s=600.0,
               progress=None, **_ignored):
    """Cells, gains and Lyapunov matrices for Theorem 4.1's Assumption A.1 on the scheduling set P.

    Covers P by a bisection tree of cells, each with a gain K_c, a Lyapunov matrix L_c and a
    contraction gamma_c < 1 satisfying (1) of the module doc on its samples, for the velocity
    model (4.10); checks A.2 (l <= m).  Only proposes: lpvcert.verify.velocity re-checks every
    cell on the whole cell.

    Parameters
    ----------
    model : VelocityModel
        A model of type "velocity" with sample time Ts, outputs l, inputs m and parameter box.
    horizon : int, optional
        The MPC horizon N stored in the result (default: the model's synthesis default, else 20).
    rate : float, optional
        Design decay rate r (1/s) of the pole placement (default min(20, 0.7/Ts)).
    accept : float, optional
        A cell is kept when its sampled contraction uses at most this share of the room to 1
        (default ``ACCEPT``).
    min_depth : int, optional
        Split at least this many times before accepting a cell.
    max_cells : int, optional
        Give up beyond this many cells.
    samples : int, optional
        Random samples per cell (besides vertices and face centres).
    seed : int, optional
        Seed of the sampling.
    time_budget_s : float, optional
        Give up after this many seconds.
    progress : callable, optional
        Called with progress lines.
    **_ignored
        Other options are ignored.

    Returns
    -------
    SynthesisOutcome
        ``result`` holds the cells (path, K, L, gamma), gamma_max, decay_rate_min (1/s),
        alpha, the terminal weight P = alpha Q1 and the horizon.

    Raises
    ------
    SynthesisError
        If the model is not a velocity model, A.2 fails (l > m), some cell centre is not
        stabilizable (A.1), a cell does not contract, or the cell or time budget is exceeded.
    """
    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    if getattr(model, "type", None) != "velocity":
        raise SynthesisError("Theorem 4.1 is for velocity models (model type 'velocity')")
    l, m, n, d = model.l, model.m, model.n, model.n_rho
    if l > m:
        raise SynthesisError(f"Assumption A.2 of Theorem 4.1 fails: l = {l} outputs > m = {m} inputs")
    Ts = float(model.Ts)
    rate = float(rate) if rate is not None else min(20.0, 0.7 / Ts)
    box = np.asarray(model.parameter_set, float).reshape(d, 2)
    accept = ACCEPT if accept is None else float(accept)
    rng = np.random.default_rng(seed)
    todo = [("", box[:, 0].copy(), box[:, 1].copy())]
    cells, evaluated = [], 0
    worst = 0.0
    while todo:
        if len(cells) + len(todo) > max_cells or time.perf_counter() - t0 > time_budget_s:
            raise SynthesisError(f"Theorem 4.1: more than {max_cells} cells or {time_budget_s:.0f} s needed; "
                                 f"{len(cells)} cells closed, {len(todo)} to go (is A.1 true on the box?)")
        path, lo, hi = todo.pop()
        c = 0.5 * lo + 0.5 * hi
        A, B = (M[0] for M in model.AB(c[None]))
        K = _gain(A, B, Ts, rate)
        L = None if K is None else _lyapunov(A + B @ K)
        if K is None or L is None:
            raise SynthesisError(f"Assumption A.1 of Theorem 4.1 fails: (4.10) is not stabilizable at rho = "
                                 f"{np.round(c, 4).tolist()} (no stabilizing gain found)")
        K, L = _round(K), _round(L)
        L = 0.5 * (L + L.T)
        pts = _samples(lo, hi, rng, samples)
        As, Bs = model.AB(pts)
        cs = _contraction(As, Bs, K, L)
        evaluated += len(pts)
        depth = path.count(".") + 1 if path else 0
        if depth >= min_depth and (cs.max() <= cs[0] + accept * (1.0 - cs[0]) or depth >= MAX_DEPTH):
            g = float(cs.max())
            gamma = float(f"{g + ROOM * (1.0 - g):.6g}")
            if not gamma < 1:
                raise SynthesisError(f"Theorem 4.1: no contraction on the cell {path or 'P'} (sampled {g:.4g})")
            cells.append({"path": path, "K": K.tolist(), "L": L.tolist(), "gamma": gamma,
                          "sampled_contraction": float(f"{g:.6g}")})
            worst = max(worst, gamma)
            continue
        # split along the axis whose faces contract worst (face centres are the last 2d fixed samples)
        nfix = len(pts) - samples
        face = cs[nfix - 2 * d:nfix].reshape(d, 2).max(axis=1)
        rel = (hi - lo) / np.maximum(box[:, 1] - box[:, 0], 1e-300)
        k = int(np.argmax(np.where(rel > 1e-9, face + 1e-6 * rel, -np.inf))) if depth >= min_depth \
            else int(np.argmax(rel))
        (l1, h1), (l2, h2) = _split(lo, hi, k)
        pre = f"{path}." if path else ""
        todo += [(f"{pre}{k}h", l2, h2), (f"{pre}{k}l", l1, h1)]
        if len(cells) % 200 == 0 and len(cells):
            say(f"Theorem 4.1: {len(cells)} cells closed, {len(todo)} to go")
    cells.sort(key=lambda c: c["path"])
    t = time.perf_counter() - t0
    decay = -math.log(worst) / Ts
    alpha = float(model.alpha)
    N = int(horizon or model.synthesis_defaults.get("horizon") or 20)
    result = {
        "assumptions": {"A.1": "stabilizable at every rho in P: per-cell gains with a Lyapunov contraction (1)",
                        "A.2": {"l": l, "m": m}},
        "cells": cells,
        "gamma_max": worst,
        "decay_rate_min": decay,
        "rate_design": rate,
        "alpha": alpha,
        "P": (alpha * model.Q1).tolist(),
        "horizon": N,
    }
    settings = {"horizon": N, "rate": rate, "samples": samples, "seed": seed, "accept": accept,
                "digits": DIGITS}
    solver = {"name": "pole placement + Lyapunov (scipy)", "status": "cells closed on samples", "time_s": t,
              "iterations": evaluated}
    summary = {"cells": len(cells), "gamma_max": worst, "decay_rate_min_per_s": decay,
               "A.2 (l <= m)": f"{l} <= {m}", "alpha": alpha, "horizon": N, "time_s": t, "points": evaluated}
    return SynthesisOutcome(method=None, settings=settings, result=result, solver=solver, summary=summary,
                            log=[f"Theorem 4.1: {len(cells)} cells, worst contraction {worst:.4g} "
                                 f"(decay >= {decay:.3g}/s)"])
