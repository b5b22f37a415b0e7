"""A runtime step never raises (issue 11.4): for any state -- nan, inf, 1e300, tiny, far outside
the parameter box -- the state-space, IO and Theorem 7.1 controllers return a finite input
within the input bounds, flagged whenever the step fell back, on both engines."""
from __future__ import annotations

import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from lpvcert.runtime import Controller, DissipativeController, IOController
from lpvcert.runtime._numba import numba_available

BACKENDS = ["numpy"] + (["numba"] if numba_available() else [])
ADIP_AFFINE = "certificates/adip.corollary-3.1.affine.json"
EX74 = "certificates/example_7_4.theorem-7.1.json"
ROBOT = "certificates/robot_io.theorem-5.1.json"


# ---------------------------------------------------------------- the one place controllers are built
@functools.lru_cache(maxsize=None)
def controller(kind, backend="numpy"):
    """The controllers under test (built once per module run).  Adapt here when the
    construction API changes."""
    if kind == "state-space":
        return Controller.from_certificate(ADIP_AFFINE, horizon=10, backend=backend, prove=False)
    if kind == "theorem-7.1":
        return DissipativeController.from_certificate(EX74, backend=backend, prove=False)
    if kind == "io":
        return IOController.from_certificate(ROBOT, horizon=8, prove=False)
    raise ValueError(kind)


def bounds(ctrl):
    model = ctrl.model
    ib = np.asarray(model.input_bounds, float)
    return ib[:, 0], ib[:, 1]


def check(ctrl, x, r):
    lo, hi = bounds(ctrl)
    u = np.asarray(r.u, float)
    assert u.shape == lo.shape and np.all(np.isfinite(u)), (x, u)
    assert np.all(u >= lo) and np.all(u <= hi), (x, u, lo, hi)
    if not np.all(np.isfinite(x)):
        assert r.flag, x                                     # a non-finite state always falls back
    if not r.flag:                                           # an unflagged step is a real solution
        assert np.all(np.isfinite(np.asarray(r.U, float))) and np.isfinite(r.cost), x


values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(
    [0.0, 1e-300, -1e-300, 5e-324, 1e300, -1e300, 1e3, -1e3, 1e6, np.nan, np.inf, -np.inf, 0.1, -0.05]))


def states(n):
    return st.lists(st.lists(values, min_size=n, max_size=n), min_size=1, max_size=3)


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_state_space_step_never_raises(backend, data):
    ctrl = controller("state-space", backend)
    seq = data.draw(states(ctrl.n))
    if data.draw(st.booleans()):
        ctrl.reset()
    for x in seq:
        x = np.array(x, float)
        check(ctrl, x, ctrl.step(x))
    r = ctrl.step(np.array([0.05, 0.0, 0.0, 0.0]))           # and it recovers afterwards
    check(ctrl, np.zeros(4), r)


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_theorem_7_1_step_never_raises(backend, data):
    ctrl = controller("theorem-7.1", backend)
    n = ctrl.model.n
    for x in data.draw(states(n)):
        x = np.array(x, float)
        check(ctrl, x, ctrl.step(x))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_io_step_never_raises(data):
    ctrl = controller("io")
    l = ctrl.l
    for y in data.draw(states(l)):
        y = np.array(y, float)
        r = ctrl.step(y)
        lo, hi = bounds(ctrl)
        u = np.asarray(r.u, float)
        assert np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi), (y, u)
        if not np.all(np.isfinite(y)):
            assert r.flag


@pytest.mark.parametrize("backend", BACKENDS)
def test_issue_example_far_outside_the_box(backend):
    """The reported failure: W(rho) of the affine certificate is not definite far outside the box
    (Cholesky failed in the fallback); and about a quarter of the steps at |x| >= 1e3 raised."""
    ctrl = controller("state-space", backend)
    ctrl.reset()
    r = ctrl.step([0, 0, 100, 0])
    check(ctrl, np.array([0, 0, 100, 0.0]), r)
    assert r.flag                                            # rho is far outside P: flagged
    rng = np.random.default_rng(0)
    flagged = 0
    for k in range(60):
        x = rng.normal(size=4) * 10.0 ** rng.uniform(3, 12)
        if k % 7 == 0:
            ctrl.reset()
        r = ctrl.step(x)
        check(ctrl, x, r)
        flagged += bool(r.flag)
    assert flagged >= 30                                     # such states are not certified: they say so


@pytest.mark.parametrize("backend", BACKENDS)
def test_emergency_then_recovery_is_cold(backend):
    """After a non-finite state the next step starts cold (no warm start from nan) and solves."""
    ctrl = controller("state-space", backend)
    ctrl.reset()
    ctrl.step([0.05, 0, 0, 0])
    r = ctrl.step([np.nan, 0, 0, 0])
    assert "state not finite" in r.flag and np.all(np.isfinite(r.u))
    r2 = ctrl.step([0.05, 0, 0, 0])
    assert r2.flag == "" and r2.cost_decrease_ok is None and np.isfinite(r2.cost)


def test_bad_shape_is_one_clear_error():
    from lpvcert.runtime import ControllerError
    ctrl = controller("state-space", "numpy")
    with pytest.raises(ControllerError, match="4 numbers"):
        ctrl.step([1.0, 2.0])
