"""The report section of velocity-form certificates (report_kind "velocity", Chapter 4).

What Theorem 4.1's assumptions certify, as the certificate records them (A.1: per-cell gains
K_c and Lyapunov matrices L_c with the proven contraction gamma_c < 1 on each cell of the
scheduling set P, the worst gamma and its decay rate -ln(gamma)/Ts; A.2: l <= m; P = alpha Q1),
what they do not (A.3, the scheduling staying in P, an exact online solution, the obstacles),
and, when closed-loop runs of the velocity-form controller are attached (run dicts of
lpvcert.runtime.velocity.simulate_velocity or run files with x, u, t), the figures of
Section 4.4 (Figures 4.5-4.6 style; the outputs against the set point and the inputs, Figure 4.4
style, are drawn once, by the closed-loop section of lpvcert.report.runs, from the run's
``reference.r``):

* the Cartesian path of the end effector with the obstacles, when the model file defines the
  end-effector coordinates (definitions ``px`` and ``pz`` (or ``py``) of the states) and the
  constraint expressions are written in them (e.g. ``pz <= 0.545``, a circle in px, pz);
* every [constraints] entry evaluated along the run (on the plant's sub-steps ``x_sub`` when the
  run has them, else on the samples) against its bound.

Each figure keeps its geometry on ``fig.lpvcert`` (plain data) for the tests.
"""
from __future__ import annotations

import numpy as np
import sympy as sp

from . import doc as D
from . import figures as FG

CARTESIAN = (("px", "pz"), ("px", "py"))     # definition names of the end-effector coordinates


# ---------------------------------------------------------------- what is certified
def section(cert, model, runs=()):
    """The report section of a velocity-form (theorem-4.1) certificate.

    What Theorem 4.1 rests on (A.1 stabilizability of (4.10) on every cell, with its margin;
    A.2 l <= m), what the certificate does not prove, and, for each run, the end-effector path
    against the obstacles and the constraint values on the plant's sub-steps (Figures 4.4-4.7
    style).

    Parameters
    ----------
    cert : dict
        The certificate's data with today's ``verification`` report (lpvcert.report.make puts
        it there; the stored block is never read as a verdict).
    model : lpvcert.model.velocity.VelocityModel
        The certificate's model.
    runs : sequence of dict
        Velocity run files checked against this certificate.

    Returns
    -------
    dict
        The section (lpvcert.report.doc.section).
    """
    res = cert.get("result") or {}
    ver = cert.get("verification") or {}
    conds = ver.get("conditions") or {}
    proof = ver.get("proof") or {}
    status = ver.get("status", "unknown")
    Ts = float(getattr(model, "Ts", 1.0) or 1.0)
    cells = res.get("cells") if isinstance(res.get("cells"), list) else []
    gmax = res.get("gamma_max")
    decay = res.get("decay_rate_min")
    a1 = conds.get("A.1") or {}
    a2 = (res.get("assumptions") or {}).get("A.2") or {}
    l, m = a2.get("l", len(getattr(model, "outputs", []))), a2.get("m", len(getattr(model, "inputs", [])))
    how = {"proven": "proven on every cell (interval proof, not only at grid points)",
           "sampled": "checked at grid points only (SAMPLED, not proven between them)"}.get(status,
                                                                                         f"not established ({status})")
    blocks = [D.text(
        "Theorem 4.1 (velocity-form qLMPC (4.16)) rests on two assumptions about the velocity model (4.10) on the "
        "scheduling set P; the certificate establishes both, " + how + ".")]
    pts = [
        (f"A.1 (stabilizability at every ρ ∈ P): P is tiled by {len(cells)} cell(s) of a bisection tree"
         + (f" ({D.fmt(proof.get('cells'))} cells examined by the proof, {D.fmt(proof.get('open'))} left open)"
            if proof.get("cells") is not None else "")
         + "; on each cell c a gain K_c and a matrix L_c ≻ 0 with ‖L_c^½ (A(ρ) + B(ρ)K_c) L_c^−½‖ < γ_c < 1 for every "
           "ρ in the cell, so the frozen closed loop contracts xi at every scheduling."),
        (f"Proven margin: the worst contraction is γ = {D.num(gmax)} (margin 1 − γ = {D.num(1 - float(gmax))}), "
         f"a decay rate of at least −ln γ / Ts = {D.num(decay)} per second (Ts = {D.num(Ts)} s)"
         if gmax is not None and decay is not None else None),
        (f"On the verification grid the largest contraction is {D.num(a1.get('contraction_max'))} "
         f"(smallest margin {D.num(a1.get('min_margin'))}, at {D.where(a1.get('where'))})"
         if a1.get("contraction_max") is not None else None),
        (f"Proof: worst bound {D.num(proof.get('worst_bound'))} (> 0 on every cell: the LMI of A.1 holds with room)"
         if proof.get("worst_bound") is not None else None),
        f"A.2 (no more tracking outputs than inputs): l = {D.fmt(l)} ≤ m = {D.fmt(m)}"
        + (" ✔" if isinstance(l, int) and isinstance(m, int) and l <= m else " ✘"),
        (f"Terminal offset weight P = αQ₁ with α = {D.num(res.get('alpha'))} (α > 0), used by the controller "
         "with the terminal velocity equality δx(k+N) = 0 (4.16e)" if res.get("alpha") is not None else None),
        "Not certified: A.3 (a continuous locus of forced equilibria), feasibility at k = 0, that the scheduling "
        "stays in P along the run (the run monitors it), an exact online solution (Remark 4.1), and the "
        "obstacle constraints (imposed by the controller in qLPV form (3.21)/(3.22), not part of the "
        "certificate; the figures below evaluate them on the plant).",
    ]
    blocks.append(D.bullets(pts, "What the certificate says"))
    if cells:
        rows = []
        for c in cells[:40]:
            K = np.asarray(c.get("K", []), float)
            Lm = np.asarray(c.get("L", []), float)
            cond = float(np.linalg.cond(Lm)) if Lm.ndim == 2 and Lm.size else None
            rows.append([c.get("path") or "P (the whole box)", D.num(c.get("gamma")),
                         D.num(c.get("sampled_contraction")), D.num(np.linalg.norm(K, 2)) if K.size else "—",
                         D.num(cond)])
        cap = "Cells of A.1: γ_c proven on the cell, the largest contraction on its samples, ‖K_c‖₂, cond(L_c)"
        if len(cells) > 40:
            cap += f" (the first 40 of {len(cells)})"
        blocks.append(D.table(rows, ["cell", "γ_c", "sampled", "‖K_c‖₂", "cond(L_c)"], caption=cap,
                              cls="conditions"))
    for k, run in enumerate(runs):
        lab = str(run.get("_path") or f"run-{k + 1}").rsplit("/", 1)[-1].replace(" ", "-")
        blocks += run_figures(run, model, lab)
    return D.section("velocity", "Velocity-form qLMPC (Theorem 4.1)", blocks)


# ---------------------------------------------------------------- runs
def _time(run, K, Ts):
    t = run.get("t")
    t = np.asarray(t, float) if t is not None and len(t) else np.arange(K) * Ts
    return t[:K] if len(t) >= K else np.arange(K) * Ts


def _substates(run, model):
    """(times, states) along the run: the plant's sub-steps when recorded, else the samples."""
    x = np.asarray(run["x"], float)
    Ts = float(run.get("Ts") or getattr(model, "Ts", 1.0))
    xs = run.get("x_sub")
    if xs is not None and np.ndim(xs) == 3 and len(xs):
        xs = np.asarray(xs, float)
        K, S = xs.shape[:2]
        tt = (_time(run, K, Ts)[:, None] + np.linspace(0, Ts, S)[None, :]).ravel()
        return tt, xs.reshape(-1, xs.shape[-1]), True
    return np.arange(len(x)) * Ts, x, False


def cartesian(model):
    """(names, f) with f(X (K, nx)) -> (K, 2): the end-effector coordinates of the model file's
    definitions, or None."""
    from ..model.expr import MatrixFunction, parse_definitions
    defs = (model.spec or {}).get("definitions") or {}
    pair = next((p for p in CARTESIAN if all(k in defs for k in p)), None)
    if pair is None:
        return None
    xs = {s: sp.Symbol(s) for s in model.states}
    try:
        parsed = parse_definitions(defs, {**xs, **{s: sp.Symbol(s) for s in model.inputs}}, "definitions")
    except Exception:  # a report must not fail on a definition it only draws
        return None
    E = sp.Matrix([parsed[pair[0]], parsed[pair[1]]])
    if not E.free_symbols <= set(xs.values()):
        return None
    fn = MatrixFunction(E, [xs[s] for s in model.states])
    return pair, (lambda X: fn(np.atleast_2d(np.asarray(X, float)))[:, :, 0])


def _cartesian_constraints(model, pair):
    """[(constraint, g(px, pz) - upper as a numpy function)] of the constraints written in the
    end-effector coordinates."""
    from ..model.expr import parse_expression
    spec = (model.spec or {}).get("constraints") or {}
    syms = {p: sp.Symbol(p) for p in pair}
    out = []
    for c in model.constraints:
        txt = (spec.get(c.name) or {}).get("expr")
        if c.on != "states" or not isinstance(txt, str):
            continue
        try:
            e = parse_expression(txt, syms, f"constraints.{c.name}.expr")
        except Exception:  # written in other names: not drawn in the plane
            continue
        f = sp.lambdify([syms[pair[0]], syms[pair[1]]], e - c.upper, "numpy")
        out.append((c, lambda a, b, f=f: np.broadcast_to(np.asarray(f(a, b), float), np.shape(a))))
    return out


def run_figures(run, model, label):
    """The velocity-specific figures of one run: the end-effector path with the obstacles and
    the constraint evaluation.  The outputs against the set point and the inputs with their
    bounds (Figure 4.4 style) are the closed-loop section's (lpvcert.report.runs), drawn once.

    Parameters
    ----------
    run : dict
        A run of simulate_velocity or a velocity run file.
    model : VelocityModel
        The certified model.
    label : str
        The run's label in figure names.

    Returns
    -------
    list of dict
        Figure blocks.
    """
    out = []
    cart = cartesian(model)
    if cart is not None:
        fig = path(run, model, cart)
        out.append(D.figure(fig, f"{label}: the end-effector path ({', '.join(cart[0])}) over the plant's sub-steps "
                                 "with the obstacles as imposed (shaded: expr > upper; dotted outline: inactive "
                                 "in the model file), start ○ and end ● (Figure 4.5 style).", f"velocity-path-{label}"))
    if model.constraints:
        fig = constraints(run, model)
        out.append(D.figure(fig, f"{label}: each constraint h_c(x) evaluated along the run"
                                 + (" on the plant's RK4 sub-steps" if run.get("x_sub") is not None else
                                    " at the samples") + ", against its bound (dashed) (Figure 4.6 style).",
                            f"velocity-constraints-{label}"))
    return out


def path(run, model, cart):
    pair, f = cart
    _, X, sub = _substates(run, model)
    P = f(X)
    fig, axes = FG.new_figure(1, 1, width=5.2, cell=4.2)
    ax = axes[0, 0]
    lo, hi = P.min(axis=0), P.max(axis=0)
    pad = np.maximum(0.25 * (hi - lo), 0.1)
    lo, hi = lo - pad, hi + pad
    gx, gz = np.meshgrid(np.linspace(lo[0], hi[0], 241), np.linspace(lo[1], hi[1], 241))
    obst = []
    for k, (c, g) in enumerate(_cartesian_constraints(model, pair)):
        G = g(gx, gz)
        col = FG.COLORS[(k + 2) % len(FG.COLORS)]
        if c.active:
            ax.contourf(gx, gz, G, levels=[0, np.inf], colors=[col], alpha=0.25)
        cs = ax.contour(gx, gz, G, levels=[0], colors=[col], linewidths=1.4 if c.active else 1.0,
                        linestyles="-" if c.active else ":")
        ax.plot([], [], color=col, ls="-" if c.active else ":", label=f"{c.name} ({'active' if c.active else 'inactive'})")
        vals = g(P[:, 0], P[:, 1])
        obst.append({"name": c.name, "active": c.active, "upper": c.upper, "max_on_path": float(np.max(vals)),
                     "drawn": bool(len(cs.allsegs[0]))})
    ax.plot(P[:, 0], P[:, 1], color=FG.COLORS[0], lw=1.4, label="end effector" + (" (sub-steps)" if sub else ""))
    ax.plot(P[0, 0], P[0, 1], "o", mfc="white", mec="black", label="start")
    ax.plot(P[-1, 0], P[-1, 1], "o", color="black", label="end")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel(f"{pair[0]} [m]")
    ax.set_ylabel(f"{pair[1]} [m]")
    ax.set_aspect("equal", adjustable="box")
    ax.legend(loc="best")
    fig.tight_layout()
    fig.lpvcert = {"coordinates": pair, "path": P, "obstacles": obst, "substeps": sub}
    return fig


def constraints(run, model):
    t, X, sub = _substates(run, model)
    cons = list(model.constraints)
    fig, axes = FG.new_figure(len(cons), 1, cell=1.8)
    data = []
    for ax, c in zip(axes[:, 0], cons):
        h = c.functions()[0]
        V = X if c.on == "states" else model.h(X)
        v = h(V)[:, 0]
        ax.plot(t, v, color=FG.COLORS[0], lw=1.2)
        ax.axhline(c.upper, **FG.BOUND)
        ax.set_ylabel(f"{c.name}" + ("" if c.active else " (inactive)"))
        data.append({"name": c.name, "upper": c.upper, "max": float(v.max()), "margin": float(c.upper - v.max())})
    axes[-1, 0].set_xlabel("t [s]")
    fig.tight_layout()
    fig.lpvcert = {"constraints": data, "substeps": sub}
    return fig
