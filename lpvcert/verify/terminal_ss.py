"""Verification of state-space terminal ingredients: Corollary 3.1 and Theorem 3.2.

``verify(cert, model, grid=None, **options) -> report`` re-evaluates, in numpy only, every
condition of Theorem 3.1 that the LMIs (3.12)/(3.13)/(3.16) are meant to imply.  It never looks
at the LMIs themselves: it decodes Y, X (or F), alpha or Z (lpvcert.verify.ingredients) and
checks the conditions in their original P-form

    Phi(rho) = A(rho) + B(rho) F(rho),   F = X Y^-1,   P = Y^-1,   terminal set x' W x <= 1,
    W = Z^-1 (Theorem 3.2) or W = P / alpha, i.e. Z = alpha Y (Corollary 3.1, (3.15)),

on a grid of P at least 3x denser per axis than the synthesis grid (default 3 (K - 1) + 1
points per axis, at least 9; the synthesis points are added), at every rate pair
(rho, rho + drho), drho at the vertices of V and 0, clipped into P (lpvcert.params.rate_pairs).
For bases that are not affine in rho, a finer set of rate offsets is used (vertices do not
suffice then).  For parameter-independent Y (and Z) only drho = 0 is needed.

Conditions and their dimensionless margins (the condition holds iff margin >= 0):

positivity      Y(rho) > 0 (and Z(rho) > 0, alpha > 0):  lambda_min / lambda_max of Y (and Z).
                Strict: the synthesis imposes Y >= t I, t > 0 (3.12c)/(3.16e); P = Y^-1 must exist,
                so the margin must exceed ``tol`` (cond(Y) < 1/tol).
decrease        condition 4 in P-form, (3.12b)/(3.16b) after the Schur complements:
                  D = P(rho) - Phi' P(rho+drho) Phi - (Q + F' R F) >= 0.
                margin = lambda_min(Y^1/2 D Y^1/2) = min_x x' D x / x' P x, i.e. the largest c
                with  V(x) - V(x+) >= l(x, Fx) + c V(x):  the decrease covers the full stage cost
                plus the fraction c of the Lyapunov function (c <= 1; c = 0 is the bare
                condition).  Computed with Y = L L' as lambda_min(I - S'S - L'QL - (FL)'R(FL)),
                S = L(rho+drho)^-1 Phi L, so P(rho) is never inverted.
invariance      condition 2, (3.14):  W(rho) - Phi' W(rho+drho) Phi >= 0;  margin = lambda_min of
                Z^1/2 (...) Z^1/2 = 1 - ||Lz(rho+drho)^-1 Phi Lz(rho)||^2: the fraction by which
                x' W x contracts at least.  For Corollary 3.1 it is implied by the decrease (a
                sublevel set of a decreasing V, Q + F'RF >= 0) and reported as such.
input_bound     condition 5, (3.13c)/(3.16c):  F_i Z F_i' <= u_max,i^2  (Z = alpha Y);
                margin = 1 - sqrt(F_i Z F_i') / u_max,i = 1 - max_{x in X(rho)} |u_i| / u_max,i
                (Lemma 3.2), u_max,i = min(hi_i, -lo_i) of the model's actual box [lo_i, hi_i]
                (a box that does not contain 0 strictly fails, with the reason); the
                certificate's recorded bounds are not used.
state_bound     condition 6 via (3.8), (3.13d)/(3.16d):  Z_jj <= xbar_j^2 for the scheduled states;
                margin = 1 - sqrt(Z_jj) / xbar_j.
containment     condition 6 for every parameter, sampled: x in X(rho) (grid rho, boundary and
                inside)  =>  varrho(x, F x) in P;  margin = min_i 1 - |rho_i - c_i| / h_i.
rate_consistency  the terminal controller's own closed loop keeps its rate assumption:
                terminal states x (rho(x) in P, x in X(rho(x))) are mapped by u = F(rho) x,
                x+ = A(rho) x + B(rho) u, and drho = rho(x+) - rho(x) must lie in V;
                margin = 1 - max_i |drho_i| / bound_i.  Not applicable (reported, never failing)
                when Y and Z are parameter independent: the LMIs then never use V.
closed_loop     along the same sampled steps: realized decrease (V - V+ - l) / V, contraction
                (x'Wx - x+'W+x+) / x'Wx, and rho(x+) in P (box margin); the margin is the minimum.
                It checks conditions 2 and 4 at real states between the grid points.

Tolerance: a margin passes when >= -tol (default 1e-9; all margins are relative, so tol is a
relative tolerance).  Positivity needs margin > tol, and the decrease needs margin > 0 when the
synthesis imposed an explicit margin on (3.16b)/(3.12b) (settings.margin > 0); ``strict=True``
asks margin > 0 of every condition.

Each condition reports {"min_margin", "where", "ok", "points", "rule", "definition", ...}; a
failed one also lists "violations" (the worst failing locations with distinct rho, at most
MAX_VIOLATIONS) for reports and for grid refinement.  The grid checks are exact at the grid
points only (Remark 3.5); the sampled checks probe between them.
"""
from __future__ import annotations

import time

import numpy as np

from ..certificate import CertificateError
from ..params import grid as make_grid, param_box, rate_pairs
from ._closed_loop import closed_loop_checks
from ._linalg import finite_or, lam_min, rel_lam_min, safe_cholesky, solve, tr
from .ingredients import load_ingredients

TOL = 1e-9
CHUNK = 20000          # rate pairs per vectorized block
NONAFFINE_RATE_POINTS = 5
MAX_VIOLATIONS = 20    # failing locations listed per condition


# ------------------------------------------------------------------ grids
def synthesis_grid(settings, box):
    """Points per axis of the synthesis grid: settings.grid, else counted from grid_points."""
    g = (settings or {}).get("grid")
    if g is not None:
        return [int(g)] * box.dim if np.ndim(g) == 0 else [int(v) for v in g]
    pts = (settings or {}).get("grid_points")
    if pts:
        P = np.atleast_2d(np.asarray(pts, float))
        if P.shape[1] == box.dim:
            return [len(np.unique(np.round(P[:, i], 12))) for i in range(box.dim)]
    return None


def verification_grid(settings, box, grid=None):
    """Points per axis: ``grid`` if given, else 3 (K - 1) + 1 (K the synthesis count), >= 9."""
    if grid is not None:
        return [int(grid)] * box.dim if np.ndim(grid) == 0 else [int(v) for v in grid]
    ks = synthesis_grid(settings, box) or [5] * box.dim
    return [max(9, 3 * (k - 1) + 1) for k in ks]


def verification_points(settings, box, kv):
    pts = make_grid(box, kv)
    extra = (settings or {}).get("grid_points")
    if extra and box.dim:
        E = np.atleast_2d(np.asarray(extra, float))
        if E.shape[1] == box.dim:
            pts = unique_rows(np.vstack([pts, E[box.contains(E)]]))
    return pts


def unique_rows(P):
    """Rows of P without duplicates (compared at 12 decimals), in their original values."""
    if P.shape[1] == 0:
        return P[:1]
    _, keep = np.unique(np.round(P, 12), axis=0, return_index=True)
    return P[np.sort(keep)]


def dense_rate_pairs(points, box, rate_set, r=NONAFFINE_RATE_POINTS):
    """Like rate_pairs, with r offsets per axis across V (unbounded axes: across P)."""
    rs = np.asarray(rate_set, float)
    width = box.bounds[:, 1] - box.bounds[:, 0]
    axes = []
    for i in range(box.dim):
        lo = max(rs[i, 0], -width[i])
        hi = min(rs[i, 1], width[i])
        axes.append(np.unique(np.concatenate([np.linspace(lo, hi, r), [0.0]])))
    offs = np.array(np.meshgrid(*axes, indexing="ij")).reshape(box.dim, -1).T
    nxt = np.clip(points[:, None, :] + offs[None], box.bounds[:, 0], box.bounds[:, 1])
    K, V, d = nxt.shape
    rho, rho_next = np.repeat(points, V, axis=0), nxt.reshape(K * V, d)
    idx = np.repeat(np.arange(K), V)
    _, keep = np.unique(np.round(np.hstack([rho, rho_next]), 12), axis=0, return_index=True)
    keep = np.sort(keep)
    return rho[keep], rho_next[keep], idx[keep]


# ------------------------------------------------------------------ reporting helpers
def _where_pair(rho, rho_next, k):
    return {"rho": rho[k].tolist(), "rho_next": rho_next[k].tolist()}


def rule(tol, strict=False):
    """The pass rule of a margin: ``margin >= -tol``, or ``margin > 0`` when strict."""
    return (">", 0.0) if strict else (">=", -tol)


def condition(margins, where, passes, **extra):
    """{"min_margin", "where", "ok", "points", "rule", ...} from per-point margins;
    ``where(k)`` gives the location of point k, ``passes`` = (">" | ">=", bound)."""
    m = finite_or(np.asarray(margins, float).ravel())
    op, bound = passes
    if m.size == 0:
        return {"min_margin": None, "where": None, "ok": True, "points": 0,
                "rule": f"margin {op} {bound:g}", **extra}
    k = int(np.argmin(m))
    v = float(m[k])
    passing = m > bound if op == ">" else m >= bound
    out = {"min_margin": v, "where": where(k), "ok": bool(passing[k]), "points": int(m.size),
           "rule": f"margin {op} {bound:g}", **extra}
    if not out["ok"]:
        out["violating_points"] = int(np.sum(~passing))
        out["violations"] = violations(m, passing, where)
    return out


def violations(m, passing, where, limit=MAX_VIOLATIONS):
    """The worst failing locations with distinct rho (for reports and grid refinement)."""
    bad = np.flatnonzero(~passing)
    out, seen = [], set()
    for k in bad[np.argsort(m[bad], kind="stable")][:50 * limit]:
        w = where(int(k))
        key = tuple(np.round(w.get("rho") or [], 9))
        if key in seen:
            continue
        seen.add(key)
        out.append({**w, "margin": float(m[k])})
        if len(out) >= limit:
            break
    return out


# ------------------------------------------------------------------ grid conditions
def pair_margins(ing, model, pts, at, rho_next, idx):
    """Decrease and invariance margins at every rate pair (chunked, vectorized)."""
    n = model.n
    eye = np.eye(n)
    Q, R = model.Q, model.R
    dec = np.empty(len(idx))
    inv = np.empty(len(idx))
    for a in range(0, len(idx), CHUNK):
        s = slice(a, a + CHUNK)
        k = idx[s]
        L, okL = at["L"][k], at["okL"][k]
        Phi = at["A"][k] + at["B"][k] @ at["F"][k]
        Ln, okn = safe_cholesky(ing.Y(rho_next[s]))
        S = solve(Ln, Phi @ L)                                  # L(rho+)^-1 Phi L(rho)
        FL = at["F"][k] @ L
        D = eye - tr(S) @ S - tr(L) @ Q @ L - tr(FL) @ R @ FL   # L' (P - Phi'P+Phi - Q - F'RF) L
        dec[s] = np.where(okL & okn, lam_min(D), -np.inf)
        if ing.Z is None:                                        # Z = alpha Y: same factors
            inv[s] = np.where(okL & okn, lam_min(eye - tr(S) @ S), -np.inf)
        else:
            Lz, okz = at["Lz"][k], at["okLz"][k]
            Lzn, okzn = safe_cholesky(ing.Z(rho_next[s]))
            Sz = solve(Lzn, Phi @ Lz)
            inv[s] = np.where(okz & okzn, lam_min(eye - tr(Sz) @ Sz), -np.inf)   # (3.14)
    return dec, inv


def bound_margins(ing, model, at):
    """Input (condition 5) and state (condition 6 via (3.8)) margins at the grid points."""
    Z = at["Z"]
    umax = input_room(model)
    q = np.einsum("kin,knl,kil->ki", at["F"], Z, at["F"])        # F_i Z F_i'
    bounded = np.flatnonzero(np.isfinite(umax))
    with np.errstate(divide="ignore", invalid="ignore"):
        inp = 1 - np.sqrt(np.maximum(q[:, bounded], 0)) / umax[bounded]
    inp = np.where(umax[bounded] > 0, inp, -np.inf)               # the box excludes u = 0
    xbar = model.scheduled_state_bounds()
    states = sorted(xbar)
    zjj = Z[:, states, states] if states else np.zeros((len(Z), 0))
    xb = np.array([xbar[j] for j in states])
    with np.errstate(divide="ignore", invalid="ignore"):
        stb = 1 - np.sqrt(np.maximum(zjj, 0)) / xb
    stb = np.where(np.isnan(stb), -np.inf, stb)
    okp = at["okL"] & (at["okLz"] if ing.Z is not None else True)
    inp = np.where(okp[:, None], inp, -np.inf)
    stb = np.where(okp[:, None], stb, -np.inf)
    return inp, bounded, stb, states, xb


def input_room(model):
    """min(hi_i, -lo_i) per input: the terminal set is symmetric about 0, so u_i = F_i x ranges
    over [-s, s], s = sqrt(F_i Z F_i') (Lemma 3.2), which lies in [lo_i, hi_i] iff s <= hi_i and
    s <= -lo_i.  Not positive when the box does not contain 0 in its interior."""
    lo, hi = np.asarray(model.input_bounds, float).T
    return np.minimum(hi, -lo)


def _excluded_inputs(model):
    room = input_room(model)
    return [f"input_bounds.{model.inputs[i]} = [{model.input_bounds[i, 0]:g}, {model.input_bounds[i, 1]:g}] "
            "does not contain 0 in its interior: no terminal set around the origin satisfies it"
            for i in np.flatnonzero(np.isfinite(room) & ~(room > 0))]


def grid_values(ing, model, pts):
    """Y, its factor, F, A, B, Z and its factor at the grid points."""
    Y = ing.Y(pts)
    L, okL = safe_cholesky(Y)
    Ys = np.where(okL[:, None, None], Y, np.eye(model.n))
    F = ing.F(pts) if ing.F is not None else tr(solve(Ys, tr(ing.X(pts))))
    A, B = model.AB(pts)
    Z = ing.Z_at(pts)
    Lz, okLz = safe_cholesky(Z)
    return {"Y": Y, "L": L, "okL": okL, "F": F, "A": A, "B": B, "Z": Z, "Lz": Lz, "okLz": okLz}


def positivity(ing, pts, rho_next, tol):
    """lambda_min / lambda_max of Y (and Z) at the grid points and the successors."""
    allp = unique_rows(np.vstack([pts, rho_next]))
    parts = {"Y": finite_or(rel_lam_min(ing.Y(allp)))}
    if ing.Z is not None:
        parts["Z"] = finite_or(rel_lam_min(ing.Z(allp)))
    m = np.min(np.column_stack(list(parts.values())), axis=1)
    extra = {"parts": {k: float(v.min()) for k, v in parts.items()}}
    if ing.alpha is not None:
        extra["alpha"] = ing.alpha
        if not ing.alpha > 0:
            m = np.minimum(m, -1.0)
    return condition(m, lambda k: {"rho": allp[k].tolist()}, (">", tol),
                     definition="lambda_min/lambda_max of Y" + (", Z" if ing.Z is not None else "")
                     + "; strict (> tol)", **extra)


# ------------------------------------------------------------------ the verifier
def verify(cert, model, grid=None, tol=TOL, strict=False, closed_loop=True, closed_loop_grid=None,
           directions=None, scales=None, seed=0, rate_points=None, **options):
    """Verify a state-space terminal certificate (Corollary 3.1 or Theorem 3.2) against ``model`` (see module doc).

    Options: ``grid`` verification points per axis (int or list); ``tol``; ``strict``;
    ``closed_loop`` (sampled checks on/off); ``closed_loop_grid`` points per axis for the
    sampled checks; ``directions``/``scales``/``seed`` of the ellipsoid samples;
    ``rate_points`` offsets per axis across V (default: the vertices for affine bases).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel
        Its model.
    grid : int or list of int, optional
        Verification points per axis (default: 3x denser than the synthesis grid).
    tol : float, optional
        The tolerance of the margins.
    strict : bool, optional
        Require a positive margin everywhere.
    closed_loop : bool, optional
        Run the sampled closed-loop checks.
    closed_loop_grid : int, optional
        Points per axis of the sampled checks.
    directions, scales : int or sequence, optional
        The ellipsoid samples of the closed-loop checks.
    seed : int, optional
        The seed of the samples.
    rate_points : int, optional
        Offsets per axis across V (default: the vertices for affine bases).
    **options
        Refused: an unknown option raises TypeError.

    Returns
    -------
    dict
        The verification report (see ``verification`` in docs/internals.md).

    Raises
    ------
    lpvcert.certificate.CertificateError
        When the model is not state-space.
    """
    if options:
        raise TypeError(f"verify: unknown option(s) {', '.join(sorted(options))}")
    if getattr(model, "type", None) != "state-space":
        raise CertificateError("terminal-ingredient certificates need a state-space model")
    t0 = time.perf_counter()
    ing = load_ingredients(cert, model)
    settings = cert.get("settings") or {}
    box = param_box(model)
    kv = verification_grid(settings, box, grid)
    pts = verification_points(settings, box, kv)
    notes = []
    if ing.is_constant:
        rho, rho_next, idx = rate_pairs(pts, box, model.rate_set, constant=True)
        offsets = "none (parameter-independent Y and Z)"
    elif rate_points is None and ing.is_affine:
        rho, rho_next, idx = rate_pairs(pts, box, model.rate_set)
        offsets = "vertices of V and 0 (exact in rho+drho for affine Y, Z)"
    else:
        r = int(rate_points or NONAFFINE_RATE_POINTS)
        rho, rho_next, idx = dense_rate_pairs(pts, box, model.rate_set, r)
        offsets = f"{r} per axis across V and 0"
        if not ing.is_affine:
            notes.append("Y or Z is not affine in rho: rate offsets are sampled, not only vertices")

    at = grid_values(ing, model, pts)
    strict_dec = strict or float(settings.get("margin") or 0.0) > 0
    cond = {"positivity": positivity(ing, pts, rho_next, tol)}
    dec, inv = pair_margins(ing, model, pts, at, rho_next, idx)
    wp = lambda k: _where_pair(rho, rho_next, k)  # noqa: E731
    cond["decrease"] = condition(dec, wp, rule(tol, strict_dec),
                                 definition="lambda_min(Y^1/2 (P - Phi'P+Phi - Q - F'RF) Y^1/2)")
    cond["invariance"] = condition(inv, wp, rule(tol, strict),
                                   definition="lambda_min(Z^1/2 (W - Phi'W+Phi) Z^1/2) (3.14)",
                                   implied=ing.Z is None)
    inp, ins, stb, sts, xb = bound_margins(ing, model, at)
    ni = max(1, len(ins))
    cond["input_bound"] = condition(
        inp, lambda k: {"rho": pts[k // ni].tolist(), "input": model.inputs[ins[k % ni]]}, rule(tol, strict),
        definition="1 - sqrt(F_i Z F_i')/min(hi_i, -lo_i) (the actual box [lo_i, hi_i])",
        u_max=input_room(model).tolist(), input_bounds=np.asarray(model.input_bounds, float).tolist(),
        **({"reason": "; ".join(_excluded_inputs(model))} if _excluded_inputs(model) else {}))
    ns = max(1, len(sts))
    cond["state_bound"] = condition(
        stb, lambda k: {"rho": pts[k // ns].tolist(), "state": model.states[sts[k % ns]]}, rule(tol, strict),
        definition="1 - sqrt(Z_jj)/xbar_j", xbar={model.states[j]: float(v) for j, v in zip(sts, xb)})
    if not sts:
        notes.append("no scheduled state has a bound (3.8): condition 6 rests on the sampled containment")

    if closed_loop:
        cond.update(_sampled(ing, model, box, kv, tol, strict, closed_loop_grid, directions, scales, seed))
    else:
        notes.append("closed_loop=False: containment, rate consistency and the sampled closed loop "
                     "were not checked")

    failed = [k for k, c in cond.items() if not c["ok"]]
    used = [c["min_margin"] for c in cond.values() if c.get("applicable", True) and c["min_margin"] is not None]
    report = {
        "status": "failed" if failed else "verified",
        "method": "grid",
        "certificate_method": ing.method,
        "grid": kv,
        "synthesis_grid": synthesis_grid(settings, box),
        "points": int(len(pts)),
        "pairs": int(len(rho)),
        "rate_offsets": offsets,
        "constant_ingredients": bool(ing.is_constant),
        "tol": tol,
        "min_margin": float(min(used)) if used else None,
        "conditions": cond,
        "failed": failed,
        "model_sha256": model.sha256,
        "model_sha256_matches": (cert.get("model") or {}).get("sha256") == model.sha256,
        "notes": notes,
        "time_s": round(time.perf_counter() - t0, 4),
    }
    return report


def _sampled(ing, model, box, kv, tol, strict, closed_loop_grid, directions, scales, seed):
    """The sampled closed-loop conditions as report entries."""
    d = box.dim
    kc = closed_loop_grid or [min(k, {1: 25, 2: 9, 3: 5}.get(d, 3)) for k in kv]
    pts = make_grid(box, kc)
    raw = closed_loop_checks(ing, model, box, pts, tol, scales=scales, directions=directions, seed=seed)
    out = {}
    c = raw["containment"]
    out["containment"] = condition(
        c["margin"], lambda k: {"rho": c["rho"][k].tolist(), "x": c["x"][k].tolist(),
                                "rho_of_x": c["rho_x"][k].tolist()}, rule(tol, strict),
        definition="sampled x in X(rho): min_i 1 - |varrho_i(x) - c_i|/h_i", sampled=True,
        grid=kc, unresolved=c["unresolved"])

    r = raw["rate_consistency"]
    ratio = r["ratio"]
    worst = ratio.max(axis=1) if ratio.shape[1] else np.zeros(len(ratio))
    applicable = not ing.is_constant
    bounded = bool(np.isfinite(model.rate_set).any()) if d else False

    def where_rate(k):
        i = int(np.argmax(ratio[k])) if ratio.shape[1] else None
        return {"rho": r["rho"][k].tolist(), "rho_next": r["rho_next"][k].tolist(),
                "x": r["x"][k].tolist(), "drho": r["drho"][k].tolist(),
                "parameter": model.parameters[i] if i is not None else None}

    entry = condition(1 - worst, where_rate, rule(tol, strict and applicable),
                      definition="1 - max_i |drho_i|/bound_i along u = F(rho) x", sampled=True,
                      applicable=applicable, rate_set_bounded=bounded, samples=r["samples"],
                      worst_ratio=float(worst.max()) if worst.size else None,
                      max_abs_rate=(np.abs(r["drho"]).max(axis=0).tolist() if r["samples"] else None),
                      rate_set=model.rate_set.tolist(), unresolved=r["unresolved"])
    if not applicable:
        entry["ok"] = True
        entry["note"] = "Y and Z are parameter independent: the LMIs do not use the rate set"
    if r["samples"] == 0:
        entry["ok"] = False if applicable else True
        entry["note"] = "no terminal state could be sampled"
    out["rate_consistency"] = entry

    lp = raw["closed_loop"]
    parts = {"decrease": lp["decrease"], "contraction": lp["contraction"], "next_in_P": lp["next_in_P"]}
    m = np.min(np.column_stack(list(parts.values())), axis=1) if lp["samples"] else np.zeros(0)
    out["closed_loop"] = condition(
        m, lambda k: {"rho": lp["rho"][k].tolist(), "rho_next": lp["rho_next"][k].tolist(),
                      "x": lp["x"][k].tolist()}, rule(tol, strict),
        definition="sampled min of (V - V+ - l)/V, (x'Wx - x+'W+x+)/x'Wx, box margin of rho(x+)",
        sampled=True, parts={k: (float(finite_or(v).min()) if v.size else None) for k, v in parts.items()})
    return out
