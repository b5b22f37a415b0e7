"""Verification of Theorem 7.1 certificates (MPC without terminal constraints), numpy only.

A certificate holds the horizon N, the storage matrix P, tau, the D/G multiplier blocks and the
nominal plant M of the LFT  G_Psi(P) = F_u(M, Theta)  (Figure 7.4b).  Three conditions:

``lmi_7_16``
    LMI (7.16) re-evaluated from the stored M, P, tau, D, G (eigenvalues), and the multiplier
    structure (D_b = D_b' >= 0, G_b = -G_b', tau > 0, P > 0).  Together with an exact LFT this
    is the proof: the full-block S-procedure with D/G scalings (Lemma 7.2).
``lft_reproduction``
    the stored LFT against the augmented plant evaluated directly, at random lifted parameter
    vectors in the box, at its vertices, and at 3x the box (an LFT is an identity of rational
    functions, so it must hold there too).
``dissipation_sampled``
    independent of the LFT: at thousands of lifted parameter vectors (all vertices of the
    lifted box when there are at most ``max_vertices``, else random vertices) the dissipation
    inequality of the proof of Theorem 7.1,

        [*]' P [A(rho_plant)  B(rho_plant) K_u]  -  diag(P, 0)
          + tau [*]' M [C_z(P)  D_zw(P)]   <  0,     C_z = [K_x(P); 0; 0],  D_zw = [0; Gamma(P); I],

    with A(rho_k), B(rho_k) from the model, Phi(P), Gamma(P) of (3.5), K_x(P) = -2 Gamma' Qhat Phi
    and Psi(P) of (7.12) computed directly (no Theta).  Margin: -lambda_max of the left side.

Lifted parameter vectors are ordered [rho^(0), ..., rho^(N-1)] (rho^(j) the parameter of the
j-th prediction step, rho^(0) = rho_k) and, when the plant's parameter is lifted independently
("independent"), rho_plant last.
"""
from __future__ import annotations

import itertools

import numpy as np

SQRT_EPS = 1.5e-8


# ------------------------------------------------------------------------------ direct matrices
def prediction_matrices(A, B):
    """Phi(P), Gamma(P) of (3.5) from per-step matrices A (K, N, n, n), B (K, N, n, m):
    x_{j+1} = A_j x_j + B_j u_j, X = [x_1; ...; x_N] = Phi x_0 + Gamma U."""
    K, N, n, _ = A.shape
    m = B.shape[-1]
    Phi = np.zeros((K, N * n, n))
    Gam = np.zeros((K, N * n, N * m))
    Phi_prev = np.broadcast_to(np.eye(n), (K, n, n))
    Gam_prev = np.zeros((K, n, N * m))
    for j in range(N):
        Phi_j = A[:, j] @ Phi_prev
        Gam_j = A[:, j] @ Gam_prev
        Gam_j[:, :, j * m:(j + 1) * m] += B[:, j]
        Phi[:, j * n:(j + 1) * n] = Phi_j
        Gam[:, j * n:(j + 1) * n] = Gam_j
        Phi_prev, Gam_prev = Phi_j, Gam_j
    return Phi, Gam


def weights(Q, R, Pf, N):
    """Qhat = diag(I_{N-1} (x) Q, Pf), Rhat = I_N (x) R  (3.7)."""
    Q, R, Pf = (np.atleast_2d(np.asarray(X, float)) for X in (Q, R, Pf))
    n = Q.shape[0]
    Qh = np.kron(np.eye(N), Q)
    Qh[(N - 1) * n:, (N - 1) * n:] = Pf
    return Qh, np.kron(np.eye(N), R)


def pdqc_multiplier(Qh, Rh, factorization="thesis"):
    """M of the factorized PDQC.

    "thesis"      z = [v; Gamma w; w],  M = [[0, 0, I], [0, -4Qhat, 0], [I, 0, -4Rhat]]  (7.13)
    "trajectory"  z = [Phi x; Gamma w; w],  M = [[0, -2Qhat, 0], [-2Qhat, -4Qhat, 0], [0, 0, -4Rhat]]
                  (the same quadratic form once v = K_x x = -2 Gamma' Qhat Phi x is substituted)
    """
    Nn, Nm = Qh.shape[0], Rh.shape[0]
    if factorization == "thesis":
        Z = np.zeros
        return np.block([[Z((Nm, Nm)), Z((Nm, Nn)), np.eye(Nm)],
                         [Z((Nn, Nm)), -4 * Qh, Z((Nn, Nm))],
                         [np.eye(Nm), Z((Nm, Nn)), -4 * Rh]])
    if factorization == "trajectory":
        Z = np.zeros
        return np.block([[Z((Nn, Nn)), -2 * Qh, Z((Nn, Nm))],
                         [-2 * Qh, -4 * Qh, Z((Nn, Nm))],
                         [Z((Nm, Nn)), Z((Nm, Nn)), -4 * Rh]])
    raise ValueError(f"unknown factorization {factorization!r} (thesis, trajectory)")


def augmented_plant(A, B, Ap, Bp, Qh, factorization="thesis"):
    """G_Psi(P) evaluated directly: rows (x+, z), columns (x, w) -> (K, n + nz, n + Nm).

    x+ = A(rho_plant) x + B(rho_plant) K_u w,  z = Psi(P) [K_x(P) x; w]  (7.12)
    ("trajectory": z = [Phi x; Gamma w; w])."""
    K, N, n, _ = A.shape
    m = B.shape[-1]
    Phi, Gam = prediction_matrices(A, B)
    Ku = np.hstack([np.eye(m), np.zeros((m, (N - 1) * m))])
    top = np.concatenate([Ap, Bp @ Ku], axis=2)
    I = np.broadcast_to(np.eye(N * m), (K, N * m, N * m))
    Zw = np.zeros((K, N * m, N * m))
    if factorization == "thesis":
        Kx = -2 * np.swapaxes(Gam, 1, 2) @ Qh @ Phi                  # K_x(P)  (7.10)
        Cz = np.concatenate([Kx, np.zeros((K, N * n, n)), np.zeros((K, N * m, n))], axis=1)
        Dzw = np.concatenate([Zw, Gam, I], axis=1)
    elif factorization == "trajectory":
        Cz = np.concatenate([Phi, np.zeros((K, N * n, n)), np.zeros((K, N * m, n))], axis=1)
        Dzw = np.concatenate([np.zeros((K, N * n, N * m)), Gam, I], axis=1)
    else:
        raise ValueError(f"unknown factorization {factorization!r}")
    return np.concatenate([top, np.concatenate([Cz, Dzw], axis=2)], axis=1)


def dissipation_matrix(S, P, tau, M, n):
    """[*]' P S_x+ - diag(P, 0) + tau [*]' M S_z  for S = G_Psi(P) (rows x+, z; cols x, w)."""
    Sx, Sz = S[:, :n], S[:, n:]
    L = np.swapaxes(Sx, 1, 2) @ P @ Sx + tau * np.swapaxes(Sz, 1, 2) @ M @ Sz
    L[:, :n, :n] -= P
    return 0.5 * (L + np.swapaxes(L, 1, 2))


def step_matrices(model, lifted, N, plant):
    """Per-step A_j, B_j (K, N, n, *) and the plant's A, B at lifted physical parameters."""
    K = lifted.shape[0]
    d = model.n_rho
    rho = lifted[:, :N * d].reshape(K * N, d)
    A, B = model.AB(rho)
    A = A.reshape(K, N, model.n, model.n)
    B = B.reshape(K, N, model.n, model.m)
    if plant == "shared":
        return A, B, A[:, 0], B[:, 0]
    Ap, Bp = model.AB(lifted[:, N * d:(N + 1) * d])
    return A, B, Ap, Bp


def lifted_bounds(model, N, plant):
    reps = N + (1 if plant == "independent" else 0)
    return np.tile(np.asarray(model.parameter_set, float), (reps, 1))


# ------------------------------------------------------------------------------ LMI (7.16)
def lmi_7_16(M_lft, nd, n, nw, P, tau, Mz, D_blocks, G_blocks):
    """The left side of (7.16) in the variables W = (x, w, e):

        [A B_w B_e]' P [A B_w B_e] - diag(P, 0, 0) + tau [C_z D_zw D_ze]' M [C_z D_zw D_ze]
          + [C_d D_dw D_de; 0 0 I]' [[D, G], [G', -D]] [C_d D_dw D_de; 0 0 I]

    with M_lft partitioned as rows (d, x+, z), columns (e, x, w)."""
    cols = np.r_[nd:nd + n + nw, 0:nd]
    Ab = M_lft[nd:nd + n][:, cols]
    Cz = M_lft[nd + n:][:, cols]
    Cd = M_lft[:nd][:, cols]
    J = np.zeros((nd, n + nw + nd))
    J[:, n + nw:] = np.eye(nd)
    D = _blkdiag(D_blocks, nd)
    G = _blkdiag(G_blocks, nd)
    L = Ab.T @ P @ Ab + tau * Cz.T @ Mz @ Cz
    L[:n, :n] -= P
    L += Cd.T @ D @ Cd + Cd.T @ G @ J + J.T @ G.T @ Cd - J.T @ D @ J
    return 0.5 * (L + L.T)


def _blkdiag(blocks, size):
    out = np.zeros((size, size))
    k = 0
    for B in blocks:
        B = np.atleast_2d(np.asarray(B, float))
        r = B.shape[0]
        out[k:k + r, k:k + r] = B
        k += r
    if k != size:
        raise ValueError(f"multiplier blocks cover {k} of {size} rows")
    return out


# ------------------------------------------------------------------------------ LFT evaluation
def lft_eval(M, blocks, p, q, delta):
    """F_u(M, Theta(delta)) (numpy; no lpvcert.params)."""
    delta = np.atleast_2d(delta)
    nd = int(sum(r for _, r in blocks))
    idx = np.concatenate([np.full(r, i, dtype=int) for i, r in blocks]) if nd else np.zeros(0, int)
    th = delta[:, idx]
    K = delta.shape[0]
    M11, M12, M21, M22 = M[:nd, :nd], M[:nd, nd:], M[nd:, :nd], M[nd:, nd:]
    if nd == 0:
        return np.broadcast_to(M22, (K, p, q)).copy()
    X = np.eye(nd)[None] - M11[None] * th[:, None, :]
    Y = np.linalg.solve(X, np.broadcast_to(M12, (K, nd, q)))
    return M22[None] + (M21[None] * th[:, None, :]) @ Y


# ------------------------------------------------------------------------------ sampling
def lifted_samples(bounds, samples, max_vertices, seed=0, grid=None):
    """Vertices (all, or ``samples`` random ones when there are more than ``max_vertices``),
    ``samples`` uniform points, and with ``grid`` k also ``samples`` random points of the
    k-per-axis grid.  Returns (points (K, d), number of vertex points)."""
    rng = np.random.default_rng(seed)
    d = bounds.shape[0]
    lo, hi = bounds[:, 0], bounds[:, 1]
    if 2 ** d <= max_vertices:
        V = np.array(list(itertools.product([0.0, 1.0], repeat=d)))
    else:
        V = rng.integers(0, 2, size=(samples, d)).astype(float)
    V = lo + V * (hi - lo)
    U = rng.uniform(lo, hi, size=(samples, d))
    parts = [V, U, 0.5 * (lo + hi)[None]]
    if grid and int(grid) >= 2:
        k = int(grid)
        G = rng.integers(0, k, size=(samples, d)) / (k - 1)
        parts.append(lo + G * (hi - lo))
    return np.vstack(parts), V.shape[0]


# ------------------------------------------------------------------------------ the verifier
def _decode(result):
    N = int(result["horizon"])
    P = np.asarray(result["P"], float)
    tau = float(result["tau"])
    w = result["weights"]
    Q, R, Pf = (np.asarray(w[k], float) for k in ("Q", "R", "P_terminal"))
    lft = result["lft"]
    M = np.asarray(lft["M"], float)
    blocks = [(int(i), int(r)) for i, r in lft["blocks"]]
    mult = result["multiplier"]["blocks"]
    D = [np.asarray(b["D"], float) for b in mult]
    G = [np.asarray(b["G"], float) for b in mult]
    return N, P, tau, Q, R, Pf, M, blocks, D, G


def verify(cert, model, grid=None, samples=4000, max_vertices=2 ** 16, seed=0, chunk=4096,
           tol=1e-9, lft_tol=1e-8, **options):
    """Verification report of a Theorem 7.1 certificate (see the module docstring)."""
    res = cert.get("result") or {}
    try:
        N, P, tau, Q, R, Pf, M, blocks, D, G = _decode(res)
    except (KeyError, TypeError, ValueError) as exc:
        return {"status": "failed", "method": "lmi-7.16 + lft-reproduction + sampled-dissipation",
                "points": 0, "min_margin": None, "conditions": {"format": {"ok": False, "error": f"{exc!r}"}},
                "failed": ["format"]}
    plant = res.get("plant_parameter", "shared")
    fact = res.get("factorization", "thesis")
    n, m = model.n, model.m
    nw = N * m
    nd = int(sum(r for _, r in blocks))
    Qh, Rh = weights(Q, R, Pf, N)
    Mz = pdqc_multiplier(Qh, Rh, fact)
    bounds = lifted_bounds(model, N, plant)
    conditions, failed = {}, []

    # the stored box must be the model's box (the certificate covers exactly that box)
    box_ok = np.allclose(np.asarray(res["box"], float), model.parameter_set, rtol=0, atol=1e-12)
    conditions["box"] = {"ok": bool(box_ok), "box": np.asarray(res["box"], float).tolist()}

    # ---- (7.16) with the stored multiplier
    scale = max(1.0, float(np.linalg.eigvalsh(P).max()), tau)
    try:
        L = lmi_7_16(M, nd, n, nw, P, tau, Mz, D, G)
        lam = float(np.linalg.eigvalsh(L).max())
        d_min = min([float(np.linalg.eigvalsh(0.5 * (Db + Db.T)).min()) for Db in D] or [0.0])
        d_sym = max([float(np.abs(Db - Db.T).max()) for Db in D] or [0.0])
        g_skew = max([float(np.abs(Gb + Gb.T).max()) for Gb in G] or [0.0])
        p_min = float(np.linalg.eigvalsh(P).min())
        sizes_ok = [int(np.shape(Db)[0]) for Db in D] == [r for _, r in blocks]
        ok = (-lam > tol * scale and d_min >= -tol * scale and d_sym <= tol * scale
              and g_skew <= tol * scale and tau > 0 and p_min > 0 and sizes_ok)
        conditions["lmi_7_16"] = {"ok": bool(ok), "min_margin": -lam, "size": int(L.shape[0]),
                                  "lambda_min_P": p_min, "tau": tau, "lambda_min_D": d_min,
                                  "max_asym_D": d_sym, "max_sym_G": g_skew, "block_sizes_match": bool(sizes_ok)}
    except ValueError as exc:
        conditions["lmi_7_16"] = {"ok": False, "error": str(exc)}

    # ---- LFT reproduction (box, vertices, 3x box)
    p_out, q_in = M.shape[0] - nd, M.shape[1] - nd
    center, half = bounds.mean(axis=1), 0.5 * (bounds[:, 1] - bounds[:, 0])
    rng = np.random.default_rng(seed + 1)
    errs = {}
    for name, fac in (("box", 1.0), ("3x_box", 3.0)):
        delta = rng.uniform(-fac, fac, size=(min(samples, 1000), bounds.shape[0]))
        delta = np.vstack([delta, fac * rng.choice([-1.0, 1.0], size=(200, bounds.shape[0]))])
        lifted = center + delta * half
        A, B, Ap, Bp = step_matrices(model, lifted, N, plant)
        ref = augmented_plant(A, B, Ap, Bp, Qh, fact)
        if ref.shape[1:] != (p_out, q_in):
            errs[name] = float("inf")
            continue
        val = lft_eval(M, blocks, p_out, q_in, delta)
        e = np.abs(val - ref).reshape(len(delta), -1).max(axis=1)
        s = np.maximum(1.0, np.abs(ref).reshape(len(delta), -1).max(axis=1))
        errs[name] = float((e / s).max())
    conditions["lft_reproduction"] = {"ok": bool(max(errs.values()) < lft_tol), "max_rel_error": errs,
                                      "tolerance": lft_tol}

    # ---- sampled dissipation inequality, no LFT
    pts, n_vert = lifted_samples(bounds, samples, max_vertices, seed, grid)
    worst, where = np.inf, None
    for k0 in range(0, len(pts), chunk):
        lifted = pts[k0:k0 + chunk]
        A, B, Ap, Bp = step_matrices(model, lifted, N, plant)
        S = augmented_plant(A, B, Ap, Bp, Qh, "thesis")
        Ld = dissipation_matrix(S, P, tau, pdqc_multiplier(Qh, Rh, "thesis"), n)
        lam = np.linalg.eigvalsh(Ld)[:, -1]
        i = int(np.argmax(lam))
        if -lam[i] < worst:
            worst, where = float(-lam[i]), lifted[i]
    p_min = float(np.linalg.eigvalsh(P).min())
    ok = worst > tol * scale and p_min > 0
    conditions["dissipation_sampled"] = {
        "ok": bool(ok), "min_margin": worst, "points": int(len(pts)), "vertices": int(n_vert),
        "all_vertices": bool(2 ** bounds.shape[0] <= max_vertices),
        "where": {"lifted_rho": where.reshape(-1, model.n_rho).tolist() if where is not None else None}}

    failed = [k for k, c in conditions.items() if not c["ok"]]
    return {"status": "verified" if not failed else "failed",
            "method": "lmi-7.16 + lft-reproduction + sampled-dissipation",
            "points": int(len(pts)), "vertices": int(n_vert), "horizon": N, "plant_parameter": plant,
            "min_margin": float(min(conditions["dissipation_sampled"]["min_margin"],
                                    conditions.get("lmi_7_16", {}).get("min_margin", -np.inf))),
            "conditions": conditions, "failed": failed}
