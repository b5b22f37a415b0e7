"""The augmented plant G_Psi(P) of Figure 7.4 as an LFT, built through the structure of the
prediction (Sections 7.2.2 and 7.3).

Signals, for the lifted horizon parameters P = [rho^(0); ...; rho^(N-1)] (rho^(0) = rho_k):

    free response      xf_0 = x,  xf_{j+1} = A(rho^(j)) xf_j                  (Phi(P) x)
    forced response    xg_0 = 0,  xg_{j+1} = A(rho^(j)) xg_j + B(rho^(j)) w_j  (Gamma(P) w)
    adjoint            lam_N = Pf xf_N,  lam_j = A(rho^(j))' lam_{j+1} + Q xf_j,
                       (Gamma(P)' Qhat Phi(P) x)_j = B(rho^(j))' lam_{j+1}
    plant              x+ = A(rho_k) x + B(rho_k) w_0   ("shared": = xf_1 + xg_1;
                       "independent": its own copy of the one-step LFT, parameter rho_plant)

Each recursion is an implicit linear system whose components are copies of the one-step LFT
of [A(rho) B(rho)] (or its transpose), so a lifted parameter enters with the one-step rank r
per recursion it appears in: 3r ("thesis": z = [v; Gamma w; w], v = K_x x = -2 Gamma' Qhat Phi x,
(7.12)) or 2r ("trajectory": z = [Phi x; Gamma w; w]).  Output rows (x+, z), input columns (x, w).
"""
from __future__ import annotations

import numpy as np

from ..params import lft as L


class _Signals:
    """Bookkeeping of the component inputs a and outputs b of an implicit linear system."""

    def __init__(self):
        self.comps, self.a_off, self.b_off = [], [], []
        self.na = self.nb = 0

    def add(self, F):
        self.comps.append(F)
        self.a_off.append(self.na)
        self.b_off.append(self.nb)
        self.na += F.q
        self.nb += F.p
        return len(self.comps) - 1

    def a(self, k, lo=0, hi=None):
        hi = self.comps[k].q if hi is None else hi
        return slice(self.a_off[k] + lo, self.a_off[k] + hi)

    def b(self, k, lo=0, hi=None):
        hi = self.comps[k].p if hi is None else hi
        return slice(self.b_off[k] + lo, self.b_off[k] + hi)


def lifted_step(step, j, n_rho, n_delta):
    """The one-step LFT with its parameters moved to those of prediction step j."""
    return L.relabel(step, [j * n_rho + l for l in range(n_rho)], n_delta)


def augmented_plant_lft(step, N, n, m, Q, R, Pf, plant="shared", factorization="thesis", tol=L.RANK_TOL):
    """LFT of the augmented plant G_Psi(P): (x, w) -> (x+, z) over the lifted parameters.

    The normalized parameter l of prediction step j has index ``j n_rho + l``, rho_plant
    last (``"independent"``); :func:`lifted_bounds`.

    Parameters
    ----------
    step : LFT
        The one-step LFT of [A(rho) B(rho)] (lpvcert.params.lft).
    N : int
        The horizon.
    n, m : int
        State and input dimensions.
    Q, R, Pf : ndarray
        Stage weights (n, n), (m, m) and terminal weight (n, n) of the online cost (3.7).
    plant : {"shared", "independent"}, optional
        Whether the plant's rho_k is the first horizon parameter or lifted separately.
    factorization : {"thesis", "trajectory"}, optional
        z = [v; Gamma w; w] (7.12) or z = [Phi x; Gamma w; w] (module doc).
    tol : float, optional
        Rank tolerance of the interconnection.

    Returns
    -------
    LFT
        The interconnected LFT (rows x+, z; columns x, w).

    Raises
    ------
    ValueError
        On an unknown ``plant`` or ``factorization``.
    """
    if plant not in ("shared", "independent"):
        raise ValueError(f"plant_parameter must be 'shared' or 'independent', not {plant!r}")
    if factorization not in ("thesis", "trajectory"):
        raise ValueError(f"factorization must be 'thesis' or 'trajectory', not {factorization!r}")
    n_rho = step.n_delta
    n_delta = (N + (plant == "independent")) * n_rho
    sig = _Signals()
    fwd = [sig.add(lifted_step(step, j, n_rho, n_delta)) for j in range(N)]
    frc = [sig.add(lifted_step(step, j, n_rho, n_delta)) for j in range(N)]
    adj = [sig.add(L.transpose(lifted_step(step, j, n_rho, n_delta))) for j in range(N)] \
        if factorization == "thesis" else []
    pl = sig.add(lifted_step(step, N, n_rho, n_delta)) if plant == "independent" else None

    nu = n + N * m                                    # external inputs (x, w)
    nz = (N * m if factorization == "thesis" else N * n) + N * n + N * m
    ny = n + nz
    Lb, Lu = np.zeros((sig.na, sig.nb)), np.zeros((sig.na, nu))
    Rb, Ru = np.zeros((ny, sig.nb)), np.zeros((ny, nu))
    wcol = lambda j: slice(n + j * m, n + (j + 1) * m)   # noqa: E731
    In = np.eye(n)
    for j in range(N):
        # free response: state input from x (j = 0) or the previous step; input u = 0
        if j == 0:
            Lu[sig.a(fwd[0], 0, n), :n] = In
        else:
            Lb[sig.a(fwd[j], 0, n), sig.b(fwd[j - 1])] = In
        # forced response: xg_0 = 0, inputs w_j
        if j > 0:
            Lb[sig.a(frc[j], 0, n), sig.b(frc[j - 1])] = In
        Lu[sig.a(frc[j], n, n + m), wcol(j)] = np.eye(m)
    if factorization == "thesis":
        Qs, Pfs = np.asarray(Q, float), np.asarray(Pf, float)
        Lb[sig.a(adj[N - 1]), sig.b(fwd[N - 1])] = Pfs                 # lam_N = Pf xf_N
        for j in range(N - 1):                                         # lam_{j+1} = A' lam_{j+2} + Q xf_{j+1}
            Lb[sig.a(adj[j]), sig.b(adj[j + 1], 0, n)] = In
            Lb[sig.a(adj[j]), sig.b(fwd[j])] = Qs
    if pl is not None:
        Lu[sig.a(pl, 0, n), :n] = In
        Lu[sig.a(pl, n, n + m), wcol(0)] = np.eye(m)

    # outputs: x+ then z
    if pl is None:
        Rb[:n, sig.b(fwd[0])] = In
        Rb[:n, sig.b(frc[0])] = In
    else:
        Rb[:n, sig.b(pl)] = In
    row = n
    for j in range(N):                                                 # v or Phi x
        if factorization == "thesis":
            Rb[row + j * m: row + (j + 1) * m, sig.b(adj[j], n, n + m)] = -2 * np.eye(m)
        else:
            Rb[row + j * n: row + (j + 1) * n, sig.b(fwd[j])] = In
    row += N * m if factorization == "thesis" else N * n
    for j in range(N):                                                 # Gamma w
        Rb[row + j * n: row + (j + 1) * n, sig.b(frc[j])] = In
    row += N * n
    Ru[row:row + N * m, n:] = np.eye(N * m)                            # w
    return L.interconnect(sig.comps, Lb, Lu, Rb, Ru, tol=tol)


# ------------------------------------------------------------------------------ direct matrices
# The synthesis's own construction of (3.5), (3.7), (7.12), (7.13) and (7.16); the verifier
# (lpvcert.verify.dissipation) writes its checks independently and shares none of this.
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
    """The stacked weights Qhat = diag(I_{N-1} (x) Q, Pf), Rhat = I_N (x) R of (3.7).

    Parameters
    ----------
    Q : array_like, shape (n, n)
        Stage state weight.
    R : array_like, shape (m, m)
        Stage input weight.
    Pf : array_like, shape (n, n)
        Terminal weight.
    N : int
        The horizon.

    Returns
    -------
    Qhat : ndarray, shape (N n, N n)
        The stacked state weight.
    Rhat : ndarray, shape (N m, N m)
        The stacked input weight.

    Examples
    --------
    >>> import numpy as np
    >>> from lpvcert.synthesis._pdqc import weights
    >>> Qh, Rh = weights(np.eye(1), 2 * np.eye(1), 5 * np.eye(1), 3)
    >>> np.diag(Qh).tolist(), np.diag(Rh).tolist()
    ([1.0, 1.0, 5.0], [2.0, 2.0, 2.0])
    """
    Q, R, Pf = (np.atleast_2d(np.asarray(X, float)) for X in (Q, R, Pf))
    n = Q.shape[0]
    Qh = np.kron(np.eye(N), Q)
    Qh[(N - 1) * n:, (N - 1) * n:] = Pf
    return Qh, np.kron(np.eye(N), R)


def pdqc_multiplier(Qh, Rh, factorization="thesis"):
    """The multiplier M of the factorized PDQC (7.13).

    "thesis": z = [v; Gamma w; w], M = [[0, 0, I], [0, -4Qhat, 0], [I, 0, -4Rhat]] (7.13);
    "trajectory": z = [Phi x; Gamma w; w], M = [[0, -2Qhat, 0], [-2Qhat, -4Qhat, 0],
    [0, 0, -4Rhat]] (the same quadratic form once v = K_x x = -2 Gamma' Qhat Phi x is
    substituted).

    Parameters
    ----------
    Qh : ndarray, shape (N n, N n)
        Qhat of (3.7).
    Rh : ndarray, shape (N m, N m)
        Rhat of (3.7).
    factorization : {"thesis", "trajectory"}, optional
        Which factorization.

    Returns
    -------
    ndarray
        M, of size 2 N m + N n ("thesis") or 2 N n + N m ("trajectory").

    Raises
    ------
    ValueError
        On an unknown factorization.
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
