"""lpvcert command line: synthesize | verify | simulate | report.

Each subcommand lives in its own module ``lpvcert.cli.<name>`` with ``add_parser(sub)`` and
``run(args) -> exit code``.  One exit-code contract for every command (docs/cli.md):

    0  done: certified / proven (verify --sampled: holds on the grid) / run completed
    1  not verified, not proven, refused, infeasible (or a run that is not green under --strict)
    2  bad input: one line naming the file, the field and the problem
    3  internal error (a bug in lpvcert: one line; the traceback with --debug)
    130 interrupted

Nothing but that one line reaches stderr on a failure, unless ``--debug`` is given.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

COMMANDS = ["check", "synthesize", "verify", "simulate", "report", "campaign"]
EXIT_OK, EXIT_NOT_VERIFIED, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
MAX_MESSAGE = 400              # characters of an error line


class CLIError(Exception):
    """Bad input: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and numbers like -1e-3 read as numbers, not options."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        from .options import NEGATIVE_NUMBER
        self._negative_number_matcher = NEGATIVE_NUMBER

    def error(self, message):
        raise CLIError(f"{message} (see {self.prog} --help)")


def build_parser():
    """The argument parser of the ``lpvcert`` command with every sub-command.

    Returns
    -------
    argparse.ArgumentParser
        A parser whose errors raise :class:`CLIError` (one line) instead of exiting; each
        sub-command sets ``_run`` to the function that runs it.
    """
    from .. import __version__
    parser = _Parser(prog="lpvcert", description="Certify quasi-LPV MPC offline; run only what is certified.")
    parser.add_argument("--version", action="version", version=f"lpvcert {__version__}")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMANDS:
        mod = importlib.import_module(f"lpvcert.cli.{name}")
        p = mod.add_parser(sub)
        p.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
        p.set_defaults(_run=mod.run)
    return parser


def _line(text):
    text = " ".join(str(text).split())
    return text if len(text) <= MAX_MESSAGE else text[:MAX_MESSAGE - 3] + "..."


def main(argv=None):
    """Run one ``lpvcert`` command line and return its exit code (never raises).

    Parameters
    ----------
    argv : list of str, optional
        The arguments after the program name (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        0 done, 1 refused (not certified), 2 bad input, 3 internal error, 130 interrupted
        (docs/cli.md); every failure is one line on stderr (``--debug`` adds the traceback).

    Examples
    --------
    >>> from lpvcert.cli import main
    >>> main(["--version"])  # doctest: +ELLIPSIS
    lpvcert ...
    0
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    name = next((a for a in argv if a in COMMANDS), None)
    prog = f"lpvcert {name}" if name else "lpvcert"
    if not debug:
        # hostile states overflow inside numpy on purpose-built paths that check finiteness
        # themselves (a step then falls back, flagged); the user sees that one line, not numpy's
        import warnings

        import numpy as np
        np.seterr(all="ignore")
        warnings.simplefilter("ignore", RuntimeWarning)
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "_run", None):
            parser.print_help()
            return EXIT_BAD_INPUT
        return int(args._run(args) or 0)
    except SystemExit as exc:                      # --help, --version
        return int(exc.code or 0) if isinstance(exc.code, int) else 0
    except BrokenPipeError:
        try:                                        # output piped into e.g. `head`: stop quietly
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return EXIT_OK
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BaseException as exc:                   # noqa: BLE001 - every failure is one line
        code, text = classify(exc)
        if debug:
            import traceback
            traceback.print_exc()
        print(f"{prog}: {'error' if code == EXIT_BAD_INPUT else 'internal error' if code == EXIT_INTERNAL else 'refused'}: "
              f"{_line(text)}" + (" (run with --debug for the traceback)" if code == EXIT_INTERNAL and not debug else ""),
              file=sys.stderr)
        return code


def classify(exc):
    """The exit code and one-line message of an exception.

    Expected failures are input errors (2) or refusals (1); anything else is an internal
    error (3).

    Parameters
    ----------
    exc : BaseException
        The exception a command raised.

    Returns
    -------
    tuple of (int, str)
        The exit code and the message shown to the user.
    """
    from ..certificate import CertificateError
    from ..model import ModelError
    from ..runtime.controller import CertificateRefused, ControllerError
    if isinstance(exc, CertificateRefused):
        return EXIT_NOT_VERIFIED, str(exc)
    if isinstance(exc, (CLIError, ModelError, CertificateError, ControllerError)):
        return EXIT_BAD_INPUT, str(exc)
    try:
        from ..report import RunError
        if isinstance(exc, RunError):
            return EXIT_BAD_INPUT, str(exc)
    except ImportError:
        pass
    if isinstance(exc, MemoryError):
        return EXIT_BAD_INPUT, "out of memory: the input asks for more than this machine has (see the resource limits in docs/)"
    if isinstance(exc, RecursionError):
        return EXIT_BAD_INPUT, "the input is nested too deeply"
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return EXIT_BAD_INPUT, f"{where}{exc.strerror or exc}"
    return EXIT_INTERNAL, f"{type(exc).__name__}: {exc}"


if __name__ == "__main__":
    sys.exit(main())
