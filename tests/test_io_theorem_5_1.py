"""Theorem 5.1 / (5.19) for the 2-DOF robot (Section 5.4): synthesis, independent verification
on a 3x denser grid, tampering, the Remark 5.3 threshold and infeasibility diagnoses."""
import copy

import numpy as np
import pytest

from lpvcert import certificate as C
from lpvcert.certificate import CertificateError
from lpvcert.model import load_model, model_from_dict
from lpvcert.methods import synthesize
from lpvcert.synthesis import SynthesisError
from lpvcert.synthesis._lmi import ok_status
from lpvcert.methods import grid_report as verify_certificate

B4, B5 = 0.3264, 0.3957


@pytest.fixture(scope="module")
def robot(request):
    return load_model(request.config.rootpath / "examples" / "robot_io.toml")


def certify(model, method, **opts):
    out = synthesize(model, method, **opts)
    cert = C.build(method, model, out.settings, out.result, {"status": "pending"}, out.solver)
    cert["verification"] = verify_certificate(cert, model)
    return cert, out


@pytest.fixture(scope="module")
def tracking(robot):
    return certify(robot, "theorem-5.1-tracking", grid=5)


@pytest.fixture(scope="module")
def regulation(robot):
    return certify(robot, "theorem-5.1", grid=5, basis="constant")


def test_tracking_certificate_of_the_robot_verifies(tracking, robot):
    cert, out = tracking
    rep = cert["verification"]
    assert rep["status"] == "verified", rep["failed"]
    assert rep["grid"] == [13, 13] and rep["points"] == 169 and rep["reference_grid"] == [13, 13]
    res = out.result
    # pmax objective: lambda_max(P) is pinned at 100 lambda_max(P_LQR)
    assert res["lambda_max_P"] == pytest.approx(out.settings["objective"]["p_max"], rel=1e-6)
    assert 3e4 < res["alpha"] < 6e4
    # (5.19): bounds tightened by the gravity torque u_s = g(r) and by R inside P
    r1, r2 = np.meshgrid(np.linspace(-np.pi / 3, np.pi / 3, 17), np.linspace(-np.pi / 2, np.pi / 2, 17))
    g1 = np.abs(-B4 * np.sin(r1 + r2) - B5 * np.sin(r1)).max()
    g2 = np.abs(B4 * np.sin(r1 + r2)).max()
    np.testing.assert_allclose(res["tracking"]["u_bar"], np.array([5 - g1, 5 - g2]) * (1 - 1e-3), rtol=1e-12)
    np.testing.assert_allclose(res["tracking"]["rho_bar"], np.array([2 * np.pi / 3, np.pi / 2]) * (1 - 1e-3),
                               rtol=1e-12)
    # the decrease margin imposed in the synthesis (eps = 1e-3 -> 1 - (1 - eps)^2) holds on the dense grid
    dec = rep["conditions"]["decrease"]
    assert dec["min_margin"] == pytest.approx(1 - (1 - 1e-3) ** 2, rel=1e-3)
    assert rep["conditions"]["closed_loop_decrease"]["min_margin"] > 0
    # Remark 5.4: T orders the latent state oldest first
    assert res["permutation"]["order"] == ["theta1_2", "theta2_2", "theta1_1", "theta2_1", "tau1_1", "tau2_1"]


def test_regulation_certificate_verifies_and_roundtrips(regulation, robot, tmp_path):
    cert, out = regulation
    assert cert["verification"]["status"] == "verified", cert["verification"]["failed"]
    assert out.result["bounds"]["u"] == [5.0, 5.0]
    np.testing.assert_allclose(out.result["bounds"]["rho"], [np.pi, np.pi])
    assert len(out.result["X"]["basis"]) == 1
    p = tmp_path / "robot.json"
    C.write(p, cert)
    cert2, model2 = C.read_dict(p)
    assert model2.sha256 == robot.sha256
    assert verify_certificate(cert2, model2)["status"] == "verified"


def _tampered(cert, edit):
    c = copy.deepcopy(cert)
    edit(c["result"])
    return c


TAMPER = {
    "alpha x 1.5": (lambda r: r.update(alpha=r["alpha"] * 1.5, alpha_tilde=r["alpha_tilde"] / 1.5),
                    {"parameter_bound", "past_input_bound"}),
    "alpha without alpha_tilde": (lambda r: r.update(alpha=r["alpha"] * 1.01), {"positivity"}),
    "X perturbed": (lambda r: r["X"]["coefficients"][0][0].__setitem__(0, r["X"]["coefficients"][0][0][0] * 1.05),
                    {"decrease"}),
    "Y x 2, alpha / 2": (lambda r: (r["Y"].update(coefficients=(2 * np.array(r["Y"]["coefficients"])).tolist()),
                                    r["X"].update(coefficients=(2 * np.array(r["X"]["coefficients"])).tolist()),
                                    r.update(alpha=r["alpha"] / 2, alpha_tilde=r["alpha_tilde"] * 2)),
                         {"decrease"}),
    "permutation": (lambda r: r["permutation"].update(T=np.eye(6).tolist()), {"permutation"}),
}


@pytest.mark.parametrize("name", list(TAMPER))
def test_tampering_fails(tracking, robot, name):
    edit, expect = TAMPER[name]
    rep = verify_certificate(_tampered(tracking[0], edit), robot)
    assert rep["status"] == "failed"
    assert expect <= set(rep["failed"]), rep["failed"]


def test_changed_model_is_refused(tracking, robot):
    cert = copy.deepcopy(tracking[0])
    cert["model"]["spec"]["cost"]["Q"] = [[1500.0, 0.0], [0.0, 1000.0]]
    changed = C.Certificate.from_json(cert)
    assert not changed.hash_ok
    from lpvcert import methods
    assert "model.sha256" in methods.of(changed).verify(changed, prove=False).failed
    heavier = model_from_dict(cert["model"]["spec"])      # the same ingredients for a 10x larger Q
    rep = verify_certificate(tracking[0], heavier)
    assert "decrease" in rep["failed"]


def test_remark_5_3_objective_below_threshold_is_refused(robot):
    with pytest.raises(SynthesisError) as exc:
        synthesize(robot, "theorem-5.1", grid=5, basis="constant", objective=[1, 5])   # the thesis's a = 5
    a_star = exc.value.diagnosis["threshold"]
    assert 40 < a_star < 110                                   # INDEX.md: about 60-100
    assert "threshold" in str(exc.value) and "pmax" in str(exc.value)


SIGN_FLIP = {"name": "sign-flip", "type": "input-output", "outputs": ["y"], "inputs": ["u"],
             "parameters": ["p"], "matrices": {"A1": [["1.5"]], "B1": [["p"]]},
             "scheduling": {"p": "y_1"}, "parameter_set": {"p": [-1, 1]}, "input_bounds": {"u": [-1, 1]},
             "cost": {"Q": [[1.0]], "R": [[1.0]]}}


def test_unstabilizable_grid_point_is_diagnosed():
    with pytest.raises(SynthesisError) as exc:
        synthesize(model_from_dict(SIGN_FLIP), "theorem-5.1", grid=5)
    fam = exc.value.diagnosis["families"]["decrease (5.18b)"]
    assert fam["violated"] == 1 and fam["where"] == {"rho": [0.0]}      # B1(0) = 0: unstabilizable


def test_infeasible_lmis_are_diagnosed():
    # every grid point is stabilizable, but no constant gain works for B1 = -1/3 and B1 = +1/3
    with pytest.raises(SynthesisError) as exc:
        synthesize(model_from_dict(SIGN_FLIP), "theorem-5.1", grid=4, basis="constant")
    diag = exc.value.diagnosis
    assert "decrease (5.18b)" in diag["text"]
    fam = diag["families"]["decrease (5.18b)"]
    assert fam["violated"] >= 1 and fam["where"]["rho"][0] in (-1 / 3, 1 / 3, -1.0, 1.0)


def test_reference_set_too_large_and_nonlinear_scheduling(robot):
    spec = copy.deepcopy(robot.spec)
    spec["reference_set"]["theta1"] = ["-pi", "pi"]
    with pytest.raises(SynthesisError, match="parameter rho1: 0 at r"):
        synthesize(model_from_dict(spec), "theorem-5.1-tracking", grid=3)
    spec = copy.deepcopy(robot.spec)
    spec["scheduling"]["rho1"] = "sin(theta1_1)"
    with pytest.raises(SynthesisError, match="affine"):
        synthesize(model_from_dict(spec), "theorem-5.1", grid=3)


def test_verifier_rejects_a_parameter_dependent_Y(regulation, robot):
    cert = copy.deepcopy(regulation[0])
    Y = cert["result"]["Y"]
    cert["result"]["Y"] = {"basis": ["1", "rho1"], "coefficients": Y["coefficients"] * 2}
    with pytest.raises(CertificateError, match="constant Y"):
        verify_certificate(cert, robot)


@pytest.mark.slow
def test_remark_5_3_objective_above_threshold_verifies(robot):
    cert, out = certify(robot, "theorem-5.1-tracking", grid=7, objective=[1, 150])
    assert out.settings["objective"]["threshold"] < 150
    assert out.result["objective_value"] < 0
    assert cert["verification"]["status"] == "verified"


def test_synthesized_certificates_are_proven_over_the_box(tracking, regulation, robot):
    """The method's prover (prove_io) closes every cell of the freshly synthesized certificates
    (a coarser grid than the shipped ones), well inside the default budget."""
    from lpvcert.verify.proof_io import prove_io
    for (cert, _), trk in ((tracking, True), (regulation, False)):
        rep = prove_io(copy.deepcopy(cert), robot, tracking=trk)
        assert rep["status"] == "proven", (trk, rep["failed"], rep["conditions"]["decrease"].get("worst_bound"))
        assert rep["cells"] < 50_000


@pytest.mark.parametrize("name", ["X perturbed", "Y x 2, alpha / 2"])
def test_tampered_decrease_is_not_proven(tracking, robot, name):
    from lpvcert.verify.proof_io import prove_io
    edit, _ = TAMPER[name]
    rep = prove_io(_tampered(tracking[0], edit), robot, tracking=True, max_cells=2000, time_budget_s=60)
    assert rep["status"] == "sampled"
    assert rep["conditions"]["decrease"]["status"] == "violated"


# ------------------------------------------------------------------ native assembly (_conic)
def _same_problem_both_ways(robot, tracking, basis, obj):
    """(5.18) / (5.19) on a 3x3 grid in one scaling (Y^1/2 of the native solution), built by
    cvxpy (_build) and natively (_build_native), both solved by Clarabel."""
    from lpvcert.params import grid as make_grid, make_basis, param_box
    from lpvcert.synthesis import theorem_5_1 as T
    method = "theorem-5.1-tracking" if tracking else "theorem-5.1"
    out = synthesize(robot, method, grid=3, basis=basis)     # for the scaling only (either path)
    box = param_box(robot)
    bas = make_basis(basis, robot.parameters, box)
    data = T._problem_data(robot, make_grid(box, 3), bas, T._bounds(robot, tracking, 5, 1e-3, method), 1e-4)
    S = T._sqrtm(np.array(out.result["Y"]["coefficients"][0]))
    obj = obj or out.settings["objective"]
    prob, _, _, unpack = T._build(data, S, obj, 1e-3)
    assert T._solve(prob, "CLARABEL")["status"] == "optimal"
    run, unpack_native = T._build_native(data, S, obj, 1e-3)
    assert run("CLARABEL")["status"] == "optimal"
    return unpack(), unpack_native(), obj


@pytest.mark.parametrize("tracking", [False, True])
@pytest.mark.parametrize("basis,obj", [("affine", None), ("constant", None),
                                       ("affine", {"kind": "remark-5.3", "a1": 1.0, "a2": 150.0})])
def test_native_and_cvxpy_assemblies_are_the_same_problem(robot, tracking, basis, obj):
    v_cvx, v_nat, obj = _same_problem_both_ways(robot, tracking, basis, obj)
    goal = (lambda v: obj["a1"] * v["alpha_tilde"] - obj["a2"] * v["t"]) if obj["kind"] == "remark-5.3" \
        else (lambda v: v["alpha_tilde"])
    assert goal(v_nat) == pytest.approx(goal(v_cvx), rel=1e-6)
    assert v_nat["t"] == pytest.approx(v_cvx["t"], rel=1e-6)


def test_native_and_cvxpy_synthesis_agree(robot, monkeypatch):
    """The whole tracking synthesis (coarse rescaling, two passes) both ways: the objectives
    agree to the solvers' accuracy (the cvxpy regulation problem on a 3x3 grid fails in the
    LQR scaling, so only tracking is compared end to end)."""
    from lpvcert.synthesis import theorem_5_1 as T
    nat = synthesize(robot, "theorem-5.1-tracking", grid=3)
    monkeypatch.setattr(T, "NATIVE", False)
    cvx = synthesize(robot, "theorem-5.1-tracking", grid=3)
    assert nat.solver["backend"] == "native" and "backend" not in cvx.solver
    assert nat.result["objective_value"] == pytest.approx(cvx.result["objective_value"], rel=1e-5)


def test_native_failure_falls_back_to_cvxpy(robot, monkeypatch):
    from lpvcert.synthesis import theorem_5_1 as T
    monkeypatch.setattr(T, "SOLVER_OPTIONS_NATIVE", {"CLARABEL": {"max_iter": 2}})
    said = []
    out = synthesize(robot, "theorem-5.1-tracking", grid=3, progress=said.append)
    notice = [s for s in said if "native assembly" in s]
    assert len(notice) == 1 and "trying the cvxpy path" in notice[0], said
    # the likely cause is said before the fallback: the conditioning line of the failed solve
    cond = [i for i, s in enumerate(said) if "numerical trouble" in s and "LMI coefficients span" in s]
    assert cond and cond[0] < said.index(notice[0]), said
    assert out.solver["attempts"][0]["backend"] == "native" and "backend" not in out.solver
    assert ok_status(out.solver["status"])


@pytest.mark.parametrize("method", ["theorem-5.1", "theorem-5.1-tracking"])
def test_native_certificate_is_proven(robot, method):
    from lpvcert.pipeline import certify as certify_pipeline
    run = certify_pipeline(robot, method, grid=3)
    assert run.status == "proven"
    assert run.outcome.solver["backend"] == "native"
