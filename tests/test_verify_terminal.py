"""lpvcert.verify.terminal_ss and lpvcert.verify.ingredients: hand-built certificates (LQR)
verify; tampering fails the right condition; synthesized Example 3.2 certificates verify."""
from __future__ import annotations

import copy
import importlib.util
import os
import subprocess
import sys

import numpy as np
import pytest
import scipy.linalg as sl
from hypothesis import given, settings, strategies as st

from lpvcert import certificate as C
from lpvcert.certificate import CertificateError
from lpvcert.model import load_model, model_from_dict
from lpvcert.methods import grid_report as verify_certificate
from lpvcert.verify.ingredients import load_ingredients, terminal_ingredients
from lpvcert.verify.terminal_ss import verification_grid, verify
from lpvcert.params import param_box

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE_3_2 = os.path.join(ROOT, "examples", "example_3_2.toml")


# ------------------------------------------------------------------ hand-built certificates
def lti_spec(a11="1", rate=None, scheduling="x1", pset=(-1, 1)):
    """A double integrator x+ = [[a11, 0.1], [0, 1]] x + [0.005; 0.1] u, one parameter rho1."""
    spec = {"name": "lti", "states": ["x1", "x2"], "inputs": ["u"], "parameters": ["rho1"],
            "matrices": {"A": [[a11, "0.1"], ["0", "1"]], "B": [["0.005"], ["0.1"]]},
            "scheduling": {"rho1": scheduling}, "parameter_set": {"rho1": list(pset)},
            "input_bounds": {"u": [-1, 1]}, "cost": {"Q": [[1, 0], [0, 1]], "R": [[1]]}}
    if rate is not None:
        spec["rate_set"] = {"rho1": list(rate)}
    return spec


def lqr(A, B, Q, R):
    P = sl.solve_discrete_are(A, B, Q, R)
    F = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return P, F


def lqr_result(model, gamma=1.1, shrink=0.9, method="corollary-3.1", Y1=None, basis=("1",)):
    """P = gamma P_LQR (decrease with slack (gamma - 1)(Q + F'RF)), F the LQR gain, alpha the
    largest level for the input and state bounds times ``shrink``."""
    A, B = model.AB(param_box(model).center)
    P, F = lqr(A, B, model.Q, model.R)
    Y = np.linalg.inv(gamma * P)
    umax = model.symmetric_input_bounds()
    xbar = model.scheduled_state_bounds()
    lev = [umax[i] ** 2 / (F[i] @ Y @ F[i]) for i in range(model.m) if np.isfinite(umax[i])]
    lev += [xbar[j] ** 2 / Y[j, j] for j in xbar]
    alpha = shrink * min(lev)
    Ys = [Y] if Y1 is None else [Y, Y1]
    Xs = [F @ Y] if Y1 is None else [F @ Y, F @ Y1]
    res = {"Y": C.encode_pd(list(basis), Ys), "X": C.encode_pd(list(basis), Xs),
           "u_max": umax.tolist(), "xbar": {"states": sorted(xbar), "values": [xbar[j] for j in sorted(xbar)]}}
    if method == "corollary-3.1":
        res["alpha"] = alpha
    else:
        res["Z"] = C.encode_pd(list(basis), [alpha * M for M in Ys])
    return res, {"P": gamma * P, "F": F, "alpha": alpha}


def make_cert(model, result, method="corollary-3.1", grid=5):
    return C.build(method, model, {"grid": grid, "margin": 0.0}, result, {}, {"name": "hand"})


@pytest.fixture(scope="module")
def lti():
    m = model_from_dict(lti_spec(rate=(-0.05, 0.05)))
    res, parts = lqr_result(m)
    return m, make_cert(m, res), parts


def test_lqr_certificate_verifies(lti):
    m, cert, _ = lti
    rep = verify(cert, m)
    assert rep["status"] == "verified", rep["failed"]
    assert rep["failed"] == []
    assert rep["min_margin"] > 0
    names = {"positivity", "decrease", "invariance", "input_bound", "state_bound", "containment",
             "rate_consistency", "closed_loop"}
    assert names <= set(rep["conditions"])
    for c in rep["conditions"].values():
        assert {"min_margin", "where", "ok", "points"} <= set(c)
    # P = 1.1 P_LQR: decrease covers the stage cost plus c V with c > 0
    assert 0 < rep["conditions"]["decrease"]["min_margin"] < 0.1
    assert rep["conditions"]["invariance"]["implied"] is True
    # constant ingredients: the rate check is reported, not applied
    rc = rep["conditions"]["rate_consistency"]
    assert rc["applicable"] is False and rc["ok"] is True and rc["samples"] > 0
    assert rc["max_abs_rate"][0] > 0
    assert rep["grid"] == [13] and rep["constant_ingredients"]
    assert rep["model_sha256_matches"]


def test_dispatch_and_json_clean(lti):
    m, cert, _ = lti
    rep = verify_certificate(cert, m)
    assert rep["status"] == "verified"
    C.dumps(rep)   # JSON-serializable


def test_theorem_3_2_hand_built_verifies(lti):
    m = lti[0]
    res, _ = lqr_result(m, method="theorem-3.2")
    rep = verify(make_cert(m, res, "theorem-3.2"), m)
    assert rep["status"] == "verified", rep["failed"]
    assert rep["conditions"]["invariance"]["implied"] is False
    assert "Z" in rep["conditions"]["positivity"]["parts"]


def test_alpha_times_100_fails_bounds(lti):
    m, cert, _ = lti
    bad = copy.deepcopy(cert)
    bad["result"]["alpha"] *= 100
    rep = verify(bad, m)
    assert rep["status"] == "failed"
    assert {"input_bound", "state_bound", "containment"} <= set(rep["failed"])
    assert "decrease" not in rep["failed"] and "positivity" not in rep["failed"]
    ib = rep["conditions"]["input_bound"]
    assert ib["violating_points"] == ib["points"] and 1 <= len(ib["violations"]) <= 20
    assert all(v["margin"] < 0 and "rho" in v for v in ib["violations"])
    assert "violations" not in rep["conditions"]["decrease"]
    assert rep["conditions"]["input_bound"]["min_margin"] == pytest.approx(1 - 10 * np.sqrt(0.9) * 1, rel=0.5)


def test_changed_model_fails_decrease(lti):
    m, cert, _ = lti
    spec = copy.deepcopy(cert["model"]["spec"])
    spec["matrices"]["A"][0][0] = "1.1"
    m2 = model_from_dict(spec)          # the model is recomputed, the recorded hash is not
    rep = verify(cert, m2)
    assert rep["status"] == "failed"
    assert "decrease" in rep["failed"]
    assert rep["model_sha256_matches"] is False


def test_changed_Y_coefficient_fails(lti):
    m, cert, _ = lti
    bad = copy.deepcopy(cert)
    bad["result"]["Y"]["coefficients"][0][0][0] *= 2.0           # X kept: F = X Y^-1 changes too
    rep = verify(bad, m)
    assert "decrease" in rep["failed"] and "positivity" not in rep["failed"]
    bad = copy.deepcopy(cert)
    for i, j in ((0, 1), (1, 0)):
        bad["result"]["Y"]["coefficients"][0][i][j] *= -1
    assert "decrease" in verify(bad, m)["failed"]
    bad = copy.deepcopy(cert)
    Y = np.array(bad["result"]["Y"]["coefficients"][0])
    bad["result"]["Y"]["coefficients"][0] = (-Y).tolist()          # not positive definite
    rep = verify(bad, m)
    assert "positivity" in rep["failed"] and "decrease" in rep["failed"]
    assert rep["conditions"]["positivity"]["min_margin"] < 0


def test_Z_not_invariant_fails(lti):
    m = lti[0]
    res, parts = lqr_result(m, method="theorem-3.2")
    # a thin ellipsoid along x1: inside the bounds, but the closed loop rotates out of it
    res["Z"] = C.encode_const(np.diag([1e-2, 1e-8]))
    rep = verify(make_cert(m, res, "theorem-3.2"), m)
    assert "invariance" in rep["failed"]
    assert "input_bound" not in rep["failed"] and "state_bound" not in rep["failed"]
    assert "closed_loop" in rep["failed"]


def test_F_override_takes_precedence(lti):
    m, cert, parts = lti
    good = copy.deepcopy(cert)
    good["result"]["X"] = C.encode_const(np.zeros((1, 2)))   # ignored
    good["result"]["F"] = C.encode_const(parts["F"])
    assert verify(good, m)["status"] == "verified"
    bad = copy.deepcopy(good)
    bad["result"]["F"] = C.encode_const(3 * parts["F"])
    assert "decrease" in verify(bad, m)["failed"]


def test_terminal_ingredients(lti):
    m, cert, parts = lti
    d = terminal_ingredients(cert, m, [0.3])
    assert d["P"].shape == (2, 2) and d["F"].shape == (1, 2)
    np.testing.assert_allclose(d["P"], parts["P"], rtol=1e-9)
    np.testing.assert_allclose(d["F"], parts["F"], rtol=1e-9)
    np.testing.assert_allclose(d["W"], parts["P"] / parts["alpha"], rtol=1e-9)
    np.testing.assert_allclose(d["Z"], parts["alpha"] * np.linalg.inv(parts["P"]), rtol=1e-9)
    assert d["alpha"] == pytest.approx(parts["alpha"])
    ing = load_ingredients(cert, m)
    s = ing(np.linspace(-1, 1, 7)[:, None])
    assert s["P"].shape == (7, 2, 2) and s["F"].shape == (7, 1, 2)
    assert ing.is_constant and ing.is_affine


def test_malformed_certificate_is_rejected(lti):
    m, cert, _ = lti
    bad = copy.deepcopy(cert)
    bad["result"]["X"] = C.encode_const(np.zeros((2, 2)))
    with pytest.raises(CertificateError):
        verify(bad, m)
    bad = copy.deepcopy(cert)
    bad["result"]["Y"]["coefficients"][0][0][1] += 1.0           # not symmetric
    with pytest.raises(CertificateError):
        verify(bad, m)
    bad = copy.deepcopy(cert)
    bad["result"]["Y"]["basis"] = ["theta"]                     # unknown parameter
    with pytest.raises(CertificateError):
        verify(bad, m)
    with pytest.raises(TypeError):
        verify(cert, m, gird=5)


def test_verification_grid_density(lti):
    m, cert, _ = lti
    box = param_box(m)
    assert verification_grid({"grid": 25}, box) == [73]
    assert verification_grid({"grid": 2}, box) == [9]
    assert verification_grid({"grid_points": [[-1], [0], [1]]}, box) == [9]
    assert verification_grid({"grid": 5}, box, grid=31) == [31]
    assert verify(cert, m, grid=31)["points"] == 31


# ------------------------------------------------------------------ parameter dependence, rates
def test_rate_consistency_fails_for_parameter_dependent_Y():
    """An affine Y(rho) (tiny rho-term: the grid LMIs hold) under a rate set that its own
    closed loop does not respect: not verified.  The constant Y verifies on the same model."""
    m = model_from_dict(lti_spec(rate=(-1e-3, 1e-3)))
    const, _ = lqr_result(m)
    rep = verify(make_cert(m, const), m)
    assert rep["status"] == "verified"
    assert rep["conditions"]["rate_consistency"]["applicable"] is False
    Y0 = np.array(const["Y"]["coefficients"][0])
    res, _ = lqr_result(m, Y1=1e-6 * Y0, basis=("1", "rho1"))
    rep = verify(make_cert(m, res), m)
    assert rep["constant_ingredients"] is False
    assert rep["conditions"]["decrease"]["ok"] and rep["conditions"]["positivity"]["ok"]
    rc = rep["conditions"]["rate_consistency"]
    assert rc["applicable"] is True and not rc["ok"]
    assert rep["failed"] == ["rate_consistency"]
    assert rc["worst_ratio"] > 1 and rc["where"]["parameter"] == "rho1"
    assert rep["pairs"] > rep["points"]      # rate pairs were used


def test_parameter_dependent_with_consistent_rates_verifies():
    m = model_from_dict(lti_spec(rate=(-1.0, 1.0)))
    const, _ = lqr_result(m)
    Y0 = np.array(const["Y"]["coefficients"][0])
    res, _ = lqr_result(m, Y1=1e-6 * Y0, basis=("1", "rho1"))
    rep = verify(make_cert(m, res), m)
    assert rep["status"] == "verified", rep["failed"]
    assert rep["conditions"]["rate_consistency"]["applicable"] is True
    assert rep["conditions"]["rate_consistency"]["worst_ratio"] < 1


def test_nonaffine_basis_uses_dense_rate_offsets():
    m = model_from_dict(lti_spec(rate=(-1.0, 1.0)))
    const, _ = lqr_result(m)
    Y0 = np.array(const["Y"]["coefficients"][0])
    res, _ = lqr_result(m, Y1=1e-6 * Y0, basis=("1", "cos(rho1)"))
    rep = verify(make_cert(m, res), m)
    assert rep["status"] == "verified", rep["failed"]
    assert "per axis" in rep["rate_offsets"] and rep["notes"]


def test_nonaffine_scheduling_containment():
    """rho1 = sin(x1) has no bound (3.8): the sampled containment carries condition 6."""
    m = model_from_dict(lti_spec(scheduling="sin(x1)", pset=(-0.5, 0.5)))
    assert m.scheduled_state_bounds() == {}
    res, _ = lqr_result(m)
    # the level from the input bound alone; shrink until sin(x1) stays in [-0.5, 0.5]
    good = copy.deepcopy(res)
    good["alpha"] = res["alpha"] * 0.2
    rep = verify(make_cert(m, good), m)
    assert rep["conditions"]["state_bound"]["points"] == 0
    assert rep["status"] == "verified", rep["failed"]
    bad = copy.deepcopy(res)
    bad["alpha"] = res["alpha"] * 0.99
    rep = verify(make_cert(m, bad), m)
    assert "containment" in rep["failed"] and "input_bound" not in rep["failed"]


def test_input_scheduled_parameter():
    """rho1 = u: condition 6 asks |F x| to stay in P on the terminal set (sampled, with the
    fixed point rho = varrho(x, F(rho) x))."""
    m = model_from_dict(lti_spec(scheduling="u", pset=(-0.5, 0.5)))
    res, _ = lqr_result(m)
    rep = verify(make_cert(m, res), m)
    assert rep["failed"] == ["containment"]
    assert rep["conditions"]["containment"]["min_margin"] < 0
    small = copy.deepcopy(res)
    small["alpha"] = res["alpha"] * 0.2
    assert verify(make_cert(m, small), m)["status"] == "verified"


def test_tolerance_and_strict(lti):
    m, cert, parts = lti
    Y = np.array(cert["result"]["Y"]["coefficients"][0])
    F = parts["F"]
    alpha_in = 1.0 / float(F[0] @ Y @ F[0])            # input bound active: margin 0
    for factor, ok in ((1 + 2e-12, True), (1 + 2e-6, False)):
        c = copy.deepcopy(cert)
        c["result"]["alpha"] = alpha_in * factor
        rep = verify(c, m, closed_loop=False)
        assert rep["conditions"]["input_bound"]["ok"] is ok
        assert abs(rep["conditions"]["input_bound"]["min_margin"]) < 1e-5
        assert verify(c, m, closed_loop=False, tol=1e-5)["conditions"]["input_bound"]["ok"]
    assert verify(cert, m, strict=True)["status"] == "verified"
    rep = verify(cert, m, strict=True, tol=1e-9)
    assert rep["conditions"]["decrease"]["rule"] == "margin > 0"
    assert rep["conditions"]["positivity"]["rule"].startswith("margin > 1e-09")


def test_model_without_parameters():
    spec = lti_spec()
    spec.update(parameters=[], scheduling={}, parameter_set={}, state_bounds={"x1": [-1, 1]})
    m = model_from_dict(spec)
    res, _ = lqr_result(m)
    cert = C.build("corollary-3.1", m, {"grid": None}, res, {}, {})
    rep = verify(cert, m)
    assert rep["status"] == "verified", rep["failed"]
    assert rep["points"] == 1


@settings(max_examples=15, deadline=None)
@given(st.floats(0.5, 1.2), st.floats(0.02, 0.3), st.floats(0.1, 10.0))
def test_lqr_certificates_verify_property(a11, b2, r):
    spec = lti_spec(a11=repr(a11))
    spec["matrices"]["B"] = [["0.005"], [repr(b2)]]
    spec["cost"]["R"] = [[r]]
    m = model_from_dict(spec)
    res, _ = lqr_result(m, gamma=1.05, shrink=0.95)
    cert = make_cert(m, res)
    rep = verify(cert, m, closed_loop=False)
    assert rep["status"] == "verified", rep["failed"]
    bad = copy.deepcopy(cert)
    bad["result"]["alpha"] *= 1.2
    assert set(verify(bad, m, closed_loop=False)["failed"]) & {"input_bound", "state_bound"}


def test_no_synthesis_or_cvxpy_import():
    code = ("import sys, lpvcert.verify.terminal_ss, lpvcert.verify.ingredients; "
            "bad = [k for k in sys.modules if k.startswith(('cvxpy', 'lpvcert.synthesis'))]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


# ------------------------------------------------------------------ synthesized Example 3.2
def _synthesis_available(name):
    return importlib.util.find_spec(f"lpvcert.synthesis.{name}") is not None


def _synthesize(method, **options):
    from lpvcert.methods import synthesize
    m = load_model(EXAMPLE_3_2)
    out = synthesize(m, method, **options)
    return m, C.build(method, m, out.settings, out.result, {}, out.solver)


@pytest.mark.skipif(not _synthesis_available("corollary_3_1"), reason="corollary-3.1 synthesis missing")
@pytest.mark.parametrize("basis", ["constant", "affine"])
def test_example_3_2_corollary_3_1_verifies(basis):
    m, cert = _synthesize("corollary-3.1", grid=5, basis=basis)
    rep = verify(cert, m)
    assert rep["status"] == "verified", (rep["failed"], {k: c["min_margin"] for k, c in rep["conditions"].items()})
    assert rep["grid"] == [13, 13]
    # tampering a synthesized certificate
    bad = copy.deepcopy(cert)
    bad["result"]["alpha"] *= 100
    assert {"input_bound", "state_bound"} & set(verify(bad, m)["failed"])


@pytest.mark.skipif(not _synthesis_available("theorem_3_2"), reason="theorem-3.2 synthesis missing")
@pytest.mark.parametrize("basis", ["constant", pytest.param("affine", marks=[pytest.mark.slow, pytest.mark.xfail(
    strict=False, reason="synthesis grid 5: F Z F' (cubic in rho) exceeds u_max^2 between the grid points, "
    "e.g. input margin -5e-4 at rho = (0.2, 0.167); the verifier is right to refuse it")])])
def test_example_3_2_theorem_3_2_verifies(basis):
    opts = {"max_passes": 2} if basis == "constant" else {}
    m, cert = _synthesize("theorem-3.2", grid=5, basis=basis, **opts)
    rep = verify(cert, m)
    assert rep["status"] == "verified", (rep["failed"], {k: c["min_margin"] for k, c in rep["conditions"].items()})
    bad = copy.deepcopy(cert)
    Z = np.array(bad["result"]["Z"]["coefficients"])
    bad["result"]["Z"]["coefficients"] = (100 * Z).tolist()
    assert {"input_bound", "state_bound"} & set(verify(bad, m)["failed"])


@pytest.mark.slow
@pytest.mark.skipif(not _synthesis_available("corollary_3_1"), reason="corollary-3.1 synthesis missing")
def test_example_3_2_dense_grid_verifies():
    m, cert = _synthesize("corollary-3.1", grid=25, basis="affine")
    rep = verify(cert, m)
    assert rep["status"] == "verified", rep["failed"]
    assert rep["grid"] == [73, 73] and rep["pairs"] > 40000
