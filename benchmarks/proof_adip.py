"""ADIP (Section 3.5.1, Corollary 3.1 with the Remark 3.7 objective): from a 9x9 starting grid,
adaptive refinement until the certificate verifies on the dense grid and the proof over the
whole box (lpvcert.verify.proof) closes; then the proof alone on the final certificate.

    python benchmarks/proof_adip.py [--basis constant,affine] [--grid 9] [--out results.json]
                                    [--max-cells 200000] [--proof-time 300] [--time 3600]

Prints per refinement round: points (added), grid status, worst grid margin (and condition),
objective, the proof's outcome (cells, open cells, worst bound), wall time; then the proof of
the final certificate (cells, time, outcome, per condition).  The issue's target: the constant
certificate proven in under 5 minutes on a 2-core machine.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

OBJECTIVE = {"constant": [0.5, 1e4], "affine": [5.0, 1e4]}   # Section 3.5.1


def fmt(v, spec=".3g"):
    if v is None:
        return "-"
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return format(v, spec) if isinstance(v, float) else str(v)


def run(basis, grid, max_cells, proof_time, budget):
    from lpvcert.pipeline import certify
    from lpvcert.model import load_model
    from lpvcert.verify.proof import prove

    model = load_model(os.path.join(ROOT, "examples", "adip.toml"))
    t0 = time.perf_counter()
    cert, outcome, rounds = certify(model, "corollary-3.1", grid=grid, basis=basis, objective=OBJECTIVE[basis],
                                    proof={"max_cells": max_cells, "time_budget_s": proof_time},
                                    max_rounds=10, max_points=5000, time_budget_s=budget)
    total = time.perf_counter() - t0
    print(f"\nADIP, {basis} ingredients, {grid}x{grid} start: {total:.1f} s in all")
    print(f"{'round':>5} {'points':>7} {'added':>6} {'grid':>9} {'min margin':>11} {'(condition)':<16}"
          f"{'objective':>12} {'proof':>8} {'cells':>7} {'open':>6} {'worst bound':>12} {'t [s]':>7}")
    for r in rounds:
        p = r.get("proof") or {}
        print(f"{r['round']:>5} {r['points']:>7} {r['added']:>6} {r['status']:>9} {fmt(r['min_margin']):>11} "
              f"{'(' + str(r['worst_condition']) + ')':<16}{fmt(r['objective']):>12} {fmt('skipped' if p.get('skipped') else p.get('status')):>8} "
              f"{fmt(p.get('cells')):>7} {fmt(p.get('open')):>6} {fmt(p.get('worst_bound')):>12} {r['time_s']:>7.1f}")
    final = prove(cert, model, max_cells=max_cells, time_budget_s=proof_time)
    print(f"proof of the final certificate: {final['status']}, {final['cells']} cells "
          f"({final['closed']} closed, {final['open']} open), {final['time_s']:.1f} s, "
          f"worst bound {fmt(final['worst_bound'])}")
    for name, c in final["conditions"].items():
        print(f"  {name:<17} {c['status']:<15} cells {c.get('cells', 0):>7}  worst bound {fmt(c.get('worst_bound'))}")
    return {"basis": basis, "grid": grid, "total_s": total, "status": cert["verification"]["status"],
            "rounds": rounds, "proof": {k: final[k] for k in ("status", "cells", "closed", "open", "worst_bound", "time_s")},
            "conditions": {k: {"status": c["status"], "cells": c.get("cells", 0), "worst_bound": c.get("worst_bound")}
                           for k, c in final["conditions"].items()}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--basis", default="constant,affine")
    ap.add_argument("--grid", type=int, default=9)
    ap.add_argument("--max-cells", type=int, default=200_000)
    ap.add_argument("--proof-time", type=float, default=300.0)
    ap.add_argument("--time", type=float, default=3600.0, help="refinement budget per basis (s)")
    ap.add_argument("--out", help="write the results as JSON")
    args = ap.parse_args(argv)
    results = [run(b.strip(), args.grid, args.max_cells, args.proof_time, args.time) for b in args.basis.split(",")]
    if args.out:
        from lpvcert.certificate import dumps
        with open(args.out, "w") as fh:
            fh.write(dumps(results) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
