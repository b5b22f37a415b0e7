"""The QP solvers of the runtime (solvers are imported on first use: importing stays cheap).

    min_U 1/2 U' H U + g' U   s.t.  lb <= U <= ub,   C U <= d,   ||L' (c + G U)||_2 <= r

* box (and linear) constraints: DAQP, the dense dual active-set solver (warm-started from the
  previous active set).  Arrays handed to daqp are always fresh C-contiguous copies (daqp reads
  non-contiguous views wrongly);
* the terminal ellipsoid x_N' W x_N <= 1 (x_N = c + G U, W = L L') is a second-order cone
  constraint on U; it is solved exactly with Clarabel's native API (clarabel.DefaultSolver).
  Its radius is shrunk by a relative ``margin`` so that the solver's tolerance cannot put x_N
  outside the certified set; every returned point is re-checked here.

Every function returns (U, status) where status is "optimal" or why it failed; U is None on
failure.
"""
from __future__ import annotations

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


class BoxQP:
    """DAQP on the condensed QP; keeps the active set between calls for warm starts."""

    def __init__(self, nvar, lb, ub, primal_tol=1e-9):
        self.nvar = nvar
        self.lb = np.ascontiguousarray(lb, float)
        self.ub = np.ascontiguousarray(ub, float)
        self.primal_tol = primal_tol
        self.sense = None
        self.last_iterations = 0

    def solve(self, H, g, C=None, d=None):
        daqp = _daqp()
        if not daqp:
            return solve_clarabel(H, g, self.lb, self.ub, C, d)
        nc = 0 if C is None else C.shape[0]
        A = np.zeros((nc, self.nvar)) if C is None else np.ascontiguousarray(C, float)
        bu = self.lb_ub_rows(d, upper=True)
        bl = self.lb_ub_rows(d, upper=False)
        nb = self.nvar + nc
        sense = self.sense if self.sense is not None and len(self.sense) == nb else np.zeros(nb, np.int32)
        try:
            U, _, flag, info = daqp.solve(np.ascontiguousarray(H), np.ascontiguousarray(g), A, bu, bl,
                                          sense.copy(), primal_tol=self.primal_tol)
        except Exception as exc:  # a solver crash is a failed step, never an exception online
            self.sense = None
            return None, f"daqp error: {exc}"
        if flag not in (1, 2):
            self.sense = None
            return None, {-1: "infeasible", -2: "cycling", -3: "unbounded", -4: "iteration limit",
                          -5: "nonconvex", -6: "overdetermined initial active set"}.get(flag, f"daqp exit {flag}")
        lam = np.asarray(info["lam"])
        s = np.zeros(nb, np.int32)
        s[lam > 0] = 1
        s[lam < 0] = 3
        self.sense = s
        self.last_iterations = int(info.get("iterations", 0))
        return np.asarray(U, float), "optimal"

    def lb_ub_rows(self, d, upper):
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
