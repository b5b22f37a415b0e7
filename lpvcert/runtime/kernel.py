"""Fast evaluation of the controller's model: A(rho), B(rho) (discretized) and varrho(x, u).

The model layer evaluates each matrix entry by its own lambdified function; online that costs
too much (about 200 us for 41 points of the ADIP).  Here all entries of [A | B] are one
lambdified function with common subexpressions eliminated, and the Taylor series of the
discretization (Section 3.5.1) is evaluated by Horner's rule:

    S = I + (T/2) Ac (I + (T/3) Ac (... (I + (T/k) Ac)))
    A = I + T Ac S,   B = T S Bc                          (= sum_i (T Ac)^i / i!, ...)

At construction the kernel is compared with the model layer (``model.AB``) on sample
points; a kernel that disagrees is not used (the model layer's evaluation is then used).

The lean path of the numpy engine (lpvcert.runtime.engine) uses three more evaluations, each
checked against the model layer the same way: ``AB_into`` (the non-constant entries only, one
lambdified call for all N points, the Taylor discretization by Horner's rule on stacked arrays
into preallocated buffers), and ``AB1`` / ``schedule1`` at one point with the ``math`` module
(Python floats: a few microseconds instead of one numpy call per operation).
"""
from __future__ import annotations

import math

import numpy as np


def _sinc1(a):
    """sympy's (unnormalized) sinc for Python floats."""
    return math.sin(a) / a if a != 0.0 else 1.0


_MATH_MODULE = [{"sinc": _sinc1}, "math"]


class _Taylor:
    """Horner form of the order-k Taylor discretization of K stacked (Ac, Bc) into preallocated
    arrays: S = I + (T/k) Ac, S <- I + (T/i) Ac S (i = k-1..2), A = I + T Ac S, B = T S Bc."""

    def __init__(self, K, n, m, Ts, order):
        self.Ts, self.order = float(Ts), int(order)
        self.S = np.empty((K, n, n))
        self.tmp = np.empty((K, n, n))
        self._Sd = self.S.reshape(K, n * n)[:, ::n + 1]

    def __call__(self, Ac, Bc, A, B):
        S, tmp, Sd, Ts, k = self.S, self.tmp, self._Sd, self.Ts, self.order
        n = Ac.shape[-1]
        if k >= 2:
            np.multiply(Ac, Ts / k, out=S)
            Sd += 1.0
            for i in range(k - 1, 1, -1):            # over the order, not the horizon
                np.matmul(Ac, S, out=tmp)
                np.multiply(tmp, Ts / i, out=S)
                Sd += 1.0
            np.matmul(Ac, S, out=A)
            np.matmul(S, Bc, out=B)
        else:
            A[:] = Ac
            B[:] = Bc
        A *= Ts
        A.reshape(A.shape[0], n * n)[:, ::n + 1] += 1.0
        B *= Ts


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
        # the lean path: non-constant entries only, one-point evaluation with the math module
        nn = self.n * self.n
        self._nAB = nn + self.n * self.m
        const = np.zeros(self._nAB)
        var = []
        for j, e in enumerate(entries):
            e = sp.sympify(e)
            if e.free_symbols:
                var.append(j)
            else:
                const[j] = float(e)
        self._var = np.array(var, np.int64)
        self._const = const
        self._fABv = (sp.lambdify(model.rho_symbols, [entries[j] for j in var], modules=_NUMPY_MODULE, cse=True)
                      if var else None)
        self._lean = {}
        try:
            self._fAB1 = sp.lambdify(model.rho_symbols, entries, modules=_MATH_MODULE, cse=True)
            self._fsched1 = (sp.lambdify(xu, list(model.scheduling), modules=_MATH_MODULE, cse=True)
                             if model.scheduling else None)
        except Exception:                            # pragma: no cover - a function math lacks
            self._fAB1 = self._fsched1 = None
        self.lean_ok = False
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

    # ---- the lean path (preallocated, checked at construction)
    def AB_into(self, rho, A, B):
        """Discrete-time A(rho), B(rho) for rho (K, n_rho) written into A (K, n, n), B (K, n, m)
        (contiguous): one call of the lambdified non-constant entries, constants set once,
        the discretization on stacked arrays in preallocated buffers."""
        K = rho.shape[0]
        buf = self._lean.get(K)
        if buf is None:
            flat = np.empty((K, self._nAB))
            flat[:] = self._const
            nn = self.n * self.n
            tay = _Taylor(K, self.n, self.m, self.Ts, self.order) if self.continuous else None
            buf = self._lean[K] = (flat, flat[:, :nn].reshape(K, self.n, self.n), flat[:, nn:].reshape(K, self.n, self.m),
                                   tay, np.empty((K, self.n, self.n)), np.empty((K, self.n, self.m)))
        flat, Acv, Bcv, tay, Ac, Bc = buf
        if self._fABv is not None:
            vals = self._fABv(*rho.T)
            flat[:, self._var] = np.array(vals).T if K > 1 else np.array(vals).reshape(1, -1)
        if tay is None:
            A[:] = Acv
            B[:] = Bcv
        else:
            np.copyto(Ac, Acv)
            np.copyto(Bc, Bcv)
            tay(Ac, Bc, A, B)
        return A, B

    def AB1(self, rho):
        """(A, B) at one point rho (n_rho,) with the math module (Python floats)."""
        if not self.lean_ok:
            A, B = self.AB(np.asarray(rho, float)[None, :])
            return A[0], B[0]
        vals = np.array(self._fAB1(*rho.tolist()), float)
        nn = self.n * self.n
        Ac = vals[:nn].reshape(self.n, self.n)
        Bc = vals[nn:].reshape(self.n, self.m)
        if not self.continuous:
            return Ac, Bc
        Ts, k = self.Ts, self.order
        eye = self._eye
        S = eye + (Ts / k) * Ac if k >= 2 else eye
        for i in range(k - 1, 1, -1):
            S = eye + (Ts / i) * (Ac @ S)
        return eye + Ts * (Ac @ S), Ts * (S @ Bc)

    def schedule1(self, x, u, out):
        """varrho(x, u) at one point into out (n_rho,)."""
        if self._fsched is None:
            return out
        if not self.lean_ok:
            out[:] = self.schedule(x[None, :], u[None, :])[0]
            return out
        out[:] = self._fsched1(*x.tolist(), *u.tolist())
        return out

    def schedule_into(self, x, u, out):
        """varrho(x, u) for x (K, n), u (K, m) into out (K, n_rho)."""
        if self._fsched is None:
            return out
        vals = self._fsched(*x.T, *u.T)
        out[:] = np.array(vals).T if out.shape[0] > 1 else np.array(vals, float).reshape(1, -1)
        return out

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
        self._eye = np.eye(self.n)
        self.lean_ok = False
        if not self.exact or self._fAB1 is None:
            return
        try:                                             # the lean evaluations, same test
            A2, B2 = np.empty_like(A0), np.empty_like(B0)
            self.AB_into(rho, A2, B2)
            self.lean_ok = True
            A3 = np.array([self.AB1(r)[0] for r in rho])
            B3 = np.array([self.AB1(r)[1] for r in rho])
            err2 = max(float(np.abs(A0 - A2).max()), float(np.abs(B0 - B2).max()),
                       float(np.abs(A0 - A3).max()), float(np.abs(B0 - B3).max()))
            if self._fsched is not None:
                xs = rng.uniform(-1.0, 1.0, size=(samples, self.n))
                us = rng.uniform(-1.0, 1.0, size=(samples, self.m))
                r0 = self.model.schedule(xs, us)
                r1 = np.array([self.schedule1(a, b, np.empty(self.n_rho)) for a, b in zip(xs, us)])
                r2 = self.schedule_into(xs, us, np.empty((samples, self.n_rho)))
                err2 = max(err2, float(np.abs(r0 - r1).max()), float(np.abs(r0 - r2).max()))
            self.lean_ok = bool(err2 <= 1e-10 * scale)
        except Exception:
            self.lean_ok = False
