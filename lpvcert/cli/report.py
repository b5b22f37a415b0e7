"""lpvcert report CERT.json [--run RUN.json ...] [--format html|pdf] [--out PATH] [--sampled]

The report verifies the certificate now and headlines today's verdict (never the stored one).
Exit 0 when the certificate is proven (with --sampled: holds on the grid), 1 when the report
was written but the certificate does not verify (or is not proven), 2 on bad input.
"""
from __future__ import annotations

import json
import os

from . import CLIError
from ._common import Progress
from .options import grid_arg

FORMATS = ("html", "pdf")


def add_parser(sub):
    p = sub.add_parser(
        "report", help="write an HTML or PDF report of a certificate (and its closed-loop runs)",
        description="Verify a certificate now and write its report: a plain-language verdict (today's), the "
                    "model, method and settings, the certified numbers, the verification margins, figures "
                    "(terminal sets, margin maps, closed-loop runs) and provenance. HTML is one self-contained file.")
    p.add_argument("certificate", metavar="CERT.json", help="the certificate file")
    p.add_argument("--run", dest="runs", metavar="RUN.json", action="extend", nargs="+", default=[],
                   help="closed-loop run file(s) written by `lpvcert simulate` (repeatable)")
    p.add_argument("--campaign", metavar="RESULTS.csv", default=None,
                   help="attach a campaign of this certificate (`lpvcert campaign`): its tables and figure")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="html (default) or pdf; taken from --out's extension when not given")
    p.add_argument("--out", metavar="PATH", default=None,
                   help="output file (default: the certificate's path with .html or .pdf)")
    p.add_argument("--grid", type=grid_arg, default=None, metavar="K",
                   help="points per parameter axis of the report's own margin maps (default: about 40x40)")
    p.add_argument("--sampled", action="store_true", help="verify on the grid only (default: also prove)")
    p.add_argument("--json", action="store_true", help="print {report, format, status} as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    return p


def choose_format(fmt, out):
    ext = os.path.splitext(out)[1].lstrip(".").lower() if out else ""
    if fmt is None:
        return ext if ext in FORMATS else "html"
    if ext in FORMATS and ext != fmt:
        raise CLIError(f"--out {out}: the extension .{ext} does not match --format {fmt}")
    return fmt


def run(args):
    from .. import report
    from ..verify import PROVEN, SAMPLED

    if args.out is not None and not args.out.strip():
        raise CLIError("--out: empty path")
    fmt = choose_format(args.format, args.out)
    out = args.out or report.default_out(args.certificate, fmt)
    path, verdict = report.make_with_verdict(args.certificate, runs=args.runs, fmt=fmt, out=out, grid=args.grid,
                                prove=not args.sampled, progress=Progress(args.quiet or args.json),
                                campaign=args.campaign)
    ok = verdict.status == PROVEN or (args.sampled and verdict.status == SAMPLED)
    if args.json:
        print(json.dumps({"report": path, "format": fmt, "status": verdict.status, "failed": verdict.failed}))
    else:
        word = {"proven": "PROVEN", "sampled": "SAMPLED (not proven)", "failed": "NOT VERIFIED"}[verdict.status]
        print(f"wrote {path} ({fmt}); certificate verified now: {word}"
              + (f" (failed: {', '.join(verdict.failed)})" if verdict.failed else ""))
    return 0 if ok else 1
