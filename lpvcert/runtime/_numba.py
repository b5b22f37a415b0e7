"""Optional compiled kernel (numba): the model evaluation, the condensed QP and a whole
controller step in one compiled call.

Same mathematics as the numpy path (lpvcert.runtime.kernel, lpvcert.runtime.prediction), by
recursions that cost O(N^2 n^2 m) scalar operations and no large matrix product:

    Gamma row i      = A_i Gamma row i-1,  Gamma[i, i] = B_i                          (3.5)
    M_{N-1} = P,     M_i = Q + A_{i+1}' M_{i+1} A_{i+1}     (cost-to-go of x_{i+1})
    H[i, j] = 2 (M_i B_i)' Gamma[i, j]  (j <= i),  H[i, i] += 2 R                     (3.7)
    lam_{N-1} = P d_{N-1},  lam_i = Q d_i + A_{i+1}' lam_{i+1},  g_i = 2 B_i' lam_i - 2 R u_s

with d_i = (Phi x0)_i - x_s (since Gamma[t, i] = A_t ... A_{i+1} B_i, the sum over t of
Gamma[t, i]' Q_t Gamma[t, j] collapses to B_i' M_i Gamma[i, j]).  In the step kernel Gamma is
not stored: a backward pass gives M_i, lam_i, W_i = B_i' M_i and g; a forward pass keeps two
rows of Gamma (row i = A_i row i-1, contiguous inner loops) and writes H[i, :i+1] = 2 W_i
Gamma[i, :i+1]; the last row is G_N (x_N = free_N + G_N U, for the terminal set).  Costs are
evaluated along rollouts (x_{i+1} = A_i x_i + B_i u_i), which is the QP objective plus its
constant.  The state and input dimensions are compile-time constants of these cores (cached on
disk per (n, m)).  The model's matrix entries and its scheduling map are printed from sympy
(common subexpressions eliminated, sinc through a shared sin) into per-point functions; the
Taylor discretization is written out entry by entry over the structurally nonzero entries of
Ac, Bc.  The kernel is compared with the model layer at construction and not used if they
disagree.

Without a terminal set and state constraints the QP is an LTV LQ problem with an input box:
the step kernel solves it without H (``_tpl_lqbox``): the same primal active-set iteration,
each equality-constrained problem (the working set's inputs held at their bounds) by the
Riccati recursion in O(N (n^3 + n^2 m)), the bound multipliers by the adjoint of the rollout
(exact to rounding: nothing cancels, unlike g + H U of an unstable plant's condensed QP); the
condensed QP below is its fallback and the path of every other case.

The step kernel (:class:`CompiledEngine`) runs the state machine of lpvcert.runtime.engine in
one call: warm start, per iteration schedule, A(rho), B(rho), H, g, the box QP by a primal
active-set method warm-started from the shifted active set (Cholesky of the free block; exact
to rounding), the terminal-set check of its x_N, the exact terminal ellipsoid when it is active
(:func:`_ell_qp`: per working set the multiplier is the root of a scalar secular equation in
n x n algebra, by the Woodbury identity on the Cholesky factor of H_FF; the working sets follow
the solution path in the multiplier; after an active iterate the previous working set is tried
first, one factorization when it is still optimal), the rollout, and the monitors.  It returns
to Python only when that fails (the DAQP multiplier search, then Clarabel), when its box QP
fails or state constraints are present (DAQP), or for parameter-dependent terminal
ingredients.  The phases are timed by the monotonic clock (see the clock section below).
Enable with ``Controller(..., backend="numba")`` or LPVCERT_KERNEL=numba.
"""
from __future__ import annotations

import numpy as np

_IMPORT_ERROR = None
try:  # pragma: no cover - a dependency; the numpy engine runs without it
    import numba
    from numba import njit
except Exception as _exc:  # pragma: no cover - ImportError, or a broken numba/llvmlite install
    numba = None
    _IMPORT_ERROR = f"{type(_exc).__name__}: {_exc}".splitlines()[0]


# Bound multipliers of the box QPs are accepted with the wrong sign up to MULT_TOL (1 + the
# largest term of g_i + sum_j H_ij u_j): the sum cancels, its rounding is ~eps nv max term, so
# 1e-12 is ~100x above it and a bound is released once its multiplier is wrong by more.
MULT_TOL = 1e-12


def numba_available():
    return numba is not None


def numba_import_error():
    """Why numba could not be imported (one line), or None."""
    return _IMPORT_ERROR


if numba is not None:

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

    # ------------------------------------------------------------------ step kernel: cores
    # (generic, cached on disk; the per-model runner below calls them)

    @njit(cache=True)
    def _act_from(act, u, lb, ub, tol):
        for i in range(u.shape[0]):
            if u[i] <= lb[i] + tol:
                act[i] = -1
            elif u[i] >= ub[i] - tol:
                act[i] = 1
            else:
                act[i] = 0

    @njit(cache=True)
    def _terminal_input(uN, F, xN, xs, us, ulo, uhi, has_F):
        """u_N = clip(F (x_N - x_s) + u_s)."""
        m, n = F.shape
        for a in range(m):
            s = us[a]
            if has_F:
                for q in range(n):
                    s += F[a, q] * (xN[q] - xs[q])
            uN[a] = min(max(s, ulo[a]), uhi[a])

    @njit(cache=True)
    def _rollout_cost(A, B, x, U, xs, us, Q, R, P, xc, xn):
        """J = sum_i l(x_i, u_i) + (x_N - x_s)' P (x_N - x_s) along the prediction of U (3.5):
        the value of the QP objective (3.7) plus its constant, by a rollout."""
        N, n, _ = A.shape
        m = B.shape[2]
        for r in range(n):
            xc[r] = x[r]
        J = 0.0
        for i in range(N):
            for r in range(n):
                dr = xc[r] - xs[r]
                s = 0.0
                for q in range(n):
                    s += Q[r, q] * (xc[q] - xs[q])
                J += dr * s
            for a in range(m):
                da = U[i, a] - us[a]
                s = 0.0
                for b in range(m):
                    s += R[a, b] * (U[i, b] - us[b])
                J += da * s
            for r in range(n):
                s = 0.0
                for q in range(n):
                    s += A[i, r, q] * xc[q]
                for a in range(m):
                    s += B[i, r, a] * U[i, a]
                xn[r] = s
            for r in range(n):
                xc[r] = xn[r]
        for r in range(n):
            s = 0.0
            for q in range(n):
                s += P[r, q] * (xc[q] - xs[q])
            J += (xc[r] - xs[r]) * s
        return J

    @njit(cache=True)
    def _core_start(iv, sc, x, xs, us, Up, Xp, uNp, xN1p, U, X, uN, Uc, Xc, uNc, Fc, ulo, uhi, lb, ub, act):
        """Warm start (Remark 3.3): the shifted previous solution with the terminal controller
        appended, or a constant guess at k = 0; the plant/model mismatch."""
        N, m = U.shape
        n = X.shape[1]
        iv[0] = 0                       # IV_IT
        iv[11] = 0                      # IV_USED
        iv[12] = 0                      # IV_ACTIVE
        iv[14] = 0                      # IV_HAS_JC
        iv[15] = 0                      # IV_BAD_U
        iv[10] = 0                      # IV_QP_ITERS
        sc[3] = np.inf                  # SC_DELTA
        sc[12] = 0.0                    # SC_BUILD
        sc[13] = 0.0                    # SC_SOLVE
        sc[17] = 0.0                    # SC_TERM
        sc[18] = 0.0                    # SC_MU
        sc[20] = 0.0                    # SC_MON
        iv[19] = 0                      # IV_TERM_ITERS
        if iv[2]:                       # IV_HAVE_PREV
            mm = 0.0
            for r in range(n):
                mm = max(mm, abs(x[r] - Xp[0, r]))
            sc[7] = mm                  # SC_MISMATCH
            for i in range(N - 1):
                for a in range(m):
                    U[i, a] = Up[i + 1, a]
                for r in range(n):
                    X[i, r] = Xp[i + 1, r]
            for a in range(m):
                U[N - 1, a] = uNp[a]
            for r in range(n):
                X[N - 1, r] = xN1p[r]
            _terminal_input(uN, Fc, xN1p, xs, us, ulo, uhi, iv[6])
        else:
            sc[7] = np.nan
            for a in range(m):
                uN[a] = min(max(us[a], ulo[a]), uhi[a])
            for i in range(N):
                for a in range(m):
                    U[i, a] = uN[a]
                for r in range(n):
                    X[i, r] = x[r]
        for i in range(N):
            for a in range(m):
                Uc[i, a] = U[i, a]
            for r in range(n):
                Xc[i, r] = X[i, r]
        for a in range(m):
            uNc[a] = uN[a]
        _act_from(act, U.reshape(N * m), lb, ub, sc[15])

    @njit(cache=True)
    def _chol_sub(H, idx, nf, Uf):
        """Upper Cholesky factor (U'U = H[idx, idx], nf x nf) into Uf; False if H[idx, idx] is
        not positive definite.  Right-looking, in panels of 4 rows: the trailing update is a
        rank-4 update whose inner loop is contiguous (vectorized, no reassociation)."""
        for a in range(nf):
            ia = idx[a]
            for b in range(a, nf):
                Uf[a, b] = H[ia, idx[b]]
        k = 0
        while k < nf:
            kb = min(4, nf - k)
            k2 = k + kb
            for t in range(k, k2):                   # the panel, unblocked
                d = Uf[t, t]
                if not (d > 0.0):
                    return False
                d = np.sqrt(d)
                Uf[t, t] = d
                inv = 1.0 / d
                for j in range(t + 1, nf):
                    Uf[t, j] *= inv
                for j in range(t + 1, k2):
                    utj = Uf[t, j]
                    for c in range(j, nf):
                        Uf[j, c] -= utj * Uf[t, c]
            if kb == 4:                              # trailing rank-4 update
                for j in range(k2, nf):
                    a0, a1, a2, a3 = Uf[k, j], Uf[k + 1, j], Uf[k + 2, j], Uf[k + 3, j]
                    for c in range(j, nf):
                        Uf[j, c] -= (a0 * Uf[k, c] + a1 * Uf[k + 1, c]) + (a2 * Uf[k + 2, c] + a3 * Uf[k + 3, c])
            else:
                for t in range(k, k2):
                    for j in range(k2, nf):
                        utj = Uf[t, j]
                        for c in range(j, nf):
                            Uf[j, c] -= utj * Uf[t, c]
            k = k2
        return True

    @njit(cache=True)
    def _chol_solve(Uf, nf, z):
        """z <- (U'U)^-1 z."""
        for k in range(nf):
            y = z[k] / Uf[k, k]
            z[k] = y
            if y != 0.0:
                for c in range(k + 1, nf):
                    z[c] -= Uf[k, c] * y
        for a in range(nf - 1, -1, -1):
            s = z[a]
            for c in range(a + 1, nf):
                s -= Uf[a, c] * z[c]
            z[a] = s / Uf[a, a]

    @njit(cache=True)
    def _ratio_step(nf, idx, z, u, lb, ub, act):
        """The primal step u -> z of the free variables idx[:nf] of an active-set iteration: the
        first bound it crosses (ratio test) is added to the working set ``act`` and u stops there
        (True), else u = z (clipped to rounding; False)."""
        alpha = 1.0
        block = -1
        side = 0
        for a in range(nf):
            i = idx[a]
            p = z[a] - u[i]
            if p > 0.0 and z[a] > ub[i] + 1e-12 * (1.0 + abs(ub[i])):
                t = (ub[i] - u[i]) / p
                if t < alpha:
                    alpha, block, side = t, i, 1
            elif p < 0.0 and z[a] < lb[i] - 1e-12 * (1.0 + abs(lb[i])):
                t = (lb[i] - u[i]) / p
                if t < alpha:
                    alpha, block, side = t, i, -1
        if block >= 0:
            alpha = max(alpha, 0.0)
            for a in range(nf):
                i = idx[a]
                u[i] = min(max(u[i] + alpha * (z[a] - u[i]), lb[i]), ub[i])
            act[block] = side
            u[block] = ub[block] if side > 0 else lb[block]
            return True
        for a in range(nf):
            i = idx[a]
            u[i] = min(max(z[a], lb[i]), ub[i])
        return False

    @njit(cache=True)
    def _box_qp(H, g, lb, ub, u, act, maxit, Uf, z, idx, jdx):
        """min 1/2 u'Hu + g'u s.t. lb <= u <= ub by a primal active-set method from the start u
        with the working set act (-1 lower, 0 free, +1 upper bound): the warm start.  Each
        iteration solves the equality-constrained problem on the free variables (Cholesky of
        H_FF), then either steps to the first bound the step crosses (adding it) or, at a
        feasible minimizer, releases the bound with the most negative multiplier (for a
        strictly convex QP the released bound is not crossed again: finite termination
        without degeneracy; the iteration limit guards the rest).  Returns (status,
        iterations): 0 optimal, 1 H_FF not positive definite, 2 iteration limit."""
        nv = g.shape[0]
        for i in range(nv):
            if act[i] < 0:
                u[i] = lb[i]
            elif act[i] > 0:
                u[i] = ub[i]
            else:
                u[i] = min(max(u[i], lb[i]), ub[i])
        for it in range(maxit):
            nf = 0
            na = 0
            for i in range(nv):
                if act[i] == 0:
                    idx[nf] = i
                    nf += 1
                else:
                    jdx[na] = i
                    na += 1
            for a in range(nf):
                i = idx[a]
                s = g[i]
                for b in range(na):
                    j = jdx[b]
                    s += H[i, j] * u[j]
                z[a] = -s
            if nf > 0:
                if not _chol_sub(H, idx, nf, Uf):
                    return 1, it + 1
                _chol_solve(Uf, nf, z)
            # ratio test: the first bound the step u -> z crosses
            if _ratio_step(nf, idx, z, u, lb, ub, act):     # blocked: one more bound active
                continue
            # multipliers of the working set: grad_i >= 0 at a lower, <= 0 at an upper bound.
            # The tolerance is relative to the terms of grad_i itself (g_i + sum_j H_ij u_j
            # cancels: rounding ~ eps nv max term), never to max |g| over the horizon (an
            # unstable free response makes far rows huge: a tolerance from them kept a bound
            # with multiplier -14 held when max |g| was 2e11)
            worst = 0.0
            rel = -1
            for b in range(na):
                i = jdx[b]
                s = g[i]
                sc = abs(g[i])
                for j in range(nv):
                    t = H[i, j] * u[j]
                    s += t
                    sc = max(sc, abs(t))
                viol = -s if act[i] < 0 else s
                if viol > MULT_TOL * (1.0 + sc) and viol > worst:
                    worst, rel = viol, i
            if rel < 0:
                return 0, it + 1
            act[rel] = 0
        return 2, maxit

    @njit(cache=True)
    def _terminal_value(free, GN, u, xs, W, d):
        """(x_N - x_s)' W (x_N - x_s) with x_N = free_N + G_N u."""
        n, nv = GN.shape
        N = free.shape[0]
        for r in range(n):
            s = free[N - 1, r] - xs[r]
            for j in range(nv):
                s += GN[r, j] * u[j]
            d[r] = s
        t = 0.0
        for r in range(n):
            for q in range(n):
                t += d[r] * W[r, q] * d[q]
        return t

    @njit(cache=True)
    def _in_box(v, box, tol):
        for j in range(v.shape[0]):
            if not (v[j] >= box[j, 0] - tol and v[j] <= box[j, 1] + tol):
                return False
        return True

    @njit(cache=True)
    def _core_tail(AN, BN, xN, uN, xN1):
        n = xN.shape[0]
        m = uN.shape[0]
        for r in range(n):
            s = 0.0
            for q in range(n):
                s += AN[r, q] * xN[q]
            for a in range(m):
                s += BN[r, a] * uN[a]
            xN1[r] = s

    @njit(cache=True)
    def _core_finish(iv, sc, x, xs, us, U, X, uN, u, W, xN1, rho, rhof, rhoN, rhoN1, pbox, Q, R,
                     Up, Xp, uNp, xN1p, rN1p, ulo, uhi, d):
        """Monitors and the solution kept for the next step (as lpvcert.runtime.engine.finish)."""
        N, m = U.shape
        n = X.shape[1]
        ok = True
        for a in range(m):
            u[a] = min(max(U[0, a], ulo[a]), uhi[a])
            ok = ok and np.isfinite(u[a])
        if not ok:                                   # cannot happen; never return NaN anyway
            for a in range(m):
                u[a] = min(max(us[a], ulo[a]), uhi[a])
            iv[15] = 1                               # IV_BAD_U
        if iv[5]:                                    # IV_HAS_W
            t = 0.0
            for r in range(n):
                d[r] = X[N - 1, r] - xs[r]
            for r in range(n):
                for q in range(n):
                    t += d[r] * W[r, q] * d[q]
            sc[4] = t                                # SC_TVAL
        else:
            sc[4] = np.nan
        # the whole predicted scheduling (as lpvcert.runtime.engine.rho_box): k = 0..N-1 rho[k]
        # (the last QP's) and rhof[k] (the final prediction's), k = N rho[N] and rho_N, k = N+1
        cnt = 0
        first = -1
        for k in range(N + 2):
            if k < N:
                inside = _in_box(rho[k], pbox, 1e-9) and _in_box(rhof[k], pbox, 1e-9)
            elif k == N:
                inside = _in_box(rho[N], pbox, 1e-9) and _in_box(rhoN, pbox, 1e-9)
            else:
                inside = _in_box(rhoN1, pbox, 1e-9)
            if not inside:
                cnt += 1
                if first < 0:
                    first = k
        for j in range(rhoN.shape[0]):
            rhof[N, j] = rhoN[j]
        iv[20] = cnt                                 # IV_RHO_OUT
        iv[21] = first                               # IV_RHO_FIRST
        iv[13] = 1 if cnt == 0 else 0                # IV_IN_P
        stage = 0.0
        for r in range(n):
            for q in range(n):
                stage += (x[r] - xs[r]) * Q[r, q] * (x[q] - xs[q])
        for a in range(m):
            for b in range(m):
                stage += (u[a] - us[a]) * R[a, b] * (u[b] - us[b])
        sc[5] = stage                                # SC_STAGE
        J = sc[1]
        if iv[3]:                                    # IV_HAVE_J
            margin = sc[8] - sc[9] - J
            sc[6] = margin
            iv[18] = 1 if margin >= -sc[11] * max(1.0, sc[8]) else 0
        else:
            sc[6] = np.nan
            iv[18] = -1
        for i in range(N):
            for a in range(m):
                Up[i, a] = U[i, a]
            for r in range(n):
                Xp[i, r] = X[i, r]
        for a in range(m):
            uNp[a] = uN[a]
        for r in range(n):
            xN1p[r] = xN1[r]
        for j in range(rhoN1.shape[0]):
            rN1p[j] = rhoN1[j]
        sc[8] = J                                    # SC_JP
        sc[9] = stage                                # SC_STAGEP
        iv[2] = 1                                    # IV_HAVE_PREV
        iv[3] = 1                                    # IV_HAVE_J

    @njit(cache=True)
    def _terminal_slope(GN, W, cN, xs, u, act, Uf, idx, z, v, d):
        """t(u) = d' W d with d = x_N - x_s = c + G u, and its derivative along the multiplier
        path, dt/dmu = -4 v_F' (H_mu)_FF^-1 v_F with v = G'W d (the box QP's free set F and the
        upper Cholesky factor Uf of (H_mu)_FF, left by _box_qp).  d: 2 n scratch entries."""
        n, nv = GN.shape
        for r in range(n):
            s = cN[r] - xs[r]
            for j in range(nv):
                s += GN[r, j] * u[j]
            d[r] = s
        t = 0.0
        for r in range(n):
            s = 0.0
            for q in range(n):
                s += W[r, q] * d[q]
            d[n + r] = s
            t += d[r] * s
        nf = 0
        for j in range(nv):
            s = 0.0
            for r in range(n):
                s += GN[r, j] * d[n + r]
            v[j] = s
            if act[j] == 0:
                idx[nf] = j
                nf += 1
        q = 0.0
        for k in range(nf):                          # y = Uf^-T v_F, q = ||y||^2
            s = v[idx[k]]
            for c in range(k):
                s -= Uf[c, k] * z[c]
            z[k] = s / Uf[k, k]
            q += z[k] * z[k]
        return t, -4.0 * q

    @njit(cache=True)
    def _soc_qp(H, g, GN, W, cN, xs, r2, lb, ub, u, act, maxit, Uf, z, idx, jdx, Hm, K, gm, kc, ub_, v, dn):
        """The QP with the terminal ellipsoid, min 1/2 u'Hu + g'u s.t. lb <= u <= ub and
        t(u) = (c + G u)' W (c + G u) <= r2 (c = x_N free - x_s, G = G_N), without a conic solver:
        the constraint is one convex quadratic, so the optimum is the box-QP minimizer of the
        Lagrangian 1/2 u'(H + 2 mu K)u + (g + 2 mu kc)'u (K = G'WG, kc = G'W c) at the multiplier
        mu >= 0 with t(u(mu)) = r2 (complementarity; t(u(mu)) is non-increasing in mu).  mu by a
        safeguarded Newton iteration on the secular function 1/sqrt(t(mu)) - 1/sqrt(r2) (nearly
        linear, as in trust-region methods) inside a bracket [lo, hi], every box QP warm-started
        from the previous one (u, act).  On entry u, act, Uf hold the box-QP solution at mu = 0
        (t > r2).  Returns (ok, mu, box-QP iterations); u is the solution, strictly feasible
        (t <= r2) at the upper end of the bracket."""
        n, nv = GN.shape
        for r in range(n):
            s = 0.0
            for q in range(n):
                s += W[r, q] * (cN[q] - xs[q])
            dn[r] = s                                     # W c
        for j in range(nv):
            s = 0.0
            for r in range(n):
                s += GN[r, j] * dn[r]
            kc[j] = s
        for j in range(nv):                               # K = G'WG (dn: W G[:, j])
            for r in range(n):
                s = 0.0
                for q in range(n):
                    s += W[r, q] * GN[q, j]
                dn[r] = s
            for i in range(j, nv):
                s = 0.0
                for r in range(n):
                    s += GN[r, i] * dn[r]
                K[i, j] = s
                K[j, i] = s
        hmax = 0.0
        kmax = 0.0
        for i in range(nv):
            hmax = max(hmax, abs(H[i, i]))
            kmax = max(kmax, abs(K[i, i]))
        if not (kmax > 0.0 and np.isfinite(kmax) and np.isfinite(hmax)):
            return False, 0.0, 0
        mu0 = 1e-6 * max(hmax, 1e-300) / kmax
        rr = np.sqrt(r2)
        t, dt = _terminal_slope(GN, W, cN, xs, u, act, Uf, idx, z, v, dn)
        mu = 0.0
        lo = 0.0
        hi = np.inf
        have = False
        its = 0
        for k in range(100):
            cand = np.nan
            if dt < 0.0 and t > 0.0:
                st = np.sqrt(t)
                cand = mu - (1.0 / st - 1.0 / rr) / (-0.5 * dt / (t * st))
            if have:
                if not (cand > lo and cand < hi):
                    cand = 0.5 * (lo + hi)
            elif not (cand > lo and np.isfinite(cand)):
                cand = max(4.0 * lo, mu0)
            mu = cand
            for i in range(nv):
                for j in range(nv):
                    Hm[i, j] = H[i, j] + 2.0 * mu * K[i, j]
                gm[i] = g[i] + 2.0 * mu * kc[i]
            status, it = _box_qp(Hm, gm, lb, ub, u, act, maxit, Uf, z, idx, jdx)
            its += it
            if status != 0:
                return False, mu, its
            t, dt = _terminal_slope(GN, W, cN, xs, u, act, Uf, idx, z, v, dn)
            if t <= r2:
                hi = mu
                have = True
                for i in range(nv):
                    ub_[i] = u[i]
                if t >= r2 * (1.0 - 1e-10):         # (the rounding floor of t is ~1e-11)
                    break
            else:
                lo = mu
            if have and hi - lo <= 1e-13 * hi:
                break
            if not have and mu > 1e30 * mu0:
                return False, mu, its                    # no point of the box in the set
        if not have:
            return False, mu, its
        for i in range(nv):
            u[i] = ub_[i]
        return True, hi, its

    # ------------------------------------------------------------------ the exact terminal ellipsoid
    # min 1/2 u'Hu + g'u  s.t.  lb <= u <= ub,  ||ct + Gt u||^2 <= r2     (Gt = L'G_N, ct = L'c,
    # W = L L': the terminal set x_N' W x_N <= 1 of (3.10) with x_N = free_N + G_N u, (3.5)).
    # On a working set (u_A at their bounds, F free) the Lagrangian's minimizer at the
    # multiplier mu is, by the Woodbury identity with the Cholesky factor of H_FF alone (never
    # of the ill-conditioned H + 2 mu G'WG):
    #     u_F(mu) = y0 - 2 mu Yt' e(mu),   e(mu) = (I + 2 mu T)^-1 e0,   t(mu) = ||e(mu)||^2,
    # y0 = -H_FF^-1 (g_F + H_FA u_A), Yt' = H_FF^-1 Gt_F', T = Gt_F H_FF^-1 Gt_F' (n x n), e0 =
    # ct + Gt_A u_A + Gt_F y0.  So on one working set the multiplier is the root of a scalar
    # secular equation in n x n algebra; the working set itself comes from box-QP iterations at
    # a fixed mu (the same formulas), the multiplier bracketed by the true t of those solves.

    @njit(cache=True)
    def _chol_small(A, n):
        """In-place lower Cholesky factor of the n x n block of A; False if not PD."""
        for j in range(n):
            s = A[j, j]
            for k in range(j):
                s -= A[j, k] * A[j, k]
            if not (s > 0.0):
                return False
            d = np.sqrt(s)
            A[j, j] = d
            for i in range(j + 1, n):
                s = A[i, j]
                for k in range(j):
                    s -= A[i, k] * A[j, k]
                A[i, j] = s / d
        return True

    @njit(cache=True)
    def _eig_sym(T, V, lam):
        """T = V diag(lam) V' by cyclic Jacobi rotations (T: a small symmetric n x n matrix,
        overwritten); the eigenvalues lam clamped at 0 (T is PSD, rounding may not be)."""
        n = T.shape[0]
        for i in range(n):
            for j in range(n):
                V[i, j] = 1.0 if i == j else 0.0
        for sweep in range(50):
            off = 0.0
            dia = 0.0
            for i in range(n):
                dia += T[i, i] * T[i, i]
                for j in range(i + 1, n):
                    off += T[i, j] * T[i, j]
            if off <= 1e-32 * dia or off == 0.0:
                break
            for p in range(n):
                for q in range(p + 1, n):
                    apq = T[p, q]
                    if apq == 0.0:
                        continue
                    theta = (T[q, q] - T[p, p]) / (2.0 * apq)
                    tt = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                    cc = 1.0 / np.sqrt(tt * tt + 1.0)
                    ss = tt * cc
                    for k in range(n):                   # T <- J' T J, V <- V J
                        akp = T[k, p]
                        akq = T[k, q]
                        T[k, p] = cc * akp - ss * akq
                        T[k, q] = ss * akp + cc * akq
                    for k in range(n):
                        apk = T[p, k]
                        aqk = T[q, k]
                        T[p, k] = cc * apk - ss * aqk
                        T[q, k] = ss * apk + cc * aqk
                    for k in range(n):
                        vkp = V[k, p]
                        vkq = V[k, q]
                        V[k, p] = cc * vkp - ss * vkq
                        V[k, q] = ss * vkp + cc * vkq
        for i in range(n):
            lam[i] = max(T[i, i], 0.0)

    @njit(cache=True)
    def _secular(lam, f, r2):
        """The multiplier of one working set: the root mu >= 0 of t(mu) = sum_i f_i^2 /
        (1 + 2 mu lam_i)^2 = r2 (0 if t(0) <= r2), by Newton on phi(mu) = 1/sqrt(t(mu)) -
        1/sqrt(r2): phi is concave and increasing (as in trust-region methods), so Newton from
        mu = 0 climbs monotonically to the root in a few steps (phi is nearly linear).
        Returns -1.0 when the working set cannot reach the set (t stays above r2)."""
        n = f.shape[0]
        rr = 1.0 / np.sqrt(r2)
        tinf = 0.0
        for i in range(n):
            if not (lam[i] > 0.0):
                tinf += f[i] * f[i]
        if tinf >= r2:
            return -1.0
        mu = 0.0
        for k in range(100):
            t = 0.0
            dt = 0.0
            for i in range(n):
                d = 1.0 / (1.0 + 2.0 * mu * lam[i])
                q = f[i] * f[i] * d * d
                t += q
                dt -= 4.0 * lam[i] * q * d
            if t <= r2:
                return mu
            if not (dt < 0.0):
                return -1.0
            st = np.sqrt(t)
            step = (1.0 / st - rr) / (0.5 * dt / (t * st))
            if not (step > 1e-15 * mu) or not np.isfinite(step):
                return mu                            # at the rounding floor of the root
            mu += step
        return mu

    @njit(cache=True)
    def _e_at(mu, V, lam, f, e):
        """e(mu) = (I + 2 mu T)^-1 e0 = V diag(1 / (1 + 2 mu lam)) f (f = V'e0); returns ||e||^2."""
        n = f.shape[0]
        for i in range(n):
            s = 0.0
            for k in range(n):
                s += V[i, k] * f[k] / (1.0 + 2.0 * mu * lam[k])
            e[i] = s
        t = 0.0
        for i in range(n):
            t += e[i] * e[i]
        return t

    @njit(cache=True)
    def _spectral(T, e0, Am, V, lam, f):
        """V, lam of T (copied into Am first) and f = V'e0."""
        n = e0.shape[0]
        for i in range(n):
            for j in range(n):
                Am[i, j] = T[i, j]
        _eig_sym(Am, V, lam)
        for k in range(n):
            s = 0.0
            for i in range(n):
                s += V[i, k] * e0[i]
            f[k] = s

    @njit(cache=True)
    def _piece(H, g, Gt, ct, u, act, refactor, Uf, idx, jdx, y0, Yt, T, e0):
        """The working-set data of the secular equation (see above) for act, u_A at their bounds;
        refactor False reuses Uf (the upper factor of H_FF of this act).  Returns nf (the free
        variables in idx[:nf], the fixed in jdx), or -1 when H_FF is not positive definite."""
        nv = g.shape[0]
        n = ct.shape[0]
        nf = 0
        na = 0
        for i in range(nv):
            if act[i] == 0:
                idx[nf] = i
                nf += 1
            else:
                jdx[na] = i
                na += 1
        if nf > 0 and refactor:
            if not _chol_sub(H, idx, nf, Uf):
                return -1
        for a in range(nf):
            i = idx[a]
            s = g[i]
            for b in range(na):
                j = jdx[b]
                s += H[i, j] * u[j]
            y0[a] = -s
        for p in range(n):
            s = ct[p]
            for b in range(na):
                j = jdx[b]
                s += Gt[p, j] * u[j]
            e0[p] = s
            for a in range(nf):
                Yt[p, a] = Gt[p, idx[a]]
        if nf > 0:
            _chol_solve(Uf, nf, y0)
            for p in range(n):
                _chol_solve(Uf, nf, Yt[p])
        for p in range(n):
            s = e0[p]
            for a in range(nf):
                s += Gt[p, idx[a]] * y0[a]
            e0[p] = s
            for q in range(p + 1):
                s = 0.0
                for a in range(nf):
                    s += Gt[p, idx[a]] * Yt[q, a]
                T[p, q] = s
                T[q, p] = s
        return nf

    @njit(cache=True)
    def _piece_point(mu, nf, idx, y0, Yt, e, z):
        """z[:nf] = u_F(mu) = y0 - 2 mu Yt' e (e = e(mu))."""
        n = e.shape[0]
        for a in range(nf):
            s = y0[a]
            for p in range(n):
                s -= 2.0 * mu * Yt[p, a] * e[p]
            z[a] = s

    @njit(cache=True)
    def _worst_bound(H, g, Gt, ct, mu, u, act, nf, jdx, ev, tol):
        """The fixed variable whose bound multiplier has the wrong sign at (u, mu) (the
        Lagrangian's gradient H u + g + 2 mu Gt'(ct + Gt u) must be >= 0 at a lower and <= 0
        at an upper bound), or -1; tol is relative to the gradient's terms."""
        nv = g.shape[0]
        n = ct.shape[0]
        for p in range(n):
            s = ct[p]
            for j in range(nv):
                s += Gt[p, j] * u[j]
            ev[p] = s
        worst = 0.0
        rel = -1
        for b in range(nv - nf):
            i = jdx[b]
            s = g[i]
            sc = abs(g[i])
            for j in range(nv):
                s += H[i, j] * u[j]
                sc = max(sc, abs(H[i, j] * u[j]))
            s2 = 0.0
            for p in range(n):
                s2 += Gt[p, i] * ev[p]
            s += 2.0 * mu * s2
            sc = max(sc, abs(2.0 * mu * s2))
            viol = -s if act[i] < 0 else s
            if viol > tol * (1.0 + sc) and viol > worst:
                worst, rel = viol, i
        return rel

    @njit(cache=True)
    def _inside(z, nf, idx, lb, ub):
        for a in range(nf):
            i = idx[a]
            if z[a] > ub[i] + 1e-12 * (1.0 + abs(ub[i])) or z[a] < lb[i] - 1e-12 * (1.0 + abs(lb[i])):
                return False
        return True

    @njit(cache=True)
    def _box_qp_mu(H, g, Gt, ct, mu, lb, ub, u, act, maxit, Uf, z, idx, jdx, y0, Yt, T, e0, e, ev, Am, V, lam, f,
                   fresh):
        """The box QP of the Lagrangian at a fixed multiplier mu (min 1/2 u'(H + 2 mu G'WG)u +
        (g + 2 mu G'Wc)'u over the box), the primal active-set method of _box_qp with the
        equality-constrained steps by the Woodbury form (Cholesky of H_FF only); ``fresh``: the
        working-set data of the incoming act are already computed (u_A at its bounds).  On return
        (status 0) y0, Yt, T, e0, Uf and V, lam, f hold the working-set data of the final act.  Returns
        (status, nf, iterations): 0 optimal, 1 not positive definite, 2 iteration limit."""
        nv = g.shape[0]
        for i in range(nv):
            if act[i] < 0:
                u[i] = lb[i]
            elif act[i] > 0:
                u[i] = ub[i]
            else:
                u[i] = min(max(u[i], lb[i]), ub[i])
        nf = 0
        for a in range(nv):
            if act[a] == 0:
                nf += 1
        for it in range(maxit):
            if it > 0 or not fresh:
                nf = _piece(H, g, Gt, ct, u, act, True, Uf, idx, jdx, y0, Yt, T, e0)
                if nf < 0:
                    return 1, 0, it + 1
                _spectral(T, e0, Am, V, lam, f)
            _e_at(mu, V, lam, f, e)
            _piece_point(mu, nf, idx, y0, Yt, e, z)
            if _ratio_step(nf, idx, z, u, lb, ub, act):     # blocked: one more bound active
                continue
            rel = _worst_bound(H, g, Gt, ct, mu, u, act, nf, jdx, ev, MULT_TOL)
            if rel < 0:
                return 0, nf, it + 1
            act[rel] = 0
        return 2, 0, maxit

    @njit(cache=True)
    def _ell_qp(H, g, GN, W, cN, xs, r2, lb, ub, u, act, maxit, Uf, z, idx, jdx, at_zero):
        """The QP with the exact terminal ellipsoid (see above), in the compiled kernel.

        ``at_zero`` True: u, act, Uf are the box-QP solution at mu = 0 and it violates the set
        (t > r2); False: act is only a warm start (the previous solution's working set, with the
        set active there), tried first by one secular solve, and the box QP at mu = 0 is solved
        here when that guess is not optimal.  Then, with the bracket [lo, hi] of the multiplier
        (t > r2 at lo, t <= r2 at hi, from true box-QP solves): the secular root of the current
        working set; if its point is feasible for the box and the bound multipliers have the
        right sign it is the optimum (KKT of the convex QP, unique); otherwise the box QP at
        that multiplier (bisection when the root leaves the bracket) gives the next working set.

        Parameters
        ----------
        H, g : the condensed QP (3.7), 1/2 u'Hu + g'u.
        GN, W, cN, xs : x_N - x_s = cN - xs + GN u; the set (x_N - x_s)' W (x_N - x_s) <= r2.
        r2 : the squared radius solved to ((1 - soc_margin)^2).
        lb, ub : the box.
        u, act : in: the start (see at_zero); out: the solution and its working set.
        maxit : iteration limit of each box QP.
        Uf, z, idx, jdx : scratch of the box-QP solver (nv x nv, nv, nv, nv).
        at_zero : see above.

        Returns
        -------
        (status, mu, iterations): status 1 solved with the set active (t(u) = r2 to rounding),
        0 solved with the set inactive (mu = 0: only when at_zero is False), -1 failed (u, act
        unusable: the caller falls back); iterations counts factorizations of H_FF.
        """
        nv = g.shape[0]
        n = cN.shape[0]
        L = np.empty((n, n))
        for i in range(n):
            for j in range(n):
                L[i, j] = W[i, j]
        if not _chol_small(L, n):
            return -1, 0.0, 0
        Gt = np.zeros((n, nv))                       # Gt = L'G_N, ct = L'(cN - xs)
        ct = np.zeros(n)
        for p in range(n):
            s = 0.0
            for r in range(p, n):
                s += L[r, p] * (cN[r] - xs[r])
            ct[p] = s
            for r in range(p, n):
                lrp = L[r, p]
                for j in range(nv):
                    Gt[p, j] += lrp * GN[r, j]
        y0 = np.empty(nv)
        Yt = np.empty((n, max(nv, 1)))
        T = np.empty((n, n))
        Am = np.empty((n, n))
        e0 = np.empty(n)
        e = np.empty(n)
        V = np.empty((n, n))
        lam = np.empty(n)
        f = np.empty(n)
        ev = np.empty(n)
        Za = np.empty((nv, n))
        ga0 = np.empty(nv)
        its = 0
        if not at_zero:                              # the warm working set: optimal as it is?
            for i in range(nv):
                if act[i] < 0:
                    u[i] = lb[i]
                elif act[i] > 0:
                    u[i] = ub[i]
            nf = _piece(H, g, Gt, ct, u, act, True, Uf, idx, jdx, y0, Yt, T, e0)
            its += 1
            fresh = nf >= 0
            if fresh:
                _spectral(T, e0, Am, V, lam, f)
                _path_data(H, g, Gt, u, nf, idx, jdx, y0, Yt, Za, ga0)
                mu = _secular(lam, f, r2)
                if mu >= 0.0 and _on_path(mu, nf, idx, jdx, act, y0, Yt, V, lam, f, e, z, Za, ga0, lb, ub) < 0:
                    _set_point(u, z, nf, idx, lb, ub)
                    return (1 if mu > 0.0 else 0), mu, its
            status, nf, k = _box_qp_mu(H, g, Gt, ct, 0.0, lb, ub, u, act, maxit, Uf, z, idx, jdx,
                                       y0, Yt, T, e0, e, ev, Am, V, lam, f, fresh)
            its += k
            if status != 0:
                return -1, 0.0, its
            t = 0.0
            for p in range(n):
                t += e0[p] * e0[p]
            if t <= r2:
                return 0, 0.0, its
        else:
            nf = _piece(H, g, Gt, ct, u, act, False, Uf, idx, jdx, y0, Yt, T, e0)
            if nf < 0:
                return -1, 0.0, its
            _spectral(T, e0, Am, V, lam, f)
        hmax = 0.0
        tmax = 0.0
        for i in range(nv):
            hmax = max(hmax, abs(H[i, i]))
        for p in range(n):
            for j in range(nv):
                tmax = max(tmax, Gt[p, j] * Gt[p, j])
        mu0 = 1e-6 * max(hmax, 1e-300) / max(tmax, 1e-300)
        if not (mu0 > 0.0 and mu0 < np.inf):         # H or G_N not finite (a hostile state): no
            return -1, 0.0, its                      # path to follow (and no end to the doubling)
        # the solution path u(mu) of the box QP of the Lagrangian, one working set (piece) at a
        # time: valid on [mua, breakpoint], t(u(mu)) non-increasing; stop at t = r2
        mua = 0.0
        for k in range(4 * nv + 20):
            _path_data(H, g, Gt, u, nf, idx, jdx, y0, Yt, Za, ga0)
            mr = _secular(lam, f, r2)
            if mr >= mua and _on_path(mr, nf, idx, jdx, act, y0, Yt, V, lam, f, e, z, Za, ga0, lb, ub) < 0:
                _set_point(u, z, nf, idx, lb, ub)
                return 1, mr, its
            hiv = mr if mr > mua else np.inf         # the piece leaves the path before its root
            if hiv == np.inf:
                hiv = max(2.0 * mua, mu0)            # > 0 and finite
                for _ in range(1100):                # 8^1100 > 1e300 / 5e-324: bounded by construction
                    if _on_path(hiv, nf, idx, jdx, act, y0, Yt, V, lam, f, e, z, Za, ga0, lb, ub) >= 0:
                        break
                    hiv *= 8.0
                    if not (hiv <= 1e300):
                        return -1, mua, its          # this piece never reaches the set: none does
            lov = mua
            for b in range(200):                     # the breakpoint, bracketed to 1e-10
                if hiv - lov <= 1e-10 * hiv:
                    break
                mid = np.sqrt(lov * hiv) if lov > 0.0 and hiv > 16.0 * lov else 0.5 * (lov + hiv)
                if _on_path(mid, nf, idx, jdx, act, y0, Yt, V, lam, f, e, z, Za, ga0, lb, ub) < 0:
                    lov = mid
                else:
                    hiv = mid
            ev_i = _on_path(hiv, nf, idx, jdx, act, y0, Yt, V, lam, f, e, z, Za, ga0, lb, ub)
            side = 0
            if ev_i >= 0 and act[ev_i] == 0:         # the event: a free variable reaches a bound
                for a in range(nf):
                    if idx[a] == ev_i:
                        side = 1 if z[a] > ub[ev_i] else -1
            _on_path(lov, nf, idx, jdx, act, y0, Yt, V, lam, f, e, z, Za, ga0, lb, ub)
            _set_point(u, z, nf, idx, lb, ub)        # the path point at the breakpoint
            if ev_i >= 0:
                if side != 0:
                    act[ev_i] = side
                    u[ev_i] = ub[ev_i] if side > 0 else lb[ev_i]
                else:
                    act[ev_i] = 0                    # or a bound multiplier changes sign
            status, nf, kk = _box_qp_mu(H, g, Gt, ct, hiv, lb, ub, u, act, maxit, Uf, z, idx, jdx,
                                        y0, Yt, T, e0, e, ev, Am, V, lam, f, False)
            its += kk
            if status != 0:
                return -1, hiv, its
            mua = hiv
        return -1, mua, its

    @njit(cache=True)
    def _set_point(u, z, nf, idx, lb, ub):
        for a in range(nf):
            i = idx[a]
            u[i] = min(max(z[a], lb[i]), ub[i])

    @njit(cache=True)
    def _path_data(H, g, Gt, u, nf, idx, jdx, y0, Yt, Za, ga0):
        """For the fixed variables of a piece, the Lagrangian's gradient along it,
        grad_A(mu) = ga0 + 2 mu Za e(mu): ga0 = (H u0 + g)_A at u0 = (y0 on F, u_A), Za = Gt_A' -
        H_AF Yt' (u_F(mu) - y0 = -2 mu Yt' e)."""
        nv = g.shape[0]
        n = Gt.shape[0]
        for b in range(nv - nf):
            i = jdx[b]
            s = g[i]
            for c in range(nv - nf):
                j = jdx[c]
                s += H[i, j] * u[j]
            for a in range(nf):
                s += H[i, idx[a]] * y0[a]
            ga0[b] = s
            for p in range(n):
                s = Gt[p, i]
                for a in range(nf):
                    s -= H[i, idx[a]] * Yt[p, a]
                Za[b, p] = s

    @njit(cache=True)
    def _on_path(mu, nf, idx, jdx, act, y0, Yt, V, lam, f, e, z, Za, ga0, lb, ub):
        """Is the piece's minimizer at mu the box QP's (free variables inside their bounds,
        bound multipliers of the right sign)?  -1 if so, else the first offending index; z[:nf]
        is the point."""
        n = f.shape[0]
        _e_at(mu, V, lam, f, e)
        _piece_point(mu, nf, idx, y0, Yt, e, z)
        for a in range(nf):
            i = idx[a]
            if z[a] > ub[i] + 1e-12 * (1.0 + abs(ub[i])) or z[a] < lb[i] - 1e-12 * (1.0 + abs(lb[i])):
                return i
        for b in range(act.shape[0] - nf):
            i = jdx[b]
            s = 0.0
            for p in range(n):
                s += Za[b, p] * e[p]
            s *= 2.0 * mu
            gr = ga0[b] + s
            viol = -gr if act[i] < 0 else gr
            if viol > 1e-10 * (1.0 + abs(ga0[b]) + abs(s)):
                return i
        return -1

    # ------------------------------------------------------------------ the clock
    # The phases of a compiled step are timed by clock_gettime(CLOCK_MONOTONIC) (bound by
    # symbol name, so that every function calling it stays cacheable on disk).  A read of the
    # thread CPU clock is a system call (about 2 us on a virtual machine, five of them were a
    # fifth of a step); the monotonic clock is read in user space (vDSO, ~40 ns).  Inside one
    # compiled call the thread is rarely preempted, so the monotonic intervals are its CPU
    # time; StepResult scales them down when they sum to more than the step's thread CPU time
    # (time.thread_time around the step), so the phases never exceed the step.
    _CLOCK_ID = int(getattr(__import__("time"), "CLOCK_MONOTONIC", 1))
    _clock_gettime = numba.types.ExternalFunction(
        "clock_gettime", numba.types.int32(numba.types.int32, numba.types.CPointer(numba.types.int64)))

    @njit(cache=True)
    def _now(tk):
        _clock_gettime(_CLOCK_ID, tk.ctypes)
        return tk[0] + 1e-9 * tk[1]

    @njit(cache=True)
    def _no_clock(tk):
        return 0.0

    def _clock_works():
        """Is the compiled clock Python's time.monotonic (checked once per process)?"""
        import ctypes
        import time as _time

        if ctypes.sizeof(ctypes.c_long) != 8:  # pragma: no cover - struct timespec layout
            return False
        try:
            t = _now(np.zeros(2, np.int64))
        except Exception:  # pragma: no cover - no clock_gettime symbol
            return False
        return abs(t - _time.monotonic()) < 0.05

# consistency of the hard-coded workspace indices above with lpvcert.runtime.engine
from . import engine as _E  # noqa: E402

assert (_E.IV_IT, _E.IV_L, _E.IV_HAVE_PREV, _E.IV_HAVE_J, _E.IV_USE_SET, _E.IV_HAS_W, _E.IV_HAS_F,
        _E.IV_CONST_TERM, _E.IV_EXTERNAL_QP, _E.IV_QP_MAXIT, _E.IV_QP_ITERS, _E.IV_USED, _E.IV_ACTIVE,
        _E.IV_IN_P, _E.IV_HAS_JC, _E.IV_BAD_U, _E.IV_QP_STATUS, _E.IV_TIMED, _E.IV_COST_OK) == tuple(range(19))
assert (_E.SC_C, _E.SC_J, _E.SC_JC, _E.SC_DELTA, _E.SC_TVAL, _E.SC_STAGE, _E.SC_MARGIN, _E.SC_MISMATCH,
        _E.SC_JP, _E.SC_STAGEP, _E.SC_TOL, _E.SC_COST_TOL, _E.SC_BUILD, _E.SC_SOLVE, _E.SC_TBOX,
        _E.SC_ACT_TOL) == tuple(range(16))
assert (_E.SC_CVIOL, _E.SC_TERM, _E.SC_MU, _E.SC_R2, _E.IV_TERM_ITERS) == (16, 17, 18, 19, 19)
assert (_E.IV_RHO_OUT, _E.IV_RHO_FIRST, _E.IV_SIZE, _E.SC_MON, _E.SC_SIZE) == (20, 21, 22, 20, 21)
assert (_E.START, _E.SCHED, _E.BUILD, _E.POST, _E.FINISH, _E.FINISH2) == tuple(range(6))
assert (_E.DONE, _E.NEED_QP, _E.NEED_SOC, _E.FAIL, _E.NEED_TERM, _E.NEED_TERM_FINISH) == tuple(range(6))


# ---------------------------------------------------------------------- per-model templates
# Plain functions, never called here: their source is written into the generated module of a
# model (lpvcert.runtime._numba._kernel_module) with the dimensions n, m, nr, nn as module
# constants (the small loops unroll), the model's abd1/sched1 and the clock ``now`` as its
# globals, and compiled there with cache=True, so that a second process loads the whole step
# kernel from disk.

def _tpl_build(iv, sc, x, xs, us, A, B, Q, R, P, free, H, g, GN, Gam, Uc, Wb, GG, lam, lamn, M, MA, Ai, Wi):
    """H, g of (3.7), free = Phi x0, G_N (Gamma too for state constraints), and the cost of
    the candidate at iteration 0 (its constant c is not needed: costs are evaluated along
    the rollouts).  Backward: M_i, lam_i, W_i = B_i' M_i, g; forward: the
    rows of Gamma (two buffers), H[i, :i] = 2 W_i Gamma[i, :i], mirrored."""
    N = A.shape[0]
    Nm = N * m
    for i in range(N):
        for r in range(n):
            s = 0.0
            if i == 0:
                for q in range(n):
                    s += A[0, r, q] * x[q]
            else:
                for q in range(n):
                    s += A[i, r, q] * free[i - 1, q]
            free[i, r] = s
    for r in range(n):
        s = 0.0
        for q in range(n):
            M[r, q] = P[r, q]
            s += P[r, q] * (free[N - 1, q] - xs[q])
        lam[r] = s
    for i in range(N - 1, -1, -1):
        for a in range(m):
            for c in range(n):
                s = 0.0
                for q in range(n):
                    s += B[i, q, a] * M[q, c]
                Wb[i, a, c] = s
            s = 0.0
            for q in range(n):
                s += B[i, q, a] * lam[q]
            for b in range(m):
                s -= R[a, b] * us[b]
            g[i * m + a] = 2.0 * s
        if i > 0:
            for r in range(n):
                for c in range(n):
                    s = 0.0
                    for q in range(n):
                        s += M[r, q] * A[i, q, c]
                    MA[r, c] = s
            for r in range(n):
                for c in range(r, n):                # M_{i-1} = Q + A_i' M_i A_i (symmetric)
                    s = Q[r, c]
                    for q in range(n):
                        s += A[i, q, r] * MA[q, c]
                    M[r, c] = s
                    M[c, r] = s
                s = 0.0
                for q in range(n):
                    s += Q[r, q] * (free[i - 1, q] - xs[q]) + A[i, q, r] * lam[q]
                lamn[r] = s
            for r in range(n):
                lam[r] = lamn[r]
    gam = iv[8]                                  # IV_EXTERNAL_QP: Gamma for constraint rows
    for i in range(N):
        Gc = GG[i % 2]
        Gp = GG[(i + 1) % 2]
        w = i * m
        for r in range(n):
            for q in range(n):
                Ai[r, q] = A[i, r, q]
        for a in range(m):
            for r in range(n):
                Wi[a, r] = 2.0 * Wb[i, a, r]
        for c in range(w):                       # Gamma row i = A_i Gamma row i-1
            for r in range(n):
                s = 0.0
                for q in range(n):
                    s += Ai[r, q] * Gp[q, c]
                Gc[r, c] = s
        for r in range(n):
            for a in range(m):
                Gc[r, w + a] = B[i, r, a]
        for c in range(w + m):                   # H[i, :i+1] = 2 W_i Gamma[i, :i+1]
            for a in range(m):
                s = 0.0
                for r in range(n):
                    s += Wi[a, r] * Gc[r, c]
                H[w + a, c] = s
        for a in range(m):
            row = w + a
            for b in range(m):
                H[row, w + b] += 2.0 * R[a, b]
            for c in range(w):
                H[c, row] = H[row, c]
        for a in range(m):                       # the diagonal block exactly symmetric
            for b in range(a):
                h = 0.5 * (H[w + a, w + b] + H[w + b, w + a])
                H[w + a, w + b] = h
                H[w + b, w + a] = h
        if gam:
            for r in range(n):
                for c in range(w + m):
                    Gam[i * n + r, c] = Gc[r, c]
                for c in range(w + m, Nm):
                    Gam[i * n + r, c] = 0.0
    Gl = GG[(N - 1) % 2]
    for r in range(n):
        for c in range(Nm):
            GN[r, c] = Gl[r, c]
    if iv[0] == 0 and iv[2]:                     # iteration 0 with a previous solution
        sc[2] = _rollout_cost(A, B, x, Uc, xs, us, Q, R, P, lam, lamn)   # SC_JC: the candidate's cost
        iv[14] = 1                               # IV_HAS_JC

def _tpl_rollcost(A, B, x, U, xs, us, Q, R, P, xc, xn):
    """J = sum_i l(x_i, u_i) + (x_N - x_s)' P (x_N - x_s) along the rollout of U (N, m) from x
    (3.5): the value of the QP objective (3.7) plus its constant (as _rollout_cost, with the
    dimensions compile-time constants)."""
    N = A.shape[0]
    for r in range(n):
        xc[r] = x[r]
    J = 0.0
    for i in range(N):
        for r in range(n):
            s = 0.0
            for q in range(n):
                s += Q[r, q] * (xc[q] - xs[q])
            J += (xc[r] - xs[r]) * s
        for a in range(m):
            s = 0.0
            for b in range(m):
                s += R[a, b] * (U[i, b] - us[b])
            J += (U[i, a] - us[a]) * s
        for r in range(n):
            s = 0.0
            for q in range(n):
                s += A[i, r, q] * xc[q]
            for a in range(m):
                s += B[i, r, a] * U[i, a]
            xn[r] = s
        for r in range(n):
            xc[r] = xn[r]
    for r in range(n):
        s = 0.0
        for q in range(n):
            s += P[r, q] * (xc[q] - xs[q])
        J += (xc[r] - xs[r]) * s
    return J

def _tpl_lqgrad(x, xs, us, A, B, Q, R, P, u, su, G, Xr, p, pn):
    """G = grad J at U = su u (su: 1 or 0), J the QP objective (3.7) (= H U + g), by the
    rollout x_{i+1} = A_i x_i + B_i u_i and the adjoint p_N = P (x_N - x_s), p_i = Q (x_i -
    x_s) + A_i' p_{i+1}: G_i = 2 (R (u_i - u_s) + B_i' p_{i+1}).  Returns the scale of its
    terms, max_i (|2 R (u_i - u_s)| + |2 B_i' p_{i+1}|) (G is exact to rounding relative to
    it: unlike g + H U, nothing cancels)."""
    N = A.shape[0]
    for i in range(N):
        for r in range(n):
            s = 0.0
            if i == 0:
                for q in range(n):
                    s += A[0, r, q] * x[q]
            else:
                for q in range(n):
                    s += A[i, r, q] * Xr[i - 1, q]
            for a in range(m):
                s += B[i, r, a] * (su * u[i * m + a])
            Xr[i, r] = s
    for r in range(n):
        s = 0.0
        for q in range(n):
            s += P[r, q] * (Xr[N - 1, q] - xs[q])
        p[r] = s
    scale = 0.0
    for i in range(N - 1, -1, -1):
        for a in range(m):
            s = 0.0
            for b in range(m):
                s += R[a, b] * (su * u[i * m + b] - us[b])
            t = 0.0
            for q in range(n):
                t += B[i, q, a] * p[q]
            G[i * m + a] = 2.0 * (s + t)
            scale = max(scale, 2.0 * (abs(s) + abs(t)))
        if i > 0:
            for r in range(n):
                s = 0.0
                for q in range(n):
                    s += Q[r, q] * (Xr[i - 1, q] - xs[q]) + A[i, q, r] * p[q]
                pn[r] = s
            for r in range(n):
                p[r] = pn[r]
    return scale

def _tpl_lqbox(x, xs, us, A, B, Q, R, P, lb, ub, u, act, maxit, K, kk, z, idx, jdx):
    """The box QP of (3.7) without H: min J(U) s.t. lb <= U <= ub, J the LQ cost of the
    prediction x_{i+1} = A_i x_i + B_i u_i from x (no terminal set, no state constraints), by
    the primal active-set iteration of _box_qp (ratio test, release of the worst bound) with each
    equality-constrained problem (the inputs of the working set held at their bounds) solved by
    the Riccati recursion in O(N (n^3 + n^2 m)) instead of the Cholesky factor of H_FF:

        S_N = P, s_N = -P x_s;  Quu = R + B_i' S B_i, Qux = B_i' S A_i, qu = B_i' s - R u_s
        u_i = K_i x_i + k_i:    K_i,F = -Quu_FF^-1 Qux_F,  k_i,F = -Quu_FF^-1 (qu + Quu_.C u_C)_F,
                                K_i,C = 0, k_i,C = u_C (the held inputs)
        S <- Q + A_i' S A_i + Qux' K_i,   s <- -Q x_s + A_i' s + Qux' k_i

    (the value function x' S x + 2 s' x + const of x_i), then the forward pass gives the
    minimizer.  The bound multipliers are the gradient H U + g of J at U by the adjoint of the
    rollout (_tpl_lqgrad), to 1e-10 of its terms (no cancellation there; _box_qp's g + H U
    cancels, so its tolerance is MULT_TOL of the largest term of the row).  K (N, m, n), kk (N m), z (N m), idx, jdx (N m): scratch.  Returns (status,
    iterations): 0 optimal, 1 Quu_FF not positive definite, 2 iteration limit, 3 not finite."""
    N = A.shape[0]
    Nm = N * m
    wk = np.empty(2 * nn + n * m + m * m + m * (n + 1) + m * n + 5 * n + m + N * n + Nm)
    o = 0
    S = wk[o:o + nn].reshape((n, n))
    o += nn
    SA = wk[o:o + nn].reshape((n, n))
    o += nn
    SB = wk[o:o + n * m].reshape((n, m))
    o += n * m
    L = wk[o:o + m * m].reshape((m, m))
    o += m * m
    rh = wk[o:o + m * (n + 1)].reshape((m, n + 1))
    o += m * (n + 1)
    Qx = wk[o:o + m * n].reshape((m, n))
    o += m * n
    s = wk[o:o + n]
    o += n
    sn = wk[o:o + n]
    o += n
    xc = wk[o:o + n]
    o += n
    xn = wk[o:o + n]
    o += n
    pn = wk[o:o + n]
    o += n
    ut = wk[o:o + m]
    o += m
    Xr = wk[o:o + N * n].reshape((N, n))
    o += N * n
    G = wk[o:o + Nm]
    for j in range(Nm):
        if act[j] < 0:
            u[j] = lb[j]
        elif act[j] > 0:
            u[j] = ub[j]
        else:
            u[j] = min(max(u[j], lb[j]), ub[j])
    for it in range(maxit):
        for r in range(n):                       # S_N = P, s_N = -P x_s
            v = 0.0
            for q in range(n):
                S[r, q] = P[r, q]
                v -= P[r, q] * xs[q]
            s[r] = v
        for i in range(N - 1, -1, -1):           # the Riccati recursion, backward
            for r in range(n):
                for a in range(m):
                    v = 0.0
                    for q in range(n):
                        v += S[r, q] * B[i, q, a]
                    SB[r, a] = v
                for c in range(n):
                    v = 0.0
                    for q in range(n):
                        v += S[r, q] * A[i, q, c]
                    SA[r, c] = v
            for a in range(m):
                ja = i * m + a
                for c in range(n):
                    v = 0.0
                    for q in range(n):
                        v += B[i, q, a] * SA[q, c]
                    Qx[a, c] = v
                if act[ja] == 0:
                    v = 0.0
                    for q in range(n):
                        v += B[i, q, a] * s[q]
                    for b in range(m):
                        v -= R[a, b] * us[b]
                    for b in range(m):
                        w = R[a, b]
                        for q in range(n):
                            w += B[i, q, a] * SB[q, b]
                        if act[i * m + b] == 0:
                            L[a, b] = w
                        else:
                            L[a, b] = 0.0
                            v += w * u[i * m + b]    # Quu_FC u_C
                    rh[a, n] = v
                    for c in range(n):
                        rh[a, c] = Qx[a, c]
                else:                            # a held input: an identity row, zero right side
                    for b in range(m):
                        L[a, b] = 1.0 if a == b else 0.0
                    for c in range(n + 1):
                        rh[a, c] = 0.0
            if m == 1:                           # Quu_FF scalar: K = -Qux / Quu
                d = L[0, 0]
                if not (d > 0.0):
                    return 1, it + 1
                di = -1.0 / d
                for c in range(n):
                    K[i, 0, c] = rh[0, c] * di
                kk[i] = rh[0, n] * di if act[i] == 0 else u[i]
            else:
                for a in range(m):               # Cholesky of the m x m block (lower), in place
                    d = L[a, a]
                    for k in range(a):
                        d -= L[a, k] * L[a, k]
                    if not (d > 0.0):
                        return 1, it + 1
                    d = np.sqrt(d)
                    L[a, a] = 1.0 / d            # (the inverse of the diagonal)
                    for b in range(a + 1, m):
                        v = L[b, a]
                        for k in range(a):
                            v -= L[b, k] * L[a, k]
                        L[b, a] = v / d
                for c in range(n + 1):           # rh <- Quu_FF^-1 rh
                    for a in range(m):
                        v = rh[a, c]
                        for k in range(a):
                            v -= L[a, k] * rh[k, c]
                        rh[a, c] = v * L[a, a]
                    for a in range(m - 1, -1, -1):
                        v = rh[a, c]
                        for k in range(a + 1, m):
                            v -= L[k, a] * rh[k, c]
                        rh[a, c] = v * L[a, a]
                for a in range(m):
                    ja = i * m + a
                    for c in range(n):
                        K[i, a, c] = -rh[a, c]
                    kk[ja] = -rh[a, n] if act[ja] == 0 else u[ja]
            if i > 0:
                for r in range(n):               # s <- -Q x_s + A's + Qux'k
                    v = 0.0
                    for q in range(n):
                        v += A[i, q, r] * s[q] - Q[r, q] * xs[q]
                    for a in range(m):
                        v += Qx[a, r] * kk[i * m + a]
                    sn[r] = v
                for r in range(n):
                    s[r] = sn[r]
                    for c in range(r, n):        # S <- Q + A'SA + Qux'K (symmetric)
                        v = Q[r, c]
                        for q in range(n):
                            v += A[i, q, r] * SA[q, c]
                        for a in range(m):
                            v += Qx[a, r] * K[i, a, c]
                        S[r, c] = v
                        S[c, r] = v
        for r in range(n):                       # forward: the minimizer on the working set
            xc[r] = x[r]
        nf = 0
        for i in range(N):
            for a in range(m):
                j = i * m + a
                v = kk[j]
                if act[j] == 0:
                    for c in range(n):
                        v += K[i, a, c] * xc[c]
                    idx[nf] = j
                    z[nf] = v
                    nf += 1
                ut[a] = v
            for r in range(n):
                v = 0.0
                for q in range(n):
                    v += A[i, r, q] * xc[q]
                for a in range(m):
                    v += B[i, r, a] * ut[a]
                xn[r] = v
            for r in range(n):
                xc[r] = xn[r]
        for a in range(nf):
            if not np.isfinite(z[a]):
                return 3, it + 1
        if _ratio_step(nf, idx, z, u, lb, ub, act):     # blocked: one more bound active
            continue
        if nf == Nm:                             # nothing held: the unconstrained minimizer
            return 0, it + 1
        gsc = lqgrad(x, xs, us, A, B, Q, R, P, u, 1.0, G, Xr, sn, pn)
        if not np.isfinite(gsc):
            return 3, it + 1
        worst = 1e-10 * (1.0 + gsc)             # relative to the gradient's terms at U
        rel = -1
        for j in range(Nm):                      # multipliers of the working set (as _box_qp)
            if act[j] != 0:
                viol = -G[j] if act[j] < 0 else G[j]
                if viol > worst:
                    worst, rel = viol, j
        if rel < 0:
            return 0, it + 1
        act[rel] = 0
    return 2, maxit

def _tpl_post(iv, sc, x, xs, us, A, B, Q, R, P, Un, U, X, uN, F, ulo, uhi, lb, ub, act, xc, xn):
    """Accept Un as the iterate: clip, X by rollout, delta = max |X^l - X^{l-1}|, the cost
    J along X, u_N, the active set.  False if Un (or the rollout) is not finite."""
    N = A.shape[0]
    Nm = N * m
    for j in range(Nm):
        if not np.isfinite(Un[j]):
            return False
        Un[j] = min(max(Un[j], lb[j]), ub[j])    # removes solver-tolerance excursions only
    delta = 0.0
    J = 0.0
    for r in range(n):
        xc[r] = x[r]
    for i in range(N):
        for r in range(n):
            dr = xc[r] - xs[r]
            s = 0.0
            for q in range(n):
                s += Q[r, q] * (xc[q] - xs[q])
            J += dr * s
        for a in range(m):
            da = Un[i * m + a] - us[a]
            s = 0.0
            for b in range(m):
                s += R[a, b] * (Un[i * m + b] - us[b])
            J += da * s
        for r in range(n):
            s = 0.0
            for q in range(n):
                s += A[i, r, q] * xc[q]
            for a in range(m):
                s += B[i, r, a] * Un[i * m + a]
            xn[r] = s
        for r in range(n):
            delta = max(delta, abs(xn[r] - X[i, r]))
            X[i, r] = xn[r]
            xc[r] = xn[r]
        for a in range(m):
            U[i, a] = Un[i * m + a]
    for r in range(n):
        s = 0.0
        for q in range(n):
            s += P[r, q] * (xc[q] - xs[q])
        J += (xc[r] - xs[r]) * s
    if not (np.isfinite(delta) and np.isfinite(J)):
        return False
    sc[3] = delta                                # SC_DELTA
    sc[1] = J                                    # SC_J
    _terminal_input(uN, F, X[N - 1], xs, us, ulo, uhi, iv[6])
    _act_from(act, Un, lb, ub, sc[15])
    iv[0] += 1                                   # IV_IT
    iv[11] = iv[0]                               # IV_USED
    return True

def _tpl_steps(F, I, O, tk, entry):
    N = (O[_E.F_U + 1] - O[_E.F_U]) // m
    Nm = N * m
    iv = I[:_E.IV_SIZE]
    act = I[_E.IV_SIZE:_E.IV_SIZE + Nm]
    idx0 = I[_E.IV_SIZE + Nm:_E.IV_SIZE + 2 * Nm]
    idx1 = I[_E.IV_SIZE + 2 * Nm:_E.IV_SIZE + 3 * Nm]
    sc = F[O[_E.F_sc]:O[_E.F_sc] + _E.SC_SIZE]
    u = F[O[_E.F_u]:O[_E.F_u] + m]
    U = F[O[_E.F_U]:O[_E.F_U] + Nm].reshape((N, m))
    X = F[O[_E.F_X]:O[_E.F_X] + N * n].reshape((N, n))
    rho = F[O[_E.F_rho]:O[_E.F_rho] + (N + 1) * nr].reshape((N + 1, nr))
    rhoN = F[O[_E.F_rhoN]:O[_E.F_rhoN] + nr]
    x = F[O[_E.F_x]:O[_E.F_x] + n]
    xs = F[O[_E.F_xs]:O[_E.F_xs] + n]
    xN1p = F[O[_E.F_xN1p]:O[_E.F_xN1p] + n]
    xN1 = F[O[_E.F_xN1]:O[_E.F_xN1] + n]
    lam = F[O[_E.F_lam]:O[_E.F_lam] + n]
    lamn = F[O[_E.F_lamn]:O[_E.F_lamn] + n]
    t1 = F[O[_E.F_t1]:O[_E.F_t1] + n]
    t2 = F[O[_E.F_t2]:O[_E.F_t2] + n]
    us = F[O[_E.F_us]:O[_E.F_us] + m]
    uNp = F[O[_E.F_uNp]:O[_E.F_uNp] + m]
    uN = F[O[_E.F_uN]:O[_E.F_uN] + m]
    uNc = F[O[_E.F_uNc]:O[_E.F_uNc] + m]
    ulo = F[O[_E.F_ulo]:O[_E.F_ulo] + m]
    uhi = F[O[_E.F_uhi]:O[_E.F_uhi] + m]
    rhoN1 = F[O[_E.F_rhoN1]:O[_E.F_rhoN1] + nr]
    rN1p = F[O[_E.F_rN1p]:O[_E.F_rN1p] + nr]
    P = F[O[_E.F_P]:O[_E.F_P] + nn].reshape((n, n))
    W = F[O[_E.F_W]:O[_E.F_W] + nn].reshape((n, n))
    Q = F[O[_E.F_Q]:O[_E.F_Q] + nn].reshape((n, n))
    AN = F[O[_E.F_AN]:O[_E.F_AN] + nn].reshape((n, n))
    M = F[O[_E.F_M]:O[_E.F_M] + nn].reshape((n, n))
    MA = F[O[_E.F_MA]:O[_E.F_MA] + nn].reshape((n, n))
    Fk = F[O[_E.F_F]:O[_E.F_F] + m * n].reshape((m, n))
    Ai = F[O[_E.F_Ai]:O[_E.F_Ai] + nn].reshape((n, n))
    Wi = F[O[_E.F_Wi]:O[_E.F_Wi] + m * n].reshape((m, n))
    Fc = F[O[_E.F_Fc]:O[_E.F_Fc] + m * n].reshape((m, n))
    BN = F[O[_E.F_BN]:O[_E.F_BN] + n * m].reshape((n, m))
    R = F[O[_E.F_R]:O[_E.F_R] + m * m].reshape((m, m))
    pbox = F[O[_E.F_pbox]:O[_E.F_pbox] + 2 * nr].reshape((nr, 2))
    g = F[O[_E.F_g]:O[_E.F_g] + Nm]
    Unew = F[O[_E.F_Unew]:O[_E.F_Unew] + Nm]
    lb = F[O[_E.F_lb]:O[_E.F_lb] + Nm]
    ub = F[O[_E.F_ub]:O[_E.F_ub] + Nm]
    z = F[O[_E.F_z]:O[_E.F_z] + Nm]
    Up = F[O[_E.F_Up]:O[_E.F_Up] + Nm].reshape((N, m))
    Uc = F[O[_E.F_Uc]:O[_E.F_Uc] + Nm].reshape((N, m))
    Xp = F[O[_E.F_Xp]:O[_E.F_Xp] + N * n].reshape((N, n))
    Xc = F[O[_E.F_Xc]:O[_E.F_Xc] + N * n].reshape((N, n))
    free = F[O[_E.F_free]:O[_E.F_free] + N * n].reshape((N, n))
    A = F[O[_E.F_A]:O[_E.F_A] + N * nn].reshape((N, n, n))
    B = F[O[_E.F_B]:O[_E.F_B] + N * n * m].reshape((N, n, m))
    Wb = F[O[_E.F_Wb]:O[_E.F_Wb] + N * m * n].reshape((N, m, n))
    GG = F[O[_E.F_GG]:O[_E.F_GG] + 2 * n * Nm].reshape((2, n, Nm))
    GN = F[O[_E.F_GN]:O[_E.F_GN] + n * Nm].reshape((n, Nm))
    H = F[O[_E.F_H]:O[_E.F_H] + Nm * Nm].reshape((Nm, Nm))
    Lf = F[O[_E.F_Lf]:O[_E.F_Lf] + Nm * Nm].reshape((Nm, Nm))
    Gam = F[O[_E.F_Gam]:O[_E.F_Gam] + N * n * Nm].reshape((N * n, Nm))
    Hm = F[O[_E.F_Hm]:O[_E.F_Hm] + Nm * Nm].reshape((Nm, Nm))
    Km = F[O[_E.F_Km]:O[_E.F_Km] + Nm * Nm].reshape((Nm, Nm))
    gm = F[O[_E.F_gm]:O[_E.F_gm] + Nm]
    kc = F[O[_E.F_kc]:O[_E.F_kc] + Nm]
    Ub = F[O[_E.F_Ub]:O[_E.F_Ub] + Nm]
    vn = F[O[_E.F_vn]:O[_E.F_vn] + Nm]
    dn = F[O[_E.F_dn]:O[_E.F_dn] + 2 * n]
    rhof = F[O[_E.F_rhof]:O[_E.F_rhof] + (N + 1) * nr].reshape((N + 1, nr))
    t = now(tk)                                              # the open phase began at t
    warm = iv[12] != 0 and iv[4] != 0                        # the set was active in the last solve
    if entry == 0:                                           # START
        _core_start(iv, sc, x, xs, us, Up, Xp, uNp, xN1p, U, X, uN, Uc, Xc, uNc, Fc, ulo, uhi,
                    lb, ub, act)
        entry = 1
    while True:
        if entry == 1:                                       # SCHED
            sched1(x, U[0], rho[0])
            for i in range(1, N):
                sched1(X[i - 1], U[i], rho[i])
            sched1(X[N - 1], uN, rho[N])
            if iv[7] == 0:                                   # terminal not constant
                sc[12] += now(tk) - t
                return 4                                     # NEED_TERM
            entry = 2
        if entry == 2:                                       # BUILD (+ QP)
            for i in range(N):
                abd1(rho[i], A[i], B[i])
            if iv[4] == 0 and iv[8] == 0:                    # no terminal set, no constraint rows: the
                                                             # box QP by the Riccati recursion (no H, g)
                if iv[0] == 0 and iv[2]:                     # iteration 0 with a previous solution
                    sc[2] = rollcost(A, B, x, Uc, xs, us, Q, R, P, t1, t2)   # SC_JC: the candidate's cost
                    iv[14] = 1                               # IV_HAS_JC
                t3 = now(tk)
                sc[12] += t3 - t
                for j in range(Nm):
                    Unew[j] = U[j // m, j % m]
                status, its = lqbox(x, xs, us, A, B, Q, R, P, lb, ub, Unew, act, iv[9], Wb, gm, z, idx0, idx1)
                iv[10] += its
                t = now(tk)
                sc[13] += t - t3
                if status == 0:
                    iv[16] = 0                               # IV_QP_STATUS
                    iv[12] = 0                               # IV_ACTIVE
                    entry = 3
                else:                                        # (rare) the condensed path from the warm start
                    for j in range(Nm):
                        Unew[j] = U[j // m, j % m]
                    _act_from(act, Unew, lb, ub, sc[15])
        if entry == 2:                                       # the condensed QP (3.7)
            build(iv, sc, x, xs, us, A, B, Q, R, P, free, H, g, GN, Gam, Uc, Wb, GG,
                  lam, lamn, M, MA, Ai, Wi)
            t3 = now(tk)
            sc[12] += t3 - t                                 # warm start, scheduling, A, B, H, g (+ last rollout)
            iv[12] = 0                                       # IV_ACTIVE
            if iv[8]:                                        # IV_EXTERNAL_QP
                return 1                                     # NEED_QP
            for j in range(Nm):
                Unew[j] = U[j // m, j % m]
            done = False
            if warm:                                         # active before: the ellipsoid QP at once,
                st, mu, its = _ell_qp(H, g, GN, W, free[N - 1], xs, sc[19], lb, ub, Unew, act, iv[9],
                                      Lf, z, idx0, idx1, False)       # from the warm working set
                iv[19] += its
                if st >= 0:
                    tv = _terminal_value(free, GN, Unew, xs, W, t1)
                    if tv <= 1.0:
                        sc[14] = tv
                        sc[18] = mu
                        iv[12] = 1 if st == 1 else 0         # IV_ACTIVE
                        warm = st == 1
                        done = True
                if not done:                                 # (rare) the general path from the warm start
                    for j in range(Nm):
                        Unew[j] = U[j // m, j % m]
                    _act_from(act, Unew, lb, ub, sc[15])
                t4 = now(tk)
                sc[17] += t4 - t3
                t3 = t4
                t = t4
            if not done:
                status, its = _box_qp(H, g, lb, ub, Unew, act, iv[9], Lf, z, idx0, idx1)
                iv[10] += its
                iv[16] = status
                if status != 0:
                    sc[13] += now(tk) - t3
                    return 1                                 # NEED_QP (the external solver)
                t4 = now(tk)
                sc[13] += t4 - t3
                t = t4
                warm = False
                if iv[4]:                                    # IV_USE_SET: x_N in X(rho_N)?
                    tv = _terminal_value(free, GN, Unew, xs, W, t1)
                    sc[14] = tv
                    if not (tv <= 1.0):                      # active: the exact terminal QP in-kernel
                        st, mu, its = _ell_qp(H, g, GN, W, free[N - 1], xs, sc[19], lb, ub, Unew, act,
                                              iv[9], Lf, z, idx0, idx1, True)
                        iv[19] += its
                        sc[18] = mu
                        t = now(tk)
                        sc[17] += t - t4
                        if st != 1 or not (_terminal_value(free, GN, Unew, xs, W, t1) <= 1.0):
                            return 2                         # NEED_SOC (the Python path: DAQP search, Clarabel)
                        iv[12] = 1                           # IV_ACTIVE
                        warm = True
            entry = 3
        if entry == 3:                                       # POST
            if not post(iv, sc, x, xs, us, A, B, Q, R, P, Unew, U, X, uN, Fk, ulo, uhi, lb, ub,
                        act, t1, t2):
                sc[12] += now(tk) - t
                return 3                                     # FAIL
            if sc[3] <= sc[10] or iv[0] >= iv[1]:
                entry = 4
            else:
                entry = 1
                continue
        if entry == 4:                                       # FINISH
            t5 = now(tk)
            sc[12] += t5 - t                                 # the rollout of the last iterate
            t = t5
            sched1(X[N - 1], uN, rhoN)
            if iv[7] == 0:
                sc[20] += now(tk) - t
                return 5                                     # NEED_TERM_FINISH
            entry = 5
        if entry == 5:
            abd1(rhoN, AN, BN)
            _core_tail(AN, BN, X[N - 1], uN, xN1)
            sched1(xN1, uN, rhoN1)
            sched1(x, U[0], rhof[0])                         # the final prediction's scheduling
            for i in range(1, N):
                sched1(X[i - 1], U[i], rhof[i])
            _core_finish(iv, sc, x, xs, us, U, X, uN, u, W, xN1, rho, rhof, rhoN, rhoN1, pbox, Q, R,
                         Up, Xp, uNp, xN1p, rN1p, ulo, uhi, t1)
            sc[20] += now(tk) - t                            # SC_MON: the monitors
            return 0                                         # DONE
        return 3

def _tpl_run(F, I, O, tk, entry, x, snap):
    """One step from ``entry`` (x: the measured state, used at START); writes the step's result
    into ``snap`` (F[:O[N_RESULT]], the integer state iv as floats, the code: the layout of
    Workspace.snapshot) and returns the code.  The caller allocates snap (returning a new array
    from compiled code costs its boxing: numba unpickles the array's Python type per call).  A
    state that is not finite returns FAIL at once, the workspace untouched (the controller's
    emergency input)."""
    code = 3                                     # FAIL
    ok = True
    if entry == 0:
        for r in range(n):
            ok = ok and np.isfinite(x[r])
        if ok:
            o = O[_E.F_x]
            for r in range(n):
                F[o + r] = x[r]
    if ok:
        code = steps(F, I, O, tk, entry)
    nres = O[_E.N_RESULT]
    for j in range(nres):
        snap[j] = F[j]
    for j in range(_E.IV_SIZE):
        snap[nres + j] = I[j]
    snap[nres + _E.IV_SIZE] = code
    return code


# ---------------------------------------------------------------------- model functions
def _point_source(name, groups, entries, sympy):
    """Source of ``name(v_0, ..., out)``: out[j] = entries[j] at one point, the symbols read
    from the argument arrays (groups = [(argument, [symbol names])])."""
    printer, prepare = _printer_and_prepare(sympy)
    repl, reduced = sympy.cse([prepare(e) for e in entries], symbols=sympy.numbered_symbols("_cse"))
    args = [a for a, _ in groups]
    lines = [f"def {name}({', '.join(args)}, _out):"]
    for a, names in groups:
        for i, s in enumerate(names):
            lines.append(f"    {s} = {a}[{i}]")
    for sym, e in repl:
        lines.append(f"    {sym} = {printer.doprint(e)}")
    for j, e in enumerate(reduced):
        lines.append(f"    _out[{j}] = {printer.doprint(e)}")
    lines.append("    return 0")
    return "\n".join(lines)


def _printer_and_prepare(sympy):
    """A numpy printer for numba code (x**-1 as a division) and an expression rewrite that
    writes sinc(a) = sin(a)/a through sin(a), so that common subexpression elimination shares
    sin(a) with the other entries (one transcendental call less per point)."""
    from sympy.printing.numpy import NumPyPrinter

    class _Printer(NumPyPrinter):
        def _print_Pow(self, expr, rational=False):
            if expr.exp == -1:
                return f"(1.0/({self._print(expr.base)}))"
            if expr.exp == 2:
                b = self._print(expr.base)
                return f"(({b})*({b}))"
            return super()._print_Pow(expr, rational=rational)

        def _print_Function(self, expr):
            if expr.func.__name__ == "_lpv_sincq":
                return f"_lpv_sincq({', '.join(self._print(a) for a in expr.args)})"
            return super()._print_Function(expr)

    sincq = sympy.Function("_lpv_sincq")

    def prepare(e):
        return e.replace(sympy.sinc, lambda a: sincq(a, sympy.sin(a)))

    return _Printer({"fully_qualified_modules": True, "inline": True}), prepare


@(njit if numba is not None else (lambda f: f))
def _lpv_sincq(a, s):
    """sinc(a) = sin(a)/a given s = sin(a)."""
    return s / a if a != 0.0 else 1.0


def _discretized_source(name, rho_names, Ac, Bc, cont, Ts, order, sympy):
    """Source of ``name(rho, A, B)``: the discretized A(rho), B(rho) of one point, the Taylor
    series in Horner form (as lpvcert.runtime.kernel.taylor_discretize) written out entry by
    entry over the structurally nonzero entries of Ac, Bc only (zeros skipped, unit entries
    without a multiplication)."""
    printer, prepare = _printer_and_prepare(sympy)
    n, m = Ac.shape[0], Bc.shape[1]
    entries = [prepare(e) for e in list(Ac) + list(Bc)]
    nz = [not (e.is_Number and e == 0) for e in entries]
    live = [e for e, z in zip(entries, nz) if z and not e.is_Number]
    repl, reduced = sympy.cse(live, symbols=sympy.numbered_symbols("_cse"))
    lines = [f"def {name}(_rho, _A, _B):"]
    for i, s in enumerate(rho_names):
        lines.append(f"    {s} = _rho[{i}]")
    for sym, e in repl:
        lines.append(f"    {sym} = {printer.doprint(e)}")
    val, it = {}, iter(reduced)
    for k, (e, z) in enumerate(zip(entries, nz)):
        if not z:
            continue
        name_k = f"_a{k // n}_{k % n}" if k < n * n else f"_b{(k - n * n) // m}_{(k - n * n) % m}"
        if e.is_Number:
            val[k] = repr(float(e))
        else:
            lines.append(f"    {name_k} = {printer.doprint(next(it))}")
            val[k] = name_k
    a = {(r, c): val[r * n + c] for r in range(n) for c in range(n) if nz[r * n + c]}
    b = {(r, j): val[n * n + r * m + j] for r in range(n) for j in range(m) if nz[n * n + r * m + j]}

    def term(coef, v):
        return v if coef == "1.0" else f"{coef} * {v}"

    def product(S, h, tag):
        """I + h * Ac S (S: dict of the nonzero entries) -> the new dict, lines emitted."""
        out = {}
        for r in range(n):
            for c in range(n):
                terms = [term(a[r, q], S[q, c]) for q in range(n) if (r, q) in a and (q, c) in S]
                if not terms and r != c:
                    continue
                expr = " + ".join(terms)
                rhs = (f"1.0 + {h!r} * ({expr})" if terms else "1.0") if r == c else f"{h!r} * ({expr})"
                out[r, c] = f"_{tag}{r}_{c}"
                lines.append(f"    {out[r, c]} = {rhs}")
        return out

    if not cont:
        for r in range(n):
            for c in range(n):
                lines.append(f"    _A[{r}, {c}] = {a.get((r, c), '0.0')}")
            for j in range(m):
                lines.append(f"    _B[{r}, {j}] = {b.get((r, j), '0.0')}")
        lines.append("    return 0")
        return "\n".join(lines)
    ident = {(r, r): "1.0" for r in range(n)}
    if order >= 2:
        S = {}
        for r in range(n):
            for c in range(n):
                if (r, c) in a or r == c:
                    S[r, c] = f"_s{r}_{c}"
                    t = f"{Ts / order!r} * {a[r, c]}" if (r, c) in a else ""
                    lines.append(f"    {S[r, c]} = " + ("1.0" + (f" + {t}" if t else "") if r == c else t))
        for i, k in enumerate(range(order - 1, 1, -1)):
            S = product(S, Ts / k, f"s{i}_")
    else:
        S = ident
    A = product(S, Ts, "A")
    for r in range(n):
        for c in range(n):
            lines.append(f"    _A[{r}, {c}] = {A.get((r, c), '0.0')}")
        for j in range(m):
            terms = [term(b[q, j], S[r, q]) for q in range(n) if (q, j) in b and (r, q) in S]
            lines.append(f"    _B[{r}, {j}] = " + (f"{Ts!r} * ({' + '.join(terms)})" if terms else "0.0"))
    lines.append("    return 0")
    return "\n".join(lines)


def _compile_point(name, groups, entries):
    import sympy

    src = _point_source(name, groups, entries, sympy)
    ns = {"numpy": np, "_lpv_sincq": _lpv_sincq}
    exec(compile(src, f"<lpvcert-numba {name}>", "exec"), ns)
    return njit(ns[name])


def _rows_ab(f1):
    """Vectorized form of the one-point discretized model: rho (K, n_rho) -> A, B."""
    @njit
    def rows(V, A, B):
        for k in range(V.shape[0]):
            f1(V[k], A[k], B[k])
    return rows


@(njit(cache=True) if numba is not None else (lambda f: f))
def _sched_none(x, u, out):  # pragma: no cover - models without scheduling
    return 0


_CACHE = {}


def _c(a):
    """C-contiguous float64 (one compiled signature per kernel; no recompilation online)."""
    return a if (type(a) is np.ndarray and a.dtype == np.float64 and a.flags.c_contiguous) \
        else np.ascontiguousarray(a, dtype=np.float64)


# ---------------------------------------------------------------------- the generated module
_CORES = ("_core_start", "_box_qp", "_ratio_step", "_soc_qp", "_ell_qp", "_terminal_value", "_core_tail", "_core_finish",
          "_terminal_input", "_act_from", "_rollout_cost", "_lpv_sincq")


def cache_dir():
    """Where the generated kernel modules (and numba's cache of them, in __pycache__ beside
    them) are kept: $LPVCERT_CACHE_DIR, else $XDG_CACHE_HOME/lpvcert/kernels (~/.cache), else
    a per-user directory in the temporary directory; None if none is writable."""
    import os
    import tempfile

    cands = []
    if os.environ.get("LPVCERT_CACHE_DIR"):
        cands.append(os.environ["LPVCERT_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    cands.append(os.path.join(base, "lpvcert", "kernels"))
    cands.append(os.path.join(tempfile.gettempdir(), f"lpvcert-kernels-{os.getuid() if hasattr(os, 'getuid') else 0}"))
    for d in cands:
        try:
            os.makedirs(os.path.join(d, "__pycache__"), exist_ok=True)
            probe = os.path.join(d, "__pycache__", f".probe-{os.getpid()}")
            with open(probe, "w"):
                pass
            os.remove(probe)
            return d
        except OSError:
            continue
    return None


def _layout_text(E):
    """What the compiled kernel takes from the engine module ``E`` (lpvcert.runtime.engine), as
    text: every upper-case module constant (the IV_* / SC_* indices, the F_* offset-table
    indices, N_RESULT, the entries and codes, the field tables) with its value, and the source
    of the workspace layout (``_float_fields``, ``Workspace.__init__``, ``Workspace.snapshot``).
    The rest of the engine module (the numpy engine's code) is not part of it, so editing that
    does not recompile the kernel; a change of the layout does."""
    import inspect

    consts = sorted((k, v) for k, v in vars(E).items()
                    if k.isupper() and isinstance(v, (int, float, str, tuple)))
    parts = [repr(consts)]
    for f in (E._float_fields, E.Workspace.__init__, E.Workspace.snapshot):
        try:
            parts.append(inspect.getsource(f))
        except (OSError, TypeError):             # no source (a bytecode-only install): the code itself
            parts.append(f.__code__.co_code.hex() + repr(f.__code__.co_consts) + repr(f.__code__.co_names))
    return "\n".join(parts)


def _source_stamp():
    """Hash of the code the generated module is built from (this file and the workspace
    layout of lpvcert.runtime.engine, :func:`_layout_text`): a change to either gives new
    module names, never a stale cache."""
    import hashlib
    import os

    h = _CACHE.get("stamp")
    if h is None:
        here = os.path.dirname(os.path.abspath(__file__))
        d = hashlib.sha256(numba.__version__.encode())
        with open(os.path.join(here, "_numba.py"), "rb") as fh:
            d.update(fh.read())
        d.update(_layout_text(_E).encode())
        h = _CACHE["stamp"] = d.hexdigest()
    return h


def _module_source(model, cont, Ts, order, timed, key):
    import inspect
    import textwrap

    import sympy

    n, m, nr = model.n, model.m, model.n_rho
    x_names = [str(s) for s in model.x_symbols]
    u_names = [str(s) for s in model.u_symbols]
    parts = [f'"""Generated by lpvcert.runtime._numba for the model {model.name!r} (sha256 {model.sha256});\n'
             f'key {key}.  The compiled controller step of lpvcert.runtime.engine, cached by numba in\n'
             f'__pycache__ beside this file.  Safe to delete (it is generated again)."""',
             "import numpy", "import numpy as np", "from numba import njit", "",
             "from lpvcert.runtime import engine as _E",
             f"from lpvcert.runtime._numba import {', '.join(_CORES)}",
             f"from lpvcert.runtime._numba import {'_now' if timed else '_no_clock'} as now",
             "" if model.scheduling else "from lpvcert.runtime._numba import _sched_none as sched1",
             f"n, m, nr, nn = {n}, {m}, {nr}, {n * n}", ""]
    parts.append("@njit(cache=True)\n" + _discretized_source("abd1", [str(s) for s in model.rho_symbols],
                                                              model.A_expr, model.B_expr, cont, Ts, order, sympy))
    if model.scheduling:
        parts.append("@njit(cache=True)\n" + _point_source("sched1", [("_x", x_names), ("_u", u_names)],
                                                            list(model.scheduling), sympy))
    parts.append("@njit(cache=True)\ndef ab_rows(V, A, B):\n    for k in range(V.shape[0]):\n"
                 "        abd1(V[k], A[k], B[k])\n")
    parts.append("@njit(cache=True)\ndef sched_rows(X, U, out):\n    for k in range(X.shape[0]):\n"
                 "        sched1(X[k], U[k], out[k])\n")
    for name in ("build", "post", "rollcost", "lqgrad", "lqbox", "steps", "run"):
        src = textwrap.dedent(inspect.getsource(globals()[f"_tpl_{name}"]))
        parts.append("@njit(cache=True)\n" + src.replace(f"def _tpl_{name}(", f"def {name}(", 1))
    return "\n\n".join(parts) + "\n"


def _lq_functions(n, m):
    """(lqbox, lqgrad, rollcost): the LQ templates compiled for the dimensions (n, m) alone, in
    memory (not cached), with the same source as in a generated module (for tests)."""
    import inspect
    import textwrap

    ns = {"np": np, "numpy": np, "n": n, "m": m, "nn": n * n, "_ratio_step": _ratio_step}
    for name in ("rollcost", "lqgrad", "lqbox"):
        src = textwrap.dedent(inspect.getsource(globals()[f"_tpl_{name}"]))
        exec(compile(src.replace(f"def _tpl_{name}(", f"def {name}(", 1), f"<lpvcert-numba {name}>", "exec"), ns)
        ns[name] = njit(ns[name])
    return ns["lqbox"], ns["lqgrad"], ns["rollcost"]


def kernel_module(model, cont, Ts, order):
    """(module, cold): the generated module of this model's step kernel, written once per
    (model, discretization, code version) into :func:`cache_dir` and imported from there;
    ``cold`` when numba's cache of it is empty (its first compilation on this machine).
    Without a writable directory the module is compiled in memory (uncached)."""
    import glob
    import hashlib
    import importlib.util
    import os
    import sys

    timed = _CACHE.get("timed")
    if timed is None:
        timed = _CACHE["timed"] = _clock_works()
    key = hashlib.sha256(repr((model.sha256, bool(cont), float(Ts), int(order), model.n, model.m, model.n_rho,
                               bool(timed), _source_stamp())).encode()).hexdigest()[:24]
    name = f"lpvcert_kernel_{key}"
    if name in sys.modules:
        return sys.modules[name], False
    d = cache_dir()
    if d is None:
        src = _module_source(model, cont, Ts, order, timed, key).replace("@njit(cache=True)", "@njit")
        mod = type(sys)(name)
        exec(compile(src, f"<{name}>", "exec"), mod.__dict__)
        sys.modules[name] = mod
        return mod, True
    path = os.path.join(d, name + ".py")
    cold = not glob.glob(os.path.join(d, "__pycache__", f"{name}.run-*.nbi"))
    mod = load_generated(name, path, lambda: _module_source(model, cont, Ts, order, timed, key))
    if mod is None:                                # not even a fresh file imports: in memory
        src = _module_source(model, cont, Ts, order, timed, key).replace("@njit(cache=True)", "@njit")
        mod = type(sys)(name)
        exec(compile(src, f"<{name}>", "exec"), mod.__dict__)
        sys.modules[name] = mod
        return mod, True
    cached = numba_cached(mod.run)
    return mod, (cold if cached is None else not cached)


def numba_cached(dispatcher):
    """Whether numba's disk cache holds compiled code of ``dispatcher`` for its present source,
    wherever numba keeps it (``__pycache__`` beside the file, or under $NUMBA_CACHE_DIR).

    Parameters
    ----------
    dispatcher : numba dispatcher
        A function decorated with ``@njit(cache=True)``.

    Returns
    -------
    bool or None
        True when the cache index is present and fresh (the source's stamp), False when it is
        missing or stale, None when it cannot be told (no cache, another numba).
    """
    try:
        return bool(dispatcher._cache._cache_file._load_index())
    except Exception:                              # numba's private cache API: best effort
        return None


END_MARK = "_LPVCERT_END"      # the last line of a generated module: END_MARK = "<module name>"


def _write_atomic(path, text):
    import os
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)                          # atomic; concurrent writers write the same text


def load_generated(name, path, source):
    """Import the generated module ``name`` from ``path``, writing it first from ``source()``
    when the file is missing; a file that does not import, or imports without ending in its
    END_MARK line (empty, truncated, or not this module), is written again from ``source()``
    and imported once more.

    Parameters
    ----------
    name : str
        The module name (also the END_MARK value its last line must assign).
    path : str
        The module file in the kernel cache directory.
    source : callable
        () -> the module's source text (without the END_MARK line; it is appended here).

    Returns
    -------
    module or None
        The module (registered in sys.modules), or None when even a freshly written file does
        not import (the caller compiles in memory).
    """
    import os
    import sys

    def text():
        return source().rstrip("\n") + f"\n\n{END_MARK} = {name!r}\n"

    if not os.path.exists(path):
        _write_atomic(path, text())
    for attempt in range(2):
        import importlib.util
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        try:
            spec.loader.exec_module(mod)
            ok = getattr(mod, END_MARK, None) == name
        except Exception:                          # a damaged file
            ok = False
        except BaseException:
            sys.modules.pop(name, None)
            raise
        if ok:
            return mod
        sys.modules.pop(name, None)
        if attempt == 0:
            try:
                _write_atomic(path, text())        # replace the damaged file by the generated one
            except OSError:
                return None
    return None


def _notice(model):
    import sys
    print(f"lpvcert: compiling the runtime kernel for {model.name} (first use, cached afterwards)...",
          file=sys.stderr, flush=True)


class NumbaKernel:
    """Drop-in for the numpy kernel: AB, schedule, build (A, B, condensed QP) fused; and the
    compiled step engine (:meth:`runner`).  The model's functions and the step kernel live in a
    generated module (:func:`kernel_module`) cached on disk, so a second process (or a second
    controller of the same model) compiles nothing."""

    name = "numba"

    def __init__(self, model):
        self.model = model
        self.n, self.m, self.n_rho = model.n, model.m, model.n_rho
        self.continuous = model.time == "continuous"
        disc = model.discretization or {}
        self.order = 1 if disc.get("method", "taylor") == "euler" else int(disc.get("order", 4))
        self.Ts = float(model.Ts or 1.0)
        self.exact = False
        self.compiled_now = False
        self._zn, self._zm = np.zeros(self.n), np.zeros(self.m)
        try:
            mod, cold = kernel_module(model, self.continuous, self.Ts, self.order)
            self._mod = mod
            self.cold = cold
            self._ab, self._sched = mod.ab_rows, mod.sched_rows
            self._check()
        except Exception as exc:  # any compile problem: the numpy kernel is used instead
            self.error = f"{type(exc).__name__}: {exc}"
            self.exact = False

    def AB(self, rho):
        """Discrete-time A(rho), B(rho) for rho (K, n_rho)."""
        rho = _c(np.atleast_2d(rho))
        A = np.empty((rho.shape[0], self.n, self.n))
        B = np.empty((rho.shape[0], self.n, self.m))
        self._ab(rho, A, B)
        return A, B

    def schedule(self, x, u):
        out = np.empty((x.shape[0], self.n_rho))
        if self.model.scheduling:
            self._sched(_c(x), _c(u), out)
        return out

    def build(self, rho, x0, Q, R, P, xs, us, Rhat2=None):
        A, B = self.AB(rho)
        track = xs is not None or us is not None
        xs_ = self._zn if xs is None else _c(xs)
        us_ = self._zm if us is None else _c(us)
        H, g, c, free, Gam = _build(A, B, _c(x0), _c(Q), _c(R), _c(P), xs_, us_, track)
        return H, g, c, free, Gam.reshape(-1, Gam.shape[2])

    def runner(self):
        """(the compiled step kernel of this model, whether it measures time)."""
        return self._mod.run, bool(_CACHE.get("timed"))

    def _check(self, samples=16, seed=0):
        rng = np.random.default_rng(seed)
        box = np.asarray(self.model.parameter_set, float).reshape(-1, 2)
        rho = rng.uniform(box[:, 0], box[:, 1], size=(samples, self.n_rho))
        if self.cold:
            _notice(self.model)
            self.compiled_now = True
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


class CompiledEngine:
    """The step of lpvcert.runtime.engine in one compiled call (see the module docstring).
    ``fast(x)`` is the bare compiled call from START at the state x; it returns the snapshot
    array of the step (result, integer state, code as the last entry).  ``direct`` is
    (kernel, leading arguments, snapshot size) for the controller's own call
    ``kernel(*args, x, snap)`` (it fills snap, returns the code) when the terminal ingredients
    are constant, else None.  ``run(entry)`` resumes a step (after an external solve) and
    serves parameter-dependent terminal ingredients; it returns the code.

    Parameters
    ----------
    kernel : NumbaKernel
        The model's compiled kernel (:meth:`NumbaKernel.runner`).
    ws : lpvcert.runtime.engine.Workspace
        The controller's workspace.
    terminal_at : callable
        terminal_at(rho, F_only=False) writes the terminal ingredients at rho into ws.
    """

    name = "numba"

    def __init__(self, kernel, ws, terminal_at):
        self.kernel = kernel
        self.ws = ws
        self.terminal_at = terminal_at
        self._run, timed = kernel.runner()
        ws.iv[_E.IV_TIMED] = int(timed)
        self._a = (ws.fbuf, ws.ibuf, ws.offsets_array, ws.tk)
        self._nsnap = ws.n_result + _E.IV_SIZE + 1
        self._scratch = np.empty(self._nsnap)     # the snapshot of a resumed call (only its code is read)
        if ws.iv[_E.IV_CONST_TERM]:
            self.fast = self._fast_const
            self.direct = (self._run, self._a + (_E.START,), self._nsnap)
        else:
            self.fast = self._fast_pd
            self.direct = None
        # compile now (not at the first step) and never online: a call with other argument
        # types raises instead of compiling (the controller passes C-contiguous float64 x)
        if not self._run.signatures:
            self._run(*self._a, _E.START, np.zeros(ws.n), self._scratch)
            self._run.disable_compile()

    def _fast_const(self, x):
        snap = np.empty(self._nsnap)
        self._run(*self._a, _E.START, x, snap)
        return snap

    def _fast_pd(self, x, entry=_E.START):
        snap = np.empty(self._nsnap)
        code = self._run(*self._a, entry, x, snap)
        if code in (_E.NEED_TERM, _E.NEED_TERM_FINISH) or (code == _E.DONE):
            code = self._resolve(code)
            return self.ws.snapshot(code)
        return snap

    def run(self, entry):
        return self._resolve(self._run(*self._a, entry, self.ws.x, self._scratch))

    def _resolve(self, code):
        ws = self.ws
        while True:
            if code == _E.NEED_TERM:                 # parameter-dependent terminal ingredients
                self.terminal_at(ws.rho[-1])
                code = self._run(*self._a, _E.BUILD, ws.x, self._scratch)
            elif code == _E.NEED_TERM_FINISH:
                self.terminal_at(ws.rhoN)
                code = self._run(*self._a, _E.FINISH2, ws.x, self._scratch)
            else:
                if code == _E.DONE and not ws.iv[_E.IV_CONST_TERM]:
                    self.terminal_at(ws.rhoN1, F_only=True)     # F(rho_{N+1}): next candidate
                return code
