"""Set-point steps of the 2-DOF robot with the certified input-output qLMPC (Section 5.4.1,
Figure 5.3 style), on the full nonlinear robot (4.17)-(4.18) with Coriolis terms.

    python examples/scripts/robot_steps.py [--cert CERT.json] [--out RUN.json] [--figure PNG]
                                           [--plant nonlinear|model] [--iterations L]

The certificate (default certificates/robot_io.theorem-5.1-tracking.json, made by
``lpvcert synthesize examples/robot_io.toml --method theorem-5.1-tracking``) is loaded, its
hash checked and its verification re-run by the runtime; when the file is missing it is
synthesized here (lpvcert.certificate.certify) into out/.  The robot starts at rest at
theta = 0 and follows a sequence of set points inside R = [-pi/3, pi/3] x [-pi/2, pi/2], one
every 2 s; at every change the terminal ellipsoid is translated to the new set point (Section
5.3.1) and the first step after the change is checked for feasibility (Remark 5.5).

Writes the run file (lpvcert.run/1, IO extension) and a figure: (a) joint angles with their set
points and the torques with their bounds |tau_i| <= 5; (b) the theta1-theta2 plane with P, R,
the closed-loop path, and at each change the translated terminal set projected onto the plane
of y(k-1) with y(k) (o) and the predicted y(k+N) (*).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "examples" / "robot_io.toml"
CERT = ROOT / "certificates" / "robot_io.theorem-5.1-tracking.json"
OUT = ROOT / "out"

PI = np.pi
SEQUENCE = [(0.0, (PI / 6, PI / 4)), (2.0, (-PI / 6, PI / 3)), (4.0, (PI / 4, -PI / 6)),
            (6.0, (-PI / 4, -PI / 3)), (8.0, (0.0, 0.0))]
DURATION = 10.0
Y0 = (0.0, 0.0)


def certificate(path=None, say=print):
    """The tracking certificate: ``path`` if it exists, else synthesized into out/."""
    path = Path(path) if path else CERT
    if path.exists():
        return path
    from lpvcert import certificate as C
    from lpvcert.pipeline import certify
    from lpvcert.model import load_model

    say(f"{path} not found: synthesizing theorem-5.1-tracking (this takes a few seconds)")
    cert, _, _ = certify(load_model(MODEL), "theorem-5.1-tracking")
    OUT.mkdir(exist_ok=True)
    path = OUT / "robot_io.theorem-5.1-tracking.json"
    C.write(path, cert)
    return path


def reference(Ts, sequence=SEQUENCE):
    from lpvcert.runtime.io import Reference
    return Reference(2, steps=[(int(round(t / Ts)), r) for t, r in sequence])


def run_steps(cert_path, plant=None, iterations=2, duration=DURATION, sequence=SEQUENCE, horizon=None):
    """Load the certificate (re-verified) and run the step sequence; the run dictionary."""
    from lpvcert.runtime.io import IOController, simulate_io

    ctrl = IOController.from_certificate(cert_path, horizon=horizon, iterations=iterations)
    steps = int(round(duration / ctrl.model.Ts))
    run = simulate_io(ctrl, Y0, steps, reference=reference(ctrl.model.Ts, sequence), plant=plant)
    run["scenario"] = {"script": "examples/scripts/robot_steps.py", "y0_at_rest": list(Y0),
                       "set_points": [{"t": t, "r": list(r)} for t, r in sequence], "duration_s": duration}
    return ctrl, run


def timing(run):
    w = np.asarray(run["step_time_s"]) * 1e3
    c = np.asarray(run["step_cpu_s"]) * 1e3
    return {"wall_ms": {"median": float(np.median(w)), "p95": float(np.percentile(w, 95)), "max": float(w.max())},
            "cpu_ms": {"median": float(np.median(c)), "p95": float(np.percentile(c, 95)), "max": float(c.max())}}


def figure(ctrl, run, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(len(run["y"])) * run["Ts"]
    y = np.asarray(run["y"])
    u = np.asarray(run["u"])
    r = np.asarray(run["reference"]["applied"])
    fig = plt.figure(figsize=(12, 6.5))
    ax1 = fig.add_subplot(2, 2, 1)
    for j, c in enumerate(("C0", "C1")):
        ax1.plot(t, y[:, j], c, label=f"theta{j + 1}")
        ax1.step(t[:-1], r[:, j], c, ls="--", lw=0.8, where="post")
    ax1.set_ylabel("rad")
    ax1.legend(loc="upper right")
    ax1.set_title("(a) joint angles and set points (dashed)")
    ax2 = fig.add_subplot(2, 2, 3, sharex=ax1)
    for j, c in enumerate(("C0", "C1")):
        ax2.step(t[:-1], u[:, j], c, where="post", label=f"tau{j + 1}")
    for b in ctrl.model.input_bounds[0]:
        ax2.axhline(b, color="k", ls=":", lw=0.8)
    ax2.set_xlabel("t [s]")
    ax2.set_ylabel("torque")
    ax2.legend(loc="upper right")
    ax3 = fig.add_subplot(1, 2, 2)
    P, R = ctrl.model.parameter_set, ctrl.model.reference_set
    for box, ls, lab in ((P, "-", "P"), (R, "--", "R")):
        ax3.plot(box[0, [0, 1, 1, 0, 0]], box[1, [0, 0, 1, 1, 0]], "k", ls=ls, lw=1, label=lab)
    ax3.plot(y[:, 0], y[:, 1], "C2", lw=1, label="closed loop")
    E = ctrl.terminal.alpha * ctrl.terminal.Y              # W^-1: the terminal set's shape
    Ls = np.linalg.cholesky(E[:2, :2])                     # its projection onto (theta1(k-1), theta2(k-1))
    s = np.linspace(0, 2 * np.pi, 200)
    pr = run.get("predictions", {})
    for k, Yp, xr in zip(pr.get("k", []), pr.get("Y", []), pr.get("x_r", [])):
        c = np.asarray(xr)[:2, None] + Ls @ np.vstack([np.cos(s), np.sin(s)])
        ax3.plot(c[0], c[1], "C3", lw=0.8)
        Yp = np.asarray(Yp)
        ax3.plot(np.r_[y[k, 0], Yp[:, 0]], np.r_[y[k, 1], Yp[:, 1]], "C4", lw=0.8)
        ax3.plot(y[k, 0], y[k, 1], "ko", mfc="none")
        ax3.plot(Yp[-1, 0], Yp[-1, 1], "k*")
    ax3.set_xlabel("theta1 [rad]")
    ax3.set_ylabel("theta2 [rad]")
    ax3.set_aspect("equal")
    ax3.legend(loc="lower right", fontsize=8)
    ax3.set_title("(b) translated terminal sets (projection), o y(k), * predicted y(k+N)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cert", default=None, help=f"tracking certificate (default {CERT.relative_to(ROOT)})")
    p.add_argument("--out", default=str(OUT / "robot_steps.run.json"))
    p.add_argument("--figure", default=str(OUT / "robot_steps.png"))
    p.add_argument("--plant", choices=["nonlinear", "model"], default="nonlinear")
    p.add_argument("--iterations", type=int, default=2)
    args = p.parse_args(argv)
    from lpvcert.runtime import write_run

    ctrl, run = run_steps(certificate(args.cert), plant=args.plant, iterations=args.iterations)
    run["timing"] = timing(run)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    write_run(args.out, run)
    if args.figure:
        figure(ctrl, run, args.figure)
    s = run["summary"]
    print(ctrl.status["message"])
    print(f"{s['steps']} steps (N = {ctrl.N}, {ctrl.L} iterations), plant {run['plant']}")
    print(f"monitors {'green' if s['green'] else 'NOT green'}: fallbacks {s['fallbacks']}, terminal violations "
          f"{s['terminal_violations']}, rho outside P {s['rho_outside_P']}, candidate violations "
          f"{s['candidate_violations']}, set-point changes {s['switches']} (feasible at once {s['switches_feasible']}, "
          f"deferred {s['switches_deferred']}), unexplained cost increases {s['cost_decrease_unexplained']}")
    print(f"strict decrease at the measured output: {s['cost_decrease_violations']} violations (worst "
          f"{s['cost_decrease_worst_relative_violation']:.3g} of J(k-1)); max plant/model mismatch "
          f"{s['max_mismatch']:.3g} rad")
    print(f"max |tau| = {s['max_abs_u']}, inputs within bounds: {s['inputs_within_bounds']}; final error "
          f"{s['final_abs_error']}")
    tm = run["timing"]
    print(f"step time: median {tm['wall_ms']['median']:.2f} ms, p95 {tm['wall_ms']['p95']:.2f} ms, max "
          f"{tm['wall_ms']['max']:.2f} ms (CPU median {tm['cpu_ms']['median']:.2f} ms)")
    print(f"run file: {args.out}" + (f"; figure: {args.figure}" if args.figure else ""))
    return 0 if s["green"] else 1


if __name__ == "__main__":
    sys.exit(main())
