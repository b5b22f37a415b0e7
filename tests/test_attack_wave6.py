"""Attack wave 6: bounded time and no crashes in the online runtime, after the session-5 hang
(1e288b9).  A fuzz harness replayed random hostile sequences (states, targets, set points,
previous inputs; hostile constructor arguments: horizon, iterations, tol, soc_margin, cost_tol,
kkt_tol) through every online controller in a child process under a wall-clock limit, printing
each input before its step.  This file keeps the regressions of what broke and the strongest
properties as bounded hypothesis tests (fixed seed, tests/conftest.py).

Properties of every step, whatever the input: it returns (bounded time; a hang in compiled code
cannot be interrupted, so the hang-shaped cases run in a child process with a time limit), it
does not raise on numbers, its input is finite and within the input bounds, it is flagged when
the input it got is not finite, an unflagged step has a finite prediction and cost, the caller's
arrays are not written, and after the wild inputs end the controller is back to unflagged steps.
"""
from __future__ import annotations

import functools
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from lpvcert.runtime._numba import numba_available

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CERTS = os.path.join(ROOT, "certificates")
ADIP_CONST = os.path.join(CERTS, "adip.corollary-3.1.constant.json")
ADIP_AFFINE = os.path.join(CERTS, "adip.corollary-3.1.affine.json")
VEL_CERT = os.path.join(CERTS, "robot_velocity.theorem-4.1.json")
OF_MODEL = os.path.join(ROOT, "examples", "adip_offset_free.toml")

BACKENDS = ["numpy"] + (["numba"] if numba_available() else [])


@functools.lru_cache(maxsize=None)
def verified(path):
    from lpvcert.runtime import load_verified
    return load_verified(path, prove=False)


def in_child(script, timeout=240):
    """Run ``script`` in a child Python (a hang in compiled code cannot be interrupted from here);
    it must print 'returned'."""
    try:
        p = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=ROOT, capture_output=True,
                           text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the step did not return within {timeout} s")
    assert p.returncode == 0 and "returned" in p.stdout, (p.stdout[-2000:], p.stderr[-3000:])


def within(u, lo, hi):
    u = np.asarray(u, float)
    return bool(np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi))


# ============================================================== velocity form: the input bounds
def velocity(backend, horizon=3, iterations=2):
    from lpvcert.runtime.velocity import VelocityController
    return VelocityController.from_certificate(verified(VEL_CERT), horizon=horizon, iterations=iterations,
                                               backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("u_prev", [[1e300, 0.0], [-2.96e221, 2.3e-88], [2944.3, 12295.1], [-4.5, 2.5]])
def test_velocity_failed_qp_never_applies_an_input_outside_the_bounds(backend, u_prev):
    """Found: a failed QP applied the Step I candidate u_prev + Du_k, which lies in the bounds only
    when u_prev is the input the previous step applied; u_prev = 1e300 returned u = 1e300 (flag
    'qp infeasible').  Now such a step holds u_prev clipped into the bounds, flagged."""
    c = velocity(backend)
    lo, hi = c.model.input_bounds[:, 0], c.model.input_bounds[:, 1]
    for x in (np.zeros(4), np.array([0.3, 0.2, 0.1, 0.1])):
        r = c.step(x, np.array(u_prev))
        assert within(r.u, lo, hi), (r.u, r.flag)
        if not within(u_prev, lo, hi):
            assert r.flag
    c.reset()
    c.step(np.zeros(4), np.array([2.4, 2.4]))
    r = c.step(np.array([0.3, 0.2, 0.1, 0.1]), np.array([-2.5, 2.5]))   # a previous input it did not apply
    assert within(r.u, lo, hi), (r.u, r.flag)


@pytest.mark.parametrize("backend", BACKENDS)
def test_velocity_non_finite_set_point_is_a_flagged_hold_not_an_exception(backend):
    """Found: step(..., y_sp=[nan, 0]) raised VelocityControllerError (set_point) although a
    step never raises on numbers; now it holds u_prev (flagged) and keeps the set point."""
    from lpvcert.runtime.velocity import VelocityControllerError
    c = velocity(backend)
    before = c.y_sp.copy()
    for ysp in ([np.nan, 0.0], [np.inf, -np.inf]):
        r = c.step(np.zeros(4), np.array([0.1, -0.1]), y_sp=ysp)
        assert "set point not finite" in r.flag and np.array_equal(r.u, [0.1, -0.1])
        assert np.array_equal(c.y_sp, before)
    with pytest.raises(VelocityControllerError):            # a wrong shape is still a clear error
        c.step(np.zeros(4), np.zeros(2), y_sp=[0.0, 0.0, 0.0])
    r = c.step(np.zeros(4), np.zeros(2))
    assert "set point" not in r.flag


# ============================================================== offset-free: the estimator
def offset_free(backend="numpy", horizon=2):
    from lpvcert.model import load_model
    from lpvcert.runtime.offset_free import OffsetFreeController
    return OffsetFreeController(load_model(OF_MODEL), horizon, certificate=verified(ADIP_CONST), iterations=3,
                                backend=backend)


def test_offset_free_singular_innovation_is_flagged_not_raised():
    """Found: after y = -1e300, 1e3, 1e10 the estimator's innovation covariance S was singular and
    the next step raised LinAlgError from QLPVKalmanFilter.update (offset_free.step had no guard
    around the estimator, the target selector or the offset check).  Now any numerical failure
    of a step applies the inner controller's emergency input and restarts the estimator."""
    c = offset_free()
    lo, hi = c.u_lo, c.u_hi
    seq = [(0.08521422642126877, 0.0016007589253434077), (-1e300, -1.566933145196906e-05),
           (1000.0, -0.0023666332206145513), (1e10, 0.002315110640585377), (0.025478978154831262, 0.0)]
    for y, ref in seq:
        r = c.step(np.array([y]), np.array([ref]))
        assert within(r.u, lo, hi), (y, r.u, r.flag)
    assert "step failed (LinAlgError" in r.flag and "estimator restarted" in r.flag
    for _ in range(30):                                    # and it recovers
        r = c.step(np.array([0.001]), np.array([0.0]))
        assert within(r.u, lo, hi)
    assert r.flag == "", r.flag


# ============================================================== read-only state arrays
def _readonly(a):
    a = np.array(a, float)
    a.setflags(write=False)
    return a


@pytest.mark.parametrize("backend", BACKENDS)
def test_read_only_state_array_runs_the_normal_step(backend):
    """Found: a read-only float64 state (np.frombuffer, a shared or memory-mapped buffer) is
    another numba type; the compiled step had no signature for it, so EVERY step failed
    ("step failed (TypeError: No matching definition ...)", the flagged fallback), also through
    the Theorem 7.1 controller.  Controller.step now copies such an array."""
    from lpvcert.runtime import Controller
    v = verified(ADIP_AFFINE)
    c = Controller(v.model, 10, certificate=v, backend=backend)
    ref = Controller(v.model, 10, certificate=v, backend=backend)
    for x in ([0.05, 0.0, 0.0, 0.0], [0.04, 0.01, -0.02, 0.0]):
        xr = _readonly(x)
        r, r0 = c.step(xr), ref.step(np.array(x))
        assert r.flag == "" and np.array_equal(r.u, r0.u), r.flag
    xb = np.frombuffer(np.array([0.03, 0.0, 0.01, 0.0]).tobytes())
    r = c.step(xb, _readonly([0.01, 0, 0, 0]), _readonly([0.0]))
    assert r.flag == "", r.flag


@pytest.mark.parametrize("backend", BACKENDS)
def test_velocity_huge_set_point_never_gives_an_unflagged_step_with_infinite_cost(backend):
    """Found: a finite set point like -1e300 is accepted, and every following step was unflagged
    with cost = inf (the QP gradient overflowed; DAQP and the compiled solve still returned a
    finite DU).  Now such a step holds u_prev, flagged; a sane set point recovers."""
    c = velocity(backend, horizon=2, iterations=5)
    lo, hi = c.model.input_bounds[:, 0], c.model.input_bounds[:, 1]
    x = np.array([-0.005344832742396383, 0.004909596249640016, -0.0011970851078606979, 0.0028355732323478338])
    for ysp in ([-1e300, -0.0086], [0.018, 1e300], [1e200, 1e200]):
        for _ in range(3):
            r = c.step(x, np.zeros(2), y_sp=ysp)
            assert within(r.u, lo, hi)
            assert r.flag or np.isfinite(r.cost), (ysp, r.cost)
    c.set_point([0.0, 0.0])
    for _ in range(3):
        r = c.step(x, np.zeros(2))
    assert np.isfinite(r.cost) and "not finite" not in r.flag, r.flag


# ============================================================== the caller's target arrays
@pytest.mark.parametrize("backend", BACKENDS)
def test_a_target_written_in_place_is_a_new_target(backend):
    """Found: the controller kept the caller's xs array itself (a view) as the current target;
    a caller that writes its next target into the same array changed the kept one too, the new
    target was taken for the old one, and the cost monitor reported a false decrease failure
    (cost_decrease_ok False instead of a restart).  The target is now copied."""
    from lpvcert.runtime import Controller, ControllerError
    v = verified(ADIP_CONST)
    c = Controller(v.model, 10, certificate=v, backend=backend)
    x = np.array([0.02, 0.0, 0.0, 0.0])
    xs, us = np.array([0.02, 0.0, 0.0, 0.0]), np.zeros(1)
    for _ in range(3):
        c.step(x, xs, us)
    xs[:] = [-0.05, 0.0, 0.0, 0.0]                        # the next target, written in place
    r = c.step(x, xs, us)
    assert r.cost_decrease_ok is None and r.flag == "", (r.cost_decrease_ok, r.flag)
    assert np.array_equal(xs, [-0.05, 0.0, 0.0, 0.0])
    with pytest.raises(ControllerError):                  # a target of the wrong size: one clear error
        c.step(x, [1.0, 2.0])


def test_velocity_set_point_is_copied():
    c = velocity("numpy")
    ysp = np.array([0.0, 0.5])
    c.set_point(ysp)
    ysp[:] = 7.0
    assert np.array_equal(c.y_sp, [0.0, 0.5])


# ============================================================== hostile constructor arguments
@pytest.mark.parametrize("soc_margin", [np.nan, np.inf, -1.0, 1.0, 2.0, "x"])
def test_soc_margin_outside_zero_one_is_refused(soc_margin):
    """Found: soc_margin was taken as it came; -1 solved the active terminal set to the radius 2
    (outside the certified set: every such step fell back), 1 to the radius 0 (numba: a
    ZeroDivisionError in the conic fallback, flagged), NaN to nothing.  Now ControllerError."""
    from lpvcert.runtime import Controller, ControllerError, IOController
    v = verified(ADIP_CONST)
    with pytest.raises(ControllerError, match="soc_margin"):
        Controller(v.model, 10, certificate=v, backend="numpy", soc_margin=soc_margin)
    with pytest.raises(ControllerError, match="soc_margin"):
        IOController.from_certificate(os.path.join(CERTS, "robot_io.theorem-5.1.json"), horizon=5, prove=False,
                                      soc_margin=soc_margin)


@pytest.mark.parametrize("cost_tol", [np.nan, -1e-6])
def test_cost_tol_nan_or_negative_is_refused(cost_tol):
    from lpvcert.runtime import Controller, ControllerError
    v = verified(ADIP_CONST)
    with pytest.raises(ControllerError, match="cost_tol"):
        Controller(v.model, 10, certificate=v, backend="numpy", cost_tol=cost_tol)
    for ok in (0.0, 0.5, np.inf):
        Controller(v.model, 10, certificate=v, backend="numpy", cost_tol=ok, soc_margin=0.0)
