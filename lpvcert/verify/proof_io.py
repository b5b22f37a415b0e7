"""A proof, over the whole parameter box, of the conditions of Theorem 5.1 (and of its tracking
variant (5.19) over the reference set), on the latent state (5.14); numpy, scipy, sympy only.

``prove_io(cert, model, tracking=None, max_cells=..., time_budget_s=..., progress=None) -> report``

The same cells, interval jets, vertex linearization and Weyl bound as lpvcert.verify.proof (its
:func:`~lpvcert.verify.proof.run_cells` runs the branch and bound; the report has the same
format, status "proven" | "sampled").  Y is constant (Theorem 5.1), so no rate pairs are needed.
With K = X(rho) Y^-1, W = alpha Y and A_hat(rho) = [A0^-1 [A_1 .. A_ndy B_1 .. B_ndu]; shift]
(lpvcert.model.io), each condition is a matrix that is positive definite iff it holds strictly:

positivity       S Y S' > 0; alpha > 0.
decrease         (5.18b): P - Phi'P Phi - C_y'QC_y - C_u'RC_u > 0, Phi = A_hat + B_hat K, as
                 D [[Y - Y Q_x Y, (Phi Y)'], [Phi Y, Y]] D' > 0, D = diag(W, W), W ~ chol(Y)^-1
                 (a float matrix), Q_x = C_y'QC_y + C_u'RC_u, Phi Y = A_hat Y + B_hat X (no Y^-1).
                 Phi Y is expanded exactly as G_c + sum_k g_k(rho) G_k (:class:`DecreaseExpansion`:
                 A0^-1 N = C + adj(A0) (N - A0 C) / det A0 with C the centre value, in deviations of
                 the model's atoms from their centre values, exact rationals), so the matrix is
                 M_c + sum_k g_k(rho) M_k with constant congruences M_k = D [[0, G_k'], [G_k, 0]] D'
                 computed once: only scalar jets vary over a cell (a dense congruence applied to
                 an interval matrix would smear its radii over every entry).
input_bound      (5.18c)/(5.19a): [[ubar_i^2/alpha, X_i], [X_i', Y]] > 0  (max_x |K_i x| < ubar_i).
parameter_bound  (5.18d)/(5.19b): rhobar_j^2 - alpha c'Y c > 0 for rho_j = c x + d (every lag).
past_input_bound (5.18e)/(5.19c): ubar_i^2 - alpha Y_jj > 0 for every past input and lag.
reference_set    tracking: over the cells of R, u_s(r) and rho_s(r) keep the room ubar, rhobar
                 to the actual boxes: hi - u_s,i(r) - ubar_i > 0, u_s,i(r) - lo_i - ubar_i > 0,
                 likewise rho_s (covered when varrho reads past outputs only and
                 sum_j B_j = I, so u_s = (A0 - sum_i A_i)(rho_s) r exactly).

ubar, rhobar: regulation the room min(hi, -lo) of the actual input box around u = 0 and the
room of P around rho_s = varrho(0) (a box that excludes them fails); tracking the certificate's
recorded tightened bounds (both halves are proven: the ellipsoid conditions with these numbers,
and the references keep at least this room).  The closed-loop behaviour between the LMIs'
assumptions and the plant (what (5.19) neglects away from rho_s) stays a sampled check of the
grid verifier.
"""
from __future__ import annotations

import numpy as np
import sympy as sp

from ..certificate import CertificateError
from ._interval import (Jet, _dsinc_point, _sinc_point, block, const, from_is, i_add, i_div, i_dsinc, i_matmul,
                        i_mul, i_sinc, i_sub, to_is, up)
from ._interval_expr import ExprJets, MatrixJets, Unsupported, number
from .io_terminal import bound_rows, ingredients, selectors
from .proof import CHUNK, Condition, _Budget, _scalar, _scaling, _unsupported, run_cells


class _XMatrix:
    """X(rho) = sum_b x_b(rho) X_b as a jet."""

    def __init__(self, basis, coeffs, syms):
        self.coeffs = coeffs
        self.f = ExprJets(basis.exprs, syms)

    def __call__(self, jets):
        out = None
        for b, Cb in zip(self.f(jets), self.coeffs):
            if not np.any(Cb):
                continue
            t = b * Jet.constant(Cb)
            out = t if out is None else out + t
        return out if out is not None else Jet.constant(np.zeros(self.coeffs.shape[1:]))


class IOProblem:
    """Everything the cells of P share for an input-output certificate.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : IOModel
        Its model.
    tracking : bool
        The tracking variant (5.19).
    """

    def __init__(self, cert, model, tracking):
        self.model = model
        self.ing = ing = ingredients(cert, model, tracking)
        self.tracking = ing["tracking"]
        self.d, self.n, self.m, self.l = model.n_rho, model.n, model.m, model.l
        self.P = np.asarray(model.parameter_set, float).reshape(self.d, 2)
        self.V = np.zeros((self.d, 2))
        self.constant = True
        self.evaluator = _IOEval
        syms = model.rho_symbols
        self.fX = _XMatrix(ing["X_basis"], ing["X_coeffs"], syms)
        self.Y = ing["Y"]
        self.alpha = float(ing["alpha"])
        self.Cy, self.Cu = selectors(model)
        self.S = _scaling(self.Y)
        self.dec = DecreaseExpansion(model, ing, self.P.mean(axis=1))


def _exact(e):
    """The sympy expression with every Float replaced by its exact binary value (a Rational),
    so that expanding and collecting are exact rational arithmetic."""
    e = sp.sympify(e)
    return e.xreplace({f: sp.Rational(f) for f in e.atoms(sp.Float)})


def _iv(M):
    """A constant interval matrix (m, r) from a matrix of sympy Rationals (lpvcert's number())."""
    R, C = M.shape
    m, r = np.zeros((R, C)), np.zeros((R, C))
    for i in range(R):
        for j in range(C):
            m[i, j], r[i, j] = number(sp.sympify(M[i, j]))
    return m, r


def _centred(point, slope, std):
    """Enclosure of f over the interval a = (m, r) as [f(m) +- (err + slope r)] (mean value:
    |f'| <= slope everywhere) intersected with the standard enclosure ``std(a)``."""
    def enc(a):
        m, r = a
        v, e = point(m)
        rad = up(e + slope * r)
        lo1, hi1 = to_is(v, rad)
        lo2, hi2 = to_is(*std(a))
        return from_is(np.maximum(lo1, lo2), np.minimum(hi1, hi2))
    return enc


# sinc(x) = int_0^1 cos(x t) dt, so |sinc^(k)(x)| <= int_0^1 t^k dt = 1/(k+1) for every real x
_SINC = _centred(_sinc_point, 0.5, i_sinc)
_DSINC = _centred(_dsinc_point, 1.0 / 3.0, i_dsinc)


class _Jets(ExprJets):
    """ExprJets with centred enclosures of sinc and sinc' (tight on small cells anywhere; the
    standard ones fall back to the global ranges for |x| > 4.49 and |x| > 2.08)."""

    def _eval(self, e, env, cache):
        if isinstance(e, sp.sinc) and e not in env:
            hit = cache.get(e)
            if hit is None:
                hit = self._eval(e.args[0], env, cache).apply(_SINC, _DSINC)
                cache[e] = hit
            return hit
        return super()._eval(e, env, cache)


def _shifted_expansion(A0q, Nq, Cq, syms, centre):
    """[(label, g(rho), T)] with  A0^-1 (N - A0 C) = sum g(rho) T  exactly (T rational l x n).

    Every outermost function application a(rho) of A0 and N (cos(rho2), sinc(rho1 + rho2), ...)
    and every bare parameter is written as its centre value (a rational) plus a deviation
    delta_a(rho) = a(rho) - a_c; adj(A0) (N - A0 C) is then a polynomial in the deviations with
    exact rational coefficients, collected per monomial:  g = delta^alpha / det(A0).  Shifted
    atoms keep the monomials nearly uncorrelated (no large coefficient matrices that cancel,
    which the triangle inequality of a cell bound would not see).  When the entries are not
    polynomial in the atoms, one function per entry: g_ij = [adj(A0)(N - A0 C)]_ij / det(A0)."""
    l, n = Nq.shape
    adj = A0q.adjugate() if l > 1 else sp.Matrix([[1]])
    det = sp.expand(A0q.det()) if l > 1 else A0q[0, 0]
    funcs = set()
    for e in list(A0q) + list(Nq):
        funcs |= {f for f in e.atoms(sp.Function)}
    outer = sorted((f for f in funcs if not any(f != g and g.has(f) for g in funcs)), key=str)
    env = dict(zip(syms, [sp.Float(float(v), 53) for v in centre]))
    F = [sp.Dummy(f"F{k}") for k in range(len(outer))]
    Dv = [sp.Dummy(f"d{k}") for k in range(len(outer) + len(syms))]
    centres = [sp.Rational(float(f.xreplace(env).evalf(30))) for f in outer] + [sp.Rational(float(v)) for v in centre]
    dev_expr = [f - c for f, c in zip(outer, centres)] + [s_ - c for s_, c in zip(syms, centres[len(outer):])]
    sub1 = dict(zip(outer, F))
    sub2 = {s_: c + d for s_, c, d in zip(syms, centres[len(outer):], Dv[len(outer):])}
    sub3 = {f: c + d for f, c, d in zip(F, centres, Dv)}
    shift = lambda e: e.xreplace(sub1).xreplace(sub2).xreplace(sub3)  # noqa: E731
    try:
        A0d = A0q.applyfunc(shift)
        Rd = (Nq.applyfunc(shift) - A0d * Cq)
        Pd = (A0d.adjugate() if l > 1 else sp.Matrix([[1]])) * Rd
        coll = {}
        for i in range(l):
            for j in range(n):
                e = sp.expand(Pd[i, j])
                if e == 0:
                    continue
                for mono, coeff in sp.Poly(e, *Dv).terms():
                    if not coeff.is_Rational:
                        raise sp.PolynomialError("not rational")
                    coll.setdefault(mono, sp.zeros(l, n))[i, j] += coeff
    except (sp.PolynomialError, sp.GeneratorsNeeded, ValueError):
        coll = None
    if coll is not None and len(coll) <= 64:
        out = []
        for mono, T in sorted(coll.items()):
            num = sp.Mul(*[d ** k for d, k in zip(dev_expr, mono)])
            out.append((f"delta^{mono}/det A0", num / det, T))
        return out
    R = (Nq - A0q * Cq).applyfunc(sp.expand)
    P = (adj * R).applyfunc(sp.expand)
    out = []
    for i in range(l):
        for j in range(n):
            if P[i, j] != 0:
                T = sp.zeros(l, n)
                T[i, j] = 1
                out.append((f"t[{i},{j}]", P[i, j] / det, T))
    return out


class DecreaseExpansion:
    """The decrease condition (5.18b) expanded in scalar functions of rho.

    (5.18b) as  M(rho) = M_c + sum_k g_k(rho) M_k  with constant symmetric interval matrices
    M_k and scalar functions g_k of rho (see :func:`_decrease`).

    Top rows of A_hat:  T(rho) = A0^-1 N(rho), N = [A_1 .. A_ndy B_1 .. B_ndu].  With a float
    matrix C (the value at the box centre, read as an exact binary rational matrix)

        T = C + A0^-1 (N - A0 C) = C + adj(A0) (N - A0 C) / det(A0)

    exactly; the entries t_ij(rho) = [adj(A0) (N - A0 C)]_ij / det(A0) are sympy expressions
    expanded in exact rational arithmetic (the model's floats as their binary values).
    N - A0 C vanishes at the centre, so the t_ij carry only the genuine rho-dependence of the
    one-step matrix (small), not the large A0(rho) of the row-scaled form.  With
    B_hat X(rho) = sum_b x_b(rho) B_hat X_b, the one-step matrix times Y is exactly

        Phi(rho) Y = G_c + sum_ij t_ij(rho) E_ij Y + sum_b x_b(rho) B_hat X_b,   G_c = [C; shift] Y

    (E_ij the unit matrix of top-row entry (i, j)), so g_k runs over the t_ij and the x_b, and
    every congruence W G_k W' (a rank-one W e_i (e_j' Y W') for the t_ij: no entrywise smearing
    of a dense W over interval radii) is a constant interval matrix computed once.  A zero
    det A0 somewhere in a cell makes the enclosure of 1/det unbounded: the cell stays open (so a
    proven cell also proves A0 invertible on it).

    Parameters
    ----------
    model : IOModel
        The model.
    ing : dict
        The decoded ingredients (lpvcert.verify.io_terminal.ingredients).
    centre : numpy.ndarray
        The expansion point rho_c.
    """

    def __init__(self, model, ing, centre):
        l, n = model.l, model.n
        self.l, self.n = l, n
        A0 = model.A0_expr if model.A0_expr is not None else sp.eye(l)
        N = sp.Matrix.hstack(*model.A_exprs, *model.B_exprs)
        if N.shape != (l, n):
            raise Unsupported("[A_1 .. B_ndu] does not match the latent state")
        A0q = sp.Matrix(A0).applyfunc(_exact)
        Nq = N.applyfunc(_exact)
        Cf = np.array(model.AB(centre)[0][:l], float)     # ~ A0^-1 N at the centre (any float C is exact)
        if not np.all(np.isfinite(Cf)):
            raise Unsupported("A0 is singular at the centre of the box")
        Cq = sp.Matrix(l, n, [sp.Rational(float(v)) for v in Cf.ravel()])
        terms = _shifted_expansion(A0q, Nq, Cq, list(model.rho_symbols), centre)
        Ah, Bh = model.AB(centre)
        self.shift = Ah[l:]                      # the constant rows of A_hat (0/1 by construction)
        self.Bh = Bh
        Y = ing["Y"]
        Yi = (Y, np.zeros_like(Y))
        try:
            W = np.linalg.inv(np.linalg.cholesky(Y))   # any nonsingular float matrix: W Y W' ~ I
        except np.linalg.LinAlgError:
            W = _scaling(Y)
        if not np.all(np.isfinite(W)):
            W = _scaling(Y)
        self.W = W
        Wi, Wti = (W, np.zeros_like(W)), (W.T, np.zeros_like(W))
        cong = lambda G: i_matmul(i_matmul(Wi, G), Wti)  # noqa: E731
        Cy, Cu = selectors(model)
        z = lambda M: (M, np.zeros_like(M))  # noqa: E731
        Qx = i_add(i_matmul(i_matmul(z(Cy.T), z(np.asarray(model.Q, float))), z(Cy)),
                   i_matmul(i_matmul(z(Cu.T), z(np.asarray(model.R, float))), z(Cu)))
        top = cong(i_sub(Yi, i_matmul(i_matmul(Yi, Qx), Yi)))
        Gc = cong(i_matmul(z(np.vstack([Cf, self.shift])), Yi))
        self.Mc = self._sym_block(top, Gc, cong(Yi))
        self.Mk, exprs, self.labels = [], [], []
        zn = np.zeros((n - l, n))
        for label, g, Tq in terms:
            Tm, Tr = _iv(Tq)
            self.Mk.append(self._sym_block(None, cong(i_matmul((np.vstack([Tm, zn]), np.vstack([Tr, zn])), Yi)), None))
            exprs.append(g)
            self.labels.append(label)
        for b, Cb in zip(ing["X_basis"].exprs, ing["X_coeffs"]):
            if not np.any(Cb):
                continue
            self.Mk.append(self._sym_block(None, cong(i_matmul(z(Bh), z(Cb))), None))
            exprs.append(b)
            self.labels.append(f"x[{b}]")
        self.exprs = exprs
        self.f = _Jets(exprs, model.rho_symbols)
        self.C = Cf

    def _sym_block(self, top, G, H):
        """[[top, G'], [G, H]] as an interval matrix (None: zero blocks)."""
        n = self.n
        z = np.zeros((n, n))
        tm, tr = top if top is not None else (z, z)
        hm, hr = H if H is not None else (z, z)
        gm, gr = G
        m = np.block([[tm, gm.T], [gm, hm]])
        r = np.block([[tr, gr.T], [gr, hr]])
        return m, r

    def __call__(self, rho):
        out = Jet.constant(*self.Mc)
        for g, (Mm, Mr) in zip(self.f(rho), self.Mk):
            out = out + g * Jet.constant(Mm, Mr)
        return out


class _IOEval:
    def __init__(self, p, z, layout):
        self.p = p
        self.rho = z[:p.d]
        self._c = {}

    def get(self, key, make):
        if key not in self._c:
            self._c[key] = make()
        return self._c[key]

    def X(self):
        return self.get("X", lambda: self.p.fX(self.rho))


def _decrease(ev):
    """(5.18b) in the form  D [[Y - Y Q_x Y, (Phi Y)'], [Phi Y, Y]] D' > 0,  D = diag(W, W),
    Q_x = C_y'Q C_y + C_u'R C_u, Phi Y = A_hat Y + B_hat X(rho) (no Y^-1 appears).

    Soundness.  For any float W (here ~ chol(Y)^-1) the matrix above positive definite forces D
    nonsingular (else D M D' would be singular), so M = [[Y - Y Q_x Y, Y Phi'], [Phi Y, Y]] > 0;
    its Schur complement in the (2,2) block gives Y > 0 and Y - Y Q_x Y - Y Phi' Y^-1 Phi Y > 0,
    i.e. (congruence with P = Y^-1) P - Phi'P Phi - C_y'QC_y - C_u'RC_u > 0: the decrease of
    (5.18b) with the full stage cost, which is what the grid verifier checks pointwise.
    The matrix is affine in Phi Y = G_c + sum_k g_k(rho) G_k (:class:`DecreaseExpansion`), so
    D M D' = M_c + sum_k g_k(rho) M_k with the congruences M_k = D [[0, G_k'], [G_k, 0]] D'
    computed once as interval matrices; on a cell only the scalar jets of the g_k vary, and the
    cell bound of lpvcert.verify.proof (mean-value form, vertices, Weyl) sees radii
    sum_k |g_k - g_k(c) - grad g_k(c) dz| |M_k|: the dense congruence by W is never applied to an
    interval matrix of width O(cell)."""
    return ev.p.dec(ev.rho)


def _positivity_Y(ev):
    S = ev.p.S
    return Jet.constant(S @ ev.p.Y @ S.T)


def _alpha(ev):
    return Jet.constant(np.array([[ev.p.alpha]]))


def _input(i, ubar):
    def build(ev):
        p = ev.p
        sigma = float(np.sqrt(p.alpha) / ubar)
        corner = i_div(i_mul(const(sigma * ubar), const(sigma * ubar)), const(p.alpha))
        off = (ev.X()[i:i + 1, :] @ Jet.constant(p.S.T)) * sigma
        return block([[_scalar(corner), off], [off.T, Jet.constant(p.S @ p.Y @ p.S.T)]])
    return build


def _row_bound(c, b):
    """1 - alpha c'Y c / b^2 > 0 (a constant: enclosed with its rounding)."""
    def build(ev):
        p = ev.p
        cy = i_matmul(i_matmul((c[None], np.zeros((1, len(c)))), (p.Y, np.zeros_like(p.Y))),
                      (c[:, None], np.zeros((len(c), 1))))
        q = i_div(i_mul(const(p.alpha), cy), i_mul(const(b), const(b)))
        return Jet.constant(np.ones((1, 1))) - _scalar((np.asarray(q[0]).reshape(1, 1), np.asarray(q[1]).reshape(1, 1)))
    return build


def _violated(reason):
    return {"status": "violated", "cells": 0, "closed": 0, "open": 0, "worst_bound": None, "reason": reason}


def _rooms(p, model):
    """ubar (m,), rhobar (n_rho,) used by the ellipsoid conditions, and notes."""
    notes = {}
    lo_u, hi_u = np.asarray(model.input_bounds, float).T
    lo_p, hi_p = p.P.T
    if not p.tracking:
        ubar = np.minimum(hi_u, -lo_u)
        sm = model.scheduling_map()
        d0 = sm[1] if sm is not None else np.zeros(p.d)
        rhobar = np.array([float(to_is(*i_sub(const(min(hi_p[j] - d0[j], d0[j] - lo_p[j])), const(0.0)))[0])
                           * (1 - 1e-15) for j in range(p.d)]) if p.d else np.zeros(0)
        return ubar, rhobar, notes
    rec = (p.ing["result"].get("bounds") or {})
    try:
        ubar = np.asarray(rec["u"], float).reshape(p.m)
        rhobar = np.asarray(rec["rho"], float).reshape(p.d)
    except (KeyError, TypeError, ValueError):
        raise CertificateError("result.bounds: a tracking certificate records its tightened bounds u, rho") from None
    if not (np.all(np.isfinite(ubar) | np.isinf(hi_u)) and np.all(np.isfinite(rhobar))):
        raise CertificateError("result.bounds: not finite")
    return ubar, rhobar, notes


def conditions(p):
    model = p.model
    conds, notes = [], {}
    conds.append(Condition("positivity", "Y", "rho", _positivity_Y, "lambda_min(S Y S') > 0"))
    conds.append(Condition("positivity", "alpha", "rho", _alpha, "alpha > 0"))
    conds.append(Condition("decrease", "", "rho", _decrease,
                           "diag(W,W)[[Y - Y Qx Y, (A_hat Y + B_hat X)'], [A_hat Y + B_hat X, Y]]diag(W,W)' > 0, "
                           "W ~ chol(Y)^-1, Qx = Cy'Q Cy + Cu'R Cu (5.18b)"))
    ubar, rhobar, notes = _rooms(p, model)
    p.ubar, p.rhobar = ubar, rhobar
    for i in range(p.m):
        if not np.isfinite(ubar[i]):
            continue
        if not ubar[i] > 0:
            notes[f"input_bound[{model.inputs[i]}]"] = _violated(
                f"input_bounds.{model.inputs[i]} = [{model.input_bounds[i, 0]:g}, {model.input_bounds[i, 1]:g}] "
                "leaves no room around the steady input")
            continue
        conds.append(Condition("input_bound", model.inputs[i], "rho", _input(i, float(ubar[i])),
                               "[[ubar^2/alpha, X_i], [X_i', Y]] > 0 (5.18c)/(5.19a)"))
    rows = bound_rows(model)
    if rows is None:
        raise Unsupported("the scheduling is not affine in the latent state: Theorem 5.1 does not apply")
    for kind, lab, c, j in rows:
        b = rhobar[j] if kind == "parameter" else ubar[j]
        name = f"{lab.get('parameter') or lab.get('input')}@{lab['lag']}"
        if not np.isfinite(b):
            continue
        if not b > 0:
            notes[f"{kind}_bound[{name}]"] = _violated(f"no room around the steady state for {name}")
            continue
        conds.append(Condition(f"{kind}_bound", name, "rho", _row_bound(np.asarray(c, float), float(b)),
                               "1 - alpha c'Yc / bound^2 > 0 " + ("(5.18d)/(5.19b)" if kind == "parameter"
                                                                  else "(5.18e)/(5.19c)")))
    return conds, notes


# ------------------------------------------------------------------ the reference set (tracking)
class RefProblem:
    """Cells of R for the tracking conditions: u_s(r), rho_s(r) keep the room ubar, rhobar.

    Parameters
    ----------
    p : IOProblem
        The problem on P.
    model : IOModel
        The model.
    """

    def __init__(self, p, model):
        self.model = model
        R = np.asarray(model.reference_set, float)
        self.P = R.reshape(model.l, 2)
        self.d = model.l
        self.V = np.zeros((self.d, 2))
        self.constant = True
        self.evaluator = _RefEval
        sm = model.scheduling_map()
        if sm is None:
            raise Unsupported("the scheduling is not affine in the latent state")
        C, d0 = sm
        l, ny = model.l, model.l * model.ndy
        if np.any(C[:, ny:]):
            raise Unsupported("the scheduling reads past inputs: u_s is a fixed point, not enclosed")
        if sp.simplify(sum(model.B_exprs, sp.zeros(l, model.m)) - sp.eye(l)) != sp.zeros(l, model.m):
            raise Unsupported("sum_j B_j is not the identity: u_s = v(r) needs an interval solve")
        self.Cr = sum(C[:, k * l:(k + 1) * l] for k in range(model.ndy))    # rho_s = Cr r + d0
        self.d0 = d0
        syms = model.rho_symbols
        A0 = model.A0_expr if model.A0_expr is not None else sp.eye(l)
        self.fH = MatrixJets(A0 - sum(model.A_exprs, sp.zeros(l, l)), syms)
        self.ubar, self.rhobar = p.ubar, p.rhobar


class _RefEval:
    def __init__(self, q, z, layout):
        self.q = q
        self.r = z[:q.d]
        self._c = {}

    def rho_s(self):
        if "rho" not in self._c:
            q = self.q
            out = []
            for j in range(q.Cr.shape[0]):
                e = Jet.constant(np.array(q.d0[j]))
                for k in range(q.d):
                    if q.Cr[j, k]:
                        e = e + self.r[k] * Jet.constant(np.array(q.Cr[j, k]))
                out.append(e)
            self._c["rho"] = out
        return self._c["rho"]

    def u_s(self):
        if "u" not in self._c:
            H = self.q.fH(self.rho_s())
            out = []
            for i in range(H.shape[0]):
                e = None
                for k in range(self.q.d):
                    t = H[i:i + 1, k:k + 1] * _as11(self.r[k])
                    e = t if e is None else e + t
                out.append(e)
            self._c["u"] = out
        return self._c["u"]


def _as11(j):
    """A scalar jet as a 1x1 matrix jet."""
    gm = None if j.gm is None else j.gm[..., None, None]
    gr = None if j.gr is None else j.gr[..., None, None]
    return Jet(j.m[..., None, None], j.r[..., None, None], gm, gr)


def _room(kind, i, upper):
    """hi - f - bar > 0 (upper) or f - lo - bar > 0 for f = u_s,i or rho_s,i."""
    def build(ev):
        q = ev.q
        if kind == "u":
            f = ev.u_s()[i]
            lo, hi = q.model.input_bounds[i]
            bar = q.ubar[i]
        else:
            f = _as11(ev.rho_s()[i])
            lo, hi = q.model.parameter_set[i]
            bar = q.rhobar[i]
        if upper:
            return Jet.constant(np.array([[hi - bar]]), np.array([[abs(hi - bar) * 4e-16]])) - f
        return f - Jet.constant(np.array([[lo + bar]]), np.array([[abs(lo + bar) * 4e-16]]))
    return build


def _reference_conditions(q):
    conds = []
    for i in range(q.model.m):
        if np.isfinite(q.ubar[i]):
            for up_ in (True, False):
                conds.append(Condition("reference_set", f"u_s[{q.model.inputs[i]}]{'<' if up_ else '>'}",
                                       "rho", _room("u", i, up_), "u_s(r) keeps ubar to the input box (5.19a)"))
    for j in range(q.model.n_rho):
        for up_ in (True, False):
            conds.append(Condition("reference_set", f"rho_s[{q.model.parameters[j]}]{'<' if up_ else '>'}",
                                   "rho", _room("rho", j, up_), "rho_s(r) keeps rhobar to P (5.19b)"))
    return conds


# ------------------------------------------------------------------ entry point
def prove_io(cert, model, tracking=None, max_cells=200_000, time_budget_s=300.0, progress=None, min_width=1e-9,
             chunk=CHUNK, **options):
    """Prove a Theorem 5.1 certificate over the parameter box (and the reference set).

    Prove a Theorem 5.1 certificate (``tracking``: the (5.19) variant; None reads it from the
    result) on the whole parameter box and, for tracking, the reference set (module doc).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : IOModel
        Its model.
    tracking : bool, optional
        The tracking variant; None reads it from the result.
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
    **options
        Refused: an unknown option raises TypeError.

    Returns
    -------
    dict
        The proof report.
    """
    if options:
        raise TypeError(f"prove_io: unknown option(s) {', '.join(sorted(options))}")
    say = progress or (lambda s: None)
    budget = _Budget(max_cells, time_budget_s)
    if getattr(model, "type", None) != "input-output":
        return _unsupported("prove_io covers input-output models", budget)
    try:
        p = IOProblem(cert, model, tracking)
        conds, notes = conditions(p)
    except (Unsupported, CertificateError, np.linalg.LinAlgError) as exc:
        return _unsupported(str(exc), budget)
    rr, ref_note = None, None
    if p.tracking:                        # the reference set first: cheap, and not starved by the decrease
        try:
            q = RefProblem(p, model)
            rr = run_cells(q, _reference_conditions(q), {}, budget, say, min_width, chunk)
        except Unsupported as exc:
            ref_note = str(exc)
    rep = run_cells(p, conds, notes, budget, say, min_width, chunk)
    rep["bounds_used"] = {"u_bar": p.ubar.tolist(), "rho_bar": p.rhobar.tolist()}
    if not p.tracking:
        return rep
    if rr is None:
        rep["conditions"]["reference_set"] = {"status": "not_covered", "cells": 0, "closed": 0, "open": 0,
                                              "worst_bound": None, "reason": ref_note}
        rep["status"] = "sampled"
        rep["failed"].append("reference_set")
        return rep
    rep["conditions"]["reference_set"] = dict(rr["conditions"]["reference_set"], variables="r")
    for k in ("closed", "open"):
        rep[k] += rr[k]
    rep["cells"] = int(budget.cells)
    rep["open_cells"] += [dict(c, r=c.pop("rho")) for c in rr["open_cells"]]
    rep["failed"] += rr["failed"]
    if rr["status"] != "proven":
        rep["status"] = "sampled"
    if rr["worst_bound"] is not None:
        rep["worst_bound"] = min(rep["worst_bound"], rr["worst_bound"]) if rep["worst_bound"] is not None \
            else rr["worst_bound"]
    rep["time_s"] = round(budget.elapsed(), 3)
    rep["budget"]["exhausted"] = bool(budget.exhausted)
    return rep
