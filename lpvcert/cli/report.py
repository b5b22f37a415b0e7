"""lpvcert report CERT.json [--run RUN.json ...] [--format html|pdf] [--out PATH]"""
from __future__ import annotations

import json
import os

from . import CLIError

FORMATS = ("html", "pdf")


def add_parser(sub):
    p = sub.add_parser(
        "report", help="write an HTML or PDF report of a certificate (and its closed-loop runs)",
        description="Write a report of a certificate: a plain-language verdict, the model, method and "
                    "settings, the certified numbers, the verification margins, figures (terminal sets, "
                    "margin maps, closed-loop runs) and provenance. HTML is one self-contained file.")
    p.add_argument("certificate", metavar="CERT.json", help="the certificate file")
    p.add_argument("--run", dest="runs", metavar="RUN.json", action="extend", nargs="+", default=[],
                   help="closed-loop run file(s) written by `lpvcert simulate` (repeatable)")
    p.add_argument("--format", choices=FORMATS, default=None,
                   help="html (default) or pdf; taken from --out's extension when not given")
    p.add_argument("--out", metavar="PATH", default=None,
                   help="output file (default: the certificate's path with .html or .pdf)")
    p.add_argument("--grid", type=int, default=None, metavar="K",
                   help="points per parameter axis of the report's own margin maps (default: about 40x40)")
    p.add_argument("--json", action="store_true", help="print {report, format, status} as JSON")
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
    from ..certificate import read

    if args.grid is not None and args.grid < 2:
        raise CLIError(f"--grid {args.grid}: need at least 2 points per axis")
    fmt = choose_format(args.format, args.out)
    out = args.out or report.default_out(args.certificate, fmt)
    if os.path.isdir(out):
        raise CLIError(f"--out {out}: is a directory (give a file name)")
    cert, _ = read(args.certificate)                     # CertificateError -> exit 2 in main
    try:
        path = report.make(args.certificate, runs=args.runs, fmt=fmt, out=out, grid=args.grid)
    except report.RunError as exc:
        raise CLIError(str(exc)) from None
    except OSError as exc:
        raise CLIError(f"{out}: cannot write the report: {exc.strerror or exc}") from None
    status = (cert.get("verification") or {}).get("status")
    if args.json:
        print(json.dumps({"report": path, "format": fmt, "status": status}))
    else:
        print(f"wrote {path} ({fmt}; certificate {status})")
    return 0
