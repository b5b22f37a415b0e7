"""Condensed quasi-LPV prediction (3.5) and the dense QP (3.7).

For a fixed scheduling sequence P = (rho_0, ..., rho_{N-1}) with A_i = A(rho_i), B_i = B(rho_i):

    X = Phi(P) x0 + Gamma(P) U,   X = [x_1; ...; x_N],  U = [u_0; ...; u_{N-1}]        (3.5)
    Gamma[i, j] = A_i A_{i-1} ... A_{j+1} B_j  (j <= i),   Phi[i] = A_i ... A_0

Gamma is built in "lag" storage G[i, d] = Gamma[i, i - d] by doubling: with the window
products T_L[i] = A_i ... A_{i-L+1},

    G[i, L + e] = T_L[i] G[i - L, e]   (0 <= e < L),     T_2L[i] = T_L[i] T_L[i - L],

so a whole band of L block diagonals costs one batched product of n x n by n x Lm blocks:
O(N^2) small products in about 3 log2(N) array operations.

Sign convention of the QP used everywhere in lpvcert.runtime:

    min_U  1/2 U' H U + g' U  (+ c),    H = 2 (Rhat + Gamma' Qhat Gamma),
                                        g = 2 (Gamma' Qhat (Phi x0 - Xs) - Rhat Us)      (3.7)

(Xs, Us the stacked steady state of (3.20), zero for regulation), so that c + the QP objective
is the cost J = sum_i l(x_i, u_i) + x_N' P x_N exactly, and the unconstrained minimizer is
U = -H^-1 g.  Qhat = diag(Q, ..., Q, P(rho_N)), Rhat = I_N (x) R.
"""
from __future__ import annotations

import numpy as np


def condense(A, B):
    """(A (N, n, n), B (N, n, m)) -> Phi (N, n, n) and Gamma (N n, N m) of (3.5)."""
    N, n, _ = A.shape
    m = B.shape[2]
    G = np.zeros((N, n, (N + 1) * m))          # lag storage, one zero block at lag N
    G[:, :, :m] = B
    Phi = np.empty((N, n, n))
    Phi[0] = A[0]
    T = A                                      # T_L[i] = A_i ... A_{i-L+1}
    L = 1
    while L < N:
        hi = min(2 * L, N)
        G[L:, :, L * m:hi * m] = T[L:] @ G[:N - L, :, :(hi - L) * m]
        Phi[L:hi] = T[L:hi] @ Phi[:hi - L]
        if hi < N:
            T2 = np.empty_like(T)
            T2[L:] = T[L:] @ T[:N - L]
            T = T2
        L = hi
    return Phi, lag_to_gamma(G, N, n, m)


_LAG_INDEX = {}


def _lag_index(N):
    idx = _LAG_INDEX.get(N)
    if idx is None:
        i, j = np.indices((N, N))
        idx = _LAG_INDEX[N] = (np.arange(N)[:, None], np.where(j <= i, i - j, N))
    return idx


def lag_to_gamma(G, N, n, m):
    """Gamma[i, j] = G[i, i - j] for j <= i, else 0."""
    rows, lag = _lag_index(N)
    G4 = G.reshape(N, n, N + 1, m)
    blocks = G4[rows, :, lag, :]               # (N, N, n, m): [i, j]
    return np.ascontiguousarray(blocks.transpose(0, 2, 1, 3)).reshape(N * n, N * m)


def condense_naive(A, B):
    """Reference construction block by block (for tests): a product per block."""
    N, n, _ = A.shape
    m = B.shape[2]
    Phi = np.empty((N, n, n))
    Gam = np.zeros((N * n, N * m))
    for i in range(N):
        Phi[i] = A[i] @ (Phi[i - 1] if i else np.eye(n))
        for j in range(i + 1):
            blk = B[j]
            for q in range(j + 1, i + 1):
                blk = A[q] @ blk
            Gam[i * n:(i + 1) * n, j * m:(j + 1) * m] = blk
    return Phi, Gam


def qp_matrices(Phi, Gamma, x0, Q, R, P, xs=None, us=None, Rhat2=None):
    """H, g and the constant c of (3.7) with terminal weight P = P(rho_N); also Phi x0.

    Returns (H, g, c, free) with free = Phi x0 (N, n), the predicted states for U = 0.
    ``Rhat2`` = 2 I_N (x) R may be passed precomputed."""
    N, n, _ = Phi.shape
    Nm = Gamma.shape[1]
    free = Phi @ x0                                   # (N, n)
    dev = free if xs is None else free - xs
    Qs = np.empty((N, n, n))
    Qs[:-1] = Q
    Qs[-1] = P
    QG = (Qs @ Gamma.reshape(N, n, Nm)).reshape(N * n, Nm)       # Qhat Gamma
    H = Gamma.T @ QG
    H += H.T                                                       # 2 Gamma' Qhat Gamma
    H += block_diag_R(R, N) if Rhat2 is None else Rhat2
    Qd = dev @ Q                                                   # Qhat (Phi x0 - Xs)
    Qd[-1] = P @ dev[-1]
    Qd = Qd.ravel()
    g = 2.0 * (Gamma.T @ Qd)
    x0d = x0 if xs is None else x0 - xs
    c = float(x0d @ Q @ x0d + dev.ravel() @ Qd)
    if us is not None:
        Ru = np.asarray(R) @ us
        g -= 2.0 * np.tile(Ru, N)
        c += float(N * (us @ Ru))
    return H, g, c, free


def block_diag_R(R, N):
    """2 I_N (x) R."""
    return 2.0 * np.kron(np.eye(N), np.asarray(R, float))


def cost(x0, X, U, Q, R, P, xs=None, us=None):
    """J = sum_{i<N} l(x_i, u_i) + (x_N - xs)' P (x_N - xs) for x0 (n), X (N, n), U (N, m)."""
    Xall = np.vstack([x0[None, :], X])
    D = Xall if xs is None else Xall - xs
    E = U if us is None else U - us
    stage = np.einsum("ki,ij,kj->", D[:-1], Q, D[:-1]) + np.einsum("ki,ij,kj->", E, R, E)
    return float(stage + D[-1] @ P @ D[-1])


class Condenser:
    """The condensed QP (3.5)-(3.7) of one scheduling sequence in preallocated arrays (the lean
    path of the numpy engine; the same numbers as :func:`condense` + :func:`qp_matrices`).

    Lag storage by doubling, as :func:`condense`, with each lag block widened to w = m + 1
    columns: ``G[i, :, d w : (d+1) w] = A_i ... A_{i-d+1} [B_{i-d} | e_{i-d}]`` with e_0 = A_0 x0
    and e_j = 0 (j > 0), so that the e-column at lag i is the free response Phi_i x0: per level
    one batched matmul for the new lags and one for the window products
    T_2L[i] = T_L[i] T_L[i-L] (ceil(log2 N) levels, no loop over the horizon, no Phi).  One
    gather (a precomputed index) then writes

        Z = [Phi x0 - Xs | Gamma]        rows ordered state-major: (r, i) for i < N-1, then x_N

    and with F'F = Q (F'F = P(rho_N) for the x_N rows; symmetric square roots from eigh, so a
    semidefinite Q is fine) S = blkdiag(F) Z, one product K = S' S gives Gamma' Qhat Gamma,
    Gamma' Qhat (Phi x0 - Xs) and the constant of (3.7) at once."""

    def __init__(self, N, n, m):
        self.N, self.n, self.m = N, n, m
        Nm = N * m
        w = self.w = m + 1
        self.C = C = Nm + 1
        self.G = np.zeros((N, n, (N + 1) * w))
        G = self.G
        self.levels = []
        L = 1
        T = None                                        # T_1 = A: set per build
        while L < N:
            hi = min(2 * L, N)
            Tn = np.zeros((N, n, n)) if hi < N else None
            self.levels.append((L, hi, G[:N - L, :, :(hi - L) * w], G[L:, :, L * w:hi * w], Tn))
            L = hi
        self.lag0_B = G[:, :, :m]
        self.e0 = G[0, :, m]
        # gather index: Z[p, 0] = free, Z[p, 1 + j m + a] = Gamma[(i, r), (j, a)] (zero slot above)
        rows = [(r, i) for r in range(n) for i in range(N - 1)] + [(r, N - 1) for r in range(n)]
        stride_i, stride_r = n * (N + 1) * w, (N + 1) * w
        idx = np.empty((N * n, C), np.int64)
        zero = N * w                                    # lag N of row 0: never written
        for p, (r, i) in enumerate(rows):
            base = i * stride_i + r * stride_r
            idx[p, 0] = base + i * w + m
            for j in range(N):
                for a in range(m):
                    idx[p, 1 + j * m + a] = base + (i - j) * w + a if j <= i else zero + a
        self.idx = idx
        self.row_state = np.array([r for r, _ in rows], np.int64)
        self.free_idx = np.array([[i * stride_i + r * stride_r + i * w + m for r in range(n)]
                                  for i in range(N)], np.int64)
        self.Z = np.empty((N * n, C))
        ns = n * (N - 1)
        self.Zst = self.Z[:ns].reshape(n, (N - 1) * C)
        self.Zterm = self.Z[ns:]
        self.S = np.empty((N * n, C))
        self.Sst = self.S[:ns].reshape(n, (N - 1) * C)
        self.Sterm = self.S[ns:]
        self.K = np.empty((C, C))
        self.FQ = self.FP = None
        self._Qsrc = self._Psrc = None
        self.xsr = np.empty(N * n)
        self.Uaug = np.ones(C)
        self.v = np.empty(N * n)

    @staticmethod
    def _sqrt_factor(M):
        """F with F'F = M (symmetric, semidefinite): diag(sqrt(lambda)) V'."""
        lam, V = np.linalg.eigh(0.5 * (M + M.T))
        return np.ascontiguousarray(np.sqrt(np.maximum(lam, 0.0))[:, None] * V.T)

    def weights(self, Q, P):
        if self._Qsrc is None or not np.array_equal(self._Qsrc, Q):
            self._Qsrc, self.FQ = Q.copy(), self._sqrt_factor(Q)
        if self._Psrc is None or not np.array_equal(self._Psrc, P):
            self._Psrc, self.FP = P.copy(), self._sqrt_factor(P)

    def build(self, A, B, x0, xs, Q, P, free):
        """Z, K for A (N, n, n), B (N, n, m) at x0 (tracking xs); ``free`` (N, n) <- Phi x0."""
        self.lag0_B[:] = B
        np.matmul(A[0], x0, out=self.e0)
        T = A
        for L, hi, src, dst, Tn in self.levels:
            np.matmul(T[L:], src, out=dst)
            if Tn is not None:
                np.matmul(T[2 * L:], T[L:-L], out=Tn[2 * L:])
                T = Tn
        np.take(self.G, self.idx, out=self.Z)
        np.take(self.G, self.free_idx, out=free)
        Z0 = self.Z[:, 0]
        np.take(xs, self.row_state, out=self.xsr)
        Z0 -= self.xsr
        self.weights(Q, P)
        np.matmul(self.FQ, self.Zst, out=self.Sst)
        np.matmul(self.FP, self.Zterm, out=self.Sterm)
        np.matmul(self.S.T, self.S, out=self.K)
        return self.K

    def predict(self, U, xs, X):
        """X (N, n) <- Phi x0 + Gamma U (from the last build)."""
        N, n = self.N, self.n
        self.Uaug[1:] = U
        v = np.matmul(self.Z, self.Uaug, out=self.v)
        ns = n * (N - 1)
        np.add(v[:ns].reshape(n, N - 1).T, xs, out=X[:N - 1])
        np.add(v[ns:], xs, out=X[N - 1])
        return X

    def gamma(self, out):
        """Gamma (N n, N m) in the usual row order (i, r) (for state constraints)."""
        N, n = self.N, self.n
        ns = n * (N - 1)
        G3 = out.reshape(N, n, -1)
        G3[:N - 1] = self.Z[:ns, 1:].reshape(n, N - 1, N * self.m).transpose(1, 0, 2)
        G3[N - 1] = self.Z[ns:, 1:]
        return out
