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


# ============================================================== properties (bounded hypothesis runs)
class watchdog:
    """Kill the test process with a traceback of every thread when a step hangs (a hang inside
    compiled code cannot be interrupted; this way CI fails loudly instead of waiting forever)."""

    def __init__(self, seconds=120):
        self.seconds = seconds

    def __enter__(self):
        import faulthandler
        faulthandler.dump_traceback_later(self.seconds, exit=True)

    def __exit__(self, *exc):
        import faulthandler
        faulthandler.cancel_dump_traceback_later()


SPECIAL = [0.0, -0.0, 5e-324, -5e-324, 2.2e-308, 1e-300, -1e-300, 1e300, -1e300, 1.7976931348623157e308,
           np.nan, np.inf, -np.inf, 1e3, -1e3, 1e6, 1e10, 1e-162, 3.6e-6]
wild_value = st.one_of(st.sampled_from(SPECIAL), st.floats(allow_nan=True, allow_infinity=True),
                       st.floats(-1.0, 1.0))


def hostile_states(n, base, max_size=6):
    """States near ``base`` (terminal set active there) with some entries wild, or all wild."""
    def near(b):
        return st.tuples(st.floats(0.6, 1.1), st.lists(st.one_of(st.none(), wild_value), min_size=n, max_size=n)).map(
            lambda t: np.array([t[0] * b[i] if w is None else w for i, w in enumerate(t[1])], float))
    one = st.one_of(st.lists(wild_value, min_size=n, max_size=n).map(lambda v: np.array(v, float)),
                    *[near(np.asarray(b, float)) for b in base])
    return st.lists(one, min_size=1, max_size=max_size)


def _check(lo, hi, x, r, cost=True):
    u = np.asarray(r.u, float)
    assert u.shape == lo.shape and within(u, lo, hi), (x, u, r.flag)
    if not np.all(np.isfinite(x)):
        assert r.flag, x
    if cost and not r.flag:
        assert np.isfinite(r.cost) and np.all(np.isfinite(np.asarray(r.U, float))), (x, r.cost)


@functools.lru_cache(maxsize=None)
def _ss(backend, cert, N):
    from lpvcert.runtime import Controller
    v = verified(cert)
    return Controller(v.model, N, certificate=v, backend=backend)


ADIP_ACTIVE = ([0.85, 0.0, 0.0, 0.0], [0.9, 0.0, 0.1, -0.2], [-0.8, 0.01, 0.0, 0.0])


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_state_space_hostile_sequences_with_the_terminal_set_active(backend, data):
    """Hostile states and targets around states where the ellipsoid is active (N = 40), the
    caller's arrays untouched, and back to unflagged certified steps after the wild states."""
    c = _ss(backend, ADIP_CONST, 40)
    lo, hi = c.u_lo, c.u_hi
    if data.draw(st.booleans()):
        c.reset()
    with watchdog():
        for x in data.draw(hostile_states(4, ADIP_ACTIVE)):
            ext = ()
            if data.draw(st.integers(0, 4)) == 0:
                ext = (np.array(data.draw(st.lists(wild_value, min_size=4, max_size=4)), float),
                       np.array([data.draw(wild_value)], float))
            keep = [x.copy()] + [e.copy() for e in ext]
            r = c.step(x, *ext)
            for a, b in zip(keep, (x,) + ext):
                assert np.array_equal(a, b, equal_nan=True)        # the caller's arrays are not written
            _check(lo, hi, x, r)
        flags = [c.step(np.array([0.05, 0.0, 0.0, 0.0])).flag for _ in range(3)]
    assert flags[-1] == "", flags                                   # recovered within three steps


@pytest.mark.parametrize("hessian", ["gauss-newton", "exact"])
@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_exact_hostile_sequences_with_the_terminal_set_active(hessian, data):
    from lpvcert.runtime.exact import ExactController
    key = ("exact", hessian)
    if key not in _EXACT:
        v = verified(ADIP_CONST)
        _EXACT[key] = ExactController(v.model, 40, certificate=v, hessian=hessian,
                                      backend="numba" if numba_available() else "python")
    c = _EXACT[key]
    lo, hi = c.u_lo, c.u_hi
    with watchdog():
        for x in data.draw(hostile_states(4, ADIP_ACTIVE, max_size=4)):
            _check(lo, hi, x, c.step(x))
        flags = [c.step(np.array([0.05, 0.0, 0.0, 0.0])).flag for _ in range(3)]
    assert flags[-1] == "", flags


_EXACT = {}


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_velocity_hostile_states_inputs_and_set_points(backend, data):
    c = _VEL.get(backend) or _VEL.setdefault(backend, velocity(backend, horizon=10))
    lo, hi = c.model.input_bounds[:, 0], c.model.input_bounds[:, 1]
    vec = lambda k: st.lists(wild_value, min_size=k, max_size=k).map(lambda v: np.array(v, float))  # noqa: E731
    with watchdog():
        for _ in range(data.draw(st.integers(1, 4))):
            x, up = data.draw(vec(4)), data.draw(st.one_of(vec(2), st.just(np.zeros(2))))
            kw = {"y_sp": data.draw(vec(2))} if data.draw(st.integers(0, 3)) == 0 else {}
            keep = (x.copy(), up.copy())
            r = c.step(x, up, **kw)
            assert np.array_equal(keep[0], x, equal_nan=True) and np.array_equal(keep[1], up, equal_nan=True)
            _check(lo, hi, x, r)
            if not (np.all(np.isfinite(up)) and np.all(np.isfinite(x))):
                assert r.flag
    c.set_point(c.model.simulation["y_sp"])


_VEL = {}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seq=st.lists(st.tuples(wild_value, wild_value), min_size=1, max_size=6))
def test_offset_free_hostile_measurements_and_set_points(seq):
    c = _OF.get("c") or _OF.setdefault("c", offset_free("numpy", horizon=5))
    with watchdog():
        for y, ref in seq:
            r = c.step(np.array([y]), np.array([ref]))
            assert within(r.u, c.u_lo, c.u_hi), (y, ref, r.u, r.flag)
            if not (np.isfinite(y) and np.isfinite(ref)):
                assert r.flag, (y, ref)
    c.reset()


_OF = {}


# ============================================================== memory over 10^4 steps
MEMORY_SCRIPT = r"""
import gc, sys, warnings
import numpy as np
warnings.simplefilter("ignore")
from lpvcert.runtime import Controller, load_verified
from lpvcert.runtime.exact import ExactController
v = load_verified("certificates/adip.corollary-3.1.affine.json", prove=False)
vc = load_verified("certificates/adip.corollary-3.1.constant.json", prove=False)
kind, be = sys.argv[1], sys.argv[2]
c = (Controller(v.model, 40, certificate=v, backend=be) if kind == "ss"
     else ExactController(vc.model, 20, certificate=vc, backend=be))
rng = np.random.default_rng(7)
SPECIAL = np.array([0.0, 5e-324, 1e-300, 1e300, -1e300, np.nan, np.inf, -np.inf, 1e3, 1e6])
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20
def step(k):
    x = rng.choice(SPECIAL, size=4) if k % 3 == 0 else rng.normal(size=4) * 0.02
    ext = (rng.normal(size=4) * 0.002, np.zeros(1)) if (kind == "ss" and k % 7 == 0) else ()
    c.step(x, *ext)
for k in range(2000):          # warm-up: lazy imports, caches
    step(k)
gc.collect()
r0 = rss()
for k in range(10000):
    step(k)
gc.collect()
print("growth", rss() - r0)
print("returned")
"""


@pytest.mark.slow
@pytest.mark.parametrize("kind, backend", [("ss", b) for b in BACKENDS] + [("exact", "numba" if numba_available()
                                                                             else "python")])
def test_memory_does_not_grow_over_ten_thousand_hostile_steps(kind, backend):
    p = subprocess.run([sys.executable, "-c", MEMORY_SCRIPT, kind, backend], cwd=ROOT, capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0 and "returned" in p.stdout, p.stderr[-2000:]
    growth = float(p.stdout.split("growth")[1].split()[0])
    assert growth < 4.0, f"RSS grew by {growth:.1f} MiB over 10^4 steps"


@pytest.mark.parametrize("kind", ["numpy", "numba", "exact"])
def test_switching_between_regulation_and_a_target_restarts_the_cost_monitor(kind):
    """Found: the cost monitor restarted only between two targets; from regulation (no target)
    to a target it compared the new problem's cost with the old one's (cost_decrease_ok False:
    a false alarm), and back to regulation as well.  Both are new targets now."""
    from lpvcert.runtime import Controller
    from lpvcert.runtime.exact import ExactController
    if kind == "numba" and not numba_available():
        pytest.skip("numba not installed")
    v = verified(ADIP_CONST)
    make = (lambda: ExactController(v.model, 10, certificate=v, backend="numba" if numba_available() else "python")
            ) if kind == "exact" else (lambda: Controller(v.model, 10, certificate=v, backend=kind))
    x, xs, us = np.array([0.02, 0.0, 0.0, 0.0]), np.array([0.05, 0.0, 0.0, 0.0]), np.zeros(1)
    c = make()
    for _ in range(3):
        c.step(x)
    r = c.step(x, xs, us)                                  # regulation -> target
    assert r.cost_decrease_ok is None and r.flag == "", (r.cost_decrease_ok, r.flag)
    for _ in range(2):
        r = c.step(x, xs, us)
    assert r.cost_decrease_ok is not None                  # same target: monitored
    r = c.step(x)                                          # target -> regulation
    assert r.cost_decrease_ok is None and r.flag == "", (r.cost_decrease_ok, r.flag)
    assert c.step(x).cost_decrease_ok is not None


# ============================================================== bounded memory: the Theorem 7.1 log
def test_theorem_7_1_monitor_log_is_bounded():
    """Found: DissipativeController.step appended one tuple of monitors to a list per step,
    forever (~190 bytes a step: 1.8 MiB per 10^4 steps in a loop that never stops).  It is a
    bounded deque now; simulate_theorem_7_1 keeps the whole run's monitors."""
    from lpvcert.runtime import DissipativeController
    from lpvcert.runtime import dissipative as D
    c = DissipativeController.from_certificate(os.path.join(CERTS, "example_7_4.theorem-7.1.json"), backend="numpy",
                                               prove=False)
    c.log = D.collections.deque(maxlen=50)        # the same code path with a small bound
    for k in range(120):
        c.step(np.array([0.01, -0.01]) if k % 2 else np.array([np.nan, 0.0]))
    assert len(c.log) == 50
    c.reset()
    assert c.log.maxlen == D.LOG_STEPS <= 10 ** 6 and len(c.log) == 0
    run = D.simulate_theorem_7_1(None, [0.05, -0.05], 12, controller=c)
    assert len(run["monitors"]["applied"]) == 12 and None not in run["monitors"]["applied"]


# ============================================================== IO: previews
ROBOT_TRACK = os.path.join(CERTS, "robot_io.theorem-5.1-tracking.json")


def test_io_huge_preview_never_gives_an_unflagged_step_with_infinite_cost():
    """Found: without the terminal set, a preview r(k..k+N) with an entry -1e300 (finite, so
    taken) gave an unflagged step with cost = inf (the QP's cost and gradient overflowed, the
    QP still returned a finite U).  Now such a solve counts as failed: the flagged fallback."""
    from lpvcert.runtime import IOController
    c = IOController.from_certificate(verified(ROBOT_TRACK), horizon=1, iterations=4, terminal_constraint=False)
    y = np.array([-0.015476262054987646, -0.008189413417789875])
    r = c.step(y, np.array([[-1e300, 0.09], [0.06, -0.03]]), np.array([[-0.03, -0.05], [0.03, 0.098]]))
    assert "qp data not finite" in r.flag and within(r.u, c.u_lo, c.u_hi), (r.flag, r.u)
    r = c.step(y, np.zeros((2, 2)))
    assert r.flag == "" and np.isfinite(r.cost)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_io_hostile_outputs_set_points_and_previews(data):
    from lpvcert.runtime import IOController
    term = data.draw(st.booleans())
    key = ("io", term)
    if key not in _IO:
        _IO[key] = IOController.from_certificate(verified(ROBOT_TRACK), horizon=5, terminal_constraint=term)
    c = _IO[key]
    vec = lambda k: st.lists(wild_value, min_size=k, max_size=k).map(lambda v: np.array(v, float))  # noqa: E731
    with watchdog():
        for _ in range(data.draw(st.integers(1, 4))):
            y = data.draw(vec(2))
            q = data.draw(st.integers(0, 3))
            ext = () if q == 0 else (data.draw(vec(2)),) if q == 1 else \
                (np.array(data.draw(st.lists(vec(2), min_size=1, max_size=8))),)
            r = c.step(y, *ext)
            assert within(r.u, c.u_lo, c.u_hi), (y, ext, r.u, r.flag)
            if not np.all(np.isfinite(y)):
                assert r.flag
            if not r.flag:
                assert np.isfinite(r.cost), (y, ext)


_IO = {}


# ============================================================== numbers beyond the float range
@pytest.mark.parametrize("kind", ["ss", "exact", "theorem-7.1", "io", "velocity", "offset-free"])
def test_a_python_int_beyond_the_float_range_is_an_infinite_state_not_an_overflow_error(kind):
    """Found: a state with a Python int like 10**400 (an upstream integer overflow, a JSON
    number) raised OverflowError out of every controller's step (np.asarray(x, float)); it is
    +-inf now, as Decimal('1e400') already was: a flagged step.  What is no number at all
    (complex, a 0-d value for a vector) is one ControllerError, also for Theorem 7.1."""
    from lpvcert.runtime import Controller, ControllerError, DissipativeController, IOController
    from lpvcert.runtime.exact import ExactController
    v = verified(ADIP_CONST)
    if kind == "ss":
        c, n, call = Controller(v.model, 10, certificate=v, backend="numpy"), 4, None
    elif kind == "exact":
        c, n, call = ExactController(v.model, 10, certificate=v, backend="numba" if numba_available() else "python"), 4, None
    elif kind == "theorem-7.1":
        c, n, call = DissipativeController.from_certificate(os.path.join(CERTS, "example_7_4.theorem-7.1.json"),
                                                           backend="numpy", prove=False), 2, None
    elif kind == "io":
        c, n, call = IOController.from_certificate(verified(ROBOT_TRACK), horizon=5), 2, None
    elif kind == "velocity":
        c, n = velocity("numpy"), 4
        call = lambda x: c.step(x, [0, 0])                 # noqa: E731
    else:
        c, n = offset_free("numpy"), 1
        call = lambda x: c.step(x, [0.0])                  # noqa: E731
    call = call or c.step
    lo, hi = np.asarray(c.model.input_bounds, float).T
    for big in (10 ** 400, -10 ** 400):
        for x in ([big] + [0] * (n - 1), np.array([big] + [0] * (n - 1), dtype=object)):
            r = call(x)
            assert r.flag and within(r.u, lo, hi), (kind, r.flag, r.u)
    if kind == "velocity":
        r = c.step(np.zeros(4), [10 ** 400, 0])
        assert r.flag and within(r.u, lo, hi)
        r = c.step(np.zeros(4), [0, 0], y_sp=[10 ** 400, 0])
        assert "set point not finite" in r.flag
    if kind in ("ss", "exact"):
        r = c.step(np.zeros(4), [10 ** 400, 0, 0, 0], [0])
        assert within(r.u, lo, hi)
    if kind not in ("velocity", "offset-free"):
        for bad in ([1j] + [0] * (n - 1), np.float64(0.1), []):
            with pytest.raises(ControllerError):
                c.step(bad)


@pytest.mark.parametrize("cert", ["robot_io.theorem-5.1.json", "robot_io.theorem-5.1-tracking.json"])
def test_io_non_finite_set_point_is_refused_not_kept_for_ever(cert):
    """Found: a set point with a NaN (r = (-1000, nan)) is kept for the following steps (r=None
    reuses it), and every later QP was non-finite: 40 steps later still 'qp failed (non-finite
    solution)', never recovered.  It is refused now (flagged, the previous set point kept)."""
    from lpvcert.runtime import IOController
    c = IOController.from_certificate(verified(os.path.join(CERTS, cert)), horizon=30, iterations=1)
    r = c.step(np.array([-1.8629995066394499e-218, -1.096405432939486e-193]), np.array([-1000.0, np.nan]))
    assert "set point not finite" in r.flag and within(r.u, c.u_lo, c.u_hi)
    flags = [c.step(np.zeros(2)).flag for _ in range(3)]
    assert flags[-1] == "", flags
