"""Closed-loop campaigns (lpvcert.campaign): the product of runs, the outcomes of the Figure 7.5
study on a few runs, resumable results, the same outcomes on every executor (in this process,
Dask's LocalCluster, a process pool), the proof's cells on Dask, the CLI and the report."""
from __future__ import annotations

import json
import os
import pathlib

import numpy as np
import pytest

from lpvcert import campaign as C

ROOT = pathlib.Path(__file__).resolve().parents[1]
CERT71 = str(ROOT / "certificates" / "example_7_4.theorem-7.1.json")
CERT32 = str(ROOT / "certificates" / "example_3_2.corollary-3.1.json")
MODEL74 = str(ROOT / "examples" / "example_7_4.toml")
FIG75 = dict(iterations=[10], steps=150, tol=1e-10)      # the settings of examples/scripts/fig_7_5.py


@pytest.fixture(scope="module")
def src71():
    return C.Source(CERT71)


@pytest.fixture(scope="module")
def study(src71):
    """Four runs of the Figure 7.5 study: the box vertex (0.05, 0.1) and the region point on the
    x1 axis, at N = 3 and the certified N = 7, |u| <= 0.1 (the certified bound) and |u| <= 1."""
    plan = C.Plan(src71, ["box vertex=0.05,0.1", "ellipse=region:4"], [3, 7], saturations=["0.1", "1"],
                  uncertified=True, **FIG75)
    plan.runs = [r for r in plan.runs if r["group"] == "box vertex" or r["index"] == 0]
    ex = C.InProcess()
    rows = [C.run_one(plan.context, r)[0] for r in plan.runs]
    return plan, rows, ex


def _get(rows, group, N, sat):
    (r,) = [r for r in rows if r["group"] == group and r["horizon"] == N and r["saturation"] == sat]
    return r


# ---------------------------------------------------------------------------- the product
def test_initial_states_on_the_boundaries(src71):
    g = dict(C.initial_states(["box", "e=region:8", "b2=box*2", "g=grid:3"], src71))
    box = np.array(g["box"])
    assert box.shape == (8, 2)
    # vertices and edge midpoints of |x1| <= 0.05, |x2| <= 0.1 (the scheduling box of Example 3.2)
    want = {(a, b) for a in (-0.05, 0.0, 0.05) for b in (-0.1, 0.0, 0.1)} - {(0.0, 0.0)}
    assert {tuple(p) for p in box.tolist()} == want
    assert np.array_equal(np.array(g["b2"]), 2 * box)
    assert len(g["g"]) == 9
    reg = src71.region()
    P, c = np.array(reg["P"]), reg["level"]
    e = np.array(g["e"])
    assert e.shape == (8, 2)
    np.testing.assert_allclose(np.einsum("ki,ij,kj->k", e, P, e), c, rtol=1e-12)
    np.testing.assert_allclose(np.arctan2(e[:, 1], e[:, 0]) % (2 * np.pi), np.arange(8) * np.pi / 4, atol=1e-12)


def test_specs_and_hashes(src71, tmp_path):
    assert C.parse_range("1-3,7") == [1, 2, 3, 7]
    assert C.parse_saturation("1") == "1.0" and C.parse_saturation("x0.5") == "x0.5"
    assert C.parse_disturbance("impulse:0.01,0@3", 2) == "impulse:0.01,0.0@3"
    for bad in ("0", "a-b", "5-2"):
        with pytest.raises(C.CampaignError):
            C.parse_range(bad)
    with pytest.raises(C.CampaignError):
        C.parse_saturation("-1")
    with pytest.raises(C.CampaignError):
        C.parse_disturbance("noise:x", 2)
    with pytest.raises(C.CampaignError):
        C.initial_states(["0.1,0.2,0.3"], src71)
    f = tmp_path / "x0.txt"
    f.write_text("# x1 x2\n0.01, 0.02\n-0.03 0.04\n")
    (_, pts), = C.initial_states([f"file:{f}"], src71)
    assert np.array_equal(np.array(pts), [[0.01, 0.02], [-0.03, 0.04]])
    a = C.Plan(src71, ["0.01,0.02"], [7, 8], saturations=["model", "1"], steps=10)
    b = C.Plan(src71, ["0.01,0.02"], [7], steps=10)
    assert len(a.runs) == 4 and len({r["run_id"] for r in a.runs}) == 4
    assert b.runs[0]["run_id"] == a.runs[0]["run_id"]            # the same run, the same key
    assert C.Plan(src71, ["0.01,0.02"], [7], steps=11).runs[0]["run_id"] != b.runs[0]["run_id"]


# ---------------------------------------------------------------------------- the runs
def test_outcomes_of_the_figure_7_5_study(study):
    """The outcomes examples/scripts/fig_7_5.py finds for these runs (and the number of
    samples to max|x| < 1e-8): N = 3 holds a wrong steady state with |u| <= 0.1 and diverges
    with |u| <= 1; N = 7 converges, certified with the certificate's bound."""
    _, rows, _ = study
    expect = {("box vertex", 3, "0.1"): ("bounded", 150), ("box vertex", 3, "1.0"): ("diverged", 50),
              ("box vertex", 7, "0.1"): ("converged", 40), ("box vertex", 7, "1.0"): ("converged", 41),
              ("ellipse", 3, "0.1"): ("bounded", 150), ("ellipse", 3, "1.0"): ("diverged", 51),
              ("ellipse", 7, "0.1"): ("converged", 41), ("ellipse", 7, "1.0"): ("converged", 41)}
    for (g, N, sat), (outcome, steps) in expect.items():
        r = _get(rows, g, N, sat)
        assert (r["outcome"], r["steps_run"]) == (outcome, steps), (g, N, sat, r)
        assert r["certified"] == (N == 7 and sat == "0.1")
        assert r["inputs_within_bounds"] and r["max_abs_u"] <= float(sat) + 1e-12
    r = _get(rows, "box vertex", 3, "0.1")
    assert "N = 3" in r["reason"] and r["final_norm"] > 1e-3       # the wrong steady state
    assert _get(rows, "box vertex", 3, "1.0")["max_norm"] > 10
    cert = _get(rows, "box vertex", 7, "0.1")
    assert cert["V_decrease_violations"] == 0 and cert["not_covered"] == 0 and cert["reason"] == ""


def test_cost_matches_the_runtime_simulation(study, src71):
    """The campaign's loop is lpvcert.runtime's closed loop: same states, same cost."""
    from lpvcert.runtime import Controller, closed_loop_cost, simulate

    plan, rows, _ = study
    r = _get(rows, "box vertex", 7, "1.0")
    model = C._run_model(src71.model, "1.0")
    ctrl = Controller.uncertified(model, 7, iterations=10, tol=1e-10, backend="numpy")
    run = simulate(ctrl, r["x0"], r["steps_run"], keep_predictions=False)
    assert np.abs(run["x"][-1]).max() == pytest.approx(r["final_norm"], rel=1e-12)
    assert closed_loop_cost(run, model.Q, model.R) == pytest.approx(r["cost"], rel=1e-12)


def test_refused_without_uncertified(src71):
    plan = C.Plan(src71, ["0.05,0.1"], [3, 7], saturations=["model", "1"], **FIG75)
    rows = [C.run_one(plan.context, r)[0] for r in plan.runs]
    out = {(r["horizon"], r["saturation"]): r for r in rows}
    assert out[(7, "model")]["outcome"] == "converged" and out[(7, "model")]["certified"]
    for key in ((3, "model"), (3, "1.0"), (7, "1.0")):
        assert out[key]["outcome"] == "refused" and out[key]["steps_run"] == 0
    assert "N = 3" in out[(3, "model")]["reason"]
    assert "input bounds" in out[(7, "1.0")]["reason"]
    model_plan = C.Plan(MODEL74, ["0.05,0.1"], [7], **FIG75)
    (row, _), = C.run_batch((model_plan.context, model_plan.runs))
    assert row["outcome"] == "refused" and "--uncertified" in row["reason"]


def test_disturbances(src71):
    plan = C.Plan(src71, ["0.03,0.0"], [7], disturbances=["const:0.001,0", "noise:0.001", "impulse:0.02,0@5"],
                  steps=60, iterations=[2])
    rows = {r["disturbance"]: r for r in (C.run_one(plan.context, x)[0] for x in plan.runs)}
    const = rows["const:0.001,0.0"]
    assert const["outcome"] == "bounded" and 1e-4 < const["final_norm"] < 0.05
    noise = rows["noise:0.001"]
    again = C.run_one(plan.context, [x for x in plan.runs if x["disturbance"] == "noise:0.001"][0])[0]
    assert noise["outcome"] == "bounded" and again["final_norm"] == noise["final_norm"]   # seeded by the run
    assert rows["impulse:0.02,0.0@5"]["outcome"] == "converged"


# ---------------------------------------------------------------------------- results file
def _small_plan(src71, horizons=(7,), steps=150):
    return C.Plan(src71, ["v=0.05,0.1", "w=-0.05,0.0"], list(horizons), saturations=["0.1", "1"], uncertified=True,
                  **{**FIG75, "steps": steps})


def test_resumable_results(src71, tmp_path):
    out = str(tmp_path / "c.csv")
    rows1, st1 = C.run(_small_plan(src71), out, C.InProcess())
    assert st1["ran"] == 4 and st1["skipped"] == 0
    plan2 = _small_plan(src71, (6, 7))
    rows2, st2 = C.run(plan2, out, C.InProcess())
    assert st2["ran"] == 4 and st2["skipped"] == 4 and len(rows2) == 8
    assert [r["run_id"] for r in C.read_results(out)] == [r["run_id"] for r in plan2.runs]   # in plan order
    with open(out, "a") as fh:                                    # a torn line (killed mid-write)
        fh.write("deadbeef,v,0,0.05 0.1,7")
    assert len(C.read_results(out)) == 8
    rows3, st3 = C.run(plan2, out, C.InProcess())
    assert st3["ran"] == 0 and st3["skipped"] == 8 and C.outcomes_equal(rows3, rows2)
    assert open(out).read().endswith("\n") and len(C.read_results(out)) == 8
    trajs = C.read_trajectories(C.traj_path(out))
    assert set(trajs) == {r["run_id"] for r in rows2}
    r = rows2[0]
    assert len(trajs[r["run_id"]]) == r["steps_run"] + 1
    np.testing.assert_allclose(trajs[r["run_id"]][0], r["x0"])
    meta = json.load(open(C.meta_path(out)))
    assert meta["status"] == "done" and meta["runs"] == 8 and meta["counts"]["converged"] == 8
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(C.CampaignError):
        C.read_results(str(tmp_path / "other.csv"))


def test_dask_gives_the_same_outcomes(src71, tmp_path):
    distributed = pytest.importorskip("distributed")
    plan = _small_plan(src71, (3, 7), steps=60)
    ref, _ = C.run(plan, str(tmp_path / "a.csv"), C.InProcess())
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=":0") as cl:
        ex = C.executor(scheduler=cl.scheduler_address)
        try:
            rows, st = C.run(plan, str(tmp_path / "b.csv"), ex)
        finally:
            ex.close()
    assert st["ran"] == 8 and C.outcomes_equal(rows, ref)
    strip = [line.split(",")[:-2] for line in open(tmp_path / "a.csv")]
    assert strip == [line.split(",")[:-2] for line in open(tmp_path / "b.csv")]   # the CSV, bar the times


@pytest.mark.slow
def test_process_pool_gives_the_same_outcomes(src71, tmp_path):
    plan = _small_plan(src71, (3, 7), steps=60)
    ref, _ = C.run(plan, str(tmp_path / "a.csv"), C.InProcess())
    ex = C.executor(workers=2)
    try:
        rows, _ = C.run(plan, str(tmp_path / "b.csv"), ex)
    finally:
        ex.close()
    assert C.outcomes_equal(rows, ref)


# ---------------------------------------------------------------------------- the proof on Dask
def _proof_key(v):
    p = v.report["proof"]
    return (v.status, p["status"], p["cells"], p["closed"], p["open"], p["worst_bound"],
            {k: (c.get("cells"), c.get("worst_bound")) for k, c in p["conditions"].items()})


def test_proof_cells_on_dask_give_the_same_verdict():
    distributed = pytest.importorskip("distributed")
    from lpvcert import methods

    one = methods.verify_file(CERT32)
    small = methods.verify_file(CERT32, proof_budget={"max_cells": 3})
    assert one.status == "proven" and one.report["proof"]["cells"] == 6
    assert small.report["proof"]["status"] == "sampled"
    with distributed.LocalCluster(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=":0") as cl:
        ex = C.executor(scheduler=cl.scheduler_address)
        try:
            assert _proof_key(C.verify(CERT32, ex)) == _proof_key(one)
            assert _proof_key(C.verify(CERT32, ex, proof_budget={"max_cells": 3})) == _proof_key(small)
        finally:
            ex.close()
    assert _proof_key(C.verify(CERT32, C.InProcess())) == _proof_key(one)


# ---------------------------------------------------------------------------- CLI and report
def test_cli_campaign_and_report(tmp_path, capsys):
    from lpvcert.cli import main

    out = str(tmp_path / "r.csv")
    args = ["campaign", CERT71, "--x0", "v=0.05,0.1", "--horizons", "3,7", "--iterations", "10", "--tol", "1e-10",
            "--steps", "150", "--workers", "0", "--sampled", "--out", out, "--quiet"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "2 runs" in text and "1 converged" in text and "1 refused" in text
    rows = C.read_results(out)
    assert [(r["horizon"], r["outcome"]) for r in rows] == [(3, "refused"), (7, "converged")]
    assert open(tmp_path / "r.png", "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert main(args + ["--json"]) == 0                          # resumed: nothing to run
    assert json.loads(capsys.readouterr().out)["skipped"] == 2
    assert main(["campaign", CERT71, "--x0", "box:1", "--workers", "0", "--out", out]) == 2
    assert main(["campaign", CERT71, "--x0", "0.1", "--workers", "0", "--out", out]) == 2
    assert main(["campaign", CERT71, "--proof-only", "--workers", "0", "--sampled", "--quiet"]) == 0
    assert main(["campaign", MODEL74, "--proof-only", "--workers", "0"]) == 2


def test_report_attaches_a_campaign(tmp_path, capsys):
    from lpvcert.cli import main

    out = str(tmp_path / "r.csv")
    assert main(["campaign", CERT71, "--x0", "v=0.05,0.1", "--horizons", "7", "--iterations", "10", "--steps", "60",
                 "--workers", "0", "--sampled", "--out", out, "--quiet", "--no-figure"]) == 0
    html = str(tmp_path / "r.html")
    assert main(["report", CERT71, "--campaign", out, "--sampled", "--grid", "5", "--out", html, "--quiet"]) == 0
    page = open(html).read()
    assert "Closed-loop campaign" in page and "every run from v converges for all N ≥ 7" in page
    assert main(["report", CERT32, "--campaign", out, "--sampled", "--grid", "5", "--out", str(tmp_path / "x.html"),
                 "--quiet"]) == 2                                # not a campaign of that certificate
    assert not os.path.exists(tmp_path / "x.html")
