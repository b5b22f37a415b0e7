"""The proof of a Theorem 7.1 certificate: ``prove_dissipation(cert, model, ...) -> report``
(status "proven" | "sampled"; see :func:`prove_dissipation`)."""
from __future__ import annotations

import time

import numpy as np

from ..certificate import CertificateError
from .dissipation import direct_plant, lft_errors, lifted_box, lmi_matrix, read_certificate, supply_rows
from .proof import norm2_bound, safe_lower


def prove_dissipation(cert, model, samples=4000, seed=0, progress=None, max_cells=None, time_budget_s=None,
                      **options):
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
        the identity holds up to E(delta) = G_Psi - F_u; with |E(delta)| <= eps on the box,
        |y'Wy - y~'Wy~| <= ||W|| (2 g eps + eps^2) |(x, w)|^2 (g = sup ||F_u||), so the true
        closed loop is dissipative as long as ||W|| (2 g eps + eps^2) < mu: the report gives the
        absorbable eps* (that equation solved) next to the discrepancy.  A rigorous bound of
        sup |E| needs an exact (rational) expansion of F_u, which this version does not do
        (F_u is rational in 14+ lifted parameters and (I - M11 Theta) is not nilpotent): the
        discrepancy is sampled (vertices, uniform points, 3x box), so (b), and with it the
        report, stays "sampled" -- never "proven" on a sampled premise.
    The sampled dissipation inequality of lpvcert.verify.dissipation.verify is the second,
    independent check.  ``max_cells`` and ``time_budget_s`` (the proof budget) are accepted for
    the common prover interface; the proof is one matrix and a bounded sample."""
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

    # (b) the LFT against the model: sampled discrepancy and what the margin absorbs
    errs = lft_errors(model, data, samples, seed)
    bounds = lifted_box(model, data["N"], data["plant"])
    rng = np.random.default_rng(seed + 2)
    pts = np.vstack([bounds[:, 0] + rng.integers(0, 2, size=(200, bounds.shape[0])) * (bounds[:, 1] - bounds[:, 0]),
                     rng.uniform(bounds[:, 0], bounds[:, 1], size=(200, bounds.shape[0]))])
    Gd = direct_plant(model, pts, data["N"], data["plant"], data["Q"], data["R"], data["Pf"], data["factorization"])
    gnorm = float(np.linalg.norm(Gd, ord=2, axis=(1, 2)).max())
    sizes, terms = supply_rows(data, n)
    Mz_norm = sum(abs(wgt) * (1.0 if W is None else float(np.linalg.norm(W, 2))) for wgt, _, _, W in terms)
    Wn = max(float(np.linalg.norm(P, 2)), abs(data["tau"]) * Mz_norm)
    eps_star = (-gnorm + np.sqrt(gnorm ** 2 + mu / Wn)) if mu > 0 and Wn > 0 else 0.0
    scale = max(1.0, float(np.abs(Gd).max()))
    eps_abs = max(errs.values()) * scale
    conds["lft_exactness"] = {
        "status": "open", "worst_bound": None,
        "sampled_max_abs_error": eps_abs, "sampled_max_rel_error": errs, "absorbable_error": float(eps_star),
        "sampled_ratio": float(eps_abs / eps_star) if eps_star > 0 else None,
        "definition": "sup over the lifted box of |G_Psi(delta) - F_u(M, Theta(delta))| <= eps with "
                      "||W|| (2 g eps + eps^2) < mu (module doc)",
        "reason": "the discrepancy is sampled, not enclosed: no rigorous bound of the stored LFT's rounding "
                  "error over the lifted box"}
    failed = [k for k, c in conds.items() if c["status"] != "proven"]
    return {"status": "proven" if not failed else "sampled",
            "method": "lmi-7.16 (interval, rounding-safe eigenvalue bound) + lft exactness",
            "cells": 1, "closed": 1 if conds["lmi_7_16"]["status"] == "proven" else 0, "open": len(failed),
            "worst_bound": mu, "conditions": conds, "failed": failed, "open_cells": [], "supported": True,
            "time_s": round(time.perf_counter() - t0, 3),
            "assumptions": ["IEEE double arithmetic, round to nearest; a-priori rounding-error bounds"]}
