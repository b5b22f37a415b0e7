"""Offset-free state-space tracking (Section 3.3): the [disturbance] table, the augmented model
(3.23), the target selector (3.19), the offset-free controller around a certified target, and
the ADIP (Section 3.5.2) with a torque bias and the full equations of motion as the plant."""
import pathlib
import tomllib

import numpy as np
import pytest

from lpvcert.model import ModelError, load_model, model_from_dict
from lpvcert.model.disturbance import augmented_model, base_spec
from lpvcert.model.statespace import spec_sha256
from lpvcert.runtime.controller import Controller
from lpvcert.runtime.offset_free import (OffsetFreeController, OffsetFreeError, TargetSelector,
                                         simulate_offset_free)

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "adip_offset_free.toml"
CERT = ROOT / "certificates" / "adip.corollary-3.1.constant.json"
# Table 3.1: the static gravity torque of the arm, G sin(theta1), G = (m1 lg1 + (mh + m2) l1) g
G_ARM = (0.115 * 0.06975 + (0.130 + 0.0731) * 0.1395) * 9.81
BIAS = 0.05                  # N m on the simulated shoulder torque ([disturbance.simulation])
R_SET = np.array([0.2, 0.0])  # theta1 = 0.2 rad, pendulum upright


def _spec():
    with open(EXAMPLE, "rb") as fh:
        return tomllib.load(fh)


def _one_disturbance(Qe=(1e-4, 1e-4, 1e-4, 1e-4, 1e-2), Re=0.01):
    """Figure 3.10: one input disturbance (B_d = B).  The thesis' Q_e = 100 I_5 gives a slow
    estimator here (test_estimator_poles_at_the_target); the default is a faster tuning."""
    s = _spec()
    d = s["disturbance"]
    for k in ("output", "Cd"):
        d.pop(k)
    d["Qe"], d["Re"] = (list(Qe) if isinstance(Qe, tuple) else Qe), Re
    return model_from_dict(s, source="adip-1d")


def _estimator_poles(model, rho):
    """|eig((I - K C) A)| of the stationary Kalman filter of (3.23) frozen at rho."""
    import scipy.linalg
    a = augmented_model(model)
    A = a.AB(np.atleast_2d(rho))[0][0]
    C, W, V = a.C(), model.disturbance.Qe, model.disturbance.Re
    P = scipy.linalg.solve_discrete_are(A.T, C.T, W, V)
    K = P @ C.T @ np.linalg.inv(C @ P @ C.T + V)
    return np.sort(np.abs(np.linalg.eigvals((np.eye(len(A)) - K @ C) @ A)))


@pytest.fixture(scope="module")
def verified():
    from lpvcert.runtime import load_verified
    return load_verified(str(CERT), prove=False)


# ------------------------------------------------------------------------------ the model file
def test_example_is_the_adip_plus_a_disturbance_table():
    m = load_model(EXAMPLE)
    adip = load_model(ROOT / "examples" / "adip.toml")
    assert m.disturbance.names == ["d_tau", "d_pendulum"]
    assert spec_sha256(base_spec(m.spec)) == adip.sha256        # the certified model is unchanged
    a = augmented_model(m)
    assert a.states == m.states + ["d_tau", "d_pendulum"]
    rho = np.array([[0.7, -0.4], [-0.2, 0.9]])
    A, B = a.AB(rho)
    A0, B0 = adip.AB(rho)
    np.testing.assert_allclose(A[:, :4, :4], A0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(A[:, :4, 4], B0[:, :, 0], rtol=0, atol=1e-15)   # B_d = B, discretized alike
    np.testing.assert_array_equal(A[:, :4, 5], 0.0)
    np.testing.assert_array_equal(A[:, 4:], np.tile(np.hstack([np.zeros((2, 4)), np.eye(2)]), (2, 1, 1)))
    np.testing.assert_array_equal(B[:, 4:], 0.0)
    np.testing.assert_array_equal(a.C(), [[1, 0, 0, 0, 0, 0], [0, 1, 0, 0, 0, 1]])
    np.testing.assert_array_equal(np.diag(a.Q), [200, 1000, 0.1, 10, 0, 0])
    assert m.disturbance.input_bias.tolist() == [BIAS]
    np.testing.assert_array_equal(m.disturbance.Qe, 100 * np.eye(6))


@pytest.mark.parametrize("edit, field", [
    (lambda d: d.update(colour=1), "disturbance.colour"),
    (lambda d: d.update(Bd=[["0"], ["0"], ["Mi11"]]), "disturbance.Bd"),
    (lambda d: d.update(Bd=[["0"], ["0"], ["Mi11"], ["nope"]]), "disturbance.Bd[4][1]"),
    (lambda d: d.pop("Cd"), "disturbance.Cd"),
    (lambda d: d.update(output=["theta1"]), "disturbance.output"),
    (lambda d: d.update(output=["a", "b"], Cd=[[1, 0], [0, 1]]), "disturbance"),       # 3 > p = 2
    (lambda d: d.update(Cd=[[1.0], [0.0]]), "disturbance"),                            # not detectable
    (lambda d: d.update(Re=[0.001, -1.0]), "disturbance.Re"),
    (lambda d: d.update(Qe=[[1, 2], [3, 4]]), "disturbance.Qe"),
    (lambda d: d.update(Qe="lots"), "disturbance.Qe"),
    (lambda d: d["simulation"].update(input_bias={"torque": 1}), "disturbance.simulation.input_bias.torque"),
])
def test_bad_disturbance_tables_are_one_line_errors(edit, field):
    s = _spec()
    edit(s["disturbance"])
    with pytest.raises(ModelError) as exc:
        model_from_dict(s, source="adip_offset_free.toml")
    msg = str(exc.value)
    assert msg.startswith(f"adip_offset_free.toml: {field}: ") and "\n" not in msg, msg


def test_without_measured_outputs_there_is_nothing_to_estimate_from():
    s = _spec()
    del s["matrices"]["C"]
    with pytest.raises(ModelError, match=r"^x.toml: disturbance: needs the measured outputs"):
        model_from_dict(s, source="x.toml")


def test_estimator_poles_at_the_target():
    """The augmented model is detectable, so the stationary filter is stable; with the thesis'
    Q_e = 100 I_5, R_e = 0.01 I_2 its slowest pole at the target is 0.9897 (a 1 s time constant at
    100 Hz), with the tuning used below 0.946; two disturbances (the example, 100 I_6, 0.001 I_2): 0.939."""
    rho = [0.2, 0.0]
    assert _estimator_poles(_one_disturbance(Qe=100.0), rho)[-1] == pytest.approx(0.98965, abs=1e-4)
    assert _estimator_poles(_one_disturbance(), rho)[-1] == pytest.approx(0.9464, abs=1e-3)
    assert _estimator_poles(load_model(EXAMPLE), rho)[-1] == pytest.approx(0.9390, abs=1e-3)


# ------------------------------------------------------------------------------ target selector (3.19)
def test_target_selector_is_the_exact_steady_state_of_the_disturbed_model():
    m = _one_disturbance()
    ctrl = OffsetFreeController(m, 5, backend="numpy")
    sel = ctrl.selector
    d = np.array([BIAS])
    x_s, u_s, info = sel.solve(R_SET, d, np.array([R_SET[0], 0.0]))       # rho_s = varrho(x_s) frozen
    A, B, Bd = ctrl._blocks(np.array([R_SET[0], 0.0]))
    assert info["status"] == "exact" and info["residual"] < 1e-14
    np.testing.assert_allclose(A @ x_s + B @ u_s + Bd @ d, x_s, rtol=0, atol=1e-14)
    np.testing.assert_allclose(x_s, [0.2, 0, 0, 0], rtol=0, atol=1e-13)
    # at rest the qLPV gravity term is exact: u_s + d = -G sin(theta1_s)
    np.testing.assert_allclose(u_s, [-G_ARM * np.sin(0.2) - BIAS], rtol=1e-12)
    # a set point the torque cannot hold: u_s on its bound, the nearest admissible steady state
    x_s, u_s, info = sel.solve(np.array([1.0, 0.0]), np.array([0.3]), np.array([1.0, 0.0]))
    assert info["status"].startswith("constrained") and u_s[0] == pytest.approx(-0.5, abs=1e-9)
    # at the frozen rho_s the gravity is G sinc(rho1_s) theta1 ...
    np.testing.assert_allclose(x_s[0], 0.2 / (G_ARM * np.sin(1.0)), rtol=1e-9)  # sinc(1) * 1
    # ... and iterating rho_s = varrho(x_s, u_s) converges to the steady state G sin(theta1) = 0.5 - 0.3
    rho_s = np.array([1.0, 0.0])
    for _ in range(40):
        x_s, u_s, info = sel.solve(np.array([1.0, 0.0]), np.array([0.3]), rho_s)
        rho_s = m.schedule(x_s, u_s)
    np.testing.assert_allclose(x_s[0], np.arcsin(0.2 / G_ARM), rtol=1e-9)
    assert ctrl._gamma_of(x_s, u_s) == pytest.approx(0.0, abs=1e-9)   # u_s on the bound: not certifiable


# ------------------------------------------------------------------------------ the closed loop
def test_adip_torque_bias_full_plant_offset_free_with_the_disturbance_model_offset_without(verified):
    """Done criterion of issue 14.1: with the certificate's terminal ingredients around the target,
    the full equations of motion as the plant and 0.05 N m torque bias, the offset-free controller
    (one input disturbance) reaches theta1 = 0.2, theta2 = 0 to < 1e-6 and estimates the bias;
    the ordinary tracking controller (same certificate, same plant) keeps a visible offset."""
    m = _one_disturbance()
    ctrl = OffsetFreeController(m, 20, certificate=verified, iterations=2, backend="numpy")
    assert ctrl.certified and ctrl.status["message"].startswith("certified around the target")
    run = simulate_offset_free(ctrl, np.zeros(4), 300, R_SET)
    X = np.asarray(run["x"])
    of = run["offset_free"]
    assert run["plant"] == "nonlinear" and of["input_bias"] == [BIAS]
    err = np.abs(X[-1, :2] - R_SET)
    assert err.max() < 1e-6, err
    assert abs(of["d_hat"][-1][0] - BIAS) < 1e-6                       # the estimate is the bias
    np.testing.assert_allclose(of["u_s"][-1], [-G_ARM * np.sin(0.2) - BIAS], atol=1e-6)
    assert abs(run["u"][-1][0] + G_ARM * np.sin(X[-1, 0]) + BIAS) < 1e-6  # the plant's own steady torque
    assert not any(run["flags"]) and run["summary"]["inputs_within_bounds"]
    assert all(of["target_ok"]) and all(of["offset_ok"])
    assert all(0.75 < g < 0.82 for g in of["gamma"])                  # u_s and x_s strictly inside
    # the offset term o(rho_N) is what the LMIs do not cover: nonzero in the transient, zero at the target
    assert max(of["offset"]) > 1e-3 and of["offset"][-1] < 1e-8

    plain = Controller.from_certificate(verified, horizon=20, iterations=2, backend="numpy")
    run0 = simulate_offset_free(plain, np.zeros(4), 300, R_SET, input_bias=[BIAS])
    X0 = np.asarray(run0["x"])
    assert not run0["offset_free"]["enabled"]
    assert abs(X0[-1, 0] - X0[-2, 0]) < 1e-7                         # settled ...
    assert abs(X0[-1, 0] - R_SET[0]) > 5e-3                           # ... with an offset in theta1


@pytest.mark.slow
def test_adip_sensor_offset_needs_the_second_disturbance(verified):
    """Section 3.5.2, Figures 3.10/3.11: torque bias 0.05 N m and a 0.01 rad offset of the measured
    pendulum angle.  With the two disturbances of examples/adip_offset_free.toml the true angles reach
    the set point (d_hat = the two biases); with the input disturbance alone theta1 keeps an offset."""
    m = load_model(EXAMPLE)
    ctrl = OffsetFreeController(m, 20, certificate=verified, iterations=2, backend="numpy")
    run = simulate_offset_free(ctrl, np.zeros(4), 350, R_SET, output_bias=[0.0, 0.01])
    X = np.asarray(run["x"])
    assert np.abs(X[-1, :2] - R_SET).max() < 1e-6
    np.testing.assert_allclose(run["offset_free"]["d_hat"][-1], [BIAS, 0.01], atol=1e-7)
    assert not any(run["flags"]) and all(run["offset_free"]["offset_ok"])
    one = OffsetFreeController(_one_disturbance(), 20, certificate=verified, iterations=2, backend="numpy")
    run1 = simulate_offset_free(one, np.zeros(4), 300, R_SET, output_bias=[0.0, 0.01])
    X1 = np.asarray(run1["x"])
    assert np.abs(X1[-1] - X1[-2]).max() < 1e-6 and abs(X1[-1, 0] - R_SET[0]) > 0.1


# ------------------------------------------------------------------------------ refusals and flags
def test_refusals(verified, tmp_path):
    m = load_model(EXAMPLE)
    with pytest.raises(OffsetFreeError, match="no \\[disturbance\\] table"):
        OffsetFreeController(load_model(ROOT / "examples" / "adip.toml"), 10, backend="numpy")
    with pytest.raises(OffsetFreeError, match="takes a VerifiedCertificate"):
        OffsetFreeController(m, 10, certificate=verified.certificate.to_dict(), backend="numpy")
    s = _spec()
    s["cost"]["R"] = [[1000.0]]                      # another model: the certificate is not for it
    with pytest.raises(OffsetFreeError, match="the certificate is for model 'adip'"):
        OffsetFreeController(model_from_dict(s), 10, certificate=verified, backend="numpy")


def test_a_target_on_the_input_bound_is_flagged_not_certified(verified):
    """u_s on its bound leaves no room for the terminal controller (gamma = 0): the step says so."""
    m = _one_disturbance()
    ctrl = OffsetFreeController(m, 10, certificate=verified, backend="numpy")
    ctrl.reset(np.zeros(4), d_hat0=[0.3])           # believes in a 0.3 N m disturbance
    res = ctrl.step([0.0, 0.0], [1.0, 0.0])          # theta1 = 1 rad would need |u_s| > 0.5
    assert res.target_ok is False and "target not certified" in res.flag and "gamma" in res.flag
    assert -0.5 - 1e-12 <= res.u[0] <= 0.5 + 1e-12 and res.u_s[0] == pytest.approx(-0.5, abs=1e-9)


# ------------------------------------------------------------------------------ command line
def test_cli_runs_a_model_with_a_disturbance_table_offset_free(tmp_path, capsys):
    import json

    from lpvcert.cli import main
    out = tmp_path / "run.json"
    rc = main(["simulate", str(EXAMPLE), "--x0", "0", "0", "0", "0", "--reference", "0.2", "0", "--steps", "120",
               "--kernel", "numpy", "--out", str(out), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["status"]["certified"] is False and res["status"]["disturbances"] == ["d_tau", "d_pendulum"]
    assert abs(res["d_hat"][0] - BIAS) < 5e-3 and res["summary"]["inputs_within_bounds"]
    run = json.loads(out.read_text())
    assert run["offset_free"]["input_bias"] == [BIAS] and len(run["u"]) == 120
    rc = main(["simulate", str(ROOT / "examples" / "adip.toml"), "--disturbance-model", "--x0", "0", "0", "0", "0"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "disturbance: the model has no [disturbance] table" in err and "\n" not in err
