"""Input-output qLMPC (Chapter 5): the online controller of an IO quasi-LPV model with the
certified terminal ingredients of Theorem 5.1 / (5.19), and its closed loop.

numpy, scipy and the runtime's QP solvers only (DAQP box QP, Clarabel for the exact terminal
ellipsoid, lpvcert.runtime.qp); never cvxpy or lpvcert.synthesis.

The model (lpvcert.model.io, DESIGN.md):  A0 y(t) = sum_i A_i y(t-i) + sum_j B_j u(t-j), the
coefficients at rho_t = varrho(x(t)), x(t) = [y(t-1); ...; y(t-ndy); u(t-1); ...; u(t-ndu)] the
latent state (5.14); x(t+1) = A_hat(rho_t) x(t) + B_hat u(t).

Prediction (5.10)-(5.11).  At step k the measured y(k), the past y(k-1..), u(k-1..) and the
decision U = [u(k); ...; u(k+N-1)] give Y = [y(k+1); ...; y(k+N)] from

    A_f(P) Y = A_p(P) Y_p + B_p(P) U_p + B_f(P) U,     Y = f_y + Gamma U,

P = (rho_k, ..., rho_{k+N-1}), rho_{k+t} the parameter of the equation for y(k+t+1), i.e.
varrho of the predicted latent state xi_{t+1} = x(k+t+1); A0 sits on the block diagonal of A_f
(Section 5.4: no normalization is needed online).  The latent states xi_j = x(k+j) are affine
in U too; the terminal state is xi_N = [y(k+N-1); ...; u(k+N-1); ...].

Cost.  With the terminal set (certified, Theorem 5.1 on the latent state):

    J = sum_{t=0}^{N-2} l(y(k+t) - r, u(k+t) - u_s) + (xi_N - x_r)' P (xi_N - x_r),

l(e, v) = e'Qe + v'Rv (5.7), x_r = [r; ...; r; u_s; ...; u_s] (Section 5.3.1).  This is
sum_{j=1}^{N-1} l_lat(xi_j) + Psi(xi_N), the latent-state MPC of Theorem 3.1 at x(k) without its
constant first stage, with l_lat(x(t)) = l(y(t-1), u(t-1)) the stage cost of (5.15); so the
certified decrease P - Phi'P Phi >= C_y'QC_y + C_u'RC_u gives J(k+1) <= J(k) - l(y(k) - r,
u(k) - u_s) for the shifted candidate.  (5.8) with a stage at t = N-1 as well would count
l_lat(xi_N) twice and the proof would not close.  The terminal set is {xi : (xi - x_r)' P (xi - x_r) <= alpha},
an exact second-order cone constraint.  The latent state is in the order of (5.14), the
certificate's: the Remark 5.4 permutation T is not needed because the prediction is assembled
in that order (the verifier checks the recorded T against the model's).

Without the terminal set (Section 5.4.2, uncertified):

    J = sum_{t=0}^{N-1} l(y(k+t) - r(k+t), u(k+t) - u_s(k+t)) + (y(k+N) - r(k+N))' P_y (...),

with a reference preview r(k..k+N) and u_s(t) = v(r(t)).

qLMPC iterations (Figure 3.1a) on a frozen scheduling sequence: P^l = varrho(xi_1..xi_N) of the
previous iterate, the LTV QP gives U^l, Y^l; stop after ``iterations`` QPs or when
max |Y^l - Y^{l-1}| <= tol.  Warm start (Remark 3.3): the previous solution shifted with the
terminal controller appended, u(k+N) = u_s + K(rho(xi_N)) (xi_N - x_r), K = X Y^-1; this
candidate is also the fallback of a failed step (certified feasible for the model when the
target did not change).

Set-point changes (Remark 5.5).  Recursive feasibility holds for one translated ellipsoid; at a
set-point change the problem with the new ellipsoid may be infeasible.  The controller tries the
new set point; if the problem is infeasible it tries intermediate set points r_cur + lam
(r_new - r_cur), lam = 1/2, 1/4, ... (inside R, R is a box), and else keeps the current one,
whose candidate is certified feasible; the next step tries again.  Monitored per step:
``switch`` (a new set point requested), ``switch_feasible`` (feasible at the first step) and
``deferred`` (an intermediate or the old set point applied instead).

Safety as in the state-space runtime: a failed or non-finite QP applies the candidate and flags
the step; the applied input is always finite and within the bounds.

Monitors as in the state-space runtime (cost decrease J(k) <= J(k-1) - l(k-1), terminal set,
rho in P, candidate, iterations, times), and, because the plant is not the model (for the robot:
central differences without Coriolis terms against the continuous plant), the decomposition

    J(k) - J(k-1) + l(k-1) = [J(k) - J_c(y)] + [J_c(y) - J_c(y_nom)] + [J_c(y_nom) - J(k-1) + l(k-1)]

(optimization, <= 0: ``candidate_ok``; plant/model mismatch: ``mismatch_cost``; the decrease
the certificate proves: ``nominal_decrease_ok``), y_nom the model's one-step prediction of y(k)
from the measured past (``mismatch`` = max |y - y_nom|).  See :func:`io_summary` for "green".
"""
from __future__ import annotations

import os
import re
import time
from time import perf_counter, thread_time  # noqa: F401 (thread CPU time: the runtime's clock)

import numpy as np

from .controller import (CertificateRefused, ControllerError, _check_size, _floats, _margin_and_tol,
                         _require_verified, certificate_info, derive_options, load_verified)
from .qp import BoxQP, SOCSolver

IO_MONITORS = ("cost", "stage_cost", "cost_decrease_ok", "cost_decrease_margin", "terminal_ok", "terminal_value",
               "terminal_active", "rho_in_P", "rho_outside_count", "rho_first_outside", "candidate_ok", "mismatch", "iterations", "delta", "build_s",
               "solve_s", "switch", "switch_feasible", "deferred", "nominal_decrease_ok", "nominal_decrease_margin",
               "mismatch_cost")
LAMBDAS = (0.5, 0.25, 0.125, 0.0625)


# ---------------------------------------------------------------------------- model kernel
class IOKernel:
    """The coefficients A0(rho), A_i(rho), B_j(rho) of an IO model (5.1) and varrho(x), compiled.

    One lambdified function each (common subexpressions eliminated); checked against the
    model layer at construction, which is used instead when they disagree (``exact`` False,
    ``check_error`` the largest difference).

    Parameters
    ----------
    model : IOModel
        The input-output model (l outputs, m inputs, ndy, ndu lags, latent state of size n).
    check : bool, optional
        Compare with the model layer on random parameters and states.
    """

    def __init__(self, model, check=True):
        import sympy as sp

        from ..model.expr import _NUMPY_MODULE

        self.model = model
        self.l, self.m, self.ndy, self.ndu = model.l, model.m, model.ndy, model.ndu
        self.n, self.n_rho = model.n, model.n_rho
        A0 = model.A0_expr if model.A0_expr is not None else sp.eye(self.l)
        entries = list(A0) + [e for M in model.A_exprs for e in M] + [e for M in model.B_exprs for e in M]
        self._f = sp.lambdify(model.rho_symbols, entries, modules=_NUMPY_MODULE, cse=True)
        self._fs = (sp.lambdify(model.x_symbols, list(model.scheduling), modules=_NUMPY_MODULE, cse=True)
                    if model.scheduling else None)
        self.exact = True
        self.check_error = 0.0
        if check:
            self._check()

    def coefficients(self, rho):
        """The coefficients of the IO recursion at K parameter values.

        Parameters
        ----------
        rho : array_like, shape (K, n_rho)
            The parameters.

        Returns
        -------
        A0 : ndarray, shape (K, l, l)
            The output coefficient A0(rho).
        A : ndarray, shape (K, ndy, l, l)
            The past-output coefficients A_i(rho), i = 1..ndy.
        B : ndarray, shape (K, ndu, l, m)
            The past-input coefficients B_j(rho), j = 1..ndu.
        """
        rho = np.asarray(rho, float)
        if not self.exact:
            return self.model.coefficients(rho)
        K, l, m = rho.shape[0], self.l, self.m
        vals = self._f(*rho.T)
        out = np.empty((K, len(vals)))
        for j, v in enumerate(vals):
            out[:, j] = v
        a = l * l
        b = a + self.ndy * l * l
        return (out[:, :a].reshape(K, l, l), out[:, a:b].reshape(K, self.ndy, l, l),
                out[:, b:].reshape(K, self.ndu, l, m))

    def schedule(self, X):
        """The scheduling map varrho on latent states (5.14).

        Parameters
        ----------
        X : array_like, shape (K, n)
            Latent states.

        Returns
        -------
        ndarray, shape (K, n_rho)
            The parameters (uninitialized when the model has none).
        """
        X = np.asarray(X, float)
        out = np.empty((X.shape[0], self.n_rho))
        if self._fs is None:
            return out
        vals = self._fs(*X.T)
        for j, v in enumerate(vals):
            out[:, j] = v
        return out

    def output(self, X):
        """The output y(t) of the recursion from the latent state x(t).

        Parameters
        ----------
        X : array_like, shape (K, n) or (n,)
            Latent states.

        Returns
        -------
        ndarray, shape (K, l)
            ``A0^-1 (sum_i A_i y(t-i) + sum_j B_j u(t-j))`` at ``rho = varrho(x(t))``.
        """
        X = np.atleast_2d(np.asarray(X, float))
        K, l, m, ndy = X.shape[0], self.l, self.m, self.ndy
        A0, A, B = self.coefficients(self.schedule(X))
        yp = X[:, :l * ndy].reshape(K, ndy, l)
        up = X[:, l * ndy:].reshape(K, self.ndu, m)
        rhs = np.einsum("kiab,kib->ka", A, yp) + np.einsum("kjab,kjb->ka", B, up)
        return np.linalg.solve(A0, rhs[..., None])[..., 0]

    def advance(self, x, u):
        """One step of the IO model: the output y(t) and the next latent state x(t+1).

        Parameters
        ----------
        x : ndarray, shape (n,)
            The latent state x(t).
        u : ndarray, shape (m,)
            The input u(t).

        Returns
        -------
        y : ndarray, shape (l,)
            The output y(t).
        x_next : ndarray, shape (n,)
            The latent state x(t+1) (the lags shifted).
        """
        l, m, ny = self.l, self.m, self.l * self.ndy
        y = self.output(x[None, :])[0]
        xn = np.empty(self.n)
        xn[:l] = y
        xn[l:ny] = x[:ny - l]
        xn[ny:ny + m] = u
        xn[ny + m:] = x[ny:self.n - m]
        return y, xn

    def steady_input(self, r, iterations=50):
        """The steady input u_s = v(r) for output set points r.

        As lpvcert.model.io.IOModel.steady_input: exact for a square model (l = m), by
        fixed-point iterations when the scheduling reads past inputs; the model layer's minimum
        u'Ru solution when the model is not square.

        Parameters
        ----------
        r : array_like, shape (K, l) or (l,)
            The set points.
        iterations : int, optional
            Maximum fixed-point iterations.

        Returns
        -------
        ndarray, shape (K, m)
            The steady inputs.
        """
        r = np.atleast_2d(np.asarray(r, float))
        model = self.model
        if self.l != self.m:
            return np.atleast_2d(model.steady_input(r)[0])
        uses_u = any(s.name in {f"{v}_{j}" for v in model.inputs for j in range(1, self.ndu + 1)}
                     for e in model.scheduling for s in e.free_symbols)
        u = np.zeros((r.shape[0], self.m))
        for _ in range(iterations if uses_u else 1):
            rho = self.schedule(model.steady_latent(r, u))
            A0, A, B = self.coefficients(rho)
            lhs = np.einsum("kab,kb->ka", A0 - A.sum(axis=1), r)
            un = np.linalg.solve(B.sum(axis=1), lhs[..., None])[..., 0]
            done = np.max(np.abs(un - u)) < 1e-13 * max(1.0, np.abs(un).max())
            u = un
            if done:
                break
        return u

    def _check(self, samples=16, seed=0):
        rng = np.random.default_rng(seed)
        box = np.asarray(self.model.parameter_set, float).reshape(-1, 2)
        rho = rng.uniform(box[:, 0], box[:, 1], size=(samples, self.n_rho))
        ref = self.model.coefficients(rho)
        got = self.coefficients(rho)
        scale = max(1.0, *(float(np.abs(a).max()) for a in ref))
        err = max(float(np.abs(a - b).max()) for a, b in zip(ref, got))
        X = rng.normal(size=(samples, self.n))
        if self.n_rho:
            err = max(err, float(np.abs(self.model.schedule(X) - self.schedule(X)).max()))
        self.exact = err <= 1e-10 * scale
        self.check_error = err


# ---------------------------------------------------------------------------- terminal ingredients
def _io_terminal_of(verified, model):
    from .. import methods
    tracking = methods.of(verified).check_options.get("tracking", False)     # what was verified
    try:
        return IOTerminal.from_certificate(verified.certificate.to_dict(), model, tracking)
    except (ValueError, KeyError, np.linalg.LinAlgError) as exc:
        raise CertificateRefused(f"refused: {verified.certificate.path}: terminal ingredients unusable: {exc}") from None


def controller_from_verified(verified, **options):
    """``Method.controller`` for input-output certificates (Theorem 5.1, (5.19)).

    Parameters
    ----------
    verified : VerifiedCertificate
        A verified input-output certificate.
    **options
        Options of :meth:`IOController.from_certificate`.

    Returns
    -------
    IOController
        The certified controller.
    """
    return IOController.from_certificate(verified, **options)


class IOTerminal:
    """The certified terminal ingredients of Theorem 5.1 on the latent state (5.14).

    P = Y^-1, K(rho) = X(rho) Y^-1, alpha; the terminal set is
    {x : (x - x_r)' P (x - x_r) <= alpha}, with W = P / alpha = L L'.

    Parameters
    ----------
    Y : array_like, shape (n, n)
        The constant Y = P^-1.
    X_basis : Basis
        The basis of X(rho).
    X_coeffs : array_like, shape (nb, m, n)
        The coefficients of X(rho) on the basis.
    alpha : float
        The terminal-set level (positive).
    parameters : list of str
        The parameter names (the basis's variables).
    tracking : bool
        Whether the certificate covers set points in the reference set R (5.19).
    method : str, optional
        The certificate's method.

    Raises
    ------
    ValueError
        If ``alpha`` is not a positive number.
    numpy.linalg.LinAlgError
        If Y is singular or W not positive definite.
    """

    def __init__(self, Y, X_basis, X_coeffs, alpha, parameters, tracking, method=None):
        import sympy as sp

        from ..model.expr import _NUMPY_MODULE

        Y = 0.5 * (np.asarray(Y, float) + np.asarray(Y, float).T)
        self.Y = Y
        self.P = np.linalg.inv(Y)
        self.P = 0.5 * (self.P + self.P.T)
        self.alpha = float(alpha)
        if not (np.isfinite(self.alpha) and self.alpha > 0):
            raise ValueError(f"alpha = {alpha} is not a positive number")
        self.W = self.P / self.alpha
        self.L = np.linalg.cholesky(self.W)
        self.tracking = bool(tracking)
        self.method = method
        Xc = np.asarray(X_coeffs, float)
        self.KC = np.linalg.solve(Y, Xc.transpose(0, 2, 1)).transpose(0, 2, 1)   # X_b Y^-1 (Y symmetric)
        exprs = list(X_basis.exprs)
        self.constant = len(exprs) == 1 and not exprs[0].free_symbols
        self._fb = sp.lambdify([sp.Symbol(p) for p in parameters], exprs, modules=_NUMPY_MODULE, cse=True)
        self._X_basis = X_basis

    @classmethod
    def from_certificate(cls, cert, model, tracking):
        """The ingredients of a certificate (lpvcert.verify.io_terminal.ingredients).

        Parameters
        ----------
        cert : dict
            The certificate.
        model : IOModel
            Its model.
        tracking : bool
            From the certificate's method (what was verified), not the file.

        Returns
        -------
        IOTerminal
            The terminal ingredients.
        """
        from ..verify.io_terminal import ingredients
        ing = ingredients(cert, model, tracking=bool(tracking))
        return cls(ing["Y"], ing["X_basis"], ing["X_coeffs"], ing["alpha"], model.parameters, ing["tracking"],
                   method=ing["method"])

    def gain(self, rho):
        """The terminal controller gain K(rho) = X(rho) Y^-1 at one parameter value.

        Parameters
        ----------
        rho : array_like, shape (n_rho,)
            The parameter.

        Returns
        -------
        ndarray, shape (m, n)
            The gain.
        """
        if self.constant:
            return self.KC[0]
        b = self._fb(*np.asarray(rho, float))
        return np.tensordot(np.asarray(b, float), self.KC, axes=1)


# ---------------------------------------------------------------------------- the step result
class IOStepResult:
    """The result of one IO controller step, with the monitors of the module doc.

    u (m,) applied; U (N, m), Y (N, l) = y(k+1..k+N), X (N, n) the latent states
    xi_1..xi_N; rho (N, n_rho) the scheduling of the last QP; rho_N = varrho(xi_N); cost J(k);
    stage_cost l(y(k) - r, u(k) - u_s) (5.7); iterations; delta; terminal_value (xi_N - x_r)'
    W (xi_N - x_r) (None without a terminal set), terminal_ok, terminal_active; rho_in_P: the
    whole predicted scheduling in P (k = 0..N+1), rho_outside_count how many left P (None
    without a prediction), rho_first_outside the first such k; cost_decrease_ok/margin J(k-1)
    - l(k-1) - J(k) (None at a new target); candidate_ok J(k) <= cost of the warm-start
    candidate; mismatch max |y(k) - y_nom(k)|, y_nom(k) the model's one-step prediction from
    the measured past (0 when the plant is the model); nominal_decrease_ok/margin J(k-1) -
    l(k-1) - J_c(y_nom) (the decrease the certificate proves, Remark 3.3); mismatch_cost
    J_c(y(k)) - J_c(y_nom); reference (the set point applied), reference_requested, u_s, x_r;
    switch, switch_feasible, deferred (Remark 5.5); build_s, solve_s (thread CPU time, s);
    flag "" or why it fell back; info.

    Parameters
    ----------
    **kw
        The attributes above, by name (missing ones are None).
    """

    __slots__ = ("u", "U", "Y", "X", "rho", "rho_N", "cost", "stage_cost", "iterations", "delta",
                 "terminal_value", "terminal_ok", "terminal_active", "rho_in_P", "rho_outside_count",
                 "rho_first_outside", "cost_decrease_ok",
                 "cost_decrease_margin", "candidate_ok", "mismatch", "reference", "reference_requested", "u_s",
                 "x_r", "switch", "switch_feasible", "deferred", "nominal_decrease_ok", "nominal_decrease_margin",
                 "mismatch_cost", "build_s", "solve_s", "flag", "info")

    def __init__(self, **kw):
        for k in self.__slots__:
            setattr(self, k, kw.get(k))

    def __repr__(self):
        return (f"IOStepResult(u={self.u!r}, cost={self.cost:.6g}, iterations={self.iterations}, "
                f"flag={self.flag!r})")


class _Target:
    """What one step tracks: the set point r (or the preview r(k..k+N)), u_s(k..k+N), x_r."""

    __slots__ = ("r", "rs", "us", "xr", "key", "preview")

    def __init__(self, r, rs, us, xr, preview):
        self.r, self.rs, self.us, self.xr, self.preview = r, rs, us, xr, preview
        self.key = rs.tobytes() + us.tobytes()


# ---------------------------------------------------------------------------- the controller
class IOController:
    """qLMPC of an input-output quasi-LPV model (Chapter 5), certified when built from a certificate.

    Its :meth:`step` never raises on a numerical failure: it applies a fallback and flags
    the step.

    Parameters
    ----------
    model : IOModel
        An input-output model (5.1).
    horizon : int
        The prediction horizon N >= 1.
    terminal : IOTerminal, optional
        Terminal ingredients on the latent state (not with ``certificate``).
    iterations : int, optional
        qLMPC iterations (QPs) per step, >= 1.
    tol : float, optional
        Stop the iterations when max |Y^l - Y^{l-1}| <= tol.
    terminal_constraint : bool, optional
        False (or no terminal): the terminal-constraint-free mode of Section 5.4.2,
        uncertified.
    terminal_weight : array_like, shape (l, l), optional
        The output terminal weight P_y of that mode (default the model's cost P, else Q).
    certificate : VerifiedCertificate, optional
        A verified input-output certificate of this model.
    soc_margin : float, optional
        The active terminal set is solved to the radius (1 - soc_margin).
    cost_tol : float, optional
        Relative tolerance of the candidate-cost monitor.
    intermediate : int, optional
        How many intermediate set points to try at an infeasible set-point change
        (Remark 5.5), 0..4.

    Raises
    ------
    ControllerError
        On a model that is not input-output, bad horizon, iterations or intermediate, a
        certificate of another model, or both ``terminal`` and ``certificate``.
    CertificateRefused
        If the certificate's terminal ingredients are unusable.
    """

    def __init__(self, model, horizon, *, terminal=None, iterations=2, tol=1e-6, terminal_constraint=True,
                 terminal_weight=None, certificate=None, soc_margin=1e-7, cost_tol=1e-6, intermediate=3):
        if getattr(model, "type", None) != "input-output":
            raise ControllerError(f"the IO runtime runs input-output models; {model.name} is {model.type}")
        if not (isinstance(horizon, (int, np.integer)) and horizon >= 1):
            raise ControllerError(f"horizon must be a positive integer, got {horizon!r}")
        if not (isinstance(iterations, (int, np.integer)) and iterations >= 1):
            raise ControllerError(f"iterations must be a positive integer, got {iterations!r}")
        _check_size(int(horizon), model.n, model.m)
        if not (isinstance(intermediate, (int, np.integer)) and 0 <= intermediate <= len(LAMBDAS)):
            raise ControllerError(f"intermediate must be an integer from 0 to {len(LAMBDAS)}")
        self.verified = _require_verified(certificate, model)
        if self.verified is not None:
            if terminal is not None:
                raise ControllerError("give terminal ingredients or a certificate, not both: a certificate's "
                                      "controller uses the certificate's own terminal ingredients")
            terminal = _io_terminal_of(self.verified, model)
        self.derived_note = None
        self.model = model
        self.N, self.L, self.tol = int(horizon), int(iterations), float(tol)
        self.l, self.m, self.n, self.n_rho = model.l, model.m, model.n, model.n_rho
        self.ndy, self.ndu = model.ndy, model.ndu
        self.Q = np.asarray(model.Q, float)
        self.R = np.asarray(model.R, float)
        self.terminal = terminal
        self.use_terminal_set = bool(terminal_constraint and terminal is not None)
        Py = terminal_weight if terminal_weight is not None else (model.P_cost if model.P_cost is not None else model.Q)
        self.Py = np.asarray(Py, float).reshape(self.l, self.l)
        # what the run files record of the certificate: {path, sha256, method, status, verification} or None
        self.certificate = None if self.verified is None else certificate_info(self.verified)
        self.soc_margin, self.cost_tol = _margin_and_tol(soc_margin, cost_tol)   # ControllerError outside
        self.intermediate = int(intermediate)
        ib = np.asarray(model.input_bounds, float)
        self.u_lo, self.u_hi = ib[:, 0].copy(), ib[:, 1].copy()
        N, m = self.N, self.m
        self.lb, self.ub = np.tile(self.u_lo, N), np.tile(self.u_hi, N)
        self.box = BoxQP(N * m, self.lb, self.ub)
        self.soc = SOCSolver(N * m, self.lb, self.ub, margin=self.soc_margin)
        self.kernel = IOKernel(model)
        self.pbox = np.asarray(model.parameter_set, float).reshape(-1, 2)
        self.rbox = None
        if self.use_terminal_set:
            if terminal.tracking:
                self.rbox = np.asarray(model.reference_set, float)
            else:
                self.rbox = np.zeros((self.l, 2))           # regulation: the origin only
        self._options = dict(terminal=None if self.verified is not None else terminal, iterations=iterations, tol=tol,
                             terminal_constraint=terminal_constraint, terminal_weight=terminal_weight,
                             certificate=self.verified, soc_margin=soc_margin, cost_tol=cost_tol,
                             intermediate=intermediate)
        self._weights()
        self._indices()
        self._us_cache = {}
        self.reset()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_certificate(cls, source, horizon=None, iterations=2, grid=None, prove=True, **options):
        """The certified IO controller of a verified certificate, or of a certificate path verified now.

        Parameters
        ----------
        source : VerifiedCertificate or str or path-like
            An input-output certificate.
        horizon : int, optional
            The horizon N (default: the certificate's settings, else the model's default, else 20).
        iterations : int, optional
            qLMPC iterations per step.
        grid : int, optional
            Grid of the verification of a path.
        prove : bool, optional
            False: the grid check only.
        **options
            Other options of :class:`IOController`.

        Returns
        -------
        IOController
            The certified controller.

        Raises
        ------
        CertificateRefused
            If anything fails (reading, verification, not an input-output certificate).
        """
        verified = load_verified(source, grid=grid, prove=prove,
                                 accept=lambda c: None if c.model.type == "input-output" else
                                 f"not an input-output certificate ({c.method}, a {c.model.type} model)")
        if horizon is None:
            horizon = int(verified.certificate.settings.get("horizon")
                          or verified.model.synthesis_defaults.get("horizon", 20))
        return cls(verified.model, horizon, iterations=iterations, certificate=verified, **options)

    @classmethod
    def uncertified(cls, model, horizon, **options):
        """The terminal-constraint-free IO qLMPC of Section 5.4.2 (always uncertified).

        Parameters
        ----------
        model : IOModel
            The model.
        horizon : int
            The horizon N.
        **options
            Options of :class:`IOController` (``terminal_constraint`` defaults to False).

        Returns
        -------
        IOController
            The uncertified controller.
        """
        options.setdefault("terminal_constraint", False)
        return cls(model, horizon, **options)

    def with_horizon(self, horizon, **changes):
        """The same controller with another horizon or settings, without re-verification.

        It stays certified only for changes the method's guarantee covers (see
        Controller.with_horizon); otherwise it is uncertified and says why.

        Parameters
        ----------
        horizon : int
            The new horizon N.
        **changes
            Constructor options to change.

        Returns
        -------
        IOController
            A new controller.
        """
        opts, note = derive_options(self.verified, self._options, changes)
        if opts.get("certificate") is None and opts.get("terminal") is None:
            opts["terminal"] = self.terminal
        ctrl = IOController(self.model, horizon, **opts)
        ctrl.derived_note = (note or self.derived_note) if opts.get("certificate") is None else None
        return ctrl

    # ------------------------------------------------------------------ status
    @property
    def certified(self):
        """Whether the controller runs what a verified certificate covers (terminal constraint on)."""
        return self.certificate is not None and self.use_terminal_set

    @property
    def status(self):
        """What the controller is (certified, message, certificate, ...), in every output; uncertified ones say why."""
        if self.certified:
            msg = (f"certified ({self.verified.status}): {self.certificate['method']} certificate "
                   f"{self.certificate['sha256'][:12]}..., verified {self.verified.checked}; "
                   "translated terminal set enforced exactly (IO qLMPC)")
        elif self.derived_note:
            msg = f"UNCERTIFIED: {self.derived_note}"
        elif self.certificate is not None:
            msg = "uncertified: certificate loaded but the terminal constraint is off (Section 5.4.2)"
        elif self.use_terminal_set:
            msg = "uncertified: user-given terminal ingredients (no certificate)"
        else:
            msg = "uncertified: no terminal constraint, output terminal cost (Section 5.4.2)"
        return {"certified": self.certified, "message": msg,
                "certificate": None if self.certificate is None else self.certificate["sha256"],
                "terminal_constraint": self.use_terminal_set, "horizon": self.N, "iterations": self.L,
                "kernel": "numpy", "type": "input-output"}

    # ------------------------------------------------------------------ fixed structure
    def _weights(self):
        """Output weights on y(k+s), s = 0..N, and input weights on u(k+s), s = 0..N-1."""
        N, l, m = self.N, self.l, self.m
        Wy = np.zeros((N + 1, l, l))
        Wu = np.zeros((N, m, m))
        last = N - 1 if self.use_terminal_set else N          # stages s < last
        Wy[:last] = self.Q
        Wu[:last] = self.R
        if not self.use_terminal_set:
            Wy[N] = self.Py
        self.Wy0, self.Wy = Wy[0], Wy[1:]
        self.Wu = Wu
        Rb = np.zeros((N * m, N * m))
        for s in range(N):
            Rb[s * m:(s + 1) * m, s * m:(s + 1) * m] = Wu[s]
        self.Rb = Rb

    def _indices(self):
        N, ndy, ndu = self.N, self.ndy, self.ndu
        j = np.arange(1, N + 2)[:, None]
        self._Yi = (j - 1 - np.arange(ndy)[None, :]) + (ndy - 1)    # xi_j's outputs in yt
        self._Ui = (j - 1 - np.arange(ndu)[None, :]) + (ndu - 1)    # xi_j's inputs in ut
        self._diag = np.arange(N)

    # ------------------------------------------------------------------ history
    def reset(self, y_past=None, u_past=None):
        """Forget the previous solution and the cost monitor, and set the past outputs and inputs.

        Parameters
        ----------
        y_past : array_like, shape (ndy, l), optional
            [y(k-1); ...; y(k-ndy)] (default zeros).
        u_past : array_like, shape (ndu, m), optional
            [u(k-1); ...; u(k-ndu)] (default zeros).
        """
        self._yp = np.zeros((self.ndy, self.l)) if y_past is None else np.array(y_past, float).reshape(self.ndy, self.l)
        self._up = np.zeros((self.ndu, self.m)) if u_past is None else np.array(u_past, float).reshape(self.ndu, self.m)
        self._prev = None            # {"U", "uN", "Yg", "y1"} of the last step
        self._cur = None             # the _Target applied at the last step
        self._J = None               # (J, stage, target key) of the last step

    def initialize_at_rest(self, y0):
        """Put the plant at rest at output y0: past outputs y0, past inputs u_s = v(y0).

        The rest trajectory is the previous solution, so that (when y0 is an admissible set
        point) the first set point is a Remark 5.5 switch from y0 with a certified candidate.

        Parameters
        ----------
        y0 : array_like, shape (l,)
            The rest output.
        """
        y0 = np.asarray(y0, float).reshape(self.l)
        us = self._steady(y0)
        self.reset(np.tile(y0, (self.ndy, 1)), np.tile(us, (self.ndu, 1)))
        self._prev = {"U": np.tile(us, (self.N, 1)), "uN": us.copy(), "Yg": np.tile(y0, (self.N, 1)), "y1": y0.copy()}
        if self.use_terminal_set and self._admissible(y0)[1]:
            self._cur = self._set_point(y0)

    @property
    def latent_state(self):
        """x(k) = [y(k-1); ...; y(k-ndy); u(k-1); ...; u(k-ndu)] before the next step (5.14)."""
        return np.concatenate([self._yp.ravel(), self._up.ravel()])

    # ------------------------------------------------------------------ targets
    def _steady(self, r):
        key = np.asarray(r, float).tobytes()
        us = self._us_cache.get(key)
        if us is None:
            us = np.asarray(self.model.steady_input(np.asarray(r, float))[0], float).reshape(self.m)
            if len(self._us_cache) > 4096:
                self._us_cache.clear()
            self._us_cache[key] = us
        return us

    def _admissible(self, r):
        """(r inside the admissible set points, was it already inside)."""
        if self.rbox is None:
            return r, True
        rc = np.minimum(np.maximum(r, self.rbox[:, 0]), self.rbox[:, 1])
        return rc, bool(np.all(rc == r))

    def _set_point(self, r):
        r = np.asarray(r, float).reshape(self.l)
        us = self._steady(r)
        xr = self.model.steady_latent(r, us)
        return _Target(r, np.tile(r, (self.N + 1, 1)), np.tile(us, (self.N + 1, 1)), xr, False)

    def _preview(self, rs, us=None):
        rs = np.asarray(rs, float).reshape(-1, self.l)
        if len(rs) < self.N + 1:
            rs = np.vstack([rs, np.tile(rs[-1], (self.N + 1 - len(rs), 1))])
        rs = rs[:self.N + 1]
        if us is None:
            us = self.kernel.steady_input(rs)
        us = np.asarray(us, float).reshape(-1, self.m)
        if len(us) < self.N + 1:
            us = np.vstack([us, np.tile(us[-1], (self.N + 1 - len(us), 1))])
        us = us[:self.N + 1]
        xr = self.model.steady_latent(rs[-1], us[-1])
        return _Target(rs[0].copy(), rs, us, xr, True)

    # ------------------------------------------------------------------ prediction and QP
    def _guess_latent(self, yk, uk, Y, U, uN):
        """xi_1..xi_{N+1} (N+1, n) from y(k..k-ndy+1) yk, u(k-1..k-ndu+1) uk and the guesses."""
        yt = np.vstack([yk[::-1], Y])                      # y(k-ndy+1) .. y(k+N)
        ut = np.vstack([uk[::-1], U, uN[None, :]])         # u(k-ndu+1) .. u(k+N)
        N1 = self.N + 1
        return np.hstack([yt[self._Yi].reshape(N1, -1), ut[self._Ui].reshape(N1, -1)])

    def _predict(self, rho, yk, uk):
        """Y = f_y + Gamma U (5.10)-(5.11) for the frozen scheduling rho (N, n_rho): one LU solve
        of A_f [f_y, Gamma] = [A_p Y_p + B_p U_p, B_f] (A_f block lower triangular with A0 on
        its diagonal; a triangular solve after normalizing by A0^-1 is slower here)."""
        N, l, m, ndy, ndu = self.N, self.l, self.m, self.ndy, self.ndu
        A0, A, B = self.kernel.coefficients(rho)
        Af = np.zeros((N, l, N, l))
        d = self._diag
        Af[d, :, d, :] = A0
        Bf = np.zeros((N, l, N, m))
        known = np.zeros((N, l))
        for i in range(1, ndy + 1):
            if i < N:
                t = d[i:]
                Af[t, :, t - i, :] = -A[i:, i - 1]
            for t in range(min(i, N)):                     # y(k+t+1-i) measured
                known[t] += A[t, i - 1] @ yk[i - 1 - t]
        for j in range(1, ndu + 1):
            if j - 1 < N:
                t = d[j - 1:]
                Bf[t, :, t + 1 - j, :] = B[j - 1:, j - 1]
            for t in range(min(j - 1, N)):                 # u(k+t+1-j) applied
                known[t] += B[t, j - 1] @ uk[j - 2 - t]
        M = np.empty((N * l, 1 + N * m))
        M[:, 0] = known.ravel()
        M[:, 1:] = Bf.reshape(N * l, N * m)
        sol = np.linalg.solve(Af.reshape(N * l, N * l), M)
        return sol[:, 0], sol[:, 1:]

    def _terminal_map(self, fy, Gy, yk, uk):
        """xi_N = f_N + G_N U."""
        N, l, m = self.N, self.l, self.m
        fN = np.zeros(self.n)
        GN = np.zeros((self.n, N * m))
        for q in range(1, self.ndy + 1):
            s, rows = N - q, slice((q - 1) * l, q * l)
            if s >= 1:
                fN[rows] = fy[(s - 1) * l:s * l]
                GN[rows] = Gy[(s - 1) * l:s * l]
            else:
                fN[rows] = yk[-s]
        o = l * self.ndy
        for q in range(1, self.ndu + 1):
            s, rows = N - q, slice(o + (q - 1) * m, o + q * m)
            if s >= 0:
                GN[rows, s * m:(s + 1) * m] = np.eye(m)
            else:
                fN[rows] = uk[-s - 1]
        return fN, GN

    def _qp(self, fy, Gy, fN, GN, yk, tgt):
        """H, g, c with J = 1/2 U'HU + g'U + c."""
        N, l = self.N, self.l
        Nm = Gy.shape[1]
        E = (fy - tgt.rs[1:].ravel()).reshape(N, l)
        WE = np.einsum("sab,sb->sa", self.Wy, E).ravel()
        WG = (self.Wy @ Gy.reshape(N, l, Nm)).reshape(N * l, Nm)
        H = Gy.T @ WG + self.Rb
        Ur = tgt.us[:N].ravel()
        RU = self.Rb @ Ur
        g = Gy.T @ WE - RU
        e0 = yk[0] - tgt.rs[0]
        c = float(E.ravel() @ WE + Ur @ RU + e0 @ self.Wy0 @ e0)
        if self.use_terminal_set:
            P = self.terminal.P
            dN = fN - tgt.xr
            PG = P @ GN
            H += GN.T @ PG
            g += PG.T @ dN
            c += float(dN @ P @ dN)
        H = H + H.T
        return H, 2.0 * g, c

    # ------------------------------------------------------------------ one target
    def _solve(self, tgt, yk, uk, cand, info):
        """The qLMPC iterations for one target; a dict, or (None, why)."""
        N, m = self.N, self.m
        if cand is not None:
            U, Y, uN = cand["U"], cand["Y"], cand["uN"]
        else:
            u0 = np.clip(tgt.us[0], self.u_lo, self.u_hi)
            U, Y, uN = np.tile(u0, (N, 1)), np.tile(yk[0], (N, 1)), u0
        Uc = U.ravel().copy()
        Jc = None
        it, delta, J, active = 0, np.inf, np.nan, False
        while it < self.L:
            t0 = thread_time()
            Xi = self._guess_latent(yk, uk, Y, U, uN)
            rho = self.kernel.schedule(Xi[:N])
            fy, Gy = self._predict(rho, yk, uk)
            fN, GN = self._terminal_map(fy, Gy, yk, uk)
            H, g, c = self._qp(fy, Gy, fN, GN, yk, tgt)
            if it == 0 and cand is not None:
                Jc = float(0.5 * Uc @ (H @ Uc) + g @ Uc + c)
            t1 = thread_time()
            info["build_s"] += t1 - t0
            act = np.where(U.ravel() <= self.lb + 1e-9, -1, np.where(U.ravel() >= self.ub - 1e-9, 1, 0))
            Un, status = self.box.solve(H, g, warm=act)
            active = False
            if Un is not None and not np.all(np.isfinite(Un)):
                return None, "qp failed (non-finite solution)"
            if Un is not None and self.use_terminal_set:
                dN = fN + GN @ Un - tgt.xr
                if not (dN @ self.terminal.W @ dN <= 1.0):
                    active = True
                    Un, status = self.soc.solve(H, g, self.terminal.L, fN - tgt.xr, GN)
            info["solve_s"] += thread_time() - t1
            if Un is None or not np.all(np.isfinite(Un)):
                return None, f"qp failed ({status if Un is None else 'non-finite solution'})"
            Un = np.clip(Un, self.lb, self.ub)
            Yn = (fy + Gy @ Un).reshape(N, self.l)
            delta = float(np.max(np.abs(Yn - Y)))
            U, Y = Un.reshape(N, m), Yn
            J = float(0.5 * Un @ (H @ Un) + g @ Un + c)
            xN = fN + GN @ Un
            uN = self._terminal_input(xN, tgt)
            it += 1
            if delta <= self.tol:
                break
        return {"U": U, "Y": Y, "rho": rho, "J": J, "Jc": Jc, "it": it, "delta": delta, "active": active,
                "xN": xN, "uN": uN}, ""

    def _cost(self, Y, U, xN, yk, tgt):
        """J of (5.7)-(5.8) as the QP defines it, for predicted Y (N, l), U (N, m), xi_N."""
        E = Y - tgt.rs[1:]
        V = U - tgt.us[:self.N]
        e0 = yk[0] - tgt.rs[0]
        J = float(np.einsum("sa,sab,sb->", E, self.Wy, E) + np.einsum("sa,sab,sb->", V, self.Wu, V)
                  + e0 @ self.Wy0 @ e0)
        if self.use_terminal_set:
            d = xN - tgt.xr
            J += float(d @ self.terminal.P @ d)
        return J

    def _candidate_cost(self, cand, yk, uk, tgt):
        """The cost of the candidate from the outputs yk, under the scheduling of its own guess."""
        N = self.N
        U = cand["U"]
        rho = self.kernel.schedule(self._guess_latent(yk, uk, cand["Y"], U, cand["uN"])[:N])
        fy, Gy = self._predict(rho, yk, uk)
        fN, GN = self._terminal_map(fy, Gy, yk, uk)
        Uv = U.ravel()
        return self._cost((fy + Gy @ Uv).reshape(N, self.l), U, fN + GN @ Uv, yk, tgt)

    def _terminal_input(self, xN, tgt):
        us = tgt.us[-1]
        if self.terminal is None or tgt.preview:
            return np.clip(us, self.u_lo, self.u_hi)
        rho = self.kernel.schedule(xN[None, :])[0]
        rho = np.minimum(np.maximum(rho, self.pbox[:, 0]), self.pbox[:, 1])     # K is certified on P
        u = us + self.terminal.gain(rho) @ (xN - tgt.xr)
        u = np.where(np.isfinite(u), u, us)
        return np.clip(u, self.u_lo, self.u_hi)

    def _candidate(self):
        """The warm start (Remark 3.3): the previous solution shifted, the terminal input appended."""
        p = self._prev
        if p is None:
            return None
        return {"U": np.vstack([p["U"][1:], p["uN"][None, :]]), "Y": p["Yg"], "uN": p["uN"]}

    def _fallback(self, tgt, yk, uk, cand, why, info):
        """Apply the candidate (or the clipped steady input without one) under its own scheduling."""
        N = self.N
        if cand is None:
            what = "no previous solution: applied the clipped steady-state input"
            U = np.tile(np.clip(np.nan_to_num(tgt.us[0]), self.u_lo, self.u_hi), (N, 1))
            Yg = np.tile(yk[0], (N, 1))
            uN = U[-1]
        else:
            certified = self.certified and self._cur is not None and self._cur.key == tgt.key
            what = ("applied the certified feasible candidate (shifted sequence + terminal controller)" if certified
                    else "applied the shifted previous sequence (not certified for this target)")
            U = np.clip(np.nan_to_num(cand["U"]), self.u_lo, self.u_hi)
            Yg = np.nan_to_num(cand["Y"])
            uN = np.clip(np.nan_to_num(cand["uN"]), self.u_lo, self.u_hi)
        t0 = thread_time()
        rho = self.kernel.schedule(self._guess_latent(yk, uk, Yg, U, uN)[:N])
        fy, Gy = self._predict(rho, yk, uk)
        fN, GN = self._terminal_map(fy, Gy, yk, uk)
        H, g, c = self._qp(fy, Gy, fN, GN, yk, tgt)
        info["build_s"] += thread_time() - t0
        Uv = U.ravel()
        xN = fN + GN @ Uv
        out = {"U": U, "Y": (fy + Gy @ Uv).reshape(N, self.l), "rho": rho, "J": float(0.5 * Uv @ (H @ Uv) + g @ Uv + c),
               "Jc": None, "it": 0, "delta": np.nan, "active": False, "xN": xN, "uN": self._terminal_input(xN, tgt)}
        return out, f"{why}; {what}"

    # ------------------------------------------------------------------ one step
    def step(self, y, r=None, u_s=None):
        """One step at the measured output y = y(k).

        Never raises for any measurement or numerical failure: a non-finite measurement is
        replaced by its prediction, a failed QP applies the candidate, and a step that cannot be
        computed applies the previous input (or the clipped zero input), finite and within the
        bounds, flagged, and the next step starts cold.

        Parameters
        ----------
        y : array_like, shape (l,)
            The measured output.
        r : array_like, shape (l,) or (N+1, l), optional
            The set point (None: the origin, or the last one); with the terminal set it must lie
            in R (clipped and flagged otherwise).  Without the terminal set a preview r(k..k+N)
            (held at its last value when shorter).
        u_s : array_like, optional
            Steady inputs of the preview (default v(r)).

        Returns
        -------
        IOStepResult
            The applied input, the prediction and the monitors.

        Raises
        ------
        ControllerError
            Only if ``y`` cannot be read as l numbers.
        """
        try:
            y = _floats(y).reshape(self.l)               # 10**400 is inf (no OverflowError)
        except (TypeError, ValueError) as exc:
            raise ControllerError(f"step: the output must be {self.l} numbers ({exc})") from None
        t_start = thread_time()
        try:
            with np.errstate(all="ignore"):
                return self._step(y, r, u_s)
        except ControllerError:
            raise
        except Exception as exc:
            return self._emergency(y, exc, t_start)

    def _emergency(self, y, exc, t_start):
        text = str(exc).strip().splitlines()
        why = f"step failed ({type(exc).__name__}: {text[0][:200] if text else ''})"
        u, what = self._up[0].copy() if len(self._up) else np.zeros(self.m), "applied the previous input"
        if not np.all(np.isfinite(u)):
            u, what = np.zeros(self.m), "applied the zero input"
        u = np.clip(u, self.u_lo, self.u_hi)
        if not np.all(np.isfinite(u)):
            u = np.clip(np.zeros(self.m), self.u_lo, self.u_hi)
        yv = np.nan_to_num(np.asarray(y, float), nan=0.0, posinf=0.0, neginf=0.0)
        self._yp = np.vstack([yv[None, :], self._yp[:-1]])
        self._up = np.vstack([u[None, :], self._up[:-1]])
        self._prev = None                  # nothing to warm-start from: the next step starts cold
        self._J = None                     # and the cost monitor restarts
        return IOStepResult(u=u, flag=f"{why}; {what} (emergency: no prediction)", iterations=0,
                            cost=float("nan"), terminal_active=False, rho_in_P=False, switch=False,
                            deferred=False, build_s=0.0, solve_s=0.0,
                            info={"elapsed_s": thread_time() - t_start, "fallback": True, "emergency": True})

    def _step(self, y, r=None, u_s=None):
        """One step at the measured output y = y(k).

        ``r``: the set point (l,) (None: the origin, or the last one); with the terminal set the
        set point must lie in R (it is clipped to R and flagged otherwise).  In the
        terminal-constraint-free mode ``r`` may be a preview (N+1, l) = r(k..k+N) (held at its
        last value when shorter), ``u_s`` its steady inputs (default v(r)).  The returned u is
        finite and within the bounds."""
        t_start = thread_time()
        y = np.asarray(y, float).reshape(self.l)
        flags = []
        bad_y = not np.all(np.isfinite(y))
        if bad_y:                                   # keep the last predicted output instead
            y = np.where(np.isfinite(y), y, self._prev["y1"] if self._prev is not None else 0.0)
            y = np.nan_to_num(y)
            flags.append("non-finite measurement replaced by its prediction")
        yk = np.vstack([y[None, :], self._yp[:self.ndy - 1]])        # y(k), ..., y(k-ndy+1)
        uk = self._up[:self.ndu - 1]                                  # u(k-1), ..., u(k-ndu+1)
        info = {"build_s": 0.0, "solve_s": 0.0, "monitor_s": 0.0}
        # ---- the target
        if r is None:
            r = self._cur.r if (self._cur is not None and not self._cur.preview) else np.zeros(self.l)
        r = np.asarray(r, float)
        if not np.all(np.isfinite(r)):
            # a set point is kept for the following steps (r=None): a NaN in it made every later
            # QP non-finite, and the controller never recovered; it is refused, flagged
            flags.append("set point not finite: kept the previous one")
            r = self._cur.r if (self._cur is not None and not self._cur.preview) else np.zeros(self.l)
        preview = (not self.use_terminal_set) and r.ndim == 2
        if preview:
            req = self._preview(r, u_s)
        else:
            r = r.reshape(-1, self.l)[0] if r.ndim == 2 else r.reshape(self.l)
            rc, inside = self._admissible(r)
            if not inside:
                flags.append("set point outside the admissible set R: clipped to R" if (self.terminal and self.terminal.tracking)
                             else "a regulation certificate: the set point is the origin")
            req = self._set_point(rc)
        cur = self._cur
        switch = cur is not None and not preview and cur.key != req.key
        targets = [req]
        if self.use_terminal_set and switch:
            lam = LAMBDAS[:self.intermediate]
            targets += [self._set_point(cur.r + a * (req.r - cur.r)) for a in lam] + [cur]
        cand = self._candidate()
        # the model's one-step prediction of y(k) from the measured past and u(k-1): the plant /
        # model mismatch, and the output at which the certified decrease is monitored
        y_nom = self.kernel.output(self.latent_state[None, :])[0] if self._prev is not None else None
        monitor = (y_nom is not None and self._J is not None and not preview)
        # ---- solve (Remark 5.5: new target, intermediate set points, the current one)
        sol = tgt = None
        why, fell_back = "", False
        for tgt in targets:
            sol, why_t = self._solve(tgt, yk, uk, cand, info)
            if sol is not None and not np.isfinite(sol["J"]):
                # a finite but huge set point or preview (r = -1e300) overflows the QP's cost and
                # gradient, and the QP still returned a finite U: no solution, so not unflagged
                sol, why_t = None, "qp data not finite (set point, preview or output too large)"
            if sol is not None:
                break
            why = why or why_t
        tried = targets.index(tgt) + 1
        if sol is None:
            tgt = cur if (switch and cur is not None) else req
            sol, fb = self._fallback(tgt, yk, uk, cand, why, info)
            flags.append(fb)
            fell_back = True
        # ---- the certified decrease (Remark 3.3): the candidate's cost at the model's prediction
        # of y(k), separated from the plant/model mismatch
        Jn = Jm = None
        if monitor and cand is not None and self._J[2] == tgt.key:
            t0 = thread_time()
            if np.array_equal(y_nom, y) and sol.get("Jc") is not None:
                Jn = sol["Jc"]
            else:
                yk_nom = yk.copy()
                yk_nom[0] = y_nom
                Jn = self._candidate_cost(cand, yk_nom, uk, tgt)
            Jc = sol["J"] if fell_back else sol.get("Jc")
            Jm = None if Jc is None else Jc - Jn
            info["monitor_s"] += thread_time() - t0
        # ---- monitors
        res = self._finish(sol, tgt, y, yk, cand is not None and not fell_back, Jn, Jm, y_nom)
        res.update(switch=bool(switch), switch_feasible=(bool(tgt is req and not fell_back) if switch else None),
                   deferred=bool(switch and (tgt is not req)), reference=tgt.r.copy(), reference_requested=req.r.copy())
        if bad_y:
            res["cost_decrease_ok"] = None
        res["flag"] = "; ".join(flags)
        res["build_s"], res["solve_s"] = info["build_s"], info["solve_s"]
        res["info"] = {"elapsed_s": thread_time() - t_start, "targets_tried": tried, "fallback": fell_back,
                       "monitor_s": info["monitor_s"]}
        return IOStepResult(**res)

    def _finish(self, sol, tgt, y, yk, had_candidate, J_nominal=None, mismatch_cost=None, y_nom=None):
        """Monitors, the applied input, and the state kept for the next step."""
        U, Y, xN = sol["U"], sol["Y"], sol["xN"]
        u = np.clip(U[0], self.u_lo, self.u_hi)
        if not np.all(np.isfinite(u)):                 # cannot happen; never return NaN anyway
            u = np.clip(np.nan_to_num(tgt.us[0]), self.u_lo, self.u_hi)
        uN = np.clip(np.nan_to_num(sol["uN"]), self.u_lo, self.u_hi)
        rhoN = self.kernel.schedule(xN[None, :])[0]
        yN, xN1 = self.kernel.advance(xN, uN)
        rhoN1 = self.kernel.schedule(xN1[None, :])[0]
        yN1 = self.kernel.output(xN1[None, :])[0]
        tval = tok = None
        if self.use_terminal_set:
            d = xN - tgt.xr
            tval = float(d @ self.terminal.W @ d)
            tok = bool(tval <= 1.0 + 1e-9)
        e = y - tgt.rs[0]
        v = u - tgt.us[0]
        stage = float(e @ self.Q @ e + v @ self.R @ v)
        J = sol["J"]
        ok = margin = nok = nmargin = None
        if self._J is not None and self._J[2] == tgt.key and not tgt.preview:
            scale = self.cost_tol * max(1.0, abs(self._J[0]))
            margin = self._J[0] - self._J[1] - J
            ok = bool(margin >= -scale)
            if J_nominal is not None:
                nmargin = self._J[0] - self._J[1] - J_nominal
                nok = bool(nmargin >= -scale)
        mismatch = None if y_nom is None else float(np.max(np.abs(y - y_nom)))
        cand_ok = None
        if sol.get("Jc") is not None and had_candidate:
            cand_ok = bool(J <= sol["Jc"] + self.cost_tol * max(1.0, abs(sol["Jc"])))
        N = self.N
        Xi = self._guess_latent(yk, self._up[:self.ndu - 1], Y, U, uN)[:N]
        # the whole predicted scheduling: k = 0..N-1 the last QP's varrho(xi_k) and that of the
        # final prediction, k = N varrho(xi_N), k = N + 1 varrho(xi_N+1)
        bad = [not (_in_box(a, self.pbox) and _in_box(b, self.pbox))
               for a, b in zip(np.asarray(sol["rho"], float).reshape(N, -1), self.kernel.schedule(Xi))]
        bad += [not _in_box(rhoN, self.pbox), not _in_box(rhoN1, self.pbox)]
        n_out = int(sum(bad))
        in_P = n_out == 0
        first_out = bad.index(True) if n_out else None
        # keep for the next step
        Yg = np.vstack([Y[1:], yN1[None, :]])        # y(k+2) .. y(k+N+1), the guess of the next step
        if N >= 2:
            Yg[-2] = yN                                 # y(k+N) by the exact recursion at varrho(xi_N)
        self._prev = {"U": U.copy(), "uN": uN, "Yg": Yg, "y1": Y[0].copy()}
        self._J = (J, stage, tgt.key) if np.isfinite(J) else None
        self._cur = tgt
        self._yp = np.vstack([y[None, :], self._yp[:-1]])
        self._up = np.vstack([u[None, :], self._up[:-1]])
        return {"u": u, "U": U, "Y": Y, "X": Xi, "rho": sol["rho"], "rho_N": rhoN, "cost": J, "stage_cost": stage,
                "iterations": int(sol["it"]), "delta": float(sol["delta"]), "terminal_value": tval,
                "terminal_ok": tok, "terminal_active": bool(sol["active"]), "rho_in_P": in_P,
                "rho_outside_count": n_out, "rho_first_outside": first_out,
                "cost_decrease_ok": ok, "cost_decrease_margin": margin, "candidate_ok": cand_ok,
                "nominal_decrease_ok": nok, "nominal_decrease_margin": nmargin, "mismatch_cost": mismatch_cost,
                "mismatch": mismatch, "u_s": tgt.us[0].copy(), "x_r": None if tgt.xr is None else tgt.xr.copy()}

    # ------------------------------------------------------------------ analysis helpers
    def feasible_at(self, y0, r, iterations=20, tol=1e-9):
        """Whether the problem at rest at y0 with set point r is feasible at k = 0.

        The scheduling is iterated to convergence, no intermediate set points are tried, and the
        controller is reset afterwards.

        Parameters
        ----------
        y0 : array_like, shape (l,)
            The rest output.
        r : array_like, shape (l,)
            The set point.
        iterations : int, optional
            qLMPC iterations for this step.
        tol : float, optional
            Iteration tolerance for this step.

        Returns
        -------
        feasible : bool
            Whether the step is feasible (unflagged, terminal set reached, not deferred,
            converged).
        result : IOStepResult
            The step.
        """
        L, t, inter = self.L, self.tol, self.intermediate
        self.L, self.tol, self.intermediate = iterations, tol, 0
        try:
            self.initialize_at_rest(y0)
            res = self.step(y0, r)
        finally:
            self.L, self.tol, self.intermediate = L, t, inter
            self.reset()
        ok = (not res.flag) and (res.terminal_ok is not False) and not res.deferred and res.delta <= max(1e-6, 1e3 * tol)
        return ok, res


def _in_box(v, box, tol=1e-9):
    return bool((v >= box[:, 0] - tol).all() and (v <= box[:, 1] + tol).all())


# ---------------------------------------------------------------------------- references
class Reference:
    """A reference r(k) for the closed loop, called as ``ref(k)``.

    Piecewise constant set points from sample k_i on (``steps``), or a function of the
    sample k (``function``).

    Parameters
    ----------
    l : int
        Number of outputs.
    steps : list of (int, array_like), optional
        ``(k_i, r_i)`` pairs; the first must start at k = 0.
    function : callable, optional
        ``function(k) -> r`` (used when given).

    Raises
    ------
    ValueError
        If ``steps`` is empty or does not start at 0.

    Examples
    --------
    >>> from lpvcert.runtime.io import Reference
    >>> ref = Reference(1, steps=[(0, [0.0]), (10, [1.0])])
    >>> ref(9).tolist(), ref(10).tolist(), ref.switch_steps
    ([0.0], [1.0], [0, 10])
    """

    def __init__(self, l, steps=None, function=None):
        self.l = int(l)
        self.function = function
        if steps is not None:
            steps = sorted(((int(k), np.asarray(r, float).reshape(self.l)) for k, r in steps), key=lambda s: s[0])
            if not steps:
                raise ValueError("a set-point sequence needs at least one set point")
            if steps[0][0] > 0:
                raise ValueError("the first set point must start at t = 0")
        self.steps = steps

    @classmethod
    def constant(cls, r):
        """The constant reference r.

        Parameters
        ----------
        r : array_like, shape (l,)
            The set point.

        Returns
        -------
        Reference
            r from k = 0 on.
        """
        r = np.atleast_1d(np.asarray(r, float))
        return cls(len(r), steps=[(0, r)])

    def __call__(self, k):
        if self.function is not None:
            return np.asarray(self.function(k), float).reshape(self.l)
        cur = self.steps[0][1]
        for k0, r in self.steps:
            if k0 <= k:
                cur = r
            else:
                break
        return cur

    def preview(self, k, count):
        """The preview r(k..k+count-1).

        Parameters
        ----------
        k : int
            The first sample.
        count : int
            Number of samples.

        Returns
        -------
        ndarray, shape (count, l)
            The reference values.
        """
        return np.array([self(k + i) for i in range(count)])

    @property
    def switch_steps(self):
        """The samples k_i at which a set point starts (empty for a function)."""
        return [] if self.steps is None else [k for k, _ in self.steps]

    @property
    def points(self):
        """The set points r_i (empty for a function)."""
        return [] if self.steps is None else [r for _, r in self.steps]


def parse_reference(text, l, Ts):
    """A :class:`Reference` from a set-point string or file.

    Accepted: a set-point sequence "r1,r2@t;r1,r2@t;..." (t in seconds, the first may omit
    @0), a single set point "r1,r2", or the path of a text file with one line "t r1 r2" per
    set point (separated by blanks or commas, # comments).

    Parameters
    ----------
    text : str
        The reference or a file path.
    l : int
        Number of outputs.
    Ts : float
        Sample time, s (times are rounded to samples).

    Returns
    -------
    Reference
        The piecewise-constant reference.

    Raises
    ------
    ValueError
        On an empty or malformed reference, a wrong number of values, negative or
        non-increasing times, or a first set point not at t = 0.

    Examples
    --------
    >>> from lpvcert.runtime.io import parse_reference
    >>> ref = parse_reference("0.1@0; 0.2@1.5", 1, 0.5)
    >>> ref.switch_steps, [r.tolist() for r in ref.points]
    ([0, 3], [[0.1], [0.2]])
    """
    text = str(text).strip()
    if not text:
        raise ValueError("empty reference")
    if os.path.isfile(text):
        with open(text) as fh:
            lines = [ln.split("#", 1)[0].strip() for ln in fh]
        entries = []
        for no, ln in enumerate(lines, 1):
            if not ln:
                continue
            vals = [v for v in re.split(r"[,\s]+", ln) if v]
            try:
                nums = [float(v) for v in vals]
            except ValueError:
                raise ValueError(f"{text}:{no}: not numbers: {ln!r}") from None
            if len(nums) != l + 1:
                raise ValueError(f"{text}:{no}: expected 't' and {l} numbers, got {len(nums)} numbers")
            entries.append((nums[0], nums[1:]))
        if not entries:
            raise ValueError(f"{text}: no set points")
    else:
        entries = []
        for part in [p for p in text.split(";") if p.strip()]:
            val, _, at = part.partition("@")
            try:
                t = float(at) if at.strip() else (0.0 if not entries else None)
                nums = [float(v) for v in val.replace(" ", ",").split(",") if v.strip()]
            except ValueError:
                raise ValueError(f"reference {part.strip()!r}: write r1,r2@t (numbers; t in seconds)") from None
            if t is None:
                raise ValueError(f"reference {part.strip()!r}: only the first set point may omit @t")
            if len(nums) != l:
                raise ValueError(f"reference {part.strip()!r}: {len(nums)} numbers, the model has {l} outputs")
            entries.append((t, nums))
    steps = []
    for t, r in entries:
        if not np.isfinite(t) or t < 0 or not all(np.isfinite(r)):
            raise ValueError(f"reference: times must be >= 0 and values finite (t = {t})")
        steps.append((int(round(t / Ts)), r))
    ks = [k for k, _ in steps]
    if ks != sorted(ks) or len(set(ks)) != len(ks):
        raise ValueError("reference: the times must increase")
    if ks[0] != 0:
        raise ValueError("reference: the first set point must start at t = 0")
    return Reference(l, steps=steps)


# ---------------------------------------------------------------------------- closed loop
def simulate_io(ctrl, y0, steps, reference=None, plant=None, keep_predictions="switches"):
    """Run ``steps`` samples of IO qLMPC from the plant at rest at output y0.

    Steps never raise: fallbacks are flagged in the run.  In the run ``x`` is the latent state
    x(k) of (5.14) (``states`` = its names), ``y`` the outputs, ``plant_state`` the plant's
    own state.

    Parameters
    ----------
    ctrl : IOController
        The controller.
    y0 : array_like, shape (l,)
        The rest output at k = 0.
    steps : int
        Number of samples.
    reference : None, array_like, Reference or callable, optional
        None (the origin), a set point (l,), a :class:`Reference`, or a callable k -> r.
        With the terminal set each step tracks r(k) as a set point; without it the
        controller gets the preview r(k..k+N).
    plant : {None, "nonlinear", "model"}, optional
        None or "nonlinear": the model's [nonlinear] plant integrated over Ts (None: only if
        there is one); "model": the IO recursion itself (the certified model).
    keep_predictions : bool or "switches", optional
        True (every step), "switches" (k = 0 and every set-point change) or False.

    Returns
    -------
    dict
        The run (schema lpvcert.run/1, extended) with the IO monitors and the summary of
        :func:`io_summary`.

    Raises
    ------
    ValueError
        If ``plant`` is not None, "nonlinear" or "model", or "nonlinear" is asked of a model
        without a [nonlinear] plant.
    """
    from .closedloop import RUN_SCHEMA

    model = ctrl.model
    y0 = np.asarray(y0, float).reshape(model.l)
    if reference is None:
        ref = Reference.constant(np.zeros(model.l))
    elif isinstance(reference, Reference):
        ref = reference
    elif callable(reference):
        ref = Reference(model.l, function=reference)
    else:
        ref = Reference.constant(reference)
    if plant not in (None, "nonlinear", "model"):
        raise ValueError(f"plant must be 'nonlinear' or 'model', got {plant!r}")
    use_nl = (model.plant is not None) if plant is None else plant == "nonlinear"
    if use_nl and model.plant is None:
        raise ValueError(f"{model.name} has no [nonlinear] plant")
    ctrl.initialize_at_rest(y0)
    z = model.plant_at_rest(y0) if use_nl else None
    preview = not ctrl.use_terminal_set
    y = y0.copy()
    xs, ys, zs, us, flags, wall, cpu = [ctrl.latent_state.tolist()], [y.tolist()], [], [], [], [], []
    if use_nl:
        zs.append(np.asarray(z, float).tolist())
    mon = {k: [] for k in IO_MONITORS}
    refs = {"r": [], "applied": [], "u_s": []}
    centers = []
    preds = {"k": [], "Y": [], "U": [], "x_r": []}
    for k in range(steps):
        if preview:
            rk = ref.preview(k, ctrl.N + 1)
        else:
            rk = ref(k)
        c0, w0 = time.thread_time(), perf_counter()
        res = ctrl.step(y, rk)
        w1, c1 = perf_counter(), time.thread_time()
        wall.append(w1 - w0)
        cpu.append(c1 - c0)
        for key in IO_MONITORS:
            v = getattr(res, key)
            mon[key].append(v.item() if isinstance(v, np.generic) else v)
        if k == 0:                       # step 0 of the run has no J(k-1) to compare with
            for key in ("cost_decrease_ok", "cost_decrease_margin", "nominal_decrease_ok", "nominal_decrease_margin"):
                mon[key][0] = None
        flags.append(res.flag)
        refs["r"].append((rk[0] if preview else rk).tolist())
        refs["applied"].append(res.reference.tolist())
        refs["u_s"].append(res.u_s.tolist())
        if ctrl.use_terminal_set:
            centers.append(res.x_r.tolist())
        if keep_predictions is True or (keep_predictions == "switches" and (k == 0 or res.switch)):
            preds["k"].append(k); preds["Y"].append(res.Y.tolist()); preds["U"].append(res.U.tolist())
            preds["x_r"].append(None if res.x_r is None else res.x_r.tolist())
        u = res.u
        us.append(u.tolist())
        if use_nl:
            z = np.asarray(model.plant_step(z, u), float)
            y = np.asarray(model.plant_output(z), float)
            zs.append(z.tolist())
        else:
            xl = ctrl.latent_state
            y = ctrl.kernel.output(xl[None, :])[0]
        xs.append(ctrl.latent_state.tolist())
        ys.append(y.tolist())
        if not np.all(np.isfinite(y)):
            flags[-1] = (flags[-1] + "; " if flags[-1] else "") + "plant output not finite: simulation stopped"
            break
    K = len(us)
    Ts = float(model.Ts)
    st = ctrl.status
    summary = io_summary(mon, flags, us, ys[:K], refs["r"], np.asarray(model.input_bounds, float), ctrl.cost_tol)
    run = {
        "schema": RUN_SCHEMA,
        "type": "input-output",
        "certificate": st["certificate"], "certified": st["certified"], "status": st["message"],
        "model": {"name": model.name, "sha256": model.sha256},
        "Ts": Ts, "horizon": ctrl.N, "iterations": ctrl.L,
        "terminal_constraint": st["terminal_constraint"], "kernel": st["kernel"],
        "plant": "nonlinear" if use_nl else "model",
        "states": list(model.states), "inputs": list(model.inputs), "outputs": list(model.outputs),
        "t": [k * Ts for k in range(K)],
        "x": xs, "y": ys, "u": us,
        "step_time_s": wall, "step_cpu_s": cpu,
        "monitors": mon, "flags": flags,
        "reference": refs,
        "summary": summary,
    }
    if use_nl:
        run["plant_states"] = list(model.plant.states)
        run["plant_state"] = zs
    if centers:
        run["terminal_centers"] = centers
    if not ctrl.use_terminal_set:
        run["output_terminal_weight"] = ctrl.Py.tolist()
    if keep_predictions:
        run["predictions"] = preds
    return run


def io_summary(mon, flags, u, y, r, bounds, cost_tol=1e-6):
    """The counts of lpvcert.runtime.closedloop.summarize, and those of IO runs.

    * ``green``: inputs within the bounds, no fallback, terminal set reached, rho in P, J(k) no
      worse than the warm-start candidate, every set-point change feasible at its first step
      (Remark 5.5), and at every step the cost decrease: J(k) <= J(k-1) - l(k-1) at the measured
      output, or, where the plant/model mismatch breaks that, the certified decrease of the
      candidate (Remark 3.3) at the model's one-step prediction of y(k), J_c(y_nom(k)) <=
      J(k-1) - l(k-1) (``nominal_decrease_ok``);
    * ``green_strict``: the state-space runtime's definition (the decrease at the measured
      output at every step); ``cost_decrease_violations`` counts those steps,
      ``cost_decrease_worst_relative_violation`` the worst of them relative to J(k-1).

    Against the controller's own model (plant "model") y_nom = y and the two coincide.

    Parameters
    ----------
    mon : dict
        Per-step monitor lists (the IO monitors included).
    flags : list of str
        Per-step flags.
    u : list
        Applied inputs, (m,) per step.
    y : array_like, shape (K, l)
        Measured outputs.
    r : array_like, shape (K, l)
        Applied set points.
    bounds : ndarray, shape (m, 2)
        Input bounds.
    cost_tol : float, optional
        Not used by the counts (accepted for the callers' signature).

    Returns
    -------
    dict
        The summary (also switches, switches_feasible, switches_deferred, max_abs_u,
        rms_error, final_abs_error, green_definition).
    """
    from .closedloop import summarize

    s = summarize(mon, flags, u, bounds)
    K = len(u)

    def false(key):
        return [i for i, v in enumerate(mon[key]) if v is False]

    raw = [i for i in false("cost_decrease_ok") if i]                # step 0: nothing to compare
    unexplained = [i for i in raw if mon["nominal_decrease_ok"][i] is not True]
    worst = max((-mon["cost_decrease_margin"][i] / max(1.0, abs(mon["cost"][i - 1])) for i in raw if i), default=0.0)
    sw = [v for v in mon["switch"] if v]
    Y, R = np.asarray(y, float), np.asarray(r, float)
    s.update({
        "green_strict": s["green"],
        "cost_decrease_worst_relative_violation": float(worst),
        "nominal_decrease_violations": len(false("nominal_decrease_ok")),
        "cost_decrease_unexplained": len(unexplained),
        "max_mismatch_cost": float(max((abs(v) for v in mon["mismatch_cost"] if v is not None), default=0.0)),
        "switches": len(sw),
        "switches_feasible": int(sum(1 for v in mon["switch_feasible"] if v is True)),
        "switches_deferred": int(sum(1 for v in mon["deferred"] if v)),
        "max_abs_u": np.abs(np.asarray(u, float)).max(axis=0).tolist() if K else [],
        "rms_error": np.sqrt(np.mean((Y - R) ** 2, axis=0)).tolist() if K else [],
        "final_abs_error": np.abs(Y[-1] - R[-1]).tolist() if K else [],
    })
    s["green"] = bool(s["inputs_within_bounds"] and not any(flags) and s["terminal_violations"] == 0
                      and s["rho_outside_P"] == 0 and s["candidate_violations"] == 0
                      and s["cost_decrease_unexplained"] == 0 and s["switches_deferred"] == 0
                      and s["switches_feasible"] == s["switches"])
    s["green_definition"] = ("inputs within bounds, no fallback, terminal set reached, rho in P, J(k) <= J(candidate), "
                             "set-point changes feasible at once (Remark 5.5), and at every step the cost decrease at "
                             "the measured output or else the certified decrease at the model's prediction")
    return s


def horizon_scan_io(ctrl, y0, r, nmax, nmin=1, iterations=20):
    """The smallest horizon N in [nmin, nmax] whose problem is feasible at k = 0.

    For the plant at rest at y0 and set point r (:meth:`IOController.feasible_at`).

    Parameters
    ----------
    ctrl : IOController
        The controller whose horizon is varied.
    y0 : array_like, shape (l,)
        The rest output.
    r : array_like, shape (l,)
        The set point.
    nmax : int
        The largest horizon tried.
    nmin : int, optional
        The smallest horizon tried.
    iterations : int, optional
        Scheduling iterations at k = 0.

    Returns
    -------
    dict
        ``{"horizon": N or None, "tried": [{"N", "feasible", "terminal_value", "flag"}, ...]}``.
    """
    tried = []
    for N in range(int(nmin), int(nmax) + 1):
        ok, res = ctrl.with_horizon(N).feasible_at(y0, r, iterations=iterations)
        tried.append({"N": N, "feasible": bool(ok), "terminal_value": res.terminal_value, "flag": res.flag})
        if ok:
            return {"horizon": N, "tried": tried}
    return {"horizon": None, "tried": tried}
