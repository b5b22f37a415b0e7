"""State and nonlinear output constraints in quasi-LPV form (Section 3.4).

A constraint h(x) <= b on the predicted states x_{k+1}, ..., x_{k+N} is brought to the qLPV
form y_c = C_c(rho_c) x by linearization at the predicted states of the previous qLMPC
iteration (rho_c = x):

    C_c(rho_c) = grad h(rho_c),   b_c(rho_c) = b - h(rho_c) + grad h(rho_c) rho_c        (3.22)

and, with X = Phi x0 + Gamma U (3.5), enters the QP as linear rows on U:

    Chat_c Gamma U <= bhat_c - Chat_c Phi x0,   Chat_c = diag(C_c(rho_{k+1}^c), ...)       (3.21)

A linear constraint (h(x) = C x) is exact; a nonlinear one is exact at convergence of the
iterations.  These constraints are not part of a terminal-ingredient certificate unless the
certificate's state bounds (3.16d) contain them.
"""
from __future__ import annotations

import numpy as np


class StateConstraint:
    """h(x) <= upper, with h: (K, n) -> (K, l) and its Jacobian jac: (K, n) -> (K, l, n)."""

    def __init__(self, h, jac, upper, name="state constraint"):
        self.h, self.jac = h, jac
        self.upper = np.atleast_1d(np.asarray(upper, float))
        self.name = name
        self.linear_C = None

    @classmethod
    def linear(cls, C, upper, name="linear state constraint"):
        """C x <= upper (exact: (3.21) with constant C_c)."""
        C = np.atleast_2d(np.asarray(C, float))
        obj = cls(lambda X: X @ C.T, lambda X: np.broadcast_to(C, (X.shape[0],) + C.shape), upper, name)
        obj.linear_C = C
        return obj

    @classmethod
    def box(cls, lower, upper, name="state bounds"):
        """lower <= x <= upper for the finite entries."""
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        n = len(lower)
        rows, b = [], []
        for j in range(n):
            if np.isfinite(upper[j]):
                rows.append(np.eye(n)[j]); b.append(upper[j])
            if np.isfinite(lower[j]):
                rows.append(-np.eye(n)[j]); b.append(-lower[j])
        if not rows:
            return None
        return cls.linear(np.array(rows), np.array(b), name)

    def rows(self, Xlin):
        """(Cc (N, l, n), bc (N, l)) of (3.22) linearized at Xlin (N, n)."""
        if self.linear_C is not None:
            N = Xlin.shape[0]
            return (np.broadcast_to(self.linear_C, (N,) + self.linear_C.shape),
                    np.broadcast_to(self.upper, (N, len(self.upper))))
        J = np.asarray(self.jac(Xlin), float)
        hv = np.asarray(self.h(Xlin), float)
        b = self.upper[None, :] - hv + np.einsum("kij,kj->ki", J, Xlin)
        return J, b


def stack_rows(constraints, Xlin, free, Gamma):
    """All constraints as (C, d) with C U <= d (3.21)/(3.22), free = Phi x0 (N, n);
    (None, None) when there are none."""
    if not constraints:
        return None, None
    N, n = free.shape
    Nm = Gamma.shape[1]
    G3 = Gamma.reshape(N, n, Nm)
    Cs, ds = [], []
    for c in constraints:
        Cc, bc = c.rows(Xlin)
        Cs.append((Cc @ G3).reshape(-1, Nm))
        ds.append((bc - np.einsum("kij,kj->ki", Cc, free)).ravel())
    return np.ascontiguousarray(np.vstack(Cs)), np.concatenate(ds)


def violation(constraints, X):
    """Largest violation max(h(x) - upper, 0) over the predicted states X (N, n)."""
    worst = 0.0
    for c in constraints:
        worst = max(worst, float(np.max(np.asarray(c.h(X)) - c.upper, initial=0.0)))
    return worst
