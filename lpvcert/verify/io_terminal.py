"""Verification of input-output terminal ingredients: Theorem 5.1 and its tracking variant (5.19).

``verify(cert, model, grid=None, **options) -> report`` works in numpy only, on the latent
state x = [y(k-1); ...; y(k-ndy); u(k-1); ...; u(k-ndu)] of (5.14) with the model's own
A_hat(rho), B_hat (lpvcert.model.io).  It decodes Y (constant: Theorem 5.1), X(rho) and alpha
from the certificate, never its LMIs, and recomputes every bound from the model (the bounds the
certificate records are compared, not trusted).  With K = X Y^-1, P = Y^-1, W = alpha Y
(terminal set {x : (x - x_r)' P (x - x_r) <= alpha}, x_r = 0 for regulation):

positivity      lambda_min/lambda_max(Y) > tol, 0 < alpha < inf, alpha * alpha_tilde = 1.
decrease        (5.18b) in P-form, D = P - (A_hat + B_hat K)' P (A_hat + B_hat K) - C_y'QC_y - C_u'RC_u
                (the stage cost of (5.15) on y(k-1), u(k-1)); margin = lambda_min(Y^1/2 D Y^1/2),
                computed as lambda_min(I - S'S - (L_Q C_y L)'(..) - (L_R C_u L)'(..)),
                S = L^-1 (A_hat + B_hat K) L, Y = L L'.  Every point of a grid of P at least 3x
                denser per axis than the synthesis grid (3 (K - 1) + 1, >= 9, plus the synthesis
                points).  Y is constant, so the rate set is not used (no rate pairs needed).
input_bound     (5.18c)/(5.19a): 1 - sqrt(K_i W K_i') / ubar_i on the same grid.
parameter_bound (5.18d)/(5.19b): 1 - sqrt(c W c') / rhobar_j for rho_j = c x + d, c shifted over
                the output lags when it reads y(k-1) only.
past_input_bound (5.18e)/(5.19c): 1 - sqrt(W_jj) / ubar_i for every past input and lag.
reference_set   (tracking) u_s = v(r) inside U and rho_s inside P at every point of a grid of R
                3x denser than the synthesis's: min over r of the box margins.  The ubar, rhobar
                of the conditions above are the minima over this grid (regulation: u_max and the
                box around d).
permutation     the recorded Remark 5.4 permutation T and latent-state order are the model's.
closed_loop     sampled: states x = x_r + xi, xi on and inside the ellipsoid, for each r of a
                reference grid, u = u_s + K(rho(x)) xi, x+ by the exact latent recursion of the
                model with rho = varrho(x).  Margins: containment (rho(x) in P), input (u in U),
                decrease (V - V+ - l)/V with l the stage cost of the deviation, invariance
                1 - V+/alpha.  For regulation the qLPV model is exact and these follow from the
                conditions above; for tracking they test what (5.19) neglects: away from rho_s the
                deviation dynamics carry the offset A0^-1 ((A0 - sum A_i) r - sum B_j u_s)(rho).

Tolerance: margin >= -tol (default 1e-9, relative); positivity needs > tol and the decrease > 0
when the synthesis imposed a margin.
"""
from __future__ import annotations

import time

import numpy as np

from ..certificate import CertificateError, decode_pd
from ..params import Basis, Box, grid as make_grid, param_box
from ._linalg import finite_or, lam_min, rel_lam_min, tr

TOL = 1e-9


# ------------------------------------------------------------------ reading the certificate
def ingredients(cert, model, tracking=None):
    """Y (n, n), X basis and coefficients, alpha from the certificate (shapes checked).

    ``tracking``: the tracking variant (5.19) (the method registry passes it); None reads it
    from the result (a tracking result records its tightened bounds under ``tracking``).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : IOModel
        Its model.
    tracking : bool, optional
        The tracking variant; None reads it from the result.

    Returns
    -------
    dict
        Y, the X basis and coefficients, alpha, the permutation and, for tracking, the bounds.

    Raises
    ------
    lpvcert.certificate.CertificateError
        When a field is missing or has the wrong shape.
    """
    res = cert.get("result") if isinstance(cert, dict) else None
    if not isinstance(res, dict):
        raise CertificateError("result: missing or not an object")
    if tracking is None:
        tracking = "tracking" in res
    for key in ("Y", "X", "alpha"):
        if key not in res:
            raise CertificateError(f"result.{key}: missing")
    ybasis, Yc = decode_pd(res["Y"], "result.Y")
    xbasis, Xc = decode_pd(res["X"], "result.X")
    n, m = model.n, model.m
    if Yc.shape[1:] != (n, n) or Xc.shape[1:] != (m, n):
        raise CertificateError(f"result: Y must be {n}x{n} and X {m}x{n} (the latent state of the model)")
    if len(ybasis) != 1 or ybasis[0].strip() != "1":
        raise CertificateError("result.Y: Theorem 5.1 has a constant Y (basis ['1'])")
    try:
        alpha = float(res["alpha"])
    except (TypeError, ValueError):
        raise CertificateError("result.alpha: not a number") from None
    try:
        xb = Basis.from_strings(xbasis, model.parameters)
    except ValueError as exc:
        raise CertificateError(f"result.X.basis: {exc}") from None
    return {"method": cert.get("method"), "tracking": bool(tracking), "Y": 0.5 * (Yc[0] + Yc[0].T),
            "X_basis": xb, "X_coeffs": Xc, "alpha": alpha, "alpha_tilde": res.get("alpha_tilde"),
            "result": res}


# ------------------------------------------------------------------ grids and helpers
def axis_counts(k, dim):
    return [int(k)] * dim if np.ndim(k) == 0 else [int(v) for v in k]


def denser(k_synth, dim, given=None):
    """Points per axis: ``given``, else 3 (K - 1) + 1 and at least 9."""
    if given is not None:
        return axis_counts(given, dim)
    ks = axis_counts(k_synth if k_synth is not None else 5, dim)
    return [max(9, 3 * (k - 1) + 1) for k in ks]


def unique_rows(P):
    if P.shape[1] == 0:
        return P[:1]
    _, keep = np.unique(np.round(P, 12), axis=0, return_index=True)
    return P[np.sort(keep)]


def condition(margins, where, rule, **extra):
    """{"min_margin", "where", "ok", "points", "rule", ...}; rule = (">" | ">=", bound)."""
    mg = finite_or(np.asarray(margins, float).ravel())
    op, bound = rule
    if mg.size == 0:
        return {"min_margin": None, "where": None, "ok": True, "points": 0, "rule": f"margin {op} {bound:g}", **extra}
    k = int(np.argmin(mg))
    v = float(mg[k])
    ok = v > bound if op == ">" else v >= bound
    return {"min_margin": v, "where": where(k), "ok": bool(ok), "points": int(mg.size),
            "rule": f"margin {op} {bound:g}", **extra}


def selectors(model):
    """The selectors of the latest output and input in the latent state (5.14).

    Parameters
    ----------
    model : IOModel
        The model.

    Returns
    -------
    tuple of numpy.ndarray
        Cy (l, n) and Cu (m, n): y(k-1) = Cy x and u(k-1) = Cu x.
    """
    n, l, m = model.n, model.l, model.m
    Cy = np.zeros((l, n))
    Cy[:, :l] = np.eye(l)
    Cu = np.zeros((m, n))
    Cu[:, l * model.ndy:l * model.ndy + m] = np.eye(m)
    return Cy, Cu


def factor(M):
    """A factor L with L'L = M (M positive semidefinite)."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    keep = w > 1e-14 * max(1.0, w.max())
    return (V[:, keep] * np.sqrt(w[keep])).T


def gains(ing, rho):
    """K(rho) = X(rho) Y^-1 at points rho (K, n_rho) -> (K, m, n)."""
    X = np.einsum("kb,bij->kij", ing["X_basis"](rho), ing["X_coeffs"])
    return tr(np.linalg.solve(ing["Y"], tr(X)))


# ------------------------------------------------------------------ bounds from the model
def bound_rows(model):
    """(kind, label, row c, index) of (5.18d)/(5.18e): parameters and past inputs.

    Parameters
    ----------
    model : IOModel
        The model.

    Returns
    -------
    list of tuple or None
        The rows; None when the scheduling is not affine in the latent state.
    """
    rows = []
    sm = model.scheduling_map() if model.n_rho else (np.zeros((0, model.n)), np.zeros(0))
    if sm is None:
        return None
    l = model.l
    for j, c in enumerate(sm[0]):
        if not np.any(c):
            continue
        if np.all(c[l:] == 0):
            for k in range(model.ndy):
                s = np.zeros(model.n)
                s[k * l:(k + 1) * l] = c[:l]
                rows.append(("parameter", {"parameter": model.parameters[j], "lag": k + 1}, s, j))
        else:
            rows.append(("parameter", {"parameter": model.parameters[j], "lag": None}, c, j))
    o = l * model.ndy
    for k in range(model.ndu):
        for i in range(model.m):
            e = np.zeros(model.n)
            e[o + k * model.m + i] = 1.0
            rows.append(("past_input", {"input": model.inputs[i], "lag": k + 1}, e, i))
    return rows


def steady_bounds(model, refs):
    """ubar, rhobar: room around the steady states inside U and P, minimized over refs
    (None: regulation).  Also the per-reference box margins (K,) for the reference_set check."""
    lo_u, hi_u = model.input_bounds.T
    lo_p, hi_p = model.parameter_set.T
    if refs is None:
        u_s = np.zeros((1, model.m))
        rho_s = np.atleast_2d(model.schedule(np.zeros(model.n))) if model.n_rho else np.zeros((1, 0))
    else:
        u_s, rho_s = model.steady_input(refs)
    du = np.minimum(hi_u - u_s, u_s - lo_u)
    dp = np.minimum(hi_p - rho_s, rho_s - lo_p)
    half_u = np.where(np.isfinite(hi_u - lo_u), (hi_u - lo_u) / 2, np.inf)
    rel = np.hstack([du / half_u, dp / ((hi_p - lo_p) / 2)]) if model.n_rho else du / half_u
    rel = np.where(np.isnan(rel), np.inf, rel)
    return {"u": du.min(axis=0), "rho": dp.min(axis=0) if model.n_rho else np.zeros(0),
            "u_s": u_s, "rho_s": rho_s, "rel": rel.min(axis=1) if rel.shape[1] else np.ones(len(u_s))}


# ------------------------------------------------------------------ conditions
def positivity(ing, tol):
    rel = float(finite_or(rel_lam_min(ing["Y"][None]))[0])
    a = ing["alpha"]
    parts = {"Y": rel, "alpha": a}
    m = rel if (np.isfinite(a) and a > 0) else -1.0
    at = ing["alpha_tilde"]
    if at is not None and np.isfinite(a) and a > 0:
        try:
            mis = abs(float(at) * a - 1.0)
        except (TypeError, ValueError):
            mis = np.inf
        parts["alpha_times_alpha_tilde_minus_1"] = mis
        if mis > 1e-9:
            m = -1.0
    return condition([m], lambda k: {}, (">", tol), definition="lambda_min/lambda_max(Y); 0 < alpha < inf; "
                     "alpha*alpha_tilde = 1", parts=parts)


def decrease_margins(ing, model, pts):
    """lambda_min(L'(P - Phi'P Phi - C_y'QC_y - C_u'RC_u)L) at each point, Y = L L'."""
    Y = ing["Y"]
    try:
        L = np.linalg.cholesky(Y)
    except np.linalg.LinAlgError:
        return np.full(len(pts), -np.inf)
    A, B = model.AB(pts)
    Phi = A + B @ gains(ing, pts)
    S = np.linalg.solve(L, Phi @ L)
    Cy, Cu = selectors(model)
    GQ, GR = factor(model.Q) @ Cy @ L, factor(model.R) @ Cu @ L
    D = np.eye(model.n) - tr(S) @ S - GQ.T @ GQ - GR.T @ GR
    return lam_min(D)


def input_margins(ing, model, pts, ubar):
    """1 - sqrt(K_i W K_i') / ubar_i for bounded inputs: (K, #bounded), indices."""
    W = ing["alpha"] * ing["Y"]
    Kg = gains(ing, pts)
    q = np.einsum("kin,nl,kil->ki", Kg, W, Kg)
    idx = np.flatnonzero(np.isfinite(ubar))
    with np.errstate(divide="ignore", invalid="ignore"):
        mg = 1 - np.sqrt(np.maximum(q[:, idx], 0)) / ubar[idx]
    mg = np.where(ubar[idx] > 0, mg, -np.inf)
    return mg, idx


def row_margins(ing, rows, bounds):
    W = ing["alpha"] * ing["Y"]
    out = []
    for kind, lab, c, j in rows:
        b = bounds["rho"][j] if kind == "parameter" else bounds["u"][j]
        if not np.isfinite(b):
            continue
        v = 1 - np.sqrt(max(float(c @ W @ c), 0.0)) / b if b > 0 else -np.inf
        out.append((kind, lab, v, float(b)))
    return out


def permutation_check(ing, model):
    res = ing["result"]
    rec = res.get("permutation") or {}
    T = np.asarray(rec.get("T", []), float)
    ok_T = T.shape == (model.n, model.n) and np.array_equal(T, model.permutation())
    ok_s = res.get("latent_state") == model.states
    return {"min_margin": None, "where": None, "ok": bool(ok_T and ok_s), "points": 0,
            "rule": "equal to the model's", "definition": "Remark 5.4 permutation T and the latent-state order (5.14)",
            "latent_state": model.states}


# ------------------------------------------------------------------ sampled closed loop
def sample_directions(n, count, rng):
    d = rng.normal(size=(count, n))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def closed_loop(ing, model, refs, samples, seed):
    """Sampled states in the (translated) ellipsoid, one step of the exact latent recursion."""
    rng = np.random.default_rng(seed)
    Y, alpha = ing["Y"], ing["alpha"]
    P = np.linalg.inv(Y)
    Lw = np.linalg.cholesky(alpha * Y)
    Cy, Cu = selectors(model)
    if refs is None:
        refs_, u_s = np.zeros((1, model.l)), np.zeros((1, model.m))
    else:
        refs_, u_s = refs, model.steady_input(refs)[0]
    scales = np.array([1.0, 0.999, 0.7, 0.3])
    lo_p, hi_p = model.parameter_set.T
    lo_u, hi_u = model.input_bounds.T
    out = {k: [] for k in ("containment", "input", "decrease", "invariance")}
    where = []
    for r, us in zip(refs_, u_s):
        xr = model.steady_latent(r, us)
        d = sample_directions(model.n, samples, rng)
        xi = (np.repeat(scales, samples)[:, None] * np.tile(d, (len(scales), 1))) @ Lw.T
        x = xr + xi
        rho = model.schedule(x)
        cont = np.min(np.minimum(hi_p - rho, rho - lo_p) / ((hi_p - lo_p) / 2), axis=1) if model.n_rho \
            else np.ones(len(x))
        rho_c = np.clip(rho, lo_p, hi_p)          # K(rho) is certified on P only
        u = us + np.einsum("kij,kj->ki", gains(ing, rho_c), xi)
        half = np.where(np.isfinite(hi_u - lo_u), (hi_u - lo_u) / 2, np.inf)
        inp = np.min(np.minimum(hi_u - u, u - lo_u) / half, axis=1)
        xn = model.latent_step(x, u)
        V = np.einsum("ki,ij,kj->k", xi, P, xi)
        xin = xn - xr
        Vn = np.einsum("ki,ij,kj->k", xin, P, xin)
        ey, eu = xi @ Cy.T, xi @ Cu.T
        ell = np.einsum("ki,ij,kj->k", ey, model.Q, ey) + np.einsum("ki,ij,kj->k", eu, model.R, eu)
        out["containment"].append(cont)
        out["input"].append(inp)
        out["decrease"].append((V - Vn - ell) / V)
        out["invariance"].append(1 - Vn / alpha)
        where.append(np.column_stack([np.repeat(r[None], len(x), 0), x]))
    return {k: np.concatenate(v) for k, v in out.items()}, np.vstack(where)


# ------------------------------------------------------------------ the verifier
def verify(cert, model, grid=None, tol=TOL, strict=False, reference_grid=None, closed_loop_samples=200,
           closed_loop_references=5, seed=0, closed_loop_check=True, tracking=None, **options):
    """Verify a Theorem 5.1 certificate on a grid.

    Verify a Theorem 5.1 certificate (regulation, or tracking (5.19) with ``tracking=True``;
    None: read from the result) against ``model``.

    Options: ``grid`` points per axis of P (int or list); ``reference_grid`` points per axis of
    R (tracking); ``tol``; ``strict`` (margin > 0 everywhere); ``closed_loop_check`` and its
    ``closed_loop_samples`` directions per reference, ``closed_loop_references`` per axis,
    ``seed``.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : IOModel
        Its model.
    grid : int or list of int, optional
        Points per axis of P.
    tol : float, optional
        The tolerance of the margins.
    strict : bool, optional
        Require a positive margin everywhere.
    reference_grid : int or list of int, optional
        Points per axis of R (tracking).
    closed_loop_samples : int, optional
        Directions per reference of the closed-loop check.
    closed_loop_references : int, optional
        References per axis of the closed-loop check.
    seed : int, optional
        The seed of the samples.
    closed_loop_check : bool, optional
        Run the sampled closed-loop check.
    tracking : bool, optional
        The tracking variant; None reads it from the result.
    **options
        Refused: an unknown option raises TypeError.

    Returns
    -------
    dict
        The verification report.

    Raises
    ------
    lpvcert.certificate.CertificateError
        When the model is not input-output or its scheduling is not affine in the latent state.
    """
    if options:
        raise TypeError(f"verify: unknown option(s) {', '.join(sorted(options))}")
    if getattr(model, "type", None) != "input-output":
        raise CertificateError("Theorem 5.1 certificates need an input-output model")
    t0 = time.perf_counter()
    ing = ingredients(cert, model, tracking)
    settings = cert.get("settings") or {}
    box = param_box(model)
    kv = denser(settings.get("grid") or _count_axes(settings.get("grid_points"), box), box.dim, grid)
    pts = make_grid(box, kv)
    extra = settings.get("grid_points")
    if extra and box.dim:
        E = np.atleast_2d(np.asarray(extra, float))
        if E.shape[1] == box.dim:
            pts = unique_rows(np.vstack([pts, E[box.contains(E)]]))
    rule = lambda: (">", 0.0) if strict else (">=", -tol)  # noqa: E731
    notes = []
    cond = {"positivity": positivity(ing, tol)}
    rows = bound_rows(model)
    if rows is None:
        raise CertificateError("the model's scheduling is not affine in the latent state: Theorem 5.1 does not apply")

    refs, krv = None, None
    if ing["tracking"]:
        if model.reference_set is None:
            raise CertificateError("a tracking certificate needs the model's [reference_set]")
        rbox = Box(np.asarray(model.reference_set, float))
        krv = denser(settings.get("reference_grid"), rbox.dim, reference_grid)
        refs = make_grid(rbox, krv)
    bounds = steady_bounds(model, refs)

    dec = decrease_margins(ing, model, pts) if cond["positivity"]["ok"] else np.full(len(pts), -np.inf)
    strict_dec = strict or float(settings.get("margin") or 0.0) > 0
    cond["decrease"] = condition(dec, lambda k: {"rho": pts[k].tolist()}, (">", 0.0) if strict_dec else rule(),
                                 definition="lambda_min(Y^1/2 (P - Phi'P Phi - C_y'QC_y - C_u'RC_u) Y^1/2) (5.18b)")
    inp, idx = input_margins(ing, model, pts, bounds["u"])
    ni = max(1, len(idx))
    cond["input_bound"] = condition(
        inp, lambda k: {"rho": pts[k // ni].tolist(), "input": model.inputs[idx[k % ni]]}, rule(),
        definition="1 - sqrt(K_i W K_i')/ubar_i (5.18c)/(5.19a), ubar_i = min(hi_i - u_s, u_s - lo_i) in the "
        "actual box", u_bar=bounds["u"].tolist(),
        **({"reason": "; ".join(f"input_bounds.{model.inputs[i]} = [{model.input_bounds[i, 0]:g}, "
                                f"{model.input_bounds[i, 1]:g}] leaves no room around the steady input"
                                for i in np.flatnonzero(~(bounds["u"] > 0)))}
           if np.any(~(bounds["u"] > 0)) else {}))
    rm = row_margins(ing, rows, bounds)
    for kind, eq in (("parameter", "(5.18d)/(5.19b)"), ("past_input", "(5.18e)/(5.19c)")):
        sel = [r for r in rm if r[0] == kind]
        cond[f"{kind}_bound"] = condition([r[2] for r in sel], lambda k, s=sel: {**s[k][1], "bound": s[k][3]}, rule(),
                                          definition=f"1 - sqrt(c W c')/bound {eq}",
                                          **({"rho_bar": bounds["rho"].tolist()} if kind == "parameter" else {}))
    if ing["tracking"]:
        cond["reference_set"] = condition(
            bounds["rel"], lambda k: {"r": refs[k].tolist(), "u_s": bounds["u_s"][k].tolist(),
                                      "rho_s": bounds["rho_s"][k].tolist()}, (">", 0.0),
            definition="min box margin of u_s = v(r) in U and rho_s in P, relative to the half-widths",
            grid=krv, points_r=int(len(refs)))
    cond["permutation"] = permutation_check(ing, model)
    rec = (ing["result"].get("bounds") or {})
    for key in ("u", "rho"):
        if key in rec and np.any(np.asarray(rec[key], float) > np.asarray(bounds[key]) * (1 + 1e-9) + 1e-12):
            notes.append(f"the certificate's recorded {key}-bounds exceed the model's on the verification grid")

    if closed_loop_check and cond["positivity"]["ok"]:
        cr = None
        if ing["tracking"]:
            cr = make_grid(Box(np.asarray(model.reference_set, float)), closed_loop_references)
        raw, where = closed_loop(ing, model, cr, closed_loop_samples, seed)
        nl = model.l
        wfun = lambda k: {"r": where[k, :nl].tolist(), "x": where[k, nl:].tolist()}  # noqa: E731
        for key, text in (("containment", "min_j box margin of varrho(x) in P"),
                          ("input", "min_i box margin of u = u_s + K(rho) (x - x_r) in U"),
                          ("decrease", "(V - V+ - l)/V along the exact latent recursion"),
                          ("invariance", "1 - V+/alpha")):
            cond[f"closed_loop_{key}"] = condition(raw[key], wfun, rule(), definition=text, sampled=True,
                                                   references=1 if cr is None else int(len(cr)))
    failed = [k for k, c in cond.items() if not c["ok"]]
    used = [c["min_margin"] for c in cond.values() if c["min_margin"] is not None]
    return {
        "status": "failed" if failed else "verified",
        "method": "grid",
        "certificate_method": ing["method"],
        "grid": kv,
        "synthesis_grid": settings.get("grid"),
        "points": int(len(pts)),
        "pairs": 0,
        "rate_offsets": "none (Y is parameter independent: the rate set is not used)",
        "reference_grid": krv,
        "reference_points": None if refs is None else int(len(refs)),
        "tol": tol,
        "min_margin": float(min(used)) if used else None,
        "conditions": cond,
        "failed": failed,
        "model_sha256": model.sha256,
        "model_sha256_matches": (cert.get("model") or {}).get("sha256") == model.sha256,
        "notes": notes,
        "time_s": round(time.perf_counter() - t0, 4),
    }


def _count_axes(points, box):
    if not points:
        return None
    P = np.atleast_2d(np.asarray(points, float))
    if P.shape[1] != box.dim:
        return None
    return [len(np.unique(np.round(P[:, i], 12))) for i in range(box.dim)]
