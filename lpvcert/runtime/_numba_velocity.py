"""Compiled (numba) step of the velocity-form qLMPC (4.16): prediction, condensed QP and its
solution in one call.

Per qLMPC iteration (Figure 3.1a), at the frozen scheduling rho_i = varrho(x_i, u_i), i = 0..N:

    A_i, B_i, C_i, Ax_i, Bx_i          (4.10), the discretization of lpvcert.model.velocity
    Phi_{i+1} = A_i Phi_i,  G_{i+1} = A_i G_i + [0 .. B_i .. 0]               (xi_i = Phi_i + G_i DU)
    Px_{i+1} = Px_i + Ax_i Phi_i,  Gx_{i+1} = Gx_i + Ax_i G_i + [.. Bx_i ..]  (x_i = x_k + Px_i + Gx_i DU)
    H = I (x) 2R + 2 sum_i (C_i G_i)' W_i (C_i G_i) + 2 sum_{i<N} G_i[l:]' Q2 G_i[l:]     (4.11), (4.16a)
    g = 2 sum_i (C_i G_i)' W_i (C_i Phi_i - y_sp) + 2 sum_{i<N} G_i[l:]' Q2 Phi_i[l:]
      (both by backward recursions of the cost-to-go, see _cost_terms)
    G_N[l:] DU = -Phi_N[l:]                                                   (4.16e)
    lb - u_{k-1} <= sum_{j<=i} Du_j <= ub - u_{k-1}                            (4.16d)
    state bounds on x_1..x_N and h_c <= b linearized at the last prediction   (4.16c), (3.21)/(3.22)

(G_i is nonzero in its first i blocks of columns only; the loops use that).  The QP is solved by
the dual active-set method of Goldfarb and Idnani: the Cholesky factor of H, the unconstrained
minimizer, the equality rows (4.16e) added first and never dropped, then the most violated
inequality at a time (the violated rows of the previous active set, shifted by one stage, are
taken first: the warm start), each addition a rank-one update of J = L^-T Q and R by Givens
rotations.  It is exact to rounding on a strictly convex QP (H > 0 since R > 0); it reports
infeasible, an iteration limit or a non-positive pivot instead of returning a wrong point, and
the caller (lpvcert.runtime.velocity) then runs the numpy/DAQP step.

The model's Jacobians (Fx, Fu, Hx) and the constraint functions with their gradients are printed
from sympy into per-point functions of a generated module (lpvcert.runtime._numba helpers),
cached on disk in lpvcert.runtime._numba.cache_dir() like the state-space kernel.
"""
from __future__ import annotations

import math

import numpy as np

from ._numba import numba

if numba is not None:
    from numba import njit
else:  # pragma: no cover - without numba nothing here is used
    def njit(*a, **k):
        return (lambda f: f) if not (a and callable(a[0])) else a[0]

# reassociation and fused multiply-add (vectorized reductions); no nnan/ninf: the bounds use +-inf
_FM = {"reassoc", "contract", "nsz", "arcp"}

# result slots of the step kernel
R_STATUS, R_IT, R_DELTA, R_COST, R_VIOL, R_TV, R_QPIT, R_NACT = range(8)
# QP status codes
QP_OK, QP_INFEASIBLE, QP_MAXIT, QP_NOT_PD = 0, 1, 2, 3
QP_MESSAGES = {QP_INFEASIBLE: "infeasible", QP_MAXIT: "iteration limit", QP_NOT_PD: "H not positive definite"}


# ---------------------------------------------------------------------- model matrices (4.10)
@njit(cache=True)
def _point_matrices(Fx, Fu, Hx, cont, order, euler, linout, Ts, A, B, C, Ax, Bx, S, T, T2):
    """(4.10) at one point from the Jacobians: continuous time (4.3)/(4.4) sampled by Euler
    (4.20) or Taylor-k (S = sum_{i<=k} Ts^i Fx^(i-1)/i!), discrete time (4.8)/(4.9)."""
    nx, m = Fu.shape
    l = Hx.shape[0]
    n = l + nx
    for r in range(n):
        for c in range(n):
            A[r, c] = 0.0
        for c in range(m):
            B[r, c] = 0.0
    for r in range(l):
        for c in range(n):
            C[r, c] = 0.0
        C[r, r] = 1.0
        A[r, r] = 1.0
    for r in range(nx):
        for c in range(n):
            Ax[r, c] = 0.0
        for c in range(m):
            Bx[r, c] = 0.0
    if cont:
        for r in range(nx):
            for c in range(nx):
                S[r, c] = 0.0
                T[r, c] = 1.0 if r == c else 0.0
        for i in range(1, order + 1):
            h = Ts / i
            for r in range(nx):
                for c in range(nx):
                    S[r, c] += h * T[r, c]
            for r in range(nx):
                for c in range(nx):
                    s = 0.0
                    for q in range(nx):
                        s += T[r, q] * Fx[q, c]
                    T2[r, c] = h * s
            for r in range(nx):
                for c in range(nx):
                    T[r, c] = T2[r, c]
        for r in range(l):                                   # Hx S
            for c in range(nx):
                s = 0.0
                for q in range(nx):
                    s += Hx[r, q] * S[q, c]
                A[r, l + c] = s
        for r in range(nx):                                  # Phi = I + S Fx
            for c in range(nx):
                s = 1.0 if r == c else 0.0
                for q in range(nx):
                    s += S[r, q] * Fx[q, c]
                A[l + r, l + c] = s
            for c in range(nx):
                Ax[r, l + c] = S[r, c]
        if euler:                                            # (4.20)
            for r in range(nx):
                for c in range(m):
                    B[l + r, c] = Fu[r, c]
        else:                                                # jump, then the frozen flow
            for r in range(n):
                for c in range(m):
                    s = 0.0
                    for q in range(nx):
                        s += A[r, l + q] * Fu[q, c]
                    B[r, c] = s
            for r in range(nx):
                for c in range(m):
                    s = 0.0
                    for q in range(nx):
                        s += S[r, q] * Fu[q, c]
                    Bx[r, c] = s
    else:
        for r in range(nx):
            for c in range(nx):
                A[l + r, l + c] = Fx[r, c]
                Ax[r, l + c] = Fx[r, c]
            for c in range(m):
                B[l + r, c] = Fu[r, c]
                Bx[r, c] = Fu[r, c]
        if linout:                                           # (4.8)
            for r in range(l):
                for c in range(nx):
                    s = 0.0
                    for q in range(nx):
                        s += Hx[r, q] * Fx[q, c]
                    A[r, l + c] = s
                for c in range(m):
                    s = 0.0
                    for q in range(nx):
                        s += Hx[r, q] * Fu[q, c]
                    B[r, c] = s
        else:                                                # (4.9)
            for r in range(l):
                for c in range(nx):
                    A[r, l + c] = Hx[r, c]
                    C[r, l + c] = Hx[r, c]


# ---------------------------------------------------------------------- condensing
@njit(cache=True, fastmath=_FM)
def _condense(A, B, Ax, Bx, xi0, Phi, G, Px, Gx):
    """Phi_i, G_i, Px_i, Gx_i, i = 0..N (module docstring); G_i lives in columns < i m."""
    N1, n, _ = A.shape
    N = N1 - 1
    m = B.shape[2]
    nx = Ax.shape[1]
    nv = N * m
    for r in range(n):
        Phi[0, r] = xi0[r]
        for c in range(nv):
            G[0, r, c] = 0.0
    for r in range(nx):
        Px[0, r] = 0.0
        for c in range(nv):
            Gx[0, r, c] = 0.0
    for i in range(N):
        w = i * m
        for r in range(n):
            s = 0.0
            for q in range(n):
                s += A[i, r, q] * Phi[i, q]
            Phi[i + 1, r] = s
            for c in range(nv):
                G[i + 1, r, c] = 0.0
            for q in range(n):
                a = A[i, r, q]
                if a != 0.0:
                    for c in range(w):
                        G[i + 1, r, c] += a * G[i, q, c]
            for j in range(m):
                G[i + 1, r, w + j] = B[i, r, j]
        for r in range(nx):
            s = Px[i, r]
            for q in range(n):
                s += Ax[i, r, q] * Phi[i, q]
            Px[i + 1, r] = s
            for c in range(nv):
                Gx[i + 1, r, c] = Gx[i, r, c]
            for q in range(n):
                a = Ax[i, r, q]
                if a != 0.0:
                    for c in range(w):
                        Gx[i + 1, r, c] += a * G[i, q, c]
            for j in range(m):
                Gx[i + 1, r, w + j] += Bx[i, r, j]


@njit(cache=True, fastmath=_FM)
def _cost_terms(A, B, C, Phi, G, Q1, Q2, P, R, ysp, q2rows, H, g, Mb, Mn, MA, lam, lamn, v, W):
    """H, g and the constant c0 of (4.16a) by the backward recursions (xi_i = Phi_i + G_i DU,
    the stage weight M_i = C_i' W_i C_i + diag(0, Q2) on xi, W_i = Q1 (i < N), P (i = N)):

        Mbar_N = M_N,  Mbar_i = M_i + A_i' Mbar_{i+1} A_i
        lam_N = v_N,   lam_i = v_i + A_i' lam_{i+1},   v_i = M_i Phi_i - C_i' W_i y_sp
        H[k, j] = 2 B_k' Mbar_{k+1} G_{k+1}[:, j]  (block j <= k),  H[k, k] += 2R
        g[k] = 2 B_k' lam_{k+1}

    (G_i[:, k] = A_{i-1} .. A_{k+1} B_k collapses the sum over i); returns c0."""
    N1, n, nv = G.shape
    N = N1 - 1
    l = C.shape[1]
    m = R.shape[0]
    c0 = 0.0
    CW = np.empty((n, l))
    er = np.empty(l)
    for i in range(N, -1, -1):
        Wt = Q1 if i < N else P
        # M_i into Mn, v_i into v, and the stage's constant
        for a in range(n):
            for q in range(l):
                s = 0.0
                for r in range(l):
                    s += C[i, r, a] * Wt[r, q]
                CW[a, q] = s
        for a in range(n):
            for b in range(n):
                s = 0.0
                for q in range(l):
                    s += CW[a, q] * C[i, q, b]
                Mn[a, b] = s
            s = 0.0
            for q in range(l):
                s += CW[a, q] * ysp[q]
            v[a] = -s
        if i < N:
            for k in range(q2rows.shape[0]):
                r = q2rows[k]
                for q in range(n - l):
                    Mn[l + r, l + q] += Q2[r, q]
        for a in range(n):
            s = 0.0
            for b in range(n):
                s += Mn[a, b] * Phi[i, b]
            v[a] += s
        yc0 = 0.0                                            # ||C Phi - y_sp||_W^2 + ||dPhi||_Q2^2
        for r in range(l):
            t = -ysp[r]
            for b in range(n):
                t += C[i, r, b] * Phi[i, b]
            er[r] = t
        for r in range(l):
            for q in range(l):
                yc0 += er[r] * Wt[r, q] * er[q]
        if i < N:
            for k in range(q2rows.shape[0]):
                r = q2rows[k]
                for q in range(n - l):
                    yc0 += Phi[i, l + r] * Q2[r, q] * Phi[i, l + q]
        c0 += yc0
        if i == N:
            for a in range(n):
                lam[a] = v[a]
                for b in range(n):
                    Mb[a, b] = Mn[a, b]
        else:
            for a in range(n):                               # MA = Mbar_{i+1} A_i
                for b in range(n):
                    s = 0.0
                    for q in range(n):
                        s += Mb[a, q] * A[i, q, b]
                    MA[a, b] = s
            for a in range(n):
                s = v[a]
                for q in range(n):
                    s += A[i, q, a] * lam[q]
                lamn[a] = s
                for b in range(n):
                    t = Mn[a, b]
                    for q in range(n):
                        t += A[i, q, a] * MA[q, b]
                    Mn[a, b] = t
            # H row block i and g block i use Mbar_{i+1} (in Mb) and lam_{i+1} (in lam)
        if i < N:
            k = i
            w = (k + 1) * m
            for a in range(m):                               # W = B_k' Mbar_{k+1}
                for b in range(n):
                    s = 0.0
                    for q in range(n):
                        s += B[k, q, a] * Mb[q, b]
                    W[a, b] = s
                s = 0.0
                for q in range(n):
                    s += B[k, q, a] * lam[q]
                g[k * m + a] = 2.0 * s
                row = k * m + a
                for c in range(nv):
                    H[row, c] = 0.0
                for q in range(n):
                    wq = 2.0 * W[a, q]
                    if wq != 0.0:
                        for c in range(w):
                            H[row, c] += wq * G[k + 1, q, c]
            for a in range(m):
                for b in range(m):
                    H[k * m + a, k * m + b] += 2.0 * R[a, b]
            for a in range(n):                               # Mbar_i, lam_i for the next block
                lam[a] = lamn[a]
                for b in range(n):
                    Mb[a, b] = Mn[a, b]
    for a in range(nv):
        for b in range(a):
            H[b, a] = H[a, b]
    return c0


# ---------------------------------------------------------------------- the QP (Goldfarb-Idnani)
@njit(cache=True, fastmath=_FM)
def _chol_J(H, Lw, J):
    """H = L L' (Lw lower) and J' = L^-1 into J (the transpose of J = L^-T is stored: its
    columns are contiguous rows); False when a pivot is not positive."""
    n = H.shape[0]
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s -= Lw[j, k] * Lw[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        Lw[j, j] = d
        for i in range(j + 1, n):
            t = H[i, j]
            for k in range(j):
                t -= Lw[i, k] * Lw[j, k]
            Lw[i, j] = t / d
    # Jt = J' = L^-1 (lower): row b of Jt is column b of J = L^-T; column c of L^-1 by forward
    # substitution, kept in the scratch rows of Lw's upper part would alias: use Jt directly
    for r in range(n):                                       # row r of L^-1 from rows k < r
        for c in range(n):
            J[r, c] = 0.0
        J[r, r] = 1.0
        for k in range(r):
            a = Lw[r, k]
            if a != 0.0:
                for c in range(k + 1):
                    J[r, c] -= a * J[k, c]
        inv = 1.0 / Lw[r, r]
        for c in range(r + 1):
            J[r, c] *= inv
    return True


@njit(cache=True, fastmath=_FM)
def _gi_direction(J, Rm, q, nvec, d, z, r, nend):
    """d = J' n, z = J[:, q:] d[q:], r = R^-1 d[:q] (``J`` holds J'); returns z.n = |d[q:]|^2
    and |d|^2."""
    n = J.shape[0]
    for a in range(n):                                       # nvec[b] = 0 for b >= nend
        s = 0.0
        for b in range(nend):
            s += J[a, b] * nvec[b]
        d[a] = s
    for a in range(n):
        z[a] = 0.0
    for b in range(q, n):
        db = d[b]
        for a in range(n):
            z[a] += J[b, a] * db
    for a in range(q - 1, -1, -1):
        s = d[a]
        for b in range(a + 1, q):
            s -= Rm[a, b] * r[b]
        r[a] = s / Rm[a, a]
    zn = 0.0
    dd = 0.0
    for a in range(n):
        if a >= q:
            zn += d[a] * d[a]
        dd += d[a] * d[a]
    return zn, dd


@njit(cache=True, fastmath=_FM)
def _gi_add(J, Rm, q, d):
    """Append the constraint whose d = J' n is given: Givens rotations zero d[q+1:]."""
    n = J.shape[0]
    for j in range(n - 1, q, -1):
        b = d[j]
        if b == 0.0:
            continue
        a = d[j - 1]
        h = math.hypot(a, b)
        c, s = a / h, b / h
        d[j - 1] = h
        d[j] = 0.0
        for k in range(n):
            x1, x2 = J[j - 1, k], J[j, k]
            J[j - 1, k] = c * x1 + s * x2
            J[j, k] = -s * x1 + c * x2
    for a in range(q + 1):
        Rm[a, q] = d[a]
    return q + 1


@njit(cache=True, fastmath=_FM)
def _gi_drop(J, Rm, q, k, act, u):
    """Remove active constraint k: shift the columns of R, restore the triangle by rotations."""
    n = J.shape[0]
    for j in range(k, q - 1):
        act[j] = act[j + 1]
        u[j] = u[j + 1]
        for a in range(j + 2):
            Rm[a, j] = Rm[a, j + 1]
    for j in range(k, q - 1):
        a, b = Rm[j, j], Rm[j + 1, j]
        if b == 0.0:
            continue
        h = math.hypot(a, b)
        c, s = a / h, b / h
        for col in range(j, q - 1):
            x1, x2 = Rm[j, col], Rm[j + 1, col]
            Rm[j, col] = c * x1 + s * x2
            Rm[j + 1, col] = -s * x1 + c * x2
        for t in range(n):
            x1, x2 = J[j, t], J[j + 1, t]
            J[j, t] = c * x1 + s * x2
            J[j + 1, t] = -s * x1 + c * x2
    return q - 1


@njit(cache=True, fastmath=_FM)
def _row_value(Ci, i, x, end):
    s = 0.0
    for c in range(end):
        s += Ci[i, c] * x[c]
    return s


@njit(cache=True)
def gi_qp(H, g, E, e, Ci, lo, hi, live, warm, x, Lw, J, Rm, d, z, r, u, act, nvec, maxit, tol):
    """min 1/2 x'Hx + g'x s.t. E x = e, lo <= Ci x <= hi (rows with live = 1): the dual
    active-set method of Goldfarb and Idnani (module docstring).  ``warm`` (rows, 2) flags the
    (row, side) pairs taken first when violated (side 0: upper, 1: lower) and returns the final
    active set.  Returns (status, iterations, active inequalities); x the solution."""
    n = H.shape[0]
    meq = E.shape[0]
    nr = Ci.shape[0]
    if not _chol_J(H, Lw, J):
        return QP_NOT_PD, 0, 0
    for a in range(n):                                       # x = -H^-1 g = -J J' g
        s = 0.0
        for b in range(n):
            s += J[a, b] * g[b]
        d[a] = s
    for a in range(n):
        x[a] = 0.0
    for b in range(n):
        db = d[b]
        for a in range(n):
            x[a] -= J[b, a] * db
    q = 0
    for k in range(meq):                                     # (4.16e) first, never dropped
        s = -e[k]
        for c in range(n):
            s += E[k, c] * x[c]
        sg = -1.0 if s > 0.0 else 1.0
        for c in range(n):
            nvec[c] = sg * E[k, c]
        zn, dd = _gi_direction(J, Rm, q, nvec, d, z, r, n)
        if zn <= 1e-20 * dd:                                 # dependent on the rows already active
            if abs(s) <= tol * (1.0 + abs(e[k])):
                continue
            return QP_INFEASIBLE, 0, 0
        t = -sg * s / zn
        for c in range(n):
            x[c] += t * z[c]
        for a in range(q):
            u[a] -= t * r[a]
        u[q] = t
        act[q] = -1 - k
        q = _gi_add(J, Rm, q, d)
    neq = q
    rn = np.empty(nr)
    re = np.zeros(nr, np.int64)                              # 1 + the row's last nonzero column
    for a in range(nr):
        if live[a] == 0:
            warm[a, 0] = 0
            warm[a, 1] = 0
        nrm = 0.0
        for c in range(n):
            v = Ci[a, c]
            if v != 0.0:
                nrm += v * v
                re[a] = c + 1
        rn[a] = math.sqrt(nrm)
        if nrm == 0.0 and live[a] != 0:                      # 0 x in [lo, hi]: holds or never can
            if hi[a] < -tol or lo[a] > tol:
                return QP_INFEASIBLE, 0, 0
            live[a] = 0
            warm[a, 0] = 0
            warm[a, 1] = 0
    it = 0
    while True:
        # the most violated (row, side), the warm-start pairs first
        best, bside, bval = -1, 0, 0.0
        for pas in range(2):
            for a in range(nr):
                if live[a] == 0:
                    continue
                if pas == 0 and warm[a, 0] == 0 and warm[a, 1] == 0:
                    continue
                v = _row_value(Ci, a, x, re[a])
                nrm = rn[a]
                for b in range(2):
                    if pas == 0 and warm[a, b] == 0:
                        continue
                    bound = hi[a] if b == 0 else lo[a]
                    if not math.isfinite(bound):
                        continue
                    s = (bound - v if b == 0 else v - bound) / nrm      # a distance in x
                    if s < -tol * (1.0 + abs(bound) / nrm) and s < bval:
                        best, bside, bval = a, b, s
            if best >= 0:
                break
        if best < 0:
            break
        p, sp_ = best, bside
        sgn = -1.0 if sp_ == 0 else 1.0
        bp = -hi[p] if sp_ == 0 else lo[p]
        for c in range(n):
            nvec[c] = sgn * Ci[p, c]
        up = 0.0
        while True:
            it += 1
            if it > maxit:
                return QP_MAXIT, it, q - neq
            s = -bp
            for c in range(re[p]):
                s += nvec[c] * x[c]
            if s >= 0.0:                                     # satisfied after partial steps
                break
            zn, dd = _gi_direction(J, Rm, q, nvec, d, z, r, re[p])
            t1, kd = np.inf, -1
            rmax = 0.0
            for a in range(neq, q):
                if abs(r[a]) > rmax:
                    rmax = abs(r[a])
            for a in range(neq, q):
                if r[a] > 1e-14 * rmax and u[a] / r[a] < t1:
                    t1, kd = u[a] / r[a], a
            t2 = -s / zn if zn > 1e-20 * dd else np.inf
            t = min(t1, t2)
            if not math.isfinite(t):
                return QP_INFEASIBLE, it, q - neq
            for a in range(q):
                u[a] -= t * r[a]
            up += t
            if math.isfinite(t2):
                for c in range(n):
                    x[c] += t * z[c]
            if t2 <= t1:
                u[q] = up
                act[q] = 2 * p + sp_
                q = _gi_add(J, Rm, q, d)
                break
            q = _gi_drop(J, Rm, q, kd, act, u)
    for a in range(nr):
        warm[a, 0] = 0
        warm[a, 1] = 0
    for a in range(neq, q):
        warm[act[a] // 2, act[a] % 2] = 1
    return QP_OK, it, q - neq


# ---------------------------------------------------------------------- constraint rows
@njit(cache=True)
def _input_rows(N, m, up, ubnd, Ci, lo, hi, live):
    """(4.16d): rows i m + j, u_{k-1} + sum_{t<=i} Du_t in [lb, ub]."""
    nv = N * m
    for i in range(N):
        for j in range(m):
            a = i * m + j
            for c in range(nv):
                Ci[a, c] = 0.0
            for t in range(i + 1):
                Ci[a, t * m + j] = 1.0
            lo[a] = ubnd[j, 0] - up[j] if math.isfinite(ubnd[j, 0]) else -np.inf
            hi[a] = ubnd[j, 1] - up[j] if math.isfinite(ubnd[j, 1]) else np.inf
            live[a] = 1 if (math.isfinite(ubnd[j, 0]) or math.isfinite(ubnd[j, 1])) else 0


@njit(cache=True)
def _finish_rows(Ci, lo, hi, live, a0, a1):
    """Rows no Du can move (all-zero coefficients) are dropped (numpy path: the same)."""
    nv = Ci.shape[1]
    for a in range(a0, a1):
        nz = False
        for c in range(nv):
            if Ci[a, c] != 0.0:
                nz = True
                break
        if not nz:
            live[a] = 0


@njit(cache=True, fastmath=_FM)
def _trajectory(C, Phi, G, Px, Gx, x0, DU, XI, X, Y):
    """XI = Phi + G DU, X = x0 + Px + Gx DU, Y = C XI."""
    N1, n, nv = G.shape
    nx = Px.shape[1]
    l = C.shape[1]
    for i in range(N1):
        for r in range(n):
            s = Phi[i, r]
            for c in range(nv):
                s += G[i, r, c] * DU[c]
            XI[i, r] = s
        for r in range(nx):
            s = x0[r] + Px[i, r]
            for c in range(nv):
                s += Gx[i, r, c] * DU[c]
            X[i, r] = s
        for r in range(l):
            s = 0.0
            for q in range(n):
                s += C[i, r, q] * XI[i, q]
            Y[i, r] = s


@njit(cache=True, fastmath=_FM)
def _quad_cost(H, g, c0, DU):
    nv = DU.shape[0]
    J = c0
    for a in range(nv):
        s = 0.0
        for b in range(nv):
            s += H[a, b] * DU[b]
        J += (0.5 * s + g[a]) * DU[a]
    return J


# ---------------------------------------------------------------------- templates of the generated module
# (copied into the generated module, where jac1, consx, consy are the model's functions)
def _tpl_matrices(Xs, Us, sidx, iv, fv, Fxw, Fuw, Hxw, A, B, C, Ax, Bx, S, T, T2, rho, xu, flat):
    N1, nx = Xs.shape
    m = Us.shape[1]
    l = C.shape[1]
    cont, order, euler, linout = iv[3], iv[4], iv[5], iv[6]
    for i in range(N1):
        for a in range(nx):
            xu[a] = Xs[i, a]
        for a in range(m):
            xu[nx + a] = Us[i, a]
        for a in range(sidx.shape[0]):
            rho[a] = xu[sidx[a]]
        jac1(rho, flat)
        o = 0
        for r in range(nx):
            for c in range(nx):
                Fxw[r, c] = flat[o]
                o += 1
        for r in range(nx):
            for c in range(m):
                Fuw[r, c] = flat[o]
                o += 1
        for r in range(l):
            for c in range(nx):
                Hxw[r, c] = flat[o]
                o += 1
        _point_matrices(Fxw, Fuw, Hxw, cont, order, euler, linout, fv[0],
                        A[i], B[i], C[i], Ax[i], Bx[i], S, T, T2)
    return 0


def _tpl_nonlinear_rows(Xlin, Ylin, x0, C, Phi, G, Px, Gx, cupx, cupy, sb, xbnd, Ci, lo, hi, live, a0,
                        hx, Jx, hy, Jy):
    """(4.16c) rows from a0: state bounds (sb: the bounded states), then consx, consy (3.22)."""
    N = Xlin.shape[0]
    nv = Ci.shape[1]
    nx = Xlin.shape[1]
    l = Ylin.shape[1]
    n = Phi.shape[1]
    a = a0
    for k in range(sb.shape[0]):
        j = sb[k]
        for i in range(N):
            for c in range(nv):
                Ci[a, c] = Gx[i + 1, j, c]
            base = x0[j] + Px[i + 1, j]
            lo[a] = xbnd[j, 0] - base
            hi[a] = xbnd[j, 1] - base
            live[a] = 1
            a += 1
    ncx = cupx.shape[0]
    for i in range(N):
        if ncx:
            consx(Xlin[i], hx, Jx)
        for k in range(ncx):
            r = a + k * N + i
            b = cupx[k] - hx[k]
            base = 0.0
            for q in range(nx):
                b += Jx[k, q] * Xlin[i, q]
                base += Jx[k, q] * (x0[q] + Px[i + 1, q])
            for c in range(nv):
                s = 0.0
                for q in range(nx):
                    s += Jx[k, q] * Gx[i + 1, q, c]
                Ci[r, c] = s
            lo[r] = -np.inf
            hi[r] = b - base
            live[r] = 1
    a += ncx * N
    ncy = cupy.shape[0]
    for i in range(N):
        if ncy:
            consy(Ylin[i], hy, Jy)
        for k in range(ncy):
            r = a + k * N + i
            b = cupy[k] - hy[k]
            base = 0.0
            for q in range(l):
                b += Jy[k, q] * Ylin[i, q]
                cp = 0.0
                for t in range(n):
                    cp += C[i + 1, q, t] * Phi[i + 1, t]
                base += Jy[k, q] * cp
            for c in range(nv):
                s = 0.0
                for q in range(l):
                    cg = 0.0
                    for t in range(n):
                        cg += C[i + 1, q, t] * G[i + 1, t, c]
                    s += Jy[k, q] * cg
                Ci[r, c] = s
            lo[r] = -np.inf
            hi[r] = b - base
            live[r] = 1
    a += ncy * N
    return a


def _tpl_violation(X, Y, cupx, cupy, hx, Jx, hy, Jy):
    """Largest h_c - b over the predicted x_1..x_N / y_1..y_N (exact h_c), at least 0."""
    v = 0.0
    N1 = X.shape[0]
    for i in range(1, N1):
        if cupx.shape[0]:
            consx(X[i], hx, Jx)
            for k in range(cupx.shape[0]):
                v = max(v, hx[k] - cupx[k])
        if cupy.shape[0]:
            consy(Y[i], hy, Jy)
            for k in range(cupy.shape[0]):
                v = max(v, hy[k] - cupy[k])
    return v


def _tpl_step(xi, x, up, ysp, DU, Xs, Ylin0, Q1, Q2, P, R, q2rows, ubnd, xbnd, sb, cupx, cupy, sidx,
              iv, fv, res, warm, A, B, C, Ax, Bx, Phi, G, Px, Gx, H, g, E, e, Ci, lo, hi, live, XI, X, Y,
              Us, Ylin, new, Mb, Mn, MA, lam, lamn, vv, Wm, Fxw, Fuw, Hxw, S, T, T2, rho, xu, flat, hx, Jx, hy, Jy,
              Lw, J, Rm, d, z, r, u, act, nvec):
    """One step of lpvcert.runtime.velocity.VelocityController (the qLMPC iterations of
    Figure 3.1a on (4.16)); res: status, iterations, delta, cost, violation, |delta x_N|, QP
    iterations, active rows.  A QP that does not finish returns its status (the caller then
    runs the numpy/DAQP step)."""
    N1, nx = Xs.shape
    N = N1 - 1
    m = up.shape[0]
    l = ysp.shape[0]
    nv = N * m
    L, maxit = iv[2], iv[7]
    tol = fv[1]
    qtol = fv[2]
    for i in range(N):
        for j in range(m):
            Us[i, j] = (Us[i - 1, j] if i else up[j]) + DU[i * m + j]
        for j in range(l):
            Ylin[i, j] = Ylin0[i, j]
    for j in range(m):
        Us[N, j] = Us[N - 1, j]
    delta = np.inf
    c0 = 0.0
    qpit = 0
    nact = 0
    it = 0
    for it in range(1, L + 1):
        _tpl_matrices(Xs, Us, sidx, iv, fv, Fxw, Fuw, Hxw, A, B, C, Ax, Bx, S, T, T2, rho, xu, flat)
        _condense(A, B, Ax, Bx, xi, Phi, G, Px, Gx)
        c0 = _cost_terms(A, B, C, Phi, G, Q1, Q2, P, R, ysp, q2rows, H, g, Mb, Mn, MA, lam, lamn, vv, Wm)
        for k in range(nx):                                  # (4.16e)
            for c in range(nv):
                E[k, c] = G[N, l + k, c]
            e[k] = -Phi[N, l + k]
        _input_rows(N, m, up, ubnd, Ci, lo, hi, live)
        a1 = _tpl_nonlinear_rows(Xs[1:], Ylin, x, C, Phi, G, Px, Gx, cupx, cupy, sb, xbnd, Ci, lo, hi, live,
                                 N * m, hx, Jx, hy, Jy)
        _finish_rows(Ci, lo, hi, live, 0, a1)
        st, k_it, nact = gi_qp(H, g, E, e, Ci, lo, hi, live, warm, new, Lw, J, Rm, d, z, r, u, act, nvec,
                               maxit, qtol)
        qpit += k_it
        if st != QP_OK:
            res[R_STATUS] = st
            res[R_IT] = it
            return st
        delta = 0.0
        for c in range(nv):
            delta = max(delta, abs(new[c] - DU[c]))
            DU[c] = new[c]
        _trajectory(C, Phi, G, Px, Gx, x, DU, XI, X, Y)
        for i in range(N1):
            for j in range(nx):
                Xs[i, j] = X[i, j]
        for i in range(N):
            for j in range(l):
                Ylin[i, j] = Y[i + 1, j]
            for j in range(m):
                Us[i, j] = (Us[i - 1, j] if i else up[j]) + DU[i * m + j]
        for j in range(m):
            Us[N, j] = Us[N - 1, j]
        if delta <= tol:
            break
    tv = 0.0
    for j in range(nx):
        tv = max(tv, abs(XI[N, l + j]))
    res[R_STATUS] = QP_OK
    res[R_IT] = it
    res[R_DELTA] = delta
    res[R_COST] = _quad_cost(H, g, c0, DU)
    res[R_VIOL] = _tpl_violation(X, Y, cupx, cupy, hx, Jx, hy, Jy)
    res[R_TV] = tv
    res[R_QPIT] = qpit
    res[R_NACT] = nact
    return QP_OK


_CORES = ("_point_matrices", "_condense", "_cost_terms", "gi_qp", "_input_rows", "_finish_rows",
          "_trajectory", "_quad_cost", "QP_OK", "R_STATUS", "R_IT", "R_DELTA", "R_COST", "R_VIOL", "R_TV",
          "R_QPIT", "R_NACT")


# ---------------------------------------------------------------------- the generated module
def _stamp():
    import hashlib
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256(numba.__version__.encode())
    for f in ("_numba_velocity.py", "_numba.py"):
        with open(os.path.join(here, f), "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()


def _function_source(name, arg, names, entries, sympy):
    """``name(arg, _out)`` writing entries at one point, or a stub for no entries."""
    from ._numba import _point_source

    if not entries:
        return f"def {name}(_v, _out, _J):\n    return 0\n"
    return _point_source(name, [("_v", names)], entries, sympy)


def _cons_source(name, constraints, names, sympy):
    """``name(v, h, J)``: h_c(v) and dh_c/dv of the given constraints at one point."""
    from ._numba import _point_source

    if not constraints:
        return f"def {name}(_v, _h, _J):\n    return 0\n"
    syms = [sympy.Symbol(s) for s in names]
    entries = [c.expr for c in constraints]
    for c in constraints:
        entries += list(sympy.Matrix([c.expr]).jacobian(syms))
    src = _point_source(name + "_flat", [("_v", names)], entries, sympy)
    nc, nv = len(constraints), len(names)
    wrap = ["@njit(cache=True)", f"def {name}(_v, _h, _J):", f"    _f = np.empty({nc + nc * nv})",
            f"    {name}_flat(_v, _f)"]
    for k in range(nc):
        wrap.append(f"    _h[{k}] = _f[{k}]")
        for j in range(nv):
            wrap.append(f"    _J[{k}, {j}] = _f[{nc + k * nv + j}]")
    wrap.append("    return 0")
    return "@njit(cache=True)\n" + src + "\n\n\n" + "\n".join(wrap) + "\n"


def module_source(model, cons_x, cons_y, key):
    """Text of the generated module: jac1 (the flattened Fx, Fu, Hx at rho), consx, consy, and
    the templates above as compiled functions."""
    import inspect
    import textwrap

    import sympy

    Fx, Fu, Hx = model.jacobian_exprs
    entries = list(Fx) + list(Fu) + list(Hx)
    parts = [f'"""Generated by lpvcert.runtime._numba_velocity for the velocity model {model.name!r} '
             f'(sha256 {model.sha256}); key {key}.\nSafe to delete (it is generated again)."""',
             "import numpy", "import numpy as np", "from numba import njit", "",
             f"from lpvcert.runtime._numba_velocity import {', '.join(_CORES)}",
             "from lpvcert.runtime._numba import _lpv_sincq", ""]
    parts.append("@njit(cache=True)\n" + _function_source("jac1", "_rho", [str(s) for s in model.rho_symbols],
                                                          entries, sympy))
    parts.append(_cons_source("consx", cons_x, list(model.states), sympy) if cons_x else
                 "@njit(cache=True)\n" + _cons_source("consx", [], [], sympy))
    parts.append(_cons_source("consy", cons_y, list(model.outputs), sympy) if cons_y else
                 "@njit(cache=True)\n" + _cons_source("consy", [], [], sympy))
    for name in ("matrices", "nonlinear_rows", "violation", "step"):
        src = textwrap.dedent(inspect.getsource(globals()[f"_tpl_{name}"]))
        src = src.replace("_tpl_", "")
        parts.append("@njit(cache=True)\n" + src)
    return "\n\n".join(parts) + "\n"


def velocity_module(model, cons_x, cons_y):
    """(module, cold): the generated module of this model and constraint selection, written
    once into lpvcert.runtime._numba.cache_dir() and imported from there (numba caches its
    compilation beside it); in memory when no directory is writable."""
    import glob
    import hashlib
    import importlib.util
    import os
    import sys

    from ._numba import cache_dir

    key = hashlib.sha256(repr((model.sha256, [c.name for c in cons_x], [c.name for c in cons_y],
                               _stamp())).encode()).hexdigest()[:24]
    name = f"lpvcert_velocity_{key}"
    if name in sys.modules:
        return sys.modules[name], False
    dirn = cache_dir()
    if dirn is None:
        src = module_source(model, cons_x, cons_y, key).replace("@njit(cache=True)", "@njit")
        mod = type(sys)(name)
        exec(compile(src, f"<{name}>", "exec"), mod.__dict__)
        sys.modules[name] = mod
        return mod, True
    path = os.path.join(dirn, name + ".py")
    if not os.path.exists(path):
        src = module_source(model, cons_x, cons_y, key)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as fh:
            fh.write(src)
        os.replace(tmp, path)
    cold = not glob.glob(os.path.join(dirn, "__pycache__", f"{name}.step-*.nbi"))
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return mod, cold


# ---------------------------------------------------------------------- the workspace
class VelocityKernel:
    """The compiled step of one velocity-form controller: the generated module, preallocated
    arrays and the warm-start active set.

    Parameters
    ----------
    model : lpvcert.model.velocity.VelocityModel
        The velocity model (4.10).
    constraints : list of NonlinearConstraint
        The imposed constraints (4.16c), in qLPV form (3.22).
    horizon, iterations : int
        N and the qLMPC iteration limit L.
    tol : float
        The iteration stop max |DU^l - DU^(l-1)| <= tol.
    Q1, Q2, R, P : ndarray
        The weights of (4.16a).

    Attributes ``exact`` (the compiled functions agree with the model layer) and ``error``
    (why not) are set at construction; a kernel that is not exact is not used.
    """

    def __init__(self, model, constraints, horizon, iterations, tol, Q1, Q2, R, P):
        self.model, self.N = model, int(horizon)
        self.exact, self.error, self.cold = False, None, False
        cons_x = [c for c in constraints if c.on == "states"]
        cons_y = [c for c in constraints if c.on != "states"]
        self.cons_x, self.cons_y = cons_x, cons_y
        nx, m, l, N = model.nx, model.m, model.l, self.N
        n, nv = l + nx, N * m
        xb = np.asarray(model.state_bounds, float)
        sb = np.array([j for j in range(nx) if np.isfinite(xb[j]).any()], np.int64)
        self.blocks = [("inputs", N * m)] + [("states", N)] * len(sb) + [("cons", N)] * (len(cons_x) + len(cons_y))
        nrow = N * m + N * (len(sb) + len(cons_x) + len(cons_y))
        disc = model.discretization or {}
        cont = model.time == "continuous"
        euler = cont and disc.get("method") == "euler"
        order = 1 if (not cont or euler) else int(disc.get("order", 4))
        self.iv = np.array([N, m, int(iterations), int(cont), order, int(euler),
                            int(bool(model.linear_output)), 50 * (nrow + nv)], np.int64)
        self.fv = np.array([float(model.Ts), float(tol), 1e-9])
        idx = {s: i for i, s in enumerate(list(model.states) + list(model.inputs))}
        self.sidx = np.array([idx[p] for p in model.parameters], np.int64)
        q2 = np.asarray(Q2, float)
        self.fixed = (np.ascontiguousarray(Q1, float), np.ascontiguousarray(q2), np.ascontiguousarray(P, float),
                      np.ascontiguousarray(R, float),
                      np.array([r for r in range(nx) if np.any(q2[r] != 0)], np.int64),
                      np.ascontiguousarray(model.input_bounds, float), np.ascontiguousarray(xb), sb,
                      np.array([c.upper for c in cons_x], float), np.array([c.upper for c in cons_y], float),
                      self.sidx, self.iv, self.fv)
        self.res = np.zeros(8)
        self.warm = np.zeros((nrow, 2), np.int8)
        self._src = None
        z = np.zeros
        self.work = (z((N + 1, n, n)), z((N + 1, n, m)), z((N + 1, l, n)), z((N + 1, nx, n)), z((N + 1, nx, m)),
                     z((N + 1, n)), z((N + 1, n, nv)), z((N + 1, nx)), z((N + 1, nx, nv)),
                     z((nv, nv)), z(nv), z((nx, nv)), z(nx), z((nrow, nv)), z(nrow), z(nrow), z(nrow, np.int64),
                     z((N + 1, n)), z((N + 1, nx)), z((N + 1, l)), z((N + 1, m)), z((N, l)), z(nv),
                     z((n, n)), z((n, n)), z((n, n)), z(n), z(n), z(n), z((m, n)), z((nx, nx)), z((nx, m)), z((l, nx)),
                     z((nx, nx)), z((nx, nx)), z((nx, nx)), z(len(self.sidx)), z(nx + m),
                     z(nx * nx + nx * m + l * nx), z(len(cons_x)), z((len(cons_x), nx)), z(len(cons_y)),
                     z((len(cons_y), l)), z((nv, nv)), z((nv, nv)), z((nv, nv)), z(nv), z(nv), z(nv), z(nv),
                     z(nv, np.int64), z(nv))
        try:
            self.mod, self.cold = velocity_module(model, cons_x, cons_y)
            self._check()
        except Exception as exc:  # any generation/compile problem: the numpy path is used
            self.exact = False
            self.error = f"{type(exc).__name__}: {exc}".splitlines()[0]

    # ---- self-check against the model layer
    def _check(self, samples=12, seed=0):
        mdl = self.model
        rng = np.random.default_rng(seed)
        box = np.asarray(mdl.parameter_set, float)
        lo, hi = np.where(np.isfinite(box[:, 0]), box[:, 0], -1.0), np.where(np.isfinite(box[:, 1]), box[:, 1], 1.0)
        rho = rng.uniform(lo, hi, size=(samples, len(self.sidx)))
        Fx, Fu, Hx = mdl.jacobians(rho)
        ref = np.hstack([Fx.reshape(samples, -1), Fu.reshape(samples, -1), Hx.reshape(samples, -1)])
        out = np.empty(ref.shape[1])
        err, scale = 0.0, max(1.0, float(np.nanmax(np.abs(ref))))
        for k in range(samples):
            self.mod.jac1(rho[k], out)
            err = max(err, float(np.max(np.abs(out - ref[k]))))
        for cons, width, fn in ((self.cons_x, mdl.nx, self.mod.consx), (self.cons_y, mdl.l, self.mod.consy)):
            if not cons:
                continue
            V = rng.normal(size=(samples, width))
            h, J = np.empty(len(cons)), np.empty((len(cons), width))
            for k in range(samples):
                fn(V[k], h, J)
                for j, c in enumerate(cons):
                    hf, jf = c.functions()
                    e = max(abs(float(hf(V[k])[0, 0]) - h[j]), float(np.max(np.abs(jf(V[k])[0, 0] - J[j]))))
                    err = max(err, e / max(1.0, abs(h[j]), float(np.max(np.abs(J[j])))))
        self.check_error = err
        self.exact = bool(err <= 1e-10 * scale)
        if not self.exact:
            self.error = f"disagrees with the model layer by {err:.3g}"

    # ---- the step
    def shift(self):
        """The warm-start active set of the next step: stage i takes stage i+1's flags."""
        if self._src is None:
            src, o = [], 0
            for kind, rows in self.blocks:
                per = rows // self.N
                for r in range(rows):
                    stage, j = (r // per, r % per) if kind == "inputs" else (r, 0)
                    nxt = (stage + 1) * per + j if kind == "inputs" else r + 1
                    src.append(o + nxt if stage + 1 < self.N else len(self.warm))
                o += rows
            self._src = np.array(src, np.int64)
            self._pad = np.zeros((len(self.warm) + 1, 2), np.int8)
        self._pad[:-1] = self.warm
        self.warm[:] = self._pad[self._src]

    def reset(self):
        """Forget the warm-start active set."""
        self.warm[:] = 0

    def step(self, xi, x, u_prev, y_sp, DU, Xs, Ylin0):
        """The qLMPC iterations of one step in one compiled call.

        Parameters
        ----------
        xi, x, u_prev, y_sp : ndarray
            The velocity state xi_k, the state x_k, u_{k-1} and the set point.
        DU : ndarray (N m,)
            The warm start (Step I); overwritten by the solution.
        Xs : ndarray (N + 1, nx)
            The states of the first scheduling; overwritten by the predicted states.
        Ylin0 : ndarray (N, l)
            The outputs at which output constraints are linearized in the first iteration.

        Returns
        -------
        status : int
            QP_OK, or the status of the QP that did not finish.
        res : ndarray
            status, iterations, delta, cost, violation, |delta x_N|, QP iterations, active rows.
        XI, X, Y : ndarray
            The predicted xi, x, y (views into the workspace; copy to keep).
        """
        w = self.work
        Q1, Q2, P, R, q2rows, ub, xb, sb, cx, cy, sidx, iv, fv = self.fixed
        st = self.mod.step(xi, x, u_prev, y_sp, DU, Xs, Ylin0, Q1, Q2, P, R, q2rows, ub, xb, sb, cx, cy, sidx,
                           iv, fv, self.res, self.warm, *w)
        return int(st), self.res, w[17], w[18], w[19]
