"""Synthesis of certified ingredients: one module per result of the thesis.

Each result is a function ``synthesize(model, **options) -> SynthesisOutcome``; the registry
lpvcert.methods names them.  A synthesis returns plain numpy/JSON data and never decides
whether the result is certified: that is lpvcert.verify's job.  It never imports lpvcert.verify.
"""
from __future__ import annotations

from dataclasses import dataclass, field


class SynthesisError(RuntimeError):
    """The LMI problem could not be solved, or the model does not meet the result's assumptions.

    Parameters
    ----------
    message : str
        What failed (the LMI problem and its solver status, or the failed assumption).
    diagnosis : dict, optional
        Which constraint families bind where (e.g. from a slack-relaxed re-solve); kept as
        ``self.diagnosis``.
    """

    def __init__(self, message, diagnosis=None):
        super().__init__(message)
        self.diagnosis = diagnosis


@dataclass
class SynthesisOutcome:
    """What a synthesis returns: plain numpy/JSON data for a certificate, not yet verified.

    Parameters
    ----------
    method : str or None
        The method's name; filled in by the registry (lpvcert.methods).
    settings : dict
        Everything needed to reproduce the solve (JSON data).
    result : dict
        The certificate's ``result`` (JSON data, e.g. Y(rho), X(rho), alpha).
    solver : dict
        Solver name, version, status, time_s, iterations ...
    summary : dict, optional
        Numbers for the printed summary.
    log : list of str, optional
        Progress lines and warnings (e.g. refinement passes).
    """
    method: str | None      # filled in by the registry (lpvcert.methods)
    settings: dict            # everything needed to reproduce the solve (JSON data)
    result: dict              # the certificate's `result` (JSON data)
    solver: dict              # name, version, status, time_s, iterations ...
    summary: dict = field(default_factory=dict)   # numbers for the printed summary
    log: list = field(default_factory=list)       # progress lines (e.g. refinement passes)
