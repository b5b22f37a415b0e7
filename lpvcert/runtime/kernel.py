"""Fast evaluation of the controller's model: A(rho), B(rho) (discretized) and varrho(x, u).

The model layer evaluates each matrix entry by its own lambdified function; online that costs
too much (about 200 us for 41 points of the ADIP).  Here all entries of [A | B] are one
lambdified function with common subexpressions eliminated, and the Taylor series of the
discretization (Section 3.5.1) is evaluated by Horner's rule:

    S = I + (T/2) Ac (I + (T/3) Ac (... (I + (T/k) Ac)))
    A = I + T Ac S,   B = T S Bc                          (= sum_i (T Ac)^i / i!, ...)

At construction the kernel is compared with the model layer (``model.AB``) on sample
points; a kernel that disagrees is not used (the model layer's evaluation is then used).
"""
from __future__ import annotations

import numpy as np


def taylor_discretize(Ac, Bc, Ts, order):
    """Horner form of the order-k Taylor discretization; Ac (K, n, n), Bc (K, n, m)."""
    n = Ac.shape[-1]
    eye = np.eye(n)
    S = eye + (Ts / order) * Ac if order >= 2 else np.broadcast_to(eye, Ac.shape)
    for i in range(order - 1, 1, -1):
        S = eye + (Ts / i) * (Ac @ S)
    A = eye + Ts * (Ac @ S)
    B = Ts * (S @ Bc)
    return A, B


class ModelKernel:
    """A(rho), B(rho) and varrho(x, u) of a state-space model, vectorized over K points."""

    def __init__(self, model, check=True):
        import sympy as sp

        from ..model.expr import _NUMPY_MODULE

        self.model = model
        self.n, self.m, self.n_rho = model.n, model.m, model.n_rho
        entries = list(model.A_expr) + list(model.B_expr)
        self._fAB = sp.lambdify(model.rho_symbols, entries, modules=_NUMPY_MODULE, cse=True)
        xu = model.x_symbols + model.u_symbols
        self._fsched = (sp.lambdify(xu, list(model.scheduling), modules=_NUMPY_MODULE, cse=True)
                        if model.scheduling else None)
        self.sched_uses_u = any(e.free_symbols & set(model.u_symbols) for e in model.scheduling)
        self.continuous = model.time == "continuous"
        disc = model.discretization or {}
        self.method = disc.get("method", "taylor")
        self.order = 1 if self.method == "euler" else int(disc.get("order", 4))
        self.Ts = model.Ts
        self.exact = True
        if check:
            self._check()

    # ---- evaluation
    def ABc(self, rho):
        """The matrices as written (continuous: before discretization), (K, n_rho) -> stacks."""
        rho = np.asarray(rho, float)
        K = rho.shape[0]
        vals = self._fAB(*rho.T)
        out = np.empty((K, len(vals)))
        for j, v in enumerate(vals):
            out[:, j] = v
        nn = self.n * self.n
        return out[:, :nn].reshape(K, self.n, self.n), out[:, nn:].reshape(K, self.n, self.m)

    def AB(self, rho):
        """Discrete-time A(rho), B(rho) for rho (K, n_rho)."""
        if not self.exact:
            return self.model.AB(np.asarray(rho, float))
        Ac, Bc = self.ABc(rho)
        if not self.continuous:
            return Ac, Bc
        return taylor_discretize(Ac, Bc, self.Ts, self.order)

    def schedule(self, x, u):
        """rho = varrho(x, u) for x (K, n), u (K, m) -> (K, n_rho)."""
        K = x.shape[0]
        out = np.empty((K, self.n_rho))
        if self._fsched is None:
            return out
        vals = self._fsched(*x.T, *u.T)
        for j, v in enumerate(vals):
            out[:, j] = v
        return out

    # ---- self-check against the model layer
    def _check(self, samples=16, seed=0):
        rng = np.random.default_rng(seed)
        box = np.asarray(self.model.parameter_set, float).reshape(-1, 2)
        rho = rng.uniform(box[:, 0], box[:, 1], size=(samples, self.n_rho))
        A0, B0 = self.model.AB(rho)
        A1, B1 = self.AB(rho)
        scale = max(1.0, float(np.abs(A0).max()), float(np.abs(B0).max()))
        err = max(float(np.abs(A0 - A1).max()), float(np.abs(B0 - B1).max()))
        self.exact = err <= 1e-10 * scale
        self.check_error = err
