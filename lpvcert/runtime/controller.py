"""The online qLMPC controller (Figure 3.1a) with certified terminal ingredients.

One step at the measured state x (Sections 3.1, 3.1.1, 3.2):

1. warm start (Remark 3.3): the previous solution shifted, with the terminal controller
   appended, U_c = [u_1, ..., u_{N-1}, F(rho_N) x_N]; this candidate (3.9) is also the
   fallback of a failed step;
2. qLMPC iterations l = 0, 1, ...: the scheduling P^l = varrho([x; X^{l-1}], U^{l-1}) fixes an
   LTV prediction Phi(P^l), Gamma(P^l) (3.5); the QP (3.7) with input bounds, the terminal
   cost P(rho_N) and the terminal set x_N' W(rho_N) x_N <= 1 (an exact second-order cone
   constraint) gives U^l and X^l = Phi x + Gamma U^l; stop after ``iterations`` QPs or when
   max |X^l - X^{l-1}| <= tol;
3. safety: a failed QP, a non-finite or bound-violating result applies the candidate and flags
   the step; an input outside the bounds is never returned;
4. monitors: J(k) <= J(k-1) - l(x_{k-1}, u_{k-1}) (proof of Theorem 3.1), x_N in X(rho_N),
   rho_N and rho_{N+1} (terminal part) in P, iterations, build and solve times.

The terminal constraint is solved exactly: first the box QP; when its x_N lies in the terminal
set the constraint is inactive and that solution is the optimum of the constrained problem
too; otherwise the second-order cone QP is solved by Clarabel.

The work of a step is done by an engine on a preallocated workspace (lpvcert.runtime.engine):
the pure-numpy engine (box QP by DAQP), or the compiled one (``backend="numba"``), which runs a
whole step in one call with its own warm-started active-set box-QP solver and comes back here
only for the conic solve of an active terminal set, DAQP (state constraints, or its own QP
failing) and parameter-dependent terminal ingredients.  Both engines share everything done
here: the external solves, the safety fallback and the monitors' assembly.
"""
from __future__ import annotations

import os
from time import thread_time

import numpy as np

from . import engine as E
from . import prediction as pred
from .constraints import StateConstraint, stack_rows, violation
from .kernel import ModelKernel
from .qp import BoxQP, SOCSolver
from .terminal import Terminal

_F64 = np.dtype(np.float64)          # a state already float64 and contiguous is used as it is

_empty = np.empty


def load_verified(source, grid=None, accept=None, prove=True, progress=None):
    """A verified certificate from ``source``, verified now when it is a path.

    A :class:`lpvcert.verify.VerifiedCertificate` is returned as it is; a certificate path is
    read and verified (grid check and, unless ``prove`` is False, the proof over the box).

    Parameters
    ----------
    source : VerifiedCertificate or str or path-like
        The certificate.
    grid : int, optional
        Grid of the verification (default: the method's).
    accept : callable, optional
        ``accept(cert)`` returns a reason to refuse the certificate (e.g. the wrong kind), or
        a false value to accept it.
    prove : bool, optional
        Run the proof over the parameter box as well as the grid check.
    progress : callable, optional
        Called with progress lines of the verification.

    Returns
    -------
    VerifiedCertificate
        The verified certificate.

    Raises
    ------
    CertificateRefused
        If the certificate cannot be read, does not verify, is not a certificate at all (a
        dict is never certified), or ``accept`` gives a reason.
    """
    from .. import methods
    from ..certificate import CertificateError
    from ..verify import VerifiedCertificate

    if isinstance(source, VerifiedCertificate):
        verified = source
    elif isinstance(source, (str, os.PathLike)):
        try:
            verdict = methods.verify_file(source, grid=grid, prove=prove, progress=progress)
        except CertificateError as exc:
            raise CertificateRefused(f"refused: {exc}") from None
        if verdict.verified is None:
            failed = ", ".join(verdict.failed) or "unknown conditions"
            raise CertificateRefused(f"refused: {source}: the certificate does not verify ({failed}; "
                                     f"min margin {verdict.report.get('min_margin')})")
        verified = verdict.verified
    else:
        raise CertificateRefused(f"refused: a controller takes a VerifiedCertificate or a certificate path, "
                                 f"not a {type(source).__name__} (a dict is never certified)")
    reason = accept(verified.certificate) if accept is not None else None
    if reason:
        raise CertificateRefused(f"refused: {verified.certificate.path or 'certificate'}: {reason}")
    return verified


def certificate_info(verified):
    """What a controller records about the certificate it runs (today's verdict).

    Parameters
    ----------
    verified : VerifiedCertificate
        The verified certificate.

    Returns
    -------
    dict
        ``path``, ``sha256``, ``method``, ``status``, ``checked`` and ``verification`` (the
        verifier's report).
    """
    c = verified.certificate
    return {"path": c.path, "sha256": c.sha256, "method": c.method, "status": verified.status,
            "checked": verified.checked, "verification": verified.report}


def _require_verified(certificate, model):
    """The ``certificate=`` argument of a controller: a VerifiedCertificate of this model, or None."""
    from ..verify import VerifiedCertificate
    if certificate is None:
        return None
    if not isinstance(certificate, VerifiedCertificate):
        raise ControllerError(f"certificate= takes a VerifiedCertificate (lpvcert.verify), not a "
                              f"{type(certificate).__name__}: nothing else is certified")
    if certificate.model.sha256 != model.sha256:
        raise ControllerError(f"the certificate is for model {certificate.model.name!r} "
                              f"(sha256 {certificate.model.sha256[:12]}...), not for {model.name!r} "
                              f"(sha256 {model.sha256[:12]}...)")
    return certificate


def derive_options(verified, options, changes):
    """Options of a controller derived by ``with_horizon``, and why its certificate was dropped.

    The certificate stays only when every change is one its method's guarantee allows
    (``Method.derivable``); otherwise it is dropped and the reason returned.

    Parameters
    ----------
    verified : VerifiedCertificate or None
        The certificate of the controller derived from (None: uncertified).
    options : dict
        The constructor options of that controller.
    changes : dict
        The options to change.

    Returns
    -------
    options : dict
        The merged options (``certificate`` set to None when it is dropped).
    note : str or None
        Why the certificate was dropped, or None when it stays (or there was none).
    """
    if verified is None:
        return {**options, **changes}, None
    from .. import methods
    allowed = set(methods.of(verified).derivable)
    changed = sorted(k for k, v in changes.items() if k not in allowed and not _same(options.get(k), v))
    if not changed:
        return {**options, **changes}, None
    out = {**options, **changes, "certificate": None}
    return out, (f"derived from certificate {verified.sha256[:12]}... with {', '.join(changed)} changed, "
                 "which its guarantee does not cover")


def _same(a, b):
    if a is b:
        return True
    try:
        return bool(np.all(np.asarray(a) == np.asarray(b))) and np.shape(a) == np.shape(b)
    except Exception:
        return False


def _terminal_of(verified, model):
    try:
        return Terminal.from_certificate(verified.certificate.to_dict(), model)
    except (ValueError, KeyError, np.linalg.LinAlgError) as exc:
        raise CertificateRefused(f"refused: {verified.certificate.path}: terminal ingredients unusable: {exc}") from None


def controller_for(source, grid=None, prove=True, **options):
    """The controller a certificate's method makes (state-space, input-output or Theorem 7.1).

    Parameters
    ----------
    source : VerifiedCertificate or str or path-like
        The certificate; a path is read and verified now.
    grid : int, optional
        Grid of the verification of a path.
    prove : bool, optional
        False: the grid check only (no proof over the box).
    **options
        Options of the method's controller (horizon, iterations, ...).

    Returns
    -------
    Controller or IOController or DissipativeController
        The certified controller of the certificate's method.

    Raises
    ------
    CertificateRefused
        If the certificate does not load or verify, or its use is refused.
    """
    from .. import methods
    verified = load_verified(source, grid=grid, prove=prove)
    return methods.of(verified).controller(verified, **options)


def controller_from_verified(verified, **options):
    """``Method.controller`` for state-space terminal-ingredient certificates.

    Parameters
    ----------
    verified : VerifiedCertificate
        A verified state-space certificate (Theorem 3.2, Corollary 3.1).
    **options
        Options of :meth:`Controller.from_certificate` (horizon, iterations, ...).

    Returns
    -------
    Controller
        The certified controller.
    """
    return Controller.from_certificate(verified, **options)


class ControllerError(ValueError):
    """A controller cannot be built (bad settings, or a refused certificate)."""


class CertificateRefused(ControllerError):
    """The certificate does not hold: schema, model hash or its re-run verification failed."""


class StepResult:
    """The result of one controller step, read on access from one array copied at its end.

    Attributes: ``u`` (m,) the applied input; ``U`` (N, m) predicted inputs; ``X`` (N, n)
    predicted states x_{k+1..k+N}; ``rho`` (N, n_rho) the scheduling of the last QP; ``rho_N``
    that of the terminal state; ``cost`` J(k); ``stage_cost`` l(x_k, u_k) (3.20);
    ``iterations``; ``delta`` max |X^l - X^{l-1}| of the last iteration; ``flag`` "" or why
    the step fell back; ``terminal_value`` x_N' W(rho_N) x_N (3.11) (None without a terminal
    set), ``terminal_ok``; ``rho_in_P``: the whole predicted scheduling in P (k = 0..N-1 the
    last QP's rho_k and varrho(x_k, u_k) of the final prediction, rho_N, rho_{N+1});
    ``rho_outside_count`` how many of k = 0..N+1 left P, ``rho_first_outside`` the first such
    k; ``cost_decrease_ok``, ``cost_decrease_margin`` J(k-1) - l(k-1) - J(k) (None at the
    first step); ``terminal_active``; ``mismatch`` max |x_k - x_k predicted at k-1|
    (plant/model); ``candidate_ok`` J(k) <= cost of the warm-start candidate (3.9), Remark 3.3;
    ``build_s``, ``solve_s`` (thread CPU time, s); ``info``.

    Parameters
    ----------
    snap : ndarray
        The workspace snapshot of the step (floats, then the integer results).
    flag : str
        "" or why the step fell back.
    lay : dict
        Where the fields lie in ``snap``: name -> (start, end, shape or None), "n_result" (where
        the integer state begins) and "kernel" (the engine's name).
    elapsed : float
        Thread CPU time of the whole step, s.
    kkt : tuple, optional
        What :attr:`kkt_residual` evaluates (the controller, x, P, xs, us of the step).
    """

    __slots__ = ("flag", "_s", "_lay", "_elapsed", "_info", "_kkt")

    def __init__(self, snap, flag, lay, elapsed, kkt=None):
        # nothing is computed here (the step's time includes this); the fields are read on access
        self._s, self.flag, self._lay, self._elapsed, self._info = snap, flag, lay, elapsed, None
        self._kkt = kkt               # what lpvcert.runtime.kkt needs, then the residual

    def _v(self, name):
        o, end, shape = self._lay[name]
        v = self._s[o:end]
        return v if shape is None else v.reshape(shape)

    def _iv(self, k):
        return int(self._s[self._lay["n_result"] + k])

    u = property(lambda self: self._v("u"), doc="the applied input (m,)")
    U = property(lambda self: self._v("U"), doc="predicted inputs (N, m)")
    X = property(lambda self: self._v("X"), doc="predicted states x_{k+1..k+N} (N, n)")
    rho = property(lambda self: self._v("rho")[:-1], doc="scheduling used in the last QP (N, n_rho)")
    rho_N = property(lambda self: self._v("rhoN"), doc="scheduling of the terminal state")
    cost = property(lambda self: float(self._s[E.SC_J]))
    stage_cost = property(lambda self: float(self._s[E.SC_STAGE]))
    iterations = property(lambda self: self._iv(E.IV_USED))
    delta = property(lambda self: float(self._s[E.SC_DELTA]))
    rho_in_P = property(lambda self: bool(self._iv(E.IV_IN_P)),
                        doc="every predicted rho_k, k = 0..N+1, in P")

    @property
    def rho_outside_count(self):
        """How many of the predicted rho_k, k = 0..N+1, lie outside P (None without a prediction)."""
        c = self._iv(E.IV_RHO_OUT)
        return None if c < 0 else c

    @property
    def rho_first_outside(self):
        """The first k in 0..N+1 whose predicted rho_k lies outside P (None when all are in P)."""
        k = self._iv(E.IV_RHO_FIRST)
        return None if k < 0 else k
    terminal_active = property(lambda self: bool(self._iv(E.IV_ACTIVE)))

    def _phase(self, k):
        """Phase k of the step's time split (SC_BUILD, SC_SOLVE, SC_TERM, SC_MON), scaled down
        when the phases sum to more than the step's thread CPU time (the compiled kernel times
        its phases by the monotonic clock: a preempted phase would count the wait)."""
        s = self._s
        tot = float(s[E.SC_BUILD]) + float(s[E.SC_SOLVE]) + float(s[E.SC_TERM]) + float(s[E.SC_MON])
        v = float(s[k])
        return v * (self._elapsed / tot) if tot > self._elapsed > 0.0 else v

    solve_s = property(lambda self: self._phase(E.SC_SOLVE) + self._phase(E.SC_TERM),
                       doc="time of the QP solves (box QP and terminal set), s")
    time_qp_s = property(lambda self: self._phase(E.SC_SOLVE), doc="time of the box QPs, s")
    time_terminal_s = property(lambda self: self._phase(E.SC_TERM),
                               doc="time of the exact terminal-set solves (active set), s")
    time_monitors_s = property(lambda self: self._phase(E.SC_MON),
                               doc="time of the monitors and the kept solution (FINISH), s")
    kernel = property(lambda self: self._lay["kernel"], doc="the engine that ran the step")

    @property
    def kkt_residual(self):
        """The KKT residual || U - clip(U - grad J(U), lb, ub) ||_inf of the nonlinear MPC problem.

        Evaluated on the controller's prediction map (lpvcert.runtime.kkt) when read, not part of
        the step time.
        """
        from .kkt import step_residual
        return step_residual(self)

    @property
    def terminal_value(self):
        """x_N' W(rho_N) x_N (<= 1 inside the terminal set (3.11)); None without a terminal set."""
        return float(self._s[E.SC_TVAL]) if self._iv(E.IV_HAS_W) else None

    @property
    def terminal_ok(self):
        """Whether x_N lies in the terminal set X(rho_N) (3.11); None without a terminal set."""
        return bool(self._s[E.SC_TVAL] <= 1.0 + 1e-9) if self._iv(E.IV_HAS_W) else None

    @property
    def cost_decrease_ok(self):
        """Whether J(k) <= J(k-1) - l(x_{k-1}, u_{k-1}) (proof of Theorem 3.1); None at the first step."""
        ok = self._iv(E.IV_COST_OK)
        return None if ok < 0 else bool(ok)

    @property
    def cost_decrease_margin(self):
        """The margin J(k-1) - l(x_{k-1}, u_{k-1}) - J(k) of the cost decrease; None at the first step."""
        return None if self._iv(E.IV_COST_OK) < 0 else float(self._s[E.SC_MARGIN])

    @property
    def mismatch(self):
        """max |x_k - x_k predicted at k-1| (plant against model); None without a previous prediction."""
        v = float(self._s[E.SC_MISMATCH])
        return None if v != v else v

    @property
    def candidate_ok(self):
        """Whether J(k) <= the cost of the warm-start candidate (3.9), Remark 3.3 (None: not compared)."""
        if not self._iv(E.IV_HAS_JC) or self.flag:
            return None
        Jc = float(self._s[E.SC_JC])
        return bool(self._s[E.SC_J] <= Jc + self._s[E.SC_COST_TOL] * max(1.0, abs(Jc)))

    @property
    def time_build_s(self):
        """Thread CPU time of the prediction build (scheduling, A(rho), B(rho), H, g)."""
        return self.build_s

    @property
    def build_s(self):
        """Thread CPU time of the prediction build (scheduling, A(rho), B(rho), H, g of (3.7)), s."""
        if self._iv(E.IV_TIMED) or self._lay["kernel"] != "numba":
            return self._phase(E.SC_BUILD)
        return self._elapsed - self.solve_s       # no clock inside compiled code

    @property
    def info(self):
        """Solver details: elapsed_s, constraint_violation, qp_iterations, terminal_multiplier and more."""
        if self._info is None:
            self._info = {"elapsed_s": self._elapsed, "constraint_violation": float(self._s[E.SC_CVIOL]),
                          "qp_iterations": self._iv(E.IV_QP_ITERS), "terminal_multiplier": float(self._s[E.SC_MU]),
                          "terminal_qp_iterations": self._iv(E.IV_TERM_ITERS)}
        return self._info

    def __repr__(self):
        return (f"StepResult(u={self.u!r}, cost={self.cost:.6g}, iterations={self.iterations}, "
                f"flag={self.flag!r})")


class Controller:
    """qLMPC (Figure 3.1a) of a state-space quasi-LPV model, certified when built from a certificate.

    A controller built without a verified certificate runs uncertified and says so in
    :attr:`status`.  Its :meth:`step` never raises on a numerical failure: it applies a
    fallback and flags the step.

    Parameters
    ----------
    model : StateSpaceModel
        A state-space qLPV model (3.1) with Q, R and input bounds.
    horizon : int
        The prediction horizon N >= 1.
    terminal : Terminal, optional
        Terminal ingredients (weight P(rho), controller F(rho), set W(rho)); None: the weight
        ``P`` or the model's cost P (else Q), no terminal set.  Not with ``certificate``.
    iterations : int, optional
        qLMPC iterations (QPs) per step, >= 1.
    tol : float, optional
        Stop the iterations when max |X^l - X^{l-1}| <= tol.
    terminal_constraint : bool, optional
        False keeps the terminal cost and drops the set (Section 3.5.2; uncertified).
    P : array_like, shape (n, n), optional
        Terminal weight when there are no terminal ingredients.
    state_constraints : sequence of StateConstraint, optional
        State constraints (3.21)/(3.22).
    use_state_bounds : bool, optional
        Add the model's finite state bounds as a box constraint.
    certificate : VerifiedCertificate, optional
        A verified certificate of this model; its terminal ingredients are used.
    soc_margin : float, optional
        The active terminal set is solved to the radius (1 - soc_margin).
    cost_tol : float, optional
        Relative tolerance of the candidate-cost monitor.
    backend : {None, "numpy", "numba"}, optional
        The engine (:func:`select_backend`).
    qp : {"auto", "daqp"}, optional
        "auto": the compiled engine's own box-QP solver (DAQP for the numpy engine); "daqp":
        DAQP always.

    Raises
    ------
    ControllerError
        On a non-state-space model, bad horizon (also one whose workspace would exceed
        MAX_WORKSPACE_BYTES), iterations or qp, ``soc_margin`` outside [0, 1), a ``cost_tol``
        that is NaN or negative, a certificate that is not a VerifiedCertificate of this model,
        or both ``terminal`` and ``certificate``.
    CertificateRefused
        If the certificate's terminal ingredients are unusable.
    BackendUnavailable
        If an explicitly requested compiled engine cannot be used.
    """

    def __init__(self, model, horizon, *, terminal=None, iterations=2, tol=1e-6,
                 terminal_constraint=True, P=None, state_constraints=(), use_state_bounds=True,
                 certificate=None, soc_margin=1e-7, cost_tol=1e-6, backend=None, qp="auto"):
        if getattr(model, "type", "state-space") != "state-space":
            raise ControllerError(f"the runtime runs state-space models; {model.name} is {model.type}")
        if not (isinstance(horizon, (int, np.integer)) and horizon >= 1):
            raise ControllerError(f"horizon must be a positive integer, got {horizon!r}")
        if not (isinstance(iterations, (int, np.integer)) and iterations >= 1):
            raise ControllerError(f"iterations must be a positive integer, got {iterations!r}")
        _check_size(int(horizon), model.n, model.m)
        if qp not in ("auto", "daqp"):
            raise ControllerError(f"qp must be 'auto' or 'daqp', got {qp!r}")
        self.verified = _require_verified(certificate, model)
        if self.verified is not None:
            if terminal is not None:
                raise ControllerError("give terminal ingredients or a certificate, not both: a certificate's "
                                      "controller uses the certificate's own terminal ingredients")
            terminal = _terminal_of(self.verified, model)
        self.derived_note = None
        self.model = model
        self.N = int(horizon)
        self._L, self._tol = int(iterations), float(tol)
        self.n, self.m, self.n_rho = model.n, model.m, model.n_rho
        self.Q = np.asarray(model.Q, float)
        self.R = np.asarray(model.R, float)
        self.terminal = terminal
        self.P_fixed = None
        if terminal is None:
            Pc = P if P is not None else (model.P_cost if model.P_cost is not None else model.Q)
            self.P_fixed = np.ascontiguousarray(Pc, float)
        self.use_terminal_set = bool(terminal_constraint and terminal is not None and terminal.has_set)
        # what the run files record of the certificate: {path, sha256, method, status, verification} or None
        self.certificate = None if self.verified is None else certificate_info(self.verified)
        self.soc_margin, self.cost_tol = _margin_and_tol(soc_margin, cost_tol)
        ib = np.asarray(model.input_bounds, float)
        self.u_lo, self.u_hi = ib[:, 0].copy(), ib[:, 1].copy()
        self.lb = np.tile(self.u_lo, self.N)
        self.ub = np.tile(self.u_hi, self.N)
        self.box = BoxQP(self.N * self.m, self.lb, self.ub)
        self.soc = SOCSolver(self.N * self.m, self.lb, self.ub, margin=self.soc_margin)
        self.Rhat2 = pred.block_diag_R(self.R, self.N)
        self.constraints = [c for c in state_constraints]
        if use_state_bounds:
            sb = StateConstraint.box(model.state_bounds[:, 0], model.state_bounds[:, 1])
            if sb is not None:
                self.constraints.append(sb)
        self._options = dict(terminal=None if self.verified is not None else terminal, iterations=iterations, tol=tol,
                             terminal_constraint=terminal_constraint, P=P, state_constraints=state_constraints,
                             use_state_bounds=use_state_bounds, certificate=self.verified,
                             soc_margin=soc_margin, cost_tol=cost_tol, backend=backend, qp=qp)
        self.kernel = _make_kernel(model, backend)
        self.pbox = np.asarray(model.parameter_set, float).reshape(-1, 2)
        self._workspace(qp)
        self._kref = None
        self._kernel_checks_x = False
        self._direct = None
        if self.kernel.name == "numba":
            from ._numba import CompiledEngine
            self.engine = CompiledEngine(self.kernel, self.ws, self._terminal_into)
            self._fast = self.engine.fast
            if self.engine.direct is not None:                   # (engine, kernel, args, snapshot size)
                self._direct = (self.engine,) + self.engine.direct
            self._kernel_checks_x = True
        else:
            self.engine = NumpyEngine(self.kernel, self.ws, self._terminal_into)
            self.engine.need_gamma = bool(self.constraints)      # Gamma only for state-constraint rows
            self._fast = self.engine.fast
            self._kernel_checks_x = True             # NumpyEngine.fast returns FAIL for a state not finite
        ws = self.ws
        self._lay = _result_layout(ws)
        self._lay["kernel"] = self.kernel.name
        self._ibad = ws.n_result + E.IV_BAD_U
        self._xshape = (self.n,)
        self.reset()

    # iterations and tolerance (also changed temporarily by feasible_at) live in the workspace
    @property
    def L(self):
        """The number of qLMPC iterations per step (settable)."""
        return self._L

    @L.setter
    def L(self, value):
        """Set the number of qLMPC iterations per step."""
        self._L = int(value)
        self.ws.iv[E.IV_L] = self._L

    @property
    def tol(self):
        """The iteration tolerance on max |X^l - X^(l-1)| (settable)."""
        return self._tol

    @tol.setter
    def tol(self, value):
        """Set the iteration tolerance."""
        self._tol = float(value)
        self.ws.sc[E.SC_TOL] = self._tol

    def _workspace(self, qp):
        ws = self.ws = E.Workspace(self.N, self.n, self.m, self.n_rho)
        ws.Q[:] = self.Q
        ws.R[:] = self.R
        ws.ulo[:] = self.u_lo
        ws.uhi[:] = self.u_hi
        ws.lb[:] = self.lb
        ws.ub[:] = self.ub
        ws.pbox[:] = self.pbox
        iv, sc = ws.iv, ws.sc
        iv[E.IV_L] = self._L
        sc[E.SC_TOL] = self._tol
        term = self.terminal
        iv[E.IV_CONST_TERM] = int(term is None or term._fixed is not None)
        iv[E.IV_HAS_F] = int(term is not None)
        iv[E.IV_HAS_W] = int(term is not None and term.has_set)
        iv[E.IV_USE_SET] = int(self.use_terminal_set)
        iv[E.IV_EXTERNAL_QP] = int(bool(self.constraints) or qp == "daqp" or self.kernel.name != "numba")
        iv[E.IV_QP_MAXIT] = 10 * self.N * self.m + 50
        sc[E.SC_COST_TOL] = self.cost_tol
        sc[E.SC_R2] = (1.0 - self.soc_margin) ** 2        # the active terminal set is solved to this radius
        sc[E.SC_ACT_TOL] = 1e-9 * max(1.0, float(np.max(np.abs(np.concatenate(
            [self.lb[np.isfinite(self.lb)], self.ub[np.isfinite(self.ub)], [1.0]])))))
        if term is None:
            ws.P[:] = self.P_fixed
        elif iv[E.IV_CONST_TERM]:
            self._terminal_into(None)
            ws.Fc[:] = ws.F
        else:
            self._terminal_into(np.zeros(self.n_rho))      # Fc for the first candidate: unused
            ws.Fc[:] = ws.F
        return ws

    def _terminal_into(self, rho, F_only=False):
        """P, F, W (and W's Cholesky factor) of the terminal ingredients at rho, into the
        workspace; ``F_only``: F(rho) as the next candidate's terminal controller."""
        try:
            d = self.terminal.at(rho)
        except Exception:             # outside P the ingredients may not be definite (W(rho) not PD)
            rc = np.clip(rho, self.pbox[:, 0], self.pbox[:, 1])
            d = self.terminal.at(rc)  # raises again for a non-finite rho: the step falls back
            self._term_note = "terminal ingredients evaluated at rho clipped into P (rho outside P)"
        ws = self.ws
        if F_only:
            ws.Fc[:] = d["F"]
            return
        ws.P[:] = d["P"]
        self._kref = None                 # the (P, xs, us) copies of kkt_residual are stale
        ws.F[:] = d["F"]
        if d["W"] is not None:
            ws.W[:] = d["W"]
            ws.Lw[:] = d["L"]

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_certificate(cls, source, horizon=None, iterations=2, grid=None, prove=True, **options):
        """The certified controller of a verified certificate, or of a certificate path verified now.

        Parameters
        ----------
        source : VerifiedCertificate or str or path-like
            A state-space terminal-ingredient certificate.
        horizon : int, optional
            The horizon N (default: the certificate's settings, else the model's default, else 20).
        iterations : int, optional
            qLMPC iterations per step.
        grid : int, optional
            Grid of the verification of a path.
        prove : bool, optional
            False: the grid check only (no proof over the box).
        **options
            Other options of :class:`Controller` (not ``terminal``).

        Returns
        -------
        Controller
            The certified controller.

        Raises
        ------
        CertificateRefused
            If anything fails (reading, verification, not a state-space certificate).
        ControllerError
            On bad options.
        """
        verified = load_verified(source, grid=grid, prove=prove,
                                 accept=lambda c: None if c.model.type == "state-space" else
                                 f"not a state-space certificate ({c.method}): use lpvcert.runtime.controller_for")
        if horizon is None:
            horizon = int(verified.certificate.settings.get("horizon")
                          or verified.model.synthesis_defaults.get("horizon", 20))
        return cls(verified.model, horizon, iterations=iterations, certificate=verified, **options)

    @classmethod
    def uncertified(cls, model, horizon, **options):
        """Terminal-constraint-free qLMPC (Section 3.5.2); always uncertified.

        Parameters
        ----------
        model : StateSpaceModel
            The model.
        horizon : int
            The horizon N.
        **options
            Options of :class:`Controller`, e.g. user-given ``terminal`` ingredients
            (``terminal_constraint`` defaults to False).

        Returns
        -------
        Controller
            The uncertified controller.

        Raises
        ------
        ControllerError
            On bad options.
        """
        options.setdefault("terminal_constraint", False)
        return cls(model, horizon, **options)

    def with_horizon(self, horizon, **changes):
        """The same controller with another horizon or settings, without re-verification.

        It stays certified only for changes its method's guarantee covers (horizon, iterations,
        tolerance, backend for terminal-ingredient methods); any other change (terminal
        ingredients, weights, bounds) gives an uncertified controller that says why.

        Parameters
        ----------
        horizon : int
            The new horizon N.
        **changes
            Constructor options to change.

        Returns
        -------
        Controller
            A new controller (this one is unchanged).

        Raises
        ------
        ControllerError
            On bad options.
        """
        opts, note = derive_options(self.verified, self._options, changes)
        if opts.get("certificate") is None and opts.get("terminal") is None:
            opts["terminal"] = self.terminal
        ctrl = Controller(self.model, horizon, **opts)
        ctrl.derived_note = note or self.derived_note if opts.get("certificate") is None else None
        return ctrl

    # ------------------------------------------------------------------ status
    @property
    def certified(self):
        """Whether the controller runs what a verified certificate covers (terminal constraint on)."""
        return self.certificate is not None and self.use_terminal_set

    @property
    def status(self):
        """What the controller is, in every output (uncertified ones say why).

        A dict: certified, message, certificate (sha256 or None), verdict, terminal_constraint,
        horizon, iterations, kernel.
        """
        if self.certified:
            msg = (f"certified ({self.verified.status}): {self.certificate['method']} certificate "
                   f"{self.certificate['sha256'][:12]}..., verified {self.verified.checked}; "
                   "terminal constraint enforced exactly")
        elif self.derived_note:
            msg = f"UNCERTIFIED: {self.derived_note}"
        elif self.certificate is not None:
            msg = "uncertified: certificate loaded but the terminal constraint is off (Section 3.5.2)"
        elif self.terminal is not None and self.use_terminal_set:
            msg = "uncertified: user-given terminal ingredients (no certificate)"
        else:
            msg = "uncertified: no terminal constraint (Section 3.5.2)"
        return {"certified": self.certified, "message": msg,
                "certificate": None if self.certificate is None else self.certificate["sha256"],
                "verdict": None if not self.certified else self.verified.status,
                "terminal_constraint": self.use_terminal_set, "horizon": self.N, "iterations": self.L,
                "kernel": self.kernel.name}

    # ------------------------------------------------------------------ state
    def reset(self):
        """Forget the previous step: the next step starts cold and the cost monitor restarts."""
        ws = self.ws
        ws.iv[E.IV_HAVE_PREV] = 0     # no previous solution: the next step starts cold
        ws.iv[E.IV_HAVE_J] = 0        # no previous cost: the cost monitor restarts
        self._ref = None              # the reference (xs, us) of the last step, or None
        ws.xs[:] = 0.0
        ws.us[:] = 0.0
        self._kref = None

    # ------------------------------------------------------------------ pieces (analysis, tests)
    def _terminal_at(self, rho_N):
        if self.terminal is None:
            return {"P": self.P_fixed, "F": None, "W": None, "L": None}
        return self.terminal.at(rho_N)

    def _terminal_input(self, xN, term, xs, us):
        F = term["F"]
        if F is None:
            return (np.zeros(self.m) if us is None else us.copy())
        d = xN if xs is None else xN - xs
        u = F @ d
        return u if us is None else u + us

    def _schedule(self, x, X, U, uN):
        """P = varrho([x; X[:-1]], U) (N, n_rho) and rho_N = varrho(x_N, u_N)."""
        Xall = np.vstack([x[None, :], X])
        Uall = np.vstack([U, uN[None, :]])
        rho_all = self.kernel.schedule(Xall, Uall)
        return rho_all[:-1], rho_all[-1]

    def _candidate(self, x, xs, us):
        """(U, X, u_N) of the warm start (Remark 3.3, (3.9)), or a constant guess at k = 0."""
        ws = self.ws
        if not ws.iv[E.IV_HAVE_PREV]:
            u0 = np.zeros(self.m) if us is None else np.clip(us, self.u_lo, self.u_hi)
            return np.tile(u0, (self.N, 1)), np.tile(x, (self.N, 1)), u0.copy()
        U = np.vstack([ws.Up[1:], ws.uNp[None, :]])
        X = np.vstack([ws.Xp[1:], ws.xN1p[None, :]])
        uN = np.clip(self._terminal_input(ws.xN1p, self._terminal_at(ws.rN1p), xs, us), self.u_lo, self.u_hi)
        return U, X, uN

    # ------------------------------------------------------------------ one step
    def step(self, x, xs=None, us=None):
        """One controller step at the measured state x (Figure 3.1a, warm start (3.9)).

        The returned ``u`` is finite and within the input bounds for every state (nan, inf,
        huge, far outside the box): a numerical failure anywhere ends in a flagged fallback
        (the candidate (3.9), or an emergency input), never in an exception.  Times are thread
        CPU time.

        Parameters
        ----------
        x : array_like, shape (n,)
            The measured state.
        xs : array_like, shape (n,), optional
            Steady state to track (3.20); None: the origin.
        us : array_like, shape (m,), optional
            Steady-state input (3.20); None: zero.

        Returns
        -------
        StepResult
            The applied input, the prediction and the monitors; ``flag`` says why the step fell
            back ("" when it did not).

        Raises
        ------
        ControllerError
            Only if ``x`` cannot be read as n numbers.
        """
        t_start = thread_time()
        try:
            # a read-only array (np.frombuffer, a shared or memory-mapped buffer) is another numba
            # type: the compiled step has no signature for it and every step failed (TypeError,
            # flagged fallback), so it is copied like any array that is not float64 and contiguous
            if (type(x) is not np.ndarray or x.dtype is not _F64 or not x.flags.c_contiguous
                    or not x.flags.writeable):
                x = np.array(_floats(x), dtype=float, order="C")
            if x.shape != self._xshape:
                x = x.reshape(self.n)
        except (TypeError, ValueError) as exc:
            raise ControllerError(f"step: the state must be {self.n} numbers ({exc})") from None
        self._new_target = False
        if xs is not None or us is not None or self._ref is not None:
            self._reference(xs, us)
        self._term_note = ""
        # the compiled kernel checks x itself (returns FAIL before any work when x is not finite)
        if not self._kernel_checks_x and np.count_nonzero(np.isfinite(x)) != self.n:
            snap = None
        else:
            try:
                d = self._direct
                if d is not None and d[0] is self.engine:   # the whole step in one compiled call
                    snap = _empty(d[3])
                    code = d[1](*d[2], x, snap)
                else:
                    snap = self._fast(x)              # the whole step when nothing needs Python
                    code = snap[-1]
                if code:
                    if code == E.FAIL and not np.isfinite(x).all():
                        snap = None
                    else:
                        flag = self._complete(int(code))
                        snap = self.ws.snapshot()
                else:
                    flag = ""
            except Exception as exc:                  # any numerical failure: flagged, never raised
                flag = self._safe_fallback(f"step failed ({_one_line(exc)})")
                snap = self.ws.snapshot()
        if snap is None:
            self.ws.x[:] = x
            flag = self._emergency("state not finite")
            snap = self.ws.snapshot()
        if snap[self._ibad]:
            flag = (flag + "; " if flag else "") + "non-finite input replaced"
        if self._term_note:
            flag = (flag + "; " if flag else "") + self._term_note
        kr = self._kref
        if kr is None:                                # P, xs, us as of this step (copied when they change)
            ws = self.ws
            kr = self._kref = (ws.P.copy(), ws.xs.copy(), ws.us.copy())
        kkt = (self, x.copy()) + kr                   # what kkt_residual needs
        return StepResult(snap, flag, self._lay, thread_time() - t_start, kkt)

    def _reference(self, xs, us):
        ws = self.ws
        self._kref = None
        if xs is None and us is None:
            if self._ref is not None:                # back to regulation: a new target too
                ws.iv[E.IV_HAVE_J] = 0
                self._new_target = True
            self._ref = None
            ws.xs[:] = 0.0
            ws.us[:] = 0.0
            return
        # copies, never views of the caller's arrays: a caller that writes its next target into
        # the same array would otherwise change the kept reference too, and the new target was
        # taken for the old one (the cost monitor did not restart and reported a false decrease
        # failure)
        try:
            xs = None if xs is None else np.array(_floats(xs)).reshape(self.n)
            us = None if us is None else np.array(_floats(us)).reshape(self.m)
        except (TypeError, ValueError) as exc:
            raise ControllerError(f"step: the target must be xs of {self.n} and us of {self.m} numbers ({exc})") from None
        ref = (xs, us)
        # a new target (regulation, i.e. no reference, to a target included: the previous cost
        # was of another problem, and comparing them gave a false decrease failure)
        if self._ref is None or not _same_ref(ref, self._ref):
            ws.iv[E.IV_HAVE_J] = 0                   # a new target: the cost monitor restarts
            self._new_target = True
        self._ref = ref
        ws.xs[:] = 0.0 if xs is None else xs
        ws.us[:] = 0.0 if us is None else us

    def _complete(self, code):
        """The parts of a step that run in Python: the external box QP (DAQP), the exact
        terminal QP when the compiled one did not finish it (multiplier search over DAQP
        solves, then Clarabel's conic solve), and the safety fallback.  Returns the flag."""
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        run = self.engine.run
        while True:
            if code == E.DONE:
                return ""
            if code == E.FAIL:
                return self._safe_fallback("qp failed (non-finite solution)")
            t0 = thread_time()
            C = d = None
            if self.constraints:
                C, d = stack_rows(self.constraints, ws.X, ws.free, ws.Gam)
            if not (np.isfinite(ws.g).all() and np.isfinite(ws.H).all()
                    and (C is None or (np.isfinite(C).all() and np.isfinite(d).all()))):
                return self._safe_fallback("qp data not finite")
            U0 = None                                # the box QP's optimum (the terminal QP starts there)
            if code == E.NEED_QP:
                Unew, status = self.box.solve(ws.H, ws.g, C, d, warm=ws.act)
                U0 = Unew
                if Unew is None or not np.isfinite(Unew).all():
                    return self._safe_fallback(f"qp failed ({status if Unew is None else 'non-finite solution'})")
                iv[E.IV_ACTIVE] = 0
                if self.use_terminal_set:
                    dN = ws.free[-1] + ws.GN @ Unew - ws.xs
                    if not (dN @ ws.W @ dN <= 1.0):
                        code = E.NEED_SOC
            t1 = thread_time()
            sc[E.SC_SOLVE] += t1 - t0
            if code == E.NEED_SOC:                   # the terminal constraint is active
                Unew, status = self._terminal_qp(C, d, U0)
                sc[E.SC_TERM] += thread_time() - t1
                if Unew is None:
                    return self._safe_fallback(f"qp failed ({status})")
                iv[E.IV_ACTIVE] = 1
            ws.Unew[:] = Unew
            code = run(E.POST)
            if code == E.DONE and self.constraints:
                sc[E.SC_CVIOL] = violation(self.constraints, ws.X)

    def _terminal_qp(self, C, d, U0=None):
        """The QP with the active terminal ellipsoid: the exact multiplier homotopy from the box
        QP's optimum U0 (box-only QPs), else the multiplier search over warm-started DAQP
        solves (lpvcert.runtime.qp.terminal_qp), Clarabel's conic solve if both fail."""
        from .qp import terminal_qp

        ws = self.ws
        box = self.box
        nv = self.N * self.m

        def box_solve(Hm, gm):
            U, status = box.solve(Hm, gm, C, d, warm=None)
            if U is None or not np.isfinite(U).all():
                return None, None, status
            free = None if box.sense is None else (box.sense[:nv] == 0)
            return U, free, status

        c = ws.free[-1] - ws.xs
        U, mu, status = terminal_qp(ws.H, ws.g, ws.W, c, ws.GN, float(ws.sc[E.SC_R2]), box_solve,
                                    box=None if C is not None else (self.lb, self.ub, U0))
        if U is not None:
            U = np.clip(U, self.lb, self.ub)
            dN = c + ws.GN @ U
            if dN @ ws.W @ dN <= 1.0:
                ws.sc[E.SC_MU] = mu
                return U, "optimal"
        U, status2 = self.soc.solve(ws.H, ws.g, ws.Lw, c, ws.GN, C, d)
        return U, (status2 if U is None else "optimal")

    def _fallback(self, why):
        """Apply the candidate (shifted sequence + terminal controller, Remark 3.3) and finish
        the step with it (pure numpy; rare).  Returns the flag."""
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        if not iv[E.IV_HAVE_PREV]:
            what = "no previous solution at k = 0: applied the clipped steady-state input"
        elif self.certified:
            what = "applied the certified feasible candidate (shifted sequence + terminal controller)"
        else:
            what = "applied the shifted previous sequence (uncertified)"
        x = ws.x
        U = np.clip(np.nan_to_num(ws.Uc, nan=0.0), self.u_lo, self.u_hi)
        uN = np.clip(np.nan_to_num(ws.uNc, nan=0.0), self.u_lo, self.u_hi)
        X, rho, rho_N, A, B = self._simulate(x, U, uN)
        try:
            P = self._terminal_at(rho_N)["P"]
        except Exception:                     # outside the box W(rho) may not be definite
            P = self._terminal_at(np.clip(rho_N, self.pbox[:, 0], self.pbox[:, 1]))["P"]
        sc[E.SC_J] = pred.cost(x, X, U, self.Q, self.R, P, ws.xs, ws.us)
        sc[E.SC_DELTA] = np.nan
        ws.U[:] = U
        ws.X[:] = X
        ws.uN[:] = uN
        ws.rho[:-1] = rho
        ws.rho[-1] = rho_N
        iv[E.IV_ACTIVE] = 0
        iv[E.IV_HAS_JC] = 0
        ws.active_set(U.ravel(), sc[E.SC_ACT_TOL])
        const = iv[E.IV_CONST_TERM]
        E.finish(ws, self.kernel, None if const else self._terminal_into)
        if not const:
            self._terminal_into(ws.rhoN1, F_only=True)
        if self.constraints:
            sc[E.SC_CVIOL] = violation(self.constraints, ws.X)
        return f"{why}; {what}"

    def _simulate(self, x, U, uN):
        """The qLPV model x_{i+1} = A(varrho(x_i, u_i)) x_i + B(.) u_i simulated from the measured
        state along U (one point at a time: the candidate's own prediction, not the stale shifted
        one, which after a wild state would keep scheduling A(rho) far outside P).

        Returns X (N, n), the scheduling of the steps (N, n_rho), rho_N = varrho(x_N, u_N), and
        A, B of the steps."""
        N = self.N
        X = np.empty((N, self.n))
        rho = np.empty((N, self.pbox.shape[0]))
        A = np.empty((N, self.n, self.n))
        B = np.empty((N, self.n, self.m))
        xi = x
        for i in range(N):
            rho[i] = self.kernel.schedule(xi[None, :], U[i][None, :])[0]
            Ai, Bi = self.kernel.AB(rho[i][None, :])
            A[i], B[i] = Ai[0], Bi[0]
            xi = X[i] = A[i] @ xi + B[i] @ U[i]
        rho_N = self.kernel.schedule(X[-1][None, :], uN[None, :])[0]
        return X, rho, rho_N, A, B

    def _safe_fallback(self, why):
        """:meth:`_fallback`, and if even that fails numerically, :meth:`_emergency`."""
        try:
            with np.errstate(all="ignore"):
                return self._fallback(why)
        except Exception as exc:
            return self._emergency(f"{why}; fallback failed ({_one_line(exc)})")

    def _emergency(self, why):
        """The last resort of a step that cannot be computed (state not finite, or the fallback
        failed): the shifted previous input (the candidate's first input) when it is finite,
        else the steady-state input (0 for regulation), clipped into the bounds; no prediction
        (nan), the next step starts cold.  Returns the flag."""
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        with np.errstate(all="ignore"):
            u, what = None, "applied the clipped steady-state input"
            if iv[E.IV_HAVE_PREV]:
                cand = ws.Up[1] if self.N > 1 else ws.uNp
                if np.isfinite(cand).all():
                    u, what = cand.copy(), "applied the shifted previous input"
            if u is None:
                u = ws.us.copy() if np.isfinite(ws.us).all() else np.zeros(self.m)
            u = np.clip(u, self.u_lo, self.u_hi)
            if not np.isfinite(u).all():
                u = np.clip(np.zeros(self.m), self.u_lo, self.u_hi)
            ws.u[:] = u
            ws.U[:] = u
            ws.X[:] = np.nan
            ws.rho[:] = np.nan
            ws.rhoN[:] = np.nan
            for k in (E.SC_J, E.SC_DELTA, E.SC_TVAL, E.SC_MARGIN, E.SC_MISMATCH):
                sc[k] = np.nan
            dx, du = ws.x - ws.xs, u - ws.us
            sc[E.SC_STAGE] = float(dx @ ws.Q @ dx + du @ ws.R @ du)
            for k in (E.IV_USED, E.IV_ACTIVE, E.IV_HAS_JC, E.IV_IN_P, E.IV_BAD_U):
                iv[k] = 0
            iv[E.IV_RHO_OUT] = -1               # no prediction: nothing was checked
            iv[E.IV_RHO_FIRST] = -1
            iv[E.IV_COST_OK] = -1
            iv[E.IV_HAVE_PREV] = 0              # nothing to warm-start from: the next step starts cold
            iv[E.IV_HAVE_J] = 0                 # and the cost monitor restarts
        return f"{why}; {what} (emergency: no prediction)"

    # ------------------------------------------------------------------ analysis helpers
    def feasible_at(self, x0, iterations=20, tol=1e-9):
        """Whether the problem is feasible at x0 (k = 0) after iterating the scheduling to convergence.

        The controller is reset before and after; feasible means an unflagged step, x_N in the
        terminal set (if any) and a converged scheduling.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The initial state.
        iterations : int, optional
            qLMPC iterations for this step.
        tol : float, optional
            Iteration tolerance for this step.

        Returns
        -------
        feasible : bool
            Whether the step is feasible.
        result : StepResult
            The step.
        """
        L, t = self.L, self.tol
        self.L, self.tol = iterations, tol
        self.reset()
        try:
            r = self.step(x0)
        finally:
            self.L, self.tol = L, t
            self.reset()
        feasible = (not r.flag) and (r.terminal_ok is not False) and r.delta <= max(1e-6, 1e3 * tol)
        return feasible, r


def _result_layout(ws):
    """Where each result field of a step lies in its snapshot: name -> (start, end, shape, or
    None for a vector read as it is), and "n_result" (where the integer state begins)."""
    lay = {}
    for name in E.FLOAT_FIELDS[:E.N_RESULT]:
        a = getattr(ws, name)
        o = ws.offsets[name]
        lay[name] = (o, o + a.size, None if a.ndim == 1 else a.shape)
    lay["n_result"] = ws.n_result
    return lay


def _floats(x):
    """``np.asarray(x, float)``, except that a number beyond the float range is +-inf (as
    float('1e400') is): np.asarray raises OverflowError on a Python int like 10**400, which
    every controller's step let through (a step never raises on a number; the state is then not
    finite and the step falls back, flagged).  Anything that is no number still raises
    TypeError or ValueError."""
    try:
        return np.asarray(x, dtype=float)
    except OverflowError:
        obj = np.asarray(x, dtype=object)
        out = np.empty(obj.shape)
        for i, v in enumerate(obj.flat):
            try:
                out.flat[i] = float(v)
            except OverflowError:
                out.flat[i] = np.inf if v > 0 else -np.inf
        return out


MAX_WORKSPACE_BYTES = 2 << 30
"""The largest per-controller workspace the runtime allocates (bounded memory by construction:
a horizon that needs more is refused before anything is allocated)."""


def _check_size(N, n, m, what="horizon", error=None):
    """Refuse (``error``, ControllerError by default) a horizon whose workspace would exceed
    MAX_WORKSPACE_BYTES: the condensed QP (3.7) holds about four (N m) x (N m) matrices (H, its
    factor, the QP's and the monitors' copies) and Gamma, (N n) x (N m), in float64."""
    Nm = N * m
    need = 8.0 * (4.0 * Nm * Nm + float(N) * n * Nm + 64.0 * N * (n + m) * (n + m))
    if need > MAX_WORKSPACE_BYTES:
        raise (error or ControllerError)(
            f"{what} {N} needs a workspace of about {need / 2**30:.1f} GiB (N m = {Nm} inputs in the "
            f"condensed QP); the runtime allocates at most {MAX_WORKSPACE_BYTES / 2**30:.0f} GiB per controller")


def _margin_and_tol(soc_margin, cost_tol):
    """(soc_margin, cost_tol) as floats, or ControllerError.  The active terminal set is solved
    to the radius (1 - soc_margin): a margin outside [0, 1) (NaN, negative, >= 1) solved it to a
    radius outside the certified set or to 0 (every such step fell back, 1.0 through a
    ZeroDivisionError in the conic fallback); a cost tolerance that is NaN or negative makes
    the cost monitor meaningless."""
    try:
        sm, ct = float(soc_margin), float(cost_tol)
    except (TypeError, ValueError):
        raise ControllerError(f"soc_margin and cost_tol must be numbers, got {soc_margin!r}, {cost_tol!r}") from None
    if not 0.0 <= sm < 1.0:
        raise ControllerError(f"soc_margin must be in [0, 1) (the terminal set is solved to the radius 1 - "
                              f"soc_margin), got {soc_margin!r}")
    if not ct >= 0.0:
        raise ControllerError(f"cost_tol must be >= 0, got {cost_tol!r}")
    return sm, ct


def _one_line(exc):
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


def _same_ref(a, b):
    for p, q in zip(a, b):
        if (p is None) != (q is None) or (p is not None and not np.array_equal(p, q)):
            return False
    return True


def _rollout(A, B, x, U):
    return E.rollout(A, B, x, U)


class BackendUnavailable(ControllerError):
    """The compiled engine was asked for but cannot be used.

    Raised for ``backend="numba"`` or LPVCERT_KERNEL=numba; the message says why in one line.
    """


BACKENDS = ("numpy", "numba")


def select_backend(requested=None):
    """The engine a controller runs: "numpy" or "numba".

    Parameters
    ----------
    requested : {None, "numpy", "numba"}, optional
        None: LPVCERT_KERNEL if set, else "numba" when numba imports, else "numpy".

    Returns
    -------
    str
        The backend's name.

    Raises
    ------
    ControllerError
        On an unknown backend name.
    BackendUnavailable
        If "numba" is requested explicitly and numba cannot be imported (never a silent
        fall-back).
    """
    explicit = requested is not None
    if requested is None:
        requested = os.environ.get("LPVCERT_KERNEL") or None
        explicit = requested is not None
    if requested is None:
        from ._numba import numba_available
        return "numba" if numba_available() else "numpy"
    if requested not in BACKENDS:
        raise ControllerError(f"unknown kernel backend {requested!r} (numpy, numba)")
    if requested == "numba":
        from ._numba import numba_available, numba_import_error
        if not numba_available():
            raise BackendUnavailable(f"backend 'numba' requested but numba cannot be imported "
                                     f"({numba_import_error()}); install numba or use backend 'numpy'")
    return requested


def _make_kernel(model, backend):
    """The kernel of :func:`select_backend`'s choice; an explicitly requested compiled kernel
    that cannot be built raises :class:`BackendUnavailable`, the default one falls back to
    numpy with a one-line notice on stderr."""
    explicit = backend is not None or bool(os.environ.get("LPVCERT_KERNEL"))
    name = select_backend(backend)
    if name == "numba":
        from ._numba import NumbaKernel
        k = NumbaKernel(model)
        if k.exact:
            return k
        why = getattr(k, "error", "unknown error")
        if explicit:
            raise BackendUnavailable(f"backend 'numba': the compiled kernel of {model.name} is unusable ({why})")
        import sys
        print(f"lpvcert: compiled kernel unusable for {model.name} ({why}); running the numpy engine",
              file=sys.stderr)
    return NumpyKernel(model)


class NumpyKernel(ModelKernel):
    """The pure-numpy path: A(rho), B(rho), condensing by doubling, H and g by (3.7)."""

    name = "numpy"

    def build(self, rho, x0, Q, R, P, xs, us, Rhat2=None):
        """The QP data of (3.5)/(3.7) for the scheduling rho.

        Parameters
        ----------
        rho : ndarray, shape (N, n_rho)
            The scheduling sequence P^l.
        x0 : ndarray, shape (n,)
            The current state.
        Q, R, P : ndarray
            Stage weights (n, n), (m, m) and terminal weight (n, n).
        xs : ndarray, shape (n,)
            Steady state (3.20).
        us : ndarray, shape (m,)
            Steady-state input (3.20).
        Rhat2 : ndarray, shape (N m, N m), optional
            The block-diagonal 2 (I_N kron R), if precomputed.

        Returns
        -------
        H : ndarray, shape (N m, N m)
            The Hessian of (3.7).
        g : ndarray, shape (N m,)
            The gradient of (3.7).
        c : float
            The constant term of the cost.
        free : ndarray, shape (N, n)
            The free response Phi x0.
        Gamma : ndarray, shape (N n, N m)
            The input-to-state matrix of (3.5).
        """
        A, B = self.AB(rho)
        Phi, Gamma = pred.condense(A, B)
        H, g, c, free = pred.qp_matrices(Phi, Gamma, x0, Q, R, P, xs, us, Rhat2)
        return H, g, c, free, Gamma


class NumpyEngine(E.NumpyEngine):
    """The pure-numpy engine of a step (lpvcert.runtime.engine.NumpyEngine)."""
    pass
