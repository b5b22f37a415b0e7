"""lpvcert synthesize MODEL.toml [--method M] [--out CERT.json] [--grid K] ...

Synthesizes the ingredients, verifies them independently on a denser grid, and writes the
certificate atomically only when it verifies (exit 0); exit 1 when the synthesis is infeasible
or the result does not verify (with a diagnosis); exit 2 on bad input.
"""
from __future__ import annotations

import os
import sys

from . import CLIError
from ._common import Progress, condition_table, fmt, print_json

GRID_METHODS = ("corollary-3.1", "theorem-3.2", "theorem-5.1", "theorem-5.1-tracking")


def add_parser(sub):
    p = sub.add_parser("synthesize", help="synthesize, verify and write a certificate",
                       description="Solve the stability LMIs of a model, verify the result independently "
                                   "and write a certificate (only when it verifies).")
    p.add_argument("model", help="model file (TOML)")
    p.add_argument("--method", help="corollary-3.1 | theorem-3.2 | theorem-5.1 | theorem-5.1-tracking | "
                                    "theorem-7.1 (default: the model's [synthesis] method, else corollary-3.1)")
    p.add_argument("--basis", help="constant | affine | comma-separated expressions in the parameters")
    p.add_argument("--grid", type=int, help="grid points per parameter axis (vertices included)")
    p.add_argument("--objective", help="A1,A2 for the Remark 3.7 objective a1*alpha_tilde - a2*t; "
                                       "'pmax' (default) for min alpha_tilde with lambda_max(P) <= p_max")
    p.add_argument("--pmax", type=float, help="bound on lambda_max(P) for the 'pmax' objective")
    p.add_argument("--horizon", type=int, help="theorem-7.1: the horizon N to certify")
    p.add_argument("--min-horizon", type=int, metavar="NMAX", help="theorem-7.1: scan N = 1..NMAX, certify the smallest")
    p.add_argument("--no-refine", action="store_true",
                   help="no adaptive grid refinement (default: add points where the verification fails, re-solve)")
    p.add_argument("--sequential-only", action="store_true", help="theorem-3.2: no alternating refinement of F and Z")
    p.add_argument("--max-rounds", type=int, default=6, help="adaptive refinement: at most this many rounds")
    p.add_argument("--proof", action="store_true",
                   help="also prove the conditions over the whole parameter box (cells, interval bounds); "
                        "refinement continues until the proof closes or the budget is spent")
    p.add_argument("--max-cells", type=int, default=200000, help="proof: cell budget")
    p.add_argument("--proof-time", type=float, default=300.0, help="proof: time budget per attempt (s)")
    p.add_argument("--solver", choices=["CLARABEL", "SCS", "BARRIER"],
                   help="LMI solver (default: Clarabel; theorem-7.1: its own log-barrier method)")
    p.add_argument("--plant-parameter", choices=["shared", "independent"],
                   help="theorem-7.1: the plant's rho_k is the first horizon parameter (shared, default) or lifted independently")
    p.add_argument("--factorization", choices=["thesis", "trajectory"], help="theorem-7.1: factorization of the PDQC")
    p.add_argument("--verify-grid", type=int, help="verification grid per axis (default: 3x denser)")
    p.add_argument("--out", help="certificate path (default: MODEL-stem.METHOD.json beside the current folder)")
    p.add_argument("--allow-unverified", action="store_true", help="write the certificate even if it fails verification (marked failed)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


def _options(args, model):
    d = dict(model.synthesis_defaults)
    method = args.method or d.pop("method", None) or ("theorem-5.1" if model.type == "input-output" else "corollary-3.1")
    d.pop("method", None)
    from ..synthesis import METHODS
    if method not in METHODS:
        raise CLIError(f"--method: '{method}' is not one of {', '.join(sorted(METHODS))}")
    opts = {}
    if method in GRID_METHODS:
        for key in ("grid", "basis", "objective", "pmax"):
            if key in d:
                opts[key] = d[key]
        if args.grid is not None:
            if args.grid < 2:
                raise CLIError("--grid: needs at least 2 points per axis")
            opts["grid"] = args.grid
        if args.basis:
            opts["basis"] = args.basis if args.basis in ("constant", "affine") else [s.strip() for s in args.basis.split(",")]
        if args.objective:
            opts["objective"] = args.objective
        if args.pmax is not None:
            opts["pmax"] = args.pmax
        if method in ("theorem-3.2",):
            opts.pop("objective", None)
            opts.pop("pmax", None)
            if args.sequential_only:
                opts["refine"] = False
        if isinstance(opts.get("objective"), str) and opts["objective"] != "pmax":
            try:
                vals = [float(v) for v in opts["objective"].split(",")]
                if len(vals) != 2 or min(vals) <= 0:
                    raise ValueError
            except ValueError:
                raise CLIError(f"--objective: '{opts['objective']}' must be two positive numbers A1,A2 or 'pmax'") from None
    elif method == "theorem-7.1":
        for key in ("horizon", "min_horizon"):
            if key in d:
                opts[key] = d[key]
        if args.horizon is not None:
            opts["horizon"] = args.horizon
            opts.pop("min_horizon", None)
        if args.min_horizon is not None:
            opts["min_horizon"] = args.min_horizon
            opts.pop("horizon", None)
        if "horizon" not in opts and "min_horizon" not in opts:
            opts["min_horizon"] = 20
        for key in ("plant_parameter", "factorization"):
            if getattr(args, key, None):
                opts[key] = getattr(args, key)
    if args.solver:
        if args.solver == "BARRIER" and method != "theorem-7.1":
            raise CLIError("--solver: BARRIER is only for theorem-7.1")
        opts["solver"] = args.solver
    return method, opts


def run(args):
    from .. import certificate as C
    from ..model import load_model
    from ..synthesis import SynthesisError

    say = Progress(args.quiet)
    model = load_model(args.model)
    method, opts = _options(args, model)
    out = args.out or f"{os.path.splitext(os.path.basename(args.model))[0]}.{method}.json"
    if os.path.isdir(out):
        raise CLIError(f"--out: {out} is a folder")
    say(f"{model.summary()}; method {method}; options {opts}")
    from ..certificate.certify import certify
    try:
        proof = {"max_cells": args.max_cells, "time_budget_s": args.proof_time} if args.proof else None
        cert, outcome, rounds = certify(model, method, refine=not args.no_refine, max_rounds=args.max_rounds,
                                        verify_grid=args.verify_grid, progress=say, proof=proof, **opts)
    except SynthesisError as exc:
        print(f"lpvcert synthesize: {exc}", file=sys.stderr)
        if exc.diagnosis:
            print(exc.diagnosis, file=sys.stderr)
        print("nothing was written.", file=sys.stderr)
        return 1
    except (TypeError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    report = cert["verification"]
    verified = report.get("status") in ("verified", "proven")
    if verified or args.allow_unverified:
        C.write(out, cert, allow_unverified=args.allow_unverified)
    summary = {"model": model.name, "method": method, "certificate": out if (verified or args.allow_unverified) else None,
               "verified": verified, "summary": outcome.summary, "refinement": rounds, "verification": {
                   k: report.get(k) for k in ("status", "points", "min_margin", "failed")}}
    if args.json:
        print_json(summary)
    else:
        print(f"{model.name}: {method}, {outcome.summary.get('points', '')} grid points, "
              f"solver {outcome.solver.get('name')} ({outcome.solver.get('status')}), "
              f"{fmt(outcome.summary.get('time_s', 0.0))} s")
        for k, v in outcome.summary.items():
            if k not in ("time_s", "points"):
                print(f"  {k:<18} {fmt(v)}")
        if len(rounds) > 1:
            print("adaptive refinement:")
            for r in rounds:
                print(f"  round {r['round']}: {r['points']} points (+{r['added']}), {r['status']}, "
                      f"min margin {fmt(r['min_margin'])}, objective {fmt(r['objective'])}, {fmt(r['time_s'])} s")
        _print_proof(report)
        print(f"verification: {report.get('status')} on {report.get('points')} points, "
              f"min margin {fmt(report.get('min_margin'))}")
        for line in condition_table(report):
            print(line)
        if verified:
            print(f"certificate written: {out}")
        elif args.allow_unverified:
            print(f"NOT VERIFIED ({', '.join(report.get('failed', []))}); written anyway as failed: {out}")
        else:
            print(f"NOT VERIFIED ({', '.join(report.get('failed', []))}); nothing was written "
                  "(a finer --grid, a richer --basis, or --allow-unverified to inspect it)")
    if args.proof and report.get("status") != "proven":
        return 1
    return 0 if verified else 1


def _print_proof(report):
    pr = report.get("proof")
    if not pr:
        return
    print(f"proof over the box: {pr.get('status')}, {pr.get('cells')} cells ({pr.get('closed')} closed, "
          f"{pr.get('open')} open), worst bound {fmt(pr.get('worst_bound'))}, {fmt(pr.get('time_s'))} s")
    for name, c in (pr.get("conditions") or {}).items():
        if isinstance(c, dict):
            print(f"  {name:<22} {c.get('status', '')}  cells {c.get('cells', '-')}  worst bound {fmt(c.get('worst_bound'))}")
    for cell in (pr.get("open_cells") or [])[:5]:
        print(f"  open cell: {cell}")
