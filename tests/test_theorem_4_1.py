"""theorem-4.1 certificates: Assumptions A.1 (stabilizability of (4.10) at every rho, cell proof)
and A.2 (l <= m) of Theorem 4.1 on the scheduling set, forgeries refused, the controller."""
import copy
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from lpvcert import methods
from lpvcert.certificate import Certificate, build
from lpvcert.model import model_from_dict, spec_sha256
from lpvcert.synthesis import SynthesisError
from lpvcert.verify.velocity import VelocityJets, boxes, coverage

ROBOT = "examples/robot_velocity.toml"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
M41 = methods.get("theorem-4.1")


def reduced_spec(frac=0.15):
    """The robot of Section 4.4 on a box around the stretched-up arm (cheap to prove)."""
    with open(os.path.join(ROOT, ROBOT), "rb") as fh:
        spec = tomllib.load(fh)
    spec["scheduling_set"] = {"theta1": [-np.pi * frac, np.pi * frac], "theta2": [-np.pi * frac, np.pi * frac],
                              "omega1": [-6 * frac, 6 * frac], "omega2": [-6 * frac, 6 * frac],
                              "tau1": [-2.5 * frac, 2.5 * frac], "tau2": [-2.5 * frac, 2.5 * frac]}
    return spec


@pytest.fixture(scope="module")
def small():
    model = model_from_dict(reduced_spec())
    outcome = M41.synthesize(model)
    cert = build(M41.name, model, outcome.settings, outcome.result, {"status": "pending"}, outcome.solver)
    return model, cert


def verdict_of(cert, **kw):
    return M41.verify(Certificate.from_json(copy.deepcopy(cert)), **kw)


def test_method_is_registered_with_its_parts():
    from lpvcert.methods import _resolve
    assert M41.model_type == "velocity" and not M41.terminal_set
    for target in (M41.synthesis, M41.grid_check, M41.prover, M41.controller_factory):
        assert _resolve(target) is not None, target
    assert "Theorem 4.1" in M41.claim and "A.3" in M41.claim


def test_reduced_robot_is_proven(small):
    model, cert = small
    v = verdict_of(cert)
    assert v.status == "proven", v.failed
    pr = v.report["proof"]
    assert pr["conditions"]["A.1"]["status"] == "proven" and pr["conditions"]["A.1"]["worst_bound"] > 0
    assert pr["conditions"]["A.2"]["status"] == "proven" and pr["conditions"]["coverage"]["status"] == "proven"
    g = max(c["gamma"] for c in cert["result"]["cells"])
    assert 0 < g < 1 and pr["decay_rate_min"] == pytest.approx(-np.log(g) / model.Ts)
    # the proven contraction bounds the spectral radius of A + B K_c at random points of each cell
    vj = VelocityJets(model)
    lo, hi = boxes([tuple((int(t[:-1]), t[-1]) for t in c["path"].split(".") if t) for c in cert["result"]["cells"]],
                   model.parameter_set)
    rng = np.random.default_rng(1)
    for (a, b), c in zip(zip(lo, hi), cert["result"]["cells"]):
        pts = a + (b - a) * rng.random((50, len(a)))
        A, B = vj.at(pts)
        A2, B2 = model.AB(pts)                       # the model's own (4.10): the verifier's rebuild agrees
        np.testing.assert_allclose(A, A2, atol=1e-12)
        np.testing.assert_allclose(B, B2, atol=1e-12)
        rad = np.abs(np.linalg.eigvals(A + B @ np.array(c["K"]))).max(axis=1)
        assert rad.max() < c["gamma"]


def test_certified_weights_and_controller(small):
    model, cert = small
    res = cert["result"]
    np.testing.assert_array_equal(np.array(res["P"]), res["alpha"] * model.Q1)      # P = alpha Q1
    assert res["assumptions"]["A.2"] == {"l": 2, "m": 2}
    v = verdict_of(cert)
    ctrl = M41.controller(v.verified, horizon=10)
    np.testing.assert_array_equal(ctrl.P, res["alpha"] * model.Q1)
    np.testing.assert_array_equal(ctrl.Q, model.Q)
    np.testing.assert_array_equal(ctrl.R, model.R)
    assert ctrl.certified and ctrl.status["status"] == "proven" and ctrl.N == 10
    from lpvcert.runtime.velocity import VelocityController, VelocityControllerError
    with pytest.raises(VelocityControllerError):
        VelocityController.from_certificate(cert)                    # a dict is never certified
    with pytest.raises(VelocityControllerError):
        M41.controller(v.verified, P=np.eye(2))                         # nor changed weights


def test_edited_gain_is_refused(small):
    _, cert = small
    bad = copy.deepcopy(cert)
    cell = bad["result"]["cells"][0]
    cell["K"] = (-np.array(cell["K"])).tolist()             # positive feedback: not stabilizing
    v = verdict_of(bad)
    assert v.status == "failed" and v.verified is None


def test_edited_contraction_is_refused(small):
    _, cert = small
    bad = copy.deepcopy(cert)
    bad["result"]["cells"][0]["gamma"] = 0.3                       # far below the true contraction
    v = verdict_of(bad)
    assert v.status == "failed"


def test_removed_cell_is_refused(small):
    _, cert = small
    bad = copy.deepcopy(cert)
    c = bad["result"]["cells"][0]
    pre = f"{c['path']}." if c["path"] else ""
    # the same gain on both halves of the first cell is a valid certificate; without one half, P is not covered
    bad["result"]["cells"][0:1] = [dict(c, path=f"{pre}0l"), dict(c, path=f"{pre}0h")]
    assert verdict_of(bad, prove=False).ok
    del bad["result"]["cells"][1]
    v = verdict_of(bad)
    assert v.status == "failed" and "coverage" in v.failed


def test_coverage_of_bisection_trees():
    L, H = (0, "l"), (0, "h")
    assert coverage([()]) == ""
    assert coverage([(L,), (H,)]) == ""
    assert "missing" in coverage([(L,)])
    assert "twice" in coverage([(L,), (L,), (H,)])
    assert "two axes" in coverage([(L,), (H,), ((1, "l"),), ((1, "h"),)])
    assert "also split" in coverage([(L,), (H,), (L, (1, "l")), (L, (1, "h"))])


def test_more_outputs_than_inputs_is_refused(small):
    model, cert = small
    spec = reduced_spec()
    spec["outputs"] = ["y1", "y2", "y3"]
    spec["output_equations"]["y3"] = "theta1 + theta2"
    spec["simulation"].pop("y_sp")
    q = np.zeros((7, 7))
    q[:3, :3] = np.eye(3)
    spec["cost"]["Q"] = q.tolist()
    m3 = model_from_dict(spec)
    assert m3.l == 3 > m3.m
    with pytest.raises(SynthesisError, match="A.2"):
        M41.synthesize(m3)
    forged = copy.deepcopy(cert)
    forged["model"] = {"name": m3.name, "sha256": spec_sha256(m3.spec), "spec": m3.spec}
    forged["result"]["cells"] = [{"path": "", "K": np.zeros((2, 7)).tolist(), "L": np.eye(7).tolist(), "gamma": 0.99}]
    forged["result"]["P"] = (forged["result"]["alpha"] * np.eye(3)).tolist()
    v = verdict_of(forged)
    assert v.status == "failed" and "A.2" in v.failed


def test_wrong_terminal_weight_is_refused(small):
    _, cert = small
    bad = copy.deepcopy(cert)
    bad["result"]["P"] = (np.array(bad["result"]["P"]) * 1.5).tolist()
    assert "terminal_weight" in verdict_of(bad, prove=False).failed


def test_malformed_cells_are_refused(small):
    from lpvcert.certificate import CertificateError
    _, cert = small
    for edit in (lambda c: c.update(path="9l"), lambda c: c.update(K=[[1.0]]), lambda c: c.update(gamma=1.0),
                 lambda c: c.update(L="eye")):
        bad = copy.deepcopy(cert)
        edit(bad["result"]["cells"][0])
        with pytest.raises(CertificateError):
            verdict_of(bad)


def test_committed_robot_certificate_is_proven():
    path = os.path.join(ROOT, "certificates", "robot_velocity.theorem-4.1.json")
    cert = methods.read(path)
    v = methods.get(cert.method).verify(cert, prove=False)
    assert v.status == "sampled" and v.ok                    # the grid check (the proof: the slow test)
    assert cert.model.parameter_set.shape == (6, 2)


@pytest.mark.slow
def test_committed_robot_certificate_proof():
    v = methods.verify_file(os.path.join(ROOT, "certificates", "robot_velocity.theorem-4.1.json"),
                            proof_budget={"max_cells": 400_000, "time_budget_s": 3000})
    assert v.status == "proven", v.failed


def test_cli_synthesize_verify_simulate(tmp_path):
    """lpvcert synthesize writes the proven certificate, verify proves it, simulate runs it and the model file."""
    text = open(os.path.join(ROOT, ROBOT)).read()
    box = ('theta1 = ["-pi", "pi"]\ntheta2 = ["-pi", "pi"]\nomega1 = [-6.0, 6.0]\nomega2 = [-6.0, 6.0]\n')
    assert box in text
    small = ('theta1 = [-0.45, 0.45]\ntheta2 = [-0.45, 0.45]\nomega1 = [-0.9, 0.9]\nomega2 = [-0.9, 0.9]\n'
             'tau1 = [-0.375, 0.375]\ntau2 = [-0.375, 0.375]\n')
    model = tmp_path / "robot_small.toml"
    model.write_text(text.replace(box, small).replace('x0 = [0.0, "-pi/2", 0.0, 0.0]', "x0 = [0.0, -0.2, 0.0, 0.0]")
                     .replace('y_sp = [0.0, "pi/2"]', "y_sp = [0.1, 0.0]"))
    r = _cli("synthesize", str(model), "--out", "c.json", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PROVEN" in r.stdout and (tmp_path / "c.json").exists()
    r = _cli("verify", "c.json", "--quiet", cwd=tmp_path)
    assert r.returncode == 0 and "PROVEN" in r.stdout, r.stdout + r.stderr
    r = _cli("simulate", "c.json", "--steps", "30", "--horizon", "10", "--out", "run.json", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "30 steps, N = 10" in r.stdout and "monitors:" in r.stdout, r.stdout
    assert (tmp_path / "run.json").exists()
    r = _cli("simulate", str(model), "--steps", "10", "--horizon", "8", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "UNCERTIFIED" in r.stdout and "10 steps, N = 8" in r.stdout


def _cli(*args, cwd):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", "lpvcert", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600, env=env)
