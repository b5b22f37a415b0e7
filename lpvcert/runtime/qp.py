"""The QP solvers of the runtime (solvers are imported on first use: importing stays cheap).

    min_U 1/2 U' H U + g' U   s.t.  lb <= U <= ub,   C U <= d,   ||L' (c + G U)||_2 <= r

* box (and linear) constraints: DAQP, the dense dual active-set solver (warm-started from the
  previous active set).  A box-only QP whose warm-start active set is empty is first solved
  unconstrained (U = -H^-1 g, one LAPACK Cholesky solve): when that U lies in the box it
  satisfies the KKT conditions with all multipliers zero, so it is the optimum and DAQP is
  not called.  Box-only QPs go through one persistent ``daqp.Model`` (set up once,
  then ``update(H, f, sense)`` + ``solve``: no new workspace per solve), fed from the solver's
  own C-contiguous buffers (daqp reads non-contiguous views wrongly); with linear rows
  ``daqp.solve`` on fresh C-contiguous copies;
* the terminal ellipsoid x_N' W x_N <= 1 (x_N = c + G U, W = L L') is a second-order cone
  constraint on U; it is solved exactly with Clarabel's native API (clarabel.DefaultSolver).
  Its radius is shrunk by a relative ``margin`` so that the solver's tolerance cannot put x_N
  outside the certified set; every returned point is re-checked here.

Every function returns (U, status) where status is "optimal" or why it failed; U is None on
failure.
"""
from __future__ import annotations

import math

import numpy as np

_DAQP = None


def _daqp():
    global _DAQP
    if _DAQP is None:
        try:
            import daqp
        except ImportError:        # pragma: no cover - optional dependency
            _DAQP = False
        else:
            _DAQP = daqp
    return _DAQP


def daqp_available():
    return bool(_daqp())


_LAPACK = None


def _dposv():
    """scipy's LAPACK dposv (Cholesky factor and solve of a symmetric positive definite
    system), imported on first use."""
    global _LAPACK
    if _LAPACK is None:
        from scipy.linalg import lapack
        _LAPACK = lapack.dposv
    return _LAPACK


def spd_solve(H, b):
    """x with H x = b for a symmetric positive definite H (LAPACK dposv).

    Parameters
    ----------
    H : ndarray
        (k, k), symmetric.
    b : ndarray
        (k,) or (k, r).

    Returns
    -------
    ndarray or None
        The solution, None when H is not (numerically) positive definite.
    """
    _, x, info = _dposv()(H, b)
    return x if info == 0 else None


PRIMAL_TOL = 1e-9                  # the box QP's primal tolerance (BoxQP's default, DAQP's setting)


def unconstrained_in_box(H, g, lbt, ubt):
    """The box QP's optimum when no bound is active at it: U = -H^-1 g (one LAPACK Cholesky
    solve), returned when H is positive definite, U is finite and lbt <= U <= ubt (the bounds
    with the primal tolerance): then the KKT conditions hold with all multipliers zero.

    Parameters
    ----------
    H : ndarray
        (k, k), symmetric.
    g : ndarray
        (k,).
    lbt, ubt : ndarray
        (k,) the bounds widened by the tolerance.

    Returns
    -------
    ndarray or None
        U (a new array), None when H is not positive definite or U leaves the box.
    """
    _, U, info = _dposv()(H, g)
    if info != 0:
        return None
    np.negative(U, out=U)
    s = float(U.sum())
    if s - s != 0.0:
        return None
    if (U >= lbt).all() and (U <= ubt).all():
        return U
    return None


class BoxQP:
    """DAQP on the condensed QP; keeps the active set between calls for warm starts.

    Solves min 1/2 U' H U + g' U subject to lb <= U <= ub (and optional rows C U <= d), the
    condensed QP (3.7) of one qLMPC iteration.  The active set of the last solve is kept in
    ``sense`` (the warm start (3.9) shifts it); box-only QPs reuse one persistent
    ``daqp.Model``.  Failures are returned as a status string, never raised.

    Parameters
    ----------
    nvar : int
        Number of variables (N m).
    lb, ub : array_like, shape (nvar,)
        Bounds on U (infinite entries for no bound).
    primal_tol : float, optional
        DAQP's primal feasibility tolerance; also the slack of the unconstrained first try.
    """

    def __init__(self, nvar, lb, ub, primal_tol=PRIMAL_TOL):
        self.nvar = nvar
        self.lb = np.ascontiguousarray(lb, float)
        self.ub = np.ascontiguousarray(ub, float)
        self.primal_tol = primal_tol
        self.sense = None
        self.last_iterations = 0
        self._A0 = np.zeros((0, nvar))
        self._model = None                 # the persistent daqp.Model of box-only QPs
        self._H = np.zeros((nvar, nvar))
        self._f = np.zeros(nvar)
        self._sense = np.zeros(nvar, np.int32)
        self._smap = np.array([3, 0, 1], np.int32)     # act -1 / 0 / +1 -> daqp sense
        self.free_first = True                         # try the unconstrained solve first
        self._lbt = self.lb - primal_tol
        self._ubt = self.ub + primal_tol
        self._free_sense = np.zeros(nvar, np.int32)

    def _free_solve(self, H, g):
        """The box QP when no bound is active at its optimum: U = -H^-1 g (Cholesky),
        accepted when H is positive definite and U lies in the box (to primal_tol): then the
        KKT conditions hold with all multipliers zero and U is the optimum.  None otherwise."""
        U = spd_solve(H, g)
        if U is None:
            return None
        np.negative(U, out=U)
        if (U >= self._lbt).all() and (U <= self._ubt).all():
            self.sense = self._free_sense
            self.last_iterations = 0
            return U
        return None

    def _solve_box(self, daqp, H, g, warm):
        """The box-only QP on the persistent daqp.Model (no per-solve setup)."""
        nv = self.nvar
        np.copyto(self._H, H)
        np.copyto(self._f, g)
        sense = self._sense
        if warm is not None:
            np.take(self._smap, np.asarray(warm)[:nv] + 1, out=sense)
        elif self.sense is not None and len(self.sense) == nv:
            sense[:] = self.sense
        else:
            sense[:] = 0
        try:
            if self._model is None:
                model = daqp.Model()
                flag = model.setup(self._H, self._f, self._A0, self.ub, self.lb, sense)
                flag = flag[0] if isinstance(flag, tuple) else flag
                model.settings = {"primal_tol": self.primal_tol}
                self._model = model
            else:
                flag = self._model.update(H=self._H, f=self._f, sense=sense)
                flag = flag[0] if isinstance(flag, tuple) else flag
            if flag < 0:
                self._model = None
                self.sense = None
                return None, f"daqp setup failed ({flag}: H not positive definite?)"
            U, _, flag, info = self._model.solve()
        except Exception as exc:  # a solver crash is a failed step, never an exception online
            self._model = None
            self.sense = None
            return None, f"daqp error: {exc}"
        return self._result(U, flag, info, nv)

    def _result(self, U, flag, info, nb):
        if flag not in (1, 2):
            self.sense = None
            self._model = None
            return None, {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit",
                          -5: "nonconvex", -6: "overdetermined initial active set"}.get(flag, f"daqp exit {flag}")
        lam = np.asarray(info["lam"])
        s = np.zeros(nb, np.int32)
        s[lam > 0] = 1
        s[lam < 0] = 3
        self.sense = s
        self.last_iterations = int(info.get("iterations", 0))
        return np.array(U, float), "optimal"

    def solve(self, H, g, C=None, d=None, warm=None):
        """The QP with box (and linear) constraints.

        Parameters
        ----------
        H, g : ndarray
            min 1/2 U'HU + g'U.
        C, d : ndarray or None
            Linear rows C U <= d.
        warm : ndarray, optional
            The active set to start from (-1 lower, 0 free, +1 upper bound, per variable),
            e.g. the shifted one of the previous step; else DAQP's own last one.  When it is
            empty (box-only QPs) the unconstrained solve is tried first.

        Returns
        -------
        (U, status)
            U None on failure, status "optimal" or why it failed.
        """
        if C is None and self.free_first:
            empty = (not np.any(warm)) if warm is not None else (self.sense is None or not self.sense.any())
            if empty:
                U = self._free_solve(H, g)
                if U is not None:
                    return U, "optimal"
        daqp = _daqp()
        if not daqp:
            return solve_clarabel(H, g, self.lb, self.ub, C, d)
        if C is None:
            return self._solve_box(daqp, H, g, warm)
        nc = 0 if C is None else C.shape[0]
        A = self._A0 if C is None else np.ascontiguousarray(C, float)
        bu = self.lb_ub_rows(d, upper=True)
        bl = self.lb_ub_rows(d, upper=False)
        nb = self.nvar + nc
        prev = self.sense if self.sense is not None and len(self.sense) == nb else None
        sense = np.zeros(nb, np.int32) if prev is None else prev.copy()
        if warm is not None:
            w = np.asarray(warm)[:self.nvar]
            sense[:self.nvar] = np.where(w > 0, 1, np.where(w < 0, 3, 0))
        try:
            U, _, flag, info = daqp.solve(np.ascontiguousarray(H, float).copy(), np.array(g, float), A, bu, bl,
                                          sense, primal_tol=self.primal_tol)
        except Exception as exc:  # a solver crash is a failed step, never an exception online
            self.sense = None
            return None, f"daqp error: {exc}"
        return self._result(U, flag, info, nb)

    def lb_ub_rows(self, d, upper):
        """The upper (or lower) bounds of DAQP's constraint rows: the box, then C U <= d.

        Parameters
        ----------
        d : array_like, shape (nc,) or None
            Right-hand sides of the linear rows.
        upper : bool
            Upper bounds (ub, then d) or lower ones (lb, then -inf for each linear row).

        Returns
        -------
        ndarray, shape (nvar + nc,)
            A new array (a copy of the box bounds when ``d`` is None).
        """
        b = self.ub if upper else self.lb
        if d is None:
            return b.copy()
        extra = np.asarray(d, float) if upper else np.full(len(d), -np.inf)
        return np.concatenate([b, extra])


def solve_clarabel(H, g, lb, ub, C=None, d=None, soc=None, margin=1e-7, tol=1e-9):
    """The same QP with Clarabel; ``soc`` = (L, c, G) adds ||L'(c + G U)|| <= 1 - margin."""
    import clarabel
    from scipy import sparse

    nv = H.shape[0]
    rows, rhs, cones = [], [], []
    fin_u, fin_l = np.isfinite(ub), np.isfinite(lb)
    I = sparse.identity(nv, format="csc")
    nonneg = 0
    if fin_u.any():
        rows.append(I[fin_u]); rhs.append(ub[fin_u]); nonneg += int(fin_u.sum())
    if fin_l.any():
        rows.append(-I[fin_l]); rhs.append(-lb[fin_l]); nonneg += int(fin_l.sum())
    if C is not None and len(C):
        rows.append(sparse.csc_matrix(C)); rhs.append(np.asarray(d, float)); nonneg += len(C)
    if nonneg:
        cones.append(clarabel.NonnegativeConeT(nonneg))
    if soc is not None:
        L, c, G = soc
        LT = L.T
        rows.append(sparse.csc_matrix(np.vstack([np.zeros((1, nv)), -(LT @ G)])))
        rhs.append(np.concatenate([[1.0 - margin], LT @ c]))
        cones.append(clarabel.SecondOrderConeT(L.shape[0] + 1))
    A = sparse.vstack(rows, format="csc") if rows else sparse.csc_matrix((0, nv))
    b = np.concatenate(rhs) if rhs else np.zeros(0)
    Pm = sparse.triu(sparse.csc_matrix(0.5 * (H + H.T)), format="csc")
    st = clarabel.DefaultSettings()
    st.verbose = False
    st.tol_gap_abs = st.tol_gap_rel = tol
    st.tol_feas = tol
    try:
        sol = clarabel.DefaultSolver(Pm, np.asarray(g, float), A, b, cones, st).solve()
    except Exception as exc:
        return None, f"clarabel error: {exc}"
    status = str(sol.status)
    if "Solved" not in status:
        return None, f"clarabel: {status}"
    U = np.asarray(sol.x, float)
    return U, "optimal"


class SOCSolver:
    """The QP with the terminal ellipsoid, ||L'(c + G U)||_2 <= 1 - margin, by Clarabel's native API.

    The terminal constraint x_N' W x_N <= 1 of (3.11) with W = L L' and x_N = c + G U, as a
    second-order cone.  The same conic problem as :func:`solve_clarabel`, set up faster for
    repeated solves: the sparse patterns are fixed once per number of linear rows (box rows, then C U <= d, then
    the cone), only the data vectors are filled per call, and the Clarabel solver object is
    kept and its data updated in place (no new setup of the KKT system).  Interior-point
    methods have no useful primal warm start; this reuse is the warm part.  Every returned
    point is re-checked against the ellipsoid.

    Parameters
    ----------
    nvar : int
        Number of variables (N m).
    lb, ub : array_like, shape (nvar,)
        Bounds on U (infinite entries for no bound).
    margin : float, optional
        The cone is ||L'(c + G U)|| <= 1 - margin (a solution strictly inside the set).
    tol : float, optional
        Clarabel's gap and feasibility tolerances.
    reuse : bool, optional
        Keep the solver object and update its data (default True); else set up every call.
    """

    def __init__(self, nvar, lb, ub, margin=1e-7, tol=1e-9, reuse=True):
        self.nvar = nvar
        self.lb = np.asarray(lb, float)
        self.ub = np.asarray(ub, float)
        self.margin = float(margin)
        self.tol = float(tol)
        self.reuse = reuse
        self._pattern = {}        # (nc, n) -> pattern data
        self._solver = None
        self._key = None
        self.solves = 0

    def _setup(self, nc, n):
        key = (nc, n)
        pat = self._pattern.get(key)
        if pat is not None:
            return pat
        nv = self.nvar
        fin_u, fin_l = np.isfinite(self.ub), np.isfinite(self.lb)
        nu, nl = int(fin_u.sum()), int(fin_l.sum())
        rows = nu + nl + nc + 1 + n
        mask = np.zeros((rows, nv), bool)             # structural nonzeros of A
        mask[np.arange(nu), np.flatnonzero(fin_u)] = True
        mask[nu + np.arange(nl), np.flatnonzero(fin_l)] = True
        mask[nu + nl:nu + nl + nc] = True
        mask[nu + nl + nc + 1:] = True
        maskT = mask.T
        indptr = np.concatenate([[0], np.cumsum(maskT.sum(axis=1))]).astype(np.int64)
        indices = np.nonzero(maskT)[1].astype(np.int64)   # per column, rows ascending
        dense = np.zeros((rows, nv))
        dense[np.arange(nu), np.flatnonzero(fin_u)] = 1.0
        dense[nu + np.arange(nl), np.flatnonzero(fin_l)] = -1.0
        b = np.zeros(rows)
        b[:nu] = self.ub[fin_u]
        b[nu:nu + nl] = -self.lb[fin_l]
        b[nu + nl + nc] = 1.0 - self.margin
        tril = np.tril_indices(nv)                     # row-major (i >= j) = CSC of the upper triangle
        Pindptr = np.concatenate([[0], np.cumsum(np.arange(1, nv + 1))]).astype(np.int64)
        Pindices = np.concatenate([np.arange(j + 1) for j in range(nv)]).astype(np.int64)
        pat = dict(rows=rows, nonneg=nu + nl + nc, soc0=nu + nl + nc, c0=nu + nl, maskT=maskT, indptr=indptr,
                   indices=indices, dense=dense, b=b, tril=tril, Pindptr=Pindptr, Pindices=Pindices)
        self._pattern[key] = pat
        return pat

    def solve(self, H, g, L, c, G, C=None, d=None):
        """(U, status); ``L`` the Cholesky factor of W, x_N = c + G U.

        Parameters
        ----------
        H : ndarray, shape (nvar, nvar)
            Hessian of min 1/2 U' H U + g' U (symmetrized here).
        g : ndarray, shape (nvar,)
            Linear term.
        L : ndarray, shape (n, n)
            Lower Cholesky factor of the terminal set's W = L L'.
        c : ndarray, shape (n,)
            x_N for U = 0.
        G : ndarray, shape (n, nvar)
            dx_N/dU (the last block row of Gamma).
        C : ndarray, shape (nc, nvar), optional
            Linear rows C U <= d.
        d : ndarray, shape (nc,), optional
            Their right-hand sides.

        Returns
        -------
        U : ndarray, shape (nvar,) or None
            The solution clipped to [lb, ub]; None on failure.
        status : str
            "optimal", or why it failed (a Clarabel error or status, a non-finite solution,
            or x_N outside the terminal set after clipping); never raised.
        """
        import clarabel
        from scipy import sparse

        nv = self.nvar
        n = L.shape[0]
        nc = 0 if C is None else C.shape[0]
        pat = self._setup(nc, n)
        dense, b = pat["dense"], pat["b"].copy()
        if nc:
            dense[pat["c0"]:pat["c0"] + nc] = C
            b[pat["c0"]:pat["c0"] + nc] = d
        LT = L.T
        s0 = pat["soc0"]
        dense[s0 + 1:] = -(LT @ G)
        b[s0 + 1:] = LT @ c
        Adata = dense.T[pat["maskT"]]
        i, j = pat["tril"]
        Pdata = 0.5 * (H[i, j] + H[j, i])
        q = np.array(g, float)
        self.solves += 1
        solver = self._solver if (self.reuse and self._key == (nc, n)) else None
        try:
            if solver is not None:
                solver.update(P=Pdata, q=q, A=Adata, b=b)
            else:
                Pm = sparse.csc_matrix((Pdata, pat["Pindices"], pat["Pindptr"]), shape=(nv, nv))
                A = sparse.csc_matrix((Adata, pat["indices"], pat["indptr"]), shape=(pat["rows"], nv))
                cones = ([clarabel.NonnegativeConeT(pat["nonneg"])] if pat["nonneg"] else []) + \
                    [clarabel.SecondOrderConeT(n + 1)]
                st = clarabel.DefaultSettings()
                st.verbose = False
                st.presolve_enable = False                 # keeps the data-update path available
                st.tol_gap_abs = st.tol_gap_rel = self.tol
                st.tol_feas = self.tol
                solver = clarabel.DefaultSolver(Pm, q, A, b, cones, st)
                self._solver, self._key = solver, (nc, n)
            sol = solver.solve()
        except Exception as exc:
            self._solver = self._key = None
            return None, f"clarabel error: {exc}"
        status = str(sol.status)
        if "Solved" not in status:
            self._solver = self._key = None                # set up afresh next time
            return None, f"clarabel: {status}"
        U = np.asarray(sol.x, float)
        if not np.isfinite(U).all():
            return None, "clarabel: non-finite solution"
        U = np.clip(U, self.lb, self.ub)
        r = LT @ (c + G @ U)
        if not (r @ r <= 1.0):                            # never leave the certified set
            return None, f"clarabel: x_N outside the terminal set ({r @ r:.3g} > 1)"
        return U, "optimal"


def _secular(s, w, r2):
    """The multiplier mu >= 0 with t(mu) = sum_i w_i^2 / (1 + 2 mu s_i)^2 = r2 (s >= 0, t(0) > r2,
    t(inf) < r2): Newton on the concave increasing 1/sqrt(t(mu)) - 1/sqrt(r2) from mu = 0
    (monotone, no overshoot: the trust-region secular equation), in Python floats."""
    rr = 1.0 / math.sqrt(r2)
    mu = 0.0
    for _ in range(60):
        t = dt = 0.0
        for si, wi in zip(s, w):
            q = 1.0 / (1.0 + 2.0 * mu * si)
            a = wi * wi * q * q
            t += a
            dt -= 4.0 * si * a * q
        if t <= r2 * (1.0 + 1e-14) or dt >= 0.0:          # converged (from the left: t >= r2)
            return mu
        st = math.sqrt(t)
        step = (1.0 / st - rr) / (-0.5 * dt / (t * st))     # phi / phi' (phi < 0 < phi')
        if not (step < 0.0) or -step <= 1e-14 * mu:
            return mu - step
        mu -= step
    return mu


def terminal_active_set(H, g, lb, ub, W, L, c, G, r2, act, maxit=None, grid=24):
    """The QP with the terminal ellipsoid by a homotopy in its multiplier mu, exact for every
    active set: for fixed bounds (free variables F, the others at U_W) the stationarity of the
    Lagrangian 1/2 U'HU + g'U + mu (t(U) - r2), t(U) = x_N' W x_N, x_N = c + G U, gives

        x_N(mu) = (I + 2 mu S W)^-1 z0,   S = G_F H_FF^-1 G_F',   z0 = x_N(0),

    so with W = L L' and L'SL = V diag(s) V', t(mu) = sum w_i^2 / (1 + 2 mu s_i)^2 (w = V'L'z0),
    complementarity t(mu) = r2 is a scalar secular equation (:func:`_secular`), and
    U_F(mu) = -H_FF^-1 (g_F + H_FW U_W + 2 mu G_F' W x_N(mu)) and the bound multipliers are
    affine in q(mu) = 2 mu diag(1/(1 + 2 mu s)) w.  From the box QP's optimum at mu = 0 the
    path is followed: on [mu_k, mu*] the first mu where a free variable leaves the box or a
    bound multiplier changes sign is located on nested grids (``grid`` points, geometric on a
    wide bracket, four levels),
    the active set changes there, and so on until the secular root mu* of the current set
    satisfies every KKT condition (the optimum of the convex problem; checked here).

    Parameters
    ----------
    H, g : ndarray
        The QP (nv, nv), (nv,); H symmetric positive definite.
    lb, ub : ndarray
        Finite box bounds (nv,).
    W, L : ndarray
        The terminal set {x : x' W x <= r2}, W = L L' (n, n).
    c, G : ndarray
        x_N = c + G U: (n,), (n, nv).
    r2 : float
        The squared radius (target: t(U) = r2 (1 - 1e-10) when the set is active).
    act : ndarray
        The active set of the box QP's optimum (nv,): -1 lower, 0 free, +1 upper.
    maxit : int, optional
        Active-set changes before giving up (default 4 nv + 10).
    grid : int
        Grid points per level of the breakpoint search.

    Returns
    -------
    (U, mu, iterations) or (None, mu, iterations)
        None when no KKT point was reached (the caller falls back).
    """
    nv, n = len(g), len(c)
    maxit = 4 * nv + 10 if maxit is None else maxit
    act = np.array(act, np.int64)
    scale = 1.0 + float(np.abs(g).max()) + float(np.abs(H).max()) * float(np.max(np.maximum(np.abs(lb), np.abs(ub))))
    tolg = 1e-10 * scale
    tolx = 1e-10 * (1.0 + float(np.max(ub - lb)))
    target = r2 * (1.0 - 1e-10)
    LT = L.T
    LTinv = np.linalg.inv(LT)
    U = np.empty(nv)
    mu_k = 0.0
    frac = np.arange(1, grid + 1) / grid
    for it in range(1, maxit + 1):
        F = act == 0
        Wset = ~F
        np.copyto(U, np.where(act < 0, lb, np.where(act > 0, ub, 0.0)))
        cW = c + G @ U
        nf = int(F.sum())
        if nf == nv:                                         # no bound active (common)
            GF = G
            rhs = np.empty((nv, n + 1))
            rhs[:, :n] = G.T
            rhs[:, n] = g
            sol = spd_solve(H, rhs)
        elif nf:
            GF = G[:, F]
            rhs = np.empty((nf, n + 1))
            rhs[:, :n] = GF.T
            rhs[:, n] = g[F] + H[F] @ U
            sol = spd_solve(H[np.ix_(F, F)], rhs)
        if nf:
            if sol is None:
                return None, mu_k, it
            X, y = sol[:, :n], sol[:, n]
            S = GF @ X
            z0 = cW - GF @ y
        else:
            X, y = np.zeros((0, n)), np.zeros(0)
            S = np.zeros((n, n))
            z0 = cW
        s, V = np.linalg.eigh(LT @ S @ L)
        s = np.maximum(s, 0.0)
        w = V.T @ (LT @ z0)
        P = LTinv @ V                                        # x_N(mu) = P (d(mu) * w)
        M1 = X @ (W @ P)                                     # U_F = -y - M1 q
        a = g + H @ U                                        # grad = a - H[:, F] y + M2 q
        if nf:
            a -= H[:, F] @ y
        M2 = G.T @ (W @ P) - (H[:, F] @ M1 if nf else 0.0)
        tinf = float(np.sum(w[s <= 1e-13 * max(float(s.max()), 1e-300)] ** 2))
        if float(w @ w) <= target:
            mu_star = 0.0
        elif tinf < target:
            mu_star = _secular(s.tolist(), w.tolist(), target)
        else:
            mu_star = np.inf                                 # this set never reaches the ellipsoid

        def bad(mus):                                        # (nv, K) violations along mu
            q = (2.0 * mus) * w[:, None] / (1.0 + 2.0 * mus * s[:, None])
            out = np.zeros((nv, len(mus)), bool)
            if nf:
                UF = -y[:, None] - M1 @ q
                out[F] = (UF < lb[F, None] - tolx) | (UF > ub[F, None] + tolx)
            gr = a[:, None] + M2 @ q
            lo, hi = act < 0, act > 0
            out[lo] = gr[lo] < -tolg
            out[hi] = gr[hi] > tolg
            return out

        top = mu_star if np.isfinite(mu_star) else max(1e3 * (mu_k + 1.0), 1e12 * scale)
        b = bad(np.array([top]))[:, 0]
        if not b.any():
            if not np.isfinite(mu_star):
                return None, mu_k, it
            mu = mu_star                                     # the KKT point of this set
            q = 2.0 * mu * w / (1.0 + 2.0 * mu * s)
            if nf:
                U[F] = -y - M1 @ q
            np.clip(U, lb, ub, out=U)
            d = c + G @ U
            if float(d @ W @ d) <= r2:
                return U, mu, it
            return None, mu, it
        lo_mu, hi_mu = mu_k, top                             # the first breakpoint in (mu_k, top]
        for _ in range(4):
            if hi_mu > 100.0 * max(lo_mu, 1e-300):           # a wide bracket: geometric grid
                mus = np.geomspace(max(lo_mu, 1e-14 * hi_mu), hi_mu, grid)
            else:
                mus = lo_mu + (hi_mu - lo_mu) * frac
            B = bad(mus)
            j = int(np.argmax(B.any(axis=0)))
            if not B[:, j].any():
                break
            hi_mu = mus[j]
            lo_mu = mus[j - 1] if j else lo_mu
        flip = bad(np.array([hi_mu]))[:, 0]
        if not flip.any():
            return None, mu_k, it
        mu_k = hi_mu
        q = (2.0 * mu_k) * w / (1.0 + 2.0 * mu_k * s)
        Uk = U.copy()
        if nf:
            Uk[F] = -y - M1 @ q
        newly = flip & F
        act[newly & (Uk < lb)] = -1
        act[newly & (Uk >= lb)] = np.where(Uk[newly & (Uk >= lb)] > ub[newly & (Uk >= lb)], 1, -1)
        act[flip & Wset] = 0
    return None, mu_k, maxit


def terminal_qp(H, g, W, c, G, r2, box_solve, maxit=100, t_tol=1e-8, mu_tol=1e-9, box=None):
    """The QP with the terminal ellipsoid without a conic solver.

    min 1/2 U'HU + g'U s.t. the box (and the linear rows
    of ``box_solve``) and t(U) = (c + G U)' W (c + G U) <= r2: the
    numpy twin of lpvcert.runtime._numba._soc_qp.  The optimum minimizes the Lagrangian
    1/2 U'(H + 2 mu K)U + (g + 2 mu kc)'U (K = G'WG, kc = G'Wc) over the box at the multiplier
    mu >= 0 where t = r2 (complementarity); mu by safeguarded Newton on 1/sqrt(t(mu)) - 1/sqrt(r2)
    with dt/dmu = -4 v_F' (H_mu)_FF^-1 v_F, v = G'W x_N, F the free variables (bisection when
    the step leaves the bracket).  ``box_solve(Hm, gm) -> (U, free mask or None, status)``
    (warm-started by the caller).  Returns (U, mu, status); U None on failure; a returned U
    satisfies t(U) <= r2.  Stops at the first feasible t >= r2 (1 - t_tol) or when the bracket
    of mu is narrower than mu_tol * mu: the box QPs of an ill-conditioned H + 2 mu K (cond ~1e8
    on the ADIP) give t only to ~1e-8, so a tighter window only bisects on rounding noise.

    ``box`` = (lb, ub, U0), the finite box and the box QP's optimum without the ellipsoid (no
    linear rows): then :func:`terminal_active_set` (the exact homotopy in mu, no box-QP
    solves) runs first and this search only when it does not reach a KKT point.

    Parameters
    ----------
    H, g, W, c, G, r2 : ndarray, float
        The problem above.
    box_solve : callable
        (Hm, gm) -> (U, free mask or None, status), the box QP (warm-started by the caller).
    maxit, t_tol, mu_tol : int, float
        Limits of the search.
    box : tuple or None
        (lb, ub, U0) for :func:`terminal_active_set` first.

    Returns
    -------
    (U, mu, status)
        U None on failure; a returned U satisfies t(U) <= r2.
    """
    if box is not None:
        lb, ub, U0 = box
        if np.isfinite(lb).all() and np.isfinite(ub).all() and U0 is not None:
            tol = 1e-9 * (1.0 + float(np.max(ub - lb)))
            act = np.where(U0 >= ub - tol, 1, np.where(U0 <= lb + tol, -1, 0))
            try:
                U, mu, _ = terminal_active_set(H, g, lb, ub, W, np.linalg.cholesky(0.5 * (W + W.T)), c, G, r2, act)
            except np.linalg.LinAlgError:
                U = None
            if U is not None:
                return U, mu, "optimal"
    Wc = W @ c
    WG = W @ G
    K = G.T @ WG
    K = 0.5 * (K + K.T)
    kc = G.T @ Wc
    ct = float(c @ Wc)
    hmax, kmax = float(np.max(np.abs(np.diag(H)))), float(np.max(np.abs(np.diag(K))))
    if not (np.isfinite(hmax) and np.isfinite(kmax) and kmax > 0.0):
        return None, 0.0, "terminal set: degenerate G'WG"
    mu0 = 1e-6 * max(hmax, 1e-300) / kmax
    rr = np.sqrt(r2)

    def at(mu):
        Hm = H + (2.0 * mu) * K
        U, free, status = box_solve(Hm, g + (2.0 * mu) * kc)
        if U is None:
            return None, None, None, status
        dN = c + G @ U
        WdN = W @ dN
        t = float(dN @ WdN)
        v = G.T @ WdN                                  # = K U + kc
        dt = np.nan
        if free is not None:
            if free.any():
                try:
                    Lc = np.linalg.cholesky(Hm[np.ix_(free, free)])
                    y = np.linalg.solve(Lc, v[free])
                    dt = -4.0 * float(y @ y)
                except np.linalg.LinAlgError:
                    dt = np.nan
            else:
                dt = 0.0
        return U, t, dt, status

    mu = lo = 0.0
    hi, best = np.inf, None
    U, t, dt, status = at(0.0)
    if U is None:
        return None, 0.0, status
    if t <= r2:
        return U, 0.0, "optimal"
    for _ in range(maxit):
        cand = np.nan
        if dt < 0.0 and t > 0.0:
            st = np.sqrt(t)
            cand = mu - (1.0 / st - 1.0 / rr) / (-0.5 * dt / (t * st))
        if best is not None:
            if not (lo < cand < hi):
                cand = 0.5 * (lo + hi)
        elif not (cand > lo and np.isfinite(cand)):
            cand = max(4.0 * lo, mu0)
        mu = cand
        U, t, dt, status = at(mu)
        if U is None:
            return None, mu, status
        if t <= r2:
            hi, best = mu, U
            if t >= r2 * (1.0 - t_tol):              # (at the rounding floor of t)
                break
        else:
            lo = mu
        if best is not None and hi - lo <= mu_tol * hi:
            break
        if best is None and mu > 1e30 * mu0:
            return None, mu, "terminal set: no input sequence reaches it"
    if best is None:
        return None, mu, "terminal set: multiplier search did not converge"
    return best, hi, "optimal"
