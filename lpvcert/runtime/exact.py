"""Exact qLMPC iterations: the derivative-consistent prediction (Appendix A, Newton-type SQP).

Standard qLMPC (Figure 3.1a) freezes the scheduling P^l = varrho(X^{l-1}, U^{l-1}) and solves
the LTV QP (3.7) with Phi(P^l), Gamma(P^l).  Its fixed point is not a stationary point of the
NMPC problem it approximates,

    min_U  J(U) = sum_{i<N} l(x_i, u_i) + x_N' P x_N,   x_{i+1} = f(x_i, u_i),  u in [lb, ub]   (A.1)

because the frozen QP drops the derivative coupling of A(rho(x, u)), B(rho(x, u)).  Here the
prediction model is the same discrete map the controller uses,

    f(x, u) = A(rho(x, u)) x + B(rho(x, u)) u      (A, B the model's discrete A(rho), B(rho):
                                                    the Euler/Taylor discretization (3.25) of
                                                    Ac, Bc for continuous-time models)

or, when asked (``source="nonlinear"``), the model's [nonlinear] equations (discrete, or Euler
x + Ts f_c(x, u) for continuous time).  At the current iterate (U^l, X^l = rollout of f) the
QP is built from the Jacobians

    J_x,i = df/dx = A_i + sum_j (dA/drho_j x_i + dB/drho_j u_i) drho_j/dx        (chain rule)
    J_u,i = df/du = B_i + sum_j (dA/drho_j x_i + dB/drho_j u_i) drho_j/du

(dA/drho_j of the Taylor polynomial by forward differentiation of its Horner recursion), in the
condensed form of lpvcert.runtime.prediction: Phi, Gamma = condense(J_x, J_u),
X ~ X^l + Gamma (U - U^l), so free = X^l - Gamma U^l and H = 2 (Rhat + Gamma' Qhat Gamma),
g = 2 (Gamma' Qhat (free - Xs) - Rhat Us) as in (3.7).  This is the Gauss-Newton SQP subproblem
(A.4) with the Hessian of the Lagrangian replaced by that of the quadratic cost (A.9); at U^l the
QP's gradient H U^l + g equals grad J(U^l) exactly, so a converged iteration satisfies the KKT
conditions of (A.1) (lpvcert.runtime.kkt measures them).  The step is globalized by a
backtracking (Armijo) line search on J when no terminal set is active.

The point functions (A(rho), B(rho), their derivatives, varrho and its Jacobian) are generated
once from the model's sympy expressions as plain Python source; with numba they are compiled
(``backend="numba"``) together with the trajectory and Gauss-Newton loops below, otherwise the
same source runs as Python (``backend="python"``, for small problems and tests).  The compiled
module is a file in the runtime's kernel cache directory (lpvcert.runtime._numba.cache_dir),
named by the model, its discretization and a hash of the generating code, and numba caches its
compiled functions beside it: only the first process on a machine compiles (about a minute,
announced on stderr); later ones load the kernels in well under a second.

The controller's default step (``step="riccati"``) does not build the condensed QP: the SQP
subproblem is solved stage-wise by a Riccati recursion in one compiled call per step
(lpvcert.runtime._numba_exact), which gives the same step (tests/test_exact_riccati.py).
"""
from __future__ import annotations

import math
import sys
from time import perf_counter as _perf_counter

import numpy as np

from . import engine as E
from . import _numba_exact as _nx
from . import prediction as pred
from .controller import Controller, ControllerError

# ----------------------------------------------------------------------------- code generation


def _sinc_classes():
    import sympy as sp

    class D2Sinc(sp.Function):
        """d2/dz2 sin(z)/z = -sinc(z) - 2 sinc'(z)/z (series near 0)."""
        nargs = 1

    class DSinc(sp.Function):
        """d/dz sin(z)/z, evaluated by a series near 0 (no cancellation)."""
        nargs = 1

        def fdiff(self, argindex=1):
            return D2Sinc(self.args[0])

    class Sinc(sp.Function):
        nargs = 1

        def fdiff(self, argindex=1):
            return DSinc(self.args[0])

    return Sinc, DSinc


def _printer(Sinc, DSinc):
    from sympy.printing.pycode import PythonCodePrinter

    class P(PythonCodePrinter):
        def _print_Sinc(self, e):
            return f"_sinc({self._print(e.args[0])})"

        def _print_DSinc(self, e):
            return f"_dsinc({self._print(e.args[0])})"

        def _print_D2Sinc(self, e):
            return f"_d2sinc({self._print(e.args[0])})"

    return P({"fully_qualified_modules": True, "inline": True})


def _sinc(z):
    if abs(z) < 1e-4:
        z2 = z * z
        return 1.0 - z2 / 6.0 + z2 * z2 / 120.0
    return math.sin(z) / z


def _dsinc(z):
    if abs(z) < 1e-4:
        return z * (-1.0 / 3.0 + z * z / 30.0)
    return (z * math.cos(z) - math.sin(z)) / (z * z)


def _d2sinc(z):
    if abs(z) < 1e-3:
        z2 = z * z
        return -1.0 / 3.0 + z2 / 10.0 - z2 * z2 / 168.0
    return -math.sin(z) / z - 2.0 * (z * math.cos(z) - math.sin(z)) / (z * z * z)


def _function_source(name, args, exprs, printer):
    """``def name(a0, a1, ..., out)``: out[k] = exprs[k], common subexpressions eliminated;
    args: [(argname, [symbols])] (each arg an array of those symbols' values)."""
    import sympy as sp

    lines = [f"def {name}({', '.join(a for a, _ in args)}, out):"]
    for a, syms in args:
        for k, s in enumerate(syms):
            lines.append(f"    {s} = {a}[{k}]")
    if exprs:
        reps, red = sp.cse(exprs, symbols=sp.numbered_symbols("_c"))
        for s, e in reps:
            lines.append(f"    {s} = {printer.doprint(e)}")
        for k, e in enumerate(red):
            lines.append(f"    out[{k}] = {printer.doprint(sp.sympify(e))}")
    lines.append("    return 0")
    return "\n".join(lines) + "\n"


def point_source(model, source="qlpv"):
    """The Python source of the model's point functions (also exec'd with other namespaces,
    e.g. CasADi's, by the benchmark and the tests):

    qlpv:      _ab(r, out)        Ac(rho), Bc(rho) entries (row-major, A then B; discrete models:
                                  A, B themselves)
               _dab(r, out)       d[Ac|Bc]/drho_j, j-major
               _abdab(r, out)     both: out = [_ab | _dab] (common subexpressions shared)
               _sch(x, u, out)    rho = varrho(x, u)
               _dsch(x, u, out)   [drho_j/dx | drho_j/du], j-major
               _d2ab(r, out)      d2[Ac|Bc]/drho_j drho_l, (j, l)-major
               _d2sch(x, u, out)  Hessians of rho_j in z = (x, u), j-major
    nonlinear: _fn(x, u, out)     the [nonlinear] right-hand side f_c(x, u) (or next state)
               _dfn(x, u, out)    its Jacobian [df/dx | df/du], row-major
               _d2fn(x, u, out)   the Hessians of its components in z = (x, u)
    """
    import sympy as sp

    Sinc, DSinc = _sinc_classes()
    printer = _printer(Sinc, DSinc)
    n, m, nr = model.n, model.m, model.n_rho
    xs = [sp.Symbol(f"_x{k}") for k in range(n)]
    us = [sp.Symbol(f"_u{k}") for k in range(m)]
    rs = [sp.Symbol(f"_r{k}") for k in range(nr)]
    sub = dict(zip(model.x_symbols, xs)) | dict(zip(model.u_symbols, us)) | dict(zip(model.rho_symbols, rs))

    def prep(e):
        return sp.sympify(e).xreplace(sub).replace(sp.sinc, Sinc)

    if source == "qlpv":
        ab = [prep(e) for e in list(model.A_expr) + list(model.B_expr)]
        dab = [sp.diff(e, r) for r in rs for e in ab]
        sch = [prep(e) for e in model.scheduling]
        dsch = [sp.diff(e, v) for e in sch for v in xs + us]
        d2ab = [sp.diff(e, r, q) for r in rs for q in rs for e in ab]
        d2sch = [sp.diff(e, v, w) for e in sch for v in xs + us for w in xs + us]
        return "".join([
            _function_source("_ab", [("r", rs)], ab, printer),
            _function_source("_dab", [("r", rs)], dab, printer),
            _function_source("_abdab", [("r", rs)], ab + dab, printer),
            _function_source("_d2ab", [("r", rs)], d2ab, printer),
            _function_source("_sch", [("x", xs), ("u", us)], sch, printer),
            _function_source("_dsch", [("x", xs), ("u", us)], dsch, printer),
            _function_source("_d2sch", [("x", xs), ("u", us)], d2sch, printer)])
    if source == "nonlinear":
        if model.nonlinear is None:
            raise ControllerError(f"{model.name} has no [nonlinear] equations to predict with")
        fn = [prep(e) for e in model.nonlinear]
        dfn = [sp.diff(e, v) for e in fn for v in xs + us]
        d2fn = [sp.diff(e, v, w) for e in fn for v in xs + us for w in xs + us]
        return "".join([_function_source("_fn", [("x", xs), ("u", us)], fn, printer),
                        _function_source("_dfn", [("x", xs), ("u", us)], dfn, printer),
                        _function_source("_d2fn", [("x", xs), ("u", us)], d2fn, printer)])
    raise ControllerError(f"prediction source must be 'qlpv' or 'nonlinear', got {source!r}")


# ----------------------------------------------------------------------------- the kernels
# Written in plain scalar-loop Python so that numba compiles them as they are (the generated
# point functions _ab, _dab, _sch, _dsch / _fn, _dfn and the sizes are module globals of the
# namespace they are exec'd in).

_KERNELS = '''
def _matmul(A, B, out):
    p, q = A.shape
    r = B.shape[1]
    for i in range(p):
        for j in range(r):
            s = 0.0
            for k in range(q):
                s += A[i, k] * B[k, j]
            out[i, j] = s


def _point_qlpv(x, u, jac, xn, Jx, Ju, s):
    """x+ = A(rho) x + B(rho) u and (jac) its Jacobians; s: scratch dict-free arrays."""
    rho, ab, dab, dsc, Ac, Bc, S, T1, Ad, Bd, dAc, dBc, dS, T2, dA, dB, v = s
    _sch(x, u, rho)
    _ab(rho, ab)
    for i in range(NX):
        for j in range(NX):
            Ac[i, j] = ab[i * NX + j]
        for j in range(NU):
            Bc[i, j] = ab[NX * NX + i * NU + j]
    if CONT:
        # Horner: S = I + (T/k) Ac (I + ...), A = I + T Ac S, B = T S Bc        (3.25)
        for i in range(NX):
            for j in range(NX):
                S[i, j] = (TS / ORDER) * Ac[i, j] if ORDER >= 2 else 0.0
            S[i, i] += 1.0
        for o in range(ORDER - 1, 1, -1):
            _matmul(Ac, S, T1)
            for i in range(NX):
                for j in range(NX):
                    S[i, j] = (TS / o) * T1[i, j]
                S[i, i] += 1.0
        _matmul(Ac, S, T1)
        for i in range(NX):
            for j in range(NX):
                Ad[i, j] = TS * T1[i, j]
            Ad[i, i] += 1.0
        _matmul(S, Bc, Bd)
        for i in range(NX):
            for j in range(NU):
                Bd[i, j] *= TS
    else:
        Ad[:, :] = Ac
        Bd[:, :] = Bc
    for i in range(NX):
        acc = 0.0
        for j in range(NX):
            acc += Ad[i, j] * x[j]
        for j in range(NU):
            acc += Bd[i, j] * u[j]
        xn[i] = acc
    if not jac:
        return
    Jx[:, :] = Ad
    Ju[:, :] = Bd
    _dab(rho, dab)
    _dsch(x, u, dsc)
    nab = NX * NX + NX * NU
    for r in range(NR):
        for i in range(NX):
            for j in range(NX):
                dAc[i, j] = dab[r * nab + i * NX + j]
            for j in range(NU):
                dBc[i, j] = dab[r * nab + NX * NX + i * NU + j]
        if CONT:
            # forward derivative of the Horner recursion: dS = (T/o)(dAc S + Ac dS)
            for i in range(NX):
                for j in range(NX):
                    S[i, j] = (TS / ORDER) * Ac[i, j] if ORDER >= 2 else 0.0
                    dS[i, j] = (TS / ORDER) * dAc[i, j] if ORDER >= 2 else 0.0
                S[i, i] += 1.0
            for o in range(ORDER - 1, 1, -1):
                _matmul(dAc, S, T1)
                _matmul(Ac, dS, T2)
                for i in range(NX):
                    for j in range(NX):
                        dS[i, j] = (TS / o) * (T1[i, j] + T2[i, j])
                _matmul(Ac, S, T1)
                for i in range(NX):
                    for j in range(NX):
                        S[i, j] = (TS / o) * T1[i, j]
                    S[i, i] += 1.0
            _matmul(dAc, S, T1)
            _matmul(Ac, dS, T2)
            for i in range(NX):
                for j in range(NX):
                    dA[i, j] = TS * (T1[i, j] + T2[i, j])
            _matmul(dS, Bc, dB)
            _matmul(S, dBc, Bd)          # Bd reused as scratch (Ju already holds B)
            for i in range(NX):
                for j in range(NU):
                    dB[i, j] = TS * (dB[i, j] + Bd[i, j])
        else:
            dA[:, :] = dAc
            dB[:, :] = dBc
        for i in range(NX):
            acc = 0.0
            for j in range(NX):
                acc += dA[i, j] * x[j]
            for j in range(NU):
                acc += dB[i, j] * u[j]
            v[i] = acc
        for i in range(NX):
            for j in range(NX):
                Jx[i, j] += v[i] * dsc[r * (NX + NU) + j]
            for j in range(NU):
                Ju[i, j] += v[i] * dsc[r * (NX + NU) + NX + j]


def _point_nonlinear(x, u, jac, xn, Jx, Ju, s):
    f, df = s[0], s[1]
    _fn(x, u, f)
    for i in range(NX):
        xn[i] = x[i] + TS * f[i] if CONT else f[i]
    if not jac:
        return
    _dfn(x, u, df)
    for i in range(NX):
        for j in range(NX):
            Jx[i, j] = TS * df[i * (NX + NU) + j] if CONT else df[i * (NX + NU) + j]
        if CONT:
            Jx[i, i] += 1.0
        for j in range(NU):
            Ju[i, j] = TS * df[i * (NX + NU) + NX + j] if CONT else df[i * (NX + NU) + NX + j]


def _scratch_qlpv():
    nab = NX * NX + NX * NU
    return (np.empty(max(NR, 1)), np.empty(nab), np.empty(max(NR, 1) * nab), np.empty(max(NR, 1) * (NX + NU)),
                np.empty((NX, NX)), np.empty((NX, NU)), np.empty((NX, NX)), np.empty((NX, NX)),
                np.empty((NX, NX)), np.empty((NX, NU)), np.empty((NX, NX)), np.empty((NX, NU)),
            np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NX)), np.empty((NX, NU)), np.empty(NX))


def _scratch_nl():
    return (np.empty(NX), np.empty(NX * (NX + NU)))


def _hess_scratch():
    nab = NX * NX + NX * NU
    nz = NX + NU
    R1 = max(NR, 1)
    return (np.empty(R1), np.empty(nab), np.empty(R1 * nab), np.empty(R1 * R1 * nab), np.empty(R1 * nz),
            np.empty(R1 * nz * nz), np.empty((NX, NX)), np.empty((NX, NU)), np.empty((R1, NX, NX)),
            np.empty((R1, NX, NU)), np.empty((R1, R1, NX, NX)), np.empty((R1, R1, NX, NU)),
            np.empty(NX), np.empty(NX), np.empty((R1, NX)), np.empty((R1, R1, NX)), np.empty((R1, NX)),
            np.empty((R1, R1, NX)), np.empty(NX), np.empty(NX), np.empty((R1, NX)), np.empty((R1, NX)),
            np.empty(NX), np.empty(R1), np.empty((R1, R1)), np.empty((R1, nz)))


def _hess_qlpv(x, u, lam, M, sc):
    """M = d2/dz2 (lam' f(z)), z = (x, u), f = x + T S(rho) (Ac x + Bc u) (S Ac = Ac S: the
    Taylor map (3.25); discrete: f = A x + B u), rho = rho(z):
    M = sum_j (w_j g_j' + g_j w_j') + sum_jl b_jl g_j g_l' + sum_j a_j d2rho_j,
    a_j = lam' df/drho_j, b_jl = lam' d2f/drho_j drho_l (forward Horner on vectors),
    w_j = grad_z (lam' df/drho_j) = T ([Ac Bc]' dmu_j + [dAc_j dBc_j]' mu), mu = S' lam,
    g_j = grad rho_j."""
    (rho, ab, dab, d2ab, dsc, d2sc, Ac, Bc, dAc, dBc, d2Ac, d2Bc, z, h, dz, d2z, dh, d2h, t1, mu, dmu, t3,
     t2, a, b, w) = sc
    nz = NX + NU
    nab = NX * NX + NX * NU
    _sch(x, u, rho)
    _ab(rho, ab)
    _dab(rho, dab)
    _d2ab(rho, d2ab)
    _dsch(x, u, dsc)
    _d2sch(x, u, d2sc)
    for i in range(NX):
        for k in range(NX):
            Ac[i, k] = ab[i * NX + k]
        for k in range(NU):
            Bc[i, k] = ab[NX * NX + i * NU + k]
    for j in range(NR):
        for i in range(NX):
            for k in range(NX):
                dAc[j, i, k] = dab[j * nab + i * NX + k]
            for k in range(NU):
                dBc[j, i, k] = dab[j * nab + NX * NX + i * NU + k]
        for l in range(NR):
            o0 = (j * NR + l) * nab
            for i in range(NX):
                for k in range(NX):
                    d2Ac[j, l, i, k] = d2ab[o0 + i * NX + k]
                for k in range(NU):
                    d2Bc[j, l, i, k] = d2ab[o0 + NX * NX + i * NU + k]
    # z = Ac x + Bc u and its rho-derivatives (x, u fixed)
    for i in range(NX):
        s0 = 0.0
        for k in range(NX):
            s0 += Ac[i, k] * x[k]
        for k in range(NU):
            s0 += Bc[i, k] * u[k]
        z[i] = s0
        h[i] = s0
        mu[i] = lam[i]
        for j in range(NR):
            s1 = 0.0
            for k in range(NX):
                s1 += dAc[j, i, k] * x[k]
            for k in range(NU):
                s1 += dBc[j, i, k] * u[k]
            dz[j, i] = s1
            dh[j, i] = s1
            dmu[j, i] = 0.0
            for l in range(NR):
                s2 = 0.0
                for k in range(NX):
                    s2 += d2Ac[j, l, i, k] * x[k]
                for k in range(NU):
                    s2 += d2Bc[j, l, i, k] * u[k]
                d2z[j, l, i] = s2
                d2h[j, l, i] = s2
    T = TS if CONT else 1.0
    if CONT:
        for o in range(ORDER, 1, -1):
            c = TS / o
            # d2h_jl <- d2z_jl + c (d2Ac_jl h + dAc_j dh_l + dAc_l dh_j + Ac d2h_jl)   (old h, dh)
            for j in range(NR):
                for l in range(NR):
                    for i in range(NX):
                        s2 = 0.0
                        for k in range(NX):
                            s2 += (d2Ac[j, l, i, k] * h[k] + dAc[j, i, k] * dh[l, k] + dAc[l, i, k] * dh[j, k]
                                   + Ac[i, k] * d2h[j, l, k])
                        t1[i] = d2z[j, l, i] + c * s2
                    for i in range(NX):
                        d2h[j, l, i] = t1[i]
            # dh_j <- dz_j + c (dAc_j h + Ac dh_j);  dmu_j <- c (dAc_j' mu + Ac' dmu_j)
            for j in range(NR):
                for i in range(NX):
                    s1 = 0.0
                    s3 = 0.0
                    for k in range(NX):
                        s1 += dAc[j, i, k] * h[k] + Ac[i, k] * dh[j, k]
                        s3 += dAc[j, k, i] * mu[k] + Ac[k, i] * dmu[j, k]
                    t3[j, i] = dz[j, i] + c * s1
                    t2[i] = c * s3
                for i in range(NX):
                    dh[j, i] = t3[j, i]
                    dmu[j, i] = t2[i]
            # h <- z + c Ac h;  mu <- lam + c Ac' mu
            for i in range(NX):
                s1 = 0.0
                s3 = 0.0
                for k in range(NX):
                    s1 += Ac[i, k] * h[k]
                    s3 += Ac[k, i] * mu[k]
                t1[i] = z[i] + c * s1
                t2[i] = lam[i] + c * s3
            for i in range(NX):
                h[i] = t1[i]
                mu[i] = t2[i]
    for j in range(NR):
        s1 = 0.0
        for i in range(NX):
            s1 += lam[i] * dh[j, i]
        a[j] = T * s1
        for l in range(NR):
            s2 = 0.0
            for i in range(NX):
                s2 += lam[i] * d2h[j, l, i]
            b[j, l] = T * s2
        for p in range(nz):
            s1 = 0.0
            for i in range(NX):
                if p < NX:
                    s1 += Ac[i, p] * dmu[j, i] + dAc[j, i, p] * mu[i]
                else:
                    s1 += Bc[i, p - NX] * dmu[j, i] + dBc[j, i, p - NX] * mu[i]
            w[j, p] = T * s1
    for p in range(nz):
        for q in range(nz):
            s0 = 0.0
            for j in range(NR):
                gp = dsc[j * nz + p]
                gq = dsc[j * nz + q]
                s0 += w[j, p] * gq + gp * w[j, q] + a[j] * d2sc[(j * nz + p) * nz + q]
                for l in range(NR):
                    s0 += b[j, l] * gp * dsc[l * nz + q]
            M[p, q] = s0


def _hess_scratch_nl():
    return (np.empty(NX * (NX + NU) * (NX + NU)),)


def _hess_nonlinear(x, u, lam, M, sc):
    """M = d2/dz2 (lam' f(z)) of the [nonlinear] map (Euler: x + Ts f_c)."""
    nz = NX + NU
    d2 = sc[0]
    _d2fn(x, u, d2)
    for p in range(nz):
        for q in range(nz):
            s = 0.0
            for k in range(NX):
                s += lam[k] * d2[(k * nz + p) * nz + q]
            M[p, q] = TS * s if CONT else s


def newton_term(x0, X, U, Jx, Ju, Q, P, xs, G, Hc):
    """Hc = sum_i T_i' M_i T_i, the second-order part of the exact Hessian of J(U)
    (Appendix A: B_l = the Hessian of the Lagrangian), T_i = d(x_i, u_i)/dU from Gamma = G,
    M_i = d2/dz2 (lambda_{i+1}' f)(x_i, u_i), lambda the adjoint (lpvcert.runtime.kkt)."""
    N = U.shape[0]
    nv = N * NU
    nz = NX + NU
    lam = 2.0 * (P @ (X[N - 1] - xs))
    Hc[:, :] = 0.0
    M = np.empty((nz, nz))
    T = np.zeros((nz, nv))
    sc = _hess_scr()
    for i in range(N - 1, -1, -1):
        xi = x0 if i == 0 else X[i - 1]
        _hess(xi, U[i], lam, M, sc)
        T[:, :] = 0.0
        if i > 0:
            T[:NX, :] = G[(i - 1) * NX:i * NX, :]
        for a in range(NU):
            T[NX + a, i * NU + a] = 1.0
        Hc += T.T @ (M @ T)
        if i > 0:
            lam = 2.0 * (Q @ (xi - xs)) + Jx[i].T @ lam
    return 0


def adjoint_gradient(x0, X, U, Jx, Ju, Q, R, P, xs, us, grad):
    """grad J(U) by the adjoint recursion (lpvcert.runtime.kkt); returns |grad|_inf."""
    N = U.shape[0]
    lam = 2.0 * (P @ (X[N - 1] - xs))
    for i in range(N - 1, -1, -1):
        gi = 2.0 * (R @ (U[i] - us)) + Ju[i].T @ lam
        for a in range(NU):
            grad[i * NU + a] = gi[a]
        if i > 0:
            lam = 2.0 * (Q @ (X[i - 1] - xs)) + Jx[i].T @ lam
    return np.max(np.abs(grad))


def trajectory(x0, U, jac, X, Jx, Ju):
    """X[i] = x_{i+1} = f(x_i, u_i) from x0; with jac the Jacobians at (x_i, u_i)."""
    s = _scratch()
    N = U.shape[0]
    xc = x0.copy()
    for i in range(N):
        _point(xc, U[i], jac, X[i], Jx[i], Ju[i], s)
        xc[:] = X[i]
    return 0


def cost(x0, X, U, Q, R, P, xs, us):
    """J = sum_{i<N} l(x_i, u_i) + (x_N - xs)' P (x_N - xs)."""
    N = U.shape[0]
    J = 0.0
    d = x0 - xs
    for i in range(N):
        e = U[i] - us
        J += d @ (Q @ d) + e @ (R @ e)
        d = X[i] - xs
    return J + d @ (P @ d)


def condensed(x0, X, U, Jx, Ju, Q, R, P, xs, us, G, H, g, free):
    """The Gauss-Newton QP in the condensed form (3.5)-(3.7) at (X, U): Gamma = G (N n, N m),
    free = X - Gamma U, H = 2 (Rhat + Gamma' Qhat Gamma), g = 2 (Gamma' Qhat (free - Xs) - Rhat Us);
    returns c (J of the linearized prediction = 1/2 U'HU + g'U + c)."""
    N = U.shape[0]
    nv = N * NU
    G[:, :] = 0.0
    for i in range(N):
        # block row i: Gamma[i, j] = Jx_i Gamma[i-1, j] (j < i), Gamma[i, i] = Ju_i      (3.5)
        for a in range(NX):
            for col in range(i * NU):
                s = 0.0
                for b in range(NX):
                    s += Jx[i, a, b] * G[(i - 1) * NX + b, col]
                G[i * NX + a, col] = s
            for c in range(NU):
                G[i * NX + a, i * NU + c] = Ju[i, a, c]
    fr = free
    for r in range(N * NX):
        s = 0.0
        for col in range(nv):
            s += G[r, col] * U[col // NU, col % NU]
        fr[r] = X[r // NX, r % NX] - s
    QG = np.empty((N * NX, nv))
    Qd = np.empty(N * NX)
    for i in range(N):
        for a in range(NX):
            for col in range(nv):
                s = 0.0
                for b in range(NX):
                    s += (P[a, b] if i == N - 1 else Q[a, b]) * G[i * NX + b, col]
                QG[i * NX + a, col] = s
            s = 0.0
            for b in range(NX):
                s += (P[a, b] if i == N - 1 else Q[a, b]) * (fr[i * NX + b] - xs[b])
            Qd[i * NX + a] = s
    H[:, :] = 2.0 * (G.T @ QG)
    for i in range(N):
        for a in range(NU):
            for b in range(NU):
                H[i * NU + a, i * NU + b] += 2.0 * R[a, b]
    g[:] = 2.0 * (G.T @ Qd)
    Ru = R @ us
    for i in range(N):
        for a in range(NU):
            g[i * NU + a] -= 2.0 * Ru[a]
    d0 = x0 - xs
    c = d0 @ (Q @ d0) + N * (us @ Ru)
    for r in range(N * NX):
        c += (fr[r] - xs[r % NX]) * Qd[r]
    return c


def gauss_newton(x0, U, X, Q, R, P, xs, us, maxit, tol, info, newton, ktol):
    """Unconstrained exact qLMPC iterations from U (N, m), to convergence: each iteration the
    condensed Gauss-Newton QP at (X, U) (exact Jacobians), its minimizer U* = -H^-1 g, an
    Armijo backtracking step U + t (U* - U) on J, X its rollout.  U, X are updated in place;
    info = [iterations, J, delta = max |X^l - X^{l-1}|, |H U + g|_inf at the last build]."""
    N = U.shape[0]
    nv = N * NU
    Jx = np.empty((N, NX, NX))
    Ju = np.empty((N, NX, NU))
    G = np.empty((N * NX, nv))
    H = np.empty((nv, nv))
    g = np.empty(nv)
    free = np.empty(N * NX)
    Xt = np.empty((N, NX))
    Ut = np.empty((N, NU))
    Hc = np.empty((nv, nv))
    nfall = 0
    trajectory(x0, U, True, X, Jx, Ju)
    J = cost(x0, X, U, Q, R, P, xs, us)
    delta = np.inf
    gnorm = np.inf
    it = 0
    gk = np.empty(nv)
    while it < maxit:
        if ktol > 0.0 and adjoint_gradient(x0, X, U, Jx, Ju, Q, R, P, xs, us, gk) <= ktol:
            gnorm = np.max(np.abs(gk))          # a KKT point to ktol: stop (SQP's own criterion)
            break
        condensed(x0, X, U, Jx, Ju, Q, R, P, xs, us, G, H, g, free)
        Uf = U.reshape(nv)
        grad = H @ Uf + g                       # = grad J(U) (exact Jacobians)
        gnorm = np.max(np.abs(grad))
        ok = False
        if newton:                              # exact Hessian (Newton-SQP), if positive definite
            newton_term(x0, X, U, Jx, Ju, Q, P, xs, G, Hc)
            Hn = H + Hc
            try:
                L = np.linalg.cholesky(Hn)
                ok = True
            except Exception:
                nfall += 1
                # indefinite: the full Newton step on the KKT system grad J = 0 (Appendix A,
                # Newton-SQP), kept when it halves |grad J|_inf (its local quadratic regime)
                dN = np.linalg.solve(Hn, -grad)
                Ut.reshape(nv)[:] = Uf + dN
                trajectory(x0, Ut, True, Xt, Jx, Ju)
                gt = np.empty(nv)
                gnt = adjoint_gradient(x0, Xt, Ut, Jx, Ju, Q, R, P, xs, us, gt)
                if gnt <= 0.5 * gnorm:
                    delta = np.max(np.abs(Xt - X))
                    U[:, :] = Ut
                    X[:, :] = Xt
                    J = cost(x0, X, U, Q, R, P, xs, us)
                    it += 1
                    if delta <= tol:
                        break
                    continue
                trajectory(x0, U, True, X, Jx, Ju)      # restore the Jacobians at U
        if not ok:                              # the Gauss-Newton Hessian (always positive definite)
            L = np.linalg.cholesky(H)
        y = np.linalg.solve(L, -grad)
        dU = np.linalg.solve(L.T, y)            # the QP step: U* - U = -Hq^-1 grad J(U)
        slope = grad @ dU
        t = 1.0
        while True:
            Ut.reshape(nv)[:] = Uf + t * dU
            trajectory(x0, Ut, True, Xt, Jx, Ju)
            Jt = cost(x0, Xt, Ut, Q, R, P, xs, us)
            # Armijo; a full step when the predicted decrease is below the rounding of J (local
            # Newton-type convergence, Appendix A)
            if Jt <= J + 1e-4 * t * slope or t < 1e-6 or -slope <= 1e-10 * (1.0 + abs(J)):
                break
            t *= 0.5
        delta = np.max(np.abs(Xt - X))
        U[:, :] = Ut
        X[:, :] = Xt
        J = Jt
        it += 1
        if delta <= tol:
            break
    info[0] = it
    info[1] = J
    info[2] = delta
    info[3] = gnorm
    info[4] = nfall
    return it
'''


_ALIASES = {"qlpv": "_point = _point_qlpv\n_scratch = _scratch_qlpv\n_hess = _hess_qlpv\n_hess_scr = _hess_scratch\n",
            "nonlinear": "_point = _point_nonlinear\n_scratch = _scratch_nl\n_hess = _hess_nonlinear\n"
                         "_hess_scr = _hess_scratch_nl\n"}

_HEADER_PYTHON = "import math\nimport numpy as np\n\n\ndef njit(*args, **kw):\n    return lambda f: f\n\n\n"


def module_body(model, source, psrc, continuous, Ts, order):
    """The generated exact-qLMPC module's code after its imports: the sizes, the sinc helpers,
    the model's point functions ``psrc`` (:func:`point_source`), the kernels of this module and
    the one-call step of lpvcert.runtime._numba_exact, every function under an ``@njit`` (with
    numba's disk cache; the Python backend defines ``njit`` as the identity).

    Parameters
    ----------
    model : lpvcert.model.StateSpaceModel
        The model.
    source : {"qlpv", "nonlinear"}
        The prediction map.
    psrc : str
        The point functions' source.
    continuous : bool
        Continuous-time model (the Taylor/Euler discretization (3.25)).
    Ts : float
        Sample time (1 for discrete models).
    order : int
        Taylor order.

    Returns
    -------
    str
        Python source.
    """
    import inspect

    n, m, nr = model.n, model.m, model.n_rho
    consts = (f"NX, NU, NR = {n}, {m}, {nr}\nCONT = {bool(continuous)}\nTS = {float(Ts)!r}\nORDER = {int(order)}\n"
              f"QLPV = {source == 'qlpv'}\n")
    sinc = "\n\n".join(inspect.getsource(f) for f in (_sinc, _dsinc, _d2sinc))
    code = "\n\n".join([sinc, psrc, _KERNELS, _ALIASES[source], _nx.step_source(model, source, n, m, nr)])
    return consts + "\n\n" + _nx.decorate(code)


def _code_stamp():
    """Hash of the code a generated module is made of (this file, lpvcert.runtime._numba_exact,
    the workspace constants of lpvcert.runtime.engine) and of the numba and sympy versions: a
    change to any of them gives new module names, never a stale cache."""
    import hashlib
    import os

    import numba
    import sympy

    h = _STAMP.get("code")
    if h is None:
        here = os.path.dirname(os.path.abspath(__file__))
        consts = [(k, getattr(E, k)) for k in sorted(dir(E)) if k.startswith(("F_", "IV_", "SC_"))]
        d = hashlib.sha256(f"{numba.__version__} {sympy.__version__} {consts!r}".encode())
        try:
            for f in ("exact.py", "_numba_exact.py"):
                with open(os.path.join(here, f), "rb") as fh:
                    d.update(fh.read())
        except OSError:                            # no source files (a frozen install): the templates
            d.update((_KERNELS + _nx.STEP_SOURCE + _nx.AB_SOURCE_QLPV + _nx.AB_SOURCE_NONLINEAR).encode())
        h = _STAMP["code"] = d.hexdigest()
    return h


_STAMP = {}


def _compiled_namespace(pred):
    """(namespace, cold): the generated module of the prediction ``pred`` (:func:`module_body`),
    written once into the runtime's kernel cache directory (lpvcert.runtime._numba.cache_dir;
    its name a hash of the model, the discretization and :func:`_code_stamp`) and imported from
    there (no code generation when the file exists), so that numba's disk cache of its
    functions serves every later process; ``cold`` when that cache is empty (the first
    compilation, announced on stderr).  Without a writable directory (or when the file there
    does not import) it is compiled in memory."""
    import glob
    import hashlib
    import importlib.util
    import os

    from ._numba import cache_dir, load_generated, numba_cached

    model = pred.model
    key = hashlib.sha256(repr((model.sha256, pred.source, bool(pred.continuous), float(pred.Ts), int(pred.order),
                               _code_stamp())).encode()).hexdigest()[:24]
    name = f"lpvcert_exact_{key}"
    mod = sys.modules.get(name)
    if mod is not None:
        return mod.__dict__, False

    def body():
        return module_body(model, pred.source, pred.point_source, pred.continuous, pred.Ts, pred.order)

    head = (f'"""Generated by lpvcert.runtime.exact for the model {model.name!r} (sha256 {model.sha256}): the\n'
            'exact-qLMPC kernels (Appendix A), cached by numba in __pycache__ beside this file.\n'
            'Safe to delete (it is generated again)."""\nimport math\n\nimport numpy as np\nfrom numba import njit\n\n')
    def in_memory():
        mod = type(sys)(name)
        exec(compile(head + body().replace("@njit(cache=True, ", "@njit(").replace("@njit(cache=True)", "@njit()"),
                     f"<{name}>", "exec"), mod.__dict__)
        sys.modules[name] = mod
        _notice(model)
        return mod.__dict__, True

    d = cache_dir()
    if d is None:
        return in_memory()
    path = os.path.join(d, name + ".py")
    cold = not glob.glob(os.path.join(d, "__pycache__", f"{name}.exact_step-*.nbi"))
    # a file that does not import, or is not this module (empty, truncated, stale), is written
    # again from the generated source; if even that fails, compiled in memory
    mod = load_generated(name, path, lambda: head + body())
    if mod is None:
        return in_memory()
    cached = numba_cached(mod.__dict__.get("exact_step"))    # wherever numba keeps its cache
    if cached is not None:
        cold = not cached
    if cold:
        _notice(model)
    return mod.__dict__, cold


def _notice(model):
    print(f"lpvcert: compiling the exact-qLMPC kernels for {model.name} (first use, cached afterwards)...",
          file=sys.stderr, flush=True)


class ExactPrediction:
    """The controller's prediction map f(x, u) with exact Jacobians, compiled once per model.

    The derivative-consistent prediction of Appendix A (module docstring): the point
    functions are generated from the model's sympy expressions and compiled with numba, or run
    as Python.  Prefer :func:`prediction_for` (cached per model).

    Parameters
    ----------
    model : lpvcert.model.StateSpaceModel
        A state-space model.
    source : {"qlpv", "nonlinear"}, optional
        "qlpv": f(x, u) = A(rho(x, u)) x + B(rho(x, u)) u, the map qLMPC predicts with;
        "nonlinear": the model's [nonlinear] equations (Euler for continuous time).
    backend : {None, "numba", "python"}, optional
        None: numba when it imports, else "python".

    Raises
    ------
    ControllerError
        When the model is not a state-space model or the backend is unknown.
    """

    def __init__(self, model, source="qlpv", backend=None):
        if getattr(model, "type", "state-space") != "state-space":
            raise ControllerError(f"exact prediction needs a state-space model; {model.name} is {model.type}")
        if backend is None:
            from ._numba import numba_available
            backend = "numba" if numba_available() else "python"
        if backend not in ("numba", "python"):
            raise ControllerError(f"exact prediction backend must be 'numba' or 'python', got {backend!r}")
        self.model, self.source, self.backend = model, source, backend
        self.n, self.m, self.n_rho = model.n, model.m, model.n_rho
        self.continuous = model.time == "continuous"
        disc = model.discretization or {}
        self.order = 1 if (disc.get("method", "taylor") == "euler" or source == "nonlinear") else int(disc.get("order", 4))
        self.Ts = float(model.Ts) if self.continuous else 1.0
        self._psrc = None
        self.cold = False
        if backend == "numba":
            self._ns, self.cold = _compiled_namespace(self)
            self._warm_up()
        else:
            body = module_body(model, source, self.point_source, self.continuous, self.Ts, self.order)
            ns = {"__name__": "lpvcert_exact_python"}
            exec(compile(_HEADER_PYTHON + body, f"<lpvcert.exact {model.name}>", "exec"), ns)
            self._ns = ns

    def _warm_up(self):
        """Compile (or load from numba's disk cache) every kernel a step can call, here and not
        inside the first step that needs one: the rollout with and without Jacobians, the Newton
        term of the condensed path and the unconstrained loop (``exact_step``: by
        :class:`ExactEngine`).  numba compiles a function at its first call: with a cold cache the condensed
        path's first step took 27 s (attack wave 6).  The calls have the argument types of the
        runtime's own (float64 C-contiguous arrays, Python bool, int and float)."""
        n, m = self.n, self.m
        x0, U, Iq, Ir = np.zeros(n), np.zeros((1, m)), np.eye(n), np.eye(m)
        with np.errstate(all="ignore"):
            self.rollout(x0, U)
            self.qp(x0, U, Iq, Ir, Iq, hessian="exact")
            self.solve(x0, U, Iq, Ir, Iq, maxit=1)

    @property
    def point_source(self):
        """The Python source of the model's point functions (:func:`point_source`).

        Generated when first asked for: a module from the disk cache does not need it.
        """
        if self._psrc is None:
            self._psrc = point_source(self.model, self.source)
        return self._psrc

    # ---- numpy-facing API
    def f(self, x, u):
        """x+ = f(x, u) for one point.

        Parameters
        ----------
        x : array_like, shape (n,)
            State.
        u : array_like, shape (m,)
            Input.

        Returns
        -------
        ndarray, shape (n,)
            The predicted next state.
        """
        X = np.empty((1, self.n))
        self._ns["trajectory"](np.asarray(x, float).copy(), np.asarray(u, float).reshape(1, self.m), False, X,
                               np.empty((1, self.n, self.n)), np.empty((1, self.n, self.m)))
        return X[0]

    def rollout(self, x0, U):
        """X = [x_1; ...; x_N] (N, n) of the prediction map from x0 under U (N, m).

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The measured state x_0.
        U : array_like, shape (N, m) or (N m,)
            Inputs u_0..u_{N-1}.

        Returns
        -------
        ndarray, shape (N, n)
            The rollout x_{i+1} = f(x_i, u_i) (non-finite values propagate, nothing raises).
        """
        U = np.ascontiguousarray(U, float).reshape(-1, self.m)
        N = U.shape[0]
        X = np.empty((N, self.n))
        self._ns["trajectory"](np.ascontiguousarray(x0, float).copy(), U, False, X,
                               np.empty((N, self.n, self.n)), np.empty((N, self.n, self.m)))
        return X

    def jacobians(self, x0, U):
        """(X, J_x (N, n, n), J_u (N, n, m)): the rollout and df/dx, df/du at (x_i, u_i).

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The measured state x_0.
        U : array_like, shape (N, m) or (N m,)
            Inputs u_0..u_{N-1}.

        Returns
        -------
        X : ndarray, shape (N, n)
            The rollout x_1..x_N.
        Jx : ndarray, shape (N, n, n)
            J_x,i = df/dx at (x_i, u_i) by the chain rule through rho(x, u).
        Ju : ndarray, shape (N, n, m)
            J_u,i = df/du at (x_i, u_i).
        """
        U = np.ascontiguousarray(U, float).reshape(-1, self.m)
        N = U.shape[0]
        X = np.empty((N, self.n))
        Jx, Ju = np.empty((N, self.n, self.n)), np.empty((N, self.n, self.m))
        self._ns["trajectory"](np.ascontiguousarray(x0, float).copy(), U, True, X, Jx, Ju)
        return X, Jx, Ju

    def qp(self, x0, U, Q, R, P, xs=None, us=None, hessian="gauss-newton"):
        """The Gauss-Newton QP at U in the runtime's condensed form (the SQP subproblem (A.4)).

        The dict holds X (rollout), Phi, Gamma (from lpvcert.runtime.prediction.condense of
        the Jacobians), free (X - Gamma U, (N, n)), H, g, c (1/2 U'HU + g'U + c = J(U) at U),
        in the sign convention of (3.7); at U the QP's gradient H U + g is grad J(U).

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The measured state.
        U : array_like, shape (N, m) or (N m,)
            The current iterate U^l.
        Q, R, P : ndarray
            The cost of (A.1): stage weights (n, n), (m, m) and terminal weight (n, n).
        xs, us : ndarray, optional
            The steady-state target (n,), (m,); zero when None.
        hessian : {"gauss-newton", "exact"}, optional
            "exact" adds the second-order term of the prediction (Newton-SQP, (A.4) with
            the Hessian of the Lagrangian) when H stays positive definite; otherwise the
            Gauss-Newton Hessian (A.9) is kept.

        Returns
        -------
        dict
            "hessian" (the one used: "exact" or "gauss-newton"), "X" (N, n), "Jx" (N, n, n),
            "Ju" (N, n, m), "Phi" (N, n, n), "Gamma" (N n, N m), "free" (N, n), "H" (N m, N m),
            "g" (N m,), "c" float.

        Raises
        ------
        ControllerError
            When ``hessian`` is neither "exact" nor "gauss-newton".
        """
        x0 = np.asarray(x0, float)
        U = np.ascontiguousarray(U, float).reshape(-1, self.m)
        N, n = U.shape[0], self.n
        xs = np.zeros(n) if xs is None else np.asarray(xs, float)
        us = np.zeros(self.m) if us is None else np.asarray(us, float)
        X, Jx, Ju = self.jacobians(x0, U)
        Phi, Gamma = pred.condense(Jx, Ju)
        free = X - (Gamma @ U.ravel()).reshape(N, n)
        Qs = np.empty((N, n, n))
        Qs[:-1] = Q
        Qs[-1] = P
        Nm = Gamma.shape[1]
        QG = (Qs @ Gamma.reshape(N, n, Nm)).reshape(N * n, Nm)
        H = Gamma.T @ QG
        H = H + H.T + pred.block_diag_R(R, N)
        dev = free - xs
        Qd = np.einsum("kij,kj->ki", Qs, dev).ravel()
        g = 2.0 * (Gamma.T @ Qd) - 2.0 * np.tile(np.asarray(R) @ us, N)
        c = float((x0 - xs) @ Q @ (x0 - xs) + dev.ravel() @ Qd + N * (us @ np.asarray(R) @ us))
        hess = "gauss-newton"
        if _newton(hessian):
            # the exact Hessian of J (Newton-SQP): H + Hc, with g, c moved so that the QP's value
            # and gradient at U stay J(U) and grad J(U)
            Hc = np.empty_like(H)
            self._ns["newton_term"](x0, X, U, Jx, Ju, np.ascontiguousarray(Q, float),
                                    np.ascontiguousarray(P, float), xs, np.ascontiguousarray(Gamma), Hc)
            Hn = H + Hc
            try:
                np.linalg.cholesky(Hn)
                Uf = U.ravel()
                HcU = Hc @ Uf
                H, g, c = Hn, g - HcU, c + 0.5 * Uf @ HcU
                hess = "exact"
            except np.linalg.LinAlgError:
                pass
        return {"hessian": hess, "X": X, "Jx": Jx, "Ju": Ju, "Phi": Phi, "Gamma": Gamma, "free": free, "H": H, "g": g, "c": c}

    def cost(self, x0, U, Q, R, P, xs=None, us=None):
        """J(U) of (A.1) along the rollout of the prediction map from x0 under U.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The measured state.
        U : array_like, shape (N, m) or (N m,)
            Inputs.
        Q, R, P : ndarray
            Stage weights (n, n), (m, m) and terminal weight (n, n).
        xs, us : ndarray, optional
            The steady-state target; zero when None.

        Returns
        -------
        float
            The cost (:func:`lpvcert.runtime.prediction.cost` of the rollout).
        """
        X = self.rollout(x0, U)
        return pred.cost(np.asarray(x0, float), X, np.asarray(U, float).reshape(-1, self.m), Q, R, P, xs, us)

    def solve(self, x0, U0, Q, R, P, xs=None, us=None, maxit=50, tol=1e-10, hessian="exact", kkt_tol=0.0):
        """Unconstrained exact qLMPC iterated from U0 (the compiled Newton/Gauss-Newton loop).

        ``hessian`` "exact": Newton-SQP, the Gauss-Newton Hessian where the exact one is not
        positive definite; "gauss-newton".  Returns (U, X, info) with info {iterations, cost,
        delta, grad_inf, gn_fallbacks}.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The measured state.
        U0 : array_like, shape (N, m) or (N m,)
            The initial guess (copied).
        Q, R, P : ndarray
            Stage weights (n, n), (m, m) and terminal weight (n, n) of (A.1).
        xs, us : ndarray, optional
            The steady-state target; zero when None.
        maxit : int, optional
            Iteration limit.
        tol : float, optional
            Stop when max |X^l - X^{l-1}| <= tol.
        hessian : {"exact", "gauss-newton"}, optional
            The Hessian of the SQP subproblem.
        kkt_tol : float, optional
            Also stop when |grad J|_inf <= kkt_tol (0: never).

        Returns
        -------
        U : ndarray, shape (N, m)
            The last iterate.
        X : ndarray, shape (N, n)
            Its rollout.
        info : dict
            "iterations", "cost" J(U), "delta" (last max |X^l - X^{l-1}|), "grad_inf"
            |grad J|_inf, "gn_fallbacks" (iterations that fell back to Gauss-Newton).

        Raises
        ------
        ControllerError
            When ``hessian`` is unknown.
        """
        U = np.array(U0, float).reshape(-1, self.m)
        X = np.empty((U.shape[0], self.n))
        info = np.empty(5)
        xs = np.zeros(self.n) if xs is None else np.asarray(xs, float)
        us = np.zeros(self.m) if us is None else np.asarray(us, float)
        self._ns["gauss_newton"](np.asarray(x0, float).copy(), U, X, np.ascontiguousarray(Q, float),
                                 np.ascontiguousarray(R, float), np.ascontiguousarray(P, float),
                                 xs, us, int(maxit), float(tol), info, _newton(hessian), float(kkt_tol or 0.0))
        return U, X, {"iterations": int(info[0]), "cost": float(info[1]), "delta": float(info[2]),
                      "grad_inf": float(info[3]), "gn_fallbacks": int(info[4])}

    def rollout_jac(self, x0, U, Q, R, P, xs=None, us=None):
        """The rollout with Jacobians by the compiled step's point function, and J(U) of (A.1).

        The point function is the vector Horner recursion of lpvcert.runtime._numba_exact;
        J(U) is summed along the rollout.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The measured state.
        U : array_like, shape (N, m) or (N m,)
            Inputs.
        Q, R, P : ndarray
            Stage weights (n, n), (m, m) and terminal weight (n, n) of (A.1).
        xs, us : ndarray, optional
            The steady-state target; zero when None.

        Returns
        -------
        X : ndarray, shape (N, n)
            x_1..x_N.
        Jx : ndarray, shape (N, n, n)
            df/dx at (x_i, u_i).
        Ju : ndarray, shape (N, n, m)
            df/du at (x_i, u_i).
        J : float
            The cost J(U).
        """
        U = _f(U).reshape(-1, self.m)
        N, n, m = U.shape[0], self.n, self.m
        xs = np.zeros(n) if xs is None else _f(xs)
        us = np.zeros(m) if us is None else _f(us)
        X, Jx, Ju = np.empty((N, n)), np.empty((N, n, n)), np.empty((N, n, m))
        ns = self._ns
        J = ns["rollout_cost"](_f(x0), U, True, X, Jx, Ju, _f(Q), _f(R), _f(P), xs, us, ns["_scr_j"]())
        return X, Jx, Ju, float(J)

    def sqp_direction(self, x0, U, Q, R, P, xs=None, us=None, hessian="exact", lb=None, ub=None):
        """The step of one SQP iteration at U by the Riccati recursion (the compiled ``sqp_step``).

        Without bounds dU = -H^-1 grad J with H of :meth:`qp` (Appendix A), computed
        stage-wise instead of on the condensed N m x N m QP.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The measured state.
        U : array_like, shape (N, m) or (N m,)
            The iterate.
        Q, R, P : ndarray
            Stage weights (n, n), (m, m) and terminal weight (n, n) of (A.1).
        xs, us : ndarray, optional
            The steady-state target; zero when None.
        hessian : {"exact", "gauss-newton"}, optional
            Newton or Gauss-Newton Hessian.
        lb, ub : array_like, shape (N m,), optional
            Input bounds; with finite ones the box QP is solved (an active set on the
            recursion, starting from the bounds U lies on).

        Returns
        -------
        dU : ndarray, shape (N, m) or None
            The step; None when the recursion failed (reported, not raised).
        grad : ndarray, shape (N, m)
            grad J(U).
        used : str or None
            The Hessian used: "exact", or "gauss-newton" when asked for or when a Newton
            Q_uu is not positive definite; None when the recursion failed.

        Raises
        ------
        ControllerError
            When ``hessian`` is unknown.
        """
        U = _f(U).reshape(-1, self.m)
        N, n, m = U.shape[0], self.n, self.m
        xs = np.zeros(n) if xs is None else _f(xs)
        us = np.zeros(m) if us is None else _f(us)
        X, Jx, Ju, _ = self.rollout_jac(x0, U, Q, R, P, xs, us)
        ns = self._ns
        lamS, grad, dU, kf = np.empty((N, n)), np.empty((N, m)), np.empty((N, m)), np.empty((N, m))
        Mz, Kg, dxN = np.empty((N, n + m, n + m)), np.empty((N, m, n)), np.empty(n)
        lb = np.full(N * m, -np.inf) if lb is None else _f(lb).ravel()
        ub = np.full(N * m, np.inf) if ub is None else _f(ub).ravel()
        bounded = bool(np.isfinite(lb).any() or np.isfinite(ub).any())
        fix = np.zeros((N, m), np.int64)
        if bounded:                                 # the initial active set: U on a bound
            Uf = U.ravel()
            fix.ravel()[:] = np.where(Uf <= lb, -1, np.where(Uf >= ub, 1, 0))
        st, _ = ns["sqp_step"](_f(x0), U, X, Jx, Ju, _f(Q), _f(R), _f(P), xs, us, _newton(hessian), 0.0, lb, ub,
                               bounded, fix, np.zeros((N, m)), lamS, grad, Mz, Kg, kf, dU, dxN, np.empty((N, m)),
                               ns["_riccati_scratch"](N), 50)
        what = {2: "exact", 1: "gauss-newton"}.get(int(st))
        return (dU if what else None), grad, what

    def terminal_direction(self, x0, U, Q, R, P, W, r2, xs=None, us=None, hessian="exact", lb=None, ub=None,
                           method="auto", info=None, guess=None):
        """The SQP step at U of the QP with the terminal ellipsoid on the Riccati recursion.

        The step of :meth:`sqp_direction` subject also to (x_N - xs)' W (x_N - xs) <= r2 at the
        linearized x_N (the compiled ``terminal_riccati``: the multiplier mu of the ellipsoid
        by a secular equation per working set on the Riccati factorization, the box QP with
        terminal weight P + mu W only to change the working set; its fallback a bracketed
        regula falsi over such box QPs); mu = 0 when the QP's x_N without the ellipsoid already
        satisfies it.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The measured state.
        U : array_like, shape (N, m) or (N m,)
            The iterate.
        Q, R, P : ndarray
            Stage weights (n, n), (m, m) and terminal weight (n, n) of (A.1).
        W : ndarray, shape (n, n)
            The terminal ellipsoid's matrix (positive definite).
        r2 : float
            Its squared radius.
        xs, us : ndarray, optional
            The steady-state target; zero when None.
        hessian : {"exact", "gauss-newton"}, optional
            Newton or Gauss-Newton Hessian (Gauss-Newton where a Newton Q_uu is not positive
            definite).
        lb, ub : array_like, shape (N m,), optional
            Input bounds.
        method : {"auto", "secular", "regula-falsi"}, optional
            "auto" the compiled step's (the secular path, the regula falsi when it fails),
            "secular" that path alone (``terminal_secular``), "regula-falsi" the fallback alone
            (``terminal_rf``).
        info : dict, optional
            Filled with "status" (the solver's: 1 solved, 0 failed, -1 the box and the ellipsoid
            do not meet, secular path only, 2 the set inactive, ``guess`` only) and
            "factorizations" (Riccati factorizations and sensitivity passes; negative when
            "auto" ran the fallback).
        guess : array_like of int, shape (N, m), optional
            A guessed working set (-1 lower, 1 upper bound held, 0 free; with bounds), tried
            first as the compiled step does with the previous solution's when the set was active
            there (used only where it is the box QP's solution at mu = 0 with t > r2, else the box
            QP at mu = 0 is solved first); not with "regula-falsi".

        Returns
        -------
        dU : ndarray, shape (N, m) or None
            The step; None when the recursion or the multiplier search failed.
        mu : float
            The multiplier of the ellipsoid.
        used : str or None
            The Hessian used ("exact" or "gauss-newton"); None on failure.

        Raises
        ------
        ControllerError
            When ``hessian`` is unknown.
        """
        if method not in ("auto", "secular", "regula-falsi"):
            raise ControllerError(f"method must be 'auto', 'secular' or 'regula-falsi', got {method!r}")
        U = _f(U).reshape(-1, self.m)
        N, n, m = U.shape[0], self.n, self.m
        xs = np.zeros(n) if xs is None else _f(xs)
        us = np.zeros(m) if us is None else _f(us)
        Q, R, P, W, x0 = _f(Q), _f(R), _f(P), _f(W), _f(x0)
        X, Jx, Ju, _ = self.rollout_jac(x0, U, Q, R, P, xs, us)
        ns = self._ns
        lamS, grad, dU, kf = np.empty((N, n)), np.empty((N, m)), np.empty((N, m)), np.empty((N, m))
        Mz, Kg, dxN, gq = np.empty((N, n + m, n + m)), np.empty((N, m, n)), np.empty(n), np.empty((N, m))
        lb = np.full(N * m, -np.inf) if lb is None else _f(lb).ravel()
        ub = np.full(N * m, np.inf) if ub is None else _f(ub).ravel()
        bounded = bool(np.isfinite(lb).any() or np.isfinite(ub).any())
        fix = np.zeros((N, m), np.int64)
        warm = guess is not None and bounded and method != "regula-falsi"
        if warm:
            fix[:] = np.asarray(guess, np.int64).reshape(N, m)
        elif bounded:
            Uf = U.ravel()
            fix.ravel()[:] = np.where(Uf <= lb, -1, np.where(Uf >= ub, 1, 0))
        rw, cv = ns["_riccati_scratch"](N), np.zeros((N, m))
        st, _ = ns["sqp_step"](x0, U, X, Jx, Ju, Q, R, P, xs, us, _newton(hessian), 0.0, lb, ub, bounded, fix, cv,
                               lamS, grad, Mz, Kg, kf, dU, dxN, gq, rw, 0 if warm else 50)
        what = {2: "exact", 1: "gauss-newton"}.get(int(st))
        if what is None:
            return None, 0.0, None
        if not warm and ns["_tval"](X[-1] + dxN, xs, W) <= float(r2):
            return dU, 0.0, what
        args = (x0, X, U, Jx, Ju, Q, R, P, W, xs, us, Mz, st == 2, lb, ub, bounded, fix, cv, Kg, kf, dU, dxN, gq, rw,
                float(r2))
        if method == "auto":
            ok, mu, nev = ns["terminal_riccati"](*args, warm, float(r2))
        elif method == "secular":
            ok, mu, nev = ns["terminal_secular"](*args, 30, warm, float(r2))
        elif method == "regula-falsi":
            ok, mu, nev = ns["terminal_rf"](*args)
        else:
            raise AssertionError(method)
        if info is not None:
            info.update(status=int(ok), factorizations=int(nev))
        if ok == 2:
            return dU, 0.0, what
        return (dU, float(mu), what) if ok == 1 else (None, 0.0, None)


def _f(a):
    return np.ascontiguousarray(a, float)


def _clock():
    """The clock of the compiled step's time split (SC_BUILD): monotonic (time.perf_counter,
    no system call; the standard compiled kernel's phases are monotonic too)."""
    return _perf_counter()


def _step_kind(step):
    if step not in ("riccati", "condensed"):
        raise ControllerError(f"step must be 'riccati' or 'condensed', got {step!r}")
    return step


def _newton(hessian):
    if hessian not in ("exact", "gauss-newton"):
        raise ControllerError(f"hessian must be 'exact' or 'gauss-newton', got {hessian!r}")
    return hessian == "exact"


_CACHE = {}


def prediction_for(model, source="qlpv", backend=None):
    """The ExactPrediction of a model (compiled once per model hash, source and backend)."""
    key = (model.sha256, source, backend)
    p = _CACHE.get(key)
    if p is None:
        p = _CACHE[key] = ExactPrediction(model, source, backend)
    return p


# ----------------------------------------------------------------------------- the controller

class ExactEngine(E.NumpyEngine):
    """The numpy engine with the derivative-consistent prediction.

    ``step="riccati"`` (qLPV map, constant terminal ingredients, no state constraints): a
    whole step is one compiled call (lpvcert.runtime._numba_exact.exact_step: SQP iterations
    with the Riccati recursion, box QPs by an active set on it, the active terminal ellipsoid
    by a secular equation per working set on it, its regula-falsi multiplier search as the
    fallback: ``terminal_fallbacks`` counts those QPs), handed back to the path below when that
    QP cannot be solved there (``handbacks`` counts those steps).  Otherwise
    (``step="condensed"``): SCHED rolls the model out (X^l = f-rollout of U^l, not the frozen
    LTV prediction), BUILD gives the Gauss-Newton QP in the condensed form (the box QP / exact
    terminal set are then solved by the controller as for every qLMPC step), POST takes an
    Armijo step on J and re-rolls out; with no finite bounds, no terminal set and no state
    constraints a whole step is one compiled Gauss-Newton loop (:meth:`ExactPrediction.solve`).

    Parameters
    ----------
    kernel, ws, terminal_at : as for lpvcert.runtime.engine.NumpyEngine
    prediction : ExactPrediction
    unconstrained : bool, no bounds, terminal set or state constraints
    hessian : "exact" | "gauss-newton"
    step : "riccati" | "condensed"
    state_constraints : bool, the controller has state constraints (condensed path)
    """

    name = "exact"

    def __init__(self, kernel, ws, terminal_at, prediction, unconstrained, hessian="exact", step="riccati",
                 state_constraints=False):
        super().__init__(kernel, ws, terminal_at)
        self.prediction = prediction
        self.unconstrained = unconstrained
        self.hessian = hessian
        self.newton = _newton(hessian)
        self.step = _step_kind(step)
        # the one-call step: the qLPV map (its scheduling gives the monitors' rho), no state constraints
        self.riccati = self.step == "riccati" and not state_constraints and prediction.source == "qlpv"
        self.wk = np.zeros(_nx.work_size(ws.N, ws.n, ws.m, ws.nr))
        self.wk[4] = 1.0 if self.newton else 0.0
        self.kkt_tol = 0.0
        self._exact_step = prediction._ns["exact_step"]
        self._snap = np.empty(ws.n_result + E.IV_SIZE + 1)    # the compiled step's snapshot
        self._args = (ws.fbuf, ws.ibuf, ws.offsets_array, self.wk)
        if self.riccati and hasattr(self._exact_step, "compile"):
            # compiled (or loaded from numba's disk cache) now, for the step's argument types,
            # without running it: not inside the first step
            import numba
            self._exact_step.compile(tuple(numba.typeof(a) for a in self._args + (np.zeros(ws.n), self._snap)))
        self._ibuild = int(ws.offsets_array[E.F_sc]) + E.SC_BUILD
        self.handbacks = 0            # steps the compiled step handed back (its QP not solved there)

    @property
    def terminal_fallbacks(self):
        """Terminal-set QPs the secular path left to the regula falsi.

        Counted over the compiled steps since construction
        (lpvcert.runtime._numba_exact.terminal_riccati).
        """
        return int(self.wk[6])

    @property
    def kkt_tol(self):
        """The KKT stopping tolerance of the compiled steps (0: only the runtime's tol)."""
        return float(self.wk[5])

    @kkt_tol.setter
    def kkt_tol(self, value):
        """Set the KKT stopping tolerance (kept in the compiled step's work buffer).

        Parameters
        ----------
        value : float
            The tolerance (0: only the runtime's tol).
        """
        self.wk[5] = float(value)

    def fast(self, x):
        """One step at x: the snapshot array (its last entry the code for the controller).

        The Riccati one-call step when it applies, the compiled unconstrained Gauss-Newton
        loop when there are no bounds, terminal set or state constraints, else the state
        machine from START.  Numerical failures come back as the FAIL code (the controller
        flags the step), never as an exception.

        Parameters
        ----------
        x : ndarray, shape (n,)
            The measured state x_k.

        Returns
        -------
        ndarray
            :meth:`lpvcert.runtime.engine.Workspace.snapshot`, the last entry DONE, NEED_QP,
            NEED_SOC, FAIL, ... for the controller.
        """
        ws = self.ws
        if self.riccati and ws.iv[E.IV_CONST_TERM]:
            return self._riccati_step(x)
        ws.x[:] = x
        if not np.isfinite(x).all():                    # (the controller's emergency input)
            return ws.snapshot(E.FAIL)
        if not (self.unconstrained and ws.iv[E.IV_CONST_TERM]):
            return ws.snapshot(self.run(E.START))
        iv, sc = ws.iv, ws.sc
        t0 = E.thread_time()
        self.start()
        p = self.prediction
        U = ws.U                                        # the candidate (warm start, Remark 3.3)
        if not iv[E.IV_HAVE_PREV]:
            self.frozen_start()
        Xc = p.rollout(x, U)
        ws.Xc[:] = Xc
        if iv[E.IV_HAVE_PREV]:
            sc[E.SC_JC] = pred.cost(ws.x, Xc, ws.Uc, ws.Q, ws.R, ws.P, ws.xs, ws.us)
            iv[E.IV_HAS_JC] = 1
        info = np.empty(5)
        p._ns["gauss_newton"](ws.x.copy(), U, ws.X, ws.Q, ws.R, ws.P, ws.xs.copy(), ws.us.copy(),
                              int(iv[E.IV_L]), float(sc[E.SC_TOL]), info, self.newton, self.kkt_tol)
        iv[E.IV_IT] = iv[E.IV_USED] = int(info[0])
        sc[E.SC_J] = info[1]
        sc[E.SC_DELTA] = info[2]
        u = ws.us + (ws.F @ (ws.X[-1] - ws.xs) if iv[E.IV_HAS_F] else 0.0)
        ws.uN[:] = np.minimum(np.maximum(u, ws.ulo), ws.uhi)
        self._schedule_all()
        sc[E.SC_BUILD] = E.thread_time() - t0
        self.finish()
        return ws.snapshot(E.DONE)

    def _riccati_step(self, x):
        """The whole step in one compiled call (lpvcert.runtime._numba_exact.exact_step); a
        cold start first takes the frozen-scheduling guess (:meth:`frozen_start`).  When an
        unconstrained step would leave the box or the terminal set, the step is run again by
        the condensed-QP iterations (the runtime's box QP and exact terminal-set solve)."""
        ws = self.ws
        t0 = _clock()
        if not ws.iv[E.IV_HAVE_PREV]:                  # cold: the frozen-scheduling guess first
            ws.x[:] = x
            if not np.isfinite(x).all():
                return ws.snapshot(E.FAIL)
            self.start()
            self.frozen_start()
        snap = self._snap
        code = self._exact_step(*self._args, x, snap)
        if code == 0:
            snap[self._ibuild] = ws.sc[E.SC_BUILD] = _clock() - t0
            return snap.copy()
        if code == _nx.NEED_PY:
            self.handbacks += 1
            ws.x[:] = x
            return ws.snapshot(self.run(E.START))
        return ws.snapshot(E.FAIL)

    def frozen_start(self, iterations=50, tol=1e-8):
        """A cold start (k = 0, no previous solution) by qLMPC iterations on frozen scheduling.

        Figure 3.1a with the unconstrained QP (3.7), clipped into the box, from the constant
        guess, as the initial guess of the exact iterations; Newton from U = 0 may find a
        poor stationary point of the nonconvex problem, the frozen fixed point is close to a
        good one.  Writes ws.U; stops early, keeping the last finite iterate, when an
        iterate is not finite.

        Parameters
        ----------
        iterations : int, optional
            Iteration limit.
        tol : float, optional
            Stop when max |X^l - X^{l-1}| <= tol.
        """
        ws = self.ws
        N, n = ws.N, ws.n
        Rhat2 = self._Rhat2()
        X = ws.X.copy()
        for _ in range(iterations):
            self._Xall[0] = ws.x
            self._Xall[1:] = X
            self._Uall[:-1] = ws.U
            self._Uall[-1] = ws.uN
            rho = self.kernel.schedule(self._Xall, self._Uall)
            A, B = self.kernel.AB(rho[:N])
            Phi, Gamma = pred.condense(A, B)
            H, g, c, free = pred.qp_matrices(Phi, Gamma, ws.x, ws.Q, ws.R, ws.P, ws.xs, ws.us, Rhat2)
            Un = np.clip(np.linalg.solve(H, -g), ws.lb, ws.ub)
            if not np.isfinite(Un).all():
                return
            Xn = (free.ravel() + Gamma @ Un).reshape(N, n)
            d = float(np.max(np.abs(Xn - X)))
            X = Xn
            ws.U.ravel()[:] = Un
            if d <= tol:
                break

    def _schedule_all(self):
        ws = self.ws
        self._Xall[0] = ws.x
        self._Xall[1:] = ws.X
        self._Uall[:-1] = ws.U
        self._Uall[-1] = ws.uN
        ws.rho[:] = self.kernel.schedule(self._Xall, self._Uall)

    def schedule(self):
        """SCHED: at iteration 0 the candidate's rollout by the prediction map; then rho_0..rho_N.

        The cold start first takes :meth:`frozen_start`.  Writes ws.X (ws.Xc) and ws.rho.
        """
        ws = self.ws
        t0 = E.thread_time()
        if ws.iv[E.IV_IT] == 0:                         # the candidate's own prediction
            if not ws.iv[E.IV_HAVE_PREV]:
                self.frozen_start()
            ws.X[:] = self.prediction.rollout(ws.x, ws.U)
            ws.Xc[:] = ws.X
        self._schedule_all()
        ws.sc[E.SC_BUILD] += E.thread_time() - t0

    def build(self):
        """BUILD: the Gauss-Newton (or Newton) QP of :meth:`ExactPrediction.qp` at the iterate.

        Writes the Jacobians into ws.A, ws.B, and ws.H, ws.g, ws.free, ws.Gam, ws.GN, SC_C; at
        iteration 0 also the warm-start candidate's cost SC_JC.
        """
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        n = ws.n
        t0 = E.thread_time()
        q = self.prediction.qp(ws.x, ws.U, ws.Q, ws.R, ws.P, ws.xs, ws.us, hessian=self.hessian)
        ws.A[:] = q["Jx"]
        ws.B[:] = q["Ju"]
        ws.H[:] = q["H"]
        ws.g[:] = q["g"]
        ws.free[:] = q["free"]
        ws.Gam[:] = q["Gamma"]
        ws.GN[:] = q["Gamma"][-n:]
        sc[E.SC_C] = q["c"]
        if iv[E.IV_IT] == 0 and iv[E.IV_HAVE_PREV]:
            sc[E.SC_JC] = pred.cost(ws.x, ws.X, ws.Uc, ws.Q, ws.R, ws.P, ws.xs, ws.us)
            iv[E.IV_HAS_JC] = 1
        sc[E.SC_BUILD] += E.thread_time() - t0

    def post(self):
        """POST: a backtracking (Armijo) step on J from U^l towards the QP solution ws.Unew.

        Without an active terminal set the step length is halved until J decreases enough;
        then X^l is the rollout, and delta, u_N = F x_N (clipped), J and the active set are
        updated.

        Returns
        -------
        bool
            False when ws.Unew is not finite (the step falls back), else True.
        """
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        N = ws.N
        Un = ws.Unew
        if not np.isfinite(Un).all():
            return False
        np.clip(Un, ws.lb, ws.ub, out=Un)
        p = self.prediction
        U0 = ws.U.ravel().copy()
        J0 = 0.5 * U0 @ (ws.H @ U0) + ws.g @ U0 + sc[E.SC_C]      # = J(U^l)
        dU = Un - U0
        slope = (ws.H @ U0 + ws.g) @ dU
        t = 1.0
        while True:                                   # Armijo on J (the box is convex: U stays in it)
            Ut = U0 + t * dU
            Xt = p.rollout(ws.x, Ut.reshape(N, ws.m))
            Jt = pred.cost(ws.x, Xt, Ut.reshape(N, ws.m), ws.Q, ws.R, ws.P, ws.xs, ws.us)
            if (iv[E.IV_ACTIVE] or Jt <= J0 + 1e-4 * t * slope or t < 1e-6
                    or -slope <= 1e-10 * (1.0 + abs(J0))):
                break
            t *= 0.5
        sc[E.SC_DELTA] = float(np.max(np.abs(Xt - ws.X)))
        ws.X[:] = Xt
        ws.U.ravel()[:] = Ut
        u = ws.us + (ws.F @ (ws.X[-1] - ws.xs) if iv[E.IV_HAS_F] else 0.0)
        ws.uN[:] = np.minimum(np.maximum(u, ws.ulo), ws.uhi)
        sc[E.SC_J] = Jt
        ws.active_set(Ut, sc[E.SC_ACT_TOL])
        iv[E.IV_IT] += 1
        iv[E.IV_USED] = iv[E.IV_IT]
        return True


PREDICTIONS = ("frozen", "exact")


class ExactController(Controller):
    """qLMPC with exact iterations (Appendix A): a Controller with derivative-consistent prediction.

    The prediction of ``source`` ("qlpv": the model's own discrete qLPV map,
    or "nonlinear": its [nonlinear] equations).  Same options as :class:`Controller`
    (``backend`` selects the compiled point functions: None/"numba" or "numpy"/"python").
    ``hessian``: "exact" (Newton-SQP; the Gauss-Newton Hessian where the exact one is not
    positive definite) or "gauss-newton".  ``kkt_tol``: the unconstrained compiled loop also
    stops when |grad J|_inf <= kkt_tol (None: only the runtime's tol on max |X^l - X^{l-1}|);
    with step="riccati" every step stops at the KKT residual |U - clip(U - grad J)|_inf <= kkt_tol.
    ``step``: "riccati" (one compiled call per step, :class:`ExactEngine`) or "condensed" (the
    N m x N m condensed QP per iteration).
    With a VerifiedCertificate the terminal weight, controller and set are the certificate's
    (only the prediction changes) and the status says which prediction is used.  Steps never
    raise on numbers: a failed step is flagged in its StepResult.

    Parameters
    ----------
    model : lpvcert.model.StateSpaceModel
        The model.
    horizon : int
        The horizon N.
    source : {"qlpv", "nonlinear"}, optional
        The prediction map.
    hessian : {"exact", "gauss-newton"}, optional
        Newton-SQP or Gauss-Newton (A.9).
    kkt_tol : float, optional
        KKT stopping tolerance (None: only the runtime's tol).
    step : {"riccati", "condensed"}, optional
        One compiled Riccati call per step or the condensed QP per iteration.
    backend : {None, "numba", "numpy", "python"}, optional
        The implementation of the point functions.
    **options
        Options of :class:`lpvcert.runtime.Controller` (certificate, iterations, tol,
        weights, bounds, terminal, ...).

    Raises
    ------
    ControllerError
        On bad options (an unknown ``hessian``, ``step`` or backend, a refused
        certificate, ...).
    """

    def __init__(self, model, horizon, *, source="qlpv", hessian="exact", kkt_tol=None, step="riccati", backend=None,
                 **options):
        pbackend = {"numpy": "python", "python": "python", "numba": "numba", None: None}.get(backend, backend)
        _newton(hessian)
        _step_kind(step)
        super().__init__(model, horizon, backend="numpy", **options)
        self.prediction = prediction_for(model, source, pbackend)
        self.source, self.hessian, self.step_kind = source, hessian, step
        self._options.update(backend=backend, hessian=hessian, kkt_tol=kkt_tol, step=step)
        unconstrained = (not np.isfinite(self.lb).any() and not np.isfinite(self.ub).any()
                         and not self.use_terminal_set and not self.constraints)
        self.engine = ExactEngine(self.kernel, self.ws, self._terminal_into, self.prediction, unconstrained, hessian,
                                  step, bool(self.constraints))
        self.engine.kkt_tol = float(kkt_tol or 0.0)
        self._fast = self.engine.fast
        self._kernel_checks_x = True            # ExactEngine.fast returns FAIL for a state not finite
        self.reset()

    def step(self, x, xs=None, us=None):
        """One step at x (:meth:`lpvcert.runtime.Controller.step`), retried cold when it fell back.

        The exact iterations linearize about the warm start's rollout from x.  After a wild
        state (a sensor glitch) the shifted sequence is far from any good solution, its
        linearized QP (with the terminal ellipsoid) can be infeasible, and the fallback applies
        that same shifted sequence again, step after step.  So a warm step that fell back is
        run once more from the cold start (the frozen-scheduling guess); the retry is taken only
        when it is not flagged, otherwise the first result stands and the controller's state
        is as that step left it.

        Parameters
        ----------
        x : array_like, shape (n,)
            The measured state.
        xs, us : array_like, optional
            The target (as :meth:`lpvcert.runtime.Controller.step`).

        Returns
        -------
        StepResult
            The step's result.
        """
        ws = self.ws
        if not ws.iv[E.IV_HAVE_PREV]:
            return super().step(x, xs, us)
        saved = (ws.fbuf.copy(), ws.ibuf.copy(), self.engine.wk.copy())
        r = super().step(x, xs, us)
        if not r.flag:
            return r
        after = (ws.fbuf.copy(), ws.ibuf.copy(), self.engine.wk.copy())
        new_target = self._new_target                 # set by the first attempt's _reference
        ws.fbuf[:], ws.ibuf[:], self.engine.wk[:] = saved
        have_j = int(ws.iv[E.IV_HAVE_J])
        ws.iv[E.IV_HAVE_PREV] = 0                     # the cold start (the cost monitor kept)
        # ... unless the target is new: restoring the saved state undid the first attempt's
        # restart of the monitor, and the retry (same target: no restart) compared its cost
        # with the previous target's
        ws.iv[E.IV_HAVE_J] = 0 if new_target else have_j
        r2 = super().step(x, xs, us)
        if not r2.flag:
            return r2
        ws.fbuf[:], ws.ibuf[:], self.engine.wk[:] = after
        return r

    @classmethod
    def uncertified(cls, model, horizon, **options):
        """Terminal-constraint-free exact qLMPC (Section 3.5.2); always uncertified.

        Parameters
        ----------
        model : lpvcert.model.StateSpaceModel
            The model.
        horizon : int
            The horizon N.
        **options
            Options of :class:`ExactController` (``terminal_constraint`` defaults to False).

        Returns
        -------
        ExactController
            The uncertified controller.

        Raises
        ------
        ControllerError
            On bad options.
        """
        options.setdefault("terminal_constraint", False)
        return cls(model, horizon, **options)

    def with_horizon(self, horizon, **changes):
        """The same exact controller with another horizon or settings, without re-verification.

        It stays certified only for changes its method's guarantee covers (as
        :meth:`lpvcert.runtime.Controller.with_horizon`); the prediction ``source`` is kept.

        Parameters
        ----------
        horizon : int
            The new horizon N.
        **changes
            Constructor options to change.

        Returns
        -------
        ExactController
            A new controller (this one is unchanged).

        Raises
        ------
        ControllerError
            On bad options.
        """
        from .controller import derive_options
        opts, note = derive_options(self.verified, self._options, changes)
        if opts.get("certificate") is None and opts.get("terminal") is None:
            opts["terminal"] = self.terminal
        ctrl = ExactController(self.model, horizon, source=self.source, **opts)
        ctrl.derived_note = note or self.derived_note if opts.get("certificate") is None else None
        return ctrl

    @property
    def status(self):
        """What the controller is (as :attr:`Controller.status`), and which prediction it uses.

        The message names the exact iterations (Newton or Gauss-Newton SQP on the qLPV map or
        the [nonlinear] equations, Appendix A); "prediction" is "exact-qlpv" or
        "exact-nonlinear" and "kernel" "exact-numba" or "exact-python".
        """
        st = dict(super().status)
        what = ("exact qLMPC iterations (" + ("Newton" if self.hessian == "exact" else "Gauss-Newton") + " SQP on the "
                + ("qLPV map A(rho(x,u)) x + B(rho(x,u)) u" if self.source == "qlpv" else "[nonlinear] equations")
                + ", Appendix A)")
        st["message"] = f"{st['message']}; prediction: {what}"
        st["prediction"] = "exact-" + self.source
        st["kernel"] = f"exact-{self.prediction.backend}"
        return st


__all__ = ["ExactPrediction", "ExactController", "ExactEngine", "prediction_for", "point_source"]
