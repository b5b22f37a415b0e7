"""The whole exact-qLMPC step in one compiled call: Jacobian rollouts, Riccati recursion, Armijo.

Source text exec'd into the namespace of :class:`lpvcert.runtime.exact.ExactPrediction` (with
its generated point functions ``_sch``, ``_ab``, ``_dab``, ``_dsch``, ``_hess`` and the sizes
NX, NU, NR, CONT, TS, ORDER as globals), and compiled there by numba (or run as Python).

One iteration at the iterate (U, X = rollout of f) of the NMPC problem (A.1):

* the adjoint lambda_N = 2 P (x_N - xs), lambda_i = 2 Q (x_i - xs) + J_x,i' lambda_{i+1} and
  grad_{u_i} J = 2 R (u_i - us) + J_u,i' lambda_{i+1} (lpvcert.runtime.kkt);
* the SQP subproblem (A.4) in its stage-wise (multiple-shooting) form: dx_0 = 0,
  dx_{i+1} = J_x,i dx_i + J_u,i du_i, stage Hessians blkdiag(2Q, 2R) (Gauss-Newton, (A.9)) plus,
  for Newton-SQP, M_i = d2/dz2 (lambda_{i+1}' f)(x_i, u_i), z = (x, u);
* its solution by the Riccati recursion (backward: Q_uu, Q_ux, K_i, k_i, V_i; forward:
  du_i = k_i + K_i dx_i), O(N (n^3 + n^2 m + m^3)); it equals the condensed QP step
  -H^-1 grad J of lpvcert.runtime.exact (the recursion is the block elimination of the
  condensed Hessian from its last block, so it succeeds exactly when that Hessian is positive
  definite: every Q_uu is).  When a Newton Q_uu is not positive definite the iteration uses the
  Gauss-Newton Hessian (always positive definite, R > 0);
* the Armijo backtracking line search on J along U + t dU (each trial one rollout with the
  Jacobians, kept for the next iteration when accepted).

Input bounds and the terminal set: the unconstrained step is the solution of the constrained
QP when it stays in the box and its linearized x_N in the ellipsoid (the QP is convex); when it
does not, the step returns NEED_PY and the caller runs the condensed-QP iterations instead
(nothing of the previous step's warm start has been changed then).

The point function ``_point_jac`` evaluates x+ = A(rho) x + B(rho) u of the Taylor
discretization (3.25) as x + T S(Ac) (Ac x + Bc u) by a Horner recursion on vectors, and
d/drho_j of it by the forward derivative of that recursion (vectors, not matrices).
"""
from __future__ import annotations

import numpy as np

NEED_PY = 7          # the step's code when the compiled step hands the step back to Python

STEP_SOURCE = '''
def _point_jac(x, u, jac, xn, Jx, Ju, s):
    """x+ = x + T h, h = S(Ac) z, z = Ac x + Bc u (3.25, Horner on vectors; discrete: x+ = z);
    with ``jac`` J_x = A + sum_j v_j drho_j/dx', J_u = B + sum_j v_j drho_j/du', v_j = dx+/drho_j
    (forward derivative of the vector recursion), A = I + T Ac S, B = T S Bc.  s: one flat
    scratch vector, fields at the offsets W_* (views or a tuple of arrays cost more to make
    and pass than the arithmetic here); Ac[i, j] = ab[i NX + j], Bc[i, j] = ab[NX NX + i NU + j],
    dAc_r = dab[r nab + ...] as the generated functions write them."""
    nab = NX * NX + NX * NU
    rho = s[W_RHO:W_RHO + max(NR, 1)]
    ab = s[W_AB:W_AB + nab]
    dab = s[W_DAB:W_DAB + max(NR, 1) * nab]
    dsc = s[W_DSC:W_DSC + max(NR, 1) * (NX + NU)]
    _sch(x, u, rho)
    _ab(rho, ab)
    for i in range(NX):
        acc = 0.0
        for j in range(NX):
            acc += ab[i * NX + j] * x[j]
        for j in range(NU):
            acc += ab[NX * NX + i * NU + j] * u[j]
        s[W_Z + i] = acc
        s[W_H + i] = acc
    if jac:
        _dab(rho, dab)
        _dsch(x, u, dsc)
        for r in range(NR):
            for i in range(NX):
                acc = 0.0
                for j in range(NX):
                    acc += dab[r * nab + i * NX + j] * x[j]
                for j in range(NU):
                    acc += dab[r * nab + NX * NX + i * NU + j] * u[j]
                s[W_DZ + r * NX + i] = acc
                s[W_DH + r * NX + i] = acc
    if CONT:
        for o in range(ORDER, 1, -1):
            c = TS / o
            if jac:
                # dh_j <- dz_j + c (dAc_j h + Ac dh_j)   (with the old h)
                for r in range(NR):
                    for i in range(NX):
                        acc = 0.0
                        for j in range(NX):
                            acc += dab[r * nab + i * NX + j] * s[W_H + j] + ab[i * NX + j] * s[W_DH + r * NX + j]
                        s[W_T + i] = s[W_DZ + r * NX + i] + c * acc
                    for i in range(NX):
                        s[W_DH + r * NX + i] = s[W_T + i]
            for i in range(NX):
                acc = 0.0
                for j in range(NX):
                    acc += ab[i * NX + j] * s[W_H + j]
                s[W_T + i] = s[W_Z + i] + c * acc
            for i in range(NX):
                s[W_H + i] = s[W_T + i]
        for i in range(NX):
            xn[i] = x[i] + TS * s[W_H + i]
    else:
        for i in range(NX):
            xn[i] = s[W_H + i]
    if not jac:
        return
    _ab_discrete(ab, Jx, Ju, s)
    T = TS if CONT else 1.0
    for r in range(NR):
        for i in range(NX):
            vi = T * s[W_DH + r * NX + i]
            for j in range(NX):
                Jx[i, j] += vi * dsc[r * (NX + NU) + j]
            for j in range(NU):
                Ju[i, j] += vi * dsc[r * (NX + NU) + NX + j]


def _ab_discrete(ab, A, B, s):
    """A = I + T Ac S, B = T S Bc, S = I + (T/k) Ac (I + ...) by Horner on matrices (3.25), from
    the entries ab of Ac, Bc (discrete-time models: A = Ac, B = Bc)."""
    if not CONT:
        for i in range(NX):
            for j in range(NX):
                A[i, j] = ab[i * NX + j]
            for j in range(NU):
                B[i, j] = ab[NX * NX + i * NU + j]
        return
    for i in range(NX):
        for j in range(NX):
            s[W_S + i * NX + j] = (TS / ORDER) * ab[i * NX + j] if ORDER >= 2 else 0.0
        s[W_S + i * NX + i] += 1.0
    for o in range(ORDER - 1, 1, -1):
        for i in range(NX):
            for j in range(NX):
                acc = 0.0
                for k in range(NX):
                    acc += ab[i * NX + k] * s[W_S + k * NX + j]
                s[W_T1 + i * NX + j] = (TS / o) * acc
            s[W_T1 + i * NX + i] += 1.0
        for k in range(NX * NX):
            s[W_S + k] = s[W_T1 + k]
    for i in range(NX):
        for j in range(NX):
            acc = 0.0
            for k in range(NX):
                acc += ab[i * NX + k] * s[W_S + k * NX + j]
            A[i, j] = TS * acc
        A[i, i] += 1.0
        for j in range(NU):
            acc = 0.0
            for k in range(NX):
                acc += s[W_S + i * NX + k] * ab[NX * NX + k * NU + j]
            B[i, j] = TS * acc


def _scratch_jac():
    return np.empty(W_SIZE)


def rollout_cost(x0, U, jac, X, Jx, Ju, Q, R, P, xs, us, s):
    """X[i] = x_{i+1} = f(x_i, u_i) from x0 (with ``jac`` the Jacobians at (x_i, u_i)); returns
    J = sum_{i<N} l(x_i, u_i) + (x_N - xs)' P (x_N - xs)   (A.1)."""
    N = U.shape[0]
    J = 0.0
    for i in range(N):
        xi = x0 if i == 0 else X[i - 1]
        for a in range(NX):
            for b in range(NX):
                J += (xi[a] - xs[a]) * Q[a, b] * (xi[b] - xs[b])
        for a in range(NU):
            for b in range(NU):
                J += (U[i, a] - us[a]) * R[a, b] * (U[i, b] - us[b])
        _pointj(xi, U[i], jac, X[i], Jx[i], Ju[i], s)
    for a in range(NX):
        for b in range(NX):
            J += (X[N - 1, a] - xs[a]) * P[a, b] * (X[N - 1, b] - xs[b])
    return J


def _chol_solve(A, L, rhs, out, ncol):
    """Cholesky A = L L' (NU x NU); out = A^-1 rhs (rhs (NU, ncol)); False if A is not PD."""
    for i in range(NU):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not (s > 0.0):
                    return False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
    for c in range(ncol):
        for i in range(NU):
            s = rhs[i, c]
            for k in range(i):
                s -= L[i, k] * out[k, c]
            out[i, c] = s / L[i, i]
        for i in range(NU - 1, -1, -1):
            s = out[i, c]
            for k in range(i + 1, NU):
                s -= L[k, i] * out[k, c]
            out[i, c] = s / L[i, i]
    return True


def adjoint(x0, X, U, Jx, Ju, Q, R, P, xs, us, lamS, grad):
    """lamS[i] = lambda_{i+1} of the adjoint recursion and grad J(U) (N, NU); returns |grad|_inf."""
    N = U.shape[0]
    lam = np.empty(NX)
    tmp = np.empty(NX)
    for a in range(NX):
        s = 0.0
        for b in range(NX):
            s += 2.0 * P[a, b] * (X[N - 1, b] - xs[b])
        lam[a] = s
    gmax = 0.0
    for i in range(N - 1, -1, -1):
        for a in range(NX):
            lamS[i, a] = lam[a]
        for a in range(NU):
            s = 0.0
            for b in range(NU):
                s += 2.0 * R[a, b] * (U[i, b] - us[b])
            for b in range(NX):
                s += Ju[i, b, a] * lam[b]
            grad[i, a] = s
            if abs(s) > gmax or s != s:
                gmax = abs(s) if s == s else np.inf
        if i > 0:
            for a in range(NX):
                s = 0.0
                for b in range(NX):
                    s += 2.0 * Q[a, b] * (X[i - 1, b] - xs[b]) + Jx[i, b, a] * lam[b]
                tmp[a] = s
            for a in range(NX):
                lam[a] = tmp[a]
    return gmax


def riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, use_m, Kg, kf, dU, dxN, rw):
    """The SQP step dU (N, NU) of the stage-wise subproblem (module docstring) by the Riccati
    recursion; stage Hessians blkdiag(2Q, 2R) + Mz[i] when ``use_m``; dxN the linearized
    terminal deviation.  False when a Q_uu is not positive definite."""
    V, Vn, vv, vn, AV, BV, Qxx, Qux, Quu, Lq, qu, rhs, qx = rw
    N = U.shape[0]
    for a in range(NX):
        s = 0.0
        for b in range(NX):
            V[a, b] = 2.0 * P[a, b]
            s += 2.0 * P[a, b] * (X[N - 1, b] - xs[b])
        vv[a] = s
    for i in range(N - 1, -1, -1):
        A = Jx[i]
        B = Ju[i]
        for a in range(NX):                                  # AV = A' V, BV = B' V
            for b in range(NX):
                s = 0.0
                for c in range(NX):
                    s += A[c, a] * V[c, b]
                AV[a, b] = s
        for a in range(NU):
            for b in range(NX):
                s = 0.0
                for c in range(NX):
                    s += B[c, a] * V[c, b]
                BV[a, b] = s
        for a in range(NU):
            for b in range(NU):                              # Q_uu = 2R (+ M_uu) + B' V B
                s = 2.0 * R[a, b] + (Mz[i, NX + a, NX + b] if use_m else 0.0)
                for c in range(NX):
                    s += BV[a, c] * B[c, b]
                Quu[a, b] = s
            for b in range(NX):                              # Q_ux = (M_ux) + B' V A
                s = Mz[i, NX + a, b] if use_m else 0.0
                for c in range(NX):
                    s += BV[a, c] * A[c, b]
                Qux[a, b] = s
            s = 0.0                                          # q_u = 2R (u_i - us) + B' v
            for b in range(NU):
                s += 2.0 * R[a, b] * (U[i, b] - us[b])
            for c in range(NX):
                s += B[c, a] * vv[c]
            qu[a] = s
        for a in range(NU):                                  # rhs = -[q_u | Q_ux]
            rhs[a, 0] = -qu[a]
            for b in range(NX):
                rhs[a, 1 + b] = -Qux[a, b]
        if not _chol_solve(Quu, Lq, rhs, rhs, NX + 1):
            return False
        for a in range(NU):
            kf[i, a] = rhs[a, 0]
            for b in range(NX):
                Kg[i, a, b] = rhs[a, 1 + b]
        if i == 0:
            break
        xi = X[i - 1]
        for a in range(NX):
            s = 0.0                                          # q_x = 2Q (x_i - xs) + A' v
            for b in range(NX):
                s += 2.0 * Q[a, b] * (xi[b] - xs[b])
            for c in range(NX):
                s += A[c, a] * vv[c]
            qx[a] = s
            for b in range(NX):                              # Q_xx = 2Q (+ M_xx) + A' V A
                s = 2.0 * Q[a, b] + (Mz[i, a, b] if use_m else 0.0)
                for c in range(NX):
                    s += AV[a, c] * A[c, b]
                Qxx[a, b] = s
        for a in range(NX):                                  # V = Q_xx + Q_ux' K, v = q_x + Q_ux' k
            s = qx[a]
            for c in range(NU):
                s += Qux[c, a] * kf[i, c]
            vn[a] = s
            for b in range(NX):
                s = Qxx[a, b]
                for c in range(NU):
                    s += Qux[c, a] * Kg[i, c, b]
                Vn[a, b] = s
        for a in range(NX):
            vv[a] = vn[a]
            for b in range(NX):
                V[a, b] = 0.5 * (Vn[a, b] + Vn[b, a])
    # forward: dx_0 = 0, du_i = k_i + K_i dx_i, dx_{i+1} = A_i dx_i + B_i du_i
    for a in range(NX):
        dxN[a] = 0.0
    for i in range(N):
        for a in range(NU):
            s = kf[i, a]
            for b in range(NX):
                s += Kg[i, a, b] * dxN[b]
            dU[i, a] = s
        for a in range(NX):
            s = 0.0
            for b in range(NX):
                s += Jx[i, a, b] * dxN[b]
            for b in range(NU):
                s += Ju[i, a, b] * dU[i, b]
            vn[a] = s
        for a in range(NX):
            dxN[a] = vn[a]
    return True


def _riccati_scratch():
    return (np.empty((NX, NX)), np.empty((NX, NX)), np.empty(NX), np.empty(NX), np.empty((NX, NX)),
            np.empty((NU, NX)), np.empty((NX, NX)), np.empty((NU, NX)), np.empty((NU, NU)), np.empty((NU, NU)),
            np.empty(NU), np.empty((NU, NX + 1)), np.empty(NX))


def stage_hessians(x0, X, U, lamS, Mz, hs):
    """Mz[i] = d2/dz2 (lambda_{i+1}' f)(x_i, u_i) (the second-order term of the Newton-SQP
    Hessian of the Lagrangian, Appendix A)."""
    N = U.shape[0]
    for i in range(N):
        _hess(x0 if i == 0 else X[i - 1], U[i], lamS[i], Mz[i], hs)


def sqp_step(x0, U, X, Jx, Ju, Q, R, P, xs, us, newton, ktol, lamS, grad, Mz, Kg, kf, dU, dxN, rw, hs):
    """One SQP direction at (U, X): grad J by the adjoint, the Riccati step with the Newton
    Hessian (Gauss-Newton where a Newton Q_uu is not PD).  Returns (status, |grad|_inf):
    status 2 Newton, 1 Gauss-Newton (asked for or fallen back to), 3 |grad J|_inf <= ktol (no
    step computed), 0 failed (not finite)."""
    gmax = adjoint(x0, X, U, Jx, Ju, Q, R, P, xs, us, lamS, grad)
    if not (gmax < np.inf):
        return 0, gmax
    if ktol > 0.0 and gmax <= ktol:
        return 3, gmax
    if newton:
        stage_hessians(x0, X, U, lamS, Mz, hs)
        if riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, True, Kg, kf, dU, dxN, rw):
            return 2, gmax
    if riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, False, Kg, kf, dU, dxN, rw):
        return 1, gmax
    return 0, gmax


def _clip_terminal(uN, us, Fk, xN, xs, ulo, uhi, hasF):
    for a in range(NU):
        s = us[a]
        if hasF:
            for b in range(NX):
                s += Fk[a, b] * (xN[b] - xs[b])
        uN[a] = min(max(s, ulo[a]), uhi[a])


def _inbox(v, pbox):
    for j in range(v.shape[0]):
        if not (v[j] >= pbox[j, 0] - 1e-9 and v[j] <= pbox[j, 1] + 1e-9):
            return False
    return True


def exact_step(F, I, O, wk, newton, ktol, shift):
    """One exact-qLMPC step on the runtime's workspace (lpvcert.runtime.engine: float buffer F
    with field offsets O, integer buffer I), constant terminal ingredients: the warm start
    (``shift``: U_c = [u_1..u_{N-1}, u_N], Remark 3.3; else U as given), SQP iterations to
    ws.tol / kkt tolerance ``ktol`` / iv[IV_L], the monitors of engine.finish.  wk: work
    buffer (wk[0] Gauss-Newton fallbacks, wk[1] |grad J|_inf, wk[2] line-search trials).
    Returns 0 (done), NEED_PY_ (hand back: a bound or the terminal set would be active),
    3 (a non-finite iterate: FAIL)."""
    N = (O[F_U + 1] - O[F_U]) // NU
    Nm = N * NU
    iv = I[:IV_SIZE]
    act = I[IV_SIZE:IV_SIZE + Nm]
    sc = F[O[F_sc]:O[F_sc] + SC_SIZE]
    u = F[O[F_u]:O[F_u] + NU]
    U = F[O[F_U]:O[F_U] + Nm].reshape((N, NU))
    X = F[O[F_X]:O[F_X] + N * NX].reshape((N, NX))
    rho = F[O[F_rho]:O[F_rho] + (N + 1) * NR].reshape((N + 1, NR))
    rhoN = F[O[F_rhoN]:O[F_rhoN] + NR]
    x = F[O[F_x]:O[F_x] + NX]
    xs = F[O[F_xs]:O[F_xs] + NX]
    xN1p = F[O[F_xN1p]:O[F_xN1p] + NX]
    xN1 = F[O[F_xN1]:O[F_xN1] + NX]
    us = F[O[F_us]:O[F_us] + NU]
    uNp = F[O[F_uNp]:O[F_uNp] + NU]
    uN = F[O[F_uN]:O[F_uN] + NU]
    uNc = F[O[F_uNc]:O[F_uNc] + NU]
    ulo = F[O[F_ulo]:O[F_ulo] + NU]
    uhi = F[O[F_uhi]:O[F_uhi] + NU]
    rhoN1 = F[O[F_rhoN1]:O[F_rhoN1] + NR]
    rN1p = F[O[F_rN1p]:O[F_rN1p] + NR]
    P = F[O[F_P]:O[F_P] + NX * NX].reshape((NX, NX))
    W = F[O[F_W]:O[F_W] + NX * NX].reshape((NX, NX))
    Q = F[O[F_Q]:O[F_Q] + NX * NX].reshape((NX, NX))
    AN = F[O[F_AN]:O[F_AN] + NX * NX].reshape((NX, NX))
    BN = F[O[F_BN]:O[F_BN] + NX * NU].reshape((NX, NU))
    Fk = F[O[F_F]:O[F_F] + NU * NX].reshape((NU, NX))
    Fc = F[O[F_Fc]:O[F_Fc] + NU * NX].reshape((NU, NX))
    R = F[O[F_R]:O[F_R] + NU * NU].reshape((NU, NU))
    pbox = F[O[F_pbox]:O[F_pbox] + 2 * NR].reshape((NR, 2))
    lb = F[O[F_lb]:O[F_lb] + Nm]
    ub = F[O[F_ub]:O[F_ub] + Nm]
    Up = F[O[F_Up]:O[F_Up] + Nm].reshape((N, NU))
    Uc = F[O[F_Uc]:O[F_Uc] + Nm].reshape((N, NU))
    Xp = F[O[F_Xp]:O[F_Xp] + N * NX].reshape((N, NX))
    Xc = F[O[F_Xc]:O[F_Xc] + N * NX].reshape((N, NX))
    rhof = F[O[F_rhof]:O[F_rhof] + (N + 1) * NR].reshape((N + 1, NR))
    # work arrays (layout of work_size)
    o = 4
    Jx = wk[o:o + N * NX * NX].reshape((N, NX, NX))
    o += N * NX * NX
    Ju = wk[o:o + N * NX * NU].reshape((N, NX, NU))
    o += N * NX * NU
    Jxt = wk[o:o + N * NX * NX].reshape((N, NX, NX))
    o += N * NX * NX
    Jut = wk[o:o + N * NX * NU].reshape((N, NX, NU))
    o += N * NX * NU
    Xt = wk[o:o + N * NX].reshape((N, NX))
    o += N * NX
    Ut = wk[o:o + Nm].reshape((N, NU))
    o += Nm
    dU = wk[o:o + Nm].reshape((N, NU))
    o += Nm
    grad = wk[o:o + Nm].reshape((N, NU))
    o += Nm
    lamS = wk[o:o + N * NX].reshape((N, NX))
    o += N * NX
    Mz = wk[o:o + N * (NX + NU) * (NX + NU)].reshape((N, NX + NU, NX + NU))
    o += N * (NX + NU) * (NX + NU)
    Kg = wk[o:o + N * NU * NX].reshape((N, NU, NX))
    o += N * NU * NX
    kf = wk[o:o + Nm].reshape((N, NU))
    o += Nm
    dxN = wk[o:o + NX]
    s = _scr_j()
    rw = _riccati_scratch()
    hs = _hess_scr()
    bounded = False
    for j in range(Nm):
        if lb[j] > -np.inf or ub[j] < np.inf:
            bounded = True
    use_set = iv[IV_USE_SET] != 0
    r2 = sc[SC_R2]
    # ---- START: the warm start (Remark 3.3)
    iv[IV_IT] = 0
    iv[IV_USED] = 0
    iv[IV_ACTIVE] = 0
    iv[IV_HAS_JC] = 0
    iv[IV_BAD_U] = 0
    iv[IV_QP_ITERS] = 0
    iv[IV_TERM_ITERS] = 0
    sc[SC_SOLVE] = 0.0
    sc[SC_TERM] = 0.0
    sc[SC_MU] = 0.0
    if shift:
        mm = 0.0
        for a in range(NX):
            mm = max(mm, abs(x[a] - Xp[0, a]))
        sc[SC_MISMATCH] = mm
        for i in range(N - 1):
            for a in range(NU):
                U[i, a] = Up[i + 1, a]
        for a in range(NU):
            U[N - 1, a] = uNp[a]
        _clip_terminal(uN, us, Fc, xN1p, xs, ulo, uhi, iv[IV_HAS_F] != 0)
    for i in range(N):
        for a in range(NU):
            Uc[i, a] = U[i, a]
    for a in range(NU):
        uNc[a] = uN[a]
    J = rollout_cost(x, U, True, X, Jx, Ju, Q, R, P, xs, us, s)
    for i in range(N):
        for a in range(NX):
            Xc[i, a] = X[i, a]
    if shift:
        sc[SC_JC] = J
        iv[IV_HAS_JC] = 1
    if not (J < np.inf):
        return 3
    delta = np.inf
    nfall = 0
    trials = 0
    gmax = np.inf
    it = 0
    while it < iv[IV_L]:
        st, gmax = sqp_step(x, U, X, Jx, Ju, Q, R, P, xs, us, newton, ktol, lamS, grad, Mz, Kg, kf, dU, dxN, rw,
                            hs)
        if st == 0:
            return 3
        if st == 3:
            break                                # a KKT point to ktol (SQP's own criterion)
        if newton and st == 1:
            nfall += 1
        if bounded:
            for i in range(N):
                for a in range(NU):
                    v = U[i, a] + dU[i, a]
                    if v < lb[i * NU + a] or v > ub[i * NU + a]:
                        return NEED_PY_
        if use_set:                              # the linearized x_N in the terminal set?
            tv = 0.0
            for a in range(NX):
                for b in range(NX):
                    tv += (X[N - 1, a] + dxN[a] - xs[a]) * W[a, b] * (X[N - 1, b] + dxN[b] - xs[b])
            if not (tv <= r2):
                return NEED_PY_
        slope = 0.0
        for i in range(N):
            for a in range(NU):
                slope += grad[i, a] * dU[i, a]
        t = 1.0
        while True:                              # Armijo on J (a convex combination stays in the box)
            for i in range(N):
                for a in range(NU):
                    Ut[i, a] = U[i, a] + t * dU[i, a]
            Jt = rollout_cost(x, Ut, True, Xt, Jxt, Jut, Q, R, P, xs, us, s)
            trials += 1
            if Jt <= J + 1e-4 * t * slope or t < 1e-6 or -slope <= 1e-10 * (1.0 + abs(J)):
                break
            t *= 0.5
        if not (Jt < np.inf):
            return 3
        delta = 0.0
        for i in range(N):
            for a in range(NX):
                delta = max(delta, abs(Xt[i, a] - X[i, a]))
                X[i, a] = Xt[i, a]
                for b in range(NX):
                    Jx[i, a, b] = Jxt[i, a, b]
                for b in range(NU):
                    Ju[i, a, b] = Jut[i, a, b]
            for a in range(NU):
                U[i, a] = Ut[i, a]
        J = Jt
        it += 1
        if delta <= sc[SC_TOL]:
            break
    wk[0] = nfall
    wk[1] = gmax
    wk[2] = trials
    iv[IV_IT] = it
    iv[IV_USED] = it
    sc[SC_J] = J
    sc[SC_DELTA] = delta
    _clip_terminal(uN, us, Fk, X[N - 1], xs, ulo, uhi, iv[IV_HAS_F] != 0)
    for j in range(Nm):                          # the active set of U (engine.Workspace.active_set)
        v = U[j // NU, j % NU]
        act[j] = -1 if v <= lb[j] + sc[SC_ACT_TOL] else (1 if v >= ub[j] - sc[SC_ACT_TOL] else 0)
    # ---- FINISH: the monitors of lpvcert.runtime.engine.finish
    ok = True
    for a in range(NU):
        u[a] = min(max(U[0, a], ulo[a]), uhi[a])
        ok = ok and (u[a] - u[a] == 0.0)
    if not ok:
        for a in range(NU):
            u[a] = min(max(us[a], ulo[a]), uhi[a])
        iv[IV_BAD_U] = 1
    _sch(x, U[0], rho[0])                        # the scheduling of the final prediction
    for i in range(1, N):
        _sch(X[i - 1], U[i], rho[i])
    _sch(X[N - 1], uN, rhoN)
    for j in range(NR):
        rho[N, j] = rhoN[j]
    for i in range(N):
        for j in range(NR):
            rhof[i, j] = rho[i, j]
    # x_{N+1} = A(rho_N) x_N + B(rho_N) u_N and A(rho_N), B(rho_N) themselves
    _pointj(X[N - 1], uN, True, xN1, AN, BN, s)
    _ab_into(rhoN, AN, BN, s)
    _sch(xN1, uN, rhoN1)
    if iv[IV_HAS_W]:
        tv = 0.0
        for a in range(NX):
            for b in range(NX):
                tv += (X[N - 1, a] - xs[a]) * W[a, b] * (X[N - 1, b] - xs[b])
        sc[SC_TVAL] = tv
    else:
        sc[SC_TVAL] = np.nan
    cnt = 0
    first = -1
    for k in range(N + 2):
        if k < N:
            inside = _inbox(rho[k], pbox)
        elif k == N:
            inside = _inbox(rhoN, pbox)
        else:
            inside = _inbox(rhoN1, pbox)
        if not inside:
            cnt += 1
            if first < 0:
                first = k
    for j in range(NR):
        rhof[N, j] = rhoN[j]
    iv[IV_RHO_OUT] = cnt
    iv[IV_RHO_FIRST] = first
    iv[IV_IN_P] = 1 if cnt == 0 else 0
    stage = 0.0
    for a in range(NX):
        for b in range(NX):
            stage += (x[a] - xs[a]) * Q[a, b] * (x[b] - xs[b])
    for a in range(NU):
        for b in range(NU):
            stage += (u[a] - us[a]) * R[a, b] * (u[b] - us[b])
    sc[SC_STAGE] = stage
    if iv[IV_HAVE_J]:
        margin = sc[SC_JP] - sc[SC_STAGEP] - J
        sc[SC_MARGIN] = margin
        iv[IV_COST_OK] = 1 if margin >= -sc[SC_COST_TOL] * max(1.0, sc[SC_JP]) else 0
    else:
        sc[SC_MARGIN] = np.nan
        iv[IV_COST_OK] = -1
    for i in range(N):
        for a in range(NU):
            Up[i, a] = U[i, a]
        for a in range(NX):
            Xp[i, a] = X[i, a]
    for a in range(NU):
        uNp[a] = uN[a]
    for a in range(NX):
        xN1p[a] = xN1[a]
    for j in range(NR):
        rN1p[j] = rhoN1[j]
    sc[SC_JP] = J
    sc[SC_STAGEP] = stage
    iv[IV_HAVE_PREV] = 1
    iv[IV_HAVE_J] = 1
    return 0
'''

# The discrete A(rho), B(rho) at one point for the monitors (AN, BN of the workspace): the
# qLPV map's own discretization (the scratch of _point_jac holds Ac, Bc; S is recomputed);
# for the [nonlinear] source the Jacobians at (x_N, u_N) stand in (there is no A(rho)).
AB_SOURCE_QLPV = '''
def _ab_into(r, A, B, s):
    """A(r), B(r) of the Taylor discretization (3.25) (discrete models: as written)."""
    ab = s[W_AB:W_AB + NX * NX + NX * NU]
    _ab(r, ab)
    _ab_discrete(ab, A, B, s)
'''

AB_SOURCE_NONLINEAR = '''
def _ab_into(r, A, B, s):
    return
'''

COMPILED = ("_point_jac", "_ab_discrete", "_scratch_jac", "rollout_cost", "_chol_solve", "adjoint", "riccati", "_riccati_scratch",
            "stage_hessians", "sqp_step", "_clip_terminal", "_inbox", "_ab_into", "exact_step")


def work_size(N, n, m):
    """Length of the work buffer of ``exact_step`` (its layout is written out there)."""
    return 4 + 2 * N * n * n + 2 * N * n * m + N * n + 3 * N * m + N * n + N * (n + m) ** 2 + N * m * n + N * m + n


def install(ns, source, backend):
    """Exec the step's source into ``ns`` (the namespace of an ExactPrediction, point functions
    already there) with the workspace constants of lpvcert.runtime.engine, and compile it with
    numba when ``backend`` is "numba"."""
    from . import engine as E

    for k in dir(E):
        if k.startswith(("F_", "IV_", "SC_")):
            ns[k] = getattr(E, k)
    ns["NEED_PY_"] = NEED_PY
    n, m, R1 = ns["NX"], ns["NU"], max(ns["NR"], 1)
    o = 0
    for name, size in (("RHO", R1), ("AB", n * n + n * m), ("DAB", R1 * (n * n + n * m)), ("DSC", R1 * (n + m)),
                       ("S", n * n), ("T1", n * n), ("Z", n), ("H", n), ("T", n), ("DZ", R1 * n), ("DH", R1 * n)):
        ns["W_" + name] = o                   # the flat scratch of _point_jac
        o += size
    ns["W_SIZE"] = o
    exec(compile(STEP_SOURCE, "<lpvcert.exact step>", "exec"), ns)
    exec(compile(AB_SOURCE_QLPV if source == "qlpv" else AB_SOURCE_NONLINEAR, "<lpvcert.exact ab>", "exec"), ns)
    if backend == "numba":
        import numba
        for k in COMPILED:
            ns[k] = numba.njit(ns[k])
    ns["_pointj"] = ns["_point_jac"] if source == "qlpv" else ns["_point"]
    ns["_scr_j"] = ns["_scratch_jac"] if source == "qlpv" else ns["_scratch"]
