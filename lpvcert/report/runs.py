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
    """Read and check a closed-loop run file (schema lpvcert.run/1).

    The file is read with the certificate reader's limits (bounded size and nesting) and
    checked by :func:`check_run`: ``x`` a (K+1, n) or (K, n) array and ``u`` a (K, m) or (K,)
    array of finite numbers with K >= 1, the optional ``t``, ``step_time_s`` and
    ``step_cpu_s`` numeric arrays, ``monitors``, ``summary``, ``model`` and ``reference``
    objects, ``certificate`` a sha256 string.

    Parameters
    ----------
    path : str or os.PathLike
        The run file (written by :func:`lpvcert.runtime.write_run`).

    Returns
    -------
    dict
        The run's JSON data as read (arrays stay lists), with ``"_path"`` set to `path`.

    Raises
    ------
    RunError
        The file is missing, too large, not JSON or not a valid run file; one error naming
        the file and the field.
    """
    from ..certificate import CertificateError, read_json_file
    path = os.fspath(path)
    try:
        run, _ = read_json_file(path, what="run")
    except CertificateError as exc:
        raise RunError(str(exc)) from None
    return check_run(run, path)


def check_run(run, path="<run>"):
    """Check run-file data already parsed from JSON (see :func:`load_run` for the rules).

    Parameters
    ----------
    run : object
        The parsed data.
    path : str, optional
        The file's name, for error messages.

    Returns
    -------
    dict
        A shallow copy of `run` with ``"_path"`` set to `path`.

    Raises
    ------
    RunError
        Not a JSON object, another schema, ``x`` or ``u`` missing, ragged, non-finite, of the
        wrong dimension or of inconsistent lengths, or a field of the wrong type.
    """
    if not isinstance(run, dict):
        raise RunError(f"{path}: a run file is a JSON object")
    if run.get("schema") != RUN_SCHEMA:
        raise RunError(f"{path}: schema: {run.get('schema')!r} is not {RUN_SCHEMA!r}")
    for key in REQUIRED:
        if key not in run:
            raise RunError(f"{path}: {key}: missing")
    x = _array(run["x"], f"{path}: x", 2)
    u = _array(run["u"], f"{path}: u", (1, 2))
    if len(u) == 0 or len(x) == 0:
        raise RunError(f"{path}: x must be [K+1][n] and u [K][m] with K >= 1")
    if len(x) not in (len(u), len(u) + 1):
        raise RunError(f"{path}: x has {len(x)} rows and u {len(u)}; a run has K + 1 states and K inputs")
    for key in ("monitors", "summary", "flags", "model", "reference"):
        if run.get(key) is not None and not isinstance(run[key], (dict, list) if key == "flags" else dict):
            raise RunError(f"{path}: {key}: must be a JSON object, got {type(run[key]).__name__}")
    if run.get("certificate") is not None and not isinstance(run["certificate"], str):
        raise RunError(f"{path}: certificate: must be the certificate's sha256 (a string)")
    for key in ("t", "step_time_s", "step_cpu_s"):
        if run.get(key) is not None:
            _array(run[key], f"{path}: {key}", (1, 2))
    run = dict(run)
    run["_path"] = path
    return run


MAX_RUN_ENTRIES = 5_000_000     # numbers in one array of a run file


def _array(obj, where, ndim):
    """A finite numeric array of the given dimension(s) from run-file data."""
    if not isinstance(obj, list):
        raise RunError(f"{where}: must be a list of numbers, got {type(obj).__name__}")
    try:
        a = np.asarray(obj, float)
    except (TypeError, ValueError, OverflowError):
        raise RunError(f"{where}: must be equally long rows of numbers") from None
    if a.dtype == object or a.ndim not in ((ndim,) if isinstance(ndim, int) else ndim):
        raise RunError(f"{where}: must be equally long rows of numbers")
    if a.size > MAX_RUN_ENTRIES:
        raise RunError(f"{where}: more than {MAX_RUN_ENTRIES} numbers")
    if not np.all(np.isfinite(a)):
        raise RunError(f"{where}: entries must be finite")
    return a


def check_against(run, cert_sha, model_sha, model):
    """Refuse a run of another certificate or model, or of the wrong dimensions.

    Such a run's numbers would be shown as if they belonged to this certificate.  A run that
    records no certificate or no model hash passes those checks (it is marked by
    :func:`annotate`); without a model hash its model name, if any, must match.

    Parameters
    ----------
    run : dict
        The run, from :func:`load_run`.
    cert_sha : str
        The SHA-256 of the certificate the report is of.
    model_sha : str
        The SHA-256 of the certified model.
    model : StateSpaceModel, IOModel or VelocityModel
        The certified model: the columns of ``x`` must be its state count (or a velocity
        model's plant states, or its output count) and those of ``u`` its input count.

    Returns
    -------
    dict
        `run` itself, unchanged.

    Raises
    ------
    RunError
        The run records another certificate or model (hash or name), or its ``x`` or ``u``
        has a column count the model does not have.
    """
    path = run.get("_path", "<run>")
    c = run.get("certificate")
    if c is not None and c != cert_sha:
        raise RunError(f"{path}: certificate: the run used another certificate (sha256 {str(c)[:12]}...), not this "
                       f"one ({str(cert_sha)[:12]}...); refusing to mix their numbers")
    m = (run.get("model") or {}).get("sha256")
    if m is not None and m != model_sha:
        raise RunError(f"{path}: model.sha256: the run is of another model ({str(m)[:12]}...), not the certified "
                       f"model; refusing to mix their numbers")
    name = (run.get("model") or {}).get("name")
    if m is None and name is not None and name != getattr(model, "name", name):
        raise RunError(f"{path}: model.name: the run is of model {str(name)[:60]!r}, not {model.name!r}")
    n = np.shape(run["x"])[-1]
    sizes = {getattr(model, "n", None), getattr(model, "nx", None),      # nx: a velocity model's plant states
             len(getattr(model, "outputs", None) or [])} - {None, 0}
    if sizes and n not in sizes:
        raise RunError(f"{path}: x: {n} columns; the certified model has {getattr(model, 'n', '?')} states")
    m_in = getattr(model, "m", None)
    if m_in and np.ndim(run["u"]) == 2 and np.shape(run["u"])[-1] != m_in:
        raise RunError(f"{path}: u: {np.shape(run['u'])[-1]} columns; the certified model has {m_in} inputs")
    return run


def annotate(run, cert_sha, model_sha):
    """Record in the run whether it used this certificate and this model.

    Parameters
    ----------
    run : dict
        The run, from :func:`load_run` (changed in place).
    cert_sha : str
        The SHA-256 of the certificate the report is of.
    model_sha : str
        The SHA-256 of the certified model.

    Returns
    -------
    dict
        `run`, with ``"_cert_match"`` ("this certificate", "none: the run is uncertified" or
        "a different certificate (…)") and ``"_model_match"`` ("the certified model",
        "unknown" or "a different model (…)") set.

    Examples
    --------
    >>> from lpvcert.report.runs import annotate
    >>> r = annotate({"certificate": "ab" * 32, "model": {}}, "ab" * 32, "cd" * 32)
    >>> r["_cert_match"], r["_model_match"]
    ('this certificate', 'unknown')
    """
    c = run.get("certificate")
    run["_cert_match"] = ("this certificate" if c == cert_sha else
                          "none: the run is uncertified" if c is None else
                          f"a different certificate ({str(c)[:12]}…)")
    m = (run.get("model") or {}).get("sha256")
    run["_model_match"] = ("the certified model" if m == model_sha else
                           "unknown" if m is None else f"a different model ({str(m)[:12]}…)")
    return run


def run_section(runs, cert, model, ing, context):
    """The report's "Closed loop" section for a list of run files.

    One key/value table per run (with a note when the run used another certificate or model),
    the closed-loop states, outputs against the reference and inputs with monitors
    (:func:`lpvcert.report.figures.closed_loop_states`, ``outputs_vs_reference``,
    ``closed_loop_inputs``), and, for runs of a state of two or more coordinates matching the
    certificate, the prediction at k = 0 with the terminal set or the terminal set translated
    to each set point.

    Parameters
    ----------
    runs : list of dict
        The runs, loaded (:func:`load_run`), checked (:func:`check_against`) and annotated
        (:func:`annotate`).
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel, IOModel or VelocityModel
        The certified model.
    ing : Ingredients
        The certificate's ingredients.
    context : dict
        The report's context: ``"names"`` (the state names) and ``"bounds"`` (``{state
        index: symmetric bound}`` of the admissible set) at least.

    Returns
    -------
    dict or None
        A section block (:func:`lpvcert.report.doc.section`), or ``None`` for no runs.

    Raises
    ------
    KeyError
        A run that was not annotated, or a context without names or bounds.
    """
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
    onames = [CT.MF.plain_name(s) for s in getattr(model, "outputs", None) or []]
    blocks.append(D.figure(FG.outputs_vs_reference(runs, labels, onames, getattr(model, "reference_set", None)),
                           "Measured outputs (solid) against the reference applied at each step (dashed); "
                           "dotted: the admissible set points R.", "outputs-reference"))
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
        what = ("the terminal set it must reach" if ing.has_set else
                "the largest level set of V = xᵀPx in the certified region (solid) and the level set of V "
                "through x(0) (dotted)")
        out.append(D.figure(fig, f"{lab}: the prediction at k = 0 and {what}, with the closed-loop path "
                                 "(Figure 3.8b style).", f"prediction-{lab}"))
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
