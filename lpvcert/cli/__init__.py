"""lpvcert command line: synthesize | verify | simulate | report.

Each subcommand lives in its own module ``lpvcert.cli.<name>`` with ``add_parser(sub)`` and
``run(args) -> exit code``.  Bad input is one plain line on stderr and exit 2, never a traceback.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

COMMANDS = ["synthesize", "verify", "simulate", "report"]


class CLIError(Exception):
    """Bad input: printed as one line, exit code 2."""


def build_parser():
    parser = argparse.ArgumentParser(prog="lpvcert", description="Certify quasi-LPV MPC offline; run only what is certified.")
    from .. import __version__
    parser.add_argument("--version", action="version", version=f"lpvcert {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"lpvcert.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"lpvcert.cli.{name}":
                raise
            continue
        p = mod.add_parser(sub)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    from ..certificate import CertificateError
    from ..model import ModelError
    try:
        return int(args._run(args) or 0)
    except (CLIError, ModelError, CertificateError) as exc:
        print(f"lpvcert {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # output piped into e.g. `head`: stop quietly
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    except KeyboardInterrupt:
        print(f"lpvcert {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
