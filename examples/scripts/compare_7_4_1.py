"""Section 7.4.1: Theorem 7.1 (no terminal constraints) against stabilizing terminal constraints
(Corollary 3.1) on Example 3.2, Q = C'C, R = 0.001: the region each approach certifies and the
horizon each needs, in one table and one figure.

    python examples/scripts/compare_7_4_1.py [--out DIR]

* Theorem 7.1 on the box of Section 7.4 (rho1 in [-0.05, 0.05], rho2 in [-0.1, 0.1]): the minimal
  certified horizon, for every saturation level; the certified region is the invariant level set
  {x'Px <= c} inside the box.  Also tried on the box P_2 = [-0.2, 0.2]^2.
* Corollary 3.1 on P_2 with |u| <= 0.1 (examples/example_3_2.toml; constant ingredients): the
  terminal set {x'P x <= alpha}; the horizon from which the terminal-constraint problem is
  feasible at x(0) = [-0.05, -0.1]; and the feasible sets X_N (states from which the terminal set
  is reachable in N steps with |u| <= 0.1, scheduling iterated to the fixed point) on a grid, for
  several N: the region the terminal-constraint MPC certifies with horizon N.
  With --ubar-extra U (default 1) also Corollary 3.1 with |u| <= U (the thesis' remark that the
  terminal set grows with the saturation level while Theorem 7.1 does not depend on it).

Writes DIR/compare_7_4_1.png, .md, .json (default DIR reports/example_7_4).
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
M74 = os.path.join(ROOT, "examples", "example_7_4.toml")
M32 = os.path.join(ROOT, "examples", "example_3_2.toml")
CERT32 = os.path.join(ROOT, "certificates", "example_3_2.corollary-3.1.json")
X0 = np.array([-0.05, -0.1])


def ellipse_area(M, level):
    """Area of {x : x'Mx <= level} in the plane."""
    return float(np.pi * level / np.sqrt(np.linalg.det(M)))


def theorem_7_1(model, nmax, progress):
    from lpvcert import certificate as C
    from lpvcert.methods import synthesize
from lpvcert.synthesis import SynthesisError
    from lpvcert.methods import grid_report as verify_certificate

    t0 = time.perf_counter()
    try:
        out = synthesize(model, "theorem-7.1", min_horizon=nmax, progress=progress, report_alternative=False)
    except SynthesisError as exc:
        return {"feasible": False, "message": str(exc), "time_s": time.perf_counter() - t0,
                "scan": exc.diagnosis.get("scan") if exc.diagnosis else None}
    cert = C.build("theorem-7.1", model, out.settings, out.result, {"status": "pending"}, out.solver)
    cert["verification"] = verify_certificate(cert, model)
    res = out.result
    P, c = np.asarray(res["P"]), res["region"]["level"]
    return {"feasible": True, "N_min": res["horizon"], "P": P.tolist(), "tau": res["tau"], "level": c,
            "area": ellipse_area(P, c), "box": res["box"].tolist(),
            "box_area": float(np.prod(np.diff(res["box"], axis=1))),
            "verification": cert["verification"]["status"], "time_s": time.perf_counter() - t0}


def corollary_3_1(model, ubar=None, progress=None):
    """Terminal ingredients of Corollary 3.1: the repository's certificate when it matches the
    model (and ubar is None), else a fresh synthesis (model defaults: constant basis, grid 5)."""
    from lpvcert import certificate as C
    from lpvcert.model import model_from_dict
    from lpvcert.methods import synthesize
    from lpvcert.methods import grid_report as verify_certificate

    if ubar is not None:
        spec = json.loads(json.dumps(model.spec))
        spec["input_bounds"] = {model.inputs[0]: [-ubar, ubar]}
        model = model_from_dict(spec)
    cert = None
    if ubar is None and os.path.exists(CERT32):
        try:
            cert, _ = C.read_dict(CERT32)
            if cert["model"]["sha256"] != model.sha256 or cert["method"] != "corollary-3.1":
                cert = None
        except C.CertificateError:
            cert = None
    source = "certificates/example_3_2.corollary-3.1.json"
    t0 = time.perf_counter()
    if cert is None:
        d = model.synthesis_defaults
        out = synthesize(model, "corollary-3.1", basis=d.get("basis", "constant"), grid=d.get("grid", 5),
                         progress=progress)
        cert = C.build("corollary-3.1", model, out.settings, out.result, {"status": "pending"}, out.solver)
        cert["verification"] = verify_certificate(cert, model)
        source = "synthesized now"
    basis, Y = C.decode_pd(cert["result"]["Y"], "Y")
    if basis != ["1"]:
        raise SystemExit("compare_7_4_1: expects constant terminal ingredients (basis constant)")
    P = np.linalg.inv(Y[0])
    alpha = float(cert["result"]["alpha"])
    return {"model": model, "P": P, "alpha": alpha, "W": P / alpha, "source": source,
            "verification": cert["verification"]["status"], "area": ellipse_area(P, alpha),
            "ubar": float(model.symmetric_input_bounds()[0]), "time_s": time.perf_counter() - t0}


def horizon_for_x0(model, W, ubar, x0, nmax):
    from fig_7_5_qlmpc import terminal_feasible

    vals = []
    first = None
    for N in range(1, nmax + 1):
        ok, v = terminal_feasible(model, x0, N, W, ubar)
        vals.append({"N": N, "feasible": ok, "terminal_value": v})
        if ok and first is None:
            first = N
    return first, vals


def feasible_set(model, W, ubar, N, grid):
    from fig_7_5_qlmpc import terminal_feasible

    xs = np.linspace(-0.2, 0.2, grid)                  # the states whose parameters lie in P_2
    F = np.zeros((grid, grid), dtype=bool)
    for i, a in enumerate(xs):
        for j, b in enumerate(xs):
            F[j, i] = terminal_feasible(model, np.array([a, b]), N, W, ubar)[0]
    return xs, F, float(F.mean() * (xs[-1] - xs[0]) ** 2)       # fraction of the window times its area


def figure(path, t71, cor, extra, xs, sets, x0_scan, area_rows):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(13, 5.2))
    th = np.linspace(0, 2 * np.pi, 300)
    circ = np.stack([np.cos(th), np.sin(th)])

    def ell(M, level, **kw):
        Lc = np.linalg.cholesky(np.linalg.inv(M / level))
        e = Lc @ circ
        ax.plot(e[0], e[1], **kw)

    shades = ["#eaf3ff", "#cfe3ff", "#aecfff"]
    for (N, F), col in zip(sorted(sets.items(), reverse=True), shades):
        ax.contourf(xs, xs, F.astype(float), levels=[0.5, 1.5], colors=[col])
        ax.plot([], [], "s", color=col, label=f"terminal-constraint feasible set X_N, N = {N}")
    ax.add_patch(plt.Rectangle((-0.2, -0.2), 0.4, 0.4, fill=False, ls=":", color="gray", label="P_2 = [-0.2, 0.2]^2"))
    ell(cor["P"], cor["alpha"], color="tab:red", lw=1.5, label=f"Corollary 3.1 terminal set (|u| <= {cor['ubar']:g})")
    if extra is not None:
        ell(extra["P"], extra["alpha"], color="tab:red", lw=1, ls="--",
            label=f"Corollary 3.1 terminal set (|u| <= {extra['ubar']:g})")
    if t71["feasible"]:
        b = np.asarray(t71["box"])
        ax.add_patch(plt.Rectangle((b[0, 0], b[1, 0]), b[0, 1] - b[0, 0], b[1, 1] - b[1, 0], fill=False, ls="--",
                                   color="tab:blue", label="Section 7.4 box P"))
        ell(np.asarray(t71["P"]), t71["level"], color="tab:blue", lw=1.5,
            label=f"Theorem 7.1 invariant set (N >= {t71['N_min']}, any |u| bound)")
    ax.plot(*X0, "k*", ms=10, label="x(0) = [-0.05, -0.1]")
    ax.set_xlim(-0.21, 0.21)
    ax.set_ylim(-0.21, 0.21)
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    ax.set_aspect("equal")
    ax.legend(fontsize=6.5, loc="upper left")
    ax.set_title("certified regions (Figure 7.6a)")
    Ns = [r["N"] for r in area_rows]
    bx.plot(Ns, [r["terminal_area"] for r in area_rows], "o-", color="tab:red",
            label=f"terminal constraint: area of X_N (|u| <= {cor['ubar']:g})")
    bx.plot(Ns, [r["theorem_7_1_area"] for r in area_rows], "s-", color="tab:blue",
            label="Theorem 7.1: area of the certified invariant set")
    bx.axhline(cor["area"], color="tab:red", ls=":", lw=0.8, label="terminal set area")
    bx.set_xlabel("horizon N")
    bx.set_ylabel("area of the certified region")
    bx.legend(fontsize=7)
    bx.set_title("region against horizon (Figure 7.6b)")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "reports", "example_7_4"))
    ap.add_argument("--nmax", type=int, default=20, help="largest horizon of the Theorem 7.1 scan (Section 7.4 box)")
    ap.add_argument("--nmax-p2", type=int, default=10, help="largest horizon of the Theorem 7.1 scan on P_2")
    ap.add_argument("--nmax-tc", type=int, default=15, help="largest horizon for the terminal-constraint problem")
    ap.add_argument("--grid", type=int, default=41, help="grid points per axis of the feasible sets X_N")
    ap.add_argument("--horizons", type=lambda t: [int(v) for v in t.split(",")], default=[1, 2, 3, 5, 7, 10],
                    help="horizons of the feasible-set table, comma separated")
    ap.add_argument("--ubar-extra", type=float, default=1.0, help="also Corollary 3.1 with |u| <= this (0: skip)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    sys.path.insert(0, ROOT)
    sys.path.insert(0, HERE)
    from lpvcert import certificate as C
    from lpvcert.model import load_model

    say = (lambda s: None) if args.quiet else print
    os.makedirs(args.out, exist_ok=True)
    m74, m32 = load_model(M74), load_model(M32)
    say("== Theorem 7.1, Section 7.4 box")
    t71 = theorem_7_1(m74, args.nmax, say)
    say("== Theorem 7.1, P_2 = [-0.2, 0.2]^2")
    t71p2 = theorem_7_1(m32, args.nmax_p2, say)
    say("== Corollary 3.1, P_2, |u| <= 0.1")
    cor = corollary_3_1(m32, progress=None)
    extra = corollary_3_1(m32, ubar=args.ubar_extra) if args.ubar_extra > 0 else None
    ubar = cor["ubar"]
    N_tc, x0_scan = horizon_for_x0(m32, cor["W"], ubar, X0, args.nmax_tc)
    t0 = time.perf_counter()
    area_rows, sets, xs = [], {}, None
    for N in args.horizons:
        xs, F, area = feasible_set(m32, cor["W"], ubar, N, args.grid)
        if N in (min(args.horizons), t71.get("N_min")):
            sets[N] = F
        certified = t71["feasible"] and N >= t71["N_min"]
        area_rows.append({"N": N, "terminal_area": area, "theorem_7_1_area": t71["area"] if certified else 0.0})
    t_grid = time.perf_counter() - t0
    in_t71 = bool(t71["feasible"] and X0 @ np.asarray(t71["P"]) @ X0 <= t71["level"])
    x0_tv = float(X0 @ cor["W"] @ X0)
    rows = [
        ("Theorem 7.1 (no terminal constraint)", "Section 7.4 box",
         f"{{x'Px <= c}} inside the box, area {t71.get('area', float('nan')):.4g} (box area {t71.get('box_area', 0):.3g})"
         if t71["feasible"] else "none", f"N >= {t71['N_min']} for every x(0) in the set, any abs(u) <= ubar"
         if t71["feasible"] else "-"),
        ("Theorem 7.1 (no terminal constraint)", "P_2", "none" if not t71p2["feasible"] else
         f"area {t71p2['area']:.4g}", f"infeasible for N <= {args.nmax_p2}" if not t71p2["feasible"]
         else f"N >= {t71p2['N_min']}"),
        (f"Corollary 3.1 terminal set, abs(u) <= {ubar:g}", "P_2",
         f"terminal set area {cor['area']:.4g}; X_N: see below",
         f"x(0) = [-0.05, -0.1]: feasible from N = {N_tc} (x(0)'Wx(0) = {x0_tv:.3g})" if N_tc
         else f"x(0) infeasible for N <= {args.nmax_tc}"),
    ]
    if extra is not None:
        rows.append((f"Corollary 3.1 terminal set, abs(u) <= {extra['ubar']:g}", "P_2",
                     f"terminal set area {extra['area']:.4g}", "(saturation level matters here, not in Theorem 7.1)"))
    lines = ["| approach | parameter box | certified region | horizon |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    lines += ["", f"| N | area of X_N, terminal constraint (abs(u) <= {ubar:g}, grid {args.grid}^2) | "
              "area certified by Theorem 7.1 |", "|---|---|---|"]
    lines += [f"| {r['N']} | {r['terminal_area']:.4g} | {r['theorem_7_1_area']:.4g} |" for r in area_rows]
    table = "\n".join(lines)
    notes = [f"x(0) = [-0.05, -0.1] is a corner of the Section 7.4 box; it is "
             f"{'inside' if in_t71 else 'outside'} the Theorem 7.1 invariant set and "
             f"{'inside' if x0_tv <= 1 else 'outside'} the Corollary 3.1 terminal set.",
             "X_N (within P_2, area at most 0.16): states from which the terminal set is reachable in N "
             "steps with the input bound "
             "(scheduling iterated to its fixed point, where the qLPV prediction is exact); the "
             "terminal-constraint MPC is stabilizing from there.  Theorem 7.1 certifies its set for "
             "every input bound and without the terminal constraint.  The reachability test is a "
             "local method on a nonconvex problem (a point counts as feasible only when the "
             "scheduling iteration converges), so X_N is an inner estimate.",
             f"Corollary 3.1 ingredients: {cor['source']} (verification: {cor['verification']}).",
             f"Feasible-set grid: {t_grid:.1f} s."]
    say("\n" + table + "\n\n" + "\n".join(notes))
    figure(os.path.join(args.out, "compare_7_4_1.png"), t71, cor, extra, xs, sets, x0_scan, area_rows)
    with open(os.path.join(args.out, "compare_7_4_1.md"), "w") as fh:
        fh.write("# Section 7.4.1: Theorem 7.1 against stabilizing terminal constraints\n\n")
        fh.write(table + "\n\n" + "\n".join(f"- {n}" for n in notes) + "\n")
    C.atomic_write_json(os.path.join(args.out, "compare_7_4_1.json"), {
        "theorem_7_1": t71, "theorem_7_1_P2": {k: v for k, v in t71p2.items() if k != "scan"},
        "corollary_3_1": {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in cor.items() if k != "model"},
        "corollary_3_1_extra": None if extra is None else
        {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in extra.items() if k != "model"},
        "x0": X0.tolist(), "terminal_constraint_horizon": N_tc, "x0_scan": x0_scan,
        "areas": area_rows, "x0_in_theorem_7_1_set": in_t71, "x0_terminal_value": x0_tv, "table": table})
    say(f"\nwritten: {args.out}/compare_7_4_1.png, .md, .json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
