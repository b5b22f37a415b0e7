"""A direct, vectorized conic backend for large gridded LMI problems.

cvxpy's compilation of thousands of small LMIs dominates the solve time (about 85% on a 5x5
ADIP grid with rate pairs).  Here every LMI family is given as a numpy function that is affine
in the decision vector z and vectorized over the grid points; its coefficients are extracted by
evaluating it at z = 0 and at the unit vectors (of the blocks it ``uses``), and the whole
problem goes to Clarabel's native API at once (SCS as fallback, through scipy-sparse data as
well).

Conventions: Clarabel solves  min c'z  s.t.  A z + s = b,  s in K; a PSD constraint M(z) >= 0
enters as s = svec(M(z)) with the upper triangle in column-major order and off-diagonal entries
scaled by sqrt(2).  Exponential cones K_exp = cl{(x, y, w) : y > 0, y exp(x/y) <= w} (Clarabel's
and SCS's order) encode log det (Remark 3.4's determinant maximization) exactly:

    log det Z >= t  <=>  exists lower-triangular D:  [Z, D; D', Diag(D)] >= 0,
                         u_i <= log D_ii  ((u_i, 1, D_ii) in K_exp),  sum_i u_i >= t

(Schur: Z >= D Diag(D)^-1 D', whose determinant is prod D_ii; equality with D = L Diag(d) for
Z = L Diag(d) L').

Equilibration (``solve(equilibrate=True)``).  Before the solver sees the data, every cone block
is rescaled by a transformation that leaves the feasible set exactly as it is: a PSD block
M(z) >= 0 by a congruence D M(z) D with a positive diagonal D (Sylvester's law of inertia: D M D
>= 0 iff M >= 0), a scalar inequality by a positive factor, an exponential cone by one positive
factor for its three rows (K_exp is a cone), and the variables by z = E z' with a positive
diagonal E (a change of variables; the solution is mapped back).  Ruiz-style iterations drive
the largest coefficient of every matrix row and every variable's column towards 1.  Clarabel
itself can only scale a PSD block uniformly; the congruence balances inside the block.  Only
the solver's stopping tests see the new scaling; residuals are re-checked in the original data.

Numerical trouble.  When an attempt ends other than "optimal", or "optimal" with a poor residual
in the original data, :meth:`ConicProblem.conditioning` says in one line what is likely wrong
(the coefficient span per LMI family, the model's norms and weights and its worst frozen pair
when the caller gave them with :meth:`ConicProblem.describe`, and what to change) before the
next solver is tried.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sps


# ConicProblem.solve's default (see "Equilibration" above): "retry" solves the data as written
# first and the equilibrated data only when that fails.  Measured: equilibrated first, an
# unstabilizable plant's infeasible LMIs (Corollary 3.1, tests/test_synthesis_ss.py) pass
# Clarabel's tolerances; as a retry it rescues Theorem 3.2's step 1 on Example 3.2 with x1 in
# units 1e4 smaller; on the ADIP's terminal region problem (3.13) it does not remove Clarabel's
# failure (the coordinates of theorem_3_2._region_native do).
EQUILIBRATE = "retry"

# ------------------------------------------------------------------------------ vocabulary
SOLVER_NAMES = {"CLARABEL": "Clarabel", "SCS": "SCS"}


def explain(name, status):
    """A solver's failure in lpvcert's words.

    Parameters
    ----------
    name : str
        Solver name ("CLARABEL", "SCS", ...).
    status : str
        The status the attempt ended with (lpvcert's names: "optimal", "infeasible", ...,
        "solver error: ...").

    Returns
    -------
    str
        One phrase naming the solver and what happened (never the solver's own hints, which
        name flags lpvcert sets).
    """
    s = str(status)
    if s.startswith("solver error"):
        why = "stopped without an answer (numerical trouble: badly scaled or nearly infeasible LMIs)"
    elif "inaccurate" in s:
        why = "returned only an inaccurate point"
    elif "infeasible" in s:
        why = "reports the LMIs infeasible"
    elif "unbounded" in s:
        why = "reports the problem unbounded (the objective has no minimizer here)"
    elif "max_iter" in s or "iteration" in s:
        why = "stopped at its iteration limit"
    else:
        why = f"ended with status {s[:60]}"
    return f"{SOLVER_NAMES.get(name, name)} {why}"


def fallback_notice(name, status, next_name):
    """The line shown when one solver fails and the next is tried.

    Parameters
    ----------
    name : str
        The solver that failed.
    status : str
        Its final status.
    next_name : str
        What is tried next (a solver name or e.g. "the cvxpy path").

    Returns
    -------
    str
        "<solver> <what happened>; trying <next>" (SCS flagged as the slow one).
    """
    slow = " (slower: minutes on large grids)" if next_name == "SCS" else ""
    return f"{explain(name, status)}; trying {SOLVER_NAMES.get(next_name, next_name)}{slow}"


# ------------------------------------------------------------------------------ variables
class Layout:
    """Named blocks of the decision vector z.

    Blocks are symmetric matrices (stored by their upper triangle), lower-triangular matrices
    (by their lower triangle; optionally a stack of ``count`` of them), full matrices and
    scalars.
    """

    def __init__(self):
        self.blocks = {}     # name -> (offset, kind, shape)
        self.size = 0

    def sym(self, name, n):
        """Reserve a symmetric n x n block; returns its name."""
        self.blocks[name] = (self.size, "sym", (n, n))
        self.size += n * (n + 1) // 2
        return name

    def lower(self, name, n, count=None):
        """Reserve a lower-triangular block.

        Parameters
        ----------
        name : str
            Block name.
        n : int
            Matrix size.
        count : int, optional
            A stack of ``count`` matrices (shape (count, n, n)) instead of one.

        Returns
        -------
        str
            ``name``.
        """
        shape = (n, n) if count is None else (int(count), n, n)
        self.blocks[name] = (self.size, "lower", shape)
        self.size += (1 if count is None else int(count)) * n * (n + 1) // 2
        return name

    def full(self, name, shape):
        """Reserve a full block of the given shape; returns its name."""
        self.blocks[name] = (self.size, "full", tuple(shape))
        self.size += int(np.prod(shape))
        return name

    def scalar(self, name):
        """Reserve one scalar; returns its name."""
        self.blocks[name] = (self.size, "scalar", ())
        self.size += 1
        return name

    def logdet(self, name, n, count):
        """Reserve the auxiliary variables of log det bounds (module doc).

        Parameters
        ----------
        name : str
            The name later given to :meth:`ConicProblem.add_logdet`.
        n : int
            Size of the matrices bounded.
        count : int
            How many matrices.

        Returns
        -------
        str
            ``name`` (blocks ``name:D``, a stack of lower-triangular D, and ``name:u``, the
            (count, n) logarithms).
        """
        self.lower(f"{name}:D", n, count)
        self.full(f"{name}:u", (int(count), n))
        return name

    def index(self, name):
        """Offset of block ``name`` in z."""
        return self.blocks[name][0]

    def columns(self, names=None):
        """Indices of z in some blocks.

        Parameters
        ----------
        names : list of str, optional
            Block names (all blocks when None).

        Returns
        -------
        ndarray
            Sorted indices into z.
        """
        if names is None:
            return np.arange(self.size)
        out = []
        for name in names:
            off, kind, shape = self.blocks[name]
            out.append(np.arange(off, off + _block_size(kind, shape)))
        return np.unique(np.concatenate(out)) if out else np.zeros(0, int)

    def unpack(self, z):
        """z (..., size) -> dict name -> array (..., *shape); works on batches of z."""
        z = np.asarray(z, float)
        out = {}
        for name, (off, kind, shape) in self.blocks.items():
            if kind == "scalar":
                out[name] = z[..., off]
            elif kind == "full":
                out[name] = z[..., off:off + int(np.prod(shape))].reshape(z.shape[:-1] + shape)
            else:
                n = shape[-1]
                stack = shape[:-2]
                T = n * (n + 1) // 2
                cnt = int(np.prod(stack)) if stack else 1
                vals = z[..., off:off + cnt * T].reshape(z.shape[:-1] + stack + (T,))
                M = np.zeros(z.shape[:-1] + stack + (n, n))
                if kind == "sym":
                    iu = np.triu_indices(n)
                    M[..., iu[0], iu[1]] = vals
                    M[..., iu[1], iu[0]] = vals
                else:
                    il = np.tril_indices(n)
                    M[..., il[0], il[1]] = vals
                out[name] = M
        return out


def _block_size(kind, shape):
    if kind == "scalar":
        return 1
    if kind == "full":
        return int(np.prod(shape))
    n = shape[-1]
    return int(np.prod(shape[:-2])) * n * (n + 1) // 2 if len(shape) > 2 else n * (n + 1) // 2


def svec_index(d):
    """Row/column indices and scale of Clarabel's svec (upper triangle, column-major)."""
    rows, cols = [], []
    for j in range(d):
        for i in range(j + 1):
            rows.append(i)
            cols.append(j)
    rows, cols = np.array(rows, int), np.array(cols, int)
    scale = np.where(rows == cols, 1.0, np.sqrt(2.0))
    return rows, cols, scale


def svec(M):
    """(..., d, d) -> (..., d(d+1)/2) in Clarabel's convention."""
    r, c, s = svec_index(M.shape[-1])
    return M[..., r, c] * s


# ------------------------------------------------------------------------------ families
@dataclass
class Family:
    """One named family of constraints, one per grid point (or rate pair, or bound).

    ``kind`` "psd": matrices >= margin I; "nonneg": scalars >= margin; "exp": rows (x, y, w) in
    the exponential cone.  ``H`` is the value at z = 0, ``G`` the coefficient of z (rows in svec
    order for "psd").  ``relax``: the slack-relaxed diagnosis may relax it.
    """

    name: str
    kind: str
    H: np.ndarray            # value at z = 0: (P, d, d), (P,) or (P, 3)
    G: sps.csr_matrix        # (P*T, nz) coefficient of z in svec(M) (or in the scalar / rows)
    where: list
    margin: float = 0.0
    dim: int = 1
    relax: bool = True

    @property
    def count(self):
        """Number of constraints in the family."""
        return self.H.shape[0]

    @property
    def rows_per_item(self):
        """Rows of the conic data per constraint."""
        return {"psd": self.dim * (self.dim + 1) // 2, "exp": 3}.get(self.kind, 1)


def _extract(fn, layout, uses=None):
    """Coefficients of an affine vectorized function fn(dict) -> (P, ...) array: its value at
    z = 0 and, for every variable of the blocks ``uses`` (all when None), the change at the
    unit vector.  Returns (H, [(v, column values)])."""
    nz = layout.size
    H = np.asarray(fn(layout.unpack(np.zeros(nz))), float)
    cols = []
    for v in layout.columns(uses):
        e = np.zeros(nz)
        e[v] = 1.0
        cols.append((int(v), np.asarray(fn(layout.unpack(e)), float) - H))
    return H, cols


def _sparse_columns(cols, vectorize, nrows, nz):
    data = []
    for v, Gv in cols:
        g = vectorize(Gv).reshape(-1)
        nzr = np.nonzero(np.abs(g) > 0)[0]
        data.append((nzr, np.full(nzr.size, v), g[nzr]))
    return _coo(data, (nrows, nz))


class ConicProblem:
    """min c'z subject to families of gridded LMIs, scalar inequalities and exponential cones.

    Parameters
    ----------
    layout : Layout
        The decision vector's blocks (fixed before families are added).
    """

    def __init__(self, layout: Layout):
        self.layout = layout
        self.families: list[Family] = []
        self.c = np.zeros(layout.size)
        self.c0 = 0.0
        self.context = {}

    def add_psd(self, name, fn, where, margin=0.0, uses=None, relax=True):
        """Add a family of LMIs fn(z)_p >= margin I.

        Parameters
        ----------
        name : str
            Family name (named by diagnoses).
        fn : callable
            values dict -> (P, d, d) symmetric matrices, affine in z.
        where : list
            One description per matrix (e.g. {"rho": [...]}).
        margin : float
            Required margin.
        uses : list of str, optional
            The blocks fn depends on (None: all; fewer blocks, faster extraction).
        relax : bool
            The slack-relaxed diagnosis may relax this family.

        Returns
        -------
        Family
            The family added.
        """
        H, cols = _extract(fn, self.layout, uses)
        P, d, _ = H.shape
        T = d * (d + 1) // 2
        G = _sparse_columns(cols, lambda M: svec(0.5 * (M + np.swapaxes(M, 1, 2))), P * T, self.layout.size)
        self.families.append(Family(name, "psd", H, G, list(where), margin, d, relax))
        return self.families[-1]

    def add_nonneg(self, name, fn, where, margin=0.0, uses=None, relax=True):
        """Add a family of scalar inequalities fn(z)_p >= margin.

        Parameters
        ----------
        name, where, margin, uses, relax
            As in :meth:`add_psd`.
        fn : callable
            values dict -> (P,), affine in z.

        Returns
        -------
        Family
            The family added.
        """
        H, cols = _extract(fn, self.layout, uses)
        H = H.reshape(-1)
        G = _sparse_columns(cols, np.asarray, H.size, self.layout.size)
        self.families.append(Family(name, "nonneg", H, G, list(where), margin, 1, relax))
        return self.families[-1]

    def add_exp(self, name, fn, where, uses=None):
        """Add exponential-cone constraints: every row (x, y, w) of fn(z) in K_exp.

        Parameters
        ----------
        name, where, uses
            As in :meth:`add_psd`.
        fn : callable
            values dict -> (P, 3), affine in z; K_exp = cl{y exp(x/y) <= w, y > 0}.

        Returns
        -------
        Family
            The family added (never relaxed by the diagnosis).
        """
        H, cols = _extract(fn, self.layout, uses)
        H = H.reshape(-1, 3)
        G = _sparse_columns(cols, np.asarray, H.size, self.layout.size)
        self.families.append(Family(name, "exp", H, G, list(where), 0.0, 3, False))
        return self.families[-1]

    def add_logdet(self, name, fn, bound, where, uses=None):
        """log det fn(v)_p >= bound(v)_p for every p (Remark 3.4's determinant maximization),
        encoded exactly with the auxiliary block ``name`` reserved by :meth:`Layout.logdet`.

        Parameters
        ----------
        name : str
            The name given to ``Layout.logdet``.
        fn : callable
            values dict -> (P, n, n) symmetric matrices, affine in z.
        bound : callable
            values dict -> (P,) lower bounds, affine in z.
        where : list
            One description per matrix.
        uses : list of str, optional
            The blocks fn and bound depend on (the auxiliary blocks are added).

        Returns
        -------
        list of Family
            The PSD, exponential-cone and scalar families of the encoding.
        """
        Dn, un = f"{name}:D", f"{name}:u"
        n = self.layout.blocks[Dn][2][-1]
        use = None if uses is None else list(uses) + [Dn, un]
        T = lambda M: np.swapaxes(M, -1, -2)  # noqa: E731
        diag = lambda D: np.einsum("pii->pi", D)  # noqa: E731

        def block(v):               # [Z, D; D', Diag(D)] >= 0
            D = v[Dn]
            return np.block([[fn(v), D], [T(D), np.einsum("pi,ij->pij", diag(D), np.eye(n))]])

        def cones(v):               # (u_pi, 1, D_p,ii) in K_exp: u_pi <= log D_p,ii
            u, d = v[un], diag(v[Dn])
            return np.stack([u.reshape(-1), np.ones(u.size), d.reshape(-1)], axis=1)

        wexp = [{**w, "eigen_factor": i} for w in where for i in range(n)]
        return [self.add_psd(f"{name} (log det block)", block, where, uses=use, relax=False),
                self.add_exp(f"{name} (log det cones)", cones, wexp, uses=[Dn, un]),
                self.add_nonneg(f"{name} (log det bound)", lambda v: v[un].sum(axis=1) - bound(v), where,
                                uses=use, relax=False)]

    def set_objective(self, fn, uses=None):
        """Set the objective (minimized).

        Parameters
        ----------
        fn : callable
            values dict -> scalar, affine in z.
        uses : list of str, optional
            The blocks fn depends on.

        Returns
        -------
        None
        """
        H, cols = _extract(lambda v: np.atleast_1d(fn(v)), self.layout, uses)
        self.c = np.zeros(self.layout.size)
        for v, cv in cols:
            self.c[v] = float(np.asarray(cv).reshape(-1)[0])
        self.c0 = float(np.asarray(H).reshape(-1)[0])

    def describe(self, **context):
        """Give the conditioning diagnosis the problem's origin (not used by the solve).

        Parameters
        ----------
        **context
            ``model`` (state-space model), ``points`` (grid), ``weights`` (objective weights by
            name), ``state_scale`` (the coordinates' scaling already applied).

        Returns
        -------
        None
        """
        self.context.update(context)

    # ---------------------------------------------------------------- assembly and solve
    def _assemble(self, slack=False):
        """Clarabel data (c, A, b, cones) with rows ordered nonneg, PSD, exp, and per row the
        two equilibration groups it belongs to.  With slack: one extra variable per relaxable
        LMI (and scalar inequality), s_p >= 0 added to its diagonal, objective sum of slacks."""
        nz = self.layout.size
        relaxed = [f for f in self.families if slack and f.relax and f.kind != "exp"]
        n_slack = sum(f.count for f in relaxed)
        total = nz + n_slack
        soff = {}
        off = nz
        for f in relaxed:
            soff[id(f)] = off
            off += f.count
        parts = {"nonneg": [], "psd": [], "exp": []}
        psd_dims, ngroup = [], [0]

        def groups(count, each):
            g = ngroup[0] + np.arange(count * each)
            ngroup[0] += count * each
            return g

        for f in self.families:
            P, R = f.count, f.rows_per_item
            A = sps.hstack([-f.G, sps.csr_matrix((P * R, total - nz))]).tocsr() if total > nz else -f.G.tocsr()
            if f.kind == "psd":
                d = f.dim
                r, c, s = svec_index(d)
                b = (svec(0.5 * (f.H + np.swapaxes(f.H, 1, 2))) - f.margin * (r == c)).reshape(-1)
                g = groups(P, d).reshape(P, d)
                g1, g2 = g[:, r].reshape(-1), g[:, c].reshape(-1)
                if id(f) in soff:
                    rows = (np.arange(P)[:, None] * R + np.nonzero(r == c)[0][None, :]).reshape(-1)
                    cols = np.repeat(soff[id(f)] + np.arange(P), d)
                    A = A + sps.csr_matrix((-np.ones(rows.size), (rows, cols)), shape=A.shape)
                psd_dims += [d] * P
            elif f.kind == "exp":
                b = f.H.reshape(-1)
                g1 = g2 = np.repeat(groups(P, 1), 3)
            else:
                b = f.H - f.margin
                g1 = g2 = groups(P, 1)
                if id(f) in soff:
                    A = A + sps.csr_matrix((-np.ones(P), (np.arange(P), soff[id(f)] + np.arange(P))), shape=A.shape)
            parts[f.kind].append((A, b, g1, g2))
        if n_slack:                  # the slacks themselves are nonnegative
            parts["nonneg"].append((sps.hstack([sps.csr_matrix((n_slack, nz)), -sps.eye(n_slack)]).tocsr(),
                                    np.zeros(n_slack), *(2 * [groups(n_slack, 1)])))
        rows = parts["nonneg"] + parts["psd"] + parts["exp"]
        A = sps.vstack([p[0] for p in rows]).tocsc() if rows else sps.csc_matrix((0, total))
        cat = lambda k, dt: np.concatenate([p[k] for p in rows]).astype(dt) if rows else np.zeros(0, dt)  # noqa: E731
        c = np.concatenate([np.zeros(nz), np.ones(n_slack)]) if slack else self.c.copy()
        return {"c": c, "A": A, "b": cat(1, float), "g1": cat(2, int), "g2": cat(3, int), "ngroups": ngroup[0],
                "n_nonneg": sum(p[0].shape[0] for p in parts["nonneg"]), "psd_dims": psd_dims,
                "n_exp": sum(p[0].shape[0] // 3 for p in parts["exp"])}

    def solve(self, solver="CLARABEL", slack=False, verbose=False, max_iter=400, fallback=True, say=None,
              equilibrate=None, stop_on_infeasible=False, residual_tol=1e-6):
        """Solve with ``solver``, then (``fallback``) the other one.

        Parameters
        ----------
        solver : {"CLARABEL", "SCS"}
            The first solver.
        slack : bool
            Solve the slack-relaxed problem (diagnosis of infeasibility).
        verbose : bool
            The solvers' own output.
        max_iter : int
            Clarabel's iteration limit.
        fallback : bool
            Try the other solver when ``solver`` fails (False: ``solver`` only).
        say : callable, optional
            Receives the fallback notice and the conditioning line (one line each).
        equilibrate : bool or "retry", optional
            Rescale by the exact congruences of the module doc: True before the first
            solve, "retry" when the first solver fails on the data as written (then once more,
            equilibrated, before the next solver), False never (default: the module's
            EQUILIBRATE).
        stop_on_infeasible : bool
            Do not try the next solver after a clean "infeasible".
        residual_tol : float
            Relative violation in the original data above which an "optimal" point counts as
            a poor residual (diagnosed, still returned).

        Returns
        -------
        z : ndarray or None
            The solution (original variables), None when no solver found one.
        info : dict
            name, version, status, time_s, iterations, assembly_time_s, attempts (each with its
            residual and, when diagnosed, its conditioning line), size, equilibration.
        """
        t0 = time.perf_counter()
        data = self._assemble(slack=slack)
        mode = EQUILIBRATE if equilibrate is None else equilibrate
        raw = (data["c"], data["A"], data["b"], np.ones(data["A"].shape[1]))
        eqd = {}

        def scaled():                 # the equilibrated data, computed once when first needed
            if not eqd:
                c, A, b = raw[:3]
                f, e = _equilibrate(A, b, data["g1"], data["g2"], data["ngroups"])
                As = sps.diags(f) @ A @ sps.diags(e)
                eqd.update(data=(e * c, As.tocsc(), f * b, e), span={"span_before": _span(A), "span_after": _span(As)})
            return eqd["data"]
        t_asm = time.perf_counter() - t0
        names = [solver] + ([s for s in ("CLARABEL", "SCS") if s != solver] if fallback else [])
        # (solver, equilibrated?): "retry" re-runs the first solver on the equilibrated data when
        # it fails on the data as written (not after a clean infeasibility, which stands)
        plan = ([(names[0], True)] + [(n, False) for n in names[1:]] if mode is True else
                [(n, False) for n in names] if not mode or not data["A"].nnz else
                [(names[0], False), (names[0], True)] + [(n, False) for n in names[1:]])
        attempts, z = [], None
        for i, (name, use_eq) in enumerate(plan):
            if attempts and use_eq and attempts[-1]["status"] == "infeasible":
                continue
            if attempts and say is not None:
                nxt = f"{SOLVER_NAMES.get(name, name)} on the equilibrated data" if use_eq else name
                say("  " + fallback_notice(attempts[-1]["name"], attempts[-1]["status"], nxt))
            t1 = time.perf_counter()
            try:
                c, A, b, e = scaled() if use_eq else raw
                zs, status, iters = (_solve_clarabel if name == "CLARABEL" else _solve_scs)(
                    c, A.tocsc(), b, data, verbose, max_iter)
            except Exception as exc:  # a solver crash is reported, then the fallback is tried
                zs, status, iters, e = None, f"solver error: {str(exc)[:200]}", None, raw[3]
            z = None if zs is None else e * zs
            att = {"name": name, "status": status, "time_s": time.perf_counter() - t1, "iterations": iters,
                   "equilibrated": bool(use_eq)}
            if z is not None and not slack:
                att["residual"] = self.residual(z)
            attempts.append(att)
            poor = att.get("residual", 0.0) > residual_tol
            accepted = status in ("optimal", "optimal_inaccurate")
            if status != "optimal" or poor:
                # kept with the attempt; shown before the next solver, or for a poor accepted point
                att["conditioning"] = self.conditioning(status, att.get("residual"), eqd.get("span"))
                if say is not None and (poor or not accepted):
                    say("  " + att["conditioning"])
            if status in ("optimal", "optimal_inaccurate"):
                break
            if stop_on_infeasible and status == "infeasible":
                break
        eq = eqd.get("span")
        A = raw[1]
        last = attempts[-1]
        info = {"name": last["name"], "version": _version(last["name"]), "status": last["status"],
                "time_s": sum(a["time_s"] for a in attempts), "iterations": last["iterations"],
                "assembly_time_s": t_asm, "attempts": attempts, "equilibration": eq,
                "size": {"variables": int(A.shape[1]), "rows": int(A.shape[0]), "lmis": len(data["psd_dims"]),
                         "scalar_inequalities": int(data["n_nonneg"]), "exp_cones": int(data["n_exp"])}}
        if z is not None and slack:
            nz = self.layout.size
            info["slacks"] = z[nz:]
            z = z[:nz]
        return z, info

    def values(self, z):
        """The blocks of z by name."""
        return self.layout.unpack(z)

    def _matrices(self, f, z):
        """Values of a PSD family at z: (P, d, d)."""
        d = f.dim
        T = d * (d + 1) // 2
        sv = svec(0.5 * (f.H + np.swapaxes(f.H, 1, 2))) + (f.G @ z).reshape(f.count, T)
        r, c, s = svec_index(d)
        M = np.zeros((f.count, d, d))
        M[:, r, c] = sv / s
        M[:, c, r] = sv / s
        return M

    def margins(self, z):
        """Margins of every constraint at z.

        Parameters
        ----------
        z : ndarray
            A point.

        Returns
        -------
        dict
            {family: (P,)}: lambda_min minus the margin for LMIs, value minus the margin for
            scalars, w - y exp(x/y) for exponential cones (-inf when y <= 0).
        """
        out = {}
        for f in self.families:
            if f.kind == "nonneg":
                out[f.name] = f.H + (f.G @ z) - f.margin
            elif f.kind == "exp":
                x, y, w = (f.H.reshape(-1) + f.G @ z).reshape(-1, 3).T
                with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                    out[f.name] = np.where(y > 0, w - y * np.exp(np.minimum(x / np.where(y > 0, y, 1.0), 700.0)),
                                           -np.inf)
            else:
                out[f.name] = np.linalg.eigvalsh(self._matrices(f, z))[:, 0] - f.margin
        return out

    def residual(self, z):
        """Largest relative violation of the constraints at z, in the original data.

        Parameters
        ----------
        z : ndarray
            A point (original variables).

        Returns
        -------
        float
            max over constraints of: for an LMI max(0, -(lambda_min - margin)) /
            max(1, |lambda|max), for a scalar its violation / max(1, |value|), for an
            exponential cone the violation of y exp(x/y) <= w over max(1, |w|).
        """
        worst = 0.0
        for f in self.families:
            if f.kind == "psd":
                ev = np.linalg.eigvalsh(self._matrices(f, z))
                viol = np.maximum(0.0, -(ev[:, 0] - f.margin)) / np.maximum(1.0, np.abs(ev).max(axis=1))
            elif f.kind == "nonneg":
                val = f.H + (f.G @ z)
                viol = np.maximum(0.0, -(val - f.margin)) / np.maximum(1.0, np.abs(val))
            else:
                x, y, w = (f.H.reshape(-1) + f.G @ z).reshape(-1, 3).T
                with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
                    g = np.where(y > 1e-300, y * np.exp(np.minimum(x / np.maximum(y, 1e-300), 700.0)), 0.0)
                viol = np.maximum(0.0, g - w) / np.maximum(1.0, np.abs(w))
            if viol.size:
                worst = max(worst, float(np.nanmax(viol)) if np.all(np.isfinite(viol)) else np.inf)
        return worst

    # ---------------------------------------------------------------- diagnosis
    def coefficient_spans(self):
        """The data's scaling per family.

        Returns
        -------
        dict
            {family name: (smallest, largest) nonzero |coefficient| of z and of the constant
            term}.
        """
        out = {}
        for f in self.families:
            vals = np.abs(np.concatenate([f.G.data, np.asarray(f.H, float).reshape(-1)]))
            vals = vals[vals > 0]
            if vals.size:
                out[f.name] = (float(vals.min()), float(vals.max()))
        return out

    def conditioning(self, status, residual=None, equilibration=None):
        """One line: what the data's scaling says about a failed or poor attempt.

        Parameters
        ----------
        status : str
            The attempt's status.
        residual : float, optional
            Its relative residual in the original data.
        equilibration : dict, optional
            ``span_before``/``span_after`` of the equilibrated data.

        Returns
        -------
        str
            "numerical trouble (...): <coefficient spans>; <model numbers>; likely cause: ...;
            try: ..." on one line.
        """
        what = status if residual is None or residual <= 0 else f"{status}, residual {residual:.1e}"
        spans = self.coefficient_spans()
        parts, causes, fixes = [], [], []
        if spans:
            name, (lo, hi) = max(spans.items(), key=lambda kv: kv[1][1] / kv[1][0])
            parts.append(f"LMI coefficients span {hi / lo:.0e} in '{name}' ({lo:.1e}..{hi:.1e})")
            if equilibration:
                parts[-1] += f", whole problem {equilibration['span_before']:.0e} ({equilibration['span_after']:.0e} equilibrated)"
            if hi / lo > 1e8:
                causes.append("LMI data spanning many decades")
                fixes.append("rescale the states/inputs so the data span fewer decades")
        ctx = self.context
        if ctx.get("model") is not None:
            mc = model_conditioning(ctx["model"], ctx.get("points"))
            parts.append(f"|A| <= {mc['A_norm']:.2g}, |B| <= {mc['B_norm']:.2g}, Q/R eigenvalues span "
                         f"{mc['weight_span']:.0e}")
            ratio, big, small = mc["state_imbalance"]
            if ratio > 1e3:
                parts.append(f"state scaling: {big} is ~{ratio:.0e} times out of scale with {small}")
                causes.insert(0, f"the states' units ({big} vs {small}: {ratio:.0e})")
                fixes.insert(0, f"rescale {big} (measure it in units ~{ratio:.0e} times larger) or {small}")
            if mc["stab_margin"] is not None:
                parts.append(f"worst frozen pair at rho = {_fmt(mc['stab_at'])}: stabilizability margin "
                             f"{mc['stab_margin']:.1e}")
                if mc["stab_margin"] < 1e-6:
                    causes.append(f"a nearly unstabilizable frozen pair at rho = {_fmt(mc['stab_at'])}")
                    fixes.append("shrink the parameter box away from it")
            if mc["weight_span"] > 1e8:
                causes.append("Q/R weights spanning many decades")
                fixes.append("change the weights Q, R")
        w = ctx.get("weights")
        if w:
            parts.append("objective weights " + ", ".join(f"{k} = {v:.3g}" for k, v in w.items()))
            vals = [abs(float(v)) for v in w.values() if float(v) != 0]
            if len(vals) > 1 and max(vals) / min(vals) > 1e6:
                causes.append("objective weights spanning many decades")
                fixes.append("change the objective weights")
        if ctx.get("state_scale") is not None:
            tx = np.asarray(ctx["state_scale"], float)
            if tx.size and tx.min() > 0:
                parts.append(f"lpvcert's state scaling spans {tx.max() / tx.min():.1e}")
        if not causes:
            causes.append("no bad scaling found: the LMIs are likely nearly infeasible (tight bounds, margins "
                          "or rate set)")
            fixes.append("loosen the bounds, shrink the parameter box or rate set, or change the objective weights")
        return (f"numerical trouble ({what}): " + "; ".join(parts) + "; likely cause: " + ", ".join(causes)
                + "; try: " + ", or ".join(fixes))


def _fmt(v):
    return "[" + ", ".join(f"{float(x):.3g}" for x in np.atleast_1d(v)) + "]"


def model_conditioning(model, points=None):
    """Scaling numbers of a state-space model on a grid (for the conditioning line).

    Parameters
    ----------
    model : StateSpaceModel
        The model (its A(rho), B(rho), Q, R).
    points : array_like, optional
        Grid points (K, n_rho); the box centre when None.

    Returns
    -------
    dict
        ``A_norm``, ``B_norm`` (largest spectral norms), ``weight_span`` (largest over smallest
        nonzero eigenvalue of Q and R together), ``state_imbalance`` (ratio, larger state,
        smaller state) from a diagonal balancing of A at the middle point, ``stab_margin`` (the
        smallest PBH margin sigma_min([A - lambda I, B]) / max(1, |[A, B]|) over the modes
        |lambda| >= 1, None when every frozen A is Schur) and ``stab_at`` (its point).
    """
    import scipy.linalg as sla
    box = np.asarray(model.parameter_set, float).reshape(-1, 2)
    pts = np.atleast_2d(np.asarray(points, float)) if points is not None else box.mean(axis=1)[None]
    A, B = model.AB(pts)
    A, B = np.atleast_3d(A).reshape(len(pts), model.n, model.n), np.asarray(B).reshape(len(pts), model.n, model.m)
    out = {"A_norm": float(np.linalg.norm(A, 2, axis=(1, 2)).max()),
           "B_norm": float(np.linalg.norm(B, 2, axis=(1, 2)).max())}
    w = np.abs(np.concatenate([np.linalg.eigvalsh(0.5 * (model.Q + model.Q.T)), np.linalg.eigvalsh(model.R)]))
    w = w[w > 1e-14 * max(w.max(), 1e-300)]
    out["weight_span"] = float(w.max() / w.min()) if w.size else 1.0
    names = list(model.states)
    ratio, big, small = 1.0, names[0], names[-1]
    k0 = len(pts) // 2
    if model.n > 1 and np.all(np.isfinite(A[k0])):
        try:
            _, (s, _) = sla.matrix_balance(A[k0], permute=False, separate=True)
            s = np.asarray(s, float)
            # T^-1 A T is balanced: x = T x_b, so a large T_jj marks a state whose numbers are large
            i, j = int(np.argmax(s)), int(np.argmin(s))
            ratio, big, small = float(s[i] / s[j]), names[i], names[j]
        except (ValueError, np.linalg.LinAlgError):
            pass
    out["state_imbalance"] = (ratio, big, small)
    from ..model.stabilizability import pbh_margin
    worst, at = None, None
    for k in range(len(pts)):
        marg = pbh_margin(A[k], B[k])
        if np.isfinite(marg):
            marg /= max(1.0, float(np.linalg.norm(np.hstack([A[k], B[k]]), 2)))
            if worst is None or marg < worst:
                worst, at = marg, pts[k]
    out["stab_margin"], out["stab_at"] = worst, (None if at is None else at.tolist())
    return out


# ------------------------------------------------------------------------------ equilibration
def _equilibrate(A, b, g1, g2, ngroups, iters=12, lo=1e-8, hi=1e8):
    """Ruiz-style exact equilibration (see the module doc): returns positive row factors f
    (f_r = d_g1(r) d_g2(r): a congruence by diag(d) on each PSD block, one factor per scalar row
    and per exponential cone) and column factors e, so that diag(f) [A, b] diag(e, 1) has rows
    and columns of largest |entry| near 1 (the constant term counts in a row's size: a row
    whose coefficients are tiny next to its constant is not blown up)."""
    M = abs(A).tocsr()
    bb = np.abs(b)
    d, e = np.ones(ngroups), np.ones(A.shape[1])
    for _ in range(iters):
        f = d[g1] * d[g2]
        S = sps.diags(f) @ M @ sps.diags(e)
        rmax = np.maximum(np.asarray(S.max(axis=1).todense()).ravel(), f * bb)
        gmax = np.zeros(ngroups)
        np.maximum.at(gmax, g1, rmax)
        np.maximum.at(gmax, g2, rmax)
        gmax[gmax <= 0] = 1.0
        d = np.clip(d / gmax ** 0.25, lo, hi)        # row factor d_g^2 moves by 1/sqrt(max): Ruiz
        S = sps.diags(d[g1] * d[g2]) @ M @ sps.diags(e)
        cmax = np.asarray(S.max(axis=0).todense()).ravel()
        cmax[cmax <= 0] = 1.0
        e = np.clip(e / np.sqrt(cmax), lo, hi)
    return d[g1] * d[g2], e


def _span(A):
    v = np.abs(A.data)
    v = v[v > 0]
    return float(v.max() / v.min()) if v.size else 1.0


def _coo(data, shape):
    if not data:
        return sps.csr_matrix(shape)
    rows = np.concatenate([d[0] for d in data])
    cols = np.concatenate([d[1] for d in data])
    vals = np.concatenate([d[2] for d in data])
    return sps.csr_matrix((vals, (rows, cols)), shape=shape)


def _version(name):
    try:
        if name == "CLARABEL":
            import clarabel
            return getattr(clarabel, "__version__", None)
        import scs
        return getattr(scs, "__version__", None)
    except ImportError:
        return None


CLARABEL_STATUS = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "PrimalInfeasible": "infeasible",
                   "AlmostPrimalInfeasible": "infeasible_inaccurate", "DualInfeasible": "unbounded",
                   "AlmostDualInfeasible": "unbounded_inaccurate", "MaxIterations": "max_iterations",
                   "MaxTime": "max_time", "NumericalError": "solver error: numerical error",
                   "InsufficientProgress": "solver error: insufficient progress"}


def _solve_clarabel(c, A, b, data, verbose, max_iter):
    import clarabel
    n = A.shape[1]
    cones = []
    if data["n_nonneg"]:
        cones.append(clarabel.NonnegativeConeT(data["n_nonneg"]))
    cones += [clarabel.PSDTriangleConeT(d) for d in data["psd_dims"]]
    cones += [clarabel.ExponentialConeT() for _ in range(data["n_exp"])]
    settings = clarabel.DefaultSettings()
    settings.verbose = verbose
    settings.max_iter = max_iter
    solver = clarabel.DefaultSolver(sps.csc_matrix((n, n)), c, A.tocsc(), b, cones, settings)
    sol = solver.solve()
    st = str(sol.status)
    status = CLARABEL_STATUS.get(st, st.lower())
    z = np.array(sol.x) if status.startswith("optimal") else None
    return z, status, int(sol.iterations)


def _solve_scs(c, A, b, data, verbose, max_iter):
    """SCS wants each PSD block's lower triangle column-major (with the same sqrt(2) scaling):
    the rows of each block are permuted accordingly; exponential cones follow (same order)."""
    import scs
    A = A.tocsr()
    n_nonneg = data["n_nonneg"]
    perm = [np.arange(n_nonneg)]
    off = n_nonneg
    for d in data["psd_dims"]:
        r, cidx, _ = svec_index(d)          # ours: upper, column-major: (i<=j) by j then i
        # SCS order: lower triangle column-major: (i>=j) by j then i  <->  transpose of (j, i)
        ours = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(r, cidx))}
        scs_order = [ours[(j, i)] for j in range(d) for i in range(j, d)]
        perm.append(off + np.array(scs_order, int))
        off += d * (d + 1) // 2
    perm.append(off + np.arange(3 * data["n_exp"]))
    perm = np.concatenate(perm)
    sdata = {"A": A[perm].tocsc(), "b": b[perm], "c": c}
    cone = {"l": int(n_nonneg), "s": list(data["psd_dims"]), "ep": int(data["n_exp"])}
    solver = scs.SCS(sdata, cone, verbose=verbose, eps_abs=1e-8, eps_rel=1e-8, max_iters=100000)
    sol = solver.solve()
    # SCS's status_val: 1 solved, 2 "solved (inaccurate - reached max_iters)" (a point at the
    # iteration limit: not accepted), -2 infeasible, -7 infeasible inaccurate, -1 unbounded,
    # -6 unbounded inaccurate
    st = sol["info"]["status"]
    status = {1: "optimal", 2: "inaccurate at the iteration limit", -2: "infeasible", -7: "infeasible_inaccurate",
              -1: "unbounded", -6: "unbounded_inaccurate"}.get(int(sol["info"].get("status_val", 0)), st)
    z = np.array(sol["x"]) if status.startswith("optimal") else None
    return z, status, int(sol["info"]["iter"])


def diagnose_conic(prob: ConicProblem, solver="CLARABEL", top=8):
    """Which constraints cannot hold together, and where.

    Parameters
    ----------
    prob : ConicProblem
        The problem that failed.
    solver : str
        The solver for the slack-relaxed re-solve.
    top : int
        How many of the largest slacks to list.

    Returns
    -------
    str
        The families and grid points with the largest slacks of the slack-relaxed re-solve
        (every relaxable LMI and scalar inequality gets a slack s >= 0 on its diagonal; the
        total slack is minimized), and what to try.
    """
    z, info = prob.solve(solver=solver, slack=True)
    if z is None:
        return (f"the slack-relaxed problem did not solve either ({info['status']}): the problem is "
                "numerically ill-posed; check the model's scaling and the parameter box")
    s = info["slacks"]
    rows, fam_lines, off = [], [], 0
    for f in prob.families:
        if not f.relax or f.kind == "exp":
            continue
        sf = s[off:off + f.count]
        off += f.count
        bad = int((sf > 1e-7).sum())
        if bad:
            k = int(np.argmax(sf))
            fam_lines.append(f"{f.name}: {bad}/{f.count} points need slack (worst {sf[k]:.3g} at {f.where[k]})")
        rows += [(float(sf[i]), f.name, f.where[i]) for i in np.argsort(-sf)[:top] if sf[i] > 1e-7]
    rows.sort(key=lambda r: -r[0])
    if not rows:
        return ("the slack-relaxed problem needs no slack: the infeasibility is numerical (margins too "
                "strict for the scaling); try a smaller --grid, a constant basis, or rescale the model")
    text = "constraints that cannot hold together (slack-relaxed re-solve, largest slacks first):\n"
    text += "\n".join(f"  {name}: slack {v:.3g} at {w}" for v, name, w in rows[:top])
    text += "\nfamilies that bind:\n  " + "\n  ".join(fam_lines)
    text += ("\nwhat to try: a smaller parameter box or rate set (the plant must be stabilizable at every "
             "grid point and the terminal set must fit the admissible set), a richer basis (--basis affine), "
             "looser input/state bounds, or other weights")
    return text
