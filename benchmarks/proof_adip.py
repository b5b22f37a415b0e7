"""ADIP (Section 3.5.1, Corollary 3.1): what `lpvcert synthesize examples/adip.toml --method
corollary-3.1 --basis B` does (the model file's [synthesis] defaults, the proof on, adaptive
refinement until proven or a budget is spent), timed per phase, for both bases in one run.

    python benchmarks/proof_adip.py [--basis constant,affine] [--margin 1e-4,1e-3] [--out results.json]
                                    [--objective A1,A2|thesis] [--bound-margin B] [--grid K] [--time 900]

(the margin trade-off of lpvcert/synthesis/corollary_3_1.py:
    python benchmarks/proof_adip.py --objective thesis --margin 1e-5,1e-4,1e-3,2e-3,3e-3,5e-3)

Prints one row per (basis, margin): refinement rounds, final synthesis points, synthesis wall
(and CPU) seconds summed over the rounds, verification (grid check + proof) seconds, proof
seconds and cells of the last round, its worst bound (a lower bound of lambda_min of the
unit-diagonal-scaled condition matrices, i.e. relative to their scale), the outcome, the
objective, alpha, the terminal-set volume and the total wall and CPU time; then the rounds.
The issue's target: each basis proven in under 3 minutes on 2 cores.  The machine's load
(uptime) is printed: on a shared machine the wall times are noisy, CPU times less so.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


THESIS_OBJECTIVE = {"constant": "0.5,1e4", "affine": "5,1e4"}     # Section 3.5.1 (Remark 3.7 weights)


def fmt(v, spec=".3g"):
    if v is None:
        return "-"
    if isinstance(v, int) and not isinstance(v, bool):
        return str(v)
    return format(v, spec) if isinstance(v, float) else str(v)


def load():
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "-"


def run(basis, margin=None, objective=None, grid=None, budget=900.0, verbose=False, bound_margin=None):
    from lpvcert import methods
    from lpvcert.model import load_model
    from lpvcert.pipeline import certify

    model = load_model(os.path.join(ROOT, "examples", "adip.toml"))
    M = methods.get("corollary-3.1")
    opts = {k: v for k, v in model.synthesis_defaults.items() if k in M.options}     # as the CLI
    opts["basis"] = basis
    if margin is not None:
        opts["margin"] = margin
    if objective is not None:
        opts["objective"] = objective
    if bound_margin is not None:
        opts["bound_margin"] = bound_margin
    if grid is not None:
        opts["grid"] = grid
    t0, c0 = time.perf_counter(), time.process_time()
    say = (lambda s: print(f"    [{time.perf_counter() - t0:6.1f} s] {s}", flush=True)) if verbose else None
    res = certify(model, M, time_budget_s=budget, progress=say, **opts)
    total, cpu = time.perf_counter() - t0, time.process_time() - c0
    rounds = res.rounds
    tm = [r.get("timing") or {} for r in rounds]
    last = rounds[-1].get("proof") or {}
    r = res.outcome.result
    pc = (res.verdict.report.get("proof") or {}).get("conditions") or {}
    return {"basis": basis, "margin": res.cert["settings"].get("margin"),
            "bound_margin": res.cert["settings"].get("bound_margin"), "status": res.status,
            "rounds": len(rounds) - 1, "points": rounds[-1]["points"],
            "synthesis_s": sum(t.get("synthesis_s", 0.0) for t in tm),
            "synthesis_cpu_s": sum(t.get("synthesis_cpu_s", 0.0) for t in tm),
            "verify_s": sum(t.get("verify_s", 0.0) for t in tm),
            "proof_s": sum(t.get("proof_s", 0.0) for t in tm),
            "proof_cells": last.get("cells"), "proof_s_last": last.get("time_s"),
            "worst_bound": last.get("worst_bound"), "objective": r.get("objective_value"),
            "alpha": r.get("alpha"), "volume": r.get("volume_min"), "sigma_max_P": r.get("sigma_max_P"),
            "total_s": total, "cpu_s": cpu, "load": load(), "per_round": rounds,
            "proof_conditions": {k: c.get("worst_bound") for k, c in pc.items() if c.get("worst_bound") is not None}}


HEAD = (f"{'basis':<9}{'margin':>8}{'status':>9}{'rounds':>7}{'points':>7}{'synth s':>9}{'(cpu)':>7}"
        f"{'verify s':>9}{'proof s':>8}{'cells':>7}{'worst bound':>12}{'objective':>11}{'alpha':>8}"
        f"{'volume':>9}{'total s':>8}{'(cpu)':>7}")


def row(x):
    return (f"{x['basis']:<9}{fmt(x['margin'], '.0e'):>8}{x['status']:>9}{x['rounds']:>7}{x['points']:>7}"
            f"{x['synthesis_s']:>9.1f}{x['synthesis_cpu_s']:>7.1f}{x['verify_s']:>9.1f}{x['proof_s']:>8.1f}"
            f"{fmt(x['proof_cells']):>7}{fmt(x['worst_bound']):>12}{fmt(x['objective'], '.5g'):>11}"
            f"{fmt(x['alpha'], '.4g'):>8}{fmt(x['volume'], '.4g'):>9}{x['total_s']:>8.1f}{x['cpu_s']:>7.1f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--basis", default="constant,affine")
    ap.add_argument("--margin", default="", help="comma-separated decrease margins (default: the synthesis default)")
    ap.add_argument("--objective", help="A1,A2, or 'thesis' for Section 3.5.1's (constant 0.5,1e4; affine 5,1e4) "
                                        "(default: the model file's)")
    ap.add_argument("--bound-margin", type=float, help="shrink of the input/state bounds (default: the synthesis default)")
    ap.add_argument("--grid", type=int, help="starting grid (default: the model file's)")
    ap.add_argument("--time", type=float, default=900.0, help="time budget per run (s), as the CLI's --time-budget")
    ap.add_argument("--verbose", action="store_true", help="progress lines")
    ap.add_argument("--out", help="write the results as JSON")
    args = ap.parse_args(argv)
    margins = [float(v) for v in args.margin.split(",") if v.strip()] or [None]
    print(f"load average at start: {load()} ({os.cpu_count()} cores)")
    results = []
    for b in args.basis.split(","):
        for mg in margins:
            obj = THESIS_OBJECTIVE.get(b.strip()) if args.objective == "thesis" else args.objective
            x = run(b.strip(), mg, obj, args.grid, args.time, args.verbose, args.bound_margin)
            results.append(x)
            if args.verbose:
                print(HEAD + "\n" + row(x), flush=True)
    print(f"\nload average at end: {load()}")
    print(HEAD)
    for x in results:
        print(row(x))
    print("\nrounds (points +added, status, proof cells/open/worst bound, synthesis s, verify s):")
    for x in results:
        print(f"  {x['basis']} margin {fmt(x['margin'], '.0e')} (bound margin {fmt(x['bound_margin'], '.0e')}; "
              f"load at end {x['load']}); proof worst bound per condition: "
              + ", ".join(f"{k} {fmt(v)}" for k, v in x["proof_conditions"].items()))
        for r in x["per_round"]:
            p, t = r.get("proof") or {}, r.get("timing") or {}
            print(f"    {r['round']}: {r['points']} (+{r['added']}) {r['status']:<8} "
                  f"proof {fmt(p.get('cells'))}/{fmt(p.get('open'))}/{fmt(p.get('worst_bound'))}  "
                  f"synthesis {t.get('synthesis_s', 0):.1f} s, verify {t.get('verify_s', 0):.1f} s")
    if args.out:
        from lpvcert.certificate import dumps
        with open(args.out, "w") as fh:
            fh.write(dumps(results) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
