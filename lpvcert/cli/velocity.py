"""lpvcert simulate for velocity-form qLMPC (Chapter 4): Theorem 4.1 certificates and velocity
model files (uncertified), dispatched from lpvcert.cli.simulate.

``--kernel numba|numpy`` chooses the step's implementation (default: the compiled one when
numba imports, lpvcert.runtime._numba_velocity; same results to rounding).
``--x0`` is the plant's state (at rest: the input before k = 0 is its equilibrium input),
``--reference`` the output set point y_sp (default: the model's [simulation] y_sp), ``--steps``
(default: the model's [simulation] steps, else 100).  The summary has the layout of the other
runs: the controller's status, steps and final state, the monitors, the median step time.
"""
from __future__ import annotations

import math
import sys

from . import CLIError


def model_controller(args):
    """An uncertified VelocityController for a velocity model file.

    Parameters
    ----------
    args : argparse.Namespace
        The options of ``lpvcert simulate`` (source, horizon, iterations, tol, kernel).

    Returns
    -------
    VelocityController or None
        None for other model files.
    """
    from ..model import load_model
    from ..runtime.velocity import VelocityController, VelocityControllerError

    model = load_model(args.source)
    if getattr(model, "type", None) != "velocity":
        return None
    N = args.horizon or int(model.synthesis_defaults.get("horizon") or 20)
    from .options import qp_size_message
    msg = qp_size_message(N, model.m)                          # before building (and compiling) anything
    if msg:
        raise CLIError(msg)
    try:
        return VelocityController(model, horizon=N, iterations=args.iterations, tol=args.tol,
                                  backend=getattr(args, "kernel", None))
    except VelocityControllerError as exc:
        raise CLIError(str(exc)) from None


def run_velocity(args, ctrl):
    """Run a velocity-form controller in closed loop and write/print what was asked.

    Parameters
    ----------
    args : argparse.Namespace
        The options of ``lpvcert simulate``.
    ctrl : VelocityController
        The controller (certified or not).

    Returns
    -------
    int
        The exit code (1 with ``--strict`` when the run is not green).
    """
    import numpy as np

    from ..certificate import dumps
    from ..runtime import write_csv, write_run
    from ..runtime.velocity import run_file, simulate_velocity
    from .simulate import _median, _strict

    model = ctrl.model
    for flag, name in ((args.no_terminal_constraint, "--no-terminal-constraint"),
                       (args.horizon_scan, "--horizon-scan"), (args.terminal_weight_scale, "--terminal-weight-scale")):
        if flag:
            raise CLIError(f"{name} is not available for velocity-form qLMPC (its terminal equality (4.16e) stays)")
    if args.plant == "model":
        raise CLIError("velocity-form runs simulate the model's nonlinear plant (--plant model is not available)")
    x0 = args.x0 if args.x0 is not None else model.simulation.get("x0")
    if x0 is None:
        raise CLIError(f"--x0 is required: {model.nx} numbers ({', '.join(model.states)})")
    if len(x0) != model.nx or not all(math.isfinite(v) for v in x0):
        raise CLIError(f"--x0 needs {model.nx} finite numbers ({', '.join(model.states)})")
    setpoints = None
    if args.reference is not None:
        try:
            ysp = [float(v) for v in args.reference]
        except ValueError:
            raise CLIError("--reference: the output set point, numbers only for velocity-form runs") from None
        if len(ysp) != model.l or not all(math.isfinite(v) for v in ysp):
            raise CLIError(f"--reference needs {model.l} finite numbers ({', '.join(model.outputs)})")
        setpoints = [(0, ysp)]
    steps = args.steps if args.steps is not None else int(model.simulation.get("steps", 100))
    run = simulate_velocity(ctrl, np.asarray(x0, float), steps, setpoints=setpoints)
    runf = run_file(run, ctrl)
    if args.out:
        write_run(args.out, runf)
    if args.csv:
        write_csv(args.csv, runf)
    s = runf["summary"]
    med = _median(runf["step_time_s"])
    if args.json:
        print(dumps({"status": ctrl.status, "run": args.out, "summary": s, "x_final": runf["x"][-1],
                     "median_step_time_s": med}))
    else:
        print(ctrl.status["message"])
        print(f"{s['steps']} steps, N = {ctrl.N}, {ctrl.L} iteration(s): final state "
              + " ".join(f"{v:.4g}" for v in runf["x"][-1]))
        print(f"monitors: {'green' if s['green'] else 'NOT green'} (fallbacks {s['fallbacks']}, "
              f"cost-decrease violations {s['cost_decrease_violations']}, terminal violations "
              f"{s['terminal_violations']}, rho outside P {s['rho_outside_P']}, inputs within bounds "
              f"{s['inputs_within_bounds']}); median step {1e6 * med:.0f} us ({ctrl.backend}"
              + (f", {ctrl.kernel_fallbacks} step(s) handed to DAQP" if ctrl.kernel_fallbacks else "") + ")")
        print("final tracking error " + " ".join(f"{v:.3g}" for v in s["final_tracking_error"])
              + f"; closed-loop cost {s['closed_loop_cost']:.4g}")
        if args.out:
            print(f"run file: {args.out}")
    if not ctrl.certified:
        print("lpvcert simulate: warning: uncertified velocity-form run (no Theorem 4.1 certificate)", file=sys.stderr)
    return _strict(args, s)
