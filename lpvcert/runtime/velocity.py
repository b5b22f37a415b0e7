"""Velocity-form qLMPC (Chapter 4): the online problem (4.16) on the velocity model (4.10).

    min_{DU}  sum_{i=0}^{N-1} ||y_i - y_sp||_Q1^2 + ||delta x_i||_Q2^2 + ||Du_i||_R^2
              + ||y_N - y_sp||_P^2,   P = alpha Q1                                     (4.11), (4.16a)
    s.t.      xi_{i+1} = A(rho_i) xi_i + B(rho_i) Du_i,  y_i = C(rho_i) xi_i           (4.16b)
              h_c(x_i) <= b (states), h_c(y_i) <= b (outputs), i = 1..N in qLPV form   (4.16c), (3.21)/(3.22)
              u_i = u_{k-1} + sum_{j<=i} Du_j in U, i = 0..N-1                         (4.16d)
              delta x_N = 0                                                             (4.16e)

condensed at a frozen scheduling sequence rho_0..rho_N (xi_i = Phi_i xi_0 + Gamma_i DU) into a QP
in DU with the equality (4.16e) and the inequalities, solved by DAQP (equality rows: sense 5), or
the whole step in one compiled call (backend "numba", lpvcert.runtime._numba_velocity).
qLMPC iterations as in Figure 3.1a: the scheduling of the next QP comes from the states
x_i = x_k + ... predicted by the last QP's solution (the absolute state is carried as in
lpvcert.model.velocity), until max |DU^l - DU^(l-1)| <= tol or ``iterations`` QPs.  The warm
start is Step I of Theorem 4.1: the previous DU* shifted, with Du_{k+N} = 0 appended (and its
predicted states shifted for the first scheduling).  The set point may change at any step.

No cvxpy: numpy, DAQP and (optionally) numba.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .controller import ControllerError, _check_size, _floats
from .qp import _daqp


class VelocityControllerError(ControllerError):
    """A velocity-form controller cannot be built (bad settings, or a refused certificate)."""


@dataclass
class VelocityStep:
    """One step of the velocity-form qLMPC (4.16): the applied input, the prediction, the monitors.

    Returned by :meth:`VelocityController.step`; a failed step is flagged (``flag``), never
    raised.

    Parameters
    ----------
    u : ndarray, shape (m,)
        The input applied at step k.
    du : ndarray, shape (m,)
        u - u_{k-1}.
    DU : ndarray, shape (N, m)
        The input increments Du_k..Du_{k+N-1} of the last QP.
    U : ndarray, shape (N, m)
        The predicted inputs u_{k-1} + cumulative sums of DU (4.16d).
    Y : ndarray, shape (N+1, l)
        Predicted outputs y_k..y_{k+N}.
    X : ndarray, shape (N+1, nx)
        Predicted states.
    XI : ndarray, shape (N+1, n)
        Predicted velocity states xi = [y; delta x] of (4.10).
    cost : float
        J_k (4.16a) of the last QP's solution at its scheduling.
    iterations : int
        qLMPC iterations (QPs) run.
    delta : float
        max |DU^l - DU^(l-1)| of the last iteration.
    terminal_velocity : float
        max |delta x_N| (zero by (4.16e) up to the solver's tolerance).
    violation : float
        Largest predicted nonlinear-constraint value above its bound (evaluated on the
        predicted states with the exact h_c).
    flag : str, optional
        "" or why the step fell back (held u_{k-1}).
    qp_status : str, optional
        "optimal" or the QP solver's failure.
    build_s, solve_s : float, optional
        Thread CPU seconds spent building and solving the QPs (the runtime's one clock).
    info : dict, optional
        Further monitors ("cost_decrease" J_{k-1} - J_k at an unchanged set point, "step_s",
        "backend", ...).
    """

    u: np.ndarray
    du: np.ndarray
    DU: np.ndarray
    U: np.ndarray
    Y: np.ndarray
    X: np.ndarray
    XI: np.ndarray
    cost: float
    iterations: int
    delta: float
    terminal_velocity: float
    violation: float
    flag: str = ""
    qp_status: str = "optimal"
    build_s: float = 0.0
    solve_s: float = 0.0
    info: dict = field(default_factory=dict)


class VelocityController:
    """Velocity-form qLMPC (module docstring) of a :class:`lpvcert.model.velocity.VelocityModel`.

    Built from a certificate only through :meth:`from_certificate` (a VerifiedCertificate);
    otherwise uncertified.

    Parameters
    ----------
    model : VelocityModel
        The velocity model (4.10).
    horizon, iterations : int
        N and the qLMPC iteration limit L.
    tol : float
        The iteration stop max |DU^l - DU^(l-1)| <= tol.
    constraints : list of str, optional
        Names of the model's [constraints] to impose (default: the active ones).
    P : ndarray, optional
        The terminal offset weight (default alpha Q1; a certificate's P when built from one).
    Q, R : ndarray, optional
        Override the model's weights (uncertified tuning studies).
    certificate : VerifiedCertificate, optional
        Set by :meth:`from_certificate`.
    backend : {None, "numpy", "numba"}
        "numba": the compiled step (lpvcert.runtime._numba_velocity; a QP it cannot finish goes
        to DAQP), "numpy": numpy + DAQP; None: LPVCERT_KERNEL, else numba when it imports.
    """

    def __init__(self, model, horizon=20, iterations=5, tol=1e-6, constraints=None, P=None, Q=None, R=None,
                 certificate=None, backend=None):
        if getattr(model, "type", None) != "velocity":
            raise VelocityControllerError("a VelocityController needs a velocity model (model type 'velocity')")
        if not isinstance(horizon, int) or horizon < 1:
            raise VelocityControllerError(f"horizon must be a positive integer, got {horizon!r}")
        if not isinstance(iterations, int) or iterations < 1:
            raise VelocityControllerError(f"iterations must be a positive integer, got {iterations!r}")
        _check_size(horizon, model.nx + model.l, model.m, error=VelocityControllerError)
        if not _daqp():
            raise VelocityControllerError("the velocity-form controller needs the QP solver daqp")
        self.model, self.N, self.L, self.tol = model, horizon, iterations, float(tol)
        names = [c.name for c in model.constraints]
        if constraints is None:
            sel = [c for c in model.constraints if c.active]
        else:
            for c in constraints:
                if c not in names:
                    raise VelocityControllerError(f"{c!r} is not a constraint of {model.name} ({', '.join(names)})")
            sel = [c for c in model.constraints if c.name in constraints]
        self.constraints = sel
        self._cfun = [(c, *c.functions()) for c in sel]
        l = model.l
        self.Q = np.asarray(model.Q if Q is None else Q, float)
        self.Q1, self.Q2 = self.Q[:l, :l], self.Q[l:, l:]
        self.R = np.asarray(model.R if R is None else R, float)
        self.P = np.asarray(model.P_terminal if P is None else P, float)
        self.certificate = certificate
        self.certified = certificate is not None
        self.y_sp = np.asarray(model.simulation.get("y_sp", np.zeros(l)), float)
        self.kernel = self._make_kernel(backend)
        self.backend = "numba" if self.kernel is not None else "numpy"
        self.kernel_fallbacks = 0
        self.reset()

    def _make_kernel(self, backend):
        """The compiled step (lpvcert.runtime._numba_velocity) or None (the numpy/DAQP path).

        Parameters
        ----------
        backend : {None, "numpy", "numba"}
            None: LPVCERT_KERNEL if set, else the compiled step when numba imports; an explicit
            "numba" that cannot be built raises, the default falls back with a notice on stderr.

        Returns
        -------
        VelocityKernel or None
        """
        import os

        from .controller import select_backend
        explicit = backend is not None or bool(os.environ.get("LPVCERT_KERNEL"))
        try:
            name = select_backend(backend)
        except ControllerError as exc:
            raise VelocityControllerError(str(exc)) from None
        if name != "numba":
            return None
        from ._numba_velocity import VelocityKernel
        k = VelocityKernel(self.model, self.constraints, self.N, self.L, self.tol, self.Q1, self.Q2, self.R, self.P)
        if k.exact:
            return k
        if explicit:
            raise VelocityControllerError(f"backend 'numba': the compiled velocity step of {self.model.name} is "
                                          f"unusable ({k.error})")
        import sys
        print(f"lpvcert: compiled velocity step unusable for {self.model.name} ({k.error}); running numpy/DAQP",
              file=sys.stderr)
        return None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_certificate(cls, verified, horizon=None, iterations=5, tol=1e-6, constraints=None, backend=None, **kw):
        """The controller of a verified Theorem 4.1 certificate (VerifiedCertificate only).

        Parameters
        ----------
        verified : lpvcert.verify.VerifiedCertificate
            Today's verdict of a theorem-4.1 certificate.
        horizon, iterations, tol, constraints
            What a certified controller may choose (the certificate's N by default).
        backend : {None, "numpy", "numba"}
            The step's implementation (same problem, same results to rounding).

        Returns
        -------
        VelocityController
        """
        from ..verify import VerifiedCertificate
        if not isinstance(verified, VerifiedCertificate):
            raise VelocityControllerError("a certified velocity-form controller takes a VerifiedCertificate "
                                          "(lpvcert.runtime.load_verified)")
        if kw:
            raise VelocityControllerError(f"options {', '.join(sorted(kw))} cannot be changed on a certificate")
        cert = verified.certificate
        res = cert.result
        model = cert.model
        P = np.asarray(res["P"], float)
        alpha = float(res["alpha"])
        if not np.allclose(P, alpha * model.Q1, rtol=1e-12, atol=0):
            raise VelocityControllerError("the certificate's P is not alpha Q1 (Theorem 4.1)")
        N = int(horizon or cert.settings.get("horizon") or model.synthesis_defaults.get("horizon") or 20)
        return cls(model, horizon=N, iterations=iterations, tol=tol, constraints=constraints, P=P,
                   certificate=verified, backend=backend)

    @property
    def status(self):
        """What the controller is worth: certified (today's verdict of its Theorem 4.1 certificate) or not."""
        if self.certificate is None:
            return {"certified": False, "status": "uncertified",
                    "message": f"UNCERTIFIED: velocity-form qLMPC (4.16) of model '{self.model.name}' without a "
                               "Theorem 4.1 certificate (Assumptions A.1, A.2 not checked)"}
        v = self.certificate
        return {"certified": True, "status": v.status, "method": v.method, "sha256": v.sha256,
                "message": f"{'PROVEN' if v.proven else 'SAMPLED'} {v.method} certificate of model "
                           f"'{self.model.name}': A.1 and A.2 hold on the scheduling set; velocity-form qLMPC "
                           f"(4.16), N = {self.N}, P = alpha Q1"}

    def reset(self):
        """Forget the kept solution: the next step starts cold (no shifted warm start)."""
        self._DU = None           # last optimal DU (N, m)
        self._X = None            # its predicted states x_{k+1..k+N}
        self._J = None
        self._ysp_last = None
        if getattr(self, "kernel", None) is not None:
            self.kernel.reset()
            self.kernel._DU_warm = False

    def set_point(self, y_sp):
        """Change the set point y_sp of (4.16a) (it may change at any step).

        Parameters
        ----------
        y_sp : array_like, shape (l,)
            The new output set point.

        Raises
        ------
        VelocityControllerError
            When it is not l finite numbers.
        """
        # a copy: a view would alias the caller's array (its later writes would move the set
        # point; a read-only one is another numba type for the compiled step)
        y = np.array(_floats(y_sp)).reshape(-1)
        if y.shape != (self.model.l,) or not np.all(np.isfinite(y)):
            raise VelocityControllerError(f"the set point needs {self.model.l} finite numbers")
        self.y_sp = y

    # ------------------------------------------------------------------ prediction
    def _matrices(self, X, U):
        """(4.10) matrices at rho_i = varrho(x_i, u_i), i = 0..N (u_N = u_{N-1})."""
        m = self.model
        return m.matrices(m.schedule(X, U))

    def _condense(self, mats, xi0):
        """xi_i = Phi_i xi0 + G_i DU and x_i - x_0 = Px_i xi0 + Gx_i DU for i = 0..N."""
        A, B, C, Ax, Bx = mats
        N, mu = self.N, self.model.m
        n, nx = A.shape[1], Ax.shape[1]
        nv = N * mu
        Phi = np.empty((N + 1, n)); G = np.zeros((N + 1, n, nv))
        Px = np.zeros((N + 1, nx)); Gx = np.zeros((N + 1, nx, nv))
        Phi[0] = xi0
        for i in range(N):
            sl = slice(i * mu, (i + 1) * mu)
            Phi[i + 1] = A[i] @ Phi[i]
            G[i + 1] = A[i] @ G[i]
            G[i + 1][:, sl] += B[i]
            Px[i + 1] = Px[i] + Ax[i] @ Phi[i]
            Gx[i + 1] = Gx[i] + Ax[i] @ G[i]
            Gx[i + 1][:, sl] += Bx[i]
        return Phi, G, Px, Gx

    def _qp(self, mats, xi0, x0, u_prev, Xlin, Ylin):
        """The condensed QP (1/2 DU'H DU + g'DU, E DU = e, Ci DU <= di) and its pieces."""
        mdl, N, mu = self.model, self.N, self.model.m
        l = mdl.l
        C = mats[2]
        Phi, G, Px, Gx = self._condense(mats, xi0)
        ysp = self.y_sp
        nv = N * mu
        Yg = C @ G                                                  # (N+1, l, nv): y_i = Yg_i DU + yc_i
        yc = np.einsum("iab,ib->ia", C, Phi) - ysp
        W = np.concatenate([np.broadcast_to(self.Q1, (N, l, l)), self.P[None]])
        WY = W @ Yg
        Dg, dc = G[:N, l:], Phi[:N, l:]                             # delta x_i, i < N
        QD = self.Q2 @ Dg
        H = (np.kron(np.eye(N), 2 * self.R) + 2 * np.einsum("ian,iam->nm", Yg, WY)
             + 2 * np.einsum("ian,iam->nm", Dg, QD))
        g = 2 * np.einsum("ian,ia->n", WY, yc) + 2 * np.einsum("ian,ia->n", QD, dc)
        c0 = float(np.einsum("ia,iab,ib->", yc, W, yc) + np.einsum("ia,ab,ib->", dc, self.Q2, dc))
        # (4.16e) delta x_N = 0
        E, e = G[N][l:], -Phi[N][l:]
        rows, up, lo = [], [], []
        # (4.16d): u_i = u_prev + sum_{j<=i} Du_j within the input bounds
        S = np.kron(np.tril(np.ones((N, N))), np.eye(mu))
        ub, lb = mdl.input_bounds[:, 1], mdl.input_bounds[:, 0]
        fin_u, fin_l = np.tile(np.isfinite(ub), N), np.tile(np.isfinite(lb), N)
        if fin_u.any() or fin_l.any():
            keep = fin_u | fin_l
            rows.append(S[keep])
            up.append(np.where(fin_u, np.tile(ub, N) - np.tile(u_prev, N), np.inf)[keep])
            lo.append(np.where(fin_l, np.tile(lb, N) - np.tile(u_prev, N), -np.inf)[keep])
        # (4.16c): state bounds and nonlinear constraints on x_1..x_N (or y_1..y_N), (3.22) at Xlin
        xb = mdl.state_bounds
        for j in range(mdl.nx):
            if np.isfinite(xb[j]).any():
                Rj = Gx[1:, j, :]
                base = x0[j] + Px[1:, j]
                rows.append(Rj); up.append(xb[j, 1] - base); lo.append(xb[j, 0] - base)
        for c, h, jac in self._cfun:
            lin = Xlin if c.on == "states" else Ylin
            J = jac(lin)[:, 0, :]                                   # (N, nv_c)
            b = c.upper - h(lin)[:, 0] + np.einsum("ij,ij->i", J, lin)
            if c.on == "states":
                Rr = np.einsum("ij,ijk->ik", J, Gx[1:])
                base = np.einsum("ij,ij->i", J, x0 + Px[1:])
            else:
                Rr = np.einsum("ij,ijk->ik", J, Yg[1:])
                base = np.einsum("ij,ij->i", J, np.einsum("iab,ib->ia", C[1:], Phi[1:]))
            rows.append(Rr); up.append(b - base); lo.append(np.full(N, -np.inf))
        Ci = np.vstack(rows) if rows else np.zeros((0, nv))
        du = np.concatenate(up) if up else np.zeros(0)
        dl = np.concatenate(lo) if lo else np.zeros(0)
        # rows no Du can change (x_1 and y_1 under (4.20), where B has no position rows) are
        # fixed by the current state: they are dropped (their value is reported as a violation)
        free = np.any(Ci != 0, axis=1)
        Ci, du, dl = Ci[free], du[free], dl[free]
        return dict(H=H, g=g, c0=c0, E=E, e=e, Ci=Ci, du=du, dl=dl, Phi=Phi, G=G, Px=Px, Gx=Gx, C=C)

    def _solve(self, q):
        daqp = _daqp()
        # rows scaled to unit norm: the feasibility tolerance is a distance in DU (the obstacle
        # rows carry Ts^2-small coefficients; an absolute tolerance would be loose on them)
        sc = 1.0 / np.linalg.norm(q["Ci"], axis=1) if len(q["Ci"]) else np.zeros(0)
        A = np.ascontiguousarray(np.vstack([q["E"], q["Ci"] * sc[:, None]]), float)
        bu = np.ascontiguousarray(np.concatenate([q["e"], q["du"] * sc]), float)
        bl = np.ascontiguousarray(np.concatenate([q["e"], q["dl"] * sc]), float)
        sense = np.zeros(len(bu), np.int32)
        sense[:len(q["e"])] = 5                                     # equality rows (4.16e)
        H = np.ascontiguousarray(0.5 * (q["H"] + q["H"].T), float)
        try:
            # primal_tol 1e-9 (DAQP's default 1e-6 lets a prediction cross an obstacle row by up to
            # 1e-6 for a lower cost): the feasibility tolerance of the compiled solve as well
            DU, _, flag, info = daqp.solve(H, np.ascontiguousarray(q["g"], float), A, bu, bl, sense,
                                           primal_tol=1e-9)
        except Exception as exc:   # a solver crash is a failed step, never an exception online
            return None, f"daqp error: {exc}"
        if flag not in (1, 2):
            return None, {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit",
                          -5: "nonconvex", -6: "overdetermined initial active set"}.get(flag, f"daqp exit {flag}")
        return np.asarray(DU, float), "optimal"

    def _trajectory(self, q, DU, x0):
        XI = q["Phi"] + q["G"] @ DU
        X = x0 + q["Px"] + q["Gx"] @ DU
        Y = np.einsum("iab,ib->ia", q["C"], XI)
        return XI, X, Y

    # ------------------------------------------------------------------ the step
    def step(self, x, u_prev, xi=None, y_sp=None, x_prev=None):
        """One step from the plant's state ``x`` (or its estimate) and the last input ``u_prev``.

        Never raises on numbers: a state or input that is not finite, a step that fails
        numerically or ends in a non-finite input gives a flagged step that holds the previous
        input (clipped into the input bounds; zero when it is not finite) and restarts the warm
        start cold.

        Parameters
        ----------
        x : array_like, shape (nx,)
            The plant's state x_k (or its estimate).
        u_prev : array_like, shape (m,)
            The last applied input u_{k-1}.
        xi : array_like, shape (l + nx,), optional
            The velocity state [y; delta x] (default: from the model,
            lpvcert.model.velocity.VelocityModel.velocity_state).
        y_sp : array_like, shape (l,), optional
            A new set point.
        x_prev : array_like, shape (nx,), optional
            x_{k-1} (discrete-time models: delta x_k = x_k - x_{k-1}).

        Returns
        -------
        VelocityStep
            The applied input, the prediction and the monitors (``flag`` "" or why it fell back).
        """
        t0 = time.thread_time()
        try:
            x = _floats(x).reshape(self.model.nx)          # 10**400 is inf (no OverflowError)
            u_prev = _floats(u_prev).reshape(self.model.m)
        except (TypeError, ValueError) as exc:
            raise VelocityControllerError(f"step: x must be {self.model.nx} numbers and u_prev "
                                          f"{self.model.m} ({exc})") from None
        if y_sp is not None:
            y = _floats(y_sp).reshape(-1)
            if y.shape == (self.model.l,) and not np.all(np.isfinite(y)):
                # a set point that is not finite is a hostile number, not a bad shape: the step
                # holds (flagged) and keeps the previous set point, as for a state not finite
                return self._hold(u_prev, "set point not finite (kept the previous one)", t0)
            self.set_point(y_sp)
        with np.errstate(all="ignore"):
            given = [x, u_prev] + [_floats(v) for v in (xi, x_prev) if v is not None]
            if not all(np.isfinite(v).all() for v in given):
                return self._hold(u_prev, "state not finite", t0)
            try:
                r = self._step(x, u_prev, xi, y_sp, x_prev, t0)
            except Exception as exc:                    # noqa: BLE001 - flagged, never raised
                msg = " ".join(str(exc).split())[:120]
                return self._hold(u_prev, f"step failed ({type(exc).__name__}: {msg})", t0)
            if not (np.isfinite(r.u).all() and np.isfinite(r.DU).all()):
                return self._hold(u_prev, "the solution is not finite", t0)
            # a set point like 1e300 (finite, so accepted) overflows the QP's gradient and cost:
            # DAQP and the compiled solve still return a finite DU, which is no solution of
            # anything; an unflagged step must have a finite cost (both paths report it)
            if not r.flag and not np.isfinite(r.cost):
                return self._hold(u_prev, "the QP data are not finite (set point or state too large)", t0)
            # a failed QP applies the Step I candidate u_prev + Du_k, inside the bounds only when
            # u_prev is the input the previous step applied: a u_prev outside the bounds (or any
            # other one) can put it outside (u_prev = 1e300 gave u = 1e300), so the step holds
            lo, hi = self.model.input_bounds[:, 0], self.model.input_bounds[:, 1]
            if not (np.all(r.u >= lo) and np.all(r.u <= hi)):
                tol = 1e-8 * np.maximum(1.0, np.maximum(np.abs(np.nan_to_num(lo)), np.abs(np.nan_to_num(hi))))
                if r.flag or np.any(r.u < lo - tol) or np.any(r.u > hi + tol):
                    return self._hold(u_prev, f"the input is outside its bounds ({r.flag or 'qp solution'})", t0)
                r.u = np.clip(r.u, lo, hi)          # the QP's feasibility tolerance (rows of unit norm)
        return r

    def _hold(self, u_prev, why, t0):
        """The flagged emergency step: hold u_{k-1} (clipped; 0 if not finite), no prediction, and
        start the next step cold."""
        mdl, N = self.model, self.N
        lo, hi = mdl.input_bounds[:, 0], mdl.input_bounds[:, 1]
        u = np.asarray(u_prev, float)
        u = np.clip(u if np.isfinite(u).all() else np.zeros(mdl.m), lo, hi)
        u = np.where(np.isfinite(u), u, 0.0)
        self._DU = self._X = self._J = None
        nan = float("nan")
        return VelocityStep(u=u.copy(), du=np.zeros(mdl.m), DU=np.zeros((N, mdl.m)), U=np.tile(u, (N, 1)),
                            Y=np.full((N + 1, mdl.l), nan), X=np.full((N + 1, mdl.nx), nan),
                            XI=np.full((N + 1, mdl.l + mdl.nx), nan), cost=nan, iterations=0, delta=nan,
                            terminal_velocity=nan, violation=nan,
                            flag=f"{why}: held the previous input (clipped)", qp_status="not solved",
                            info={"step_s": time.thread_time() - t0, "backend": self.backend})

    def _step(self, x, u_prev, xi, y_sp, x_prev, t0):
        """:meth:`step` on checked numbers."""
        mdl, N, mu = self.model, self.N, self.model.m
        x = np.asarray(x, float)
        u_prev = np.asarray(u_prev, float)
        if xi is None:
            xi = mdl.velocity_state(x, u_prev, x_prev=x_prev)
        xi = np.asarray(xi, float)
        # warm start (Step I of Theorem 4.1): shifted DU*, Du_{k+N} = 0; its states shifted
        DU = np.zeros(N * mu)
        Xs = np.empty((N + 1, mdl.nx))
        Xs[0] = x
        if self._DU is not None:
            DU[:-mu] = self._DU[1:].ravel()
            Xs[1:-1] = self._X[2:]                                   # x_k, x_{k+1..k+N} (last repeated)
            Xs[-1] = self._X[-1]
        else:
            Xs[1:] = x
        candidate = DU.copy()
        Ylin0 = np.empty((N, mdl.l))
        Ylin0[:] = xi[:mdl.l] if mdl.time == "continuous" else mdl.h(x)
        if self.kernel is not None:
            r = self._step_compiled(xi, x, u_prev, DU, Xs, Ylin0, t0)
            if r is not None:
                return r
            self.kernel_fallbacks += 1          # the compiled QP did not finish: numpy/DAQP
        Us = u_prev + np.cumsum(DU.reshape(N, mu), axis=0)
        Us = np.vstack([Us, Us[-1:]])
        flag, status, delta, it = "", "optimal", np.inf, 0
        build = solve = 0.0
        q = None
        Ylin = None
        for it in range(1, self.L + 1):
            tb = time.thread_time()
            mats = self._matrices(Xs, Us)
            if Ylin is None:
                Ylin = Ylin0
            q = self._qp(mats, xi, x, u_prev, Xs[1:], Ylin)
            ts = time.thread_time()
            new, status = self._solve(q)
            solve += time.thread_time() - ts
            build += ts - tb
            if new is None:
                flag = f"qp {status} at iteration {it}"
                break
            delta = float(np.max(np.abs(new - DU)))
            DU = new
            XI, X, Y = self._trajectory(q, DU, x)
            Xs = X
            Ylin = Y[1:]
            Us = u_prev + np.cumsum(DU.reshape(N, mu), axis=0)
            Us = np.vstack([Us, Us[-1:]])
            if delta <= self.tol:
                break
        if q is None or flag:
            # fall back to the Step I candidate (feasible for the previous prediction)
            DU = candidate
            if q is None:
                q = self._qp(self._matrices(Xs, Us), xi, x, u_prev, Xs[1:], np.tile(xi[:mdl.l], (N, 1)))
        XI, X, Y = self._trajectory(q, DU, x)
        cost = float(0.5 * DU @ q["H"] @ DU + q["g"] @ DU + q["c0"])
        DUm = DU.reshape(N, mu)
        viol = 0.0
        for c, h, _ in self._cfun:
            vals = h(X[1:] if c.on == "states" else Y[1:])[:, 0]
            viol = max(viol, float(np.max(vals - c.upper, initial=0.0)))
        return self._finish(DUm, u_prev, XI, X, Y, cost, it, delta, float(np.max(np.abs(XI[-1][mdl.l:]))), viol,
                            flag, status, build, solve, t0, {})

    def _step_compiled(self, xi, x, u_prev, DU, Xs, Ylin0, t0):
        """The step in one compiled call (lpvcert.runtime._numba_velocity); None when its QP
        did not finish (the caller then runs the numpy/DAQP path from the same warm start).

        Parameters
        ----------
        xi, x, u_prev : ndarray
            xi_k, x_k, u_{k-1}.
        DU, Xs, Ylin0 : ndarray
            The warm start (Step I), its states, the first linearization of output constraints.
        t0 : float
            thread CPU time (time.thread_time) at the start of the step.

        Returns
        -------
        VelocityStep or None
        """
        k = self.kernel
        if k._DU_warm:
            k.shift()                      # the previous step's active set, one stage on
        DUw = DU.copy()
        try:
            st, res, XI, X, Y = k.step(np.ascontiguousarray(xi, float), np.ascontiguousarray(x, float),
                                       np.ascontiguousarray(u_prev, float), self.y_sp, DUw, Xs.copy(), Ylin0)
        except Exception:           # never an exception online: the numpy path takes the step
            st = -1
        if st != 0:
            k.reset()
            k._DU_warm = False
            return None
        k._DU_warm = True
        DUm = DUw.reshape(self.N, self.model.m)
        info = {"qp_iterations": int(res[6]), "active_rows": int(res[7])}
        return self._finish(DUm, u_prev, XI.copy(), X.copy(), Y.copy(), float(res[3]), int(res[1]), float(res[2]),
                            float(res[5]), float(res[4]), "", "optimal", 0.0, 0.0, t0, info)

    def _finish(self, DUm, u_prev, XI, X, Y, cost, it, delta, tv, viol, flag, status, build, solve, t0, info):
        """The VelocityStep, the kept solution (warm start of the next step) and the cost monitor."""
        U = u_prev + np.cumsum(DUm, axis=0)
        self._DU, self._X = DUm.copy(), X.copy()
        if self._J is not None and self._ysp_last is not None and np.array_equal(self._ysp_last, self.y_sp):
            info["cost_decrease"] = self._J - cost
        self._J, self._ysp_last = cost, self.y_sp.copy()
        return VelocityStep(u=U[0].copy(), du=DUm[0].copy(), DU=DUm, U=U, Y=Y, X=X, XI=XI, cost=cost,
                            iterations=it, delta=delta, terminal_velocity=tv,
                            violation=viol, flag=flag, qp_status=status, build_s=build, solve_s=solve,
                            info={**info, "step_s": time.thread_time() - t0, "backend": self.backend})


def controller_from_verified(verified, **options):
    """Method.controller for Theorem 4.1 certificates.

    Parameters
    ----------
    verified : lpvcert.verify.VerifiedCertificate
        Today's verdict of a theorem-4.1 certificate.
    **options
        Passed to :meth:`VelocityController.from_certificate` (horizon, iterations, tol,
        constraints, backend).

    Returns
    -------
    VelocityController
        The certified velocity-form controller.

    Raises
    ------
    VelocityControllerError
        When the certificate is refused or an option cannot be set on it.
    """
    return VelocityController.from_certificate(verified, **options)


# ---------------------------------------------------------------------- closed loop
def simulate_velocity(ctrl, x0, steps, u0=None, setpoints=None, observer=None, noise_std=0.0, seed=0,
                      substeps=None):
    """Closed loop of ``ctrl`` with the model's nonlinear plant (RK4 sub-steps, input held).

    ``setpoints``: [(k, y_sp), ...] set-point changes at steps k (default: the controller's);
    ``u0``: the input before k = 0 (default: the equilibrium input of x0, a plant at rest);
    ``observer``: a QLPVKalmanFilter-like object with ``estimate(y_meas, u_prev, du_prev)``
    returning (x_hat, xi_hat), fed the measured outputs h(x) + noise; without it the
    controller gets the exact state.  Returns a run dict (t, x, u, y, y_sp, x_sub: the plant's
    sub-step states, monitors, flags, step_time_s, step_cpu_s).

    Parameters
    ----------
    ctrl : VelocityController
        The controller (its set point may be changed by ``setpoints``).
    x0 : array_like, shape (nx,)
        The plant's initial state.
    steps : int
        Number of steps K.
    u0 : array_like, shape (m,), optional
        The input before k = 0 (default: the equilibrium input of x0).
    setpoints : list of (int, array_like), optional
        Set-point changes (k, y_sp).
    observer : object, optional
        State estimator with ``estimate(y_meas, u_prev, du_prev)`` -> (x_hat, xi_hat).
    noise_std : float, optional
        Standard deviation of the Gaussian measurement noise on y.
    seed : int, optional
        Seed of the noise generator.
    substeps : int, optional
        RK4 sub-steps of the plant per sample (default: the model's).

    Returns
    -------
    dict
        "t" (K,) list, "Ts", "x" (K+1, nx), "u" (K, m), "y" (K+1, l), "y_meas" (K, l),
        "y_sp" (K, l), "x_sub" the plant's sub-step states per step, "reference", "monitors"
        (per-step lists: cost, iterations, delta, terminal_velocity, violation,
        cost_decrease), "flags" (K,) (a failed step is flagged, never raised),
        "step_time_s", "step_cpu_s", "horizon", "iterations", "certified", "kernel".
    """
    mdl = ctrl.model
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, float).copy()
    u_prev = mdl.equilibrium_input(x) if u0 is None else np.asarray(u0, float).copy()
    changes = dict((int(k), np.asarray(y, float)) for k, y in (setpoints or []))
    X, U, Yp, Ysp, Xsub, flags = [x.copy()], [], [], [], [], []
    mon = {"cost": [], "iterations": [], "delta": [], "terminal_velocity": [], "violation": [],
           "cost_decrease": []}
    wall, cpu = [], []
    x_prev = x.copy()
    du_prev = np.zeros(mdl.m)
    for k in range(steps):
        if k in changes:
            ctrl.set_point(changes[k])
        y_meas = mdl.h(x)
        if noise_std:
            y_meas = y_meas + noise_std * rng.standard_normal(mdl.l)
        w0, c0 = time.perf_counter(), time.thread_time()
        if observer is not None:
            xh, xih = observer.estimate(y_meas, u_prev, du_prev)
            r = ctrl.step(xh, u_prev, xi=xih)
        else:
            r = ctrl.step(x, u_prev, x_prev=x_prev if mdl.time == "discrete" else None)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
        u = r.u
        traj = mdl.plant_trajectory(x, u, substeps)
        Xsub.append(traj)
        x_prev, x = x, traj[-1].copy()
        du_prev = u - u_prev
        u_prev = u
        X.append(x.copy()); U.append(u.copy()); Yp.append(y_meas); Ysp.append(ctrl.y_sp.copy())
        flags.append(r.flag)
        for key in ("cost", "iterations", "delta", "terminal_velocity", "violation"):
            mon[key].append(getattr(r, key))
        mon["cost_decrease"].append(r.info.get("cost_decrease"))
    X = np.array(X)
    return {"t": (np.arange(steps) * mdl.Ts).tolist(), "Ts": mdl.Ts, "x": X, "u": np.array(U),
            "y": mdl.h(X), "y_meas": np.array(Yp), "y_sp": np.array(Ysp), "x_sub": np.array(Xsub),
            "reference": {"r": [list(map(float, v)) for v in Ysp]},
            "monitors": mon, "flags": flags, "step_time_s": wall, "step_cpu_s": cpu,
            "horizon": ctrl.N, "iterations": ctrl.L, "certified": ctrl.certified, "kernel": ctrl.backend}


def run_file(run, ctrl, steps_meta=None):
    """The run file (lpvcert.run/1, docs/run-file.md) of a :func:`simulate_velocity` run.

    The certificate is referenced as in the other run files: ``certificate`` its sha256 (null
    uncertified), ``verdict`` today's verdict, and the section ``velocity`` its path, method,
    verdict and when it was checked; ``reference.r`` the set point per step; ``x_sub`` the
    plant's RK4 sub-steps (the report evaluates the constraints on them).  The summary counts
    fallbacks, cost-decrease violations (J_k > J_{k-1} at an unchanged set point, relative
    1e-9), terminal-velocity violations (|delta x_N| > 1e-6), rho outside P, inputs within
    bounds, constraint violations of the predictions, the tracking error at the end.

    Parameters
    ----------
    run : dict
        The result of :func:`simulate_velocity`.
    ctrl : VelocityController
        The controller that ran it.
    steps_meta : None
        Unused (kept for callers).

    Returns
    -------
    dict
        The run file's content (numpy arrays where the writer converts them).
    """
    mdl = ctrl.model
    x, u = np.asarray(run["x"]), np.asarray(run["u"])
    mon = run["monitors"]
    K = len(u)
    rho = mdl.schedule(x[:K], u) if K else np.zeros((0, mdl.n_rho))
    box = mdl.parameter_set
    outside = int(np.sum(np.any((rho < box[:, 0] - 1e-12) | (rho > box[:, 1] + 1e-12), axis=1))) if K else 0
    ub = mdl.input_bounds
    within = bool(np.all((u >= ub[:, 0] - 1e-9) & (u <= ub[:, 1] + 1e-9))) if K else True
    dec = [d for d in mon["cost_decrease"] if d is not None]
    J = [c for c in mon["cost"]]
    cdv = int(sum(1 for k, d in enumerate(mon["cost_decrease"])
                  if d is not None and d < -1e-9 * max(1.0, abs(J[k - 1]) if k else 1.0)))
    fallbacks = int(sum(1 for f in run["flags"] if f))
    tv = int(sum(1 for v in mon["terminal_violation"] if v > 1e-6)) if "terminal_violation" in mon else \
        int(sum(1 for v in mon["terminal_velocity"] if v > 1e-6))
    y = np.asarray(run["y"])
    err = (y[-1] - np.asarray(run["y_sp"])[-1]).tolist() if K else []
    summary = {"steps": K, "green": fallbacks == 0 and cdv == 0 and tv == 0 and outside == 0 and within,
               "fallbacks": fallbacks, "cost_decrease_violations": cdv, "terminal_violations": tv,
               "rho_outside_P": outside, "inputs_within_bounds": within,
               "prediction_constraint_violation_max": float(max(mon["violation"], default=0.0)),
               "final_tracking_error": err, "closed_loop_cost": closed_loop_cost(run, ctrl) if K else 0.0,
               "median_step_cpu_s": float(np.median(run["step_cpu_s"])) if K else None,
               "cost_decrease_count": len(dec)}
    c = ctrl.certificate
    section = {"certificate": None if c is None else c.certificate.path,
               "method": None if c is None else c.method, "verdict": None if c is None else c.status,
               "checked": None if c is None else c.checked, "constraints": [k.name for k in ctrl.constraints],
               "kernel_fallbacks": int(ctrl.kernel_fallbacks)}
    ysp = np.asarray(run["y_sp"])
    return {"schema": "lpvcert.run/1", "kind": "velocity", "model": {"name": mdl.name, "sha256": mdl.sha256},
            "certified": ctrl.certified, "certificate": None if c is None else c.sha256,
            "verdict": None if c is None else c.status, "status": ctrl.status["message"],
            "velocity": section, "kernel": ctrl.backend, "plant": "nonlinear", "terminal_constraint": True,
            "states": list(mdl.states), "inputs": list(mdl.inputs),
            "outputs": list(mdl.outputs), "horizon": ctrl.N, "iterations": ctrl.L, "Ts": mdl.Ts,
            "t": run["t"], "x": x, "u": u, "y": y, "y_sp": ysp, "reference": {"r": ysp},
            "x_sub": np.asarray(run["x_sub"]) if run.get("x_sub") is not None else None,
            "monitors": {k: list(v) for k, v in mon.items()}, "flags": run["flags"],
            "step_time_s": run["step_time_s"], "step_cpu_s": run["step_cpu_s"], "summary": summary}


def closed_loop_cost(run, ctrl):
    """sum_k ||y_k - y_sp||_Q1^2 + ||delta x_k||_Q2^2 + ||Du_k||_R^2 along a run (4.11),
    delta x_k = f(x_k, u_{k-1}) of the plant."""
    mdl = ctrl.model
    x, u, ysp = run["x"], run["u"], run["y_sp"]
    K = len(u)
    u_before = np.vstack([mdl.equilibrium_input(x[0])[None], u[:-1]])
    J = 0.0
    for k in range(K):
        e = mdl.h(x[k]) - ysp[k]
        dx = mdl.f(x[k], u_before[k]) if mdl.time == "continuous" else x[k + 1] - x[k]
        du = u[k] - u_before[k]
        J += e @ ctrl.Q1 @ e + dx @ ctrl.Q2 @ dx + du @ ctrl.R @ du
    return float(J)
