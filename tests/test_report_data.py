"""Hand-made certificates and runs for the report tests (no synthesis needed).

LTI terminal ingredients of Example 3.2 at rho = 0: P from the discrete Riccati equation, F the
LQR gain, alpha the largest level that keeps |F x| <= u_max and |x_j| <= xbar_j.  The
verification report is written by hand in the docs/internals.md format; these are test data,
not certificates anyone should use.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.linalg as sla

from lpvcert import certificate as C
from lpvcert.model import load_model

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "example_3_2.toml"


def lqr_ingredients(model, scale=1.0):
    A, B = model.AB(np.zeros(model.n_rho))
    P = sla.solve_discrete_are(A, B, model.Q, model.R) * scale
    F = -np.linalg.solve(model.R + B.T @ P @ B, B.T @ P @ A)
    Y = np.linalg.inv(P)
    umax = model.symmetric_input_bounds()
    xbar = model.scheduled_state_bounds()
    alpha = min([umax[i] ** 2 / float(F[i] @ Y @ F[i]) for i in range(model.m)]
                + [xbar[j] ** 2 / Y[j, j] for j in xbar])
    return P, F, Y, alpha, umax, xbar


def verification(status="sampled", margin=1e-3):
    return {"status": status, "method": "grid", "grid": 15, "points": 225, "pairs": 225,
            "min_margin": margin,
            "conditions": {
                "decrease": {"min_margin": margin, "where": {"rho": [0.2, -0.2]}, "ok": margin > 0},
                "input bound": {"min_margin": 0.0, "where": {"rho": [0.0, 0.0], "input": "u"}, "ok": True},
                "state bound": {"min_margin": 0.02, "where": {"rho": [0.2, 0.2], "state": "x1"}, "ok": True},
                "rate consistency": {"min_margin": 1.0, "where": {}, "ok": True,
                                     "note": "constant ingredients: no rate assumption"}},
            "failed": [] if status != "failed" else ["decrease"]}


def lti_certificate(method="corollary-3.1", status="sampled", model=None):
    model = model or load_model(EXAMPLE)
    P, F, Y, alpha, umax, xbar = lqr_ingredients(model)
    result = {"Y": C.encode_const(Y), "X": C.encode_const(F @ Y), "u_max": umax.tolist(),
              "xbar": {"states": sorted(xbar), "values": [xbar[j] for j in sorted(xbar)]},
              "rate_pairs": False, "sigma_max_P": float(np.linalg.eigvalsh(P).max()),
              "cond_P": float(np.linalg.cond(P))}
    if method == "theorem-3.2":
        result["Z"] = C.encode_const(alpha * Y)
    else:
        result["alpha"] = alpha
    settings = {"grid": 5, "basis": "constant", "objective": {"kind": "test"}, "margin": 1e-7,
                "solver": "none (hand-made test data)", "grid_points": []}
    solver = {"name": "scipy.linalg.solve_discrete_are", "status": "optimal", "time_s": 0.0}
    return C.build(method, model, settings, result, verification(status), solver), model, alpha


def affine_certificate():
    """A parameter-dependent (affine in rho1) Y, to exercise the family of sets."""
    model = load_model(EXAMPLE)
    P, F, Y, alpha, umax, xbar = lqr_ingredients(model)
    cert, _, _ = lti_certificate(model=model)
    cert["result"]["Y"] = C.encode_pd(["1", "5*rho1"], [Y, 0.2 * Y])
    cert["result"]["X"] = C.encode_pd(["1", "5*rho1"], [F @ Y, 0.2 * F @ Y])
    cert["result"]["rate_pairs"] = True
    cert["settings"]["basis"] = "affine"
    return cert, model, alpha


def run_file(model, cert, steps=40, x0=(0.08, 0.05)):
    """A closed-loop run with the LQR law, saturated, in the run JSON format."""
    ing_Y = np.array(cert["result"]["Y"]["coefficients"][0])
    F = np.array(cert["result"]["X"]["coefficients"][0]) @ np.linalg.inv(ing_Y)
    umax = model.symmetric_input_bounds()
    x = [np.asarray(x0, float)]
    u, cost = [], []
    P = np.linalg.inv(ing_Y)
    N = 10
    preds = []
    for k in range(steps):
        uk = np.clip(F @ x[-1], -umax, umax)
        xp = [x[-1]]
        for _ in range(N):
            xp.append(model.plant_step(xp[-1], np.clip(F @ xp[-1], -umax, umax)))
        preds.append(np.array(xp).tolist())
        u.append(uk)
        cost.append(float(x[-1] @ P @ x[-1]))
        x.append(model.plant_step(x[-1], uk))
    return {"schema": C.RUN_SCHEMA, "certificate": None,
            "model": {"name": model.name, "sha256": model.sha256}, "Ts": 1.0, "horizon": N,
            "iterations": 1, "t": list(range(steps)), "x": np.array(x).tolist(),
            "u": np.array(u).tolist(), "step_time_s": [1e-4] * steps, "step_cpu_s": [1e-4] * steps,
            "monitors": {"cost": cost, "cost_decrease_ok": [True] * steps,
                         "terminal_ok": [True] * steps},
            "predictions": {"x": preds[:1]},
            "flags": [""] * steps}


ROBOT = ROOT / "examples" / "robot_io.toml"


def io_certificate(method="theorem-5.1"):
    """LQR terminal ingredients of the robot's latent state (5.14) at rho = 0 (test data)."""
    from lpvcert.report.margins import io_bounds, io_stage_weight
    model = load_model(ROBOT)
    A, B = model.AB(np.zeros(model.n_rho))
    W = io_stage_weight(model) + 1e-6 * np.eye(model.n)
    P = sla.solve_discrete_are(A, B, W, model.R)
    F = -np.linalg.solve(model.R + B.T @ P @ B, B.T @ P @ A)
    Y = np.linalg.inv(P)
    umax = np.minimum(np.abs(model.input_bounds[:, 0]), np.abs(model.input_bounds[:, 1]))
    bounds = io_bounds(model)
    alpha = min([umax[i] ** 2 / float(F[i] @ Y @ F[i]) for i in range(model.m)]
                + [b ** 2 / Y[j, j] for j, b in bounds.items()])
    result = {"Y": C.encode_const(Y), "X": C.encode_const(F @ Y), "alpha": alpha, "u_max": umax.tolist(),
              "latent_states": model.states}
    if method == "theorem-5.1-tracking":
        result["references"] = [[0.5, 0.2], [-0.3, 0.4]]
    settings = {"grid": 5, "basis": "constant", "solver": "none (hand-made test data)"}
    solver = {"name": "scipy.linalg.solve_discrete_are", "status": "optimal"}
    return C.build(method, model, settings, result, verification(), solver), model, alpha


def dissipation_certificate():
    """A Theorem 7.1-shaped certificate (P from a Lyapunov equation; test data)."""
    model = load_model(ROOT / "examples" / "example_7_4.toml")
    A, _ = model.AB(np.zeros(model.n_rho))
    P = sla.solve_discrete_lyapunov(A.T, np.eye(model.n))
    P = P / np.linalg.eigvalsh(P).max()
    xbar = model.scheduled_state_bounds()
    Pi = np.linalg.inv(P)
    level = min(xbar[j] ** 2 / Pi[j, j] for j in xbar)
    scan = [{"N": N, "feasible": N >= 4, "t": (1e-5 if N >= 4 else -10.0 ** -(N + 2)), "margin": None}
            for N in range(1, 5)]
    result = {"horizon": 4, "P": P.tolist(), "tau": 0.25, "region": {"level": level}, "scan": scan,
              "multiplier": {"structure": "D/G scalings", "blocks": []},
              "requires": "b >= 0 (U = 0 feasible)"}
    ver = {"status": "sampled", "method": "lmi-7.16 + sampled-dissipation", "points": 1000, "min_margin": 1e-4,
           "conditions": {"lmi_7_16": {"min_margin": 1e-4, "where": None, "ok": True}}, "failed": []}
    cert = C.build("theorem-7.1", model, {"horizon": 4}, result, ver, {"name": "CLARABEL", "status": "optimal"})
    return cert, model, P, level


# ---------------------------------------------------------------- console (issue 15)
def test_progress_eta_and_people_numbers(capsys):
    from lpvcert.cli._common import Progress
    p = Progress()
    line = p("repetitions {'rho1': 2, 'rho2': 1}, margin None, t 0.000123456789  [1/4]")
    assert "{" not in line and "None" not in line and "0.0001235" in line
    assert "(1 of 4)" in line and "25 %" in line and "ETA" in line
    assert "100 %" in p("last", fraction=1.0) and "ETA" not in p("plain line")
    assert capsys.readouterr().err.count("\n") == 3
    assert "50 %" in Progress(quiet=True)("x", fraction=0.5)


def test_not_green_is_explained_in_one_line():
    from lpvcert.cli.simulate import monitors_line
    run = {"summary": {"steps": 20, "green": False, "fallbacks": 3, "rho_outside_P": 3, "outside_region": 4,
                       "not_covered": 3, "inputs_within_bounds": True},
           "monitors": {"in_region": [False, False, True]}}
    line = monitors_line(run)
    assert line.startswith("monitors: NOT green: fallbacks 3 of 20 steps") and "\n" not in line
    assert "likely cause: x0 outside the certified region" in line
    run = {"summary": {"steps": 50, "green": False, "cost_decrease_violations": 7, "cost_decrease_unexplained": 0,
                       "max_mismatch": 0.0037, "fallbacks": 0}}
    line = monitors_line(run)
    assert "cost-decrease violations 7 of 50 steps" in line and "plant/model mismatch" in line and "0.0037" in line
    assert monitors_line({"summary": {"green": True, "fallbacks": 0}}).startswith("monitors: green")
