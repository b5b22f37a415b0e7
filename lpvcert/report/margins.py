"""Per-point margins of the state-space terminal conditions, in numpy, for the report's maps.

The same dimensionless margins as the verification report (lpvcert.verify.terminal_ss), computed
here by separate code so the maps double as a cross-check; each holds iff it is >= 0:

  decrease    lambda_min(Y^1/2 (P - Phi' P+ Phi - Q - F' R F) Y^1/2): the fraction c of V(x) that
              V drops by beyond the full stage cost, V - V+ >= l + c V (condition 4)
  invariance  lambda_min(Z^1/2 (W - Phi' W+ Phi) Z^1/2) = 1 - ||Lz+^-1 Phi Lz||^2: how much
              x' W x contracts at least (condition 2, (3.14))
  input       1 - max over the terminal set of |u_i| / u_i,max = 1 - sqrt(F_i Z F_i') / u_i,max
  state       1 - max over the terminal set of |x_j| / xbar_j = 1 - sqrt(Z_jj) / xbar_j

with Phi(rho) = A(rho) + B(rho) F(rho), Z(rho) the terminal-set shape matrix (alpha Y for
Corollary 3.1), W = Z^-1, P+ = P(rho+), W+ = W(rho+).  Rate pairs (rho, rho+) come from
lpvcert.params.rate_pairs; each grid point shows its worst pair, input and state.
"""
from __future__ import annotations

import numpy as np

from ..params import param_box, rate_pairs

MAPS = {
    "decrease": "decrease margin (condition 4)",
    "invariance": "invariance margin (condition 2)",
    "input": "input-bound margin (condition 5)",
    "state": "state-bound margin (condition 6)",
}


def _t(M):
    return np.swapaxes(M, -1, -2)


def _chol(M):
    """Cholesky factors of a stack; (factors, ok mask); failed factors are the identity."""
    M = 0.5 * (M + _t(M))
    ok = np.all(np.linalg.eigvalsh(M) > 0, axis=-1)
    safe = np.where(ok[:, None, None], M, np.eye(M.shape[-1]))
    return np.linalg.cholesky(safe), ok


def _lam_min(M):
    return np.linalg.eigvalsh(0.5 * (M + _t(M)))[..., 0]


def decrease_margin(Y, Yn, Phi, F, Q, R):
    L, ok = _chol(Y)
    Ln, okn = _chol(Yn)
    S = np.linalg.solve(Ln, Phi @ L)
    FL = F @ L
    n = Y.shape[-1]
    D = np.eye(n) - _t(S) @ S - _t(L) @ Q @ L - _t(FL) @ R @ FL
    return np.where(ok & okn, _lam_min(D), -np.inf)


def invariance_margin(Z, Zn, Phi):
    Lz, ok = _chol(Z)
    Lzn, okn = _chol(Zn)
    S = np.linalg.solve(Lzn, Phi @ Lz)
    return np.where(ok & okn, _lam_min(np.eye(Z.shape[-1]) - _t(S) @ S), -np.inf)


def input_margin(F, Z, umax):
    """(K, m): 1 - sqrt(F_i Z F_i') / u_i,max; nan where unbounded."""
    v = np.sqrt(np.clip(np.einsum("kic,kcd,kid->ki", F, Z, F), 0.0, None))
    um = np.asarray(umax, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = 1.0 - v / um[None, :]
    out[:, ~np.isfinite(um)] = np.nan
    return out


def state_margin(Z, states, values):
    """(K, len(states)): 1 - sqrt(Z_jj) / xbar_j."""
    d = np.sqrt(np.clip(Z[:, states, states], 0.0, None))
    return 1.0 - d / np.asarray(values, float)[None, :]


def state_space_margins(cert, model, ing, points):
    """The terminal-condition margins of a certificate with Y and X at parameter points.

    For each point the worst margin over its rate pairs (and over inputs and bounded states)
    of each condition in :data:`MAPS` (see the module docstring); all margins are
    dimensionless and a condition holds at a point iff its margin is >= 0.  An input-output
    certificate is read on its latent state (the stage cost of (5.15)).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data (``result.xbar`` gives the bounded states, else the
        model's scheduled state bounds or :func:`io_bounds`).
    model : StateSpaceModel or IOModel
        The certified model.
    ing : Ingredients
        The certificate's ingredients (:class:`lpvcert.report.ingredients.Ingredients`).
    points : numpy.ndarray, shape (K, d)
        The parameter points (e.g. from :func:`lpvcert.report.ingredients.report_grid`).

    Returns
    -------
    dict or None
        ``{"points": points, "decrease": (K,) array}`` plus, when the certificate has a
        terminal set, ``"invariance"`` and, when some input or state is bounded, ``"input"``
        and ``"state"`` ((K,) arrays each); ``-inf`` where Y or Z is not positive definite.
        ``None`` when the certificate has no feedback (Y, X), its state size differs from the
        model's, or the model is of another kind (e.g. a velocity model).
    """
    kind = getattr(model, "type", "state-space")
    if not ing.has_feedback or ing.n != model.n or kind not in ("state-space", "input-output"):
        return None
    box = param_box(model)
    rho, rho_n, idx = rate_pairs(points, box, model.rate_set, constant=ing.constant)
    A, B = model.AB(rho)
    F = ing.F(rho)
    Phi = A + B @ F
    K = len(points)
    out = {"points": points}
    if kind == "state-space":
        dec = decrease_margin(ing.Y(rho), ing.Y(rho_n), Phi, F, model.Q, model.R)
    else:                                   # (5.15): the stage cost of y(k-1), u(k-1) in x(k)
        dec = decrease_margin(ing.Y(rho), ing.Y(rho_n), Phi, np.zeros_like(F), io_stage_weight(model),
                              np.zeros((model.m, model.m)))
    out["decrease"] = _worst(dec, idx, K)
    if not ing.has_set:
        return out
    Z = ing.shape_matrix(rho)
    out["invariance"] = _worst(invariance_margin(Z, ing.shape_matrix(rho_n), Phi), idx, K)
    im = input_margin(F, Z, model.symmetric_input_bounds())
    if im.size and np.isfinite(im).any():
        out["input"] = _worst(np.nanmin(im, axis=1), idx, K)
    xb = (cert.get("result") or {}).get("xbar") or {}
    states = [int(j) for j in xb.get("states", [])]
    values = xb.get("values", [])
    if not states:
        bounds = model.scheduled_state_bounds() if kind == "state-space" else io_bounds(model)
        states, values = sorted(bounds), [bounds[j] for j in sorted(bounds)]
    if states:
        out["state"] = _worst(state_margin(Z, states, values).min(axis=1), idx, K)
    return out


def io_stage_weight(model):
    """Q on y(k-1) and R on u(k-1) of the latent state (5.14): the stage cost of (5.15).

    Parameters
    ----------
    model : IOModel
        The input-output model.

    Returns
    -------
    numpy.ndarray, shape (n, n)
        The weight on the latent state (zero outside the two blocks).
    """
    l, m, ny = model.l, model.m, model.l * model.ndy
    W = np.zeros((model.n, model.n))
    W[:l, :l] = model.Q
    W[ny:ny + m, ny:ny + m] = model.R
    return W


def io_bounds(model):
    """Symmetric bounds on the latent-state coordinates of an input-output model, (5.18d)/(5.18e).

    A scheduling parameter that is an affine function of one past output bounds every lag of
    that output (the largest symmetric interval around 0 that maps into the parameter's range,
    0 when the range does not contain the parameter's value at 0); the finite input bounds
    bound every past input.  Parameters of any other form bound nothing.

    Parameters
    ----------
    model : IOModel
        The input-output model (its ``scheduling``, ``parameter_set``, ``states`` and input
        bounds).

    Returns
    -------
    dict of int to float
        ``{latent index (0-based): bound}``, in the unit of that output or input; empty
        when nothing is bounded.
    """
    import sympy as sp
    out = {}
    states = model.states
    l, ny = model.l, model.l * model.ndy
    for (lo, hi), e in zip(model.parameter_set, model.scheduling):
        free = list(e.free_symbols)
        if len(free) != 1 or free[0].name not in states[:ny]:
            continue
        d = sp.diff(e, free[0])
        if d.free_symbols or d == 0:
            continue
        c0, d = float(e.subs(free[0], 0)), float(d)
        a, b = sorted(((lo - c0) / d, (hi - c0) / d))
        bound = min(abs(a), abs(b)) if a < 0 < b else 0.0
        o = states.index(free[0].name) % l
        for k in range(model.ndy):
            out[k * l + o] = min(out.get(k * l + o, np.inf), bound)
    umax = model.symmetric_input_bounds() if hasattr(model, "symmetric_input_bounds") else \
        np.minimum(np.abs(model.input_bounds[:, 0]), np.abs(model.input_bounds[:, 1]))
    for k in range(model.ndu):
        for i, u in enumerate(umax):
            if np.isfinite(u):
                out[ny + k * model.m + i] = float(u)
    return out


def _worst(values, idx, K):
    out = np.full(K, np.inf)
    np.minimum.at(out, idx, values)
    return out


def worst_point(values, kind=None):
    """Index of the binding (smallest-margin) point of a map.

    Parameters
    ----------
    values : array_like, shape (K,)
        The margins at the map's points; NaN and +inf (no value) are ignored, ``-inf`` (a
        matrix that is not positive definite) counts as the smallest.
    kind : str, optional
        The map's name (unused; kept for callers that pass it).

    Returns
    -------
    int or None
        The index of the smallest margin (the first one on ties), or ``None`` when no point
        has a value.

    Examples
    --------
    >>> from lpvcert.report.margins import worst_point
    >>> worst_point([0.3, -0.1, float("nan"), 0.2]), worst_point([float("nan")])
    (1, None)
    """
    v = np.where(np.isfinite(values) | (np.asarray(values) == -np.inf), values, np.nan)
    if np.all(np.isnan(v)):
        return None
    return int(np.nanargmin(v))


def holds(values, kind=None, tol=1e-9):
    """Whether a margin map holds everywhere: every value >= -tol.

    Parameters
    ----------
    values : array_like
        The margins (NaN fails, +inf passes).
    kind : str, optional
        The map's name (unused).
    tol : float, optional
        The tolerance on rounding (1e-9).

    Returns
    -------
    bool
        True iff every margin is at least ``-tol`` (True for no values).

    Examples
    --------
    >>> from lpvcert.report.margins import holds
    >>> holds([0.2, -1e-12]), holds([0.2, -0.01])
    (True, False)
    """
    return bool(np.all(np.asarray(values, float) >= -tol))
