"""Shared bits of the subcommands: progress display, number formatting, JSON output."""
from __future__ import annotations

import json
import sys
import time


class Progress:
    """Progress lines on stderr with elapsed time (silent with --quiet)."""

    def __init__(self, quiet=False):
        self.quiet, self.t0 = quiet, time.perf_counter()

    def __call__(self, text):
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:7.1f} s] {text}", file=sys.stderr, flush=True)


def fmt(v):
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def print_json(obj):
    from ..certificate import dumps
    print(dumps(obj))


def condition_table(report):
    """Lines 'name  margin  ok  where' for a verification report."""
    lines = []
    conds = report.get("conditions", {})
    width = max([len(k) for k in conds] + [9])
    for name, c in conds.items():
        mark = "ok" if c.get("ok") else ("n/a" if c.get("ok") is None else "FAILED")
        where = c.get("where")
        w = "" if where is None else f"  at {json.dumps(where)}"
        mm = c.get("min_margin")
        lines.append(f"  {name:<{width}}  margin {fmt(mm) if mm is not None else '-':>10}  {mark}{w}")
    return lines
