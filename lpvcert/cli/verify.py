"""lpvcert verify CERT.json [--sampled] [--grid K] [--json]

Re-checks a certificate now, without trusting the solver or the file: the dense-grid check and,
by default, the proof over the whole parameter box.  Exit 0 when it verifies (proven; with
--sampled: holds on the grid), 1 when it does not (or is not proven), 2 on bad input.
"""
from __future__ import annotations

from ._common import Progress, print_json, print_verdict
from .options import add_proof_options, grid_arg, proof_budget


def add_parser(sub):
    p = sub.add_parser("verify", help="re-check a certificate without trusting the solver or the file",
                       description="Re-evaluate every certified condition in numpy on a grid denser than the "
                                   "synthesis grid and prove them over the whole parameter box; exit 0 proven "
                                   "(with --sampled: holds on the grid), 1 not verified or not proven, 2 bad input.")
    p.add_argument("certificate", help="certificate file (JSON)")
    p.add_argument("--grid", type=grid_arg, help="verification points per parameter axis (default: 3x the synthesis grid)")
    p.add_argument("--sampled", action="store_true",
                   help="the grid check only (quick; the verdict is at best 'sampled' and exits 0 when it holds)")
    add_proof_options(p)
    p.add_argument("--proof", action="store_true", help="prove over the box (the default; kept for old scripts)")
    p.add_argument("--json", action="store_true", help="print the verdict as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


def run(args):
    from .. import methods

    say = Progress(args.quiet or args.json)
    verdict = methods.verify_file(args.certificate, grid=args.grid, prove=not args.sampled,
                                  proof_budget=proof_budget(args), progress=say)
    from ..verify import PROVEN, SAMPLED
    ok = verdict.status == PROVEN or (args.sampled and verdict.status == SAMPLED)
    cert = verdict.certificate
    if args.json:
        print_json({"certificate": args.certificate, "method": cert.method, "status": verdict.status,
                    "verified": ok, "failed": verdict.failed, "report": verdict.report})
    else:
        print(f"{args.certificate}: {cert.method} certificate of model '{cert.model_name}'")
        print_verdict(verdict, sampled_asked=args.sampled)
    return 0 if ok else 1
