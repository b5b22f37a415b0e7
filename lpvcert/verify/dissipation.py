"""Verification of Theorem 7.1 certificates (MPC without terminal constraints), numpy only.

Written from the thesis's definitions, sharing no code with the synthesis
(lpvcert.synthesis.theorem_7_1, _pdqc) beyond reading the certificate.  A certificate holds the
horizon N, the storage matrix P, tau, the D/G multiplier blocks and the nominal part M of the
LFT  G_Psi(P) = F_u(M, Theta)  (Figure 7.4b, rows (d, x+, z), columns (e, x, w)).

QP convention (the certificate's ``qp_convention``; the thesis mixes signs):
U* = argmin 1/2 U'HU + g'U s.t. A_c U <= b, b >= 0, H = 2 (Rhat + Gamma'Qhat Gamma),
g = -v, v = K_x x, K_x = -2 Gamma'Qhat Phi (7.10).  KKT gives U*'(H U* - v) = -b'lam <= 0, i.e.
the sector condition [v; w]' Pi [v; w] = 2 v'w - 2 w'Hw >= 0 with Pi of (7.11).

Conditions:

``lmi_7_16``
    (7.16) re-assembled from the stored M, P, tau, D, G, written as the quadratic form
        |x+|_P^2 - |x|_P^2 + tau sigma(z) + d'Dd + 2 d'Ge - e'De,
    sigma(z) = 2 z_v'z_w - 4 z_g'Qhat z_g - 4 z_w'Rhat z_w (thesis factorization (7.13),
    z = [v; Gamma w; w]) or 2 z_w'(... ) for the trajectory factorization, and the multiplier
    structure (D_b = D_b' >= 0, G_b = -G_b', tau > 0, P > 0).
``lft_reproduction``
    the stored LFT against the augmented plant evaluated directly, at random lifted parameter
    vectors in the box, at vertices, and at 3x the box (an LFT is an identity of rational
    functions, so it must hold there too).
``dissipation_sampled``
    independent of the LFT and of (7.13): at lifted parameter vectors (all vertices of the
    lifted box when there are at most ``max_vertices``, else random vertices, plus uniform
    points) the dissipation inequality of the proof of Theorem 7.1 with the supply of (7.11):

        V(A x + B u_0) - V(x) + tau (2 v'w - 2 w'H w) < 0   for all (x, w) != 0,
        u_0 = K_u w, v = K_x x,

    i.e. the matrix [[A'PA - P, A'PB K_u + tau K_x'], [*, K_u'B'PB K_u - 2 tau H]] < 0, with
    A = A(rho_plant), B = B(rho_plant) and Phi, Gamma, H, K_x of (7.9)-(7.10) computed from the
    transition matrices of the model.  Margin: -lambda_max.

Lifted parameter vectors are ordered [rho^(0), ..., rho^(N-1)] (rho^(0) = rho_k) and, when the
plant's parameter is lifted independently ("independent"), rho_plant last.
"""
from __future__ import annotations

import itertools

import numpy as np

from ..certificate import CertificateError

METHOD = "lmi-7.16 + lft-reproduction + sampled-dissipation"
MAX_LMI_SIZE = 4000        # rows of (7.16) the verifier accepts (bounded memory: ~128 MB)
MAX_HORIZON = 200


# ------------------------------------------------------------------------------ the reader
def _matrix(obj, where, shape=None):
    try:
        A = np.asarray(obj, float)
    except (TypeError, ValueError):
        raise CertificateError(f"{where}: not a numeric matrix") from None
    A = np.atleast_2d(A) if A.ndim < 2 else A
    if A.ndim != 2:
        raise CertificateError(f"{where}: not a matrix")
    if shape is not None and A.shape != shape:
        raise CertificateError(f"{where}: is {A.shape[0]}x{A.shape[1]}, expected {shape[0]}x{shape[1]}")
    if not np.all(np.isfinite(A)):
        raise CertificateError(f"{where}: has non-finite entries")
    return A


def read_certificate(cert, model):
    """The Theorem 7.1 data of a certificate dict, shapes and types checked against ``model``.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel
        Its model.

    Returns
    -------
    dict
        N, P, tau, Q, R, Pf, the plant parameter mode, the factorization, the LFT data, ...

    Raises
    ------
    lpvcert.certificate.CertificateError
        When a field is missing, of the wrong shape or not finite.
    """
    res = cert.get("result") if isinstance(cert, dict) else None
    if not isinstance(res, dict):
        raise CertificateError("result: missing or not an object")
    for key in ("horizon", "P", "tau", "weights", "lft", "multiplier", "box"):
        if key not in res:
            raise CertificateError(f"result.{key}: missing")
    try:
        N = int(res["horizon"])
    except (TypeError, ValueError):
        raise CertificateError("result.horizon: not an integer") from None
    if not 1 <= N <= MAX_HORIZON or N != res["horizon"]:
        raise CertificateError(f"result.horizon: must be an integer in [1, {MAX_HORIZON}]")
    n, m, d = model.n, model.m, model.n_rho
    P = _matrix(res["P"], "result.P", (n, n))
    try:
        tau = float(res["tau"])
    except (TypeError, ValueError):
        raise CertificateError("result.tau: not a number") from None
    if not np.isfinite(tau):
        raise CertificateError("result.tau: not finite")
    w = res["weights"]
    if not isinstance(w, dict):
        raise CertificateError("result.weights: not an object")
    Q = _matrix(w.get("Q"), "result.weights.Q", (n, n))
    R = _matrix(w.get("R"), "result.weights.R", (m, m))
    Pf = _matrix(w.get("P_terminal"), "result.weights.P_terminal", (n, n))
    plant = res.get("plant_parameter", "shared")
    if plant not in ("shared", "independent"):
        raise CertificateError("result.plant_parameter: must be 'shared' or 'independent'")
    fact = res.get("factorization", "thesis")
    if fact not in ("thesis", "trajectory"):
        raise CertificateError("result.factorization: must be 'thesis' or 'trajectory'")
    lft = res["lft"]
    if not isinstance(lft, dict) or "M" not in lft or "blocks" not in lft:
        raise CertificateError("result.lft: needs M and blocks")
    n_lift = (N + (plant == "independent")) * d
    try:
        blocks = [(int(i), int(r)) for i, r in lft["blocks"]]
        if any(isinstance(v, bool) or not isinstance(v, int) for b in lft["blocks"] for v in b):
            raise ValueError
    except (TypeError, ValueError):
        raise CertificateError("result.lft.blocks: must be [[parameter index, repetitions], ...]") from None
    if any(not 0 <= i < n_lift or r < 1 for i, r in blocks):
        raise CertificateError(f"result.lft.blocks: indices must lie in [0, {n_lift}) and repetitions be >= 1")
    nd = int(sum(r for _, r in blocks))
    nw = N * m
    nz = (N * m if fact == "thesis" else N * n) + N * n + N * m
    if nd + n + nw > MAX_LMI_SIZE:
        raise CertificateError(f"result.lft: (7.16) would have {nd + n + nw} rows (limit {MAX_LMI_SIZE})")
    M = _matrix(lft["M"], "result.lft.M", (nd + n + nz, nd + n + nw))
    mult = res["multiplier"]
    if not isinstance(mult, dict) or not isinstance(mult.get("blocks"), list):
        raise CertificateError("result.multiplier.blocks: missing or not a list")
    if len(mult["blocks"]) != len(blocks):
        raise CertificateError(f"result.multiplier.blocks: {len(mult['blocks'])} blocks for {len(blocks)} LFT blocks")
    D, G = [], []
    for k, (b, (_, r)) in enumerate(zip(mult["blocks"], blocks)):
        if not isinstance(b, dict):
            raise CertificateError(f"result.multiplier.blocks[{k}]: not an object")
        D.append(_matrix(b.get("D"), f"result.multiplier.blocks[{k}].D", (r, r)))
        G.append(_matrix(b.get("G"), f"result.multiplier.blocks[{k}].G", (r, r)))
    box = _matrix(res["box"], "result.box", (d, 2))
    return {"N": N, "P": P, "tau": tau, "Q": Q, "R": R, "Pf": Pf, "plant": plant, "factorization": fact,
            "M": M, "blocks": blocks, "nd": nd, "nw": nw, "nz": nz, "D": D, "G": G, "box": box}


# ------------------------------------------------------------------------------ the thesis's matrices
def lifted_box(model, N, plant):
    """The lifted box of Section 7.2.2: every rho^(j) (and rho_plant) in P independently.

    Parameters
    ----------
    model : StateSpaceModel
        The model.
    N : int
        The horizon.
    plant : str
        ``"shared"`` or ``"independent"`` (an extra rho_plant).

    Returns
    -------
    numpy.ndarray
        (reps * n_rho, 2), the parameter set repeated once per lifted parameter.
    """
    reps = N + (1 if plant == "independent" else 0)
    return np.vstack([np.asarray(model.parameter_set, float)] * reps)


def step_matrices(model, lifted, N, plant):
    """A(rho^(j)), B(rho^(j)) per step (K, N, n, *) and the plant's A, B at lifted vectors."""
    K, d = lifted.shape[0], model.n_rho
    A, B = model.AB(lifted[:, :N * d].reshape(K * N, d))
    A, B = A.reshape(K, N, model.n, model.n), B.reshape(K, N, model.n, model.m)
    if plant == "shared":
        return A, B, A[:, 0], B[:, 0]
    Ap, Bp = model.AB(lifted[:, N * d:(N + 1) * d])
    return A, B, Ap, Bp


def transition_predictions(A, B):
    """Phi, Gamma of (7.9) from the transition matrices T(i, j) = A_{i-1} ... A_j (T(j, j) = I):
    block row i (x_{i+1}) of Phi is T(i+1, 0), block (i, j) of Gamma is T(i+1, j+1) B_j, j <= i."""
    K, N, n, _ = A.shape
    m = B.shape[-1]
    I = np.broadcast_to(np.eye(n), (K, n, n))
    Phi = np.zeros((K, N * n, n))
    Gam = np.zeros((K, N * n, N * m))
    for j in range(N):                      # column block j: the response to u_j
        T = I
        for i in range(j, N):               # T = T(i+1, j+1)
            Gam[:, i * n:(i + 1) * n, j * m:(j + 1) * m] = T @ B[:, j]
            T = A[:, i + 1] @ T if i + 1 < N else T
    T = I
    for i in range(N):
        T = A[:, i] @ T                     # T(i+1, 0)
        Phi[:, i * n:(i + 1) * n] = T
    return Phi, Gam


def stacked_weights(Q, R, Pf, N):
    """Qhat = diag(Q, ..., Q, Pf) (N blocks), Rhat = diag(R, ..., R) of (7.10).

    Parameters
    ----------
    Q, R : numpy.ndarray
        The stage weights.
    Pf : numpy.ndarray
        The terminal weight of the prediction.
    N : int
        The horizon.

    Returns
    -------
    tuple of numpy.ndarray
        Qhat and Rhat.
    """
    n, m = Q.shape[0], R.shape[0]
    Qh = np.zeros((N * n, N * n))
    Rh = np.zeros((N * m, N * m))
    for j in range(N):
        Qh[j * n:(j + 1) * n, j * n:(j + 1) * n] = Pf if j == N - 1 else Q
        Rh[j * m:(j + 1) * m, j * m:(j + 1) * m] = R
    return Qh, Rh


def direct_plant(model, lifted, N, plant, Q, R, Pf, factorization):
    """G_Psi(P) evaluated directly (rows x+, z; columns x, w), for the LFT comparison:
    x+ = A_p x + B_p w_0, and z = [K_x x; Gamma w; w] (thesis) or [Phi x; Gamma w; w]."""
    A, B, Ap, Bp = step_matrices(model, lifted, N, plant)
    Phi, Gam = transition_predictions(A, B)
    Qh, _ = stacked_weights(Q, R, Pf, N)
    K, n, m = A.shape[0], model.n, model.m
    nw = N * m
    top = np.zeros((K, n, n + nw))
    top[:, :, :n] = Ap
    top[:, :, n:n + m] = Bp
    first = -2.0 * np.swapaxes(Gam, 1, 2) @ Qh @ Phi if factorization == "thesis" else Phi
    r1 = first.shape[1]
    Z = np.zeros((K, r1 + N * n + nw, n + nw))
    Z[:, :r1, :n] = first
    Z[:, r1:r1 + N * n, n:] = Gam
    Z[:, r1 + N * n:, n:] = np.eye(nw)
    return np.concatenate([top, Z], axis=1)


def dissipation_margins(model, data, lifted):
    """-lambda_max of the dissipation matrix at each lifted vector (see the module doc)."""
    N, P, tau = data["N"], data["P"], data["tau"]
    A, B, Ap, Bp = step_matrices(model, lifted, N, data["plant"])
    Phi, Gam = transition_predictions(A, B)
    Qh, Rh = stacked_weights(data["Q"], data["R"], data["Pf"], N)
    GtQ = np.swapaxes(Gam, 1, 2) @ Qh
    H = 2.0 * (Rh + GtQ @ Gam)                              # (7.10)
    Kx = -2.0 * GtQ @ Phi                                   # (7.10)
    n, m = model.n, model.m
    K, nw = lifted.shape[0], N * m
    B0 = np.zeros((K, n, nw))
    B0[:, :, :m] = Bp                                       # B K_u
    S = np.concatenate([Ap, B0], axis=2)                    # x+ = S [x; w]
    L = np.swapaxes(S, 1, 2) @ P @ S
    L[:, :n, :n] -= P
    L[:, :n, n:] += tau * np.swapaxes(Kx, 1, 2)             # tau 2 x'K_x'w  (supply of (7.11))
    L[:, n:, :n] += tau * Kx
    L[:, n:, n:] -= 2.0 * tau * H
    L = 0.5 * (L + np.swapaxes(L, 1, 2))
    return -np.linalg.eigvalsh(L)[:, -1]


# ------------------------------------------------------------------------------ (7.16)
def lmi_terms(data, n):
    """The blocks of (7.16) from the stored LFT (columns W = (x, w, e)): returns (S_x, S_z,
    C_d, J) with x+ = S_x W, z = S_z W, d = C_d W, e = J W."""
    M, nd, nw = data["M"], data["nd"], data["nw"]
    cols = np.r_[nd:nd + n + nw, 0:nd]
    Sx = M[nd:nd + n][:, cols]
    Sz = M[nd + n:][:, cols]
    Cd = M[:nd][:, cols]
    J = np.zeros((nd, n + nw + nd))
    J[:, n + nw:] = np.eye(nd)
    return Sx, Sz, Cd, J


def supply_rows(data, n):
    """The supply rate sigma(z) of (7.13) as row blocks and signed terms.

    Row blocks of z and the sign pattern of sigma(z) = z' M_z z (7.13) as a list of
    (weight, i-block, j-block, matrix): sigma = sum weight * z_i' matrix z_j.

    Parameters
    ----------
    data : dict
        What :func:`read_certificate` returned.
    n : int
        The state dimension.

    Returns
    -------
    tuple of (list of int, list of tuple)
        The sizes of the row blocks of z and the terms (weight, i, j, matrix).
    """
    N, m = data["N"], data["R"].shape[0]
    Qh, Rh = stacked_weights(data["Q"], data["R"], data["Pf"], N)
    if data["factorization"] == "thesis":        # z = [v; Gamma w; w]: 2 v'w - 4 |Gw|_Q^2 - 4 |w|_R^2
        sizes = [N * m, N * n, N * m]
        terms = [(2.0, 0, 2, None), (-4.0, 1, 1, Qh), (-4.0, 2, 2, Rh)]
    else:                                         # z = [Phi x; Gamma w; w]: -4 (Phi x)'Q(Gw) - 4|Gw|_Q^2 - 4|w|_R^2
        sizes = [N * n, N * n, N * m]
        terms = [(-4.0, 0, 1, Qh), (-4.0, 1, 1, Qh), (-4.0, 2, 2, Rh)]
    return sizes, terms


def lmi_matrix(data, n, interval=False):
    """The left side of the LMI (7.16), as floats or as an enclosure.

    The left side of (7.16) as a float matrix, or (interval=True) as an enclosure (m, r) of
    the exact matrix the stored floats define (every product with its rounding-error bound).

    Parameters
    ----------
    data : dict
        What :func:`read_certificate` returned.
    n : int
        The state dimension.
    interval : bool, optional
        Return an enclosure (midpoint, radius) instead of a float matrix.

    Returns
    -------
    numpy.ndarray or tuple of numpy.ndarray
        The symmetric matrix, or (m, r) with the exact matrix in [m - r, m + r] entrywise.
    """
    from ._interval import i_add, i_matmul, i_mul, const

    Sx, Sz, Cd, J = lmi_terms(data, n)
    P, tau = data["P"], data["tau"]
    sizes, terms = supply_rows(data, n)
    offs = np.cumsum([0] + sizes)
    Dm = np.zeros((data["nd"], data["nd"]))
    Gm = np.zeros_like(Dm)
    k = 0
    for Db, Gb in zip(data["D"], data["G"]):
        r = Db.shape[0]
        Dm[k:k + r, k:k + r] = Db
        Gm[k:k + r, k:k + r] = Gb
        k += r
    c = lambda X: (np.asarray(X, float), np.zeros(np.shape(X)))  # noqa: E731
    if not interval:
        L = Sx.T @ P @ Sx
        L[:n, :n] -= P
        for wgt, i, j, W in terms:
            Zi, Zj = Sz[offs[i]:offs[i + 1]], Sz[offs[j]:offs[j + 1]]
            T = Zi.T @ (Zj if W is None else W @ Zj)
            L += tau * wgt * (0.5 * (T + T.T)) if i != j else tau * wgt * T
        L += Cd.T @ Dm @ Cd + Cd.T @ Gm @ J + J.T @ Gm.T @ Cd - J.T @ Dm @ J
        return 0.5 * (L + L.T)
    mm = lambda a, b: i_matmul(a, b)  # noqa: E731
    L = mm(mm(c(Sx.T), c(P)), c(Sx))
    E = np.zeros_like(L[0])
    E[:n, :n] = P
    L = i_add(L, (-E, np.zeros_like(E)))
    for wgt, i, j, W in terms:
        Zi, Zj = Sz[offs[i]:offs[i + 1]], Sz[offs[j]:offs[j + 1]]
        T = mm(c(Zi.T), c(Zj) if W is None else mm(c(W), c(Zj)))
        if i != j:
            T = (0.5 * (T[0] + T[0].T), 0.5 * (T[1] + T[1].T))
        L = i_add(L, i_mul(i_mul(const(tau), const(wgt)), T))
    DG = i_add(mm(mm(c(Cd.T), c(Dm)), c(Cd)), mm(mm(c(Cd.T), c(Gm)), c(J)))
    DG = i_add(DG, mm(mm(c(J.T), c(Gm.T)), c(Cd)))
    DG = i_add(DG, (-(J.T @ Dm @ J), np.zeros_like(DG[0])))       # J selects e: exact
    L = i_add(L, DG)
    m_, r_ = L
    return 0.5 * (m_ + m_.T), np.maximum(r_, r_.T)


def multiplier_structure(data):
    """D_b symmetric PSD, G_b skew, tau > 0, P > 0: the worst numbers."""
    P, D, G = data["P"], data["D"], data["G"]
    return {"lambda_min_P": float(np.linalg.eigvalsh(0.5 * (P + P.T)).min()),
            "max_asym_P": float(np.abs(P - P.T).max()),
            "tau": data["tau"],
            "lambda_min_D": min([float(np.linalg.eigvalsh(0.5 * (Db + Db.T)).min()) for Db in D] or [0.0]),
            "max_asym_D": max([float(np.abs(Db - Db.T).max()) for Db in D] or [0.0]),
            "max_sym_G": max([float(np.abs(Gb + Gb.T).max()) for Gb in G] or [0.0])}


# ------------------------------------------------------------------------------ LFT evaluation
def lft_eval(M, blocks, p, q, delta):
    """F_u(M, Theta(delta)) = M22 + M21 Theta (I - M11 Theta)^-1 M12 at normalized delta (K, n_lift)."""
    delta = np.atleast_2d(delta)
    nd = int(sum(r for _, r in blocks))
    K = delta.shape[0]
    M22 = M[nd:, nd:]
    if nd == 0:
        return np.broadcast_to(M22, (K, p, q)).copy()
    idx = np.concatenate([np.full(r, i, dtype=int) for i, r in blocks])
    th = delta[:, idx]
    X = np.eye(nd)[None] - M[:nd, :nd][None] * th[:, None, :]
    Y = np.linalg.solve(X, np.broadcast_to(M[:nd, nd:], (K, nd, q)))
    return M22[None] + (M[nd:, :nd][None] * th[:, None, :]) @ Y


def lft_errors(model, data, samples, seed):
    """max relative error of the stored LFT against direct evaluation: box, vertices, 3x box.

    Parameters
    ----------
    model : StateSpaceModel
        The model.
    data : dict
        What :func:`read_certificate` returned.
    samples : int
        Random points per region.
    seed : int
        The seed of the points.

    Returns
    -------
    dict
        The largest relative error in the box, at its vertices and in the 3x box.
    """
    bounds = lifted_box(model, data["N"], data["plant"])
    centre, half = bounds.mean(axis=1), 0.5 * (bounds[:, 1] - bounds[:, 0])
    rng = np.random.default_rng(seed + 1)
    nd, n = data["nd"], model.n
    p_out, q_in = data["M"].shape[0] - nd, data["M"].shape[1] - nd
    errs = {}
    for name, fac in (("box", 1.0), ("3x_box", 3.0)):
        delta = rng.uniform(-fac, fac, size=(min(samples, 1000), bounds.shape[0]))
        delta = np.vstack([delta, fac * rng.choice([-1.0, 1.0], size=(200, bounds.shape[0]))])
        ref = direct_plant(model, centre + delta * half, data["N"], data["plant"], data["Q"], data["R"],
                           data["Pf"], data["factorization"])
        if ref.shape[1:] != (p_out, q_in):
            errs[name] = float("inf")
            continue
        with np.errstate(all="ignore"):
            try:
                val = lft_eval(data["M"], data["blocks"], p_out, q_in, delta)
            except np.linalg.LinAlgError:
                errs[name] = float("inf")
                continue
        e = np.abs(val - ref).reshape(len(delta), -1).max(axis=1)
        s = np.maximum(1.0, np.abs(ref).reshape(len(delta), -1).max(axis=1))
        errs[name] = float(np.nan_to_num((e / s).max(), nan=np.inf))
    return errs


# ------------------------------------------------------------------------------ sampling
def lifted_samples(bounds, samples, max_vertices, seed=0, grid=None):
    """Vertices (all, or ``samples`` random ones when there are more than ``max_vertices``),
    ``samples`` uniform points, the centre and with ``grid`` k also ``samples`` random points of
    the k-per-axis grid.  Returns (points (K, d), number of vertex points)."""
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
        parts.append(lo + rng.integers(0, k, size=(samples, d)) / (k - 1) * (hi - lo))
    return np.vstack(parts), V.shape[0]


# ------------------------------------------------------------------------------ the verifier
def _failed_format(msg):
    return {"status": "failed", "method": METHOD, "points": 0, "min_margin": None,
            "conditions": {"format": {"ok": False, "error": msg}}, "failed": ["format"]}


def verify(cert, model, grid=None, samples=4000, max_vertices=2 ** 16, seed=0, chunk=4096,
           tol=1e-9, lft_tol=1e-8, **options):
    """Verification report of a Theorem 7.1 certificate (see the module docstring).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel
        Its model.
    grid : int, optional
        With k, also ``samples`` random points of the k-per-axis grid of the lifted box.
    samples : int, optional
        Random lifted parameters of the dissipation check.
    max_vertices : int, optional
        The most vertices of the lifted box checked.
    seed : int, optional
        The seed of the samples.
    chunk : int, optional
        Points per vectorized evaluation.
    tol : float, optional
        The tolerance of the margins.
    lft_tol : float, optional
        The largest admissible relative error of the stored LFT.
    **options
        Refused: an unknown option raises TypeError.

    Returns
    -------
    dict
        The verification report (``status`` "verified" or "failed", the conditions and margins).
    """
    if options:
        raise TypeError(f"verify: unknown option(s) {', '.join(sorted(options))}")
    if getattr(model, "type", None) != "state-space":
        return _failed_format("Theorem 7.1 certificates need a state-space model")
    try:
        data = read_certificate(cert, model)
    except CertificateError as exc:
        return _failed_format(str(exc))
    n = model.n
    conditions = {}
    sN = (cert.get("settings") or {}).get("horizon")
    if sN is not None and (isinstance(sN, bool) or not isinstance(sN, (int, float)) or sN != data["N"]):
        return _failed_format(f"settings.horizon {str(sN)[:20]} differs from result.horizon {data['N']}: "
                              "a certificate is for one horizon")
    bounds = lifted_box(model, data["N"], data["plant"])
    box_ok = np.allclose(data["box"], model.parameter_set, rtol=0, atol=1e-12)
    conditions["box"] = {"ok": bool(box_ok), "box": data["box"].tolist(),
                         **({} if box_ok else {"reason": "result.box is not the model's parameter box"})}
    # the LMI is about the QP with the certificate's Q, R; the runtime runs the model's cost
    w_ok = all(np.shape(A) == np.shape(B) and np.allclose(A, B, rtol=1e-12, atol=1e-14)
               for A, B in ((model.Q, data["Q"]), (model.R, data["R"])))
    conditions["weights"] = {"ok": bool(w_ok), "definition": "result.weights Q, R are the model's cost Q, R",
                             **({} if w_ok else {"reason": "result.weights.Q/R differ from the model's cost"})}

    # ---- (7.16) with the stored multiplier
    st = multiplier_structure(data)
    scale = max(1.0, float(np.abs(data["P"]).max()), abs(data["tau"]))
    L = lmi_matrix(data, n)
    lam = float(np.linalg.eigvalsh(L).max())
    ok = (-lam > tol * scale and st["lambda_min_D"] >= -tol * scale and st["max_asym_D"] <= tol * scale
          and st["max_sym_G"] <= tol * scale and st["tau"] > 0 and st["lambda_min_P"] > 0
          and st["max_asym_P"] <= tol * scale)
    conditions["lmi_7_16"] = {"ok": bool(ok), "min_margin": -lam, "size": int(L.shape[0]), **st}

    # ---- LFT reproduction
    errs = lft_errors(model, data, samples, seed)
    conditions["lft_reproduction"] = {"ok": bool(max(errs.values()) < lft_tol), "max_rel_error": errs,
                                      "tolerance": lft_tol}

    # ---- sampled dissipation inequality, no LFT, no (7.13)
    pts, n_vert = lifted_samples(bounds, samples, max_vertices, seed, grid)
    worst, where = np.inf, None
    for k0 in range(0, len(pts), chunk):
        mg = dissipation_margins(model, data, pts[k0:k0 + chunk])
        mg = np.where(np.isnan(mg), -np.inf, mg)
        i = int(np.argmin(mg))
        if mg[i] < worst:
            worst, where = float(mg[i]), pts[k0 + i]
    ok = worst > tol * scale and st["lambda_min_P"] > 0 and st["tau"] > 0
    conditions["dissipation_sampled"] = {
        "ok": bool(ok), "min_margin": worst, "points": int(len(pts)), "vertices": int(n_vert),
        "all_vertices": bool(2 ** bounds.shape[0] <= max_vertices),
        "where": {"lifted_rho": where.reshape(-1, model.n_rho).tolist() if where is not None else None}}

    failed = [k for k, c in conditions.items() if not c["ok"]]
    return {"status": "verified" if not failed else "failed", "method": METHOD,
            "points": int(len(pts)), "vertices": int(n_vert), "horizon": data["N"], "plant_parameter": data["plant"],
            "min_margin": float(min(worst, -lam)), "conditions": conditions, "failed": failed}

