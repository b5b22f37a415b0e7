"""Time and peak memory of ADIP Corollary 3.1 synthesis (affine in rho, rate pairs) vs grid size.

    python benchmarks/synthesis_scaling.py [--grids 5,9,15,25] [--peer-max 9]
    python benchmarks/synthesis_scaling.py --theorem-3-2 [--cases example_3_2:constant:5,adip:affine:9]

With --theorem-3-2: Theorem 3.2 (the whole route: step 1, the terminal region problem, the
refinement passes) assembled natively against its cvxpy path (theorem_3_2.NATIVE = False) in the
same run, each in a fresh subprocess; CPU time of the synthesis call (time.process_time; the
solvers run single-threaded in the calling thread), wall time, the resulting volume and the
solver steps' backends and statuses.

Each measurement runs in a fresh subprocess (peak RSS from getrusage includes the Rust solver's
memory, which tracemalloc would miss).  The peer, in the same run, is the same LMI problem
(3.16) written the usual way with cvxpy (one bmat per grid point and rate pair) and solved by
Clarabel through cvxpy: the ratio shows what the vectorized conic assembly buys.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = r"""
import json, resource, sys, time
sys.path.insert(0, {root!r})
import numpy as np
from lpvcert.model import load_model
m = load_model({model!r})
k, which = {k}, {which!r}
t0 = time.perf_counter()
if which == "lpvcert":
    from lpvcert.methods import synthesize
    out = synthesize(m, "corollary-3.1", grid=k, basis="affine", objective="5,1e4")
    res = dict(objective=out.result["objective_value"], pairs=out.summary["pairs"], status=out.solver["status"],
               solve_s=out.solver["time_s"], build_s=out.solver["build_time_s"])
else:
    import cvxpy as cp
    from lpvcert.params import grid, make_basis, param_box, rate_pairs
    from lpvcert.synthesis._lmi import chol_factor, scaling
    box = param_box(m); pts = grid(box, k); bas = make_basis("affine", m.parameters, box)
    rho, rn, idx = rate_pairs(pts, box, m.rate_set)
    tx, tu = scaling(m, box.center); Tx, Tu = np.diag(tx), np.diag(tu)
    A, B = m.AB(pts); As = A / tx[None, :, None] * tx[None, None, :]; Bs = B / tx[None, :, None] * tu[None, None, :]
    L = chol_factor(m.Q) @ Tx; Rh = np.linalg.cholesky(m.R).T @ Tu; umax = m.symmetric_input_bounds() / tu
    xbar = m.scheduled_state_bounds(); n, mm, r = m.n, m.m, L.shape[0]
    Yc = [cp.Variable((n, n), symmetric=True) for _ in range(bas.size)]; Xc = [cp.Variable((mm, n)) for _ in range(bas.size)]
    at, t = cp.Variable(nonneg=True), cp.Variable()
    ev = lambda C, b: sum(float(bi) * Ci for bi, Ci in zip(b, C))
    bv, bn = bas(pts), bas(rn); cons = []
    Yk = [ev(Yc, b) for b in bv]; Xk = [ev(Xc, b) for b in bv]
    for p in range(len(rho)):
        q = idx[p]; AY = As[q] @ Yk[q] + Bs[q] @ Xk[q]
        M = cp.bmat([[Yk[q], AY.T, (L @ Yk[q]).T, (Rh @ Xk[q]).T], [AY, ev(Yc, bn[p]), np.zeros((n, r)), np.zeros((n, mm))],
                     [L @ Yk[q], np.zeros((r, n)), np.eye(r), np.zeros((r, mm))], [Rh @ Xk[q], np.zeros((mm, n)), np.zeros((mm, r)), np.eye(mm)]])
        cons.append(0.5 * (M + M.T) >> 1e-7 * np.eye(M.shape[0]))
    for q in range(len(pts)):
        Mi = cp.bmat([[at * umax[0] ** 2 * np.ones((1, 1)), Xk[q][0:1, :]], [Xk[q][0:1, :].T, Yk[q]]])
        cons.append(0.5 * (Mi + Mi.T) >> 0)
        cons += [Yk[q][j, j] <= at * (xb / tx[j]) ** 2 for j, xb in xbar.items()]
        cons.append(0.5 * (Tx @ Yk[q] @ Tx + (Tx @ Yk[q] @ Tx).T) >> t * np.eye(n))
    cons.append(t >= 1e-12)
    prob = cp.Problem(cp.Minimize(5 * at - 1e4 * t), cons)
    prob.solve(solver="CLARABEL")
    res = dict(objective=prob.value, pairs=len(rho), status=prob.status, solve_s=prob.solver_stats.solve_time)
res["time_s"] = time.perf_counter() - t0
res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(res))
"""


CHILD_32 = r"""
import json, sys, time
sys.path.insert(0, {root!r})
from lpvcert.model import load_model
from lpvcert.synthesis import theorem_3_2 as T
T.NATIVE = {native!r}
m = load_model({model!r})
t0, c0 = time.perf_counter(), time.process_time()
out = T.synthesize(m, grid={grid}, basis={basis!r})
res = dict(cpu_s=time.process_time() - c0, time_s=time.perf_counter() - t0, volume_min=out.result["volume_min"],
           volume_sequential=out.result["volume_sequential"], passes=out.summary["passes"],
           steps=[(("step 1 native" if i == 0 else s.get("backend", "cvxpy")), s["status"], round(s["time_s"], 2))
                  for i, s in enumerate(out.solver["steps"])])
print(json.dumps(res))
"""


def measure_32(model, basis, grid, native, timeout):
    code = CHILD_32.format(root=ROOT, model=os.path.join(ROOT, "examples", f"{model}.toml"), grid=grid, basis=basis,
                           native=native)
    try:
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"not done in {timeout:.0f} s"}
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1] if p.stderr else "failed"}
    return json.loads(p.stdout.strip().splitlines()[-1])


def main_32(cases, timeout):
    """Theorem 3.2 natively vs its cvxpy path, per case "model:basis:grid"."""
    rows = []
    with open("/proc/loadavg") as fh:
        print("load", fh.read().split()[:3])
    print(f"{'case':<26} {'native cpu s':>12} {'wall s':>7} {'cvxpy cpu s':>12} {'wall s':>7} {'ratio':>6}  volume (native / cvxpy)")
    for case in cases.split(","):
        model, basis, grid = case.split(":")
        a = measure_32(model, basis, int(grid), True, timeout)
        b = measure_32(model, basis, int(grid), False, timeout)
        rows.append({"case": case, "native": a, "cvxpy": b})
        fa = f"{a['cpu_s']:12.1f} {a['time_s']:7.1f}" if "error" not in a else f"{a['error']:>20}"
        fb = f"{b['cpu_s']:12.1f} {b['time_s']:7.1f}" if "error" not in b else f"{b['error']:>20}"
        ratio = f"{b['cpu_s'] / a['cpu_s']:6.1f}" if "error" not in a and "error" not in b else f"{'-':>6}"
        vol = " / ".join(f"{r['volume_min']:.6g}" if "error" not in r else "-" for r in (a, b))
        print(f"{case:<26} {fa} {fb} {ratio}  {vol}", flush=True)
        for name, r in (("native", a), ("cvxpy", b)):
            if "steps" in r:
                print(f"    {name} steps: " + ", ".join(f"{bk}/{st}/{t}s" for bk, st, t in r["steps"]))
    return rows


def measure(k, which):
    code = CHILD.format(root=ROOT, model=os.path.join(ROOT, "examples", "adip.toml"), k=k, which=which)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1] if p.stderr else "failed"}
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", default="5,9,15,25")
    ap.add_argument("--peer-max", type=int, default=9, help="largest grid for the cvxpy peer (it is slow)")
    ap.add_argument("--json", help="write the results to this file")
    ap.add_argument("--theorem-3-2", action="store_true", help="Theorem 3.2 natively vs its cvxpy path")
    ap.add_argument("--cases", default="example_3_2:constant:5,adip:affine:9", help="model:basis:grid,...")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per synthesis (--theorem-3-2)")
    args = ap.parse_args(argv)
    if args.theorem_3_2:
        rows = main_32(args.cases, args.timeout)
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(rows, fh, indent=1)
        return rows
    rows = []
    print(f"{'grid':>6} {'pairs':>6} {'lpvcert s':>10} {'MB':>7} {'cvxpy s':>9} {'MB':>7} {'ratio':>6}  objective (lpvcert / cvxpy)")
    for k in [int(v) for v in args.grids.split(",")]:
        a = measure(k, "lpvcert")
        b = measure(k, "cvxpy") if k <= args.peer_max else None
        rows.append({"grid": k, "lpvcert": a, "cvxpy": b})
        if "error" in a:
            print(f"{k:>6} lpvcert failed: {a['error']}")
            continue
        peer = (f"{b['time_s']:9.1f} {b['peak_rss_mb']:7.0f} {b['time_s'] / a['time_s']:6.1f}  "
                f"{a['objective']:.6g} / {b['objective']:.6g}") if b and "error" not in b else f"{'-':>9} {'-':>7} {'-':>6}  {a['objective']:.6g}"
        print(f"{k:>2}x{k:<3} {a['pairs']:>6} {a['time_s']:10.1f} {a['peak_rss_mb']:7.0f} {peer}", flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return rows


if __name__ == "__main__":
    main()
