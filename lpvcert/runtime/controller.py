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

The terminal constraint is solved exactly: first the box QP (DAQP); when its x_N lies in the
terminal set the constraint is inactive and that solution is the optimum of the constrained
problem too; otherwise the second-order cone QP is solved by Clarabel.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from . import prediction as pred
from .constraints import StateConstraint, stack_rows, violation
from .kernel import ModelKernel
from .qp import BoxQP, solve_clarabel
from .terminal import Terminal


class ControllerError(ValueError):
    """A controller cannot be built (bad settings, or a refused certificate)."""


class CertificateRefused(ControllerError):
    """The certificate does not hold: schema, model hash or its re-run verification failed."""


@dataclass
class StepResult:
    u: np.ndarray                 # the applied input (m,)
    U: np.ndarray                 # predicted inputs (N, m)
    X: np.ndarray                 # predicted states x_{k+1..k+N} (N, n)
    rho: np.ndarray               # scheduling used in the last QP (N, n_rho)
    rho_N: np.ndarray             # scheduling of the terminal state
    cost: float                   # J(k) of the applied prediction
    stage_cost: float             # l(x_k, u_k)
    iterations: int
    delta: float                  # max |X^l - X^{l-1}| of the last iteration
    flag: str                     # "" or why the step fell back
    terminal_value: float | None  # x_N' W(rho_N) x_N (<= 1 inside the terminal set)
    terminal_ok: bool | None
    rho_in_P: bool
    cost_decrease_ok: bool | None
    cost_decrease_margin: float | None
    terminal_active: bool
    mismatch: float | None        # max |x_k - x_k predicted at k-1|: plant/model mismatch
    candidate_ok: bool | None     # J(k) <= cost of the warm-start candidate (Remark 3.3)
    build_s: float
    solve_s: float
    info: dict = field(default_factory=dict)


class Controller:
    """qLMPC of a state-space quasi-LPV model.

    ``terminal``: a :class:`Terminal` (terminal weight, controller, set) or None (terminal
    weight ``P`` or the model's cost P / Q, no terminal set).  ``terminal_constraint`` False
    keeps the terminal cost and drops the set (Section 3.5.2).  A controller built without a
    verified certificate runs uncertified and says so in :attr:`status`."""

    def __init__(self, model, horizon, *, terminal=None, iterations=2, tol=1e-6,
                 terminal_constraint=True, P=None, state_constraints=(), use_state_bounds=True,
                 certificate=None, soc_margin=1e-7, cost_tol=1e-6, backend=None):
        if getattr(model, "type", "state-space") != "state-space":
            raise ControllerError(f"the runtime runs state-space models; {model.name} is {model.type}")
        if not (isinstance(horizon, (int, np.integer)) and horizon >= 1):
            raise ControllerError(f"horizon must be a positive integer, got {horizon!r}")
        if not (isinstance(iterations, (int, np.integer)) and iterations >= 1):
            raise ControllerError(f"iterations must be a positive integer, got {iterations!r}")
        self.model = model
        self.N = int(horizon)
        self.L = int(iterations)
        self.tol = float(tol)
        self.n, self.m, self.n_rho = model.n, model.m, model.n_rho
        self.Q = np.asarray(model.Q, float)
        self.R = np.asarray(model.R, float)
        self.terminal = terminal
        self.P_fixed = None
        if terminal is None:
            Pc = P if P is not None else (model.P_cost if model.P_cost is not None else model.Q)
            self.P_fixed = np.ascontiguousarray(Pc, float)
        self.use_terminal_set = bool(terminal_constraint and terminal is not None and terminal.has_set)
        self.certificate = certificate            # {"sha256", "path", "method", "verification"} or None
        self.soc_margin = float(soc_margin)
        self.cost_tol = float(cost_tol)
        ib = np.asarray(model.input_bounds, float)
        self.u_lo, self.u_hi = ib[:, 0].copy(), ib[:, 1].copy()
        self.lb = np.tile(self.u_lo, self.N)
        self.ub = np.tile(self.u_hi, self.N)
        self.box = BoxQP(self.N * self.m, self.lb, self.ub)
        self.Rhat2 = pred.block_diag_R(self.R, self.N)
        self.constraints = [c for c in state_constraints]
        if use_state_bounds:
            sb = StateConstraint.box(model.state_bounds[:, 0], model.state_bounds[:, 1])
            if sb is not None:
                self.constraints.append(sb)
        self._options = dict(terminal=terminal, iterations=iterations, tol=tol,
                             terminal_constraint=terminal_constraint, P=P, state_constraints=state_constraints,
                             use_state_bounds=use_state_bounds, certificate=certificate,
                             soc_margin=soc_margin, cost_tol=cost_tol, backend=backend)
        self.kernel = _make_kernel(model, backend)
        self.pbox = np.asarray(model.parameter_set, float).reshape(-1, 2)
        self.reset()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_certificate(cls, path, horizon=None, iterations=2, grid=None, **options):
        """Load a certificate; check schema and model hash, re-run its verification (on its own
        grid, or ``grid``) and refuse it with :class:`CertificateRefused` if anything fails."""
        from .. import certificate as C

        try:
            cert, model = C.read(path)
        except C.CertificateError as exc:
            raise CertificateRefused(f"refused: {exc}") from None
        recorded = (cert.get("verification") or {}).get("status")
        if recorded not in ("verified", "proven"):
            raise CertificateRefused(f"refused: {path}: its recorded verification status is {recorded!r}")
        try:
            from ..verify import verify_certificate
            report = verify_certificate(cert, model, grid=grid)
        except (ImportError, ValueError, KeyError, C.CertificateError) as exc:
            raise CertificateRefused(f"refused: {path}: the verification cannot be re-run: {exc}") from None
        if report.get("status") not in ("verified", "proven"):
            failed = ", ".join(report.get("failed") or []) or "unknown conditions"
            raise CertificateRefused(f"refused: {path}: re-running the verification failed ({failed}; "
                                     f"min margin {report.get('min_margin')})")
        try:
            terminal = Terminal.from_certificate(cert, model)
        except (C.CertificateError, KeyError, ValueError, np.linalg.LinAlgError) as exc:
            raise CertificateRefused(f"refused: {path}: terminal ingredients unusable: {exc}") from None
        if horizon is None:
            horizon = int((cert.get("settings") or {}).get("horizon") or model.synthesis_defaults.get("horizon", 20))
        info = {"path": os.fspath(path), "sha256": C.file_sha256(path), "method": cert["method"],
                "verification": report}
        return cls(model, horizon, terminal=terminal, iterations=iterations, certificate=info, **options)

    @classmethod
    def uncertified(cls, model, horizon, **options):
        """Terminal-constraint-free qLMPC (Section 3.5.2); with user-given ``terminal``
        ingredients or the model's terminal weight.  Always uncertified."""
        options.setdefault("terminal_constraint", False)
        return cls(model, horizon, **options)

    def with_horizon(self, horizon, **changes):
        """The same controller (same verified certificate, no re-verification) with another
        horizon or settings."""
        opts = {**self._options, **changes}
        return Controller(self.model, horizon, **opts)

    # ------------------------------------------------------------------ status
    @property
    def certified(self):
        return self.certificate is not None and self.use_terminal_set

    @property
    def status(self):
        if self.certified:
            msg = (f"certified: {self.certificate['method']} certificate {self.certificate['sha256'][:12]}..., "
                   "re-verified; terminal constraint enforced exactly")
        elif self.certificate is not None:
            msg = "uncertified: certificate loaded but the terminal constraint is off (Section 3.5.2)"
        elif self.terminal is not None and self.use_terminal_set:
            msg = "uncertified: user-given terminal ingredients (no certificate)"
        else:
            msg = "uncertified: no terminal constraint (Section 3.5.2)"
        return {"certified": self.certified, "message": msg,
                "certificate": None if self.certificate is None else self.certificate["sha256"],
                "terminal_constraint": self.use_terminal_set, "horizon": self.N, "iterations": self.L,
                "kernel": self.kernel.name}

    # ------------------------------------------------------------------ state
    def reset(self):
        self._U = None            # previous predicted inputs (N, m)
        self._X = None            # previous predicted states (N, n)
        self._uN = None           # previous appended terminal input
        self._J = None            # previous cost
        self._stage = None        # previous l(x, u)
        self._ref = None

    # ------------------------------------------------------------------ pieces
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
        if self._U is None:
            u0 = np.zeros(self.m) if us is None else np.clip(us, self.u_lo, self.u_hi)
            U = np.tile(u0, (self.N, 1))
            X = np.tile(x, (self.N, 1))             # P^0 = 1 (x) varrho(x(0), u(0))
            return U, X, u0.copy()
        U = np.vstack([self._U[1:], self._uN[None, :]])
        xN1, rho_N1 = self._tail                    # x_{N+1} = (A + B F) x_N, from _finish
        X = np.vstack([self._X[1:], xN1[None, :]])
        uN = np.clip(self._terminal_input(xN1, self._terminal_at(rho_N1), xs, us), self.u_lo, self.u_hi)
        return U, X, uN

    def _solve(self, H, g, C, d, free_N, G_N, term):
        """The QP of one iteration; returns (U, status, terminal_active)."""
        U, status = self.box.solve(H, g, C, d)
        if not self.use_terminal_set or U is None:
            return U, status, False
        xN = free_N + G_N @ U
        if xN @ term["W"] @ xN <= 1.0:
            return U, status, False                 # the terminal constraint is inactive
        U, status = solve_clarabel(H, g, self.lb, self.ub, C, d, soc=(term["L"], free_N, G_N),
                                   margin=self.soc_margin)
        return U, status, True

    # ------------------------------------------------------------------ one step
    def step(self, x, xs=None, us=None):
        """One controller step at the measured state x; (xs, us) a steady state to track
        (3.20).  Returns a :class:`StepResult`; its ``u`` is finite and within the bounds."""
        t_start = time.perf_counter()
        x = np.asarray(x, float).reshape(self.n)
        xs = None if xs is None else np.asarray(xs, float).reshape(self.n)
        us = None if us is None else np.asarray(us, float).reshape(self.m)
        ref = None if xs is None and us is None else (xs, us)
        if ref is not None and self._ref is not None and not _same_ref(ref, self._ref):
            self._J = None                          # a new target: the cost monitor restarts
        self._ref = ref
        mismatch = None if self._X is None else float(np.max(np.abs(x - self._X[0])))
        Uc, Xc, uNc = self._candidate(x, xs, us)
        J_cand = None
        U, X, uN = Uc, Xc, uNc
        Nm = self.N * self.m
        build = solve = 0.0
        flag, delta, active, used = "", np.inf, False, 0
        last = None
        for it in range(self.L):
            t0 = time.perf_counter()
            rho, rho_N = self._schedule(x, X, U, uN)
            term = self._terminal_at(rho_N)
            H, g, c, free, Gamma = self.kernel.build(rho, x, self.Q, self.R, term["P"], xs, us, self.Rhat2)
            C, d = stack_rows(self.constraints, X, free, Gamma)
            G_N = np.ascontiguousarray(Gamma[-self.n:])
            if it == 0 and self._U is not None:
                Ucv = Uc.ravel()
                J_cand = float(0.5 * Ucv @ H @ Ucv + g @ Ucv + c)
            t1 = time.perf_counter()
            Unew, status, active = self._solve(H, g, C, d, free[-1], G_N, term)
            t2 = time.perf_counter()
            build += t1 - t0
            solve += t2 - t1
            used = it + 1
            if Unew is None or not np.isfinite(Unew).all():
                flag = f"qp failed ({status if Unew is None else 'non-finite solution'})"
                break
            Unew = np.clip(Unew, self.lb, self.ub)     # removes solver-tolerance excursions only
            Xnew = (free.ravel() + Gamma @ Unew).reshape(self.N, self.n)
            delta = float(np.max(np.abs(Xnew - X)))
            U, X = Unew.reshape(self.N, self.m), Xnew
            last = (H, g, c, rho, term)
            xN = X[-1]
            uN = np.clip(self._terminal_input(xN, term, xs, us), self.u_lo, self.u_hi)
            if delta <= self.tol:
                break
        if flag or last is None:
            r = self._fallback(x, Uc, Xc, uNc, xs, us, flag or "no solution", used, build, solve, t_start)
            r.mismatch = mismatch
            return r
        H, g, c, rho, term = last
        Uv = U.ravel()
        J = float(0.5 * Uv @ H @ Uv + g @ Uv + c)
        r = self._finish(x, U, X, uN, rho, J, xs, us, used, delta, "", active, build, solve, t_start)
        r.mismatch = mismatch
        if J_cand is not None:
            r.candidate_ok = bool(J <= J_cand + self.cost_tol * max(1.0, abs(J_cand)))
        return r

    def _fallback(self, x, Uc, Xc, uNc, xs, us, why, used, build, solve, t_start):
        if self._U is None:
            what = "no previous solution at k = 0: applied the clipped steady-state input"
        elif self.certified:
            what = "applied the certified feasible candidate (shifted sequence + terminal controller)"
        else:
            what = "applied the shifted previous sequence (uncertified)"
        U = np.clip(np.nan_to_num(Uc, nan=0.0), self.u_lo, self.u_hi)
        rho, rho_N = self._schedule(x, Xc, U, uNc)
        A, B = self.kernel.AB(rho)
        X = _rollout(A, B, x, U)
        term = self._terminal_at(rho_N)
        J = pred.cost(x, X, U, self.Q, self.R, term["P"], xs, us)
        return self._finish(x, U, X, uNc, rho, J, xs, us, used, np.nan, f"{why}; {what}", False,
                            build, solve, t_start)

    def _finish(self, x, U, X, uN, rho, J, xs, us, used, delta, flag, active, build, solve, t_start):
        u = np.clip(U[0], self.u_lo, self.u_hi)
        if not np.isfinite(u).all():                   # cannot happen; never return NaN anyway
            u = np.clip(np.zeros(self.m) if us is None else us, self.u_lo, self.u_hi)
            flag = (flag + "; " if flag else "") + "non-finite input replaced"
        xN = X[-1]
        rho_N = self.kernel.schedule(xN[None, :], uN[None, :])[0]
        term = self._terminal_at(rho_N)
        tval, tok = None, None
        if self.terminal is not None and term["W"] is not None:
            d = xN if xs is None else xN - xs
            tval = float(d @ term["W"] @ d)
            tok = bool(tval <= 1.0 + 1e-9)
        A, B = self.kernel.AB(rho_N[None, :])
        xN1 = A[0] @ xN + B[0] @ uN
        rho_N1 = self.kernel.schedule(xN1[None, :], uN[None, :])[0]
        in_P = _in_box(rho_N, self.pbox) and _in_box(rho_N1, self.pbox)
        self._tail = (xN1, rho_N1)
        dx = x if xs is None else x - xs
        du = u if us is None else u - us
        stage = float(dx @ self.Q @ dx + du @ self.R @ du)
        ok = margin = None
        if self._J is not None:
            margin = float(self._J - self._stage - J)
            ok = bool(margin >= -self.cost_tol * max(1.0, self._J))
        cviol = violation(self.constraints, X) if self.constraints else 0.0
        self._U, self._X, self._uN, self._J, self._stage = U.copy(), X.copy(), uN.copy(), J, stage
        elapsed = time.perf_counter() - t_start
        return StepResult(u=u, U=U, X=X, rho=rho, rho_N=rho_N, cost=J, stage_cost=stage, iterations=used,
                          delta=delta, flag=flag, terminal_value=tval, terminal_ok=tok, rho_in_P=in_P,
                          cost_decrease_ok=ok, cost_decrease_margin=margin, terminal_active=active,
                          mismatch=None, candidate_ok=None, build_s=build, solve_s=solve,
                          info={"elapsed_s": elapsed, "constraint_violation": cviol})

    # ------------------------------------------------------------------ analysis helpers
    def feasible_at(self, x0, iterations=20, tol=1e-9):
        """Is the problem feasible at x0 (k = 0), after iterating the scheduling to
        convergence?  Returns (feasible, StepResult); the controller is reset before and after."""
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


def _same_ref(a, b):
    for p, q in zip(a, b):
        if (p is None) != (q is None) or (p is not None and not np.array_equal(p, q)):
            return False
    return True


def _in_box(v, box, tol=1e-9):
    return bool((v >= box[:, 0] - tol).all() and (v <= box[:, 1] + tol).all())


def _rollout(A, B, x, U):
    X = np.empty((len(U), len(x)))
    for i in range(len(U)):
        x = A[i] @ x + B[i] @ U[i]
        X[i] = x
    return X


def _make_kernel(model, backend):
    """The numpy kernel, or the compiled one (``backend="numba"`` or LPVCERT_KERNEL=numba)."""
    backend = backend or os.environ.get("LPVCERT_KERNEL", "numpy")
    if backend == "numba":
        from ._numba import NumbaKernel, numba_available
        if numba_available():
            k = NumbaKernel(model)
            if k.exact:
                return k
    if backend not in ("numpy", "numba"):
        raise ControllerError(f"unknown kernel backend {backend!r} (numpy, numba)")
    return NumpyKernel(model)


class NumpyKernel(ModelKernel):
    """The pure-numpy path: A(rho), B(rho), condensing by doubling, H and g by (3.7)."""

    name = "numpy"

    def build(self, rho, x0, Q, R, P, xs, us, Rhat2=None):
        """(H, g, c, Phi x0, Gamma) for the scheduling rho (N, n_rho)."""
        A, B = self.AB(rho)
        Phi, Gamma = pred.condense(A, B)
        H, g, c, free = pred.qp_matrices(Phi, Gamma, x0, Q, R, P, xs, us, Rhat2)
        return H, g, c, free, Gamma
