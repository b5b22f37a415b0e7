"""Stacked linear algebra for the verifiers: everything works on (K, n, n) arrays."""
from __future__ import annotations

import numpy as np

PD_REL = 1e-15   # lambda_min / lambda_max below this is treated as singular (not factorizable)


def sym(M):
    return 0.5 * (M + np.swapaxes(M, -1, -2))


def tr(M):
    return np.swapaxes(M, -1, -2)


def lam_min(M):
    """Smallest eigenvalue of each symmetric matrix of a stack."""
    if M.shape[-1] == 0:
        return np.ones(M.shape[:-2])
    return np.linalg.eigvalsh(sym(M))[..., 0]


def rel_lam_min(M):
    """lambda_min / lambda_max (the inverse condition number when positive), per matrix."""
    ev = np.linalg.eigvalsh(sym(M))
    top = np.maximum(np.abs(ev[..., -1]), np.finfo(float).tiny)
    return ev[..., 0] / top


def safe_cholesky(M):
    """Cholesky factors L (M = L L') of a stack; where M is not (numerically) positive
    definite the factor is the identity and ``ok`` is False."""
    M = sym(np.asarray(M, float))
    K, n = M.shape[0], M.shape[-1]
    ok = rel_lam_min(M) > PD_REL if n else np.ones(K, bool)
    ok &= np.all(np.isfinite(M), axis=(-2, -1))
    Mk = np.where(ok[:, None, None], M, np.eye(n))
    try:
        return np.linalg.cholesky(Mk), ok
    except np.linalg.LinAlgError:
        L = np.broadcast_to(np.eye(n), M.shape).copy()
        for k in np.flatnonzero(ok):
            try:
                L[k] = np.linalg.cholesky(Mk[k])
            except np.linalg.LinAlgError:
                ok[k] = False
        return L, ok


def solve(A, B):
    """A^-1 B for stacks (A square)."""
    return np.linalg.solve(A, B)


def quad(x, L):
    """|L^-1 x|^2 = x' (L L')^-1 x for stacks x (K, n), L (K, n, n)."""
    y = np.linalg.solve(L, x[..., None])[..., 0]
    return np.einsum("ki,ki->k", y, y)


def finite_or(v, fill=-np.inf):
    v = np.asarray(v, float)
    return np.where(np.isnan(v), fill, v)
