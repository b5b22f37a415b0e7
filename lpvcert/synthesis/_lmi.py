"""Small composable pieces for gridded parameter-dependent LMI problems (cvxpy).

- ``PDMatrix``: a matrix variable on a basis, M(rho) = sum_i b_i(rho) M_i, evaluated at points.
- ``LMIFamily``: a named list of LMIs, one per grid point (or rate pair), kept together with the
  points so that an infeasible problem can be diagnosed per family and per point.
- ``solve``: Clarabel first, SCS as fallback, with provenance.
- ``diagnose``: re-solve with one slack per LMI and list the largest slacks.
- ``scaling``: state and input scalings that make badly scaled plants O(1).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.linalg as sla

from ._conic import SOLVER_NAMES, explain, fallback_notice  # noqa: F401  (one vocabulary)


class PDMatrix:
    """M(rho) = sum_i b_i(rho) M_i with cvxpy variables M_i (symmetric when asked)."""

    def __init__(self, shape, basis, symmetric=False, name="M"):
        self.shape, self.basis, self.symmetric, self.name = shape, basis, symmetric, name
        self.coeffs = [cp.Variable(shape, symmetric=symmetric, name=f"{name}{i}") for i in range(basis.size)]

    def at(self, bvals):
        """Expression at one point, given the basis values there (1-D array)."""
        expr = None
        for b, M in zip(bvals, self.coeffs):
            if b == 0.0:
                continue
            term = M if b == 1.0 else float(b) * M
            expr = term if expr is None else expr + term
        return expr if expr is not None else 0 * self.coeffs[0]

    def values(self):
        return [np.asarray(M.value, float) for M in self.coeffs]


@dataclass
class LMIFamily:
    """LMIs of one kind (e.g. 'decrease (3.16b)'), one per point; ``where[k]`` describes point k."""

    name: str
    matrices: list = field(default_factory=list)   # cvxpy expressions that must be >= margin*I
    where: list = field(default_factory=list)
    margin: float = 0.0
    scalar: bool = False                           # a scalar inequality expr >= margin

    def add(self, expr, where):
        self.matrices.append(expr)
        self.where.append(where)

    def constraints(self, slack=None):
        out = []
        for k, M in enumerate(self.matrices):
            s = 0 if slack is None else slack[k]
            if self.scalar:
                out.append(M + s >= self.margin)
            else:
                d = M.shape[0]
                out.append(M + (s - self.margin) * np.eye(d) >> 0 if slack is not None else M >> self.margin * np.eye(d))
        return out


def sym(M):
    """cvxpy wants PSD constraints on expressions it can see are symmetric."""
    return 0.5 * (M + M.T)


def solve(problem, solver="CLARABEL", verbose=False, say=None, fallback=True, **opts):
    """Solve a cvxpy problem with the named solver, then SCS.

    Parameters
    ----------
    problem : cvxpy.Problem
        The problem.
    solver : str
        The first solver.
    verbose : bool
        The solver's own output.
    say : callable, optional
        Receives the fallback notice (lpvcert.synthesis._conic.fallback_notice).
    fallback : bool
        Try the other solver when ``solver`` fails.
    **opts
        Passed to ``problem.solve``.

    Returns
    -------
    dict
        Provenance: name, version, status, time_s, iterations, cvxpy_version, attempts (never a
        judgement beyond the solver's own status: verification does that).
    """
    tried = []
    order = [solver] + ([s for s in ("CLARABEL", "SCS") if s != solver] if fallback else [])
    for i, name in enumerate(order):
        if i and say is not None:
            say("  " + fallback_notice(order[i - 1], tried[-1]["status"], name))
        t0 = time.perf_counter()
        try:
            kw = dict(opts)
            if name == "SCS":
                kw.setdefault("eps", 1e-9)
                kw.setdefault("max_iters", 200000)
            problem.solve(solver=name, verbose=verbose, **kw)
            status = problem.status
        except cp.error.SolverError as exc:
            status = f"solver error: {str(exc)[:200]}"
        dt = time.perf_counter() - t0
        stats = problem.solver_stats
        tried.append({"name": name, "status": status, "time_s": dt,
                      "iterations": getattr(stats, "num_iters", None) if stats else None})
        if status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            break
    last = tried[-1]
    return {"name": last["name"], "version": _solver_version(last["name"]), "status": last["status"],
            "time_s": sum(t["time_s"] for t in tried), "iterations": last["iterations"],
            "cvxpy_version": cp.__version__, "attempts": tried}


def _solver_version(name):
    try:
        if name == "CLARABEL":
            import clarabel
            return getattr(clarabel, "__version__", None)
        if name == "SCS":
            import scs
            return getattr(scs, "__version__", None)
    except ImportError:
        return None
    return None


def ok_status(status):
    return status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


def diagnose(families, extra_constraints, solver="CLARABEL", top=8):
    """Slack-relaxed re-solve: each LMI of each family gets a slack s >= 0 (M + s I >= margin I),
    minimize the total slack.  Returns a text naming the families and grid points that bind
    (largest slacks), and the worst slack per family."""
    slacks = {f.name: cp.Variable(len(f.matrices), nonneg=True) for f in families if f.matrices}
    cons = list(extra_constraints)
    for f in families:
        if f.matrices:
            cons += f.constraints(slack=slacks[f.name])
    prob = cp.Problem(cp.Minimize(sum(cp.sum(s) for s in slacks.values())), cons)
    info = solve(prob, solver=solver)
    if not ok_status(info["status"]):
        return {"text": f"the slack-relaxed problem did not solve either ({info['status']}): "
                        "the problem is likely unbounded or numerically ill-posed; check the model's scaling",
                "families": {}}
    rows, fam = [], {}
    for f in families:
        if not f.matrices:
            continue
        s = np.asarray(slacks[f.name].value, float)
        k = int(np.argmax(s))
        fam[f.name] = {"max_slack": float(s[k]), "where": f.where[k], "violated": int((s > 1e-7).sum()),
                       "of": len(s)}
        rows += [(float(s[i]), f.name, f.where[i]) for i in np.argsort(-s)[:top] if s[i] > 1e-7]
    rows.sort(key=lambda r: -r[0])
    lines = [f"  {name}: slack {v:.3g} at {w}" for v, name, w in rows[:top]]
    binding = [n for n, d in fam.items() if d["violated"]]
    text = ("constraints that cannot hold together (slack-relaxed re-solve, largest slacks first):\n"
            + "\n".join(lines) if lines else
            "the slack-relaxed problem needs no slack: the original infeasibility is numerical "
            "(try --basis constant, a smaller parameter box, or rescaling the model)")
    if binding:
        text += "\nfamilies that bind: " + ", ".join(f"{n} ({fam[n]['violated']}/{fam[n]['of']} points)" for n in binding)
        text += ("\nwhat to try: a smaller parameter box or rate set (the plant must be stabilizable at every "
                 "grid point), a richer basis (--basis affine), looser input/state bounds, or other weights")
    return {"text": text, "families": fam, "solver": info}


def lqr_at(A, B, Q, R):
    """Discrete LQR (P, K) with u = -K x; None when the Riccati equation has no solution."""
    try:
        P = sla.solve_discrete_are(A, B, Q + 1e-9 * np.eye(len(Q)) * max(1.0, np.abs(Q).max()), R)
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        return P, K
    except (ValueError, np.linalg.LinAlgError):
        return None


def scaling(model, rho_center):
    """State scaling Tx = diag(1/sqrt(P_lqr_jj)) from the LQR at the box centre (falls back to
    I), input scaling Tu = diag(u_max) where finite (else 1/sqrt(R_ii)).  Returns (Tx, Tu) as
    vectors of diagonal entries."""
    A, B = model.AB(rho_center)
    lq = lqr_at(A, B, model.Q, model.R)
    tx = np.ones(model.n)
    if lq is not None:
        d = np.diag(lq[0])
        if np.all(d > 0) and np.all(np.isfinite(d)):
            tx = 1.0 / np.sqrt(d)
    umax = model.symmetric_input_bounds()
    tu = np.where(np.isfinite(umax) & (umax > 0), umax, 1.0 / np.sqrt(np.diag(model.R)))
    return tx, tu


def chol_factor(Q):
    """A factor L with L'L = Q for a positive semidefinite Q (rows for the nonzero eigenvalues);
    never inverts Q."""
    w, V = np.linalg.eigh(0.5 * (Q + Q.T))
    keep = w > 1e-12 * max(1.0, w.max())
    return (V[:, keep] * np.sqrt(w[keep])).T
