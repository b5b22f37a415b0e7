"""Issue 12, the numpy engine at <= 200 us per ADIP step: the straight-line common step
(``NumpyEngine._make_lean_step``) and the Condenser's two lag storages, against independent
references:

* the straight-line step against the phase methods (``run(START)``: start, schedule, build,
  the box QP, post, finish) of a second controller on the same closed loop: the same numbers
  bit for bit (the same numpy calls in the same order), the same monitors, and the hand-over
  to the controller (DAQP, the exact terminal QP) when a bound or the terminal set is active;
  tracking and a state that is not finite take the phase path / the emergency input as before;
* the Condenser (levels alternating between two storages, K = SQ'SQ + KR by one syrk) against
  the dense condensed QP written out block by block, for horizons up to 64 (six and seven
  doubling levels, both parities), H exactly symmetric, and no level's product overlapping its
  operands in memory (numpy would copy them first);
* prediction.BandedLQ (the box QP's unconstrained optimum of warm regulation steps without
  condensing: one banded Cholesky solve of the dual, one banded triangular solve for the
  predictions) against the same dense definition, horizons 1..40, one and two inputs.
"""
from __future__ import annotations

import numpy as np
import pytest

from lpvcert.runtime import prediction as pred

CERT = "certificates/adip.corollary-3.1.constant.json"


@pytest.fixture(scope="module")
def verified():
    from lpvcert.runtime import load_verified
    return load_verified(CERT, prove=False)


def _pair(verified, **opts):
    """Two numpy controllers of the ADIP certificate: the first takes the straight-line step,
    the second never does (an instance attribute replaces _lean_ok)."""
    from lpvcert.runtime import Controller
    a = Controller.from_certificate(verified, horizon=40, backend="numpy", **opts)
    b = Controller.from_certificate(verified, horizon=40, backend="numpy", **opts)
    b.engine._lean_ok = lambda: False
    return a, b


def _count_lean(ctrl):
    """Wrap the engine's straight-line step (once built) to count its calls."""
    eng = ctrl.engine
    calls = {"n": 0}
    orig = eng._make_lean_step

    def make():
        f = orig()

        def g(x):
            calls["n"] += 1
            return f(x)
        return g
    eng._make_lean_step = make
    eng._ndict = len(eng.__dict__)            # the wrapper is not an override of a phase
    return calls


RESULT = ("u", "U", "X", "rho", "rho_N")
MONITORS = ("cost", "stage_cost", "iterations", "delta", "rho_in_P", "rho_outside_count", "rho_first_outside",
            "terminal_active", "terminal_value", "terminal_ok", "cost_decrease_ok", "cost_decrease_margin",
            "mismatch", "candidate_ok")
KEPT = ("Up", "Xp", "uNp", "xN1p", "rN1p", "rhof", "H", "g", "act")


def _same_step(ra, rb, ca, cb, k):
    assert ra.flag == rb.flag, k
    for name in RESULT:
        assert np.array_equal(getattr(ra, name), getattr(rb, name)), (k, name)
    for name in MONITORS:
        va, vb = getattr(ra, name), getattr(rb, name)
        assert va == vb or (va != va and vb != vb), (k, name, va, vb)
    for name in KEPT:
        assert np.array_equal(getattr(ca.ws, name), getattr(cb.ws, name)), (k, name)


@pytest.mark.parametrize("iterations,terminal_constraint,x0", [(1, False, 0.1), (2, False, 0.3), (1, True, 0.7),
                                                               (2, True, 0.7)])
def test_straight_line_step_equals_the_phase_methods(verified, iterations, terminal_constraint, x0):
    """On the ADIP closed loop (the benchmark's row (a) and the terminal set active on the first
    steps) the straight-line step and the phase methods give the same numbers bit for bit, and
    the straight-line step is what runs once a previous solution exists."""
    a, b = _pair(verified, iterations=iterations, terminal_constraint=terminal_constraint)
    calls = _count_lean(a)
    x = np.array([x0, 0.0, 0.0, 0.0])
    for k in range(80):
        ra, rb = a.step(x), b.step(x)
        _same_step(ra, rb, a, b, k)
        x = a.model.plant_step(x, ra.u)
    assert calls["n"] >= 60                                  # every step after the first few
    assert b.engine._lean_step is None


def test_straight_line_step_hands_active_sets_to_the_controller(verified):
    """Steps whose box QP has active bounds (a large initial swing saturates the torque) return
    NEED_QP from the straight-line step, DAQP solves them, and the result equals the phase path
    (to 1e-12: the same QP data, the same DAQP call)."""
    a, b = _pair(verified, iterations=1, terminal_constraint=False)
    x = np.array([0.9, 0.0, 0.0, 0.0])
    handed = 0
    for k in range(60):
        ra, rb = a.step(x), b.step(x)
        assert ra.flag == rb.flag == ""
        assert np.abs(ra.u - rb.u).max() <= 1e-12 and np.abs(ra.U - rb.U).max() <= 1e-12, k
        assert abs(ra.cost - rb.cost) <= 1e-12 * max(1.0, rb.cost), k
        handed += int(np.any(a.ws.act != 0))
        x = a.model.plant_step(x, ra.u)
    assert handed >= 3


def test_straight_line_step_tracking_and_non_finite_states(verified):
    """A target (xs, us) runs the phase methods (the same numbers), switching back to
    regulation returns to the straight-line step; a state that is not finite gets the
    emergency input with the same flag as before, and the next finite state resumes."""
    a, b = _pair(verified, iterations=2, terminal_constraint=False)
    x = np.array([0.3, 0.0, 0.0, 0.0])
    xs, us = np.array([0.0, 0.05, 0.0, 0.0]), np.array([0.01])
    for k in range(30):
        t = (xs, us) if 5 <= k < 15 else (None, None)
        ra, rb = a.step(x, *t), b.step(x, *t)
        _same_step(ra, rb, a, b, k)
        x = a.model.plant_step(x, ra.u)
    for bad in (np.nan, np.inf, -np.inf):
        ra, rb = a.step([bad, 0.0, 0.0, 0.0]), b.step([bad, 0.0, 0.0, 0.0])
        assert ra.flag == rb.flag and "not finite" in ra.flag
        assert np.array_equal(ra.u, rb.u) and np.isfinite(ra.u).all()
        assert (np.abs(ra.u) <= 0.5 + 1e-12).all()
    for k in range(5):
        ra, rb = a.step(x), b.step(x)
        _same_step(ra, rb, a, b, k)
        x = a.model.plant_step(x, ra.u)


def _dense(A, B, x0, Q, R, P, xs, us):
    """Phi x0, Gamma, H, g of (3.5)-(3.7) from their definitions, block by block."""
    N, n, m = B.shape
    Gam = np.zeros((N * n, N * m))
    free = np.zeros((N, n))
    for i in range(N):
        Phi = np.eye(n)
        for k in range(i + 1):
            Phi = A[k] @ Phi
        free[i] = Phi @ x0
        for j in range(i + 1):
            T = np.eye(n)
            for k in range(j + 1, i + 1):
                T = A[k] @ T
            Gam[i * n:(i + 1) * n, j * m:(j + 1) * m] = T @ B[j]
    Qh = np.kron(np.eye(N), Q)
    Qh[-n:, -n:] = P
    Rh = np.kron(np.eye(N), R)
    dev = free.ravel() - np.tile(xs, N)
    H = 2.0 * (Gam.T @ Qh @ Gam + Rh)
    g = 2.0 * (Gam.T @ Qh @ dev - Rh @ np.tile(us, N))
    return free, Gam, H, g


@pytest.mark.parametrize("N,n,m,diag", [(31, 4, 1, True), (32, 2, 2, False), (40, 4, 1, True), (40, 3, 2, False),
                                        (63, 2, 1, True), (64, 3, 1, False)])
def test_condenser_two_storages_equal_the_dense_definition(N, n, m, diag):
    """The levels alternating between two lag storages (an even and an odd number of levels),
    built twice (the second build over the first one's leftovers), give the dense H, g, Phi x0,
    Gamma to 1e-10 of their scale, H exactly symmetric, and no level's product shares memory
    with its operands."""
    rng = np.random.default_rng(N * 10 + n + 7 * m)
    cd = pred.Condenser(N, n, m)
    if diag:
        Q = np.diag(rng.uniform(0.0, 3.0, n))
    else:
        Mq = rng.normal(size=(n, n))
        Q = Mq @ Mq.T
    R = np.diag(rng.uniform(0.5, 2.0, m))
    Mp = rng.normal(size=(n, n))
    P = Mp @ Mp.T + np.eye(n)
    cd.weights(Q, P, R)
    for T, src, dst, keep in cd.levels:
        assert not np.shares_memory(T, dst) and not np.shares_memory(src, dst)
        assert not np.shares_memory(keep[0], keep[1])
    for rep in range(2):
        A = np.eye(n) + (0.6 / n) * rng.normal(size=(N, n, n))
        B = rng.normal(size=(N, n, m))
        x0 = rng.normal(size=n)
        xs, us = (rng.normal(size=n), rng.normal(size=m)) if rep else (np.zeros(n), np.zeros(m))
        cd.target(xs, us)
        cd.build(A, B, x0)
        free, Gam, H, g = _dense(A, B, x0, Q, R, P, xs, us)
        sH = max(1.0, float(np.abs(H).max()))
        assert np.abs(cd.H - H).max() <= 1e-10 * sH
        assert np.abs(cd.g - g).max() <= 1e-10 * max(sH, float(np.abs(g).max()))
        assert np.array_equal(cd.K, cd.K.T)
        assert np.abs(cd.free - free).max() <= 1e-10 * max(1.0, float(np.abs(free).max()))
        assert np.abs(cd.gamma(np.empty_like(Gam)) - Gam).max() <= 1e-10 * max(1.0, float(np.abs(Gam).max()))


def test_level_count_parities():
    """The two horizons of the last test's pairs have different numbers of levels (so both
    storage orders are exercised): ceil(log2(N + 1))."""
    counts = {N: len(pred.Condenser(N, 2, 1).levels) for N in (31, 32, 63, 64, 40)}
    assert counts == {31: 5, 32: 6, 63: 6, 64: 7, 40: 6}


@pytest.mark.parametrize("N,n,m", [(1, 1, 1), (2, 3, 1), (7, 2, 2), (40, 4, 1), (33, 3, 2)])
def test_banded_solve_equals_the_dense_definition(N, n, m):
    """prediction.BandedLQ (the dual banded solve of the regulation QP, then one banded
    triangular solve for the predictions) against the dense condensed QP written out block by
    block: U = -H^-1 g, the prediction X = Phi x0 + Gamma U, the costs of U, of a candidate Uc
    and of U = 0 by prediction.cost, for horizons 1..40, one and two inputs; A(rho_i), B(rho_i)
    read through strided views of a larger array (as the Condenser's lag storage holds them).
    Errors relative to cond(H) eps (the dense solve's own accuracy) and the cost's scale."""
    rng = np.random.default_rng(100 * N + 10 * n + m)
    big = rng.normal(size=(N, n, n + m + 9))
    AB = big[:, :, 3:3 + n + m]                             # strided, as in the lag storage
    AB[:, :, :n] = np.eye(n) + (0.4 / n) * rng.normal(size=(N, n, n))
    A, B = AB[:, :, :n].copy(), AB[:, :, n:].copy()
    Q = np.diag(rng.uniform(0.1, 3.0, n))
    R = np.diag(rng.uniform(0.5, 2.0, m))
    Mp = rng.normal(size=(n, n))
    P = Mp @ Mp.T + np.eye(n)
    x0 = rng.normal(size=n)
    bl = pred.BandedLQ(N, n, m, AB)
    assert bl.weights(Q, P, R)
    U = bl.solve(x0).copy()
    free, Gam, H, g = _dense(A, B, x0, Q, R, P, np.zeros(n), np.zeros(m))
    Ud = -np.linalg.solve(H, g)
    tol = 100 * N * m * np.linalg.cond(H) * np.finfo(float).eps * max(1.0, np.abs(Ud).max())
    assert np.abs(U - Ud).max() <= tol
    Uc = rng.normal(size=N * m)
    x0cost = float(x0 @ Q @ x0)
    J, Jc, c = bl.rollout(Uc, x0cost)
    X = (free.ravel() + Gam @ U).reshape(N, n)
    assert np.abs(bl.X - X).max() <= 1e-10 * max(1.0, np.abs(X).max())
    for val, u in ((J, U), (Jc, Uc), (c, np.zeros(N * m))):
        Xu = (free.ravel() + Gam @ u).reshape(N, n)
        ref = pred.cost(x0, Xu, u.reshape(N, m), Q, R, P)
        assert abs(val - ref) <= 1e-10 * max(1.0, ref)
    # weights the band does not take: the engine then condenses
    assert not bl.weights(Q + 0.1 * (np.ones((n, n)) - np.eye(n)) if n > 1 else -Q, P, R)
    assert not pred.BandedLQ(N, n, m, AB).weights(Q, -P, R)
