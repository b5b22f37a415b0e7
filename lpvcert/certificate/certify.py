"""Synthesize -> verify -> (refine the grid) -> certificate.

Gridding (Remark 3.5) makes a solution exact only at the grid points; the independent
verification on a denser grid finds where a condition fails between them.  Adaptive refinement
adds, around every failing point, the verification-grid points of the surrounding synthesis
cell (with their rate pairs, which the synthesis builds itself) and re-solves, until the
certificate verifies or a budget (rounds, points, time) is spent.  Each round is reported.
"""
from __future__ import annotations

import time

import numpy as np

from . import _clean, build

# conditions that more synthesis points can repair (rate consistency is a modelling assumption)
GRID_CONDITIONS = ("positivity", "decrease", "invariance", "input_bound", "state_bound", "containment")
REFINABLE_METHODS = ("corollary-3.1", "theorem-3.2")


def _failed_points(report, tol=0.0):
    """rho of the worst point of every failed grid condition (and their listed violations)."""
    pts = []
    for name, c in (report.get("conditions") or {}).items():
        if c.get("ok") or name not in GRID_CONDITIONS:
            continue
        for w in [c.get("where")] + list(c.get("violations") or []):
            if isinstance(w, dict) and w.get("rho") is not None:
                pts.append(np.asarray(w["rho"], float))
                if w.get("rho_next") is not None:
                    pts.append(np.asarray(w["rho_next"], float))
    return np.array(pts) if pts else np.zeros((0, 0))


def _cell_points(centers, box_bounds, spacing, k=3):
    """k points per axis across the synthesis cell around each center (clipped to the box)."""
    out = []
    for c in centers:
        axes = [np.clip(np.linspace(ci - hi, ci + hi, k), lo, up)
                for ci, hi, (lo, up) in zip(c, spacing, box_bounds)]
        mesh = np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(c), -1).T
        out.append(mesh)
    return np.vstack(out) if out else np.zeros((0, len(spacing)))


def _unique(P):
    _, keep = np.unique(np.round(P, 12), axis=0, return_index=True)
    return P[np.sort(keep)]


def certify(model, method, refine=True, max_rounds=6, max_points=3000, time_budget_s=900.0,
            verify_grid=None, progress=None, **options):
    """Returns (certificate dict, outcome of the last synthesis, rounds).  Raises
    lpvcert.synthesis.SynthesisError when the LMIs are infeasible."""
    from ..params import grid as make_grid, param_box
    from ..synthesis import synthesize
    from ..verify import verify_certificate

    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    outcome = synthesize(model, method, progress=progress, **options)
    for line in outcome.log:
        say(line)
    cert = build(method, model, outcome.settings, outcome.result, {"status": "pending"}, outcome.solver)
    say("verifying independently on a denser grid")
    report = verify_certificate(cert, model, grid=verify_grid)
    rounds = [{"round": 0, "points": len(outcome.settings.get("grid_points") or []), "added": 0,
               "status": report.get("status"), "min_margin": report.get("min_margin"),
               "failed": report.get("failed", []), "time_s": time.perf_counter() - t0,
               "objective": outcome.summary.get("objective_value", outcome.summary.get("volume_min"))}]
    can_refine = refine and method in REFINABLE_METHODS and model.n_rho > 0
    if can_refine:
        box = param_box(model)
        k = int(options.get("grid") or outcome.settings.get("grid") or 5)
        spacing = (box.bounds[:, 1] - box.bounds[:, 0]) / max(k - 1, 1)
        # the verification grid is 3x denser: the refinement cell spans one verification step
        pts = np.asarray(outcome.settings["grid_points"], float)
        grid_opts = {key: v for key, v in options.items() if key != "grid"}
    for rnd in range(1, max_rounds + 1):
        if not can_refine or report.get("status") in ("verified", "proven"):
            break
        failed = set(report.get("failed", []))
        if not failed & set(GRID_CONDITIONS):
            say(f"refinement: the failed checks {sorted(failed)} are not grid effects; stop")
            break
        bad = _failed_points(report)
        if bad.size == 0:
            break
        spacing = spacing / 2.0
        new = _cell_points(bad, box.bounds, spacing)
        before = len(pts)
        pts = _unique(np.vstack([pts, new]))
        added = len(pts) - before
        if added == 0 or len(pts) > max_points or time.perf_counter() - t0 > time_budget_s:
            say(f"refinement: budget spent (points {len(pts)}, {time.perf_counter() - t0:.0f} s); stop")
            break
        say(f"refinement round {rnd}: worst {report.get('min_margin'):.3g} at {bad[0].round(4).tolist()}; "
            f"adding {added} points ({len(pts)} in all)")
        outcome = synthesize(model, method, points=pts, progress=progress, **grid_opts)
        outcome.settings["grid"] = k
        cert = build(method, model, outcome.settings, outcome.result, {"status": "pending"}, outcome.solver)
        report = verify_certificate(cert, model, grid=verify_grid)
        rounds.append({"round": rnd, "points": len(pts), "added": added, "status": report.get("status"),
                       "min_margin": report.get("min_margin"), "failed": report.get("failed", []),
                       "time_s": time.perf_counter() - t0,
                       "objective": outcome.summary.get("objective_value", outcome.summary.get("volume_min"))})
        say(f"  round {rnd}: {report.get('status')}, min margin {report.get('min_margin'):.3g}")
    cert["verification"] = _clean(report)
    if len(rounds) > 1:
        cert["settings"]["refinement"] = _clean(rounds)
    return cert, outcome, rounds
