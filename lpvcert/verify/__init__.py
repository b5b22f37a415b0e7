"""Solver-independent verification of certificates (numpy, scipy, sympy; never imports cvxpy or
lpvcert.synthesis), and the only place a verdict is made.

:func:`check` runs a certificate's checks *now* -- the dense-grid re-evaluation and, unless
asked not to, the proof over the whole parameter box -- and returns a :class:`Verdict`.  Only
when every check passes does the verdict carry a :class:`VerifiedCertificate`, whose
``status`` is

    "proven"   every condition proven on the whole box (and rate set): cells, interval bounds,
               rounding-safe eigenvalues (lpvcert.verify.proof and friends);
    "sampled"  every condition holds on the verification grid, but it was not proven there
               (not asked, not covered, or the budget was spent).

The status and the margins come from today's computation; the ``verification`` block stored in
a certificate file is a record only and is never read here.  Nothing a user passes (a dict, a
JSON field, a keyword) makes a VerifiedCertificate: it has no public constructor.

Which checks a certificate needs is the business of its method (lpvcert.methods): the registry
passes the grid checker and the prover (callables) with their options.
"""
from __future__ import annotations

import time

PROVEN, SAMPLED, FAILED = "proven", "sampled", "failed"
CERTIFIED = (PROVEN, SAMPLED)      # the statuses of a VerifiedCertificate


class VerifiedCertificate:
    """A certificate together with the verdict computed now.

    A :class:`lpvcert.certificate.Certificate` together with today's verdict: ``status``
    ("proven" | "sampled"), ``report`` (margins, where they bind, the proof), ``checked``
    (UTC time of the check).  Made only by :func:`check`; immutable.

    Parameters
    ----------
    *_, **__
        Refused: a VerifiedCertificate is made only by :func:`check`.
    """

    __slots__ = ("certificate", "status", "report", "checked", "checks")

    def __init__(self, *_, **__):
        raise TypeError("a VerifiedCertificate is made only by lpvcert.verify.check (verify the certificate)")

    def __setattr__(self, name, value):
        raise AttributeError("a VerifiedCertificate is immutable")

    def __delattr__(self, name):
        raise AttributeError("a VerifiedCertificate is immutable")

    @property
    def proven(self):
        """Whether the verdict was proven (not only sampled on the grid)."""
        return self.status == PROVEN

    @property
    def method(self):
        """The certificate's method name."""
        return self.certificate.method

    @property
    def model(self):
        """The model the certificate embeds (hash checked)."""
        return self.certificate.model

    @property
    def sha256(self):
        """The SHA-256 of the certificate file that was verified."""
        return self.certificate.sha256

    def __repr__(self):
        return f"VerifiedCertificate({self.status}: {self.certificate!r})"


class Verdict:
    """The outcome of :func:`check`.

    The outcome of :func:`check`: ``status`` (proven | sampled | failed), ``report``,
    ``failed`` (names of the failed checks), ``certificate`` and ``verified`` (the
    :class:`VerifiedCertificate`, or None when it failed).

    Parameters
    ----------
    status : str
        ``PROVEN``, ``SAMPLED`` or ``FAILED``.
    report : dict
        The verification report (grid margins, where they bind, the proof).
    failed : list of str
        The names of the failed checks.
    certificate : lpvcert.certificate.Certificate
        The certificate that was checked.
    verified : VerifiedCertificate or None
        None when the status is ``FAILED``.
    """

    __slots__ = ("status", "report", "failed", "certificate", "verified")

    def __init__(self, status, report, failed, certificate, verified):
        self.status, self.report, self.failed = status, report, failed
        self.certificate, self.verified = certificate, verified

    @property
    def ok(self):
        """Whether the certificate holds (proven or sampled): a VerifiedCertificate was made."""
        return self.verified is not None

    def __repr__(self):
        return f"Verdict({self.status}, failed={self.failed})"


def _grid_failures(report):
    """Failed checks of a grid report, computed from its conditions (not from its status)."""
    failed = [k for k, c in (report.get("conditions") or {}).items()
              if isinstance(c, dict) and c.get("ok") is False]
    failed += [k for k in report.get("failed") or [] if k not in failed]
    if report.get("status") != "verified" and not failed:
        failed.append("verification")
    return failed


def _mint(cert, status, report):
    v = object.__new__(VerifiedCertificate)
    put = object.__setattr__
    put(v, "certificate", cert)
    put(v, "status", status)
    put(v, "report", report)
    put(v, "checked", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    put(v, "checks", tuple(report.get("checks") or ()))
    return v


def check(cert, grid_check, grid_options=None, prover=None, prover_options=None, grid=None,
          prove=True, proof_budget=None, progress=None):
    """Verify ``cert`` (a :class:`lpvcert.certificate.Certificate`) now.

    ``grid_check(cert_dict, model, grid=None, **grid_options) -> report`` re-evaluates every
    condition on a dense grid; ``prover(cert_dict, model, progress=..., **prover_options,
    **proof_budget) -> proof report`` (or None when the method has no proof) proves them on the
    whole box.  ``prove=False`` runs the grid check only (the status can then be "sampled" at
    best).  Returns a :class:`Verdict`.

    Parameters
    ----------
    cert : lpvcert.certificate.Certificate
        The certificate, read and validated.
    grid_check : callable
        The method's grid checker (from the registry).
    grid_options : dict, optional
        Options of ``grid_check``.
    prover : callable, optional
        The method's prover; None when the method has no proof.
    prover_options : dict, optional
        Options of ``prover``.
    grid : int, optional
        Verification points per parameter axis (default: 3x denser than the synthesis grid).
    prove : bool, optional
        Prove the conditions over the box (default) or run the grid check only.
    proof_budget : dict, optional
        ``max_cells`` and ``time_budget_s`` of the proof.
    progress : callable, optional
        Called with progress lines.

    Returns
    -------
    Verdict
        Computed now; ``verified`` is a :class:`VerifiedCertificate` unless the status is "failed".

    Examples
    --------
    The grid check of a Corollary 3.1 certificate (the registry's Method.verify supplies the
    checker, the prover and their options):

    >>> from lpvcert.certificate import Certificate
    >>> from lpvcert.verify import check
    >>> from lpvcert.verify.terminal_ss import verify as grid_check
    >>> cert = Certificate.read("certificates/example_3_2.corollary-3.1.json")
    >>> check(cert, grid_check, prove=False).status
    'sampled'
    """
    from ..certificate import Certificate
    if not isinstance(cert, Certificate):
        raise TypeError("lpvcert.verify.check takes a Certificate (lpvcert.certificate.Certificate.read)")
    model = cert.model
    report = dict(grid_check(cert.to_dict(), model, grid=grid, **(grid_options or {})))
    failed = _grid_failures(report)
    if not cert.hash_ok:
        failed.insert(0, "model.sha256")
        report["hash_check"] = ("the embedded model does not match its recorded sha256 "
                                f"{cert.model_sha256[:12]}...: it was changed after certification")
    proof = None
    if prove and prover is not None and not failed:
        proof = prover(cert.to_dict(), model, progress=progress, **(prover_options or {}), **(proof_budget or {}))
        report["proof"] = proof
        failed += [f"proof: {k} violated" for k, c in (proof.get("conditions") or {}).items()
                   if isinstance(c, dict) and c.get("status") == "violated"]
    elif prove and prover is None:
        report["proof"] = {"status": SAMPLED, "supported": False,
                           "notes": ["no proof over the box exists for this method"]}
    if failed:
        status = FAILED
    elif proof is not None and proof.get("status") == PROVEN and not proof.get("failed"):
        status = PROVEN
    else:
        status = SAMPLED
    report["status"] = status
    report["failed"] = failed
    verified = None if failed else _mint(cert, status, report)
    return Verdict(status, report, failed, cert, verified)
