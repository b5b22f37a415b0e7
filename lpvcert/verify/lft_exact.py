"""A rigorous bound, over the whole lifted box, of the distance between a stored floating-point
LFT and the model's exact prediction (numpy and sympy only; no code shared with
lpvcert.params.lft or the synthesis).

``lft_distance(model, data, degrees=(5, 6, 7), target=None) -> report`` proves

    sup_{delta in [-1, 1]^n_lift} max-entry | F_u(M, Theta(delta)) - G(delta) | <= E   (entrywise),
    and   sup ||F_u(M, Theta(delta)) - G(delta)||_2 <= eps = ||E||_2-bound,

where G(delta) = G_Psi(c + h delta) is the augmented plant of lpvcert.verify.dissipation
(rows x+, z; columns x, w) built from the model's own sympy matrices, and M, blocks are the
certificate's.  The argument:

1. ``||M11||_2 <= gamma < 1`` (rounding-safe).  Theta is diagonal with |theta_j| <= 1, so
   ||M11 Theta||_2 <= gamma, I - M11 Theta is invertible on the box and the Neumann series
   converges: F_u = M22 + sum_{k>=0} M21 Theta (M11 Theta)^k M12.  Term k is a homogeneous
   polynomial T_{k+1} of degree k+1 in delta, and entrywise
   |M21 Theta (M11 Theta)^k M12| <= |M21| |M11|^k |M12| (|Theta| <= I), so the terms of degree
   > D are bounded by  tail_T = |M21| |M11|^D (sum_j |M11|^j) |M12|  (the sum bounded by
   ||.||_inf geometric series, since ||M11||_inf < 1 is checked too, or by the 2-norm bound).
2. The coefficients of T_d for d <= D are computed exactly in monomials delta^alpha by the
   recursion R_alpha = Theta-selection of M11 R_{alpha - e_i} (rows of parameter i), in
   midpoint-radius interval arithmetic with a-priori rounding bounds.
3. G is a polynomial in delta when A(rho), B(rho) are polynomial in rho: the verifier expands
   A(c + h delta) with sympy in exact rational arithmetic (a sympy Float is a binary number,
   taken exactly), encloses each coefficient in a float interval, and forms the products of
   (7.9)-(7.10) (Phi, Gamma, K_x = -2 Gamma' Qhat Phi) in truncated interval polynomial
   arithmetic up to degree D.  Terms of degree > D are bounded by a majorant: the entrywise
   sums of |coefficients| per degree, propagated through the same products with nonnegative
   matrices (|PQ|_d <= sum_{i+j=d} |P|_i |Q|_j).
4. For |delta_i| <= 1, |sum_alpha c_alpha delta^alpha| <= sum_alpha |c_alpha|, hence
   E = |M22 - G_0| + sum_{1<=|alpha|<=D} (|T_alpha - G_alpha| + radii) + tail_T + tail_G.

If the model is not polynomial in rho the bound is not available (``supported`` False).
"""
from __future__ import annotations

import itertools

import numpy as np
import sympy as sp

from ._interval import U, gamma, up

MAX_MONOMIALS = 200_000


class NotPolynomial(ValueError):
    """The model is not polynomial in rho (or its monomials would overflow): the exact LFT bound is not available.
    """
    pass


# ------------------------------------------------------------------ small rigorous helpers
def _nn_matmul(A, B):
    """An upper bound of the exact product of nonnegative float matrices (batched)."""
    n = A.shape[-1]
    return up((A @ B) * (1.0 + gamma(n + 2)), 2 * n + 16)


def norm2_rect(E):
    """An upper bound of the spectral norm over an entrywise box of matrices.

    An upper bound of ||X||_2 for every X with |X| <= E entrywise (E nonnegative, 2-D):
    the smaller of the Frobenius norm and sqrt(||E||_1 ||E||_inf), rounded up.

    Parameters
    ----------
    E : numpy.ndarray
        A nonnegative (p, q) matrix.

    Returns
    -------
    float
        The bound (0 for an empty matrix, inf when E is not finite).
    """
    E = np.asarray(E, float)
    if E.size == 0:
        return 0.0
    if not np.all(np.isfinite(E)):
        return np.inf
    fro = up(np.sqrt(up(np.sum(E * E), 2 * E.size + 16)), 16)
    r1 = up(E.sum(axis=0).max(), 2 * E.shape[0] + 16)
    ri = up(E.sum(axis=1).max(), 2 * E.shape[1] + 16)
    return float(min(fro, up(np.sqrt(up(r1 * ri)), 16)))


def _rat_interval(q):
    """A float interval (m, r) enclosing the rational q."""
    q = sp.Rational(q)
    m = float(q)
    r = float(abs(q - sp.Rational(m)))
    return m, (np.nextafter(r, np.inf) if r else 0.0)


# ------------------------------------------------------------------ monomials
class Monomials:
    """Exponent vectors over ``nvar`` variables encoded as integers (base ``D+1`` digits).

    Parameters
    ----------
    nvar : int
        The number of variables.
    D : int
        The largest degree.

    Raises
    ------
    NotPolynomial
        When the keys would overflow 62 bits.
    """

    def __init__(self, nvar, D):
        self.nvar, self.D, self.base = nvar, D, D + 1
        if self.base ** nvar >= 2 ** 62:
            raise NotPolynomial(f"{nvar} lifted parameters with degree {D}: monomial keys overflow")
        self.pw = np.array([self.base ** i for i in range(nvar)], dtype=np.int64)

    def key(self, exps):
        """The integer key of an exponent vector.

        Parameters
        ----------
        exps : sequence of int
            The exponents, one per variable.

        Returns
        -------
        int
            The key.
        """
        return int(np.dot(np.asarray(exps, np.int64), self.pw))

    def degree(self, keys):
        """The total degrees of monomials given by their keys.

        Parameters
        ----------
        keys : array-like of int
            Monomial keys.

        Returns
        -------
        numpy.ndarray
            The degrees, shaped like ``keys``.
        """
        keys = np.asarray(keys, np.int64)
        deg = np.zeros(keys.shape, np.int64)
        k = keys.copy()
        for _ in range(self.nvar):
            deg += k % self.base
            k //= self.base
        return deg

    def exponent(self, keys, i):
        """The exponent of variable ``i`` in monomials given by their keys.

        Parameters
        ----------
        keys : array-like of int
            Monomial keys.
        i : int
            The variable.

        Returns
        -------
        numpy.ndarray
            The exponents, shaped like ``keys``.
        """
        return (np.asarray(keys, np.int64) // self.pw[i]) % self.base

    def all_of_degree(self, d):
        """Sorted keys of every monomial of total degree d.

        Parameters
        ----------
        d : int
            The total degree.

        Returns
        -------
        numpy.ndarray
            The keys, sorted.
        """
        if d == 0:
            return np.zeros(1, np.int64)
        combos = np.array(list(itertools.combinations_with_replacement(range(self.nvar), d)), np.int64)
        return np.sort(self.pw[combos].sum(axis=1))


# ------------------------------------------------------------------ interval polynomial matrices
class PolyMat:
    """A matrix polynomial in delta with interval coefficients and a degree majorant.

    sum_alpha [C_alpha] delta^alpha, truncated at degree D, plus a majorant ``prof`` (maxdeg+1,
    r, c) of the entrywise sums of |coefficients| per degree (all degrees, untruncated).

    Parameters
    ----------
    mono : Monomials
        The monomial encoding.
    keys : numpy.ndarray
        The keys of the stored monomials, sorted.
    m, r : numpy.ndarray
        Midpoints and radii of the coefficient matrices, (len(keys), r, c).
    prof : numpy.ndarray
        The majorant per degree, (maxdeg + 1, r, c).
    """

    def __init__(self, mono, keys, m, r, prof):
        self.mono, self.keys, self.m, self.r, self.prof = mono, keys, m, r, prof

    @property
    def shape(self):
        """The shape (r, c) of the matrix.
        """
        return self.prof.shape[1:]

    @classmethod
    def constant(cls, mono, mid, rad=None):
        """A constant matrix (an interval [mid - rad, mid + rad]) as a PolyMat.

        Parameters
        ----------
        mono : Monomials
            The monomial encoding.
        mid : array-like
            The midpoint matrix.
        rad : array-like, optional
            The radius (default 0).

        Returns
        -------
        PolyMat
            The constant polynomial.
        """
        mid = np.atleast_2d(np.asarray(mid, float))
        rad = np.zeros_like(mid) if rad is None else np.asarray(rad, float)
        return cls(mono, np.zeros(1, np.int64), mid[None], rad[None], up(np.abs(mid) + rad)[None])

    @classmethod
    def from_terms(cls, mono, shape, terms):
        """terms: {exponent tuple (over all variables): (mid, rad)} -> PolyMat.

        Parameters
        ----------
        mono : Monomials
            The monomial encoding.
        shape : tuple of int
            The matrix shape (r, c).
        terms : dict
            exponent tuple -> (mid, rad) coefficient matrices.

        Returns
        -------
        PolyMat
            The polynomial matrix.
        """
        maxdeg = max([sum(e) for e in terms] + [0])
        prof = np.zeros((maxdeg + 1,) + shape)
        ks, ms, rs = [], [], []
        for e, (mm, rr) in terms.items():
            d = sum(e)
            prof[d] = up(prof[d] + np.abs(mm) + rr)
            if d <= mono.D:
                ks.append(mono.key(e))
                ms.append(mm)
                rs.append(rr)
        out = cls(mono, np.zeros(0, np.int64), np.zeros((0,) + shape), np.zeros((0,) + shape), prof)
        if ks:
            out = _accumulate(mono, np.array(ks, np.int64), np.array(ms), np.array(rs), prof)
        return out

    def T(self):
        """The transpose, coefficient by coefficient.

        Returns
        -------
        PolyMat
            The transposed polynomial matrix.
        """
        return PolyMat(self.mono, self.keys, np.swapaxes(self.m, 1, 2), np.swapaxes(self.r, 1, 2),
                       np.swapaxes(self.prof, 1, 2))

    def __add__(self, other):
        keys = np.concatenate([self.keys, other.keys])
        m = np.concatenate([self.m, other.m])
        r = np.concatenate([self.r, other.r])
        L = max(len(self.prof), len(other.prof))
        prof = np.zeros((L,) + self.shape)
        prof[:len(self.prof)] += self.prof
        prof[:len(other.prof)] += other.prof
        return _accumulate(self.mono, keys, m, r, up(prof))

    def scale(self, s):
        """s * self for a float s (exact: s is a power of two or the rounding is added).

        Parameters
        ----------
        s : float
            The factor.

        Returns
        -------
        PolyMat
            s times the polynomial, rounding included in the radii.
        """
        m = self.m * s
        return PolyMat(self.mono, self.keys, m, up(abs(s) * self.r + 2 * U * np.abs(m)),
                       up(abs(s) * self.prof))

    def __matmul__(self, other):
        mono, D = self.mono, self.mono.D
        da, db = mono.degree(self.keys), mono.degree(other.keys)
        K, M, R = [], [], []
        n = self.shape[1]
        for i in np.unique(da):
            ia = np.flatnonzero(da == i)
            ib = np.flatnonzero(db <= D - i)
            if ib.size == 0:
                continue
            for a0 in range(0, ia.size, max(1, 20000 // max(ib.size, 1))):
                sa = ia[a0:a0 + max(1, 20000 // max(ib.size, 1))]
                A, B = np.repeat(sa, ib.size), np.tile(ib, sa.size)
                am, ar, bm, br = self.m[A], self.r[A], other.m[B], other.r[B]
                pm = am @ bm
                abm = np.abs(bm)
                pr = up(np.abs(am) @ (br + gamma(n + 2) * abm) + ar @ (abm + br), 2 * n + 16)
                K.append(self.keys[A] + other.keys[B])
                M.append(pm)
                R.append(pr)
        L = len(self.prof) + len(other.prof) - 1
        prof = np.zeros((L,) + (self.shape[0], other.shape[1]))
        for i in range(len(self.prof)):
            for j in range(len(other.prof)):
                prof[i + j] = up(prof[i + j] + _nn_matmul(self.prof[i], other.prof[j]))
        if not K:
            return PolyMat(mono, np.zeros(0, np.int64), np.zeros((0,) + prof.shape[1:]),
                           np.zeros((0,) + prof.shape[1:]), prof)
        return _accumulate(mono, np.concatenate(K), np.concatenate(M), np.concatenate(R), prof)


def _accumulate(mono, keys, m, r, prof):
    """Sum the coefficients of equal monomials, with the rounding of the summation."""
    uk, inv = np.unique(keys, return_inverse=True)
    shape = m.shape[1:]
    S = np.zeros((len(uk),) + shape)
    A = np.zeros_like(S)
    Rr = np.zeros_like(S)
    np.add.at(S, inv, m)
    np.add.at(A, inv, np.abs(m))
    np.add.at(Rr, inv, r)
    cnt = int(np.bincount(inv).max()) if len(inv) else 1
    rad = up(up(Rr, 2 * cnt + 4) + gamma(cnt + 1) * up(A, 2 * cnt + 4), 8)
    return PolyMat(mono, uk, S, rad, prof)


def block(mono, rows):
    """Assemble a block matrix of PolyMats (None = zero, shapes from the rows/columns)."""
    heights = [next(b.shape[0] for b in row if b is not None) for row in rows]
    widths = [next(rows[i][j].shape[1] for i in range(len(rows)) if rows[i][j] is not None)
              for j in range(len(rows[0]))]
    H, W = sum(heights), sum(widths)
    out = None
    r0 = 0
    for row, h in zip(rows, heights):
        c0 = 0
        for b, w in zip(row, widths):
            if b is not None:
                emb = PolyMat(mono, b.keys, np.zeros((len(b.keys), H, W)), np.zeros((len(b.keys), H, W)),
                              np.zeros((len(b.prof), H, W)))
                emb.m[:, r0:r0 + h, c0:c0 + w] = b.m
                emb.r[:, r0:r0 + h, c0:c0 + w] = b.r
                emb.prof[:, r0:r0 + h, c0:c0 + w] = b.prof
                out = emb if out is None else out + emb
            c0 += w
        r0 += h
    return out


# ------------------------------------------------------------------ the model's exact prediction
def _step_poly(mono, expr, syms, offset, centre, half):
    """A(c + h delta) for the variables offset .. offset+d-1 as a PolyMat (exact rationals)."""
    t = sp.symbols(f"t0:{len(syms)}")
    rows, cols = expr.shape
    terms = {}
    for a in range(rows):
        for b in range(cols):
            e = expr[a, b].xreplace({f: sp.Rational(f) for f in expr[a, b].atoms(sp.Float)})
            sub = {s: sp.Rational(float(centre[i])) + sp.Rational(float(half[i])) * t[i] for i, s in enumerate(syms)}
            e = sp.expand(e.xreplace(sub))
            try:
                poly = sp.Poly(e, *t, domain="QQ") if t else None
            except (sp.PolynomialError, sp.CoercionFailed, sp.GeneratorsNeeded):
                raise NotPolynomial(f"entry ({a}, {b}) is not polynomial in the parameters") from None
            if poly is None:
                items = [((), sp.Rational(e))]
            else:
                items = poly.terms()
            for ex, coef in items:
                full = [0] * mono.nvar
                for i, k in enumerate(ex):
                    full[offset + i] = int(k)
                full = tuple(full)
                if full not in terms:
                    terms[full] = (np.zeros((rows, cols)), np.zeros((rows, cols)))
                m_, r_ = _rat_interval(coef)
                terms[full][0][a, b] = m_
                terms[full][1][a, b] = r_
    return PolyMat.from_terms(mono, (rows, cols), terms)


def model_prediction(model, data, D, centre, half):
    """G(delta) (rows x+, z; columns x, w) as a PolyMat truncated at degree D (module doc)."""
    N, plant, fact = data["N"], data["plant"], data["factorization"]
    d, n, m = model.n_rho, model.n, model.m
    nvar = (N + (plant == "independent")) * d
    mono = Monomials(nvar, D)
    syms = list(model.rho_symbols)
    A = [_step_poly(mono, model.A_expr, syms, j * d, centre[j * d:(j + 1) * d], half[j * d:(j + 1) * d])
         for j in range(N)]
    B = [_step_poly(mono, model.B_expr, syms, j * d, centre[j * d:(j + 1) * d], half[j * d:(j + 1) * d])
         for j in range(N)]
    if plant == "shared":
        Ap, Bp = A[0], B[0]
    else:
        o = N * d
        Ap = _step_poly(mono, model.A_expr, syms, o, centre[o:o + d], half[o:o + d])
        Bp = _step_poly(mono, model.B_expr, syms, o, centre[o:o + d], half[o:o + d])
    I = PolyMat.constant(mono, np.eye(n))
    # Phi block i = A_i ... A_0 ; Gamma block (i, j) = A_i ... A_{j+1} B_j
    Phi, T = [], I
    for i in range(N):
        T = A[i] @ T
        Phi.append(T)
    Gam = [[None] * N for _ in range(N)]
    for j in range(N):
        T = B[j]
        for i in range(j, N):
            Gam[i][j] = T
            if i + 1 < N:
                T = A[i + 1] @ T
    zero = lambda r, c: PolyMat.constant(mono, np.zeros((r, c)))  # noqa: E731
    PhiM = block(mono, [[p] for p in Phi])
    GamM = block(mono, [[Gam[i][j] if Gam[i][j] is not None else zero(n, m) for j in range(N)] for i in range(N)])
    from .dissipation import stacked_weights
    Qh, _ = stacked_weights(data["Q"], data["R"], data["Pf"], N)
    if fact == "thesis":
        first = ((GamM.T() @ PolyMat.constant(mono, Qh)) @ PhiM).scale(-2.0)
    else:
        first = PhiM
    nw = N * m
    top = block(mono, [[Ap, Bp, zero(n, nw - m)]] if nw > m else [[Ap, Bp]])
    G = block(mono, [[top],
                     [block(mono, [[first, zero(first.shape[0], nw)]])],
                     [block(mono, [[zero(N * n, n), GamM]])],
                     [block(mono, [[zero(nw, n), PolyMat.constant(mono, np.eye(nw))]])]])
    return mono, G


# ------------------------------------------------------------------ the stored LFT's expansion
def lft_series(mono, M, blocks, nd):
    """Coefficients (mid, rad) of F_u(M, Theta) per monomial up to degree D (dense keys), and the
    entrywise bound of the terms of degree > D.  Raises ValueError when ||M11|| >= 1."""
    D = mono.D
    M11, M12, M21, M22 = M[:nd, :nd], M[:nd, nd:], M[nd:, :nd], M[nd:, nd:]
    A11 = np.abs(M11)
    g2 = norm2_rect(A11)
    ginf = float(up(A11.sum(axis=1).max(), 2 * nd + 16)) if nd else 0.0
    if not g2 < 1:
        raise ValueError(f"||M11||_2 <= {g2:.3g} is not below 1: the Neumann series is not proven to converge")
    rows_of = {}
    k = 0
    for i, r in blocks:
        rows_of.setdefault(int(i), []).extend(range(k, k + r))
        k += r
    rows_of = {i: np.array(v) for i, v in rows_of.items()}
    keys_all, mids, rads = [np.zeros(1, np.int64)], [M22[None]], [np.zeros((1,) + M22.shape)]
    prev_keys, Rm, Rr = None, None, None
    p, q = M22.shape
    for d in range(1, D + 1):
        keys = mono.all_of_degree(d)
        if len(keys) > MAX_MONOMIALS:
            raise ValueError(f"degree {d}: {len(keys)} monomials (limit {MAX_MONOMIALS})")
        Nm = np.zeros((len(keys), nd, q))
        Nr = np.zeros_like(Nm)
        for i, rows in rows_of.items():
            has = mono.exponent(keys, i) > 0
            idx = np.flatnonzero(has)
            if idx.size == 0:
                continue
            if d == 1:
                Nm[idx[:, None], rows[None, :], :] = M12[rows][None]
                continue
            pred = np.searchsorted(prev_keys, keys[idx] - mono.pw[i])
            Mi = M11[rows]                                          # (r_i, nd)
            am = np.einsum("rk,nkq->nrq", Mi, Rm[pred])
            ar = up(np.einsum("rk,nkq->nrq", np.abs(Mi), Rr[pred] + gamma(nd + 2) * np.abs(Rm[pred])), 2 * nd + 16)
            Nm[idx[:, None], rows[None, :], :] = am
            Nr[idx[:, None], rows[None, :], :] = ar
        Tm = np.einsum("pk,nkq->npq", M21, Nm)
        Tr = up(np.einsum("pk,nkq->npq", np.abs(M21), Nr + gamma(nd + 2) * np.abs(Nm)), 2 * nd + 16)
        keys_all.append(keys)
        mids.append(Tm)
        rads.append(Tr)
        prev_keys, Rm, Rr = keys, Nm, Nr
    # tail: sum_{k >= D} |M21| |M11|^k |M12| (degrees > D)
    X = np.abs(M12)
    for _ in range(D):
        X = _nn_matmul(A11, X)
    # sum_j |M11|^j X <= X + |M11| X + (a^2/(1-a)) colmax(X) when ||M11||_inf = ginf < 1
    if ginf < 1:
        AX = _nn_matmul(A11, X)
        S = up(X + AX + up(ginf ** 2 / (1 - ginf) * 1.0000001) * X.max(axis=0, keepdims=True), 16)
    else:
        S = up(np.full_like(X, norm2_rect(X) / (1 - g2)), 16)    # ||sum_j (M11 Theta)^j x||_2 bound
    tail = _nn_matmul(np.abs(M21), S)
    keys = np.concatenate(keys_all)
    order = np.argsort(keys, kind="stable")
    return (keys[order], np.concatenate(mids)[order], np.concatenate(rads)[order], tail,
            {"M11_norm2": g2, "M11_norm_inf": ginf})


def lft_distance(model, data, degrees=(5, 6, 7), target=None):
    """The bound of the module doc; tries the degrees in order until eps < target (if given).

    Parameters
    ----------
    model : StateSpaceModel
        The model.
    data : dict
        The certificate's LFT data (M, blocks, sizes, the box normalization).
    degrees : sequence of int, optional
        The truncation degrees D to try, in order.
    target : float, optional
        Stop at the first degree whose bound eps is below it.

    Returns
    -------
    dict
        ``supported`` and, when supported, ``degree``, ``eps``, ``max_entry``, ...; else ``reason``.
    """
    from .dissipation import lifted_box
    bounds = lifted_box(model, data["N"], data["plant"])
    centre, half = bounds.mean(axis=1), 0.5 * (bounds[:, 1] - bounds[:, 0])
    # the normalization must cover the box exactly: [c - h, c + h] contains [lo, hi]
    for (lo, hi), c, h in zip(bounds, centre, half):
        C, H = sp.Rational(float(c)), sp.Rational(float(h))
        if not (C - H <= sp.Rational(float(lo)) and C + H >= sp.Rational(float(hi))):
            return {"supported": False, "reason": "the normalization rho = c + h delta does not cover the box"}
    M, blocks, nd = data["M"], data["blocks"], data["nd"]
    best = None
    for D in degrees:
        try:
            mono, G = model_prediction(model, data, D, centre, half)
        except NotPolynomial as exc:
            return {"supported": False, "reason": f"A(rho), B(rho) are not polynomial: {exc}"}
        if G.shape != (M.shape[0] - nd, M.shape[1] - nd):
            return {"supported": False, "reason": f"the LFT is {M.shape[0] - nd}x{M.shape[1] - nd}, the plant "
                                                  f"{G.shape[0]}x{G.shape[1]}"}
        try:
            keys, Tm, Tr, tail_T, info = lft_series(mono, M, blocks, nd)
        except ValueError as exc:
            return {"supported": False, "reason": str(exc)}
        pos = np.searchsorted(keys, G.keys)
        if np.any(pos >= len(keys)) or np.any(keys[np.minimum(pos, len(keys) - 1)] != G.keys):
            return {"supported": False, "reason": "a monomial of the plant is missing from the LFT's expansion"}
        Dm, Dr = Tm.copy(), Tr.copy()
        Dm[pos] -= G.m
        Dr[pos] = up(Dr[pos] + G.r + 2 * U * np.abs(Dm[pos]))
        low = up(up(np.abs(Dm) + Dr).sum(axis=0), 2 * len(keys) + 16)
        tail_G = up(G.prof[D + 1:].sum(axis=0), 2 * len(G.prof) + 16) if len(G.prof) > D + 1 else np.zeros_like(low)
        E = up(low + tail_T + tail_G, 8)
        eps = norm2_rect(E)
        best = {"supported": True, "degree": int(D), "eps": eps, "max_entry": float(E.max()),
                "expansion_part": norm2_rect(low), "tail_lft": norm2_rect(tail_T), "tail_plant": norm2_rect(tail_G),
                "monomials": int(len(keys)), "plant_monomials": int(len(G.keys)), **info}
        if target is None or eps < target:
            break
    return best
