"""Exact qLMPC iterations on a large ADIP swing, against standard qLMPC and CasADi IPOPT (issue 13).

    python benchmarks/exact_adip.py [--steps K] [--theta1 1.0472] [--horizon 40] [--plant compiled|python]
                                    [--no-case-b] [--json OUT.json]

(a) Plant: the full [nonlinear] equations of examples/adip.toml (RK4 sub-steps), from
x0 = (theta1, 0, 0, 0), theta1 = pi/3 by default.  Every controller predicts with the same
discrete model, the ADIP's qLPV map x+ = A(rho(x)) x + B(rho(x)) u (4th-order Taylor
discretization, Ts = 0.01), the same cost (Q, R of the model file, terminal weight P the LQR
Riccati solution at rho = 0), N = 40, no constraints (the model's [input_bounds] removed):

  exact compiled  lpvcert.runtime.exact.ExactController, step="riccati": the whole step in one
                  compiled call (lpvcert.runtime._numba_exact): SQP iterations with the Jacobians of
                  the qLPV map, the step by a Riccati recursion, Armijo line search; Newton-SQP
                  (hessian="exact") or Gauss-Newton; iterated to convergence (max |X^l - X^{l-1}|
                  <= 1e-8 or |grad J|_inf <= 1e-6, at most 100), or a fixed number of iterations
  exact condensed the previous path (step="condensed"): the condensed N m x N m QP per iteration
                  (compiled loop), Newton-SQP, converged
  standard qLMPC  lpvcert.runtime.Controller: frozen scheduling (Figure 3.1a), iterated to the
                  same tolerance (its fixed point)
  IPOPT           CasADi IPOPT, multiple shooting on the same discrete map (built independently
                  from the model's sympy expressions by benchmarks/runtime_adip.casadi_dynamics),
                  exact Hessian, tol 1e-10, primal-dual warm start from the shifted solution

(b) issue 12's case (b): the certified ADIP (certificates/adip.corollary-3.1.constant.json,
grid check), input bounds |tau| <= 0.5, the exact terminal ellipsoid, x0 = (0.7, 0, 0, 0):
exact qLMPC with 2 iterations (Gauss-Newton, Newton) and converged (the compiled step solves
the box QPs and, when the terminal ellipsoid is active, the QP with it itself; it hands a step
back to the condensed-QP path with the runtime's terminal-set solve only when its QP cannot be
solved there), standard qLMPC with 2 iterations, and runtime_adip.IpoptMPC with the same
ellipsoid and bounds.

(b') case (b) with the terminal ellipsoid active on most timed steps (issue 12 asks for it
"active on every step (start outside the set)"): from one start the receding horizon reaches
the set's interior after 3-6 steps whatever the start (x0 = (0.7, 0, 0, 0): the first 3 of
100), and a shorter horizon does not help: with N <= 28 the box and the ellipsoid do not meet
from theta1 = 0.7 (every step handed back, the loop diverges), and theta1 = 1.0 is not
reachable at N = 40.  So N = 40 is kept (the horizon of the targets) and the run is made of
--episodes episodes of --episode-steps steps from x0 = (theta1, 0, 0, 0), theta1 evenly in
[0.8, 0.95] (the ellipsoid measured active on the first 5-6 steps there), every controller
(IPOPT included) reset between episodes: step 0 of an episode is a cold start and is not
timed (as the first step of every other run), the others are warm-started as in (b).
Reported: the cost summed over the episodes and its gap to IPOPT's on the same episodes,
the median and p95 thread CPU time over the timed steps, and the count and median over the
timed steps with the ellipsoid active.

Reported: the closed-loop cost sum_k x_k'Qx_k + u_k'Ru_k over the run and its gap to IPOPT's,
the KKT residual || U - clip(U - grad J(U)) ||_inf of the NMPC problem at every step's U
(lpvcert.runtime.kkt, the same function for all rows, evaluated after the run), iterations, and
per-step thread CPU time (time.thread_time around the controller call; the first step, with
compilation and the cold start, left out), its median and p95, IPOPT's median over it.  The
plant between two steps: ``compiled`` (default) integrates the [nonlinear] equations in compiled
code (benchmarks/runtime_adip.make_plant, checked against model.plant_step), ``python`` is
model.plant_step (interpreted numpy that evicts the caches between two steps).  Machine load
is printed.  Not a test (no timing is ever asserted).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import tomllib

# One BLAS thread (before numpy loads): the per-step matrices are small, and a multi-threaded
# OpenBLAS on a shared 2-core machine spins: a 160x160x40 product measured 97 us with one
# thread and 1-8 ms of CPU with two.  A control loop should run this way too (docs/internals.md).
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

from lpvcert.model import model_from_dict  # noqa: E402
from lpvcert.runtime import Controller  # noqa: E402
from lpvcert.runtime.exact import ExactController  # noqa: E402
from lpvcert.runtime.kkt import VectorizedPrediction, kkt_residual  # noqa: E402

MODEL = os.path.join(HERE, "..", "examples", "adip.toml")


def unconstrained_adip():
    with open(MODEL, "rb") as fh:
        spec = tomllib.load(fh)
    spec.pop("input_bounds", None)
    return model_from_dict(spec, source="adip.toml without [input_bounds]")


def lqr_P(model):
    from scipy.linalg import solve_discrete_are
    A, B = model.AB(np.zeros((1, model.n_rho)))
    P = solve_discrete_are(A[0], B[0], model.Q, model.R)
    return 0.5 * (P + P.T)


class Ipopt:
    """Multiple-shooting NMPC of the discrete map f, warm-started (primal and dual) by shifting."""

    def __init__(self, f, model, N, P, tol=1e-10):
        import casadi as ca

        n, m = model.n, model.m
        w = ca.SX.sym("w", n * N + m * N)            # [u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N]
        p = ca.SX.sym("x0", n)
        Q, R, Pd = ca.DM(model.Q), ca.DM(model.R), ca.DM(P)
        J, g, x = 0, [], p
        for i in range(N):
            u = w[i * (n + m):i * (n + m) + m]
            xn = w[i * (n + m) + m:(i + 1) * (n + m)]
            J += ca.mtimes([x.T, Q, x]) + ca.mtimes([u.T, R, u])
            g.append(xn - f(x, u))
            x = xn
        J += ca.mtimes([x.T, Pd, x])
        self.S = ca.nlpsol("nmpc", "ipopt", {"x": w, "p": p, "f": J, "g": ca.vertcat(*g)},
                           {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": tol,
                                                           "warm_start_init_point": "yes"}})
        self.n, self.m, self.N = n, m, N
        self.w = self.lam = None

    def __call__(self, x):
        n, m, N = self.n, self.m, self.N
        if self.w is None:
            self.w = np.tile(np.concatenate([np.zeros(m), x]), N)
            self.lam = np.zeros(n * N)
        sol = self.S(x0=self.w, lam_g0=self.lam, p=x, lbg=0.0, ubg=0.0)
        w = np.asarray(sol["x"]).ravel()
        lam = np.asarray(sol["lam_g"]).ravel()
        self.stats = self.S.stats()
        blk = n + m
        self.U = w.reshape(N, blk)[:, :m].copy()
        self.w = np.concatenate([w[blk:], w[-blk:]])          # shift (last block repeated)
        self.lam = np.concatenate([lam[n:], lam[-n:]])
        return self.U[0].copy()


def closed_loop(step, plant, x0, K):
    """K samples of step(x) -> (u, info) and plant(x, u) -> next x; info() is read after the run."""
    x = np.asarray(x0, float)
    X, U, cpu, infos = [x], [], [], []
    for _ in range(K):
        c0 = time.thread_time()
        u, info = step(x)
        cpu.append(time.thread_time() - c0)
        infos.append(info)
        U.append(np.asarray(u, float).reshape(-1))
        x = np.asarray(plant(x, U[-1]), float)
        X.append(x)
    return np.array(X), np.array(U), np.array(cpu), [f() for f in infos]


def cl_cost(X, U, Q, R):
    Xk = X[:-1]
    return float(np.einsum("ki,ij,kj->", Xk, Q, Xk) + np.einsum("ki,ij,kj->", U, R, U))


def lpv_step(ctrl, kkt):
    """step(x) -> (u, info) of an lpvcert controller; info() the KKT residual (evaluated later)."""
    def step(x):
        r = ctrl.step(x)
        xk = x.copy()
        return r.u, (lambda: {"kkt": kkt(xk, r.U), "it": r.iterations, "flag": r.flag,
                              "active": r.terminal_active})
    return step


def standard(make, x0):
    """The standard qLMPC controller make(backend), compiled engine, numpy if that cannot be built."""
    try:
        c = make(None)
        c.step(x0)
    except Exception as exc:                      # report it, run the numpy engine
        print(f"standard qLMPC: compiled engine unusable ({type(exc).__name__}: {exc}); numpy engine")
        c = make("numpy")
        c.step(x0)
    c.reset()
    return c


def run_rows(entries, plant, x0, K, Q, R):
    rows = {}
    for name, step in entries:
        X, U, cpu, ex = closed_loop(step, plant, x0, K)
        rows[name] = {"cost": cl_cost(X, U, Q, R), "cpu": cpu[1:], "kkt": np.array([e["kkt"] for e in ex]),
                      "it": np.array([e["it"] for e in ex], float), "flags": sum(1 for e in ex if e["flag"]),
                      "theta1_end": float(X[-1, 0]), "theta2_max": float(np.max(np.abs(X[:, 1]))),
                      "active": np.array([bool(e.get("active")) for e in ex]), "cpu_all": cpu}
    return rows


def print_rows(title, rows, out, key):
    ref = rows["IPOPT"]["cost"]
    t_ip = float(np.median(rows["IPOPT"]["cpu"]))
    print(title)
    print(f"{'controller':34s} {'closed-loop cost':>16s} {'gap to IPOPT':>13s} {'KKT median':>11s} "
          f"{'KKT max':>9s} {'iter med/max':>12s} {'CPU med us':>10s} {'p95 us':>8s} {'x IPOPT':>8s} {'flags':>5s}")
    out[key] = {}
    for name, r in rows.items():
        gap = 100.0 * (r["cost"] - ref) / ref
        med, p95 = float(np.median(r["cpu"])), float(np.percentile(r["cpu"], 95))
        print(f"{name:34s} {r['cost']:16.6f} {gap:12.4f}% {np.median(r['kkt']):11.2e} {np.max(r['kkt']):9.2e} "
              f"{int(np.median(r['it'])):5d}/{int(np.max(r['it'])):<6d} {1e6 * med:10.1f} {1e6 * p95:8.1f} "
              f"{t_ip / med:8.1f} {r['flags']:5d}")
        out[key][name] = {"cost": r["cost"], "gap_percent": gap, "kkt_median": float(np.median(r["kkt"])),
                          "kkt_max": float(np.max(r["kkt"])), "cpu_median_s": med, "cpu_p95_s": p95,
                          "iterations_median": float(np.median(r["it"])), "iterations_max": float(np.max(r["it"])),
                          "speedup_vs_ipopt": t_ip / med, "flags": r["flags"],
                          "theta1_end": r["theta1_end"], "theta2_max": r["theta2_max"]}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--theta1", type=float, default=np.pi / 3)
    ap.add_argument("--horizon", type=int, default=40)
    ap.add_argument("--kkt-tol", type=float, default=1e-6, help="exact qLMPC also stops at |grad J|_inf <= this")
    ap.add_argument("--plant", choices=["compiled", "python"], default="compiled")
    ap.add_argument("--no-case-b", action="store_true", help="only the unconstrained swing (a)")
    ap.add_argument("--no-case-b-active", action="store_true", help="skip (b'), the ellipsoid active on most steps")
    ap.add_argument("--episodes", type=int, default=20, help="(b'): episodes")
    ap.add_argument("--episode-steps", type=int, default=5, help="(b'): steps per episode")
    ap.add_argument("--only-case-b", action="store_true", help="only (b) and (b')")
    ap.add_argument("--no-first-step", action="store_true", help="skip the new-process first-step timing")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    from runtime_adip import casadi_dynamics, make_plant

    m = unconstrained_adip()
    P = lqr_P(m)
    N, K = a.horizon, a.steps
    x0 = np.array([a.theta1, 0.0, 0.0, 0.0])
    vp = VectorizedPrediction(m)
    lb, ub = np.full(N * m.m, -np.inf), np.full(N * m.m, np.inf)
    plant, plant_kind = make_plant(m, a.plant)

    def kkt(x, U):
        return kkt_residual(vp, x, U, m.Q, m.R, P, lb, ub)

    def exact(**kw):
        c = ExactController.uncertified(m, N, tol=1e-8, P=P, **kw)
        c.step(x0)                                   # compile (numba) outside the timed run
        c.reset()
        return c

    ctrls = [] if a.only_case_b else [("exact compiled Newton, converged", exact(iterations=100, kkt_tol=a.kkt_tol)),
             ("exact compiled GN, converged", exact(iterations=100, kkt_tol=a.kkt_tol, hessian="gauss-newton")),
             ("exact compiled Newton, 2 it.", exact(iterations=2, kkt_tol=a.kkt_tol)),
             ("exact compiled GN, 2 it.", exact(iterations=2, kkt_tol=a.kkt_tol, hessian="gauss-newton")),
             ("exact condensed (old), converged", exact(iterations=100, kkt_tol=a.kkt_tol, step="condensed"))]
    std = None if a.only_case_b else standard(
        lambda be: Controller.uncertified(m, N, iterations=100, tol=1e-8, P=P, backend=be), x0)
    nl = None if a.only_case_b else Ipopt(casadi_dynamics(m), m, N, P)

    def ipopt_step(x):
        u = nl(x)
        U = nl.U
        xk = x.copy()
        ok, st, it = nl.stats["success"], nl.stats["return_status"], nl.stats.get("iter_count")
        return u, (lambda: {"kkt": kkt(xk, U), "it": it, "flag": "" if ok else st})

    out = {"x0": x0.tolist(), "N": N, "steps": K, "plant": plant_kind}
    if not a.only_case_b:
        load0 = os.getloadavg()[0]
        entries = [(name, lpv_step(c, kkt)) for name, c in ctrls]
        entries += [("standard qLMPC, converged", lpv_step(std, kkt)), ("IPOPT", ipopt_step)]
        rows = run_rows(entries, plant, x0, K, m.Q, m.R)
        load1 = os.getloadavg()[0]
        out["load"] = [load0, load1]
        print_rows(f"(a) ADIP, full nonlinear plant ({plant_kind}), x0 = ({a.theta1:.4f}, 0, 0, 0), N = {N}, {K} steps, "
                   f"no constraints, P = LQR at rho = 0; load {load0:.2f} -> {load1:.2f} ({os.cpu_count()} CPUs)",
                   rows, out, "a")
    if not a.no_case_b:
        case_b(a, out, K, N)
    if not a.no_case_b_active:
        case_b_active(a, out, N)
    if not a.no_first_step:
        out["first_step"] = first_step()
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


FIRST_STEP = r"""
import sys, time
t0 = time.perf_counter()
sys.path.insert(0, sys.argv[1])
import numpy as np
from exact_adip import unconstrained_adip, lqr_P
from lpvcert.runtime.exact import ExactController
m = unconstrained_adip()
P = lqr_P(m)
t1 = time.perf_counter()
c = ExactController.uncertified(m, 40, tol=1e-8, P=P, iterations=2, kkt_tol=1e-6, hessian="gauss-newton")
t2 = time.perf_counter()
c.step(np.array([1.0472, 0.0, 0.0, 0.0]))
t3 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, int(c.prediction.cold))
"""


def first_step():
    """A new process (the kernels already compiled once on this machine): imports, the exact
    controller's construction and its first step (numba's disk cache loaded), wall-clock."""
    import subprocess

    p = subprocess.run([sys.executable, "-c", FIRST_STEP, HERE], capture_output=True, text=True)
    if p.returncode:
        print(f"new-process first step: failed ({p.stderr.strip().splitlines()[-1:]})")
        return None
    imp, build, step, cold = p.stdout.split()
    print(f"\nnew process, exact compiled GN (N = 40): imports {float(imp):.2f} s, construction {float(build):.2f} s, "
          f"first step {float(step):.3f} s ({'compiled now' if int(cold) else 'kernels from the disk cache'})")
    return {"imports_s": float(imp), "construction_s": float(build), "first_step_s": float(step), "cold": bool(int(cold))}


def case_b(a, out, K, N):
    """Issue 12's case (b): certified ADIP, bounds and exact terminal ellipsoid, x0 = [0.7, 0, 0, 0]."""
    from runtime_adip import CERT, IpoptMPC, casadi_dynamics, make_plant

    from lpvcert.runtime import load_verified

    x0b = np.array([0.7, 0.0, 0.0, 0.0])
    verified = load_verified(CERT, prove=False)
    base = standard(lambda be: Controller.from_certificate(verified, horizon=N, iterations=2, backend=be), x0b)
    m = base.model
    plant, plant_kind = make_plant(m, a.plant)
    term = base.terminal.at(np.zeros(m.n_rho))
    P, W = term["P"], term["W"]
    x0 = np.array([0.7, 0.0, 0.0, 0.0])
    vp = VectorizedPrediction(m)
    lb, ub = base.lb, base.ub

    def kkt(x, U):
        return kkt_residual(vp, x, U, m.Q, m.R, P, lb, ub)

    def exact(**kw):
        c = ExactController(m, N, certificate=verified, tol=1e-8, **kw)
        c.step(x0)
        c.reset()
        return c

    ctrls = [("exact compiled GN, 2 it.", exact(iterations=2, kkt_tol=a.kkt_tol, hessian="gauss-newton")),
             ("exact compiled Newton, 2 it.", exact(iterations=2, kkt_tol=a.kkt_tol)),
             ("exact compiled Newton, converged", exact(iterations=100, kkt_tol=a.kkt_tol)),
             ("standard qLMPC, 2 it.", base)]
    ip = IpoptMPC(casadi_dynamics(m), m, N, P, W)

    def ipopt_step(x):
        u = ip(x)
        Us = np.asarray(ip.w0[m.n * (N + 1):], float).reshape(N, m.m)      # the shifted solution
        U = np.vstack([u[None, :], Us[:-1]])
        xk = x.copy()
        return u, (lambda: {"kkt": kkt(xk, U), "it": 0, "flag": ""})

    load0 = os.getloadavg()[0]
    entries = [(name, lpv_step(c, kkt)) for name, c in ctrls] + [("IPOPT", ipopt_step)]
    rows = run_rows(entries, plant, x0, K, m.Q, m.R)
    load1 = os.getloadavg()[0]
    for name, c in ctrls:
        if isinstance(c, ExactController):
            rows[name]["handbacks"] = c.engine.handbacks
    print()
    print_rows(f"(b) certified ADIP ({os.path.basename(CERT)}), |tau| <= 0.5, exact terminal ellipsoid, "
               f"x0 = (0.7, 0, 0, 0), N = {N}, {K} steps; load {load0:.2f} -> {load1:.2f}", rows, out, "b")
    for name, c in ctrls:
        if isinstance(c, ExactController):
            r = rows[name]
            act = r["active"]
            warm = r["cpu_all"][1:][act[1:]]               # step 0 (the cold start) left out, as in the table
            t_act = (f", median CPU of those after step 0 ({warm.size}) {1e6 * float(np.median(warm)):.1f} us"
                     if warm.size else "")
            print(f"  {name}: the terminal ellipsoid active in {int(act.sum())} of {K} steps{t_act}; "
                  f"{c.engine.handbacks} steps handed back to the condensed-QP path, "
                  f"{c.engine.terminal_fallbacks} terminal-set QPs left to the regula falsi")
            out["b"][name]["terminal_active_steps"] = int(act.sum())
            out["b"][name]["terminal_active_median_s"] = float(np.median(warm)) if warm.size else None
            out["b"][name]["handbacks"] = c.engine.handbacks
            out["b"][name]["secular_fallbacks"] = c.engine.terminal_fallbacks
    print("  (b) KKT residuals leave out the terminal set's multiplier (lpvcert.runtime.kkt); IPOPT's U is "
          "its shifted solution")


def case_b_active(a, out, N):
    """(b'): case (b) in episodes from starts outside the terminal set (module docstring)."""
    from runtime_adip import CERT, IpoptMPC, casadi_dynamics, make_plant

    from lpvcert.runtime import load_verified

    verified = load_verified(CERT, prove=False)
    th = np.linspace(0.8, 0.95, a.episodes)
    x00 = np.array([th[0], 0.0, 0.0, 0.0])
    base = standard(lambda be: Controller.from_certificate(verified, horizon=N, iterations=2, backend=be), x00)
    m = base.model
    plant, _ = make_plant(m, a.plant)
    term = base.terminal.at(np.zeros(m.n_rho))
    P, W = term["P"], term["W"]

    def exact(**kw):
        c = ExactController(m, N, certificate=verified, tol=1e-8, **kw)
        c.step(x00)
        c.reset()
        return c

    ctrls = [("exact compiled GN, 2 it.", exact(iterations=2, kkt_tol=a.kkt_tol, hessian="gauss-newton")),
             ("exact compiled Newton, 2 it.", exact(iterations=2, kkt_tol=a.kkt_tol)),
             ("standard qLMPC, 2 it.", base)]
    ip = IpoptMPC(casadi_dynamics(m), m, N, P, W)

    def run(step, reset):
        cost, cpu, act, flags = 0.0, [], [], 0
        for t1 in th:
            reset()
            x = np.array([t1, 0.0, 0.0, 0.0])
            for k in range(a.episode_steps):
                c0 = time.thread_time()
                u, active, flag = step(x)
                dt = time.thread_time() - c0
                if k:
                    cpu.append(dt)
                    act.append(active)
                flags += bool(flag)
                u = np.asarray(u, float).reshape(-1)
                cost += float(x @ m.Q @ x + u @ m.R @ u)
                x = np.asarray(plant(x, u), float)
        return {"cost": cost, "cpu": np.array(cpu), "active": np.array(act, bool), "flags": flags}

    def lpv(c):
        def step(x):
            r = c.step(x)
            return r.u, r.terminal_active, r.flag
        return step

    def ipopt_reset():
        ip.w0 = ip.lam_x = ip.lam_g = None

    load0 = os.getloadavg()[0]
    rows = {}
    h0 = {name: (c.engine.handbacks, c.engine.terminal_fallbacks) for name, c in ctrls if isinstance(c, ExactController)}
    for name, c in ctrls:
        rows[name] = run(lpv(c), c.reset)
    rows["IPOPT"] = run(lambda x: (ip(x), True, ""), ipopt_reset)
    load1 = os.getloadavg()[0]
    ref = rows["IPOPT"]["cost"]
    t_ip = float(np.median(rows["IPOPT"]["cpu"]))
    nt = len(th) * (a.episode_steps - 1)
    print(f"\n(b') case (b) with the ellipsoid active on most steps: {len(th)} episodes of {a.episode_steps} steps from "
          f"x0 = (theta1, 0, 0, 0), theta1 in [{th[0]:.2f}, {th[-1]:.2f}], N = {N}, every controller reset per episode "
          f"(step 0 not timed: {nt} timed steps); load {load0:.2f} -> {load1:.2f}")
    print(f"{'controller':34s} {'cost (episodes)':>16s} {'gap to IPOPT':>13s} {'CPU med us':>10s} {'p95 us':>8s} "
          f"{'x IPOPT':>8s} {'active':>7s} {'act. med us':>11s} {'act. p95':>9s} {'handb.':>6s} {'RF':>4s} {'flags':>5s}")
    out["b_active"] = {"episodes": len(th), "episode_steps": a.episode_steps, "theta1": [float(th[0]), float(th[-1])],
                       "N": N, "load": [load0, load1]}
    for name, r in rows.items():
        gap = 100.0 * (r["cost"] - ref) / ref
        med, p95 = float(np.median(r["cpu"])), float(np.percentile(r["cpu"], 95))
        ta = r["cpu"][r["active"]] if name != "IPOPT" else np.array([])
        amed = float(np.median(ta)) if ta.size else float("nan")
        ap95 = float(np.percentile(ta, 95)) if ta.size else float("nan")
        c = dict(ctrls).get(name)
        hb, rf = ((c.engine.handbacks - h0[name][0], c.engine.terminal_fallbacks - h0[name][1])
                  if isinstance(c, ExactController) else (None, None))
        print(f"{name:34s} {r['cost']:16.6f} {gap:12.4f}% {1e6 * med:10.1f} {1e6 * p95:8.1f} {t_ip / med:8.1f} "
              f"{(str(int(r['active'].sum())) if name != 'IPOPT' else '-'):>7s} {1e6 * amed:11.1f} {1e6 * ap95:9.1f} "
              f"{('-' if hb is None else str(hb)):>6s} {('-' if rf is None else str(rf)):>4s} {r['flags']:5d}")
        out["b_active"][name] = {"cost": r["cost"], "gap_percent": gap, "cpu_median_s": med, "cpu_p95_s": p95,
                                 "speedup_vs_ipopt": t_ip / med, "active_steps": int(r["active"].sum()),
                                 "active_median_s": amed, "active_p95_s": ap95, "handbacks": hb,
                                 "secular_fallbacks": rf, "flags": r["flags"]}
    print("  active: timed steps with the terminal ellipsoid active; handb.: steps handed back to the condensed-QP "
          "path; RF: terminal-set QPs the secular path left to the regula falsi")


if __name__ == "__main__":
    main()
