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
