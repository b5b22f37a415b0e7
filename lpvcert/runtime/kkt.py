"""The KKT residual of the NMPC problem a controller approximates, at the controller's U.

Every state-space qLMPC controller predicts with a discrete map f (the model's qLPV map
f(x, u) = A(rho(x, u)) x + B(rho(x, u)) u, or the [nonlinear] equations for an exact controller
told to predict with them).  The NMPC problem it approximates is (A.1)

    min_U  J(U) = sum_{i<N} l(x_i, u_i) + (x_N - xs)' P (x_N - xs),  x_{i+1} = f(x_i, u_i),  lb <= U <= ub

with l(x, u) = (x - xs)' Q (x - xs) + (u - us)' R (u - us) and P the controller's terminal
weight of the step.  Its first-order (KKT) conditions are those of a box-constrained problem in
U; with the gradient of the condensed cost by the adjoint (backward) recursion

    lambda_N = 2 P (x_N - xs),
    grad_{u_i} J = 2 R (u_i - us) + J_u,i' lambda_{i+1},
    lambda_i = 2 Q (x_i - xs) + J_x,i' lambda_{i+1}           (i = N-1, ..., 1)

(x_i the rollout of f from the measured x_0 under U, J_x,i, J_u,i the Jacobians of f at
(x_i, u_i)) the residual is the projected-gradient norm

    r(U) = || U - clip(U - grad J(U), lb, ub) ||_inf,

zero exactly at a KKT point.  A converged standard qLMPC iteration (frozen scheduling) is in
general not one; a converged exact iteration (lpvcert.runtime.exact) is.  Not included: an
active terminal set (its multiplier), state constraints, and the dependence of a
parameter-dependent terminal weight P(rho_N) on x_N (P is frozen at the step's value).

The monitor (``StepResult.kkt_residual``) is computed when read, outside the step's timing, by
vectorized numpy (:class:`VectorizedPrediction`; about a millisecond for the ADIP at N = 40),
or by an exact controller's own compiled prediction.
"""
from __future__ import annotations

import numpy as np


def _np_sinc(z):
    z = np.asarray(z, float)
    small = np.abs(z) < 1e-4
    zs = np.where(small, 1.0, z)
    return np.where(small, 1.0 - z * z / 6.0 + z ** 4 / 120.0, np.sin(zs) / zs)


def _np_dsinc(z):
    z = np.asarray(z, float)
    small = np.abs(z) < 1e-4
    zs = np.where(small, 1.0, z)
    return np.where(small, z * (-1.0 / 3.0 + z * z / 30.0), (zs * np.cos(zs) - np.sin(zs)) / (zs * zs))


class VectorizedPrediction:
    """The qLPV prediction map of a model and its exact Jacobians in vectorized numpy.

    An implementation independent of the generated scalar code of lpvcert.runtime.exact: the
    rollout of f(x, u) = A(varrho(x, u)) x + B(varrho(x, u)) u point by point with the
    runtime's kernel, dA/drho, dB/drho and drho/d(x, u) by sympy, lambdified over all N points
    at once, and the forward derivative of the Taylor discretization's Horner recursion
    (Section 3.5.1) batched over points and parameters.  Used by the KKT monitor of (A.1).

    Parameters
    ----------
    model : lpvcert.model.StateSpaceModel
        The model whose qLPV map is differentiated.
    kernel : lpvcert.runtime.kernel.ModelKernel, optional
        Its kernel (built from ``model`` when omitted).
    """

    def __init__(self, model, kernel=None):
        import sympy as sp

        from .exact import _sinc_classes
        from .kernel import ModelKernel

        self.model = model
        self.kernel = kernel if kernel is not None else ModelKernel(model)
        self.n, self.m, self.n_rho = model.n, model.m, model.n_rho
        Sinc, DSinc = _sinc_classes()
        mods = [{"Sinc": _np_sinc, "DSinc": _np_dsinc}, "numpy"]
        ab = [sp.sympify(e).replace(sp.sinc, Sinc) for e in list(model.A_expr) + list(model.B_expr)]
        rs = list(model.rho_symbols)
        self._fd = sp.lambdify(rs, [sp.diff(e, r) for r in rs for e in ab], modules=mods, cse=True)
        xu = list(model.x_symbols) + list(model.u_symbols)
        sch = [sp.sympify(e).replace(sp.sinc, Sinc) for e in model.scheduling]
        self._fds = sp.lambdify(xu, [sp.diff(e, v) for e in sch for v in xu], modules=mods, cse=True)
        self.continuous = model.time == "continuous"
        disc = model.discretization or {}
        self.order = 1 if disc.get("method", "taylor") == "euler" else int(disc.get("order", 4))
        self.Ts = float(model.Ts) if self.continuous else 1.0

    @staticmethod
    def _stack(vals, K, shape):
        out = np.empty((K, len(vals)))
        for j, v in enumerate(vals):
            out[:, j] = v
        return out.reshape((K,) + shape)

    def rollout(self, x0, U):
        """The states x_1, ..., x_N of x_{i+1} = f(x_i, u_i) from x0 under U.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The initial (measured) state.
        U : array_like, shape (N m,) or (N, m)
            The inputs u_0, ..., u_{N-1}.

        Returns
        -------
        ndarray, shape (N, n)
            The rollout (non-finite entries propagate; nothing is raised for them).
        """
        U = np.asarray(U, float).reshape(-1, self.m)
        X = np.empty((U.shape[0], self.n))
        x = np.asarray(x0, float)
        k = self.kernel
        for i in range(U.shape[0]):
            u = U[i:i + 1]
            A, B = k.AB(k.schedule(x[None, :], u))
            x = A[0] @ x + B[0] @ U[i]
            X[i] = x
        return X

    def jacobians(self, x0, U):
        """(X, J_x (N, n, n), J_u (N, n, m)) of f at the rollout from x0 under U.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The initial state.
        U : array_like, shape (N m,) or (N, m)
            The inputs.

        Returns
        -------
        X : ndarray, shape (N, n)
            The rollout of :meth:`rollout`.
        Jx : ndarray, shape (N, n, n)
            df/dx at (x_i, u_i), i = 0, ..., N-1 (including the dependence through
            rho = varrho(x, u)).
        Ju : ndarray, shape (N, n, m)
            df/du at (x_i, u_i).
        """
        U = np.asarray(U, float).reshape(-1, self.m)
        X = self.rollout(x0, U)
        N, n, m, nr = U.shape[0], self.n, self.m, self.n_rho
        Xa = np.vstack([np.asarray(x0, float)[None, :], X[:-1]])
        rho = self.kernel.schedule(Xa, U)
        Ac, Bc = self.kernel.ABc(rho)
        d = self._stack(self._fd(*rho.T), N, (nr, n * n + n * m))
        dAc, dBc = d[:, :, :n * n].reshape(N, nr, n, n), d[:, :, n * n:].reshape(N, nr, n, m)
        ds = self._stack(self._fds(*Xa.T, *U.T), N, (nr, n + m))
        if self.continuous:
            T, k = self.Ts, self.order
            I = np.eye(n)
            Ac2 = Ac[:, None]
            if k >= 2:
                S = I + (T / k) * Ac
                dS = (T / k) * dAc
            else:
                S = np.broadcast_to(I, Ac.shape).copy()
                dS = np.zeros_like(dAc)
            for o in range(k - 1, 1, -1):
                dS = (T / o) * (dAc @ S[:, None] + Ac2 @ dS)
                S = I + (T / o) * (Ac @ S)
            A = I + T * (Ac @ S)
            B = T * (S @ Bc)
            dA = T * (dAc @ S[:, None] + Ac2 @ dS)
            dB = T * (dS @ Bc[:, None] + S[:, None] @ dBc)
        else:
            A, B, dA, dB = Ac, Bc, dAc, dBc
        v = dA @ Xa[:, None, :, None] + dB @ U[:, None, :, None]          # (N, nr, n, 1)
        Jx = A + np.einsum("krn,krj->knj", v[..., 0], ds[:, :, :n])
        Ju = B + np.einsum("krn,krj->knj", v[..., 0], ds[:, :, n:])
        return X, Jx, Ju


def gradient(prediction, x0, U, Q, R, P, xs=None, us=None):
    """(grad J(U) (N m,), X): the gradient of the condensed nonlinear cost by the adjoint
    recursion (module docstring), X the rollout of the prediction map."""
    U = np.asarray(U, float).reshape(-1, prediction.m)
    X, Jx, Ju = prediction.jacobians(x0, U)
    N, n = X.shape
    xs = np.zeros(n) if xs is None else np.asarray(xs, float)
    us = np.zeros(U.shape[1]) if us is None else np.asarray(us, float)
    grad = np.empty_like(U)
    lam = 2.0 * (P @ (X[-1] - xs))                           # lambda_N
    for i in range(N - 1, -1, -1):
        grad[i] = 2.0 * (R @ (U[i] - us)) + Ju[i].T @ lam
        if i > 0:
            lam = 2.0 * (Q @ (X[i - 1] - xs)) + Jx[i].T @ lam
    return grad.ravel(), X


def projected_residual(U, grad, lb, ub):
    """|| U - clip(U - grad, lb, ub) ||_inf."""
    U = np.asarray(U, float).ravel()
    return float(np.max(np.abs(U - np.clip(U - grad, lb, ub)))) if U.size else 0.0


def kkt_residual(prediction, x0, U, Q, R, P, lb, ub, xs=None, us=None):
    """The KKT residual r(U) of (A.1) with the prediction map of ``prediction``."""
    g, _ = gradient(prediction, x0, U, Q, R, P, xs, us)
    return projected_residual(U, g, lb, ub)


_CACHE = {}


def monitor_prediction(ctrl):
    """The prediction map the KKT monitor differentiates for ``ctrl``: an exact controller's
    own; otherwise the model's qLPV map (vectorized numpy, built once per model)."""
    p = getattr(ctrl, "prediction", None)
    if p is not None and hasattr(p, "jacobians"):
        return p
    key = ctrl.model.sha256
    p = _CACHE.get(key)
    if p is None:
        p = _CACHE[key] = VectorizedPrediction(ctrl.model)
    return p


def step_residual(res):
    """``StepResult.kkt_residual``: the KKT residual r(U) of (A.1), computed on first access.

    Computed from what the step recorded (controller, x_k, P, xs, us) and its U, then cached
    on ``res``.  It never raises: a failure of the evaluation gives None.

    Parameters
    ----------
    res : lpvcert.runtime.StepResult
        A step result; its private ``_kkt`` field holds the recorded tuple (or the cached
        value).

    Returns
    -------
    float or None
        ||U - clip(U - grad J(U), lb, ub)||_inf; None when nothing was recorded, the step has
        no finite prediction or state (emergency), or the evaluation failed or gave NaN.
    """
    k = getattr(res, "_kkt", None)
    if not isinstance(k, tuple):
        return k
    ctrl, x, P, xs, us = k
    U = res.U
    if not (np.isfinite(U).all() and np.isfinite(x).all()):
        val = None
    else:
        try:
            with np.errstate(all="ignore"):
                val = kkt_residual(monitor_prediction(ctrl), x, U, ctrl.Q, ctrl.R, P, ctrl.lb, ctrl.ub, xs, us)
        except Exception:
            val = None
        if val is not None and val != val:
            val = None
    res._kkt = val
    return val
