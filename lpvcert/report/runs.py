"""Closed-loop run files (schema lpvcert.run/1, DESIGN.md): loading, checking, and their
report section (states and inputs with their bounds, monitors, the prediction at k = 0)."""
from __future__ import annotations

import json
import os

import numpy as np

from ..certificate import RUN_SCHEMA
from . import content as CT
from . import doc as D
from . import figures as FG

REQUIRED = ("x", "u")


class RunError(ValueError):
    """A run file is missing, not JSON, or not a lpvcert.run/1 file."""


def load_run(path):
    path = os.fspath(path)
    try:
        with open(path) as fh:
            run = json.load(fh)
    except FileNotFoundError:
        raise RunError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RunError(f"{path}: not valid JSON: {exc}") from None
    return check_run(run, path)


def check_run(run, path="<run>"):
    if not isinstance(run, dict):
        raise RunError(f"{path}: a run file is a JSON object")
    if run.get("schema") != RUN_SCHEMA:
        raise RunError(f"{path}: schema: {run.get('schema')!r} is not {RUN_SCHEMA!r}")
    for key in REQUIRED:
        if key not in run:
            raise RunError(f"{path}: {key}: missing")
    try:
        x = np.asarray(run["x"], float)
        u = np.asarray(run["u"], float)
    except (TypeError, ValueError):
        raise RunError(f"{path}: x and u must be numeric arrays") from None
    if x.ndim != 2 or u.ndim not in (1, 2) or len(u) == 0:
        raise RunError(f"{path}: x must be [K+1][n] and u [K][m]")
    run = dict(run)
    run["_path"] = path
    return run


def annotate(run, cert_sha, model_sha):
    """Record whether the run used this certificate and this model."""
    c = run.get("certificate")
    run["_cert_match"] = ("this certificate" if c == cert_sha else
                          "none: the run is uncertified" if c is None else
                          f"a different certificate ({str(c)[:12]}…)")
    m = (run.get("model") or {}).get("sha256")
    run["_model_match"] = ("the certified model" if m == model_sha else
                           "unknown" if m is None else f"a different model ({str(m)[:12]}…)")
    return run


def run_section(runs, cert, model, ing, context):
    if not runs:
        return None
    names, bounds = context["names"], context["bounds"]
    labels = [os.path.basename(r.get("_path", f"run {k + 1}")) for k, r in enumerate(runs)]
    umax = (cert.get("result") or {}).get("u_max")
    blocks = []
    for run, lab in zip(runs, labels):
        rows = CT.run_rows(run, model, umax)
        blocks.append(D.kv(rows, caption=f"Run {lab}"))
        if run["_cert_match"] != "this certificate":
            blocks.append(D.note(f"{lab}: certificate used: {run['_cert_match']}; its monitors say "
                                 "nothing about this certificate.", "warn"))
        if run["_model_match"].startswith("a different"):
            blocks.append(D.note(f"{lab}: the run's model is not the certified model.", "bad"))
    xnames = _run_state_names(runs[0], model, names)
    xbounds = bounds if len(xnames) == len(names) else {}
    ib = getattr(model, "input_bounds", None)
    ib = ib if ib is not None else np.full((np.shape(runs[0]["u"])[-1], 2), np.inf) * [-1, 1]
    inames = [CT.MF.plain_name(s) for s in getattr(model, "inputs", [])]
    blocks.append(D.figure(FG.closed_loop_states(runs, labels, xnames, xbounds),
                           "Closed-loop states (dashed: the admissible set's bounds Pₓ).", "closed-loop-states"))
    blocks.append(D.figure(FG.closed_loop_inputs(runs, labels, inames, ib),
                           "Applied inputs with their bounds, the cost monitor J(k), and the boolean monitors "
                           "(cost decrease, terminal-set membership, …) and fallback steps of each run.",
                           "closed-loop-inputs"))
    blocks += _phase_figures(runs, labels, cert, model, ing, xnames, xbounds)
    return D.section("closed-loop", "Closed loop", blocks)


def _run_state_names(run, model, names):
    n = np.shape(run["x"])[-1]
    if len(names) == n:
        return names
    outs = getattr(model, "outputs", None) or []
    if len(outs) == n:
        return [CT.MF.plain_name(s) for s in outs]
    return [f"x{j + 1}" for j in range(n)]


def _phase_figures(runs, labels, cert, model, ing, names, bounds):
    out = []
    n = np.shape(runs[0]["x"])[-1]
    if n < 2 or ing.n != n:
        return out
    plane = FG.plot_planes(n, sorted(bounds), limit=2)[0]
    refs = [r for r in runs if _centers(r, ing)]
    for run, lab in zip(runs, labels):
        if run in refs:
            continue
        if FG.prediction_k0(run) is None and not ing.has_set:
            continue
        fig = FG.predicted_trajectory(ing, run, names, bounds, plane, _rho_of(model))
        out.append(D.figure(fig, f"{lab}: the prediction at k = 0 and the terminal set it must reach, with the "
                                 "closed-loop path (Figure 3.8b style).", f"prediction-{lab}"))
    for run in refs:
        lab = labels[runs.index(run)]
        fig = FG.translated_sets(ing, run, names, plane, _centers(run, ing))
        out.append(D.figure(fig, f"{lab}: the terminal set translated to each set point (Figure 5.3b style).",
                            f"translated-{lab}"))
    return out


def _rho_of(model):
    def rho(x):
        if CT.mtype(model) == "state-space" and getattr(model, "n", None) == len(x):
            return model.schedule(np.asarray(x, float))
        return np.zeros(len(getattr(model, "parameters", [])))
    return rho


def _centers(run, ing):
    """Centres of translated terminal sets, from run["terminal_centers"] or run["references"]
    (each a latent-state vector r~ of the same size as the certificate's state)."""
    ref = run.get("reference")
    for key in ("terminal_centers", "r_tilde", "references_latent", "reference.xs"):
        v = (ref or {}).get("xs") if key == "reference.xs" and isinstance(ref, dict) else run.get(key)
        if isinstance(v, list) and v:
            arr = np.asarray(v, float)
            if arr.ndim == 2 and arr.shape[1] == ing.n:
                return [c for c in np.unique(arr, axis=0)]
    return None
