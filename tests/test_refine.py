"""lpvcert.pipeline.certify: adaptive grid refinement driven by the grid verification and
by the proof's open cells; per-round reports, budgets, the final synthesis grid."""
from __future__ import annotations

import os

import numpy as np
import pytest

from lpvcert.pipeline import _next_points, _separated, certify
from lpvcert.model import load_model, model_from_dict
from lpvcert.params import param_box
from lpvcert.verify import Verdict

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A11 = 1.05 - 0.05 rho^2: the vertices rho = +-1 are the easy plants, rho = 0 the hard one, so
# a certificate from the 2-point grid (vertices only) fails between them.
BUMP = {"name": "bump", "states": ["x1", "x2"], "inputs": ["u"], "parameters": ["rho1"],
        "matrices": {"A": [["1.05 - 0.05*rho1**2", "0.1"], ["0", "1"]], "B": [["0.005"], ["0.1"]]},
        "scheduling": {"rho1": "x1"}, "parameter_set": {"rho1": [-1, 1]},
        "input_bounds": {"u": [-1, 1]}, "cost": {"Q": [[1, 0], [0, 1]], "R": [[1]]}}

ROUND_KEYS = {"round", "points", "added", "status", "min_margin", "worst_condition", "where", "failed",
              "time_s", "objective"}


@pytest.fixture(scope="module")
def bump():
    return model_from_dict(BUMP)


@pytest.fixture(scope="module")
def bump_proven(bump):
    return certify(bump, "corollary-3.1", grid=2, basis="constant", proof=True)


def test_refinement_repairs_a_coarse_grid_and_is_proven(bump_proven):
    cert, outcome, rounds = bump_proven
    assert rounds[0]["status"] == "failed" and "decrease" in rounds[0]["failed"]
    assert rounds[0]["worst_condition"] == "decrease" and abs(rounds[0]["where"]["rho"][0]) < 0.5
    assert "proof" not in rounds[0]                      # no proof while the grid check fails
    assert rounds[-1]["status"] == "proven" and rounds[-1]["proof"]["status"] == "proven"
    for r in rounds:
        assert ROUND_KEYS <= set(r)
    assert [r["round"] for r in rounds] == list(range(len(rounds)))
    assert all(r["added"] > 0 for r in rounds[1:])
    v = cert["verification"]
    assert v["status"] == "proven" and v["proof"]["status"] == "proven"
    assert {"status", "cells", "closed", "open", "worst_bound", "time_s", "conditions"} <= set(v["proof"])
    binding = rounds[-1]["proof"]["binding"]
    assert v["proof"]["conditions"][binding]["worst_bound"] == v["proof"]["worst_bound"]
    t = rounds[-1]["timing"]
    assert t["synthesis_s"] > 0 and t["verify_s"] >= t["proof_s"] > 0 and t["round_s"] >= t["synthesis_s"]


def test_certificate_records_the_final_synthesis_grid(bump_proven):
    cert, outcome, rounds = bump_proven
    pts = np.asarray(cert["settings"]["grid_points"])
    assert len(pts) == rounds[-1]["points"] > 2
    assert {-1.0, 1.0} <= set(pts[:, 0].round(12))
    assert cert["settings"]["grid"] == 2                 # the verification density of the start grid
    assert len(cert["settings"]["refinement"]) == len(rounds)
    assert cert["settings"]["refinement"][-1]["proof"]["status"] == "proven"


def test_without_proof_the_status_is_sampled(bump):
    res = certify(bump, "corollary-3.1", grid=2, proof=False)
    cert, _, rounds = res
    assert res.status == "sampled" and res.verdict.verified is not None and not res.verdict.verified.proven
    assert cert["verification"]["status"] == "sampled" and "proof" not in cert["verification"]
    assert all("proof" not in r for r in rounds)


def test_no_refine_and_points_budget(bump):
    res = certify(bump, "corollary-3.1", grid=2, refine=False)
    cert, _, rounds = res
    assert len(rounds) == 1 and cert["verification"]["status"] == "failed" and res.verdict.verified is None
    cert, _, rounds = certify(bump, "corollary-3.1", grid=2, max_points=3)
    assert len(rounds) == 1 and cert["verification"]["status"] == "failed"


def test_example_3_2_proven_at_once():
    model = load_model(os.path.join(ROOT, "examples", "example_3_2.toml"))
    cert, _, rounds = certify(model, "corollary-3.1", grid=5, proof={"max_cells": 1000})
    assert len(rounds) == 1 and rounds[0]["proof"]["cells"] <= 10
    assert cert["verification"]["status"] == "proven"
    assert cert["settings"]["refinement"][0]["proof"]["status"] == "proven"


def test_open_proof_cells_become_points(bump):
    box = param_box(bump)
    proof = {"status": "sampled", "cells": 10, "failed": ["decrease"], "open_bins": [
        {"condition": "decrease", "rho": [0.3], "size": [0.01], "rel_size": 0.005, "span": [[0.28, 0.33]],
         "bound": -1e-6, "violated": True, "refinable": True},
        {"condition": "rate_consistency[rho1]", "rho": [-0.5], "size": [0.1], "rel_size": 0.05,
         "span": [[-0.5, -0.5]], "bound": -1.0, "violated": True, "refinable": False}]}
    verdict = Verdict("sampled", {"status": "sampled", "conditions": {}, "proof": proof}, [], None, None)
    pts, _, why = _next_points(verdict, box, np.array([1.0]))
    # only the worst point of each open bin (not its neighbourhood), refinable conditions only
    assert why == "" and np.allclose(pts[:, 0], [0.3])
    # a proof that found violated cells fails the verdict; refinement still follows the proof
    failed = Verdict("failed", {"status": "failed", "conditions": {}, "proof": proof},
                     ["proof: decrease violated"], None, None)
    pts, _, why = _next_points(failed, box, np.array([1.0]))
    assert why == "" and np.allclose(pts[:, 0], [0.3])
    proof["open_bins"] = proof["open_bins"][1:]
    pts, _, why = _next_points(verdict, box, np.array([1.0]))
    assert pts is None and "not grid effects" in why


def test_failed_grid_points_refine_around_the_worst(bump):
    box = param_box(bump)
    report = {"status": "failed", "failed": ["decrease"], "conditions": {
        "decrease": {"ok": False, "where": {"rho": [0.0], "rho_next": [0.0]}, "violations": []}}}
    pts, spacing, _ = _next_points(Verdict("failed", report, ["decrease"], None, None), box, np.array([2.0]))
    # the failing point itself (and its successor), no cell around it
    assert spacing[0] == 2.0 and np.allclose(np.unique(pts[:, 0]), [0.0])
    assert _next_points(Verdict("failed", report, ["rate_consistency"], None, None), box, np.array([2.0]))[0] is None


def test_new_points_keep_their_distance():
    old = np.array([[0.0, 0.0], [1.0, 1.0]])
    new = np.array([[0.001, 0.0], [0.5, 0.5], [0.502, 0.5], [0.5, 0.9]])
    out = _separated(new, old, np.array([1.0, 1.0]), sep=0.05)
    assert np.allclose(out, [[0.5, 0.5], [0.5, 0.9]])
    assert _separated(new[:1], old, np.array([1.0, 1.0]), sep=0.05).shape == (0, 2)


# The default synthesis margins (relative: decrease by the stage cost plus 4e-3 V, bounds shrunk
# by 0.1%) must leave the proof a clear margin: its worst bound (a proven lower bound of
# lambda_min of the unit-diagonal-scaled condition matrices) well above the rounding level.
# Measured on the bump: 1.2e-6..8.4e-7 for margins 1e-4..1e-2 against 5.4e-9 with the former
# absolute default 1e-7.
PROVEN_BOUND_FLOOR = 1e-7


def test_default_margin_gives_a_sturdy_proof(bump_proven):
    cert, outcome, rounds = bump_proven
    proof = cert["verification"]["proof"]
    assert proof["status"] == "proven" and proof["worst_bound"] >= PROVEN_BOUND_FLOOR
    # the relative decrease margin eps is what the grid verifier measures: at least 2 eps - eps^2
    eps = cert["settings"]["margin"]
    assert eps >= 1e-4
    assert cert["verification"]["conditions"]["decrease"]["min_margin"] >= (2 * eps - eps ** 2) * 0.99
    for name in ("input_bound", "state_bound"):
        assert cert["verification"]["conditions"][name]["min_margin"] >= 0.99 * cert["settings"]["bound_margin"]


def test_thin_margin_gives_a_thin_proof(bump):
    thin = certify(bump, "corollary-3.1", grid=2, basis="constant", margin=1e-7, bound_margin=1e-6)
    assert thin.cert["verification"]["proof"]["worst_bound"] < PROVEN_BOUND_FLOOR
