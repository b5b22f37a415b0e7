"""The 3-petal rose of Section 5.4.2: the 2-DOF robot tracks a smooth Cartesian trajectory with
the terminal-constraint-free input-output qLMPC (output terminal cost P_y = 100 Q), on the full
nonlinear robot (4.17)-(4.18) with Coriolis terms.

    python examples/scripts/robot_rose.py [--duration S] [--out RUN.json] [--figure PNG]
                                          [--plant nonlinear|model] [--scale 100]

Trajectory (Section 5.4.2), end effector (x, z) = (l1 sin th1 + l2 sin(th1 + th2),
l1 cos th1 + l2 cos(th1 + th2)) (Section 4.4, "Nonlinear output"):

    r_x = 0.06 (sin(0.4 pi t) + cos(0.8 pi t)) + 0.36,   r_z = 0.06 (cos(0.4 pi t) + sin(0.8 pi t)) + 0.47,

a period of 5 s, mapped to the joints by inverse kinematics (the elbow branch th2 >= 0, the one
inside R).  The rose reaches 0.71126 m from the base, 0.06 mm beyond l1 + l2 = 0.7112 m, in
about 0.6 % of a period: there the reference is the stretched arm (th2 = 0) in the direction of
the rose point.  Tuning of Section 5.4.2: Q = diag(150, 100), R = diag(0.05, 0.01), N = 25,
|tau_i| <= 5.  The controller previews r(k..k+N) and uses u_s(t) = v(r(t)) (the gravity
torque) in the input cost.  Uncertified: no terminal set (the run file says so).

Writes the run file with a "tracking" section: RMS and maximum tracking errors in joint space
(rad) and in Cartesian space (m), and a figure (joints and torques over time, the path in the
x-z plane).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
MODEL = ROOT / "examples" / "robot_io.toml"
OUT = ROOT / "out"
L1, L2 = 0.3048, 0.4064          # Table 4.1
PERIOD = 5.0                     # s


def rose(t):
    """The Cartesian reference (x, z) at times t (scalar or array) -> (..., 2)."""
    t = np.asarray(t, float)
    a = 0.4 * np.pi * t
    return np.stack([0.06 * (np.sin(a) + np.cos(2 * a)) + 0.36, 0.06 * (np.cos(a) + np.sin(2 * a)) + 0.47], axis=-1)


def forward_kinematics(q):
    q = np.asarray(q, float)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    return np.stack([L1 * np.sin(q1) + L2 * np.sin(q12), L1 * np.cos(q1) + L2 * np.cos(q12)], axis=-1)


def inverse_kinematics(p):
    """Joint angles (th1, th2), th2 >= 0, of the end-effector points p (..., 2); points beyond
    the reach l1 + l2 map to the stretched arm pointing at them."""
    p = np.asarray(p, float)
    x, z = p[..., 0], p[..., 1]
    c2 = np.clip((x * x + z * z - L1 ** 2 - L2 ** 2) / (2 * L1 * L2), -1.0, 1.0)
    t2 = np.arccos(c2)
    t1 = np.arctan2(x, z) - np.arctan2(L2 * np.sin(t2), L1 + L2 * np.cos(t2))
    return np.stack([t1, t2], axis=-1)


def joint_reference(Ts):
    """k -> the joint reference at t = k Ts."""
    return lambda k: inverse_kinematics(rose(k * Ts))


def tracking_errors(run):
    """RMS and max errors over the run, joint space (rad, per joint) and Cartesian space (m)."""
    K = len(run["u"])
    y = np.asarray(run["y"][:K], float)
    r = np.asarray(run["reference"]["r"], float)
    t = np.arange(K) * run["Ts"]
    ej = y - r
    ec = forward_kinematics(y) - rose(t)
    ecn = np.linalg.norm(ec, axis=1)
    out = {"samples": K,
           "rms_joint_rad": np.sqrt(np.mean(ej ** 2, axis=0)).tolist(),
           "max_joint_rad": np.abs(ej).max(axis=0).tolist(),
           "rms_cartesian_m": np.sqrt(np.mean(ec ** 2, axis=0)).tolist(),
           "rms_cartesian_norm_m": float(np.sqrt(np.mean(ecn ** 2))),
           "max_cartesian_norm_m": float(ecn.max()),
           "reference_reach_excess_m": float(max(0.0, np.linalg.norm(rose(t), axis=1).max() - (L1 + L2)))}
    late = t >= PERIOD
    if late.any():                 # after the first period: without the start from rest
        out["after_first_period"] = {
            "samples": int(late.sum()),
            "rms_joint_rad": np.sqrt(np.mean(ej[late] ** 2, axis=0)).tolist(),
            "rms_cartesian_norm_m": float(np.sqrt(np.mean(ecn[late] ** 2))),
            "max_cartesian_norm_m": float(ecn[late].max())}
    return out


def run_rose(model=None, duration=10.0, horizon=25, scale=100.0, plant=None, iterations=2):
    """The closed loop; (controller, run) with run["tracking"]."""
    from lpvcert.model import load_model
    from lpvcert.runtime.io import IOController, simulate_io

    model = model if model is not None else load_model(MODEL)
    ctrl = IOController.uncertified(model, horizon, terminal_weight=scale * model.Q, iterations=iterations)
    steps = int(round(duration / model.Ts))
    ref = joint_reference(model.Ts)
    run = simulate_io(ctrl, ref(0), steps, reference=ref, plant=plant, keep_predictions=False)
    run["tracking"] = tracking_errors(run)
    run["scenario"] = {"script": "examples/scripts/robot_rose.py", "trajectory": "3-petal rose (Section 5.4.2)",
                       "duration_s": duration, "P_y": f"{scale:g} Q", "y0_at_rest": ref(0).tolist()}
    return ctrl, run


def figure(run, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K = len(run["u"])
    t = np.arange(K) * run["Ts"]
    y = np.asarray(run["y"][:K])
    r = np.asarray(run["reference"]["r"])
    u = np.asarray(run["u"])
    fig = plt.figure(figsize=(12, 6))
    ax1 = fig.add_subplot(2, 2, 1)
    for j, c in enumerate(("C0", "C1")):
        ax1.plot(t, r[:, j], c, ls="--", lw=0.8)
        ax1.plot(t, y[:, j], c, lw=1, label=f"theta{j + 1}")
    ax1.set_ylabel("rad")
    ax1.legend(loc="upper right")
    ax1.set_title("joint space (dashed: reference)")
    ax2 = fig.add_subplot(2, 2, 3, sharex=ax1)
    for j, c in enumerate(("C0", "C1")):
        ax2.plot(t, u[:, j], c, lw=1, label=f"tau{j + 1}")
    ax2.axhline(5, color="k", ls=":", lw=0.8)
    ax2.axhline(-5, color="k", ls=":", lw=0.8)
    ax2.set_xlabel("t [s]")
    ax2.legend(loc="upper right")
    ax3 = fig.add_subplot(1, 2, 2)
    pc, rc = forward_kinematics(y), rose(t)
    ax3.plot(rc[:, 0], rc[:, 1], "k--", lw=1, label="rose")
    ax3.plot(pc[:, 0], pc[:, 1], "C2", lw=1, label="end effector")
    tr = run["tracking"]
    ax3.set_title(f"Cartesian space: RMS error {1e3 * tr['rms_cartesian_norm_m']:.2f} mm")
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("z [m]")
    ax3.set_aspect("equal")
    ax3.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=10.0, help="seconds (two periods of the rose)")
    p.add_argument("--out", default=str(OUT / "robot_rose.run.json"))
    p.add_argument("--figure", default=str(OUT / "robot_rose.png"))
    p.add_argument("--plant", choices=["nonlinear", "model"], default="nonlinear")
    p.add_argument("--scale", type=float, default=100.0, help="P_y = scale * Q (Section 5.4.2: 100)")
    args = p.parse_args(argv)
    from lpvcert.runtime import write_run

    ctrl, run = run_rose(duration=args.duration, scale=args.scale, plant=args.plant)
    w = np.asarray(run["step_time_s"]) * 1e3
    c = np.asarray(run["step_cpu_s"]) * 1e3
    run["timing"] = {"wall_ms": {"median": float(np.median(w)), "p95": float(np.percentile(w, 95)), "max": float(w.max())},
                     "cpu_ms": {"median": float(np.median(c)), "p95": float(np.percentile(c, 95)), "max": float(c.max())}}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    write_run(args.out, run)
    if args.figure:
        figure(run, args.figure)
    s, tr = run["summary"], run["tracking"]
    print(ctrl.status["message"])
    print(f"{s['steps']} steps (N = {ctrl.N}, P_y = {args.scale:g} Q), plant {run['plant']}: fallbacks {s['fallbacks']}, "
          f"rho outside P {s['rho_outside_P']}, inputs within bounds {s['inputs_within_bounds']}, max |tau| {s['max_abs_u']}")
    print("RMS tracking error: joints " + ", ".join(f"{v:.3g} rad" for v in tr["rms_joint_rad"])
          + f"; Cartesian {1e3 * tr['rms_cartesian_norm_m']:.3g} mm (x {1e3 * tr['rms_cartesian_m'][0]:.3g} mm, "
          f"z {1e3 * tr['rms_cartesian_m'][1]:.3g} mm), max {1e3 * tr['max_cartesian_norm_m']:.3g} mm")
    if "after_first_period" in tr:
        a = tr["after_first_period"]
        print("  after the first period: joints " + ", ".join(f"{v:.3g} rad" for v in a["rms_joint_rad"])
              + f"; Cartesian {1e3 * a['rms_cartesian_norm_m']:.3g} mm, max {1e3 * a['max_cartesian_norm_m']:.3g} mm")
    print(f"step time: median {run['timing']['wall_ms']['median']:.2f} ms, p95 {run['timing']['wall_ms']['p95']:.2f} ms "
          f"(CPU median {run['timing']['cpu_ms']['median']:.2f} ms)")
    print(f"run file: {args.out}" + (f"; figure: {args.figure}" if args.figure else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
