"""Synthesis of certified ingredients: one module per result of the thesis.

Each method is a function ``synthesize(model, **options) -> SynthesisOutcome`` registered in
``METHODS`` under its certificate name.  Every method builds a cvxpy problem, solves it with
Clarabel (SCS as fallback) and returns plain numpy/JSON data; it never decides whether the
result is certified: that is ``lpvcert.verify``'s job.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field

# method name -> "module:function"; modules are imported lazily (cvxpy is heavy)
METHODS = {
    "corollary-3.1": "lpvcert.synthesis.corollary_3_1:synthesize",
    "theorem-3.2": "lpvcert.synthesis.theorem_3_2:synthesize",
    "theorem-5.1": "lpvcert.synthesis.theorem_5_1:synthesize",
    "theorem-5.1-tracking": "lpvcert.synthesis.theorem_5_1:synthesize_tracking",
    "theorem-7.1": "lpvcert.synthesis.theorem_7_1:synthesize",
}


class SynthesisError(RuntimeError):
    """The LMI problem could not be solved; ``diagnosis`` says which constraints bind where."""

    def __init__(self, message, diagnosis=None):
        super().__init__(message)
        self.diagnosis = diagnosis


@dataclass
class SynthesisOutcome:
    method: str
    settings: dict            # everything needed to reproduce the solve (JSON data)
    result: dict              # the certificate's `result` (JSON data)
    solver: dict              # name, version, status, time_s, iterations ...
    summary: dict = field(default_factory=dict)   # numbers for the printed summary
    log: list = field(default_factory=list)       # progress lines (e.g. refinement passes)


def register(name, target):
    """Register a synthesis method: ``target`` is "module:function"."""
    METHODS[name] = target


def get(name):
    if name not in METHODS:
        raise KeyError(f"unknown method '{name}' (known: {', '.join(sorted(METHODS))})")
    mod, fn = METHODS[name].split(":")
    return getattr(importlib.import_module(mod), fn)


def synthesize(model, method, **options) -> SynthesisOutcome:
    return get(method)(model, **options)
