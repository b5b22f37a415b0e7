"""Corollary 3.1: terminal ingredients by a single LMI problem (3.16a-e).

Variables: Y(rho) = P(rho)^-1 and X(rho) = F(rho) Y(rho) on a basis, alpha_tilde = 1/alpha, t.
Implemented, at every grid point rho and every rate pair (rho, rho + drho):

  (3.16b)  [ Y            *          *   *  ]
           [ A Y + B X    Y(rho+dr)  *   *  ]  >= eps diag(Y, Y(rho+dr), I, I)   with Q = L'L
           [ L Y          0          I   *  ]       (never Q^-1) and the R^-1 block written
           [ R^{1/2} X    0          0   I  ]       as R^{1/2} X, I
  (3.16c)  [ alpha_tilde u_i,max^2   e_i X ;  *  Y ] >= 0        every bounded input i
  (3.16d)  e_j Y e_j' <= alpha_tilde xbar_j^2                    every scheduled state j (3.8)
  (3.16e)  Y >= t I,  t >= eps_t

Objective.  min alpha_tilde alone has no minimizer (scaling a feasible point down keeps it
feasible: alpha_tilde -> 0, P -> infinity).  Two well-posed choices are offered:
  * "remark-3.7": min a1*alpha_tilde - a2*t  (well posed only when a2/a1 exceeds
    inf alpha_tilde / lambda_min(Y); below it the optimum is the degenerate point 0 and we say so);
  * "pmax" (default): min alpha_tilde subject to lambda_max(P(rho)) <= p_max on the grid, i.e.
    t >= 1/p_max, with p_max = 100 * lambda_max(P_LQR) at the box centre unless given.
The problem is solved in scaled coordinates x = Tx x_s, u = Tu u_s (see _lmi.scaling).

Strictness (relative margins, independent of the coordinates' scaling).  The decrease LMI is
imposed as M >= eps diag(Y, Y(rho+), I, I) (eps = ``margin``): by the Schur complement and a
congruence with P this is (1 - eps)^2 P - Phi' P(rho+) Phi - Q - F'RF >= 0, i.e. the decrease
covers the stage cost plus the fraction 2 eps - eps^2 of V(x) -- exactly the margin the grid
verifier reports for the decrease.  The input and state bounds (3.16c), (3.16d) are imposed
with u_max and xbar shrunk by the factor 1 - ``bound_margin`` (their verified margins are then
>= bound_margin).  Defaults (DEFAULT_MARGIN, DEFAULT_BOUND_MARGIN) are chosen on the ADIP so
that the proof over the box closes with a clear margin (see benchmarks/proof_adip.py).

Rate consistency and successor bound (parameter-dependent bases only).  What the thesis leaves
to the user -- the terminal controller's own closed loop keeps rho+ - rho in V and rho(x+) in P
on X(rho) -- is imposed at the grid points as two more LMIs of the form (3.16c) (Lemma 3.2):
[[alpha_tilde b^2, e_j((A - I)Y + BX)], [*, Y]] >= 0 with b = v_i/|d| (1 - bound_margin) for
varrho_i = c0 + d x_j, and [[alpha_tilde xbar_j^2, e_j(AY + BX)], [*, Y]] >= 0; the verifier
and the proof check both on the whole box (rate_consistency, successor_bound).

Rate pairs.  For an affine basis the decrease at a fixed rho is affine in rho+ (Y(rho+) is), so
the vertices of (rho + V) intersected with P cover every admissible rho+: only those 2^d pairs
per point are imposed (lpvcert.params.rate_pairs also lists drho = 0 and the edge midpoints,
which the verifier keeps; here they would only be redundant LMIs).
"""
from __future__ import annotations

import math
import time

import numpy as np

from ..params import grid as make_grid, make_basis, param_box, rate_pairs
from . import SynthesisError, SynthesisOutcome
from ._conic import ConicProblem, Layout, diagnose_conic
from ._lmi import chol_factor, lqr_at, scaling


def _objective_spec(objective, model, pmax):
    if objective == "max-t":   # the feasibility problem (3.12a): max t, no terminal-set bounds
        return {"kind": "max-t"}
    if objective is None or objective == "pmax":
        if pmax is None:
            c = param_box(model).center
            A, B = model.AB(c)
            lq = lqr_at(A, B, model.Q, model.R)
            pmax = 100.0 * float(np.linalg.eigvalsh(lq[0]).max()) if lq is not None else 1e6
        return {"kind": "pmax", "p_max": float(pmax)}
    if isinstance(objective, str):
        parts = [p for p in objective.replace(";", ",").split(",") if p.strip()]
        objective = [float(p) for p in parts]
    a1, a2 = (float(v) for v in objective)
    if not (a1 > 0 and a2 > 0):
        raise ValueError("objective weights a1, a2 must be positive")
    return {"kind": "remark-3.7", "a1": a1, "a2": a2}


def ellipsoid_volume(shape_matrix):
    """Volume ``V_n sqrt(det S)`` of the ellipsoid ``{x : x' S^-1 x <= 1}``.

    Parameters
    ----------
    shape_matrix : ndarray, shape (..., n, n)
        Symmetric shape matrix S (a stack of them); for the terminal set (3.11) of
        Corollary 3.1, ``S = alpha Y(rho)``.

    Returns
    -------
    float or ndarray, shape (...)
        The volume(s) (in the state's units to the power n), 0 where S is not positive definite.

    Examples
    --------
    >>> import numpy as np
    >>> from lpvcert.synthesis.corollary_3_1 import ellipsoid_volume
    >>> round(float(ellipsoid_volume(np.eye(2))), 6)     # the unit disc: pi
    3.141593
    """
    n = shape_matrix.shape[-1]
    vn = math.pi ** (n / 2) / math.gamma(n / 2 + 1)
    sign, logdet = np.linalg.slogdet(shape_matrix)
    return vn * np.exp(0.5 * logdet) * (sign > 0)


# Strictness margins (relative, see the module doc), chosen on the ADIP (benchmarks/proof_adip.py,
# 9x9 start, the thesis's objectives): with margin 2e-3 (the decrease covers the stage cost plus
# 4e-3 V(x) at the grid points) and u_max, xbar (and the rate and successor bounds) shrunk by
# 0.1%, the constant and the affine certificates are proven from the first solve (no re-solve),
# worst proven bounds 7e-8 / 4e-7 (the former absolute 1e-7 / 1e-6 gave 1e-10..1e-11 after 2-4
# rounds of re-solves), at the price of a Remark 3.7 objective 18% / 39% above its margin-free
# value, sigma_max(P) 1.5e6 / 4.7e6, terminal-set volume +5% / -4% against the former
# certificates.  Smaller margins need refinement rounds; 5e-3 doubles sigma_max(P) (affine).
DEFAULT_MARGIN = 2e-3
DEFAULT_BOUND_MARGIN = 1e-3


def _is_affine(bas):
    """Every basis function is a polynomial of degree <= 1 in the parameters."""
    import sympy as sp
    syms = [sp.Symbol(p) for p in bas.parameters]
    try:
        return all(sp.Poly(sp.expand(e), *syms).total_degree() <= 1 for e in bas.exprs) if syms else True
    except (sp.PolynomialError, sp.GeneratorsNeeded):
        return False


def _state_schedules(model):
    """Per parameter i with varrho_i = c0 + d x_j (affine in one state): (i, j, d); others are
    left out (the verifier reports their rate consistency as not covered)."""
    import sympy as sp
    out = []
    for i, e in enumerate(model.scheduling):
        free = e.free_symbols
        if len(free) != 1:
            continue
        (sym,) = free
        if sym.name not in model.states:
            continue
        d = sp.diff(e, sym)
        if d.free_symbols or d == 0 or sp.expand(e - e.subs(sym, 0) - d * sym) != 0:
            continue
        out.append((i, model.states.index(sym.name), float(d)))
    return out


def vertex_pairs(pts, box, rate_set):
    """Rate pairs (rho, rho+) with rho+ at the vertices of (rho + V) intersected with P.

    For an affine basis the decrease LMI (3.16b) at a fixed rho is affine in rho+, so these
    2^d successors per point (duplicates removed) cover every admissible successor parameter.

    Parameters
    ----------
    pts : array_like, shape (K, d)
        The grid points rho.
    box : ParamBox
        The parameter set P (``box.bounds`` of shape (d, 2)).
    rate_set : array_like, shape (d, 2)
        The rate set V: ``[lower, upper]`` of rho+ - rho per parameter.

    Returns
    -------
    rho : ndarray, shape (M, d)
        The current parameter of each pair.
    rho_next : ndarray, shape (M, d)
        The successor parameter of each pair.
    idx : ndarray of int, shape (M,)
        The index in ``pts`` of each pair's rho.
    """
    import itertools
    pts = np.atleast_2d(pts)
    K, d = pts.shape
    V = np.asarray(rate_set, float).reshape(d, 2)
    corners = np.array(list(itertools.product(*[(0, 1)] * d)), int)          # (2^d, d)
    lo = np.clip(pts + V[:, 0], box.bounds[:, 0], box.bounds[:, 1])
    hi = np.clip(pts + V[:, 1], box.bounds[:, 0], box.bounds[:, 1])
    nxt = np.where(corners[None] == 0, lo[:, None, :], hi[:, None, :])      # (K, 2^d, d)
    rho = np.repeat(pts, len(corners), axis=0)
    idx = np.repeat(np.arange(K), len(corners))
    rho_next = nxt.reshape(-1, d)
    _, keep = np.unique(np.round(np.hstack([rho, rho_next]), 12), axis=0, return_index=True)
    keep = np.sort(keep)
    return rho[keep], rho_next[keep], idx[keep]


def synthesize(model, grid=5, basis="constant", objective=None, pmax=None, points=None,
               margin=None, bound_margin=None, solver="CLARABEL", progress=None, use_rate_pairs=True,
               scale=True, **unused):
    """Corollary 3.1: terminal ingredients Y(rho) = P(rho)^-1, X(rho) = F(rho) Y(rho), alpha by (3.16).

    Solves the LMI problem (3.16a-e) at the grid points (and rate pairs for a
    parameter-dependent basis) in scaled coordinates, with the strictness margins of the
    module doc; the result is plain data, certified only by lpvcert.verify.

    Parameters
    ----------
    model : StateSpaceModel
        The quasi-LPV model (3.1) with Q, R, input bounds, parameter and rate sets.
    grid : int, optional
        Grid points per axis of the parameter box P (ignored when ``points`` is given).
    basis : str or list of str, optional
        Basis of Y(rho) and X(rho): "constant", "affine" or expressions in the parameters.
    objective : None, "pmax", "max-t", str or sequence of two floats, optional
        None/"pmax": min alpha_tilde with lambda_max(P) <= ``pmax``; "max-t": the feasibility
        problem (3.12a) (max t, no terminal-set bounds); ``[a1, a2]`` (or "a1,a2"): Remark
        3.7's min a1 alpha_tilde - a2 t.
    pmax : float, optional
        Bound on lambda_max(P(rho)) (default 100 lambda_max(P_LQR) at the box centre).
    points : array_like, shape (K, d), optional
        Explicit grid points instead of ``grid``.
    margin : float, optional
        Relative decrease margin eps of (3.16b), in [0, 1) (default ``DEFAULT_MARGIN``).
    bound_margin : float, optional
        Relative shrink of the input and state bounds (3.16c)/(3.16d), in [0, 1) (default
        ``DEFAULT_BOUND_MARGIN``).
    solver : str, optional
        Conic solver ("CLARABEL" by default).
    progress : callable, optional
        Called with progress lines.
    use_rate_pairs : bool, optional
        Impose (3.16b) at rate pairs (rho, rho+) for a parameter-dependent basis (else at
        rho+ = rho only).
    scale : bool, optional
        Solve in scaled coordinates (``_lmi.scaling`` at the box centre).
    **unused
        Refused: any other option raises TypeError.

    Returns
    -------
    SynthesisOutcome
        ``result`` holds Y, X (encoded on the basis), alpha = 1/alpha_tilde, t, u_max, xbar,
        sigma_max_P, cond_P and the smallest terminal-set volume on the grid.

    Raises
    ------
    TypeError
        On an unknown option.
    ValueError
        If ``margin`` or ``bound_margin`` is outside [0, 1), or the objective weights are not
        positive.
    SynthesisError
        If the admissible set does not contain the origin, or (3.16) is infeasible or the
        solver fails (with a diagnosis from a slack-relaxed re-solve).
    """
    if unused:
        raise TypeError(f"Corollary 3.1: unknown option(s) {', '.join(unused)}")
    t_start = time.perf_counter()
    margin = DEFAULT_MARGIN if margin is None else float(margin)
    bound_margin = DEFAULT_BOUND_MARGIN if bound_margin is None else float(bound_margin)
    if not (0.0 <= margin < 1.0 and 0.0 <= bound_margin < 1.0):
        raise ValueError("Corollary 3.1: margin and bound_margin must lie in [0, 1)")
    say = progress or (lambda s: None)
    n, m = model.n, model.m
    box = param_box(model)
    pts = np.atleast_2d(np.asarray(points, float)) if points is not None else make_grid(box, grid)
    bas = make_basis(basis, model.parameters, box)
    obj = _objective_spec(objective, model, pmax)
    if not bas.is_constant and use_rate_pairs and _is_affine(bas) and box.dim:
        rho, rho_next, idx = vertex_pairs(pts, box, model.rate_set)
    else:
        rho, rho_next, idx = rate_pairs(pts, box, model.rate_set, constant=bas.is_constant or not use_rate_pairs)
    if not bas.is_constant and not use_rate_pairs:
        rho_next = rho.copy()

    tx, tu = scaling(model, box.center) if scale else (np.ones(n), np.ones(m))
    Tx, Tu = np.diag(tx), np.diag(tu)
    A, B = model.AB(pts)
    As = A / tx[None, :, None] * tx[None, None, :]            # Tx^-1 A Tx
    Bs = B / tx[None, :, None] * tu[None, None, :]            # Tx^-1 B Tu
    L = chol_factor(model.Q) @ Tx                              # Q_s = L'L
    Rh = np.linalg.cholesky(model.R).T @ Tu                    # R_s = Rh'Rh
    # strictness by explicit margins: the bounds (3.16c)/(3.16d) are imposed with a relative
    # shrink of bound_margin, so the certified margins are positive, not zero up to rounding
    umax = model.symmetric_input_bounds() / tu * (1.0 - bound_margin)
    xbar = {j: v * (1.0 - bound_margin) for j, v in model.scheduled_state_bounds().items()}
    if any(v <= 0 for v in xbar.values()):
        bad = [model.states[j] for j, v in xbar.items() if v <= 0]
        raise SynthesisError(f"the admissible set does not contain the origin in state(s) {', '.join(bad)}")

    nb = bas.size
    lay = Layout()
    for i in range(nb):
        lay.sym(f"Y{i}", n)
        lay.full(f"X{i}", (m, n))
    lay.scalar("alpha_tilde")
    lay.scalar("t")
    bv, bn, r = bas(pts), bas(rho_next), L.shape[0]
    Ak, Bk, bk = As[idx], Bs[idx], bv[idx]
    stackY = lambda v: np.array([v[f"Y{i}"] for i in range(nb)])  # noqa: E731
    stackX = lambda v: np.array([v[f"X{i}"] for i in range(nb)])  # noqa: E731

    def decrease(v):  # (3.16b) at every rate pair
        Yc_, Xc_ = stackY(v), stackX(v)
        Y = np.einsum("pi,irc->prc", bk, Yc_)
        Yn = np.einsum("pi,irc->prc", bn, Yc_)
        X = np.einsum("pi,irc->prc", bk, Xc_)
        AYBX = Ak @ Y + Bk @ X
        LY, RX = L @ Y, Rh @ X
        P = len(Y)
        Z = lambda a, b: np.zeros((P, a, b))  # noqa: E731
        I = lambda a: np.broadcast_to(np.eye(a), (P, a, a))  # noqa: E731
        T = lambda M: np.swapaxes(M, 1, 2)  # noqa: E731
        k = 1.0 - margin            # M - eps diag(Y, Yn, I, I) >= 0 (relative margin)
        return np.block([[k * Y, T(AYBX), T(LY), T(RX)],
                         [AYBX, k * Yn, Z(n, r), Z(n, m)],
                         [LY, Z(r, n), k * I(r), Z(r, m)],
                         [RX, Z(m, n), Z(m, r), k * I(m)]])

    def input_bound(i):  # (3.16c) at every grid point
        def f(v):
            Y = np.einsum("pi,irc->prc", bv, stackY(v))
            Xi = np.einsum("pi,irc->prc", bv, stackX(v))[:, i:i + 1, :]
            a = np.broadcast_to(v["alpha_tilde"] * umax[i] ** 2, (len(Y), 1, 1))
            return np.block([[a, Xi], [np.swapaxes(Xi, 1, 2), Y]])
        return f

    def row_bound(j, b, minus_identity):
        """[[alpha_tilde (b/tx_j)^2, g], [g', Y]] >= 0, g = e_j ((A - I) Y + B X) (or A Y + B X) at
        every grid point: max over the terminal set X(rho) of |e_j (Phi - I) x| (or |e_j Phi x|)
        <= b (Lemma 3.2), in the scaled coordinates."""
        Aj = As[:, j:j + 1, :] - (np.eye(n)[j:j + 1][None] if minus_identity else 0.0)
        Bj = Bs[:, j:j + 1, :]

        def f(v):
            Y = np.einsum("pi,irc->prc", bv, stackY(v))
            X = np.einsum("pi,irc->prc", bv, stackX(v))
            g = Aj @ Y + Bj @ X
            a = np.broadcast_to(v["alpha_tilde"] * (b / tx[j]) ** 2, (len(Y), 1, 1))
            return np.block([[a, g], [np.swapaxes(g, 1, 2), Y]])
        return f

    def state_bound(v):  # (3.16d): alpha_tilde xbar_j^2 - e_j Y e_j' >= 0
        Y = np.einsum("pi,irc->prc", bv, stackY(v))
        return np.concatenate([v["alpha_tilde"] * (xb / tx[j]) ** 2 - Y[:, j, j] for j, xb in xbar.items()])

    def y_above_t(v):  # (3.16e) with Remark 3.7's t: Y >= t I (in the original coordinates)
        Y = np.einsum("pi,irc->prc", bv, stackY(v))
        return Tx @ Y @ Tx - v["t"] * np.eye(n)

    say(f"Corollary 3.1: {len(pts)} grid points, {len(rho)} rate pairs, basis {bas.strings}, "
        f"{(2 * n + r + m)}x{(2 * n + r + m)} LMIs")
    prob = ConicProblem(lay)
    wp = [{"rho": rho[p].tolist(), "rho_next": rho_next[p].tolist()} for p in range(len(rho))]
    wk = [{"rho": q.tolist()} for q in pts]
    prob.add_psd("decrease (3.16b)", decrease, wp)
    for i in range(m):
        if np.isfinite(umax[i]) and obj["kind"] != "max-t":
            prob.add_psd(f"input bound (3.16c) {model.inputs[i]}", input_bound(i), wk)
    if xbar and obj["kind"] != "max-t":
        prob.add_nonneg("state bound (3.16d)", state_bound,
                        [{**w, "state": model.states[j]} for j in xbar for w in wk])
    if not bas.is_constant and obj["kind"] != "max-t":
        # What Corollary 3.1 leaves to the user for parameter-dependent ingredients (the verifier's
        # rate_consistency and successor_bound): the terminal controller's closed loop keeps
        # rho+ - rho in V (|d| |e_j (Phi - I) x| <= v_i) and rho(x+) in P (|e_j Phi x| <= xbar_j)
        # on X(rho); imposed with the same relative shrink as the input and state bounds.
        for i, j, d in _state_schedules(model):
            v = min(-float(model.rate_set[i, 0]), float(model.rate_set[i, 1]))
            if np.isfinite(v) and v > 0:
                prob.add_psd(f"rate consistency {model.parameters[i]}",
                             row_bound(j, v / abs(d) * (1.0 - bound_margin), True), wk)
        for j, xb in xbar.items():
            prob.add_psd(f"successor bound {model.states[j]}", row_bound(j, xb, False), wk)
    prob.add_psd("Y >= t I (3.16e)", y_above_t, wk)
    eps_t = 1e-12
    t_min = 1.0 / obj["p_max"] if obj["kind"] == "pmax" else eps_t
    prob.add_nonneg("t bound", lambda v: np.atleast_1d(v["t"] - t_min), [{"t_min": t_min}])
    prob.add_nonneg("alpha_tilde >= 0", lambda v: np.atleast_1d(v["alpha_tilde"]), [{}])
    if obj["kind"] == "pmax":
        prob.set_objective(lambda v: v["alpha_tilde"])
    elif obj["kind"] == "max-t":
        # any certified P dominates the LQR Riccati solution, so t = lambda_min(Y) <= 1/lambda_max(P_LQR):
        # a valid, non-binding cap that keeps the solver away from huge numbers
        lq = lqr_at(*model.AB(box.center), model.Q, model.R)
        t_cap = 2.0 / float(np.linalg.eigvalsh(lq[0]).max()) if lq is not None else 1e6
        prob.add_nonneg("t cap", lambda v: np.atleast_1d(t_cap - v["t"]), [{"t_cap": t_cap}])
        prob.set_objective(lambda v: -v["t"])
    else:
        prob.set_objective(lambda v: obj["a1"] * v["alpha_tilde"] - obj["a2"] * v["t"])
    t_build = time.perf_counter() - t_start
    say(f"  solving ({prob.families[0].count} decrease LMIs, build {t_build:.1f} s)")
    prob.describe(model=model, points=pts)        # the conditioning line of a failed/poor solve
    z, info = prob.solve(solver=solver, say=say)
    info["build_time_s"] = t_build
    if z is None:
        say("  infeasible or failed: diagnosing with a slack-relaxed re-solve")
        raise SynthesisError(f"Corollary 3.1: the LMI problem (3.16) is {info['status']}",
                             diagnosis=diagnose_conic(prob, solver))
    vals = prob.values(z)
    objective_value = float(prob.c @ z)
    Yc = [Tx @ vals[f"Y{i}"] @ Tx for i in range(nb)]
    Xc = [Tu @ vals[f"X{i}"] @ Tx for i in range(nb)]
    alpha_tilde = float(vals["alpha_tilde"])
    log = []
    if obj["kind"] == "remark-3.7" and objective_value > -1e-9 * max(1.0, obj["a1"] * alpha_tilde):
        log.append("warning: the Remark 3.7 objective a1*alpha_tilde - a2*t is not negative at the optimum: "
                   "a2/a1 is below the threshold inf alpha_tilde/lambda_min(Y), the problem degenerates "
                   "(alpha_tilde -> 0, P -> infinity); raise a2/a1 or use the default p_max objective")
    result = _result(model, bas, Yc, Xc, alpha_tilde, float(vals["t"]), pts, tu,
                     model.scheduled_state_bounds(), model.symmetric_input_bounds())
    result["objective_value"] = objective_value
    result["rate_pairs"] = bool(not bas.is_constant and use_rate_pairs)
    settings = {"grid": None if points is not None else int(grid), "grid_points": pts.tolist(),
                "basis": basis if isinstance(basis, str) else list(basis), "objective": obj,
                "margin": margin, "bound_margin": bound_margin, "solver": solver, "scaling": {"Tx": tx.tolist(), "Tu": tu.tolist()},
                "rate_set": model.rate_set.tolist(), "rate_pairs_count": int(len(rho))}
    info["total_time_s"] = time.perf_counter() - t_start
    summary = {k: result[k] for k in ("alpha", "sigma_max_P", "cond_P", "volume_min")}
    summary.update({"objective_value": result["objective_value"], "time_s": info["total_time_s"],
                    "points": len(pts), "pairs": len(rho)})
    return SynthesisOutcome(None, settings, result, info, summary, log)


def _result(model, bas, Yc, Xc, alpha_tilde, t, pts, tu, xbar, umax):
    from ..certificate import encode_pd
    bv = bas(pts)
    Yp = np.einsum("ki,irc->krc", bv, np.array(Yc))
    ev = np.linalg.eigvalsh(Yp)
    alpha = 1.0 / alpha_tilde if alpha_tilde > 0 else float("inf")
    vols = ellipsoid_volume(alpha * Yp) if np.isfinite(alpha) else np.full(len(pts), np.inf)
    return {
        "Y": encode_pd(bas.strings, Yc),
        "X": encode_pd(bas.strings, Xc),
        "alpha": alpha,
        "alpha_tilde": alpha_tilde,
        "t": t,
        "u_max": umax.tolist(),
        "xbar": {"states": sorted(xbar), "values": [xbar[j] for j in sorted(xbar)]},
        "sigma_max_P": float((1.0 / ev[:, 0]).max()),
        "cond_P": float((ev[:, -1] / ev[:, 0]).max()),
        "volume_min": float(np.min(vols)),
        "volume_at": pts[int(np.argmin(vols))].tolist(),
    }
