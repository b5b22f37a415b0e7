"""The online qLMPC runtime: load a certificate, re-verify it, and run only what is certified.

numpy, scipy and a QP solver only (DAQP for the condensed QP with box constraints, Clarabel's
native API for the exact terminal ellipsoid); never cvxpy or lpvcert.synthesis.  Importing
this package is cheap: the controller, the model layer and the solvers load on first use.
Optional compiled engine (numba, ``backend="numba"``): a whole step in one compiled call with
its own warm-started box-QP solver (lpvcert.runtime._numba); the pure-numpy engine passes the
same tests.

    from lpvcert.runtime import controller_for, load_verified, simulate
    verified = load_verified("certificates/adip.corollary-3.1.affine.json")   # verified now (proof)
    ctrl = controller_for(verified, horizon=40, iterations=2)                # its method's controller
    run = simulate(ctrl, x0, steps=300)

Controllers are built only from a :class:`lpvcert.verify.VerifiedCertificate` (or explicitly
uncertified, and they say so in every output).
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "Controller": "controller", "StepResult": "controller", "ControllerError": "controller",
    "CertificateRefused": "controller", "controller_for": "controller", "load_verified": "controller",
    "select_backend": "controller", "BackendUnavailable": "controller",
    "Terminal": "terminal", "StateConstraint": "constraints",
    "simulate": "closedloop", "write_run": "closedloop", "closed_loop_cost": "closedloop",
    "write_csv": "closedloop", "horizon_scan": "closedloop", "run_csv_text": "closedloop", "steady_state": "target",
    "lqr_terminal": "target",
    "IOController": "io", "simulate_io": "io", "Reference": "io", "parse_reference": "io",
    "horizon_scan_io": "io",
    "DissipativeController": "dissipative", "simulate_theorem_7_1": "dissipative", "Theorem71Refused": "dissipative",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
