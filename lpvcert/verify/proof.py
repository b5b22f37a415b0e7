"""A proof, over the whole parameter box, of the conditions of Theorem 3.1 for state-space
terminal ingredients (Corollary 3.1 and Theorem 3.2 certificates); numpy, scipy, sympy only.

``prove(cert, model, max_cells=..., time_budget_s=..., progress=None) -> report``

Gridding (Remark 3.5) checks the LMIs at points.  Here the box P (and, for parameter-dependent
Y or Z, the set of rate pairs (rho, rho+) with rho in P, rho+ in P, rho+ - rho in V) is covered
by cells, and on each cell every condition is written as a symmetric matrix M(z) that must be
positive definite, z = rho or (rho, rho+).  With interval jets (lpvcert.verify._interval) of
A(rho), B(rho) (and of the Taylor/Euler discretization for continuous-time models), of the
basis functions and of the products forming M, the mean-value form gives entrywise

    M(z) = Mc + Gc dz + R(z),   |R| <= [M(c)].r + sum_i |[dM/dz_i](cell) - Gc_i| w_i

(c the cell's centre, w its half-widths, Mc and Gc_i the float value and slopes at c).
lambda_min of the affine part is concave in dz, so its minimum over the cell is at a vertex;
with Weyl's inequality

    lambda_min(M(z)) >= min_vertices lambda_min(Mc + Gc dz_v) - ||R||_2          (1)

and, zeroth order, lambda_min(M(z)) >= lambda_min(M(c)) - ||M(z) - M(c)||_2.  The larger of the
two lower bounds is the cell's bound; the cell is closed when it is positive.  Cells that do
not close are split (branch and bound) along the coordinate that contributes most, up to a
budget.  The 2-norms are bounded by the Frobenius norm and a Collatz-Wielandt bound of the
entrywise radius matrices; every eigenvalue carries the rounding-safe bound of
:func:`safe_min_eig`.  For M affine in z (Example 3.2, constant ingredients) R = 0 and one cell
closes the whole box.

Conditions, each as a matrix that is positive definite iff the condition holds strictly
(congruences with fixed S = diag(Y(centre))^-1/2, Sz likewise, keep them well scaled; a
congruence does not change definiteness):

positivity     S Y S' (and Sz Z Sz') > 0; alpha > 0.
decrease       the LMI form (3.16b)/(3.12b), affine in Y, X (Theorem 3.2: X = F Y with the
               certificate's F) and in A, B:  D [[Y, *, *, *], [A Y + B X, Y(rho+), *, *],
               [Lq Y, 0, I, *], [Rh X, 0, 0, I]] D' + D (Y Eq Y + X' Er X) D',  D = diag(S, S, I, I),
               Q = Lq'Lq - Eq, R = Rh'Rh - Er (the factorization errors Eq, Er are enclosed, so
               the matrix is exactly equivalent to  P - Phi'P(rho+)Phi - Q - F'RF > 0: the
               decrease covers at least the full stage cost).
invariance     Theorem 3.2, (3.13b): [[Z, Z Phi'], [Phi Z, Z(rho+)]] > 0, Phi = A + B F;
               Corollary 3.1: implied by the decrease (sublevel set of P).
input_bound    (3.16c)/(3.13c): [[u_i^2, g], [g', Z]] > 0 with g = e_i F Z (Z = alpha Y, g = alpha X_i).
state_bound    (3.16d)/(3.13d): 1 - Z_jj / xbar_j^2 > 0 for every scheduled state (3.8).
containment    condition 6: implied by the state bounds when every parameter is an affine
               function of one state (then x in X(rho) keeps varrho(x) in P); otherwise not covered.
rate_consistency  parameter-dependent Y or Z only: the terminal controller's own closed loop keeps
               rho+ - rho in V: for rho_i = c0 + d x_j,  d^2 e_j (Phi - I) Z (Phi - I)' e_j' < v_i^2
               on all of X(rho) (Lemma 3.2; v_i the smaller rate bound; conservative: the whole
               ellipsoid, not only the states with varrho(x) = rho).
successor_bound  parameter-dependent Y or Z only: e_j Phi Z Phi' e_j' < xbar_j^2, so rho(x+) in P
               (implied for constant ingredients, where X is invariant).

Report (the ``proof`` entry of a verification report, see :func:`attach_proof`):

    status        "proven" (every cell of every condition closed) | "sampled"
    cells         cell evaluations, all conditions;  closed, open: leaves that closed / stayed open
    worst_bound   smallest cell bound (when proven: a proven lower bound of the scaled lambda_min)
    time_s, budget {max_cells, time_budget_s, exhausted}, failed [conditions not proven]
    conditions    {name: {status: proven|open|violated|implied|not_applicable|not_covered, cells,
                   closed, open, worst_bound, where, variables, definition, parts: {label: {...}}}}
    open_cells    the worst open cells, violated first: {condition, bound, violated, centre_margin,
                   reason, refinable, rho: [[lo, hi], ...], rho_next: [[lo, hi], ...] (pairs)}
    open_bins     every open cell summarized on a 32-per-axis grid of P (for grid refinement,
                   :func:`open_points`)

The report says ``proven`` only when every cell of every condition closed; otherwise
``sampled`` with the open cells and their worst bound (and ``violated`` where the condition
fails at a cell's centre).  Rigor: interval operations carry a-priori rounding-error bounds
(numpy has no directed rounding), elementary functions are trusted to LIBM_ULPS ulps, and the
lower eigenvalue bounds are verified by a Cholesky factorization with Higham's error bound.
"""
from __future__ import annotations

import inspect
import itertools
import time
from dataclasses import dataclass, field

import numpy as np
import sympy as sp

from ..certificate import CertificateError
from ._interval import U, Jet, block, const, eye, gamma, i_div, i_matmul, i_mul, i_sub, to_is, up
from ._interval_expr import ExprJets, MatrixJets, Unsupported, discretize_jet, number
from .ingredients import load_ingredients

CHUNK = 1024              # cells per vectorized evaluation
MAX_OPEN_LISTED = 100     # open cells listed per condition in the report
MAX_VERTEX_DIMS = 8       # beyond this many varying coordinates, only the zeroth-order bound
OPEN_BINS_PER_AXIS = 32   # the open cells are also summarized on this grid of P ...
MAX_OPEN_BINS = 400       # ... keeping the worst this many bins


# ============================================================== rounding-safe eigenvalues
def _chol_pd(A):
    """Cholesky of a stack of symmetric matrices, column by column; ok[k] False where a pivot
    is not positive.  Returns the factors and ok (the factorization is the textbook one that
    Higham's Theorem 10.3 bounds: R'R = A + dA, |dA| <= gamma_{n+1} |R'||R|)."""
    n = A.shape[-1]
    L = np.zeros_like(A)
    ok = np.all(np.isfinite(A), axis=(-2, -1))
    for j in range(n):
        row = L[:, j, :j]
        s = A[:, j, j] - np.einsum("ki,ki->k", row, row)
        ok &= s > 0
        dj = np.sqrt(np.where(ok, s, 1.0))
        L[:, j, j] = dj
        if j + 1 < n:
            L[:, j + 1:, j] = (A[:, j + 1:, j] - (L[:, j + 1:, :j] @ row[:, :, None])[..., 0]) / dj[:, None]
    return L, ok


def proves_pd_shift(M, s):
    """True where M - s I is proven positive definite (M a stack of exactly symmetric float
    matrices, s per matrix).  The floating-point Cholesky of fl(M - t I), t = s + c, with
    c > gamma_{n+1} tr / (1 - gamma_{n+1}) + the diagonal rounding, certifies it (Rump's
    argument: M - s I = R'R - dA + (t - s) I + diagonal rounding, ||dA|| <= gamma tr/(1-gamma))."""
    M = np.asarray(M, float)
    K, n = M.shape[0], M.shape[-1]
    s = np.broadcast_to(np.asarray(s, float), (K,))
    g = gamma(n + 1)
    diag = np.diagonal(M, axis1=-2, axis2=-1) - s[:, None]
    c = (2.0 * up(g / (1 - g) * np.abs(diag).sum(axis=1) + 2 * U * np.abs(diag).max(axis=1))
         + 8 * U * np.abs(s) + 1e-280 * n * n)    # t - s must be resolvable next to s
    t = s + c
    A = M.copy()
    idx = np.arange(n)
    A[:, idx, idx] = np.diagonal(M, axis1=-2, axis2=-1) - t[:, None]
    _, ok = _chol_pd(A)
    dA = np.diagonal(A, axis1=-2, axis2=-1)
    need = up(g / (1 - g) * np.abs(dA).sum(axis=1) + 2 * U * np.abs(dA).max(axis=1)) + 1e-280 * n * n
    have = (t - s) * (1 - 2 * U)
    return ok & (have > need) & np.isfinite(t)


def safe_min_eig(M):
    """Smallest eigenvalue of each symmetric matrix of a stack (..., n, n), with an error bound.

    Returns (lam, err) (arrays of the stack's shape): lam is the computed lambda_min, and
    ``lam - err`` is a proven lower bound of the true lambda_min of the given (float) matrix,
    verified by a rounding-error-bounded Cholesky factorization of M - (lam - err) I; err starts
    at 64 (n+1)^2 u (||M||_F + |lam|) (well above the backward error of the symmetric
    eigensolver, which also gives |lam - lambda_min| <= err) and is enlarged where the
    verification fails; it is inf where nothing could be verified.  Use ``lam - err > 0`` (not
    ``lam > 0``) to decide that a matrix is positive definite."""
    M = np.asarray(M, float)
    shape, n = M.shape[:-2], M.shape[-1]
    if n == 0:
        return np.full(shape, np.inf), np.zeros(shape)
    Ms = M.reshape((-1, n, n))
    Ms = 0.5 * Ms + 0.5 * np.swapaxes(Ms, -1, -2)
    finite = np.all(np.isfinite(Ms), axis=(-2, -1))
    Mf = np.where(finite[:, None, None], Ms, 0.0)
    lam = np.linalg.eigvalsh(Mf)[:, 0]
    nrm = np.sqrt(np.einsum("kij,kij->k", Mf, Mf))
    err = 64.0 * (n + 1) ** 2 * U * (nrm + np.abs(lam)) + 1e-290
    done = np.zeros(len(lam), bool)
    for _ in range(3):
        todo = np.flatnonzero(~done & finite)
        if todo.size == 0:
            break
        ok = proves_pd_shift(Mf[todo], lam[todo] - err[todo])
        done[todo[ok]] = True
        err[todo[~ok]] *= 1e3
    err = np.where(done, err, np.inf)
    lam = np.where(finite, lam, -np.inf)
    return lam.reshape(shape), err.reshape(shape)


def safe_lower(M):
    """A proven lower bound of lambda_min (see :func:`safe_min_eig`).

    Parameters
    ----------
    M : numpy.ndarray
        Symmetric matrices, (n, n) or (K, n, n).

    Returns
    -------
    numpy.ndarray or float
        lambda_min(M) minus its rounding error bound, per matrix.
    """
    lam, err = safe_min_eig(M)
    return lam - err


def norm2_bound(E):
    """Upper bounds of the spectral norm over entrywise boxes of symmetric matrices.

    Upper bounds of ||Delta||_2 for all symmetric Delta with |Delta| <= E entrywise
    (E a stack of nonnegative matrices): the smaller of the Frobenius norm and a
    Collatz-Wielandt bound max_i (E x)_i / x_i of the spectral radius, both rounded up.

    Parameters
    ----------
    E : numpy.ndarray
        Nonnegative matrices, (K, n, n).

    Returns
    -------
    numpy.ndarray
        (K,) upper bounds (inf where E is not finite).
    """
    E = np.asarray(E, float)
    K, n = E.shape[0], E.shape[-1]
    if n == 0:
        return np.zeros(K)
    E = np.minimum(E, np.swapaxes(E, -1, -2))
    bad = ~np.all(np.isfinite(E), axis=(-2, -1))
    E = np.where(bad[:, None, None], 0.0, E)
    fro = up(np.sqrt(np.einsum("kij,kij->k", E, E)), 2 * n * n + 16)
    x = np.ones((K, n))
    for _ in range(6):
        y = np.einsum("kij,kj->ki", E, x)
        x = y / np.maximum(y.max(axis=1, keepdims=True), 1e-300) + 1e-3
    y = np.einsum("kij,kj->ki", E, x)
    cw = up((y / x).max(axis=1), 2 * n + 16)
    out = np.minimum(fro, cw)
    return np.where(bad, np.inf, out)


# ============================================================== the certificate as jets
def factor_psd(Q):
    """Lq with Lq'Lq ~ Q (rows for the eigenvalues above 1e-12 max) and the enclosure (m, r)
    of the exact error Eq = Lq'Lq - Q."""
    Q = np.asarray(Q, float)
    w, V = np.linalg.eigh(0.5 * (Q + Q.T))
    keep = w > 1e-12 * max(1.0, float(np.abs(w).max(initial=0.0)))
    L = (V[:, keep] * np.sqrt(w[keep])).T
    E = i_sub(i_matmul((L.T, np.zeros_like(L.T)), (L, np.zeros_like(L))), (Q, np.zeros_like(Q)))
    return L, E


def _scaling(M):
    """S = diag(M)^-1/2 (so that S M S' has a unit diagonal).  A diagonal congruence keeps the
    interval radii where they are; a dense one (chol(M)^-1, M^-1/2) smears them over all
    entries through |S| |dM| |S'| and closes far fewer cells (measured on the ADIP)."""
    d = np.abs(np.diag(np.asarray(M, float)))
    ok = np.isfinite(d) & (d > 0)
    return np.diag(1.0 / np.sqrt(np.where(ok, d, 1.0)))


def affine_schedule(model):
    """Per parameter: (state index j, c0, d) when varrho_i = c0 + d x_j (enclosures of c0, d),
    else None (a function of inputs, of several states, or not affine)."""
    out = []
    for e in model.scheduling:
        free = e.free_symbols
        if len(free) != 1:
            out.append(None)
            continue
        (s,) = free
        if s.name not in model.states:
            out.append(None)
            continue
        d = sp.diff(e, s)
        c0 = e.subs(s, 0)
        if d.free_symbols or d == 0 or sp.expand(e - c0 - d * s) != 0:
            out.append(None)
            continue
        out.append((model.states.index(s.name), number(sp.nsimplify(c0) if c0.is_Rational else c0),
                    number(d)))
    return out


def state_bounds(model, sched):
    """xbar_j (3.8), as floats below the exact values: the half-width of P seen through the
    affine scheduling varrho_i = c0 + d x_j, and finite [state_bounds]."""
    out = {}
    for i, info in enumerate(sched):
        if info is None:
            continue
        j, c0, d = info
        lo, hi = model.parameter_set[i]
        dist = np.minimum(to_is(*i_sub(c0, const(lo)))[0], to_is(*i_sub(const(hi), c0))[0])
        b = float(to_is(*i_div(const(max(float(dist), 0.0)), (abs(d[0]), d[1])))[0]) if dist > 0 else 0.0
        out[j] = min(out.get(j, np.inf), max(b, 0.0))
    for j, (lo, hi) in enumerate(model.state_bounds):
        if np.isfinite(lo) or np.isfinite(hi):
            b = min(abs(lo), abs(hi)) if lo < 0 < hi else 0.0
            out[j] = float(min(out.get(j, np.inf), b))
    return out


class _PD:
    """M(rho) = sum_k b_k(rho) M_k as a jet."""

    def __init__(self, pdm, syms):
        self.name = pdm.name
        self.constant = pdm.is_constant
        self.coeffs = pdm.coefficients
        self.f = ExprJets(pdm.basis.exprs, syms)

    def __call__(self, jets):
        out = None
        for b, C in zip(self.f(jets), self.coeffs):
            if not np.any(C):
                continue
            t = b * Jet.constant(C)
            out = t if out is None else out + t
        return out if out is not None else Jet.constant(np.zeros(self.coeffs.shape[1:]))


class Problem:
    """Everything about a certificate that the cell evaluations share.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel
        Its model.
    """

    def __init__(self, cert, model):
        self.model = model
        self.ing = ing = load_ingredients(cert, model)
        self.sublevel = ing.Z is None          # region {x'Px <= alpha} (Corollary 3.1) vs Z (Theorem 3.2)
        self.d, self.n, self.m = model.n_rho, model.n, model.m
        self.P = np.asarray(model.parameter_set, float).reshape(self.d, 2)
        self.V = np.asarray(model.rate_set, float).reshape(self.d, 2)
        syms = model.rho_symbols
        self.fA, self.fB = MatrixJets(model.A_expr, syms), MatrixJets(model.B_expr, syms)
        self.pd = {k: _PD(v, syms) for k, v in (("Y", ing.Y), ("X", ing.X), ("F", ing.F), ("Z", ing.Z))
                   if v is not None}
        self.alpha = ing.alpha
        self.L, EQ = factor_psd(model.Q)
        self.Rh, ER = factor_psd(model.R)
        self.EQ, self.ER = Jet(EQ[0][None], EQ[1][None]), Jet(ER[0][None], ER[1][None])
        centre = self.P.mean(axis=1)
        S = _scaling(ing.Y(centre)[0])
        self.S, self.St = Jet.constant(S), Jet.constant(S.T)
        if ing.Z is not None:
            Sz = _scaling(ing.Z(centre)[0])
        else:
            Sz = S / np.sqrt(self.alpha) if self.alpha and self.alpha > 0 else S
        self.Sz, self.Szt = Jet.constant(Sz), Jet.constant(Sz.T)
        self.sched = affine_schedule(model)
        self.xbar = state_bounds(model, self.sched)
        self.umax = input_room(model)
        self.constant = ing.is_constant

    def depends_on_next(self, name):
        """Whether the ingredient ``name`` depends on rho, so a condition on it needs the pair (rho, rho+).

        Parameters
        ----------
        name : str
            ``"Y"``, ``"X"`` or ``"Z"``.

        Returns
        -------
        bool
            True when the ingredient is stored and not constant.
        """
        return name in self.pd and not self.pd[name].constant


class Eval:
    """Lazily built jets of one batch: A, B, Y, X, F, Z at rho (and Y, Z at rho+).

    Parameters
    ----------
    p : Problem
        The shared data of the certificate.
    z : Jet
        The cell's point(s): rho (layout ``"rho"``) or rho and rho+ stacked (layout ``"pair"``).
    layout : str
        ``"rho"`` or ``"pair"``.
    """

    def __init__(self, p: Problem, z, layout):
        self.p = p
        self.rho = z[:p.d]
        self.nxt = z[p.d:2 * p.d] if layout == "pair" else self.rho
        self._c = {}

    def _get(self, key, make):
        if key not in self._c:
            self._c[key] = make()
        return self._c[key]

    def AB(self):
        """The jets of the discrete-time A(rho), B(rho) (continuous models discretized as in Section 3.5.1).

        Returns
        -------
        tuple of Jet
            A and B.
        """
        def make():
            A, B = self.p.fA(self.rho), self.p.fB(self.rho)
            if self.p.model.time == "continuous":
                disc = self.p.model.discretization
                A, B = discretize_jet(A, B, self.p.model.Ts, disc["method"], disc["order"])
            return A, B
        return self._get("AB", make)

    def pd(self, name, nxt=False):
        """The jet of a stored parameter-dependent ingredient at rho (or rho+).

        Parameters
        ----------
        name : str
            ``"Y"``, ``"X"``, ``"F"`` or ``"Z"``.
        nxt : bool, optional
            At rho+ instead of rho.

        Returns
        -------
        Jet
            The ingredient's jet.
        """
        return self._get((name, nxt), lambda: self.p.pd[name](self.nxt if nxt else self.rho))

    def Y(self, nxt=False):
        """The jet of Y(rho) (or Y(rho+)).

        Parameters
        ----------
        nxt : bool, optional
            At rho+ instead of rho.

        Returns
        -------
        Jet
            Y.
        """
        return self.pd("Y", nxt)

    def X(self):
        """X(rho) = F(rho) Y(rho) (Theorem 3.2: the certificate's F) or the stored X.

        Returns
        -------
        Jet
            X.
        """
        if "F" in self.p.pd:
            return self._get("FY", lambda: self.pd("F") @ self.Y())
        return self.pd("X")

    def F(self):
        """The jet of the terminal controller F(rho).

        Returns
        -------
        Jet
            F.
        """
        return self.pd("F")

    def Z(self, nxt=False):
        """The jet of Z(rho) (or Z(rho+)) of Theorem 3.2.

        Parameters
        ----------
        nxt : bool, optional
            At rho+ instead of rho.

        Returns
        -------
        Jet
            Z.
        """
        return self.pd("Z", nxt)

    def Phi(self):
        """The jet of the terminal loop Phi(rho) = A(rho) + B(rho) F(rho) (Theorem 3.1).

        Returns
        -------
        Jet
            Phi.
        """
        A, B = self.AB()
        return self._get("Phi", lambda: A + B @ self.F())


# ============================================================== conditions
@dataclass
class Condition:
    """A condition to prove over the box: a symmetric matrix that must be positive semidefinite.

    Parameters
    ----------
    group : str
        The condition's name in reports (e.g. ``"decrease"``).
    label : str
        Which instance of the group (an input or state index), or ``""``.
    layout : str
        ``"rho"`` (cells of P) or ``"pair"`` (cells of P x V).
    build : callable
        ``build(Eval) -> Jet``: the symmetric matrix's jet on a batch of cells.
    definition : str
        The condition in words and symbols, for reports.
    refinable : bool, optional
        Whether more synthesis points can repair it.
    """
    group: str
    label: str
    layout: str                       # "rho" | "pair"
    build: object                     # Eval -> symmetric Jet
    definition: str
    refinable: bool = True            # more synthesis points can repair it

    @property
    def name(self):
        """``group`` or ``group[label]``: the name in reports.
        """
        return self.group if self.label == "" else f"{self.group}[{self.label}]"


def _scalar(iv):
    """A 1x1 constant jet from an interval (m, r)."""
    return Jet(np.asarray(iv[0], float).reshape(1, 1, 1), np.asarray(iv[1], float).reshape(1, 1, 1))


def _positivity_Y(ev):
    return ev.p.S @ ev.Y() @ ev.p.St


def _positivity_Z(ev):
    return ev.p.Sz @ ev.Z() @ ev.p.Szt


def _alpha_positive(ev):
    return Jet.constant(np.array([[ev.p.alpha]]))


def _decrease(ev):
    """(3.16b)/(3.12b) after the congruence D = diag(S, S, I, I), with the Q, R factor errors."""
    p = ev.p
    A, B = ev.AB()
    Y, Yn, X = ev.Y(), ev.Y(nxt=True), ev.X()
    top = p.S @ (Y + Y @ p.EQ @ Y + X.T @ p.ER @ X) @ p.St
    G = p.S @ (A @ Y + B @ X) @ p.St
    H = p.S @ Yn @ p.St
    LY = Jet.constant(p.L) @ Y @ p.St if p.L.shape[0] else None
    RX = Jet.constant(p.Rh) @ X @ p.St
    extra = [b for b in (LY, RX) if b is not None]
    k = len(extra)
    rows = [[top, G.T] + [b.T for b in extra], [G, H] + [None] * k]
    for i, b in enumerate(extra):
        rows.append([b, None] + [eye(b.shape[0]) if j == i else None for j in range(k)])
    return block(rows)


def _invariance(ev):
    """(3.13b) after the congruence diag(Sz, Sz)."""
    p = ev.p
    Z, Zn, Phi = ev.Z(), ev.Z(nxt=True), ev.Phi()
    top = p.Sz @ Z @ p.Szt
    G = p.Sz @ Phi @ Z @ p.Szt
    return block([[top, G.T], [G, p.Sz @ Zn @ p.Szt]])


def _bounded_row(ev, g, b):
    """max over X(rho) of |c' x| < b (Lemma 3.2: c' Z c < b^2) as an LMI, for a row g = c' M:

    Corollary 3.1 (Z = alpha Y, g = c' Y):  [[b^2/alpha, g], [g', Y]] > 0;
    Theorem 3.2 (g = c' Z):                 [[b^2, g], [g', Z]] > 0;
    both after the congruence diag(sigma, S) that makes the corner ~1."""
    p = ev.p
    if p.sublevel:
        sigma = float(np.sqrt(p.alpha) / b)
        corner = i_div(i_mul(const(sigma * b), const(sigma * b)), const(p.alpha))
        S, St, M = p.S, p.St, ev.Y()
    else:
        sigma = 1.0 / b
        corner = i_mul(const(sigma * b), const(sigma * b))
        S, St, M = p.Sz, p.Szt, ev.Z()
    off = (g @ St) * sigma
    return block([[_scalar(corner), off], [off.T, S @ M @ St]])


def _input_bound(i):
    def build(ev):
        p = ev.p
        if p.sublevel:
            g = ev.X()[i:i + 1, :]
        else:
            g = ev.F()[i:i + 1, :] @ ev.Z()
        return _bounded_row(ev, g, float(p.umax[i]))
    return build


def _state_bound(j):
    def build(ev):
        p = ev.p
        xb = p.xbar[j]
        if p.sublevel:                       # Z_jj = alpha Y_jj
            zjj = ev.Y()[j:j + 1, j:j + 1] * _scalar(i_div(const(p.alpha), i_mul(const(xb), const(xb))))
        else:
            zjj = ev.Z()[j:j + 1, j:j + 1] * _scalar(i_div(const(1.0), i_mul(const(xb), const(xb))))
        return Jet.constant(np.ones((1, 1))) - zjj
    return build


def _phi_rows(ev, j, kappa):
    """e_j (Phi - kappa I) Z in the units of _bounded_row (Corollary 3.1: e_j (A Y + B X - kappa Y))."""
    p = ev.p
    if p.sublevel:
        A, B = ev.AB()
        M = A @ ev.Y() + B @ ev.X()
        if kappa:
            M = M - ev.Y()
        return M[j:j + 1, :]
    M = ev.Phi() @ ev.Z()
    if kappa:
        M = M - ev.Z()
    return M[j:j + 1, :]


def _rate(i):
    def build(ev):
        p = ev.p
        j, c0, d = p.sched[i]
        v = min(-p.V[i, 0], p.V[i, 1])
        # |d| |e_j (Phi - I) x| <= v  <=>  max |e_j (Phi - I) x| <= v / |d|  (v/|d| rounded down)
        b = float(to_is(*i_div(const(v), (abs(d[0]), d[1])))[0])
        return _bounded_row(ev, _phi_rows(ev, j, 1.0), b)
    return build


def _successor(j):
    def build(ev):
        return _bounded_row(ev, _phi_rows(ev, j, 0.0), ev.p.xbar[j])
    return build


def input_room(model):
    """Per input, the room min(hi_i, -lo_i) of the actual box [lo_i, hi_i] around u = 0: the
    terminal set is symmetric, so max_x F_i x = -min_x F_i x = sqrt(F_i Z F_i') (Lemma 3.2) must
    stay below hi_i and above lo_i.  <= 0 when the box does not contain 0 in its interior
    (then no terminal set exists); inf where unbounded."""
    lo, hi = np.asarray(model.input_bounds, float).T
    return np.minimum(hi, -lo)


def _box_excludes_zero(model, i):
    lo, hi = model.input_bounds[i]
    return {"status": "violated", "cells": 0, "closed": 0, "open": 0, "worst_bound": None,
            "reason": f"input_bounds.{model.inputs[i]} = [{lo:g}, {hi:g}] does not contain 0 in its interior: "
                      "no terminal set around the origin satisfies it"}


def conditions(p: Problem):
    """The conditions to prove, and the ones that are implied, not applicable or not covered.

    Parameters
    ----------
    p : Problem
        The certificate's shared data.

    Returns
    -------
    tuple of (list of Condition, dict)
        The conditions, and notes on the others (name -> why it is implied, not applicable or
        not covered).
    """
    conds, notes = [], {}
    pairY = "pair" if p.depends_on_next("Y") else "rho"
    conds.append(Condition("positivity", "Y", "rho", _positivity_Y, "lambda_min(S Y S') > 0"))
    if p.sublevel:
        conds.append(Condition("positivity", "alpha", "rho", _alpha_positive, "alpha > 0"))
    else:
        conds.append(Condition("positivity", "Z", "rho", _positivity_Z, "lambda_min(Sz Z Sz') > 0"))
    conds.append(Condition("decrease", "", pairY, _decrease,
                           "D [[Y,*,*,*],[AY+BX, Y(rho+),*,*],[Lq Y,0,I,*],[Rh X,0,0,I]] D' + D(Y Eq Y + X'Er X)D' > 0 "
                           "(3.16b)/(3.12b): P - Phi'P(rho+)Phi - Q - F'RF > 0"))
    if not p.sublevel:
        conds.append(Condition("invariance", "", "pair" if p.depends_on_next("Z") else "rho", _invariance,
                               "[[Z, Z Phi'], [Phi Z, Z(rho+)]] > 0 (3.13b)"))
    else:
        notes["invariance"] = {"status": "implied", "reason": "Corollary 3.1: X(rho) is a sublevel set of the "
                               "decreasing x'P(rho)x (Q + F'RF >= 0), so the decrease implies invariance"}
    for i in range(p.m):
        if np.isfinite(p.umax[i]) and not p.umax[i] > 0:
            notes[f"input_bound[{p.model.inputs[i]}]"] = _box_excludes_zero(p.model, i)
        elif np.isfinite(p.umax[i]):
            conds.append(Condition("input_bound", p.model.inputs[i], "rho", _input_bound(i),
                                   "[[u_max^2, e_i F Z], [*, Z]] > 0 (3.16c)/(3.13c)"))
    for j in sorted(p.xbar):
        if not p.xbar[j] > 0:
            notes[f"state_bound[{p.model.states[j]}]"] = {
                "status": "violated", "cells": 0, "closed": 0, "open": 0, "worst_bound": None,
                "reason": f"the bounds of state {p.model.states[j]} (parameter box through (3.8), or "
                          "[state_bounds]) do not contain 0 in their interior"}
            continue
        conds.append(Condition("state_bound", p.model.states[j], "rho", _state_bound(j),
                               "1 - Z_jj / xbar_j^2 > 0 (3.16d)/(3.13d)"))
    uncovered = [p.model.parameters[i] for i, s in enumerate(p.sched) if s is None]
    if p.d == 0:
        notes["containment"] = {"status": "not_applicable", "reason": "no parameters"}
    elif uncovered:
        notes["containment"] = {"status": "not_covered", "reason": f"parameters {', '.join(uncovered)} are not "
                                "affine functions of one state: condition 6 is only sampled"}
    else:
        notes["containment"] = {"status": "implied", "reason": "every parameter is an affine function of one "
                                "state, so the state bounds keep varrho(x) in P on X(rho)"}
    if p.constant or p.d == 0:
        why = "Y and Z are parameter independent: the LMIs never use the rate set"
        notes["rate_consistency"] = {"status": "not_applicable", "reason": why}
        notes["successor_bound"] = {"status": "implied", "reason": "constant ingredients: X is invariant, so x+ "
                                    "stays in X and within the state bounds"}
    else:
        for i in range(p.d):
            if not np.all(np.isfinite(p.V[i])):
                continue
            if p.sched[i] is None:
                notes.setdefault("rate_consistency", {"status": "not_covered",
                                                      "reason": f"parameter {p.model.parameters[i]} is not an "
                                                      "affine function of one state"})
                continue
            conds.append(Condition("rate_consistency", p.model.parameters[i], "rho", _rate(i),
                                   "d^2 e_j (Phi - I) Z (Phi - I)' e_j' < v_i^2 (Lemma 3.2)", refinable=False))
        for j in sorted(j for j in p.xbar if p.xbar[j] > 0):
            conds.append(Condition("successor_bound", p.model.states[j], "rho", _successor(j),
                                   "e_j Phi Z Phi' e_j' < xbar_j^2 (rho(x+) in P)"))
    return conds, notes


# ============================================================== cell bounds
def cell_bounds(J, N, rad):
    """Lower bounds of lambda_min over N cells from the jet J of 2N rows (cells, then centres).

    Returns (bound, upper_at_centre, split_dim).

    Parameters
    ----------
    J : Jet
        The jet of a condition matrix on 2N rows: N cells, then their N centres.
    N : int
        The number of cells.
    rad : numpy.ndarray
        (N, D) half-widths of the cells.

    Returns
    -------
    tuple of numpy.ndarray
        The proven lower bounds (N,), the upper bounds at the centres (N,) and the axis to split
        each cell along (-1: no preference).
    """
    Jx_m = np.broadcast_to(J.m, (2 * N,) + J.m.shape[1:])[:N]
    Jx_r = np.broadcast_to(J.r, (2 * N,) + J.r.shape[1:])[:N]
    Jc_m = np.broadcast_to(J.m, (2 * N,) + J.m.shape[1:])[N:]
    Jc_r = np.broadcast_to(J.r, (2 * N,) + J.r.shape[1:])[N:]
    lam_c, err_c = safe_min_eig(Jc_m)
    upper = lam_c + err_c + norm2_bound(Jc_r)
    D = rad.shape[1]
    if J.gm is None:
        b = lam_c - err_c - norm2_bound(Jc_r)
        return b, upper, np.full(N, -1)        # independent of the variables: splitting is futile
    K = 2 * N
    G_m = np.broadcast_to(J.gm, (K,) + J.gm.shape[1:])[:N]
    G_r = np.broadcast_to(J.gr, (K,) + J.gr.shape[1:])[:N]
    Gc_m = np.broadcast_to(J.gm, (K,) + J.gm.shape[1:])[N:]
    w = rad[:, :, None, None]
    # zeroth order: |M(z) - M(c)| <= min(naive, centred form)
    magG = np.abs(G_m) + G_r
    E0 = np.minimum(up(np.abs(Jx_m - Jc_m) + Jx_r + Jc_r), up(Jc_r + (w * magG).sum(axis=1), 2 * D + 16))
    b0 = lam_c - err_c - norm2_bound(E0)
    # split where the first-order remainder comes from; the gradient breaks ties (affine axes)
    dG = np.abs(G_m - Gc_m) + G_r
    split = np.argmax(rad * (np.sqrt(np.einsum("kdij,kdij->kd", dG, dG))
                             + 1e-3 * np.sqrt(np.einsum("kdij,kdij->kd", magG, magG)) + 1e-300), axis=1)
    need = b0 <= 0
    b1 = np.full(N, -np.inf)
    if np.any(need):
        b1[need] = _first_order(Jc_m[need], Jc_r[need], G_m[need], G_r[need], Gc_m[need], rad[need])
    return np.maximum(b0, b1), upper, split


def _first_order(Jc_m, Jc_r, G_m, G_r, Gc_m, rad):
    """The bound (1).  Entrywise (mean value theorem; Lebourg's for Lipschitz entries such as
    abs), M(z) = M(c) + g(xi) dz with g(xi) in [dM](cell), so with the float centre value Mc and
    the float slopes Gc (any matrices: the centre's gradients are only a good choice)
        |M(z) - (Mc + Gc dz)| <= Mc.r + sum_i w_i (|[dM_i].m - Gc_i| + [dM_i].r);
    lambda_min(Mc + Gc dz) is concave in dz, so its minimum over the cell is at a vertex, where
    it is computed in floats (the rounding of the vertex matrices is added to the remainder)."""
    N, D = rad.shape
    w = rad[:, :, None, None]
    step = w * Gc_m                                                   # (N, D, n, n)
    E_rem = Jc_r + (w * (np.abs(G_m - Gc_m) + G_r)).sum(axis=1)
    E_round = gamma(2 * D + 2) * (np.abs(Jc_m) + np.abs(step).sum(axis=1))
    E = up(E_rem + E_round, 4 * D + 16)
    active = np.flatnonzero(np.any(step != 0, axis=(0, 2, 3)))
    if active.size > MAX_VERTEX_DIMS:
        return np.full(N, -np.inf)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=active.size))) if active.size else np.zeros((1, 0))
    Fv = Jc_m[:, None] + np.einsum("vd,kdij->kvij", signs, step[:, active])
    lo = safe_lower(Fv).min(axis=1)
    return lo - norm2_bound(E)


# ============================================================== cells
@dataclass
class _Open:
    bound: float          # lower bound of the cell (-inf: not evaluated)
    lo: np.ndarray
    hi: np.ndarray
    violated: bool        # the condition fails at the cell's centre
    centre: float         # (estimated) margin at the centre
    reason: str

    def key(self):
        rank = 0 if self.violated else (1 if np.isfinite(self.bound) else 2)
        return (rank, self.centre if self.violated else self.bound)


@dataclass
class _State:
    cond: Condition
    D: int
    lo: np.ndarray                    # frontier cells (k, D)
    hi: np.ndarray
    evaluated: int = 0
    closed: int = 0
    closed_min: float = np.inf
    closed_worst: object = None
    open: list = field(default_factory=list)
    floor: float = 0.0                # after a violation: no splitting below this relative size
    error: str = ""


def _initial(p: Problem, layout):
    lo, hi = p.P[:, 0].copy(), p.P[:, 1].copy()
    if layout == "rho":
        return lo[None], hi[None]
    return _tighten(p, np.concatenate([lo, lo])[None], np.concatenate([hi, hi])[None])


def _tighten(p: Problem, lo, hi):
    """Pair cells: rho+ in (rho + V) and rho in (rho+ - V), rounded outward; empty cells dropped."""
    d = p.d
    Vlo, Vhi = p.V[:, 0], p.V[:, 1]
    lo, hi = lo.copy(), hi.copy()
    with np.errstate(invalid="ignore"):
        for _ in range(2):
            lo[:, d:] = np.maximum(lo[:, d:], np.nextafter(lo[:, :d] + Vlo, -np.inf))
            hi[:, d:] = np.minimum(hi[:, d:], np.nextafter(hi[:, :d] + Vhi, np.inf))
            lo[:, :d] = np.maximum(lo[:, :d], np.nextafter(lo[:, d:] - Vhi, -np.inf))
            hi[:, :d] = np.minimum(hi[:, :d], np.nextafter(hi[:, d:] - Vlo, np.inf))
    keep = np.all(lo <= hi, axis=1)
    return lo[keep], hi[keep]


def _admissible_centre(p: Problem, c, layout):
    if layout == "rho":
        return np.ones(len(c), bool)
    dr = c[:, p.d:] - c[:, :p.d]
    return np.all((dr >= p.V[:, 0]) & (dr <= p.V[:, 1]), axis=1)


def _evaluate(p: Problem, cond: Condition, lo, hi):
    """Cell bounds, the (estimated) margin at the centres, violation flags and split axes."""
    c = 0.5 * lo + 0.5 * hi
    rad = up(np.maximum(hi - c, c - lo), 4)
    Z = Jet.variables(np.vstack([c, c]), np.vstack([rad, np.zeros_like(rad)]))
    J = cond.build(getattr(p, "evaluator", Eval)(p, Z, cond.layout)).sym()
    bound, upper, split = cell_bounds(J, len(c), rad)
    violated = (upper < 0) & _admissible_centre(p, c, cond.layout)
    return bound, upper, violated, split


def _box_dict(p, lo, hi, layout):
    d = p.d
    out = {"rho": np.column_stack([lo[:d], hi[:d]]).tolist()}
    if layout == "pair":
        out["rho_next"] = np.column_stack([lo[d:], hi[d:]]).tolist()
    return out


def _rel_size(p, s, lo, hi):
    """Largest side of each cell relative to the box."""
    if s.D == 0:
        return np.zeros(len(lo))
    width = np.maximum(p.P[:, 1] - p.P[:, 0], 1e-300)
    width = np.concatenate([width] * (s.D // p.d))
    return ((hi - lo) / width).max(axis=1)


# ============================================================== the branch and bound
class _Budget:
    def __init__(self, max_cells, time_budget_s):
        self.max_cells, self.time_budget_s = max_cells, time_budget_s
        self.t0 = time.perf_counter()
        self.cells = 0
        self.exhausted = False

    def elapsed(self):
        return time.perf_counter() - self.t0

    def allows(self, more):
        ok = self.cells + more <= self.max_cells and self.elapsed() <= self.time_budget_s
        self.exhausted |= not ok
        return ok


def prove(cert, model, max_cells=200_000, time_budget_s=300.0, progress=None, min_width=1e-9,
          chunk=CHUNK, cell_map=None):
    """Prove the certificate's conditions on the whole parameter box (see the module doc).

    ``max_cells`` bounds the number of cell evaluations (all conditions together),
    ``time_budget_s`` the wall time; ``min_width`` (relative to the box) stops splitting.
    Returns the report {status: proven|sampled, cells, closed, open, worst_bound, time_s,
    conditions: {name: {...}}, open_cells: [...], ...}.  ``cell_map``: see :func:`run_cells`.

    Parameters
    ----------
    cert : dict
        A state-space terminal-ingredient certificate as JSON data.
    model : StateSpaceModel
        Its model.
    max_cells : int, optional
        The budget of cell evaluations.
    time_budget_s : float, optional
        The budget of wall time.
    progress : callable, optional
        Called with progress lines.
    min_width : float, optional
        The relative cell width below which cells are not split.
    chunk : int, optional
        Cells per vectorized evaluation.
    cell_map : callable, optional
        Evaluates a pass's chunks elsewhere (see :func:`run_cells`).

    Returns
    -------
    dict
        The proof report; ``status`` "proven" only when every cell closed.
    """
    say = progress or (lambda s: None)
    budget = _Budget(max_cells, time_budget_s)
    if getattr(model, "type", None) != "state-space":
        return _unsupported("prove() covers state-space terminal ingredients (prove_io: input-output, "
                            "prove_dissipation: Theorem 7.1)", budget)
    try:
        p = Problem(cert, model)
        conds, notes = conditions(p)
    except (Unsupported, CertificateError) as exc:
        return _unsupported(str(exc), budget)
    return run_cells(p, conds, notes, budget, say, min_width, chunk, cell_map=cell_map)


def run_cells(p, conds, notes, budget, say, min_width=1e-9, chunk=CHUNK, cell_map=None):
    """The branch and bound over the cells of P (and V).

    The branch and bound over the cells of P (and V) for a list of Conditions; ``p`` provides
    P, V, d (and what the conditions' builders read through ``Eval``, or its own evaluator
    ``p.evaluator(p, z, layout)``).  Returns the report (see the module doc).

    ``cell_map(jobs) -> results`` (optional; e.g. a process pool or Dask, lpvcert.campaign)
    evaluates a pass's chunks at once: jobs [(condition index, lo, hi)], results in the same
    order, each what :func:`_evaluate` returns or the exception it raised.  The pass is then
    processed in order exactly as without it, so the verdict and the cells are the same.

    Parameters
    ----------
    p : object
        The problem: P, V, d, and what the builders read.
    conds : list of Condition
        The conditions.
    notes : dict
        The conditions that are not proved here, and why.
    budget : dict
        ``max_cells`` and ``time_budget_s``.
    say : callable
        Called with progress lines.
    min_width : float, optional
        The relative cell width below which cells are not split.
    chunk : int, optional
        Cells per vectorized evaluation.
    cell_map : callable, optional
        ``cell_map(jobs) -> results``.

    Returns
    -------
    dict
        The proof report.
    """
    states = [_State(cd, 0, *_initial(p, cd.layout)) for cd in conds]
    for s in states:
        s.D = s.lo.shape[1]
    pairs = any(s.cond.layout == "pair" for s in states)
    _tell(say, f"proof: {len(conds)} conditions on P{' x V (rate pairs)' if pairs else ''}; "
          f"budget {budget.max_cells} cells, {budget.time_budget_s:.0f} s", 0.0)
    it = 0
    while any(len(s.lo) for s in states):
        it += 1
        pre = _evaluate_pass(states, budget, chunk, cell_map) if cell_map is not None else [None] * len(states)
        for s, done in zip(states, pre):
            if len(s.lo):
                _iterate(p, s, budget, min_width, chunk, done)
        _tell(say, f"  proof pass {it}: {budget.cells} cells, frontier {sum(len(s.lo) for s in states)}, "
              f"open {sum(len(s.open) for s in states)}, {budget.elapsed():.1f} s", _used(budget))
    return _report(p, states, notes, budget)


def _used(budget):
    """The fraction of the budget used: of the cells or of the time, whichever is larger (<= 1)."""
    cells = budget.cells / budget.max_cells if budget.max_cells else 1.0
    secs = budget.elapsed() / budget.time_budget_s if budget.time_budget_s else 1.0
    return min(1.0, max(cells, secs, 0.0))


def _tell(say, text, fraction):
    """``say(text, fraction=f)`` when the callback takes a ``fraction`` (lpvcert.cli._common.Progress
    shows a percentage and an ETA), else ``say(text)`` (a plain one-argument callable)."""
    try:
        params = inspect.signature(say).parameters.values()
        takes = any(q.name == "fraction" or q.kind is q.VAR_KEYWORD for q in params)
    except (TypeError, ValueError):
        takes = False
    if takes:
        say(text, fraction=fraction)
    else:
        say(text)


def _evaluate_pass(states, budget, chunk, cell_map):
    """{chunk offset: result} per condition for the chunks :func:`_iterate` will evaluate in
    this pass (those within the remaining cell budget), evaluated at once by ``cell_map``."""
    jobs, where, room = [], [], budget.max_cells - budget.cells
    for i, s in enumerate(states):
        for a in range(0, len(s.lo), chunk):
            n = min(chunk, len(s.lo) - a)
            if n <= room:
                room -= n
                jobs.append((i, s.lo[a:a + n], s.hi[a:a + n]))
                where.append((i, a))
    pre = [{} for _ in states]
    for (i, a), r in zip(where, cell_map(jobs) if jobs else []):
        pre[i][a] = r
    return pre


def _iterate(p, s: _State, budget: _Budget, min_width, chunk, done=None):
    """Evaluate the frontier of one condition; close, mark open, or split each cell
    (``done``: results evaluated already, by chunk offset)."""
    lo_all, hi_all = s.lo, s.hi
    new_lo, new_hi = [], []
    for a in range(0, len(lo_all), chunk):
        lo, hi = lo_all[a:a + chunk], hi_all[a:a + chunk]
        if not budget.allows(len(lo)):
            s.open += [_Open(-np.inf, lo[k], hi[k], False, np.nan, "not evaluated (budget spent)")
                       for k in range(len(lo))]
            continue
        try:
            r = done.get(a) if done else None
            if isinstance(r, Exception):
                raise r
            bound, centre, viol, split = r if r is not None else _evaluate(p, s.cond, lo, hi)
        except Unsupported as exc:
            s.error = str(exc)
            s.open += [_Open(-np.inf, lo[k], hi[k], False, np.nan, str(exc)) for k in range(len(lo))]
            continue
        budget.cells += len(lo)
        s.evaluated += len(lo)
        ok = bound > 0
        _record_closed(s, bound, lo, hi, ok)
        fail = np.flatnonzero(~ok)
        size = _rel_size(p, s, lo, hi)
        bad = fail[viol[fail]]
        if bad.size:
            s.floor = max(s.floor, float(size[bad].max()) / 8)
        for k in bad:
            s.open.append(_Open(float(bound[k]), lo[k], hi[k], True, float(centre[k]), "violated at the cell's centre"))
        for k in fail[~viol[fail]]:
            why = None
            if s.D == 0 or split[k] < 0:
                why = "independent of the parameters"
            elif size[k] <= min_width:
                why = "smallest cell size reached"
            elif size[k] <= s.floor:
                why = "not refined further: the condition is violated nearby"
            elif not budget.allows(2 * (len(new_lo) + 1)):
                why = "budget spent"
            if why:
                s.open.append(_Open(float(bound[k]), lo[k], hi[k], False, float(centre[k]), why))
                continue
            a1, b1, a2, b2 = _split(lo[k], hi[k], int(split[k]))
            new_lo += [a1, a2]
            new_hi += [b1, b2]
    s.lo, s.hi = np.zeros((0, s.D)), np.zeros((0, s.D))
    if new_lo:
        L, H = np.array(new_lo), np.array(new_hi)
        s.lo, s.hi = _tighten(p, L, H) if s.cond.layout == "pair" else (L, H)


def _split(lo, hi, k):
    mid = 0.5 * lo[k] + 0.5 * hi[k]
    b1 = hi.copy()
    b1[k] = mid
    a2 = lo.copy()
    a2[k] = mid
    return lo.copy(), b1, a2, hi.copy()


def _record_closed(s: _State, bound, lo, hi, ok):
    if not np.any(ok):
        return
    s.closed += int(ok.sum())
    k = np.flatnonzero(ok)[int(np.argmin(bound[ok]))]
    if bound[k] < s.closed_min:
        s.closed_min = float(bound[k])
        s.closed_worst = (lo[k].copy(), hi[k].copy())


# ============================================================== the report
OK_STATUS = ("proven", "implied", "not_applicable")


def _unsupported(why, budget):
    return {"status": "sampled", "method": "cells", "cells": 0, "closed": 0, "open": 0, "worst_bound": None,
            "time_s": round(budget.elapsed(), 3), "conditions": {}, "open_cells": [], "failed": [],
            "notes": [f"not proven: {why}"], "supported": False}


def _finite(v):
    return float(v) if v is not None and np.isfinite(v) else None


def _part(p, s: _State):
    cd = s.cond
    opened = sorted(s.open, key=_Open.key)
    worst = min([s.closed_min] + [o.bound for o in opened])
    box = (opened[0].lo, opened[0].hi) if opened else s.closed_worst
    status = "proven" if not opened else ("violated" if any(o.violated for o in opened) else "open")
    part = {"status": status, "cells": s.evaluated, "closed": s.closed, "open": len(opened),
            "violated": int(sum(o.violated for o in opened)),
            "worst_bound": None if worst == np.inf else float(worst),
            "where": None if box is None else _box_dict(p, *box, cd.layout),
            "variables": "rho, rho_next" if cd.layout == "pair" else "rho",
            "definition": cd.definition, "refinable": cd.refinable}
    if opened and opened[0].violated:
        part["violation"] = {"centre_margin": opened[0].centre, **_box_dict(p, opened[0].lo, opened[0].hi, cd.layout)}
    if s.error:
        part["error"] = s.error
    cells = [{"condition": cd.name, "bound": float(o.bound), "violated": bool(o.violated),
              "centre_margin": _finite(o.centre), "reason": o.reason, "refinable": cd.refinable,
              **_box_dict(p, o.lo, o.hi, cd.layout)} for o in opened[:MAX_OPEN_LISTED]]
    return part, cells, [o.key() for o in opened[:MAX_OPEN_LISTED]]


def _group(parts):
    st = [q["status"] for q in parts.values()]
    status = "violated" if "violated" in st else ("open" if "open" in st else "proven")
    wb = [q["worst_bound"] for q in parts.values() if q["worst_bound"] is not None]
    worst = min(parts.values(), key=lambda q: q["worst_bound"] if q["worst_bound"] is not None else np.inf)
    return {"status": status, "cells": sum(q["cells"] for q in parts.values()),
            "closed": sum(q["closed"] for q in parts.values()), "open": sum(q["open"] for q in parts.values()),
            "worst_bound": min(wb) if wb else None, "where": worst["where"], "variables": worst["variables"],
            "definition": worst["definition"], "parts": parts}


def _open_bins(p, states, per_axis=OPEN_BINS_PER_AXIS, limit=MAX_OPEN_BINS):
    """Every open cell's rho-centre binned on a per_axis^d grid of P; per bin the worst cell
    (violated first).  A bounded, global picture of where the proof failed (for refinement)."""
    best, span = {}, {}
    width = np.maximum(p.P[:, 1] - p.P[:, 0], 1e-300)
    for s in states:
        for o in s.open:
            c = 0.5 * o.lo[:p.d] + 0.5 * o.hi[:p.d]
            b = tuple(np.clip(((c - p.P[:, 0]) / width * per_axis).astype(int), 0, per_axis - 1))
            key = (s.cond.refinable, b)
            if key not in best or o.key() < best[key][0].key():
                best[key] = (o, s.cond)
            lo, hi = span.get(key, (c, c))
            span[key] = (np.minimum(lo, c), np.maximum(hi, c))
    keys = sorted(best, key=lambda k: best[k][0].key())[:limit]
    out = []
    for k in keys:
        o, cd = best[k]
        out.append({"condition": cd.name, "rho": (0.5 * o.lo[:p.d] + 0.5 * o.hi[:p.d]).tolist(),
                    "size": (o.hi[:p.d] - o.lo[:p.d]).tolist(),
                    "rel_size": float(((o.hi[:p.d] - o.lo[:p.d]) / width).max(initial=0.0)),
                    "span": np.column_stack(span[k]).tolist(),
                    "bound": float(o.bound), "violated": bool(o.violated), "refinable": cd.refinable})
    return out


def _report(p, states, notes, budget):
    groups, cells, keys = {}, [], []
    for s in states:
        part, c, k = _part(p, s)
        groups.setdefault(s.cond.group, {})[s.cond.label or s.cond.group] = part
        cells += c
        keys += k
    conds = {name: _group(parts) for name, parts in groups.items()}
    for name, info in notes.items():
        conds.setdefault(name, {"cells": 0, "closed": 0, "open": 0, "worst_bound": None, **info})
    proven = all(c["status"] in OK_STATUS for c in conds.values())
    bounds = [c["worst_bound"] for c in conds.values() if c.get("worst_bound") is not None]
    order = sorted(range(len(cells)), key=lambda i: keys[i])
    return {
        "status": "proven" if proven else "sampled",
        "method": "cells: interval mean-value form, vertex linearization, Weyl bound",
        "cells": int(budget.cells),
        "closed": int(sum(c["closed"] for c in conds.values())),
        "open": int(sum(c["open"] for c in conds.values())),
        "worst_bound": float(min(bounds)) if bounds else None,
        "time_s": round(budget.elapsed(), 3),
        "conditions": conds,
        "open_cells": [cells[i] for i in order[:MAX_OPEN_LISTED]],
        "open_bins": _open_bins(p, states),
        "failed": [k for k, c in conds.items() if c["status"] not in OK_STATUS],
        "budget": {"max_cells": int(budget.max_cells), "time_budget_s": float(budget.time_budget_s),
                   "exhausted": bool(budget.exhausted)},
        "constant_ingredients": bool(p.constant),
        "rate_pairs": any(c.get("variables") == "rho, rho_next" for c in conds.values()),
        "assumptions": ["IEEE double arithmetic, round to nearest; a-priori rounding-error bounds (no directed rounding)",
                        "numpy's elementary functions accurate to 16 ulps",
                        "bounds are lower bounds of lambda_min of the scaled condition matrices (dimensionless)"],
        "supported": True,
    }


def attach_proof(report, proof):
    """Put the proof into a verification report; the status becomes "proven" when the grid
    verification passed and the proof closed every cell."""
    out = dict(report)
    out["proof"] = proof
    if out.get("status") == "verified" and proof.get("status") == "proven":
        out["status"] = "proven"
    return out


def open_points(proof, refinable_only=True, limit=None):
    """Synthesis points for grid refinement from a proof's open cells, per bin of the summary
    (OPEN_BINS_PER_AXIS per axis of P): the rho-centre of its worst open cell, 3 points per
    axis across the span of its open cells' centres (both ends of a dip and its middle), and
    the corners of a cell larger than a bin (left open by the budget).  Rate pairs need no
    points of their own: for fixed rho every condition is affine in Y(rho+), so the synthesis's
    pairs at the vertices of (rho + V) cover every rho+."""
    pts = []
    for r in (proof.get("open_bins") or [])[:limit]:
        if refinable_only and not r.get("refinable", True):
            continue
        c, h = np.asarray(r["rho"], float), 0.5 * np.asarray(r["size"], float)
        pts.append(c[None])
        sp_ = np.asarray(r.get("span", np.column_stack([c, c])), float).reshape(len(c), 2)
        if len(c) and np.any(sp_[:, 1] > sp_[:, 0]):
            axes = [np.unique(np.linspace(lo, hi, 3)) for lo, hi in sp_]
            pts.append(np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(c), -1).T)
        if len(c) and r.get("rel_size", 0.0) > 1.0 / OPEN_BINS_PER_AXIS:
            pts.append(np.array(list(itertools.product(*[(ci - hi, ci + hi) for ci, hi in zip(c, h)]))))
    return np.vstack(pts) if pts else np.zeros((0, 0))
