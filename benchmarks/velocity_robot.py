"""Velocity-form qLMPC (4.16) on the 2-DOF robot of Section 4.4 against CasADi IPOPT, same run.

    python benchmarks/velocity_robot.py [--steps K] [--horizon N] [--iterations L]
                                        [--constraint ceiling|circle] [--penalty RHO]
                                        [--ipopt-hard] [--no-numpy] [--json OUT.json]

All controllers run in the same process, in closed loop with the same nonlinear plant
(model.plant_trajectory: RK4 sub-steps of the full robot equations, torque held), from the
scenario of examples/robot_velocity.toml (y0 = [0, -pi/2] -> y_sp = [0, pi/2], |tau| <= 2.5):

  lpvcert compiled  VelocityController(backend="numba"): the whole step in one compiled call
             (lpvcert.runtime._numba_velocity: condensing, the Goldfarb-Idnani QP warm-started
             from the shifted active set), qLMPC iterations of Figure 3.1a, the obstacle
             linearized (3.21)/(3.22) at the previous prediction, warm start = Step I;
  lpvcert numpy     the same controller with backend="numpy" (numpy condensing + DAQP);
  IPOPT      the SAME problem as an NLP (CasADi, multiple shooting): the same discrete velocity
             model (4.10) xi+ = A(rho) xi + B(rho) Du with the absolute state carried as
             x+ = x + Ax(rho) xi + Bx(rho) Du and rho = varrho(x_i, u_i) exactly as
             VelocityModel.matrices (Euler (4.20) or Taylor), the same cost (4.16a) with
             P = alpha Q1, the input bounds (4.16d), the terminal equality delta x_N = 0 (4.16e)
             and the obstacle h_c(x_i) <= b in its NONLINEAR form on x_2..x_N (under Euler no
             Du moves x_1: lpvcert drops those rows too); warm start: the shifted primal
             solution and the previous multipliers.

Why IPOPT "failed" on 140 of 600 steps with hard obstacle rows (--ipopt-hard or --penalty 0):
not the warm start (cold starts fail too: 4 of the first 5 such steps infeasible, the fifth at
the iteration limit) nor the tolerances (the violation is far above IPOPT's 1e-8), but
infeasibility.
Under Euler x_1 is fixed by the current state and x_2 = x_1 + Ts (Phi dx_0 + Fu Du_0); while
the arm slides along the ceiling with saturated torque the plant (RK4, not the Euler model) sits
a little past what the model predicted, and no admissible Du_0 brings x_2 below b: the worst
row is always x_2's, by 2e-6 to 6.5e-5 m (Infeasible_Problem_Detected x136,
Maximum_Iterations_Exceeded x4).  lpvcert's QP stays feasible only because its row is the
linearization at the previous prediction; its prediction misses the exact h_c at x_2 by the
same amount (its `violation` monitor).  So by default IPOPT gets the obstacle rows with an exact
L1 penalty, h_c(x_i) - s_i <= b, s_i >= 0, + RHO sum s_i (RHO = 1e6): the hard solution
whenever the hard NLP is feasible, the least violation otherwise; it then never fails.

Columns: thread CPU time of the controller call per step (median, p95; the first step left
out), IPOPT's (first IPOPT row) median over the row's, the closed-loop cost
(lpvcert.runtime.velocity.closed_loop_cost: sum ||y - y_sp||_Q1^2 + ||delta x||_Q2^2 +
||Du||_R^2 along the run) and its gap to IPOPT's, the constraint on the plant's own trajectory
(every RK4 sub-step): min of b - h_c (b the imposed bound with its 5 mm back-off) and how many
sub-steps have h_c > b, and the true obstacle's clearance (ceiling: l_c - max p_z, l_c = 0.55 m;
circle: min |p - c| - r, r = 0.4 m), the final tracking error and the failure counts (lpvcert:
fallback steps / steps the compiled QP handed to DAQP; IPOPT: unsuccessful solves, whose
returned iterate is still applied, as a deployed NMPC would).  `uptime` (load average) is
printed at the start and the end: on a shared machine absolute times are inflated; the ratio
within one run is the comparable figure.  Never used as a timed test.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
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
from lpvcert.runtime.velocity import VelocityController, closed_loop_cost  # noqa: E402

ROBOT = os.path.join(HERE, "..", "examples", "robot_velocity.toml")
L1, L2 = 0.3048, 0.4064                       # Table 4.1 (as in the model file)
TRUE = {"ceiling": 0.55, "circle": (0.4, 0.8, 0.4)}   # the obstacles without the back-off (4.21), (4.23)


def uptime():
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return " ".join(open("/proc/loadavg").read().split()[:3])


def end_effector(X):
    X = np.atleast_2d(X)
    t1, t12 = X[:, 0], X[:, 0] + X[:, 1]
    return np.column_stack([L1 * np.sin(t1) + L2 * np.sin(t12), L1 * np.cos(t1) + L2 * np.cos(t12)])


# ------------------------------------------------------------------ CasADi: the same problem
def casadi_velocity(model):
    """(A, B, Ax, Bx)(x, u) of VelocityModel.matrices as one CasADi function."""
    import casadi as ca
    from runtime_adip import _to_casadi

    nx, m, l = model.nx, model.m, model.l
    n = l + nx
    xs, us = ca.SX.sym("x", nx), ca.SX.sym("u", m)
    subs = {**{s: xs[i] for i, s in enumerate(model.x_symbols)}, **{s: us[i] for i, s in enumerate(model.u_symbols)}}
    Fx_e, Fu_e, Hx_e = model.jacobian_exprs

    def mat(E):
        return ca.vertcat(*[ca.horzcat(*[_to_casadi(E[i, j], subs) for j in range(E.shape[1])])
                            for i in range(E.shape[0])])

    Fx, Fu, Hx = mat(Fx_e), mat(Fu_e), mat(Hx_e)
    if model.time != "continuous":
        raise SystemExit("this benchmark is for the continuous-time robot")
    Ts = model.Ts
    order = 1 if model.discretization["method"] == "euler" else model.discretization["order"]
    S, term = ca.SX.zeros(nx, nx), ca.SX.eye(nx)
    for i in range(1, order + 1):
        S = S + (Ts / i) * term
        term = (Ts / i) * ca.mtimes(term, Fx)
    Phi = ca.SX.eye(nx) + ca.mtimes(S, Fx)
    A = ca.vertcat(ca.horzcat(ca.SX.eye(l), ca.mtimes(Hx, S)), ca.horzcat(ca.SX.zeros(nx, l), Phi))
    Bbar = ca.vertcat(ca.SX.zeros(l, m), Fu)
    Ax = ca.horzcat(ca.SX.zeros(nx, l), S)
    if model.discretization["method"] == "euler":
        B, Bx = Bbar, ca.SX.zeros(nx, m)
    else:
        B, Bx = ca.mtimes(A, Bbar), ca.mtimes(S, Fu)
    return ca.Function("vel", [xs, us], [A, B, Ax, Bx]), n


class IpoptVelocity:
    """(4.16) as an NLP, multiple shooting over w = (xi_0..N, x_0..N, Du_0..N-1)."""

    def __init__(self, model, N, constraints, y_sp, penalty=1e6):
        import casadi as ca
        from runtime_adip import _to_casadi

        f, n = casadi_velocity(model)
        nx, m, l = model.nx, model.m, model.l
        self.N, self.n, self.nx, self.m = N, n, nx, m
        XI, X, DU = ca.SX.sym("XI", n, N + 1), ca.SX.sym("X", nx, N + 1), ca.SX.sym("DU", m, N)
        first = 2 if model.discretization["method"] == "euler" else 1
        hs = list(constraints)
        soft = penalty is not None and penalty > 0
        SL = ca.SX.sym("SL", len(hs) * (N + 1 - first)) if soft else ca.SX.zeros(0)
        p = ca.SX.sym("p", n + nx + m)          # xi_k, x_k, u_{k-1}
        xi0, x0, up = p[:n], p[n:n + nx], p[n + nx:]
        Q1, Q2, R = ca.DM(model.Q1), ca.DM(model.Q2), ca.DM(model.R)
        Pt, ysp = ca.DM(model.P_terminal), ca.DM(np.asarray(y_sp, float))
        g, lbg, ubg = [XI[:, 0] - xi0, X[:, 0] - x0], [np.zeros(n + nx)], [np.zeros(n + nx)]
        J, u = 0, up
        ib = np.asarray(model.input_bounds, float)
        for i in range(N):
            u = u + DU[:, i]
            A, B, Ax, Bx = f(X[:, i], u)
            e = XI[:l, i] - ysp
            d = XI[l:, i]
            J += ca.mtimes([e.T, Q1, e]) + ca.mtimes([d.T, Q2, d]) + ca.mtimes([DU[:, i].T, R, DU[:, i]])
            g += [XI[:, i + 1] - (ca.mtimes(A, XI[:, i]) + ca.mtimes(B, DU[:, i])),
                  X[:, i + 1] - (X[:, i] + ca.mtimes(Ax, XI[:, i]) + ca.mtimes(Bx, DU[:, i]))]
            lbg += [np.zeros(n + nx)]
            ubg += [np.zeros(n + nx)]
            g.append(u)                                           # (4.16d)
            lbg.append(ib[:, 0]); ubg.append(ib[:, 1])
        e = XI[:l, N] - ysp
        J += ca.mtimes([e.T, Pt, e])
        g.append(XI[l:, N]); lbg.append(np.zeros(nx)); ubg.append(np.zeros(nx))   # (4.16e)
        # the obstacle, nonlinear, on x_1..x_N; under Euler (Bx = 0) x_1 is fixed by the current
        # state, and lpvcert drops those rows (reported as a violation), so they are dropped here too
        # soft: h_c(x_i) - s_i <= b, s_i >= 0, + penalty * sum s_i (an exact L1 penalty: the hard
        # solution whenever the hard NLP is feasible and penalty exceeds its multipliers)
        k = 0
        for c in hs:
            for i in range(first, N + 1):
                sub = {s: X[j, i] for j, s in enumerate(model.x_symbols)}
                g.append(_to_casadi(c.expr, sub) - (SL[k] if soft else 0))
                lbg.append([-np.inf]); ubg.append([c.upper])
                k += 1
        if soft:
            J += penalty * ca.sum1(SL)
        self.n_slack = int(SL.shape[0])
        w = ca.vertcat(ca.vec(XI), ca.vec(X), ca.vec(DU), SL)
        self.solver = ca.nlpsol("ipopt", "ipopt", {"x": w, "f": J, "g": ca.vertcat(*g), "p": p},
                                {"print_time": False, "ipopt": {"print_level": 0, "tol": 1e-8, "sb": "yes",
                                                                "warm_start_init_point": "yes", "mu_init": 1e-6,
                                                                "max_iter": 500}})
        self.lbg, self.ubg = np.concatenate([np.ravel(v) for v in lbg]), np.concatenate([np.ravel(v) for v in ubg])
        nw = int(w.shape[0])
        self.lbx, self.ubx = np.full(nw, -np.inf), np.full(nw, np.inf)
        self.lbx[nw - self.n_slack:] = 0.0
        self.slack_steps, self.slack_max = 0, 0.0
        self.model, self.w0, self.lam_g, self.lam_x = model, None, None, None
        self.failures = 0
        self.statuses = {}

    def __call__(self, x, u_prev):
        N, n, nx, m = self.N, self.n, self.nx, self.m
        xi = self.model.velocity_state(x, u_prev)
        if self.w0 is None:
            w0, kw = np.concatenate([np.tile(xi, N + 1), np.tile(x, N + 1), np.zeros(m * N + self.n_slack)]), {}
        else:
            w0, kw = self.w0, {"lam_g0": self.lam_g, "lam_x0": self.lam_x}
        sol = self.solver(x0=w0, p=np.concatenate([xi, x, u_prev]), lbg=self.lbg, ubg=self.ubg, lbx=self.lbx,
                          ubx=self.ubx, **kw)
        st = self.solver.stats()
        if not st.get("success", False):
            self.failures += 1
            self.statuses[st.get("return_status", "?")] = self.statuses.get(st.get("return_status", "?"), 0) + 1
        w = np.asarray(sol["x"]).ravel()
        XI = w[:n * (N + 1)].reshape(N + 1, n)
        X = w[n * (N + 1):(n + nx) * (N + 1)].reshape(N + 1, nx)
        DU = w[(n + nx) * (N + 1):(n + nx) * (N + 1) + N * m].reshape(N, m)
        sl = w[(n + nx) * (N + 1) + N * m:]
        if sl.size and sl.max() > 1e-9:
            self.slack_steps += 1
            self.slack_max = max(self.slack_max, float(sl.max()))
        self.w0 = np.concatenate([np.vstack([XI[1:], XI[-1:]]).ravel(), np.vstack([X[1:], X[-1:]]).ravel(),
                                  np.vstack([DU[1:], np.zeros((1, m))]).ravel(), np.zeros(sl.size)])
        self.lam_g, self.lam_x = np.asarray(sol["lam_g"]).ravel(), np.asarray(sol["lam_x"]).ravel()
        ib = self.model.input_bounds
        return np.clip(u_prev + DU[0], ib[:, 0], ib[:, 1])


# ------------------------------------------------------------------ the closed loop
def closed_loop(step, model, x0, K):
    """step(x, u_prev) -> u; the plant's RK4 sub-steps recorded.  Returns a run dict."""
    x = np.asarray(x0, float).copy()
    u_prev = model.equilibrium_input(x)
    X, U, Xsub, cpu = [x.copy()], [], [], []
    for _ in range(K):
        c0 = time.thread_time()
        u = np.asarray(step(x, u_prev), float)
        cpu.append(time.thread_time() - c0)
        traj = model.plant_trajectory(x, u)
        Xsub.append(traj)
        x, u_prev = traj[-1].copy(), u
        X.append(x.copy()); U.append(u.copy())
    return {"x": np.array(X), "u": np.array(U), "x_sub": np.array(Xsub), "cpu": np.array(cpu)}


def clearance(run, cons, which):
    """(min over the plant's sub-steps of b - h_c for the imposed constraints, the number of
    sub-steps with h_c > b, min clearance of the true obstacle)."""
    Xs = run["x_sub"].reshape(-1, run["x_sub"].shape[-1])
    gaps = np.min([c.upper - h(Xs)[:, 0] for c, h, _ in cons], axis=0)
    P = end_effector(Xs)
    if which == "ceiling":
        true = TRUE["ceiling"] - float(P[:, 1].max())
    else:
        cx, cz, r = TRUE["circle"]
        true = float(np.hypot(P[:, 0] - cx, P[:, 1] - cz).min()) - r
    return float(gaps.min()), int(np.sum(gaps < 0)), true


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--horizon", type=int, default=20)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--constraint", choices=["ceiling", "circle"], default="ceiling")
    ap.add_argument("--penalty", type=float, default=1e6,
                    help="IPOPT's exact L1 penalty on the obstacle slacks (0: hard rows, the NLP of earlier runs)")
    ap.add_argument("--ipopt-hard", action="store_true", help="also run IPOPT with hard obstacle rows")
    ap.add_argument("--no-numpy", action="store_true", help="leave out lpvcert's numpy/DAQP row")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    K, N = args.steps, args.horizon
    with open(ROBOT, "rb") as fh:
        spec = tomllib.load(fh)
    if args.constraint == "circle":
        spec["cost"]["Q"][1][1] = 4.0                       # Q1 = diag(1, 4) for the circle (4.4.3)
    model = model_from_dict(spec, source=ROBOT)
    x0 = np.asarray(model.simulation["x0"], float)
    up0 = uptime()
    backends = ["numba"] + ([] if args.no_numpy else ["numpy"])
    ctrls = {b: VelocityController(model, horizon=N, iterations=args.iterations, tol=1e-5,
                                   constraints=(args.constraint,), backend=b) for b in backends}
    ctrl = ctrls["numba"]
    ysp = ctrl.y_sp.copy()
    cons = ctrl._cfun
    runs = []
    for b, c in ctrls.items():
        fb = []

        def lpv_step(x, u_prev, c=c, fb=fb):
            r = c.step(x, u_prev)
            if r.flag:
                fb.append(r.flag)
            return r.u
        label = ("lpvcert compiled (numba, GI QP)" if b == "numba" else "lpvcert numpy (DAQP)") + f", <= {args.iterations} it."
        runs.append((label, lpv_step, (lambda c=c, fb=fb: f"{len(fb)}/{c.kernel_fallbacks}"), None))
    ips = []
    try:
        variants = [args.penalty] + ([0.0] if args.ipopt_hard and args.penalty else [])
        for pen in variants:
            ip = IpoptVelocity(model, N, [c for c, _, _ in cons], ysp, penalty=pen)
            ips.append(ip)
            name = "CasADi IPOPT (same NLP, " + (f"L1 slack {pen:.0e})" if pen else "hard rows)")
            runs.append((name, ip, (lambda ip=ip: f"{ip.failures}"), ip))
    except ImportError:
        print("casadi not installed: the IPOPT rows are skipped (pip install casadi)")
    rows = []
    for name, step, nfail, ip in runs:
        run = closed_loop(step, model, x0, K)
        run["y_sp"] = np.tile(ysp, (K, 1))
        t = run["cpu"][1:] * 1e6
        imp, nviol, true = clearance(run, cons, args.constraint)
        err = float(np.abs(model.h(run["x"][-1]) - ysp).max())
        rows.append({"controller": name, "median_us": float(np.median(t)), "p95_us": float(np.percentile(t, 95)),
                     "cost": closed_loop_cost(run, ctrl), "clearance_imposed_mm": 1e3 * imp,
                     "substeps_past_b": nviol, "substeps": int(run["x_sub"].shape[0] * run["x_sub"].shape[1]),
                     "clearance_true_mm": 1e3 * true, "final_error": err, "failures": nfail(),
                     "umax": float(np.abs(run["u"]).max()),
                     "slack_steps": None if ip is None else ip.slack_steps,
                     "slack_max_mm": None if ip is None else 1e3 * ip.slack_max,
                     "ipopt_statuses": None if ip is None else dict(ip.statuses), "u": run["u"]})
    up1 = uptime()
    for ip, r in zip(ips, [r for r in rows if r["ipopt_statuses"] is not None]):
        if ip.statuses:
            print(f"{r['controller']}: unsuccessful returns:", ", ".join(f"{k} x{v}" for k, v in sorted(ip.statuses.items())))
        if ip.n_slack:
            print(f"{r['controller']}: slack > 1e-9 on {ip.slack_steps} steps, largest {1e3 * ip.slack_max:.4f} mm")
    ref = next((r for r in rows if r["controller"].startswith("CasADi")), None)
    print(f"robot velocity-form qLMPC, N = {N}, {K} steps (Ts = {model.Ts} s), obstacle: {args.constraint}; "
          "per-step thread CPU time of the controller call (first step left out); clearance on the plant's "
          f"{model.substeps} RK4 sub-steps per sample")
    print(f"uptime at start: {up0}")
    print(f"uptime at end:   {up1}")
    hdr = (f"{'controller':42s}{'median us':>10s}{'p95 us':>9s}{'x IPOPT':>8s}{'cl. cost':>11s}{'gap %':>8s}"
           f"{'clr b mm':>9s}{'#>b':>6s}{'clr obst mm':>12s}{'|e_K|':>9s}{'max|u|':>7s}{'fail':>7s}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        ratio = f"{ref['median_us'] / r['median_us']:.1f}" if ref else "-"
        gap = f"{100 * (r['cost'] / ref['cost'] - 1):+.3f}" if ref else "-"
        print(f"{r['controller']:42s}{r['median_us']:10.0f}{r['p95_us']:9.0f}{ratio:>8s}{r['cost']:11.6g}{gap:>8s}"
              f"{r['clearance_imposed_mm']:9.3f}{r['substeps_past_b']:6d}{r['clearance_true_mm']:12.2f}"
              f"{r['final_error']:9.2e}{r['umax']:7.3f}{r['failures']:>7s}")
    if len(rows) > 1 and not args.no_numpy:
        print(f"max |u_compiled - u_numpy| over the run: {np.abs(rows[0]['u'] - rows[1]['u']).max():.2e}")
    print("clr b: min of b - h_c on the sub-steps (b: the imposed bound, with the 5 mm back-off); #>b: sub-steps "
          f"(of {rows[0]['substeps']}) with h_c > b; clr obst: "
          + ("l_c - max p_z, l_c = 0.55 m" if args.constraint == "ceiling" else "min |p - c| - r, r = 0.4 m")
          + "; |e_K|: max |y_K - y_sp| at the end; fail: lpvcert fallback steps/steps handed from the compiled "
            "QP to DAQP, IPOPT unsuccessful solves")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"steps": K, "horizon": N, "constraint": args.constraint, "uptime_start": up0,
                       "uptime_end": up1, "rows": [{k: v for k, v in r.items() if k != "u"} for r in rows]},
                      fh, indent=1)
    return rows


if __name__ == "__main__":
    main()
