"""The per-step state of the controller in preallocated arrays, and the pure-numpy engine.

A controller step is a small state machine over one :class:`Workspace` (all arrays allocated
once, per controller).  An engine runs it from an entry point until it is done or needs
something only Python has (an external QP solve, the conic solve of an active terminal set);
the controller (lpvcert.runtime.controller) then does that and resumes it:

    START    warm start (Remark 3.3): U_c = [u_1..u_{N-1}, F(rho_{N+1}) x_{N+1}], X_c, u_N,c;
             the plant/model mismatch max |x - x_1 predicted at k-1|
    SCHED    P^l = varrho([x; X[:-1]], U), rho_N = varrho(x_N, u_N)
    BUILD    A(rho_i), B(rho_i), the condensed QP (3.5)-(3.7): H, g, c, free = Phi x0, the terminal
             rows G_N of Gamma; the cost of the candidate (iteration 0) (numpy engine, warm
             regulation steps with no bound active: the box QP by the band first, without H;
             the condensed QP only when the controller needs it)
    (QP)     the box QP; if its x_N leaves the terminal set, the exact SOC QP (in Python)
    POST     clip, X^l, delta = max |X^l - X^{l-1}|, u_N = F(rho_N) x_N, J; next iteration or
    FINISH   monitors: the whole predicted scheduling in P (rho_in_P): for k = 0..N-1 both the
             rho_k the last QP's model was evaluated at and varrho(x_k, u_k) of the final
             prediction, for k = N rho_N, and rho_{N+1} = varrho(A(rho_N) x_N + B(rho_N) u_N,
             u_N) (IV_RHO_OUT: how many of k = 0..N+1 left P, IV_RHO_FIRST: the first, -1);
             x_N' W(rho_N) x_N <= 1, stage cost, cost decrease; the solution kept for k+1

Engines: :class:`NumpyEngine` here (lean vectorized numpy; the box QP itself when its optimum
is interior, one banded solve or one Cholesky solve, else external: DAQP), and the compiled one of
lpvcert.runtime._numba (everything above in one call per step, with its own
warm-started box-QP solver; the external QP only when that fails or state constraints exist).
Both read and write the same workspace, so the Python parts (external QP, SOC, safety
fallback) are shared.  ``run(entry)`` returns one of the codes below.
"""
from __future__ import annotations

from time import perf_counter, thread_time  # noqa: F401  (thread_time: subclasses' clock)

import numpy as np

from . import prediction as pred
from . import qp


def _c_count_nonzero():
    """numpy's C count_nonzero (np.count_nonzero adds a Python-level dispatch of about 1 us)."""
    try:
        from numpy._core.multiarray import count_nonzero as f
        if f(np.array([0.0, 1.0, 2.0])) == 2:
            return f
    except Exception:                                   # pragma: no cover - another numpy
        pass
    return np.count_nonzero


_cnz = _c_count_nonzero()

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
    """All arrays of a step, allocated once, in one float and one integer buffer.

    The float arrays live in one buffer ``fbuf``, the integer ones in ``ibuf``;
    ``offsets_array`` holds the offsets of the float fields in fbuf (for the compiled runner)
    and the named attributes (``U`` (N, m), ``X`` (N, n), ``rho`` (N+1, n_rho), ``H``
    (N m, N m), ``act`` (N m,), the integer state ``iv`` and float state ``sc`` indexed by the
    ``IV_*`` / ``SC_*`` constants, ...) are views of them (same memory).  ``sc`` starts as NaN.

    Parameters
    ----------
    N : int
        Horizon.
    n, m, nr : int
        State, input and scheduling-parameter dimensions.
    """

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
        """The step's result as one new array (the layout the compiled runner returns).

        Parameters
        ----------
        code : int, optional
            The engine's return code (DONE, NEED_QP, ..., FAIL) stored last.

        Returns
        -------
        ndarray, shape (n_result + IV_SIZE + 1,)
            The result float fields (sc, u, U, X, rho, rhoN), then ``iv`` and ``code`` as
            floats.
        """
        snap = np.empty(self.n_result + IV_SIZE + 1)
        snap[:self.n_result] = self.fbuf[:self.n_result]
        snap[self.n_result:-1] = self.iv
        snap[-1] = code
        return snap

    def active_set(self, U, tol):
        """act from U: the bounds U lies on (within tol).

        Parameters
        ----------
        U : ndarray, shape (N m,)
            A solution of the condensed QP.
        tol : float
            Distance to a bound within which it counts as active.

        Returns
        -------
        ndarray of int64, shape (N m,)
            ``self.act`` overwritten: -1 at the lower bound, +1 at the upper one, 0 free (the
            active set the next QP is warm-started from).
        """
        act = self.act
        act[:] = 0
        act[U <= self.lb + tol] = -1
        act[U >= self.ub - tol] = 1
        return act


def in_box(v, box, tol=1e-9):
    return bool((v >= box[:, 0] - tol).all() and (v <= box[:, 1] + tol).all())


class NumpyEngine:
    """The pure-numpy engine, lean: a fixed number of numpy calls per step.

    Every array of a step is preallocated (in the workspace, here and
    in a :class:`lpvcert.runtime.prediction.Condenser`), a fixed number of numpy calls per
    step, none per prediction step: A(rho_i), B(rho_i) for all i in one vectorized evaluation
    (``kernel.AB_views``: the entries as one GEMM of a few monomials, the Taylor series by
    Horner's rule in E^2), the condensed QP by the lag doubling of the Condenser (one batched
    matmul per level), H, g and c from one product K = S'S, the prediction and its cost from
    one product [Z; S] [1; U], the scheduling as one ``np.take`` when varrho selects states
    and inputs (``kernel.schedule_xu``).  The box QP is solved here when the controller has
    no state constraints and the warm-start active set is empty: U = -H^-1 g, accepted when it
    lies in the box (then it is the optimum) and, with the terminal set, x_N in it; on warm
    regulation steps with diagonal positive Q, R (and P positive definite) without condensing
    (:class:`lpvcert.runtime.prediction.BandedLQ`: one banded Cholesky solve in the
    multipliers of the dynamics, the predictions of U, the candidate and U = 0 by one banded
    triangular solve; H, g, ws.free, ws.GN are then formed only when the controller needs
    them), else by one LAPACK Cholesky solve of the condensed H; otherwise ``run`` returns
    NEED_QP and the controller solves it (DAQP, the exact terminal QP).  A step that
    needs nothing from the controller returns DONE.  The phases are timed by
    ``time.perf_counter`` (a thread-CPU read is a system call; the controller scales the
    phases down when they sum to more than the step's thread CPU time).  A kernel whose lean
    evaluations did not reproduce the model layer (``kernel.lean_ok`` False) runs the
    reference path of :mod:`lpvcert.runtime.prediction` (``condense`` + ``qp_matrices``)
    instead.

    Parameters
    ----------
    kernel : lpvcert.runtime.kernel.ModelKernel
        The model's evaluations.
    ws : Workspace
        The step's arrays (shared with the controller).
    terminal_at : callable
        rho -> writes P, F, W, Lw into ws (parameter-dependent terminal ingredients).
    """

    name = "numpy"

    def __init__(self, kernel, ws, terminal_at):
        self.kernel = kernel
        self.ws = ws
        self.terminal_at = terminal_at
        N, n, m, nr = ws.N, ws.n, ws.m, ws.nr
        self._XU = np.zeros((N + 1, n + m))               # [x_k | u_k], k = 0..N
        self._Xall = self._XU[:, :n]
        self._Uall = self._XU[:, n:]
        self.lean = bool(getattr(kernel, "lean_ok", False))
        self.need_gamma = True                  # ws.Gam for state-constraint rows (the controller says)
        self.cond = pred.Condenser(N, n, m) if self.lean else None
        # the box QP's unconstrained optimum without condensing (regulation, diagonal Q, R)
        self.band = pred.BandedLQ(N, n, m, self.cond.blkAB) if self.lean else None
        self._band_try = False                  # this iteration's QP to be tried by the band
        self._banded = False                    # ... and solved by it (POST reads it)
        self._Jb = np.nan                       # its cost
        self._Un = None                         # the last POST's iterate (the next warm start's active set)
        # the box QP here: the lean path of this class's own build and post (not a subclass's)
        self._own_post = type(self).post is NumpyEngine.post
        self._own_qp = self.lean and type(self).build is NumpyEngine.build and self._own_post
        self._dX = np.zeros((N, n))
        self._bN = np.zeros(N * m, bool)
        self._bm = np.zeros(m, bool)
        self._Hu = np.zeros(N * m)
        self._code = np.zeros(1)
        self._wkey = None                       # the P the Condenser's weights were set with
        self._tkey = None                       # (xs, us) its target was set from
        self._x0cost = 0.0
        self._lbt = self._ubt = None            # lb + tol, ub - tol of the active-set test
        self._lbq = self._ubq = None            # lb - tol, ub + tol of the box QP's acceptance
        self._iv0 = np.array([IV_IT, IV_USED, IV_ACTIVE, IV_HAS_JC, IV_BAD_U, IV_QP_ITERS, IV_TERM_ITERS])
        self._sc0 = np.array([SC_BUILD, SC_SOLVE, SC_TERM, SC_MU, SC_MON])
        self._b1 = np.zeros(N * m, bool)
        self._b2 = np.zeros(N * m, bool)
        self._Rall = np.zeros((2 * N + 3, nr))             # [rho; rhof; rho_{N+1}] of rho_box
        self._Rb1 = np.zeros((2 * N + 3, nr), bool)
        self._Rb2 = np.zeros((2 * N + 3, nr), bool)
        self._pb = None                                    # (lo, hi) of P with the 1e-9 slack
        self._sidx = getattr(kernel, "state_idx", None) if self.lean else None
        # the warm start's copies as one fancy assignment of fbuf: U = [Up[1:]; uNp],
        # X = [Xp[1:]; xN1p] and the candidate Uc, Xc the same; the kept solution Up = U,
        # Xp = X, uNp = uN, xN1p = xN1, rN1p = rhoN1 another
        o = ws.offsets
        Nm, Nn = N * m, N * n

        def rng(name, a, b):
            return np.arange(o[name] + a, o[name] + b)

        shift = np.concatenate([rng("Up", m, Nm), rng("uNp", 0, m), rng("Xp", n, Nn), rng("xN1p", 0, n)])
        self._shift_src = np.concatenate([shift, shift])
        self._shift_dst = np.concatenate([rng("U", 0, Nm), rng("X", 0, Nn), rng("Uc", 0, Nm), rng("Xc", 0, Nn)])
        self._keep_src = np.concatenate([rng("U", 0, Nm), rng("X", 0, Nn), rng("uN", 0, m), rng("xN1", 0, n),
                                         rng("rhoN1", 0, nr)])
        self._keep_dst = np.concatenate([rng("Up", 0, Nm), rng("Xp", 0, Nn), rng("uNp", 0, m), rng("xN1p", 0, n),
                                         rng("rN1p", 0, nr)])
        self._symbox = None                                # lb == -ub (the box QP's test on |U|)
        self._track_now = True                             # (xs, us) nonzero this step (set by start)
        self._tol_used = None
        self._ones = self._bq = None
        self._R2 = self._R2src = None
        self._lean_step = None                             # _make_lean_step (after the first step)
        plain = all(getattr(type(self), nm) is getattr(NumpyEngine, nm) for nm in
                    ("fast", "run", "start", "schedule", "build", "post", "finish", "_finish_lean", "_box_qp",
                     "_active_set", "_condenser_data"))
        self._plain = plain and self.lean
        self._ndict = len(self.__dict__) + 1               # the instance's attributes (+ _ndict itself)

    def fast(self, x):
        """A step from START at x.

        Parameters
        ----------
        x : ndarray
            The measured state (n,).

        Returns
        -------
        ndarray
            The snapshot array (its last entry the code DONE); a step that needs the
            controller (the external QP) returns only the code (the controller takes the
            snapshot when the step is done).
        """
        if self._lean_step is not None and self._lean_ok():
            code = self._lean_step(x)                    # the common step, straight-line (same numbers)
        elif _cnz(np.isfinite(x)) != self.ws.n:
            code = FAIL                                   # the controller applies its emergency input
        else:
            self.ws.x[:] = x
            code = self.run(START)
        if code == DONE:
            if self._lean_step is None and self._plain and self._lean_ok():
                self._lean_step = self._make_lean_step()
            return self.ws.snapshot(code)
        self._code[0] = code
        return self._code

    def _lean_ok(self):
        """Whether this step may take the straight-line path (:meth:`_make_lean_step`): the lean
        build with the box QP here, a varrho that selects states, constant terminal
        ingredients, a previous solution, nothing replaced on the instance since."""
        ws = self.ws
        iv = ws.iv
        return bool(self._own_qp and self.lean and not self.need_gamma and self._sidx is not None
                    and iv[IV_HAVE_PREV] and iv[IV_CONST_TERM] and self._pb is not None
                    and self._lbq is not None and self._lbt is not None and self._tol_used == ws.sc[SC_ACT_TOL]
                    and len(self.__dict__) == self._ndict)

    def _make_lean_step(self):
        """The step of :meth:`run` from START for the configuration of :meth:`_lean_ok` and
        regulation ((xs, us) = 0), as one function of local names: START, SCHED, BUILD, the box
        QP, POST (every iteration) and FINISH with the same numpy calls and the same numbers
        as the phase methods, without their attribute look-ups and calls; a step that needs
        the controller returns NEED_QP in the same state as ``run`` (ws.free and ws.GN, which
        only the controller's QP reads, are copied then; a QP solved here by the band is
        ``band.U``, by the condensed H written straight into the Condenser's [1; 0; U], ws.Unew
        is left as it is); tracking takes ``run``.
        A state that is not finite returns FAIL (the mismatch max |x - x_1| is then not
        finite; checked before any work)."""
        ws, cd, kern = self.ws, self.cond, self.kernel
        N, n, Nm = ws.N, ws.n, ws.Nm
        iv, sc, fb = ws.iv, ws.sc, ws.fbuf
        xw, xsv, usv, Xp0, t1, tm = ws.x, ws.xs, ws.us, ws.Xp[0], ws.t1, np.empty(ws.m)
        X, Uflat, Ucflat = ws.X, ws.U.reshape(-1), ws.Uc.reshape(-1)
        uN, uNc, xN1p, ulo, uhi, Fc, F, u = ws.uN, ws.uNc, ws.xN1p, ws.ulo, ws.uhi, ws.Fc, ws.F, ws.u
        Q, Rw, W, lb, ub, act = ws.Q, ws.R, ws.W, ws.lb, ws.ub, ws.act
        rho, rho0, rho1, rhoN, rhof, rhoN1 = ws.rho, ws.rho[0], ws.rho[1:], ws.rhoN, ws.rhof, ws.rhoN1
        rhoK = ws.rho[:N]
        H, g, free, GN = ws.H, ws.g, ws.free, ws.GN
        cH, cg, cfree, cGN, blkAB, K, Kf = cd.H, cd.g, cd.free, cd.GN, cd.blkAB, cd.K, cd.K.reshape(-1)
        shift_dst, shift_src, keep_dst, keep_src = self._shift_dst, self._shift_src, self._keep_dst, self._keep_src
        iv0, sc0, sidx = self._iv0, self._sc0, self._sidx
        b1, b2, bq, bN, dXb = self._b1, self._b2, self._bq, self._bN, self._dX
        ubt, lbt, ubq, lbq, ones, symbox = self._ubt, self._lbt, self._ubq, self._lbq, self._ones, self._symbox
        R = self._Rall
        Rf, RfN, Rx, RX, Rrho = R[N + 1:2 * N + 2], R[2 * N + 1], R[N + 1], R[N + 2:2 * N + 2], R[:N + 1]
        Rb1, Rb2, Rsize = self._Rb1, self._Rb2, R.size
        plo, phi = self._pb
        cdX, has_F, has_W, use_set = cd.X, bool(iv[IV_HAS_F]), bool(iv[IV_HAS_W]), bool(iv[IV_USE_SET])
        ZS, Uaug, Uv, vZS, rZS, dot = cd.ZS, cd.Uaug, cd.Uv, cd.v, cd.r, np.dot
        AB_block, cbuild, ccost, step1 = kern.AB_block, cd.build, cd.cost, kern.step1
        cdata, spd_solve, nan, inf = self._condenser_data, qp.spd_solve, np.nan, np.inf
        cnz, subtract, absolute, maximum, minimum = _cnz, np.subtract, np.abs, np.maximum, np.minimum
        ge, le, copyto, negative, isfinite = np.greater_equal, np.less_equal, np.copyto, np.negative, np.isfinite
        i64 = np.int64
        bl = self.band
        band_ok = bool(bl.ok)
        bsolve, brollout, bX, bxN = bl.solve, bl.rollout, bl.X, bl.X[-1]

        def dense(x0cost):
            # the condensed QP (3.7) (as _build_dense): H, g, c, the candidate's cost
            if cd._track:                                 # a target left from a tracking step: reset
                cdata()
            cbuild(None, None, xw)
            copyto(H, cH)
            copyto(g, cg)
            sc[SC_C] = x0cost + 0.5 * K.item(0)
            if iv[IV_IT] == 0:
                sc[SC_JC] = x0cost + ccost(Ucflat)
                iv[IV_HAS_JC] = 1

        def step(x):
            if cnz(xsv) or cnz(usv):                      # tracking: the phase methods
                if cnz(isfinite(x)) != n:
                    return FAIL
                xw[:] = x
                return self.run(START)
            d = subtract(x, Xp0, out=t1)
            absolute(d, out=d)
            mm = d.item(d.argmax())                       # max |x - x_1 predicted at k-1| (nan: nan)
            if mm - mm != 0.0 and cnz(isfinite(x)) != n:
                return FAIL
            # START: the warm start (3.9), the active set it starts from, l(x_0, .)
            xw[:] = x
            iv[iv0] = 0
            sc[SC_DELTA] = inf
            sc[sc0] = 0.0
            self._track_now = False
            sc[SC_MISMATCH] = mm
            fb[shift_dst] = fb[shift_src]
            minimum(maximum(Fc.dot(xN1p) if has_F else usv, ulo, out=tm), uhi, out=uN)
            uNc[:] = uN
            subtract(ge(Uflat, ubt, out=b1), le(Uflat, lbt, out=b2), out=act, dtype=i64)
            x0cost = self._x0cost = float(xw.dot(Q.dot(xw)))
            while True:
                # SCHED, BUILD (3.5)-(3.7)
                t0 = perf_counter()
                xw.take(sidx, out=rho0, mode="clip")
                X.take(sidx, axis=1, out=rho1, mode="clip")
                AB_block(rhoK, blkAB)
                if band_ok and not cnz(act):
                    # the box QP by the band (BandedLQ: no H), accepted in the box, then clipped
                    t1_ = perf_counter()
                    sc[SC_BUILD] += t1_ - t0
                    Un = bsolve(xw)
                    ok = False
                    if Un is not None:
                        if symbox:
                            ok = cnz(le(absolute(Un), ubq, out=bq)) == Nm
                        else:
                            ok = cnz(ge(Un, lbq, out=bq)) == Nm and cnz(le(Un, ubq, out=bq)) == Nm
                    t0 = perf_counter()
                    sc[SC_SOLVE] += t0 - t1_
                    if ok:
                        maximum(Un, lb, out=Un)
                        minimum(Un, ub, out=Un)
                        first = iv[IV_IT] == 0
                        J, Jc, c = brollout(Ucflat if first else None, x0cost)
                        ok = J - J == 0.0
                        if ok and use_set:                # (3.11): x_N in the terminal set
                            ok = bool(bxN.dot(W.dot(bxN)) <= 1.0)
                    if not ok:
                        dense(x0cost)
                        copyto(free, cfree)
                        copyto(GN, cGN)
                        sc[SC_BUILD] += perf_counter() - t0
                        return NEED_QP
                    sc[SC_C] = c
                    if first:
                        sc[SC_JC] = Jc
                        iv[IV_HAS_JC] = 1
                    iv[IV_ACTIVE] = 0
                    sc[SC_BUILD] += perf_counter() - t0
                    # POST: X^l, J (3.6), delta, u_N
                    sc[SC_J] = J
                    Xn = bX
                else:
                    dense(x0cost)
                    t1_ = perf_counter()
                    sc[SC_BUILD] += t1_ - t0
                    # the box QP: U = -H^-1 g when no bound starts active and it lies in the box
                    if cnz(act):
                        copyto(free, cfree)               # Phi x0 and G_N only for the controller's QP
                        copyto(GN, cGN)
                        return NEED_QP
                    ok = False
                    k = float(Kf.dot(ones))               # nan/inf anywhere in H, g, c
                    if k - k == 0.0:
                        y = spd_solve(H, g)
                        if y is not None:
                            if symbox:
                                ok = cnz(le(absolute(y), ubq, out=bq)) == Nm
                            else:
                                ok = cnz(ge(y, -ubq, out=bq)) == Nm and cnz(le(y, -lbq, out=bq)) == Nm
                    if ok:
                        Un = negative(y, out=Uv)          # U straight into [1; 0; U] of the prediction
                        if use_set:                       # (3.11): x_N in the terminal set
                            dN = cGN.dot(Un)
                            dN += cfree[-1]
                            ok = bool(dN.dot(W.dot(dN)) <= 1.0)
                    if not ok:
                        copyto(free, cfree)
                        copyto(GN, cGN)
                        sc[SC_SOLVE] += perf_counter() - t1_
                        return NEED_QP
                    iv[IV_ACTIVE] = 0
                    sc[SC_SOLVE] += perf_counter() - t1_
                    # POST: clip (tolerance excursions), X^l, J (3.6), delta, u_N
                    maximum(Un, lb, out=Un)
                    minimum(Un, ub, out=Un)
                    ZS.dot(Uaug, out=vZS)                 # X^l and the weighted residual (Condenser.predict)
                    sc[SC_J] = x0cost + 0.5 * float(rZS.dot(rZS))
                    Xn = cdX
                dX = subtract(Xn, X, out=dXb)
                absolute(dX, out=dX)
                sc[SC_DELTA] = dX.item(dX.argmax())
                X[:] = Xn
                Uflat[:] = Un
                minimum(maximum(F.dot(X[-1]) if has_F else usv, ulo, out=tm), uhi, out=uN)
                it = iv[IV_IT] + 1
                iv[IV_IT] = it
                iv[IV_USED] = it
                if sc[SC_DELTA] <= sc[SC_TOL] or it >= iv[IV_L]:
                    break
                subtract(ge(Un, ubt, out=b1), le(Un, lbt, out=b2), out=act, dtype=i64)
            # FINISH: the monitors, the solution kept for the next step
            t0 = perf_counter()
            u[:] = Uflat[:ws.m]
            xw.take(sidx, out=Rx, mode="clip")
            X.take(sidx, axis=1, out=RX, mode="clip")
            rhof[:] = Rf
            rhoN[:] = RfN
            xN = X[-1]
            sc[SC_TVAL] = float(xN.dot(W.dot(xN))) if has_W else nan
            step1(rhoN, xN, uN, ws.xN1, rhoN1)
            Rrho[:] = rho
            R[-1] = rhoN1
            if cnz(ge(R, plo, out=Rb1)) == Rsize and cnz(le(R, phi, out=Rb2)) == Rsize:
                iv[IV_RHO_OUT] = 0
                iv[IV_RHO_FIRST] = -1
                iv[IV_IN_P] = 1
            else:
                rho_box(ws)
            stage = x0cost + float(u.dot(Rw.dot(u)))
            sc[SC_STAGE] = stage
            J = sc[SC_J]
            if iv[IV_HAVE_J]:
                Jp = sc[SC_JP]
                margin = Jp - sc[SC_STAGEP] - J
                sc[SC_MARGIN] = margin
                iv[IV_COST_OK] = int(margin >= -sc[SC_COST_TOL] * max(1.0, Jp))
            else:
                sc[SC_MARGIN] = nan
                iv[IV_COST_OK] = -1
            fb[keep_dst] = fb[keep_src]
            sc[SC_JP] = J
            sc[SC_STAGEP] = stage
            iv[IV_HAVE_J] = 1
            sc[SC_MON] += perf_counter() - t0
            return DONE

        return step

    def run(self, entry):
        """Run the step's state machine until it is done or needs the controller.

        Parameters
        ----------
        entry : int
            START, SCHED, BUILD, POST, FINISH or FINISH2.

        Returns
        -------
        int
            DONE, NEED_QP (the controller solves the QP into ws.Unew, then runs POST) or FAIL.
        """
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
                if not (self._own_qp and not self.need_gamma and self._box_qp()):
                    return NEED_QP
                entry = POST
            if entry == POST:
                if not self.post():
                    return FAIL
                if sc[SC_DELTA] <= sc[SC_TOL] or iv[IV_IT] >= iv[IV_L]:
                    entry = FINISH
                else:
                    if self._own_post:
                        self._active_set(self._Un)        # the next QP's warm start (post left it)
                    entry = SCHED
                    continue
            if entry in (FINISH, FINISH2):
                self.finish()
                return DONE

    # ---- phases
    def start(self):
        """START: the warm start (Remark 3.3) and the plant/model mismatch."""
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        iv[self._iv0] = 0
        sc[SC_DELTA] = np.inf
        sc[self._sc0] = 0.0
        cnz = _cnz
        track = self._track_now = bool(cnz(ws.xs) or cnz(ws.us))   # else the regulation shortcuts
        if iv[IV_HAVE_PREV]:
            d = np.subtract(ws.x, ws.Xp[0], out=ws.t1)
            np.abs(d, out=d)
            sc[SC_MISMATCH] = d.item(d.argmax())          # max |x - x_1 predicted at k-1| (nan: nan)
            fb = ws.fbuf
            fb[self._shift_dst] = fb[self._shift_src]      # U, X and the candidate Uc, Xc (3.9)
            if iv[IV_HAS_F]:
                if track:
                    u = np.subtract(ws.xN1p, ws.xs, out=ws.t2)
                    u = ws.Fc.dot(u)
                    u += ws.us
                else:
                    u = ws.Fc.dot(ws.xN1p)
                np.maximum(u, ws.ulo, out=u)
                np.minimum(u, ws.uhi, out=ws.uN)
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
        self._active_set(ws.U.ravel())
        self._Xall[0] = ws.x
        if track:
            d = np.subtract(ws.x, ws.xs, out=ws.t2)
            self._x0cost = float(d.dot(ws.Q.dot(d)))     # l(x_0, .) without the input: J and c
        else:
            self._x0cost = float(ws.x.dot(ws.Q.dot(ws.x)))

    def _active_set(self, U):
        """ws.act from U (ws.active_set with the thresholds lb + tol, ub - tol kept)."""
        ws = self.ws
        tol = ws.sc[SC_ACT_TOL]
        if self._lbt is None or self._tol_used != tol:
            self._tol_used = tol
            self._lean_step = None                        # it holds the thresholds
            self._ubt = ws.ub - tol
            # lb + tol, but below ub - tol: U <= it is "at the lower bound and not at the upper
            # one" (the upper bound wins when both hold, as in Workspace.active_set)
            self._lbt = np.minimum(ws.lb + tol, np.nextafter(self._ubt, -np.inf))
        b1 = np.greater_equal(U, self._ubt, out=self._b1)
        b2 = np.less_equal(U, self._lbt, out=self._b2)
        return np.subtract(b1, b2, out=ws.act, dtype=np.int64)

    def schedule(self):
        """SCHED: P^l = varrho([x; X[:-1]], U) and rho_N = varrho(x_N, u_N) into ws.rho."""
        ws = self.ws
        t0 = perf_counter()
        if self._sidx is not None:                        # varrho selects states: two takes
            ws.x.take(self._sidx, out=ws.rho[0], mode="clip")
            ws.X.take(self._sidx, axis=1, out=ws.rho[1:], mode="clip")
            ws.sc[SC_BUILD] += perf_counter() - t0
            return
        self._Xall[0] = ws.x
        self._Xall[1:] = ws.X
        self._Uall[:-1] = ws.U
        self._Uall[-1] = ws.uN
        if self.lean:
            self.kernel.schedule_xu(self._XU, ws.rho)
        else:
            ws.rho[:] = self.kernel.schedule(self._Xall, self._Uall)
        ws.sc[SC_BUILD] += perf_counter() - t0

    def _condenser_data(self):
        """Keep the Condenser's weights and target current: Q and R are read at the first
        build (the workspace sets them once), P(rho_N) again when the terminal ingredients
        vary, (xs, us) when they change."""
        ws, cd = self.ws, self.cond
        if self._wkey is None:
            cd.weights(ws.Q, ws.P, ws.R)
            self.band.weights(ws.Q, ws.P, ws.R)
            self._wkey = ws.P.copy()
        elif not ws.iv[IV_CONST_TERM] and not np.array_equal(self._wkey, ws.P):
            cd.terminal_weight(ws.P)
            self.band.weights(ws.Q, ws.P, ws.R)
            self._wkey = ws.P.copy()
        if self._tkey is None or cd._track or self._track_now:
            if self._tkey is None or not (np.array_equal(self._tkey[0], ws.xs) and np.array_equal(self._tkey[1], ws.us)):
                cd.target(ws.xs, ws.us)
                self._tkey = (ws.xs.copy(), ws.us.copy())

    def build(self):
        """BUILD: A(rho_i), B(rho_i) and the condensed QP (3.5)-(3.7).

        Writes ws.H, ws.g, SC_C, ws.free, ws.GN (ws.Gam for state constraints) and, at
        iteration 0, the warm-start candidate's cost SC_JC -- except on warm regulation steps
        where the box QP is tried by the band (``pred.BandedLQ``, no bound active at the warm
        start, no state constraints, diagonal positive Q, R): :meth:`_box_qp` solves it and
        builds the condensed QP only when the controller needs it.

        Returns
        -------
        None
        """
        if not self.lean:
            return self._build_reference()
        ws = self.ws
        t0 = perf_counter()
        cd = self.cond
        self.kernel.AB_block(ws.rho[:ws.N], cd.blkAB)      # [A_i | B_i] into the lag storage
        self._condenser_data()
        # the box QP here by the band (BandedLQ, no H) when no bound starts active, on warm steps
        # (the first step of a controller forms the condensed QP: ws.H, ws.g of the cold start)
        self._banded = False
        self._band_try = bool(self._own_qp and not self.need_gamma and self.band.ok and not self._track_now
                              and ws.iv[IV_HAVE_PREV] and not _cnz(ws.act))
        if not self._band_try:
            self._build_dense()
        ws.sc[SC_BUILD] += perf_counter() - t0

    def _build_dense(self):
        """The condensed QP (3.7) of the [A_i | B_i] in the Condenser's lag storage: ws.H, ws.g,
        SC_C, ws.free, ws.GN (ws.Gam for state constraints), at iteration 0 SC_JC."""
        ws, cd = self.ws, self.cond
        iv, sc = ws.iv, ws.sc
        self._band_try = self._banded = False
        K = cd.build(None, None, ws.x)
        np.copyto(ws.H, cd.H)
        np.copyto(ws.g, cd.g)
        sc[SC_C] = self._x0cost + 0.5 * float(K[0, 0])
        np.copyto(ws.free, cd.free)
        np.copyto(ws.GN, cd.GN)
        if self.need_gamma:
            cd.gamma(ws.Gam)
        if iv[IV_IT] == 0 and iv[IV_HAVE_PREV]:                # the candidate's cost, along its prediction
            sc[SC_JC] = self._x0cost + cd.cost(ws.Uc.ravel())
            iv[IV_HAS_JC] = 1

    def _box_qp(self):
        """The box QP of the last build, here: U = -H^-1 g (the band's solve, or one Cholesky
        solve of the condensed H) when the warm-start active set is empty, accepted when it lies in the box (to the box QP's
        primal tolerance; then the KKT conditions hold with all multipliers zero) and, with
        the terminal set, x_N lies in it.  Writes ws.Unew; False when the controller must
        solve the QP (a bound or the terminal set active, H not positive definite, data not
        finite)."""
        ws = self.ws
        cnz = _cnz
        if cnz(ws.act):
            return False
        t0 = perf_counter()
        if self._lbq is None:
            self._lean_step = None
            self._lbq, self._ubq = ws.lb - qp.PRIMAL_TOL, ws.ub + qp.PRIMAL_TOL
            self._symbox = bool(np.array_equal(self._lbq, -self._ubq))
            self._ones = np.ones(self.cond.K.size)
            self._bq = np.zeros(ws.Nm, bool)
        if self._band_try:
            return self._box_qp_banded(t0)
        Kf = self.cond.K.reshape(-1)
        k = float(Kf.dot(self._ones))                     # nan/inf anywhere in H, g, c
        ok = False
        if k - k == 0.0:
            y = qp.spd_solve(ws.H, ws.g)                  # y = H^-1 g, U = -y
            if y is not None:
                bq, nv = self._bq, ws.Nm
                if self._symbox:                          # |U| <= ub + tol (nan fails)
                    ok = cnz(np.less_equal(np.abs(y), self._ubq, out=bq)) == nv
                else:
                    ok = (cnz(np.greater_equal(y, -self._ubq, out=bq)) == nv
                          and cnz(np.less_equal(y, -self._lbq, out=bq)) == nv)
        if ok:
            U = np.negative(y, out=ws.Unew)
            if ws.iv[IV_USE_SET]:                         # (3.11): x_N in the terminal set
                d = ws.GN.dot(U)
                d += ws.free[-1]
                d -= ws.xs
                ok = bool(d.dot(ws.W.dot(d)) <= 1.0)
        if ok:
            ws.iv[IV_ACTIVE] = 0
        ws.sc[SC_SOLVE] += perf_counter() - t0
        return ok

    def _box_qp_banded(self, t0):
        """:meth:`_box_qp` by the band (``pred.BandedLQ``): U = -H^-1 g without H, accepted
        when it lies in the box; then clipped (POST's clip), predicted with the candidate and
        U = 0 (J, SC_JC, SC_C), and with the terminal set x_N in it.  Otherwise the condensed QP
        is built for the controller (False)."""
        ws, bl = self.ws, self.band
        iv, sc = ws.iv, ws.sc
        cnz = _cnz
        U = bl.solve(ws.x)
        ok = False
        if U is not None:
            bq, nv = self._bq, ws.Nm
            if self._symbox:                              # |U| <= ub + tol (nan fails)
                ok = cnz(np.less_equal(np.abs(U), self._ubq, out=bq)) == nv
            else:
                ok = (cnz(np.greater_equal(U, self._lbq, out=bq)) == nv
                      and cnz(np.less_equal(U, self._ubq, out=bq)) == nv)
        t1 = perf_counter()
        sc[SC_SOLVE] += t1 - t0
        if ok:
            np.maximum(U, ws.lb, out=U)                   # solver-tolerance excursions only
            np.minimum(U, ws.ub, out=U)
            first = bool(iv[IV_IT] == 0 and iv[IV_HAVE_PREV])
            J, Jc, c = bl.rollout(ws.Uc.ravel() if first else None, self._x0cost)
            ok = J - J == 0.0                             # the prediction finite
            if ok and iv[IV_USE_SET]:                     # (3.11): x_N in the terminal set
                xN = bl.X[-1]
                ok = bool(xN.dot(ws.W.dot(xN)) <= 1.0)
        if not ok:
            self._build_dense()
            sc[SC_BUILD] += perf_counter() - t1
            return False
        sc[SC_C] = c
        if first:
            sc[SC_JC] = Jc
            iv[IV_HAS_JC] = 1
        self._Jb = J
        self._banded = True
        iv[IV_ACTIVE] = 0
        sc[SC_BUILD] += perf_counter() - t1
        return True

    def _build_reference(self):
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        N, n = ws.N, ws.n
        t0 = perf_counter()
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
        sc[SC_BUILD] += perf_counter() - t0

    def _Rhat2(self):
        R2 = getattr(self, "_R2", None)
        if R2 is None or not np.array_equal(self._R2src, self.ws.R):
            self._R2src = self.ws.R.copy()
            R2 = self._R2 = pred.block_diag_R(self.ws.R, self.ws.N)
        return R2

    def post(self):
        """POST: accept ws.Unew as the iterate (clipped); X^l, delta, u_N, J.

        Returns
        -------
        bool
            False when ws.Unew is not finite (the step falls back).
        """
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        N, n = ws.N, ws.n
        if self._banded:                                  # the band's U (finite, clipped), X, J
            Un = self.band.U
            Xn = self.band.X
            sc[SC_J] = self._Jb
            self._band_try = self._banded = False
        else:
            Un, Xn = ws.Unew, None
            if _cnz(np.isfinite(Un, out=self._bN)) != ws.Nm:   # nan or inf somewhere
                return False
            np.maximum(Un, ws.lb, out=Un)                  # solver-tolerance excursions only
            np.minimum(Un, ws.ub, out=Un)
        self._Un = Un
        if Xn is not None:
            pass
        elif self.lean:
            sc[SC_J] = self._x0cost + self.cond.predict(Un)   # (3.6) from the weighted residual
            Xn = self.cond.X
        else:
            Xn = (ws.free.ravel() + ws.Gam @ Un).reshape(N, n)
        dX = np.subtract(Xn, ws.X, out=self._dX)
        np.abs(dX, out=dX)
        sc[SC_DELTA] = dX.item(dX.argmax())
        ws.X[:] = Xn
        ws.U.ravel()[:] = Un
        if iv[IV_HAS_F]:
            if self._track_now:
                u = np.subtract(ws.X[-1], ws.xs, out=ws.t1)
                u = ws.F.dot(u)
                u += ws.us
            else:
                u = ws.F.dot(ws.X[-1])
            np.maximum(u, ws.ulo, out=u)
            np.minimum(u, ws.uhi, out=ws.uN)
        else:
            np.minimum(np.maximum(ws.us, ws.ulo), ws.uhi, out=ws.uN)
        if not self.lean:
            np.matmul(ws.H, Un, out=self._Hu)
            sc[SC_J] = 0.5 * float(Un @ self._Hu) + float(ws.g @ Un) + sc[SC_C]
        if not self._own_post or type(self).run is not NumpyEngine.run:   # another loop: act here
            self._active_set(Un)
        iv[IV_IT] += 1
        iv[IV_USED] = iv[IV_IT]
        return True

    def finish(self):
        """FINISH: the monitors and the solution kept for the next step."""
        ws = self.ws
        const = ws.iv[IV_CONST_TERM]
        t0 = perf_counter()
        if self.lean:
            self._finish_lean(None if const else self.terminal_at)
        else:
            finish(ws, self.kernel, None if const else self.terminal_at)
        if not const:
            self.terminal_at(ws.rhoN1, F_only=True)      # F(rho_{N+1}) for the next candidate
        ws.sc[SC_MON] += perf_counter() - t0             # time_monitors_s

    def _finish_lean(self, terminal_at):
        """FINISH of the lean path: :func:`finish_lean` with the engine's buffers (the final
        prediction's scheduling by two takes when varrho selects states, rho_box as one
        comparison each way of the stacked [rho; rhof; rho_{N+1}], the kept solution as one
        fancy assignment, reductions by count_nonzero/argmax)."""
        ws = self.ws
        iv, sc = ws.iv, ws.sc
        N = ws.N
        cnz = _cnz
        u = ws.u
        if self._own_post:                                # POST checked U finite and clipped it into the box
            u[:] = ws.U[0]
        else:
            np.maximum(ws.U[0], ws.ulo, out=u)
            np.minimum(u, ws.uhi, out=u)
            if cnz(np.isfinite(u, out=self._bm)) != ws.m:  # cannot happen; never return NaN anyway
                u[:] = np.minimum(np.maximum(ws.us, ws.ulo), ws.uhi)
                iv[IV_BAD_U] = 1
        xN = ws.X[-1]
        R = self._Rall
        Rf = R[N + 1:2 * N + 2]
        if self._sidx is not None:                        # varrho selects states: two takes
            ws.x.take(self._sidx, out=R[N + 1], mode="clip")
            ws.X.take(self._sidx, axis=1, out=R[N + 2:2 * N + 2], mode="clip")
        else:
            self._Xall[0] = ws.x
            self._Xall[1:] = ws.X
            self._Uall[:N] = ws.U
            self._Uall[N] = ws.uN
            self.kernel.schedule_xu(self._XU, Rf)
        ws.rhof[:] = Rf                                   # k = 0..N: rho_N is the last row
        ws.rhoN[:] = Rf[N]
        if terminal_at is not None:
            terminal_at(ws.rhoN)
        track = self._track_now
        if iv[IV_HAS_W]:                                  # (3.11)
            d = np.subtract(xN, ws.xs, out=ws.t1) if track else xN
            sc[SC_TVAL] = float(d.dot(ws.W.dot(d)))
        else:
            sc[SC_TVAL] = np.nan
        self.kernel.step1(ws.rhoN, xN, ws.uN, ws.xN1, ws.rhoN1)   # x_{N+1}, rho_{N+1} in Python floats
        # rho_in_P over k = 0..N+1 (as rho_box)
        if self._pb is None:
            self._lean_step = None
            shape = self._Rall.shape                        # full arrays: no broadcasting in the test
            self._pb = (np.ascontiguousarray(np.broadcast_to(ws.pbox[:, 0] - 1e-9, shape)),
                        np.ascontiguousarray(np.broadcast_to(ws.pbox[:, 1] + 1e-9, shape)))
        R[:N + 1] = ws.rho
        R[-1] = ws.rhoN1
        if (cnz(np.greater_equal(R, self._pb[0], out=self._Rb1)) == R.size
                and cnz(np.less_equal(R, self._pb[1], out=self._Rb2)) == R.size):
            iv[IV_RHO_OUT] = 0
            iv[IV_RHO_FIRST] = -1
            iv[IV_IN_P] = 1
        else:
            rho_box(ws)
        x0cost = self._x0cost if type(self).start is NumpyEngine.start else None
        if x0cost is None or track:
            _close_step(ws, u, x0cost, (self._keep_dst, self._keep_src))
            return
        # _close_step for regulation: l(x_k, u_k) = x'Qx + u'Ru, J(k) <= J(k-1) - l(k-1)
        stage = x0cost + float(u.dot(ws.R.dot(u)))
        sc[SC_STAGE] = stage
        J = sc[SC_J]
        if iv[IV_HAVE_J]:
            Jp = sc[SC_JP]
            margin = Jp - sc[SC_STAGEP] - J
            sc[SC_MARGIN] = margin
            iv[IV_COST_OK] = int(margin >= -sc[SC_COST_TOL] * max(1.0, Jp))
        else:
            sc[SC_MARGIN] = np.nan
            iv[IV_COST_OK] = -1
        fb = ws.fbuf
        fb[self._keep_dst] = fb[self._keep_src]
        sc[SC_JP] = J
        sc[SC_STAGEP] = stage
        iv[IV_HAVE_PREV] = 1
        iv[IV_HAVE_J] = 1


def rho_box(ws):
    """IV_IN_P, IV_RHO_OUT, IV_RHO_FIRST from the predicted scheduling: k = 0..N-1 outside P when
    ws.rho[k] (the last QP's) or ws.rhof[k] (the final prediction's) is, k = N when ws.rho[N] or
    rho_N is, k = N + 1 when rho_{N+1} is (nan counts as outside).  ws.rhof[:N] is filled.

    Parameters
    ----------
    ws : Workspace
        The step's arrays.
    """
    iv, N = ws.iv, ws.N
    pb = ws.pbox
    lo, hi = pb[:, 0] - 1e-9, pb[:, 1] + 1e-9
    ws.rhof[N] = ws.rhoN
    R = np.concatenate((ws.rho, ws.rhof, ws.rhoN1[None, :]))
    if (R >= lo).all() and (R <= hi).all():              # the common case: everything in P
        iv[IV_RHO_OUT] = 0
        iv[IV_RHO_FIRST] = -1
        iv[IV_IN_P] = 1
        return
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


def finish_lean(ws, kernel, terminal_at=None, Xall=None, Uall=None, x0cost=None):
    """:func:`finish` with fewer numpy calls (the same numbers): the final prediction's
    scheduling varrho(x_k, u_k), k = 0..N (rho_N its last row), in one evaluation, the
    one-point x_{N+1} = A(rho_N) x_N + B(rho_N) u_N and rho_{N+1} in Python floats
    (``kernel.step1``: the Taylor series applied to [x_N; u_N], no matrices; ws.AN, ws.BN
    are not written).  The numpy engine runs its own copy with its buffers
    (``NumpyEngine._finish_lean``).

    Parameters
    ----------
    ws : Workspace
        The step's arrays.
    kernel : lpvcert.runtime.kernel.ModelKernel
        The model's evaluations (``lean_ok``).
    terminal_at : callable or None
        rho -> writes P, F, W into ws (None: constant terminal ingredients).
    Xall, Uall : ndarray, optional
        (N + 1, n), (N + 1, m) buffers for the final prediction's points.
    x0cost : float, optional
        (x_k - xs)' Q (x_k - xs) when already known.
    """
    iv, sc = ws.iv, ws.sc
    N = ws.N
    u = ws.u
    np.minimum(np.maximum(ws.U[0], ws.ulo, out=u), ws.uhi, out=u)
    if not np.isfinite(u).all():                        # cannot happen; never return NaN anyway
        u[:] = np.minimum(np.maximum(ws.us, ws.ulo), ws.uhi)
        iv[IV_BAD_U] = 1
    xN = ws.X[-1]
    if Xall is None:
        Xall, Uall = np.empty((N + 1, ws.n)), np.empty((N + 1, ws.m))
    Xall[0] = ws.x
    Xall[1:] = ws.X
    Uall[:N] = ws.U
    Uall[N] = ws.uN
    kernel.schedule_into(Xall, Uall, ws.rhof)           # k = 0..N: rho_N is the last row
    ws.rhoN[:] = ws.rhof[N]
    if terminal_at is not None:
        terminal_at(ws.rhoN)
    if iv[IV_HAS_W]:
        d = xN - ws.xs
        sc[SC_TVAL] = float(d @ ws.W @ d)
    else:
        sc[SC_TVAL] = np.nan
    kernel.step1(ws.rhoN, xN, ws.uN, ws.xN1, ws.rhoN1)
    rho_box(ws)
    _close_step(ws, u, x0cost)


def finish(ws, kernel, terminal_at=None):
    """The monitors of a finished step (any engine, and the safety fallback).

    Sets u_k = clip(U[0]) (the clipped steady input and ``iv[IV_BAD_U]`` if it were not
    finite, so no NaN input leaves a step), rho_N = varrho(x_N, u_N), x_{N+1} =
    A(rho_N) x_N + B(rho_N) u_N and rho_{N+1}, the terminal value (x_N - xs)' W(rho_N)
    (x_N - xs) of the set (3.11) (NaN without one), the predicted scheduling (rho_in_P
    monitor), the stage cost and cost decrease J(k) <= J(k-1) - l(k-1) of Theorem 3.1, and
    keeps the solution for the next warm start (3.9).  All results are written into ``ws``.

    Parameters
    ----------
    ws : Workspace
        The step's workspace with U, X, u_N, x, xs filled in.
    kernel : lpvcert.runtime.kernel.ModelKernel
        The model kernel (scheduling map and A(rho), B(rho)).
    terminal_at : callable, optional
        ``terminal_at(rho_N)`` writes the terminal ingredients at rho_N into ``ws`` (P, F,
        W) for parameter-dependent ingredients; None for constant ones.
    """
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


def _close_step(ws, u, x0cost=None, keep=None):
    """Stage cost l(x_k, u_k), the cost-decrease monitor J(k) <= J(k-1) - l(k-1) (proof of
    Theorem 3.1; none at the first step), and the solution kept for the next warm start;
    ``x0cost`` (x_k - xs)' Q (x_k - xs) when already known."""
    iv, sc = ws.iv, ws.sc
    if x0cost is None:
        dx = ws.x - ws.xs
        x0cost = float(dx @ ws.Q @ dx)
    du = u - ws.us
    stage = x0cost + float(du @ ws.R @ du)
    sc[SC_STAGE] = stage
    J = sc[SC_J]
    if iv[IV_HAVE_J]:
        margin = sc[SC_JP] - sc[SC_STAGEP] - J
        sc[SC_MARGIN] = margin
        iv[IV_COST_OK] = int(margin >= -sc[SC_COST_TOL] * max(1.0, sc[SC_JP]))
    else:
        sc[SC_MARGIN] = np.nan
        iv[IV_COST_OK] = -1
    if keep is None:
        ws.Up[:] = ws.U
        ws.Xp[:] = ws.X
        ws.uNp[:] = ws.uN
        ws.xN1p[:] = ws.xN1
        ws.rN1p[:] = ws.rhoN1
    else:
        ws.fbuf[keep[0]] = ws.fbuf[keep[1]]
    sc[SC_JP] = J
    sc[SC_STAGEP] = stage
    iv[IV_HAVE_PREV] = 1
    iv[IV_HAVE_J] = 1


def rollout(A, B, x, U):
    """The states x_1..x_N of x_{i+1} = A_i x_i + B_i u_i for a frozen scheduling sequence.

    Parameters
    ----------
    A : ndarray, shape (N, n, n)
        A(rho_i).
    B : ndarray, shape (N, n, m)
        B(rho_i).
    x : ndarray, shape (n,)
        The initial state x_0.
    U : ndarray, shape (N, m)
        Inputs u_0..u_{N-1}.

    Returns
    -------
    ndarray, shape (N, n)
        X = Phi x_0 + Gamma U of (3.5), row i the state x_{i+1}.

    Examples
    --------
    >>> import numpy as np
    >>> from lpvcert.runtime.engine import rollout
    >>> rollout(np.full((2, 1, 1), 2.0), np.ones((2, 1, 1)), np.array([1.0]), np.ones((2, 1))).ravel().tolist()
    [3.0, 7.0]
    """
    X = np.empty((len(U), len(x)))
    for i in range(len(U)):
        x = A[i] @ x + B[i] @ U[i]
        X[i] = x
    return X
