"""Synthesize -> verify -> refine -> prove -> write: the one orchestration of lpvcert.

``certify(model, method)`` returns a :class:`Certified` (the certificate dict, today's
:class:`lpvcert.verify.Verdict`, the last synthesis outcome, the refinement rounds);
``write(path, certified, allow_sampled=False)`` writes it only when the verdict is "proven",
or "sampled" with ``allow_sampled``.  The proof over the box is on by default for every
method that has one (``proof=False`` for the grid check only).

Gridding (Remark 3.5) makes a solution exact only at the grid points; the independent
verification on a denser grid finds where a condition fails between them, and the proof over
the whole box (lpvcert.verify.proof, when asked) finds the cells where it cannot be shown to
hold.  Adaptive refinement adds synthesis points there and re-solves, until the certificate
verifies (and, with ``proof``, is proven) or a budget (rounds, points, time) is spent:

* a failed grid verification adds the failing points themselves: the worst point of every
  failed grid condition and its listed violations (with their successors rho+); the synthesis
  builds the rate pairs itself;
* a proof with open (or violated) cells of conditions more points can repair adds only the
  points the proof needs: the rho-centre of the worst open cell in each bin of the proof's
  32-per-axis summary of P (violated cells first; at most MAX_OPEN_CELLS points, none closer
  than MIN_SEPARATION grid spacings to a synthesis point or to each other, closer only when
  every open cell is that close to a point: SEPARATIONS);
* it stops early when more points cannot help: nothing new to add, the open conditions are
  not grid effects, the proof did not improve (open cells and worst bound) for
  STALL_ROUNDS rounds, or the next round (estimated from the last one) would not fit the time
  budget.

Each round costs one LMI solve on all points (Clarabel has no warm start; the assembly is a
small fraction of the solve), so the strategy is to add few, well-placed points.

Each round is reported: points (all, added), status, worst margin and where, objective, time,
and the proof's outcome.  The certificate records the final synthesis points
(settings.grid_points) and the rounds (settings.refinement).
"""
from __future__ import annotations

import time

import numpy as np

from . import methods as _methods
from .certificate import Certificate, _clean, build, write as _write_json
from .certificate.errors import CertificateError
from .verify import FAILED, PROVEN, SAMPLED

# conditions that more synthesis points can repair (rate consistency is a modelling assumption)
GRID_CONDITIONS = ("positivity", "decrease", "invariance", "input_bound", "state_bound", "containment")
PROOF_DEFAULTS = {"max_cells": 200_000, "time_budget_s": 300.0}
MAX_OPEN_CELLS = 64        # open-cell bins (the proof's open_bins) turned into points per round
MIN_SEPARATION = 0.05      # new points closer than this many starting-grid spacings to a point are dropped ...
SEPARATIONS = (MIN_SEPARATION, MIN_SEPARATION / 8, MIN_SEPARATION / 64)   # ... unless no point is that far
STALL_ROUNDS = 2           # stop when the proof has not improved for this many rounds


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


def _separated(new, old, spacing, sep=MIN_SEPARATION):
    """The rows of ``new`` at least sep*spacing (per axis, max-norm) from every row of ``old``
    and from each other (earlier rows first: callers order by priority)."""
    if new.size == 0:
        return new
    h = np.maximum(np.asarray(spacing, float) * sep, 1e-12)
    keep = []
    ref = old / h if old.size else np.zeros((0, new.shape[1]))
    for q in new / h:
        if ref.size and np.min(np.abs(ref - q).max(axis=1)) < 1.0:
            continue
        keep.append(q)
        ref = np.vstack([ref, q[None]]) if ref.size else q[None]
    return np.array(keep) * h if keep else np.zeros((0, new.shape[1]))


def _proof_points(proof, limit=MAX_OPEN_CELLS):
    """rho-centres of the worst open cell of each bin of the proof's summary (violated first),
    refinable conditions only."""
    pts = [np.asarray(r["rho"], float) for r in (proof.get("open_bins") or [])
           if r.get("refinable", True)]
    return np.array(pts[:limit]) if pts else np.zeros((0, 0))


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


def _binding(proof):
    """The condition with the smallest worst bound of a proof report (None when there is none)."""
    wb = [(c["worst_bound"], k) for k, c in (proof.get("conditions") or {}).items()
          if isinstance(c, dict) and c.get("worst_bound") is not None]
    return min(wb)[1] if wb else None


def _proof_of(report):
    """The proof entry of a verdict's report, or None when no proof ran."""
    pr = report.get("proof")
    return pr if isinstance(pr, dict) and pr.get("supported", True) is not False and "cells" in pr else None


class _Rounds:
    """Synthesis and today's verdict (grid check, proof) of each round, and their record."""

    def __init__(self, model, method, verify_grid, prove_opts, say, t0, time_budget_s):
        self.model, self.method, self.verify_grid = model, method, verify_grid
        self.prove_opts, self.say, self.t0, self.time_budget_s = prove_opts, say, t0, time_budget_s
        self.rounds = []

    def run(self, rnd, added, grid_k=None, **options):
        t_round, c_round = time.perf_counter(), time.process_time()
        said = []

        def live(msg, *a, **kw):
            said.append(msg)
            self.say(msg, *a, **kw)
        outcome = self.method.synthesize(self.model, progress=live, **options)
        t_syn, c_syn = time.perf_counter() - t_round, time.process_time() - c_round
        if grid_k is not None:       # refined point sets keep the starting grid's verification density
            outcome.settings["grid"] = grid_k
        shown = set(said)
        for line in outcome.log:     # what the method logged without saying it live (said once, not twice)
            if line not in shown:
                self.say(line)
        cert = build(self.method.name, self.model, outcome.settings, outcome.result, {"status": "pending"},
                     outcome.solver)
        self.say("verifying independently on a denser grid" + (" and proving on the whole box"
                                                               if self.prove_opts is not None else ""))
        budget = None
        if self.prove_opts is not None:
            budget = dict(self.prove_opts)
            left = self.time_budget_s - (time.perf_counter() - self.t0)
            budget["time_budget_s"] = max(1.0, min(float(budget.get("time_budget_s", 300.0)), left))
        t_ver, c_ver = time.perf_counter(), time.process_time()
        verdict = self.method.verify(Certificate.from_json(cert), grid=self.verify_grid,
                                     prove=self.prove_opts is not None, proof_budget=budget, progress=self.say)
        t_ver, c_ver = time.perf_counter() - t_ver, time.process_time() - c_ver
        proof = _proof_of(verdict.report)
        if proof is not None:
            self.say(f"  proof: {proof['status']}, {proof['cells']} cells, {proof['open']} open, "
                     f"worst bound {_g(proof['worst_bound'])} ({_binding(proof) or '-'}; relative: "
                     f"lambda_min of the unit-diagonal-scaled condition matrices), {proof['time_s']:.1f} s")
        entry = self._entry(rnd, added, outcome, verdict, proof)
        # wall and CPU seconds of this round's phases (the proof's wall time is inside verify_s)
        entry["timing"] = {"synthesis_s": t_syn, "synthesis_cpu_s": c_syn, "verify_s": t_ver, "verify_cpu_s": c_ver,
                           "proof_s": float(proof["time_s"]) if proof is not None else 0.0,
                           "solver_s": outcome.solver.get("time_s") if isinstance(outcome.solver, dict) else None,
                           "round_s": time.perf_counter() - t_round}
        self.rounds.append(entry)
        return outcome, cert, verdict

    def _entry(self, rnd, added, outcome, verdict, proof):
        report = verdict.report
        name, where = _worst(report)
        entry = {"round": rnd, "points": len(outcome.settings.get("grid_points") or []), "added": added,
                 "status": verdict.status, "min_margin": report.get("min_margin"),
                 "worst_condition": name, "where": where, "failed": verdict.failed,
                 "time_s": time.perf_counter() - self.t0,
                 "objective": outcome.summary.get("objective_value", outcome.summary.get("volume_min"))}
        if proof is not None:
            entry["proof"] = {k: proof.get(k) for k in ("status", "cells", "open", "worst_bound", "time_s", "failed")}
            entry["proof"]["binding"] = _binding(proof)
        return entry


def _proof_only(failed):
    """The verdict failed only because the proof found violated cells (grid check passed)."""
    return bool(failed) and all(str(f).startswith("proof: ") for f in failed)


def _next_points(verdict, box, spacing):
    """Points to add (and the spacing), or (None, spacing, why) when refinement cannot help."""
    report = verdict.report
    if verdict.status == FAILED and not _proof_only(verdict.failed):
        failed = set(verdict.failed)
        if not failed & set(GRID_CONDITIONS):
            return None, spacing, f"the failed checks {sorted(failed)} are not grid effects"
        bad = _failed_points(report)
        if bad.size == 0:
            return None, spacing, "no failing locations reported"
        bad = np.clip(bad, box.bounds[:, 0], box.bounds[:, 1])
        return bad, spacing, ""
    proof = _proof_of(report)
    if proof is None:
        return None, spacing, "no proof over the box for this certificate"
    pts = _proof_points(proof)
    if pts.size == 0:
        return None, spacing, f"the open proof conditions {proof.get('failed')} are not grid effects"
    return pts[box.contains(pts)], spacing, ""


class Certified:
    """What :func:`certify` made.

    What :func:`certify` made: ``cert`` (JSON dict, its ``verification`` block the record of
    today's verdict), ``verdict`` (lpvcert.verify.Verdict), ``outcome`` (last synthesis),
    ``rounds`` (refinement record), ``method`` (lpvcert.methods.Method).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data, its ``verification`` block the record of today's verdict.
    verdict : lpvcert.verify.Verdict
        The verdict computed by the last verification.
    outcome : SynthesisOutcome
        The last synthesis.
    rounds : list of dict
        One entry per refinement round.
    method : lpvcert.methods.Method
        The method that was certified.
    """

    def __init__(self, cert, verdict, outcome, rounds, method):
        self.cert, self.verdict, self.outcome, self.rounds, self.method = cert, verdict, outcome, rounds, method

    @property
    def status(self):
        """The verdict's status: "proven", "sampled" or "failed".
        """
        return self.verdict.status

    def __iter__(self):          # cert, outcome, rounds = certify(...) as before
        return iter((self.cert, self.outcome, self.rounds))


def certify(model, method=None, refine=True, max_rounds=8, max_points=4000, time_budget_s=900.0,
            verify_grid=None, progress=None, proof=True, **options):
    """Synthesize, verify, refine and prove a certificate for a model.

    Synthesize, verify (grid and proof), refine, until proven or a budget is spent ->
    :class:`Certified`.  Raises lpvcert.synthesis.SynthesisError when the LMIs are infeasible.

    ``method``: a name or :class:`lpvcert.methods.Method` (default: the model type's first).
    ``proof``: True (default: the proof's open cells drive the refinement), False (grid check
    only: the status is "sampled" at best), or options of the prover (max_cells,
    time_budget_s).

    Parameters
    ----------
    model : StateSpaceModel or IOModel
        The model to certify.
    method : str or Method, optional
        The result of the thesis to use.
    refine : bool
        Add synthesis points where a condition fails or a proof cell stays open, and re-solve.
    max_rounds, max_points, time_budget_s : int, int, float
        Budgets of the refinement.
    verify_grid : int, optional
        Points per axis of the verification grid (default: 3x denser than the synthesis grid).
    progress : callable, optional
        Called with progress lines (``progress(text)``; ``fraction=`` when it takes one).
    proof : bool or dict
        See above.
    **options
        Synthesis options of the method (``grid``, ``basis``, ``objective``, ...).

    Returns
    -------
    Certified
        ``cert``, ``verdict``, ``outcome``, ``rounds`` and ``status``.

    Raises
    ------
    lpvcert.synthesis.SynthesisError
        When the LMIs are infeasible (with a diagnosis).
    lpvcert.methods.UnknownMethod
        When ``method`` is not a registered method name.

    Examples
    --------
    >>> from lpvcert.model import load_model
    >>> from lpvcert.pipeline import certify
    >>> res = certify(load_model("examples/example_3_2.toml"), "corollary-3.1", grid=5, progress=None)
    >>> res.status, res.verdict.verified is not None
    ('proven', True)
    """
    from .params import param_box

    M = method if isinstance(method, _methods.Method) else (
        _methods.default_for(model) if method is None else _methods.get(method))
    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    run = _Rounds(model, M, verify_grid, _proof_options(proof), say, t0, time_budget_s)
    outcome, cert, verdict = run.run(0, 0, **options)
    can_refine = refine and M.refinable and model.n_rho > 0
    if can_refine:
        box = param_box(model)
        k = int(options.get("grid") or outcome.settings.get("grid") or 5)
        spacing = (box.bounds[:, 1] - box.bounds[:, 0]) / max(k - 1, 1)
        pts = np.asarray(outcome.settings["grid_points"], float)
        grid_opts = {key: v for key, v in options.items() if key not in ("grid", "points")}
        spacing0 = spacing.copy()
    best, stall = None, 0
    for rnd in range(1, max_rounds + 1):
        if not can_refine or verdict.status == PROVEN or (verdict.status == SAMPLED and run.prove_opts is None):
            break
        proof_rep = _proof_of(verdict.report)
        if proof_rep is not None:            # progress of the proof: fewer open cells or a better worst bound
            score = (proof_rep.get("open") or 0, -(proof_rep.get("worst_bound") or -np.inf))
            if best is not None and score[0] >= best[0] and score[1] >= best[1]:
                stall += 1
            else:
                stall = 0
            best = score if best is None else (min(best[0], score[0]), min(best[1], score[1]))
            if stall >= STALL_ROUNDS:
                say(f"refinement: the proof has not improved for {stall} rounds; stop")
                break
        new, spacing, why = _next_points(verdict, box, spacing)
        if new is None:
            say(f"refinement: {why}; stop")
            break
        cand = new
        for sep in SEPARATIONS:            # closer points only when the proof fails that close to a point
            new = _separated(cand, pts, spacing0, sep)
            if len(new):
                break
        elapsed = time.perf_counter() - t0
        last = run.rounds[-1]["timing"]["round_s"]
        grow = (len(pts) + len(new)) / max(len(pts), 1)
        if len(new) == 0 or len(pts) + len(new) > max_points or elapsed + last * grow > time_budget_s:
            say(f"refinement: budget spent or nothing new to add ({len(new)} new points, {len(pts)} in all, "
                f"{elapsed:.0f} s of {time_budget_s:.0f} s, the last round took {last:.0f} s); stop")
            break
        before = len(pts)
        pts = _unique(np.vstack([pts, new]))
        added = len(pts) - before
        name, where = _worst(verdict.report)
        if proof_rep is not None:
            what = f"proof open cells {proof_rep['open']} (worst bound {_g(proof_rep['worst_bound'])})"
        else:
            what = f"worst {_g(verdict.report.get('min_margin'))} ({name}) at {_where(where)}"
        say(f"refinement round {rnd}: {what}; adding {added} points ({len(pts)} in all)")
        outcome, cert, verdict = run.run(rnd, added, grid_k=k, points=pts, **grid_opts)
        say(f"  round {rnd}: {verdict.status}, min margin {_g(verdict.report.get('min_margin'))}")
    cert["verification"] = _clean(verdict.report)
    if len(run.rounds) > 1 or run.prove_opts is not None:
        cert["settings"]["refinement"] = _clean(run.rounds)
    return Certified(cert, verdict, outcome, run.rounds, M)


def _where(where):
    if not isinstance(where, dict) or where.get("rho") is None:
        return "-"
    return "[" + ", ".join(f"{v:.4g}" for v in where["rho"]) + "]"


def write(path, certified, allow_sampled=False, inputs=()):
    """Write a certified certificate atomically.

    Write the certificate of a :class:`Certified` atomically, only when today's verdict is
    "proven", or "sampled" with ``allow_sampled``; never over one of ``inputs``.

    Parameters
    ----------
    path : str or path-like
        Where to write the certificate.
    certified : Certified
        What :func:`certify` returned.
    allow_sampled : bool, optional
        Also write a certificate that holds on the grid but is not proven (marked sampled).
    inputs : sequence of path-like, optional
        Files the certificate must never overwrite (the model file, ...).

    Returns
    -------
    str
        The path written.

    Raises
    ------
    lpvcert.certificate.CertificateError
        When the verdict is "failed", or "sampled" without ``allow_sampled``; nothing is written.
    lpvcert.certificate.OutputError
        When ``path`` is one of ``inputs``, a symbolic link, a device or a folder.

    Examples
    --------
    >>> from lpvcert.model import load_model
    >>> from lpvcert.pipeline import certify, write
    >>> res = certify(load_model("examples/example_3_2.toml"), "corollary-3.1", grid=5, progress=None)
    >>> write("example_3_2.cert.json", res)
    'example_3_2.cert.json'
    """
    st = certified.verdict.status
    if st == FAILED:
        raise CertificateError(f"{path}: the certificate did not verify ({', '.join(certified.verdict.failed)}); "
                               "nothing was written")
    if st == SAMPLED and not allow_sampled:
        raise CertificateError(f"{path}: the certificate is only SAMPLED (checked on a grid, not proven on the "
                               "whole box); nothing was written (--allow-sampled writes it marked sampled)")
    return _write_json(path, certified.cert, inputs=inputs)
