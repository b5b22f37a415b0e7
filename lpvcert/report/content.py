"""What the report says: the sections of a certificate's report, as plain data (doc.py).

Known fields of each certificate kind get their own tables and figures; every other field of
settings, result, verification and solver is listed generically, so new kinds render too.
"""
from __future__ import annotations

import platform

import numpy as np
import sympy as sp

from . import doc as D
from . import figures as FG
from . import ingredients as ingr
from . import mathfmt as MF
from .. import methods as _methods
from .margins import MAPS, holds, state_space_margins

def _method(name):
    """The registry's Method of a certificate's method name (None when unknown)."""
    try:
        return _methods.get(name)
    except _methods.UnknownMethod:
        return None


def _info(name):
    M = _method(name)
    return (M.title, M.summary) if M else (str(name), "")


def _kind(name):
    M = _method(name)
    return M.report_kind if M else None


GOOD = ("proven", "sampled")      # statuses of a certificate verified today


# ---------------------------------------------------------------- helpers on the model
def mtype(model):
    """The model's type (``"state-space"`` when it names none).

    Parameters
    ----------
    model : object
        The model.

    Returns
    -------
    str
        ``model.type``.
    """
    return getattr(model, "type", "state-space")


def box_rows(names, box, unit=""):
    rows = []
    for nm, (lo, hi) in zip(names, np.asarray(box, float)):
        rows.append([MF.plain_name(nm), D.num(lo), D.num(hi)])
    return rows


def state_names(cert, model, n):
    res = cert.get("result", {})
    for key in ("state_names", "latent_states", "states"):
        v = res.get(key)
        if isinstance(v, list) and len(v) == n and all(isinstance(s, str) for s in v):
            return [lag_label(s, model) for s in v]
    st = getattr(model, "states", None)
    if st and len(st) == n:
        return [lag_label(s, model) for s in st]
    return [f"x{j + 1}" for j in range(n)]


def lag_label(name, model):
    """theta1_2 of an IO model's latent state -> θ₁(k−2); other names as plain_name."""
    if mtype(model) == "input-output":
        base, _, lag = name.rpartition("_")
        if lag.isdigit() and base in list(model.outputs) + list(model.inputs):
            return f"{MF.plain_name(base)}(k−{lag})"
    return MF.plain_name(name)


def set_bounds(cert, model, n):
    """{coordinate: bound} of the admissible set the terminal set must lie in."""
    xb = cert.get("result", {}).get("xbar")
    if isinstance(xb, dict) and xb.get("states"):
        return {int(j): float(v) for j, v in zip(xb["states"], xb["values"])}
    if mtype(model) == "state-space" and getattr(model, "n", None) == n:
        return dict(model.scheduled_state_bounds())
    if mtype(model) == "input-output" and getattr(model, "n", None) == n:
        from .margins import io_bounds
        return io_bounds(model)
    return {}


def status_of(cert):
    """The status recorded in a certificate's verification block (the report's status when it was checked now).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.

    Returns
    -------
    str
        The status, ``"unknown"`` when there is none.
    """
    return str((cert.get("verification") or {}).get("status", "unknown"))


# ---------------------------------------------------------------- the verdict
def verdict(cert, model, ing, context):
    """The verdict block at the top of a report: status, headline, the points that back it.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel or IOModel or VelocityModel
        Its model.
    ing : lpvcert.report.ingredients.Ingredients
        The decoded ingredients.
    context : dict
        What :func:`context_of` returned.

    Returns
    -------
    dict
        A block of kind ``"verdict"``.
    """
    method = cert["method"]
    status = status_of(cert)
    ver = cert.get("verification") or {}
    name = model.name
    title = _info(method)[0]
    if status == "proven":
        head = "Certified (proven on the whole parameter box, verified for this report): " + _claim(method, cert, name)
    elif status == "sampled":
        head = ("SAMPLED — not proven: the conditions hold on the verification grid only (checked for this "
                "report); between grid points nothing is proven. If they hold everywhere, " + _claim(method, cert, name))
    elif status == "failed":
        failed = ", ".join(map(str, ver.get("failed") or [])) or "see the verification section"
        head = (f"NOT certified: the verification failed ({failed}). Nothing below is guaranteed; "
                "do not run this controller as certified.")
    else:
        head = f"Verification status “{status}”: the claims below are not established."
    points = [f"Method: {title}."] + _region(method, cert, model, ing, context) + _assumptions(cert, model, context)
    return {"kind": "verdict", "status": status, "headline": head, "points": [p for p in points if p]}


def _claim(method, cert, name):
    res = cert.get("result", {})
    M = _method(method)
    if M is None:
        return f"the conditions of method {method} hold for the model “{name}”."
    return M.claim_text(name, D.fmt(res.get("horizon", cert.get("settings", {}).get("horizon"))))


def _region(method, cert, model, ing, context):
    out = []
    params = getattr(model, "parameters", [])
    pbox = getattr(model, "parameter_set", np.zeros((0, 2)))
    box = ", ".join(f"{MF.plain_name(p)} ∈ [{D.num(lo)}, {D.num(hi)}]" for p, (lo, hi) in zip(params, pbox))
    if ing.has_set and _kind(method) != "dissipative":
        kind = "X(ρ) = {x : xᵀP(ρ)x ≤ α}" if ing.Z is None else "X(ρ) = {x : xᵀZ(ρ)⁻¹x ≤ 1}"
        extra = f", α = {D.num(ing.alpha)}" if ing.Z is None and ing.alpha is not None else ""
        dep = "constant" if ing.set_constant else "parameter-dependent"
        out.append(f"Terminal set ({dep}): {kind}{extra}; its volume is {D.num(context.get('volume_min'))}"
                   + (" at the smallest point of the grid." if not ing.set_constant else "."))
        bounds = context.get("bounds") or {}
        names = context.get("names") or []
        if bounds:
            out.append("Inside the terminal set the scheduling stays admissible: "
                       + ", ".join(f"|{names[j]}| ≤ {D.num(b)}" for j, b in sorted(bounds.items())
                                   if j < len(names)) + " (the admissible set Pₓ).")
        um = cert.get("result", {}).get("u_max")
        if isinstance(um, list) and getattr(model, "inputs", None):
            out.append("Inside the terminal set the terminal controller respects "
                       + ", ".join(f"|{MF.plain_name(u)}| ≤ {D.fmt(v)}" for u, v in zip(model.inputs, um))
                       + " (symmetric bounds, Remark 3.6).")
    if _kind(method) == "dissipative":
        out.append(f"Certified region: the states whose scheduling lies in P ({box}); "
                   "for any input constraint set that contains u = 0 (b ≥ 0), e.g. symmetric input bounds.")
        reg = (cert.get("result") or {}).get("region")
        if isinstance(reg, dict) and reg.get("level") is not None:
            out.append(f"The largest level set {{x : xᵀPx ≤ {D.num(reg['level'])}}} inside that region "
                       f"(volume {D.num(reg.get('volume'))}) is invariant: trajectories starting in it stay "
                       "in the region and converge.")
        req = (cert.get("result") or {}).get("requires")
        if req:
            out.append(f"Requires: {req}.")
    elif box:
        out.append(f"Parameter box P: {box}.")
    return out


def _assumptions(cert, model, context):
    ver = cert.get("verification") or {}
    out = []
    rates = getattr(model, "rate_set", None)
    if rates is not None and len(rates):
        finite = np.isfinite(rates).all(axis=1)
        if finite.any():
            out.append("Assumed parameter rates V: " + ", ".join(
                f"Δ{MF.plain_name(p)} ∈ [{D.num(lo)}, {D.num(hi)}]" for p, (lo, hi), f in
                zip(model.parameters, rates, finite) if f) + (" (other rates unbounded)." if not finite.all() else "."))
        else:
            out.append("Parameter rates: unbounded (no rate assumption).")
    rc = _rate_check(ver)
    if rc:
        out.append(rc)
    status = ver.get("status")
    method = ver.get("method", "grid")
    pts = ver.get("points")
    if status == "proven":
        out.append("The conditions are proven on every cell of the parameter box (not only at grid points).")
    elif pts is not None:
        out.append(f"The conditions were checked at {D.fmt(pts)} parameter points ({method}"
                   + (f", {_per_axis(ver.get('grid'))} per axis" if ver.get("grid") else "")
                   + (f", {D.fmt(ver.get('pairs'))} rate pairs" if ver.get("pairs") else "")
                   + "); between grid points they are inferred from continuity (Remark 3.5), not proven.")
    emb = context.get("embedding")
    if emb and emb["max_rel_error"] > 1e-9:
        out.append(f"The certificate is about the qLPV model. The [nonlinear] plant equations differ from it by up "
                   f"to {D.num(emb['max_abs_error'])} (relative {D.num(emb['max_rel_error'])}) on "
                   f"{emb['samples']} random samples of the state box: this model mismatch is not covered.")
    elif emb:
        out.append(f"The qLPV model embeds the [nonlinear] plant equations exactly (largest deviation "
                   f"{D.num(emb['max_abs_error'])} on {emb['samples']} random samples).")
    elif mtype(model) == "state-space":
        out.append("The plant is assumed to be exactly the qLPV model (no [nonlinear] equations to compare with).")
    return out


def _per_axis(g):
    return "×".join(str(v) for v in g) if isinstance(g, list) else D.fmt(g)


def _rate_check(ver):
    conds = ver.get("conditions") or {}
    for name, c in conds.items():
        if "rate" in str(name).lower() and isinstance(c, dict):
            if c.get("applicable") is False or c.get("ok") is None:
                return ("Rate-consistency check: not needed (" + str(c.get("note") or "constant ingredients")
                        + ").")
            parts = [f"margin {D.fmt(c.get('min_margin'))}"]
            if c.get("worst_ratio") is not None:
                parts.append(f"the closed loop uses at most {D.num(100 * c['worst_ratio'], 3)} % of the assumed rate")
            if c.get("note"):
                parts.append(str(c["note"]))
            elif c.get("applicable") is False:
                parts.append("not applicable to these ingredients")
            return (f"Rate-consistency check (the terminal controller's own closed loop against V): "
                    f"{'passed' if c.get('ok') else 'FAILED'} — " + "; ".join(parts) + ".")
    return None


# ---------------------------------------------------------------- the model
def model_section(model):
    """The report section describing the model (sizes, sets, matrices, cost).

    Parameters
    ----------
    model : StateSpaceModel or IOModel or VelocityModel
        The model.

    Returns
    -------
    dict
        The section (lpvcert.report.doc.section).
    """
    spec = model.spec
    blocks = [D.kv([
        ("name", model.name), ("type", mtype(model)), ("time", spec.get("time", "discrete")),
        ("states" if mtype(model) in ("state-space", "velocity") else "latent state (5.14)",
         ", ".join(lag_label(s, model) for s in getattr(model, "states", []) or []) or None),
        ("outputs", ", ".join(MF.plain_name(s) for s in getattr(model, "outputs", []) or []) or None),
        ("inputs", ", ".join(MF.plain_name(s) for s in getattr(model, "inputs", []) or [])),
        ("parameters", ", ".join(MF.plain_name(s) for s in getattr(model, "parameters", []) or []) or "none"),
        ("sampling time", D.num(model.Ts) if getattr(model, "Ts", None) else None),
        ("discretization", D.fmt(spec.get("discretization")) if spec.get("discretization") else None),
        ("description", spec.get("description")),
    ])]
    blocks += _dynamics(model)
    blocks += _boxes(model)
    blocks += _weights(model)
    return D.section("model", "Model", blocks)


def _mrow(*items):
    return "<mrow>" + "".join(items) + "</mrow>"


def _velocity_dynamics(model, cont):
    """The plant (4.2)/(4.6) as written and its augmented velocity form (4.10)."""
    mi = lambda t: f"<mi>{t}</mi>"        # noqa: E731
    mo = lambda t: f"<mo stretchy='false'>{t}</mo>"  # noqa: E731
    lhs = (_mrow("<mover accent='true'><mi>x</mi><mo>˙</mo></mover>") if cont else
           _mrow(mi("x"), mo("("), mi("k"), "<mo>+</mo><mn>1</mn>", mo(")")))
    plant = _mrow(lhs, "<mo>=</mo>", mi("f"), mo("("), mi("x"), "<mo>,</mo>", mi("u"), mo(")"),
                  "<mo>,</mo><mspace width='1em'/>", mi("y"), "<mo>=</mo>", mi("h"), mo("("), mi("x"), mo(")"))
    xi = lambda k: _mrow("<msub><mi>ξ</mi>" + k + "</msub>")  # noqa: E731
    aug = _mrow(xi("<mrow><mi>k</mi><mo>+</mo><mn>1</mn></mrow>"), "<mo>=</mo>", mi("A"), mo("("),
                "<msub><mi>ρ</mi><mi>k</mi></msub>", mo(")"), xi("<mi>k</mi>"), "<mo>+</mo>", mi("B"), mo("("),
                "<msub><mi>ρ</mi><mi>k</mi></msub>", mo(")"), "<mi>Δ</mi><msub><mi>u</mi><mi>k</mi></msub>",
                "<mo>,</mo><mspace width='1em'/>", xi("<mi>k</mi>"), "<mo>=</mo>", mo("["),
                "<msub><mi>y</mi><mi>k</mi></msub><mo>;</mo><mi>δ</mi><msub><mi>x</mi><mi>k</mi></msub>", mo("]"))
    d = getattr(model, "discretization", None) or {}
    Ts = d.get("Ts") or getattr(model, "Ts", None)
    how = ("the Euler discretization (4.20)" if d.get("method") == "euler" else
           f"the {d.get('method')} discretization of order {d.get('order')}") if cont else "the discrete equations"
    how += f", Ts = {D.num(Ts)}" if cont and Ts else ""
    return [MF.text_math("plant", plant, ("dx/dt" if cont else "x(k+1)") + " = f(x, u),   y = h(x)   "
                         + ("(4.2)" if cont else "(4.6)")),
            MF.text_math("velocity form", aug, "ξ(k+1) = A(ρ_k) ξ_k + B(ρ_k) Δu_k,   ξ_k = [y_k; δx_k]   (4.10)"),
            D.text("A(ρ), B(ρ) are the Jacobians of f and h (velocity-based linearization, (4.3)/(4.7)) "
                   f"through {how}, scheduled on the states and inputs they depend on.")]


def _dynamics(model):
    spec = model.spec
    out = []
    cont = spec.get("time") == "continuous"
    if mtype(model) == "state-space":
        eq = ("<mrow><mover accent='true'><mi>x</mi><mo>˙</mo></mover><mo>=</mo>" if cont else
              "<mrow><mi>x</mi><mo stretchy='false'>(</mo><mi>k</mi><mo>+</mo><mn>1</mn><mo stretchy='false'>)</mo><mo>=</mo>")
        eq += ("<mi>A</mi><mo stretchy='false'>(</mo><mi>ρ</mi><mo stretchy='false'>)</mo><mi>x</mi><mo>+</mo><mi>B</mi><mo stretchy='false'>(</mo><mi>ρ</mi>"
               "<mo stretchy='false'>)</mo><mi>u</mi><mo>,</mo><mspace width='1em'/><mi>ρ</mi><mo>=</mo><mi>ϱ</mi><mo stretchy='false'>(</mo>"
               "<mi>x</mi><mo>,</mo><mi>u</mi><mo stretchy='false'>)</mo><mo>∈</mo><mi mathvariant='script'>P</mi></mrow>")
        txt = ("dx/dt" if cont else "x(k+1)") + " = A(ρ) x + B(ρ) u,   ρ = ϱ(x, u) ∈ P"
        out.append(MF.text_math("dynamics", eq, txt))
        if cont:
            d = model.discretization
            out.append(D.text(f"Continuous-time matrices as written; the controller uses their "
                              f"{d.get('method')} discretization (order {d.get('order')}, Ts = {D.num(d.get('Ts'))}) "
                              "evaluated point by point (Section 3.5.1)."))
    elif mtype(model) == "velocity":
        out += _velocity_dynamics(model, cont)
    else:
        out.append(MF.text_math(
            "dynamics", "<mrow><msub><mi>A</mi><mn>0</mn></msub><mo stretchy='false'>(</mo><mi>ρ</mi><mo stretchy='false'>)</mo><mi>y</mi><mo stretchy='false'>(</mo>"
            "<mi>k</mi><mo stretchy='false'>)</mo><mo>=</mo><munder><mo>∑</mo><mi>i</mi></munder><msub><mi>A</mi><mi>i</mi></msub>"
            "<mo stretchy='false'>(</mo><mi>ρ</mi><mo stretchy='false'>)</mo><mi>y</mi><mo stretchy='false'>(</mo><mi>k</mi><mo>−</mo><mi>i</mi><mo stretchy='false'>)</mo><mo>+</mo>"
            "<munder><mo>∑</mo><mi>j</mi></munder><msub><mi>B</mi><mi>j</mi></msub><mo stretchy='false'>(</mo><mi>ρ</mi><mo stretchy='false'>)</mo>"
            "<mi>u</mi><mo stretchy='false'>(</mo><mi>k</mi><mo>−</mo><mi>j</mi><mo stretchy='false'>)</mo></mrow>",
            "A0(ρ) y(k) = Σ_i A_i(ρ) y(k−i) + Σ_j B_j(ρ) u(k−j)   (5.1)"))
    mats = spec.get("matrices") or {}
    for key in mats:
        try:
            M = MF.written_matrix(spec, key)
        except Exception:  # an unusual spec: show it as data rather than fail the report
            out.append(D.kv([(key, D.fmt(mats[key]))]))
            continue
        out.append(MF.math_block(f"{key} as written", f"{key}(ρ)" if M.free_symbols else key, M))
    defs = MF.written_definitions(spec)
    if defs:
        out.append(MF.equations_block("definitions", defs))
        for key, attr in (("A", "A_expr"), ("B", "B_expr")):
            M = getattr(model, attr, None)
            if M is not None and key in mats and len(sp.sstr(M)) < 700:
                out.append(MF.math_block(f"{key} with the definitions substituted (4 digits)",
                                         f"{key}(ρ)", M, digits=4))
    sched = getattr(model, "scheduling", None)
    if sched:
        out.append(MF.equations_block("scheduling ρ = ϱ(x, u)",
                                      [(MF.plain_name(p), e) for p, e in zip(model.parameters, sched)]))
    nl = getattr(model, "nonlinear", None)
    if nl is not None and not isinstance(nl, list):
        out.append(D.text("The model has a [nonlinear] plant of its own (used in closed-loop simulation)."))
    elif nl:
        lhs = [("d" + MF.plain_name(s) + "/dt") if spec.get("time") == "continuous" else MF.plain_name(s) + "⁺"
               for s in model.states]
        expr_ok = all(len(sp.srepr(e)) < 4000 for e in nl)
        if expr_ok:
            out.append(MF.equations_block("plant ([nonlinear] equations, used in simulation)",
                                          [(a, MF.round_floats(e, 4)) for a, e in zip(lhs, nl)]))
        else:
            out.append(D.text("The model has [nonlinear] plant equations (used in closed-loop simulation)."))
    return out


def _boxes(model):
    out = []
    params = getattr(model, "parameters", [])
    if params:
        rates = getattr(model, "rate_set", None)        # velocity models have no rate box
        rates = np.full((len(params), 2), [-np.inf, np.inf]) if rates is None else np.asarray(rates, float)
        rows = [[MF.plain_name(p), D.num(lo), D.num(hi),
                 D.num(rlo) if np.isfinite(rlo) else "unbounded", D.num(rhi) if np.isfinite(rhi) else "unbounded"]
                for p, (lo, hi), (rlo, rhi) in zip(params, model.parameter_set, rates)]
        out.append(D.table(rows, ["parameter", "P: lower", "P: upper", "V: lower Δρ", "V: upper Δρ"],
                           caption="Parameter box P and rate box V"))
    ib = getattr(model, "input_bounds", None)
    if ib is not None:
        out.append(D.table(box_rows(model.inputs, ib), ["input", "lower", "upper"], caption="Input bounds"))
    rs = getattr(model, "reference_set", None)
    if rs is not None:
        out.append(D.table(box_rows(model.outputs, rs), ["output", "lower", "upper"],
                           caption="Admissible set points R (Section 5.3.1)"))
    rows = []
    if mtype(model) == "state-space":
        xbar = model.scheduled_state_bounds()
        for j, s in enumerate(model.states):
            lo, hi = model.state_bounds[j]
            rows.append([MF.plain_name(s), D.num(lo), D.num(hi), D.num(xbar[j]) if j in xbar else "—"])
        out.append(D.table(rows, ["state", "lower", "upper", "x̄ⱼ of (3.8)"],
                           caption="State bounds ([state_bounds] and the bounds (3.8) implied by P)"))
    return out


def _matrix(label, lhs, M, digits=4):
    return MF.numeric_matrix_block(label, lhs, M, digits)


def _weights(model):
    out = [_matrix("stage weight Q", "Q", model.Q), _matrix("stage weight R", "R", model.R)]
    Pc = getattr(model, "P_cost", None)
    if Pc is not None:
        out.append(_matrix("terminal weight of the online cost", "P", Pc))
    return out


# ---------------------------------------------------------------- method and settings
def method_section(cert):
    """The report section of the method and its synthesis settings.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.

    Returns
    -------
    dict
        The section (lpvcert.report.doc.section).
    """
    method = cert["method"]
    title, lmi = _info(method)
    s = dict(cert.get("settings") or {})
    pts = s.pop("grid_points", None)
    rows = [("method", method), ("result of the thesis", title), ("conditions", lmi)]
    if pts is not None:
        rows.append(("synthesis grid points", f"{len(pts)} points" if isinstance(pts, list) else D.fmt(pts)))
    rows += [(k, v) for k, v in s.items()]
    return D.section("method", "Method and settings", D.fields(rows, "Settings"))


# ---------------------------------------------------------------- results
RESULT_SHOWN = {"Y", "X", "Z", "alpha", "P", "F"}


def results_section(cert, model, ing, context):
    """The report section of the certified numbers (terminal set, eigenvalues, volumes, ...).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel or IOModel or VelocityModel
        Its model.
    ing : lpvcert.report.ingredients.Ingredients
        The decoded ingredients.
    context : dict
        What :func:`context_of` returned.

    Returns
    -------
    dict
        The section (lpvcert.report.doc.section).
    """
    res = cert.get("result") or {}
    blocks = []
    rows = []
    if ing.alpha is not None:
        rows.append(("α (terminal level)", D.num(ing.alpha)))
    eig = context.get("eig")
    if eig is not None:
        ev = eig["eigenvalues"]
        if ing.constant:
            rows.append(("eigenvalues of P", ", ".join(D.num(e) for e in ev[0])))
        else:
            rows.append(("eigenvalues of P(ρ) over the grid", f"from {D.num(eig['eig_min'])} to {D.num(eig['eig_max'])}"))
        rows.append(("σ_max(P)", D.num(eig["eig_max"])))
        rows.append(("condition of P" + ("" if ing.constant else " (worst on the grid)"), D.num(eig["cond_max"])))
    if context.get("volume_min") is not None:
        lab = "terminal-region volume" + ("" if ing.set_constant else " (smallest on the grid)")
        rows.append((lab, D.num(context["volume_min"])))
        if not ing.set_constant:
            rows.append(("terminal-region volume (largest on the grid)", D.num(context["volume_max"])))
    for key in ("horizon", "tau"):
        if key in res:
            rows.append((key if key != "tau" else "τ", D.fmt(res[key])))
    blocks.append(D.kv(rows, caption="Certified numbers (computed from the certificate's matrices)"))
    blocks += _matrices(res, ing, model)
    other = [(k, v) for k, v in res.items() if k not in RESULT_SHOWN and k not in ("horizon", "tau")]
    if other:
        blocks += D.fields(other, "All other fields of the result, as recorded")
    return D.section("results", "Results", blocks)


def _matrices(res, ing, model):
    out = []
    n_rho = len(getattr(model, "parameters", []))
    if ing.has_feedback and ing.constant:
        out.append(_matrix("terminal cost P = Y⁻¹", "P", ing.P(np.zeros((1, n_rho)))[0]))
        out.append(_matrix("terminal controller F = X Y⁻¹", "F", ing.F(np.zeros((1, n_rho)))[0]))
        if ing.Z is not None:
            out.append(_matrix("terminal-set shape Z", "Z", ing.Z(np.zeros((1, n_rho)))[0]))
    elif ing.P_const is not None:
        out.append(_matrix("storage matrix P", "P", ing.P_const(np.zeros((1, n_rho)))[0]))
    for key, pd in (("Y", ing.Y), ("X", ing.X), ("Z", ing.Z)):
        if pd is None or pd.constant:
            continue
        for s, Mi in zip(pd.strings, pd.coefficients):
            shown = MF.basis_text(s)
            out.append(_matrix(f"{key}(ρ): coefficient of the basis function {shown}",
                               f"{key}[{shown}]", Mi))
    return out


# ---------------------------------------------------------------- verification
def verification_section(cert, margins, context):
    """The report section of the verification: margins, where they bind, the proof.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    margins : dict or None
        The report's own margin maps.
    context : dict
        What :func:`context_of` returned.

    Returns
    -------
    dict
        The section (lpvcert.report.doc.section).
    """
    ver = cert.get("verification") or {}
    rows = [(k, D.fmt(ver.get(k))) for k in ("status", "method", "grid", "points", "pairs", "min_margin")
            if k in ver]
    blocks = [D.kv(rows, caption="Verification report (lpvcert.verify, solver-independent)")]
    conds = ver.get("conditions") or {}
    crow = []
    for name, c in conds.items():
        if not isinstance(c, dict):
            crow.append([name, D.fmt(c), "—", "—", "—"])
            continue
        extra = "; ".join(f"{k}: {D.fmt(v)}" for k, v in c.items() if k not in ("min_margin", "where", "ok"))
        crow.append([name, D.fmt(c.get("min_margin")), D.where(c.get("where")),
                     "✔ holds" if c.get("ok") else "✘ fails", extra or "—"])
    if crow:
        blocks.append(D.table(crow, ["condition", "smallest margin", "where it binds", "", "details"],
                              caption="Margin of each condition and where it binds", cls="conditions"))
    if ver.get("failed"):
        blocks.append(D.note("Failed: " + ", ".join(map(str, ver["failed"])), "bad"))
    other = [(k, v) for k, v in ver.items()
             if k not in ("status", "method", "grid", "points", "pairs", "min_margin", "conditions", "failed")]
    if other:
        blocks += D.fields(other, "Other fields of the verification report")
    if margins:
        rows = []
        for kind in MAPS:
            if kind in margins:
                v = np.asarray(margins[kind], float)
                rows.append([MAPS[kind], D.num(np.min(v)), "✔" if holds(v) else "✘"])
        blocks.append(D.table(rows, ["report's own re-check", "smallest margin", ""],
                              caption=f"Independent numpy re-check by the report on {len(margins['points'])} "
                                      "parameter points (with rate pairs); see the maps below", cls="conditions"))
        bad = [MAPS[k] for k in MAPS if k in margins and not holds(margins[k])]
        if bad and ver.get("status") in GOOD:
            blocks.append(D.note("The report's own re-check on its grid disagrees with the verification report for: "
                                 + ", ".join(bad) + ". The conditions may fail between the verification grid's "
                                 "points; re-verify on a denser grid (lpvcert verify --grid K).", "bad"))
    return D.section("verification", "Verification", blocks)


# ---------------------------------------------------------------- runs
def run_rows(run, model, umax):
    """The summary rows of one closed-loop run for the runs table.

    Parameters
    ----------
    run : dict
        A checked run dict.
    model : StateSpaceModel or IOModel or VelocityModel
        The model.
    umax : array-like
        The input bounds.

    Returns
    -------
    list of tuple
        (label, text) rows.
    """
    u = np.asarray(run.get("u", []), float)
    x = np.asarray(run.get("x", []), float)
    rows = [("file", run.get("_path", "—")), ("certificate", run.get("_cert_match")),
            ("model", run.get("_model_match")), ("steps", str(len(u))), ("horizon N", D.fmt(run.get("horizon"))),
            ("qLMPC iterations", D.fmt(run.get("iterations")))]
    if x.size:
        rows.append(("‖x‖ at the start / end", f"{D.num(np.linalg.norm(x[0]))} / {D.num(np.linalg.norm(x[-1]))}"))
    if u.size:
        um = np.abs(u).max(axis=0) if u.ndim == 2 else [np.abs(u).max()]
        rows.append(("largest |u|", ", ".join(D.num(v) for v in um)
                     + (f" (bounds {', '.join(D.num(b) for b in umax)})" if umax is not None else "")))
    for name, vals in (run.get("monitors") or {}).items():
        if isinstance(vals, list) and any(isinstance(v, bool) for v in vals) \
                and all(isinstance(v, bool) or v is None for v in vals):
            if FG.is_check(name):
                bad = sum(1 for v in vals if v is False)
                rows.append((f"monitor {name}", "all ok" if not bad else f"{bad} of {len(vals)} steps violated"))
            else:
                rows.append((f"monitor {name}", f"true in {sum(1 for v in vals if v is True)} of {len(vals)} steps"))
    flags = [f for f in run.get("flags", []) if f]
    rows.append(("fallback steps", "none" if not flags else f"{len(flags)} ({D.fmt(sorted(set(flags))[:3])})"))
    for key, lab in (("step_time_s", "wall"), ("step_cpu_s", "CPU")):
        t = np.asarray(run.get(key, []), float)
        if t.size:
            q = np.percentile(t, [50, 95]) * 1e6
            rows.append((f"step time ({lab})", f"median {q[0]:.0f} µs, p95 {q[1]:.0f} µs, max {t.max() * 1e6:.0f} µs"))
    return rows


# ---------------------------------------------------------------- provenance
def provenance_section(cert, cert_path, cert_sha, model):
    """The report section of provenance: files, hashes, versions, solver.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    cert_path : str or None
        The certificate's path.
    cert_sha : str or None
        The SHA-256 of the certificate file.
    model : StateSpaceModel or IOModel or VelocityModel
        The model.

    Returns
    -------
    dict
        The section (lpvcert.report.doc.section).
    """
    import matplotlib
    import scipy

    from .. import __version__
    sol = cert.get("solver") or {}
    rows = [("certificate file", cert_path), ("certificate sha256", cert_sha),
            ("schema", cert.get("schema")), ("created (UTC)", cert.get("created")),
            ("written by lpvcert", cert.get("lpvcert_version")),
            ("model", cert["model"].get("name")), ("model sha256", cert["model"].get("sha256")),
            ("model hash check", "the embedded model matches its hash")]
    rows += [(f"solver: {k}", D.fmt(v)) for k, v in sol.items()]
    rows += [("report made by", f"lpvcert {__version__}, Python {platform.python_version()}, numpy {np.__version__}, "
                                f"scipy {scipy.__version__}, sympy {sp.__version__}, matplotlib {matplotlib.__version__}")]
    return D.section("provenance", "Provenance", [D.kv(rows)])


# ---------------------------------------------------------------- sections of a report kind
def kind_sections(cert, model, ing, context, runs=()):
    """The sections of a report kind's own.

    The sections a report kind has of its own (dispatch on the Method's report_kind):
    velocity-form certificates get lpvcert.report.velocity's section (with the runs' figures).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel or IOModel or VelocityModel
        Its model.
    ing : lpvcert.report.ingredients.Ingredients
        The decoded ingredients.
    context : dict
        What :func:`context_of` returned.
    runs : sequence of dict, optional
        The checked run dicts.

    Returns
    -------
    list of dict
        The sections (empty for kinds without their own).
    """
    if _kind(cert["method"]) == "velocity":
        from . import velocity as VL
        return [VL.section(cert, model, runs)]
    return []


# ---------------------------------------------------------------- figures of the certificate
def certificate_figures(cert, model, ing, margins, context):
    """The figures of the certificate itself: terminal sets, margin maps.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel or IOModel or VelocityModel
        Its model.
    ing : lpvcert.report.ingredients.Ingredients
        The decoded ingredients.
    margins : dict or None
        The report's own margin maps.
    context : dict
        What :func:`context_of` returned.

    Returns
    -------
    list of dict
        Figure blocks.
    """
    out = []
    names, bounds = context["names"], context["bounds"]
    n = ing.n
    method = cert["method"]
    if _kind(method) == "dissipative" and ing.P_const is not None:
        P = ing.P_const(np.zeros((1, len(model.parameters))))[0]
        planes = FG.plot_planes(n, sorted(bounds))
        out.append(D.figure(FG.dissipation_region(P, names, bounds, planes),
                            "The region Theorem 7.1 covers (states whose scheduling lies in P, shaded) and the "
                            "largest level set of V(x) = xᵀPx inside it, on each plane of the scheduled states.",
                            "region"))
        scan = _scan(cert)
        alt = ((cert.get("result") or {}).get("alternative") or {}).get("scan")
        if scan:
            out.append(D.figure(FG.horizon_scan(scan, alt if isinstance(alt, list) else None),
                                "Horizon scan: the best level t* of LMI (7.16) for each horizon N (feasible iff "
                                "t* > 0; ● feasible, ✕ infeasible); the certificate holds the smallest feasible N. "
                                "The alternative series is the other plant-parameter option, when it was run.",
                                "horizon-scan"))
        return out
    if ing.has_set and n:
        fam = ingr.family_points(model) if not ing.set_constant else np.zeros((1, len(model.parameters)))
        labels = ["ρ = (" + ", ".join(D.num(v) for v in p) + ")" for p in fam]
        planes = FG.plot_planes(n, sorted(bounds))
        cap = ("Terminal set projected on the planes of the scheduled states (projection of "
               "{x : xᵀE⁻¹x ≤ 1} on (i, j) has shape matrix E[(i,j),(i,j)]), against the admissible set "
               "Pₓ (dashed; Figure 3.7 style).")
        if not ing.set_constant:
            cap += " Parameter-dependent set: the family X(ρ) at the corners and the centre of P (bold: centre)."
            fam = np.vstack([fam[~np.all(np.isclose(fam, ingr.param_box(model).center), axis=1)],
                             ingr.param_box(model).center[None, :]])
            labels = ["ρ = (" + ", ".join(D.num(v) for v in p) + ")" for p in fam]
            ext = np.sqrt(np.diagonal(ing.shape_matrix(fam), axis1=1, axis2=2))
            spread = float(np.max((ext.max(axis=0) - ext.min(axis=0)) / np.maximum(ext.max(axis=0), 1e-300)))
            cap += f" Their half-widths along the state axes differ by at most {D.num(100 * spread, 3)} %."
        out.append(D.figure(FG.terminal_sets(ing, names, bounds, fam, labels, planes, center=ing.center),
                            cap, "terminal-sets"))
    if _kind(method) == "input-output-tracking" and ing.has_set and getattr(model, "reference_set", None) is not None:
        out.append(_tracking_figure(model, ing, names, bounds))
    if margins:
        uniform = FG.uniform_maps(margins)
        drawn = {k: v for k, v in margins.items() if k not in uniform}
        fig = FG.margin_maps(margins, [MF.plain_name(p) for p in model.parameters],
                             (cert.get("settings") or {}).get("grid_points"))
        flat = ("" if not uniform else
                " Not drawn, because they are the same at every parameter point (" +
                ("constant ingredients" if ing.constant else "they do not depend on ρ") + "): " +
                ", ".join(f"{MAPS[k]} {D.num(v)}" for k, v in uniform.items()) + ".")
        if fig is not None:
            out.append(D.figure(fig, "Margins over the parameter grid, recomputed by the report in numpy with the "
                                "verification's definitions (worst over the rate pairs, inputs and states at each "
                                "point, and over the other parameters if there are more than two); a condition "
                                "holds where its margin is ≥ 0. Black line: the zero level; ✕: the binding point; "
                                "dots: synthesis grid. " + _maps_legend(drawn) + flat, "margin-maps"))
        elif uniform:
            out.append(D.text("Margin maps: not needed." + flat))
    return out


def _tracking_figure(model, ing, names, bounds):
    """The terminal set translated to the corners and the centre of R on the plane of the
    first two past outputs y(k−1) (Figure 5.2)."""
    R = np.asarray(model.reference_set, float)
    if R.shape[0] < 2:
        return None
    corners = [(R[0, a], R[1, b]) for a in (0, 1) for b in (0, 1)] + [tuple(R[:2].mean(axis=1))]
    fig = FG.translated_family(ing, names, (0, 1), [np.array(c) for c in corners], R[:2], bounds)
    return D.figure(fig, "Tracking (5.19): the terminal set translated to the corners and the centre of the "
                         "admissible set points R, projected on the plane of y(k−1); every translate must lie "
                         "inside the image of P (dashed, Figure 5.2).", "translated-sets")


def _maps_legend(margins):
    txt = {"decrease": "decrease: λ_min(Y^½ (P − ΦᵀP(ρ⁺)Φ − Q − FᵀRF) Y^½), the fraction of V dropped beyond "
                       "the stage cost",
           "invariance": "invariance: λ_min(Z^½ (W − ΦᵀW(ρ⁺)Φ) Z^½), the contraction of xᵀWx",
           "input": "input: 1 − max over the terminal set of |uᵢ|/uᵢ,max",
           "state": "state: 1 − max over the terminal set of |xⱼ|/x̄ⱼ"}
    return "; ".join(v for k, v in txt.items() if k in margins) + "."


def _scan(cert):
    for src in (cert.get("result") or {}, cert.get("settings") or {}):
        for key in ("scan", "horizon_scan", "min_horizon_scan"):
            v = src.get(key)
            if isinstance(v, list) and v:
                return v
    return None


def context_of(cert, model, ing, grid_points):
    """Numbers shared by the sections: names, bounds, eigenvalues, volumes, embedding check.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel or IOModel or VelocityModel
        Its model.
    ing : lpvcert.report.ingredients.Ingredients
        The decoded ingredients.
    grid_points : numpy.ndarray
        The report grid of the parameter box.

    Returns
    -------
    dict
        The shared numbers.
    """
    n = ing.n or getattr(model, "n", 0)
    ctx = {"names": state_names(cert, model, n), "bounds": set_bounds(cert, model, n)}
    if ing.Y is not None or ing.P_const is not None:
        ctx["eig"] = ingr.eig_summary(ing.P(grid_points))
    if ing.has_set:
        vol = ingr.ellipsoid_volume(ing.shape_matrix(grid_points))
        ctx["volume_min"], ctx["volume_max"] = float(vol.min()), float(vol.max())
    if mtype(model) == "state-space" and getattr(model, "nonlinear", None) is not None:
        try:
            ctx["embedding"] = model.check_embedding(samples=500)
        except Exception:  # a report must not fail on the plant check
            ctx["embedding"] = None
    return ctx


def margins_of(cert, model, ing, grid_points):
    """The report's own margin maps of a state-space certificate on the report grid (None when they cannot be computed).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel or IOModel or VelocityModel
        Its model.
    ing : lpvcert.report.ingredients.Ingredients
        The decoded ingredients.
    grid_points : numpy.ndarray
        The report grid of the parameter box.

    Returns
    -------
    dict or None
        The margins per condition and point.
    """
    try:
        return state_space_margins(cert, model, ing, grid_points)
    except (np.linalg.LinAlgError, ValueError):
        return None
