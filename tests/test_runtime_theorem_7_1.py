"""Runtime use of Theorem 7.1 certificates (lpvcert.runtime.dissipative): Example 7.4's closed
loop without terminal constraints from inside the certified region, and every refused use."""
import copy
import json

import numpy as np
import pytest

from lpvcert import certificate as C
from lpvcert.model import load_model
from lpvcert.model.statespace import spec_sha256
from lpvcert.runtime.controller import CertificateRefused
from lpvcert.runtime.dissipative import (DissipativeController, Theorem71Refused, load_certificate,
                                         simulate_theorem_7_1)

pytest.importorskip("daqp")

CERT = "certificates/example_7_4.theorem-7.1.json"


@pytest.fixture(scope="module")
def ct():
    return load_certificate(CERT)


@pytest.fixture(scope="module")
def ctrl(ct):
    return DissipativeController(ct)


@pytest.fixture(scope="module")
def raw():
    with open(CERT) as fh:
        return json.load(fh)


def forged(tmp_path, raw, edit, rehash=True, name="forged.json"):
    c = copy.deepcopy(raw)
    edit(c)
    if rehash:
        c["model"]["sha256"] = spec_sha256(c["model"]["spec"])
    p = tmp_path / name
    p.write_text(json.dumps(c))
    return str(p)


def boundary_states(ct, scale=0.99, k=8):
    """States on the level set x'Px = scale * c in k directions."""
    P, c = ct.P, ct.region["level"]
    out = []
    for th in np.linspace(0, 2 * np.pi, k, endpoint=False):
        d = np.array([np.cos(th), np.sin(th)])
        out.append(d * np.sqrt(scale * c / (d @ P @ d)))
    return out


def refused(reason, fn, *args, **kw):
    with pytest.raises(Theorem71Refused) as info:
        fn(*args, **kw)
    assert info.value.reason == reason, str(info.value)
    return str(info.value)


# ------------------------------------------------------------------------------ loading
def test_loads_reverified_with_the_certified_settings(ct, ctrl):
    assert ct.N == 7 and ct.plant_parameter == "shared"
    assert ct.report["status"] in ("proven", "sampled") and ct.margin > 0
    assert np.allclose(ct.P_terminal, ct.model.Q)          # the online terminal weight the LMI assumed
    reg = ct.region
    assert reg["level"] > 0 and reg["extents"]["x1"] <= 0.05 * (1 + 1e-9)
    st = ctrl.status
    assert st["certified"] and not st["terminal_constraint"] and st["horizon"] == 7
    assert "theorem-7.1" in st["message"] and "without terminal constraints" in st["message"]
    assert np.array_equal(ctrl.inner.P_fixed, ct.P_terminal) and not ctrl.inner.use_terminal_set
    assert not ctrl.inner.constraints


# ------------------------------------------------------------------------------ closed loop
@pytest.mark.parametrize("iterations", [1, 3])
def test_closed_loop_from_the_certified_region_converges_with_V_decreasing(ct, iterations):
    ctrl = DissipativeController(ct, iterations=iterations)
    rng = np.random.default_rng(0)
    starts = boundary_states(ct) + [s * rng.uniform(0.2, 0.9) for s in boundary_states(ct, 1.0, 3)]
    for x0 in starts:
        run = simulate_theorem_7_1(None, x0, 60, controller=ctrl)
        s, mon = run["summary"], run["monitors"]
        assert s["green"], (x0, s)
        assert run["theorem_7_1"]["x0_inside_region"] is True
        assert all(mon["V_decrease_ok"]) and all(mon["V_bound_ok"]) and all(mon["in_region"])
        assert all(mon["covered"]) and all(mon["rho_in_P"]) and all(mon["qp_scheduling_in_P"])
        assert not any(run["flags"]) and set(mon["applied"]) == {"qp"}
        V = np.asarray(run["theorem_7_1"]["V"])
        assert np.all(np.diff(V) < 0)
        # the certified rate: V(x+) <= V(x) - t |x|^2
        X = np.asarray(run["x"])
        assert np.all(V[:-1] - V[1:] >= ct.margin * np.sum(X[:-1] ** 2, axis=1) * (1 - 1e-9))
        assert s["converged"] and s["steps_to_converge"] <= 25
        assert V[-1] < 1e-16 * V[0]
        assert s["inputs_within_bounds"] and np.abs(np.asarray(run["u"])).max() <= 0.1 + 1e-12
        assert all(v is None for v in mon["cost_decrease_ok"])        # not Theorem 7.1's claim


def test_simulate_from_the_certificate_file_gives_a_run_file(tmp_path):
    run = simulate_theorem_7_1(CERT, [0.02, 0.01], 40)
    assert run["schema"] == "lpvcert.run/1" and run["method"] == "theorem-7.1"
    assert run["certificate"] == C.file_sha256(CERT) and run["certified"] is True
    assert run["horizon"] == 7 and run["iterations"] == 1 and run["terminal_constraint"] is False
    assert len(run["x"]) == 41 and len(run["u"]) == 40 and len(run["step_time_s"]) == 40
    for key in ("V", "V_next", "V_decrease_ok", "V_bound_ok", "in_region", "covered", "rho_in_P"):
        assert len(run["monitors"][key]) == 40
    assert run["summary"]["green"]
    mon = run["monitors"]
    assert mon["cost_decrease_ok"][0] is None and mon["mpc_cost_decrease_ok"][0] is None   # step 0: null
    assert "rho_outside_count" not in mon and "rho_first_outside" not in mon               # rho_in_P: rho_k
    C.atomic_write_json(tmp_path / "run.json", run)                  # plain JSON data
    assert json.loads((tmp_path / "run.json").read_text())["summary"]["green"]


def test_state_outside_the_region_is_marked_or_refused(ct, ctrl):
    run = simulate_theorem_7_1(None, [0.06, 0.0], 30, controller=ctrl)
    s = run["summary"]
    assert run["theorem_7_1"]["x0_inside_region"] is False and not s["green"]
    assert s["not_covered"] >= 1 and s["outside_region"] >= 1 and run["monitors"]["covered"][0] is False
    assert "outside the certified region" in run["flags"][0]
    msg = refused("region", simulate_theorem_7_1, None, [0.06, 0.0], 10, controller=ctrl, require_region=True)
    assert "outside the certified region" in msg


def test_predicted_scheduling_is_clipped_into_the_box(ct):
    ctrl = DissipativeController(ct, iterations=1)
    ctrl.step(np.array([0.2, 0.2]))                     # its predictions leave P: the next warm start does too
    r = ctrl.step(boundary_states(ct)[0])
    assert r.clipped > 0 and r.qp_scheduling_in_P and r.covered and r.applied == "qp" and not r.flag
    lo, hi = ct.box[:, 0], ct.box[:, 1]
    assert np.all(r.rho >= lo - 1e-15) and np.all(r.rho <= hi + 1e-15)


# ------------------------------------------------------------------------------ refused uses
def test_refuses_another_horizon(ct, ctrl):
    msg = refused("horizon", DissipativeController, ct, horizon=5)
    assert "N = 5" in msg and "shorter" in msg and "N = 7" in msg
    msg = refused("horizon", DissipativeController, ct, horizon=9)
    assert "N = 9" in msg and "N = 7 only" in msg and "--horizon 9" in msg
    refused("horizon", ctrl.with_horizon, 8)
    refused("horizon", simulate_theorem_7_1, None, [0.01, 0.0], 5, horizon=6, controller=ctrl)


def test_refuses_terminal_constraints_weights_bounds_and_state_constraints(ct, ctrl):
    from lpvcert.runtime import StateConstraint

    assert "terminal" in refused("terminal-constraint", DissipativeController, ct, terminal_constraint=True)
    msg = refused("terminal-weight", DissipativeController, ct, terminal_weight=10 * ct.P_terminal)
    assert "terminal weight" in msg
    msg = refused("input-bounds", DissipativeController, ct, input_bounds=[[-0.2, 0.2]])
    assert "not the certified ones" in msg
    sc = StateConstraint.box([-1.0, -1.0], [1.0, 1.0])
    assert "state constraints" in refused("state-constraints", DissipativeController, ct, state_constraints=[sc])
    refused("state-constraints", DissipativeController, ct, use_state_bounds=True)
    assert "regulation" in refused("tracking", ctrl.step, np.zeros(2), xs=np.ones(2))


def test_refuses_bounds_that_exclude_zero_and_accepts_asymmetric_bounds_around_zero(tmp_path, raw):
    def bounds(lo, hi):
        def edit(c):
            c["model"]["spec"]["input_bounds"]["u"] = [lo, hi]
        return edit

    p = forged(tmp_path, raw, bounds(0.02, 0.1), name="b_negative.json")
    # refused already when the certificate's model is loaded (input_bounds must contain 0)
    msg = refused("certificate", DissipativeController.from_certificate, p)
    assert "input_bounds.u: [0.02, 0.1] does not contain the equilibrium input 0" in msg
    p = forged(tmp_path, raw, bounds(-0.05, 0.1), name="asymmetric.json")
    ctrl = DissipativeController.from_certificate(p)            # b >= 0 holds: runs
    run = simulate_theorem_7_1(None, [0.02, 0.0], 40, controller=ctrl)
    assert run["summary"]["green"]
    assert np.asarray(run["u"]).min() >= -0.05 - 1e-12


def test_refuses_a_different_or_changed_model(tmp_path, raw):
    other = load_model("examples/example_3_2.toml")
    msg = refused("model-hash", DissipativeController.from_certificate, CERT, model=other)
    assert "not the certified one" in msg

    def edit(c):
        c["model"]["spec"]["cost"]["R"] = [[0.01]]
    p = forged(tmp_path, raw, edit, rehash=False)
    assert "hash" in refused("model-hash", load_certificate, p)
    # the same model, loaded from its file, is accepted
    assert load_certificate(CERT, model=load_model("examples/example_7_4.toml")).N == 7


def test_refuses_failed_verification_wrong_method_and_bad_files(tmp_path, raw):
    def edit(c):
        c["result"]["P"] = np.eye(2).tolist()
    msg = refused("verification", load_certificate, forged(tmp_path, raw, edit, name="p.json"))
    assert "does not verify" in msg

    def edit2(c):
        c["verification"]["status"] = "failed"
    # the file's record is never read: a certificate whose record says "failed" is verified now
    assert load_certificate(forged(tmp_path, raw, edit2, name="s.json"), prove=False).N == 7
    msg = refused("method", load_certificate, "certificates/example_3_2.corollary-3.1.json")
    assert "corollary-3.1" in msg and "terminal ingredients" in msg
    assert "no such file" in refused("certificate", load_certificate, str(tmp_path / "missing.json"))

    def edit3(c):
        c["result"]["region"]["level"] *= 2.0
    assert "level set" in refused("region", load_certificate, forged(tmp_path, raw, edit3, name="r.json"))


def test_refusal_is_a_certificate_refusal_for_the_cli(ct):
    with pytest.raises(CertificateRefused):
        DissipativeController(ct, horizon=3)


def test_cli_simulate_dispatches_theorem_7_1(tmp_path, capsys):
    import json as _json
    import pathlib as _pl

    from lpvcert.cli import main
    cert = _pl.Path(__file__).resolve().parents[1] / "certificates" / "example_7_4.theorem-7.1.json"
    out = tmp_path / "run.json"
    assert main(["simulate", str(cert), "--x0", "0.01", "0.01", "--steps", "40", "--out", str(out), "--json"]) == 0
    summary = _json.loads(capsys.readouterr().out.strip().splitlines()[-1])["summary"]
    assert summary["green"] is True and summary["V_decrease_violations"] == 0
    assert summary["V_final"] < 1e-6 * summary["V0"]
    run = _json.loads(out.read_text())
    assert run["schema"] == "lpvcert.run/1"
    assert main(["simulate", str(cert), "--x0", "0.01", "0.01", "--horizon", "9"]) == 1
