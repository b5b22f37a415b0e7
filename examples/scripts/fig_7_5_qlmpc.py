"""A small, self-contained qLMPC (Figure 3.1a) for the Chapter 7 example scripts: condensed QP
(3.7) with box input bounds solved by DAQP, the scheduling iterated on the predicted trajectory,
warm start by shifting.  Used when lpvcert.runtime is not available, and for the feasibility
test of the terminal-constraint MPC in compare_7_4_1.py.
"""
from __future__ import annotations

import numpy as np

from lpvcert.synthesis._pdqc import prediction_matrices, weights


def box_qp(H, g, lo, hi):
    """argmin 1/2 U'HU + g'U s.t. lo <= U <= hi (DAQP); None when the solver fails."""
    import daqp

    nv = len(g)
    H = np.ascontiguousarray(0.5 * (H + H.T))
    U, _, flag, _ = daqp.solve(H, np.ascontiguousarray(g, float), np.zeros((0, nv)),
                               np.ascontiguousarray(hi, float), np.ascontiguousarray(lo, float),
                               np.zeros(nv, dtype=np.int32))
    return np.asarray(U) if flag == 1 and np.all(np.isfinite(U)) else None


def predict(model, x, X, U):
    """Scheduling P = varrho([x; X[:-1]], U) and Phi(P), Gamma(P) (3.5)."""
    rho = model.schedule(np.vstack([x[None], X[:-1]]), U)
    A, B = model.AB(rho)
    Phi, Gam = prediction_matrices(A[None], B[None])
    return rho, Phi[0], Gam[0]


class QLMPC:
    """qLMPC without terminal constraints: J = sum x'Qx + u'Ru + x_N' Q x_N, |u| <= ubar."""

    def __init__(self, model, N, ubar, iterations=10, tol=1e-10):
        self.model, self.N, self.iterations, self.tol = model, int(N), int(iterations), float(tol)
        self.Qh, self.Rh = weights(model.Q, model.R, model.P_cost if model.P_cost is not None else model.Q, N)
        self.lo = np.full(N * model.m, -ubar)
        self.hi = np.full(N * model.m, ubar)
        self.X = self.U = None

    def step(self, x):
        """Returns (u, U, X, rho of the last QP)."""
        n, m, N = self.model.n, self.model.m, self.N
        if self.X is None:
            X, U = np.tile(x, (N, 1)), np.zeros((N, m))
        else:
            X, U = np.vstack([self.X[1:], self.X[-1:]]), np.vstack([self.U[1:], self.U[-1:]])
        for _ in range(self.iterations):
            rho, Phi, Gam = predict(self.model, x, X, U)
            H = 2 * (self.Rh + Gam.T @ self.Qh @ Gam)
            g = 2 * Gam.T @ self.Qh @ Phi @ x
            Uv = box_qp(H, g, self.lo, self.hi)
            if Uv is None:
                raise FloatingPointError("QP failed")
            Xn = (Phi @ x + Gam @ Uv).reshape(N, n)
            delta = np.abs(Xn - X).max()
            X, U = Xn, Uv.reshape(N, m)
            if delta <= self.tol:
                break
        self.X, self.U = X, U
        return U[0], U, X, rho


def terminal_feasible(model, x0, N, W, ubar, iterations=60, tol=1e-10, eps=1e-9):
    """Is {x_N' W x_N <= 1, |u| <= ubar} reachable from x0 in N steps of the quasi-LPV model?
    Minimizes x_N' W x_N (+ eps |U|^2) over the box with the scheduling iterated to a fixed point
    (there the qLPV prediction is the model's exact prediction).  Returns (feasible, value)."""
    n, m = model.n, model.m
    X, U = np.tile(x0, (N, 1)), np.zeros((N, m))
    lo, hi = np.full(N * m, -ubar), np.full(N * m, ubar)
    val = np.inf
    for _ in range(iterations):
        _, Phi, Gam = predict(model, x0, X, U)
        GN, fN = Gam[-n:], Phi[-n:] @ x0
        H = 2 * GN.T @ W @ GN + 2 * eps * np.eye(N * m)
        g = 2 * GN.T @ W @ fN
        Uv = box_qp(H, g, lo, hi)
        if Uv is None:
            return False, np.inf
        Xn = (Phi @ x0 + Gam @ Uv).reshape(N, n)
        delta = np.abs(Xn - X).max()
        X, U = Xn, Uv.reshape(N, m)
        xN = X[-1]
        val = float(xN @ W @ xN)
        if delta <= tol:
            break
    return bool(val <= 1.0 + 1e-9 and delta <= 1e-6), val
