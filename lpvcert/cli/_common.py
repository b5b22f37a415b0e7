"""Shared bits of the subcommands: progress display, number formatting, the verdict summary."""
from __future__ import annotations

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
    """A number for people: 4 significant digits; lists of numbers likewise."""
    if isinstance(v, bool) or v is None:
        return "-" if v is None else str(v)
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)) and all(isinstance(x, (int, float)) for x in v):
        return "[" + ", ".join(fmt(float(x)) if isinstance(x, float) else str(x) for x in v) + "]"
    if isinstance(v, dict):
        return ", ".join(f"{k} {fmt(x)}" for k, x in v.items())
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
