"""Closed-loop tests of the runtime with certificates made by lpvcert (Sections 3.5, 7.4.1).

Every test runs on the pure-numpy kernel and, when numba is installed, on the compiled one."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lpvcert.model import load_model
from lpvcert.runtime import Controller, horizon_scan, lqr_terminal, simulate
from lpvcert.runtime._numba import numba_available

BACKENDS = ["numpy"] + (["numba"] if numba_available() else [])


CERTS = Path(__file__).resolve().parent.parent / "certificates"


def _cert(name):
    """The example certificates of the repository (certificates/regenerate.sh)."""
    path = CERTS / name
    if not path.exists():
        pytest.skip(f"{path} not generated (bash certificates/regenerate.sh)")
    return path


@pytest.fixture(scope="module", params=["example_3_2.corollary-3.1.json", "example_3_2.theorem-3.2.json"])
def ex32_cert(request):
    return _cert(request.param)


@pytest.fixture(scope="module")
def adip_const_cert():
    return _cert("adip.corollary-3.1.constant.json")


@pytest.fixture(scope="module")
def adip_pd_cert():
    return _cert("adip.corollary-3.1.affine.json")


def _terminal_value(ctrl, x):
    rho = ctrl.kernel.schedule(x[None, :], np.zeros((1, ctrl.m)))[0]
    W = ctrl.terminal.at(rho)["W"]
    return float(x @ W @ x)


@pytest.mark.parametrize("backend", BACKENDS)
def test_example_3_2_horizon_scan_and_convergence(ex32_cert, backend):
    x0 = np.array([-0.05, -0.1])
    ctrl = Controller.from_certificate(ex32_cert, horizon=10, iterations=3, backend=backend)
    assert ctrl.status["certified"]
    scan = horizon_scan(ctrl, x0, 30)
    Nmin = scan["horizon"]
    assert Nmin is not None
    assert all(not t["feasible"] for t in scan["tried"][:-1])
    if Nmin > 1:
        assert not ctrl.with_horizon(Nmin - 1).feasible_at(x0)[0]
    else:  # x0 already reaches the terminal set in one step
        assert scan["tried"][0]["terminal_value"] <= 1
    run = simulate(ctrl.with_horizon(max(Nmin, 2)), x0, 60)
    s = run["summary"]
    assert s["green"], s
    assert np.linalg.norm(run["x"][-1]) < 1e-6
    assert all(abs(u[0]) <= 0.1 for u in run["u"])


def _green_but_rho(run):
    """Every monitor green except possibly rho_in_P: from x0 = (0.3, 0, 0, 0) the predictions of
    the first steps leave P mid-horizon (the second link's velocity, |x3| > 1 at k ~ 17 of 40),
    which rho_in_P over the whole prediction flags (issue 15; before, only rho_N, rho_{N+1}
    were checked and these runs were green)."""
    s, mon = run["summary"], run["monitors"]
    assert s["fallbacks"] == 0 and s["cost_decrease_violations"] == 0 and s["terminal_violations"] == 0, s
    assert s["candidate_violations"] == 0 and s["inputs_within_bounds"], s
    assert s["green"] == (s["rho_outside_P"] == 0)
    first = [k for k in mon["rho_first_outside"] if k is not None]
    assert len(first) == s["rho_outside_P"] and all(0 <= k <= run["horizon"] + 1 for k in first)


def _adip_regulation(cert_path, backend, x0):
    """Green monitors against the certified model (qLPV plant); against the full equations of
    motion everything stays green except that the strict cost decrease may miss by the
    plant/model mismatch (the certificate is about the qLPV model): bounded here."""
    ctrl = Controller.from_certificate(cert_path, horizon=40, iterations=2, backend=backend)
    assert ctrl.status["certified"]
    assert _terminal_value(ctrl, x0) > 1.0                 # outside the terminal set ...
    ok, r0 = ctrl.feasible_at(x0)
    assert ok                                              # ... but feasible
    qlpv = simulate(ctrl, x0, 250, keep_predictions=False, plant="qlpv")
    _green_but_rho(qlpv)
    run = simulate(ctrl, x0, 250, keep_predictions=False)
    s, mon = run["summary"], run["monitors"]
    assert run["plant"] == "nonlinear"
    assert s["fallbacks"] == 0 and s["terminal_violations"] == 0
    assert s["candidate_violations"] == 0 and s["inputs_within_bounds"]
    for ok, margin, J in zip(mon["cost_decrease_ok"], mon["cost_decrease_margin"], mon["cost"]):
        if ok is False:
            assert -margin <= 1e-3 * J
    assert run["monitors"]["terminal_active"][0] or run["monitors"]["terminal_ok"][0]
    U = np.array(run["u"])
    assert np.abs(U).max() <= 0.5 + 1e-12                  # torque bound
    assert np.abs(run["x"][-1]).max() < 1e-3
    return run


@pytest.mark.parametrize("backend", BACKENDS)
def test_adip_regulation_constant_certificate(adip_const_cert, backend):
    _adip_regulation(adip_const_cert, backend, np.array([0.3, 0.0, 0.0, 0.0]))


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
def test_adip_regulation_parameter_dependent_certificate(adip_pd_cert, backend):
    _adip_regulation(adip_pd_cert, backend, np.array([0.3, 0.0, 0.0, 0.0]))


def test_adip_pd_certificate_loads(adip_pd_cert):
    ctrl = Controller.from_certificate(adip_pd_cert, horizon=40, iterations=2)
    assert ctrl.status["certified"] and not ctrl.terminal.constant
    x0 = np.array([0.3, 0.0, 0.0, 0.0])
    run = simulate(ctrl, x0, 60, keep_predictions=False, plant="qlpv")
    _green_but_rho(run)


@pytest.mark.parametrize("backend", BACKENDS)
def test_adip_wide_swing_without_terminal_constraint(backend):
    """Section 3.5.2: no terminal set, 1 iteration, steady-state input of the target selector;
    the reference steps the arm through +-0.8 rad (46 degrees) with the pendulum upright."""
    m = load_model("examples/adip.toml")
    ctrl = Controller.uncertified(m, 40, terminal=lqr_terminal(m), iterations=1, backend=backend)
    assert not ctrl.status["certified"]
    seq = [0.0, 0.8, 0.0, -0.8, 0.0]
    run = simulate(ctrl, np.zeros(4), 1000, reference=lambda k: [seq[min(k // 200, 4)]],
                   keep_predictions=False)
    X, U = np.array(run["x"]), np.array(run["u"])
    assert run["certificate"] is None and run["certified"] is False
    assert np.abs(U).max() <= 0.5 + 1e-12 and np.all(np.isfinite(X))
    assert not any(run["flags"])
    for k, r in ((399, 0.8), (799, -0.8), (999, 0.0)):
        assert abs(X[k, 0] - r) < 0.02 and abs(X[k, 1]) < 0.02      # tracks, pendulum upright
    assert np.abs(X[:, 1]).max() < 0.3
    us = np.array(run["reference"]["us"])
    assert np.isclose(np.abs(us).max(), 0.2558, atol=2e-3)          # gravity torque at 0.8 rad


@pytest.mark.parametrize("backend", BACKENDS)
def test_run_leaving_P_mid_horizon_is_not_green(backend):
    """Example 3.2 from x0 = (0.19, -0.19) (uncertified, no terminal set): the predicted x_1..x_4
    leave P while x0 and x_N lie in it; every step whose prediction leaves P is flagged and
    the run is not green (before, only rho_N and rho_{N+1} were checked: it stayed green)."""
    from lpvcert.runtime.closedloop import MONITORS
    ex32 = load_model(Path(__file__).resolve().parent.parent / "examples" / "example_3_2.toml")
    ctrl = Controller.uncertified(ex32, 15, terminal=lqr_terminal(ex32, alpha=0.01), terminal_constraint=False,
                                  iterations=2, backend=backend)
    run = simulate(ctrl, [0.19, -0.19], 8, plant="qlpv")
    mon, s = run["monitors"], run["summary"]
    assert {"rho_outside_count", "rho_first_outside"} <= set(MONITORS) <= set(mon)
    assert mon["rho_in_P"][0] is False and mon["rho_first_outside"][0] == 1
    assert 0 < mon["rho_first_outside"][0] < ctrl.N and mon["rho_outside_count"][0] >= 3
    bad = [k for k, v in enumerate(mon["rho_in_P"]) if v is False]
    assert s["rho_outside_P"] == len(bad) >= 1 and not s["green"]
    assert all((mon["rho_outside_count"][k] > 0) == (k in bad) for k in range(len(bad)))
    assert all(mon["rho_first_outside"][k] is None for k in range(8) if k not in bad)
    assert not any(run["flags"])


@pytest.mark.parametrize("backend", BACKENDS)
def test_step_0_cost_decrease_is_null(ex32_cert, backend):
    """Step 0 of a run has no J(k-1): cost_decrease_ok and its margin are null, also when the
    controller is not reset before the run, and the summary counts skip it."""
    import json

    from lpvcert.runtime.closedloop import summarize
    ctrl = Controller.from_certificate(ex32_cert, horizon=10, iterations=3, backend=backend)
    x0 = [-0.05, -0.1]
    first = simulate(ctrl, x0, 3)
    again = simulate(ctrl, first["x"][-1], 3, reset=False)          # the controller has a J(k-1)
    for run in (first, again):
        mon = json.loads(json.dumps(run))["monitors"]
        assert mon["cost_decrease_ok"][0] is None and mon["cost_decrease_margin"][0] is None
        assert all(isinstance(v, bool) for v in mon["cost_decrease_ok"][1:])
    mon = {k: list(v) for k, v in first["monitors"].items()}
    mon["cost_decrease_ok"][0] = False                              # a legacy run file
    s = summarize(mon, first["flags"], first["u"], np.asarray(ctrl.model.input_bounds, float))
    assert s["cost_decrease_violations"] == 0 and s["green"] == first["summary"]["green"]
    mon["cost_decrease_ok"][1] = False
    s = summarize(mon, first["flags"], first["u"], np.asarray(ctrl.model.input_bounds, float))
    assert s["cost_decrease_violations"] == 1 and not s["green"]
