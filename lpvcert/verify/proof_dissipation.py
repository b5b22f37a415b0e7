"""The proof of a Theorem 7.1 certificate: ``prove_dissipation(cert, model, ...) -> report``
(status "proven" | "sampled"; see :func:`prove_dissipation`)."""
from __future__ import annotations

import time

import numpy as np

from ..certificate import CertificateError
from .dissipation import lft_errors, lmi_matrix, read_certificate, supply_rows
from .proof import norm2_bound, safe_lower


def prove_dissipation(cert, model, samples=4000, seed=0, progress=None, max_cells=None, time_budget_s=None,
                      degrees=(4, 5, 6), **options):
    """A proof of a Theorem 7.1 certificate: report {status: proven | sampled, conditions, ...}.

    (a) ``lmi_7_16``: (7.16) is parameter free.  The verifier encloses the exact matrix that the
        stored floats (M, P, tau, D, G) define (interval products with a-priori rounding bounds,
        :func:`lmi_matrix` with interval=True) and bounds lambda_max(L) <= -safe_lower(-L_mid)
        + ||L_rad||_2 (Weyl); with P > 0, tau > 0, D_b = D_b' >= 0 (proven by the rounding-safe
        Cholesky) and G_b = -G_b' exactly, the full-block S-procedure with D/G scalings
        (Lemma 7.2) gives, for the nominal LFT F_u(M, Theta), the dissipation inequality with a
        proven margin mu:  y~'W y~ - x'Px <= -mu |(x, w)|^2,  y~ = F_u(M, Theta)(x, w),
        W = diag(P, tau M_z).
    (b) ``lft_exactness``: what (a) certifies transfers to the model only if F_u(M, Theta(delta))
        is the model's G_Psi(delta) on the whole lifted box.  The stored M is floating point, so
        the identity holds up to E(delta) = G_Psi - F_u.  lpvcert.verify.lft_exact proves
        sup_box ||E(delta)||_2 <= eps: ||M11||_2 < 1 (so I - M11 Theta is invertible on the box
        and F_u is its Neumann series), the series' coefficients up to degree D against the
        model's own polynomial G_Psi (expanded by the verifier from the sympy matrices in exact
        rational arithmetic, then interval-enclosed), and majorants of both tails beyond D.
        With y = G_Psi v, y~ = F_u v, v = (x, w), |y~| <= g |v| (g = ||M22|| + ||M21|| ||M12|| /
        (1 - ||M11||), rounding-safe) and W = diag(P, tau M_z):
            y'Wy - y~'Wy~ = 2 y~'W E v + (E v)'W(E v) <= ||W|| (2 g eps + eps^2) |v|^2,
        so the model's closed loop satisfies the dissipation inequality of Theorem 7.1 with margin
        mu - ||W|| (2 g eps + eps^2), which must be > 0 (computed with upward rounding).
        Theorem: if (a) holds and that margin is positive, then for every lifted parameter in the
        box, V(x+) - V(x) + tau sigma(z) <= -(mu - ||W|| (2 g eps + eps^2)) |(x, w)|^2 for the
        model's prediction, which with the sector condition (7.11) of the QP is Theorem 7.1's
        decrease of V along the closed loop.  Models not polynomial in rho are not covered (the
        report then stays "sampled", with the sampled discrepancy as information).
    The sampled dissipation inequality of lpvcert.verify.dissipation.verify is the second,
    independent check.  ``max_cells`` and ``time_budget_s`` (the proof budget) are accepted for
    the common prover interface; the proof is one matrix and a bounded sample.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel
        Its model.
    samples : int, optional
        Random lifted parameters of the sampled part.
    seed : int, optional
        The seed of the samples.
    progress : callable, optional
        Called with progress lines.
    max_cells, time_budget_s : optional
        Accepted for a uniform prover interface.
    degrees : sequence of int, optional
        The truncation degrees of the exact LFT bound (lpvcert.verify.lft_exact).
    **options
        Refused: an unknown option raises TypeError.

    Returns
    -------
    dict
        The proof report.
    """
    t0 = time.perf_counter()
    if options:
        raise TypeError(f"prove_dissipation: unknown option(s) {', '.join(sorted(options))}")
    try:
        if getattr(model, "type", None) != "state-space":
            raise CertificateError("Theorem 7.1 certificates need a state-space model")
        data = read_certificate(cert, model)
    except CertificateError as exc:
        return {"status": "sampled", "method": "lmi-7.16 (rounding-safe) + lft", "supported": False,
                "conditions": {}, "failed": ["format"], "notes": [f"not proven: {exc}"],
                "time_s": round(time.perf_counter() - t0, 3)}
    n = model.n
    conds = {}
    Lm, Lr = lmi_matrix(data, n, interval=True)
    upper = float(-safe_lower(-Lm[None])[0] + norm2_bound(Lr[None])[0])
    mu = -upper
    P = data["P"]
    p_low = float(safe_lower(0.5 * (P + P.T)[None])[0])
    d_ok, d_low = True, np.inf
    for Db in data["D"]:
        if not np.array_equal(Db, Db.T):
            d_ok = False
        if np.any(Db):
            lo = float(safe_lower(Db[None])[0])
            d_low = min(d_low, lo)
            d_ok &= lo > 0
    g_ok = all(np.array_equal(Gb, -Gb.T) for Gb in data["G"])
    box_ok = bool(np.allclose(data["box"], model.parameter_set, rtol=0, atol=1e-12))
    parts = {"lambda_max_upper": upper, "lambda_min_P_lower": p_low, "tau": data["tau"],
             "lambda_min_D_lower": None if d_low == np.inf else d_low, "D_symmetric_psd": bool(d_ok),
             "G_skew_exact": bool(g_ok), "box_is_model_box": box_ok}
    ok = mu > 0 and p_low > 0 and data["tau"] > 0 and d_ok and g_ok and box_ok
    conds["lmi_7_16"] = {"status": "proven" if ok else "violated", "worst_bound": mu, "size": int(Lm.shape[0]),
                         "definition": "lambda_max of (7.16) from the stored floats, interval-enclosed, "
                                       "rounding-safe Cholesky; P > 0, tau > 0, D_b >= 0, G_b = -G_b'", **parts}

    # (b) the LFT against the model: a rigorous bound of the discrepancy, and what the margin absorbs
    from ._interval import up
    from .lft_exact import lft_distance, norm2_rect
    nd = data["nd"]
    M = data["M"]
    sizes, terms = supply_rows(data, n)
    Mz_norm = sum(abs(wgt) * (1.0 if W is None else norm2_rect(np.abs(W))) for wgt, _, _, W in terms)
    Wn = float(up(max(norm2_rect(np.abs(P)), up(abs(data["tau"]) * Mz_norm))))
    n11 = norm2_rect(np.abs(M[:nd, :nd])) if nd else 0.0
    if not nd:
        g = norm2_rect(np.abs(M))
    elif n11 < 1:                  # ||F_u|| <= ||M22|| + ||M21|| ||M12|| / (1 - ||M11||) on the box
        g = float(up(norm2_rect(np.abs(M[nd:, nd:]))
                     + up(norm2_rect(np.abs(M[nd:, :nd])) * norm2_rect(np.abs(M[:nd, nd:]))) / (1.0 - n11) * (1 + 1e-15)))
    else:
        g = np.inf
    eps_star = (-g + np.sqrt(g ** 2 + mu / Wn)) if mu > 0 and Wn > 0 and np.isfinite(g) else 0.0
    dist = lft_distance(model, data, degrees=degrees, target=0.25 * eps_star if eps_star > 0 else None)
    errs = lft_errors(model, data, min(samples, 1000), seed)
    lc = {"sampled_max_rel_error": errs, "absorbable_error": float(eps_star), "g_bound": g, "W_norm_bound": Wn,
          "definition": "sup over the lifted box of ||G_Psi(delta) - F_u(M, Theta(delta))||_2 <= eps (proven, "
                        "lpvcert.verify.lft_exact) with mu - ||W|| (2 g eps + eps^2) > 0 (module doc)"}
    if dist.get("supported"):
        eps = float(dist["eps"])
        loss = float(up(Wn * up(2.0 * g * eps + eps * eps)))
        rest = mu - loss
        lc.update({"eps": eps, "bound": dist, "margin_after_lft": rest, "ratio": float(eps / eps_star) if eps_star > 0 else None})
        lc["status"] = "proven" if (rest > 0 and conds["lmi_7_16"]["status"] == "proven") else "open"
        lc["worst_bound"] = rest
        if lc["status"] != "proven":
            lc["reason"] = "the LFT discrepancy bound is not absorbed by the LMI margin"
    else:
        lc.update({"status": "open", "worst_bound": None, "reason": dist.get("reason", "no bound")})
    conds["lft_exactness"] = lc
    failed = [k for k, c in conds.items() if c["status"] != "proven"]
    return {"status": "proven" if not failed else "sampled",
            "method": "lmi-7.16 (interval, rounding-safe eigenvalue bound) + lft exactness (exact expansion, tails)",
            "cells": 1, "closed": 1 if conds["lmi_7_16"]["status"] == "proven" else 0, "open": len(failed),
            "worst_bound": min([mu] + [c["worst_bound"] for c in conds.values() if c.get("worst_bound") is not None]),
            "conditions": conds, "failed": failed, "open_cells": [], "supported": True,
            "time_s": round(time.perf_counter() - t0, 3),
            "assumptions": ["IEEE double arithmetic, round to nearest; a-priori rounding-error bounds"]}
