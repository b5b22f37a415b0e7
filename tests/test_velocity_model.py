"""Velocity-based linearization (Section 4.2): the model-file type "velocity"."""
import copy
import tomllib

import numpy as np
import pytest
import scipy.linalg

from lpvcert.model import ModelError, load_model, model_from_dict

ROBOT = "examples/robot_velocity.toml"
CART = "examples/robot_velocity_cartesian.toml"


def spec_of(path):
    with open(path, "rb") as fh:
        return tomllib.load(fh)


def with_(spec, **disc):
    s = copy.deepcopy(spec)
    s["discretization"].update(disc)
    return model_from_dict(s)


def integrate_velocity(model, x0, u_prev, U):
    """Open loop: xi(k+1) = A xi + B Du (4.10), x(k+1) = x + Ax xi + Bx Du, rho from the model's
    own prediction.  Returns the outputs y_k = C xi_k and states x_k, k = 0..K."""
    xi = model.velocity_state(x0, u_prev)
    x, up = np.array(x0, float), np.array(u_prev, float)
    Y, X = [model.h(x)], [x]
    for u in U:
        A, B, C, Ax, Bx = (M[0] for M in model.matrices(model.schedule(x, u)))
        du = u - up
        xi, x = A @ xi + B @ du, x + Ax @ xi + Bx @ du
        up = np.asarray(u, float)
        Y.append(xi[:model.l])
        X.append(x)
    return np.array(Y), np.array(X)


def plant(model, x0, U):
    X = [np.array(x0, float)]
    for u in U:
        X.append(model.plant_step(X[-1], u, substeps=20))
    return np.array(X)


def test_jacobians_match_finite_differences():
    m = load_model(CART)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, u = rng.uniform(-1, 1, 4), rng.uniform(-2, 2, 2)
        Fx, Fu, Hx = (M[0] for M in m.jacobians(m.schedule(x, u)))
        e = 1e-6
        Fx_fd = np.column_stack([(m.f(x + e * d, u) - m.f(x - e * d, u)) / (2 * e) for d in np.eye(4)])
        Fu_fd = np.column_stack([(m.f(x, u + e * d) - m.f(x, u - e * d)) / (2 * e) for d in np.eye(2)])
        Hx_fd = np.column_stack([(m.h(x + e * d) - m.h(x - e * d)) / (2 * e) for d in np.eye(4)])
        np.testing.assert_allclose(Fx, Fx_fd, atol=1e-6)
        np.testing.assert_allclose(Fu, Fu_fd, atol=1e-6)
        np.testing.assert_allclose(Hx, Hx_fd, atol=1e-8)


def test_scheduling_is_found_from_the_jacobians():
    m = load_model(ROBOT)
    assert m.parameters == ["theta1", "theta2", "omega1", "omega2", "tau1", "tau2"]    # (4.19)
    np.testing.assert_allclose(m.parameter_set[4:], [[-2.5, 2.5], [-2.5, 2.5]])         # from input_bounds


def test_euler_matrices_are_4_20_and_taylor_is_the_exponential():
    spec = spec_of(CART)
    m = with_(spec, method="euler", order=1)          # the example itself uses Taylor order 2
    rho = m.schedule([0.3, -1.2, 0.5, -0.4], [0.7, -0.3])
    A, B, C = (M[0] for M in m.matrices(rho)[:3])
    Fx, Fu, Hx = (M[0] for M in m.jacobians(rho))
    Ac = np.block([[np.zeros((2, 2)), Hx], [np.zeros((4, 2)), Fx]])
    np.testing.assert_allclose(A, np.eye(6) + 0.01 * Ac, atol=1e-15)                # (4.20)
    np.testing.assert_allclose(B, np.vstack([np.zeros((2, 2)), Fu]), atol=1e-15)
    np.testing.assert_allclose(C, np.hstack([np.eye(2), np.zeros((2, 4))]))
    mt = with_(spec, method="taylor", order=12)
    At, Bt = (M[0] for M in mt.matrices(rho)[:2])
    E = scipy.linalg.expm(0.01 * Ac)
    np.testing.assert_allclose(At, E, atol=1e-13)
    np.testing.assert_allclose(Bt, E @ np.vstack([np.zeros((2, 2)), Fu]), atol=1e-12)


@pytest.mark.parametrize("disc", [{"method": "euler", "order": 1}, {"method": "taylor", "order": 3}])
def test_velocity_model_reproduces_the_nonlinear_trajectory_to_first_order(disc):
    """Integrating (4.10) open loop along a torque profile reproduces the robot's Cartesian
    trajectory (full nonlinear plant, RK4), with an error that halves with Ts (first order)."""
    spec = spec_of(CART)
    errs = []
    for Ts in (0.01, 0.005, 0.0025):
        m = with_(spec, Ts=Ts, **disc)
        x0 = np.array([0.2, -1.3, 0.0, 0.0])
        ug = m.equilibrium_input(x0)
        t = np.arange(int(round(0.6 / Ts))) * Ts
        U = ug + np.column_stack([0.4 * np.sin(3 * t), -0.3 * np.sin(2 * t + 0.5) + 0.2 * t])
        Y, X = integrate_velocity(m, x0, ug, U)
        Xp = plant(m, x0, U)
        Yp = m.h(Xp)
        errs.append(max(np.abs(Y - Yp).max(), np.abs(X[:, :2] - Xp[:, :2]).max()))
    assert errs[0] < 1.5e-2                  # 0.6 s at Ts = 10 ms: under 15 mm (rad)
    r1, r2 = errs[0] / errs[1], errs[1] / errs[2]
    assert 1.6 < r1 < 2.5 and 1.6 < r2 < 2.5, errs


def _discrete_spec(output):
    return {"name": "pendulum-d", "type": "velocity", "time": "discrete", "states": ["x1", "x2"],
            "inputs": ["u"], "outputs": ["y"], "simulation": {"Ts": 0.01},
            "definitions": {"h": "0.01"},
            "equations": {"x1": "x1 + h*x2", "x2": "x2 + h*(-9.81*sin(x1) - 0.5*x2 + u)"},
            "output_equations": {"y": output}, "scheduling_set": {"x1": [-3, 3]},
            "cost": {"Q": [[1, 0, 0], [0, 0, 0], [0, 0, 0]], "R": [[1]], "alpha": 1}}


@pytest.mark.parametrize("output,form", [("x1", "4.8"), ("sin(x1)", "4.9")])
def test_discrete_velocity_model(output, form):
    """(4.8) for a linear output, (4.9) for a nonlinear one: integrated along a trajectory of
    x(k+1) = f(x_k, u_k) they follow it with the error of the mean-value approximation x~ = x_k."""
    m = model_from_dict(_discrete_spec(output))
    assert m.linear_output == (form == "4.8")
    x_prev = np.array([0.5, 0.0])
    u = np.array([0.1])
    xs = [x_prev, m.f(x_prev, u)]
    K = 150
    Useq = [np.array([0.1 + 0.5 * np.sin(0.05 * k)]) for k in range(K)]
    for uk in Useq:
        xs.append(m.f(xs[-1], uk))
    xs = np.array(xs)
    # velocity model from k = 1: xi_1 built from x_1, x_0, input u_0 = 0.1
    xi = m.velocity_state(xs[1], u, x_prev=xs[0])
    x, up = xs[1].copy(), u
    err = 0.0
    for k, uk in enumerate(Useq):
        A, B, C, Ax, Bx = (M[0] for M in m.matrices(m.schedule(x, uk)))
        du = uk - up
        xi, x = A @ xi + B @ du, x + Ax @ xi + Bx @ du
        up = uk
        y_model = (C @ xi)[0] if form == "4.8" else xi[0] + m.jacobians(m.schedule(x, uk))[2][0] @ xi[1:]
        err = max(err, abs(y_model - m.h(xs[k + 2])[0]), np.abs(x - xs[k + 2]).max())
    assert err < 5e-3
    if form == "4.9":
        C = m.matrices(m.schedule(xs[1], u))[2][0]
        np.testing.assert_allclose(C, [[1.0, np.cos(xs[1][0]), 0.0]])               # C(rho) = [I, Hx]


def test_bad_velocity_models_are_refused():
    spec = spec_of(ROBOT)
    bad = copy.deepcopy(spec)
    del bad["scheduling_set"]["omega1"]
    with pytest.raises(ModelError, match="scheduling_set.omega1"):
        model_from_dict(bad)
    bad = copy.deepcopy(spec)
    bad["cost"]["Q"][0][3] = 1.0
    bad["cost"]["Q"][3][0] = 1.0
    with pytest.raises(ModelError, match="block diagonal"):
        model_from_dict(bad)
    bad = copy.deepcopy(spec)
    bad["output_equations"]["y1"] = "tau1"
    with pytest.raises(ModelError):
        model_from_dict(bad)
