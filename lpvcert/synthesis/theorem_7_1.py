"""Theorem 7.1: stability of quasi-LPV MPC *without* terminal constraints, by a dissipation
inequality with a parameter-dependent quadratic constraint (PDQC) for the QP and D/G scalings.

QP convention (fixed here, the thesis mixes signs in (2.10), (3.7), (7.2), (7.5), (7.10)):

    U* = phi(g, P) = argmin_U  1/2 U' H(P) U + g' U   s.t.  A_c U <= b,   b >= 0,
    H(P) = 2 (Rhat + Gamma' Qhat Gamma),   g = 2 Gamma(P)' Qhat Phi(P) x           (3.7)

With KKT  H U* + g + A_c' lam = 0,  A_c U* + s = b,  s' lam = 0,  s, lam >= 0:
U*'(H U* + g) = -U*' A_c' lam = -(b - s)' lam = -b' lam <= 0  -- the sector condition (7.4) in
this convention.  The filter input is  v = -g = K_x(P) x,  K_x = -2 Gamma' Qhat Phi  (7.10), and
(7.4) reads  2 v'w - 2 w'H w >= 0  for w = U*, i.e. [v; w]' Pi(P) [v; w] >= 0 with Pi of (7.11),
factorized as Psi(P)' M Psi(P) with Psi = [I 0; 0 Gamma; 0 I] and M of (7.13).

The closed loop x+ = A(rho_k) x + B(rho_k) K_u w,  w = phi(K_x(P) x, P), K_u = [I 0 ... 0].
The horizon parameters P = [rho^(0); ...; rho^(N-1)] are lifted (Section 7.2.2: each in the box,
independently of the others).  ``plant_parameter``:
  * "shared" (default, physical): the plant's rho_k is the first horizon parameter rho^(0);
    the certificate needs the QP's first scheduling value to be rho_k = varrho(x_k) and the
    others anywhere in the box (any number of qLMPC iterations, clipped predictions);
  * "independent": rho_k is lifted as one more parameter, so the QP may be scheduled by any
    sequence in the box (e.g. a warm start that is not re-evaluated at x_k).

The augmented plant G_Psi(P): (x, w) -> (x+, z) is an LFT F_u(M_lft, Theta) (lpvcert.params.lft,
built through the prediction recursions, see _pdqc), with the nominal part

    x+ = A^o x + B_w^o w + B_e^o e,   z = C_z^o x + D_zw^o w + D_ze^o e,   d = C_d^o x + D_dw^o w + D_de^o e,
    e = Theta d,  Theta = diag(delta_b I_{r_b}),  |delta_b| <= 1.

LMI (7.16) as implemented (W = (x, w, e); the printed Pi_phi lacks its left factor):

    [A^o B_w^o B_e^o]' P [A^o B_w^o B_e^o] - diag(P, 0, 0)
      + tau [C_z^o D_zw^o D_ze^o]' M [C_z^o D_zw^o D_ze^o]
      + [C_d^o D_dw^o D_de^o; 0 0 I]' [[D, G], [G', -D]] [C_d^o D_dw^o D_de^o; 0 0 I]   <  0,

    P = P' > 0,  tau > 0,  D = diag(D_b), D_b = D_b' >= 0,  G = diag(G_b), G_b = -G_b'
    (the D/G scalings: they commute with Theta, and D - Theta D Theta >= 0, G Theta - Theta G = 0
    give [I; Theta]' M_Theta [I; Theta] >= 0 for |delta_b| <= 1).

Solved as: max t  s.t.  LMI <= -t I,  P >= t I,  tau >= 0,  D_b >= 0,
trace(P) + tau + sum trace(D_b) = 1 (the LMI is homogeneous); feasible iff t* > 0, confirmed by
re-evaluating (7.16) in numpy.  The result is rescaled to lambda_max(P) = 1.  Default solver: the
log-barrier method of _pdqc_barrier (its Newton system is m x m in the m decision variables,
while a general conic solver's KKT system holds the dense (d(d+1)/2)^2 scaling of the d x d LMI);
it returns an upper bound t* <= t + nu/s, so "infeasible" means that bound is negative.
``solver="CLARABEL"`` (native interface) or ``"SCS"`` (through cvxpy) solve the same problem.

``factorization``: "thesis" (z = [v; Gamma w; w], M of (7.13)) or "trajectory"
(z = [Phi x; Gamma w; w], M = [[0, -2Qhat, 0], [-2Qhat, -4Qhat, 0], [0, 0, -4Rhat]]: the same
quadratic form, with 2 instead of 3 repetitions per lifted parameter, and so a different, smaller
D/G multiplier).
"""
from __future__ import annotations

import time

import numpy as np

from ..params import lft as L
from ..params import param_box
from . import SynthesisError, SynthesisOutcome
from . import _pdqc as dv                      # the synthesis's own construction (never lpvcert.verify)
from ._pdqc import augmented_plant_lft

METHOD = "Theorem 7.1"             # label in messages (the registry names the method)
QP_CONVENTION = ("U* = argmin 1/2 U'H(P)U + g'U s.t. A_c U <= b (b >= 0), g = 2 Gamma(P)' Qhat Phi(P) x "
                 "(3.7); sector (7.4): U*'(H U* + g) <= 0; filter input v = -g = K_x(P) x")
LMI_TEXT = ("[A B_w B_e]' P [A B_w B_e] - diag(P,0,0) + tau [C_z D_zw D_ze]' M [C_z D_zw D_ze] "
            "+ [C_d D_dw D_de; 0 0 I]' [[D, G], [G', -D]] [C_d D_dw D_de; 0 0 I] < 0, "
            "P > 0, tau > 0, D = diag(D_b) >= 0, G = diag(G_b) skew  (7.16)")


# ------------------------------------------------------------------------------ problem data
def cost_weights(model, Q=None, R=None, P_terminal=None):
    """Q, R and the terminal weight of the online cost (default: the model's [cost] P, else Q)."""
    Q = np.asarray(model.Q if Q is None else Q, float)
    R = np.asarray(model.R if R is None else R, float)
    if P_terminal is None:
        P_terminal = model.P_cost if model.P_cost is not None else Q
    return Q, R, np.asarray(P_terminal, float)


def build(model, N, plant_parameter="shared", factorization="thesis", weights=None, step=None):
    """The LFT of G_Psi(P) and the PDQC multiplier M for horizon N."""
    Q, R, Pf = weights if weights is not None else cost_weights(model)
    step = L.model_step_lft(model) if step is None else step
    F = augmented_plant_lft(step, N, model.n, model.m, Q, R, Pf, plant_parameter, factorization)
    Qh, Rh = dv.weights(Q, R, Pf, N)
    return F, dv.pdqc_multiplier(Qh, Rh, factorization)


def partition(F, n, nw):
    """(A^o B_w^o B_e^o), (C_z^o D_zw^o D_ze^o), (C_d^o D_dw^o D_de^o) in the columns (x, w, e)."""
    nd = F.nd
    cols = np.r_[nd:nd + n + nw, 0:nd]
    return F.M[nd:nd + n][:, cols], F.M[nd + n:][:, cols], F.M[:nd][:, cols]


# ------------------------------------------------------------------------------ the LMI
def _sym_basis(r):
    out = []
    for j in range(r):
        for i in range(j + 1):
            E = np.zeros((r, r))
            E[i, j] = E[j, i] = 1.0
            out.append(E)
    return out


def _skew_basis(r):
    out = []
    for j in range(r):
        for i in range(j):
            E = np.zeros((r, r))
            E[i, j], E[j, i] = 1.0, -1.0
            out.append(E)
    return out


def _svec(M):
    """Clarabel's PSD-triangle vectorization: upper triangle, column-major, off-diagonals * sqrt 2."""
    iu = np.triu_indices(M.shape[-1])
    r, c = iu[1], iu[0]          # column-major order of the upper triangle: (row <= col)
    order = np.lexsort((c, r))
    rows, cols = c[order], r[order]
    scale = np.where(rows == cols, 1.0, np.sqrt(2.0))
    return M[..., rows, cols] * scale


class LMIData:
    """The LMI (7.16) as a linear map of the decision vector z = (P, tau, D_b, G_b, t).

    ``L[i]`` is the coefficient of entry i of z in the left side of (7.16), so
    ``LMI(z) = sum_i z_i L_i`` (homogeneous, no constant term); ``kinds[i]`` says which
    variable and basis element entry i is.

    Parameters
    ----------
    F : LFT
        The augmented plant G_Psi(P) as an LFT (nominal part and the blocks of Theta).
    n : int
        Plant state dimension.
    nw : int
        Dimension of the QP solution w = U* (N m).
    Mz : ndarray
        The multiplier M of the PDQC (7.13) on z.
    """

    def __init__(self, F, n, nw, Mz):
        Ab, Cz, Cd = partition(F, n, nw)
        nd = F.nd
        nt = n + nw + nd
        self.n, self.nt, self.blocks = n, nt, list(F.blocks)
        J = np.zeros((nd, nt))
        J[:, n + nw:] = np.eye(nd)
        E = np.zeros((n, nt))
        E[:, :n] = np.eye(n)
        coeffs, kinds = [], []
        for Eb in _sym_basis(n):                                     # P
            coeffs.append(Ab.T @ Eb @ Ab - E.T @ Eb @ E)
            kinds.append(("P", Eb))
        coeffs.append(Cz.T @ Mz @ Cz)                                # tau
        kinds.append(("tau", None))
        k = 0
        for b, (_, r) in enumerate(F.blocks):
            Cb, Jb = Cd[k:k + r], J[k:k + r]
            for Eb in _sym_basis(r):                                 # D_b
                coeffs.append(Cb.T @ Eb @ Cb - Jb.T @ Eb @ Jb)
                kinds.append(("D", b, Eb))
            for Sb in _skew_basis(r):                                # G_b
                X = Cb.T @ Sb @ Jb
                coeffs.append(X + X.T)
                kinds.append(("G", b, Sb))
            k += r
        self.L = np.array([0.5 * (C + C.T) for C in coeffs])
        self.kinds = kinds

    @property
    def size(self):
        """Number of decision variables, t included."""
        return len(self.kinds) + 1          # + t

    def unpack(self, z):
        """The variables of (7.16) from a decision vector.

        Parameters
        ----------
        z : ndarray, shape (size,)
            The decision vector (last entry: t).

        Returns
        -------
        dict
            ``P`` (n, n), ``tau`` (float), ``D`` and ``G`` (one (r_b, r_b) matrix per block of
            Theta) and ``t`` (float).
        """
        n = self.n
        P = np.zeros((n, n))
        D = [np.zeros((r, r)) for _, r in self.blocks]
        G = [np.zeros((r, r)) for _, r in self.blocks]
        tau = 0.0
        for zi, kind in zip(z, self.kinds):
            if kind[0] == "P":
                P += zi * kind[1]
            elif kind[0] == "tau":
                tau = float(zi)
            elif kind[0] == "D":
                D[kind[1]] += zi * kind[2]
            else:
                G[kind[1]] += zi * kind[2]
        return {"P": P, "tau": tau, "D": D, "G": G, "t": float(z[-1])}


def _clarabel_solve(data, max_iter=200):
    """max t  s.t.  -LMI(z) - t I >= 0,  P - t I >= 0,  tau >= 0,  D_b >= 0,
    trace(P) + tau + sum trace(D_b) = 1, by Clarabel's native interface."""
    import clarabel
    import scipy.sparse as sps

    nv = data.size
    it = nv - 1
    rows_A, rows_b, cones = [], [], []
    a = np.zeros(nv)                                                  # normalization
    for i, kind in enumerate(data.kinds):
        if kind[0] in ("P", "D"):
            a[i] = np.trace(kind[-1])
        elif kind[0] == "tau":
            a[i] = 1.0
    rows_A.append(a[None])
    rows_b.append(np.ones(1))
    cones.append(clarabel.ZeroConeT(1))
    tau_row = np.zeros((1, nv))
    tau_row[0, [i for i, k in enumerate(data.kinds) if k[0] == "tau"][0]] = -1.0
    rows_A.append(tau_row)
    rows_b.append(np.zeros(1))
    cones.append(clarabel.NonnegativeConeT(1))
    A_lmi = np.zeros((data.nt * (data.nt + 1) // 2, nv))              # -LMI - t I >= 0
    A_lmi[:, :it] = _svec(data.L).T
    A_lmi[:, it] = _svec(np.eye(data.nt))
    rows_A.append(A_lmi)
    rows_b.append(np.zeros(A_lmi.shape[0]))
    cones.append(clarabel.PSDTriangleConeT(data.nt))
    n = data.n
    A_p = np.zeros((n * (n + 1) // 2, nv))                            # P - t I >= 0
    for i, kind in enumerate(data.kinds):
        if kind[0] == "P":
            A_p[:, i] = -_svec(kind[1])
    A_p[:, it] = _svec(np.eye(n))
    rows_A.append(A_p)
    rows_b.append(np.zeros(A_p.shape[0]))
    cones.append(clarabel.PSDTriangleConeT(n))
    for b, (_, r) in enumerate(data.blocks):                           # D_b >= 0
        A_d = np.zeros((r * (r + 1) // 2, nv))
        for i, kind in enumerate(data.kinds):
            if kind[0] == "D" and kind[1] == b:
                A_d[:, i] = -_svec(kind[2])
        rows_A.append(A_d)
        rows_b.append(np.zeros(A_d.shape[0]))
        cones.append(clarabel.NonnegativeConeT(1) if r == 1 else clarabel.PSDTriangleConeT(r))
    A = sps.csc_matrix(np.vstack(rows_A))
    b = np.concatenate(rows_b)
    c = np.zeros(nv)
    c[it] = -1.0
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_iter = max_iter
    sol = clarabel.DefaultSolver(sps.csc_matrix((nv, nv)), c, A, b, cones, settings).solve()
    status = str(sol.status)
    ok = status in ("Solved", "AlmostSolved")
    return (data.unpack(np.asarray(sol.x)) if ok else None), status


def _cvxpy_solve(data, solver="SCS"):
    """The same problem through cvxpy (fallback)."""
    import cvxpy as cp

    z = cp.Variable(data.size)
    it = data.size - 1
    Lz = sum(z[i] * data.L[i] for i in range(it))
    cons = [Lz << -z[it] * np.eye(data.nt)]
    n = data.n
    Pz = sum(z[i] * k[1] for i, k in enumerate(data.kinds) if k[0] == "P")
    cons.append(Pz >> z[it] * np.eye(n))
    i_tau = [i for i, k in enumerate(data.kinds) if k[0] == "tau"][0]
    cons.append(z[i_tau] >= 0)
    trace = z[i_tau]
    for b, (_, r) in enumerate(data.blocks):
        Dz = sum(z[i] * k[2] for i, k in enumerate(data.kinds) if k[0] == "D" and k[1] == b)
        cons.append((Dz >> 0) if r > 1 else (Dz >= 0))
        trace = trace + cp.trace(Dz)
    cons.append(cp.trace(Pz) + trace == 1)
    prob = cp.Problem(cp.Maximize(z[it]), cons)
    try:
        prob.solve(solver=solver)
    except cp.error.SolverError as exc:
        return None, f"solver error: {exc}"
    if prob.status not in ("optimal", "optimal_inaccurate") or z.value is None:
        return None, prob.status
    return data.unpack(np.asarray(z.value)), prob.status


def _barrier_solve(data):
    """The same problem by the small barrier method of _pdqc_barrier (the default)."""
    from ._pdqc_barrier import Block, maximize_t

    nv = data.size
    it = nv - 1
    kinds = data.kinds
    blocks = [Block(np.arange(nv)[None], np.concatenate([-data.L, -np.eye(data.nt)[None]]))]
    ip = [i for i, k in enumerate(kinds) if k[0] == "P"]
    blocks.append(Block([ip + [it]], [kinds[i][1] for i in ip] + [-np.eye(data.n)]))
    i_tau = [i for i, k in enumerate(kinds) if k[0] == "tau"][0]
    blocks.append(Block([[i_tau]], [np.ones((1, 1))]))
    for r in sorted({r for _, r in data.blocks}):               # D_b >= 0, batched by size
        rows = []
        for b, (_, rb) in enumerate(data.blocks):
            if rb == r:
                rows.append([i for i, k in enumerate(kinds) if k[0] == "D" and k[1] == b])
        blocks.append(Block(rows, _sym_basis(r)))
    a = np.zeros(nv)
    z0 = np.zeros(nv)
    alpha = 1.0 / (data.n + 1 + sum(r for _, r in data.blocks))
    for i, k in enumerate(kinds):
        if k[0] in ("P", "D"):
            a[i] = np.trace(k[-1])
            z0[i] = alpha if np.count_nonzero(k[-1]) == 1 else 0.0     # alpha I
        elif k[0] == "tau":
            a[i] = 1.0
            z0[i] = alpha
    L0 = np.tensordot(z0[:it], data.L, axes=1)
    z0[it] = min(float(np.linalg.eigvalsh(-L0).min()), alpha) - 1.0
    z, info = maximize_t(blocks, a, z0)
    status = info["status"]
    ok = status in ("optimal", "infeasible", "max_iter", "stalled")
    sol = data.unpack(z) if ok else None
    if sol is not None:
        sol["upper_bound"] = info["upper_bound"]
        sol["newton_steps"] = info["newton_steps"]
    return sol, status


def solve_lmi(F, n, nw, Mz, solver=None):
    """max t s.t. (7.16) <= -t I, P >= t I, tau >= 0, D_b >= 0, normalized trace = 1.
    Returns a dict with P, tau, D, G, t, status, solver, time, sizes."""
    t0 = time.perf_counter()
    data = LMIData(F, n, nw, Mz)
    t_setup = time.perf_counter() - t0
    order = [solver] if solver else ["BARRIER", "CLARABEL"]
    sol, status, name = None, None, None
    for s in order:
        name = s.upper()
        if name == "BARRIER":
            sol, status = _barrier_solve(data)
        elif name == "CLARABEL":
            sol, status = _clarabel_solve(data)
        else:
            sol, status = _cvxpy_solve(data, name)
        if sol is not None:
            break
    elapsed = time.perf_counter() - t0
    out = {"status": status, "solver": name, "time_s": elapsed, "setup_s": t_setup,
           "t": None if sol is None else sol["t"], "size": data.nt, "variables": data.size,
           "upper_bound": None if sol is None else sol.get("upper_bound"),
           "newton_steps": None if sol is None else sol.get("newton_steps")}
    if sol is not None:
        out.update(P=sol["P"], tau=sol["tau"], D=sol["D"], G=sol["G"])
    return out


def rescale(sol):
    """Scale the homogeneous solution to lambda_max(P) = 1."""
    s = float(np.linalg.eigvalsh(sol["P"]).max())
    out = dict(sol)
    out["P"] = 0.5 * (sol["P"] + sol["P"].T) / s
    out["tau"] = sol["tau"] / s
    out["D"] = [0.5 * (Db + Db.T) / s for Db in sol["D"]]
    out["G"] = [Gb / s for Gb in sol["G"]]
    return out


def lmi_margin(F, n, nw, Mz, sol):
    """-lambda_max of (7.16) in numpy (independent of cvxpy)."""
    Lm = dv.lmi_7_16(F.M, F.nd, n, nw, sol["P"], sol["tau"], Mz, sol["D"], sol["G"])
    return float(-np.linalg.eigvalsh(Lm).max())


# ------------------------------------------------------------------------------ one horizon
def solve_horizon(model, N, plant_parameter="shared", factorization="thesis", weights=None, step=None,
                  solver=None, feas_tol=1e-8):
    """Build and solve (7.16) for horizon N.  Returns a row: feasibility, sizes, times, margins
    and (when feasible) the rescaled solution under 'solution'."""
    t0 = time.perf_counter()
    F, Mz = build(model, N, plant_parameter, factorization, weights, step)
    t_build = time.perf_counter() - t0
    nw = N * model.m
    sol = solve_lmi(F, model.n, nw, Mz, solver)
    row = {"N": N, "plant_parameter": plant_parameter, "factorization": factorization,
           "lmi_size": sol["size"], "lft_nd": F.nd, "lft_blocks": len(F.blocks),
           "max_repetition": max([r for _, r in F.blocks] or [0]),
           "multiplier_variables": int(sum(r * (r + 1) // 2 + r * (r - 1) // 2 for _, r in F.blocks)),
           "decision_variables": sol["variables"], "build_s": t_build, "solve_s": sol["time_s"],
           "status": sol["status"], "solver": sol["solver"], "t": sol["t"], "t_upper": sol.get("upper_bound"),
           "newton_steps": sol.get("newton_steps"), "feasible": False, "margin": None}
    if sol["t"] is not None and sol["t"] > feas_tol:
        s = rescale(sol)
        margin = lmi_margin(F, model.n, nw, Mz, s)
        row["margin"] = margin
        if margin > 1e-9:
            row["feasible"] = True
            row["solution"] = s
    row["lft"] = F
    row["Mz"] = Mz
    return row


def public_row(row):
    """A scan row as JSON data (no arrays)."""
    keys = ("N", "feasible", "plant_parameter", "factorization", "lmi_size", "lft_nd", "lft_blocks",
            "max_repetition", "multiplier_variables", "decision_variables", "build_s", "solve_s", "status",
            "solver", "t", "t_upper", "newton_steps", "margin")
    return {k: row.get(k) for k in keys}


def format_row(r):
    feas = "feasible" if r["feasible"] else "infeasible"
    t = "-" if r["t"] is None else f"{r['t']:.3e}"
    mg = "-" if r["margin"] is None else f"{r['margin']:.3e}"
    return (f"N={r['N']:3d}  {feas:10s}  LMI {r['lmi_size']:4d}  Theta {r['lft_nd']:4d} in {r['lft_blocks']:3d} blocks "
            f"(r<={r['max_repetition']})  D/G vars {r['multiplier_variables']:4d}  "
            f"solve {r['solve_s']:.2f}s  t*={t}  margin={mg}")


def scan(model, n_max, n_min=1, plant_parameter="shared", factorization="thesis", weights=None,
         solver=None, progress=None, stop_at_first=True, step=None):
    """Solve (7.16) for N = n_min, ..., n_max; stop at the first feasible N unless told not to.
    Returns the rows (with solutions; use public_row for JSON, format_row for a line)."""
    step = L.model_step_lft(model) if step is None else step
    rows = []
    for N in range(int(n_min), int(n_max) + 1):
        row = solve_horizon(model, N, plant_parameter, factorization, weights, step, solver)
        rows.append(row)
        if progress:            # "[k/n]": the progress display's fraction done (lpvcert.cli._common)
            progress(format_row(row) + f"  [{N - int(n_min) + 1}/{int(n_max) - int(n_min) + 1}]")
        if row["feasible"] and stop_at_first:
            break
    return rows


def minimal_horizon(model, n_max, **options):
    """(N_min or None, rows): the smallest N <= n_max for which (7.16) is feasible."""
    rows = scan(model, n_max, **options)
    feas = [r["N"] for r in rows if r["feasible"]]
    return (feas[0] if feas else None), rows


# ------------------------------------------------------------------------------ a necessary condition
def vertex_bound(model, N, plant_parameter="shared", weights=None):
    """max t s.t. the dissipation inequality of the proof of Theorem 7.1 holds with margin t at
    every vertex of the lifted box (no LFT, no multiplier):

        [*]' P [A(rho_plant) B(rho_plant) K_u] - diag(P, 0) + tau [*]' M Psi(P) [K_x(P) 0; 0 I] <= -t I,
        P >= t I,  tau >= 0,  trace(P) + tau = 1.

    (7.16) implies this inequality at every lifted parameter vector, so t* < 0 here means that no
    constant storage P and tau certify horizon N, whatever the multiplier or LFT: a lower bound on
    the horizon Theorem 7.1 can certify.  2^(N n_rho) small LMIs (Clarabel)."""
    import itertools

    import clarabel
    import scipy.sparse as sps

    Q, R, Pf = weights if weights is not None else cost_weights(model)
    bounds = dv.lifted_bounds(model, N, plant_parameter)
    V = np.array(list(itertools.product([0.0, 1.0], repeat=bounds.shape[0])))
    lifted = bounds[:, 0] + V * (bounds[:, 1] - bounds[:, 0])
    A, B, Ap, Bp = dv.step_matrices(model, lifted, N, plant_parameter)
    Qh, Rh = dv.weights(Q, R, Pf, N)
    S = dv.augmented_plant(A, B, Ap, Bp, Qh, "thesis")
    Mz = dv.pdqc_multiplier(Qh, Rh, "thesis")
    n = model.n
    basis = _sym_basis(n)
    coefs = [dv.dissipation_matrix(S, E, 0.0, Mz, n) for E in basis]
    coefs.append(dv.dissipation_matrix(S, np.zeros((n, n)), 1.0, Mz, n))
    K, d = S.shape[0], S.shape[2]
    nv = len(basis) + 2                                         # P, tau, t
    A_l = np.zeros((K, d * (d + 1) // 2, nv))
    for i, Cf in enumerate(coefs):
        A_l[:, :, i] = _svec(Cf)
    A_l[:, :, -1] = _svec(np.eye(d))[None]
    A_p = np.zeros((n * (n + 1) // 2, nv))
    for i, E in enumerate(basis):
        A_p[:, i] = -_svec(E)
    A_p[:, -1] = _svec(np.eye(n))
    A_tau = np.zeros((1, nv))
    A_tau[0, len(basis)] = -1.0
    A_n = np.zeros((1, nv))
    A_n[0, :len(basis)] = [np.trace(E) for E in basis]
    A_n[0, len(basis)] = 1.0
    Amat = sps.csc_matrix(np.vstack([A_n, A_tau, A_p, A_l.reshape(-1, nv)]))
    b = np.zeros(Amat.shape[0])
    b[0] = 1.0
    cones = [clarabel.ZeroConeT(1), clarabel.NonnegativeConeT(1), clarabel.PSDTriangleConeT(n)]
    cones += [clarabel.PSDTriangleConeT(d)] * K
    c = np.zeros(nv)
    c[-1] = -1.0
    st = clarabel.DefaultSettings()
    st.verbose = False
    t0 = time.perf_counter()
    sol = clarabel.DefaultSolver(sps.csc_matrix((nv, nv)), c, Amat, b, cones, st).solve()
    return {"N": N, "t": float(sol.x[-1]), "status": str(sol.status), "vertices": K,
            "time_s": time.perf_counter() - t0}


# ------------------------------------------------------------------------------ region
def certified_region(model, P):
    """The largest level set {x : x'Px <= c} inside {x : |x_j| <= xbar_j} for the states the
    parameters are affine functions of (3.8): where the certificate's box holds.  None when the
    scheduling depends on inputs or some parameter is not an affine function of one state."""
    xbar = model.scheduled_state_bounds()
    u_syms = set(model.u_symbols)
    if any(e.free_symbols & u_syms for e in model.scheduling):
        return None
    covered = set()
    for e in model.scheduling:
        covered |= {s.name for s in e.free_symbols}
    states = [j for j in xbar if model.states[j] in covered]
    if len(states) < len(model.scheduling) or not states:
        return None
    Pinv = np.linalg.inv(P)
    c = min(xbar[j] ** 2 / Pinv[j, j] for j in states)
    area = float(np.pi ** (model.n / 2) / _gamma(model.n / 2 + 1) * c ** (model.n / 2) / np.sqrt(np.linalg.det(P)))
    return {"level": float(c), "state_bounds": {model.states[j]: float(xbar[j]) for j in states},
            "volume": area}


def _gamma(x):
    import math
    return math.gamma(x)


# ------------------------------------------------------------------------------ result
def _block_labels(F, model, N):
    out = []
    nr = model.n_rho
    for i, r in F.blocks:
        step, l = divmod(i, nr)
        out.append({"parameter": model.parameters[l], "param_index": int(i),
                    "step": "plant" if step == N else int(step), "r": int(r)})
    return out


def result_dict(model, row, weights, scan_rows=None, alternative=None):
    F, s, N = row["lft"], row["solution"], row["N"]
    Q, R, Pf = weights
    bounds = dv.lifted_bounds(model, N, row["plant_parameter"])
    box = type(param_box(model))(bounds)

    def direct(lifted):
        A, B, Ap, Bp = dv.step_matrices(model, lifted, N, row["plant_parameter"])
        return dv.augmented_plant(A, B, Ap, Bp, dv.weights(Q, R, Pf, N)[0], row["factorization"])

    rep_box = L.reproduction_error(F, direct, box, samples=300, vertices=False)
    rep_3x = L.reproduction_error(F, direct, box, samples=300, factor=3.0, vertices=False, seed=1)
    labels = _block_labels(F, model, N)
    mult = [dict(lab, D=Db, G=Gb) for lab, Db, Gb in zip(labels, s["D"], s["G"])]
    reps = {}
    for lab in labels:
        reps.setdefault(lab["parameter"], {})[str(lab["step"])] = lab["r"]
    res = {
        "horizon": N,
        "P": s["P"], "tau": s["tau"],
        "multiplier": {"structure": "D/G scalings", "blocks": mult},
        "lft": {"M": F.M, "blocks": [[i, r] for i, r in F.blocks], "n_delta": F.n_delta, "nd": F.nd,
                "rows": {"d": F.nd, "x_next": model.n, "z": F.p - model.n},
                "cols": {"e": F.nd, "x": model.n, "w": N * model.m},
                "repetitions": reps, "reproduction_error": {"box": rep_box, "3x_box": rep_3x},
                "normalization": "rho = c + h delta per lifted parameter, c, h from the box"},
        "weights": {"Q": Q, "R": R, "P_terminal": Pf},
        "box": np.asarray(model.parameter_set, float),
        "plant_parameter": row["plant_parameter"],
        "factorization": row["factorization"],
        "qp_convention": QP_CONVENTION,
        "lmi": LMI_TEXT,
        "lmi_size": row["lmi_size"],
        "margin": {"t": row["t"], "lmi_7_16": row["margin"]},
        "region": certified_region(model, s["P"]),
        "requires": "b >= 0 (U = 0 feasible, e.g. symmetric input bounds); horizon parameters in the box",
    }
    if scan_rows is not None:
        res["scan"] = [public_row(r) for r in scan_rows]
    if alternative is not None:
        res["alternative"] = alternative
    return res


# ------------------------------------------------------------------------------ entry point
def synthesize(model, horizon=None, min_horizon=None, progress=None, plant_parameter="shared",
               factorization="thesis", start_horizon=1, solver=None, report_alternative=True,
               **ignored) -> SynthesisOutcome:
    """Theorem 7.1 certificate: P, tau and D/G scalings satisfying (7.16) at a horizon N.

    Quadratic stability of the closed loop (7.8) with the MPC law (7.5) without terminal
    constraints: the QP is replaced by its PDQC (7.11)/(7.13) and the horizon parameters are
    lifted.  With ``horizon`` the LMI is solved at that N; with ``min_horizon`` the horizons
    ``start_horizon..min_horizon`` are scanned and the smallest feasible N is certified.

    Parameters
    ----------
    model : StateSpaceModel
        A state-space qLPV model whose input bounds contain 0 (so b >= 0).
    horizon : int, optional
        Solve at this N (default: the model's synthesis default).
    min_horizon : int, optional
        Scan up to this N when ``horizon`` is not given (default 30 if neither is set).
    progress : callable, optional
        Called with progress lines (also kept in the outcome's log).
    plant_parameter : {"shared", "independent"}, optional
        Whether the plant's rho_k is the QP's first horizon parameter or lifted separately.
    factorization : {"thesis", "trajectory"}, optional
        The factorization of Pi(P) (module doc).
    start_horizon : int, optional
        First N of the scan.
    solver : str, optional
        None (log-barrier method, Clarabel fallback), "CLARABEL" or "SCS".
    report_alternative : bool, optional
        Also solve with the other ``plant_parameter`` option and report it.
    **ignored
        Other options are ignored.

    Returns
    -------
    SynthesisOutcome
        ``result`` holds P (rescaled to lambda_max(P) = 1), tau, the scalings, the margin,
        the horizon, the scan and the alternative when requested.

    Raises
    ------
    SynthesisError
        If the model is not state-space, the input bounds do not contain 0, A(rho), B(rho)
        have no LFT, or (7.16) is infeasible at every horizon tried.
    """
    if getattr(model, "type", "state-space") != "state-space":
        raise SynthesisError("Theorem 7.1 needs a state-space model")
    if horizon is None and min_horizon is None:
        horizon = model.synthesis_defaults.get("horizon")
        min_horizon = model.synthesis_defaults.get("min_horizon", None if horizon else 30)
    lo = model.input_bounds[:, 0]
    hi = model.input_bounds[:, 1]
    if np.any(lo > 0) or np.any(hi < 0):
        raise SynthesisError("Theorem 7.1 needs U = 0 to be feasible (b >= 0): the input bounds must contain 0")
    weights = cost_weights(model)
    log = []

    def say(msg):
        log.append(msg)
        if progress:
            progress(msg)

    try:
        step = L.model_step_lft(model)
    except L.LFTError as exc:
        raise SynthesisError(f"Theorem 7.1: no LFT of A(rho), B(rho): {exc}", {"lft": str(exc)}) from None
    say(f"one-step LFT of [A B]: repetitions {dict((model.parameters[i], r) for i, r in step.repetitions.items())}")
    other = "independent" if plant_parameter == "shared" else "shared"
    lo_N, hi_N = (int(horizon), int(horizon)) if horizon is not None else (int(start_horizon), int(min_horizon))
    t0 = time.perf_counter()
    rows = scan(model, hi_N, lo_N, plant_parameter, factorization, weights, solver, say, True, step)
    total = time.perf_counter() - t0
    row = rows[-1]
    if not row["feasible"]:
        what = f"N = {horizon}" if horizon is not None else f"any N in {start_horizon}..{min_horizon}"
        raise SynthesisError(f"Theorem 7.1: LMI (7.16) is infeasible for {what} "
                             f"(plant_parameter={plant_parameter}, factorization={factorization})",
                             {"scan": [public_row(r) for r in rows]})
    alternative = None
    if report_alternative:
        alt = scan(model, hi_N, row["N"] if horizon is not None else lo_N, other, factorization, weights,
                   solver, lambda msg: say(f"[{other}] " + msg), True, step)
        feas = [r["N"] for r in alt if r["feasible"]]
        alternative = {"plant_parameter": other, "minimal_horizon": feas[0] if feas else None,
                       "scan": [public_row(r) for r in alt]}
    result = result_dict(model, row, weights, rows if horizon is None else None, alternative)
    settings = {"horizon": row["N"], "requested_horizon": horizon, "min_horizon": min_horizon,
                "start_horizon": start_horizon, "plant_parameter": plant_parameter,
                "factorization": factorization, "normalization": "trace(P)+tau+sum tr(D_b) = 1; rescaled lambda_max(P)=1",
                "solver": solver or "BARRIER (CLARABEL fallback)"}
    solver_info = {"name": row["solver"], "status": row["status"], "time_s": row["solve_s"],
                   "total_time_s": total}
    summary = {"horizon": row["N"], "lmi_size": row["lmi_size"], "lft_nd": row["lft_nd"],
               "tau": result["tau"], "P": result["P"].tolist(), "margin": row["margin"],
               "solve_s": row["solve_s"], "time_s": total, "region": result["region"],
               "alternative_minimal_horizon": alternative["minimal_horizon"] if alternative else None}
    return SynthesisOutcome(METHOD, settings, result, solver_info, summary, log)
