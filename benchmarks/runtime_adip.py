"""Per-step time of ADIP qLMPC (N = 40) against nonlinear MPC of the same problem with CasADi.

    python benchmarks/runtime_adip.py [--steps K] [--cert certificates/adip.corollary-3.1.constant.json]
                                      [--x0 0.3 0 0 0] [--plant compiled|python] [--json OUT.json]

Controllers (each in closed loop with the full ADIP equations of motion, same x0, same K):
  qLMPC exact-ellipsoid  certified terminal set (SOC, exact), 2 iterations      (numpy, numba engines)
  qLMPC no-terminal      terminal cost only, 1 iteration                         (numpy, numba engines)
  IPOPT                  multiple shooting of the qLPV model, same cost / bounds / terminal set,
                         primal-dual warm start from the shifted solution
  CasADi SQP             Gauss-Newton SQP (the cost is quadratic: its Hessian is the GN Hessian),
                         multiple shooting, QPs by qrqp, warm-started, at most 3 SQP iterations

Per-step times: thread CPU time and wall time of the controller call only (median, p95, max;
the first step, with its setup, left out); closed-loop cost sum_k x_k' Q x_k + u_k' R u_k.
Every controller runs the full monitors of lpvcert.runtime (no lean mode).

The plant between two steps: ``compiled`` (default when numba is installed) integrates the
model's [nonlinear] equations with the same RK4 sub-steps as ``model.plant_step`` in compiled
code, checked against it at start-up (the trajectories are the same to rounding); ``python``
uses ``model.plant_step`` itself, about 2 ms of interpreted numpy per sample, which evicts the
caches between two controller steps and slows every controller (a simulation artefact, not part
of a control loop).  The machine load (os.getloadavg) is printed with the numbers.  Needs casadi
for the NMPC rows (pip install casadi, the `bench` extra); the numba rows need numba.  Never used
as a timed test.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from lpvcert.runtime import Controller  # noqa: E402
from lpvcert.runtime._numba import numba_available  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
CERT = os.path.join(HERE, "..", "certificates", "adip.corollary-3.1.constant.json")


def closed_loop(step, plant, x0, K):
    """Run K samples; step(x) -> u, plant(x, u) -> next x.  Returns (X, U, cpu, wall times)."""
    x = np.asarray(x0, float)
    X, U, cpu, wall = [x], [], [], []
    for _ in range(K):
        c0, w0 = time.thread_time(), time.perf_counter()
        u = step(x)
        w1, c1 = time.perf_counter(), time.thread_time()
        cpu.append(c1 - c0)
        wall.append(w1 - w0)
        U.append(np.array(u, float).reshape(-1))
        x = plant(x, U[-1])
        X.append(x)
    return np.array(X), np.array(U), np.array(cpu), np.array(wall)


def make_plant(model, kind, substeps=10):
    """plant(x, u) -> the next sample of the [nonlinear] plant (see the module docstring)."""
    if kind == "python" or model.nonlinear is None or model.time != "continuous" or not numba_available():
        if kind == "compiled":
            print("compiled plant unavailable: using model.plant_step")
        return (lambda x, u: model.plant_step(x, u, substeps=substeps)), "python"
    from numba import njit

    from lpvcert.runtime._numba import _compile_point

    n, m = model.n, model.m
    f1 = _compile_point("_plant_rhs", [("_x", [str(s) for s in model.x_symbols]),
                                       ("_u", [str(s) for s in model.u_symbols])], list(model.nonlinear))
    h = float(model.Ts) / substeps

    @njit
    def rk4(x, u):
        k1, k2, k3, k4, y = np.empty(n), np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        x = x.copy()
        for _ in range(substeps):
            f1(x, u, k1)
            for i in range(n):
                y[i] = x[i] + 0.5 * h * k1[i]
            f1(y, u, k2)
            for i in range(n):
                y[i] = x[i] + 0.5 * h * k2[i]
            f1(y, u, k3)
            for i in range(n):
                y[i] = x[i] + h * k3[i]
            f1(y, u, k4)
            for i in range(n):
                x[i] = x[i] + h / 6 * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i])
        return x

    rng = np.random.default_rng(0)
    err = 0.0
    for _ in range(20):
        x = rng.uniform(-0.5, 0.5, n)
        u = rng.uniform(-0.5, 0.5, m)
        ref = model.plant_step(x, u, substeps=substeps)
        err = max(err, float(np.abs(rk4(x, u) - ref).max() / max(1.0, np.abs(ref).max())))
    if not err <= 1e-12:
        print(f"compiled plant disagrees with model.plant_step ({err:.3g}): using model.plant_step")
        return (lambda x, u: model.plant_step(x, u, substeps=substeps)), "python"
    return (lambda x, u: rk4(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float))), \
        f"compiled (max rel. deviation from model.plant_step {err:.1e})"


def cl_cost(X, U, Q, R):
    Xk = X[:-1]
    return float(np.einsum("ki,ij,kj->", Xk, Q, Xk) + np.einsum("ki,ij,kj->", U, R, U))


def stats(t):
    t = np.asarray(t[1:]) * 1e6        # the first step (setup, cold start) is left out
    return {"median_us": float(np.median(t)), "p95_us": float(np.percentile(t, 95)), "max_us": float(t.max()),
            "mean_us": float(t.mean())}


# ------------------------------------------------------------------ CasADi models and solvers
def casadi_dynamics(model):
    """x+ = A(varrho(x)) x + B(varrho(x)) u, the discretized qLPV model, as a CasADi function."""
    import casadi as ca
    import sympy as sp

    xs = ca.SX.sym("x", model.n)
    us = ca.SX.sym("u", model.m)
    subs = {**{s: xs[i] for i, s in enumerate(model.x_symbols)}, **{s: us[i] for i, s in enumerate(model.u_symbols)}}
    rho = [_to_casadi(e, subs) for e in model.scheduling]
    rsubs = {s: rho[i] for i, s in enumerate(model.rho_symbols)}
    Ac = ca.vertcat(*[ca.horzcat(*[_to_casadi(model.A_expr[i, j], rsubs) for j in range(model.n)]) for i in range(model.n)])
    Bc = ca.vertcat(*[ca.horzcat(*[_to_casadi(model.B_expr[i, j], rsubs) for j in range(model.m)]) for i in range(model.n)])
    if model.time == "continuous":
        Ts, order = model.Ts, model.discretization["order"]
        if model.discretization["method"] == "euler":
            order = 1
        S = ca.SX.eye(model.n)
        for i in range(order, 1, -1):
            S = ca.SX.eye(model.n) + (Ts / i) * ca.mtimes(Ac, S)
        A = ca.SX.eye(model.n) + Ts * ca.mtimes(Ac, S)
        B = Ts * ca.mtimes(S, Bc)
    else:
        A, B = Ac, Bc
    del sp
    return ca.Function("f", [xs, us], [ca.mtimes(A, xs) + ca.mtimes(B, us)])


def _to_casadi(expr, subs):
    import casadi as ca
    import sympy as sp

    fns = {sp.sin: ca.sin, sp.cos: ca.cos, sp.tan: ca.tan, sp.exp: ca.exp, sp.log: ca.log,
           sp.sqrt: ca.sqrt, sp.tanh: ca.tanh, sp.atan: ca.atan}

    def conv(e):
        if e in subs:
            return subs[e]
        if e.is_Number:
            return float(e)
        if e == sp.pi:
            return float(np.pi)
        if e.is_Add:
            return sum((conv(a) for a in e.args[1:]), conv(e.args[0]))
        if e.is_Mul:
            out = conv(e.args[0])
            for a in e.args[1:]:
                out = out * conv(a)
            return out
        if e.is_Pow:
            return conv(e.args[0]) ** conv(e.args[1])
        if isinstance(e, sp.sinc):
            a = conv(e.args[0])
            return ca.if_else(ca.fabs(a) < 1e-8, 1 - a ** 2 / 6, ca.sin(a) / a)
        if e.func in fns:
            return fns[e.func](conv(e.args[0]))
        raise NotImplementedError(f"no CasADi translation of {e.func}")

    return conv(sp.sympify(expr))


class IpoptMPC:
    """Multiple-shooting NMPC with IPOPT, primal-dual warm start from the shifted solution."""

    def __init__(self, f, model, N, P, W=None):
        import casadi as ca

        n, m = model.n, model.m
        X = ca.SX.sym("X", n, N + 1)
        U = ca.SX.sym("U", m, N)
        p = ca.SX.sym("p", n)
        Q, R = ca.DM(model.Q), ca.DM(model.R)
        J = 0
        g = [X[:, 0] - p]
        for i in range(N):
            J += ca.mtimes([X[:, i].T, Q, X[:, i]]) + ca.mtimes([U[:, i].T, R, U[:, i]])
            g.append(X[:, i + 1] - f(X[:, i], U[:, i]))
        J += ca.mtimes([X[:, N].T, ca.DM(P), X[:, N]])
        self.n_eq = n * (N + 1)
        if W is not None:
            g.append(ca.mtimes([X[:, N].T, ca.DM(W), X[:, N]]))
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        self.solver = ca.nlpsol("ipopt", "ipopt", {"x": w, "f": J, "g": ca.vertcat(*g), "p": p},
                                {"print_time": False, "ipopt": {"print_level": 0, "tol": 1e-8,
                                                                "warm_start_init_point": "yes",
                                                                "mu_init": 1e-6, "sb": "yes"}})
        ib = np.asarray(model.input_bounds, float)
        self.lbw = np.concatenate([np.full(n * (N + 1), -np.inf), np.tile(ib[:, 0], N)])
        self.ubw = np.concatenate([np.full(n * (N + 1), np.inf), np.tile(ib[:, 1], N)])
        self.lbg = np.concatenate([np.zeros(self.n_eq)] + ([[-np.inf]] if W is not None else []))
        self.ubg = np.concatenate([np.zeros(self.n_eq)] + ([[1.0]] if W is not None else []))
        self.n, self.m, self.N = n, m, N
        self.w0 = self.lam_x = self.lam_g = None

    def __call__(self, x):
        n, m, N = self.n, self.m, self.N
        if self.w0 is None:
            w0 = np.concatenate([np.tile(x, N + 1), np.zeros(m * N)])
            kw = {}
        else:
            w0, kw = self.w0, {"lam_x0": self.lam_x, "lam_g0": self.lam_g}
        sol = self.solver(x0=w0, p=x, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg, ubg=self.ubg, **kw)
        w = np.asarray(sol["x"]).ravel()
        Xs = w[:n * (N + 1)].reshape(N + 1, n)
        Us = w[n * (N + 1):].reshape(N, m)
        # shift for the warm start
        Xn = np.vstack([Xs[1:], Xs[-1:]])
        Un = np.vstack([Us[1:], Us[-1:]])
        self.w0 = np.concatenate([Xn.ravel(), Un.ravel()])
        self.lam_x = np.asarray(sol["lam_x"]).ravel()
        self.lam_g = np.asarray(sol["lam_g"]).ravel()
        return np.clip(Us[0], self.lbw[n * (N + 1):][:m], self.ubw[n * (N + 1):][:m])


class GaussNewtonSQP:
    """Multiple-shooting Gauss-Newton SQP, QPs by CasADi's qrqp; warm-started by shifting;
    at most ``iters`` QPs per step (stop when the step is below tol).  Regulation without a
    terminal set (the qrqp QP has no cone constraint)."""

    def __init__(self, f, model, N, P, iters=3, tol=1e-6):
        import casadi as ca

        n, m = model.n, model.m
        self.n, self.m, self.N, self.iters, self.tol = n, m, N, iters, tol
        nw = n * (N + 1) + m * N
        w = ca.SX.sym("w", nw)
        p = ca.SX.sym("p", n)
        X = ca.reshape(w[:n * (N + 1)], n, N + 1)
        U = ca.reshape(w[n * (N + 1):], m, N)
        g = [X[:, 0] - p] + [X[:, i + 1] - f(X[:, i], U[:, i]) for i in range(N)]
        g = ca.vertcat(*g)
        Q, R = ca.DM(model.Q), ca.DM(model.R)
        J = sum(ca.mtimes([X[:, i].T, Q, X[:, i]]) + ca.mtimes([U[:, i].T, R, U[:, i]]) for i in range(N))
        J += ca.mtimes([X[:, N].T, ca.DM(P), X[:, N]])
        Hgn, grad = ca.hessian(J, w)          # the cost is quadratic: Gauss-Newton Hessian
        Jg = ca.jacobian(g, w)
        self.lin = ca.Function("lin", [w, p], [Hgn, grad, g, Jg])
        H0, _, _, A0 = self.lin(np.zeros(nw), np.zeros(n))
        self.qp = ca.conic("qp", "qrqp", {"h": H0.sparsity(), "a": A0.sparsity()},
                           {"print_iter": False, "print_header": False, "print_info": False,
                            "error_on_fail": False})
        ib = np.asarray(model.input_bounds, float)
        self.lbw = np.concatenate([np.full(n * (N + 1), -np.inf), np.tile(ib[:, 0], N)])
        self.ubw = np.concatenate([np.full(n * (N + 1), np.inf), np.tile(ib[:, 1], N)])
        self.w = None
        self.lam_a = None
        self.nw = nw

    def __call__(self, x):
        n, m, N = self.n, self.m, self.N
        w = np.concatenate([np.tile(x, N + 1), np.zeros(m * N)]) if self.w is None else self.w.copy()
        w[:n] = x
        for _ in range(self.iters):
            H, grad, g, Jg = self.lin(w, x)
            kw = {} if self.lam_a is None else {"lam_a0": self.lam_a}
            sol = self.qp(h=H, g=grad, a=Jg, lba=-g, uba=-g, lbx=self.lbw - w, ubx=self.ubw - w, **kw)
            dw = np.asarray(sol["x"]).ravel()
            self.lam_a = sol["lam_a"]
            w = w + dw
            if np.max(np.abs(dw)) <= self.tol:
                break
        Xs = w[:n * (N + 1)].reshape(N + 1, n)
        Us = w[n * (N + 1):].reshape(N, m)
        self.w = np.concatenate([np.vstack([Xs[1:], Xs[-1:]]).ravel(), np.vstack([Us[1:], Us[-1:]]).ravel()])
        return np.clip(Us[0], self.lbw[n * (N + 1):][:m], self.ubw[n * (N + 1):][:m])


# ------------------------------------------------------------------ main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--cert", default=CERT)
    ap.add_argument("--x0", type=float, nargs=4, default=[0.3, 0.0, 0.0, 0.0])
    ap.add_argument("--horizon", type=int, default=40)
    ap.add_argument("--plant", choices=["compiled", "python"], default="compiled")
    ap.add_argument("--backends", nargs="+", default=["numpy", "numba"], choices=["numpy", "numba"])
    ap.add_argument("--no-nmpc", action="store_true", help="qLMPC rows only")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    x0, K, N = np.array(args.x0), args.steps, args.horizon

    base = Controller.from_certificate(args.cert, horizon=N, iterations=2)
    model = base.model
    plant, plant_kind = make_plant(model, args.plant)
    load0 = os.getloadavg()
    print(f"ADIP, N = {N}, {K} steps from x0 = {x0.tolist()}; plant: {plant_kind}; "
          f"load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} on {os.cpu_count()} CPUs", flush=True)
    term = base.terminal.at(np.zeros(model.n_rho))
    P, W = term["P"], term["W"]
    rows = []
    backends = [b for b in args.backends if b == "numpy" or numba_available()]
    for be in backends:
        for name, opts in (("qLMPC exact ellipsoid, 2 it.", dict(iterations=2, terminal_constraint=True)),
                           ("qLMPC no terminal constr., 1 it.", dict(iterations=1, terminal_constraint=False))):
            ctrl = base.with_horizon(N, backend=be, **opts)
            ctrl.reset()
            ctrl.step(x0)
            ctrl.reset()
            log = []

            def step(x, ctrl=ctrl, log=log):
                r = ctrl.step(x)
                log.append(r)
                return r.u

            X, U, cpu, wall = closed_loop(step, plant, x0, K)
            mon = {"fallbacks": sum(1 for r in log if r.flag),
                   "terminal_active_steps": sum(1 for r in log if r.terminal_active),
                   "terminal_violations": sum(1 for r in log if r.terminal_ok is False),
                   "cost_decrease_violations": sum(1 for r in log if r.cost_decrease_ok is False),
                   "rho_outside_P": sum(1 for r in log if not r.rho_in_P),
                   "iterations": float(np.mean([r.iterations for r in log])),
                   "build_median_us": float(np.median([r.build_s for r in log[1:]]) * 1e6),
                   "solve_median_us": float(np.median([r.solve_s for r in log[1:]]) * 1e6)}
            rows.append({"controller": f"{name} [{ctrl.kernel.name}]", "kind": "tc" if opts["terminal_constraint"] else "free",
                         "cpu": stats(cpu), "wall": stats(wall), "cost": cl_cost(X, U, model.Q, model.R),
                         "fallbacks": mon["fallbacks"], "max_abs_u": float(np.abs(U).max()), "monitors": mon})
            print(_fmt(rows[-1]), flush=True)
    try:
        if args.no_nmpc:
            raise ImportError
        import casadi  # noqa: F401
    except ImportError:
        if not args.no_nmpc:
            print("casadi not installed: NMPC rows skipped (pip install casadi)")
    else:
        f = casadi_dynamics(model)
        for name, kind, make in (("IPOPT NMPC, ellipsoid", "tc", lambda: IpoptMPC(f, model, N, P, W)),
                                 ("IPOPT NMPC, no terminal constr.", "free", lambda: IpoptMPC(f, model, N, P)),
                                 ("CasADi GN-SQP (qrqp), no terminal constr.", "free",
                                  lambda: GaussNewtonSQP(f, model, N, P))):
            ctl = make()
            X, U, cpu, wall = closed_loop(ctl, plant, x0, K)
            rows.append({"controller": name, "kind": kind, "cpu": stats(cpu), "wall": stats(wall),
                         "cost": cl_cost(X, U, model.Q, model.R), "fallbacks": 0,
                         "max_abs_u": float(np.abs(U).max())})
            print(_fmt(rows[-1]), flush=True)
    load1 = os.getloadavg()
    print(f"load average at the end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    _compare(rows)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"steps": K, "horizon": N, "x0": x0.tolist(), "plant": plant_kind,
                       "loadavg_start": load0, "loadavg_end": load1, "rows": rows}, fh, indent=1)
    return rows


def _fmt(r):
    c, w = r["cpu"], r["wall"]
    return (f"{r['controller']:<48s} cpu med {c['median_us']:8.0f} p95 {c['p95_us']:8.0f} max {c['max_us']:8.0f} us | "
            f"wall med {w['median_us']:8.0f} p95 {w['p95_us']:8.0f} max {w['max_us']:8.0f} us | "
            f"cost {r['cost']:.7g} fallbacks {r['fallbacks']}")


def _compare(rows):
    by = {r["controller"]: r for r in rows}
    ip = {k: by.get(n) for k, n in (("tc", "IPOPT NMPC, ellipsoid"), ("free", "IPOPT NMPC, no terminal constr."))}
    sqp = by.get("CasADi GN-SQP (qrqp), no terminal constr.")
    for r in rows:
        if not r["controller"].startswith("qLMPC"):
            continue
        ref = ip.get(r["kind"])
        parts = [r["controller"]]
        if ref:
            parts.append(f"{ref['cpu']['median_us'] / r['cpu']['median_us']:.0f}x faster than IPOPT (cpu median), "
                         f"cost {100 * (r['cost'] / ref['cost'] - 1):+.3f}% vs IPOPT")
        if sqp:
            parts.append(f"{sqp['cpu']['median_us'] / r['cpu']['median_us']:.1f}x faster than GN-SQP (cpu median)")
        print(" | ".join(parts))


if __name__ == "__main__":
    main()
