"""Optional compiled kernel (numba): the model evaluation and the condensed QP in two calls.

Same mathematics as the numpy path (lpvcert.runtime.kernel, lpvcert.runtime.prediction), by
recursions that cost O(N^2 n^2 m) scalar operations and no large matrix product:

    Gamma row i      = A_i Gamma row i-1,  Gamma[i, i] = B_i                          (3.5)
    M_{N-1} = P,     M_i = Q + A_{i+1}' M_{i+1} A_{i+1}     (cost-to-go of x_{i+1})
    H[i, j] = 2 (M_i B_i)' Gamma[i, j]  (j <= i),  H[i, i] += 2 R                     (3.7)
    lam_{N-1} = P d_{N-1},  lam_i = Q d_i + A_{i+1}' lam_{i+1},  g_i = 2 B_i' lam_i - 2 R u_s

with d_i = (Phi x0)_i - x_s (since Gamma[t, i] = A_t ... A_{i+1} B_i, the sum over t of
Gamma[t, i]' Q_t Gamma[t, j] collapses to B_i' M_i Gamma[i, j]).  The model's matrix entries are
printed from sympy (common subexpressions eliminated) into a loop compiled by numba.  The
kernel is compared with the model layer at construction and not used if they disagree.
Enable with ``Controller(..., backend="numba")`` or LPVCERT_KERNEL=numba.
"""
from __future__ import annotations

import numpy as np

try:  # pragma: no cover - optional
    import numba
    from numba import njit
except ImportError:  # pragma: no cover
    numba = None


def numba_available():
    return numba is not None


if numba is not None:

    @njit(cache=True)
    def _discretize(ABc, n, m, cont, Ts, order):
        """Horner form of the Taylor discretization (as lpvcert.runtime.kernel), no allocation
        inside the loop."""
        N = ABc.shape[0]
        nn = n * n
        A = np.empty((N, n, n))
        B = np.empty((N, n, m))
        S = np.empty((n, n))
        T = np.empty((n, n))
        for k in range(N):
            if not cont:
                for r in range(n):
                    for c in range(n):
                        A[k, r, c] = ABc[k, r * n + c]
                    for j in range(m):
                        B[k, r, j] = ABc[k, nn + r * m + j]
                continue
            for r in range(n):
                for c in range(n):
                    S[r, c] = (1.0 if r == c else 0.0) + (Ts / order * ABc[k, r * n + c] if order >= 2 else 0.0)
            for i in range(order - 1, 1, -1):
                h = Ts / i
                for r in range(n):
                    for c in range(n):
                        s = 0.0
                        for q in range(n):
                            s += ABc[k, r * n + q] * S[q, c]
                        T[r, c] = (1.0 if r == c else 0.0) + h * s
                for r in range(n):
                    for c in range(n):
                        S[r, c] = T[r, c]
            for r in range(n):
                for c in range(n):
                    s = 0.0
                    for q in range(n):
                        s += ABc[k, r * n + q] * S[q, c]
                    A[k, r, c] = (1.0 if r == c else 0.0) + Ts * s
                for j in range(m):
                    s = 0.0
                    for q in range(n):
                        s += S[r, q] * ABc[k, nn + q * m + j]
                    B[k, r, j] = Ts * s
        return A, B

    @njit(cache=True)
    def _build(A, B, x0, Q, R, P, xs, us, track):
        N, n, _ = A.shape
        m = B.shape[2]
        Nm = N * m
        Gam = np.zeros((N, n, Nm))
        free = np.empty((N, n))
        # Gamma and the free response (3.5)
        for i in range(N):
            for r in range(n):
                for j in range(m):
                    Gam[i, r, i * m + j] = B[i, r, j]
                s = 0.0
                if i == 0:
                    for q in range(n):
                        s += A[0, r, q] * x0[q]
                else:
                    for q in range(n):
                        s += A[i, r, q] * free[i - 1, q]
                    for q in range(n):
                        a = A[i, r, q]
                        if a != 0.0:
                            for c in range(i * m):
                                Gam[i, r, c] += a * Gam[i - 1, q, c]
                free[i, r] = s
        # cost-to-go M_i and the adjoint lam_i
        M = np.empty((N, n, n))
        lam = np.empty((N, n))
        dev = np.empty((N, n))
        for i in range(N):
            for r in range(n):
                dev[i, r] = free[i, r] - (xs[r] if track else 0.0)
        M[N - 1] = P
        for r in range(n):
            s = 0.0
            for q in range(n):
                s += P[r, q] * dev[N - 1, q]
            lam[N - 1, r] = s
        MA = np.empty((n, n))
        for i in range(N - 2, -1, -1):
            An = A[i + 1]
            for r in range(n):
                for c in range(n):
                    s = 0.0
                    for q in range(n):
                        s += M[i + 1, r, q] * An[q, c]
                    MA[r, c] = s
            for r in range(n):
                for c in range(n):
                    s = Q[r, c]
                    for q in range(n):
                        s += An[q, r] * MA[q, c]
                    M[i, r, c] = s
                s = 0.0
                for q in range(n):
                    s += Q[r, q] * dev[i, q] + An[q, r] * lam[i + 1, q]
                lam[i, r] = s
        # H (3.7), lower blocks then mirrored
        H = np.zeros((Nm, Nm))
        g = np.empty(Nm)
        MB = np.empty((n, m))
        for i in range(N):
            for r in range(n):
                for j in range(m):
                    s = 0.0
                    for q in range(n):
                        s += M[i, r, q] * B[i, q, j]
                    MB[r, j] = s
            for a in range(m):
                for col in range((i + 1) * m):
                    s = 0.0
                    for r in range(n):
                        s += MB[r, a] * Gam[i, r, col]
                    H[i * m + a, col] = 2.0 * s
                for b in range(m):
                    H[i * m + a, i * m + b] += 2.0 * R[a, b]
                s = 0.0
                for r in range(n):
                    s += B[i, r, a] * lam[i, r]
                if track:
                    for b in range(m):
                        s -= R[a, b] * us[b]
                g[i * m + a] = 2.0 * s
        for r in range(Nm):
            for c in range(r + 1, Nm):
                H[r, c] = H[c, r]
        # constant term: J = 1/2 U'HU + g'U + c
        c0 = 0.0
        for r in range(n):
            d0 = x0[r] - (xs[r] if track else 0.0)
            for q in range(n):
                d1 = x0[q] - (xs[q] if track else 0.0)
                c0 += d0 * Q[r, q] * d1
        for i in range(N):
            W = P if i == N - 1 else Q
            for r in range(n):
                for q in range(n):
                    c0 += dev[i, r] * W[r, q] * dev[i, q]
        if track:
            for a in range(m):
                for b in range(m):
                    c0 += N * us[a] * R[a, b] * us[b]
        return H, g, c0, free, Gam


def _loop_source(name, args, entries, sympy):
    """Source of ``name(V, out)``: out[k, j] = entries[j](V[k, :]) for every row k."""
    from sympy.printing.numpy import NumPyPrinter

    printer = NumPyPrinter({"fully_qualified_modules": True, "inline": True})
    repl, reduced = sympy.cse(entries)
    lines = [f"def {name}(V, out):", "    for k in range(V.shape[0]):"]
    for i, a in enumerate(args):
        lines.append(f"        {a} = V[k, {i}]")
    for sym, e in repl:
        lines.append(f"        {sym} = {printer.doprint(e)}")
    for j, e in enumerate(reduced):
        lines.append(f"        out[k, {j}] = {printer.doprint(e)}")
    return "\n".join(lines)


def _sinc_convention():
    """numba version of the model layer's sinc: the kernel must evaluate the model exactly as
    the certificate's verifier does (model.AB), so the convention is probed, not assumed."""
    import sympy

    from ..model.expr import MatrixFunction

    x = sympy.Symbol("x")
    v = float(MatrixFunction(sympy.Matrix([[sympy.sinc(x)]]), [x])(np.array([[0.7]]))[0, 0, 0])
    if abs(v - np.sinc(0.7 / np.pi ** 2)) < 1e-12:
        return njit(lambda y: np.sinc(y / np.pi))      # the printed argument is divided twice
    return njit(lambda y: np.sinc(y))


def _compile(name, args, entries):
    import sympy

    src = _loop_source(name, args, entries, sympy).replace("numpy.sinc(", "_lpv_sinc(")
    ns = {"numpy": np}
    if "_lpv_sinc(" in src:
        ns["_lpv_sinc"] = _sinc_convention()
    exec(compile(src, f"<lpvcert-numba {name}>", "exec"), ns)
    return njit(ns[name])


def _c(a):
    """C-contiguous float64 (one compiled signature per kernel; no recompilation online)."""
    return a if (type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous) \
        else np.ascontiguousarray(a, dtype=np.float64)


class NumbaKernel:
    """Drop-in for the numpy kernel: AB, schedule, and build (A, B, condensed QP) fused."""

    name = "numba"

    def __init__(self, model):
        self.model = model
        self.n, self.m, self.n_rho = model.n, model.m, model.n_rho
        self.continuous = model.time == "continuous"
        disc = model.discretization or {}
        self.order = 1 if disc.get("method", "taylor") == "euler" else int(disc.get("order", 4))
        self.Ts = float(model.Ts or 1.0)
        self.exact = False
        self._zn, self._zm = np.zeros(self.n), np.zeros(self.m)
        try:
            rho_names = [str(s) for s in model.rho_symbols]
            xu_names = [str(s) for s in model.x_symbols + model.u_symbols]
            self._abc = _compile("_abc", rho_names, list(model.A_expr) + list(model.B_expr))
            self._sched = _compile("_sched", xu_names, list(model.scheduling)) if model.scheduling else None
            self._check()
        except Exception as exc:  # any compile problem: the numpy kernel is used instead
            self.error = f"{type(exc).__name__}: {exc}"
            self.exact = False

    def ABc_flat(self, rho):
        rho = _c(rho)
        out = np.empty((rho.shape[0], self.n * (self.n + self.m)))
        self._abc(rho, out)
        return out

    def AB(self, rho):
        return _discretize(self.ABc_flat(np.atleast_2d(rho)), self.n, self.m, self.continuous, self.Ts, self.order)

    def schedule(self, x, u):
        out = np.empty((x.shape[0], self.n_rho))
        if self._sched is not None:
            self._sched(_c(np.hstack([x, u])), out)
        return out

    def build(self, rho, x0, Q, R, P, xs, us, Rhat2=None):
        A, B = self.AB(rho)
        track = xs is not None or us is not None
        xs_ = self._zn if xs is None else _c(xs)
        us_ = self._zm if us is None else _c(us)
        H, g, c, free, Gam = _build(A, B, _c(x0), _c(Q), _c(R), _c(P), xs_, us_, track)
        return H, g, c, free, Gam.reshape(-1, Gam.shape[2])

    def _check(self, samples=16, seed=0):
        rng = np.random.default_rng(seed)
        box = np.asarray(self.model.parameter_set, float).reshape(-1, 2)
        rho = rng.uniform(box[:, 0], box[:, 1], size=(samples, self.n_rho))
        A0, B0 = self.model.AB(rho)
        A1, B1 = self.AB(rho)
        scale = max(1.0, float(np.abs(A0).max()), float(np.abs(B0).max()))
        err = max(float(np.abs(A0 - A1).max()), float(np.abs(B0 - B1).max()))
        xs = rng.normal(size=(samples, self.n))
        us = rng.normal(size=(samples, self.m))
        if self.model.scheduling:
            e2 = float(np.abs(self.schedule(xs, us) - self.model.schedule(xs, us)).max())
            err = max(err, e2)
        self.check_error = err
        self.exact = err <= 1e-10 * scale
        if not self.exact:
            self.error = f"disagrees with the model layer by {err:.3g}"
