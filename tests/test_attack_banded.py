"""Attack on the numpy engine's banded box QP (prediction.BandedLQ, the dual of the regulation
LQ problem solved by one banded Cholesky): where can it give a wrong U while the condensed path
gives a right one?

The dual system S = C Hw^-1 C' mixes the inverse weights 1/(2q_i), 1/(2r_i), (2P)^-1: its
rounding is eps times the largest of them, while U lives in the directions of the smallest.
A stage weight spread of 1e13 (q = 1e-9 next to P ~ 1e6 on the ADIP) made U wrong by 2e-4
relative (87 times the backward-stable bound N m cond(H) eps |U| at cond(H) ~ 3e8); on random
models a spread of 1e13..1e18 gave errors of 1e-4 up to 100% at cond(H) ~ 10 (the condensed
Cholesky: 1e-16).  ``BandedLQ`` now refuses weights whose spread ``kappa`` (an upper bound on
cond(Hw), once per weight setting) exceeds ``KAPPA_MAX``; the engine then condenses.
Ill-conditioning from the dynamics (unstable A(rho), long horizons) is not a reason to
condense: there the band is as accurate as, or more accurate than, the condensed H.

References: the box QP's optimum in extended precision (np.longdouble, the condensed QP from
its definition, iterative refinement), accepted as a reference only where cond(H) eps_ld is far
below the bounds checked.
"""
from __future__ import annotations

import numpy as np
import pytest

from lpvcert.runtime import prediction as pred
from lpvcert.runtime import qp

from test_numpy_engine_lean import _adip, _qp_optimum, _sync

EPS = np.finfo(float).eps
LD = np.longdouble


def _reference(A, B, x0, Q, R, P):
    """U = -H^-1 g of the regulation QP (3.7) in extended precision, and cond_2(H)."""
    N, n, m = B.shape
    A, B, x0 = A.astype(LD), B.astype(LD), x0.astype(LD)
    Gam = np.zeros((N * n, N * m), LD)
    free = np.zeros((N, n), LD)
    Phi = np.eye(n, dtype=LD)
    for i in range(N):
        Phi = A[i] @ Phi
        free[i] = Phi @ x0
        T = np.eye(n, dtype=LD)
        for j in range(i, -1, -1):
            Gam[i * n:(i + 1) * n, j * m:(j + 1) * m] = T @ B[j]
            T = T @ A[j]
    Qh = np.zeros((N * n, N * n), LD)
    for i in range(N):
        Qh[i * n:(i + 1) * n, i * n:(i + 1) * n] = Q if i < N - 1 else P
    Rh = np.kron(np.eye(N), R).astype(LD)
    H = 2 * (Gam.T @ Qh @ Gam + Rh)
    g = 2 * (Gam.T @ Qh @ free.reshape(-1))
    H64 = H.astype(float)
    u = np.linalg.solve(H64, (-g).astype(float)).astype(LD)
    for _ in range(6):
        u = u + np.linalg.solve(H64, (-g - H @ u).astype(float)).astype(LD)
    return u.astype(float), float(np.linalg.cond(H64))


def _random_case(rng, N, n, m, radius, spread):
    A0 = rng.normal(size=(n, n))
    A0 *= radius / max(abs(np.linalg.eigvals(A0)))
    A = A0 + 0.05 * rng.normal(size=(N, n, n))
    B = rng.normal(size=(N, n, m))
    h = spread / 2.0
    Q = np.diag(10.0 ** rng.uniform(-h, h, n))
    R = np.diag(10.0 ** rng.uniform(-h, h, m))
    V = np.linalg.qr(rng.normal(size=(n, n)))[0]
    P = V @ np.diag(10.0 ** rng.uniform(-h, h, n)) @ V.T
    x0 = rng.normal(size=n) * 10.0 ** rng.uniform(-3, 3)
    return A, B, x0, Q, R, P


def _band(A, B, Q, R, P, kappa_max=None):
    N, n, m = B.shape
    AB = np.concatenate([A, B], axis=2)
    bl = pred.BandedLQ(N, n, m, AB)
    if kappa_max is not None:
        bl.KAPPA_MAX = kappa_max                       # an instance attribute: the guard off
    return bl, bl.weights(Q, P, R)


def _spread(Q, R, P):
    w = np.concatenate([np.diag(Q), np.diag(R), np.linalg.eigvalsh(P)])
    return float(w.max() / w.min())


def test_badly_spread_weights_are_refused_and_were_wrong():
    """A stage weight q = 4.6e-10 next to r = 5e3 (n = m = 1, N = 40, cond(H) ~ 3): the dual
    solve was 1.8e-4 off the optimum relative to |U| (the condensed Cholesky 2e-16); now the
    band refuses the weights (kappa > KAPPA_MAX) and the condensed solve meets its bound."""
    rng = np.random.default_rng(0)
    N = 40
    A = 1.0 + 0.05 * rng.normal(size=(N, 1, 1))
    B = rng.normal(size=(N, 1, 1))
    Q, R, P, x0 = np.diag([4.58e-10]), np.diag([5.09e3]), np.eye(1), np.array([1.0])
    Uref, cond = _reference(A, B, x0, Q, R, P)
    bound = N * cond * EPS * np.linalg.norm(Uref)
    bl, ok = _band(A, B, Q, R, P)
    assert not ok and bl.kappa > bl.KAPPA_MAX and bl.kappa >= _spread(Q, R, P)
    off, ok_off = _band(A, B, Q, R, P, kappa_max=np.inf)
    assert ok_off
    U_off = off.solve(x0)
    assert np.abs(U_off - Uref).max() > 1e5 * bound   # the loss the guard prevents
    cd = pred.Condenser(N, 1, 1)
    cd.weights(Q, P, R)
    cd.target(np.zeros(1), np.zeros(1))
    cd.build(A, B, x0)
    U_dense = -qp.spd_solve(cd.H.copy(), cd.g.copy())
    assert np.abs(U_dense - Uref).max() <= bound


def test_engine_with_a_tiny_stage_weight_condenses_and_meets_the_bound():
    """The ADIP closed loop (numpy engine, N = 40) with the stage weight of the third state
    1e-9 instead of 0.1 (kappa ~ 1.6e15): every step's U within N m cond(H_FF) eps |U|_2 of the
    box QP's optimum in extended precision (:func:`_qp_optimum`).  The band took these weights
    before the guard and missed that bound by a factor of ~90."""
    a = _adip(iterations=1, terminal_constraint=False)
    Q = np.diag([200.0, 1000.0, 1e-9, 10.0])
    a.Q = Q.copy()
    a.ws.Q[:] = Q
    x = np.array([0.2, 0.0, 0.0, 0.0])
    for k in range(30):
        r = a.step(x)
        assert not r.flag, k
        Uref, bound, _ = _qp_optimum(a)
        assert np.abs(a.ws.U.reshape(-1) - Uref).max() <= bound, k
        x = a.model.plant_step(x, r.u)
    assert not a.engine.band.ok and a.engine.band.kappa > pred.BandedLQ.KAPPA_MAX


def test_the_adip_weights_keep_the_band():
    """The certificate's weights (q down to 0.1, P up to 1.5e6: kappa ~ 1.6e7) stay on the
    banded path (the common step of the benchmark)."""
    a = _adip(iterations=1, terminal_constraint=False)
    a.step(np.array([0.2, 0.0, 0.0, 0.0]))
    bl = a.engine.band
    assert bl.ok and bl.kappa <= bl.KAPPA_MAX
    assert bl.kappa >= _spread(a.ws.Q, a.ws.R, a.ws.P)


@pytest.mark.parametrize("seed", range(4))
def test_random_models_band_meets_the_condensed_bound_or_is_refused(seed):
    """Random quasi-LPV sequences (N 10..64, n 1..4, m 1..2, spectral radius 0.5..1.1 plus
    5% variation per step), weights spread over up to 10^12, states over 10^+-3: where the band
    takes the weights, its U is within N m (cond(H) + kappa) eps |U|_2 of the optimum in
    extended precision (the condensed Cholesky's own bound is N m cond(H) eps |U|_2; kappa is
    the dual's extra rounding); where it refuses them, kappa > KAPPA_MAX.  Instances whose
    reference cannot resolve the bound (cond(H) > 1e13) are skipped."""
    rng = np.random.default_rng(1000 + seed)
    taken = refused = 0
    for _ in range(12):
        N = int(rng.choice([10, 24, 40, 64]))
        n, m = int(rng.integers(1, 5)), int(rng.integers(1, 3))
        A, B, x0, Q, R, P = _random_case(rng, N, n, m, float(rng.choice([0.5, 0.9, 1.0, 1.05, 1.1])),
                                         float(rng.uniform(0.0, 12.0)))
        Uref, cond = _reference(A, B, x0, Q, R, P)
        if cond > 1e13:
            continue
        bl, ok = _band(A, B, Q, R, P)
        assert bl.kappa >= _spread(Q, R, P) * (1 - 1e-12)
        if not ok:
            assert bl.kappa > bl.KAPPA_MAX
            refused += 1
            continue
        U = bl.solve(x0)
        assert U is not None
        bound = N * m * (cond + bl.kappa) * EPS * max(np.linalg.norm(Uref), 1e-300)
        assert np.abs(U - Uref).max() <= bound
        taken += 1
    assert taken >= 3


def test_engine_against_the_controller_path_with_hostile_states_and_targets():
    """The numpy engine (band where it applies) and the controller's path (every QP by
    BoxQP / DAQP) from the same workspace each step, on the ADIP with the terminal set, along a
    sequence of states that includes nan, inf, 1e300, a denormal and a large state that
    activates bounds, and a target switched on and off: the same flags, the same monitors, U
    within the sum of both bounds of the optimum of each one's QP."""
    a = _adip(iterations=1, terminal_constraint=True)
    b = _adip(iterations=1, terminal_constraint=True)
    b.engine._own_qp = False
    model = a.model
    x = np.array([0.3, 0.0, 0.0, 0.0])
    xs, us = np.array([0.0, 0.05, 0.0, 0.0]), np.array([0.01])
    hostile = {5: np.nan, 9: np.inf, 13: 1e300, 17: 5e-324, 21: 3.0}
    for k in range(32):
        xk = x.copy()
        if k in hostile:
            xk[int(k % 4)] = hostile[k]
        t = (xs, us) if 24 <= k < 28 else (None, None)
        _sync(a, b)
        ra, rb = a.step(xk, *t), b.step(xk, *t)
        assert bool(ra.flag) == bool(rb.flag), (k, ra.flag, rb.flag)
        for key in ("terminal_active", "rho_in_P", "cost_decrease_ok", "candidate_ok"):
            assert getattr(ra, key) == getattr(rb, key), (k, key)
        if not ra.flag:
            bounds = []
            for c in (a, b):
                Uref, bound, _ = _qp_optimum(c)
                if not ra.terminal_active:
                    assert np.abs(c.ws.U.reshape(-1) - Uref).max() <= bound, k
                bounds.append(bound)
            assert np.abs(ra.U - rb.U).max() <= max(sum(bounds), 1e-9), k
        assert np.isfinite(ra.u).all() and np.isfinite(rb.u).all()
        x = model.plant_step(x, ra.u)
