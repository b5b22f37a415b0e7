"""Synthesize -> verify -> (refine the grid) -> (prove) -> certificate.

Gridding (Remark 3.5) makes a solution exact only at the grid points; the independent
verification on a denser grid finds where a condition fails between them, and the proof over
the whole box (lpvcert.verify.proof, when asked) finds the cells where it cannot be shown to
hold.  Adaptive refinement adds synthesis points there and re-solves, until the certificate
verifies (and, with ``proof``, is proven) or a budget (rounds, points, time) is spent:

* a failed grid verification adds, around the worst failing point of every failed grid
  condition (and its listed violations, with their successors rho+), the points of a cell of
  half the current spacing (3 per axis); the synthesis builds the rate pairs itself;
* a proof with open cells (of conditions more points can repair) adds the centre of the worst
  open cell in each bin of a 32-per-axis grid of P (violated cells first; at most
  MAX_OPEN_CELLS bins), and the corners of cells the budget left larger than a bin.

Each round is reported: points (all, added), status, worst margin and where, objective, time,
and the proof's outcome.  The certificate records the final synthesis points
(settings.grid_points) and the rounds (settings.refinement).
"""
from __future__ import annotations

import time

import numpy as np

from . import _clean, build

# conditions that more synthesis points can repair (rate consistency is a modelling assumption)
GRID_CONDITIONS = ("positivity", "decrease", "invariance", "input_bound", "state_bound", "containment")
REFINABLE_METHODS = ("corollary-3.1", "theorem-3.2")
PROOF_DEFAULTS = {"max_cells": 200_000, "time_budget_s": 300.0}
MAX_OPEN_CELLS = 200       # open-cell bins (lpvcert.verify.proof.open_bins) turned into points per round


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


def _proof_options(proof):
    if proof is None or proof is False:
        return None
    opts = dict(PROOF_DEFAULTS)
    if isinstance(proof, dict):
        opts.update(proof)
    return opts


def _worst(report):
    """(condition, location) of the smallest margin of a grid report."""
    conds = [(c.get("min_margin"), k, c.get("where")) for k, c in (report.get("conditions") or {}).items()
             if c.get("min_margin") is not None and c.get("applicable", True)]
    if not conds:
        return None, None
    _, name, where = min(conds, key=lambda t: t[0])
    return name, where


def _g(v):
    return "-" if v is None else f"{v:.3g}"


def _skipped():
    """The proof entry of a round whose grid verification failed (the proof is not run)."""
    return {"status": "sampled", "skipped": True, "cells": 0, "closed": 0, "open": 0, "worst_bound": None,
            "time_s": 0.0, "conditions": {}, "open_cells": [], "open_bins": [], "failed": [],
            "notes": ["not run: the grid verification failed"]}


def _done(report, proof):
    return report.get("status") in ("verified", "proven") and (proof is None or proof.get("status") == "proven")


class _Rounds:
    """Synthesis, grid verification and proof of one round, and the record of all rounds."""

    def __init__(self, model, method, verify_grid, prove_opts, say, t0, time_budget_s):
        self.model, self.method, self.verify_grid = model, method, verify_grid
        self.prove_opts, self.say, self.t0, self.time_budget_s = prove_opts, say, t0, time_budget_s
        self.rounds = []

    def run(self, rnd, added, grid_k=None, **options):
        from ..synthesis import synthesize
        from ..verify import verify_certificate
        outcome = synthesize(self.model, self.method, progress=self.say, **options)
        if grid_k is not None:       # refined point sets keep the starting grid's verification density
            outcome.settings["grid"] = grid_k
        for line in outcome.log:
            self.say(line)
        cert = build(self.method, self.model, outcome.settings, outcome.result, {"status": "pending"}, outcome.solver)
        self.say("verifying independently on a denser grid")
        report = verify_certificate(cert, self.model, grid=self.verify_grid)
        proof = None
        if self.prove_opts is not None:
            proof = self._prove(cert) if report.get("status") in ("verified", "proven") else _skipped()
        self.rounds.append(self._entry(rnd, added, outcome, report, proof))
        return outcome, cert, report, proof

    def _prove(self, cert):
        from ..verify.proof import prove
        opts = dict(self.prove_opts)
        left = self.time_budget_s - (time.perf_counter() - self.t0)
        opts["time_budget_s"] = max(1.0, min(float(opts.get("time_budget_s", 300.0)), left))
        self.say("proving the conditions on the whole parameter box")
        proof = prove(cert, self.model, progress=self.say, **opts)
        self.say(f"  proof: {proof['status']}, {proof['cells']} cells, {proof['open']} open, "
                 f"worst bound {_g(proof['worst_bound'])}, {proof['time_s']:.1f} s")
        return proof

    def _entry(self, rnd, added, outcome, report, proof):
        name, where = _worst(report)
        entry = {"round": rnd, "points": len(outcome.settings.get("grid_points") or []), "added": added,
                 "status": report.get("status"), "min_margin": report.get("min_margin"),
                 "worst_condition": name, "where": where, "failed": report.get("failed", []),
                 "time_s": time.perf_counter() - self.t0,
                 "objective": outcome.summary.get("objective_value", outcome.summary.get("volume_min"))}
        if proof is not None:
            entry["proof"] = {k: proof.get(k) for k in ("status", "cells", "open", "worst_bound", "time_s", "failed")}
            if proof.get("skipped"):
                entry["proof"]["skipped"] = True
        return entry


def _next_points(report, proof, box, spacing):
    """Points to add (and the new spacing), or (None, why) when refinement cannot help."""
    if report.get("status") not in ("verified", "proven"):
        failed = set(report.get("failed", []))
        if not failed & set(GRID_CONDITIONS):
            return None, spacing, f"the failed checks {sorted(failed)} are not grid effects"
        bad = _failed_points(report)
        if bad.size == 0:
            return None, spacing, "no failing locations reported"
        spacing = spacing / 2.0
        return _cell_points(bad, box.bounds, spacing), spacing, ""
    from ..verify.proof import open_points
    if proof.get("supported") is False:
        return None, spacing, f"the proof does not cover this certificate ({'; '.join(proof.get('notes', []))})"
    pts = open_points(proof, limit=MAX_OPEN_CELLS)
    if pts.size == 0:
        return None, spacing, f"the open proof conditions {proof.get('failed')} are not grid effects"
    return pts[box.contains(pts)], spacing, ""


def certify(model, method, refine=True, max_rounds=6, max_points=3000, time_budget_s=900.0,
            verify_grid=None, progress=None, proof=None, **options):
    """Returns (certificate dict, outcome of the last synthesis, rounds).  Raises
    lpvcert.synthesis.SynthesisError when the LMIs are infeasible.

    ``proof``: None/False (grid verification only), True, or options of
    lpvcert.verify.proof.prove (max_cells, time_budget_s, ...); then the proof's open cells
    drive the refinement too, and the verification status becomes "proven" when it closes."""
    from ..params import param_box

    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    run = _Rounds(model, method, verify_grid, _proof_options(proof), say, t0, time_budget_s)
    outcome, cert, report, prf = run.run(0, 0, **options)
    can_refine = refine and method in REFINABLE_METHODS and model.n_rho > 0
    if can_refine:
        box = param_box(model)
        k = int(options.get("grid") or outcome.settings.get("grid") or 5)
        spacing = (box.bounds[:, 1] - box.bounds[:, 0]) / max(k - 1, 1)
        pts = np.asarray(outcome.settings["grid_points"], float)
        grid_opts = {key: v for key, v in options.items() if key not in ("grid", "points")}
    for rnd in range(1, max_rounds + 1):
        if not can_refine or _done(report, prf):
            break
        new, spacing, why = _next_points(report, prf, box, spacing)
        if new is None:
            say(f"refinement: {why}; stop")
            break
        before = len(pts)
        merged = _unique(np.vstack([pts, new]))
        added = len(merged) - before
        if added == 0 or len(merged) > max_points or time.perf_counter() - t0 > time_budget_s:
            say(f"refinement: budget spent or nothing to add (points {len(merged)}, "
                f"{time.perf_counter() - t0:.0f} s); stop")
            break
        pts = merged
        name, where = _worst(report)
        if report.get("status") in ("verified", "proven"):
            what = f"proof open cells {prf['open']} (worst bound {_g(prf['worst_bound'])})"
        else:
            what = f"worst {_g(report.get('min_margin'))} ({name}) at {where and where.get('rho')}"
        say(f"refinement round {rnd}: {what}; adding {added} points ({len(pts)} in all)")
        outcome, cert, report, prf = run.run(rnd, added, grid_k=k, points=pts, **grid_opts)
        say(f"  round {rnd}: {report.get('status')}, min margin {_g(report.get('min_margin'))}"
            + (f", proof {prf['status']}" if prf and not prf.get("skipped") else ""))
    if prf is not None:
        from ..verify.proof import attach_proof
        report = attach_proof(report, prf)
    cert["verification"] = _clean(report)
    if len(run.rounds) > 1 or prf is not None:
        cert["settings"]["refinement"] = _clean(run.rounds)
    return cert, outcome, run.rounds
