"""``lpvcert simulate ... --disturbance-model``: offset-free tracking (Section 3.3) from the command line.

    lpvcert simulate MODEL.toml --x0 ... --reference r1 r2          (a model with [disturbance]: automatic,
                                                                    uncertified, no terminal constraint)
    lpvcert simulate CERT.json --disturbance-model MODEL.toml ...   (certified around the target: the model
                                                                    file is the certificate's plus [disturbance])
    lpvcert simulate CERT.json --disturbance-model ...              (the certificate's own model has [disturbance])
"""
from __future__ import annotations

import json
import math
import sys

from . import CLIError


def wants_offset_free(args):
    """Whether a ``simulate`` run is offset-free.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed ``simulate`` arguments.

    Returns
    -------
    bool
        True with ``--disturbance-model``, or for a model file with a ``[disturbance]`` table.
    """
    if getattr(args, "disturbance_model", None):
        return True
    if str(args.source).endswith(".toml"):
        from ..model import load_model
        m = load_model(args.source)
        return getattr(m, "disturbance", None) is not None
    return False


def run_offset_free(args):
    """Run ``lpvcert simulate`` for an offset-free controller (Section 3.3) and write its run.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed ``simulate`` arguments.

    Returns
    -------
    int
        The exit code (docs/cli.md).
    """
    from ..model import load_model
    from ..runtime.closedloop import write_csv, write_run
    from ..runtime.controller import CertificateRefused, ControllerError, load_verified
    from ..runtime.offset_free import OffsetFreeController, simulate_offset_free

    src = args.source
    dm = args.disturbance_model
    verified = None
    if str(src).endswith(".toml"):
        if isinstance(dm, str):
            raise CLIError("--disturbance-model MODEL.toml is for a certificate; the model file is the source here")
        model = load_model(src)
    else:
        try:
            verified = load_verified(src, grid=args.grid, prove=not args.sampled)
        except CertificateRefused as exc:
            print(f"lpvcert simulate: refused: {exc}", file=sys.stderr)
            return 1
        model = load_model(dm) if isinstance(dm, str) else verified.model
    if getattr(model, "disturbance", None) is None:
        raise CLIError(f"{model.source}: disturbance: the model has no [disturbance] table (docs/model-file.md)")
    horizon = args.horizon or int(model.synthesis_defaults.get("horizon", 20))
    from .options import qp_size_message
    msg = qp_size_message(horizon, model.m)
    if msg:
        raise CLIError(msg)
    try:
        ctrl = OffsetFreeController(model, horizon, certificate=verified, iterations=args.iterations, tol=args.tol,
                                    terminal_constraint=not args.no_terminal_constraint, backend=args.kernel)
    except ControllerError as exc:
        raise CLIError(str(exc)) from None
    if args.x0 is None or len(args.x0) != model.n or not all(math.isfinite(v) for v in args.x0):
        raise CLIError(f"--x0 is required: {model.n} finite numbers ({', '.join(model.states)})")
    p = model.C_expr.shape[0]
    try:
        r = [float(v) for v in (args.reference or ["0"] * p)]
    except ValueError:
        raise CLIError("--reference: offset-free runs take a constant set point, one number per output") from None
    if len(r) != p or not all(math.isfinite(v) for v in r):
        raise CLIError(f"--reference needs {p} finite numbers ({', '.join(model.outputs)})")
    steps = args.steps if args.steps is not None else 100
    run = simulate_offset_free(ctrl, args.x0, steps, r,
                               plant={"nonlinear": "nonlinear", "model": "qlpv", None: None}[args.plant])
    if args.out:
        write_run(args.out, run)
    if args.csv:
        write_csv(args.csv, run)
    of, s = run["offset_free"], run["summary"]
    y = run["y"][-1] if run["y"] else []
    out = {"status": ctrl.status, "summary": s, "x_final": run["x"][-1], "d_hat": of["d_hat"][-1] if of["d_hat"] else None,
           "target_violations": sum(1 for v in of["target_ok"] if v is False),
           "offset_violations": sum(1 for v in of["offset_ok"] if v is False), "run": args.out}
    if args.json:
        print(json.dumps(out, default=float))
    else:
        print(ctrl.status["message"])
        print(f"{s['steps']} steps, N = {ctrl.N}, {ctrl.L} iteration(s), disturbances {', '.join(model.disturbance.names)}: "
              f"final state " + " ".join(f"{v:.4g}" for v in run["x"][-1]))
        print("set point " + " ".join(f"{v:.4g}" for v in r) + ", measured " + " ".join(f"{v:.4g}" for v in y)
              + ", d_hat " + " ".join(f"{v:.4g}" for v in (out["d_hat"] or [])))
        print(f"monitors: fallbacks {s['fallbacks']}, target not certified {out['target_violations']}, "
              f"offset term not covered {out['offset_violations']}, inputs within bounds {s['inputs_within_bounds']}")
        if args.out:
            print(f"run file: {args.out}")
    bad = s["fallbacks"] or out["target_violations"] or out["offset_violations"] or not s["inputs_within_bounds"]
    if args.strict and bad:
        print("lpvcert simulate: refused: --strict: the run is not green", file=sys.stderr)
        return 1
    return 0
