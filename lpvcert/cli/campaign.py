"""lpvcert campaign SOURCE --x0 SPEC ... [--horizons 1-12] [--iterations L ...] [--saturation S ...]
                 [--disturbance D ...] [--steps K] [--uncertified] [--out RESULTS.csv] [--workers K |
                 --scheduler tcp://HOST:PORT] [--proof-only]

Closed loops over the product of initial states, horizons, iteration counts, input saturation
levels and disturbances (lpvcert.campaign): a results table (CSV, resumable: finished runs are
not repeated), trajectories, and a figure in the style of Figure 7.5.  A certificate is verified
first (its proof over the box on the same executor as the runs).  Exit 0 when every run is done
(whatever their outcomes), 1 when the certificate does not verify (with --proof-only: is not
proven), 2 on bad input, 130 when interrupted (the finished runs are kept).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time

from . import CLIError
from ._common import Progress, print_verdict
from .options import add_proof_options, integer, iterations_arg, positive_arg, proof_budget, steps_arg

MAX_WORKERS_ARG = 256
MAX_LIST_ARG = 1000             # values of one product axis


def add_parser(sub):
    p = sub.add_parser(
        "campaign", help="closed-loop campaign over initial states, horizons, saturations, disturbances",
        description="Run a certificate's controller (or, with --uncertified, a model's) in closed loop over the "
                    "product of initial states, horizons, iteration counts, saturation levels and disturbances, "
                    "on a local process pool or a Dask scheduler; write a resumable results table (CSV), the "
                    "trajectories and a Figure 7.5-style figure. Exit 0 all runs done, 1 certificate not "
                    "verified, 2 bad input, 130 interrupted.")
    p.add_argument("source", metavar="CERT.json|MODEL.toml")
    p.add_argument("--x0", nargs="+", metavar="SPEC", default=None,
                   help="initial-state groups, [LABEL=]SPEC each: box[:K][*S] (boundary of the state box, K "
                        "points per axis, scaled by S), grid:K[*S], region:K[*S] (boundary of the certificate's "
                        "region x'Px = c), file:PATH (one state per line), or X1,X2,...")
    p.add_argument("--horizons", default=None, metavar="LIST",
                   help="horizons, e.g. 1-12 or 5,7,9 (default: the certified one, else the model's)")
    p.add_argument("--iterations", type=iterations_arg, nargs="+", default=[2], metavar="L",
                   help="maximum qLMPC iterations per step (default 2)")
    p.add_argument("--saturation", nargs="+", default=["model"], metavar="S",
                   help="input bounds: model (the model's), a number s (|u| <= s) or xK (the model's times K)")
    p.add_argument("--disturbance", nargs="+", default=["none"], metavar="D",
                   help="none | const:W1,W2 | impulse:W1,W2@K | noise:SIGMA (added to the plant state)")
    p.add_argument("--steps", type=steps_arg, default=100, help="samples per run (default 100)")
    p.add_argument("--tol", type=positive_arg, default=1e-6, help="stop tolerance of the qLMPC iterations")
    p.add_argument("--uncertified", action="store_true",
                   help="run what the certificate does not cover (or a model file) uncertified, marked so; "
                        "default: such runs are 'refused'")
    p.add_argument("--plant", choices=["nonlinear", "qlpv"], default=None,
                   help="the simulated plant (default: [nonlinear] when present)")
    p.add_argument("--kernel", choices=["numpy", "numba"], default="numpy",
                   help="controller engine (default numpy: no compilation per saturation level)")
    p.add_argument("--converged", type=positive_arg, default=1e-8, metavar="TOL",
                   help="a run has converged when max|x| < TOL (default 1e-8)")
    p.add_argument("--diverged", type=positive_arg, default=10.0, metavar="BOUND",
                   help="a run has diverged when max|x| > BOUND (default 10)")
    p.add_argument("--out", default="campaign.csv", metavar="RESULTS.csv",
                   help="results table (default campaign.csv); RESULTS.traj.jsonl and RESULTS.meta.json beside it")
    p.add_argument("--figure", default=None, metavar="PATH", help="the figure (default RESULTS.png)")
    p.add_argument("--no-figure", action="store_true", help="no figure")
    p.add_argument("--figure-saturation", default=None, metavar="S",
                   help="saturation level of the phase portraits (default 1.0 when present, else the first)")
    p.add_argument("--no-trajectories", action="store_true", help="do not store trajectories")
    p.add_argument("--parquet", default=None, metavar="PATH", help="also write the table as Parquet (needs pyarrow)")
    p.add_argument("--workers", type=integer(0, MAX_WORKERS_ARG), default=None, metavar="K",
                   help="local worker processes (default min(2, cores)); 0: run in this process")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on a Dask distributed scheduler instead of local processes")
    p.add_argument("--sampled", action="store_true", help="verify the certificate on the grid only")
    add_proof_options(p)
    p.add_argument("--proof-only", action="store_true",
                   help="verify the certificate (proof on the executor) and stop; exit 0 when proven")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


class Bar:
    """A progress bar with ETA on stderr.

    One line redrawn on a terminal, else a line every ``every`` seconds (and at the end).

    Parameters
    ----------
    quiet : bool
        Print nothing.
    stream : file, optional
        Where to draw (default: ``sys.stderr``).
    every : float
        Seconds between two lines when the stream is not a terminal.
    width : int
        Characters of the bar.
    """

    def __init__(self, quiet=False, stream=None, every=10.0, width=30):
        self.stream = stream or sys.stderr
        self.quiet, self.every, self.width = quiet, every, width
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.last = -math.inf
        self.first = None

    def __call__(self, done, total, skipped):
        if self.quiet:
            return
        now = time.perf_counter()
        if self.first is None:
            self.first = (now, done)
        t1, d1 = self.first
        rate = (done - d1) / (now - t1) if now > t1 and done > d1 else 0.0
        eta = (total - done) / rate if rate > 0 else None
        frac = done / total if total else 1.0
        fill = int(round(self.width * frac))
        text = (f"[{'#' * fill}{'.' * (self.width - fill)}] {done}/{total} runs ({100 * frac:.0f}%)"
                + (f", {skipped} from the results file" if skipped else "")
                + f", {_clock(now - self.t0)} elapsed, ETA {_clock(eta) if eta is not None else '--:--'}")
        if self.tty:
            self.stream.write("\r" + text + ("\n" if done >= total else ""))
            self.stream.flush()
        elif done >= total or now - self.last >= self.every:
            self.last = now
            print(f"campaign: {text}", file=self.stream, flush=True)


def _clock(s):
    s = int(max(0, s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:02d}:{s % 60:02d}"


def run(args):
    from .. import campaign as C
    try:
        return _run(args, C)
    except C.CampaignError as exc:
        raise CLIError(str(exc)) from None


def _run(args, C):
    if args.scheduler and args.workers is not None:
        raise CLIError("--workers and --scheduler exclude each other (the scheduler's workers run the campaign)")
    if args.parquet:
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise CLIError("--parquet needs pyarrow, which is not installed (the CSV is written always)") from None
    say = Progress(args.quiet or args.json)
    src = C.Source(args.source)
    if args.proof_only and src.certificate is None:
        raise CLIError(f"--proof-only: {args.source} is a model file, not a certificate")
    plan = None
    if not args.proof_only:
        if not args.x0:
            raise CLIError("--x0 is required: initial-state groups (box, grid:K, region:K, file:PATH or X1,X2,...)")
        for name, vals in (("--x0", args.x0), ("--iterations", args.iterations), ("--saturation", args.saturation),
                           ("--disturbance", args.disturbance)):
            if len(vals) > MAX_LIST_ARG:
                raise CLIError(f"{name}: more than {MAX_LIST_ARG} values")
        horizons = C.parse_range(args.horizons) if args.horizons else [_default_horizon(src)]
        if max(horizons) > 2000:
            raise CLIError("--horizons: at most 2000")
        plan = C.Plan(src, args.x0, horizons, args.iterations, args.saturation, args.disturbance, steps=args.steps,
                      tol=args.tol, uncertified=args.uncertified, converged_tol=args.converged,
                      diverged_tol=args.diverged, plant=args.plant, kernel=args.kernel, prove=not args.sampled)
        from ..certificate import check_output
        fig_path = None if args.no_figure else (args.figure or os.path.splitext(args.out)[0] + ".png")
        x0_files = [sp.split("=", 1)[-1][5:] for sp in args.x0 if sp.split("=", 1)[-1].startswith("file:")]
        outs = [o for o in (args.out, C.traj_path(args.out), C.meta_path(args.out), fig_path, args.parquet) if o]
        for i, out in enumerate(outs):         # no output may overwrite another one (e.g. --figure = --out)
            check_output(out, [args.source] + x0_files, "campaign output")
            for prev in outs[:i]:
                if os.path.abspath(out) == os.path.abspath(prev) or (os.path.exists(out) and os.path.exists(prev)
                                                                     and os.path.samefile(out, prev)):
                    raise CLIError(f"{out}: is also the campaign output {prev}; choose distinct --out, --figure "
                                   "and --parquet paths")
    ex = C.executor(args.workers, args.scheduler)
    try:
        verdict = None
        if src.certificate is not None:
            say(f"verifying {args.source} ({'grid only' if args.sampled else 'grid and proof'}, on {ex.name})")
            t0 = time.perf_counter()
            verdict = C.verify(src, ex, prove=not args.sampled, proof_budget=proof_budget(args), progress=say)
            t_ver = time.perf_counter() - t0
            proof = verdict.report.get("proof") or {}
            if args.proof_only:
                return _proof_only(args, verdict, proof, t_ver, ex)
            if verdict.verified is None:
                msg = (f"refused: {args.source}: the certificate does not verify "
                       f"({', '.join(verdict.failed) or 'unknown'})")
                if args.json:
                    print(json.dumps({"refused": msg, "status": verdict.status}))
                print(f"lpvcert campaign: {msg}", file=sys.stderr)
                return 1
            say(f"certificate {verdict.status}" + (f"; proof {proof.get('status')}, {proof.get('cells')} cells"
                                                   if proof.get("cells") is not None else ""))
        say(f"{len(plan.runs)} runs on {ex.name} ({ex.workers} worker{'s' if ex.workers != 1 else ''})")
        rows, stats = C.run(plan, args.out, ex, progress=Bar(args.quiet or args.json),
                            trajectories=not args.no_trajectories)
    finally:
        ex.close()
    meta = json.load(open(C.meta_path(args.out)))
    fig = None
    if not args.no_figure:
        fig = args.figure or os.path.splitext(args.out)[0] + ".png"
        trajs = C.read_trajectories(C.traj_path(args.out), {r["run_id"] for r in rows})
        sat = C.parse_saturation(args.figure_saturation) if args.figure_saturation else None
        C.write_figure(fig, rows, meta, trajs, sat, inputs=[args.source])
    if args.parquet:
        _parquet(args.parquet, rows, C, args.source)
    summary = {"results": args.out, "figure": fig, "verdict": None if verdict is None else verdict.status, **stats,
               "all_converge_from": C.all_converge_from(rows), "executor": ex.name, "workers": ex.workers}
    if args.json:
        print(json.dumps(summary))
    else:
        c = stats["counts"]
        print(f"{stats['runs']} runs ({stats['ran']} run now, {stats['skipped']} from {args.out}) in "
              f"{stats['wall_s']:.1f} s on {ex.name}: {c['converged']} converged, {c['bounded']} bounded, "
              f"{c['diverged']} diverged, {c['refused']} refused")
        print(C.markdown_tables(rows))
        for g, N in summary["all_converge_from"].items():
            print(f"every run from {g} converges for all N >= {N}" if N is not None else
                  f"not every run from {g} converges at the largest horizon")
        print(f"results: {args.out}" + (f"; figure: {fig}" if fig else ""))
    return 0


def _default_horizon(src):
    h = src.certificate.result.get("horizon") if src.certificate is not None else None
    if isinstance(h, int) and not isinstance(h, bool):
        return h
    if src.certificate is not None and isinstance(src.certificate.settings.get("horizon"), int):
        return src.certificate.settings["horizon"]
    return int(src.model.synthesis_defaults.get("horizon", 20))


def _proof_only(args, verdict, proof, t_ver, ex):
    from ..verify import PROVEN, SAMPLED
    ok = verdict.status == PROVEN or (args.sampled and verdict.status == SAMPLED)
    if args.json:
        print(json.dumps({"certificate": args.source, "status": verdict.status, "failed": verdict.failed,
                          "cells": proof.get("cells"), "closed": proof.get("closed"), "open": proof.get("open"),
                          "worst_bound": proof.get("worst_bound"), "time_s": t_ver, "executor": ex.name,
                          "workers": ex.workers}))
    else:
        print(f"{args.source}: verified on {ex.name} ({ex.workers} worker{'s' if ex.workers != 1 else ''}) "
              f"in {t_ver:.1f} s")
        print_verdict(verdict, sampled_asked=args.sampled)
    return 0 if ok else 1


def _parquet(path, rows, C, source):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from ..certificate import check_output
    check_output(path, [source], "Parquet table")
    cols = {c: [(" ".join(repr(v) for v in r[c]) if c == "x0" else r[c]) for r in rows] for c in C.COLUMNS}
    tmp = f"{path}.{os.getpid()}.tmp"
    pq.write_table(pa.table(cols), tmp)
    os.replace(tmp, path)
