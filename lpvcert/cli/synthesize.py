"""lpvcert synthesize MODEL.toml [--method M] [--out CERT.json] [--grid K] ...

Synthesizes the ingredients, verifies them independently on a denser grid, proves them over the
whole parameter box (refining the synthesis points where the proof stays open), and writes the
certificate atomically when it is proven (or only sampled, with --allow-sampled).  Exit 0
written; 1 infeasible, not verified or not proven (nothing written, with a diagnosis); 2 bad input.
"""
from __future__ import annotations

import os
import sys

from . import CLIError
from ._common import Progress, fmt, print_json, print_verdict
from .options import MAX_SYNTHESIS_POINTS, add_method_options, add_proof_options, integer, method_options, number, proof_budget


def add_parser(sub):
    from .. import methods
    p = sub.add_parser("synthesize", help="synthesize, verify, prove and write a certificate",
                       description="Solve the stability LMIs of a model, verify the result independently, prove "
                                   "it over the whole parameter box and write a certificate (only when proven, or "
                                   "sampled with --allow-sampled).")
    p.add_argument("model", help="model file (TOML)")
    p.add_argument("--method", choices=methods.names(), metavar="M",
                   help=" | ".join(methods.names()) + " (default: the model's [synthesis] method, else the "
                        "first for its type)")
    add_method_options(p)
    p.add_argument("--no-refine", action="store_true",
                   help="no adaptive refinement (default: add points where the verification or the proof fails, re-solve)")
    p.add_argument("--max-rounds", type=integer(0, 50), default=8, help="adaptive refinement: at most this many rounds")
    p.add_argument("--time-budget", type=number(1.0, 86_400.0), default=900.0,
                   help="seconds for synthesis, verification, proof and refinement together (default 900)")
    p.add_argument("--sampled", action="store_true",
                   help="skip the proof: grid check only (the certificate is SAMPLED; needs --allow-sampled to be written)")
    add_proof_options(p)
    p.add_argument("--proof", action="store_true", help="prove over the box (the default; kept for old scripts)")
    p.add_argument("--verify-grid", type=integer(2, 401), help="verification grid per axis (default: 3x denser)")
    p.add_argument("--out", help="certificate path (default: MODEL-stem.METHOD.json in the current folder)")
    p.add_argument("--allow-sampled", action="store_true",
                   help="write a certificate that holds on the verification grid but is not proven (marked SAMPLED)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


def _method(args, model):
    from .. import methods
    d = dict(model.synthesis_defaults)
    name = args.method or d.pop("method", None)
    d.pop("method", None)
    try:
        M = methods.default_for(model) if name is None else methods.get(name)
    except methods.UnknownMethod as exc:
        raise CLIError(f"{args.model}: synthesis.method: {exc}") from None
    if M.model_type != model.type:
        raise CLIError(f"--method {M.name}: is for {M.model_type} models; {args.model} is {model.type}")
    try:
        opts = method_options(args, M, d)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    _check_basis(args, model, opts)
    _check_points(args, model, opts)
    return M, opts


def _check_basis(args, model, opts):
    """A basis word that is neither constant, affine nor a parameter: say which were meant."""
    import difflib
    import re
    b = opts.get("basis")
    src = "--basis" if getattr(args, "opt_basis", None) is not None else f"{args.model}: synthesis.basis"
    if isinstance(b, list) and not b:
        raise CLIError(f"{src}: empty: give constant, affine, or comma-separated expressions in "
                       f"{', '.join(model.parameters) or 'the parameters'}")
    if isinstance(b, list) and len(b) == 1 and re.fullmatch(r"[A-Za-z_]\w*", b[0]) and b[0] not in model.parameters:
        close = difflib.get_close_matches(b[0], ["constant", "affine"] + list(model.parameters), n=1)
        raise CLIError(f"{src}: {b[0][:40]!r} is neither constant, affine nor an expression in the parameters "
                       f"({', '.join(model.parameters) or 'none'})" + (f"; did you mean {close[0]}?" if close else ""))
    if isinstance(b, list):
        from ..model import ModelError
        from ..params import Basis
        try:
            Basis.from_strings(b, list(model.parameters))       # bounded parse, nothing evaluated
        except (ModelError, ValueError) as exc:
            raise CLIError(f"{src}: {exc}") from None


def _check_points(args, model, opts):
    """The synthesis LMIs grow with the grid: at most MAX_SYNTHESIS_POINTS points (what a
    certificate may store, lpvcert.certificate.schema.MAX_GRID_POINTS)."""
    import math
    g = opts.get("grid")
    dim = len(getattr(model, "parameters", []) or [])
    if g is None or not dim:
        return
    src = "--grid" if getattr(args, "opt_grid", None) is not None else f"{args.model}: synthesis.grid"
    ks = list(g) if isinstance(g, (list, tuple)) else [g] * dim
    try:
        total = math.prod(int(k) for k in ks)
    except (TypeError, ValueError):
        raise CLIError(f"{src}: {str(g)[:40]} is not a number of points per axis") from None
    if total > MAX_SYNTHESIS_POINTS:
        raise CLIError(f"{src}: {g} points per axis on {dim} parameter axes are {total} synthesis points; the limit "
                       f"is {MAX_SYNTHESIS_POINTS} (MAX_SYNTHESIS_POINTS): use a coarser grid, the adaptive "
                       "refinement adds points where a condition needs them")


def run(args):
    from ..certificate import check_output
    from ..model import load_model
    from ..pipeline import certify, write
    from ..synthesis import SynthesisError

    say = Progress(args.quiet or args.json)
    model = load_model(args.model)
    M, opts = _method(args, model)
    if args.out is not None and not args.out.strip():
        raise CLIError("--out: empty path")
    out = args.out or f"{os.path.splitext(os.path.basename(args.model))[0]}.{M.name}.json"
    check_output(out, [args.model], "certificate")
    say(f"{model.summary()}; method {M.name}; options "
        + (", ".join(f"{k} = {v}" for k, v in opts.items()) or "defaults"))
    proof = False if args.sampled else (proof_budget(args) or True)
    try:
        res = certify(model, M, refine=not args.no_refine, max_rounds=args.max_rounds, time_budget_s=args.time_budget,
                      verify_grid=args.verify_grid, progress=say, proof=proof, **opts)
    except SynthesisError as exc:
        print(f"lpvcert synthesize: {exc}", file=sys.stderr)
        if exc.diagnosis:
            print(exc.diagnosis, file=sys.stderr)
        print("nothing was written.", file=sys.stderr)
        return 1
    except (TypeError, ValueError) as exc:
        raise CLIError(str(exc)) from None
    verdict, outcome, rounds = res.verdict, res.outcome, res.rounds
    from ..verify import FAILED, PROVEN, SAMPLED
    written = verdict.status == PROVEN or (verdict.status == SAMPLED and args.allow_sampled)
    if written:
        write(out, res, allow_sampled=args.allow_sampled, inputs=[args.model])
    if args.json:
        print_json({"model": model.name, "method": M.name, "certificate": out if written else None,
                    "status": verdict.status, "failed": verdict.failed, "summary": outcome.summary,
                    "refinement": rounds, "verification": {k: verdict.report.get(k) for k in
                                                           ("status", "points", "min_margin", "failed")}})
    else:
        pts = outcome.summary.get("points")
        print(f"{model.name}: {M.name}, " + (f"{fmt(pts)} synthesis points, " if pts is not None else "")
              + f"solver {outcome.solver.get('name')} ({outcome.solver.get('status')}), "
              f"{fmt(outcome.summary.get('time_s', 0.0))} s")
        for k, v in outcome.summary.items():
            if k not in ("time_s", "points"):
                print(f"  {k:<18} {fmt(v)}")
        if len(rounds) > 1:
            print("adaptive refinement:")
            for r in rounds:
                pr = r.get("proof") or {}
                print(f"  round {r['round']}: {r['points']} points (+{r['added']}), {r['status']}, "
                      f"min margin {fmt(r['min_margin'])}, objective {fmt(r['objective'])}"
                      + (f", proof {pr.get('status')} ({fmt(pr.get('open'))} open cells)" if pr else "")
                      + f", {fmt(r['time_s'])} s")
        print_verdict(verdict, sampled_asked=args.sampled)
        if written:
            print(f"certificate written: {out}" + (" (SAMPLED: not proven on the whole box)"
                                                   if verdict.status == SAMPLED else ""))
        elif verdict.status == SAMPLED:
            print("nothing was written: the certificate is only SAMPLED (holds on the grid, not proven on the box); "
                  "--allow-sampled writes it, a finer --grid or a larger --proof-time may prove it")
        else:
            print("nothing was written (a finer --grid, a richer --basis, or another method may help)")
    if verdict.status == FAILED:
        return 1
    if verdict.status == SAMPLED and not (args.allow_sampled or False):
        return 1
    return 0
