"""The PBH stabilizability margin of frozen discrete-time models (one implementation for the
model check, the synthesis' conditioning line and the Theorem 5.1 pre-check).

For a frozen pair (A, B) of x+ = A x + B u, an unstable mode lambda (|lambda| >= 1) is
reachable from the input iff rank [A - lambda I, B] = n (Popov-Belevitch-Hautus); the margin
is the distance to losing that rank,

    margin(A, B) = min over |lambda| >= 1 of sigma_min([A - lambda I, B]),

+inf when A is Schur (nothing to stabilize).  Callers compare it with a tolerance relative to
the size of the data (``pbh_scale``).
"""
from __future__ import annotations

import numpy as np

UNIT_CIRCLE_TOL = 1e-12          # |lambda| >= 1 - this counts as not asymptotically stable


def pbh_margin(A, B):
    """PBH margin of one discrete-time pair (A, B).

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix.
    B : array_like, shape (n, m)
        Input matrix.

    Returns
    -------
    float
        min over the eigenvalues |lambda| >= 1 of sigma_min([A - lambda I, B]); +inf when A
        is Schur.

    Examples
    --------
    >>> import numpy as np
    >>> from lpvcert.model.stabilizability import pbh_margin
    >>> pbh_margin(np.diag([2.0, 0.5]), np.array([[0.0], [1.0]]))   # the unstable mode unreachable
    0.0
    >>> float(pbh_margin(np.array([[0.5]]), np.array([[0.0]])))
    inf
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float).reshape(A.shape[0], -1)
    n = A.shape[0]
    worst = np.inf
    for lam in np.linalg.eigvals(A):
        if abs(lam) >= 1.0 - UNIT_CIRCLE_TOL:
            M = np.hstack([A - lam * np.eye(n), B.astype(complex)])
            worst = min(worst, float(np.linalg.svd(M, compute_uv=False)[-1]))
    return worst


def pbh_margins(A, B):
    """PBH margins of stacked pairs (one per grid point).

    Parameters
    ----------
    A : array_like, shape (K, n, n)
        State matrices.
    B : array_like, shape (K, n, m)
        Input matrices.

    Returns
    -------
    ndarray, shape (K,)
        :func:`pbh_margin` of each pair.
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    return np.array([pbh_margin(a, b) for a, b in zip(A, B)])


def pbh_scale(A, B):
    """The size a PBH margin is compared with: max(1, largest |entry| of A and B).

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix.
    B : array_like, shape (n, m)
        Input matrix.

    Returns
    -------
    float
        max(1, max |A_ij|, max |B_ij|).
    """
    return max(1.0, float(np.max(np.abs(A), initial=0.0)), float(np.max(np.abs(B), initial=0.0)))


__all__ = ["pbh_margin", "pbh_margins", "pbh_scale"]
