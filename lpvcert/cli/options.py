"""Argument types and shared options of the subcommands: every number is checked where it is
parsed (finite, in range, under the resource caps), so that a bad argument is one line, exit 2."""
from __future__ import annotations

import argparse
import math
import re

MAX_GRID_ARG = 401          # points per axis on the command line (the total is capped by lpvcert.params)
MAX_HORIZON_ARG = 2000
MAX_QP_VARIABLES = 1000        # N m of the online QP of simulate (its Cholesky is O((N m)^3) per active-set change)
MAX_STEPS_ARG = 1_000_000
MAX_ITERATIONS_ARG = 1000
MAX_CELLS_ARG = 5_000_000
MAX_PROOF_TIME_ARG = 86_400.0
MAX_SYNTHESIS_POINTS = 20_000   # synthesis grid points in total (a certificate stores at most this many)

# argparse reads "-1e-3" as an option; numbers with exponents are numbers
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def integer(lo, hi, what="a whole number"):
    """An argparse type: a whole number in [lo, hi], refused in one line otherwise.

    Parameters
    ----------
    lo, hi : int
        The accepted range.
    what : str
        What the number is, for the message.

    Returns
    -------
    callable
        ``parse(text) -> int`` raising ``argparse.ArgumentTypeError``.
    """
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text[:40]!r} is not {what}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v} is outside [{lo}, {hi}]")
        return v
    return parse


def number(lo=-math.inf, hi=math.inf, positive=False):
    """An argparse type: a finite number in [lo, hi] (and > 0 with ``positive``).

    Parameters
    ----------
    lo, hi : float
        The accepted range.
    positive : bool
        Refuse 0 and negative numbers.

    Returns
    -------
    callable
        ``parse(text) -> float`` raising ``argparse.ArgumentTypeError``.
    """
    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text[:40]!r} is not a number") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text[:40]} is not a finite number")
        if positive and v <= 0:
            raise argparse.ArgumentTypeError(f"{v:g} must be positive")
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{v:g} is outside [{lo:g}, {hi:g}]")
        return v
    return parse


grid_arg = integer(2, MAX_GRID_ARG, "a number of points per axis")
horizon_arg = integer(1, MAX_HORIZON_ARG, "a horizon")
steps_arg = integer(0, MAX_STEPS_ARG, "a number of steps")
iterations_arg = integer(1, MAX_ITERATIONS_ARG, "a number of iterations")
finite_arg = number()
positive_arg = number(positive=True)

# types of the synthesis options of lpvcert.methods.OPTIONS on the command line
OPTION_TYPES = {"grid": grid_arg, "horizon": horizon_arg, "min_horizon": horizon_arg, "pmax": positive_arg,
                "margin": number(0.0, 1.0)}


def qp_size_message(N, m, what="the horizon"):
    """Why an online QP of N m decision variables is refused (None when it is within the limit).

    A step costs O((N m)^3) per active-set change, so ``simulate`` bounds N m by
    MAX_QP_VARIABLES (at 1000 a step takes well under a second).

    Parameters
    ----------
    N : int or None
        The horizon (None: nothing to check).
    m : int
        Inputs per step.
    what : str
        What N is, for the message.

    Returns
    -------
    str or None
        The one-line message, or None.
    """
    if N is None or int(N) * int(m) <= MAX_QP_VARIABLES:
        return None
    return (f"{what} {int(N)} with {int(m)} input(s) gives an online QP of {int(N) * int(m)} variables; "
            f"the limit is {MAX_QP_VARIABLES} (MAX_QP_VARIABLES): use a shorter horizon")


def add_proof_options(p):
    """Add the proof budget options ``--max-cells`` and ``--proof-time``.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The sub-command parser.
    """
    p.add_argument("--max-cells", type=integer(1, MAX_CELLS_ARG), default=None,
                   help="proof: cell budget (default 200000)")
    p.add_argument("--proof-time", type=number(1.0, MAX_PROOF_TIME_ARG), default=None,
                   help="proof: time budget in seconds (default 300)")


def proof_budget(args):
    """The prover options given on the command line.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of a command with :func:`add_proof_options`.

    Returns
    -------
    dict or None
        ``max_cells`` and ``time_budget_s`` when given, else None (the prover's defaults).
    """
    b = {}
    if getattr(args, "max_cells", None) is not None:
        b["max_cells"] = args.max_cells
    if getattr(args, "proof_time", None) is not None:
        b["time_budget_s"] = args.proof_time
    return b or None


def add_method_options(p):
    """Add every synthesis option of the registry once.

    Which method takes which option is checked later (lpvcert.methods: ``Method.options``).

    Parameters
    ----------
    p : argparse.ArgumentParser
        The sub-command parser.
    """
    from ..methods import OPTIONS
    for o in OPTIONS.values():
        kw = dict(o.kwargs)
        if o.name in OPTION_TYPES:
            kw["type"] = OPTION_TYPES[o.name]
        kw.setdefault("default", None)
        p.add_argument(o.flag, dest=f"opt_{o.name}", help=o.help, **kw)


def method_options(args, method, defaults):
    """The synthesis options for ``method``.

    From the model file's ``[synthesis]`` defaults and the command line; a command-line
    option the method does not take is an error naming both.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of a command with :func:`add_method_options`.
    method : Method
        The method of the run.
    defaults : dict
        The model file's ``[synthesis]`` table.

    Returns
    -------
    dict
        Keyword options of ``method.synthesis``.

    Raises
    ------
    ValueError
        An option the method does not take, or a malformed ``--objective``.
    """
    from ..methods import OPTIONS
    opts = {k: v for k, v in defaults.items() if k in method.options}
    for o in OPTIONS.values():
        v = getattr(args, f"opt_{o.name}", None)
        if v is None:
            continue
        if o.name not in method.options:
            raise ValueError(f"{o.flag}: not an option of {method.name} "
                             f"(its options: {', '.join(OPTIONS[n].flag for n in method.options) or 'none'})")
        opts[o.name] = v
    if "horizon" in opts and getattr(args, "opt_horizon", None) is not None:
        opts.pop("min_horizon", None)
    if "min_horizon" in opts and getattr(args, "opt_min_horizon", None) is not None:
        opts.pop("horizon", None)
    if isinstance(opts.get("basis"), str) and opts["basis"] not in ("constant", "affine"):
        opts["basis"] = [s.strip() for s in opts["basis"].split(",") if s.strip()]
    obj = opts.get("objective")
    if isinstance(obj, str) and obj != "pmax":
        try:
            vals = [float(v) for v in obj.split(",")]
            if len(vals) != 2 or not all(math.isfinite(v) and v > 0 for v in vals):
                raise ValueError
        except ValueError:
            raise ValueError(f"--objective: {obj[:40]!r} must be two positive numbers A1,A2 or 'pmax'") from None
    elif obj is not None and not isinstance(obj, str) and not (
            isinstance(obj, (list, tuple)) and len(obj) == 2 and all(isinstance(v, (int, float)) for v in obj)):
        raise ValueError("[synthesis] objective: must be 'pmax' or two positive numbers [a1, a2]")
    return opts
