"""A small log-barrier interior-point method for the LMI (7.16): one large matrix inequality in a
few hundred variables.

General-purpose conic solvers factor a KKT system that holds the dense scaling of the PSD cone,
(d(d+1)/2)^2 entries for a d x d LMI, so their time grows like d^6 (seconds at d = 50, minutes at
d = 100).  Here the Newton system is the m x m matrix H_ij = tr(F^-1 F_i F^-1 F_j) (m variables),
at a cost of O(m d^3 + m^2 d^2) per step.

Problem:  maximize t  s.t.  F_k(z) = sum_i z_i F_k,i  > 0 (blocks k),  a'z = 1,  t = z[-1].
Barrier:  minimize  -s t - sum_k log det F_k(z)  on a'z = 1, s increasing; on the central path
t* - t <= nu / s (nu = sum of block sizes), which gives a certified upper bound on t*: when
t + nu/s < 0 the problem is infeasible (t* < 0) and the iteration stops early.
"""
from __future__ import annotations

import contextlib
import ctypes
import re
import time

import numpy as np


@contextlib.contextmanager
def single_threaded_blas():
    """Run OpenBLAS with one thread inside the block (best effort, restored afterwards): the
    matrices here are small, and BLAS threads on a busy machine cost 10-25x in time."""
    lib = None
    try:
        with open("/proc/self/maps") as fh:
            paths = sorted(set(re.findall(r"(/\S*openblas\S*\.so\S*)", fh.read())))
        for path in paths:
            cand = ctypes.CDLL(path)
            for prefix in ("scipy_openblas_", "openblas_", "scipy_openblas64_"):
                for suffix in ("64_", ""):
                    get = getattr(cand, f"{prefix}get_num_threads{suffix}", None)
                    put = getattr(cand, f"{prefix}set_num_threads{suffix}", None)
                    if get is not None and put is not None:
                        lib = (get, put)
                        break
                if lib:
                    break
            if lib:
                break
    except OSError:
        lib = None
    if lib is None:
        yield
        return
    get, put = lib
    old = int(get())
    put(1)
    try:
        yield
    finally:
        put(old)


class Block:
    """K matrix inequalities of size d sharing one coefficient basis.

    ``F_k(z) = sum_j z[idx[k, j]] C_j > 0``; K = 1 for a single LMI.

    Parameters
    ----------
    idx : array_like of int, shape (K, q) or (q,)
        Indices into the decision vector z of each inequality's coefficients.
    C : array_like, shape (q, d, d)
        The symmetric coefficient matrices.
    """

    def __init__(self, idx, C):
        self.idx = np.atleast_2d(np.asarray(idx, dtype=int))
        self.C = np.asarray(C, float)
        self.q, self.d = self.C.shape[0], self.C.shape[1]
        self.Cf = self.C.reshape(self.q, -1)

    @property
    def size(self):
        """Total size K d of the block's inequalities (its share of the barrier parameter)."""
        return self.idx.shape[0] * self.d

    def value(self, z):
        """The matrices F_k(z).

        Parameters
        ----------
        z : ndarray, shape (m,)
            The decision vector.

        Returns
        -------
        ndarray, shape (K, d, d)
            ``F_k(z)`` for every k.
        """
        return (z[self.idx] @ self.Cf).reshape(-1, self.d, self.d)


def _chol(F):
    try:
        return np.linalg.cholesky(F)
    except np.linalg.LinAlgError:
        return None


def _barrier(blocks, z):
    val = 0.0
    for b in blocks:
        Lc = _chol(b.value(z))
        if Lc is None:
            return np.inf
        val -= 2.0 * np.log(np.diagonal(Lc, axis1=1, axis2=2)).sum()
    return val


def _whiten(Li, C):
    """W_kj = Li_k C_j Li_k' for Li (K, d, d), C (q, d, d) -> (K, q, d, d)."""
    return Li[:, None] @ C[None] @ np.swapaxes(Li, 1, 2)[:, None]


def _derivatives(blocks, z, m):
    """Gradient and Hessian of -sum log det F_k(z), and the Cholesky factors."""
    g = np.zeros(m)
    H = np.zeros((m, m))
    factors = []
    for b in blocks:
        Lc = _chol(b.value(z))
        Li = np.linalg.inv(Lc)
        W = _whiten(Li, b.C)                                    # (K, q, d, d)
        Wf = W.reshape(W.shape[0], b.q, -1)
        np.add.at(g, b.idx, -np.trace(W, axis1=2, axis2=3))
        Hk = Wf @ np.swapaxes(Wf, 1, 2)                         # (K, q, q)
        np.add.at(H, (b.idx[:, :, None], b.idx[:, None, :]), Hk)
        factors.append(Li)
    return g, H, factors


def _max_step(blocks, factors, dz):
    """Largest alpha with F_k(z + alpha dz) > 0 for all k (inf when unbounded)."""
    amax = np.inf
    for b, Li in zip(blocks, factors):
        dF = (dz[b.idx] @ b.Cf).reshape(-1, b.d, b.d)
        lam = np.linalg.eigvalsh(-(Li @ dF @ np.swapaxes(Li, 1, 2))).max()
        if lam > 0:
            amax = min(amax, 1.0 / lam)
    return amax


def maximize_t(blocks, a, z0, tol_abs=1e-10, tol_rel=1e-4, s0=1.0, mu=8.0, max_newton=400,
               stop_infeasible=True):
    """Maximize z[-1] over {F_k(z) > 0, a'z = 1} by a log-barrier method.

    Newton centering on ``s c'z - sum log det F_k(z)`` with the equality kept, s multiplied
    by ``mu`` after each centering; the upper bound on t* is t + nu/s with nu the barrier
    parameter.  Never raises on an infeasible problem: the status says so.

    Parameters
    ----------
    blocks : list of Block
        The inequalities F_k(z) > 0.
    a : ndarray, shape (m,)
        The normalization a'z = 1.
    z0 : ndarray, shape (m,)
        A strictly feasible start with a'z0 = 1.
    tol_abs, tol_rel : float, optional
        Stop when nu/s <= max(tol_abs, tol_rel |t|).
    s0 : float, optional
        Initial barrier weight.
    mu : float, optional
        Growth factor of s.
    max_newton : int, optional
        Maximum total Newton steps.
    stop_infeasible : bool, optional
        Stop ("infeasible") as soon as the upper bound t + nu/s is negative.

    Returns
    -------
    z : ndarray, shape (m,)
        The last iterate.
    info : dict
        ``status`` ("optimal", "infeasible", "max_iter" or "stalled"), ``t``,
        ``upper_bound`` on t*, ``newton_steps``, ``time_s``, ``nu``.
    """
    with single_threaded_blas():
        return _maximize_t(blocks, a, z0, tol_abs, tol_rel, s0, mu, max_newton, stop_infeasible)


def _maximize_t(blocks, a, z0, tol_abs, tol_rel, s0, mu, max_newton, stop_infeasible):
    t0 = time.perf_counter()
    m = len(z0)
    nu = float(sum(b.size for b in blocks))
    c = np.zeros(m)
    c[-1] = -1.0
    z = np.asarray(z0, float).copy()
    s = s0
    steps = 0
    status = "max_iter"
    while steps < max_newton:
        # centering: Newton on s c'z + barrier, with the equality a'z = 1 kept
        for _ in range(60):
            g, H, factors = _derivatives(blocks, z, m)
            g = g + s * c
            reg = 1e-14 * max(1.0, np.abs(np.diag(H)).max())
            K = np.block([[H + reg * np.eye(m), a[:, None]], [a[None, :], np.zeros((1, 1))]])
            try:
                sol = np.linalg.solve(K, np.concatenate([-g, [0.0]]))
            except np.linalg.LinAlgError:
                sol = np.linalg.lstsq(K, np.concatenate([-g, [0.0]]), rcond=None)[0]
            dz = sol[:m]
            dec = float(-g @ dz)                            # Newton decrement squared
            steps += 1
            if dec < 1e-9 or steps >= max_newton:
                break
            f0 = s * (c @ z) + _barrier(blocks, z)
            alpha = min(1.0, 0.99 * _max_step(blocks, factors, dz))
            while alpha > 1e-12:
                zn = z + alpha * dz
                fn = s * (c @ zn) + _barrier(blocks, zn)
                if np.isfinite(fn) and fn <= f0 - 0.25 * alpha * dec:
                    break
                alpha *= 0.5
            if alpha <= 1e-12:
                break
            z = zn
        t = float(z[-1])
        gap = nu / s
        if stop_infeasible and t + gap < 0 and s > s0:
            status = "infeasible"
            break
        if gap <= max(tol_abs, tol_rel * abs(t)):
            status = "optimal"
            break
        if s > 1e16:
            status = "stalled"
            break
        s *= mu
    t = float(z[-1])
    return z, {"status": status, "t": t, "upper_bound": t + nu / s, "newton_steps": steps,
               "time_s": time.perf_counter() - t0, "nu": nu}
