"""The whole exact-qLMPC step in one compiled call: Jacobian rollouts, Riccati recursion, Armijo.

Source text (:func:`step_source`) that goes into the generated module of an
:class:`lpvcert.runtime.exact.ExactPrediction` (with its generated point functions ``_sch``,
``_ab``, ``_dab``, ``_dsch``, ``_hess`` and the sizes NX, NU, NR, CONT, TS, ORDER as globals):
written to the kernel cache directory and compiled there by numba with its disk cache (or run
as Python).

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

Input bounds: the box QP of each iteration is solved by a primal-dual active-set iteration
on the same recursion (:func:`box_riccati`: the active inputs held at their bounds, their
multipliers from the stage-wise gradient Q_uu du + Q_ux dx + q_u).  The terminal set: the box
QP's solution is that of the QP with the ellipsoid when its linearized x_N lies in the ellipsoid
(the QP is convex, the condensed path's test (x_N - xs)' W (x_N - xs) <= 1); when it does not,
the QP with the ellipsoid is solved on the same recursion (:func:`terminal_riccati`; the QP
of the Lagrangian has terminal weight P + mu W, the multiplier mu > 0 solves t = r2 =
(1 - soc_margin)^2, complementarity): per working set (held inputs at their bounds) x_N(mu) is
a rational function of mu through the n x n matrix M = G_F H_FF^-1 G_F' (the sensitivity of x_N
to a terminal linear term, n linear passes over the factorization: :func:`sensitivities`), so
t(mu) = r2 is a secular equation in n terms solved to rounding without further QPs
(:func:`secular_root`), its point checked against the box and the bound multipliers' signs
(the KKT conditions of the convex QP) and the working set corrected until they hold
(:func:`terminal_secular`); after an iteration with the set active the next one tries that
working set first (one factorization).  The step is taken in full, as the condensed path does.
The previous multiplier search (:func:`terminal_rf`: a bracketed regula falsi over box QPs of
the Lagrangian) is the fallback when the secular path fails other than by a certified
infeasibility.  Only when both fail (the box and the ellipsoid do not meet) or the box QP's
active set does not settle in 50 rounds the step returns NEED_PY and the caller runs the
condensed-QP iterations with the runtime's terminal-set solve (and its fallbacks) instead (the
previous step's solution, which the warm start shifts, has not been changed then).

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
    dAc_r = dab[r nab + ...] as the generated functions write them.  The products with Ac, Bc
    and their derivatives are the generated straight-line _sp_* functions (structural zeros and
    ones of the model's matrices left out)."""
    nab = NX * NX + NX * NU
    rho = s[W_RHO:W_RHO + max(NR, 1)]
    ab = s[W_AB:W_AB + nab]
    dab = s[W_DAB:W_DAB + max(NR, 1) * nab]
    dsc = s[W_DSC:W_DSC + max(NR, 1) * (NX + NU)]
    _sch(x, u, rho)
    if jac:
        _abdab(rho, s[W_AB:W_DAB + max(NR, 1) * nab])     # ab, dab in one (W_DAB = W_AB + nab)
        _dsch(x, u, dsc)
    else:
        _ab(rho, ab)
    _sp_z(ab, dab, x, u, s, jac)                      # z, h = z (and dz_r, dh_r = dz_r)
    if CONT:
        for o in range(ORDER, 1, -1):
            _sp_horner(ab, dab, s, TS / o, jac)       # dh_r <- dz_r + c (dAc_r h + Ac dh_r); h <- z + c Ac h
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
    for k in range(NX * NX):
        s[W_S + k] = 0.0
    for i in range(NX):
        s[W_S + i * NX + i] = 1.0
    if ORDER >= 2:
        _sp_as(ab, s, TS / ORDER)                     # S = I + (T/k) Ac I
    for o in range(ORDER - 1, 1, -1):
        _sp_as(ab, s, TS / o)                         # S <- I + (T/o) Ac S
    _sp_jab(ab, s, A, B)                              # A = I + T Ac S, B = T S Bc


def _scratch_jac():
    return np.empty(W_SIZE)


def rollout_cost(x0, U, jac, X, Jx, Ju, Q, R, P, xs, us, s):
    """X[i] = x_{i+1} = f(x_i, u_i) from x0 (with ``jac`` the Jacobians at (x_i, u_i)); returns
    J = sum_{i<N} l(x_i, u_i) + (x_N - xs)' P (x_N - xs)   (A.1).  The two cases are separate
    functions (the point function inlined with ``jac`` a constant: no Jacobian code in the
    rollout without them)."""
    if jac:
        return _rollout_jac(x0, U, X, Jx, Ju, Q, R, P, xs, us, s)
    return _rollout_val(x0, U, X, Jx, Ju, Q, R, P, xs, us, s)


def _rollout_jac(x0, U, X, Jx, Ju, Q, R, P, xs, us, s):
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
        _pointj(xi, U[i], True, X[i], Jx[i], Ju[i], s)
    for a in range(NX):
        for b in range(NX):
            J += (X[N - 1, a] - xs[a]) * P[a, b] * (X[N - 1, b] - xs[b])
    return J


def _rollout_val(x0, U, X, Jx, Ju, Q, R, P, xs, us, s):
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
        _pointj(xi, U[i], False, X[i], Jx[i], Ju[i], s)
    for a in range(NX):
        for b in range(NX):
            J += (X[N - 1, a] - xs[a]) * P[a, b] * (X[N - 1, b] - xs[b])
    return J


def _chol_solve(A, L, rhs, nf, ncol):
    """Cholesky of the leading nf x nf block of A (= L L'), rhs[:nf, :ncol] <- A^-1 rhs in place;
    False if that block is not positive definite."""
    for i in range(nf):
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
        for i in range(nf):
            s = rhs[i, c]
            for k in range(i):
                s -= L[i, k] * rhs[k, c]
            rhs[i, c] = s / L[i, i]
        for i in range(nf - 1, -1, -1):
            s = rhs[i, c]
            for k in range(i + 1, nf):
                s -= L[k, i] * rhs[k, c]
            rhs[i, c] = s / L[i, i]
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


def riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, use_m, fix, cv, Kg, kf, dU, dxN, gq, rw):
    """The SQP step dU (N, NU) of the stage-wise subproblem (module docstring) by the Riccati
    recursion, the inputs with fix[i, a] != 0 held at du_i,a = cv[i, a] (the active bounds of
    the box QP); stage Hessians blkdiag(2Q, 2R) + Mz[i] when ``use_m``.  Outputs: dxN the
    linearized terminal deviation, gq = the QP's gradient H dU + g (zero on the free inputs; on
    the held ones the bound multipliers, by the envelope argument: Q_uu du + Q_ux dx + q_u at
    each stage).  False when a (free-input block of) Q_uu is not positive definite."""
    V, Vn, vv, vn, AV, BV, Qxx, Qux, Quu, Lq, qu, rhs, qx, Af, Qus, Qxs, qus = rw
    N = U.shape[0]
    idx = np.empty(NU, np.int64)
    for a in range(NX):
        s = 0.0
        for b in range(NX):
            V[a, b] = 2.0 * P[a, b]
            s += 2.0 * P[a, b] * (X[N - 1, b] - xs[b])
        vv[a] = s
    for i in range(N - 1, -1, -1):
        A = Jx[i]
        B = Ju[i]
        for c in range(NX):                                  # AV = V A, BV = B' V (V symmetric)
            for b in range(NX):
                s = 0.0
                for d in range(NX):
                    s += V[c, d] * A[d, b]
                AV[c, b] = s
            for a in range(NU):
                s = 0.0
                for d in range(NX):
                    s += V[c, d] * B[d, a]
                BV[a, c] = s
        for a in range(NU):
            for b in range(NU):                              # Q_uu = 2R (+ M_uu) + B' V B
                s = 2.0 * R[a, b] + (Mz[i, NX + a, NX + b] if use_m else 0.0)
                for c in range(NX):
                    s += BV[a, c] * B[c, b]
                Quu[a, b] = s
                Qus[i, a, b] = s
            for b in range(NX):                              # Q_ux = (M_ux) + B' V A
                s = Mz[i, NX + a, b] if use_m else 0.0
                for c in range(NX):
                    s += BV[a, c] * A[c, b]
                Qux[a, b] = s
                Qxs[i, a, b] = s
            s = 0.0                                          # q_u = 2R (u_i - us) + B' v
            for b in range(NU):
                s += 2.0 * R[a, b] * (U[i, b] - us[b])
            for c in range(NX):
                s += B[c, a] * vv[c]
            qu[a] = s
            qus[i, a] = s
        if NU == 1:                                          # one input: held, or K = -Q_ux / Q_uu
            if fix[i, 0] != 0:
                kf[i, 0] = cv[i, 0]
                for b in range(NX):
                    Kg[i, 0, b] = 0.0
            else:
                if not (Quu[0, 0] > 0.0):
                    return False
                w = 1.0 / Quu[0, 0]
                kf[i, 0] = -qu[0] * w
                for b in range(NX):
                    Kg[i, 0, b] = -Qux[0, b] * w
        else:
            nf = 0                                           # the free inputs of the stage
            for a in range(NU):
                if fix[i, a] == 0:
                    idx[nf] = a
                    nf += 1
            for p in range(nf):                              # Q_uu,FF du_F = -(q_u,F + Q_uu,FC c + Q_ux,F dx)
                a = idx[p]
                for q in range(nf):
                    Af[p, q] = Quu[a, idx[q]]
                s = -qu[a]
                for b in range(NU):
                    if fix[i, b] != 0:
                        s -= Quu[a, b] * cv[i, b]
                rhs[p, 0] = s
                for b in range(NX):
                    rhs[p, 1 + b] = -Qux[a, b]
            if nf > 0 and not _chol_solve(Af, Lq, rhs, nf, NX + 1):
                return False
            for a in range(NU):
                kf[i, a] = cv[i, a]
                for b in range(NX):
                    Kg[i, a, b] = 0.0
            for p in range(nf):
                a = idx[p]
                kf[i, a] = rhs[p, 0]
                for b in range(NX):
                    Kg[i, a, b] = rhs[p, 1 + b]
        if i == 0:
            break
        xi = X[i - 1]
        # V = Q_xx + Q_ux' K, v = q_x + Q_ux' k: the free rows of K solve Q_uu,FF K_F = -Q_ux,F
        # (the held rows of K are 0), so K' Q_ux + K' Q_uu K = 0 and K' (q_u + Q_uu k) = 0
        for a in range(NX):
            s = 2.0 * (Q[a, 0] * (xi[0] - xs[0]))            # q_x = 2Q (x_i - xs) + A' v + Q_ux' k
            for b in range(1, NX):
                s += 2.0 * Q[a, b] * (xi[b] - xs[b])
            for c in range(NX):
                s += A[c, a] * vv[c]
            for c in range(NU):
                s += Qux[c, a] * kf[i, c]
            vn[a] = s
            for b in range(a, NX):                           # Q_xx = 2Q (+ M_xx) + A' V A
                s = 2.0 * Q[a, b] + (Mz[i, a, b] if use_m else 0.0)
                for c in range(NX):
                    s += A[c, a] * AV[c, b]
                for c in range(NU):
                    s += Qux[c, a] * Kg[i, c, b]
                Vn[a, b] = s
        for a in range(NX):
            vv[a] = vn[a]
            for b in range(a, NX):
                V[a, b] = Vn[a, b]
                V[b, a] = Vn[a, b]
    # forward: dx_0 = 0, du_i = k_i + K_i dx_i, dx_{i+1} = A_i dx_i + B_i du_i; gq_i
    for a in range(NX):
        dxN[a] = 0.0
    for i in range(N):
        for a in range(NU):
            s = kf[i, a]
            for b in range(NX):
                s += Kg[i, a, b] * dxN[b]
            dU[i, a] = s
        for a in range(NU):
            if fix[i, a] == 0:
                gq[i, a] = 0.0
                continue
            s = qus[i, a]
            for b in range(NU):
                s += Qus[i, a, b] * dU[i, b]
            for b in range(NX):
                s += Qxs[i, a, b] * dxN[b]
            gq[i, a] = s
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


def box_riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, use_m, lb, ub, fix, cv, Kg, kf, dU, dxN, gq, rw, maxit):
    """The box QP min model(dU) s.t. lb <= U + dU <= ub (convex) by a primal-dual active-set
    iteration on the Riccati recursion: hold the active inputs at their bounds, solve, fix the
    free inputs that leave the box at the violated bound and free the held ones whose multiplier
    has the wrong sign, until nothing changes (then primal and dual feasibility and
    complementarity hold: the QP's KKT point).  ``fix`` comes in as the initial guess (inputs
    on a bound).  Returns 1 solved, 0 not positive definite, -1 no convergence in maxit."""
    N = U.shape[0]
    for it in range(maxit):
        for i in range(N):
            for a in range(NU):
                j = i * NU + a
                cv[i, a] = (lb[j] - U[i, a]) if fix[i, a] < 0 else ((ub[j] - U[i, a]) if fix[i, a] > 0 else 0.0)
        if not riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, use_m, fix, cv, Kg, kf, dU, dxN, gq, rw):
            return 0
        gsc = 0.0
        for i in range(N):
            for a in range(NU):
                gsc = max(gsc, abs(gq[i, a]))
        gtol = 1e-12 * (1.0 + gsc)
        single = it >= 10                    # after 10 rounds one change at a time (the worst; no cycling)
        changed = False
        worst = 0.0
        wi = -1
        wv = 0
        for i in range(N):
            for a in range(NU):
                j = i * NU + a
                v = U[i, a] + dU[i, a]
                scale = 1e-12 * (1.0 + abs(U[i, a]))
                new = fix[i, a]
                size = 0.0
                if fix[i, a] == 0:
                    if v < lb[j] - scale:
                        new, size = -1, lb[j] - v
                    elif v > ub[j] + scale:
                        new, size = 1, v - ub[j]
                elif (fix[i, a] < 0 and gq[i, a] < -gtol) or (fix[i, a] > 0 and gq[i, a] > gtol):
                    new, size = 0, abs(gq[i, a]) / (1.0 + gsc)
                if new != fix[i, a]:
                    changed = True
                    if single:
                        if size > worst:
                            worst, wi, wv = size, j, new
                    else:
                        fix[i, a] = new
        if not changed:
            return 1
        if single:
            fix[wi // NU, wi % NU] = wv
    return -1


def _riccati_scratch(N):
    return _riccati_views(np.empty(_riccati_size(N)), N)


def _riccati_size(N):
    return 3 * NX * NX + 3 * NX + 2 * NX * NX + 2 * NU * NX + 3 * NU * NU + NU + NU * (NX + 1) + N * NU * (NU + NX + 1)


def _riccati_views(w, N):
    """The scratch of :func:`riccati` as views of one vector w (no allocation per step)."""
    o = 0
    V = w[o:o + NX * NX].reshape((NX, NX))
    o += NX * NX
    Vn = w[o:o + NX * NX].reshape((NX, NX))
    o += NX * NX
    vv = w[o:o + NX]
    o += NX
    vn = w[o:o + NX]
    o += NX
    AV = w[o:o + NX * NX].reshape((NX, NX))
    o += NX * NX
    BV = w[o:o + NU * NX].reshape((NU, NX))
    o += NU * NX
    Qxx = w[o:o + NX * NX].reshape((NX, NX))
    o += NX * NX
    Qux = w[o:o + NU * NX].reshape((NU, NX))
    o += NU * NX
    Quu = w[o:o + NU * NU].reshape((NU, NU))
    o += NU * NU
    Lq = w[o:o + NU * NU].reshape((NU, NU))
    o += NU * NU
    qu = w[o:o + NU]
    o += NU
    rhs = w[o:o + NU * (NX + 1)].reshape((NU, NX + 1))
    o += NU * (NX + 1)
    qx = w[o:o + NX]
    o += NX
    Af = w[o:o + NU * NU].reshape((NU, NU))
    o += NU * NU
    Qus = w[o:o + N * NU * NU].reshape((N, NU, NU))
    o += N * NU * NU
    Qxs = w[o:o + N * NU * NX].reshape((N, NU, NX))
    o += N * NU * NX
    qus = w[o:o + N * NU].reshape((N, NU))
    return (V, Vn, vv, vn, AV, BV, Qxx, Qux, Quu, Lq, qu, rhs, qx, Af, Qus, Qxs, qus)


def stage_hessians(x0, X, U, lamS, Mz):
    """Mz[i] = d2/dz2 (lambda_{i+1}' f)(x_i, u_i) (the second-order term of the Newton-SQP
    Hessian of the Lagrangian, Appendix A)."""
    N = U.shape[0]
    hs = _hess_scr()
    for i in range(N):
        _hess(x0 if i == 0 else X[i - 1], U[i], lamS[i], Mz[i], hs)


def sqp_step(x0, U, X, Jx, Ju, Q, R, P, xs, us, newton, ktol, lb, ub, bounded, fix, cv, lamS, grad, Mz, Kg, kf,
             dU, dxN, gq, rw, boxit):
    """One SQP direction at (U, X): grad J by the adjoint, the step of the QP with the Newton
    Hessian (Gauss-Newton where a Newton Q_uu is not PD) by the Riccati recursion, with the box
    by :func:`box_riccati` when ``bounded``.  Returns (status, r) with r the KKT residual
    |U - clip(U - grad J, lb, ub)|_inf (lpvcert.runtime.kkt): status 2 Newton, 1 Gauss-Newton
    (asked for or fallen back to), 3 r <= ktol (no step computed), 0 failed (not finite),
    -1 the box QP did not settle (hand back).  ``boxit`` the box QP's round limit; 0: no
    active-set iteration, the recursion with the inputs of ``fix`` held at their bounds (the
    guessed working set of :func:`terminal_secular`'s warm start)."""
    gmax = adjoint(x0, X, U, Jx, Ju, Q, R, P, xs, us, lamS, grad)
    if not (gmax < np.inf):
        return 0, gmax
    if bounded:
        gmax = 0.0
        N = U.shape[0]
        for i in range(N):
            for a in range(NU):
                j = i * NU + a
                gmax = max(gmax, abs(U[i, a] - min(max(U[i, a] - grad[i, a], lb[j]), ub[j])))
    if ktol > 0.0 and gmax <= ktol:
        return 3, gmax
    if newton:
        stage_hessians(x0, X, U, lamS, Mz)
    for use_m in (True, False):
        if use_m and not newton:
            continue
        if bounded and boxit > 0:
            st = box_riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, use_m, lb, ub, fix, cv, Kg, kf, dU, dxN, gq, rw,
                             boxit)
            if st < 0:
                return -1, gmax
            ok = st == 1
        elif bounded:
            _held(U, lb, ub, fix, cv)
            ok = riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, use_m, fix, cv, Kg, kf, dU, dxN, gq, rw)
        else:
            ok = riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, use_m, fix, cv, Kg, kf, dU, dxN, gq, rw)
        if ok:
            return (2 if use_m else 1), gmax
    return 0, gmax


def _held(U, lb, ub, fix, cv):
    """cv: the held inputs' steps to their bounds (du = lb - u or ub - u), 0 for the free ones."""
    N = U.shape[0]
    for i in range(N):
        for a in range(NU):
            j = i * NU + a
            cv[i, a] = (lb[j] - U[i, a]) if fix[i, a] < 0 else ((ub[j] - U[i, a]) if fix[i, a] > 0 else 0.0)


def _tval(xN, xs, W):
    """(x_N - xs)' W (x_N - xs)."""
    tv = 0.0
    for a in range(NX):
        for b in range(NX):
            tv += (xN[a] - xs[a]) * W[a, b] * (xN[b] - xs[b])
    return tv


def _mu_solve(mu, x0, X, U, Jx, Ju, Q, R, P, Pm, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg, kf, dU, dxN,
              gq, rw, xNl):
    """The (box) QP of the iteration with the terminal cost of the Lagrangian,
    (x_N - xs)' (P + mu W) (x_N - xs) (the multiplier mu of the ellipsoid), on the Riccati
    recursion; returns t = (x_N - xs)' W (x_N - xs) at its linearized x_N, or -1 on failure."""
    N = U.shape[0]
    for a in range(NX):
        for b in range(NX):
            Pm[a, b] = P[a, b] + mu * W[a, b]
    if bounded:
        ok = box_riccati(x0, X, U, Jx, Ju, Q, R, Pm, xs, us, Mz, use_m, lb, ub, fix, cv, Kg, kf, dU, dxN, gq, rw,
                         50) == 1
    else:
        ok = riccati(x0, X, U, Jx, Ju, Q, R, Pm, xs, us, Mz, use_m, fix, cv, Kg, kf, dU, dxN, gq, rw)
    if not ok:
        return -1.0
    for a in range(NX):
        xNl[a] = X[N - 1, a] + dxN[a]
    t = _tval(xNl, xs, W)
    return t if t == t else -1.0


def terminal_rf(x0, X, U, Jx, Ju, Q, R, P, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg, kf, dU, dxN,
                gq, rw, r2):
    """The iteration's QP with the terminal ellipsoid (the fallback of :func:`terminal_riccati`),
    min model(dU) s.t. the box and
    t(dU) = (x_N - xs)' W (x_N - xs) <= r2 (x_N linearized), when the box QP's x_N lies outside:
    the QP is convex, so its solution minimizes the Lagrangian at the multiplier mu > 0 with
    t(mu) = r2 (complementarity), t(mu) nonincreasing (the derivative of the concave dual
    function).  mu by the Illinois (regula falsi) iteration on h(mu) = 1/sqrt(t) - 1/sqrt(r2)
    (almost linear in mu) in a bracket found by growing mu (at most 15 times tenfold; failed
    when t stops falling: the box and the ellipsoid do not meet); every evaluation is the box QP of
    :func:`_mu_solve`, warm-started by the previous active set.  Ends on the feasible side:
    t in [r2 (1 - 1e-12), r2], or the bracket narrower than 1e-14 mu.  Returns (status, mu,
    evaluations): status 1 solved (dU, dxN, fix hold the solution), 0 failed."""
    Pm = np.empty((NX, NX))
    xNl = np.empty(NX)
    sr = 1.0 / np.sqrt(r2)
    trP = 0.0
    trW = 0.0
    for a in range(NX):
        trP += P[a, a]
        trW += W[a, a]
    if not (trW > 0.0 and trP > 0.0 and r2 > 0.0):
        return 0, 0.0, 0
    lo, hlo = 0.0, -1.0                      # h(0) < 0: the box QP's x_N is outside
    t = _mu_solve(0.0, x0, X, U, Jx, Ju, Q, R, P, Pm, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg, kf, dU,
                  dxN, gq, rw, xNl)
    nev = 1
    if not (t > 0.0):
        return 0, 0.0, nev
    hlo = 1.0 / np.sqrt(t) - sr
    if hlo >= 0.0:
        return 1, 0.0, nev
    hi = trP / trW
    hhi = 0.0
    while True:                              # the bracket: h(hi) >= 0
        t = _mu_solve(hi, x0, X, U, Jx, Ju, Q, R, P, Pm, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg, kf, dU,
                      dxN, gq, rw, xNl)
        nev += 1
        if not (t >= 0.0):
            return 0, 0.0, nev
        h = (1.0 / np.sqrt(t) - sr) if t > 0.0 else np.inf
        if h >= 0.0:
            hhi = h
            break
        if h <= hlo + 1e-12 * abs(hlo) or nev > 16:
            return 0, 0.0, nev               # t no longer falls: the box and the ellipsoid do not meet
        lo, hlo = hi, h
        hi *= 10.0
    if t >= r2 * (1.0 - 1e-12):
        return 1, hi, nev
    side = 0
    last_hi = True
    for _ in range(200):
        if hi - lo <= 1e-14 * hi:
            break
        if hhi < np.inf:
            mu = hi - hhi * (hi - lo) / (hhi - hlo)  # regula falsi
            if not (mu > lo and mu < hi):
                mu = 0.5 * (lo + hi)
        else:
            mu = 0.5 * (lo + hi)
        t = _mu_solve(mu, x0, X, U, Jx, Ju, Q, R, P, Pm, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg, kf, dU,
                      dxN, gq, rw, xNl)
        nev += 1
        if not (t >= 0.0):
            return 0, 0.0, nev
        h = (1.0 / np.sqrt(t) - sr) if t > 0.0 else np.inf
        if h >= 0.0:
            hi, hhi = mu, h
            last_hi = True
            if t >= r2 * (1.0 - 1e-12):
                return 1, mu, nev
            if side == 1:
                hlo *= 0.5                       # Illinois: the retained end's value halved
            side = 1
        else:
            lo, hlo = mu, h
            last_hi = False
            if side == -1:
                hhi *= 0.5
            side = -1
    if not last_hi:                          # end on the feasible side
        t = _mu_solve(hi, x0, X, U, Jx, Ju, Q, R, P, Pm, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg, kf, dU,
                      dxN, gq, rw, xNl)
        nev += 1
        if not (t >= 0.0 and t <= r2 * (1.0 + 1e-9)):
            return 0, 0.0, nev
    return 1, hi, nev


def _chol_lower(A, L):
    """L lower triangular with L L' = A (n x n, NX); False if A is not positive definite."""
    for i in range(NX):
        for j in range(NX):
            L[i, j] = 0.0
    for j in range(NX):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not (s > 0.0):
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, NX):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    return True


def _eig_sym(T, V, lam):
    """T = V diag(lam) V' by cyclic Jacobi rotations (T: symmetric NX x NX, overwritten); the
    eigenvalues clamped at 0 (T is positive semidefinite, rounding may not be)."""
    for i in range(NX):
        for j in range(NX):
            V[i, j] = 1.0 if i == j else 0.0
    for sweep in range(50):
        off = 0.0
        dia = 0.0
        for i in range(NX):
            dia += T[i, i] * T[i, i]
            for j in range(i + 1, NX):
                off += T[i, j] * T[i, j]
        if off <= 1e-32 * dia or off == 0.0:
            break
        for p in range(NX):
            for q in range(p + 1, NX):
                apq = T[p, q]
                if apq == 0.0:
                    continue
                theta = (T[q, q] - T[p, p]) / (2.0 * apq)
                tt = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                cc = 1.0 / np.sqrt(tt * tt + 1.0)
                ss = tt * cc
                for k in range(NX):                      # T <- J' T J, V <- V J
                    akp = T[k, p]
                    akq = T[k, q]
                    T[k, p] = cc * akp - ss * akq
                    T[k, q] = ss * akp + cc * akq
                for k in range(NX):
                    apk = T[p, k]
                    aqk = T[q, k]
                    T[p, k] = cc * apk - ss * aqk
                    T[q, k] = ss * apk + cc * aqk
                for k in range(NX):
                    vkp = V[k, p]
                    vkq = V[k, q]
                    V[k, p] = cc * vkp - ss * vkq
                    V[k, q] = ss * vkp + cc * vkq
    for i in range(NX):
        lam[i] = max(T[i, i], 0.0)


def sensitivities(Jx, Ju, Kg, fix, rw, SU, Sg, Sx, wm):
    """The sensitivities of the working set's LQ solution (the factorization :func:`riccati` left
    in rw, Kg for the held set ``fix``) to a terminal linear term: the solution with the
    terminal gradient v_N + ell (ell in R^n, everything else unchanged) is dU + SU ell,
    dx_N + Sx ell, and the held inputs' multipliers gq + Sg ell.  The n columns e_j of ell by one
    linear backward pass (V_i = (A_i + B_i K_i)' V_{i+1}, V_N = I; k_i = -Q_uu,FF^-1 B_F' V_{i+1},
    held rows 0) and one forward pass (D_0 = 0, du_i = k_i + K_i D_i, D_{i+1} = A_i D_i + B_i du_i):
    the factorization is not changed, only linear terms.  Sx = -G_F H_FF^-1 G_F' (symmetric,
    negative semidefinite; G_F the free inputs' columns of Gamma_N).  wm: scratch (3, NX, NX).
    False when a free block of Q_uu is not positive definite."""
    V, Vn, vv, vn, AV, BV, Qxx, Qux, Quu, Lq, qu, rhs, qx, Af, Qus, Qxs, qus = rw
    N = Jx.shape[0]
    Vm = wm[0]
    Vt = wm[1]
    du = wm[2]
    idx = np.empty(NU, np.int64)
    for a in range(NX):
        for c in range(NX):
            Vm[a, c] = 1.0 if a == c else 0.0
    for i in range(N - 1, -1, -1):
        A = Jx[i]
        B = Ju[i]
        for a in range(NU):                              # B' V_{i+1}: the stage's linear u-term
            for c in range(NX):
                s = 0.0
                for d in range(NX):
                    s += B[d, a] * Vm[d, c]
                Sg[i, a, c] = s
        if NU == 1:
            if fix[i, 0] != 0:
                for c in range(NX):
                    SU[i, 0, c] = 0.0
            else:
                w = 1.0 / Qus[i, 0, 0]
                for c in range(NX):
                    SU[i, 0, c] = -Sg[i, 0, c] * w
        else:
            nf = 0
            for a in range(NU):
                if fix[i, a] == 0:
                    idx[nf] = a
                    nf += 1
            for p in range(nf):
                a = idx[p]
                for q in range(nf):
                    Af[p, q] = Qus[i, a, idx[q]]
                for c in range(NX):
                    rhs[p, c] = -Sg[i, a, c]
            if nf > 0 and not _chol_solve(Af, Lq, rhs, nf, NX):
                return False
            for a in range(NU):
                for c in range(NX):
                    SU[i, a, c] = 0.0
            for p in range(nf):
                for c in range(NX):
                    SU[i, idx[p], c] = rhs[p, c]
        if i == 0:
            break
        for a in range(NX):                              # V_i = A' V_{i+1} + Q_ux' k_i
            for c in range(NX):
                s = 0.0
                for d in range(NX):
                    s += A[d, a] * Vm[d, c]
                for b in range(NU):
                    s += Qxs[i, b, a] * SU[i, b, c]
                Vt[a, c] = s
        for a in range(NX):
            for c in range(NX):
                Vm[a, c] = Vt[a, c]
    for a in range(NX):
        for c in range(NX):
            Sx[a, c] = 0.0
    for i in range(N):
        A = Jx[i]
        B = Ju[i]
        for a in range(NU):
            for c in range(NX):
                s = SU[i, a, c]
                for b in range(NX):
                    s += Kg[i, a, b] * Sx[b, c]
                du[a, c] = s
        for a in range(NU):                              # held: Q_uu du + Q_ux dx + B' v
            if fix[i, a] == 0:
                for c in range(NX):
                    Sg[i, a, c] = 0.0
            else:
                for c in range(NX):
                    s = Sg[i, a, c]
                    for b in range(NU):
                        s += Qus[i, a, b] * du[b, c]
                    for b in range(NX):
                        s += Qxs[i, a, b] * Sx[b, c]
                    Sg[i, a, c] = s
        for a in range(NU):
            for c in range(NX):
                SU[i, a, c] = du[a, c]
        for a in range(NX):
            for c in range(NX):
                s = 0.0
                for b in range(NX):
                    s += A[a, b] * Sx[b, c]
                for b in range(NU):
                    s += B[a, b] * du[b, c]
                Vt[a, c] = s
        for a in range(NX):
            for c in range(NX):
                Sx[a, c] = Vt[a, c]
    return True


def secular_root(lam, g, r2, mub):
    """The working set's multiplier: mu >= 0 with t(mu) = sum_k g_k^2 / (1 + 2 (mu - mub) lam_k)^2
    = r2 (the secular equation about the factorization at mub, lam >= 0), by Newton on
    phi = 1/sqrt(t) - 1/sqrt(r2), concave and increasing right of the pole, so Newton from the
    left of the root climbs to it monotonically (phi is nearly linear).  Returns 0.0 when
    t(0) <= r2 and -1.0 when t stays above r2 (the working set cannot reach the set)."""
    lmax = 0.0
    for k in range(NX):
        lmax = max(lmax, lam[k])
    tinf = 0.0
    for k in range(NX):
        if not (lam[k] > 1e-13 * lmax):
            tinf += g[k] * g[k]
    if not (lmax > 0.0) or tinf >= r2:
        return -1.0
    rr = 1.0 / np.sqrt(r2)
    d = -mub                                             # from mu = 0 when it is right of the pole
    if not (1.0 + 2.0 * d * lmax > 0.0):
        d = -0.5 * (1.0 - 1e-9) / lmax
    for it in range(100):
        t = 0.0
        dt = 0.0
        for k in range(NX):
            w = 1.0 / (1.0 + 2.0 * d * lam[k])
            q = g[k] * g[k] * w * w
            t += q
            dt -= 4.0 * lam[k] * q * w
        if t <= r2:
            break
        if not (dt < 0.0):
            return -1.0
        st = np.sqrt(t)
        step = (1.0 / st - rr) / (0.5 * dt / (t * st))
        if not (step > 1e-16 * (abs(d) + mub)) or not (step < np.inf):
            break                                        # at the rounding floor of the root
        d += step
    return max(mub + d, 0.0)


def _no_meet(U, dU, gq, fix, lb, ub, SU, Sg, L, Vq, lam, g, fv, ell):
    """Does the working set (a box-QP solution at mub, its secular equation without a root)
    prove that the box and the ellipsoid do not meet?  As mu -> inf its point tends to
    dU + SU L sum_{lam_k > 0} V_k g_k / lam_k (finite: the null directions of T = L'ML leave the
    free inputs), where t stays >= |f_inf|^2 >= r2, f_inf = sum_{lam_k = 0} V_k g_k; the held
    inputs' multipliers grow like 2 mu Sg L f_inf.  If that limit point is in the box and every
    growing (else the limit) multiplier has the right sign, the working set is optimal for every
    large mu, so t(mu) >= r2 for all mu (t is nonincreasing): the QP is infeasible.  Otherwise
    the working set changes at a larger mu (False)."""
    N = U.shape[0]
    lmax = 0.0
    for k in range(NX):
        lmax = max(lmax, lam[k])
    for r in range(NX):                                  # fv = L f_inf, ell = L (finite limit)
        s0 = 0.0
        s1 = 0.0
        for k in range(NX):
            if lam[k] > 1e-13 * lmax:
                w = g[k] / lam[k]
                for p in range(r + 1):
                    s1 += L[r, p] * Vq[p, k] * w
            else:
                for p in range(r + 1):
                    s0 += L[r, p] * Vq[p, k] * g[k]
        fv[r] = s0
        ell[r] = s1
    for i in range(N):
        for a in range(NU):
            j = i * NU + a
            if fix[i, a] == 0:
                v = U[i, a] + dU[i, a]
                sc = abs(U[i, a]) + abs(dU[i, a])
                for c in range(NX):
                    v += SU[i, a, c] * ell[c]
                    sc += abs(SU[i, a, c] * ell[c])
                if v < lb[j] - 1e-9 * (1.0 + sc) or v > ub[j] + 1e-9 * (1.0 + sc):
                    return False
            else:
                grow = 0.0
                gs = 0.0
                fin = gq[i, a]
                fs = abs(fin)
                for c in range(NX):
                    grow += Sg[i, a, c] * fv[c]
                    gs += abs(Sg[i, a, c] * fv[c])
                    fin += Sg[i, a, c] * ell[c]
                    fs += abs(Sg[i, a, c] * ell[c])
                sg = -1.0 if fix[i, a] < 0 else 1.0       # right sign: sg * multiplier <= 0
                if abs(grow) > 1e-9 * gs:
                    if sg * grow > 0.0:
                        return False
                elif sg * fin > 1e-9 * (1.0 + fs):
                    return False
    return True


def _box_kkt(U, dU, gq, fix, lb, ub):
    """Is the recursion's solution (dU, the held inputs' multipliers gq) the box QP's: the free
    inputs in the box, the held ones' multipliers of the right sign (tolerances of
    :func:`terminal_secular`)?"""
    N = U.shape[0]
    gsc = 0.0
    for i in range(N):
        for a in range(NU):
            if fix[i, a] != 0:
                gsc = max(gsc, abs(gq[i, a]))
    gtol = 1e-10 * (1.0 + gsc)
    for i in range(N):
        for a in range(NU):
            j = i * NU + a
            if fix[i, a] == 0:
                v = U[i, a] + dU[i, a]
                tolp = 1e-11 * (1.0 + abs(U[i, a]) + abs(dU[i, a]))
                if v < lb[j] - tolp or v > ub[j] + tolp:
                    return False
            elif (fix[i, a] < 0 and gq[i, a] < -gtol) or (fix[i, a] > 0 and gq[i, a] > gtol):
                return False
    return True


def terminal_secular(x0, X, U, Jx, Ju, Q, R, P, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg, kf, dU, dxN,
                     gq, rw, r2, maxr, guess, tact):
    """The iteration's QP with the terminal ellipsoid, min model(dU) s.t. the box and
    t(dU) = (x_N - xs)' W (x_N - xs) <= r2 (x_N linearized), by a secular equation per working
    set on the Riccati factorization.  On entry dU, dxN, gq, fix and the factorization in rw, Kg
    are the box QP's solution at mu = 0 (t > r2).  For a fixed working set (held inputs at their
    bounds) the QP with terminal weight P + mu W has x_N(mu) - xs = (I + 2 (mu - mub) M W)^-1
    (x_N(mub) - xs) about a factorization at mub, M = G_F H_FF^-1 G_F' (:func:`sensitivities`: n
    linear passes, the factorization unchanged); with W = L L' and T = L' M L = V diag(lam) V',
    L'(x_N(mu) - xs) = V diag(1 / (1 + 2 (mu - mub) lam)) V' L'(x_N(mub) - xs), so t(mu) = r2 is
    a secular equation in n terms (:func:`secular_root`, to rounding, no QP); then
    dU(mu) = dU(mub) + SU ell, ell = 2 (mu - mub) W (x_N(mu) - xs), and the held inputs'
    multipliers likewise.  If that point is in the box and every held input's multiplier has
    the right sign it is the QP's KKT point (convex: the optimum, unique); otherwise the free
    inputs outside the box are held and the held ones with a wrong multiplier freed, and (at
    most 3 times, a primal-dual active-set step) the recursion with weight P + mu W is
    factored on that working set and the secular equation solved again; after that the box QP
    of the Lagrangian at mu (:func:`box_riccati`) gives the next working set and
    factorization, with a bracket [lo, hi] of mu from those true box-QP solves (t > r2 at lo,
    t <= r2 at hi) keeping every trial inside (bisection when the root leaves it, tenfold
    growth before hi is known).  ``guess``: on entry fix is only a guessed working set (the previous
    solution's, the set active there) and rw its factorization at mu = 0 (:func:`sqp_step`
    with boxit = 0); it is used only when its point at mu = 0 is the box QP's solution (in the
    box, the bound multipliers' signs right) with t > tact (the set active by the caller's
    test), and then its secular root is taken when its point satisfies the KKT conditions;
    otherwise the box QP at mu = 0 is solved first and, when its x_N has t <= tact, returned
    as it is (status 2).  Returns (status, mu,
    factorizations): 1 solved (dU, dxN, fix hold the solution), 2 (``guess`` only) the set
    inactive, dU, dxN, fix the box QP's solution, -1 the box and the ellipsoid do not meet (the
    limit of a working set, :func:`_no_meet`), 0 failed otherwise (not positive definite, a box
    QP that did not settle, maxr rounds)."""
    N = U.shape[0]
    L = np.empty((NX, NX))
    if not _chol_lower(W, L):
        return 0, 0.0, 0
    trP = 0.0
    trW = 0.0
    for a in range(NX):
        trP += P[a, a]
        trW += W[a, a]
    if not (trW > 0.0 and trP > 0.0 and r2 > 0.0):
        return 0, 0.0, 0
    SU = np.empty((N, NU, NX))
    Sg = np.empty((N, NU, NX))
    Sx = np.empty((NX, NX))
    wm = np.empty((3, max(NX, NU), NX))
    T = np.empty((NX, NX))
    Vq = np.empty((NX, NX))
    lam = np.empty(NX)
    g = np.empty(NX)
    fv = np.empty(NX)
    ell = np.empty(NX)
    eb = np.empty(NX)
    Pm = np.empty((NX, NX))
    mub = 0.0
    lo = 0.0
    hi = np.inf
    nev = 0
    ngrow = 0
    exact = not guess                                    # rw: the box QP's solution at mub
    pd = 0
    for rnd in range(maxr):
        if not sensitivities(Jx, Ju, Kg, fix, rw, SU, Sg, Sx, wm):
            return 0, 0.0, nev
        nev += 1
        for a in range(NX):
            eb[a] = X[N - 1, a] + dxN[a] - xs[a]
        for p in range(NX):                              # g = L' e_b; T = L' M L, M = -(Sx + Sx')/2
            s = 0.0
            for r in range(p, NX):
                s += L[r, p] * eb[r]
            fv[p] = s
        for p in range(NX):
            for c in range(NX):
                s = 0.0
                for r in range(p, NX):
                    s -= L[r, p] * 0.5 * (Sx[r, c] + Sx[c, r])
                Pm[p, c] = s                             # (L' M)[p, c]
        for p in range(NX):
            for q in range(p + 1):
                s = 0.0
                for c in range(q, NX):
                    s += Pm[p, c] * L[c, q]
                T[p, q] = s
                T[q, p] = s
        _eig_sym(T, Vq, lam)
        for k in range(NX):
            s = 0.0
            for p in range(NX):
                s += Vq[p, k] * fv[p]
            g[k] = s
        mu = secular_root(lam, g, r2, mub)
        viol = False
        if guess and rnd == 0:                           # the guess only where it is the box QP's solution at 0
            t0 = 0.0
            for k in range(NX):
                t0 += g[k] * g[k]
            if not (t0 > tact and _box_kkt(U, dU, gq, fix, lb, ub)):
                mu = -1.0
        if mu < 0.0 and exact and _no_meet(U, dU, gq, fix, lb, ub, SU, Sg, L, Vq, lam, g, fv, ell):
            return -1, 0.0, nev                          # the box and the ellipsoid do not meet
        if mu > 0.0:
            dl = mu - mub
            for p in range(NX):                          # f(mu) = V diag(1/(1 + 2 dl lam)) g
                s = 0.0
                for k in range(NX):
                    s += Vq[p, k] * g[k] / (1.0 + 2.0 * dl * lam[k])
                fv[p] = s
            for r in range(NX):                          # ell = 2 dl W e(mu) = 2 dl L f(mu)
                s = 0.0
                for p in range(r + 1):
                    s += L[r, p] * fv[p]
                ell[r] = 2.0 * dl * s
            gsc = 0.0
            for i in range(N):
                for a in range(NU):
                    if fix[i, a] != 0:
                        s = gq[i, a]
                        for c in range(NX):
                            s += Sg[i, a, c] * ell[c]
                        gq[i, a] = s
                        gsc = max(gsc, abs(s))
                    else:
                        s = dU[i, a]
                        for c in range(NX):
                            s += SU[i, a, c] * ell[c]
                        dU[i, a] = s
            gtol = 1e-10 * (1.0 + gsc)
            for i in range(N):                           # the KKT conditions of the convex QP
                for a in range(NU):
                    j = i * NU + a
                    if fix[i, a] == 0:
                        v = U[i, a] + dU[i, a]
                        tolp = 1e-11 * (1.0 + abs(U[i, a]) + abs(dU[i, a]))
                        if v < lb[j] - tolp:
                            fix[i, a] = -1
                            viol = True
                        elif v > ub[j] + tolp:
                            fix[i, a] = 1
                            viol = True
                    elif (fix[i, a] < 0 and gq[i, a] < -gtol) or (fix[i, a] > 0 and gq[i, a] > gtol):
                        fix[i, a] = 0
                        viol = True
            if not viol:
                for a in range(NX):
                    s = dxN[a]
                    for c in range(NX):
                        s += Sx[a, c] * ell[c]
                    dxN[a] = s
                return 1, mu, nev
        if viol and pd < 3 and (not exact or (mu > lo and mu < hi)):
            pd += 1                                      # primal-dual: the violated bounds changed, the recursion at mu
            for a in range(NX):
                for b in range(NX):
                    Pm[a, b] = P[a, b] + mu * W[a, b]
            _held(U, lb, ub, fix, cv)
            ok = riccati(x0, X, U, Jx, Ju, Q, R, Pm, xs, us, Mz, use_m, fix, cv, Kg, kf, dU, dxN, gq, rw)
            nev += 1
            if not ok:
                return 0, 0.0, nev
            mub = mu
            exact = False
            continue
        if guess:                                        # the guess is not the solution: the box QP at mu = 0
            guess = False
            exact = True
            mub = 0.0
            if bounded:
                ok = box_riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, use_m, lb, ub, fix, cv, Kg, kf, dU, dxN, gq,
                                 rw, 50) == 1
            else:
                ok = riccati(x0, X, U, Jx, Ju, Q, R, P, xs, us, Mz, use_m, fix, cv, Kg, kf, dU, dxN, gq, rw)
            nev += 1
            if not ok:
                return 0, 0.0, nev
            for a in range(NX):
                eb[a] = X[N - 1, a] + dxN[a] - xs[a]
            if _tval(eb, np.zeros(NX), W) <= tact:
                return 2, 0.0, nev
            continue
        if mu > lo and mu < hi:                          # the next working set: the box QP at mu
            mt = mu
        elif hi < np.inf:
            mt = np.sqrt(lo * hi) if lo > 0.0 and hi > 16.0 * lo else 0.5 * (lo + hi)
        else:
            mt = 10.0 * lo if lo > 0.0 else trP / trW
            ngrow += 1
        if viol and mt != mu:                            # the guess was made at another mu
            for i in range(N):
                for a in range(NU):
                    j = i * NU + a
                    v = U[i, a] + dU[i, a]
                    fix[i, a] = -1 if v <= lb[j] else (1 if v >= ub[j] else 0)
        for a in range(NX):
            for b in range(NX):
                Pm[a, b] = P[a, b] + mt * W[a, b]
        if bounded:
            ok = box_riccati(x0, X, U, Jx, Ju, Q, R, Pm, xs, us, Mz, use_m, lb, ub, fix, cv, Kg, kf, dU, dxN, gq,
                             rw, 50) == 1
        else:
            ok = riccati(x0, X, U, Jx, Ju, Q, R, Pm, xs, us, Mz, use_m, fix, cv, Kg, kf, dU, dxN, gq, rw)
        nev += 1
        if not ok:
            return 0, 0.0, nev
        for a in range(NX):
            eb[a] = X[N - 1, a] + dxN[a] - xs[a]
        t = _tval(eb, np.zeros(NX), W)
        if not (t == t):
            return 0, 0.0, nev
        mub = mt
        exact = True
        if t > r2:
            if hi == np.inf and ngrow > 20:
                return 0, 0.0, nev
            lo = mt
        else:
            hi = mt
            if t >= r2 * (1.0 - 1e-12):
                return 1, mt, nev
        if hi < np.inf and hi - lo <= 1e-14 * hi:
            return 0, 0.0, nev
    return 0, 0.0, nev


def terminal_riccati(x0, X, U, Jx, Ju, Q, R, P, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg, kf, dU, dxN,
                     gq, rw, r2, guess, tact):
    """The iteration's QP with the terminal ellipsoid (the box QP's solution at mu = 0 in dU,
    dxN, gq, fix, rw on entry, outside the set): :func:`terminal_secular`, and when that fails
    for another reason than the box and the set not meeting, the multiplier search of
    :func:`terminal_rf` from the mu = 0 working set.  ``guess``: fix and rw a guessed working set
    instead (:func:`terminal_secular`, ``tact`` its threshold of an active set).  Returns (status, mu, factorizations): status 1 solved
    (dU, dxN, fix hold the solution), 2 (``guess`` only) the set inactive (dU the box QP's
    solution), 0 failed; the count is negative when the fallback ran (its magnitude the
    factorizations of both)."""
    N = U.shape[0]
    fix0 = np.empty((N, NU), np.int64)
    for i in range(N):
        for a in range(NU):
            fix0[i, a] = fix[i, a]
    st, mu, nev = terminal_secular(x0, X, U, Jx, Ju, Q, R, P, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg,
                                   kf, dU, dxN, gq, rw, r2, 30, guess, tact)
    if st == 1 or st == 2:
        return st, mu, nev
    if st == -1:
        return 0, 0.0, nev
    for i in range(N):
        for a in range(NU):
            fix[i, a] = fix0[i, a]
    st, mu, nev2 = terminal_rf(x0, X, U, Jx, Ju, Q, R, P, W, xs, us, Mz, use_m, lb, ub, bounded, fix, cv, Kg, kf, dU,
                               dxN, gq, rw, r2)
    return st, mu, -(nev + nev2)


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


def exact_step(F, I, O, wk, xin, snap):
    """One exact-qLMPC step at the measured state ``xin`` on the runtime's workspace
    (lpvcert.runtime.engine: float buffer F with field offsets O, integer buffer I), constant
    terminal ingredients (:func:`_exact_core`); wk: work buffer, its header wk[4] Newton (1.0)
    or Gauss-Newton, wk[5] the KKT tolerance.  A state that is not finite returns 3 before
    anything changes.  ``snap`` gets the step's snapshot (the layout of
    engine.Workspace.snapshot: the result fields of F, iv, the code last).  Returns the code."""
    n_res = snap.shape[0] - IV_SIZE - 1
    x = F[O[F_x]:O[F_x] + NX]
    ok = True
    for a in range(NX):
        x[a] = xin[a]
        ok = ok and (xin[a] - xin[a] == 0.0)
    if ok:
        code = _exact_core(F, I, O, wk, wk[4] != 0.0, wk[5], I[IV_HAVE_PREV] != 0)
    else:
        code = 3
    for k in range(n_res):
        snap[k] = F[k]
    for k in range(IV_SIZE):
        snap[n_res + k] = I[k]
    snap[n_res + IV_SIZE] = code
    return code


def _exact_core(F, I, O, wk, newton, ktol, shift):
    """One exact-qLMPC step on the workspace (``exact_step``): the warm start (``shift``:
    U_c = [u_1..u_{N-1}, u_N], Remark 3.3; else U as given), SQP iterations to ws.tol / kkt
    tolerance ``ktol`` / iv[IV_L], the monitors of engine.finish.  wk: work buffer (wk[0]
    Gauss-Newton fallbacks, wk[1] |grad J|_inf, wk[2] line-search trials; wk[6] counts, over the
    steps, the terminal-set QPs the secular path of :func:`terminal_riccati` left to its fallback).  Returns 0 (done),
    NEED_PY_ (hand back: the QP with the active terminal ellipsoid not solved, or the box QP's
    active set did not settle), 3 (a non-finite iterate: FAIL)."""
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
    o = 8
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
    o += NX
    cv = wk[o:o + Nm].reshape((N, NU))
    o += Nm
    gq = wk[o:o + Nm].reshape((N, NU))
    o += Nm
    rw = _riccati_views(wk[o:o + _riccati_size(N)], N)
    o += _riccati_size(N)
    s = wk[o:o + W_SIZE]
    fix = np.zeros((N, NU), np.int64)
    xNl = np.empty(NX)
    bounded = False
    for j in range(Nm):
        if lb[j] > -np.inf or ub[j] < np.inf:
            bounded = True
    use_set = iv[IV_USE_SET] != 0
    r2 = sc[SC_R2]
    # ---- START: the warm start (Remark 3.3)
    warm = shift and iv[IV_ACTIVE] != 0          # the previous step ended with the set active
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
    atol = sc[SC_ACT_TOL]
    for i in range(N):                           # the initial active set: U on a bound
        for a in range(NU):
            j = i * NU + a
            fix[i, a] = -1 if U[i, a] <= lb[j] + atol else (1 if U[i, a] >= ub[j] - atol else 0)
    delta = np.inf
    nfall = 0
    trials = 0
    gmax = np.inf
    it = 0
    while it < iv[IV_L]:
        # with the set active before: the recursion on the previous working set (a guess tried
        # first by terminal_secular), else the box QP
        guess = warm and use_set and bounded
        boxit = 0 if guess else 50
        st, gmax = sqp_step(x, U, X, Jx, Ju, Q, R, P, xs, us, newton, ktol, lb, ub, bounded, fix, cv, lamS, grad, Mz,
                            Kg, kf, dU, dxN, gq, rw, boxit)
        if st == 0:
            return 3
        if st == -1:
            return NEED_PY_                      # the box QP's active set did not settle
        if st == 3 and use_set and not (_tval(X[N - 1], xs, W) <= 1.0):
            st, gmax = sqp_step(x, U, X, Jx, Ju, Q, R, P, xs, us, newton, 0.0, lb, ub, bounded, fix, cv, lamS, grad,
                                Mz, Kg, kf, dU, dxN, gq, rw, boxit)   # x_N outside the set: no KKT stop
            if st == 0:
                return 3
            if st == -1:
                return NEED_PY_
        if st == 3:
            break                                # a KKT point to ktol (SQP's own criterion)
        if newton and st == 1:
            nfall += 1
        active = False
        if use_set:                              # the linearized x_N in the terminal set?
            for a in range(NX):
                xNl[a] = X[N - 1, a] + dxN[a]
            if guess or not (_tval(xNl, xs, W) <= 1.0):   # no: the QP with the ellipsoid (as the condensed path)
                ts, mu, nev = terminal_riccati(x, X, U, Jx, Ju, Q, R, P, W, xs, us, Mz, st == 2, lb, ub, bounded,
                                               fix, cv, Kg, kf, dU, dxN, gq, rw, r2, guess, 1.0)
                if nev < 0:                      # the secular path failed, the multiplier search ran
                    wk[6] += 1.0
                    nev = -nev
                iv[IV_TERM_ITERS] += nev
                if ts != 1 and ts != 2:
                    return NEED_PY_
                active = ts == 1
                if active:
                    sc[SC_MU] = mu
        iv[IV_ACTIVE] = 1 if active else 0
        warm = active
        slope = 0.0
        for i in range(N):
            for a in range(NU):
                slope += grad[i, a] * dU[i, a]
        t = 1.0
        last = it + 1 >= iv[IV_L]                # the last iteration: no Jacobians needed at its point
        while True:                              # Armijo on J (a convex combination stays in the box)
            for i in range(N):
                for a in range(NU):
                    Ut[i, a] = min(max(U[i, a] + t * dU[i, a], lb[i * NU + a]), ub[i * NU + a])
            Jt = rollout_cost(x, Ut, not last, Xt, Jxt, Jut, Q, R, P, xs, us, s)
            trials += 1
            if active or Jt <= J + 1e-4 * t * slope or t < 1e-6 or -slope <= 1e-10 * (1.0 + abs(J)):
                break
            t *= 0.5
        if not (Jt < np.inf):
            return 3
        delta = 0.0
        for i in range(N):
            for a in range(NX):
                delta = max(delta, abs(Xt[i, a] - X[i, a]))
                X[i, a] = Xt[i, a]
            for a in range(NU):
                U[i, a] = Ut[i, a]
        if not last:                             # the trial's Jacobians become the iterate's
            Jx, Jxt = Jxt, Jx
            Ju, Jut = Jut, Ju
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
    _pointj(X[N - 1], uN, False, xN1, AN, BN, s)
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


def _nonzeros(exprs, rows, cols, off):
    """[(row, [(col, index into the flat vector, is_one)])] of the entries of a row-major
    rows x cols block of ``exprs`` (sympy) starting at ``off`` that are not structurally zero."""
    out = []
    for i in range(rows):
        ent = []
        for j in range(cols):
            e = exprs[off + i * cols + j]
            if e != 0:
                ent.append((j, off + i * cols + j, e == 1))
        out.append(ent)
    return out


def _dot(vec, ent, arg, shift=""):
    """sum over ``ent`` of vec[index] * arg[col] (one term per structural nonzero)."""
    terms = [f"{arg}[{shift}{j}]" if one else f"{vec}[{k}] * {arg}[{shift}{j}]" for j, k, one in ent]
    return " + ".join(terms) if terms else "0.0"


def sparse_source(model, offsets):
    """Straight-line Python source of the products of _point_jac and _ab_discrete with the
    model's Ac(rho), Bc(rho) and dAc/drho_r, dBc/drho_r, leaving out their structural zeros
    (and multiplications by structural ones).

    Parameters
    ----------
    model : StateSpaceModel (its A_expr, B_expr in the parameter symbols)
    offsets : dict, the W_* fields of _point_jac's flat scratch (name without "W_" -> offset)

    Returns
    -------
    str : the source of _sp_z, _sp_horner, _sp_as, _sp_jab
    """
    import sympy as sp

    n, m, nr = model.n, model.m, model.n_rho
    ab = [sp.sympify(e) for e in list(model.A_expr) + list(model.B_expr)]
    nab = n * n + n * m
    dab = [sp.diff(e, r) for r in model.rho_symbols for e in ab]
    A = _nonzeros(ab, n, n, 0)
    B = _nonzeros(ab, n, m, n * n)
    dA = [_nonzeros(dab, n, n, r * nab) for r in range(nr)]
    dB = [_nonzeros(dab, n, m, r * nab + n * n) for r in range(nr)]
    W = offsets
    L = ["def _sp_z(ab, dab, x, u, s, jac):"]
    for i in range(n):
        L.append(f"    s[{W['Z'] + i}] = s[{W['H'] + i}] = {_dot('ab', A[i], 'x')} + {_dot('ab', B[i], 'u')}")
    L.append("    if jac:")
    for r in range(nr):
        for i in range(n):
            L.append(f"        s[{W['DZ'] + r * n + i}] = s[{W['DH'] + r * n + i}] = "
                     f"{_dot('dab', dA[r][i], 'x')} + {_dot('dab', dB[r][i], 'u')}")
    L.append("    return 0")
    L.append("def _sp_horner(ab, dab, s, c, jac):")
    L.append("    if jac:")
    for r in range(nr):
        for i in range(n):
            L.append(f"        t{i} = s[{W['DZ'] + r * n + i}] + c * ({_dot('dab', dA[r][i], 's', str(W['H']) + ' + ')}"
                     f" + {_dot('ab', A[i], 's', str(W['DH'] + r * n) + ' + ')})")
        for i in range(n):
            L.append(f"        s[{W['DH'] + r * n + i}] = t{i}")
    for i in range(n):
        L.append(f"    t{i} = s[{W['Z'] + i}] + c * ({_dot('ab', A[i], 's', str(W['H']) + ' + ')})")
    for i in range(n):
        L.append(f"    s[{W['H'] + i}] = t{i}")
    L.append("    return 0")
    L.append("def _sp_as(ab, s, c):")               # S <- I + c Ac S, column by column
    L.append(f"    for j in range({n}):")
    for i in range(n):
        terms = [(f"s[{W['S'] + k * n} + j]" if one else f"ab[{kk}] * s[{W['S'] + k * n} + j]") for k, kk, one in A[i]]
        L.append(f"        t{i} = c * ({' + '.join(terms) if terms else '0.0'})")
    for i in range(n):
        L.append(f"        s[{W['S'] + i * n} + j] = t{i} + (1.0 if j == {i} else 0.0)")
    L.append("    return 0")
    L.append("def _sp_jab(ab, s, Ja, Jb):")          # Ja = I + T Ac S, Jb = T S Bc
    L.append(f"    for j in range({n}):")
    for i in range(n):
        terms = [(f"s[{W['S'] + k * n} + j]" if one else f"ab[{kk}] * s[{W['S'] + k * n} + j]") for k, kk, one in A[i]]
        L.append(f"        Ja[{i}, j] = TS * ({' + '.join(terms) if terms else '0.0'}) + (1.0 if j == {i} else 0.0)")
    for i in range(n):
        for j in range(m):
            terms = [(f"s[{W['S'] + i * n + k}]" if one else f"s[{W['S'] + i * n + k}] * ab[{kk}]")
                     for k, kk, one in [(k, k * m + j + n * n, ab[n * n + k * m + j] == 1)
                                        for k in range(n) if ab[n * n + k * m + j] != 0]]
            L.append(f"    Jb[{i}, {j}] = TS * ({' + '.join(terms) if terms else '0.0'})")
    L.append("    return 0")
    return "\n".join(L) + "\n"


INLINE = ("_sp_z", "_sp_horner", "_sp_as", "_sp_jab", "_ab_discrete", "_point_jac")   # inlined by numba (small, hot)


def work_size(N, n, m, nr):
    """Length of the work buffer of ``exact_step`` (its layout is written out there).

    Parameters
    ----------
    N, n, m, nr : horizon, states, inputs, scheduling parameters

    Returns
    -------
    int
    """
    r1, nab = max(nr, 1), n * n + n * m
    riccati = 5 * n * n + 3 * n + 2 * m * n + 3 * m * m + m + m * (n + 1) + N * m * (m + n + 1)
    point = r1 + nab + r1 * nab + r1 * (n + m) + 2 * n * n + 3 * n + 2 * r1 * n            # W_SIZE
    return (8 + 2 * N * n * n + 2 * N * n * m + N * n + 3 * N * m + N * n + N * (n + m) ** 2 + N * m * n + N * m + n
            + 2 * N * m + riccati + point)


def step_source(model, source, n, m, nr):
    """The source text of the step's part of the generated exact-qLMPC module: the workspace
    constants of lpvcert.runtime.engine and the offsets of _point_jac's scratch as literals,
    the model's sparse products (:func:`sparse_source`, qLPV map only), the step's functions
    and the aliases ``_pointj``, ``_scr_j`` (the point function and scratch of ``source``).
    The module it goes into (lpvcert.runtime.exact) defines NX, NU, NR, CONT, TS, ORDER and the
    point functions; :func:`decorate` adds the numba decorators.

    Parameters
    ----------
    model : StateSpaceModel
        The model.
    source : {"qlpv", "nonlinear"}
        The prediction map.
    n, m, nr : int
        States, inputs, scheduling parameters.

    Returns
    -------
    str
        Python source (no decorators).
    """
    from . import engine as E

    lines = [f"{k} = {getattr(E, k)!r}" for k in sorted(dir(E)) if k.startswith(("F_", "IV_", "SC_"))
             and isinstance(getattr(E, k), int)]
    lines.append(f"NEED_PY_ = {NEED_PY}")
    R1 = max(nr, 1)
    o = 0
    W = {}
    for name, size in (("RHO", R1), ("AB", n * n + n * m), ("DAB", R1 * (n * n + n * m)), ("DSC", R1 * (n + m)),
                       ("S", n * n), ("T1", n * n), ("Z", n), ("H", n), ("T", n), ("DZ", R1 * n), ("DH", R1 * n)):
        W[name] = o                           # the flat scratch of _point_jac
        lines.append(f"W_{name} = {o}")
        o += size
    lines.append(f"W_SIZE = {o}")
    parts = ["\n".join(lines) + "\n"]
    if source == "qlpv":
        parts.append(sparse_source(model, W))
    parts.append(STEP_SOURCE)
    parts.append(AB_SOURCE_QLPV if source == "qlpv" else AB_SOURCE_NONLINEAR)
    parts.append("_pointj = _point_jac\n_scr_j = _scratch_jac\n" if source == "qlpv"
                 else "_pointj = _point\n_scr_j = _scratch\n")
    return "\n\n".join(parts)


def decorate(src, cache=True):
    """``src`` with a numba decorator before every top-level ``def`` (those of INLINE inlined).

    Parameters
    ----------
    src : str
        Python source.
    cache : bool, optional
        ``cache=True`` in the decorators (numba's disk cache; the source must live in a file).

    Returns
    -------
    str
        The decorated source.
    """
    c = "cache=True, " if cache else ""
    out = []
    for line in src.splitlines():
        if line.startswith("def "):
            name = line[4:line.index("(")].strip()
            out.append(f'@njit({c}inline="always")' if name in INLINE else f"@njit({c.rstrip(', ')})")
        out.append(line)
    return "\n".join(out) + "\n"
