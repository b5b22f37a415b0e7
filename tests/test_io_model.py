"""Input-output qLPV models (lpvcert.model.io): parsing, the latent state (5.14), A_hat, B_hat,
the normalization by A0, prediction (5.10)-(5.11), v(r), the robot (5.22) and bad files."""
import copy

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from lpvcert.model import ModelError, load_model, model_from_dict
from lpvcert.model.io import IOModel, io_model

B = [0.0715, 0.0058, 0.0114, 0.3264, 0.3957, 0.6254, 0.0749, 0.0705, 1.1261]   # Table 4.1


def small_spec(**over):
    """l = 1, m = 1, ndy = 2, ndu = 2, A0 != I, scheduled on y(k-1) and u(k-1)."""
    spec = {"name": "small-io", "type": "input-output", "outputs": ["y"], "inputs": ["u"],
            "parameters": ["p", "q"],
            "matrices": {"A0": [["2 + 0.5*cos(p)"]], "A1": [["1.1 + 0.2*p"]], "A2": [["-0.3*q"]],
                         "B1": [["1 + 0.1*p**2"]], "B2": [["0.4"]]},
            "scheduling": {"p": "y_1", "q": "u_1"},
            "parameter_set": {"p": [-1, 1], "q": [-2, 2]},
            "input_bounds": {"u": [-1, 1]},
            "cost": {"Q": [[1.0]], "R": [[0.1]]}}
    spec.update(over)
    return spec


def small_step(yp, up, p=None, q=None):
    """The recursion of small_spec written out by hand: 2 output lags, 2 input lags;
    p = y(k-1), q = u(k-1) unless given."""
    p = yp[0] if p is None else p
    q = up[0] if q is None else q
    a0 = 2 + 0.5 * np.cos(p)
    return ((1.1 + 0.2 * p) * yp[0] - 0.3 * q * yp[1] + (1 + 0.1 * p ** 2) * up[0] + 0.4 * up[1]) / a0


def test_latent_names_sizes_and_registration():
    m = model_from_dict(small_spec())
    assert isinstance(m, IOModel) and m.type == "input-output"
    assert (m.l, m.m, m.ndy, m.ndu, m.n, m.n_rho) == (1, 1, 2, 2, 4, 2)
    assert m.states == ["y_1", "y_2", "u_1", "u_2"]
    assert m.sha256 == model_from_dict(copy.deepcopy(m.spec)).sha256


def test_A_hat_B_hat_structure_and_normalization():
    m = model_from_dict(small_spec())
    Ah, Bh = m.AB(np.array([0.5, -1.0]))
    a0 = 2 + 0.5 * np.cos(0.5)
    np.testing.assert_allclose(Ah, [[1.2 / a0, 0.3 / a0, 1.025 / a0, 0.4 / a0],
                                    [1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 1, 0]], atol=1e-15)
    np.testing.assert_allclose(Bh, [[0], [0], [1], [0]])


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-0.5, 0.5), min_size=30, max_size=30), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3))
def test_latent_model_reproduces_the_io_recursion_exactly(us, y1, y2):
    m = model_from_dict(small_spec())
    y_init, u_init = np.array([[y1], [y2]]), np.array([[0.1], [-0.2]])
    y = m.simulate(y_init, u_init, np.array(us)[:, None])
    # by hand
    yp, up, ref = [y1, y2], [0.1, -0.2], []
    for u in us + [None]:
        yk = small_step(yp, up)
        ref.append(yk)
        yp, up = [yk, yp[0]], [u, up[0]]
    np.testing.assert_allclose(y[:, 0], ref[:len(y)], rtol=0, atol=1e-14)
    # the latent state model x+ = A_hat(rho(x)) x + B_hat u gives the same outputs
    x = m.latent_state(y_init, u_init)
    for k, u in enumerate(us):
        x = m.latent_step(x, [u])
        assert x[0] == pytest.approx(y[k, 0], abs=1e-14)      # first block of x(k+1) is y(k)
        assert x[2] == u


def test_prediction_matrices_match_the_recursion():
    m = model_from_dict(small_spec())
    rng = np.random.default_rng(3)
    y_init, u_init = np.array([[0.2], [-0.1]]), np.array([[0.3], [0.1]])
    U = rng.uniform(-0.5, 0.5, size=(8, 1))
    y = m.simulate(y_init, u_init, U)                 # y(0..8)
    # parameters along the trajectory: rho_t = varrho(x(t)) with x(t) = [y(t-1), y(t-2), u(t-1), u(t-2)]
    ys = np.vstack([y_init[::-1], y])                 # y(-2), y(-1), y(0), ...
    us = np.vstack([u_init[::-1], U])                 # u(-2), u(-1), u(0), ...
    # predict from k = 0: Y = [y(1..N)], U = [u(0..N-1)], rho_k..rho_{k+N-1} in the equations of y(1..N)
    N = 6
    rho = np.array([m.schedule(np.r_[ys[t + 2], ys[t + 1], us[t + 2], us[t + 1]]) for t in range(N)])
    pm = m.prediction_matrices(rho)
    Yp = np.r_[y[0], y_init[0]]                       # y(0), y(-1)
    Up = u_init[0]                                    # u(-1)
    Ypred = pm["Phi"] @ Yp + pm["Phi_u"] @ Up + pm["Gamma"] @ U[:N, 0]
    np.testing.assert_allclose(Ypred, y[1:N + 1, 0], atol=1e-14)
    assert pm["Af"][0, 0] == pytest.approx(2 + 0.5 * np.cos(rho[0, 0]))   # A0 on the diagonal


def test_steady_input_and_permutation():
    m = model_from_dict(small_spec(scheduling={"p": "y_1", "q": "0.5*y_2"}))
    u_s, rho_s = m.steady_input(np.array([[0.4], [-0.6]]))
    for r, u, rs in zip([0.4, -0.6], u_s[:, 0], rho_s):
        assert small_step([r, r], [u, u], q=0.5 * r) == pytest.approx(r, abs=1e-13)
        np.testing.assert_allclose(rs, [r, 0.5 * r])
    T = m.permutation()
    np.testing.assert_array_equal(T @ np.array([1.0, 2.0, 3.0, 4.0]), [2.0, 1.0, 4.0, 3.0])


def test_python_builder_equals_the_file_vocabulary():
    s = small_spec()
    m = io_model("small-io", ["y"], ["u"], ["p", "q"], s["matrices"], s["scheduling"], s["parameter_set"],
                 [[1.0]], [[0.1]], input_bounds=s["input_bounds"])
    assert m.sha256 == model_from_dict({**s, "time": "discrete"}).sha256
    assert m.scheduling_map()[0].tolist() == [[1, 0, 0, 0], [0, 0, 1, 0]]


# ---------------------------------------------------------------------------- the robot (5.22)
def robot_matrices(theta, Ts=0.01):
    b1, b2, b3, b4, b5, b6, b7, b8, b9 = B
    c2 = np.cos(theta[1])
    M = np.array([[b1 + b2 + 2 * b3 * c2, b2 + b3 * c2], [b7 - b8 + b3 * c2, b7]])
    s1, s12 = np.sinc(theta[0] / np.pi), np.sinc((theta[0] + theta[1]) / np.pi)
    K = np.array([[-b4 * s12 - b5 * s1, -b4 * s12], [-b4 * s12, -b4 * s12]])
    D = np.diag([b6, b9])
    return M / Ts ** 2 + D / (2 * Ts), K - 2 * M / Ts ** 2, M / Ts ** 2 - D / (2 * Ts)   # (5.22), left side


def test_robot_model_is_5_22_with_the_sign_of_5_1(examples):
    m = load_model(examples / "robot_io.toml")
    assert m.states == ["theta1_1", "theta2_1", "theta1_2", "theta2_2", "tau1_1", "tau2_1"]
    th = np.array([0.7, -1.2])
    A0, A1, A2 = robot_matrices(th)
    Ah, Bh = m.AB(th)
    np.testing.assert_allclose(Ah[:2, :2], -np.linalg.solve(A0, A1), rtol=1e-12)     # -A0^-1 A1
    np.testing.assert_allclose(Ah[:2, 2:4], -np.linalg.solve(A0, A2), rtol=1e-12)    # -A0^-1 A2
    np.testing.assert_allclose(Ah[:2, 4:], np.linalg.inv(A0), rtol=1e-12)
    np.testing.assert_allclose(Ah[2:4, :2], np.eye(2))
    np.testing.assert_allclose(Bh[4:], np.eye(2))
    assert m.A0(th) == pytest.approx(A0)


def test_robot_steady_input_is_the_gravity_torque(examples):
    m = load_model(examples / "robot_io.toml")
    r = np.array([[np.pi / 3, np.pi / 2], [-0.4, 0.9], [0.0, 0.0]])
    u_s, rho_s = m.steady_input(r)
    b4, b5 = B[3], B[4]
    g = np.c_[-b4 * np.sin(r.sum(1)) - b5 * np.sin(r[:, 0]), -b4 * np.sin(r.sum(1))]
    np.testing.assert_allclose(u_s, g, atol=1e-12)
    np.testing.assert_allclose(rho_s, r)


def test_robot_plant_at_rest_and_embedding(examples):
    m = load_model(examples / "robot_io.toml")
    y0 = np.array([0.5, -0.3])
    z = m.plant_at_rest(y0)
    np.testing.assert_allclose(z, [0.5, -0.3, 0, 0])
    u_s = m.steady_input(y0)[0]
    z1 = m.plant_step(z, u_s)                      # the holding torque keeps the robot at rest
    np.testing.assert_allclose(z1, z, atol=1e-12)
    rep = m.check_embedding(steps=200)             # central differences, Coriolis neglected
    assert rep["max_abs_error"] < 2e-3 and rep["rms_error"] < 5e-4


# ---------------------------------------------------------------------------- bad model files
BAD = [
    ({"outputs": None}, "outputs", "missing"),
    ({"states": ["x"]}, "states", "no states"),
    ({"time": "continuous"}, "time", "discrete"),
    ({"matrices": {"A1": [["1"]], "B0": [["1"]], "B1": [["1"]]}}, "matrices.B0", "feedthrough"),
    ({"matrices": {"A1": [["1"]], "A3": [["1"]], "B1": [["1"]]}}, "matrices.A2", "missing"),
    ({"matrices": {"A1": [["1"]]}}, "matrices.B1", "missing"),
    ({"matrices": {"A1": [["1", "2"]], "B1": [["1"]]}}, "matrices.A1", "entries"),
    ({"matrices": {"A0": [["p"]], "A1": [["1"]], "B1": [["1"]]}}, "matrices.A0", "singular"),
    ({"matrices": {"A1": [["1/p"]], "B1": [["1"]]}}, "matrices.A1", "not finite"),
    ({"matrices": {"C": [["1"]], "A1": [["1"]], "B1": [["1"]]}}, "matrices.C", "unknown matrix"),
    ({"scheduling": {"p": "y", "q": "u_1"}}, "scheduling.p", "write <name>_1"),
    ({"scheduling": {"p": "y_3", "q": "u_1"}}, "scheduling.p", "unknown symbol 'y_3'"),
    ({"scheduling": {"p": "__import__('os')", "q": "u_1"}}, "scheduling.p", "not allowed"),
    ({"reference_set": {"z": [0, 1]}}, "reference_set.z", "not a declared output"),
    ({"cost": {"Q": [[1.0, 0.0]], "R": [[0.1]]}}, "cost.Q", "shape"),
    ({"cost": {"Q": [[1.0]], "R": [[0.0]]}}, "cost.R", "positive definite"),
    ({"simulation": {"Ts": -1}}, "simulation.Ts", "positive"),
    ({"nonlinear": {"states": ["z"], "equations": {"z": "u"}}}, "nonlinear.outputs", "one expression"),
    ({"nonlinear": {"states": ["z"], "equations": {"z": "w"}, "outputs": {"y": "z"}}},
     "nonlinear.equations.z", "unknown symbol 'w'"),
    ({"extra": 1}, "extra", "unknown field"),
]


@pytest.mark.parametrize("over,field,text", BAD, ids=[b[1] + ":" + b[2] for b in BAD])
def test_bad_io_models_give_a_clear_model_error(over, field, text):
    spec = small_spec(**over)
    for k, v in over.items():
        if v is None:
            del spec[k]
    with pytest.raises(ModelError) as exc:
        model_from_dict(spec, source="bad.toml")
    assert exc.value.source == "bad.toml"
    assert exc.value.field == field, str(exc.value)
    assert text in str(exc.value)
    assert "\n" not in str(exc.value)


def test_bad_io_model_file_names_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\ntype = "input-output"\noutputs = ["y"]\ninputs = ["u"]\nparameters = []\n'
                 '[matrices]\nA1 = [["0.5"]]\nB1 = [["1"]]\nB0 = [["1"]]\n[cost]\nQ = [[1.0]]\nR = [[1.0]]\n')
    with pytest.raises(ModelError, match=r"bad\.toml: matrices\.B0: no direct feedthrough"):
        load_model(p)
