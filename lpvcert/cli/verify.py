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
    if failed_checks:
        report = dict(report)
        report["status"] = "failed"
        report["failed"] = ["model.sha256"] + list(report.get("failed", []))
    ok = report.get("status") in ("verified", "proven")
    if args.json:
        print_json({"certificate": args.certificate, "method": cert.get("method"), "verified": ok,
                    "hash_check": None if not failed_checks else failed_checks[0][1], "report": report})
    else:
        print(f"{args.certificate}: {cert.get('method')} certificate of model '{model.name}'")
        for name, msg in failed_checks:
            print(f"  {name}: FAILED: {msg}")
        print(f"verification: {report.get('status')} on {report.get('points')} points, "
              f"min margin {fmt(report.get('min_margin'))}")
        for line in condition_table(report):
            print(line)
        if not ok:
            print(f"NOT VERIFIED: failed checks: {', '.join(report.get('failed', [])) or 'unknown'}")
    return 0 if ok else 1
