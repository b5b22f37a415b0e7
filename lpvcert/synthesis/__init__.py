"""Synthesis of certified ingredients: one module per result of the thesis.

Each result is a function ``synthesize(model, **options) -> SynthesisOutcome``; the registry
lpvcert.methods names them.  A synthesis returns plain numpy/JSON data and never decides
whether the result is certified: that is lpvcert.verify's job.  It never imports lpvcert.verify.
"""
from __future__ import annotations

from dataclasses import dataclass, field


class SynthesisError(RuntimeError):
    """The LMI problem could not be solved; ``diagnosis`` says which constraints bind where."""

    def __init__(self, message, diagnosis=None):
        super().__init__(message)
        self.diagnosis = diagnosis


@dataclass
class SynthesisOutcome:
    method: str | None      # filled in by the registry (lpvcert.methods)
    settings: dict            # everything needed to reproduce the solve (JSON data)
    result: dict              # the certificate's `result` (JSON data)
    solver: dict              # name, version, status, time_s, iterations ...
    summary: dict = field(default_factory=dict)   # numbers for the printed summary
    log: list = field(default_factory=list)       # progress lines (e.g. refinement passes)
