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
    """A state constraint ``h(x) <= upper`` on the predicted states, in qLPV form (3.22).

    Parameters
    ----------
    h : callable
        ``h(X)`` maps states ``X`` of shape (K, n) to values of shape (K, l).
    jac : callable
        ``jac(X)`` maps states (K, n) to the Jacobian of h, shape (K, l, n).
    upper : array_like, shape (l,)
        The bounds ``b`` of ``h(x) <= b``.
    name : str, optional
        A name for messages.
    """

    def __init__(self, h, jac, upper, name="state constraint"):
        self.h, self.jac = h, jac
        self.upper = np.atleast_1d(np.asarray(upper, float))
        self.name = name
        self.linear_C = None

    @classmethod
    def linear(cls, C, upper, name="linear state constraint"):
        """The linear constraint ``C x <= upper`` (exact: (3.21) with a constant ``C_c``).

        Parameters
        ----------
        C : array_like, shape (l, n)
            The constraint matrix.
        upper : array_like, shape (l,)
            The bounds.
        name : str, optional
            A name for messages.

        Returns
        -------
        StateConstraint
            The constraint, with ``linear_C`` set to ``C``.
        """
        C = np.atleast_2d(np.asarray(C, float))
        obj = cls(lambda X: X @ C.T, lambda X: np.broadcast_to(C, (X.shape[0],) + C.shape), upper, name)
        obj.linear_C = C
        return obj

    @classmethod
    def box(cls, lower, upper, name="state bounds"):
        """The box ``lower <= x <= upper`` on the entries whose bound is finite.

        Parameters
        ----------
        lower, upper : array_like, shape (n,)
            Lower and upper bounds; infinite entries are not constrained.
        name : str, optional
            A name for messages.

        Returns
        -------
        StateConstraint or None
            A linear constraint with one row per finite bound, or None if no bound is finite.

        Examples
        --------
        >>> import numpy as np
        >>> from lpvcert.runtime.constraints import StateConstraint
        >>> c = StateConstraint.box([-1.0, -np.inf], [2.0, np.inf])
        >>> c.linear_C.tolist(), c.upper.tolist()
        ([[1.0, 0.0], [-1.0, -0.0]], [2.0, 1.0])
        """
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
        """The rows ``(C_c, b_c)`` of (3.22), linearized at the predicted states ``Xlin``.

        Parameters
        ----------
        Xlin : ndarray, shape (N, n)
            The predicted states ``x_{k+1}, ..., x_{k+N}`` of the previous qLMPC iteration.

        Returns
        -------
        Cc : ndarray, shape (N, l, n)
            ``grad h`` at each predicted state (the constant C of a linear constraint).
        bc : ndarray, shape (N, l)
            ``b - h(rho_c) + grad h(rho_c) rho_c`` at each predicted state.
        """
        if self.linear_C is not None:
            N = Xlin.shape[0]
            return (np.broadcast_to(self.linear_C, (N,) + self.linear_C.shape),
                    np.broadcast_to(self.upper, (N, len(self.upper))))
        J = np.asarray(self.jac(Xlin), float)
        hv = np.asarray(self.h(Xlin), float)
        b = self.upper[None, :] - hv + np.einsum("kij,kj->ki", J, Xlin)
        return J, b


def stack_rows(constraints, Xlin, free, Gamma):
    """All state constraints as linear rows ``C U <= d`` on the input sequence (3.21)/(3.22).

    Parameters
    ----------
    constraints : list of StateConstraint
        The constraints (may be empty).
    Xlin : ndarray, shape (N, n)
        The predicted states at which nonlinear constraints are linearized.
    free : ndarray, shape (N, n)
        The free response ``Phi x0`` of (3.5), one row per predicted state.
    Gamma : ndarray, shape (N n, N m)
        The input-to-state prediction matrix of (3.5).

    Returns
    -------
    C : ndarray, shape (N l_total, N m) or None
        The stacked rows ``Chat_c Gamma``; None when there are no constraints.
    d : ndarray, shape (N l_total,) or None
        ``bhat_c - Chat_c Phi x0``; None when there are no constraints.
    """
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
    """Largest violation ``max(h(x) - upper, 0)`` of the constraints over the predicted states.

    Parameters
    ----------
    constraints : list of StateConstraint
        The constraints.
    X : ndarray, shape (N, n)
        The predicted states.

    Returns
    -------
    float
        The largest violation, 0.0 when all constraints hold (or there are none).
    """
    worst = 0.0
    for c in constraints:
        worst = max(worst, float(np.max(np.asarray(c.h(X)) - c.upper, initial=0.0)))
    return worst
