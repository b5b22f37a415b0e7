"""The compiled velocity-form step (lpvcert.runtime._numba_velocity) against the numpy/DAQP path:
the QP solver on its own, and closed loops of the robot with the obstacles active."""
import tomllib

import numpy as np
import pytest

pytest.importorskip("numba")
daqp = pytest.importorskip("daqp")

from lpvcert.model import model_from_dict  # noqa: E402
from lpvcert.runtime import _numba_velocity as NV  # noqa: E402
from lpvcert.runtime.velocity import VelocityController, simulate_velocity  # noqa: E402

ROBOT = "examples/robot_velocity.toml"
L1, L2 = 0.3048, 0.4064          # Table 4.1


def robot(circle=False):
    with open(ROBOT, "rb") as fh:
        spec = tomllib.load(fh)
    if circle:
        spec["cost"]["Q"][1][1] = 4.0                # Q1 = diag(1, 4) for the circle (4.4.3)
    return model_from_dict(spec)


def pz(X):
    return L1 * np.cos(X[:, 0]) + L2 * np.cos(X[:, 0] + X[:, 1])


def gi(H, g, E, e, Ci, lo, hi, warm=None, maxit=10000):
    n, nr = len(g), len(lo)
    x = np.zeros(n)
    ws = [np.zeros((n, n)) for _ in range(3)] + [np.zeros(n) for _ in range(4)]
    warm = np.zeros((nr, 2), np.int8) if warm is None else warm
    st, it, na = NV.gi_qp(H, g, E, e, np.ascontiguousarray(Ci), lo, hi, np.ones(nr, np.int64), warm, x, *ws,
                          np.zeros(n, np.int64), np.zeros(n), maxit, 1e-9)
    return st, x, warm


@pytest.mark.parametrize("seed", range(6))
def test_goldfarb_idnani_matches_daqp(seed):
    """Random strictly convex QPs with equalities and two-sided rows: the same minimizer as
    DAQP (at its tight tolerance), a feasible point, and the active set re-used as a warm start
    gives the same point."""
    rng = np.random.default_rng(seed)
    n, meq, nr = 12, 2, 30
    M = rng.normal(size=(n, n))
    H = M @ M.T + 0.5 * np.eye(n)
    g = 3 * rng.normal(size=n)
    E, e = rng.normal(size=(meq, n)), rng.normal(size=meq)
    Ci = rng.normal(size=(nr, n))
    x0 = np.linalg.lstsq(E, e, rcond=None)[0]               # a feasible point exists
    c = Ci @ x0
    lo, hi = c - rng.uniform(0.05, 1, nr), c + rng.uniform(0.05, 1, nr)
    lo[::5] = -np.inf
    st, x, warm = gi(H, g, E, e, Ci, lo.copy(), hi.copy())
    assert st == NV.QP_OK
    A = np.vstack([E, Ci])
    sense = np.zeros(meq + nr, np.int32)
    sense[:meq] = 5
    xd, _, flag, _ = daqp.solve(H, g, A, np.concatenate([e, hi]), np.concatenate([e, lo]), sense, primal_tol=1e-12)
    assert flag == 1
    np.testing.assert_allclose(x, xd, atol=1e-8 * max(1.0, np.abs(xd).max()))
    assert np.abs(E @ x - e).max() < 1e-10
    assert np.all(Ci @ x <= hi + 1e-9) and np.all(Ci @ x >= lo - 1e-9)
    assert warm.sum() >= 1                                   # some row is active at the optimum
    st2, x2, _ = gi(H, g, E, e, Ci, lo.copy(), hi.copy(), warm=warm.copy())
    assert st2 == NV.QP_OK
    np.testing.assert_allclose(x2, x, atol=1e-10 * max(1.0, np.abs(x).max()))


def test_goldfarb_idnani_reports_infeasible_and_limit():
    rng = np.random.default_rng(3)
    n = 5
    H, g = np.eye(n), rng.normal(size=n)
    E, e = np.zeros((0, n)), np.zeros(0)
    Ci = np.vstack([np.eye(n)[0], np.eye(n)[0]])
    st, _, _ = gi(H, g, E, e, Ci, np.array([1.0, -np.inf]), np.array([np.inf, 0.0]))    # x0 >= 1 and x0 <= 0
    assert st == NV.QP_INFEASIBLE
    Ci = np.eye(n)
    st, _, _ = gi(H, np.full(n, -10.0), E, e, Ci, np.full(n, -1.0), np.full(n, 1.0), maxit=2)
    assert st == NV.QP_MAXIT


def closed_loops(model, constraint, y_sp, steps):
    runs = []
    for backend in ("numba", "numpy"):
        ctrl = VelocityController(model, horizon=20, iterations=5, tol=1e-5, constraints=(constraint,),
                                  backend=backend)
        assert ctrl.backend == backend
        run = simulate_velocity(ctrl, np.array([0.0, -np.pi / 2, 0.0, 0.0]), steps, setpoints=[(0, y_sp)])
        runs.append((ctrl, run))
    return runs


@pytest.mark.parametrize("y_sp", [[0.0, np.pi / 2], [0.4, 1.2], [-0.5, 1.9]])
def test_compiled_step_is_the_numpy_step_with_the_ceiling(y_sp):
    """Three set points with the ceiling (4.21) active: the compiled step and the numpy/DAQP
    step give the same inputs and states to rounding, the compiled one never fell back."""
    model = robot()
    (cn, rn), (cp, rp) = closed_loops(model, "ceiling", y_sp, 120)
    assert cn.kernel_fallbacks == 0 and not any(rn["flags"]) and not any(rp["flags"])
    assert np.max(pz(rn["x"])) > 0.545 - 2e-3                # the arm reaches the ceiling: the row binds
    np.testing.assert_allclose(rn["u"], rp["u"], atol=1e-7)
    np.testing.assert_allclose(rn["x"], rp["x"], atol=1e-8)
    np.testing.assert_allclose(rn["monitors"]["cost"], rp["monitors"]["cost"], rtol=1e-8)
    assert rn["monitors"]["iterations"] == rp["monitors"]["iterations"]
    assert np.all(np.abs(rn["u"]) <= 2.5 + 1e-9)


def test_compiled_step_is_the_numpy_step_with_the_circle():
    model = robot(circle=True)
    (cn, rn), (cp, rp) = closed_loops(model, "circle", [0.0, np.pi / 2], 120)
    assert cn.kernel_fallbacks == 0
    np.testing.assert_allclose(rn["u"], rp["u"], atol=1e-7)
    np.testing.assert_allclose(rn["monitors"]["violation"], rp["monitors"]["violation"], atol=1e-9)


def test_compiled_step_falls_back_to_daqp():
    """A compiled QP that does not finish (iteration limit forced to 1) hands the step to the
    numpy/DAQP path: the same step as the numpy controller, the fallback counted."""
    model = robot()
    cn = VelocityController(model, horizon=20, iterations=5, tol=1e-5, constraints=("ceiling",), backend="numba")
    cp = VelocityController(model, horizon=20, iterations=5, tol=1e-5, constraints=("ceiling",), backend="numpy")
    cn.kernel.iv[7] = 1
    x = np.array([0.0, -np.pi / 2, 0.0, 0.0])
    u = model.equilibrium_input(x)
    fell = 0
    for _ in range(4):
        a, b = cn.step(x, u), cp.step(x, u)
        np.testing.assert_allclose(a.DU, b.DU, atol=1e-12)
        fell += "qp_iterations" not in a.info                # a compiled step reports its QP iterations
        x, u = model.plant_step(x, a.u), a.u
    assert fell >= 2 and cn.kernel_fallbacks == fell          # (a step whose QP needs no row still finishes)


def test_backend_numpy_has_no_kernel_and_bad_backend_is_refused():
    model = robot()
    assert VelocityController(model, horizon=5, backend="numpy").kernel is None
    from lpvcert.runtime.velocity import VelocityControllerError
    with pytest.raises(VelocityControllerError):
        VelocityController(model, horizon=5, backend="fortran")


def _pendulum(output):
    return {"name": "pendulum-d", "type": "velocity", "time": "discrete", "states": ["x1", "x2"],
            "inputs": ["u"], "outputs": ["y"], "simulation": {"Ts": 0.01, "y_sp": [0.3]},
            "definitions": {"h": "0.01"},
            "equations": {"x1": "x1 + h*x2", "x2": "x2 + h*(-9.81*sin(x1) - 0.5*x2 + u)"},
            "output_equations": {"y": output}, "scheduling_set": {"x1": [-3, 3]},
            "input_bounds": {"u": [-5.0, 5.0]}, "state_bounds": {"x2": [-0.4, 0.4]},
            "constraints": {"cap": {"expr": "y + 0.2*y**2", "upper": 0.25, "on": "outputs"}},
            "cost": {"Q": [[1000, 0, 0], [0, 0, 0], [0, 0, 0]], "R": [[0.01]], "alpha": 1}}


def _taylor_robot():
    with open(ROBOT, "rb") as fh:
        spec = tomllib.load(fh)
    spec["discretization"].update(method="taylor", order=3)
    spec["state_bounds"] = {"omega1": [-1.5, 1.5]}
    return spec


@pytest.mark.parametrize("which", ["taylor", "discrete-4.8", "discrete-4.9"])
def test_compiled_step_other_discretizations(which):
    """Taylor-3 (B = A [0; Fu], Bx = S Fu) with a state bound, and the discrete forms (4.8) and
    (4.9) with an output constraint and a state bound: the compiled step is the numpy step."""
    if which == "taylor":
        model, steps, cons = model_from_dict(_taylor_robot()), 40, ("ceiling",)
        x0 = np.array([0.0, -np.pi / 2, 0.0, 0.0])
    else:
        model = model_from_dict(_pendulum("x1" if which.endswith("4.8") else "sin(x1)"))
        steps, cons, x0 = 80, ("cap",), np.array([0.0, 0.0])
    runs = []
    for backend in ("numba", "numpy"):
        ctrl = VelocityController(model, horizon=15, iterations=4, tol=1e-7, constraints=cons, backend=backend)
        runs.append((ctrl, simulate_velocity(ctrl, x0, steps)))
    (cn, rn), (cp, rp) = runs
    assert cn.backend == "numba" and cn.kernel_fallbacks == 0 and not any(rp["flags"])
    np.testing.assert_allclose(rn["u"], rp["u"], atol=1e-7)
    np.testing.assert_allclose(rn["monitors"]["cost"], rp["monitors"]["cost"], rtol=1e-7, atol=1e-10)
    if which != "taylor":                                   # the bounds bind: x2 and the output cap
        y = model.h(rp["x"])[:, 0]
        assert np.max(rp["x"][:, 1]) > 0.4 - 1e-3 and np.max(y + 0.2 * y ** 2) > 0.25 - 1e-3
