"""The lean numpy engine's pieces against straightforward references computed independently:

* prediction.Condenser (lag doubling, one matmul per level, K = S'S) against the dense
  condensed QP written out from its definition (3.5)-(3.7): Gamma block by block as explicit
  products, Qhat and Rhat as dense block-diagonal matrices;
* kernel._AugTaylor (Horner on the augmented matrix) against the Taylor sums of
  lpvcert.model.statespace.discretize, every order the model format allows;
* qp.BoxQP's unconstrained first try against DAQP (interior optimum, active bounds, an
  indefinite H).
"""
from __future__ import annotations

import numpy as np
import pytest

from lpvcert.model.statespace import discretize
from lpvcert.runtime import prediction as pred
from lpvcert.runtime.kernel import _AugTaylor
from lpvcert.runtime.qp import BoxQP


def dense_reference(A, B, x0, Q, R, P, xs, us):
    """Phi x0, Gamma, H, g, c of (3.5)-(3.7) from their definitions, block by block."""
    N, n, m = B.shape
    Gam = np.zeros((N * n, N * m))
    free = np.zeros((N, n))
    for i in range(N):
        Phi_i = np.eye(n)
        for k in range(i + 1):
            Phi_i = A[k] @ Phi_i
        free[i] = Phi_i @ x0
        for j in range(i + 1):
            T = np.eye(n)
            for k in range(j + 1, i + 1):
                T = A[k] @ T
            Gam[i * n:(i + 1) * n, j * m:(j + 1) * m] = T @ B[j]
    Qhat = np.zeros((N * n, N * n))
    for i in range(N):
        Qhat[i * n:(i + 1) * n, i * n:(i + 1) * n] = P if i == N - 1 else Q
    Rhat = np.kron(np.eye(N), R)
    dev = free.ravel() - np.tile(xs, N)
    Us = np.tile(us, N)
    H = 2.0 * (Gam.T @ Qhat @ Gam + Rhat)
    g = 2.0 * (Gam.T @ Qhat @ dev - Rhat @ Us)
    c = (x0 - xs) @ Q @ (x0 - xs) + dev @ Qhat @ dev + Us @ Rhat @ Us
    return free, Gam, H, g, c


CASES = [(40, 4, 1, False), (40, 4, 1, True), (20, 2, 1, False), (20, 2, 1, True), (1, 3, 2, True),
         (2, 1, 1, False), (5, 3, 2, True), (16, 2, 3, False), (17, 4, 2, True), (33, 2, 1, True)]


@pytest.mark.parametrize("N,n,m,track", CASES)
def test_condenser_equals_the_dense_definition(N, n, m, track):
    rng = np.random.default_rng(100 * N + 10 * n + m + track)
    A = np.eye(n) + 0.2 * rng.normal(size=(N, n, n))            # some steps unstable
    B = rng.normal(size=(N, n, m))
    x0 = rng.normal(size=n)
    Mq = rng.normal(size=(n, n))
    Q = Mq @ Mq.T
    Q[:, 0] = Q[0, :] = 0.0                                     # semidefinite
    Mr = rng.normal(size=(m, m))
    R = Mr @ Mr.T + 0.5 * np.eye(m)
    Mp = rng.normal(size=(n, n))
    P = Mp @ Mp.T + np.eye(n)
    xs, us = (rng.normal(size=n), rng.normal(size=m)) if track else (np.zeros(n), np.zeros(m))
    free, Gam, H, g, c = dense_reference(A, B, x0, Q, R, P, xs, us)

    cd = pred.Condenser(N, n, m)
    cd.weights(Q, P, R)
    cd.target(xs, us)
    K = cd.build(A, B, x0)
    sH = max(1.0, float(np.abs(H).max()))
    assert np.abs(cd.H - H).max() <= 1e-10 * sH
    assert np.abs(cd.g - g).max() <= 1e-10 * max(sH, float(np.abs(g).max()))
    c2 = (x0 - xs) @ Q @ (x0 - xs) + 0.5 * K[0, 0]
    assert abs(c2 - c) <= 1e-10 * max(1.0, abs(c))
    assert np.abs(cd.free - free).max() <= 1e-10 * max(1.0, float(np.abs(free).max()))
    sG = max(1.0, float(np.abs(Gam).max()))
    assert np.abs(cd.gamma(np.empty_like(Gam)) - Gam).max() <= 1e-10 * sG
    assert np.abs(cd.GN - Gam[-n:]).max() <= 1e-10 * sG
    U = rng.normal(size=N * m)
    half_r2 = cd.predict(U)
    X = (free.ravel() + Gam @ U).reshape(N, n)
    assert np.abs(cd.X - X).max() <= 1e-10 * max(1.0, float(np.abs(X).max()))
    J = 0.5 * U @ H @ U + g @ U + c                             # (3.7) = the cost (3.6)
    J2 = (x0 - xs) @ Q @ (x0 - xs) + half_r2
    assert abs(J2 - J) <= 1e-9 * max(1.0, abs(c))
    J3 = pred.cost(x0, X, U.reshape(N, m), Q, R, P, xs, us)
    assert abs(J2 - J3) <= 1e-10 * max(1.0, J3)


def test_condenser_reuse_and_new_terminal_weight():
    """A second build on other data and a new P(rho_N) give the new QP (nothing stale)."""
    rng = np.random.default_rng(5)
    N, n, m = 12, 3, 2
    cd = pred.Condenser(N, n, m)
    Q, R = np.eye(n), np.eye(m)
    cd.weights(Q, np.eye(n), R)
    cd.target(np.zeros(n), np.zeros(m))
    for k in range(3):
        A = np.eye(n) + 0.3 * rng.normal(size=(N, n, n))
        B = rng.normal(size=(N, n, m))
        x0 = rng.normal(size=n)
        P = (k + 1.0) * np.eye(n)
        cd.terminal_weight(P)
        cd.build(A, B, x0)
        _, _, H, g, _ = dense_reference(A, B, x0, Q, R, P, np.zeros(n), np.zeros(m))
        assert np.abs(cd.H - H).max() <= 1e-10 * np.abs(H).max()
        assert np.abs(cd.g - g).max() <= 1e-10 * np.abs(H).max()


@pytest.mark.parametrize("order", range(1, 13))
def test_augmented_taylor_equals_the_taylor_sums(order):
    rng = np.random.default_rng(order)
    K, n, m, Ts = 7, 4, 2, 0.05
    Ac = 3.0 * rng.normal(size=(K, n, n))
    Bc = rng.normal(size=(K, n, m))
    A0, B0 = discretize(Ac, Bc, Ts, "taylor", order)
    tay = _AugTaylor(K, n, m, order)
    E = tay.EI[:, :, :n + m]
    E[:, :n, :n] = Ts * Ac
    E[:, :n, n:] = Ts * Bc
    A, B = tay()
    assert np.abs(A - A0).max() <= 1e-13 * max(1.0, float(np.abs(A0).max()))
    assert np.abs(B - B0).max() <= 1e-13 * max(1.0, float(np.abs(B0).max()))


def test_box_qp_unconstrained_first_equals_daqp():
    daqp = pytest.importorskip("daqp")
    rng = np.random.default_rng(3)
    nv = 25
    for trial in range(40):
        M = rng.normal(size=(nv, nv))
        H = M @ M.T + 0.3 * np.eye(nv)
        g = rng.normal(size=nv) * (0.1 if trial % 2 else 20.0)   # interior optimum, or bounds active
        lb, ub = -np.ones(nv), np.ones(nv)
        box = BoxQP(nv, lb, ub)
        U, status = box.solve(H, g, warm=np.zeros(nv, np.int64))
        U0, _, flag, _ = daqp.solve(H.copy(), g.copy(), np.zeros((0, nv)), ub.copy(), lb.copy(),
                                    np.zeros(nv, np.int32))
        assert status == "optimal" and flag == 1
        assert np.abs(U - U0).max() <= 1e-9
    Hbad = -np.eye(nv)                                            # indefinite: never "solved" by the first try
    box = BoxQP(nv, -np.ones(nv), np.ones(nv))
    U, status = box.solve(Hbad, 1e-3 * np.ones(nv), warm=np.zeros(nv, np.int64))
    assert U is None or not np.allclose(U, 1e-3 * np.ones(nv))


def test_terminal_homotopy_changes_the_active_set_and_refuses_unreachable_sets():
    """On instances whose optimum has other active bounds than the box QP's, the homotopy
    changes the active set along mu and still ends at a KKT point (checked here against the
    first-order conditions); an ellipsoid that no U in the box reaches is refused (None)."""
    from lpvcert.runtime.qp import terminal_active_set
    rng = np.random.default_rng(21)
    r2 = (1.0 - 1e-7) ** 2
    changed = 0
    for trial in range(30):
        nv, n = 12, 2
        M = rng.normal(size=(nv, nv))
        H = M @ M.T / nv + 0.1 * np.eye(nv)
        g = 5.0 * rng.normal(size=nv)
        lb, ub = -np.ones(nv), np.ones(nv)
        G = rng.normal(size=(n, nv))
        W = np.eye(n)
        c = -G @ rng.uniform(-0.5, 0.5, nv)
        box = BoxQP(nv, lb, ub)
        U0, _ = box.solve(H, g)
        act = np.where(U0 >= ub - 1e-9, 1, np.where(U0 <= lb + 1e-9, -1, 0))
        U, mu, it = terminal_active_set(H, g, lb, ub, W, np.eye(n), c, G, r2, act)
        assert U is not None
        d = c + G @ U
        assert d @ d <= r2 and mu >= 0.0
        grad = H @ U + g + 2.0 * mu * G.T @ d                     # KKT of the box + ellipsoid
        free = (U > lb + 1e-9) & (U < ub - 1e-9)
        assert np.abs(grad[free]).max(initial=0.0) <= 1e-7 * (1.0 + np.abs(g).max())
        assert (grad[U <= lb + 1e-9] >= -1e-7).all() and (grad[U >= ub - 1e-9] <= 1e-7).all()
        if mu > 0.0:
            assert abs(d @ d - r2) <= 1e-9
        changed += int(not np.array_equal(act, np.where(U >= ub - 1e-9, 1, np.where(U <= lb + 1e-9, -1, 0))))
    assert changed >= 5
    c = 1e3 * np.ones(2)                                          # out of reach of the box
    U, mu, it = terminal_active_set(H, g, lb, ub, W, np.eye(2), c, G, r2, act)
    assert U is None


# ---------------------------------------------------------------- issue 12: the lean step
MODELS = ["examples/adip.toml", "examples/example_3_2.toml", "examples/example_7_4.toml",
          "examples/adip_full.toml"]


@pytest.mark.parametrize("path", MODELS)
def test_vectorized_AB_block_and_one_point_step_equal_the_model_layer(path):
    """[A | B] of 41 points by the monomial GEMM and the Paterson-Stockmeyer Taylor series
    (kernel.AB_block, written into a strided block as the Condenser's lag storage is) and
    x+ = A x + B u, rho+ = varrho(x+, u) in Python floats (kernel.step1) against the model
    layer's per-point A(rho), B(rho) and varrho, to 1e-12 (relative)."""
    from lpvcert.model import load_model
    from lpvcert.runtime.kernel import ModelKernel
    model = load_model(path)
    k = ModelKernel(model)
    assert k.exact and k.lean_ok
    rng = np.random.default_rng(12)
    box = np.asarray(model.parameter_set, float).reshape(-1, 2)
    rho = rng.uniform(box[:, 0], box[:, 1], size=(41, model.n_rho))
    n, m = model.n, model.m
    A0 = np.array([model.AB(r[None, :])[0][0] for r in rho])          # one point at a time
    B0 = np.array([model.AB(r[None, :])[1][0] for r in rho])
    big = np.full((41, n, 3 * (n + m)), np.nan)
    out = big[:, :, n + 1:2 * n + 1 + m]                                # a strided (41, n, n + m) view
    k.AB_block(rho, out)
    sA, sB = max(1.0, float(np.abs(A0).max())), max(1.0, float(np.abs(B0).max()))
    assert np.abs(out[:, :, :n] - A0).max() <= 1e-12 * sA
    assert np.abs(out[:, :, n:] - B0).max() <= 1e-12 * sB
    assert np.isnan(big[:, :, :n + 1]).all() and np.isnan(big[:, :, 2 * n + 1 + m:]).all()   # nothing else written
    A1, B1 = k.AB_views(rho)
    assert np.abs(A1 - A0).max() <= 1e-12 * sA and np.abs(B1 - B0).max() <= 1e-12 * sB
    x, u = rng.uniform(-1, 1, size=(41, n)), rng.uniform(-1, 1, size=(41, m))
    for i in range(41):
        xo, ro = np.empty(n), np.empty(model.n_rho)
        k.step1(rho[i], x[i], u[i], xo, ro)
        xp = A0[i] @ x[i] + B0[i] @ u[i]
        assert np.abs(xo - xp).max() <= 1e-12 * max(1.0, float(np.abs(xp).max()))
        r0 = model.schedule(xp[None, :], u[i][None, :])[0]
        assert np.abs(ro - r0).max() <= 1e-12 * max(1.0, float(np.abs(r0).max()))
    XU = np.hstack([x, u])
    r0 = model.schedule(x, u)
    assert np.abs(k.schedule_xu(XU, np.empty((41, model.n_rho))) - r0).max() <= 1e-13 * max(1.0, float(np.abs(r0).max()))
    if k.state_idx is not None:                                          # varrho selects states
        assert np.array_equal(x[:, k.state_idx], r0)


def test_monomial_form_reproduces_the_expressions():
    """_monomial_form splits entries into a constant and numeric multiples of shared
    monomials: C' [1; monomials] equals the expressions at random points (1e-14)."""
    import sympy as sp
    from lpvcert.runtime.kernel import _monomial_form
    a, b = sp.symbols("a b")
    exprs = [sp.Integer(0), 2 + 3 * sp.cos(a) / (1 + b ** 2), -4 * sp.cos(a) / (1 + b ** 2) + a * b,
             0.5 * sp.sinc(a), sp.pi * a]
    monos, C = _monomial_form(exprs)
    assert C.shape == (1 + len(monos), len(exprs)) and len(monos) == 4    # cos/(1+b^2), a b, sinc a, a
    f = sp.lambdify((a, b), monos)
    rng = np.random.default_rng(3)
    for av, bv in rng.normal(size=(20, 2)):
        vals = np.array([1.0] + [float(v) for v in f(av, bv)])
        ref = np.array([float(e.subs({a: av, b: bv})) for e in exprs])
        assert np.abs(vals @ C - ref).max() <= 1e-14 * max(1.0, float(np.abs(ref).max()))


DIAG_CASES = [(40, 4, 1, False), (40, 4, 1, True), (7, 3, 2, True), (1, 2, 3, False), (12, 1, 1, True)]


@pytest.mark.parametrize("N,n,m,track", DIAG_CASES)
def test_condenser_with_diagonal_Q_and_placed_AB_equals_the_dense_definition(N, n, m, track):
    """A diagonal Q takes the rowwise scale sqrt(2 q) (no matmul), and [A_i | B_i] written
    straight into the lag storage (blkAB, build(None, None, x0)) gives the same condensed QP as
    the dense definition, as does the candidate's cost from the S rows (cost)."""
    rng = np.random.default_rng(7 * N + n + 100 * m + track)
    A = np.eye(n) + 0.25 * rng.normal(size=(N, n, n))
    B = rng.normal(size=(N, n, m))
    x0 = rng.normal(size=n)
    Q = np.diag(rng.uniform(0.0, 5.0, n))
    Q[0, 0] = 0.0
    R = np.diag(rng.uniform(0.5, 3.0, m))
    Mp = rng.normal(size=(n, n))
    P = Mp @ Mp.T + np.eye(n)
    xs, us = (rng.normal(size=n), rng.normal(size=m)) if track else (np.zeros(n), np.zeros(m))
    free, Gam, H, g, c = dense_reference(A, B, x0, Q, R, P, xs, us)
    cd = pred.Condenser(N, n, m)
    cd.weights(Q, P, R)
    assert cd._fq2 is not None
    cd.target(xs, us)
    cd.blkAB[:, :, :n] = A
    cd.blkAB[:, :, n:] = B
    K = cd.build(None, None, x0)
    sH = max(1.0, float(np.abs(H).max()))
    assert np.abs(cd.H - H).max() <= 1e-10 * sH
    assert np.abs(cd.g - g).max() <= 1e-10 * max(sH, float(np.abs(g).max()))
    assert abs((x0 - xs) @ Q @ (x0 - xs) + 0.5 * K[0, 0] - c) <= 1e-10 * max(1.0, abs(c))
    assert np.abs(cd.free - free).max() <= 1e-10 * max(1.0, float(np.abs(free).max()))
    U = rng.normal(size=N * m)
    J = 0.5 * U @ H @ U + g @ U + c
    assert abs((x0 - xs) @ Q @ (x0 - xs) + cd.cost(U) - J) <= 1e-9 * max(1.0, abs(c))
    assert abs(cd.cost(U) - cd.predict(U)) <= 1e-12 * max(1.0, cd.predict(U))


def _adip(**opts):
    from lpvcert.runtime import Controller, load_verified
    v = load_verified("certificates/adip.corollary-3.1.constant.json", prove=False)
    return Controller.from_certificate(v, horizon=40, backend="numpy", **opts)


EPS = np.finfo(float).eps


def _qp_optimum(ctrl, cost=False):
    """The optimum of the box QP (3.7) that ``ctrl`` solved last, computed independently in
    extended precision, and the bound its solution must meet.

    The QP is rebuilt from the step's own data (the kernel's A(rho_i), B(rho_i) at the last
    QP's scheduling ws.rho, x, Q, R, P, xs, us): Phi, Gamma block by block and H, g in
    np.longdouble; the active set is the engine's (U on a bound within 1e-9), the free
    components solve H_FF U_F = -(g_F + H_FA U_A) by iterative refinement (double solves,
    residuals in longdouble), and the fixed ones must have multipliers of the right sign.
    A backward-stable solver of this QP has a forward error below c * cond(H_FF) * eps *
    |U|_2 with c of the order of the dimension; the bound returned is that with c = N m.

    Returns
    -------
    (U_ref, bound, cond)
        U_ref (N m,) in double, the bound on |U - U_ref|_inf, cond_2(H_FF); with ``cost``
        (J, bound): the cost of the engine's own U in extended precision and N m eps times
        the sum of the magnitudes of its terms 1/2 U'HU, g'U, c.
    """
    ws, ld = ctrl.ws, np.longdouble
    N, n, m = ws.N, ws.n, ws.m
    A, B = ctrl.kernel.AB(ws.rho[:N])
    A, B = A.astype(ld), B.astype(ld)
    x0 = ws.x.astype(ld)
    Q, R, P = ws.Q.astype(ld), ws.R.astype(ld), ws.P.astype(ld)
    xs, us = ws.xs.astype(ld), ws.us.astype(ld)
    Gam = np.zeros((N * n, N * m), ld)
    free = np.zeros((N, n), ld)
    Phi = np.eye(n, dtype=ld)
    for i in range(N):
        Phi = A[i] @ Phi
        free[i] = Phi @ x0
        T = np.eye(n, dtype=ld)
        for j in range(i, -1, -1):
            Gam[i * n:(i + 1) * n, j * m:(j + 1) * m] = T @ B[j]
            T = T @ A[j]
    Qh = np.zeros((N * n, N * n), ld)
    Rh = np.zeros((N * m, N * m), ld)
    for i in range(N):
        Qh[i * n:(i + 1) * n, i * n:(i + 1) * n] = Q if i < N - 1 else P
        Rh[i * m:(i + 1) * m, i * m:(i + 1) * m] = R
    H = 2 * (Gam.T @ Qh @ Gam + Rh)
    g = 2 * (Gam.T @ Qh @ (free - xs).reshape(-1) - Rh @ np.tile(us, N))
    U = ws.U.reshape(-1)
    lo, hi = U <= ws.lb + 1e-9, U >= ws.ub - 1e-9
    F = ~(lo | hi)
    Uref = np.where(lo, ws.lb, np.where(hi, ws.ub, 0.0)).astype(ld)
    rhs = -(g[F] + H[np.ix_(F, ~F)] @ Uref[~F])
    HF = H[np.ix_(F, F)]
    HF64 = HF.astype(float)
    uf = np.linalg.solve(HF64, rhs.astype(float)).astype(ld)
    for _ in range(4):
        uf = uf + np.linalg.solve(HF64, (rhs - HF @ uf).astype(float)).astype(ld)
    Uref[F] = uf
    grad = (H @ Uref + g).astype(float)                  # KKT: the bounds hold the optimum
    gs = float(np.abs(g).max())
    assert (grad[lo] >= -1e-9 * gs).all() and (grad[hi] <= 1e-9 * gs).all()
    cond = float(np.linalg.cond(HF64)) if F.any() else 1.0
    Uref = Uref.astype(float)
    if not cost:
        return Uref, N * m * cond * EPS * max(float(np.linalg.norm(Uref)), EPS), cond
    # the cost (3.6) of the engine's own U in extended precision, and the rounding scale of its
    # terms 1/2 U'HU, g'U, c (the condensed formula cancels them; a sum of squares does not)
    dev = (free - xs).reshape(-1)
    x0d = x0 - xs
    c = x0d @ Q @ x0d + dev @ Qh @ dev + N * (us @ R @ us)
    Ul = U.astype(ld)
    terms = (Ul @ H @ Ul / 2, g @ Ul, c)
    J = float(sum(terms))
    return J, N * m * EPS * float(sum(abs(t) for t in terms))


def _sync(src, dst):
    """Start the next step of ``dst`` from ``src``'s state (its whole workspace), so that both
    solve the same QP (the same warm start, hence the same scheduling)."""
    dst.ws.fbuf[:] = src.ws.fbuf
    dst.ws.ibuf[:] = src.ws.ibuf


@pytest.mark.parametrize("terminal_constraint", [False, True])
def test_box_qp_in_the_engine_equals_the_controller_path(terminal_constraint):
    """The box QP solved in the engine (the banded solve of prediction.BandedLQ, accepted in
    the box and the terminal set; run() returns DONE) gives the steps of the controller's path
    (BoxQP: unconstrained first, DAQP, the exact terminal QP) on the ADIP closed loop with the
    ellipsoid active at first.  Both start every step from the same state (so they solve the
    same QP); where the terminal set is inactive, each U is within N m cond(H_FF) eps |U|_2 of
    the QP's optimum computed in extended precision (:func:`_qp_optimum`; cond ~ 1e8 here,
    so the two condensations' roundings alone differ by up to ~1e-9 and an unsynchronized
    closed loop amplifies that through the scheduling), costs agree to 1e-9 (relative), the
    monitors are the same.  In-engine steps are DONE from engine.fast (the condensed H, g are
    not formed then), and their U is DAQP's optimum of the same QP, condensed here by the
    reference path (prediction.condense + qp_matrices at the step's scheduling), to the
    same bound."""
    daqp = pytest.importorskip("daqp")
    from lpvcert.runtime import engine as E
    a = _adip(iterations=1, terminal_constraint=terminal_constraint)
    b = _adip(iterations=1, terminal_constraint=terminal_constraint)
    b.engine._own_qp = False                               # every QP through the controller
    model = a.model
    x = np.array([0.7, 0.0, 0.0, 0.0])
    done = external = checked = 0
    for k in range(60):
        _sync(a, b)
        ra, rb = a.step(x), b.step(x)
        assert not ra.flag and not rb.flag
        if not ra.terminal_active:
            for c in (a, b):
                Uref, bound, _ = _qp_optimum(c)
                assert np.abs(c.ws.U.reshape(-1) - Uref).max() <= bound, k
            checked += 1
        assert abs(ra.cost - rb.cost) <= 1e-9 * max(1.0, rb.cost)
        for key in ("terminal_active", "rho_in_P", "cost_decrease_ok", "candidate_ok", "iterations"):
            assert getattr(ra, key) == getattr(rb, key), (k, key)
        x = model.plant_step(x, ra.u)
    assert checked >= 50
    # the engine's own solve, step by step: DONE exactly when the QP's optimum is interior
    c = _adip(iterations=1, terminal_constraint=terminal_constraint)
    x = np.array([0.7, 0.0, 0.0, 0.0])
    nv = c.N * c.m
    for k in range(60):
        snap = c.engine.fast(x)
        code = int(snap[-1])
        ws = c.ws
        if code == 0:
            done += 1
            A, B = c.kernel.AB(ws.rho[:c.N])
            Phi, Gam = pred.condense(A, B)
            H, g, _, _ = pred.qp_matrices(Phi, Gam, ws.x, ws.Q, ws.R, ws.P)
            U0, _, flag, _ = daqp.solve(H, g, np.zeros((0, nv)), ws.ub.copy(), ws.lb.copy(), np.zeros(nv, np.int32))
            Uref, bound, _ = _qp_optimum(c)
            assert flag == 1 and np.abs(ws.U.ravel() - Uref).max() <= bound
            assert np.abs(U0 - Uref).max() <= bound
            assert ws.iv[E.IV_ACTIVE] == 0                 # the terminal set inactive
        else:
            external += 1
            c._complete(code)
        x = model.plant_step(x, np.array(ws.u))
    assert done >= 10 and (external >= 1 or not terminal_constraint)   # the active set: the controller


def test_lean_engine_tracking_equals_the_reference_path():
    """With a target (xs, us) (3.20) the lean engine (the target in S, no regulation
    shortcuts; the banded solve again once the target is gone) and the reference path
    (condense + qp_matrices) give the same steps.  Both start every step from the same state;
    each one's U is within N m cond(H_FF) eps |U|_2 of the optimum of its own last QP (the
    second iteration's, whose scheduling comes from its own first iterate) computed in
    extended precision (:func:`_qp_optimum`), and each one's cost within N m eps (|U'HU|/2 +
    |g'U| + |c|) of the cost of its U in extended precision (the reference's 1/2 U'HU + g'U + c
    cancels terms ~1e6 here; the lean sum of squares does not); the inputs agree to the sum of
    the two bounds plus the distance of the two optima, the monitors are the same.  (An ad-hoc
    1e-7 on an unsynchronized closed loop stood here: cond(H) ~ 1e8 turns rounding into input
    differences of ~1e-8 per step, and the scheduling feeds them back.)"""
    a = _adip(iterations=2, terminal_constraint=False)
    b = _adip(iterations=2, terminal_constraint=False)
    b.engine.lean = False
    model = a.model
    x = np.array([0.3, 0.0, 0.0, 0.0])
    xs, us = np.array([0.0, 0.05, 0.0, 0.0]), np.array([0.01])
    for k in range(30):
        t = (xs, us) if k < 20 else (None, None)
        _sync(a, b)
        ra, rb = a.step(x, *t), b.step(x, *t)
        assert not ra.flag and not rb.flag
        opt = []
        for c, r in ((a, ra), (b, rb)):
            Uref, bound, _ = _qp_optimum(c)
            assert np.abs(c.ws.U.reshape(-1) - Uref).max() <= bound, k
            J, Jb = _qp_optimum(c, cost=True)
            assert abs(r.cost - J) <= Jb, k
            opt.append((Uref, bound))
        gap = np.abs(opt[0][0] - opt[1][0]).max()
        assert np.abs(ra.U - rb.U).max() <= opt[0][1] + opt[1][1] + gap, k
        assert ra.cost_decrease_ok == rb.cost_decrease_ok and ra.candidate_ok == rb.candidate_ok
        x = model.plant_step(x, ra.u)


def test_engine_finish_and_scheduling_paths_agree():
    """The engine's FINISH (two takes for a varrho that selects states, one comparison each way
    of the stacked scheduling, the kept solution as one fancy assignment), the general
    [x | u] path (kernel.schedule_xu) and the module's finish_lean give the same steps and
    monitors on the ADIP closed loop (1e-12)."""
    from lpvcert.runtime import engine as E
    ctrls = [_adip(iterations=2, terminal_constraint=True) for _ in range(3)]
    ctrls[1].engine._sidx = None                                  # the general scheduling path
    c2 = ctrls[2]
    c2.engine._finish_lean = lambda ta: E.finish_lean(c2.ws, c2.kernel, ta, None, None, c2.engine._x0cost)
    model = ctrls[0].model
    x = np.array([0.7, 0.0, 0.0, 0.0])
    for k in range(40):
        rs = [c.step(x) for c in ctrls]
        for r in rs[1:]:
            assert r.flag == rs[0].flag == ""
            assert np.abs(r.u - rs[0].u).max() <= 1e-12 and np.abs(r.rho_N - rs[0].rho_N).max() <= 1e-12
            assert abs(r.cost - rs[0].cost) <= 1e-12 * max(1.0, rs[0].cost)
            assert abs(r.stage_cost - rs[0].stage_cost) <= 1e-12 * max(1.0, rs[0].stage_cost)
            for key in ("rho_in_P", "rho_outside_count", "rho_first_outside", "terminal_ok",
                        "cost_decrease_ok", "candidate_ok", "terminal_active", "iterations"):
                assert getattr(r, key) == getattr(rs[0], key), (k, key)
        for c in ctrls[1:]:
            for name in ("xN1", "rhoN1", "rhof", "Up", "Xp", "uNp", "xN1p", "rN1p"):
                assert np.abs(getattr(c.ws, name) - getattr(ctrls[0].ws, name)).max() <= 1e-12, (k, name)
        x = model.plant_step(x, rs[0].u)
