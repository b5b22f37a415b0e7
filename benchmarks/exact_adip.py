"""Exact qLMPC iterations on a large ADIP swing, against standard qLMPC and CasADi IPOPT (issue 13).

    python benchmarks/exact_adip.py [--steps K] [--theta1 1.0472] [--horizon 40] [--json OUT.json]

Plant: the full [nonlinear] equations of examples/adip.toml (RK4 sub-steps, model.plant_step),
from x0 = (theta1, 0, 0, 0), theta1 = pi/3 by default.  Every controller predicts with the same
discrete model, the ADIP's qLPV map x+ = A(rho(x)) x + B(rho(x)) u (4th-order Taylor
discretization, Ts = 0.01), the same cost (Q, R of the model file, terminal weight P the LQR
Riccati solution at rho = 0), N = 40, no constraints (the model's [input_bounds] removed):

  exact qLMPC     lpvcert.runtime.exact.ExactController: Gauss-Newton SQP iterations with the
                  Jacobians of the qLPV map and the exact Hessian of the condensed cost (Newton-SQP),
                  iterated to convergence (max |X^l - X^{l-1}| <= 1e-8 or |grad J|_inf <= 1e-6,
                  at most 100), compiled loop (numba)
  standard qLMPC  lpvcert.runtime.Controller: frozen scheduling (Figure 3.1a), iterated to the
                  same tolerance (its fixed point)
  IPOPT           CasADi IPOPT, multiple shooting on the same discrete map (built independently
                  from the model's sympy expressions by benchmarks/runtime_adip.casadi_dynamics),
                  exact Hessian, tol 1e-10, primal-dual warm start from the shifted solution

Reported: the closed-loop cost sum_k x_k'Qx_k + u_k'Ru_k over the run and its gap to IPOPT's,
the KKT residual || U - clip(U - grad J(U)) ||_inf of the NMPC problem at every step's U
(lpvcert.runtime.kkt, the same function for all three), qLMPC iterations, and per-step thread
CPU time (time.thread_time around the controller call; the first step, with compilation, left
out).  Machine load is printed.  Not a test (no timing is ever asserted).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import tomllib

import numpy as np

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


def closed_loop(step, model, x0, K):
    x = np.asarray(x0, float)
    X, U, cpu, extra = [x], [], [], []
    for _ in range(K):
        c0 = time.thread_time()
        u, info = step(x)
        cpu.append(time.thread_time() - c0)
        extra.append(info())
        U.append(np.asarray(u, float).reshape(-1))
        x = np.asarray(model.plant_step(x, U[-1], substeps=10, use_nonlinear=True), float)
        X.append(x)
    return np.array(X), np.array(U), np.array(cpu), extra


def cl_cost(X, U, Q, R):
    Xk = X[:-1]
    return float(np.einsum("ki,ij,kj->", Xk, Q, Xk) + np.einsum("ki,ij,kj->", U, R, U))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--theta1", type=float, default=np.pi / 3)
    ap.add_argument("--horizon", type=int, default=40)
    ap.add_argument("--kkt-tol", type=float, default=1e-6, help="exact qLMPC also stops at |grad J|_inf <= this")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    from runtime_adip import casadi_dynamics

    m = unconstrained_adip()
    P = lqr_P(m)
    N, K = a.horizon, a.steps
    x0 = np.array([a.theta1, 0.0, 0.0, 0.0])
    vp = VectorizedPrediction(m)
    lb, ub = np.full(N * m.m, -np.inf), np.full(N * m.m, np.inf)

    def kkt(x, U):
        return kkt_residual(vp, x, U, m.Q, m.R, P, lb, ub)

    rows = {}

    def lpv(ctrl):
        def step(x):
            r = ctrl.step(x)
            return r.u, (lambda: {"kkt": kkt(x, r.U), "it": r.iterations, "flag": r.flag})
        return step

    exact = ExactController.uncertified(m, N, iterations=100, tol=1e-8, P=P, kkt_tol=a.kkt_tol)
    exact.step(x0)                                   # compile (numba) outside the timed run
    exact.reset()
    std = Controller.uncertified(m, N, iterations=100, tol=1e-8, P=P)
    std.step(x0)
    std.reset()
    nl = Ipopt(casadi_dynamics(m), m, N, P)

    def ipopt_step(x):
        u = nl(x)
        U = nl.U
        return u, (lambda: {"kkt": kkt(x, U), "it": nl.stats.get("iter_count"), "flag": "" if nl.stats["success"]
                            else nl.stats["return_status"]})

    load0 = os.getloadavg()[0]
    for name, step in (("exact qLMPC", lpv(exact)), ("standard qLMPC", lpv(std)), ("IPOPT", ipopt_step)):
        X, U, cpu, ex = closed_loop(step, m, x0, K)
        rows[name] = {"cost": cl_cost(X, U, m.Q, m.R), "cpu": cpu[1:], "kkt": np.array([e["kkt"] for e in ex]),
                      "it": np.array([e["it"] for e in ex], float), "flags": sum(1 for e in ex if e["flag"]),
                      "theta1_end": float(X[-1, 0]), "theta2_max": float(np.max(np.abs(X[:, 1])))}
    load1 = os.getloadavg()[0]
    ref = rows["IPOPT"]["cost"]
    t_ip = float(np.median(rows["IPOPT"]["cpu"]))
    print(f"ADIP, full nonlinear plant, x0 = ({a.theta1:.4f}, 0, 0, 0), N = {N}, {K} steps, no constraints, "
          f"P = LQR at rho = 0; load {load0:.2f} -> {load1:.2f} (2 cores)")
    print(f"{'controller':16s} {'closed-loop cost':>16s} {'gap to IPOPT':>13s} {'KKT median':>11s} "
          f"{'KKT max':>9s} {'iter med/max':>12s} {'CPU med ms':>10s} {'p95 ms':>8s} {'IPOPT/this':>10s} {'flags':>5s}")
    out = {"x0": x0.tolist(), "N": N, "steps": K, "load": [load0, load1], "rows": {}}
    for name, r in rows.items():
        gap = 100.0 * (r["cost"] - ref) / ref
        med, p95 = float(np.median(r["cpu"])), float(np.percentile(r["cpu"], 95))
        print(f"{name:16s} {r['cost']:16.6f} {gap:12.4f}% {np.median(r['kkt']):11.2e} {np.max(r['kkt']):9.2e} "
              f"{int(np.median(r['it'])):5d}/{int(np.max(r['it'])):<6d} {1e3 * med:10.4f} {1e3 * p95:8.4f} "
              f"{t_ip / med:10.1f} {r['flags']:5d}")
        out["rows"][name] = {"cost": r["cost"], "gap_percent": gap, "kkt_median": float(np.median(r["kkt"])),
                             "kkt_max": float(np.max(r["kkt"])), "cpu_median_s": med, "cpu_p95_s": p95,
                             "iterations_median": float(np.median(r["it"])), "iterations_max": float(np.max(r["it"])),
                             "speedup_vs_ipopt": t_ip / med, "flags": r["flags"],
                             "theta1_end": r["theta1_end"], "theta2_max": r["theta2_max"]}
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
