"""Shared bits of the subcommands: progress display, number formatting, the verdict summary."""
from __future__ import annotations

import re
import sys
import time


class Progress:
    """Progress lines on stderr with elapsed time (silent with --quiet).

    ``progress(text)`` prints a line; ``progress(text, fraction=f)`` (0 < f <= 1, the fraction
    of the current task done) or a text ending in ``[k/n]`` (k of n steps done, e.g. the
    Theorem 7.1 horizon scan) adds the percentage and an ETA.  A task starts at its first
    fractional line (or when the fraction drops).  Lines are for people: raw Python reprs
    (dicts, None) and long decimals are rewritten, numbers to 4 significant digits."""

    _STEP = re.compile(r"\s*\[(\d+)/(\d+)\]\s*$")

    def __init__(self, quiet=False):
        self.quiet, self.t0 = quiet, time.perf_counter()
        self.task_t0, self.last_fraction, self._prev_t = None, None, None

    def __call__(self, text, fraction=None):
        text = str(text) if isinstance(text, str) else fmt(text)
        m = self._STEP.search(text)
        if fraction is None and m and int(m.group(2)) > 0:
            fraction = int(m.group(1)) / int(m.group(2))
            text = text[:m.start()] + f" ({m.group(1)} of {m.group(2)})"
        line = people(text) + self._eta(fraction)
        if not self.quiet:
            print(f"[{time.perf_counter() - self.t0:7.1f} s] {line}", file=sys.stderr, flush=True)
        self._prev_t = time.perf_counter()
        return line

    def _eta(self, fraction):
        now = time.perf_counter()
        if fraction is None:
            return ""
        f = min(max(float(fraction), 0.0), 1.0)
        if self.task_t0 is None or self.last_fraction is None or f < self.last_fraction:
            self.task_t0 = self._prev_t or self.t0              # the task began after the line before
        self.last_fraction = f
        spent = now - self.task_t0
        if f >= 1.0:
            self.task_t0, self.last_fraction = None, None
            return f"  (100 %, {duration(spent)})"
        if f <= 0.0:
            return "  (0 %)"
        return f"  ({100 * f:.0f} %, ETA {duration(spent * (1 - f) / f)})"


def duration(s):
    """Seconds for people: 4.2 s, 3 min 10 s, 1 h 05 min."""
    s = float(s)
    if s < 60:
        return f"{s:.2g} s" if s < 10 else f"{s:.0f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(s % 60):02d} s"
    return f"{int(s // 3600)} h {int(s % 3600 // 60):02d} min"


_DICT = re.compile(r"\{('[^'{}]*'|\"[^\"{}]*\"|[^{}'\"]+)?(\s*:\s*[^{}]*)?\}")
_LONG = re.compile(r"(?<![\w.])-?\d+\.\d{5,}(?:e[-+]?\d+)?(?![\w.])|(?<![\w.])-?\d+(?:\.\d+)?e[-+]?\d+(?![\w.])")


def people(text):
    """A console line for people: {'a': 1, 'b': 2} -> a 1, b 2; None -> -; 0.12345678 -> 0.1235."""
    def d(m):
        try:
            import ast
            obj = ast.literal_eval(m.group(0))
        except (ValueError, SyntaxError):
            return m.group(0)
        return fmt(obj) if isinstance(obj, dict) else m.group(0)
    text = _DICT.sub(d, text)
    text = re.sub(r"\bNone\b", "-", text)
    return _LONG.sub(lambda m: fmt(float(m.group(0))), text)


def fmt(v):
    """A number for people: 4 significant digits; lists of numbers likewise."""
    if isinstance(v, bool) or v is None:
        return "-" if v is None else str(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)) and all(isinstance(x, (int, float)) for x in v):
        return "[" + ", ".join(fmt(float(x)) if isinstance(x, float) else str(x) for x in v) + "]"
    if isinstance(v, dict):
        return ", ".join(f"{k} {fmt(x)}" for k, x in v.items())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(fmt(x) for x in v) + "]"
    return str(v)


def where_text(where):
    """'at rho = [..]' (and rho+ / x) from a verification 'where' entry, for people."""
    if not isinstance(where, dict) or not where:
        return ""
    parts = []
    for key in ("rho", "rho_next", "x", "r", "N"):
        if where.get(key) is not None:
            parts.append(f"{key} = {fmt(where[key])}")
    return ("  at " + ", ".join(parts)) if parts else ""


def print_json(obj):
    from ..certificate import dumps
    print(dumps(obj))


def condition_table(report):
    """Lines 'name  margin  ok  where' for a verification report."""
    lines = []
    conds = report.get("conditions", {})
    width = max([len(k) for k in conds] + [9])
    for name, c in conds.items():
        if not isinstance(c, dict):
            continue
        if c.get("applicable") is False or c.get("ok") is None:
            why = c.get("note") or c.get("reason") or "not needed"
            lines.append(f"  {name:<{width}}  {'-':>17}  not needed: {str(why)[:80]}")
            continue
        mark = "ok" if c.get("ok") else "FAILED"
        mm = c.get("min_margin")
        lines.append(f"  {name:<{width}}  margin {fmt(mm):>10}  {mark}{where_text(c.get('where'))}")
    return lines


def print_proof(report):
    pr = report.get("proof")
    if not isinstance(pr, dict):
        return
    if pr.get("supported") is False or "cells" not in pr:
        print(f"proof over the box: not available ({'; '.join(pr.get('notes') or []) or 'not covered'})")
        return
    budget = pr.get("budget") or {}
    print(f"proof over the box: {pr.get('status')}, {fmt(pr.get('cells'))} cells ({fmt(pr.get('closed'))} closed, "
          f"{fmt(pr.get('open'))} open), worst bound {fmt(pr.get('worst_bound'))}, {fmt(pr.get('time_s'))} s"
          + (" (budget spent)" if budget.get("exhausted") else ""))
    for name, c in (pr.get("conditions") or {}).items():
        if isinstance(c, dict):
            print(f"  {name:<22} {c.get('status', '')}  cells {fmt(c.get('cells'))}  worst bound {fmt(c.get('worst_bound'))}")
    for cell in (pr.get("open_cells") or [])[:3]:
        box = cell.get("rho")
        print(f"  open cell: {cell.get('condition')} bound {fmt(cell.get('bound'))}"
              + (f" on rho in {' x '.join(fmt(iv) for iv in box)}" if box else ""))


def print_verdict(verdict, sampled_asked=False):
    """The same summary for every method and command: headline, proof, grid conditions."""
    rep = verdict.report
    if verdict.status == "proven":
        head = "PROVEN: every condition holds on the whole parameter box"
    elif verdict.status == "sampled":
        head = ("SAMPLED: every condition holds on the verification grid; not proven on the whole box"
                + ("" if sampled_asked else " (the proof did not close)"))
    else:
        head = f"NOT VERIFIED: failed {', '.join(verdict.failed) or 'unknown'}"
    if rep.get("hash_check"):
        print(f"  model.sha256: FAILED: {rep['hash_check']}")
    print_proof(rep)
    print(f"grid check: {fmt(rep.get('points'))} points"
          + (f", {fmt(rep.get('pairs'))} rate pairs" if rep.get("pairs") else "")
          + f", min margin {fmt(rep.get('min_margin'))}")
    for line in condition_table(rep):
        print(line)
    print(f"verdict: {head}")
