"""lpvcert simulate: run a certificate's qLMPC (or a model's, uncertified) in closed loop.

    lpvcert simulate CERT.json --x0 X1 X2 ... --steps K [--horizon N] [--iterations L]
                     [--no-terminal-constraint] [--horizon-scan NMAX] [--out RUN.json] [--json]
    lpvcert simulate MODEL.toml --no-terminal-constraint --x0 ... --steps K ...   (uncertified)

Input-output certificates (theorem-5.1, theorem-5.1-tracking) and IO model files run the IO
qLMPC of lpvcert.runtime.io: ``--x0`` is then the initial output of the plant at rest (one
number per output) and ``--reference`` a set-point sequence ``r1,r2@t;r1,r2@t;...`` (t in
seconds; the first may omit @0), a single set point ``r1 r2``, or a file with one line
``t r1 r2`` per set point.  With the terminal set each set point must lie in the certificate's
admissible set R; without it (``--no-terminal-constraint``, Section 5.4.2) the controller
previews the sequence and uses the output terminal weight P_y (``--terminal-weight-scale S``:
P_y = S Q; default the model's cost P, else Q).

Exit 0 when the run is done (its monitors are in the run file), 1 when the certificate is
refused, 2 on bad input.
"""
from __future__ import annotations

import json
import math
import os
import sys

from . import CLIError
from ._common import fmt
from .options import finite_arg, grid_arg, horizon_arg, iterations_arg, number, positive_arg, steps_arg


def add_parser(sub):
    p = sub.add_parser("simulate", help="closed-loop simulation of the certified qLMPC",
                       description="Load and re-verify a certificate (or a model file, uncertified), run "
                                   "qLMPC in closed loop with the model's plant, write the run file.")
    p.add_argument("source", metavar="CERT.json|MODEL.toml")
    p.add_argument("--x0", type=finite_arg, nargs="+", help="initial state (one number per state)")
    p.add_argument("--steps", type=steps_arg, default=None, help="number of samples K (default 100)")
    p.add_argument("--horizon", type=horizon_arg, default=None, help="prediction horizon N")
    p.add_argument("--iterations", type=iterations_arg, default=2, help="maximum qLMPC iterations per step (default 2)")
    p.add_argument("--tol", type=positive_arg, default=1e-6, help="stop tolerance on the predicted states")
    p.add_argument("--no-terminal-constraint", action="store_true",
                   help="drop the terminal set (Section 3.5.2): the run is uncertified")
    p.add_argument("--horizon-scan", type=horizon_arg, metavar="NMAX", default=None,
                   help="report the smallest horizon <= NMAX whose problem is feasible at k = 0")
    p.add_argument("--reference", nargs="+", default=None, metavar="R",
                   help="output reference: numbers r1 r2 ... (a constant set point), a sequence "
                        "'r1,r2@t;r1,r2@t;...' (t in seconds), or a file of lines 't r1 r2'; default: regulation")
    p.add_argument("--plant", choices=["nonlinear", "model"], default=None,
                   help="the simulated plant: the model's [nonlinear] equations (default when present) or the "
                        "controller's own model")
    p.add_argument("--terminal-weight-scale", type=number(0.0), default=None, metavar="S",
                   help="input-output models without terminal constraint: output terminal weight P_y = S Q "
                        "(Section 5.4.2 uses 100)")
    p.add_argument("--grid", type=grid_arg, default=None, help="verification grid (default: the certificate's)")
    p.add_argument("--sampled", action="store_true",
                   help="verify the certificate on the grid only (default: also prove it over the box)")
    p.add_argument("--kernel", choices=["numpy", "numba"], default=None,
                   help="prediction kernel (state-space and velocity-form; the input-output runtime is numpy)")
    p.add_argument("--out", default=None, help="write the run file (JSON, lpvcert.run/1)")
    p.add_argument("--csv", default=None, help="also write one CSV row per step")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 when the run is not green (the line names the monitors that failed)")
    p.add_argument("--disturbance-model", nargs="?", const=True, default=None, metavar="MODEL.toml",
                   help="offset-free tracking (Section 3.3) with the model's [disturbance] table (a model file "
                        "with one runs so automatically); with a certificate: the model file with the table")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    return p


def _build_controller(args):
    """(controller, None) or (None, why it was refused).  A certificate is read and verified now
    (proof by default, ``--sampled`` for the grid check only) and its method makes the
    controller; a model file runs uncertified."""
    from .. import methods
    from ..runtime.controller import CertificateRefused, ControllerError, load_verified
    from ..runtime.dissipative import Theorem71Refused

    src = args.source
    if not os.path.exists(src):
        raise CLIError(f"{src}: no such file")
    if src.endswith(".toml"):
        from .velocity import model_controller
        vc = model_controller(args)          # velocity model files run uncertified (lpvcert.cli.velocity)
        if vc is not None:
            return vc, None
        return _build_io_controller(args)
    try:
        verified = load_verified(src, grid=args.grid, prove=not args.sampled)
        M = methods.of(verified)
        opts = dict(horizon=args.horizon, iterations=args.iterations, tol=args.tol)
        if M.terminal_set:
            opts["terminal_constraint"] = not args.no_terminal_constraint
        elif args.no_terminal_constraint:
            pass                                  # it has none anyway
        if verified.model.type in ("state-space", "velocity"):
            opts["backend"] = args.kernel
        elif args.kernel == "numba":
            raise CLIError("--kernel numba: the input-output runtime is numpy only")
        ctrl = M.controller(verified, **opts)
        if args.terminal_weight_scale is not None:
            if verified.model.type != "input-output":
                raise CLIError("--terminal-weight-scale is for input-output models")
            if ctrl.use_terminal_set:
                raise CLIError("--terminal-weight-scale needs --no-terminal-constraint (Section 5.4.2)")
            ctrl = ctrl.with_horizon(ctrl.N, terminal_weight=_py(args, ctrl.model))
        return ctrl, None
    except (CertificateRefused, Theorem71Refused) as exc:
        return None, str(exc)
    except ControllerError as exc:
        raise CLIError(str(exc)) from None


def _build_io_controller(args):
    """Model files (uncertified): input-output ones here; state-space ones by _build_ss_model."""
    from ..runtime.controller import ControllerError
    from ..runtime.io import IOController

    src = args.source
    opts = dict(iterations=args.iterations, tol=args.tol)
    from ..model import load_model
    if not args.no_terminal_constraint:
        raise CLIError(f"{src} is a model file: it has no certified terminal ingredients; "
                       "give a certificate, or --no-terminal-constraint to run uncertified")
    model = load_model(src)
    if model.type == "state-space":
        return None, None              # handled by the state-space path
    horizon = args.horizon or int(model.synthesis_defaults.get("horizon", 20))
    try:
        return IOController.uncertified(model, horizon, terminal_weight=_py(args, model), **opts), None
    except ControllerError as exc:
        raise CLIError(str(exc)) from None


def _py(args, model):
    if args.terminal_weight_scale is None:
        return None
    if not (math.isfinite(args.terminal_weight_scale) and args.terminal_weight_scale >= 0):
        raise CLIError("--terminal-weight-scale must be a number >= 0")
    return args.terminal_weight_scale * model.Q


def _reference(values, l, Ts):
    """A Reference of lpvcert.runtime.io from the --reference words, for l outputs."""
    from ..runtime.io import Reference, parse_reference

    if values is None:
        return None
    if not values:
        raise CLIError("--reference needs numbers")
    try:
        nums = [float(v) for v in values]
    except ValueError:
        nums = None
    try:
        if nums is not None and not (len(values) == 1 and os.path.isfile(values[0])):
            if len(nums) != l:
                raise CLIError(f"--reference has {len(nums)} numbers, the model has {l} outputs")
            if not all(math.isfinite(v) for v in nums):
                raise CLIError("--reference must be finite")
            return Reference.constant(nums)
        text = values[0] if len(values) == 1 else ";".join(values)
        return parse_reference(text, l, Ts)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def _check_qp_size(ctrl, args):
    """Bounded time per step: N m of the controller (and NMAX m of --horizon-scan) at most
    MAX_QP_VARIABLES (lpvcert.cli.options.qp_size_message)."""
    from .options import qp_size_message
    m = int(getattr(ctrl.model, "m", 1) or 1)
    for N, what in ((getattr(ctrl, "N", None), "the horizon"), (args.horizon_scan, "--horizon-scan NMAX")):
        msg = qp_size_message(N, m, what)
        if msg:
            raise CLIError(msg)


def run(args):
    from ..runtime import horizon_scan, simulate, write_csv, write_run

    from ..certificate import check_output
    if not os.path.exists(args.source):
        raise CLIError(f"{args.source}: no such file")
    if os.path.isdir(args.source):
        raise CLIError(f"{args.source}: is a folder, not a certificate or model file")
    if args.out and args.csv and os.path.abspath(args.out) == os.path.abspath(args.csv):
        raise CLIError(f"--out and --csv are the same file {args.out}; refusing to overwrite one with the other")
    for out, what in ((args.out, "run file"), (args.csv, "CSV file")):
        if out is not None:
            check_output(out, [args.source] + _reference_files(args), what)
    from .offset_free import run_offset_free, wants_offset_free
    if wants_offset_free(args):                  # [disturbance]: lpvcert.runtime.offset_free
        return run_offset_free(args)
    ctrl, refused = _build_controller(args)
    if ctrl is None and not refused:             # a state-space model file
        ctrl, refused = _build_ss_model(args)
    if refused:
        if args.json:
            print(json.dumps({"refused": refused}))
        print(f"lpvcert simulate: refused: {refused}", file=sys.stderr)
        return 1
    _check_qp_size(ctrl, args)
    from ..runtime.dissipative import DissipativeController
    from ..runtime.velocity import VelocityController
    if isinstance(ctrl, DissipativeController):
        return _run_theorem_7_1(args, ctrl)
    if isinstance(ctrl, VelocityController):
        from .velocity import run_velocity
        return run_velocity(args, ctrl)
    if getattr(ctrl.model, "type", None) == "input-output":
        return _run_io(args, ctrl)
    model = ctrl.model
    if args.plant is not None and model.nonlinear is None and args.plant == "nonlinear":
        raise CLIError(f"{model.name} has no [nonlinear] plant")
    if args.x0 is None:
        raise CLIError(f"--x0 is required: {model.n} numbers ({', '.join(model.states)})")
    if len(args.x0) != model.n:
        raise CLIError(f"--x0 has {len(args.x0)} numbers, the model has {model.n} states ({', '.join(model.states)})")
    if not all(math.isfinite(v) for v in args.x0):
        raise CLIError("--x0 must be finite")
    reference = _ss_reference(args.reference, model)
    _warn_domain(ctrl, args.x0)
    out = {"status": ctrl.status}
    if args.horizon_scan is not None:
        scan = horizon_scan(ctrl, args.x0, args.horizon_scan)
        out["horizon_scan"] = scan
        if not args.json:
            hs = scan["horizon"]
            print(f"horizon scan: smallest feasible horizon at k = 0: "
                  f"{hs if hs is not None else f'none up to {args.horizon_scan}'}")
        if args.horizon is None and scan["horizon"] is not None:
            ctrl = ctrl.with_horizon(scan["horizon"])
    steps = args.steps if args.steps is not None else (0 if args.horizon_scan is not None else 100)
    if steps > 0:
        try:
            runf = simulate(ctrl, args.x0, steps, reference=reference,
                            plant={"nonlinear": "nonlinear", "model": "qlpv", None: None}[args.plant])
        except ValueError as exc:
            raise CLIError(str(exc)) from None
        if args.out:
            write_run(args.out, runf)
        if args.csv:
            write_csv(args.csv, runf)
        out.update({"run": args.out, "summary": runf["summary"], "x_final": runf["x"][-1],
                    "median_step_time_s": _median(runf["step_time_s"])})
        if not args.json:
            s = runf["summary"]
            print_run_summary(ctrl.status["message"], runf, ctrl.N, ctrl.L, "final state", runf["x"][-1],
                              [f"cost-decrease violations {fmt(s.get('cost_decrease_violations'))}",
                               f"terminal violations {fmt(s.get('terminal_violations'))}"],
                              out["median_step_time_s"], args.out)
        if args.json:
            from ..certificate import dumps
            print(dumps(out))
        return _strict(args, runf["summary"])
    if args.json:
        from ..certificate import dumps
        print(dumps(out))
    return 0


# monitors of a run summary: (key, what is wrong when it is "bad")
_MONITORS = (("fallbacks", "fallbacks"), ("cost_decrease_violations", "cost-decrease violations"),
             ("terminal_violations", "terminal-set violations"), ("rho_outside_P", "rho outside P"),
             ("candidate_violations", "candidate violations"), ("V_decrease_violations", "V-decrease violations"),
             ("V_bound_violations", "V-bound violations"), ("outside_region", "steps outside the region"),
             ("not_covered", "steps not covered by the certificate"), ("inputs_within_bounds", "inputs out of bounds"))


def failed_monitors(summary):
    """The monitors that keep a run from being green, as 'name count' texts."""
    bad = []
    for key, what in _MONITORS:
        v = summary.get(key)
        if isinstance(v, bool):
            if v is False:
                bad.append(what)
        elif isinstance(v, (int, float)) and v:
            bad.append(f"{what} {v:g}")
    return bad


def print_run_summary(message, run, N, L, final_what, final, extra, median_s, out):
    """The same summary for every kind of run (state-space, input-output, Theorem 7.1):
    status, what ran, the monitors' verdict (when NOT green: which monitors, how often, the
    likely cause, in one line), the other numbers, the step time and the run file."""
    s = run.get("summary") or {}
    plant = run.get("plant")
    print(message)
    print(f"{fmt(s.get('steps'))} steps, N = {fmt(N)}, {fmt(L)} iteration(s)" + (f", plant {plant}" if plant else "")
          + f": {final_what} " + " ".join(fmt(float(v)) for v in final))
    print(monitors_line(run))
    for line in extra:
        print(f"  {line}")
    t = f"median step {fmt(1e6 * median_s)} us" if median_s == median_s else "median step -"
    print(f"  {t}" + (f"; run file: {out}" if out else ""))


def monitors_line(run):
    """'monitors: green' or 'monitors: NOT green: <monitor count of K steps>, ...; likely cause: ...'."""
    s = run.get("summary") or {}
    if s.get("green"):
        watched = [w for k, w in _MONITORS if k in s and k != "inputs_within_bounds"]
        return "monitors: green (no " + ", ".join(watched) + ")" if watched else "monitors: green"
    steps = s.get("steps")
    bad = [b + (f" of {steps} steps" if steps and b[-1:].isdigit() else "") for b in failed_monitors(s)]
    return f"monitors: NOT green: {', '.join(bad) or 'green is false'}; likely cause: {likely_cause(run)}"


def likely_cause(run):
    """The most likely reason a run is not green, from its summary's counts."""
    s = run.get("summary") or {}
    mon = run.get("monitors") or {}
    first = lambda key: isinstance(mon.get(key), list) and bool(mon[key]) and mon[key][0] is False  # noqa: E731
    if first("in_region") or first("rho_in_P") or (s.get("outside_region") and first("covered")):
        return "x0 outside the certified region (the certificate says nothing about this run)"
    if s.get("rho_outside_P") or s.get("outside_region") or s.get("not_covered"):
        return ("the trajectory leaves the certified region (rho outside P): x0 too far out, or plant/model "
                "mismatch")
    if s.get("fallbacks"):
        return ("the online problem was infeasible at some steps (x0 outside the feasible region of horizon N: "
                "try --horizon-scan or a longer --horizon)")
    mismatch = s.get("max_mismatch")
    unexplained = s.get("cost_decrease_unexplained")
    if (s.get("cost_decrease_violations") or s.get("terminal_violations") or s.get("V_decrease_violations")) \
            and (unexplained == 0 or (isinstance(mismatch, (int, float)) and mismatch > 1e-9)):
        return (f"plant/model mismatch (the plant is not the qLPV model; max |plant - model| "
                f"{fmt(float(mismatch)) if isinstance(mismatch, (int, float)) else '-'})"
                + ("; the certified decrease at the model's prediction holds" if unexplained == 0 else ""))
    if s.get("inputs_within_bounds") is False:
        return "inputs outside their bounds"
    if s.get("cost_decrease_violations") or s.get("V_decrease_violations"):
        return "the qLMPC iterations stopped before convergence (try more --iterations)"
    return "see the run file's monitors"


def _strict(args, summary):
    """Exit code of a completed run: 0, or 1 under --strict when it is not green."""
    if not args.strict or summary.get("green", False):
        return 0
    bad = failed_monitors(summary) or ["green is false"]
    print(f"lpvcert simulate: refused: --strict: the run is not green: {', '.join(bad)}", file=sys.stderr)
    return 1


def _warn(text):
    print(f"lpvcert simulate: warning: {text}", file=sys.stderr)


def _vec(v):
    return "[" + ", ".join(f"{float(a):.4g}" for a in v) + "]"


def _warn_domain(ctrl, x0):
    """One warning line when x0 lies outside the certified domain: its scheduling parameter
    outside the parameter box, or (terminal-ingredient certificates) x0 outside the terminal
    set and the horizon-N problem infeasible at k = 0."""
    import numpy as np

    model = ctrl.model
    try:
        rho = np.asarray(model.schedule(np.asarray(x0, float)), float)
        box = np.asarray(model.parameter_set, float).reshape(-1, 2)
    except Exception:                              # noqa: BLE001 - a warning never stops a run
        return
    if rho.size and box.shape[0] == rho.size:
        out = [i for i in range(rho.size) if not box[i, 0] - 1e-12 <= rho[i] <= box[i, 1] + 1e-12]
        if out:
            names = list(getattr(model, "parameters", [])) or [f"rho{i + 1}" for i in range(rho.size)]
            parts = [f"{names[i]} = {rho[i]:.4g} not in [{box[i, 0]:.4g}, {box[i, 1]:.4g}]" for i in out]
            _warn(f"x0 = {_vec(x0)} is outside the certified domain: outside the parameter box "
                  f"({'; '.join(parts)}); the certificate says nothing about this run")
            return
    verified = getattr(ctrl, "verified", None)
    if verified is None or not getattr(ctrl, "use_terminal_set", False):
        return
    try:
        inside = verified.certificate.contains(np.asarray(x0, float), rho)
    except Exception:                              # noqa: BLE001
        inside = None
    if inside:
        return
    try:
        feasible, _ = ctrl.feasible_at(np.asarray(x0, float))
    except Exception:                              # noqa: BLE001
        return
    if not feasible:
        _warn(f"x0 = {_vec(x0)} is outside the certified domain: not in the terminal set and the horizon-"
              f"{ctrl.N} problem is infeasible at k = 0 (try --horizon-scan NMAX or a longer --horizon)")


def _reference_files(args):
    vals = args.reference or []
    return [vals[0]] if len(vals) == 1 and os.path.isfile(vals[0]) else []


def _median(v):
    s = sorted(v)
    return s[len(s) // 2] if s else float("nan")


def _build_ss_model(args):
    from ..model import load_model
    from ..runtime import Controller
    from ..runtime.controller import ControllerError

    if not args.no_terminal_constraint:
        raise CLIError(f"{args.source} is a model file: it has no certified terminal ingredients; "
                       "give a certificate, or --no-terminal-constraint to run uncertified")
    if args.terminal_weight_scale is not None:
        raise CLIError("--terminal-weight-scale is for input-output models")
    model = load_model(args.source)
    try:
        from .options import qp_size_message
        msg = qp_size_message(args.horizon or 20, model.m)      # before building (and compiling) anything
        if msg:
            raise CLIError(msg)
        return Controller.uncertified(model, args.horizon or 20, iterations=args.iterations, tol=args.tol,
                                      backend=args.kernel), None
    except ControllerError as exc:
        raise CLIError(str(exc)) from None


def _ss_reference(values, model):
    """State-space runs: numbers (a fixed output reference, as before) or a set-point sequence."""
    if values is None:
        return None
    if not values:
        raise CLIError("--reference needs numbers")
    try:
        nums = [float(v) for v in values]
    except ValueError:
        nums = None
    if nums is not None and not (len(values) == 1 and os.path.isfile(values[0])):
        if not all(math.isfinite(v) for v in nums):
            raise CLIError("--reference must be finite")
        return nums
    from ..runtime.io import parse_reference
    text = values[0] if len(values) == 1 else ";".join(values)
    Ts = float(model.Ts or 1.0)
    err = None
    for l in range(1, model.n + 1):          # as many numbers per set point as given (<= n)
        try:
            return parse_reference(text, l, Ts)
        except ValueError as exc:
            err = err or exc
    raise CLIError(f"--reference: {err}")


def _run_io(args, ctrl):
    """The IO path: --x0 the output at rest, --reference set points, the IO run file."""
    import numpy as np

    from ..runtime.io import horizon_scan_io, simulate_io
    from ..runtime import write_csv, write_run

    model = ctrl.model
    if args.x0 is None:
        raise CLIError(f"--x0 is required: the initial output of the plant at rest, {model.l} numbers "
                       f"({', '.join(model.outputs)})")
    if len(args.x0) != model.l:
        raise CLIError(f"--x0 has {len(args.x0)} numbers, the model has {model.l} outputs "
                       f"({', '.join(model.outputs)}): --x0 is the initial output of the plant at rest")
    if not all(math.isfinite(v) for v in args.x0):
        raise CLIError("--x0 must be finite")
    if args.plant == "nonlinear" and model.plant is None:
        raise CLIError(f"{model.name} has no [nonlinear] plant")
    ref = _reference(args.reference, model.l, model.Ts)
    if ref is not None and ctrl.use_terminal_set and ctrl.rbox is not None:
        for r in ref.points:
            if np.any(r < ctrl.rbox[:, 0] - 1e-12) or np.any(r > ctrl.rbox[:, 1] + 1e-12):
                what = ("the admissible set R " + " x ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in ctrl.rbox)
                        if ctrl.terminal.tracking else "the origin (a regulation certificate)")
                raise CLIError(f"--reference: set point {r.tolist()} is outside {what}")
    out = {"status": ctrl.status}
    if args.horizon_scan is not None:
        if not ctrl.use_terminal_set:
            raise CLIError("--horizon-scan needs the terminal constraint")
        r0 = ref(0) if ref is not None else np.zeros(model.l)
        scan = horizon_scan_io(ctrl, args.x0, r0, args.horizon_scan)
        out["horizon_scan"] = scan
        if not args.json:
            hs = scan["horizon"]
            print(f"horizon scan: smallest horizon feasible at k = 0 (plant at rest at --x0, first set point): "
                  f"{hs if hs is not None else f'none up to {args.horizon_scan}'}")
        if args.horizon is None and scan["horizon"] is not None:
            ctrl = ctrl.with_horizon(scan["horizon"])
    if args.steps is not None:
        steps = args.steps
    elif args.horizon_scan is not None:
        steps = 0
    else:
        last = max(ref.switch_steps) if (ref is not None and ref.switch_steps) else 0
        steps = max(100, last + 200)
    if steps > 0:
        try:
            runf = simulate_io(ctrl, args.x0, steps, reference=ref, plant=args.plant)
        except ValueError as exc:
            raise CLIError(str(exc)) from None
        if args.out:
            write_run(args.out, runf)
        if args.csv:
            write_csv(args.csv, runf)
        s = runf["summary"]
        out.update({"run": args.out, "summary": s, "y_final": runf["y"][-1],
                    "median_step_time_s": _median(runf["step_time_s"])})
        if not args.json:
            extra = [f"set-point changes {fmt(s.get('switches'))} (feasible at once {fmt(s.get('switches_feasible'))}, "
                     f"deferred {fmt(s.get('switches_deferred'))})",
                     f"cost decrease at the measured output: {fmt(s.get('cost_decrease_violations'))} violation(s)"
                     + (f" (worst {fmt(s.get('cost_decrease_worst_relative_violation'))} of J(k-1); the certified "
                        f"decrease at the model's prediction fails at {fmt(s.get('cost_decrease_unexplained'))})"
                        if s.get("cost_decrease_violations") else ""),
                     "RMS tracking error " + " ".join(fmt(float(v)) for v in s.get("rms_error") or [])
                     + "; max |u| " + " ".join(fmt(float(v)) for v in s.get("max_abs_u") or [])]
            print_run_summary(ctrl.status["message"], runf, ctrl.N, ctrl.L, "final output", runf["y"][-1], extra,
                              out["median_step_time_s"], args.out)
        if args.json:
            from ..certificate import dumps
            print(dumps(out))
        return _strict(args, s)
    if args.json:
        from ..certificate import dumps
        print(dumps(out))
    return 0


def _run_theorem_7_1(args, ctrl):
    """Certificates without terminal constraints (Theorem 7.1): qLMPC at the certified horizon,
    with V = x'Px monitors (lpvcert.runtime.dissipative)."""
    from ..runtime.closedloop import write_csv, write_run
    from ..runtime.dissipative import simulate_theorem_7_1

    for flag, name in ((args.reference, "--reference"), (args.horizon_scan, "--horizon-scan")):
        if flag is not None:
            raise CLIError(f"{name} is not available for {ctrl.cert.verified.method} certificates")
    model = ctrl.model
    if args.x0 is None or len(args.x0) != model.n or not all(math.isfinite(v) for v in args.x0):
        raise CLIError(f"--x0 needs {model.n} finite numbers ({', '.join(model.states)})")
    plant = {"nonlinear": "nonlinear", "model": "qlpv", None: None}[args.plant]
    _warn_domain(ctrl, args.x0)
    run = simulate_theorem_7_1(None, args.x0, 100 if args.steps is None else args.steps, controller=ctrl, plant=plant)
    if args.out:
        write_run(args.out, run)
    if args.csv:
        write_csv(args.csv, run)
    summ = run.get("summary", {})
    keys = ("green", "V0", "V_final", "V_decrease_violations", "V_bound_violations", "outside_region",
            "not_covered", "zero_input_steps", "steps_to_converge")
    if args.json:
        print(json.dumps({"status": ctrl.status, "summary": {k: summ.get(k) for k in keys}, "out": args.out}, default=str))
    else:
        extra = [f"V = x'Px from {fmt(summ.get('V0'))} to {fmt(summ.get('V_final'))}",
                 f"V-decrease violations {fmt(summ.get('V_decrease_violations'))}, V-bound violations "
                 f"{fmt(summ.get('V_bound_violations'))}, steps outside the region {fmt(summ.get('outside_region'))}, "
                 f"not covered {fmt(summ.get('not_covered'))}, zero-input steps {fmt(summ.get('zero_input_steps'))}",
                 "converged after " + (f"{fmt(summ.get('steps_to_converge'))} steps"
                                       if summ.get("steps_to_converge") is not None else "- steps (not converged)")]
        print_run_summary(ctrl.status.get("message", ""), run, ctrl.N if hasattr(ctrl, "N") else run.get("horizon"),
                          getattr(ctrl, "L", run.get("iterations")), "final state", run["x"][-1], extra,
                          _median(run.get("step_time_s") or []), args.out)
    return _strict(args, summ)
