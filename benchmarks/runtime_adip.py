"""Per-step time of ADIP qLMPC (N = 40) against a plain numpy qLMPC and nonlinear MPC with CasADi.

    python benchmarks/runtime_adip.py [--steps K] [--cert certificates/adip.corollary-3.1.constant.json]
                                      [--plant compiled|python] [--json OUT.json]

Prints ONE table from one run (every controller in the same process, in closed loop with the
full ADIP equations of motion, same x0, same K):

  (a) x0 = [0.1, 0, 0, 0], terminal cost of the certificate, no terminal set, 1 iteration:
      lpvcert numba, lpvcert numpy, a plain numpy condensed qLMPC + daqp.solve (written here:
      PlainQLMPC), CasADi IPOPT NMPC (multiple shooting, primal-dual warm start) and a CasADi
      Gauss-Newton SQP (qrqp, multiple shooting, warm-started, at most 3 QPs);
  (b) x0 = [0.7, 0, 0, 0], the certified exact terminal ellipsoid (certificate loaded with
      load_verified(..., prove=False)), 2 iterations: lpvcert numba, lpvcert numpy (standard
      qLMPC, Figure 3.1a), the exact qLMPC iterations of benchmarks/exact_adip.py (the compiled
      Riccati step, Gauss-Newton, 2 iterations: lpvcert.runtime.exact.ExactController, the
      certificate's terminal ingredients and set; it converges to the NMPC optimum, not to the
      qLMPC fixed point), IPOPT with the same ellipsoid.  With N = 40 the ellipsoid is active on
      the first steps only; the notes give the median over those steps (benchmarks/exact_adip.py
      (b') has a variant where it is active on most steps);
  (c) examples/adip_full.toml: the ADIP's full equations of motion as an exact qLPV model with
      4 states and 4 scheduling parameters (rho = x), x0 = [1.0, 0, 0, 0] (a large swing of
      the arm), no input bounds, terminal weight the Riccati solution at rho = 0, the qLMPC
      iterated to convergence (max |X^l - X^(l-1)| <= 1e-6, at most 50 iterations; the plain
      reference likewise), GN-SQP to convergence (at most 50 QPs): lpvcert numba, lpvcert
      numpy, plain numpy qLMPC, IPOPT, GN-SQP; the notes give the mean iterations per step
      and the time per iteration.

Columns: median and p95 thread CPU time of the controller call per step (the first step, with
its setup, left out), IPOPT's median over the row's (x IPOPT), the closed-loop cost
sum_k x_k' Q x_k + u_k' R u_k and its gap to IPOPT's, and for lpvcert the medians of the
per-step time_build_s, time_qp_s + time_terminal_s and time_monitors_s (the compiled kernel
times its phases by the monotonic clock, scaled to the step's thread CPU time: see
docs/run-file.md).  Every lpvcert controller runs the full
monitors (no lean mode).  The load average (/proc/loadavg) at the start and the end is printed
with the numbers: on a shared machine the absolute times are inflated, the ratios in one run
are the comparable figures.

The plant between two steps: ``compiled`` (default when numba is installed) integrates the
model's [nonlinear] equations with the same RK4 sub-steps as ``model.plant_step`` in compiled
code, checked against it at start-up; ``python`` uses ``model.plant_step`` itself (about 2 ms of
interpreted numpy per sample, which evicts the caches between two controller steps).  Needs
casadi for the NMPC rows (the `bench` extra).  Never used as a timed test.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

# One BLAS thread (before numpy loads): the per-step matrices are small, and a multi-threaded
# OpenBLAS on a shared 2-core machine spins: a 160x160x40 product measured 97 us with one
# thread and 1-8 ms of CPU with two.  A control loop should run this way too (docs/internals.md).
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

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
        self.iterations = []

    def __call__(self, x):
        n, m, N = self.n, self.m, self.N
        w = np.concatenate([np.tile(x, N + 1), np.zeros(m * N)]) if self.w is None else self.w.copy()
        w[:n] = x
        for it in range(self.iters):
            H, grad, g, Jg = self.lin(w, x)
            kw = {} if self.lam_a is None else {"lam_a0": self.lam_a}
            sol = self.qp(h=H, g=grad, a=Jg, lba=-g, uba=-g, lbx=self.lbw - w, ubx=self.ubw - w, **kw)
            dw = np.asarray(sol["x"]).ravel()
            self.lam_a = sol["lam_a"]
            w = w + dw
            if np.max(np.abs(dw)) <= self.tol:
                break
        self.iterations.append(it + 1)
        Xs = w[:n * (N + 1)].reshape(N + 1, n)
        Us = w[n * (N + 1):].reshape(N, m)
        self.w = np.concatenate([np.vstack([Xs[1:], Xs[-1:]]).ravel(), np.vstack([Us[1:], Us[-1:]]).ravel()])
        return np.clip(Us[0], self.lbw[n * (N + 1):][:m], self.ubw[n * (N + 1):][:m])


class PlainQLMPC:
    """The reference a user would write: condensed qLMPC in plain numpy + daqp.solve, one QP per
    step on the scheduling of the shifted previous solution (Figure 3.1a with 1 iteration),
    Gamma row by row in a Python loop, H = 2 (Gamma' Qhat Gamma + Rhat), no monitors."""

    def __init__(self, model, N, P, iterations=1, tol=None):
        import daqp

        from lpvcert.runtime.kernel import ModelKernel
        self.daqp, self.k, self.N, self.L = daqp, ModelKernel(model), N, iterations
        self.n, self.m = model.n, model.m
        self.Q, self.R, self.P = np.asarray(model.Q, float), np.asarray(model.R, float), np.asarray(P, float)
        ib = np.clip(np.asarray(model.input_bounds, float), -1e30, 1e30)     # daqp: finite bounds
        self.lb, self.ub = np.tile(ib[:, 0], N), np.tile(ib[:, 1], N)
        self.tol = tol
        self.iterations = []
        self.Qh = np.kron(np.eye(N), self.Q)
        self.Qh[-self.n:, -self.n:] = self.P
        self.Rh = np.kron(np.eye(N), self.R)
        self.U = np.zeros((N, self.m))
        self.X = None

    def __call__(self, x):
        N, n, m = self.N, self.n, self.m
        X = np.tile(x, (N, 1)) if self.X is None else self.X
        U = self.U
        for it in range(self.L):
            rho = self.k.schedule(np.vstack([x, X[:-1]]), U)
            A, B = self.k.AB(rho)
            G = np.zeros((N * n, N * m))
            free = np.empty((N, n))
            xi = x
            for i in range(N):
                xi = A[i] @ xi
                free[i] = xi
                if i:
                    G[i * n:(i + 1) * n, :i * m] = A[i] @ G[(i - 1) * n:i * n, :i * m]
                G[i * n:(i + 1) * n, i * m:(i + 1) * m] = B[i]
            H = 2.0 * (G.T @ self.Qh @ G + self.Rh)
            g = 2.0 * (G.T @ (self.Qh @ free.ravel()))
            Uv, _, flag, _ = self.daqp.solve(H, g, np.zeros((0, N * m)), self.ub.copy(), self.lb.copy(),
                                             np.zeros(N * m, np.int32))
            U = np.asarray(Uv).reshape(N, m)
            Xn = (free.ravel() + G @ Uv).reshape(N, n)
            delta = float(np.abs(Xn - X).max())
            X = Xn
            if self.tol is not None and delta <= self.tol:
                break
        self.iterations.append(it + 1)
        self.U = np.vstack([U[1:], U[-1:]])
        self.X = np.vstack([X[1:], X[-1:]])
        return U[0]


def _run(ctl, plant, x0, K, log=None):
    X, U, cpu, wall = closed_loop(ctl, plant, x0, K)
    return X, U, cpu


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--cert", default=CERT)
    ap.add_argument("--horizon", type=int, default=40)
    ap.add_argument("--plant", choices=["compiled", "python"], default="compiled")
    ap.add_argument("--no-nmpc", action="store_true", help="qLMPC rows only")
    ap.add_argument("--no-full", action="store_true", help="skip scenario (c)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from lpvcert.runtime import load_verified
    K, N = args.steps, args.horizon
    verified = load_verified(args.cert, prove=False)
    base = Controller.from_certificate(verified, horizon=N, iterations=2)
    model = base.model
    plant, plant_kind = make_plant(model, args.plant)
    up0 = open("/proc/loadavg").read().split()[:3] if os.path.exists("/proc/loadavg") else os.getloadavg()
    term = base.terminal.at(np.zeros(model.n_rho))
    P, W = term["P"], term["W"]
    have_casadi = False
    if not args.no_nmpc:
        try:
            import casadi  # noqa: F401
            have_casadi = True
            f = casadi_dynamics(model)
        except ImportError:
            print("casadi not installed: NMPC rows skipped (pip install casadi)")
    backends = ["numba"] + ["numpy"] if numba_available() else ["numpy"]
    scen = [("a", "ADIP, no terminal constr., 1 it.", np.array([0.1, 0.0, 0.0, 0.0]),
             dict(iterations=1, terminal_constraint=False), False),
            ("b", "ADIP, exact terminal ellipsoid, 2 it.", np.array([0.7, 0.0, 0.0, 0.0]),
             dict(iterations=2, terminal_constraint=True), True)]
    rows = []
    for key, title, x0, opts, tc in scen:
        entries = []
        for be in backends:
            ctrl = base.with_horizon(N, backend=be, **opts)
            ctrl.step(x0)
            ctrl.reset()
            log = []

            def step(x, ctrl=ctrl, log=log):
                r = ctrl.step(x)
                log.append(r)
                return r.u

            X, U, cpu = _run(step, plant, x0, K)
            act = np.array([r.terminal_active for r in log])
            entries.append((f"lpvcert {be}", X, U, cpu, act, sum(bool(r.flag) for r in log),
                            float(np.median([r.time_build_s for r in log[1:]])),
                            float(np.median([r.time_qp_s + r.time_terminal_s for r in log[1:]])),
                            float(np.median([r.time_monitors_s for r in log[1:]])), None))
        if tc and numba_available():
            entries.append(_exact_row(verified, N, x0, opts["iterations"], plant, K))
        if not tc:
            X, U, cpu = _run(PlainQLMPC(model, N, P), plant, x0, K)
            entries.append(("plain numpy qLMPC + daqp", X, U, cpu, None, 0, None, None, None, None))
        if have_casadi:
            X, U, cpu = _run(IpoptMPC(f, model, N, P, W if tc else None), plant, x0, K)
            entries.append(("CasADi IPOPT NMPC (MS, warm)", X, U, cpu, None, 0, None, None, None, None))
            if not tc:
                X, U, cpu = _run(GaussNewtonSQP(f, model, N, P), plant, x0, K)
                entries.append(("CasADi GN-SQP qrqp (MS, <= 3 it.)", X, U, cpu, None, 0, None, None, None, None))
        rows += _rows(key, title, entries, model)
    if not args.no_full:
        rows += scenario_c(args, K, N, have_casadi)
    up1 = open("/proc/loadavg").read().split()[:3] if os.path.exists("/proc/loadavg") else os.getloadavg()
    _table(rows, K, N, plant_kind, up0, up1)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"steps": K, "horizon": N, "plant": plant_kind, "loadavg_start": up0,
                       "loadavg_end": up1, "rows": rows}, fh, indent=1)
    return rows


def _exact_row(verified, N, x0, iterations, plant, K):
    """The exact qLMPC row of (b): lpvcert.runtime.exact.ExactController (compiled Riccati step,
    Gauss-Newton, ``iterations`` per step) with the certificate's terminal ingredients and set,
    as benchmarks/exact_adip.py builds it; the step's phases are not split (build/qp columns
    empty)."""
    from lpvcert.runtime.exact import ExactController

    ctrl = ExactController(verified.model, N, certificate=verified, tol=1e-8, iterations=iterations, kkt_tol=1e-6,
                           hessian="gauss-newton")
    ctrl.step(x0)                                  # compile / load the kernels outside the timed run
    ctrl.reset()
    log = []

    def step(x):
        r = ctrl.step(x)
        log.append(r)
        return r.u

    X, U, cpu = _run(step, plant, x0, K)
    act = np.array([r.terminal_active for r in log])
    return (f"lpvcert exact GN, {iterations} it.", X, U, cpu, act, sum(bool(r.flag) for r in log), None, None, None,
            None)


def _rows(key, title, entries, model):
    """The table rows of one scenario (ratios and cost gaps against its IPOPT row)."""
    rows = []
    ip = next((e for e in entries if e[0].startswith("CasADi IPOPT")), None)
    ip_med = float(np.median(ip[3][1:])) if ip else None
    ip_cost = cl_cost(ip[1], ip[2], model.Q, model.R) if ip else None
    for name, X, U, cpu, act, flags, tb, tq, tm, its in entries:
        t = cpu[1:] * 1e6
        cost = cl_cost(X, U, model.Q, model.R)
        row = {"scenario": key, "title": title, "controller": name, "median_us": float(np.median(t)),
               "p95_us": float(np.percentile(t, 95)), "cost": cost, "fallbacks": flags,
               "ratio_ipopt": (ip_med * 1e6 / float(np.median(t))) if ip else None,
               "gap_ipopt_pct": (100.0 * (cost / ip_cost - 1.0)) if ip else None,
               "build_us": None if tb is None else tb * 1e6, "qp_us": None if tq is None else tq * 1e6,
               "monitors_us": None if tm is None else tm * 1e6}
        if act is not None and act[1:].any():
            ta = cpu[1:][act[1:]] * 1e6
            row["active_steps"] = int(act.sum())
            row["active_timed_steps"] = int(ta.size)
            row["active_median_us"] = float(np.median(ta))
        if its is not None and len(its) > 1:
            its = np.asarray(its[1:], float)
            row["mean_iterations"] = float(its.mean())
            row["us_per_iteration"] = float(np.median(t / its))
        rows.append(row)
    return rows


def scenario_c(args, K, N, have_casadi):
    """(c): the 4-state, 4-parameter exact qLPV ADIP, large swing, unconstrained, iterated to
    convergence (see the module docstring)."""
    from scipy.linalg import solve_discrete_are

    from lpvcert.model import load_model

    model = load_model(os.path.join(HERE, "..", "examples", "adip_full.toml"))
    plant, _ = make_plant(model, args.plant)
    A0, B0 = model.AB(np.zeros(model.n_rho))
    P = solve_discrete_are(A0, B0, model.Q, model.R)
    P = 0.5 * (P + P.T)
    x0 = np.array([1.0, 0.0, 0.0, 0.0])
    L, tol = 50, 1e-6
    entries = []
    for be in (["numba"] if numba_available() else []) + ["numpy"]:
        ctrl = Controller.uncertified(model, N, P=P, iterations=L, tol=tol, backend=be)
        ctrl.step(x0)
        ctrl.reset()
        log = []

        def step(x, ctrl=ctrl, log=log):
            r = ctrl.step(x)
            log.append(r)
            return r.u

        X, U, cpu = _run(step, plant, x0, K)
        entries.append((f"lpvcert {be}", X, U, cpu, None, sum(bool(r.flag) for r in log),
                        float(np.median([r.time_build_s for r in log[1:]])),
                        float(np.median([r.time_qp_s + r.time_terminal_s for r in log[1:]])),
                        float(np.median([r.time_monitors_s for r in log[1:]])), [r.iterations for r in log]))
    plain = PlainQLMPC(model, N, P, iterations=L, tol=tol)
    X, U, cpu = _run(plain, plant, x0, K)
    entries.append(("plain numpy qLMPC + daqp", X, U, cpu, None, 0, None, None, None, plain.iterations))
    if have_casadi:
        f = casadi_dynamics(model)
        X, U, cpu = _run(IpoptMPC(f, model, N, P), plant, x0, K)
        entries.append(("CasADi IPOPT NMPC (MS, warm)", X, U, cpu, None, 0, None, None, None, None))
        gn = GaussNewtonSQP(f, model, N, P, iters=L, tol=tol)
        X, U, cpu = _run(gn, plant, x0, K)
        entries.append(("CasADi GN-SQP qrqp (MS, to conv.)", X, U, cpu, None, 0, None, None, None, gn.iterations))
    return _rows("c", "ADIP full eq. (4 states, 4 params), x0 = [1, 0, 0, 0], unconstr., to conv.",
                 entries, model)


def _table(rows, K, N, plant_kind, up0, up1):
    print(f"ADIP qLMPC, N = {N}, {K} steps; per-step thread CPU time of the controller call (first step left out); "
          f"plant {plant_kind}; load average {' '.join(map(str, up0))} -> {' '.join(map(str, up1))} "
          f"on {os.cpu_count()} CPUs")
    hdr = (f"{'':3s}{'controller':36s}{'median us':>10s}{'p95 us':>9s}{'x IPOPT':>9s}{'cl. cost':>12s}"
           f"{'gap %':>9s}{'build us':>9s}{'qp us':>8s}{'mon us':>8s}  notes")
    print(hdr)
    print("-" * len(hdr))
    last = None
    for r in rows:
        if r["scenario"] != last:
            print(f"({r['scenario']}) {r['title']}")
            last = r["scenario"]
        ratio = f"{r['ratio_ipopt']:.0f}" if r["ratio_ipopt"] is not None else "-"
        gap = f"{r['gap_ipopt_pct']:+.3f}" if r["gap_ipopt_pct"] is not None else "-"
        tb = f"{r['build_us']:.0f}" if r.get("build_us") is not None else "-"
        tq = f"{r['qp_us']:.0f}" if r.get("qp_us") is not None else "-"
        tm = f"{r['monitors_us']:.1f}" if r.get("monitors_us") is not None else "-"
        notes = []
        if "mean_iterations" in r:
            notes.append(f"{r['mean_iterations']:.2f} it./step, {r['us_per_iteration']:.0f} us/it.")
        if "active_steps" in r:
            notes.append(f"ellipsoid active on {r['active_steps']} steps, median {r['active_median_us']:.0f} us over "
                         f"the {r['active_timed_steps']} after the first")
        if r["fallbacks"]:
            notes.append(f"{r['fallbacks']} fallbacks")
        print(f"{'':3s}{r['controller']:36s}{r['median_us']:10.0f}{r['p95_us']:9.0f}{ratio:>9s}{r['cost']:12.6g}"
              f"{gap:>9s}{tb:>9s}{tq:>8s}{tm:>8s}  {'; '.join(notes)}")


if __name__ == "__main__":
    main()
