"""Theorem 3.2 assembled natively (lpvcert.synthesis._conic): the same LMI problems as the
cvxpy path, proven certificates, the conditioning diagnosis on a badly scaled model and the
infeasibility diagnosis."""
from __future__ import annotations

import copy
import pathlib
import tomllib

import numpy as np
import pytest

from conftest import lti_spec
from lpvcert.methods import synthesize
from lpvcert.model import load_model, model_from_dict
from lpvcert.params import grid as make_grid, make_basis, param_box
from lpvcert.pipeline import certify
from lpvcert.synthesis import SynthesisError, theorem_3_2 as T
from lpvcert.synthesis._conic import diagnose_conic, model_conditioning
from lpvcert.synthesis.corollary_3_1 import synthesize as corollary


def _route_data(model, grid=5, basis="constant"):
    """The route's shared data and F = X Y^-1 of step 1 (3.12) at the grid points (scaled)."""
    box = param_box(model)
    pts = make_grid(box, grid)
    bas = make_basis(basis, model.parameters, box)
    feas = corollary(model, points=pts, basis=basis, objective="max-t", margin=1e-7)
    ctx = T.context(model, pts, bas)
    Ti, Tu = np.diag(1 / ctx["tx"]), np.diag(1 / ctx["tu"])
    Ys = [Ti @ Y @ Ti for Y in np.array(feas.result["Y"]["coefficients"])]
    Xs = [Tu @ X @ Ti for X in np.array(feas.result["X"]["coefficients"])]
    Yp, Xp = T._at(ctx["bv"], np.array(Ys)), T._at(ctx["bv"], np.array(Xs))
    return ctx, Ys, Xs, T._T(np.linalg.solve(Yp, T._T(Xp)))


ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ex32():
    return load_model(ROOT / "examples" / "example_3_2.toml")


def test_native_and_cvxpy_give_the_same_optima(ex32):
    """Every LMI problem of the route, both ways, on Example 3.2 (grid 5, constant basis): the
    terminal region (3.13) (max min log det Z), the gain step and the Lyapunov step."""
    ctx, Ys, Xs, F = _route_data(ex32)
    # in the coordinates synthesize uses (Z = S Z' S', S from the 3x3 grid: Z' near I)
    S = T._coarse_scaling(ex32, ctx, Ys, Xs, 1e-7, 1e-6)
    prob, unpack = T._region_native(ctx, F, 1e-7, S)
    z, info = prob.solve(fallback=False)
    assert info["status"] == "optimal" and info["size"]["exp_cones"] == 25 * 2
    Z_nat = unpack(prob.values(z))
    Z_cvx, cinfo = T._region_cvxpy(ctx, F, 1e-7)
    assert cinfo["status"] == "optimal"
    s_nat = T._region_objective(ctx, Z_nat)
    s_cvx = T._region_objective(ctx, Z_cvx)
    # Z is small here (eigenvalues ~1e-4 in lpvcert's scaled coordinates), so the solvers'
    # absolute feasibility tolerance 1e-8 is ~1e-4 relative... for cvxpy's point: its LMIs hold
    # to -2.5e-10, i.e. log det to ~n * 2.5e-10 / 1e-4 = 5e-6
    assert s_nat == pytest.approx(s_cvx, abs=2e-5)
    assert s_nat == pytest.approx(float(prob.values(z)["s"]), abs=1e-7)
    # the gain step (min eta) with Y from the Lyapunov step, both ways
    Y_nat, yinfo, _ = T._step({**ctx, "native": True}, T._lyapunov_native, T._lyapunov_cvxpy, F, 1e-7)
    Y_cvx, _ = T._lyapunov_cvxpy(ctx, F, 1e-7)
    assert yinfo["backend"] == "native"

    def gamma(Yc):          # the Lyapunov step's objective: the common margin of (3.12b) and Y >= gamma I
        Y = T._at(ctx["bv"], np.array(Yc))
        M = T._decrease(ctx, Y[ctx["idx"]], T._at(ctx["bn"], np.array(Yc)), F[ctx["idx"]] @ Y[ctx["idx"]])
        return min(np.linalg.eigvalsh(Y)[:, 0].min(), np.linalg.eigvalsh(M)[:, 0].min() - 1e-7)
    assert gamma(Y_nat) == pytest.approx(gamma(Y_cvx), abs=1e-6)
    (F_n, eta_n), ginfo, _ = T._step({**ctx, "native": True}, T._gain_native, T._gain_cvxpy, Y_nat, Z_nat, 1e-7)
    (F_c, eta_c), _ = T._gain_cvxpy(ctx, Y_nat, Z_nat, 1e-7)
    assert ginfo["backend"] == "native" and 0 < eta_n < 1
    assert eta_n == pytest.approx(eta_c, rel=1e-6)


def test_native_region_scaling_is_an_exact_change_of_variables(ex32):
    """Two different coordinates x = S x' give the same optimum and the same Z (Z = S Z' S')."""
    ctx, Ys, Xs, F = _route_data(ex32)
    S1 = T._coarse_scaling(ex32, ctx, Ys, Xs, 1e-7, 1e-6)
    S2 = S1 @ np.array([[3.0, 1.0], [0.0, 0.5]])
    out = []
    for S in (S1, S2):
        prob, unpack = T._region_native(ctx, F, 1e-7, S)
        z, info = prob.solve(fallback=False)
        assert info["status"] == "optimal" and info["attempts"][0]["residual"] < 1e-8
        out.append((float(prob.values(z)["s"]), unpack(prob.values(z))[0]))
    assert out[0][0] == pytest.approx(out[1][0], abs=1e-6)
    assert np.allclose(out[0][1], out[1][1], rtol=1e-4, atol=1e-9)


def test_native_synthesis_matches_the_cvxpy_path_and_is_proven(ex32, monkeypatch):
    run = certify(ex32, "theorem-3.2", grid=5, basis="constant")
    assert run.status == "proven"
    nat = run.outcome
    assert nat.solver["backend"] == "native"
    assert all(s.get("backend") == "native" for s in nat.solver["steps"][1:])
    monkeypatch.setattr(T, "NATIVE", False)
    cvx = synthesize(ex32, "theorem-3.2", grid=5, basis="constant")
    assert "backend" not in cvx.solver
    # step 1 is the same solve both ways, so the sequential region is the same optimum
    assert nat.result["volume_sequential"] == pytest.approx(cvx.result["volume_sequential"], rel=1e-5)
    # the refinement alternates several solves: agreement to the solvers' accumulated accuracy
    assert nat.result["volume_min"] == pytest.approx(cvx.result["volume_min"], rel=1e-4)
    assert nat.result["volume_min"] > 5 * nat.result["volume_sequential"]


def _scaled_example_3_2(k=1e4):
    """Example 3.2 with x1 measured in units k times smaller (x1_new = k x1): A -> S A S^-1,
    B -> S B, Q -> S^-1 Q S^-1, rho1 = x1_new / k, S = diag(k, 1)."""
    spec = tomllib.loads((ROOT / "examples" / "example_3_2.toml").read_text())
    s = copy.deepcopy(spec)
    s.pop("nonlinear")
    s["matrices"] = {"A": [["a11", f"{k:g}*a12"], [f"{1 / k:g}", "0"]], "B": [[f"{0.1 * k:g}"], ["0"]],
                     "C": [[f"{-2 / 3 / k!r}", "1"]]}
    s["scheduling"] = {"rho1": f"{1 / k:g}*x1", "rho2": "x2"}
    Si = np.diag([1 / k, 1.0])
    s["cost"]["Q"] = (Si @ np.array(spec["cost"]["Q"]) @ Si).tolist()
    return model_from_dict(s)


def test_badly_scaled_model_is_named_and_still_certified(ex32, monkeypatch):
    m = _scaled_example_3_2()
    assert m.scheduled_state_bounds() == {0: pytest.approx(2000.0), 1: pytest.approx(0.2)}
    ratio, big, small = model_conditioning(m)["state_imbalance"]
    assert (big, small) == ("x1", "x2") and 3e3 < ratio < 3e4              # balancing sees the 1e4
    assert model_conditioning(ex32)["state_imbalance"][0] < 10
    # a solver that fails on it: the line printed before the next solver names the scaling
    from lpvcert.synthesis import _conic
    said = []
    real = _conic._solve_clarabel
    calls = {"n": 0}

    def fail_once(c, A, b, data, *rest):
        # the first terminal region problem on the 5x5 grid (25 points x 2 log det cones)
        if data["n_exp"] == 50 and not calls["n"]:
            calls["n"] += 1
            return None, "solver error: insufficient progress", 12
        return real(c, A, b, data, *rest)
    monkeypatch.setattr(_conic, "_solve_clarabel", fail_once)
    out = synthesize(m, "theorem-3.2", grid=5, basis="constant", progress=said.append)
    line = [s for s in said if s.startswith("  numerical trouble (solver error: insufficient progress)")]
    assert len(line) == 1, said
    assert "state scaling: x1 is ~" in line[0] and "likely cause: the states' units (x1 vs x2" in line[0]
    assert "try: rescale x1" in line[0]
    assert any("trying Clarabel on the equilibrated data" in s for s in said)
    # and it is certified all the same: proven by lpvcert.verify
    monkeypatch.setattr(_conic, "_solve_clarabel", real)
    run = certify(m, "theorem-3.2", grid=5, basis="constant")
    assert run.status == "proven"
    assert run.outcome.solver["backend"] == "native"
    assert out.result["volume_min"] == pytest.approx(run.outcome.result["volume_min"], rel=1e-3)


def test_native_region_infeasibility_names_constraints_and_points(ex32):
    ctx, Ys, Xs, F = _route_data(ex32, grid=3)
    ctx["xbar"] = {0: 1e-4, 1: 1e-4}       # a region this thin cannot hold margin 1e-2 of (3.13b)
    prob, _ = T._region_native(ctx, F, 1e-2)
    z, info = prob.solve(fallback=False)
    assert z is None and "infeasible" in info["status"]
    text = diagnose_conic(prob)
    assert "invariance (3.13b)" in text and "points need slack" in text
    assert any(f"'rho': {p.tolist()}" in text for p in ctx["pts"])          # grid points named


def test_unstabilizable_plant_is_named_before_step_1():
    # an unstable mode that the input cannot reach: (3.12b) cannot hold (max t would return a Y
    # singular to the solver's tolerance, so the PBH test speaks first)
    spec = lti_spec(matrices={"A": [["1.2", "0"], ["0", "0.5"]], "B": [["0"], ["1"]]})
    with pytest.raises(SynthesisError) as err:
        synthesize(model_from_dict(spec), "theorem-3.2", grid=2, basis="constant")
    assert "not stabilizable" in str(err.value) and "decrease (3.12b)" in err.value.diagnosis
