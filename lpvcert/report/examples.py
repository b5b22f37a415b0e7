"""Regenerate the reports of all certificates in a folder:

    python -m lpvcert.report.examples [--certificates certificates] [--runs runs]
                                      [--reports reports] [--formats html,pdf]

(`bash reports/make_reports.sh` runs this from the repository root.)  Every *.json in the
certificates folder with the certificate schema gets reports/<name>.html and .pdf; closed-loop
run files (schema lpvcert.run/1, in the certificates or runs folder) are attached to the
certificate whose file sha256 they record.  reports/index.html lists them all.
"""
from __future__ import annotations

import argparse
import glob
import html
import json
import os
import sys

from ..certificate import RUN_SCHEMA, SCHEMA, CertificateError, atomic_write_text, file_sha256


def _schema(path):
    try:
        with open(path) as fh:
            return json.load(fh).get("schema")
    except (OSError, ValueError, AttributeError):
        return None


def find(cert_dir, run_dirs):
    """[(certificate path, [run paths])] sorted by name."""
    files = sorted(glob.glob(os.path.join(cert_dir, "*.json")))
    certs = [f for f in files if _schema(f) == SCHEMA]
    runs = {}
    for d in [cert_dir] + list(run_dirs):
        for f in sorted(glob.glob(os.path.join(d, "**", "*.json"), recursive=True)):
            if _schema(f) == RUN_SCHEMA:
                with open(f) as fh:
                    runs.setdefault(json.load(fh).get("certificate"), []).append(f)
    return [(c, sorted(set(runs.get(file_sha256(c), [])))) for c in certs]


def index_page(rows):
    items = "".join(
        f"<tr><td>{html.escape(name)}</td><td>{html.escape(method)}</td><td>{html.escape(status)}</td>"
        f"<td>{' '.join(f'<a href={chr(34)}{html.escape(os.path.basename(p))}{chr(34)}>{fmt}</a>' for fmt, p in outs)}"
        f"</td></tr>" for name, method, status, outs in rows)
    return ("<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\"><link rel=\"icon\" href=\"data:,\">"
            "<title>lpvcert example reports</title><style>body{font-family:system-ui,sans-serif;margin:1rem auto;"
            "max-width:50rem;padding:0 1rem}table{border-collapse:collapse;width:100%}td,th{text-align:left;"
            "padding:.3rem .5rem;border-bottom:1px solid #ddd}</style></head><body><h1>lpvcert example reports</h1>"
            "<p>Regenerate with <code>bash reports/make_reports.sh</code>.</p><table><thead><tr><th>certificate</th>"
            f"<th>method</th><th>status</th><th>report</th></tr></thead><tbody>{items}</tbody></table></body></html>\n")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m lpvcert.report.examples", description=__doc__.split("\n\n")[0])
    ap.add_argument("--certificates", default="certificates")
    ap.add_argument("--runs", action="append", default=None, help="folder(s) with run files (default: runs)")
    ap.add_argument("--reports", default="reports")
    ap.add_argument("--formats", default="html,pdf")
    args = ap.parse_args(argv)
    from . import make
    formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    bad = [f for f in formats if f not in ("html", "pdf")]
    if bad:
        print(f"--formats: unknown format(s) {', '.join(bad)}", file=sys.stderr)
        return 2
    found = find(args.certificates, args.runs if args.runs is not None else ["runs"])
    if not found:
        print(f"no certificates in {args.certificates}/", file=sys.stderr)
    rows, failures = [], 0
    for cert, runs in found:
        stem = os.path.splitext(os.path.basename(cert))[0]
        outs = []
        try:
            for fmt in formats:
                out = make(cert, runs=runs, fmt=fmt, out=os.path.join(args.reports, f"{stem}.{fmt}"))
                outs.append((fmt, out))
                print(f"{cert} -> {out}" + (f" (with {len(runs)} run(s))" if runs else ""))
        except (CertificateError, ValueError, OSError) as exc:
            failures += 1
            print(f"{cert}: {exc}", file=sys.stderr)
            continue
        with open(cert) as fh:
            c = json.load(fh)
        rows.append((stem, c.get("method", "?"), str((c.get("verification") or {}).get("status")), outs))
    if rows:
        os.makedirs(args.reports, exist_ok=True)
        atomic_write_text(os.path.join(args.reports, "index.html"), index_page(rows))
        os.chmod(os.path.join(args.reports, "index.html"), 0o644)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
