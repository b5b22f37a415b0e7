"""lpvcert simulate: run a certificate's qLMPC (or a model's, uncertified) in closed loop.

    lpvcert simulate CERT.json --x0 X1 X2 ... --steps K [--horizon N] [--iterations L]
                     [--no-terminal-constraint] [--horizon-scan NMAX] [--out RUN.json] [--json]
    lpvcert simulate MODEL.toml --no-terminal-constraint --x0 ... --steps K ...   (uncertified)

Exit 0 when the run is done (its monitors are in the run file), 1 when the certificate is
refused, 2 on bad input.
"""
from __future__ import annotations

import json
import math
import os
import sys

from . import CLIError


def add_parser(sub):
    p = sub.add_parser("simulate", help="closed-loop simulation of the certified qLMPC",
                       description="Load and re-verify a certificate (or a model file, uncertified), run "
                                   "qLMPC in closed loop with the model's plant, write the run file.")
    p.add_argument("source", metavar="CERT.json|MODEL.toml")
    p.add_argument("--x0", type=float, nargs="+", help="initial state (one number per state)")
    p.add_argument("--steps", type=int, default=None, help="number of samples K (default 100)")
    p.add_argument("--horizon", type=int, default=None, help="prediction horizon N")
    p.add_argument("--iterations", type=int, default=2, help="maximum qLMPC iterations per step (default 2)")
    p.add_argument("--tol", type=float, default=1e-6, help="stop tolerance on the predicted states")
    p.add_argument("--no-terminal-constraint", action="store_true",
                   help="drop the terminal set (Section 3.5.2): the run is uncertified")
    p.add_argument("--horizon-scan", type=int, metavar="NMAX", default=None,
                   help="report the smallest horizon <= NMAX whose problem is feasible at k = 0")
    p.add_argument("--reference", type=float, nargs="+", default=None,
                   help="output reference r (target selector steady state); default: regulation")
    p.add_argument("--grid", type=int, default=None, help="verification grid (default: the certificate's)")
    p.add_argument("--kernel", choices=["numpy", "numba"], default=None, help="prediction kernel")
    p.add_argument("--out", default=None, help="write the run file (JSON, lpvcert.run/1)")
    p.add_argument("--csv", default=None, help="also write one CSV row per step")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    return p


def _build_controller(args):
    from ..runtime import Controller
    from ..runtime.controller import CertificateRefused, ControllerError

    src = args.source
    if not os.path.exists(src):
        raise CLIError(f"{src}: no such file")
    opts = dict(iterations=args.iterations, tol=args.tol, backend=args.kernel)
    try:
        if src.endswith(".toml"):
            from ..model import load_model
            if not args.no_terminal_constraint:
                raise CLIError(f"{src} is a model file: it has no certified terminal ingredients; "
                               "give a certificate, or --no-terminal-constraint to run uncertified")
            model = load_model(src)
            if model.type != "state-space":
                raise CLIError(f"{src}: the runtime runs state-space models ({model.type} given)")
            return Controller.uncertified(model, args.horizon or 20, **opts), None
        ctrl = Controller.from_certificate(src, horizon=args.horizon, grid=args.grid,
                                           terminal_constraint=not args.no_terminal_constraint, **opts)
        return ctrl, None
    except CertificateRefused as exc:
        return None, str(exc)
    except ControllerError as exc:
        raise CLIError(str(exc)) from None


def run(args):
    from ..runtime import horizon_scan, simulate, write_csv, write_run

    if args.steps is not None and args.steps < 0:
        raise CLIError("--steps must be >= 0")
    if args.horizon is not None and args.horizon < 1:
        raise CLIError("--horizon must be >= 1")
    if args.iterations < 1:
        raise CLIError("--iterations must be >= 1")
    if args.horizon_scan is not None and args.horizon_scan < 1:
        raise CLIError("--horizon-scan must be >= 1")
    ctrl, refused = _build_controller(args)
    if refused:
        if args.json:
            print(json.dumps({"refused": refused}))
        print(f"lpvcert simulate: {refused}", file=sys.stderr)
        return 1
    model = ctrl.model
    if args.x0 is None:
        raise CLIError(f"--x0 is required: {model.n} numbers ({', '.join(model.states)})")
    if len(args.x0) != model.n:
        raise CLIError(f"--x0 has {len(args.x0)} numbers, the model has {model.n} states ({', '.join(model.states)})")
    if not all(math.isfinite(v) for v in args.x0):
        raise CLIError("--x0 must be finite")
    if args.reference is not None and len(args.reference) == 0:
        raise CLIError("--reference needs numbers")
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
            runf = simulate(ctrl, args.x0, steps, reference=args.reference)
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
            print(ctrl.status["message"])
            print(f"{s['steps']} steps, N = {ctrl.N}, {ctrl.L} iteration(s): final state "
                  + " ".join(f"{v:.4g}" for v in runf["x"][-1]))
            print(f"monitors: {'green' if s['green'] else 'NOT green'} (fallbacks {s['fallbacks']}, "
                  f"cost-decrease violations {s['cost_decrease_violations']}, terminal violations "
                  f"{s['terminal_violations']}, rho outside P {s['rho_outside_P']}, inputs within bounds "
                  f"{s['inputs_within_bounds']}); median step {1e6 * out['median_step_time_s']:.0f} us")
            if args.out:
                print(f"run file: {args.out}")
    if args.json:
        from ..certificate import dumps
        print(dumps(out))
    return 0


def _median(v):
    s = sorted(v)
    return s[len(s) // 2] if s else float("nan")
