"""Offset-free state-space qLMPC (Section 3.3, 3.5.2): disturbance model, estimator, target selector.

One step at the measured output y_k (Figure 2.3 with the qLPV pieces of Section 3.3):

1. estimator: the qLPV Kalman filter (Section 4.4.1, lpvcert.runtime.observer) on the
   disturbance-augmented model (3.23), x^a = [x; d], covariances Q_e, R_e of ``[disturbance]``:
   predict with A_aug(rho_{k-1}), rho_{k-1} = varrho(x_hat(k-1|k-1), u_{k-1}); update with y_k;
2. target selector (3.19) at a frozen rho_s (the steady state's scheduling is frozen like the
   prediction's, and iterated as many times as the qLMPC, warm-started from the previous step):

       min_{x_s, u_s} 1/2 ||C(rho_s) x_s + C_d d_hat - r||^2_{Q_s} + ||u_s||^2_{R_s}
       s.t. (I - A(rho_s)) x_s - B(rho_s) u_s = B_d(rho_s) d_hat,  x_s in X,  u_s in U,

   solved exactly on the affine set of steady states (null-space of [I - A, -B]) by DAQP;
   rho_s <- varrho(x_s, u_s).  (When the set point is reachable the output error is zero and
   R_s only picks among the steady states, as the equality of the printed (3.19) demands);
3. qLMPC (lpvcert.runtime.controller.Controller, unchanged) on the augmented model (3.23) with
   the deviation variables x^a - [x_s; d_hat], u - u_s (stage cost (3.20), d not penalized),
   so the prediction carries d_hat and the affine term of the qLPV model about the target;
4. with a verified certificate of the model (the model file without ``[disturbance]``): the
   terminal ingredients are used around the target: terminal cost (x_N - x_s)' P(rho_N)
   (x_N - x_s), terminal set translated to x_s and scaled by gamma,

       X_s(rho) = {x : (x - x_s)' W(rho) (x - x_s) <= gamma^2},
       gamma = min(1, min_i dist(u_s,i, bounds of U_i) / u_max,i, min_j dist(x_s,j, X_j) / xbar_j),

   which lies in the admissible set and whose terminal inputs u_s + F z lie in U (the
   certificate bounds |F_i z| <= u_max,i and |z_j| <= xbar_j on its set, (3.16c-d); sublevel
   sets stay invariant).  gamma > 0 needs u_s and x_s strictly inside the bounds: checked every
   step.  The certificate's LMIs are for z+ = (A(rho) + B(rho) F(rho)) z; about a target the
   qLPV model adds the offset term o(rho) = A(rho) x_s + B(rho) u_s + B_d(rho) d_hat - x_s (zero
   at rho = rho_s), which no LMI covers: it is checked at every step on the terminal step of the
   prediction (the successor of x_N stays in X_s, and condition 3 of Theorem 3.1,
   V(z_{N+1}) - V(z_N) <= -l(z_N, F z_N), holds with o).  A failed check flags the step.
"""
from __future__ import annotations

import numpy as np

from .controller import Controller, ControllerError, certificate_info, _floats, _require_verified  # noqa: F401
from .observer import QLPVKalmanFilter
from .terminal import Terminal

TARGET_TOL = 1e-9           # residual of the steady-state equation of (3.19) accepted as exact


class OffsetFreeError(ControllerError):
    """An offset-free controller cannot be built (no [disturbance], a certificate of another model)."""


def admissible_state_box(model):
    """The box X of states a target may use.

    The parameter box through affine schedules rho_i = c0 + d x_j (not symmetrized:
    x_j in [(lo - c0)/d, (hi - c0)/d]), intersected with [state_bounds].

    Parameters
    ----------
    model : StateSpaceModel
        The model.

    Returns
    -------
    ndarray, shape (n, 2)
        ``[lower, upper]`` per state (infinite where unbounded).
    """
    import sympy as sp

    box = np.array(model.state_bounds, float).reshape(model.n, 2).copy()
    for i, e in enumerate(model.scheduling):
        free = e.free_symbols
        if len(free) != 1:
            continue
        (s,) = free
        if s.name not in model.states:
            continue
        d = sp.diff(e, s)
        if d.free_symbols or d == 0:
            continue
        c0, d = float(e.subs(s, 0)), float(d)
        lo, hi = sorted(((model.parameter_set[i, 0] - c0) / d, (model.parameter_set[i, 1] - c0) / d))
        j = model.states.index(s.name)
        box[j] = (max(box[j, 0], lo), min(box[j, 1], hi))
    return box


# ------------------------------------------------------------------------------ target selector
class TargetSelector:
    """The target selector (3.19) at a frozen scheduling rho_s (module docstring, step 2).

    Parameters
    ----------
    model : StateSpaceModel
        The model (without the disturbance states): n states, m inputs, input bounds.
    dist : Disturbance
        The model's ``[disturbance]`` table (weights ``Qs``, ``Rs`` of (3.19)).
    blocks : callable
        ``blocks(rho)`` returns the discrete-time ``(A, B, B_d)`` of (3.23) at rho.
    C_of : callable
        ``C_of(rho)`` returns ``(C, C_d)`` at rho.
    """

    def __init__(self, model, dist, blocks, C_of):
        from .qp import BoxQP

        self.model, self.dist = model, dist
        self.blocks, self.C_of = blocks, C_of
        n, m = model.n, model.m
        self.n, self.m = n, m
        xbox = admissible_state_box(model)
        ubox = np.asarray(model.input_bounds, float)
        self.lbz = np.concatenate([xbox[:, 0], ubox[:, 0]])
        self.ubz = np.concatenate([xbox[:, 1], ubox[:, 1]])
        self.Qs, self.Rs = dist.Qs, dist.Rs
        self._qp = {}
        self._BoxQP = BoxQP

    def solve(self, r, d_hat, rho_s):
        """The target (x_s, u_s) of (3.19) at the frozen rho_s.

        Exact on the affine set of steady states (null space of [I - A, -B]); when the bounds
        X, U bind, a QP on that set (DAQP); when even that fails, the unconstrained point clipped
        into the bounds (status "infeasible ...").  Never raises on an infeasible target.

        Parameters
        ----------
        r : ndarray, shape (p,)
            The set point.
        d_hat : ndarray, shape (nd,)
            The disturbance estimate.
        rho_s : ndarray, shape (n_rho,)
            The frozen scheduling of the steady state.

        Returns
        -------
        x_s : ndarray, shape (n,)
            The steady state.
        u_s : ndarray, shape (m,)
            The steady-state input.
        info : dict
            ``residual`` of the steady-state equation, ``output_error`` C x_s + C_d d_hat - r,
            ``status`` ("exact", "least squares", "constrained", "constrained least squares" or
            "infeasible (...): clipped into the bounds").
        """
        n, m = self.n, self.m
        A, B, Bd = self.blocks(rho_s)
        C, Cd = self.C_of(rho_s)
        E = np.hstack([np.eye(n) - A, -B])                      # (3.19) equality, first block row
        e = Bd @ d_hat
        U, s, Vt = np.linalg.svd(E)
        rank = int((s > 1e-12 * max(1.0, s[0])).sum())
        z0 = Vt[:rank].T @ ((U[:, :rank].T @ e) / s[:rank])     # minimum-norm particular solution
        residual = float(np.max(np.abs(E @ z0 - e))) if n else 0.0
        N = Vt[rank:].T                                          # steady states z0 + N w
        Cz = np.hstack([C, np.zeros((C.shape[0], m))])
        c0 = Cd @ d_hat - r
        Hz = Cz.T @ self.Qs @ Cz
        Hz[n:, n:] += 2.0 * self.Rs
        H = N.T @ Hz @ N
        g = N.T @ (Hz @ z0 + Cz.T @ (self.Qs @ c0))
        H = 0.5 * (H + H.T)
        # the minimum-norm minimizer (H is singular when fewer outputs than inputs are weighed)
        w = np.linalg.lstsq(H, -g, rcond=1e-13)[0] if N.shape[1] else np.zeros(0)
        z = z0 + N @ w
        status = "exact"
        tol = 1e-12 * max(1.0, float(np.max(np.abs(z), initial=0.0)))
        if np.any(z < self.lbz - tol) or np.any(z > self.ubz + tol):
            fin_u, fin_l = np.isfinite(self.ubz), np.isfinite(self.lbz)
            G = np.vstack([N[fin_u], -N[fin_l]])
            h = np.concatenate([self.ubz[fin_u] - z0[fin_u], z0[fin_l] - self.lbz[fin_l]])
            k = N.shape[1]
            qp = self._qp.get(k) or self._qp.setdefault(k, self._BoxQP(k, np.full(k, -np.inf), np.full(k, np.inf)))
            w2, st = qp.solve(H + 1e-12 * max(1.0, float(np.trace(H))) * np.eye(k), g, G, h)
            if w2 is None:
                z = np.clip(z, self.lbz, self.ubz)
                status = f"infeasible ({st}): clipped into the bounds"
            else:
                z = z0 + N @ w2
                status = "constrained"
        err = C @ z[:n] + c0
        if status in ("exact", "constrained") and np.max(np.abs(err), initial=0.0) > 1e-9 * max(1.0, np.abs(r).max(initial=0.0)):
            status = "least squares" if status == "exact" else "constrained least squares"
        return z[:n].copy(), z[n:].copy(), {"residual": residual, "output_error": err, "status": status}


# ------------------------------------------------------------------------------ the step
class OffsetFreeStep:
    """One step of :class:`OffsetFreeController`, with the target and its checks.

    ``u`` the applied input, ``x_hat``, ``d_hat`` the estimates, the target ``x_s``, ``u_s``,
    ``rho_s`` and ``target`` (selector info), the translation scale ``gamma``; ``target_ok``
    (gamma > 0, rho_s in P, x_s a steady state), ``offset`` max |o(rho_N)|, ``offset_ok`` (the
    terminal step with the offset term), ``successor_value``, ``decrease_margin``, all None
    when uncertified; ``inner`` the StepResult of the qLMPC on the augmented model (its
    monitors are read through); ``flag``.

    Parameters
    ----------
    **kw
        The attributes above, by name (missing ones are None).
    """

    __slots__ = ("u", "x_hat", "d_hat", "x_s", "u_s", "rho_s", "target", "gamma", "target_ok", "offset",
                 "offset_ok", "successor_value", "decrease_margin", "inner", "flag")

    def __init__(self, **kw):
        for k in self.__slots__:
            setattr(self, k, kw.get(k))

    def __getattr__(self, name):            # the qLMPC monitors (cost, terminal_ok, ...) of the inner step
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(object.__getattribute__(self, "inner"), name)


class OffsetFreeController:
    """Offset-free qLMPC of a state-space model with a ``[disturbance]`` table (module docstring).

    Parameters
    ----------
    model : StateSpaceModel
        A state-space model with a ``[disturbance]`` table.
    horizon : int
        The prediction horizon N.
    certificate : VerifiedCertificate, optional
        A verified terminal-ingredient certificate of the model (or of the model without its
        ``[disturbance]`` table): its ingredients are used around the target and checked every
        step; None: uncertified, no terminal set (Section 3.5.2), the model's terminal weight
        (else an LQR one).
    iterations : int, optional
        qLMPC iterations per step (also target-selector iterations on rho_s).
    tol : float, optional
        Iteration tolerance.
    terminal_constraint : bool, optional
        Enforce the translated terminal set (certified case).
    backend : {None, "numpy", "numba"}, optional
        The engine of the inner Controller.
    Qe : array_like, shape (n + nd, n + nd), optional
        Estimator process covariance (default: the table's).
    Re : array_like, shape (p, p), optional
        Estimator measurement covariance (default: the table's).
    P0 : array_like, shape (n + nd, n + nd), optional
        Initial estimator covariance (default identity).
    gamma_floor : float, optional
        Smallest scale of the translated terminal set used by the controller.
    check_tol : float, optional
        Relative tolerance of the offset-term decrease check.

    Raises
    ------
    OffsetFreeError
        If the model is not state-space or has no ``[disturbance]`` table, or the certificate
        is not a VerifiedCertificate of this model with terminal ingredients.
    ControllerError
        If the inner Controller cannot be built.
    """

    def __init__(self, model, horizon, *, certificate=None, iterations=2, tol=1e-6, terminal_constraint=True,
                 backend=None, Qe=None, Re=None, P0=None, gamma_floor=1e-3, check_tol=1e-9):
        from ..model.disturbance import augmented_model, base_spec
        from ..model.statespace import spec_sha256

        if getattr(model, "type", None) != "state-space":
            raise OffsetFreeError(f"offset-free control is for state-space models; {model.name} is {model.type}")
        dist = model.disturbance
        if dist is None:
            raise OffsetFreeError(f"{model.source}: disturbance: the model has no [disturbance] table "
                                  "(input/output disturbances, Bd, Cd, Qe, Re; docs/model-file.md)")
        self.model, self.dist = model, dist
        self.aug = augmented_model(model)
        n, m, nd = model.n, model.m, dist.nd
        self.n, self.m, self.nd = n, m, nd
        self.verified = None
        if certificate is not None:
            from ..verify import VerifiedCertificate
            if not isinstance(certificate, VerifiedCertificate):
                raise OffsetFreeError(f"certificate= takes a VerifiedCertificate (lpvcert.verify), not a "
                                      f"{type(certificate).__name__}: nothing else is certified")
            sha = certificate.model.sha256
            if sha not in (model.sha256, spec_sha256(base_spec(model.spec))):
                raise OffsetFreeError(f"the certificate is for model {certificate.model.name!r} (sha256 {sha[:12]}...), "
                                      f"not for {model.name!r} with or without its [disturbance] table")
            if not getattr(certificate.certificate, "terminal_set", True) or certificate.model.type != "state-space":
                raise OffsetFreeError("offset-free control uses state-space terminal ingredients")
            from .. import methods
            if not methods.of(certificate).terminal_set:
                raise OffsetFreeError(f"a {certificate.certificate.method} certificate has no terminal ingredients "
                                      "to translate to a target")
            self.verified = certificate
        self.gamma_floor, self.check_tol = float(gamma_floor), float(check_tol)
        self._gamma = 1.0
        self.base_terminal = None
        self.u_max = model.symmetric_input_bounds()                 # (3.16c-d) bounds; the certificate's below
        self.xbar = model.scheduled_state_bounds()
        if self.verified is not None:
            self.base_terminal = Terminal.from_certificate(self.verified.certificate.to_dict(), self.verified.model)
            res = self.verified.certificate.result
            self.u_max = np.asarray(res.get("u_max", model.symmetric_input_bounds()), float)
            xb = res.get("xbar") or {"states": [], "values": []}
            self.xbar = dict(zip(xb["states"], xb["values"]))
            term = Terminal(self._augmented_terminal, n + nd, m, constant=False, source="certificate",
                            method=self.verified.certificate.method)
            self.ctrl = Controller(self.aug, horizon, terminal=term, iterations=iterations, tol=tol,
                                   terminal_constraint=terminal_constraint, backend=backend)
            self.certificate = certificate_info(self.verified)
        else:
            # terminal weight without terminal set: the model's cost P, else the LQR Riccati solution at the
            # centre of P (the pragmatic terminal cost of the end of Section 3.3), on x only
            Pa = None
            if model.P_cost is None:
                from .target import lqr_terminal
                Pa = np.zeros((n + nd, n + nd))
                Pa[:n, :n] = lqr_terminal(model).at(None)["P"]
            self.ctrl = Controller.uncertified(self.aug, horizon, iterations=iterations, tol=tol, backend=backend,
                                               P=Pa)
            self.certificate = None
        self.kernel = self.ctrl.kernel
        self.xbox = admissible_state_box(model)
        self.pbox = np.asarray(model.parameter_set, float).reshape(-1, 2)
        self.u_lo, self.u_hi = np.asarray(model.input_bounds, float).T
        Cd = dist.Cd()
        C_const = None if self.aug.C_expr.free_symbols else np.asarray(self.aug.C(), float)
        self._C_aug = (lambda rho: C_const) if C_const is not None else (lambda rho: self.aug.C(rho))
        self.selector = TargetSelector(model, dist, self._blocks,
                                       lambda rho: (self._C_aug(rho)[:, :n], Cd))
        self.Qe = dist.Qe if Qe is None else np.asarray(Qe, float)
        self.Re = dist.Re if Re is None else np.asarray(Re, float)
        self.P0 = P0
        self.reset()

    # ---- pieces
    def _AB_aug(self, rho):
        A, B = self.kernel.AB(np.atleast_2d(rho))
        return A[0], B[0]

    def _blocks(self, rho):
        """(A, B, B_d) of (3.23) at rho, discrete time (the augmented model's blocks)."""
        A, B = self._AB_aug(rho)
        n = self.n
        return A[:n, :n], B[:n], A[:n, n:]

    def _augmented_terminal(self, rho):
        """The certificate's P, F, W on [x; d]: P_aug = diag(P, 0), F_aug = [F, 0] and the set
        translated to the target (the controller subtracts [x_s; d_hat]) and scaled by gamma;
        the d block of W is I (the predicted d equals d_hat exactly, so it never binds)."""
        n, nd = self.n, self.nd
        d = self.base_terminal.at(np.zeros(self.model.n_rho) if rho is None else np.asarray(rho, float)[:])
        Pa = np.zeros((n + nd, n + nd))
        Pa[:n, :n] = d["P"]
        Fa = np.zeros((self.m, n + nd))
        Fa[:, :n] = d["F"]
        Wa = np.eye(n + nd)
        Wa[:n, :n] = d["W"] / self._gamma ** 2
        return {"P": Pa, "F": Fa, "W": Wa}

    def _gamma_of(self, x_s, u_s):
        """Scale of the translated terminal set: it lies in X and its terminal inputs in U."""
        g = 1.0
        for i, um in enumerate(self.u_max):
            if np.isfinite(um) and um > 0:
                g = min(g, min(self.u_hi[i] - u_s[i], u_s[i] - self.u_lo[i]) / um)
        for j, xb in self.xbar.items():
            lo, hi = self.xbox[j]
            if xb > 0 and (np.isfinite(lo) or np.isfinite(hi)):
                g = min(g, min(hi - x_s[j], x_s[j] - lo) / xb)
        return float(g)

    def _C_full(self, rho):
        return self._C_aug(rho)

    # ---- state
    def reset(self, x_hat0=None, d_hat0=None):
        """Restart the estimator at [x_hat0; d_hat0] and the controller cold.

        Parameters
        ----------
        x_hat0 : array_like, shape (n,), optional
            Initial state estimate (default 0).
        d_hat0 : array_like, shape (nd,), optional
            Initial disturbance estimate (default 0).
        """
        n, nd = self.n, self.nd
        xa = np.zeros(n + nd)
        if x_hat0 is not None:
            xa[:n] = np.asarray(x_hat0, float).reshape(n)
        if d_hat0 is not None:
            xa[n:] = np.asarray(d_hat0, float).reshape(nd)
        self.kf = QLPVKalmanFilter(lambda r: self._AB_aug(r)[0], lambda r: self._AB_aug(r)[1], self._C_full,
                                   self.Qe, self.Re, xa, self.P0)
        self._u_prev = None
        self._rho_prev = None
        self._rho_s = None
        self.ctrl.reset()

    @property
    def N(self):
        """The prediction horizon N."""
        return self.ctrl.N

    @property
    def L(self):
        """The number of qLMPC iterations per step."""
        return self.ctrl.L

    @property
    def certified(self):
        """Whether a verified certificate is used with the terminal constraint on."""
        return self.verified is not None and self.ctrl.use_terminal_set

    @property
    def status(self):
        """What the controller is: the inner Controller's status with certified, message, disturbances."""
        if self.certified:
            msg = (f"certified around the target ({self.verified.status}): {self.certificate['method']} certificate "
                   f"{self.certificate['sha256'][:12]}..., verified {self.verified.checked}; terminal set translated "
                   "to x_s and scaled into the admissible set; per step checked: u_s and x_s strictly inside the "
                   "bounds (gamma > 0), rho_s in P, and the offset term o(rho_N) on the terminal step (not proven "
                   "over the set)")
        elif self.verified is not None:
            msg = "uncertified: certificate loaded but the terminal constraint is off (Section 3.5.2)"
        else:
            msg = "uncertified: offset-free qLMPC without terminal constraint (Section 3.5.2)"
        st = dict(self.ctrl.status)
        st.update({"certified": self.certified, "message": msg,
                   "certificate": None if self.certificate is None else self.certificate["sha256"],
                   "verdict": None if not self.certified else self.verified.status,
                   "disturbances": self.dist.names})
        return st

    # ---- one step
    def step(self, y, r):
        """One step at the measured output y for the set point r (estimator, target (3.19), qLMPC).

        Never raises on a numerical failure: a non-finite estimate restarts the estimator, a
        target or offset term the certificate does not cover flags the step, and the inner
        Controller step falls back with a flag.

        Parameters
        ----------
        y : array_like, shape (p,)
            The measured output.
        r : array_like, shape (p,)
            The set point.

        Returns
        -------
        OffsetFreeStep
            The applied input, estimates, target and checks; ``flag`` joins every flag of the step.
        """
        try:
            y = _floats(y).reshape(-1)                     # 10**400 is inf (no OverflowError)
            r = _floats(r).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise OffsetFreeError(f"step: y and r must be numbers ({exc})") from None
        try:
            return self._step(y, r)
        except Exception as exc:        # noqa: BLE001 - flagged, never raised
            # the estimator (a singular innovation covariance after a huge measurement:
            # LinAlgError), the target selector's SVD or the offset check can fail on hostile
            # numbers; the step then applies the inner controller's emergency input (shifted
            # previous input or the clipped steady input) and restarts the estimator
            why = f"step failed ({type(exc).__name__}: {' '.join(str(exc).split())[:120]})"
            with np.errstate(all="ignore"):
                res = self.ctrl.step(np.full(self.n + self.nd, np.nan))
            self.reset()
            nan_n, nan_d = np.full(self.n, np.nan), np.full(self.nd, np.nan)
            return OffsetFreeStep(u=res.u, x_hat=nan_n, d_hat=nan_d, x_s=nan_n.copy(), u_s=np.full(self.m, np.nan),
                                  rho_s=np.full(self.model.n_rho, np.nan), target=None, inner=res,
                                  flag=f"{why}: estimator restarted; {res.flag}")

    def _step(self, y, r):
        """:meth:`step` (raises on a numerical failure; the caller flags it)."""
        model, n = self.model, self.n
        kf = self.kf
        flags = []
        if self._u_prev is not None:
            kf.predict(self._rho_prev, self._u_prev)                       # (3.23), Section 4.4.1
        u_for_rho = self._u_prev if self._u_prev is not None else np.zeros(self.m)
        kf.update(y, model.schedule(kf.x[:n], u_for_rho))
        x_hat, d_hat = kf.x[:n].copy(), kf.x[n:].copy()
        if not (np.isfinite(x_hat).all() and np.isfinite(d_hat).all()):
            flags.append("estimate not finite: estimator restarted at the measured outputs")
            self.reset()
            x_hat, d_hat = np.zeros(n), np.zeros(self.nd)
        # target selector (3.19), rho_s frozen and iterated like the qLMPC's scheduling
        if self._rho_s is None:
            from .target import steady_state
            try:
                C0, Cd = self.selector.C_of(np.zeros(model.n_rho))
                xs0, us0 = steady_state(model, r - Cd @ d_hat, C=C0, kernel=_BaseAB(self))
                self._rho_s = model.schedule(xs0, us0)
            except Exception:
                self._rho_s = model.schedule(np.zeros(n), np.zeros(self.m))
        rho_s = self._rho_s
        for _ in range(self.ctrl.L):
            x_s, u_s, tinfo = self.selector.solve(r, d_hat, rho_s)
            rho_s = model.schedule(x_s, u_s)
        self._rho_s = rho_s
        target_ok = offset_ok = offset = succ = margin = None
        gamma = None
        if self.verified is not None:
            gamma = self._gamma_of(x_s, u_s)
            rho_in = bool(np.all(rho_s >= self.pbox[:, 0] - 1e-12) and np.all(rho_s <= self.pbox[:, 1] + 1e-12))
            target_ok = bool(gamma > 0 and rho_in and tinfo["residual"] <= TARGET_TOL
                             and not tinfo["status"].startswith("infeasible"))
            if not target_ok:
                why = []
                if gamma <= 0:
                    why.append(f"u_s or x_s not strictly inside the bounds (gamma = {gamma:.3g})")
                if not rho_in:
                    why.append("rho_s outside P")
                if tinfo["residual"] > TARGET_TOL or tinfo["status"].startswith("infeasible"):
                    why.append(f"target {tinfo['status']} (residual {tinfo['residual']:.2g})")
                flags.append("target not certified: " + "; ".join(why))
            self._gamma = max(gamma, self.gamma_floor)
        res = self.ctrl.step(np.concatenate([x_hat, d_hat]), np.concatenate([x_s, d_hat]), u_s)
        if res.flag:
            flags.append(res.flag)
        if self.verified is not None and self.ctrl.use_terminal_set and np.isfinite(res.X).all():
            offset, succ, margin = self._offset_check(res, x_s, u_s, d_hat)
            offset_ok = bool(succ <= 1.0 + 1e-6 and margin >= -self.check_tol * max(1.0, abs(res.cost)))
            if not offset_ok:
                flags.append(f"offset term not covered on the terminal step (|o| = {offset:.3g}, successor "
                             f"{succ:.6g} of the set radius 1, decrease margin {margin:.3g})")
        u = res.u
        self._u_prev = u.copy()
        self._rho_prev = model.schedule(x_hat, u)
        return OffsetFreeStep(u=u, x_hat=x_hat, d_hat=d_hat, x_s=x_s, u_s=u_s, rho_s=rho_s, target=tinfo,
                              gamma=gamma, target_ok=target_ok, offset=offset, offset_ok=offset_ok,
                              successor_value=succ, decrease_margin=margin, inner=res, flag="; ".join(flags))

    def _offset_check(self, res, x_s, u_s, d_hat):
        """The terminal step of the prediction about the target with the offset term (module
        docstring, step 4): (max |o(rho_N)|, successor value z' W_s z of x_{N+1}, decrease margin
        -(V(z_{N+1}) - V(z_N) + l(z_N, v_N)))."""
        n, model = self.n, self.model
        xN = res.X[-1][:n]
        rhoN = res.rho_N
        A, B, Bd = self._blocks(rhoN)
        tN = self.base_terminal.at(rhoN)
        zN = xN - x_s
        uN = np.clip(u_s + tN["F"] @ zN, self.u_lo, self.u_hi)
        vN = uN - u_s
        o = A @ x_s + B @ u_s + Bd @ d_hat - x_s                       # offset term about the target
        z1 = A @ zN + B @ vN + o
        rho1 = model.schedule(x_s + z1, uN)
        t1 = self.base_terminal.at(rho1)
        g2 = self._gamma ** 2
        succ = float(z1 @ t1["W"] @ z1) / g2
        stage = float(zN @ model.Q @ zN + vN @ model.R @ vN)
        margin = -(float(z1 @ t1["P"] @ z1) - float(zN @ tN["P"] @ zN) + stage)
        return float(np.max(np.abs(o))), succ, margin


class _BaseAB:
    """A(rho), B(rho) of the model (blocks of the augmented kernel) for steady_state."""

    def __init__(self, ctrl):
        self.ctrl = ctrl

    def AB(self, rho):
        A, B, _ = self.ctrl._blocks(np.asarray(rho, float)[0])
        return A[None], B[None]


# ------------------------------------------------------------------------------ closed loop
def simulate_offset_free(ctrl, x0, steps, reference, *, plant=None, input_bias=None, output_bias=None,
                         substeps=10, x_hat0=None, noise_std=0.0, seed=0):
    """Closed loop of an offset-free controller with the model's plant plus constant biases.

    The plant gets ``u + input_bias`` and is measured as ``y = C x + output_bias`` (+ noise);
    the biases default to ``[disturbance.simulation]``.  A plain state-space
    :class:`Controller` may be run for comparison (full state, target by
    lpvcert.runtime.target.steady_state without a disturbance).  Steps never raise: flags are
    recorded; the run stops early (flagged) if the plant state becomes non-finite.

    Parameters
    ----------
    ctrl : OffsetFreeController or Controller
        The controller.
    x0 : array_like, shape (n,)
        The initial plant state.
    steps : int
        Number of samples.
    reference : array_like, shape (p,), or callable
        The set point r, or a callable ``k -> r``.
    plant : {None, "nonlinear", "qlpv"}, optional
        The plant (as in lpvcert.runtime.closedloop.simulate).
    input_bias : array_like, shape (m,), optional
        Constant input disturbance of the plant.
    output_bias : array_like, shape (p,), optional
        Constant output disturbance of the measurement.
    substeps : int, optional
        RK4 sub-steps per sample for a continuous-time plant.
    x_hat0 : array_like, shape (n,), optional
        Initial state estimate (default: x0).
    noise_std : float, optional
        Standard deviation of white measurement noise.
    seed : int, optional
        Seed of the noise.

    Returns
    -------
    dict
        A run (schema lpvcert.run/1) with ``y`` and an ``offset_free`` section (biases,
        estimates, targets, gamma and the per-step checks).

    Raises
    ------
    ValueError
        If ``plant`` is not None, "nonlinear" or "qlpv".
    """
    import time

    from .closedloop import MONITORS, RUN_SCHEMA, summarize
    from .target import steady_state

    offset_free = isinstance(ctrl, OffsetFreeController)
    model = ctrl.model
    dist = model.disturbance
    n, m = model.n, model.m
    ub = np.zeros(m) if input_bias is None and dist is None else (
        dist.input_bias if input_bias is None else np.asarray(input_bias, float).reshape(m))
    C0 = model.C(np.zeros(model.n_rho)) if model.C_expr is not None else np.eye(n)
    p = C0.shape[0]
    yb = np.zeros(p) if output_bias is None and dist is None else (
        dist.output_bias if output_bias is None else np.asarray(output_bias, float).reshape(p))
    if plant not in (None, "nonlinear", "qlpv"):
        raise ValueError(f"plant must be 'nonlinear' or 'qlpv', got {plant!r}")
    use_nl = (model.nonlinear is not None) if plant is None else plant == "nonlinear"
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, float).reshape(n)
    if offset_free:
        ctrl.reset(x if x_hat0 is None else x_hat0)
    else:
        ctrl.reset()
    X, U, Y, flags, wall, cpu = [x.copy()], [], [], [], [], []
    monitors = [k for k in MONITORS if k != "kkt_residual"]      # the KKT residual: lpvcert.runtime.kkt on demand
    mon = {k: [] for k in monitors}
    extra = {k: [] for k in ("x_hat", "d_hat", "x_s", "u_s", "gamma", "target_ok", "offset", "offset_ok",
                             "successor_value", "target_status")}
    cache = {}
    for k in range(steps):
        r = np.atleast_1d(np.asarray(reference(k) if callable(reference) else reference, float))
        y = model.C(model.schedule(x, np.zeros(m))) @ x if model.C_expr is not None else x.copy()
        y = y + yb + (noise_std * rng.standard_normal(len(y)) if noise_std else 0.0)
        Y.append(y.tolist())
        c0, w0 = time.thread_time(), time.perf_counter()
        if offset_free:
            res = ctrl.step(y, r)
            for key in ("x_hat", "d_hat", "x_s", "u_s"):
                extra[key].append(np.asarray(getattr(res, key)).tolist())
            for key in ("gamma", "target_ok", "offset", "offset_ok", "successor_value"):
                extra[key].append(getattr(res, key))
            extra["target_status"].append(res.target["status"])
            inner = res.inner
        else:
            key = tuple(r)
            if key not in cache:
                cache[key] = steady_state(model, r, kernel=ctrl.kernel)
            xs, us = cache[key]
            res = inner = ctrl.step(x, xs, us)
            extra["x_s"].append(xs.tolist())
            extra["u_s"].append(us.tolist())
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)           # the whole step: estimator, target, qLMPC
        for key in monitors:
            mon[key].append(getattr(inner, key))
        flags.append(res.flag)
        u = np.asarray(res.u, float)
        U.append(u.tolist())
        x = np.asarray(model.plant_step(x, u + ub, substeps=substeps, use_nonlinear=use_nl), float)
        X.append(x.copy())
        if not np.all(np.isfinite(x)):
            flags[-1] = (flags[-1] + "; " if flags[-1] else "") + "plant state not finite: simulation stopped"
            break
    K = len(U)
    Ts = float(model.Ts or 1.0)
    st = ctrl.status
    return {
        "schema": RUN_SCHEMA, "certificate": st["certificate"], "certified": st["certified"],
        "status": st["message"], "model": {"name": model.name, "sha256": model.sha256},
        "Ts": Ts, "horizon": ctrl.N, "iterations": ctrl.L, "terminal_constraint": st["terminal_constraint"],
        "kernel": st["kernel"], "plant": "nonlinear" if use_nl else "qlpv",
        "states": list(model.states), "inputs": list(model.inputs),
        "t": [k * Ts for k in range(K)], "x": [v.tolist() for v in X], "u": U, "y": Y,
        "step_time_s": wall, "step_cpu_s": cpu,
        "monitors": mon, "flags": flags,
        "summary": summarize(mon, flags, U, np.asarray(model.input_bounds, float)),
        "offset_free": {"enabled": offset_free, "disturbances": list(dist.names) if (dist and offset_free) else [],
                        "input_bias": ub.tolist(), "output_bias": yb.tolist(), **extra},
    }
