"""State-space terminal ingredients: Corollary 3.1 and Theorem 3.2 (synthesis + independent
verification)."""
import numpy as np
import pytest
import scipy.linalg as sla

from conftest import lti_spec
from lpvcert import certificate as C
from lpvcert.pipeline import certify
from lpvcert.model import load_model, model_from_dict
from lpvcert.methods import synthesize
from lpvcert.synthesis import SynthesisError
from lpvcert.methods import grid_report as verify_certificate


def _P(result, rho=None):
    _, Yc = C.decode_pd(result["Y"])
    return np.linalg.inv(Yc[0])


def test_example_3_2_corollary_constant_verifies(examples):
    m = load_model(examples / "example_3_2.toml")
    cert, out, rounds = certify(m, "corollary-3.1", grid=5, basis="constant")
    assert cert["verification"]["status"] == "proven"
    assert cert["verification"]["min_margin"] > 0
    assert out.result["volume_min"] > 1e-3
    # terminal set inside the admissible box |x_j| <= 0.2 (3.16d), checked from the numbers
    Y = C.decode_pd(out.result["Y"])[1][0]
    assert np.sqrt(out.result["alpha"] * np.diag(Y)).max() <= 0.2 * (1 + 1e-9)


def test_example_3_2_theorem_3_2_refinement_not_smaller(examples):
    m = load_model(examples / "example_3_2.toml")
    cert, out, _ = certify(m, "theorem-3.2", grid=5, basis="constant")
    assert cert["verification"]["status"] == "proven"
    r = out.result
    assert r["volume_min"] >= r["volume_sequential"] * (1 - 1e-9)
    # on this example the alternating refinement enlarges the region a lot (measured ~47x)
    assert r["volume_min"] > 5 * r["volume_sequential"]
    vols = [h["volume"] for h in r["refinement"]]
    assert all(b >= a * (1 - 1e-6) for a, b in zip(vols, vols[1:]))


def test_lti_certified_P_dominates_riccati():
    m = model_from_dict(lti_spec())
    out = synthesize(m, "corollary-3.1", grid=2, basis="constant")
    A, B = m.AB(np.zeros(0))
    P_lqr = sla.solve_discrete_are(A, B, m.Q + 1e-12 * np.eye(2), m.R)
    P = _P(out.result)
    # condition 4 with equality is the Riccati equation: any certified P is above P_LQR
    assert np.linalg.eigvalsh(P - P_lqr).min() >= -1e-6 * np.abs(P_lqr).max()


def test_adip_constant_and_affine_objective_and_sigma(examples):
    m = load_model(examples / "adip.toml")
    const = synthesize(m, "corollary-3.1", grid=5, basis="constant", objective="5,1e4")
    aff = synthesize(m, "corollary-3.1", grid=5, basis="affine", objective="5,1e4")
    # the constant ingredients are a special case of the affine ones: objective no worse, up to
    # the interior-point solver's accuracy on this badly scaled plant (relative 1e-4)
    assert aff.result["objective_value"] <= const.result["objective_value"] + 1e-4 * abs(const.result["objective_value"])
    thesis = synthesize(m, "corollary-3.1", grid=5, basis="constant", objective="0.5,1e4")
    # the thesis reports sigma_max(P) of order 1e6 for both (Section 3.5.1)
    for out in (thesis, aff):
        assert 1e5 < out.result["sigma_max_P"] < 1e7


def test_adip_constant_certificate_verifies_after_refinement(examples):
    m = load_model(examples / "adip.toml")
    cert, out, rounds = certify(m, "corollary-3.1", grid=9, basis="constant", objective="0.5,1e4")
    assert cert["verification"]["status"] == "proven", rounds
    assert 1e5 < out.result["sigma_max_P"] < 1e7
    # the default margins: a proof with a clear margin after at most one round of few points
    assert len(rounds) <= 2 and rounds[-1]["points"] <= 81 + 40
    assert cert["verification"]["proof"]["worst_bound"] > 1e-8


@pytest.mark.slow
def test_adip_affine_certificate_verifies_after_refinement(examples):
    m = load_model(examples / "adip.toml")
    cert, out, rounds = certify(m, "corollary-3.1", grid=9, basis="affine", objective="5,1e4")
    assert cert["verification"]["status"] == "proven", rounds
    assert cert["verification"]["conditions"]["rate_consistency"]["ok"]


def test_infeasible_problem_gets_a_diagnosis():
    # an unstable mode that the input cannot reach: (3.16b) cannot hold anywhere
    spec = lti_spec(matrices={"A": [["1.2", "0"], ["0", "0.5"]], "B": [["0"], ["1"]]})
    m = model_from_dict(spec)
    with pytest.raises(SynthesisError) as err:
        synthesize(m, "corollary-3.1", grid=2, basis="constant")
    assert "decrease (3.16b)" in err.value.diagnosis


def test_remark_3_7_degenerate_weights_are_reported(examples):
    m = load_model(examples / "example_3_2.toml")
    out = synthesize(m, "corollary-3.1", grid=3, basis="constant", objective="1,1e-6")
    assert any("threshold" in line for line in out.log)


def test_relative_decrease_margin_is_what_the_verifier_measures(examples):
    # Example 3.2 with constant Y: the decrease is affine in rho, so its minimum over the box is
    # at the grid's vertices, where (3.16b) holds with M >= eps diag(Y, Y+, I, I): the verified
    # margin (V - V+ - l >= c V) is c >= 2 eps - eps^2, whatever the state scaling
    m = load_model(examples / "example_3_2.toml")
    for eps in (1e-4, 1e-2):
        out = synthesize(m, "corollary-3.1", grid=3, basis="constant", margin=eps)
        assert out.settings["margin"] == eps
        cert = C.build("corollary-3.1", m, out.settings, out.result, {"status": "pending"}, out.solver)
        rep = verify_certificate(cert, m)
        c = rep["conditions"]["decrease"]["min_margin"]
        assert (2 * eps - eps ** 2) * (1 - 1e-3) <= c < 10 * eps


def test_affine_basis_uses_the_vertices_of_the_rate_box_only():
    from lpvcert.params import param_box, rate_pairs
    from lpvcert.synthesis.corollary_3_1 import vertex_pairs
    spec = {"name": "two", "states": ["x1", "x2"], "inputs": ["u"], "parameters": ["r1", "r2"],
            "matrices": {"A": [["1 + 0.01*r1", "0.1"], ["0", "1 - 0.01*r2"]], "B": [["0"], ["0.1"]]},
            "scheduling": {"r1": "x1", "r2": "x2"}, "parameter_set": {"r1": [-1, 1], "r2": [-1, 1]},
            "rate_set": {"r1": [-0.1, 0.1], "r2": [-0.2, 0.2]},
            "cost": {"Q": [[1, 0], [0, 1]], "R": [[1]]}}
    m = model_from_dict(spec)
    box = param_box(m)
    pts = np.array([[0.0, 0.0], [1.0, 1.0], [0.95, -1.0]])
    rho, nxt, idx = vertex_pairs(pts, box, m.rate_set)
    assert np.bincount(idx).tolist() == [4, 4, 4]
    assert np.allclose(nxt[idx == 2], [[0.85, -1.0], [0.85, -0.8], [1.0, -1.0], [1.0, -0.8]])
    # a subset of the verifier's pairs (which add drho = 0 and the edge midpoints)
    r2, n2, _ = rate_pairs(pts, box, m.rate_set)
    ours = {tuple(np.round(np.r_[a, b], 12)) for a, b in zip(rho, nxt)}
    theirs = {tuple(np.round(np.r_[a, b], 12)) for a, b in zip(r2, n2)}
    assert ours < theirs


def test_parameter_dependent_ingredients_keep_their_rate_assumption():
    # a tight rate set: the terminal controller's own closed loop must keep |rho+ - rho| <= v on
    # X(rho) (what Corollary 3.1 leaves to the user); synthesis imposes it at the grid points
    spec = {"name": "tight", "states": ["x1", "x2"], "inputs": ["u"], "parameters": ["r1"],
            "matrices": {"A": [["1 + 0.02*r1", "0.1"], ["0", "1"]], "B": [["0.005"], ["0.1"]]},
            "scheduling": {"r1": "x1"}, "parameter_set": {"r1": [-1, 1]}, "rate_set": {"r1": [-0.002, 0.002]},
            "input_bounds": {"u": [-1, 1]}, "cost": {"Q": [[1, 0], [0, 1]], "R": [[1]]}}
    m = model_from_dict(spec)
    out = synthesize(m, "corollary-3.1", grid=3, basis="affine", objective="pmax")
    names, Yc = C.decode_pd(out.result["Y"])
    _, Xc = C.decode_pd(out.result["X"])
    from lpvcert.params import make_basis, param_box
    bas = make_basis("affine", m.parameters, param_box(m))
    pts = np.asarray(out.settings["grid_points"])
    bv = bas(pts)
    alpha, v = out.result["alpha"], 0.002 * (1 - out.settings["bound_margin"])
    for k, rho in enumerate(pts):
        Y = np.einsum("i,irc->rc", bv[k], np.asarray(Yc))
        X = np.einsum("i,irc->rc", bv[k], np.asarray(Xc))
        A, B = m.AB(rho)
        g = ((A - np.eye(2)) @ Y + B @ X)[0]
        assert np.sqrt(alpha * g @ np.linalg.solve(Y, g)) <= v * (1 + 1e-6)
    # and the terminal set is not empty
    assert np.isfinite(alpha) and alpha > 0
