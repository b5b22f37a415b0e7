"""Section 7.4 / Figure 7.5: Example 3.2 with Q = C'C, R = 0.001, rho1 in [-0.05, 0.05],
rho2 in [-0.1, 0.1] -- the minimal horizon certified by Theorem 7.1, and closed-loop
simulations of qLMPC *without* terminal constraints for several horizons, initial conditions
and saturation levels.

    python examples/scripts/fig_7_5.py [--out DIR] [--horizons 1-12] [--nmax 20]

Writes to DIR (default reports/example_7_4): the verified certificate
example_7_4.theorem-7.1.json, fig_7_5.png, fig_7_5.md (the tables) and fig_7_5.json.

Simulation: lpvcert.runtime's uncertified controller when it works, else the small qLMPC of
fig_7_5_qlmpc.py (--sim chooses): Figure 3.1a, up to 10 scheduling iterations per step, warm
start, terminal weight Q, input bounds |u| <= ubar; the nonlinear plant of Example 3.2.  A run is "converged" when max|x| < 1e-8, "diverged" when max|x| > 10 (the
plant has a finite escape there), the state is not finite or the controller fails, else
"bounded" after --steps samples (in this example the bounded runs settle at a non-zero
equilibrium x1 = x2 ~ 0.3 u with the input saturated: the short-horizon controller holds the
wrong steady state).  Initial conditions: 8 points on the boundary of the certified
invariant ellipse {x'Px <= c} (inside the box), 8 on the boundary of the box P (vertices and edge
midpoints; the region of the thesis' statement "x = rho in P"), and 8 on twice the box.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
MODEL = os.path.join(ROOT, "examples", "example_7_4.toml")
UBARS = (0.01, 0.1, 1.0, 10.0)
GROUPS = ("ellipse", "box", "2x box")


def certify(model, nmax, progress=print):
    """Theorem 7.1 scan 1..nmax, the verification, the certificate dictionary."""
    from lpvcert import certificate as C
    from lpvcert.methods import synthesize
    from lpvcert.methods import grid_report as verify_certificate

    t0 = time.perf_counter()
    out = synthesize(model, "theorem-7.1", min_horizon=nmax, progress=progress)
    t_syn = time.perf_counter() - t0
    cert = C.build("theorem-7.1", model, out.settings, out.result, {"status": "pending"}, out.solver)
    t0 = time.perf_counter()
    cert["verification"] = verify_certificate(cert, model)
    t_ver = time.perf_counter() - t0
    return cert, out, t_syn, t_ver


def initial_conditions(model, P, c):
    lo, hi = model.parameter_set[:, 0], model.parameter_set[:, 1]
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang)], 1)
    ell = np.array([d * np.sqrt(c / (d @ P @ d)) for d in dirs])
    box = np.array([[x, y] for x in (lo[0], 0.0, hi[0]) for y in (lo[1], 0.0, hi[1]) if (x, y) != (0.0, 0.0)])
    return {"ellipse": ell, "box": box, "2x box": 2 * box}


def with_input_bound(model, ubar):
    from lpvcert.model import model_from_dict

    spec = json.loads(json.dumps(model.spec))
    spec["input_bounds"] = {model.inputs[0]: [-ubar, ubar]}
    return model_from_dict(spec)


def runtime_works(model):
    """Use lpvcert.runtime's controller when it imports and runs (else fig_7_5_qlmpc)."""
    try:
        from lpvcert.runtime import Controller

        ctrl = Controller.uncertified(model, 3, iterations=2, tol=1e-10)
        r = ctrl.step(np.zeros(model.n) + 1e-3)
        return bool(np.all(np.isfinite(r.u)) and np.shape(r.rho) == (3, model.n_rho))
    except Exception as exc:  # noqa: BLE001 - any failure means: use the own simulation
        print(f"lpvcert.runtime not usable here ({type(exc).__name__}: {exc}); using fig_7_5_qlmpc")
        return False


def make_controller(model, N, use_runtime, iterations=10):
    """An object whose step(x) returns (u, rho used in the last QP)."""
    if use_runtime:
        from lpvcert.runtime import Controller

        ctrl = Controller.uncertified(model, N, iterations=iterations, tol=1e-10)

        def step(x):
            r = ctrl.step(x)
            return r.u, r.rho
    else:
        from fig_7_5_qlmpc import QLMPC

        ctrl = QLMPC(model, N, float(model.input_bounds[0, 1]), iterations=iterations)

        def step(x):
            u, _, _, rho = ctrl.step(x)
            return u, rho
    return step


def run_one(model, N, x0, steps, use_runtime=True, iterations=10):
    """One closed-loop run; returns (outcome, states, fraction of steps whose scheduling left P)."""
    step = make_controller(model, N, use_runtime, iterations)
    lo, hi = model.parameter_set[:, 0], model.parameter_set[:, 1]
    x = np.asarray(x0, float)
    xs, out_of_box = [x], 0
    outcome = "bounded"
    for _ in range(steps):
        try:
            with np.errstate(all="ignore"):
                u, rho = step(x)
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            outcome = "diverged"
            break
        out_of_box += bool(np.any(rho < lo - 1e-12) or np.any(rho > hi + 1e-12))
        with np.errstate(all="ignore"):
            x = np.asarray(model.plant_step(x, u), float)
        xs.append(x)
        if not np.all(np.isfinite(x)) or np.abs(x).max() > 10.0:
            outcome = "diverged"
            break
        if np.abs(x).max() < 1e-8:
            outcome = "converged"
            break
    return outcome, np.array(xs), out_of_box / max(1, len(xs) - 1)


def study(model, horizons, ics, steps, use_runtime):
    rows = []
    for ubar in UBARS:
        mu = with_input_bound(model, ubar)
        for N in horizons:
            for g in GROUPS:
                for x0 in ics[g]:
                    oc, xs, left = run_one(mu, N, x0, steps, use_runtime)
                    rows.append({"N": N, "ubar": ubar, "group": g, "x0": x0.tolist(), "outcome": oc,
                                 "steps": len(xs) - 1, "scheduling_left_P": left, "traj": xs})
    return rows


def tables(rows, horizons, n_min, n_min_alt):
    lines = []
    for g in GROUPS:
        lines.append(f"\n### initial conditions: {g} ({len(UBARS)} saturation levels x 8 points per horizon)\n")
        lines.append("| N | converged | bounded | diverged | runs whose scheduling left P |")
        lines.append("|---|---|---|---|---|")
        for N in horizons:
            sel = [r for r in rows if r["N"] == N and r["group"] == g]
            cnt = {k: sum(r["outcome"] == k for r in sel) for k in ("converged", "bounded", "diverged")}
            left = sum(r["scheduling_left_P"] > 0 for r in sel)
            mark = " (certified)" if N >= n_min else ""
            lines.append(f"| {N}{mark} | {cnt['converged']} | {cnt['bounded']} | {cnt['diverged']} | {left} |")
    ok = {g: next((N for N in horizons if all(r["outcome"] == "converged" for r in rows
                                             if r["group"] == g and r["N"] >= N)), None) for g in GROUPS}
    head = [f"Theorem 7.1 minimal certified horizon: N_min = {n_min} (plant parameter = first horizon "
            f"parameter); {n_min_alt} with the plant's parameter lifted independently."]
    for g in GROUPS:
        head.append(f"Simulation: every run from the {g} initial conditions converges for all N >= {ok[g]} "
                    f"(N in {horizons[0]}..{horizons[-1]}).")
    return "\n".join(head) + "\n" + "\n".join(lines), ok


def figure(path, model, rows, P, c, n_min, horizons, n_sim):
    """Phase portraits (|u| <= 1) at the last horizon where a simulation fails, the first where
    all converge, and the certified one; converged fractions per horizon."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(19, 4.6))
    lo, hi = model.parameter_set[:, 0], model.parameter_set[:, 1]
    th = np.linspace(0, 2 * np.pi, 200)
    Lc = np.linalg.cholesky(np.linalg.inv(P / c))
    ell = (Lc @ np.stack([np.cos(th), np.sin(th)])).T
    n_sim = n_sim or n_min
    shown = [max(horizons[0], n_sim - 1), n_sim, n_min]
    for ax, N in zip(axes[:3], shown):
        for r in rows:
            if r["N"] == N and r["ubar"] == 1.0:
                col = {"converged": "tab:green", "bounded": "tab:orange", "diverged": "tab:red"}[r["outcome"]]
                tr = np.clip(r["traj"], -0.4, 0.4)
                ax.plot(tr[:, 0], tr[:, 1], color=col, lw=0.8)
                ax.plot(*r["x0"], "k.", ms=4)
        ax.add_patch(plt.Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False, ls="--", label="box P"))
        ax.plot(ell[:, 0], ell[:, 1], "b-", lw=1.2, label="certified {x'Px <= c}")
        ax.set_xlim(-0.25, 0.25)
        ax.set_ylim(-0.3, 0.3)
        ax.set_title(f"N = {N}, |u| <= 1" + (" (certified)" if N >= n_min else ""))
        ax.set_xlabel("x1")
        ax.set_ylabel("x2")
        ax.legend(loc="upper left", fontsize=7)
    ax = axes[3]
    for g, ls in zip(GROUPS, ("-", "--", ":")):
        frac = [np.mean([r["outcome"] == "converged" for r in rows if r["N"] == N and r["group"] == g])
                for N in horizons]
        ax.plot(horizons, frac, ls, marker="o", label=f"converged, x0 on {g}")
    ax.axvline(n_min, color="b", lw=1, label=f"Theorem 7.1 N_min = {n_min}")
    ax.set_xlabel("horizon N")
    ax.set_ylabel("fraction of runs (all saturation levels)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("closed-loop simulations (Figure 7.5)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def parse_range(text):
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(v) for v in text.split(",")]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "reports", "example_7_4"))
    ap.add_argument("--horizons", default="1-12")
    ap.add_argument("--nmax", type=int, default=20, help="largest horizon of the Theorem 7.1 scan")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--sim", choices=["auto", "runtime", "own"], default="auto",
                    help="closed loop by lpvcert.runtime, by fig_7_5_qlmpc, or the runtime when it works")
    args = ap.parse_args(argv)
    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    from lpvcert import certificate as C
    from lpvcert.model import load_model

    os.makedirs(args.out, exist_ok=True)
    model = load_model(MODEL)
    cert, out, t_syn, t_ver = certify(model, args.nmax)
    res = cert["result"]
    P, N_min = np.asarray(res["P"]), int(res["horizon"])
    c = res["region"]["level"]
    C.write(os.path.join(args.out, "example_7_4.theorem-7.1.json"), cert)
    print(f"\nTheorem 7.1: N_min = {N_min}, tau = {res['tau']:.6g}, P = {P.tolist()} (lambda_max(P) = 1)")
    print(f"  LMI {res['lmi_size']}x{res['lmi_size']}, Theta {res['lft']['nd']} rows in "
          f"{len(res['multiplier']['blocks'])} blocks, synthesis {t_syn:.1f} s (scan incl. the alternative), "
          f"verification {t_ver:.1f} s: {cert['verification']['status']}, "
          f"min margin {cert['verification']['min_margin']:.3e}")
    print(f"  invariant region {{x'Px <= {c:.4g}}} inside the box; alternative (independent plant "
          f"parameter): N_min = {res['alternative']['minimal_horizon']}")

    vb = None
    if N_min > 1:
        from lpvcert.synthesis.theorem_7_1 import vertex_bound
        vb = vertex_bound(model, N_min - 1)
        print(f"  necessary condition at N = {N_min - 1} (dissipation inequality at all {vb['vertices']} lifted "
              f"vertices, any multiplier): t* = {vb['t']:.3e} -> {'infeasible' if vb['t'] < 0 else 'feasible'}")

    horizons = parse_range(args.horizons)
    ics = initial_conditions(model, P, c)
    use_runtime = args.sim == "runtime" or (args.sim == "auto" and runtime_works(model))
    print(f"closed loop by {'lpvcert.runtime' if use_runtime else 'fig_7_5_qlmpc'}")
    t0 = time.perf_counter()
    rows = study(model, horizons, ics, args.steps, use_runtime)
    t_sim = time.perf_counter() - t0
    text, ok = tables(rows, horizons, N_min, res["alternative"]["minimal_horizon"])
    print(f"\n{len(rows)} closed-loop runs in {t_sim:.1f} s\n" + text)
    figure(os.path.join(args.out, "fig_7_5.png"), model, rows, P, c, N_min, horizons, ok["box"])
    with open(os.path.join(args.out, "fig_7_5.md"), "w") as fh:
        fh.write("# Section 7.4, Figure 7.5: Theorem 7.1 and closed-loop simulations\n\n")
        fh.write(f"N_min = {N_min}; P = {np.round(P, 6).tolist()}; tau = {res['tau']:.6g}; "
                 f"LMI size {res['lmi_size']}; Theta rows {res['lft']['nd']}; synthesis {t_syn:.1f} s; "
                 f"verification {t_ver:.1f} s ({cert['verification']['status']}).\n\n")
        fh.write("Scan (plant parameter = first horizon parameter):\n\n| N | feasible | LMI | Theta rows | "
                 "D/G variables | solve s | t* | upper bound | margin (7.16) |\n|---|---|---|---|---|---|---|---|---|\n")
        for r in res["scan"]:
            fh.write(f"| {r['N']} | {r['feasible']} | {r['lmi_size']} | {r['lft_nd']} | {r['multiplier_variables']} | "
                     f"{r['solve_s']:.2f} | {r['t']:.3e} | {r['t_upper']:.3e} | "
                     f"{'-' if r['margin'] is None else format(r['margin'], '.3e')} |\n")
        if vb is not None:
            fh.write(f"\nNecessary condition at N = {vb['N']} (the dissipation inequality at all {vb['vertices']} "
                     f"vertices of the lifted box, any multiplier): max margin t = {vb['t']:.3e} "
                     f"({'infeasible' if vb['t'] < 0 else 'feasible'}; {vb['time_s']:.1f} s).\n")
        fh.write("\n" + text + "\n")
    summary = {"vertex_bound_below_N_min": vb, "simulator": "lpvcert.runtime" if use_runtime else "fig_7_5_qlmpc", "N_min": N_min, "N_min_independent": res["alternative"]["minimal_horizon"], "P": P.tolist(),
               "tau": res["tau"], "region_level": c, "synthesis_s": t_syn, "verification_s": t_ver,
               "simulation_s": t_sim, "all_converge_from": ok,
               "runs": [{k: v for k, v in r.items() if k != "traj"} for r in rows]}
    C.atomic_write_json(os.path.join(args.out, "fig_7_5.json"), summary)
    print(f"\nwritten: {args.out}/fig_7_5.png, fig_7_5.md, fig_7_5.json, example_7_4.theorem-7.1.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
