"""The per-step state of the controller in preallocated arrays, and the pure-numpy engine.

A controller step is a small state machine over one :class:`Workspace` (all arrays allocated
once, per controller).  An engine runs it from an entry point until it is done or needs
something only Python has (an external QP solve, the conic solve of an active terminal set);
the controller (lpvcert.runtime.controller) then does that and resumes it:

    START    warm start (Remark 3.3): U_c = [u_1..u_{N-1}, F(rho_{N+1}) x_{N+1}], X_c, u_N,c;
             the plant/model mismatch max |x - x_1 predicted at k-1|
    SCHED    P^l = varrho([x; X[:-1]], U), rho_N = varrho(x_N, u_N)
    BUILD    A(rho_i), B(rho_i), the condensed QP (3.5)-(3.7): H, g, c, free = Phi x0, the terminal
             rows G_N of Gamma; the cost of the candidate (iteration 0)
    (QP)     the box QP; if its x_N leaves the terminal set, the exact SOC QP (in Python)
    POST     clip, X^l, delta = max |X^l - X^{l-1}|, u_N = F(rho_N) x_N, J; next iteration or
    FINISH   monitors: the whole predicted scheduling in P (rho_in_P): for k = 0..N-1 both the
             rho_k the last QP's model was evaluated at and varrho(x_k, u_k) of the final
             prediction, for k = N rho_N, and rho_{N+1} = varrho(A(rho_N) x_N + B(rho_N) u_N,
             u_N) (IV_RHO_OUT: how many of k = 0..N+1 left P, IV_RHO_FIRST: the first, -1);
             x_N' W(rho_N) x_N <= 1, stage cost, cost decrease; the solution kept for k+1

Engines: :class:`NumpyEngine` here (lean vectorized numpy, the QP always external: DAQP), and the
compiled one of lpvcert.runtime._numba (everything above in one call per step, with its own
warm-started box-QP solver; the external QP only when that fails or state constraints exist).
Both read and write the same workspace, so the Python parts (external QP, SOC, safety
fallback) are shared.  ``run(entry)`` returns one of the codes below.
"""
from __future__ import annotations

from time import thread_time

import numpy as np

from . import prediction as pred

# entries
START, SCHED, BUILD, POST, FINISH, FINISH2 = 0, 1, 2, 3, 4, 5
# codes returned by run()
DONE, NEED_QP, NEED_SOC, FAIL, NEED_TERM, NEED_TERM_FINISH = 0, 1, 2, 3, 4, 5

# integer state iv[...]
IV_IT, IV_L, IV_HAVE_PREV, IV_HAVE_J, IV_USE_SET, IV_HAS_W, IV_HAS_F, IV_CONST_TERM, \
    IV_EXTERNAL_QP, IV_QP_MAXIT, IV_QP_ITERS, IV_USED, IV_ACTIVE, IV_IN_P, IV_HAS_JC, \
    IV_BAD_U, IV_QP_STATUS, IV_TIMED, IV_COST_OK = range(19)
# float state sc[...]
SC_C, SC_J, SC_JC, SC_DELTA, SC_TVAL, SC_STAGE, SC_MARGIN, SC_MISMATCH, SC_JP, SC_STAGEP, \
    SC_TOL, SC_COST_TOL, SC_BUILD, SC_SOLVE, SC_TBOX, SC_ACT_TOL = range(16)
SC_SIZE = 21

# QP status (iv[IV_QP_STATUS]) of the compiled box-QP solver
QP_OK, QP_NOT_PD, QP_ITER_LIMIT = 0, 1, 2
SC_CVIOL = 16                      # constraint violation of the predicted states
SC_TERM = 17                       # thread CPU time of the terminal-set solves of the step
SC_MU = 18                         # multiplier of the terminal constraint (last active solve)
SC_R2 = 19                         # (1 - soc_margin)^2: the squared radius the active set is solved to
IV_TERM_ITERS = 19                 # box-QP iterations of the terminal multiplier search
SC_MON = 20                        # time of the monitors (FINISH: rho_N, x_{N+1}, rho box, costs, kept solution)
IV_RHO_OUT = 20                    # how many of the predicted rho_k, k = 0..N+1, lie outside P (-1: none computed)
IV_RHO_FIRST = 21                  # the first such k (-1: none)
IV_SIZE = 22


def _float_fields(N, n, m, nr):
    """The float arrays of the workspace in memory order; the first six are the result of a
    step (copied once into its StepResult)."""
    Nm = N * m
    return (("sc", (SC_SIZE,)), ("u", (m,)), ("U", (N, m)), ("X", (N, n)), ("rho", (N + 1, nr)),
            ("rhoN", (nr,)),
            ("x", (n,)), ("xs", (n,)), ("xN1p", (n,)), ("xN1", (n,)), ("lam", (n,)), ("lamn", (n,)),
            ("t1", (n,)), ("t2", (n,)),
            ("us", (m,)), ("uNp", (m,)), ("uN", (m,)), ("uNc", (m,)), ("ulo", (m,)), ("uhi", (m,)),
            ("rhoN1", (nr,)), ("rN1p", (nr,)),
            ("P", (n, n)), ("W", (n, n)), ("Q", (n, n)), ("AN", (n, n)), ("Lw", (n, n)), ("M", (n, n)),
            ("MA", (n, n)), ("Ai", (n, n)), ("Wi", (m, n)),
            ("F", (m, n)), ("Fc", (m, n)), ("BN", (n, m)), ("R", (m, m)), ("pbox", (nr, 2)),
            ("g", (Nm,)), ("Unew", (Nm,)), ("lb", (Nm,)), ("ub", (Nm,)), ("z", (Nm,)),
            ("Up", (N, m)), ("Uc", (N, m)), ("Xp", (N, n)), ("Xc", (N, n)), ("free", (N, n)),
            ("A", (N, n, n)), ("B", (N, n, m)), ("Wb", (N, m, n)),
            ("GG", (2, n, Nm)), ("GN", (n, Nm)), ("H", (Nm, Nm)), ("Lf", (Nm, Nm)), ("Gam", (N * n, Nm)),
            ("Hm", (Nm, Nm)), ("Km", (Nm, Nm)), ("gm", (Nm,)), ("kc", (Nm,)), ("Ub", (Nm,)), ("vn", (Nm,)), ("dn", (2 * n,)),
            ("rhof", (N + 1, nr)))


FLOAT_FIELDS = tuple(name for name, _ in _float_fields(1, 1, 1, 1))
INT_FIELDS = ("iv", "act", "idx")
N_RESULT = 6                       # FLOAT_FIELDS[:N_RESULT] are the step's result
# F_<name>: index of a float field in the offset table (used by the compiled runner)
for _k, _name in enumerate(FLOAT_FIELDS):
    globals()[f"F_{_name}"] = _k
del _k, _name


class Workspace:
    """All arrays of a step, allocated once: the float arrays in one buffer ``fbuf``, the
    integer ones in ``ibuf``, ``offsets_array`` the offsets of the float fields in fbuf (for the
    compiled runner); the named attributes are views (same memory)."""

    def __init__(self, N, n, m, nr):
        Nm = N * m
        self.N, self.n, self.m, self.nr, self.Nm = N, n, m, nr, Nm
        fields = _float_fields(N, n, m, nr)
        offsets, o = [], 0
        for _, shape in fields:
            offsets.append(o)
            o += int(np.prod(shape))
        self.fbuf = np.zeros(o)
        self.offsets_array = np.array(offsets + [o], np.int64)
        for (name, shape), off in zip(fields, offsets):
            setattr(self, name, self.fbuf[off:off + int(np.prod(shape))].reshape(shape))
        self.n_result = offsets[N_RESULT]
        self.offsets = dict(zip(FLOAT_FIELDS, offsets))
        self.ibuf = np.zeros(IV_SIZE + 3 * Nm, np.int64)
        self.iv = self.ibuf[:IV_SIZE]
        self.act = self.ibuf[IV_SIZE:IV_SIZE + Nm]           # -1 lower, 0 free, +1 upper bound active
        self.idx = self.ibuf[IV_SIZE + Nm:].reshape(2, Nm)
        self.sc[:] = np.nan
        self.sc[SC_CVIOL] = 0.0
        self.tk = np.zeros(2, np.int64)                      # struct timespec for the compiled clock

    def snapshot(self, code=DONE):
        """The step's result as one new array (the layout the compiled runner returns)."""
        snap = np.empty(self.n_result + IV_SIZE + 1)
        snap[:self.n_result] = self.fbuf[:self.n_result]
        snap[self.n_result:-1] = self.iv
        snap[-1] = code
        return snap

    def active_set(self, U, tol):
        """act from U: the bounds U lies on (within tol)."""
        act = self.act
        act[:] = 0
        act[U <= self.lb + tol] = -1
        act[U >= self.ub - tol] = 1
        return act


def in_box(v, box, tol=1e-9):
    return bool((v >= box[:, 0] - tol).all() and (v <= box[:, 1] + tol).all())


class NumpyEngine:
    """The pure-numpy path, lean: every array of a step preallocated (here, in the workspace and
    in a :class:`lpvcert.runtime.prediction.Condenser`), A(rho_i), B(rho_i) for all i in one
    vectorized evaluation (``kernel.AB_into``), Phi x0 and Gamma by the lag doubling of the
    Condenser (one batched matmul per level, no Python loop over the horizon), H, g and c from
    one product K = S'S, the box QP by DAQP (its Model API, warm-started from the shifted
    active set; in the controller), the one-point evaluations of the monitors in Python floats
    (``kernel.AB1``, ``kernel.schedule1``).  A kernel whose lean evaluations did not reproduce
    the model layer (``kernel.lean_ok`` False) runs the reference path of
    :mod:`lpvcert.runtime.prediction` (``condense`` + ``qp_matrices``) instead."""

    name = "numpy"

    def __init__(self, kernel, ws, terminal_at):
        self.kernel = kernel
        self.ws = ws
        self.terminal_at = terminal_at          # rho -> writes P, F, W, Lw into ws (non-constant)
        N, n, m = ws.N, ws.n, ws.m
        self._Xall = np.zeros((N + 1, n))
        self._Uall = np.zeros((N + 1, m))
        self.lean = bool(getattr(kernel, "lean_ok", False))
        self.need_gamma = True                  # ws.Gam for state-constraint rows (the controller says)
        self.cond = pred.Condenser(N, n, m) if self.lean else None
        self._Xn = np.zeros((N, n))
        self._dX = np.zeros((N, n))
        self._Hu = np.zeros(N * m)
        self._Rus2 = np.zeros(N * m)
        self._code = np.zeros(1)
        self._weights_set = False
        self._D = np.zeros((N, n))
        self._Y = np.zeros((N, n))
        self._E = np.zeros((N, m))
        self._ER = np.zeros((N, m))
        self._x0cost = 0.0

    def fast(self, x):
        """A step from START at x: the snapshot array (its last entry the code); a step that
        needs the controller (the external QP) returns only the code (the controller takes the
        snapshot when the step is done)."""
        self.ws.x[:] = x
        code = self.run(START)
        if code == DONE:
            return self.ws.snapshot(code)
        self._code[0] = code
        return self._code

    def run(self, entry):
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        if entry == START:
            self.start()
            entry = SCHED
        while True:
            if entry == SCHED:
                self.schedule()
                if not iv[IV_CONST_TERM]:
                    self.terminal_at(ws.rho[-1])
                entry = BUILD
            if entry == BUILD:
                self.build()
                return NEED_QP
            if entry == POST:
                if not self.post():
                    return FAIL
                if sc[SC_DELTA] <= sc[SC_TOL] or iv[IV_IT] >= iv[IV_L]:
                    entry = FINISH
                else:
                    entry = SCHED
                    continue
            if entry in (FINISH, FINISH2):
                self.finish()
                return DONE

    # ---- phases
    def start(self):
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        N = ws.N
        iv[IV_IT] = 0
        iv[IV_USED] = 0
        iv[IV_ACTIVE] = 0
        iv[IV_HAS_JC] = 0
        iv[IV_BAD_U] = 0
        iv[IV_QP_ITERS] = 0
        sc[SC_DELTA] = np.inf
        sc[SC_BUILD] = 0.0
        sc[SC_SOLVE] = 0.0
        sc[SC_TERM] = 0.0
        sc[SC_MU] = 0.0
        sc[SC_MON] = 0.0
        iv[IV_TERM_ITERS] = 0
        if iv[IV_HAVE_PREV]:
            sc[SC_MISMATCH] = float(np.max(np.abs(ws.x - ws.Xp[0])))
            ws.U[:N - 1] = ws.Up[1:]
            ws.U[N - 1] = ws.uNp
            ws.X[:N - 1] = ws.Xp[1:]
            ws.X[N - 1] = ws.xN1p
            if iv[IV_HAS_F]:
                u = ws.us + ws.Fc @ (ws.xN1p - ws.xs)
                np.minimum(np.maximum(u, ws.ulo, out=u), ws.uhi, out=ws.uN)
            else:
                np.minimum(np.maximum(ws.us, ws.ulo), ws.uhi, out=ws.uN)
        else:
            sc[SC_MISMATCH] = np.nan
            u0 = np.minimum(np.maximum(ws.us, ws.ulo), ws.uhi)
            ws.U[:] = u0
            ws.X[:] = ws.x
            ws.uN[:] = u0
        ws.Uc[:] = ws.U
        ws.Xc[:] = ws.X
        ws.uNc[:] = ws.uN
        ws.active_set(ws.U.ravel(), sc[SC_ACT_TOL])

    def schedule(self):
        ws = self.ws
        t0 = thread_time()
        self._Xall[0] = ws.x
        self._Xall[1:] = ws.X
        self._Uall[:-1] = ws.U
        self._Uall[-1] = ws.uN
        if self.lean:
            self.kernel.schedule_into(self._Xall, self._Uall, ws.rho)
        else:
            ws.rho[:] = self.kernel.schedule(self._Xall, self._Uall)
        ws.sc[SC_BUILD] += thread_time() - t0

    def build(self):
        if not self.lean:
            return self._build_reference()
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        N, m = ws.N, ws.m
        t0 = thread_time()
        cd = self.cond
        self.kernel.AB_into(ws.rho[:N], ws.A, ws.B)
        if not (self._weights_set and iv[IV_CONST_TERM]):
            cd.weights(ws.Q, ws.P)
            self._weights_set = True
        K = cd.build(ws.A, ws.B, ws.x, ws.xs, ws.Q, ws.P, ws.free)
        H, g = ws.H, ws.g
        np.multiply(K[1:, 1:], 2.0, out=H)
        H += self._Rhat2()
        np.multiply(K[1:, 0], 2.0, out=g)
        x0d = ws.x - ws.xs
        c = float(x0d @ ws.Q @ x0d) + float(K[0, 0])
        if ws.us.any():
            Ru = ws.R @ ws.us
            self._Rus2.reshape(N, m)[:] = 2.0 * Ru
            g -= self._Rus2
            c += float(N * (ws.us @ Ru))
        sc[SC_C] = c
        ws.GN[:] = cd.Zterm[:, 1:]
        if self.need_gamma:
            cd.gamma(ws.Gam)
        self._x0cost = float(x0d @ ws.Q @ x0d)
        if iv[IV_IT] == 0 and iv[IV_HAVE_PREV]:                # the candidate's cost, along its prediction
            sc[SC_JC] = self._cost(cd.predict(ws.Uc.ravel(), ws.xs, self._Xn), ws.Uc)
            iv[IV_HAS_JC] = 1
        sc[SC_BUILD] += thread_time() - t0

    def _cost(self, X, U):
        """J = l(x0, u0) + ... + (x_N - xs)' P (x_N - xs) along X (N, n), U (N, m) (3.6): summed
        along the prediction, not from 1/2 U'HU + g'U + c (which cancels: c and the quadratic
        terms of an unstable free response are orders of magnitude above J)."""
        ws = self.ws
        cd = self.cond
        D = np.subtract(X, ws.xs, out=self._D)
        Y = np.matmul(D, cd.FQ.T, out=self._Y)
        yN = cd.FP @ D[-1]
        E = np.subtract(U, ws.us, out=self._E)
        ER = np.matmul(E, ws.R, out=self._ER)
        Ys = Y[:-1]
        return self._x0cost + float(np.vdot(Ys, Ys)) + float(yN @ yN) + float(np.vdot(ER, E))

    def _build_reference(self):
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        N, n = ws.N, ws.n
        t0 = thread_time()
        A, B = self.kernel.AB(ws.rho[:N])
        ws.A[:] = A
        ws.B[:] = B
        Phi, Gamma = pred.condense(A, B)
        H, g, c, free = pred.qp_matrices(Phi, Gamma, ws.x, ws.Q, ws.R, ws.P, ws.xs, ws.us, self._Rhat2())
        ws.H[:] = H
        ws.g[:] = g
        ws.free[:] = free
        ws.Gam[:] = Gamma
        ws.GN[:] = Gamma[-n:]
        sc[SC_C] = c
        if iv[IV_IT] == 0 and iv[IV_HAVE_PREV]:
            Uc = ws.Uc.ravel()
            sc[SC_JC] = 0.5 * Uc @ (H @ Uc) + g @ Uc + c
            iv[IV_HAS_JC] = 1
        sc[SC_BUILD] += thread_time() - t0

    def _Rhat2(self):
        R2 = getattr(self, "_R2", None)
        if R2 is None or not np.array_equal(self._R2src, self.ws.R):
            self._R2src = self.ws.R.copy()
            R2 = self._R2 = pred.block_diag_R(self.ws.R, self.ws.N)
        return R2

    def post(self):
        """Accept ws.Unew as the iterate; False if it is not finite."""
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        N, n = ws.N, ws.n
        Un = ws.Unew
        s = float(Un.sum())
        if s - s != 0.0:                                   # nan or inf somewhere
            return False
        np.clip(Un, ws.lb, ws.ub, out=Un)                 # removes solver-tolerance excursions only
        if self.lean:
            Xn = self.cond.predict(Un, ws.xs, self._Xn)
        else:
            Xn = (ws.free.ravel() + ws.Gam @ Un).reshape(N, n)
        dX = np.subtract(Xn, ws.X, out=self._dX)
        np.abs(dX, out=dX)
        sc[SC_DELTA] = float(dX.max())
        ws.X[:] = Xn
        ws.U.ravel()[:] = Un
        if iv[IV_HAS_F]:
            u = ws.us + ws.F @ (ws.X[-1] - ws.xs)
            np.minimum(np.maximum(u, ws.ulo, out=u), ws.uhi, out=ws.uN)
        else:
            np.minimum(np.maximum(ws.us, ws.ulo), ws.uhi, out=ws.uN)
        if self.lean:
            sc[SC_J] = self._cost(ws.X, ws.U)
        else:
            np.matmul(ws.H, Un, out=self._Hu)
            sc[SC_J] = 0.5 * float(Un @ self._Hu) + float(ws.g @ Un) + sc[SC_C]
        ws.active_set(Un, sc[SC_ACT_TOL])
        iv[IV_IT] += 1
        iv[IV_USED] = iv[IV_IT]
        return True

    def finish(self):
        ws = self.ws
        const = ws.iv[IV_CONST_TERM]
        t0 = thread_time()
        if self.lean:
            finish_lean(ws, self.kernel, None if const else self.terminal_at)
        else:
            finish(ws, self.kernel, None if const else self.terminal_at)
        if not const:
            self.terminal_at(ws.rhoN1, F_only=True)      # F(rho_{N+1}) for the next candidate
        ws.sc[SC_MON] += thread_time() - t0


def rho_box(ws):
    """IV_IN_P, IV_RHO_OUT, IV_RHO_FIRST from the predicted scheduling: k = 0..N-1 outside P when
    ws.rho[k] (the last QP's) or ws.rhof[k] (the final prediction's) is, k = N when ws.rho[N] or
    rho_N is, k = N + 1 when rho_{N+1} is (nan counts as outside).  ws.rhof[:N] is filled."""
    iv, N = ws.iv, ws.N
    pb = ws.pbox
    lo, hi = pb[:, 0] - 1e-9, pb[:, 1] + 1e-9
    ws.rhof[N] = ws.rhoN
    bad = np.empty(N + 2, bool)
    bad[:N + 1] = ~(((ws.rho >= lo) & (ws.rho <= hi)).all(axis=1) & ((ws.rhof >= lo) & (ws.rhof <= hi)).all(axis=1))
    bad[N + 1] = not bool(((ws.rhoN1 >= lo) & (ws.rhoN1 <= hi)).all())
    cnt = int(bad.sum())
    iv[IV_RHO_OUT] = cnt
    iv[IV_RHO_FIRST] = int(np.argmax(bad)) if cnt else -1
    iv[IV_IN_P] = int(cnt == 0)


def _final_points(ws):
    """(x_0..x_{N-1}, u_0..u_{N-1}) of the final prediction, as two (N, .) arrays."""
    Xall = np.empty((ws.N, ws.n))
    Xall[0] = ws.x
    Xall[1:] = ws.X[:-1]
    return Xall, np.ascontiguousarray(ws.U)


def finish_lean(ws, kernel, terminal_at=None):
    """:func:`finish` with the one-point evaluations in Python floats (the same numbers)."""
    iv, sc = ws.iv, ws.sc
    u = ws.u
    np.minimum(np.maximum(ws.U[0], ws.ulo), ws.uhi, out=u)
    s = float(u.sum())
    if s - s != 0.0:                                    # cannot happen; never return NaN anyway
        u[:] = np.minimum(np.maximum(ws.us, ws.ulo), ws.uhi)
        iv[IV_BAD_U] = 1
    xN = ws.X[-1]
    kernel.schedule1(xN, ws.uN, ws.rhoN)
    if terminal_at is not None:
        terminal_at(ws.rhoN)
    if iv[IV_HAS_W]:
        d = xN - ws.xs
        sc[SC_TVAL] = float(d @ ws.W @ d)
    else:
        sc[SC_TVAL] = np.nan
    A, B = kernel.AB1(ws.rhoN)
    ws.AN[:] = A
    ws.BN[:] = B
    np.add(A @ xN, B @ ws.uN, out=ws.xN1)
    kernel.schedule1(ws.xN1, ws.uN, ws.rhoN1)
    Xall, Uall = _final_points(ws)
    if ws.N > 1:
        kernel.schedule_into(Xall, Uall, ws.rhof[:ws.N])
    else:
        kernel.schedule1(Xall[0], Uall[0], ws.rhof[0])
    rho_box(ws)
    _close_step(ws, u)


def finish(ws, kernel, terminal_at=None):
    """The monitors of a finished step (any engine, and the safety fallback): rho_N, x_{N+1},
    rho_{N+1}, terminal value, stage cost, cost decrease; the solution kept for the next step."""
    iv, sc = ws.iv, ws.sc
    u = ws.u
    u[:] = np.minimum(np.maximum(ws.U[0], ws.ulo), ws.uhi)
    if not np.isfinite(u).all():                        # cannot happen; never return NaN anyway
        u[:] = np.minimum(np.maximum(ws.us, ws.ulo), ws.uhi)
        iv[IV_BAD_U] = 1
    xN = ws.X[-1]
    ws.rhoN[:] = kernel.schedule(xN[None, :], ws.uN[None, :])[0]
    if terminal_at is not None:
        terminal_at(ws.rhoN)
    if iv[IV_HAS_W]:
        d = xN - ws.xs
        sc[SC_TVAL] = float(d @ ws.W @ d)
    else:
        sc[SC_TVAL] = np.nan
    A, B = kernel.AB(ws.rhoN[None, :])
    ws.AN[:] = A[0]
    ws.BN[:] = B[0]
    ws.xN1[:] = A[0] @ xN + B[0] @ ws.uN
    ws.rhoN1[:] = kernel.schedule(ws.xN1[None, :], ws.uN[None, :])[0]
    Xall, Uall = _final_points(ws)
    ws.rhof[:ws.N] = kernel.schedule(Xall, Uall)
    rho_box(ws)
    _close_step(ws, u)


def _close_step(ws, u):
    """Stage cost l(x_k, u_k), the cost-decrease monitor J(k) <= J(k-1) - l(k-1) (proof of
    Theorem 3.1; none at the first step), and the solution kept for the next warm start."""
    iv, sc = ws.iv, ws.sc
    dx = ws.x - ws.xs
    du = u - ws.us
    stage = float(dx @ ws.Q @ dx) + float(du @ ws.R @ du)
    sc[SC_STAGE] = stage
    J = sc[SC_J]
    if iv[IV_HAVE_J]:
        margin = sc[SC_JP] - sc[SC_STAGEP] - J
        sc[SC_MARGIN] = margin
        iv[IV_COST_OK] = int(margin >= -sc[SC_COST_TOL] * max(1.0, sc[SC_JP]))
    else:
        sc[SC_MARGIN] = np.nan
        iv[IV_COST_OK] = -1
    ws.Up[:] = ws.U
    ws.Xp[:] = ws.X
    ws.uNp[:] = ws.uN
    ws.xN1p[:] = ws.xN1
    ws.rN1p[:] = ws.rhoN1
    sc[SC_JP] = J
    sc[SC_STAGEP] = stage
    iv[IV_HAVE_PREV] = 1
    iv[IV_HAVE_J] = 1


def rollout(A, B, x, U):
    X = np.empty((len(U), len(x)))
    for i in range(len(U)):
        x = A[i] @ x + B[i] @ U[i]
        X[i] = x
    return X
