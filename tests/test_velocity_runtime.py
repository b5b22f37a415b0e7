"""Velocity-form qLMPC (4.16) on the robot of Section 4.4: the QP, the obstacles, Tests 1 and 2."""
import copy
import tomllib

import numpy as np
import pytest

from lpvcert.model import model_from_dict
from lpvcert.runtime.velocity import VelocityController, closed_loop_cost, simulate_velocity

ROBOT = "examples/robot_velocity.toml"
CART = "examples/robot_velocity_cartesian.toml"
L1, L2 = 0.3048, 0.4064          # Table 4.1
X0 = np.array([0.0, -np.pi / 2, 0.0, 0.0])


def spec_of(path):
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def end_effector(X):
    X = np.atleast_2d(X)
    t1, t12 = X[:, 0], X[:, 0] + X[:, 1]
    return np.column_stack([L1 * np.sin(t1) + L2 * np.sin(t12), L1 * np.cos(t1) + L2 * np.cos(t12)])


def recursion_cost(model, ctrl, x, u_prev, DU):
    """J of (4.16a) and delta x_N by the recursion (4.10) at the scheduling of the prediction,
    independently of the condensed matrices."""
    xi = model.velocity_state(x, u_prev)
    xa, u = x.copy(), u_prev.copy()
    J = 0.0
    for du in DU:
        u = u + du
        A, B, C, Ax, Bx = (M[0] for M in model.matrices(model.schedule(xa, u)))
        e = C @ xi - ctrl.y_sp
        d = xi[model.l:]
        J += e @ ctrl.Q1 @ e + d @ ctrl.Q2 @ d + du @ ctrl.R @ du
        xi, xa = A @ xi + B @ du, xa + Ax @ xi + Bx @ du
    e = xi[:model.l] - ctrl.y_sp
    return J + e @ ctrl.P @ e, xi[model.l:]


def test_one_step_solves_4_16():
    m = model_from_dict(spec_of(CART))
    ctrl = VelocityController(m, horizon=20, iterations=30, tol=1e-10, constraints=())
    ctrl.set_point([0.0, 0.5])
    u_prev = m.equilibrium_input(X0)
    np.testing.assert_allclose(m.f(X0, u_prev), 0, atol=1e-12)               # a robot at rest
    r = ctrl.step(X0, u_prev)
    assert r.flag == "" and r.delta < 1e-8
    J, dxN = recursion_cost(m, ctrl, X0, u_prev, r.DU)
    assert abs(J - r.cost) <= 1e-8 * J                                          # converged: consistent scheduling
    assert np.abs(dxN).max() < 1e-9                                             # (4.16e)
    U = u_prev + np.cumsum(r.DU, axis=0)                                        # (4.16d)
    assert np.all(np.abs(U) <= 5 + 1e-9)
    np.testing.assert_allclose(r.u, U[0])
    # optimality at the converged scheduling: no feasible direction (null space of (4.16e),
    # inactive bounds) lowers the condensed cost
    mats = ctrl._matrices(r.X, np.vstack([U, U[-1:]]))
    q = ctrl._qp(mats, m.velocity_state(X0, u_prev), X0, u_prev, r.X[1:], r.Y[1:])
    Z = np.linalg.svd(q["E"])[2][q["E"].shape[0]:].T
    grad = q["H"] @ r.DU.ravel() + q["g"]
    if not np.any(np.abs(np.abs(U) - 5) < 1e-7):
        assert np.abs(Z.T @ grad).max() < 1e-6 * np.abs(grad).max()


def test_warm_start_is_the_shifted_solution():
    m = model_from_dict(spec_of(CART))
    ctrl = VelocityController(m, horizon=20, iterations=1, constraints=())
    ctrl.set_point([0.0, 0.5])
    u_prev = m.equilibrium_input(X0)
    r0 = ctrl.step(X0, u_prev)
    x1 = m.plant_step(X0, r0.u)
    # one iteration from the Step I candidate (DU*_1.., 0): the candidate meets (4.16e) for the
    # previous prediction, so it is feasible up to the plant/model mismatch of one step
    cand = np.vstack([r0.DU[1:], np.zeros((1, 2))])
    J_c, dxN = recursion_cost(m, ctrl, x1, r0.u, cand)
    r1 = ctrl.step(x1, r0.u)
    assert r1.cost <= J_c + 1e-6 * J_c + 1e2 * np.abs(dxN).max()
    assert r1.cost < r0.cost


def test_ceiling_short_run_keeps_the_obstacle():
    m = model_from_dict(spec_of(ROBOT))
    ctrl = VelocityController(m, horizon=15, iterations=5, tol=1e-5)              # ceiling active in the file
    run = simulate_velocity(ctrl, X0, 150)
    pz = end_effector(run["x_sub"].reshape(-1, 4))[:, 1]
    assert pz.max() <= 0.55                                                     # (4.21) on the plant's sub-steps
    assert pz.max() > 0.54                                                      # the obstacle is reached (binding)
    assert set(run["flags"]) == {""}


@pytest.mark.slow
@pytest.mark.parametrize("obstacle", ["ceiling", "circle"])
def test_obstacle_runs(obstacle):
    """Section 4.4.3: y0 = [0, -pi/2] -> y_sp = [0, pi/2], |tau| <= 2.5, N = 15; the obstacle is
    never violated by the plant (RK4 sub-steps); the run reaches the set point or stops."""
    spec = spec_of(ROBOT)
    if obstacle == "circle":
        spec["cost"]["Q"][1][1] = 4.0                                           # Q1 = diag(1, 4)
    m = model_from_dict(spec)
    ctrl = VelocityController(m, horizon=15, iterations=5, tol=1e-5, constraints=(obstacle,))
    run = simulate_velocity(ctrl, X0, 2500)
    P = end_effector(run["x_sub"].reshape(-1, 4))
    if obstacle == "ceiling":
        assert P[:, 1].max() <= 0.55
    else:
        assert np.hypot(P[:, 0] - 0.4, P[:, 1] - 0.8).min() >= 0.4
    assert np.all(np.abs(run["u"]) <= 2.5 + 1e-9)
    xf = run["x"][-1]
    # with this gentle tuning (R = I on Du) theta1 creeps back to 0 slowly after the obstacle:
    # at 25 s it is within 0.04 rad and still approaching
    reached = np.abs(xf[:2] - [0, np.pi / 2]).max() < 5e-2 and abs(xf[0]) < abs(run["x"][1700, 0])
    stopped = np.abs(run["x"][-50:, 2:]).max() < 1e-3
    assert reached or stopped, xf


@pytest.mark.slow
def test_cartesian_test_1_converges_to_all_three_set_points():
    m = model_from_dict(spec_of(CART))
    ctrl = VelocityController(m, horizon=20, iterations=5, tol=1e-6, constraints=())
    sps = [[0.0, 0.5], [-0.4064, 0.5], [-0.4064, 0.3048]]
    seg = 300
    run = simulate_velocity(ctrl, X0, 3 * seg, setpoints=[(i * seg, s) for i, s in enumerate(sps)])
    for i, s in enumerate(sps):
        y_end = end_effector(run["x"][(i + 1) * seg])[0]
        assert np.abs(y_end - s).max() < 1e-3, (i, y_end)
    assert np.all(np.abs(run["u"]) <= 5 + 1e-9)
    assert np.isfinite(closed_loop_cost(run, ctrl))


@pytest.mark.slow
def test_cartesian_test_2_converges_to_the_constrained_optimum():
    """x + z <= 0.25 makes y_sp,1 unreachable: the output converges to argmin ||y - y_sp,1||_T^2
    on the line x + z = 0.25 (Theorem 4.1, item 2), computed here by its KKT system."""
    m = model_from_dict(spec_of(CART))
    ctrl = VelocityController(m, horizon=20, iterations=5, tol=1e-6, constraints=("line",))
    run = simulate_velocity(ctrl, X0, 400, setpoints=[(0, [0.0, 0.5])])
    T = 250 * np.diag([1000.0, 5000.0])
    a, ysp = np.array([1.0, 1.0]), np.array([0.0, 0.5])
    K = np.block([[2 * T, a[:, None]], [a[None, :], np.zeros((1, 1))]])
    y_star = np.linalg.solve(K, np.r_[2 * T @ ysp, 0.25])[:2]
    y_end = end_effector(run["x"][-1])[0]
    assert np.abs(y_end - y_star).max() < 1e-3, (y_end, y_star)
    Y = end_effector(run["x_sub"].reshape(-1, 4))
    assert (Y.sum(axis=1)).max() <= 0.25 + 2e-3
