"""Solver-independent verification of certificates (numpy and scipy only; never imports cvxpy
or lpvcert.synthesis).

``verify_certificate(cert, model, grid=None, **options) -> report`` re-evaluates every
certified condition on a grid denser than the synthesis grid and returns the verification
report stored in the certificate:

    {"status": "verified" | "failed", "method": ..., "points": N, "min_margin": m,
     "conditions": {name: {"min_margin": .., "where": {...}, "ok": bool, ...}}, "failed": [names]}
"""
from __future__ import annotations

import importlib

# certificate method -> "module:function(cert, model, grid=None, **options) -> report"
VERIFIERS = {
    "corollary-3.1": "lpvcert.verify.terminal_ss:verify",
    "theorem-3.2": "lpvcert.verify.terminal_ss:verify",
    "theorem-5.1": "lpvcert.verify.io_terminal:verify",
    "theorem-5.1-tracking": "lpvcert.verify.io_terminal:verify",
    "theorem-7.1": "lpvcert.verify.dissipation:verify",
}


def verify_certificate(cert, model, grid=None, **options):
    method = cert.get("method")
    if method not in VERIFIERS:
        raise ValueError(f"no verifier for method {method!r}")
    mod, fn = VERIFIERS[method].split(":")
    return getattr(importlib.import_module(mod), fn)(cert, model, grid=grid, **options)
