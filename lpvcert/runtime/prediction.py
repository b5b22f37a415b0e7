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
    """(A (N, n, n), B (N, n, m)) -> Phi (N, n, n) and Gamma (N n, N m) of (3.5).

    The condensed prediction X = Phi(P) x0 + Gamma(P) U of a frozen scheduling sequence,
    built by window doubling (module docstring).

    Parameters
    ----------
    A : ndarray, shape (N, n, n)
        A(rho_i) for i = 0, ..., N-1.
    B : ndarray, shape (N, n, m)
        B(rho_i) for i = 0, ..., N-1.

    Returns
    -------
    Phi : ndarray, shape (N, n, n)
        Phi[i] = A_i ... A_0 (the free response x_{i+1} = Phi[i] x0).
    Gamma : ndarray, shape (N n, N m)
        Block lower triangular, block (i, j) = A_i ... A_{j+1} B_j for j <= i.

    Examples
    --------
    >>> import numpy as np
    >>> from lpvcert.runtime.prediction import condense
    >>> Phi, Gamma = condense(np.full((3, 1, 1), 2.0), np.ones((3, 1, 1)))
    >>> Phi.ravel().tolist(), Gamma.tolist()
    ([2.0, 4.0, 8.0], [[1.0, 0.0, 0.0], [2.0, 1.0, 0.0], [4.0, 2.0, 1.0]])
    """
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

    With Qhat = diag(Q, ..., Q, P) and Rhat = I_N (x) R, H = 2 (Rhat + Gamma' Qhat Gamma) and
    g = 2 (Gamma' Qhat (Phi x0 - Xs) - Rhat Us), so 1/2 U' H U + g' U + c is the cost J.

    Parameters
    ----------
    Phi : ndarray, shape (N, n, n)
        From :func:`condense`.
    Gamma : ndarray, shape (N n, N m)
        From :func:`condense`.
    x0 : ndarray, shape (n,)
        The current state.
    Q : ndarray, shape (n, n)
        Stage state weight.
    R : array_like, shape (m, m)
        Stage input weight.
    P : ndarray, shape (n, n)
        Terminal weight P(rho_N).
    xs : ndarray, shape (n,), optional
        Steady-state target (3.20); None for regulation to 0.
    us : ndarray, shape (m,), optional
        Steady-state input; None for 0.
    Rhat2 : ndarray, shape (N m, N m), optional
        2 I_N (x) R precomputed (:func:`block_diag_R`).

    Returns
    -------
    H : ndarray, shape (N m, N m)
        The Hessian.
    g : ndarray, shape (N m,)
        The linear term.
    c : float
        The constant, the cost of U = 0 (with u = us when ``us`` is given).
    free : ndarray, shape (N, n)
        Phi x0, the predicted states for U = 0.
    """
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
    """2 I_N (x) R, the input part 2 Rhat of the Hessian of (3.7).

    Parameters
    ----------
    R : array_like, shape (m, m)
        Stage input weight.
    N : int
        Horizon.

    Returns
    -------
    ndarray, shape (N m, N m)
        Block diagonal with N blocks 2 R.

    Examples
    --------
    >>> from lpvcert.runtime.prediction import block_diag_R
    >>> block_diag_R([[1.0]], 2).tolist()
    [[2.0, 0.0], [0.0, 2.0]]
    """
    return 2.0 * np.kron(np.eye(N), np.asarray(R, float))


def cost(x0, X, U, Q, R, P, xs=None, us=None):
    """J = sum_{i<N} l(x_i, u_i) + (x_N - xs)' P (x_N - xs) for x0 (n), X (N, n), U (N, m).

    The MPC cost of a prediction, l(x, u) = (x - xs)' Q (x - xs) + (u - us)' R (u - us).

    Parameters
    ----------
    x0 : ndarray, shape (n,)
        The current state x_0.
    X : ndarray, shape (N, n)
        Predicted states x_1, ..., x_N.
    U : ndarray, shape (N, m)
        Inputs u_0, ..., u_{N-1}.
    Q, R, P : ndarray
        Stage weights (n, n) and (m, m), terminal weight (n, n).
    xs : ndarray, shape (n,), optional
        State target; None for 0.
    us : ndarray, shape (m,), optional
        Input target; None for 0.

    Returns
    -------
    float
        The cost J.

    Examples
    --------
    >>> import numpy as np
    >>> from lpvcert.runtime.prediction import cost
    >>> I = np.eye(1)
    >>> cost(np.array([1.0]), np.array([[2.0]]), np.array([[3.0]]), I, I, 10 * I)
    50.0
    """
    Xall = np.vstack([x0[None, :], X])
    D = Xall if xs is None else Xall - xs
    E = U if us is None else U - us
    stage = np.einsum("ki,ij,kj->", D[:-1], Q, D[:-1]) + np.einsum("ki,ij,kj->", E, R, E)
    return float(stage + D[-1] @ P @ D[-1])


class Condenser:
    """The condensed QP (3.5)-(3.7) of one scheduling sequence in preallocated arrays.

    The lean path of the numpy engine: the same numbers as :func:`condense` +
    :func:`qp_matrices` to rounding, in a fixed number of numpy calls (none per prediction
    step).

    The free response enters as one more input: with z_0 = x0 = Bb_0 v_0 (Bb_0 = [x0 | 0],
    v_0 = [1; 0]) and z_k = A_{k-1} z_{k-1} + B_{k-1} u_{k-1} (k = 1..N), z_k = x_k and the
    extended Gamma of the N + 1 steps k = 0..N has the blocks

        Gb[k, j] = Ab_k ... Ab_{j+1} Bb_j  (Ab_k = A_{k-1}, Bb_k = B_{k-1} for k >= 1):
        Gb[k, 0] = [Phi_{k-1} x0 | 0],  Gb[k, j] = Gamma[k-1, j-1]  (j >= 1),

    so Z = [Phi x0 | 0 | Gamma] (rows k = 1..N) is ONE lower block-triangular array.  Lag
    storage, each lag block m columns wide, lag p of row k at block position N - p
    (reversed: a row of Gb is one window), n more columns on the left and N zero blocks on
    the right: lag p of row k = Ab_k ... Ab_{k-p+1} Bb_{k-p}.  The window product
    T_L[k] = Ab_k ... Ab_{k-L+1} sits in the n columns just left of lag L - 1 ([A_i | B_i]
    of step i are one block, written there by ``kernel.AB_block`` directly).  One doubling
    level is then ONE batched matmul, T_L[k] times [T_L[k-L] | lags L-1 .. 0 of row k-L],
    written just left of them as [T_2L[k] | lags 2L-1 .. L of row k]: ceil(log2 (N + 1))
    matmuls in all, no loop over the horizon (lags beyond a row's index hold leftovers that no
    window reads).  The levels alternate between two lag storages (a product that overlaps
    its operands makes numpy copy them first, about a third of a level's time), each level
    also copying the lags the previous one wrote into the storage it writes.  Row k of Gb is
    the window of N + 1 blocks from position N - k (the zero blocks are its upper triangle),
    so one strided copy gives

        Z = [Phi x0 | 0 | Gamma]    (N n, (N + 1) m), rows in the usual order (i, r),

    (m - 1 zero columns after Phi x0) and with F'F = Q (F'F = P for x_N; symmetric square
    roots from eigh, so a semidefinite Q is fine) and Rh'Rh = R the stacked residual matrix

        S = sqrt(2) [blkdiag(F) (Z - [Xs | 0]);  -Rh Us (x) 1 | 0 | I_N (x) Rh]

    (the Q rows one row scale for a diagonal Q, else one batched matmul, then the x_N rows with
    FP) gives, from K = S'S,  H = K[m:, m:],  g = K[m:, 0]  and
    c = |x0 - xs|_Q^2 + K[0, 0] / 2 of (3.7) (2 (Rhat + Gamma' Qhat Gamma) and the rest at
    once; K = SQ'SQ + KR as one syrk of the contiguous state rows SQ, exactly symmetric, and
    the constant KR = SR'SR of the input rows, set with the weights and the target).
    ``ZS = [Z; S]`` is one array, so one
    product ``ZS [1; 0; U]`` gives the prediction
    X = Phi x0 + Gamma U and the weighted residual r with J = |x0 - xs|_Q^2 + |r|^2 / 2 (3.6)
    (a sum of squares: no cancellation against the free response).

    Parameters
    ----------
    N, n, m : int
        Horizon, number of states, number of inputs.
    """

    def __init__(self, N, n, m):
        self.N, self.n, self.m = N, n, m
        Nm, Nn = N * m, N * n
        N1 = N + 1                                      # the extended steps k = 0..N
        self.C = C = N1 * m
        width = n + (2 * N1 - 1) * m

        def lag(p):                                     # first column of lag block p
            return n + (N1 - 1 - p) * m

        # two lag storages, the levels alternate between them (a level's product never
        # overlaps its operands: numpy would copy them first); the last level writes buf
        Ls = []
        L = 1
        while L < N1:
            Ls.append(L)
            L = min(2 * L, N1)
        self.buf = np.zeros((N1, n, width))
        other = np.zeros((N1, n, n + N1 * m))           # no zero blocks: no window reads it
        bufs = (self.buf, other) if len(Ls) % 2 == 0 else (other, self.buf)
        self.blkAB = bufs[0][1:, :, lag(0) - n:lag(0) + m]   # [A_i | B_i] of step i (row k = i + 1)
        self.blkA = self.blkAB[:, :, :n]
        self.blkB = self.blkAB[:, :, n:]
        self.e0 = bufs[0][0, :, lag(0)]                 # Bb_0 = [x0 | 0]
        self.levels = []
        Lp = 0
        for q, L in enumerate(Ls):
            a, d = bufs[q % 2], bufs[(q + 1) % 2]
            hi = min(2 * L, N1)
            T = a[L:, :, lag(L - 1) - n:lag(L - 1)]                       # T_L[k], k >= L
            t0 = n if hi < N1 else 0                                      # carry T_2L along
            src = a[:N1 - L, :, lag(hi - L - 1) - t0:lag(0) + m]          # [T_L |] lags hi-L-1 .. 0
            dst = d[L:, :, lag(hi - 1) - t0:lag(L - 1)]                   # [T_2L |] lags hi-1 .. L
            # d already holds lags 0 .. Lp-1 (it was the previous level's operand): lags
            # Lp .. L-1, written into a by the previous level, are copied over, for the rows
            # read later: the next level's operand rows 0 .. N1-2L-1 and, in the last storage,
            # the windows' rows Lp .. N (a row's window reads no lag beyond its index)
            r1 = max(N1 - 2 * L, 0)
            r0, r1 = (0, r1) if d is not self.buf else ((0, N1) if r1 else (Lp, N1))
            keep = (d[r0:r1, :, lag(L - 1):lag(Lp - 1)], a[r0:r1, :, lag(L - 1):lag(Lp - 1)])
            self.levels.append((T, src, dst, keep))
            Lp = L
        buf = self.buf
        # the windows: win[i, r, j] = block N - k + j of row k = i + 1 = Gb[k, j] (k = 1..N)
        it = buf.itemsize
        s_k, s_r = buf.strides[0], buf.strides[1]
        win = np.lib.stride_tricks.as_strided(buf[1, :, lag(1):], shape=(N, n, C),
                                              strides=(s_k - m * it, s_r, it), writeable=False)
        self.ZS = np.zeros((2 * Nn + Nm, C))
        self.Z = self.ZS[:Nn]                           # rows time-major: (i, r)
        Zs = self.Z.reshape(N, n, C)
        self._win = win
        self._Zs = Zs
        self.S = self.ZS[Nn:]
        self.SQ = self.S[:Nn]                           # the state rows (contiguous: K by one syrk)
        self.SQ3 = self.SQ.reshape(N, n, C)
        self.SN = self.S[Nn - n:Nn]                     # the x_N rows (weight P(rho_N))
        self.ZN = self.Z[Nn - n:]
        self.S0 = self.S[:Nn, 0].reshape(N, n)
        self.SR = self.S[Nn:]
        self.free = Zs[:, :, 0]                         # Phi x0 (N, n) (views into Z)
        self.GN = self.ZN[:, m:]                        # the rows of x_N in Gamma (n, N m)
        self.K = np.empty((C, C))
        self.H = self.K[m:, m:]
        self.g = self.K[m:, 0]
        self.KR = np.zeros((C, C))                      # SR'SR: the input rows' part of K (constant)
        self.FQ = self.FP = self.Rh = None
        self.FQ2 = self.FP2 = None                      # sqrt(2) F
        self._fq2 = None                                # sqrt(2 diag Q) per entry of Z when Q is diagonal
        self.fxs = np.zeros((N, n))
        self._track = False
        self.Uaug = np.zeros(C)
        self.Uaug[0] = 1.0
        self.Uv = self.Uaug[m:]
        self.v = np.empty(2 * Nn + Nm)
        self.X = self.v[:Nn].reshape(N, n)              # the prediction of the last predict()
        self.r = self.v[Nn:]                            # its weighted residual

    @staticmethod
    def _sqrt_factor(M):
        """F with F'F = M (symmetric, semidefinite): diag(sqrt(lambda)) V'."""
        lam, V = np.linalg.eigh(0.5 * (M + M.T))
        return np.ascontiguousarray(np.sqrt(np.maximum(lam, 0.0))[:, None] * V.T)

    def weights(self, Q, P, R):
        """Set the weights.

        Parameters
        ----------
        Q, P, R : ndarray
            Stage weight of x_1 .. x_{N-1} (n, n), terminal weight P(rho_N) of x_N (n, n),
            input weight (m, m); symmetric positive semidefinite.
        """
        N, m = self.N, self.m
        Q = np.asarray(Q, float)
        qd = np.diag(Q)
        if np.array_equal(Q, np.diag(qd)) and (qd >= 0.0).all():     # diagonal: F = diag(sqrt q)
            self.FQ = np.diag(np.sqrt(qd))
            f = np.tile(np.sqrt(2.0) * np.sqrt(qd), N)[:, None]           # S = sqrt(2 q) Z rowwise
            self._fq2 = np.ascontiguousarray(np.broadcast_to(f, self.Z.shape))   # (one contiguous product)
        else:
            self.FQ = self._sqrt_factor(Q)
            self._fq2 = None
        self.FQ2 = np.sqrt(2.0) * self.FQ
        self.terminal_weight(P)
        self.Rh = self._sqrt_factor(np.atleast_2d(R))
        SR = self.SR.reshape(N, m, self.C)
        SR[:] = 0.0
        for j in range(N):                              # once per controller, not per step
            SR[j, :, (j + 1) * m:(j + 2) * m] = np.sqrt(2.0) * self.Rh
        self._kr()

    def _kr(self):
        """KR = SR'SR, the input rows' constant part of K (2 Rhat, the target's terms), exactly
        symmetric."""
        KR = self.SR.T @ self.SR
        np.multiply(KR + KR.T, 0.5, out=self.KR)

    def terminal_weight(self, P):
        """Set the weight of x_N.

        Parameters
        ----------
        P : ndarray
            P(rho_N) (n, n), symmetric positive semidefinite.
        """
        self.FP = self._sqrt_factor(P)
        self.FP2 = np.sqrt(2.0) * self.FP
        self._fxs()

    def target(self, xs, us):
        """Set the steady state to track (3.20).

        Parameters
        ----------
        xs, us : ndarray
            State (n,) and input (m,); zeros for regulation.
        """
        self._xs = np.array(xs, float)
        self._track = bool(np.any(xs) or np.any(us))
        self._fxs()
        self.SR.reshape(self.N, self.m, self.C)[:, :, 0] = -np.sqrt(2.0) * (self.Rh @ us)
        self._kr()

    def _fxs(self):
        if self._track and self.FQ2 is not None:
            self.fxs[:] = self.FQ2 @ self._xs
            self.fxs[-1] = self.FP2 @ self._xs

    def build(self, A, B, x0):
        """The condensed QP of one scheduling sequence.

        Parameters
        ----------
        A, B : ndarray or None
            A(rho_i) (N, n, n) and B(rho_i) (N, n, m), i = 0 .. N-1; None when [A_i | B_i]
            are already in ``self.blkAB`` (written there by ``kernel.AB_block``).
        x0 : ndarray
            The measured state (n,).

        Returns
        -------
        K : ndarray
            S'S ((N + 1) m, (N + 1) m): H = K[m:, m:], g = K[m:, 0] of (3.7) (also the views
            ``self.H``, ``self.g``); ``self.free`` = Phi x0, ``self.GN`` the x_N rows of Gamma.
        """
        if A is not None:
            self.blkA[:] = A
            self.blkB[:] = B
        self.e0[:] = x0
        for T, src, dst, keep in self.levels:
            np.matmul(T, src, out=dst)
            np.copyto(*keep)
        np.copyto(self._Zs, self._win)
        if self._fq2 is not None:
            np.multiply(self.Z, self._fq2, out=self.SQ)
        else:
            np.matmul(self.FQ2, self._Zs, out=self.SQ3)
        np.dot(self.FP2, self.ZN, out=self.SN)
        if self._track:
            self.S0 -= self.fxs
        # K = SQ'SQ + SR'SR: one syrk of the state rows (numpy's syrk path mirrors the upper
        # triangle: exactly symmetric), the constant input rows' part added
        np.dot(self.SQ.T, self.SQ, out=self.K)
        self.K += self.KR
        return self.K

    def predict(self, U):
        """The prediction of the last build at given inputs.

        Parameters
        ----------
        U : ndarray
            The inputs (N m,).

        Returns
        -------
        float
            |r|^2 / 2 = J - |x0 - xs|_Q^2 (3.6); the prediction X = Phi x0 + Gamma U is the
            view ``self.X`` (N, n), the weighted residual ``self.r``.
        """
        self.Uv[:] = U
        np.dot(self.ZS, self.Uaug, out=self.v)
        r = self.r
        return 0.5 * float(r.dot(r))

    def cost(self, U):
        """|r|^2 / 2 of :meth:`predict` without the prediction (the S rows only).

        Parameters
        ----------
        U : ndarray
            The inputs (N m,).

        Returns
        -------
        float
            J - |x0 - xs|_Q^2 (3.6) at U.
        """
        self.Uv[:] = U
        r = self.r
        np.dot(self.S, self.Uaug, out=r)
        return 0.5 * float(r.dot(r))

    def gamma(self, out):
        """Gamma of the last build in the usual row order (i, r) (for state constraints).

        Parameters
        ----------
        out : ndarray
            (N n, N m), written.

        Returns
        -------
        ndarray
            ``out``.
        """
        np.copyto(out, self.Z[:, self.m:])
        return out


_BAND_LAPACK = None


def _band_lapack():
    """scipy's LAPACK dpbsv (banded Cholesky factor and solve) and dtbtrs (banded triangular
    solve), imported on first use."""
    global _BAND_LAPACK
    if _BAND_LAPACK is None:
        from scipy.linalg import lapack
        _BAND_LAPACK = (lapack.dpbsv, lapack.dtbtrs)
    return _BAND_LAPACK


class BandedLQ:
    """The unconstrained optimum U = -H^-1 g of the regulation QP (3.7) without condensing.

    One banded Cholesky solve in the multipliers of the dynamics, then the predictions by one
    banded triangular solve; no Gamma, no H (O(N) work and memory instead of O(N^2)).  For
    diagonal positive Q, R and a positive definite P (Qb_j = 2Q for j < N, 2P for j = N,
    Rb = 2R) the stationarity of the Lagrangian of J with multipliers lambda_j of
    x_j = A_{j-1} x_{j-1} + B_{j-1} u_{j-1} (j = 1..N) gives

        u_k = Rb^-1 B_k' lambda_{k+1},     x_j = -Qb_j^-1 (lambda_j - A_j' lambda_{j+1}),

    and the dynamics then read S lambda = e with S = C Hw^-1 C' (C the dynamics, Hw the stage
    weights) block tridiagonal and positive definite:

        S_jj = Qb_j^-1 + A_{j-1} Qb^-1 A_{j-1}' [j >= 2] + B_{j-1} Rb^-1 B_{j-1}',
        S_{j+1,j} = -A_j Qb^-1,     e_1 = -A_0 x0,  e_j = 0 (j >= 2).

    In the variables (-1)^j lambda_j the off-diagonal blocks change sign (the products
    A_j Qb^-1 themselves) and e_1 = A_0 x0.  One step: M = [A_k | B_k] * [Qb^-1 | Rb^-1]
    (A_0's part zero), the diagonal blocks M_k [A_k | B_k]' + Qb_j^-1 (one batched matmul),
    S and the dynamics' band (unit lower triangular, -A_j below the diagonal, and -FP x_N
    rows with FP'FP = P) gathered into LAPACK band storage by ONE ``np.take``, ``dpbsv``
    (bandwidth 2n - 1), U from the multipliers.  ``rollout`` then predicts U, the warm-start
    candidate Uc and U = 0 by one ``dtbtrs`` of the dynamics with three right-hand sides and
    their costs J = x0'Qx0 + sum q x^2 + |FP x_N|^2 + sum r u^2 as sums of squares (one
    product): the prediction X = Phi x0 + Gamma U of (3.5), J, the candidate's cost and c.

    Accuracy.  S mixes the inverse weights 1/(2q_i), 1/(2r_i), (2P)^-1: its rounding is eps
    times the largest, while U may live in the directions of the smallest, so the dual adds an
    error of about eps cond(Hw) |U| to the condensed solve's cond(H) eps |U| (measured on 262
    random sequences, N 10..128, spectral radius up to 1.1, weights spread over up to 10^12:
    within N m (cond(H) + kappa) eps |U|_2 of the optimum in extended precision, 1.5e-8
    relative at most).  A spread of 1e13 made U wrong by 1e-4 (ADIP, q = 1e-9 beside
    P ~ 1e6) up to 100% (random, cond(H) ~ 10) where the condensed solve was exact to 1e-16:
    :meth:`weights` therefore refuses weights whose ``kappa`` = max(2q, 2r, trace 2P)
    max(1/(2q), 1/(2r), trace (2P)^-1) >= cond(Hw) exceeds ``KAPPA_MAX`` (the ADIP's:
    1.6e7), once per weight setting.  Ill-conditioning from the dynamics (unstable A, long
    horizons) needs no guard: the band is then as accurate as the condensed H or more.

    Parameters
    ----------
    N, n, m : int
        Horizon, number of states, number of inputs.
    AB : ndarray
        (N, n, n + m) view of [A_i | B_i] (e.g. ``Condenser.blkAB``, read before the
        Condenser's build overwrites it).
    """

    KAPPA_MAX = 1e8
    """The largest spread of the weights (``kappa``) the banded solve takes (class docstring)."""

    def __init__(self, N, n, m, AB):
        self.N, self.n, self.m = N, n, m
        q = n + m
        Nn, kd = N * n, 2 * n - 1
        self.AB, self.ABT = AB, AB.transpose(0, 2, 1)
        self.A0, self.B = AB[0, :, :n], AB[:, :, n:]
        nD, nM = N * n * n, N * n * q
        oM, oN, oF, oE = nD, nD + nM, nD + 2 * nM, nD + 2 * nM + n * n
        oZ = oE + n                                     # a zero, then a one
        src = self._src = np.zeros(oZ + 2)
        src[oZ + 1] = 1.0
        self.D = src[:oM].reshape(N, n, n)              # the diagonal blocks of S
        self.M = src[oM:oN].reshape(N, n, q)            # [A_k Qb^-1 | B_k Rb^-1]
        self.nAB = src[oN:oF].reshape(N, n, q)          # -[A_k | B_k]
        self.nFP = src[oF:oE].reshape(n, n)             # -FP
        self.e0 = src[oE:oZ]                            # A_0 x0
        self.w = np.zeros((N, n, q))                    # [Qb^-1 | Rb^-1] per row (no broadcasting)
        self.Qst = np.zeros((N, n, n))
        # destination: S (lower band, dpbsv), the dynamics' band (dtbtrs), the right-hand side e
        nS, nL = Nn * (kd + 1), (Nn + n) * 2 * n
        self._dst = np.empty(nS + nL + Nn)
        self.abS = self._dst[:nS].reshape(Nn, kd + 1)   # .T is LAPACK's (kd + 1, Nn) storage
        self.abL = self._dst[nS:nS + nL].reshape(Nn + n, 2 * n)
        self.lam = self._dst[nS + nL:]
        self.lam2 = self.lam.reshape(Nn, 1)
        self.lam3 = self.lam.reshape(N, n, 1)
        idx = []
        for j in range(Nn):                             # S[j + t, j], t = 0..kd
            bj, c = divmod(j, n)
            for t in range(kd + 1):
                i = j + t
                bi, r = divmod(i, n)
                if i >= Nn or bi > bj + 1:
                    idx.append(oZ)
                elif bi == bj:
                    idx.append(bi * n * n + r * n + c)
                else:                                   # S_{bi, bi-1} = A_bi Qb^-1 (signs flipped)
                    idx.append(oM + bi * n * q + r * q + c)
        for j in range(Nn + n):                         # L[j + t, j], t = 0..2n-1
            bj, c = divmod(j, n)
            for t in range(2 * n):
                i = j + t
                bi, r = divmod(i, n)
                if t == 0:
                    idx.append(oZ + 1)                  # the unit diagonal (not read)
                elif i >= Nn + n or bi != bj + 1:
                    idx.append(oZ)
                elif bi < N:
                    idx.append(oN + bi * n * q + r * q + c)      # -A_bi
                else:
                    idx.append(oF + r * n + c)                   # -FP, the rows y = FP x_N
        idx += list(range(oE, oZ)) + [oZ] * (Nn - n)    # e = [A_0 x0; 0]
        self._idx = np.array(idx, np.int64)
        self._tmpU = np.empty((N, n, m))
        self.UU = np.zeros((3, N, m))                   # U, the candidate Uc, 0
        self.U2 = self.UU[0]
        self.U = self.U2.reshape(-1)
        self.Uc = self.UU[1].reshape(-1)
        self.riS = np.zeros((N, m))
        self.Rt = np.empty((3, Nn + n))                 # .T: the three right-hand sides / predictions
        self._RtX = self.Rt[:, :Nn].reshape(3, N, n)
        self._RtY = self.Rt[:, Nn:]
        self._RtX0 = self._RtX[:, 0]
        self._tmpR = None if m == 1 else np.empty((3, N, n, m))
        self.X = self.Rt[0, :Nn].reshape(N, n)          # the prediction of U
        self.wv = np.zeros(Nn + n)
        self.sr = np.zeros(N * m)
        self.Jw = np.empty((3, Nn + n + N * m))
        self._JwX, self._JwU = self.Jw[:, :Nn + n], self.Jw[:, Nn + n:]
        self.UUf = self.UU.reshape(3, N * m)
        self.J3 = np.empty(3)
        self._B1 = self.B[:, :, 0] if m == 1 else None  # (N, n) B_k for one input
        self._lamN = self.lam.reshape(N, n)
        self._riSf = self.riS.reshape(-1)
        self._abST, self._abLT, self._RtT, self._ldS = self.abS.T, self.abL.T, self.Rt.T, kd + 1
        self._pbsv, self._tbtrs = _band_lapack()
        self.ok = self._qr_ok = False
        self.kappa = np.inf

    def weights(self, Q, P, R):
        """Set the weights.

        ``ok`` (and the return value) says whether they have the form the banded solve needs
        (Q, R diagonal and positive, P positive definite) and a spread the dual can resolve:
        ``kappa``, an upper bound on cond(Hw) = max/min of the stage weights 2q_i, 2r_i and
        the eigenvalues of 2P, at most ``KAPPA_MAX`` (see the class docstring).

        Parameters
        ----------
        Q, P, R : ndarray
            Stage weight (n, n), terminal weight (n, n), input weight (m, m).

        Returns
        -------
        bool
            ``ok``.
        """
        N, n = self.N, self.n
        Q, R = np.asarray(Q, float), np.atleast_2d(np.asarray(R, float))
        qd, rd = np.diag(Q).copy(), np.diag(R).copy()
        self._qr_ok = self.ok = bool(np.array_equal(Q, np.diag(qd)) and np.array_equal(R, np.diag(rd))
                                     and (qd > 0.0).all() and (rd > 0.0).all() and np.isfinite(qd).all()
                                     and np.isfinite(rd).all())
        if not self.ok:
            self.kappa = np.inf
            return False
        qr = 2.0 * np.concatenate((qd, rd))
        self._qr_ext = (float(qr.max()), float((1.0 / qr).max()))    # max 2w, max 1/(2w)
        qi, ri = 1.0 / (2.0 * qd), 1.0 / (2.0 * rd)
        self.w[1:, :, :n] = qi                          # A_0 x0 is data: no A_0 term in S_11
        self.w[0, :, :n] = 0.0
        self.w[:, :, n:] = ri
        self.Qst[:-1] = np.diag(qi)
        sign = np.where(np.arange(N) % 2 == 0, -1.0, 1.0)      # (-1)^(k+1) of lambda_{k+1}
        self.riS[:] = sign[:, None] * ri[None, :]
        self.wv[:] = 0.0
        self.wv[:(N - 1) * n] = np.tile(np.sqrt(qd), N - 1)
        self.wv[N * n:] = 1.0
        self.sr[:] = np.tile(np.sqrt(rd), N)
        return self.terminal_weight(P)

    def terminal_weight(self, P):
        """Set the weight of x_N (P(rho_N)).

        ``ok`` False when it is not positive definite or the weights' spread ``kappa`` exceeds
        ``KAPPA_MAX`` (Q, R as set by :meth:`weights`).

        Parameters
        ----------
        P : ndarray
            (n, n), symmetric.

        Returns
        -------
        bool
            ``ok``.
        """
        self.ok = False
        self.kappa = np.inf
        if not getattr(self, "_qr_ok", False):
            return False
        P = 0.5 * (np.asarray(P, float) + np.asarray(P, float).T)
        try:
            Lp = np.linalg.cholesky(2.0 * P)
        except np.linalg.LinAlgError:
            return False
        if not np.isfinite(Lp).all():
            return False
        Li = np.linalg.inv(Lp)
        Pi = Li.T @ Li                                  # (2P)^-1
        # cond(Hw) <= max(2q, 2r, trace 2P) * max(1/(2q), 1/(2r), trace (2P)^-1)
        hi, lo = self._qr_ext
        kappa = max(hi, float((Lp * Lp).sum())) * max(lo, float((Li * Li).sum()))
        if not kappa <= self.KAPPA_MAX:                 # nan too
            self.kappa = kappa
            return False
        self.Qst[-1] = 0.5 * (Pi + Pi.T)
        self.nFP[:] = -Condenser._sqrt_factor(P)
        self.kappa = kappa
        self.ok = True
        return True

    def solve(self, x0):
        """U = -H^-1 g of (3.7) for [A_i | B_i] in ``AB`` now and the state x0.

        Parameters
        ----------
        x0 : ndarray
            The measured state (n,).

        Returns
        -------
        ndarray or None
            ``self.U`` (N m,), None when S is not numerically positive definite (then U is
            not written).
        """
        np.multiply(self.AB, self.w, out=self.M)                 # [A_k Qb^-1 | B_k Rb^-1]
        D = np.matmul(self.M, self.ABT, out=self.D)              # A_k Qb^-1 A_k' + B_k Rb^-1 B_k'
        D += self.Qst                                            # + Qb_j^-1
        np.negative(self.AB, out=self.nAB)                       # the dynamics' -A_k
        self.A0.dot(x0, out=self.e0)
        self._src.take(self._idx, out=self._dst, mode="clip")    # S, the dynamics, e: band storage
        info = self._pbsv(self._abST, self.lam2, 1, self._ldS, 1, 1)[2]
        if info != 0:
            return None
        if self._B1 is not None:                                 # u_k = Rb^-1 B_k' lambda_{k+1}
            np.vecdot(self._B1, self._lamN, out=self.U)
        else:
            np.multiply(self.B, self.lam3, out=self._tmpU)
            np.add.reduce(self._tmpU, axis=1, out=self.U2)
        np.multiply(self.U, self._riSf, out=self.U)
        return self.U

    def rollout(self, Uc, x0cost):
        """The predictions of U, of the candidate Uc and of U = 0, and their costs.

        U is ``self.U`` as the caller left it (e.g. clipped), the dynamics and x0 those of the
        last :meth:`solve`.

        Parameters
        ----------
        Uc : ndarray or None
            The warm-start candidate (N m,); None: its cost is not needed (the row of the last
            call is used and its cost ignored).
        x0cost : float
            x0' Q x0.

        Returns
        -------
        (J, Jc, c)
            The costs (3.6) of U, Uc and U = 0 (the constant c of (3.7)); the prediction of U
            is ``self.X`` (N, n).
        """
        if Uc is not None:
            self.Uc[:] = Uc
        if self._B1 is not None:
            np.multiply(self._B1, self.UU, out=self._RtX)                   # B_k u_k
        else:
            np.multiply(self.B[None], self.UU[:, :, None, :], out=self._tmpR)
            np.add.reduce(self._tmpR, axis=3, out=self._RtX)
        self._RtY[...] = 0.0
        np.add(self._RtX0, self.e0, out=self._RtX0)                         # + A_0 x0
        self._tbtrs(self._abLT, self._RtT, "L", "N", "U", 1)
        np.multiply(self.Rt, self.wv, out=self._JwX)                        # sqrt(q) x_j, FP x_N
        np.multiply(self.UUf, self.sr, out=self._JwU)                       # sqrt(r) u_k
        J3 = np.vecdot(self.Jw, self.Jw, out=self.J3)                      # sums of squares
        return x0cost + J3.item(0), x0cost + J3.item(1), x0cost + J3.item(2)
