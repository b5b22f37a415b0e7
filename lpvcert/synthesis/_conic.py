"""A direct, vectorized conic backend for large gridded LMI problems.

cvxpy's compilation of thousands of small LMIs dominates the solve time (about 85% on a 5x5
ADIP grid with rate pairs).  Here every LMI family is given as a numpy function that is affine
in the decision vector z and vectorized over the grid points; its coefficients are extracted by
evaluating it at z = 0 and at the unit vectors, and the whole problem goes to Clarabel's native
API at once (SCS as fallback, through scipy-sparse data as well).

Conventions: Clarabel solves  min c'z  s.t.  A z + s = b,  s in K; a PSD constraint M(z) >= 0
enters as s = svec(M(z)) with the upper triangle in column-major order and off-diagonal entries
scaled by sqrt(2).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sps


# ------------------------------------------------------------------------------ variables
class Layout:
    """Named blocks of the decision vector z: symmetric matrices (stored by their upper
    triangle), full matrices and scalars."""

    def __init__(self):
        self.blocks = {}     # name -> (offset, kind, shape)
        self.size = 0

    def sym(self, name, n):
        self.blocks[name] = (self.size, "sym", (n, n))
        self.size += n * (n + 1) // 2
        return name

    def full(self, name, shape):
        self.blocks[name] = (self.size, "full", tuple(shape))
        self.size += int(np.prod(shape))
        return name

    def scalar(self, name):
        self.blocks[name] = (self.size, "scalar", ())
        self.size += 1
        return name

    def index(self, name):
        off, kind, shape = self.blocks[name]
        return off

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
                n = shape[0]
                iu = np.triu_indices(n)
                M = np.zeros(z.shape[:-1] + (n, n))
                vals = z[..., off:off + n * (n + 1) // 2]
                M[..., iu[0], iu[1]] = vals
                M[..., iu[1], iu[0]] = vals
                out[name] = M
        return out


def svec_index(d):
    """Row/column indices and scale of Clarabel's svec (upper triangle, column-major)."""
    rows, cols = [], []
    for j in range(d):
        for i in range(j + 1):
            rows.append(i)
            cols.append(j)
    rows, cols = np.array(rows), np.array(cols)
    scale = np.where(rows == cols, 1.0, np.sqrt(2.0))
    return rows, cols, scale


def svec(M):
    """(..., d, d) -> (..., d(d+1)/2) in Clarabel's convention."""
    r, c, s = svec_index(M.shape[-1])
    return M[..., r, c] * s


# ------------------------------------------------------------------------------ families
@dataclass
class Family:
    name: str
    kind: str                # "psd" (matrices >= margin I) or "nonneg" (scalars >= margin)
    H: np.ndarray            # value at z = 0: (P, d, d) or (P,)
    G: sps.csr_matrix        # (P*T, nz) coefficient of z in svec(M) (or in the scalar)
    where: list
    margin: float = 0.0
    dim: int = 1

    @property
    def count(self):
        return self.H.shape[0]


def _extract(fn, layout, batch=16):
    """Coefficients of an affine vectorized function fn(dict) -> (P, ...) array."""
    nz = layout.size
    Z0 = np.zeros((1, nz))
    H = np.asarray(fn({k: v[0] for k, v in layout.unpack(Z0).items()}), float)
    cols = []
    for v in range(nz):
        e = np.zeros(nz)
        e[v] = 1.0
        val = np.asarray(fn(layout.unpack(e)), float) - H
        cols.append(val)
    return H, cols


class ConicProblem:
    """min c'z subject to families of gridded LMIs and scalar inequalities."""

    def __init__(self, layout: Layout):
        self.layout = layout
        self.families: list[Family] = []
        self.c = np.zeros(layout.size)

    def add_psd(self, name, fn, where, margin=0.0):
        """fn(values dict) -> (P, d, d) symmetric, affine in z; each must be >= margin I."""
        H, cols = _extract(fn, self.layout)
        P, d, _ = H.shape
        T = d * (d + 1) // 2
        Hs = svec(0.5 * (H + np.swapaxes(H, 1, 2)))
        data = []
        for v, Gv in enumerate(cols):
            sv = svec(0.5 * (Gv + np.swapaxes(Gv, 1, 2))).reshape(-1)
            nzr = np.nonzero(np.abs(sv) > 0)[0]
            data.append((nzr, np.full(nzr.size, v), sv[nzr]))
        G = _coo(data, (P * T, self.layout.size))
        self.families.append(Family(name, "psd", H, G, list(where), margin, d))
        return self.families[-1]

    def add_nonneg(self, name, fn, where, margin=0.0):
        """fn(values dict) -> (P,) affine in z; each must be >= margin."""
        H, cols = _extract(fn, self.layout)
        H = H.reshape(-1)
        data = []
        for v, Gv in enumerate(cols):
            g = np.asarray(Gv, float).reshape(-1)
            nzr = np.nonzero(np.abs(g) > 0)[0]
            data.append((nzr, np.full(nzr.size, v), g[nzr]))
        G = _coo(data, (H.size, self.layout.size))
        self.families.append(Family(name, "nonneg", H, G, list(where), margin, 1))
        return self.families[-1]

    def set_objective(self, fn):
        """fn(values dict) -> scalar, linear in z."""
        H, cols = _extract(lambda v: np.atleast_1d(fn(v)), self.layout)
        self.c = np.array([float(np.asarray(cv).reshape(-1)[0]) for cv in cols])
        self.c0 = float(np.asarray(H).reshape(-1)[0])

    # ---------------------------------------------------------------- assembly and solve
    def _assemble(self, slack=False):
        """Clarabel data.  With slack: one extra variable per LMI (and per scalar inequality),
        s_p >= 0 added to the diagonal, objective sum of slacks."""
        nz = self.layout.size
        blocks_A, blocks_b, cones = [], [], []
        n_slack = sum(f.count for f in self.families) if slack else 0
        total = nz + n_slack
        soff = nz
        nonneg_rows_A, nonneg_b = [], []
        psd_A, psd_b, psd_dims = [], [], []
        for f in self.families:
            P = f.count
            if f.kind == "nonneg":
                A = -f.G
                b = f.H - f.margin
                if slack:
                    S = sps.csr_matrix((-np.ones(P), (np.arange(P), soff + np.arange(P))), shape=(P, total))
                    A = sps.hstack([A, sps.csr_matrix((P, n_slack))]).tocsr() + S
                elif total > nz:
                    A = sps.hstack([A, sps.csr_matrix((P, total - nz))])
                nonneg_rows_A.append(A)
                nonneg_b.append(b)
            else:
                d = f.dim
                T = d * (d + 1) // 2
                r, c, s = svec_index(d)
                Hs = svec(0.5 * (f.H + np.swapaxes(f.H, 1, 2))) - f.margin * (r == c)
                A = -f.G
                if slack or total > nz:
                    A = sps.hstack([A, sps.csr_matrix((P * T, total - nz))]).tocsr()
                if slack:
                    diag_rows = (np.arange(P)[:, None] * T + np.nonzero(r == c)[0][None, :]).reshape(-1)
                    diag_cols = np.repeat(soff + np.arange(P), d)
                    A = A + sps.csr_matrix((-np.ones(diag_rows.size), (diag_rows, diag_cols)), shape=(P * T, total))
                psd_A.append(A)
                psd_b.append(Hs.reshape(-1))
                psd_dims += [d] * P
            if slack:
                soff += P
        if slack:
            # slacks themselves are nonnegative
            nonneg_rows_A.append(sps.hstack([sps.csr_matrix((n_slack, nz)), -sps.eye(n_slack)]).tocsr())
            nonneg_b.append(np.zeros(n_slack))
        As = nonneg_rows_A + psd_A
        bs = nonneg_b + psd_b
        A = sps.vstack(As).tocsc() if As else sps.csc_matrix((0, total))
        b = np.concatenate(bs) if bs else np.zeros(0)
        n_nonneg = sum(a.shape[0] for a in nonneg_rows_A)
        c = np.concatenate([np.zeros(nz), np.ones(n_slack)]) if slack else self.c.copy()
        return c, A, b, n_nonneg, psd_dims

    def solve(self, solver="CLARABEL", slack=False, verbose=False, max_iter=400, fallback=True):
        """``fallback``: try the other solver when ``solver`` fails (False: ``solver`` only)."""
        t0 = time.perf_counter()
        c, A, b, n_nonneg, psd_dims = self._assemble(slack=slack)
        t_asm = time.perf_counter() - t0
        order = [solver] + ([s for s in ("CLARABEL", "SCS") if s != solver] if fallback else [])
        attempts = []
        z = None
        for name in order:
            t1 = time.perf_counter()
            try:
                z, status, iters = (_solve_clarabel if name == "CLARABEL" else _solve_scs)(
                    c, A, b, n_nonneg, psd_dims, verbose, max_iter)
            except Exception as exc:  # a solver crash is reported, then the fallback is tried
                z, status, iters = None, f"solver error: {str(exc)[:200]}", None
            attempts.append({"name": name, "status": status, "time_s": time.perf_counter() - t1, "iterations": iters})
            if status in ("optimal", "optimal_inaccurate"):
                break
        last = attempts[-1]
        info = {"name": last["name"], "version": _version(last["name"]), "status": last["status"],
                "time_s": sum(a["time_s"] for a in attempts), "iterations": last["iterations"],
                "assembly_time_s": t_asm, "attempts": attempts,
                "size": {"variables": int(A.shape[1]), "rows": int(A.shape[0]), "lmis": len(psd_dims),
                         "scalar_inequalities": int(n_nonneg)}}
        if z is not None and slack:
            nz = self.layout.size
            info["slacks"] = z[nz:]
            z = z[:nz]
        return z, info

    def values(self, z):
        return self.layout.unpack(z)

    def margins(self, z):
        """Minimum eigenvalue (minus the required margin) of each LMI at z: {family: (P,)}."""
        out = {}
        for f in self.families:
            val = f.H + (f.G @ z).reshape(f.count, -1) if f.kind == "nonneg" else None
            if f.kind == "nonneg":
                out[f.name] = f.H + (f.G @ z) - f.margin
            else:
                d = f.dim
                T = d * (d + 1) // 2
                sv = svec(f.H) + (f.G @ z).reshape(f.count, T)
                r, c, s = svec_index(d)
                M = np.zeros((f.count, d, d))
                M[:, r, c] = sv / s
                M[:, c, r] = sv / s
                out[f.name] = np.linalg.eigvalsh(M)[:, 0] - f.margin
            del val
        return out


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


def _solve_clarabel(c, A, b, n_nonneg, psd_dims, verbose, max_iter):
    import clarabel
    n = A.shape[1]
    cones = []
    if n_nonneg:
        cones.append(clarabel.NonnegativeConeT(n_nonneg))
    cones += [clarabel.PSDTriangleConeT(d) for d in psd_dims]
    settings = clarabel.DefaultSettings()
    settings.verbose = verbose
    settings.max_iter = max_iter
    solver = clarabel.DefaultSolver(sps.csc_matrix((n, n)), c, A.tocsc(), b, cones, settings)
    sol = solver.solve()
    st = str(sol.status)
    status = {"Solved": "optimal", "AlmostSolved": "optimal_inaccurate", "PrimalInfeasible": "infeasible",
              "AlmostPrimalInfeasible": "infeasible_inaccurate", "DualInfeasible": "unbounded",
              "AlmostDualInfeasible": "unbounded_inaccurate"}.get(st, st.lower())
    z = np.array(sol.x) if status.startswith("optimal") else None
    return z, status, int(sol.iterations)


def _solve_scs(c, A, b, n_nonneg, psd_dims, verbose, max_iter):
    """SCS wants the lower triangle column-major (same numbers as our upper column-major? no:
    reorder) with sqrt(2) scaling; we permute each PSD block accordingly."""
    import scs
    A = A.tocsr()
    perm = [np.arange(n_nonneg)]
    off = n_nonneg
    for d in psd_dims:
        r, cidx, _ = svec_index(d)          # our order: upper, column-major: (i<=j) by j then i
        # SCS order: lower triangle column-major: (i>=j) by j then i  <->  transpose of (j, i)
        ours = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(r, cidx))}
        scs_order = [ours[(j, i)] for j in range(d) for i in range(j, d)]
        perm.append(off + np.array(scs_order))
        off += d * (d + 1) // 2
    perm = np.concatenate(perm) if perm else np.arange(0)
    data = {"A": A[perm].tocsc(), "b": b[perm], "c": c}
    cone = {"l": int(n_nonneg), "s": list(psd_dims)}
    solver = scs.SCS(data, cone, verbose=verbose, eps_abs=1e-8, eps_rel=1e-8, max_iters=100000)
    sol = solver.solve()
    st = sol["info"]["status"]
    status = {"solved": "optimal", "solved_inaccurate": "optimal_inaccurate"}.get(st, st)
    z = np.array(sol["x"]) if status.startswith("optimal") else None
    return z, status, int(sol["info"]["iter"])


def diagnose_conic(prob: ConicProblem, solver="CLARABEL", top=8):
    """Slack-relaxed re-solve: every LMI and scalar inequality gets a slack s >= 0 on its
    diagonal; minimize the total slack; name the families and grid points with the largest
    slacks."""
    z, info = prob.solve(solver=solver, slack=True)
    if z is None:
        return (f"the slack-relaxed problem did not solve either ({info['status']}): the problem is "
                "numerically ill-posed; check the model's scaling and the parameter box")
    s = info["slacks"]
    rows, fam_lines, off = [], [], 0
    for f in prob.families:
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
