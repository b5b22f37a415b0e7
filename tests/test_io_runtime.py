"""The input-output qLMPC runtime (lpvcert.runtime.io, Chapter 5): prediction (5.10)-(5.13),
the latent terminal state, the cost, the certified robot closed loop (set-point steps with the
translated terminal set, Remark 5.5 switching), safety, certificate refusal, the
terminal-constraint-free rose of Section 5.4.2, reference parsing and the CLI."""
from __future__ import annotations

import copy
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from lpvcert import certificate as C
from lpvcert.model import load_model, model_from_dict
from lpvcert.runtime.controller import CertificateRefused, ControllerError
from lpvcert.runtime.io import (IOController, IOKernel, Reference, horizon_scan_io, parse_reference,
                                simulate_io)

ROOT = Path(__file__).resolve().parents[1]
PI = np.pi


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def small_spec():
    """l = m = 1, ndy = ndu = 2, A0 != I, scheduled on y(k-1) and u(k-1)."""
    return {"name": "small-io", "type": "input-output", "outputs": ["y"], "inputs": ["u"], "parameters": ["p", "q"],
            "matrices": {"A0": [["2 + 0.5*cos(p)"]], "A1": [["1.1 + 0.2*p"]], "A2": [["-0.3*q"]],
                         "B1": [["1 + 0.1*p**2"]], "B2": [["0.4"]]},
            "scheduling": {"p": "y_1", "q": "u_1"},
            "parameter_set": {"p": [-1, 1], "q": [-2, 2]}, "input_bounds": {"u": [-1, 1]},
            "cost": {"Q": [[1.0]], "R": [[0.1]], "P": [[3.0]]}}


@pytest.fixture(scope="module")
def robot():
    return load_model(ROOT / "examples" / "robot_io.toml")


@pytest.fixture(scope="module")
def cert_path(robot, tmp_path_factory):
    """A theorem-5.1-tracking certificate of the robot (grid 3: a few seconds; verified)."""
    from lpvcert.pipeline import certify
    cert, _, _ = certify(robot, "theorem-5.1-tracking", grid=3, proof=False)
    assert cert["verification"]["status"] == "sampled"
    C.write(path := tmp_path_factory.mktemp("io") / "robot.json", cert)
    return path


@pytest.fixture(scope="module")
def ctrl(cert_path):
    return IOController.from_certificate(cert_path, prove=False)


# ------------------------------------------------------------------ prediction and cost
def test_prediction_is_exact_along_its_own_scheduling():
    """(5.10)-(5.11) with A0 on the diagonal: with the scheduling of the true trajectory the LTV
    prediction is the IO recursion itself (ndy = ndu = 2, scheduling on past inputs)."""
    m = model_from_dict(small_spec())
    c = IOController.uncertified(m, 6)
    rng = np.random.default_rng(3)
    y_init = np.array([[0.3], [-0.2]])              # y(k-1), y(k-2)
    u_init = np.array([[0.1], [0.4]])               # u(k-1), u(k-2)
    U = rng.uniform(-0.8, 0.8, size=(6, 1))
    ys = m.simulate(y_init, u_init, U)               # y(k), ..., y(k+6)
    yk = np.array([ys[0], y_init[0]])                # y(k), y(k-1)
    uk = u_init[:1]                                  # u(k-1)
    Yt = ys[1:]
    Xi = c._guess_latent(yk, uk, Yt, U, U[-1])
    rho = c.kernel.schedule(Xi[:6])
    fy, Gy = c._predict(rho, yk, uk)
    np.testing.assert_allclose(fy + Gy @ U.ravel(), Yt.ravel(), rtol=0, atol=1e-13)
    # the same matrices as the model layer's (5.11)
    pm = m.prediction_matrices(rho)
    np.testing.assert_allclose(Gy, pm["Gamma"], atol=1e-14)
    np.testing.assert_allclose(fy, pm["Phi"] @ yk.ravel() + pm["Phi_u"] @ uk.ravel(), atol=1e-14)
    # xi_N = [y(k+5); y(k+4); u(k+5); u(k+4)], the latent state (5.14) at k+6
    fN, GN = c._terminal_map(fy, Gy, yk, uk)
    np.testing.assert_allclose(fN + GN @ U.ravel(), [ys[5, 0], ys[4, 0], U[5, 0], U[4, 0]], atol=1e-13)
    np.testing.assert_allclose(Xi[0], [ys[0, 0], y_init[0, 0], U[0, 0], u_init[0, 0]])


def test_kernel_agrees_with_the_model_layer(robot):
    k = IOKernel(robot)
    assert k.exact and k.check_error == 0.0
    rho = np.random.default_rng(0).uniform(-3, 3, size=(7, 2))
    for a, b in zip(k.coefficients(rho), robot.coefficients(rho)):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-12)
    r = np.array([[0.5, -0.3], [-1.0, 1.2]])
    np.testing.assert_allclose(k.steady_input(r), robot.steady_input(r)[0], rtol=1e-13)
    # v(r) is the gravity torque g(r) = K(r) r of (5.22)
    g = lambda t: np.array([-0.3264 * np.sin(t[0] + t[1]) - 0.3957 * np.sin(t[0]), -0.3264 * np.sin(t[0] + t[1])])
    np.testing.assert_allclose(k.steady_input(r), [g(v) for v in r], rtol=0, atol=1e-12)   # (M/Ts^2 cancels)


@pytest.mark.parametrize("terminal", [True, False])
def test_qp_objective_is_the_cost(ctrl, robot, terminal):
    """1/2 U'HU + g'U + c is J of the latent-state MPC (terminal set) or of Section 5.4.2."""
    c = ctrl if terminal else IOController.uncertified(robot, 25, terminal_weight=100 * robot.Q)
    rng = np.random.default_rng(1)
    yk = np.array([[0.2, 0.4], [0.19, 0.41]])
    uk = np.zeros((0, 2))
    tgt = c._set_point(np.array([0.5, 0.3])) if terminal else c._preview(rng.uniform(-1, 1, (26, 2)))
    rho = rng.uniform(-1, 1, (25, 2))
    fy, Gy = c._predict(rho, yk, uk)
    fN, GN = c._terminal_map(fy, Gy, yk, uk)
    H, g, cc = c._qp(fy, Gy, fN, GN, yk, tgt)
    for _ in range(3):
        U = rng.uniform(-5, 5, 50)
        Y = (fy + Gy @ U).reshape(25, 2)
        J = c._cost(Y, U.reshape(25, 2), fN + GN @ U, yk, tgt)
        assert 0.5 * U @ H @ U + g @ U + cc == pytest.approx(J, rel=1e-10)
    if terminal:       # J = sum_{t<N-1} l(y(k+t), u(k+t)) + Psi(xi_N): no stage cost on u(k+N-1)
        assert np.all(c.Wu[-1] == 0) and np.all(c.Wy[-2:] == 0) and np.all(c.Wy0 == robot.Q)
    else:
        np.testing.assert_allclose(c.Wy[-1], 100 * robot.Q)
        assert np.all(c.Wu[-1] == robot.R)
    assert np.all(np.linalg.eigvalsh(H) > 0)


# ------------------------------------------------------------------ the certified robot closed loop
STEPS = [(0, (PI / 6, PI / 4)), (150, (-PI / 6, PI / 3)), (300, (PI / 4, -PI / 6))]


def test_certified_steps_on_the_certified_model(ctrl, robot):
    """Against the controller's own model every monitor holds, the strict cost decrease too,
    and the set points are reached exactly (offset free: v(r) is exact)."""
    run = simulate_io(ctrl, [0.0, 0.0], 450, reference=Reference(2, steps=STEPS), plant="model")
    s = run["summary"]
    assert s["green"] and s["green_strict"], s
    assert s["switches"] == 3 and s["switches_feasible"] == 3 and s["fallbacks"] == 0
    assert s["max_mismatch"] == 0.0 and s["cost_decrease_violations"] == 0
    assert s["max_abs_u"] == [5.0, 5.0] and s["inputs_within_bounds"]       # saturates at the steps
    np.testing.assert_allclose(run["y"][-1], STEPS[-1][1], atol=1e-9)
    mon = run["monitors"]
    assert all(v for v in mon["terminal_ok"]) and max(mon["terminal_value"]) <= 1.0
    # the translated terminal set of each set point is the one of Section 5.3.1
    for k, (k0, r) in zip([0, 150, 300], STEPS):
        us = robot.steady_input(np.array(r))[0]
        np.testing.assert_allclose(run["terminal_centers"][k], np.r_[r, r, us], rtol=1e-12)
    # the cost decreases by at least the stage cost between set-point changes
    J, l = np.array(mon["cost"]), np.array(mon["stage_cost"])
    seg = slice(1, 150)
    assert np.all(J[seg] <= J[:149] - l[:149] + 1e-6 * np.maximum(1, J[:149]))
    assert run["x"][0] == [0, 0, 0, 0, 0, 0] and len(run["x"]) == 451 and run["states"] == robot.states


def test_certified_steps_on_the_nonlinear_robot(ctrl, robot, tmp_path):
    """The full robot (4.17)-(4.18) with Coriolis terms: torque bound kept, no fallbacks, the
    terminal sets reached, every set-point change feasible at once, and every step's cost
    decrease holds at the measured output or (plant/model mismatch) the certified decrease at
    the model's prediction."""
    run = simulate_io(ctrl, [0.0, 0.0], 450, reference=Reference(2, steps=STEPS))
    s = run["summary"]
    assert run["plant"] == "nonlinear" and run["certified"]
    assert s["green"], s
    assert s["fallbacks"] == 0 and s["terminal_violations"] == 0 and s["rho_outside_P"] == 0
    assert s["switches_feasible"] == 3 and s["cost_decrease_unexplained"] == 0
    U = np.asarray(run["u"])
    assert np.abs(U).max() <= 5.0 and s["max_abs_u"] == [5.0, 5.0]
    # the central-difference model without Coriolis is not the plant: a few mrad per step
    assert 1e-4 < s["max_mismatch"] < 1e-2
    # the strict decrease can miss because of it (green_strict), never by much
    assert s["cost_decrease_worst_relative_violation"] < 0.1
    np.testing.assert_allclose(run["y"][-1], STEPS[-1][1], atol=1e-8)     # exact steady state
    assert len(run["plant_state"]) == 451 and run["plant_states"] == ["theta1", "theta2", "omega1", "omega2"]
    # the run file is a lpvcert.run/1 file the report reads
    from lpvcert.report.runs import load_run
    from lpvcert.runtime import write_run
    write_run(tmp_path / "run.json", run)
    back = load_run(tmp_path / "run.json")
    assert back["schema"] == "lpvcert.run/1" and back["type"] == "input-output"
    assert back["certificate"] == C.file_sha256(ctrl.certificate["path"])


def test_remark_5_5_infeasible_change_goes_through_intermediate_set_points(ctrl):
    """N = 4 cannot reach the far corner of R at once: the change is deferred to intermediate set
    points on the segment (inside R), never a fallback, and the target is reached."""
    c = ctrl.with_horizon(4)
    y0, r = np.array([-PI / 3, -PI / 2]), np.array([PI / 3, PI / 2])
    run = simulate_io(c, y0, 250, reference=r, plant="model")
    s, mon = run["summary"], run["monitors"]
    assert mon["switch"][0] and mon["switch_feasible"][0] is False and mon["deferred"][0]
    assert s["fallbacks"] == 0 and s["switches_deferred"] > 0 and not s["green"]
    app = np.asarray(run["reference"]["applied"])
    lam = (app - y0) @ (r - y0) / ((r - y0) @ (r - y0))
    np.testing.assert_allclose(app, y0 + lam[:, None] * (r - y0), atol=1e-12)     # on the segment
    assert np.all(np.diff(lam) >= -1e-12) and lam[0] == pytest.approx(0.25) and lam[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(run["y"][-1], r, atol=1e-6)
    assert all(v for v in mon["terminal_ok"]) and s["cost_decrease_unexplained"] == 0
    # without intermediate set points the change waits at the current one
    c0 = ctrl.with_horizon(4, intermediate=0)
    run0 = simulate_io(c0, y0, 3, reference=r, plant="model")
    np.testing.assert_allclose(run0["reference"]["applied"], [y0] * 3)
    assert all(run0["monitors"]["deferred"])


def test_horizon_scan(ctrl):
    """The translated ellipsoid is long in the zero-velocity directions (a rest state 1 rad away
    can be inside it), so moderate steps are feasible at N = 1; the full step to the corner of
    R needs N of about 15 (about 0.15 s of saturated torque)."""
    y0 = np.zeros(2)
    assert horizon_scan_io(ctrl, y0, np.array([0.6, -0.9]), 3)["horizon"] == 1
    r = np.array([PI / 3, PI / 2])
    scan = horizon_scan_io(ctrl, y0, r, 25)
    Nmin = scan["horizon"]
    assert Nmin is not None and 10 <= Nmin <= 20
    assert [t["feasible"] for t in scan["tried"]] == [False] * (Nmin - 1) + [True]
    ok, res = ctrl.with_horizon(Nmin).feasible_at(y0, r)
    assert ok and res.terminal_ok and not res.deferred
    assert not ctrl.with_horizon(Nmin - 1).feasible_at(y0, r)[0]


def test_active_terminal_set_is_enforced_exactly():
    """User-given (uncertified) terminal ingredients with a small set on the small model with a
    lazy tuning: the terminal set is active, xi_N is put on the translated ellipsoid by the conic
    QP, and its solution is the optimum of the same QP solved by cvxpy."""
    import cvxpy as cp

    from lpvcert.params import Basis
    from lpvcert.runtime.io import IOTerminal
    spec = small_spec()
    spec["cost"] = {"Q": [[0.01]], "R": [[100.0]]}
    m = model_from_dict(spec)
    term = IOTerminal(100 * np.eye(4), Basis.from_strings(["1"], m.parameters), np.zeros((1, 1, 4)), 1e-6,
                      m.parameters, tracking=False)
    c = IOController(m, 4, terminal=term)
    assert not c.certified and "user-given" in c.status["message"]
    run = simulate_io(c, [0.3], 30, reference=[0.0], plant="model")
    mon = run["monitors"]
    assert mon["terminal_active"][:2] == [True, True] and run["summary"]["green"]
    assert all(1 - 1e-6 < v <= 1.0 for v in mon["terminal_value"][:2]) and max(mon["terminal_value"]) <= 1.0
    # the first step's QP, rebuilt from its scheduling, solved independently
    c.initialize_at_rest([0.3])
    res = c.step(np.array([0.3]), np.array([0.0]))
    yk, uk = np.array([[0.3], [0.3]]), np.array([[m.steady_input(np.array([0.3]))[0][0]]])
    tgt = c._set_point(np.array([0.0]))
    fy, Gy = c._predict(res.rho, yk, uk)
    fN, GN = c._terminal_map(fy, Gy, yk, uk)
    H, g, cc = c._qp(fy, Gy, fN, GN, yk, tgt)
    U = cp.Variable(4)
    Lw = np.linalg.cholesky(term.W)
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(U, cp.psd_wrap(H)) + g @ U),
                      [U >= -1, U <= 1, cp.norm(Lw.T @ (fN - tgt.xr + GN @ U)) <= 1])
    prob.solve(solver=cp.CLARABEL)
    np.testing.assert_allclose(res.U.ravel(), U.value, atol=2e-5)
    assert res.cost == pytest.approx(prob.value + cc, rel=1e-5)


def test_rho_in_P_checks_the_whole_predicted_scheduling():
    """An oscillating IO model (y(k) = 1.6 y(k-1) - 0.9 y(k-2) + ...) from rest at 0.8 with
    p = y(k-1) in [-0.3, 1]: the predicted outputs swing below -0.3 mid-horizon and come back,
    varrho(xi_N) and varrho(xi_N+1) lie in P; the step and the run are flagged."""
    spec = small_spec()
    spec["matrices"].update(A0=[["1"]], A1=[["1.6 + 0.0*p"]], A2=[["-0.9 + 0.0*q"]])
    spec["parameter_set"]["p"] = [-0.3, 1]
    spec["cost"] = {"Q": [[1.0]], "R": [[100.0]], "P": [[3.0]]}
    m = model_from_dict(spec)
    c = IOController(m, 10, terminal=None)
    c.initialize_at_rest([0.8])
    r = c.step(np.array([0.8]), np.array([0.0]))
    p = r.rho[:, 0]
    assert -0.3 <= p[0] <= 1 and -0.3 <= r.rho_N[0] <= 1 and p.min() < -0.33
    k_out = int(np.argmax(p < -0.3))
    assert r.rho_in_P is False and r.rho_first_outside == k_out and 0 < k_out < c.N
    assert r.rho_outside_count == int((p < -0.3).sum()) >= 1
    run = simulate_io(c, [0.8], 4, reference=[0.0], plant="model")
    mon, s = run["monitors"], run["summary"]
    assert mon["rho_in_P"][0] is False and mon["rho_first_outside"][0] == k_out
    assert s["rho_outside_P"] >= 1 and not s["green"] and not any(run["flags"])
    c.initialize_at_rest([0.05])
    small = c.step(np.array([0.05]), np.array([0.0]))
    assert small.rho_in_P is True and small.rho_outside_count == 0 and small.rho_first_outside is None


def test_step_0_cost_decrease_is_null(ctrl):
    """Step 0 of a run has no J(k-1): null in the run file, and the summary skips it."""
    from lpvcert.runtime.io import io_summary
    run = simulate_io(ctrl, [0.0, 0.0], 4, reference=[0.05, 0.02], plant="model")
    mon = json.loads(json.dumps(run))["monitors"]
    for key in ("cost_decrease_ok", "cost_decrease_margin", "nominal_decrease_ok", "nominal_decrease_margin"):
        assert mon[key][0] is None, key
    assert all(isinstance(v, bool) for v in mon["cost_decrease_ok"][1:])
    mon["cost_decrease_ok"][0] = False                      # a legacy run file
    s = io_summary(mon, run["flags"], run["u"], run["y"][:4], run["reference"]["r"],
                   np.asarray(ctrl.model.input_bounds, float), ctrl.cost_tol)
    assert s["cost_decrease_violations"] == 0 and s["cost_decrease_unexplained"] == 0
    assert s["green"] == run["summary"]["green"]


# ------------------------------------------------------------------ safety
def test_failed_qp_applies_the_certified_candidate(ctrl, monkeypatch):
    c = ctrl.with_horizon(25)
    c.initialize_at_rest(np.zeros(2))
    y = np.zeros(2)
    for _ in range(5):                                  # settle on a set point
        res = c.step(y, np.array([0.3, 0.2]))
        y = c.kernel.output(c.latent_state[None])[0]
    prev = c._prev["U"].copy()
    uN = c._prev["uN"].copy()
    monkeypatch.setattr(c.box, "solve", lambda *a, **k: (None, "forced failure"))
    res = c.step(y, np.array([0.3, 0.2]))
    assert "forced failure" in res.flag and "certified feasible candidate" in res.flag
    np.testing.assert_allclose(res.u, prev[1])                        # the shifted sequence ...
    np.testing.assert_allclose(res.U[-1], uN)                         # ... with the terminal input
    assert res.terminal_ok and np.all(np.abs(res.u) <= 5)
    monkeypatch.setattr(c.box, "solve", lambda H, g, *a, **k: (np.full(len(g), np.nan), "optimal"))
    res = c.step(y, np.array([0.3, 0.2]))
    assert "non-finite" in res.flag and np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= 5)
    monkeypatch.undo()
    res = c.step(np.array([np.nan, 0.1]), np.array([0.3, 0.2]))     # a broken measurement
    assert "non-finite measurement" in res.flag and np.all(np.isfinite(res.u))


def test_set_point_outside_R_is_clipped_and_flagged(ctrl):
    c = ctrl.with_horizon(25)
    c.initialize_at_rest(np.zeros(2))
    res = c.step(np.zeros(2), np.array([2.0, 0.1]))
    assert "outside the admissible set R" in res.flag
    np.testing.assert_allclose(res.reference, [PI / 3, 0.1])


# ------------------------------------------------------------------ refusal
def test_certificates_are_refused_with_a_reason(cert_path, tmp_path):
    cert = json.loads(Path(cert_path).read_text())
    bad = copy.deepcopy(cert)
    bad["result"]["alpha"] *= 1.5
    bad["result"]["alpha_tilde"] /= 1.5
    p = tmp_path / "alpha.json"
    p.write_text(json.dumps(bad))
    with pytest.raises(CertificateRefused, match="does not verify.*parameter_bound"):
        IOController.from_certificate(p, prove=False)
    bad = copy.deepcopy(cert)
    bad["model"]["spec"]["cost"]["Q"] = [[1500.0, 0.0], [0.0, 1000.0]]
    p.write_text(json.dumps(bad))
    with pytest.raises(CertificateRefused, match="sha256"):
        IOController.from_certificate(p, prove=False)
    bad = copy.deepcopy(cert)
    bad["verification"]["status"] = "failed"                 # a record only: verified now, it holds
    p.write_text(json.dumps(bad))
    assert IOController.from_certificate(p, prove=False).certified
    ss = ROOT / "certificates" / "example_3_2.corollary-3.1.json"
    if ss.exists():
        with pytest.raises(CertificateRefused, match="not an input-output certificate"):
            IOController.from_certificate(ss, prove=False)
    with pytest.raises(ControllerError, match="input-output"):
        IOController(load_model(ROOT / "examples" / "example_3_2.toml"), 5)


# ------------------------------------------------------------------ Section 5.4.2: the rose
def test_kinematics_roundtrip():
    rose = _script("robot_rose")
    t = np.linspace(0, 5, 501)
    p = rose.rose(t)
    q = rose.inverse_kinematics(p)
    reach = np.linalg.norm(p, axis=1) < rose.L1 + rose.L2
    np.testing.assert_allclose(rose.forward_kinematics(q[reach]), p[reach], atol=1e-12)
    assert np.all(q[:, 1] >= 0)
    r = load_model(ROOT / "examples" / "robot_io.toml").reference_set
    assert np.all((q >= r[:, 0]) & (q <= r[:, 1]))              # the rose lies inside R
    assert rose.tracking_errors.__doc__


def test_rose_without_terminal_constraint_shortened():
    """1.5 s of the rose (its first petal and the stretched-arm cusp) on the nonlinear robot with
    P_y = 100 Q: millimetre tracking in Cartesian space."""
    rose = _script("robot_rose")
    ctrl, run = rose.run_rose(duration=1.5)
    assert not run["certified"] and not run["terminal_constraint"] and "Section 5.4.2" in run["status"]
    s, tr = run["summary"], run["tracking"]
    assert s["steps"] == 150 and s["fallbacks"] == 0 and s["rho_outside_P"] == 0 and s["inputs_within_bounds"]
    assert s["max_abs_u"][1] == pytest.approx(5.0, rel=1e-12)   # the start from rest saturates tau2 briefly
    # measured: joints 4.15e-3, 4.61e-3 rad; Cartesian 1.57 mm RMS, 5.8 mm max (at the cusp, 0.4 s)
    np.testing.assert_allclose(tr["rms_joint_rad"], [4.15e-3, 4.61e-3], rtol=0.1)
    assert tr["rms_cartesian_norm_m"] == pytest.approx(1.57e-3, rel=0.1)
    assert tr["max_cartesian_norm_m"] < 7e-3
    assert run["output_terminal_weight"] == (100 * ctrl.model.Q).tolist()
    assert tr["reference_reach_excess_m"] == pytest.approx(5.9e-5, abs=1e-5)


@pytest.mark.slow
def test_rose_two_periods():
    rose = _script("robot_rose")
    _, run = rose.run_rose(duration=10.0)
    tr = run["tracking"]
    np.testing.assert_allclose(tr["rms_joint_rad"], [2.1e-3, 2.2e-3], rtol=0.2)
    assert tr["rms_cartesian_norm_m"] == pytest.approx(0.79e-3, rel=0.2)
    assert run["summary"]["fallbacks"] == 0


@pytest.mark.slow
def test_robot_steps_script(tmp_path):
    steps = _script("robot_steps")
    path = ROOT / "certificates" / "robot_io.theorem-5.1-tracking.json"
    if not path.exists():
        pytest.skip("certificates/robot_io.theorem-5.1-tracking.json not generated")
    assert steps.main(["--cert", str(path), "--out", str(tmp_path / "r.json"), "--figure", str(tmp_path / "f.png")]) == 0
    run = json.loads((tmp_path / "r.json").read_text())
    assert run["summary"]["green"] and run["summary"]["switches"] == 5 and (tmp_path / "f.png").exists()


# ------------------------------------------------------------------ references and the CLI
def test_parse_reference(tmp_path):
    ref = parse_reference("0.1,0.2; 0.3,-0.4@1.5;0,0@2", 2, 0.01)
    assert ref.switch_steps == [0, 150, 200]
    np.testing.assert_allclose(ref(149), [0.1, 0.2])
    np.testing.assert_allclose(ref(150), [0.3, -0.4])
    np.testing.assert_allclose(ref.preview(199, 3), [[0.3, -0.4], [0, 0], [0, 0]])
    f = tmp_path / "sp.txt"
    f.write_text("# t r1 r2\n0 0.1 0.2\n1.0, 0.5, 0.5\n")
    assert parse_reference(str(f), 2, 0.01).switch_steps == [0, 100]
    for text, msg in (("0.1@0", "1 numbers"), ("0.1,0.2@1", "start at t = 0"), ("0,0;0.1,0.2", "omit @t"),
                      ("0,0;1,1@2;2,2@1", "increase"), ("a,b", "numbers")):
        with pytest.raises(ValueError, match=msg):
            parse_reference(text, 2, 0.01)


def test_cli_simulate_io(cert_path, tmp_path, capsys):
    from lpvcert.cli import main
    out = tmp_path / "run.json"
    assert main(["simulate", str(cert_path), "--sampled", "--x0", "0", "0", "--reference", "0.3,0.5;-0.2,0.1@0.6",
                 "--steps", "120", "--out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["summary"]["green"] and rep["summary"]["switches"] == 2 and rep["status"]["certified"]
    run = json.loads(out.read_text())
    assert run["type"] == "input-output" and len(run["u"]) == 120
    np.testing.assert_allclose(run["reference"]["r"][60], [-0.2, 0.1])
    assert main(["simulate", str(cert_path), "--sampled", "--x0", "0", "0", "--reference", "0.5,0.8", "--steps", "40"]) == 0
    text = capsys.readouterr().out
    assert "monitors: green" in text and "cost decrease at the measured output" in text and "RMS" in text
    assert main(["simulate", str(cert_path), "--sampled", "--x0", "0", "0", "0"]) == 2                 # outputs, not states
    assert main(["simulate", str(cert_path), "--sampled", "--x0", "0", "0", "--reference", "2,0"]) == 2   # outside R
    assert "outside the admissible set R" in capsys.readouterr().err
    model = str(ROOT / "examples" / "robot_io.toml")
    assert main(["simulate", model, "--x0", "0", "0", "--steps", "5"]) == 2                 # needs the flag
    assert main(["simulate", model, "--no-terminal-constraint", "--terminal-weight-scale", "100", "--x0", "0.1",
                 "0.2", "--reference", "0.3", "0.5", "--steps", "40", "--plant", "model"]) == 0
    assert "uncertified" in capsys.readouterr().out
    cert = json.loads(Path(cert_path).read_text())
    cert["result"]["alpha"] *= 1.5
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(cert))
    assert main(["simulate", str(bad), "--sampled", "--x0", "0", "0", "--steps", "2"]) == 1
