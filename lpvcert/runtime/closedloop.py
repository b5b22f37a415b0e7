"""Closed-loop simulation of a controller with the model's plant, and the run file.

The plant is the model's ``[nonlinear]`` equations when present (for the ADIP the full
equations of motion), otherwise the qLPV model with its own scheduling; continuous-time plants
are integrated by RK4 sub-steps between samples (``model.plant_step``).  The run file is the
"lpvcert.run/1" JSON of DESIGN.md, extended by the controller status, predictions and more
monitors; it is written atomically.  The CSV has one row per step.
"""
from __future__ import annotations

import csv
import io
import time

import numpy as np

RUN_SCHEMA = "lpvcert.run/1"

MONITORS = ("cost", "stage_cost", "cost_decrease_ok", "cost_decrease_margin", "terminal_ok",
            "terminal_value", "terminal_active", "rho_in_P", "rho_outside_count", "rho_first_outside", "candidate_ok", "mismatch", "iterations", "delta",
            "build_s", "solve_s", "time_build_s", "time_qp_s", "time_terminal_s", "time_monitors_s",
            "kkt_residual")
# every time figure (step_cpu_s, build_s, solve_s, time_*_s) is thread CPU time of the controller
# thread (time.thread_time; the compiled kernel's phases by the monotonic clock, scaled to the
# step: docs/run-file.md); step_time_s alone is wall time


def simulate(ctrl, x0, steps, reference=None, substeps=10, keep_predictions=True, reset=True, plant=None):
    """Run ``steps`` closed-loop samples of a controller with the model's plant.

    At each sample the controller's step (the qLMPC iterations of Figure 3.1a on the QP
    (3.6)/(3.7)) is evaluated at the plant state, its first input applied, and the plant
    advanced by one sample.  A controller step never raises: fallbacks and monitor failures
    show as ``flags`` and ``monitors`` in the run; the simulation stops early (with a flag)
    only when the plant state becomes non-finite.

    Parameters
    ----------
    ctrl : Controller
        The controller (certified or not); its ``status`` fills the run header.
    x0 : array_like, shape (n,)
        The initial plant state.
    steps : int
        Number of samples.
    reference : array_like or callable, optional
        None for regulation to the origin, a fixed output reference r, or a callable
        ``k -> r``; the steady state (x_s, u_s) is the target selector's
        (lpvcert.runtime.target.steady_state, cached per reference value).
    substeps : int, optional
        RK4 sub-steps per sample for a continuous-time plant.
    keep_predictions : bool, optional
        Keep the predicted sequences X (N, n) and U (N, m) of every step.
    reset : bool, optional
        Reset the controller's warm start before the first step.
    plant : {None, "nonlinear", "qlpv"}, optional
        The plant: the model's [nonlinear] equations when present (None), those explicitly,
        or the qLPV model with its own scheduling.

    Returns
    -------
    dict
        The run (schema "lpvcert.run/1"): ``t`` (s), ``x`` (K+1 states), ``u`` (K inputs),
        per-step ``monitors`` (:data:`MONITORS`), ``flags``, ``step_time_s`` (wall) and
        ``step_cpu_s`` (thread CPU), the ``summary`` of :func:`summarize`, and ``reference``
        and ``predictions`` when requested.

    Raises
    ------
    ValueError
        If ``plant`` is not None, "nonlinear" or "qlpv".
    """
    from .target import steady_state

    model = ctrl.model
    x = np.asarray(x0, float).reshape(model.n)
    if reset:
        ctrl.reset()
    xs_log, us_log, flags, wall, cpu = [x.copy()], [], [], [], []
    mon = {k: [] for k in MONITORS}
    preds = {"k": [], "X": [], "U": []}
    refs = {"r": [], "xs": [], "us": []}
    cache = {}
    if plant not in (None, "nonlinear", "qlpv"):
        raise ValueError(f"plant must be 'nonlinear' or 'qlpv', got {plant!r}")
    use_nl = (model.nonlinear is not None) if plant is None else plant == "nonlinear"
    for k in range(steps):
        xs = us = None
        if reference is not None:
            r = np.atleast_1d(np.asarray(reference(k) if callable(reference) else reference, float))
            key = tuple(r)
            if key not in cache:
                cache[key] = steady_state(model, r, kernel=ctrl.kernel)
            xs, us = cache[key]
            refs["r"].append(r.tolist()); refs["xs"].append(xs.tolist()); refs["us"].append(us.tolist())
        c0, w0 = time.thread_time(), time.perf_counter()
        res = ctrl.step(x, xs, us)
        w1, c1 = time.perf_counter(), time.thread_time()
        wall.append(w1 - w0)
        cpu.append(c1 - c0)
        for key in MONITORS:
            mon[key].append(getattr(res, key))
        if k == 0:                       # step 0 of the run has no J(k-1) to compare with
            mon["cost_decrease_ok"][0] = mon["cost_decrease_margin"][0] = None
        flags.append(res.flag)
        if keep_predictions:
            preds["k"].append(k); preds["X"].append(res.X.tolist()); preds["U"].append(res.U.tolist())
        u = res.u
        us_log.append(u.tolist())
        x = np.asarray(model.plant_step(x, u, substeps=substeps, use_nonlinear=use_nl), float)
        xs_log.append(x.copy())
        if not np.all(np.isfinite(x)):
            flags[-1] = (flags[-1] + "; " if flags[-1] else "") + "plant state not finite: simulation stopped"
            break
    K = len(us_log)
    Ts = float(model.Ts or 1.0)
    st = ctrl.status
    run = {
        "schema": RUN_SCHEMA,
        "certificate": st["certificate"],
        "certified": st["certified"],
        "status": st["message"],
        "model": {"name": model.name, "sha256": model.sha256},
        "Ts": Ts, "horizon": ctrl.N, "iterations": ctrl.L,
        "terminal_constraint": st["terminal_constraint"],
        "kernel": st["kernel"],
        "plant": "nonlinear" if use_nl else "qlpv",
        "states": list(model.states), "inputs": list(model.inputs),
        "t": [k * Ts for k in range(K)],
        "x": [v.tolist() for v in xs_log],
        "u": us_log,
        "step_time_s": wall, "step_cpu_s": cpu,
        "monitors": mon,
        "flags": flags,
        "summary": summarize(mon, flags, us_log, np.asarray(model.input_bounds, float)),
    }
    if reference is not None:
        run["reference"] = refs
    if keep_predictions:
        run["predictions"] = preds
    return run


def summarize(mon, flags, u, bounds):
    """Counts for the printed summary of a run: are the monitors green?

    Step 0's cost-decrease monitor is not counted (there is no J(k-1) to compare with).

    Parameters
    ----------
    mon : dict
        Per-step monitor lists keyed by the names of :data:`MONITORS`.
    flags : list of str
        Per-step flags ("" when the step had none).
    u : list
        The applied inputs, one (m,) sequence per step.
    bounds : ndarray, shape (m, 2)
        Input bounds ``[lower, upper]`` per input.

    Returns
    -------
    dict
        ``steps``, ``fallbacks`` (flagged steps), ``cost_decrease_violations``,
        ``terminal_violations``, ``rho_outside_P``, ``candidate_violations``,
        ``max_mismatch``, ``inputs_within_bounds``, ``max_iterations`` and ``green`` (inputs
        within bounds, no flag, and no cost-decrease, terminal or parameter-set violation).
    """
    def count_false(key):
        vals = mon[key][1:] if key == "cost_decrease_ok" else mon[key]      # step 0: nothing to compare
        return int(sum(1 for v in vals if v is False))

    U = np.asarray(u, float).reshape(len(u), -1) if u else np.zeros((0, len(bounds)))
    within = bool(np.all(U >= bounds[:, 0] - 1e-12) and np.all(U <= bounds[:, 1] + 1e-12))
    return {"steps": len(u), "fallbacks": int(sum(1 for f in flags if f)),
            "cost_decrease_violations": count_false("cost_decrease_ok"),
            "terminal_violations": count_false("terminal_ok"),
            "rho_outside_P": count_false("rho_in_P"),
            "candidate_violations": count_false("candidate_ok"),
            "max_mismatch": float(max((v for v in mon["mismatch"] if v is not None), default=0.0)),
            "inputs_within_bounds": within,
            "max_iterations": int(max(mon["iterations"], default=0)),
            "green": bool(within and not any(flags) and count_false("cost_decrease_ok") == 0
                          and count_false("terminal_ok") == 0 and count_false("rho_in_P") == 0)}


def closed_loop_cost(run, Q, R, xs=None):
    """The closed-loop cost sum_k x_k' Q x_k + u_k' R u_k of a run (regulation), for comparisons.

    Parameters
    ----------
    run : dict
        A run (what :func:`simulate` returns): ``x`` (K+1, n) and ``u`` (K, m).
    Q : ndarray, shape (n, n)
        State weight.
    R : ndarray, shape (m, m)
        Input weight.
    xs : ndarray, shape (n,), optional
        Subtract this steady state from the states.

    Returns
    -------
    float
        The cost over the K applied inputs (the last state is not counted).
    """
    X = np.asarray(run["x"][:-1], float)
    U = np.asarray(run["u"], float)
    if xs is not None:
        X = X - xs
    return float(np.einsum("ki,ij,kj->", X, Q, X) + np.einsum("ki,ij,kj->", U, R, U))


def write_run(path, run):
    """Write a run (what :func:`simulate` returns, schema lpvcert.run/1) as JSON, atomically.

    Parameters
    ----------
    path : str or path-like
        The run file (never an input, a symlink, a device or a folder).
    run : dict
        The run.

    Raises
    ------
    lpvcert.certificate.OutputError
        When the path is refused or the write fails.
    """
    from ..certificate import atomic_write_json
    atomic_write_json(path, run)


def run_csv_text(run):
    """A run as CSV text, one row per step: k, t, states, inputs, monitors, times, flag.

    Parameters
    ----------
    run : dict
        The run (what :func:`simulate` returns).

    Returns
    -------
    str
        The CSV text with a header row; a monitor that is None is an empty cell.
    """
    states, inputs = run["states"], run["inputs"]
    mon = run["monitors"]
    keys = [k for k in MONITORS if k in mon]
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(["k", "t"] + states + inputs + keys + ["step_time_s", "step_cpu_s", "flag"])
    for k in range(len(run["u"])):
        w.writerow([k, run["t"][k]] + list(run["x"][k]) + list(run["u"][k])
                   + ["" if mon[c][k] is None else mon[c][k] for c in keys]
                   + [run["step_time_s"][k], run["step_cpu_s"][k], run["flags"][k]])
    return out.getvalue()


def write_csv(path, run):
    """Write a run as CSV, one row per step (k, t, states, inputs, monitors, times, flag), atomically.

    Parameters
    ----------
    path : str or path-like
        The CSV file.
    run : dict
        The run (what :func:`simulate` returns).

    Raises
    ------
    lpvcert.certificate.OutputError
        When the path is refused or the write fails.
    """
    from ..certificate import atomic_write_text
    atomic_write_text(path, run_csv_text(run))


def horizon_scan(ctrl, x0, nmax, nmin=1, iterations=20):
    """The smallest horizon N in [nmin, nmax] whose problem is feasible at k = 0.

    Each horizon's controller (``ctrl.with_horizon(N)``) iterates the scheduling to
    convergence at ``x0`` with the terminal constraint as configured.

    Parameters
    ----------
    ctrl : Controller
        The controller whose horizon is varied.
    x0 : array_like, shape (n,)
        The initial state.
    nmax : int
        The largest horizon tried.
    nmin : int, optional
        The smallest horizon tried.
    iterations : int, optional
        Scheduling iterations at k = 0.

    Returns
    -------
    dict
        ``{"horizon": N or None, "tried": [{"N", "feasible", "terminal_value", "flag"}, ...]}``;
        ``horizon`` is None when no horizon in the range is feasible.
    """
    tried = []
    for N in range(int(nmin), int(nmax) + 1):
        c = ctrl.with_horizon(N)
        ok, r = c.feasible_at(x0, iterations=iterations)
        tried.append({"N": N, "feasible": bool(ok), "terminal_value": r.terminal_value, "flag": r.flag})
        if ok:
            return {"horizon": N, "tried": tried}
    return {"horizon": None, "tried": tried}
