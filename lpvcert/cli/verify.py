"""lpvcert verify CERT.json [--grid K] [--json]

Exit 0 verified, 1 not verified (and what failed), 2 bad input.
"""
from __future__ import annotations

from ._common import condition_table, fmt, print_json


def add_parser(sub):
    p = sub.add_parser("verify", help="re-check a certificate without trusting the solver",
                       description="Re-evaluate every certified condition in numpy on a grid denser than the "
                                   "synthesis grid; exit 0 verified, 1 not verified, 2 bad input.")
    p.add_argument("certificate", help="certificate file (JSON)")
    p.add_argument("--grid", type=int, help="verification points per parameter axis (default: 3x the synthesis grid)")
    p.add_argument("--proof", action="store_true",
                   help="prove the conditions over the whole parameter box (exit 0 only when proven)")
    p.add_argument("--max-cells", type=int, default=200000, help="proof: cell budget")
    p.add_argument("--proof-time", type=float, default=300.0, help="proof: time budget (s)")
    p.add_argument("--json", action="store_true", help="print the verification report as JSON")
    return p


def run(args):
    from .. import certificate as C
    from ..verify import verify_certificate
    from . import CLIError

    if args.grid is not None and args.grid < 2:
        raise CLIError("--grid: needs at least 2 points per axis")
    failed_checks = []
    try:
        cert, model = C.read(args.certificate)
    except C.ModelHashMismatch as exc:
        # not verified: say so, and show what the changed model does to the conditions
        failed_checks.append(("model.sha256", str(exc)))
        cert, model = exc.cert, exc.model
    report = verify_certificate(cert, model, grid=args.grid)
    if args.proof:
        from ..verify.proof import attach_proof, prove
        report = attach_proof(report, prove(cert, model, max_cells=args.max_cells, time_budget_s=args.proof_time))
    if failed_checks:
        report = dict(report)
        report["status"] = "failed"
        report["failed"] = ["model.sha256"] + list(report.get("failed", []))
    ok = report.get("status") in ("verified", "proven") and (not args.proof or report.get("status") == "proven")
    if args.json:
        print_json({"certificate": args.certificate, "method": cert.get("method"), "verified": ok,
                    "hash_check": None if not failed_checks else failed_checks[0][1], "report": report})
    else:
        print(f"{args.certificate}: {cert.get('method')} certificate of model '{model.name}'")
        for name, msg in failed_checks:
            print(f"  {name}: FAILED: {msg}")
        from .synthesize import _print_proof
        _print_proof(report)
        print(f"verification: {report.get('status')} on {report.get('points')} points, "
              f"min margin {fmt(report.get('min_margin'))}")
        for line in condition_table(report):
            print(line)
        if not ok and report.get("status") in ("verified",) and args.proof:
            pr = report.get("proof") or {}
            bad = [k for k, c in (pr.get("conditions") or {}).items() if isinstance(c, dict)
                   and c.get("status") not in ("proven", "implied", "not_applicable")]
            print(f"NOT PROVEN: verified on the grid, but the proof left {pr.get('open')} cells open "
                  f"({', '.join(bad) or 'budget'}); refine with `lpvcert synthesize MODEL --proof`")
        elif not ok:
            print(f"NOT VERIFIED: failed checks: {', '.join(report.get('failed', [])) or 'unknown'}")
    return 0 if ok else 1
