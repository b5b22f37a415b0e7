"""Theorem 7.1 certificates at runtime: qLMPC *without* terminal constraints, run only as certified.

What a theorem-7.1 certificate proves (lpvcert.synthesis.theorem_7_1, re-checked by
lpvcert.verify.dissipation): for the one horizon N it records, the closed loop

    x_{k+1} = A(rho_k) x_k + B(rho_k) u_k,    u_k = K_u U*,
    U* = argmin 1/2 U' H(P) U + g(P)' U  s.t.  A_c U <= b,  b >= 0                      (3.7)
    H = 2 (Rhat + Gamma' Qhat Gamma),  g = 2 Gamma' Qhat Phi x,  Qhat = diag(Q, .., Q, P_terminal)

satisfies, whenever the lifted parameters are in the lifted box (rho_k = varrho(x_k) in P and, for
"shared", the QP's first scheduling value is rho_k and the others anywhere in P; for
"independent", all of them anywhere in P),

    V(x_{k+1}) - V(x_k) <= -t |x_k|^2,    V = x'Px,    t = -lambda_max of (7.16) > 0

(pre- and post-multiply (7.16) by (x, w, e); the QP's sector term and the D/G term are >= 0).
So V decreases strictly wherever the scheduling is in the box, and the certificate's region
{x : x'Px <= c} (``result.region``: the largest level set inside the state box on which
varrho(x) is in P) is invariant and a region of attraction of the origin.

What this module runs (:class:`DissipativeController`, wrapping lpvcert.runtime.controller's
Controller in its terminal-constraint-free mode):

* the certificate is loaded by lpvcert.certificate.read (schema, model hash), its recorded
  status must be verified/proven, and its verification is re-run (lpvcert.verify); the region
  is re-checked independently (the level set's extents against the state bounds that keep
  varrho(x) in P);
* the QP is the runtime's (3.7) with exactly the certificate's weights: Q and R of the model
  (they must equal the certificate's ``result.weights``) and the terminal weight
  ``result.weights.P_terminal`` (not a terminal-ingredient P; no terminal set);
* the horizon is the certified N.  Feasibility of (7.16) at N_min does not imply it at a larger
  N, and a certificate records P, tau and the multiplier of one N only, so any other N is
  refused (a larger N needs its own certificate: ``lpvcert synthesize MODEL --method
  theorem-7.1 --horizon N``);
* the constraints are the certified model's input bounds only, and each must contain 0
  (b >= 0: U = 0 feasible; symmetric bounds, or asymmetric ones around 0).  State constraints
  (which make b depend on x) are refused;
* the predicted scheduling is clipped into P (prediction steps 1..N-1; step 0 too for
  "independent"): the certificate allows those parameters anywhere in P, so the clipped QP is
  exactly a QP the certificate covers.  The compiled engine (``backend="numba"``) schedules
  inside compiled code and cannot clip: there a step whose QP scheduling left P applies u = 0;
* u = 0 is itself certified whenever rho_k is in P (w = 0 satisfies the sector condition,
  z'Mz = 0), so a step the QP does not cover (QP failure, scheduling outside P) applies u = 0
  and says so in its flag (the Controller's own fallback, the shifted previous sequence, is not
  covered by Theorem 7.1).

Monitors, per step: V = x_k'Px_k, x_k in the region (V <= c), rho_k in P, the QP's scheduling
in P (how many entries were clipped), "covered" (the step is one the certificate speaks about),
and along the run V(x_{k+1}) < V(x_k) and the certified rate V(x_{k+1}) <= V(x_k) - t |x_k|^2.
The MPC cost J need not decrease without terminal ingredients (that is Theorem 3.1's monitor):
it is kept as ``mpc_cost_decrease_ok``, informational; ``cost_decrease_ok`` is None.

Refused (:class:`Theorem71Refused`, ``reason``): a certificate that does not load
("certificate"), a changed or different model ("model-hash"), another method ("method"), a
failed recorded or re-run verification ("verification"), an inconsistent region ("region"),
another horizon ("horizon"), terminal constraints ("terminal-constraint"), another terminal
weight ("terminal-weight"), other Q, R ("weights"), other input bounds ("input-bounds"), bounds
that exclude 0 ("b-negative"), state constraints ("state-constraints"), set-point tracking
("tracking"), an unknown backend ("backend").

    from lpvcert.runtime.dissipative import DissipativeController, simulate_theorem_7_1
    ctrl = DissipativeController.from_certificate("certificates/example_7_4.theorem-7.1.json")
    run = simulate_theorem_7_1("certificates/example_7_4.theorem-7.1.json", [0.03, 0.0], 60)
"""
from __future__ import annotations

import collections
import os

import numpy as np

from . import engine as E
from .controller import CertificateRefused, Controller, ControllerError, _floats

V_REL_TOL = 1e-9            # relative tolerance of the V monitors (rounding of V and the plant step)
LOG_STEPS = 100_000         # steps of monitors kept for annotate_run (bounded memory in a control loop)
CONVERGED = 1e-6            # steps_to_converge: V(x_j) <= CONVERGED * V(x_0) for all later j


class Theorem71Refused(CertificateRefused):
    """A theorem-7.1 certificate, or a use of it, that the runtime does not run.

    Parameters
    ----------
    message : str
        What is refused and why.
    reason : str
        The kind of refusal, kept as ``self.reason``: "certificate", "model-hash", "method",
        "verification", "region", "horizon", "terminal-constraint", "terminal-weight",
        "weights", "input-bounds", "b-negative", "state-constraints", "tracking" or "backend"
        (module docstring).
    """

    def __init__(self, message, reason):
        super().__init__(message)
        self.reason = reason


def _refuse(reason, message):
    raise Theorem71Refused(f"refused ({reason}): {message}", reason)


# ------------------------------------------------------------------------------ the certificate
class Theorem71Certificate:
    """A loaded, re-verified theorem-7.1 certificate, with the region re-checked.

    Attributes: ``cert`` (the certificate as a dict), ``model``, ``path``, ``sha256``, ``N``
    (the certified horizon), ``P`` (n, n) of V = x'Px, ``tau``, ``Q``, ``R``, ``P_terminal``
    (the online cost's weights), ``box`` (n_rho, 2) the parameter set P, ``plant_parameter``
    ("shared" or "independent"), ``margin`` (t of the re-run (7.16)), ``region``
    ({"level", "state_bounds", "extents"} or None, :func:`check_region`), ``report`` (the
    re-run verification).

    Parameters
    ----------
    verified : VerifiedCertificate
        A verified theorem-7.1 certificate.

    Raises
    ------
    Theorem71Refused
        If the result is malformed ("certificate") or the region does not hold ("region").
    """

    def __init__(self, verified):
        c = verified.certificate
        self.verified = verified
        self.path = c.path or "<certificate>"
        self.cert, self.model, self.report = c.to_dict(), c.model, verified.report
        self.sha256 = c.sha256
        cert, model = self.cert, self.model
        res = cert["result"]
        try:
            self.N = int(res["horizon"])
            self.P = _matrix(res["P"], (model.n, model.n), "result.P")
            self.tau = float(res["tau"])
            w = res["weights"]
            self.Q = _matrix(w["Q"], (model.n, model.n), "result.weights.Q")
            self.R = _matrix(w["R"], (model.m, model.m), "result.weights.R")
            self.P_terminal = _matrix(w["P_terminal"], (model.n, model.n), "result.weights.P_terminal")
            self.box = np.asarray(res["box"], float).reshape(model.n_rho, 2)
            self.plant_parameter = str(res.get("plant_parameter", "shared"))
        except (KeyError, TypeError, ValueError) as exc:
            _refuse("certificate", f"{self.path}: result: {exc}")
        settings_N = (cert.get("settings") or {}).get("horizon")
        if settings_N is not None and int(settings_N) != self.N:
            _refuse("certificate", f"{self.path}: settings.horizon {settings_N} differs from result.horizon {self.N}")
        if self.plant_parameter not in ("shared", "independent"):
            _refuse("certificate", f"{self.path}: result.plant_parameter {self.plant_parameter!r} "
                                   "is not 'shared' or 'independent'")
        lmi = (self.report.get("conditions") or {}).get("lmi_7_16") or {}
        self.margin = float(lmi.get("min_margin", 0.0))
        self.region = check_region(model, self.P, res.get("region"), self.box, self.path)

    @property
    def info(self):
        """What a controller records about this certificate (lpvcert.runtime.controller.certificate_info)."""
        from .controller import certificate_info
        return certificate_info(self.verified)


def _matrix(obj, shape, where):
    M = np.asarray(obj, float)
    if M.shape != shape or not np.all(np.isfinite(M)):
        raise ValueError(f"{where}: expected a finite {shape[0]}x{shape[1]} matrix")
    return M


def load_certificate(source, grid=None, model=None, prove=True):
    """A :class:`Theorem71Certificate` from a verified certificate or a certificate path.

    Parameters
    ----------
    source : VerifiedCertificate or str or path-like
        The certificate; a path is read and verified now.
    grid : int, optional
        Grid of the verification.
    model : StateSpaceModel, optional
        The model the caller means to control; refused unless it is the certified one
        (same hash).
    prove : bool, optional
        False: the grid check only.

    Returns
    -------
    Theorem71Certificate
        The loaded, re-verified certificate.

    Raises
    ------
    Theorem71Refused
        When anything fails: "model-hash", "verification", "certificate", "method", "region".
    """
    from .. import methods
    from .controller import CertificateRefused, load_verified

    try:
        verified = load_verified(source, grid=grid, prove=prove)
    except CertificateRefused as exc:
        reason = "model-hash" if "model.sha256" in str(exc) else (
            "verification" if "does not verify" in str(exc) else "certificate")
        _refuse(reason, str(exc).removeprefix("refused: "))
    path = verified.certificate.path or "<certificate>"
    cmodel = verified.model
    if methods.of(verified).terminal_set:
        _refuse("method", f"{path}: a {verified.method} certificate has terminal ingredients; it runs with "
                          "lpvcert.runtime.Controller (this controller runs terminal-constraint-free certificates)")
    if getattr(cmodel, "type", "state-space") != "state-space":
        _refuse("method", f"{path}: terminal-constraint-free certificates run state-space models; "
                          f"{cmodel.name} is {cmodel.type}")
    if model is not None and model.sha256 != cmodel.sha256:
        _refuse("model-hash", f"{path}: the model given ({model.name}, sha256 {model.sha256[:12]}...) is not the "
                              f"certified one ({cmodel.name}, sha256 {cmodel.sha256[:12]}...)")
    return Theorem71Certificate(verified)


def controller_from_verified(verified, **options):
    """``Method.controller`` for Theorem 7.1 certificates.

    Parameters
    ----------
    verified : VerifiedCertificate
        A verified theorem-7.1 certificate.
    **options
        Options of :meth:`DissipativeController.from_certificate`.

    Returns
    -------
    DissipativeController
        The certified terminal-constraint-free controller.

    Raises
    ------
    Theorem71Refused
        For a use the certificate does not cover.
    """
    return DissipativeController.from_certificate(verified, **options)


def check_region(model, P, region, box, path="<certificate>"):
    """Re-check the certificate's region {x'Px <= c} independently of the synthesis code.

    Every parameter must be an affine function of one state, rho_i = a_i + d_i x_j, such
    that |x_j| <= xbar_j (the recorded state bounds) keeps rho_i in P, and the level set's
    extent sqrt(c (P^-1)_jj) must lie within xbar_j.

    Parameters
    ----------
    model : StateSpaceModel
        The certified model.
    P : ndarray, shape (n, n)
        The certificate's P of V = x'Px.
    region : dict or None
        ``result.region``: {"level": c, "state_bounds": {state: xbar}}.
    box : ndarray, shape (n_rho, 2)
        The parameter set P.
    path : str, optional
        The certificate's path, for messages.

    Returns
    -------
    dict or None
        {"level", "state_bounds", "extents"}, or None when the certificate records no region
        (then only rho_k in P is monitored).

    Raises
    ------
    Theorem71Refused
        If the region is malformed or does not hold (reason "region").
    """
    if region is None:
        return None
    import sympy as sp

    try:
        c = float(region["level"])
        bounds = {str(k): float(v) for k, v in dict(region["state_bounds"]).items()}
    except (KeyError, TypeError, ValueError) as exc:
        _refuse("region", f"{path}: result.region: {exc}")
    if not (np.isfinite(c) and c > 0):
        _refuse("region", f"{path}: result.region.level {c} is not a positive number")
    for name in bounds:
        if name not in model.states:
            _refuse("region", f"{path}: result.region.state_bounds: {name!r} is not a state")
    xsyms = {sp.Symbol(s): s for s in model.states}
    for i, e in enumerate(model.scheduling):
        free = e.free_symbols
        if len(free) != 1 or next(iter(free)) not in xsyms:
            _refuse("region", f"{path}: parameter {model.parameters[i]} = {e} is not a function of one state: "
                              "the region of result.region cannot be re-checked")
        (s,) = free
        name = xsyms[s]
        d = sp.diff(e, s)
        if d.free_symbols or d == 0 or name not in bounds:
            _refuse("region", f"{path}: parameter {model.parameters[i]} = {e} is not affine in a bounded state")
        a0, d = float(e.subs(s, 0)), float(d)
        lo, hi = sorted((a0 - abs(d) * bounds[name], a0 + abs(d) * bounds[name]))
        tol = 1e-12 * max(1.0, float(np.abs(box[i]).max()))
        if lo < box[i, 0] - tol or hi > box[i, 1] + tol:
            _refuse("region", f"{path}: |{name}| <= {bounds[name]:.6g} gives {model.parameters[i]} in "
                              f"[{lo:.6g}, {hi:.6g}], outside P = [{box[i, 0]:.6g}, {box[i, 1]:.6g}]")
    Pinv = np.linalg.inv(P)
    extents = {}
    for name, xbar in bounds.items():
        j = model.states.index(name)
        ext = float(np.sqrt(c * Pinv[j, j]))
        if ext > xbar * (1 + 1e-9):
            _refuse("region", f"{path}: the level set x'Px <= {c:.6g} reaches |{name}| = {ext:.6g} > {xbar:.6g}")
        extents[name] = ext
    return {"level": c, "state_bounds": bounds, "extents": extents}


# ------------------------------------------------------------------------------ clipped scheduling
class _ClippedEngine(E.NumpyEngine):
    """The numpy engine with the predicted scheduling clipped into P (rows r0..N-1 of the QP's
    scheduling); ``clipped`` counts the entries changed in the current step."""

    def __init__(self, kernel, ws, terminal_at, box, r0):
        super().__init__(kernel, ws, terminal_at)
        self._lo, self._hi, self._r0 = box[:, 0].copy(), box[:, 1].copy(), int(r0)
        self.clipped = 0

    def fast(self, x):
        self.clipped = 0
        return super().fast(x)

    def schedule(self):
        super().schedule()
        R = self.ws.rho[self._r0:self.ws.N]
        out = (R < self._lo) | (R > self._hi)
        if out.any():
            self.clipped += int(np.count_nonzero(out))
            np.clip(R, self._lo, self._hi, out=R)


def _in_box(v, box, tol=1e-12):
    return bool(np.all(v >= box[:, 0] - tol) and np.all(v <= box[:, 1] + tol))


# ------------------------------------------------------------------------------ one step
class DissipativeStep:
    """A step of :class:`DissipativeController` with the Theorem 7.1 monitors.

    The Controller's StepResult is read through for the other attributes.  ``u`` is the
    applied input, ``flag`` "" or why the step applied u = 0 or fell back; ``V`` = x_k'Px_k,
    ``in_region`` (V <= c; None without a region), ``rho_k``, ``rho_in_P`` (rho_k =
    varrho(x_k) in P), ``qp_scheduling_in_P``, ``clipped`` (scheduling entries clipped into
    P), ``covered``, ``applied`` ("qp", "zero", or "fallback": the Controller's own, outside
    P), ``last_decrease_ok`` / ``last_bound_ok`` (V(x_k) < V(x_{k-1}), and <= V(x_{k-1}) -
    t |x_{k-1}|^2; None at the first step), ``mpc_cost_decrease_ok``.  ``cost_decrease_ok``
    is None: Theorem 7.1 does not claim that J decreases.

    Parameters
    ----------
    r : StepResult
        The inner Controller's step.
    **kw
        The monitors above, by name (missing ones are None).
    """

    __slots__ = ("_r", "u", "flag", "V", "in_region", "rho_k", "rho_in_P", "qp_scheduling_in_P", "clipped",
                 "covered", "applied", "last_decrease_ok", "last_bound_ok", "_mismatch_ok")

    def __init__(self, r, **kw):
        self._r = r
        for k in self.__slots__[1:]:
            setattr(self, k, kw.get(k))

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(object.__getattribute__(self, "_r"), name)

    cost_decrease_ok = property(lambda self: None, doc="None: Theorem 7.1 does not claim J decreases")
    cost_decrease_margin = property(lambda self: None)
    mpc_cost_decrease_ok = property(lambda self: self._r.cost_decrease_ok,
                                    doc="J(k) <= J(k-1) - l(k-1) (informational, not certified here)")

    @property
    def mismatch(self):
        """max |x_k - x_k predicted at k-1|; None after a step that applied u = 0 instead of the prediction."""
        return self._r.mismatch if self._mismatch_ok else None

    def __repr__(self):
        return (f"DissipativeStep(u={self.u!r}, V={self.V:.6g}, in_region={self.in_region}, "
                f"covered={self.covered}, flag={self.flag!r})")


# ------------------------------------------------------------------------------ the controller
class DissipativeController:
    """qLMPC without terminal constraints under a theorem-7.1 certificate (module docstring).

    Every argument is checked against the certificate and refused unless it is what the
    certificate covers (:func:`check_use`).

    Parameters
    ----------
    certificate : Theorem71Certificate or VerifiedCertificate or str or path-like
        The certificate (anything else than a Theorem71Certificate is loaded by
        :func:`load_certificate`).
    horizon : int, optional
        None: the certified N; any other N is refused.
    iterations : int, optional
        qLMPC iterations per step (any number is covered: the scheduling is clipped).
    tol : float, optional
        Iteration tolerance on max |X^l - X^{l-1}|.
    terminal_constraint : bool, optional
        Must be False.
    terminal_weight : array_like, shape (n, n), optional
        None: the certificate's P_terminal; anything else is refused unless equal.
    input_bounds : array_like, shape (m, 2), optional
        None: the certified ones; anything else is refused unless equal.
    state_constraints : sequence, optional
        Must be empty.
    use_state_bounds : bool, optional
        None: refused if the model declares [state_bounds]; False runs without them.
    backend : {None, "numpy", "numba"}, optional
        "numpy" (default: clipped scheduling) or "numba" (no clipping: a step whose QP
        scheduling left P applies u = 0).
    qp : {"auto", "daqp"}, optional
        Box-QP solver of the inner Controller.
    cost_tol : float, optional
        Relative tolerance of the inner candidate-cost monitor.

    Raises
    ------
    Theorem71Refused
        For anything the certificate does not cover.
    ControllerError
        If the inner Controller cannot be built.
    """

    def __init__(self, certificate, horizon=None, iterations=1, tol=1e-6, *, terminal_constraint=False,
                 terminal_weight=None, input_bounds=None, state_constraints=(), use_state_bounds=None,
                 backend=None, qp="auto", cost_tol=1e-6):
        ct = certificate if isinstance(certificate, Theorem71Certificate) else load_certificate(certificate)
        model = ct.model
        self.cert = ct
        self.model = model
        check_use(ct, horizon, terminal_constraint, terminal_weight, input_bounds, state_constraints,
                  use_state_bounds)
        backend = backend or "numpy"
        if backend not in ("numpy", "numba"):
            _refuse("backend", f"unknown kernel backend {backend!r} (numpy, numba)")
        self.N = ct.N
        self._opts = dict(iterations=iterations, tol=tol, backend=backend, qp=qp, cost_tol=cost_tol,
                          use_state_bounds=use_state_bounds)
        try:
            self.inner = Controller(model, ct.N, terminal=None, P=ct.P_terminal, terminal_constraint=False,
                                    iterations=iterations, tol=tol, state_constraints=(), use_state_bounds=False,
                                    certificate=None, backend=backend, qp=qp, cost_tol=cost_tol)
        except ControllerError as exc:
            raise ControllerError(f"Theorem 7.1 controller: {exc}") from None
        self.kernel = self.inner.kernel
        self.box = np.asarray(ct.box, float)
        self._lo, self._hi = self.box[:, 0] - 1e-12, self.box[:, 1] + 1e-12
        self._r0 = 1 if ct.plant_parameter == "shared" else 0
        self.clipping = self.kernel.name == "numpy"
        if self.clipping:
            self._install_clipping()
        self._sched_uses_u = bool(getattr(self.kernel, "sched_uses_u", False) or any(
            e.free_symbols & set(model.u_symbols) for e in model.scheduling))
        self._c = None if ct.region is None else ct.region["level"]
        self._zero = np.zeros(model.m)
        self.reset()

    @classmethod
    def from_certificate(cls, source, horizon=None, iterations=1, grid=None, model=None, prove=True, **options):
        """The controller of a VerifiedCertificate or a certificate path (read and verified now).

        Parameters
        ----------
        source : VerifiedCertificate or str or path-like
            A theorem-7.1 certificate.
        horizon : int, optional
            None: the certified N.
        iterations : int, optional
            qLMPC iterations per step.
        grid : int, optional
            Grid of the verification of a path.
        model : StateSpaceModel, optional
            The model the caller means to control; refused unless it is the certified one.
        prove : bool, optional
            False: the grid check only.
        **options
            Other options of :class:`DissipativeController`.

        Returns
        -------
        DissipativeController
            The certified controller.

        Raises
        ------
        Theorem71Refused
            If loading or verification fails, or for a use the certificate does not cover.
        """
        return cls(load_certificate(source, grid=grid, model=model, prove=prove), horizon, iterations, **options)

    def with_horizon(self, horizon, **changes):
        """The same certificate (no re-verification) with other settings, checked again.

        Parameters
        ----------
        horizon : int or None
            The horizon; only the certified N (or None) is accepted.
        **changes
            Other constructor options to change.

        Returns
        -------
        DissipativeController
            A new controller.

        Raises
        ------
        Theorem71Refused
            For a horizon or setting the certificate does not cover.
        """
        return DissipativeController(self.cert, horizon, **{**self._opts, **changes})

    def _install_clipping(self):
        inner = self.inner
        if not all(hasattr(inner, a) for a in ("engine", "_fast", "ws", "_terminal_into")):
            raise ControllerError("Theorem 7.1 controller: the Controller has no numpy engine hooks to clip "
                                  "the predicted scheduling (lpvcert.runtime.controller changed)")
        eng = _ClippedEngine(inner.kernel, inner.ws, inner._terminal_into, self.box, self._r0)
        inner.engine = eng
        inner._fast = eng.fast
        self._engine = eng

    # ---- what simulate() and the CLI read
    @property
    def L(self):
        """The number of qLMPC iterations per step."""
        return self.inner.L

    @property
    def certified(self):
        """Always True: a DissipativeController is built only from a verified Theorem 7.1 certificate."""
        return True

    @property
    def status(self):
        """What the controller is: certified, message, certificate, method, verdict, region and more."""
        ct = self.cert
        reg = ("region {x'Px <= %.4g}" % ct.region["level"]) if ct.region else "no region recorded (rho_k in P monitored)"
        sched = ("predicted scheduling clipped into P" if self.clipping
                 else "QP scheduling checked against P (u = 0 where it leaves P)")
        msg = (f"certified ({ct.verified.status}): {ct.verified.method} certificate {ct.sha256[:12]}..., "
               f"verified {ct.verified.checked}; qLMPC without terminal "
               f"constraints, N = {self.N} (the certified horizon), terminal weight of the certificate, input "
               f"bounds containing 0 (b >= 0); {sched}; {reg}")
        return {"certified": True, "message": msg, "certificate": ct.sha256, "method": ct.verified.method,
                "verdict": ct.verified.status,
                "terminal_constraint": False, "horizon": self.N, "iterations": self.L,
                "kernel": self.kernel.name, "plant_parameter": ct.plant_parameter,
                "region": ct.region, "lmi_margin": ct.margin}

    def reset(self):
        """Forget the previous step (warm start, the V monitor and the log)."""
        self.inner.reset()
        self._prev = None               # (V, |x|^2) of the previous step
        self._replaced = False
        # the per-step monitors read back by annotate_run: a bounded deque (a list grew by one
        # tuple per step forever, ~190 bytes a step in a control loop that never stops)
        self.log = collections.deque(maxlen=getattr(self, "log_steps", LOG_STEPS))

    # ---- one step
    def V(self, x):
        """V(x) = x' P x of the certificate (monitored along a run).

        Parameters
        ----------
        x : array_like, shape (n,)
            The state.

        Returns
        -------
        float
            The value of the Lyapunov function.
        """
        x = np.asarray(x, float)
        return float(x @ self.cert.P @ x)

    def step(self, x, xs=None, us=None):
        """One step at the measured state x (regulation to the origin only).

        Runs the inner qLMPC step (which never raises) and the Theorem 7.1 monitors; a step the
        certificate covers but the QP does not (QP failure, QP scheduling outside P) applies the
        certified u = 0 and says so in its flag; a failure of the monitors applies u = 0 too.

        Parameters
        ----------
        x : array_like, shape (n,)
            The measured state.
        xs, us : None
            Must be None: a steady-state target is not certified.

        Returns
        -------
        DissipativeStep
            The step; its ``u`` is within the input bounds.

        Raises
        ------
        Theorem71Refused
            If ``xs`` or ``us`` is given (reason "tracking").
        """
        if xs is not None or us is not None:
            _refuse("tracking", "a Theorem 7.1 certificate covers regulation to the origin; a steady-state "
                                "target (xs, us) is not certified")
        try:
            x = _floats(x).reshape(self.model.n)
        except (TypeError, ValueError) as exc:      # one clear error, as Controller.step
            raise ControllerError(f"step: the state must be {self.model.n} numbers ({exc})") from None
        r = self.inner.step(x)                  # never raises (Controller.step)
        try:
            with np.errstate(all="ignore"):
                return self._step(x, r)
        except Exception as exc:                # the monitors failed numerically: apply u = 0
            text = str(exc).strip().splitlines()
            why = f"step failed ({type(exc).__name__}: {text[0][:200] if text else ''})"
            u = np.clip(self._zero, self.inner.u_lo, self.inner.u_hi)
            self._prev = None
            self._replaced = True
            return DissipativeStep(r, u=u, flag=f"{why}; applied u = 0 (emergency)", V=float("nan"),
                                   in_region=None, rho_k=np.full(self.model.n_rho, np.nan), rho_in_P=False,
                                   qp_scheduling_in_P=False, clipped=0, covered=False, applied="zero",
                                   last_decrease_ok=None, last_bound_ok=None, _mismatch_ok=False)

    def _step(self, x, r):
        u, flag = r.u, r.flag
        rho = r.rho
        if self._sched_uses_u:
            rho_k = self.kernel.schedule(x[None], u[None])[0]
            consistent = bool(np.allclose(rho[0], rho_k, rtol=1e-9, atol=1e-12))
        else:
            rho_k = rho[0].copy()
            consistent = True
        rho_ok = bool(((rho_k >= self._lo) & (rho_k <= self._hi)).all())
        if self.clipping:                       # rows r0..N-1 were clipped into P by the engine
            qp_ok = consistent and (self._r0 == 0 or rho_ok)
        else:
            qp_ok = consistent and _in_box(rho[self._r0:], self.box)
        clipped = self._engine.clipped if self.clipping else 0
        applied = "qp"
        if rho_ok and (flag or not qp_ok):
            why = flag or ("the QP's scheduling left P" if consistent else
                           "the QP's first scheduling value is not rho_k = varrho(x_k, u_k)")
            u = self._zero.copy()
            applied = "zero"
            flag = f"{why}; applied u = 0 (certified: U = 0 satisfies the sector condition)"
        elif flag:
            applied = "fallback"
        covered = rho_ok
        if not rho_ok:
            what = "outside the certified region: varrho(x_k) is not in P, the certificate does not cover this step"
            flag = f"{flag}; {what}" if flag else what
        V = self.V(x)
        xx = float(x @ x)
        in_region = None if self._c is None else bool(V <= self._c * (1 + V_REL_TOL))
        last_dec = last_bound = None
        if self._prev is not None:
            Vp, xxp = self._prev
            last_dec = decrease_ok(Vp, V)
            last_bound = bound_ok(Vp, V, xxp, self.cert.margin)
        self._prev = (V, xx)
        mismatch_ok = not self._replaced
        self._replaced = applied == "zero"
        res = DissipativeStep(r, u=u, flag=flag, V=V, in_region=in_region, rho_k=rho_k, rho_in_P=rho_ok,
                              qp_scheduling_in_P=qp_ok, clipped=clipped, covered=covered, applied=applied,
                              last_decrease_ok=last_dec, last_bound_ok=last_bound, _mismatch_ok=mismatch_ok)
        self.log.append((V, in_region, rho_ok, qp_ok, clipped, covered, applied))
        return res


def decrease_ok(V0, V1):
    """V(x_{k+1}) < V(x_k) (strict; equality only at V = 0 or below the underflow level)."""
    return bool(V1 < V0 or V0 <= 1e-300)


def bound_ok(V0, V1, xx0, t):
    """V(x_{k+1}) <= V(x_k) - t |x_k|^2, with a relative rounding tolerance."""
    return bool(V1 <= V0 - t * xx0 + V_REL_TOL * V0 + 1e-300)


def check_use(ct, horizon, terminal_constraint, terminal_weight, input_bounds, state_constraints, use_state_bounds):
    """Refuse (:class:`Theorem71Refused`) every use of the certificate ``ct`` it does not cover."""
    model = ct.model
    N = ct.N
    if horizon is not None:
        if not isinstance(horizon, (int, np.integer)) or isinstance(horizon, bool) or horizon < 1:
            _refuse("horizon", f"horizon must be a positive integer, got {horizon!r}")
        if horizon < N:
            _refuse("horizon", f"N = {horizon} is shorter than the certified horizon N = {N}: Theorem 7.1 "
                               f"certifies this MPC without terminal constraints for N = {N} only")
        if horizon > N:
            _refuse("horizon", f"N = {horizon} is not certified: the certificate holds for N = {N} only "
                               f"(feasibility of (7.16) at N = {N} does not imply it at N = {horizon}); certify "
                               f"it with `lpvcert synthesize MODEL --method {ct.cert['method']} --horizon {horizon}`")
    if terminal_constraint:
        _refuse("terminal-constraint", "a Theorem 7.1 certificate is for MPC without terminal constraints; a "
                                       "terminal set needs terminal ingredients (a Corollary 3.1 or Theorem 3.2 "
                                       "certificate and lpvcert.runtime.Controller)")
    for name, A, B in (("Q", model.Q, ct.Q), ("R", model.R, ct.R)):
        if np.shape(A) != np.shape(B) or not np.allclose(A, B, rtol=1e-12, atol=1e-14):
            _refuse("weights", f"the model's cost {name} differs from the weight {name} the certificate assumed")
    if terminal_weight is not None:
        Pt = np.asarray(terminal_weight, float)
        if Pt.shape != ct.P_terminal.shape or not np.allclose(Pt, ct.P_terminal, rtol=1e-12, atol=1e-14):
            _refuse("terminal-weight", "the terminal weight differs from the one the certificate assumed "
                                       f"(result.weights.P_terminal = {np.round(ct.P_terminal, 6).tolist()})")
    cb = np.asarray(model.input_bounds, float)
    if input_bounds is not None:
        ib = np.asarray(input_bounds, float)
        if ib.shape != cb.shape or not np.array_equal(ib, cb):
            _refuse("input-bounds", f"input bounds {ib.tolist()} are not the certified ones {cb.tolist()}: the "
                                    "runtime runs the certified configuration only (re-certify the model with "
                                    "the new bounds; Theorem 7.1 needs them to contain 0)")
    for j, (lo, hi) in enumerate(cb):
        if not (lo <= 0.0 <= hi):
            _refuse("b-negative", f"input {model.inputs[j]}: bounds [{lo:.6g}, {hi:.6g}] do not contain 0, so "
                                  "U = 0 is not feasible (b >= 0 fails) and the QP's sector condition (7.4), on "
                                  "which Theorem 7.1 rests, does not hold")
    if state_constraints:
        _refuse("state-constraints", "state constraints make b depend on x (b >= 0 is not guaranteed): "
                                     "Theorem 7.1 as certified covers input bounds only")
    has_sb = bool(np.isfinite(np.asarray(model.state_bounds, float)).any())
    if use_state_bounds or (use_state_bounds is None and has_sb):
        _refuse("state-constraints", f"{model.name} declares [state_bounds]: as QP constraints they make b "
                                     "depend on x (b >= 0 is not guaranteed); pass use_state_bounds=False to "
                                     "run with the input bounds only")


# ------------------------------------------------------------------------------ closed loop
def simulate_theorem_7_1(cert_path, x0, steps, horizon=None, iterations=1, *, tol=1e-6, grid=None,
                         plant=None, backend=None, keep_predictions=True, substeps=10, model=None,
                         controller=None, require_region=False):
    """Load, re-verify and run a theorem-7.1 certificate in closed loop from x0.

    lpvcert.runtime.closedloop.simulate with a :class:`DissipativeController` for ``steps``
    samples, then the Theorem 7.1 monitors per step k (transition x_k -> x_{k+1}): ``V``,
    ``V_next``, ``V_decrease_ok``, ``V_bound_ok`` (V_next <= V - t|x_k|^2), ``in_region``,
    ``rho_in_P`` (rho_k in P), ``qp_scheduling_in_P``, ``scheduling_clipped``, ``covered``,
    ``applied``, ``mpc_cost_decrease_ok``.

    Parameters
    ----------
    cert_path : str or path-like or VerifiedCertificate
        The certificate (unused when ``controller`` is given).
    x0 : array_like, shape (n,)
        The initial state (finite).
    steps : int
        Number of samples.
    horizon : int, optional
        None: the certified N (anything else is refused).
    iterations : int, optional
        qLMPC iterations per step.
    tol : float, optional
        Iteration tolerance.
    grid : int, optional
        Grid of the verification.
    plant : {None, "nonlinear", "qlpv"}, optional
        The plant (as in simulate).
    backend : {None, "numpy", "numba"}, optional
        The engine.
    keep_predictions : bool, optional
        Keep the predicted sequences of every step.
    substeps : int, optional
        RK4 sub-steps per sample for a continuous-time plant.
    model : StateSpaceModel, optional
        The model the caller means to control (refused unless the certified one).
    controller : DissipativeController, optional
        An already built controller.
    require_region : bool, optional
        Refuse an x0 outside the certified region instead of running (and marking) it.

    Returns
    -------
    dict
        The run (schema lpvcert.run/1) with ``method``, the monitors above, a ``theorem_7_1``
        section (certified N, P, tau, the (7.16) margin t, the region, x0 inside it, V along
        the run) and ``summary.green``: inputs within bounds, every step covered, V
        decreasing at the certified rate, the state in the region.

    Raises
    ------
    Theorem71Refused
        If the certificate or its use is refused, or (``require_region``) x0 is outside the
        region.
    ValueError
        If x0 is not finite.
    """
    from .closedloop import simulate

    ctrl = controller
    if ctrl is None:
        ctrl = DissipativeController.from_certificate(cert_path, horizon=horizon, iterations=iterations, grid=grid,
                                                      model=model, tol=tol, backend=backend)
    elif horizon is not None:
        check_use(ctrl.cert, horizon, False, None, None, (), False)
    ct = ctrl.cert
    m = ctrl.model
    x0 = np.asarray(x0, float).reshape(m.n)
    if not np.all(np.isfinite(x0)):
        raise ValueError("x0 must be finite")
    V0 = ctrl.V(x0)
    inside = None if ct.region is None else bool(V0 <= ct.region["level"] * (1 + V_REL_TOL))
    if require_region and inside is False:
        _refuse("region", f"x0 = {x0.tolist()} is outside the certified region: x0'Px0 = {V0:.6g} > "
                          f"c = {ct.region['level']:.6g}")
    ctrl.log_steps = max(LOG_STEPS, int(steps))          # the whole run's monitors (simulate resets)
    ctrl.log = collections.deque(ctrl.log, maxlen=ctrl.log_steps)
    run = simulate(ctrl, x0, int(steps), substeps=substeps, keep_predictions=keep_predictions, plant=plant)
    return annotate_run(run, ctrl, x0, inside)


def annotate_run(run, ctrl, x0, inside):
    """Add the Theorem 7.1 monitors, section and summary to a run of ``simulate``."""
    ct = ctrl.cert
    K = len(run["u"])
    X = np.asarray(run["x"], float).reshape(-1, ctrl.model.n)[:K + 1]
    Vt = np.einsum("ki,ij,kj->k", X, ct.P, X)
    xx = np.einsum("ki,ki->k", X, X)
    log = list(ctrl.log)[-K:] if K else []
    if len(log) < K:                     # a run longer than the kept log: its first steps unknown
        log = [(None,) * 7] * (K - len(log)) + log
    mon = run["monitors"]
    t = ct.margin
    Vn = [float(Vt[k + 1]) if k + 1 < len(Vt) else None for k in range(K)]
    mon["V"] = [float(v) for v in Vt[:K]]
    mon["V_next"] = Vn
    mon["V_decrease_ok"] = [None if Vn[k] is None else decrease_ok(Vt[k], Vn[k]) for k in range(K)]
    mon["V_bound_ok"] = [None if Vn[k] is None else bound_ok(Vt[k], Vn[k], xx[k], t) for k in range(K)]
    mon["in_region"] = [e[1] for e in log]
    mon["rho_in_P"] = [e[2] for e in log]
    mon["qp_scheduling_in_P"] = [e[3] for e in log]
    mon["scheduling_clipped"] = [e[4] for e in log]
    mon["covered"] = [e[5] for e in log]
    mon["applied"] = [e[6] for e in log]
    if "mpc_cost_decrease_ok" not in mon:
        mon["mpc_cost_decrease_ok"] = [None] * K
    if K:                                # step 0 of the run has no J(k-1) to compare with
        mon["mpc_cost_decrease_ok"][0] = None
    for key in ("rho_outside_count", "rho_first_outside"):
        mon.pop(key, None)               # the inner qLMPC's prediction; rho_in_P here is rho_k in P
    s = run["summary"]

    def false(key):
        return int(sum(1 for v in mon[key] if v is False))

    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = Vt[1:K + 1] / Vt[:len(Vt[1:K + 1])]
        rate = (Vt[:-1] - Vt[1:]) / xx[:-1]
    ratio = ratio[np.isfinite(ratio)]
    rate = rate[np.isfinite(rate)]
    conv = None
    if len(Vt) and Vt[0] > 0:
        above = np.nonzero(Vt > CONVERGED * Vt[0])[0]
        conv = int(above[-1] + 1) if len(above) else 0
        if conv >= len(Vt):
            conv = None
    zero = sum(1 for a in mon["applied"] if a == "zero")
    uncovered = false("covered")
    s.update({
        "V0": float(Vt[0]) if len(Vt) else None, "V_final": float(Vt[-1]) if len(Vt) else None,
        "V_decrease_violations": false("V_decrease_ok"), "V_bound_violations": false("V_bound_ok"),
        "max_V_ratio": float(ratio.max()) if len(ratio) else None,
        "min_decrease_rate": float(rate.min()) if len(rate) else None, "certified_rate": t,
        "outside_region": false("in_region"), "not_covered": uncovered,
        "scheduling_clipped_steps": int(sum(1 for c in mon["scheduling_clipped"] if c)),
        "zero_input_steps": zero, "mpc_cost_decrease_violations": false("mpc_cost_decrease_ok"),
        "steps_to_converge": conv, "converge_rule": f"V(x_j) <= {CONVERGED:g} V(x_0) for all j >= k",
        "converged": conv is not None,
    })
    s["green"] = bool(s["inputs_within_bounds"] and K > 0 and uncovered == 0 and s["V_decrease_violations"] == 0
                      and s["V_bound_violations"] == 0 and s["outside_region"] == 0 and s["rho_outside_P"] == 0)
    run["method"] = ct.verified.method
    run["certified"] = True
    run["theorem_7_1"] = {
        "certificate": ct.path, "certified_horizon": ct.N, "P": ct.P.tolist(), "tau": ct.tau,
        "lmi_margin": t, "plant_parameter": ct.plant_parameter, "region": ct.region,
        "x0_inside_region": inside, "clip_predictions": ctrl.clipping,
        "V": [float(v) for v in Vt],
        "guarantee": "V(x_{k+1}) <= V(x_k) - t |x_k|^2 while rho_k in P; {x'Px <= c} invariant",
    }
    return run
