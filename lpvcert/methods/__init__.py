"""One :class:`Method` per result of the thesis, registered in one place.

A method bundles everything that differs between the results: its synthesis, its grid
verifier, its proof over the box, the controller it makes, what the certificate claims (for
reports and summaries), which synthesis options it takes (command line and Python), and what a
controller derived from its certificate may change without losing the guarantee.  Nowhere else
in lpvcert is a method name compared with a string: code asks the registry (``get(name)``) and
uses the object.  The parts are named "module:function" and imported on first use, so that the
runtime never imports cvxpy or synthesis code, and the layers of docs/internals.md hold
(this package sits above synthesis and verify, below runtime, report, pipeline and cli).

    from lpvcert import methods
    M = methods.get("corollary-3.1")
    outcome = M.synthesize(model, grid=9, basis="affine")
    verdict = M.verify(Certificate.read(path))        # today's verdict (proof by default)
    ctrl = M.controller(verdict.verified, horizon=20)
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field

from ..certificate import Certificate, CertificateError
from ..verify import check


class UnknownMethod(CertificateError):
    """A method name that is not registered."""


# ------------------------------------------------------------------------------ options
@dataclass(frozen=True)
class Option:
    """A synthesis option: its Python keyword, command-line flag and argparse settings.

    Parameters
    ----------
    name : str
        The Python keyword of the synthesis function.
    flag : str
        The command-line flag (``--grid``).
    kwargs : dict, optional
        The argparse settings of the flag (type, choices, metavar).
    help : str, optional
        The flag's help line.
    """

    name: str                       # keyword of the synthesis function
    flag: str                       # command-line flag
    kwargs: dict = field(default_factory=dict)
    help: str = ""


OPTIONS = {o.name: o for o in [
    Option("grid", "--grid", {"type": int}, "grid points per parameter axis (vertices included)"),
    Option("basis", "--basis", {}, "constant | affine | comma-separated expressions in the parameters"),
    Option("objective", "--objective", {}, "A1,A2 for the Remark 3.7 objective a1*alpha_tilde - a2*t; "
                                             "'pmax' (default) for min alpha_tilde with lambda_max(P) <= p_max"),
    Option("pmax", "--pmax", {"type": float}, "bound on lambda_max(P) for the 'pmax' objective"),
    Option("margin", "--margin", {"type": float}, "strictness margin of the LMIs (relative; see docs/cli.md)"),
    Option("refine", "--sequential-only", {"action": "store_false", "default": None},
           "theorem-3.2: no alternating refinement of F and Z"),
    Option("horizon", "--horizon", {"type": int}, "the horizon N to certify (theorem-7.1)"),
    Option("min_horizon", "--min-horizon", {"type": int, "metavar": "NMAX"},
           "scan N = 1..NMAX and certify the smallest feasible (theorem-7.1)"),
    Option("plant_parameter", "--plant-parameter", {"choices": ["shared", "independent"]},
           "theorem-7.1: the plant's rho_k is the first horizon parameter (shared, default) or lifted independently"),
    Option("factorization", "--factorization", {"choices": ["thesis", "trajectory"]},
           "theorem-7.1: factorization of the PDQC"),
    Option("solver", "--solver", {"choices": ["CLARABEL", "SCS", "BARRIER"]},
           "LMI solver (default: Clarabel; theorem-7.1: its own log-barrier method)"),
]}


def _resolve(target):
    """'module:function' -> the callable, or None when the module or attribute is not there."""
    if target is None:
        return None
    mod, fn = target.split(":")
    try:
        return getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError):
        return None


# ------------------------------------------------------------------------------ the method
@dataclass(frozen=True)
class Method:
    """A result of the thesis as lpvcert uses it (see the module docstring).

    Parameters
    ----------
    name : str
        The registered name (e.g. ``"corollary-3.1"``).
    title, summary, claim : str
        One line with the result's number; what is solved; what a verified certificate
        guarantees (a format string with ``{name}`` and ``{N}``).
    model_type : str
        ``"state-space"``, ``"input-output"`` or ``"velocity"``.
    synthesis, grid_check, controller_factory : str
        ``"module:function"`` of the synthesis, the grid verifier and the controller factory
        (imported on first use).
    prover : str or None
        ``"module:function"`` of the proof over the box; None when the method has none.
    report_kind : str
        Which report sections render the certificate.
    requires : tuple of str, optional
        The result fields a certificate of this method must have.
    options : tuple of str, optional
        The synthesis options it accepts (names in :data:`OPTIONS`).
    check_options : dict, optional
        Options passed to the grid verifier and the prover.
    refinable : bool, optional
        Whether more synthesis points can repair a failed condition.
    terminal_set : bool, optional
        Whether the guarantee rests on terminal ingredients.
    derivable : tuple of str, optional
        What a controller derived from a verified certificate may change and stay certified.

    Examples
    --------
    >>> from lpvcert import methods
    >>> M = methods.get("corollary-3.1")
    >>> M.model_type, M.terminal_set, "horizon" in M.derivable
    ('state-space', True, True)
    """

    name: str
    title: str                       # one line, with the result's number
    summary: str                     # the LMIs / what is solved
    claim: str                       # what a verified certificate guarantees ({name}, {N})
    model_type: str                  # "state-space" | "input-output"
    synthesis: str                   # "module:function(model, **options) -> SynthesisOutcome"
    grid_check: str                  # "module:function(cert, model, grid=None, **options) -> report"
    prover: str | None               # "module:function(cert, model, **options) -> proof report"
    controller_factory: str          # "module:function(verified, **options) -> controller"
    report_kind: str                 # which report sections render it (lpvcert.report.content)
    requires: tuple = ()             # result fields a certificate of this method must have
    options: tuple = ()              # accepted synthesis options (names in OPTIONS)
    check_options: dict = field(default_factory=dict)     # passed to grid_check and prover
    refinable: bool = False          # more synthesis points can repair a failed condition
    terminal_set: bool = True        # the guarantee rests on terminal ingredients
    # what a controller derived from a verified certificate may change and stay certified
    derivable: tuple = ("horizon", "iterations", "tol", "backend", "qp")

    # -------------------------------------------------------------- parts
    def synthesize(self, model, **options):
        """Solve the method's LMIs -> lpvcert.synthesis.SynthesisOutcome (never a verdict).

        Parameters
        ----------
        model : StateSpaceModel or IOModel or VelocityModel
            A model of the method's type.
        **options
            Synthesis options (those in ``Method.options``: ``grid``, ``basis``, ...).

        Returns
        -------
        lpvcert.synthesis.SynthesisOutcome
            The settings, result, solver record and summary of the solve.

        Raises
        ------
        ValueError
            When the model is of another type than the method's.
        lpvcert.synthesis.SynthesisError
            When the LMIs are infeasible.
        """
        fn = _resolve(self.synthesis)
        if fn is None:
            raise ImportError(f"{self.name}: synthesis {self.synthesis} is not available")
        if model.type != self.model_type:
            raise ValueError(f"{self.name} is for {self.model_type} models; {model.name} is {model.type}")
        outcome = fn(model, **options)
        outcome.method = self.name
        return outcome

    def check_fields(self, cert):
        """A certificate of this method has the method's result fields (else it is not one).

        Parameters
        ----------
        cert : lpvcert.certificate.Certificate
            The certificate.

        Raises
        ------
        lpvcert.certificate.CertificateError
            When a result field the method requires is missing.
        """
        res = cert.result
        missing = [k for k in self.requires if k not in res]
        if missing:
            raise CertificateError(f"{cert.path or '<certificate>'}: result: a {self.name} certificate needs "
                                   f"{', '.join(missing)} (is the method field right?)")

    @property
    def provable(self):
        """Whether the method has a prover (a proof over the whole box) that imports here."""
        return _resolve(self.prover) is not None

    def verify(self, cert, grid=None, prove=True, proof_budget=None, progress=None):
        """Today's verdict on a certificate of this method.

        Today's verdict on ``cert`` (lpvcert.verify.check): the grid check and, unless
        ``prove`` is False, the proof over the box.

        Parameters
        ----------
        cert : lpvcert.certificate.Certificate
            A certificate of this method.
        grid : int, optional
            Verification points per parameter axis (default: 3x denser than the synthesis grid).
        prove : bool, optional
            Prove over the box (default) or run the grid check only.
        proof_budget : dict, optional
            ``max_cells`` and ``time_budget_s`` of the proof.
        progress : callable, optional
            Called with progress lines.

        Returns
        -------
        lpvcert.verify.Verdict
            Computed now.

        Raises
        ------
        TypeError
            When ``cert`` is not a Certificate.
        ValueError
            When the certificate is of another method.

        Examples
        --------
        >>> from lpvcert import methods
        >>> cert = methods.read("certificates/example_3_2.corollary-3.1.json")
        >>> methods.of(cert).verify(cert, prove=False).status
        'sampled'
        """
        if not isinstance(cert, Certificate):
            raise TypeError("Method.verify takes a Certificate")
        if cert.method != self.name:
            raise ValueError(f"a {cert.method} certificate is not checked as {self.name}")
        self.check_fields(cert)
        grid_fn = _resolve(self.grid_check)
        if grid_fn is None:
            raise ImportError(f"{self.name}: verifier {self.grid_check} is not available")
        return check(cert, grid_fn, self.check_options, _resolve(self.prover), self.check_options,
                     grid=grid, prove=prove, proof_budget=proof_budget, progress=progress)

    def controller(self, verified, **options):
        """The online controller of a :class:`lpvcert.verify.VerifiedCertificate`.

        Parameters
        ----------
        verified : lpvcert.verify.VerifiedCertificate
            A certificate of this method, verified now.
        **options
            Controller options (``horizon``, ``iterations``, ...; what ``derivable`` allows keeps the
            controller certified).

        Returns
        -------
        object
            The method's controller (lpvcert.runtime.Controller, IOController, ...).
        """
        fn = _resolve(self.controller_factory)
        if fn is None:
            raise ImportError(f"{self.name}: controller {self.controller_factory} is not available")
        return fn(verified, **options)

    def claim_text(self, model_name, horizon=None):
        """The method's claim for a model (and horizon N, "?" when not given), for summaries and reports.

        Parameters
        ----------
        model_name : str
            The model's name.
        horizon : int, optional
            The horizon N, when the claim names one.

        Returns
        -------
        str
            The claim in one sentence.
        """
        return self.claim.format(name=model_name, N=horizon if horizon is not None else "?")


# ------------------------------------------------------------------------------ the registry
_REGISTRY: dict = {}


def register(method: Method):
    """Add a method (a new result: one call here, nothing else to change).

    Parameters
    ----------
    method : Method
        The method to add; its options must be names in :data:`OPTIONS`.

    Returns
    -------
    Method
        ``method``.

    Raises
    ------
    ValueError
        When the name is registered already or an option is unknown.
    """
    if method.name in _REGISTRY:
        raise ValueError(f"method {method.name} is registered already")
    for o in method.options:
        if o not in OPTIONS:
            raise ValueError(f"{method.name}: unknown option {o}")
    _REGISTRY[method.name] = method
    return method


def get(name) -> Method:
    """The registered method called ``name``.

    Parameters
    ----------
    name : str
        A method name (see :func:`names`).

    Returns
    -------
    Method

    Raises
    ------
    UnknownMethod
        When no method of that name is registered (the message lists those that are).

    Examples
    --------
    >>> from lpvcert import methods
    >>> methods.get("theorem-7.1").terminal_set
    False
    """
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise UnknownMethod(f"method {str(name)[:64]!r} is not one of {', '.join(names())}") from None


def names():
    """The names of the registered methods, in registration order.

    Returns
    -------
    list of str
        The names.

    Examples
    --------
    >>> from lpvcert import methods
    >>> "corollary-3.1" in methods.names() and "theorem-7.1" in methods.names()
    True
    """
    return list(_REGISTRY)


def all_methods():
    """The registered methods, in registration order.

    Returns
    -------
    list of Method
        The methods.
    """
    return list(_REGISTRY.values())


def default_for(model) -> Method:
    """The method used when none is asked for: the first registered one for the model's type.

    Parameters
    ----------
    model : StateSpaceModel or IOModel or VelocityModel
        The model.

    Returns
    -------
    Method
        The first registered method for ``model.type``.

    Raises
    ------
    UnknownMethod
        When no method takes models of that type.
    """
    for m in _REGISTRY.values():
        if m.model_type == model.type:
            return m
    raise UnknownMethod(f"no method for {model.type} models")


def of(cert) -> Method:
    """The method of a certificate (a Certificate, VerifiedCertificate or its JSON dict).

    Parameters
    ----------
    cert : Certificate or VerifiedCertificate or dict
        The certificate.

    Returns
    -------
    Method
        The registered method named by the certificate.

    Raises
    ------
    UnknownMethod
        When the certificate names a method that is not registered.
    """
    name = getattr(cert, "method", None)
    if name is None and isinstance(cert, dict):
        name = cert.get("method")
    return get(name)


def synthesize(model, method, **options):
    """``get(method).synthesize(model, **options)``.

    Parameters
    ----------
    model : StateSpaceModel or IOModel or VelocityModel
        The model.
    method : str
        A registered method name.
    **options
        The method's synthesis options.

    Returns
    -------
    lpvcert.synthesis.SynthesisOutcome
        The outcome of the solve (never a verdict).
    """
    return get(method).synthesize(model, **options)


def grid_report(cert, model, grid=None, **options):
    """The grid check of a certificate on plain JSON data (no verdict).

    The grid check of a certificate's method on plain JSON data (no verdict, no proof): for
    scripts and tests that study margins.  A verdict comes only from :meth:`Method.verify`.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel or IOModel or VelocityModel
        Its model.
    grid : int, optional
        Points per parameter axis.
    **options
        Options of the grid checker (added to the method's ``check_options``).

    Returns
    -------
    dict
        The grid report: per condition its margin and where it binds.
    """
    M = of(cert)
    fn = _resolve(M.grid_check)
    return fn(cert, model, grid=grid, **{**M.check_options, **options})


def read(path) -> Certificate:
    """Read and validate a certificate file whose method is registered.

    Parameters
    ----------
    path : str or path-like
        The certificate file.

    Returns
    -------
    lpvcert.certificate.Certificate
        Validated, with the fields its method requires.

    Raises
    ------
    lpvcert.certificate.CertificateError
        When the file is not a valid certificate or lacks its method's fields.
    UnknownMethod
        When its method is not registered.
    """
    cert = Certificate.read(path)
    get(cert.method).check_fields(cert)
    return cert


def verify_file(path, grid=None, prove=True, proof_budget=None, progress=None):
    """Read ``path`` and verify it now -> lpvcert.verify.Verdict.

    Parameters
    ----------
    path : str or path-like
        The certificate file.
    grid : int, optional
        Verification points per parameter axis.
    prove : bool, optional
        Prove over the box (default) or the grid check only.
    proof_budget : dict, optional
        ``max_cells`` and ``time_budget_s`` of the proof.
    progress : callable, optional
        Called with progress lines.

    Returns
    -------
    lpvcert.verify.Verdict
        Computed now.

    Raises
    ------
    lpvcert.certificate.CertificateError
        When the file cannot be read or is not a certificate of a registered method.

    Examples
    --------
    >>> from lpvcert import methods
    >>> verdict = methods.verify_file("certificates/example_3_2.corollary-3.1.json", prove=False)
    >>> verdict.status, verdict.failed
    ('sampled', [])
    """
    cert = read(path)
    return get(cert.method).verify(cert, grid=grid, prove=prove, proof_budget=proof_budget, progress=progress)


_SS_CLAIM = ("qLMPC of the model “{name}” with the terminal cost xᵀP(ρ)x and the terminal constraint x(k+N) ∈ X(ρ) "
             "of this certificate is asymptotically stable at the origin and recursively feasible, for every "
             "horizon N ≥ 1 and every initial state from which the online problem is feasible at k = 0 (Theorem 3.1).")

register(Method(
    name="corollary-3.1",
    requires=("Y", "X", "alpha"),
    title="Corollary 3.1 — terminal ingredients from one LMI problem",
    summary="LMIs (3.16b–e); terminal set {x : xᵀP(ρ)x ≤ α} (3.15), a sublevel set of the terminal cost",
    claim=_SS_CLAIM,
    model_type="state-space",
    synthesis="lpvcert.synthesis.corollary_3_1:synthesize",
    grid_check="lpvcert.verify.terminal_ss:verify",
    prover="lpvcert.verify.proof:prove",
    controller_factory="lpvcert.runtime.controller:controller_from_verified",
    report_kind="state-space",
    options=("grid", "basis", "objective", "pmax", "margin", "solver"),
    refinable=True,
))
register(Method(
    name="theorem-3.2",
    requires=("Y", "X", "Z"),
    title="Theorem 3.2 — terminal cost and terminal region (sequential BMI route)",
    summary="feasibility problem (3.12) with X = F Y, then the terminal region problem (3.13); "
            "terminal set {x : xᵀZ(ρ)⁻¹x ≤ 1} (3.11)",
    claim=_SS_CLAIM,
    model_type="state-space",
    synthesis="lpvcert.synthesis.theorem_3_2:synthesize",
    grid_check="lpvcert.verify.terminal_ss:verify",
    prover="lpvcert.verify.proof:prove",
    controller_factory="lpvcert.runtime.controller:controller_from_verified",
    report_kind="state-space",
    options=("grid", "basis", "refine", "solver"),
    refinable=True,
))
register(Method(
    name="theorem-5.1",
    requires=("Y", "X", "alpha"),
    title="Theorem 5.1 — input-output qLMPC terminal ingredients",
    summary="LMIs (5.18) on the latent state x(k) = [y(k−1) … u(k−1) …] of (5.14)",
    claim=("input-output qLMPC of “{name}” with the terminal cost and terminal set of this certificate on the "
           "latent state (5.14) is asymptotically stable at the zero-input zero-output equilibrium and "
           "recursively feasible from every initial condition feasible at k = 0."),
    model_type="input-output",
    synthesis="lpvcert.synthesis.theorem_5_1:synthesize",
    grid_check="lpvcert.verify.io_terminal:verify",
    prover="lpvcert.verify.proof_io:prove_io",
    controller_factory="lpvcert.runtime.io:controller_from_verified",
    report_kind="input-output",
    options=("grid", "basis", "objective", "pmax", "solver"),
    check_options={"tracking": False},
))
register(Method(
    name="theorem-5.1-tracking",
    requires=("Y", "X", "alpha", "tracking"),
    title="Theorem 5.1 with set-point tracking (5.19)",
    summary="LMIs (5.18b) and (5.19) over the admissible references R; translated terminal set X_r",
    claim=("input-output qLMPC of “{name}” tracking piecewise-constant set points r in the admissible reference "
           "set R, with the terminal set translated to each set point, is stable and recursively feasible after "
           "each set-point change whose first problem is feasible (Remark 5.5)."),
    model_type="input-output",
    synthesis="lpvcert.synthesis.theorem_5_1:synthesize_tracking",
    grid_check="lpvcert.verify.io_terminal:verify",
    prover="lpvcert.verify.proof_io:prove_io",
    controller_factory="lpvcert.runtime.io:controller_from_verified",
    report_kind="input-output-tracking",
    options=("grid", "basis", "objective", "pmax", "solver"),
    check_options={"tracking": True},
))
register(Method(
    name="theorem-7.1",
    requires=("horizon", "P", "tau"),
    title="Theorem 7.1 — stability without terminal constraints (dissipativity, D/G scalings)",
    summary="LMI (7.16) with τ > 0 and a D/G-scaling multiplier M_Θ",
    claim=("qLMPC of “{name}” without terminal constraints and with prediction horizon N = {N} is quadratically "
           "stable: V(x) = xᵀPx decreases at every step while the state stays in the certified region (Theorem 7.1)."),
    model_type="state-space",
    synthesis="lpvcert.synthesis.theorem_7_1:synthesize",
    grid_check="lpvcert.verify.dissipation:verify",
    prover="lpvcert.verify.proof_dissipation:prove_dissipation",
    controller_factory="lpvcert.runtime.dissipative:controller_from_verified",
    report_kind="dissipative",
    options=("horizon", "min_horizon", "plant_parameter", "factorization", "solver"),
    terminal_set=False,
    derivable=("iterations", "tol", "backend"),     # the certified N only (Theorem 7.1 is for one N)
))
register(Method(
    name="theorem-4.1",
    requires=("cells", "alpha", "P"),
    title="Theorem 4.1 — velocity-form qLMPC: assumptions A.1 and A.2 on the scheduling set",
    summary="A.1: a bisection tree of P, per cell a gain K_c and Lyapunov matrix L_c with "
            "(A + B K_c)ᵀL_c(A + B K_c) < γ_c²L_c on the whole cell (interval cell proof); A.2: l ≤ m; P = αQ₁",
    claim=("the velocity model (4.10) of “{name}” is stabilizable at every ρ in the scheduling set P (A.1, with the "
           "certified decay margin) and has no more outputs than inputs (A.2); with P = αQ₁ the velocity-form MPC "
           "(4.16) with the terminal velocity equality δx(k+N) = 0 is then recursively feasible and makes the "
           "output converge to the set point (or the closest admissible one) from every state feasible at k = 0, "
           "for every horizon N (Theorem 4.1), provided A.3 (a continuous locus of forced equilibria, not checked) "
           "holds, the scheduling stays in P and the online problem is solved exactly (Remark 4.1)."),
    model_type="velocity",
    synthesis="lpvcert.synthesis.theorem_4_1:synthesize",
    grid_check="lpvcert.verify.velocity:verify",
    prover="lpvcert.verify.velocity:prove_theorem_4_1",
    controller_factory="lpvcert.runtime.velocity:controller_from_verified",
    report_kind="velocity",
    options=("horizon",),
    terminal_set=False,
    derivable=("horizon", "iterations", "tol", "backend"),
))
