"""Theorem 7.1 (MPC without terminal constraints): the sector condition of the QP in the fixed
sign convention, the minimal certified horizon of Example 3.2 with the Section 7.4 settings, the
LFT-independent verification, and the closed loop it certifies."""
import copy

import numpy as np
import pytest

from lpvcert import certificate as C
from lpvcert.model import load_model
from lpvcert.methods import synthesize
from lpvcert.synthesis import SynthesisError
from lpvcert.synthesis import theorem_7_1 as T
from lpvcert.methods import grid_report as verify_certificate
from lpvcert.synthesis import _pdqc as dv     # the synthesis's own construction (the verifier has its own)

daqp = pytest.importorskip("daqp")

EX = "examples/example_7_4.toml"
FAST = {"samples": 400, "max_vertices": 2 ** 14}


@pytest.fixture(scope="module")
def model():
    return load_model(EX)


@pytest.fixture(scope="module")
def outcome(model):
    # scan 6..8: N = 6 must come out infeasible and N = 7 certified
    return synthesize(model, "theorem-7.1", min_horizon=8, start_horizon=6, report_alternative=False)


@pytest.fixture(scope="module")
def cert(model, outcome):
    c = C.build("theorem-7.1", model, outcome.settings, outcome.result, {"status": "pending"}, outcome.solver)
    c["verification"] = verify_certificate(c, model, **FAST)
    return c


def _qp(H, g, ubar):
    """argmin 1/2 U'HU + g'U s.t. |U| <= ubar (b >= 0), by DAQP."""
    nv = len(g)
    lo, hi = -np.full(nv, ubar), np.full(nv, ubar)
    U, _, flag, _ = daqp.solve(np.ascontiguousarray(H), np.ascontiguousarray(g), np.zeros((0, nv)), hi, lo,
                               np.zeros(nv, dtype=np.int32))
    assert flag == 1
    return np.asarray(U)


def test_sector_condition_and_pdqc_in_the_fixed_convention(model):
    rng = np.random.default_rng(0)
    N = 5
    Qh, Rh = dv.weights(model.Q, model.R, model.Q, N)
    lo, hi = model.parameter_set[:, 0], model.parameter_set[:, 1]
    for _ in range(60):
        lifted = rng.uniform(np.tile(lo, N), np.tile(hi, N))[None]
        A, B, Ap, Bp = dv.step_matrices(model, lifted, N, "shared")
        Phi, Gam = dv.prediction_matrices(A, B)
        Phi, Gam = Phi[0], Gam[0]
        x = rng.uniform(-1, 1, 2)
        H = 2 * (Rh + Gam.T @ Qh @ Gam)                        # (3.7)
        g = 2 * Gam.T @ Qh @ Phi @ x
        w = _qp(H, g, rng.choice([1e-3, 0.1, 10.0]))
        assert w @ (H @ w + g) <= 1e-9 * max(1.0, abs(w @ g))    # (7.4): U'(HU + g) = -b'lam <= 0
        v = -2 * Gam.T @ Qh @ Phi @ x                            # v = -g = K_x x
        for fact in ("thesis", "trajectory"):
            S = dv.augmented_plant(A, B, Ap, Bp, Qh, fact)[0]
            z = S[model.n:] @ np.concatenate([x, w])
            assert z @ dv.pdqc_multiplier(Qh, Rh, fact) @ z >= -1e-9 * max(1.0, abs(v @ w))
        zt = np.concatenate([v, Gam @ w, w])                     # Psi(P) [v; w] of (7.12)
        assert np.isclose(zt @ dv.pdqc_multiplier(Qh, Rh) @ zt, 2 * v @ w - 2 * w @ H @ w)


def test_minimal_certified_horizon_is_7_and_6_is_infeasible(outcome):
    res = outcome.result
    assert res["horizon"] == 7
    scan = {r["N"]: r for r in res["scan"]}
    assert not scan[6]["feasible"] and scan[6]["t_upper"] < 0     # barrier bound: sup t < 0 at N = 6
    assert scan[7]["feasible"] and scan[7]["margin"] > 1e-5
    P = np.asarray(res["P"])
    assert np.linalg.eigvalsh(P).min() > 0.05 and np.isclose(np.linalg.eigvalsh(P).max(), 1.0)
    assert res["tau"] > 0
    assert res["lmi_size"] == 2 + 7 + 36                          # x, w = U (N m), e (Theta rows)
    assert res["lft"]["reproduction_error"]["3x_box"] < 1e-12


def test_certificate_verifies_independently_of_the_lft(cert):
    rep = cert["verification"]
    assert rep["status"] == "verified", rep["failed"]
    cond = rep["conditions"]
    assert cond["lft_reproduction"]["max_rel_error"]["3x_box"] < 1e-10
    assert cond["dissipation_sampled"]["all_vertices"] and cond["dissipation_sampled"]["vertices"] == 2 ** 14
    # the sampled inequality cannot be more conservative than the LFT-based LMI that implies it
    assert cond["dissipation_sampled"]["min_margin"] >= cond["lmi_7_16"]["min_margin"] - 1e-12 > 0


def test_verification_fails_on_tampered_certificates(model, cert):
    bad = copy.deepcopy(cert)
    bad["result"]["P"] = (np.asarray(cert["result"]["P"]) @ np.diag([1.0, 4.0])).tolist()
    bad["result"]["P"] = (0.5 * (np.asarray(bad["result"]["P"]) + np.asarray(bad["result"]["P"]).T)).tolist()
    rep = verify_certificate(bad, model, **FAST)
    assert rep["status"] == "failed" and "lmi_7_16" in rep["failed"]
    bad = copy.deepcopy(cert)
    M = np.asarray(bad["result"]["lft"]["M"])
    M[0, 0] += 1e-3
    bad["result"]["lft"]["M"] = M.tolist()
    rep = verify_certificate(bad, model, **FAST)
    assert "lft_reproduction" in rep["failed"]
    bad = copy.deepcopy(cert)
    bad["result"]["tau"] = 0.0
    assert "dissipation_sampled" in verify_certificate(bad, model, **FAST)["failed"]


def test_barrier_and_clarabel_agree(model):
    F, Mz = T.build(model, 7, "shared", "trajectory")
    a = T.solve_lmi(F, model.n, 7, Mz, solver="BARRIER")
    b = T.solve_lmi(F, model.n, 7, Mz, solver="CLARABEL")
    assert abs(a["t"] - b["t"]) < 1e-3 * abs(b["t"]) and a["t"] <= a["upper_bound"]


def test_infeasible_horizon_raises_with_the_scan(model):
    with pytest.raises(SynthesisError) as err:
        synthesize(model, "theorem-7.1", horizon=3, report_alternative=False)
    assert err.value.diagnosis["scan"][0]["N"] == 3


def _closed_loop(model, P, N, x0, ubar, steps=40, iterations=15):
    """qLMPC without terminal constraints (converged scheduling, the horizon's parameters kept in
    the box, the first one = varrho(x_k)); returns V = x'Px along the run."""
    Qh, Rh = dv.weights(model.Q, model.R, model.Q, N)
    lo, hi = model.parameter_set[:, 0], model.parameter_set[:, 1]
    x = np.asarray(x0, float)
    V = [x @ P @ x]
    X = np.tile(x, (N, 1))
    for _ in range(steps):
        for _ in range(iterations):
            rho = np.clip(model.schedule(np.vstack([x, X[:-1]])), lo, hi)
            A, B = model.AB(rho)
            Phi, Gam = dv.prediction_matrices(A[None], B[None])
            H = 2 * (Rh + Gam[0].T @ Qh @ Gam[0])
            g = 2 * Gam[0].T @ Qh @ Phi[0] @ x
            U = _qp(H, g, ubar)
            Xn = (Phi[0] @ x + Gam[0] @ U).reshape(N, -1)
            done = np.abs(Xn - X).max() < 1e-12
            X = Xn
            if done:
                break
        x = model.plant_step(x, U[:1])
        V.append(x @ P @ x)
        X = np.vstack([X[1:], X[-1:]])
    return np.array(V)


@pytest.mark.parametrize("ubar", [0.01, 0.1, 10.0])
def test_V_decreases_along_the_certified_closed_loop(model, outcome, ubar):
    P = np.asarray(outcome.result["P"])
    c = outcome.result["region"]["level"]
    for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        d = np.array([np.cos(ang), np.sin(ang)])
        x0 = d * np.sqrt(c / (d @ P @ d))                         # on the boundary of {x'Px <= c}
        V = _closed_loop(model, P, 7, x0, ubar)
        live = V[:-1] > 1e-20
        assert np.all(V[1:][live] < V[:-1][live])                 # strict decrease, so it stays inside


@pytest.mark.slow
def test_independent_plant_parameter_needs_one_more_step(model):
    step = None
    r7 = T.solve_horizon(model, 7, "independent", step=step)
    r8 = T.solve_horizon(model, 8, "independent", step=step)
    assert not r7["feasible"] and r7["t_upper"] < 0
    assert r8["feasible"]


@pytest.mark.slow
def test_N6_fails_even_the_vertex_condition_that_any_multiplier_implies(model):
    # so N_min = 7 is not an artefact of the D/G scalings or of the LFT realization
    r6 = T.vertex_bound(model, 6)
    assert r6["vertices"] == 2 ** 12 and r6["t"] < -1e-5
    assert T.vertex_bound(model, 4)["t"] < -1e-4
