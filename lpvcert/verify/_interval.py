"""Interval arithmetic and first-order interval jets, vectorized over cells (numpy only).

An interval is stored in midpoint-radius form (m, r), r >= 0, meaning [m - r, m + r]; arrays of
them are batches (the first axis runs over cells).  numpy has no directed rounding, so every
operation adds an a-priori bound on its own floating-point error: a correctly rounded +, -, *,
/, sqrt has relative error <= u = 2^-53, a matrix product of inner dimension n has entrywise
error <= gamma_n |A| |B| (gamma_n = n u / (1 - n u), any summation order, with or without FMA),
and every computed radius is inflated by ``up`` so that it bounds the exact radius from above.
Elementary functions (sin, cos, exp, ...) are assumed accurate to LIBM_ULPS units in the last
place (numpy's and glibc's are within 1-4); their results are widened by that much.  Underflow
is covered by an absolute TINY added to every radius.

A :class:`Jet` encloses a function f of D variables over a box of them: the value enclosure
[f](box) and the gradient enclosure [grad f](box) (forward-mode automatic differentiation with
intervals).  Evaluated on a degenerate box (radius 0) it encloses f and grad f at a point.
The proof (lpvcert.verify.proof) uses both in the mean-value form

    f(rho) = f(c) + grad f(c) (rho - c) + (grad f(xi) - grad f(c)) (rho - c),   xi in the box.
"""
from __future__ import annotations

import math

import numpy as np

U = 2.0 ** -53
TINY = 1e-300
LIBM_ULPS = 16
_PI = (math.pi, 2 * U * math.pi)   # an enclosure of pi


def up(x, k=16):
    """An upper bound of the exact value of a nonnegative quantity computed in ~k/2 flops."""
    return x * (1.0 + k * U) + TINY


def gamma(n):
    return n * U / (1.0 - n * U)


# ----------------------------------------------------------------------- conversions
def to_is(m, r):
    """Midpoint-radius -> [lo, hi] (rounded outward)."""
    lo, hi = m - r, m + r
    return lo - 2 * U * np.abs(lo) - TINY, hi + 2 * U * np.abs(hi) + TINY


def from_is(lo, hi):
    """[lo, hi] -> midpoint-radius; an unbounded or NaN interval gets m = 0, r = inf."""
    with np.errstate(invalid="ignore", over="ignore"):
        m = 0.5 * lo + 0.5 * hi
        r = up(np.maximum(hi - m, m - lo))
    bad = ~(np.isfinite(m) & np.isfinite(r))
    if np.any(bad):
        m = np.where(bad, 0.0, m)
        r = np.where(bad, np.inf, r)
    return m, r


def widen(lo, hi, k=LIBM_ULPS):
    return lo - k * U * np.abs(lo) - TINY, hi + k * U * np.abs(hi) + TINY


def clean(m, r):
    """NaN anywhere -> the whole line (m = 0, r = inf)."""
    bad = np.isnan(m) | np.isnan(r) | ~np.isfinite(m)
    if np.any(bad):
        m = np.where(bad, 0.0, m)
        r = np.where(bad, np.inf, r)
    return m, r


# ----------------------------------------------------------------------- interval operations
def i_add(a, b):
    m = a[0] + b[0]
    return m, up(a[1] + b[1] + 2 * U * np.abs(m))


def i_neg(a):
    return -a[0], a[1]


def i_sub(a, b):
    return i_add(a, i_neg(b))


def i_mul(a, b):
    am, ar = a
    bm, br = b
    m = am * bm
    with np.errstate(invalid="ignore"):
        r = up(np.abs(am) * br + ar * (np.abs(bm) + br) + 2 * U * np.abs(m))
    return clean(m, r)


def i_matmul(a, b):
    """Interval matrix product (Rump's midpoint-radius form) with its rounding error."""
    am, ar = a
    bm, br = b
    n = am.shape[-1]
    m = am @ bm
    abm = np.abs(bm)
    with np.errstate(invalid="ignore"):
        r = np.abs(am) @ (br + gamma(n + 2) * abm) + ar @ (abm + br)
    return clean(m, up(r, 2 * n + 16))


def i_recip(a):
    lo, hi = to_is(*a)
    ok = (lo > 0) | (hi < 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        nlo, nhi = widen(1.0 / hi, 1.0 / lo, 2)
    nlo = np.where(ok, nlo, -np.inf)
    nhi = np.where(ok, nhi, np.inf)
    return from_is(nlo, nhi)


def i_sqr(a):
    lo, hi = to_is(*a)
    mn = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    mx = np.maximum(np.abs(lo), np.abs(hi))
    l2, h2 = widen(mn * mn, mx * mx, 2)
    return from_is(np.maximum(l2, 0.0), h2)


def i_ipow(a, n):
    """a**n for an integer n >= 0 (exact range: odd powers are monotone, even ones even)."""
    if n == 0:
        return np.ones_like(a[0]), np.zeros_like(a[1])
    if n == 1:
        return a
    lo, hi = to_is(*a)
    if n % 2:
        l, h = widen(np.power(lo, n), np.power(hi, n), n + LIBM_ULPS)
        return from_is(l, h)
    mn = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    mx = np.maximum(np.abs(lo), np.abs(hi))
    l, h = widen(np.power(mn, n), np.power(mx, n), n + LIBM_ULPS)
    return from_is(np.maximum(l, 0.0), h)


def const(x):
    """An enclosure of a real number given as a float (exact) or a (m, r) pair."""
    if isinstance(x, tuple):
        return np.asarray(x[0], float), np.asarray(x[1], float)
    return np.asarray(x, float), np.zeros_like(np.asarray(x, float))


def i_div(a, b):
    return i_mul(a, i_recip(b))


# ----------------------------------------------------------------------- elementary functions
def _monotone(f, increasing=True, domain=None):
    def g(a):
        lo, hi = to_is(*a)
        ok = np.ones(np.shape(lo), bool)
        if domain is not None:
            dlo, dhi = domain
            ok = (lo >= dlo) & (hi <= dhi)
            lo, hi = np.clip(lo, dlo, dhi), np.clip(hi, dlo, dhi)
        with np.errstate(all="ignore"):
            fl, fh = (f(lo), f(hi)) if increasing else (f(hi), f(lo))
        fl, fh = widen(fl, fh)
        return from_is(np.where(ok, fl, -np.inf), np.where(ok, fh, np.inf))
    return g


def _contains(lo, hi, x0, period):
    """Does [lo, hi] contain x0 + k*period for some integer k (decided generously)?"""
    eps = 1e-9 * (1.0 + np.abs(lo) + np.abs(hi))
    with np.errstate(invalid="ignore"):
        k = np.ceil((lo - eps - x0) / period)
        return x0 + k * period <= hi + eps


def _trig(f, top, bottom):
    """sin/cos: endpoint values, widened to +-1 where the interval holds a crest or trough."""
    def g(a):
        lo, hi = to_is(*a)
        with np.errstate(invalid="ignore"):
            flo, fhi = f(lo), f(hi)
        yl, yh = widen(np.minimum(flo, fhi), np.maximum(flo, fhi))
        yh = np.where(_contains(lo, hi, top, 2 * np.pi), 1.0, yh)
        yl = np.where(_contains(lo, hi, bottom, 2 * np.pi), -1.0, yl)
        wide = ~(hi - lo < 6.0)
        yl = np.where(wide, -1.0, np.maximum(yl, -1.0))
        yh = np.where(wide, 1.0, np.minimum(yh, 1.0))
        return from_is(yl, yh)
    return g


i_sin = _trig(np.sin, np.pi / 2, -np.pi / 2)
i_cos = _trig(np.cos, 0.0, np.pi)
i_exp = _monotone(np.exp)
i_log = _monotone(np.log, domain=(0.0, np.inf))
i_sqrt = _monotone(np.sqrt, domain=(0.0, np.inf))
i_atan = _monotone(np.arctan)
i_asin = _monotone(np.arcsin, domain=(-1.0, 1.0))
i_acos = _monotone(np.arccos, increasing=False, domain=(-1.0, 1.0))
i_sinh = _monotone(np.sinh)
i_tanh = _monotone(np.tanh)


def i_tan(a):
    lo, hi = to_is(*a)
    pole = _contains(lo, hi, np.pi / 2, np.pi) | ~(hi - lo < 3.0)
    with np.errstate(all="ignore"):
        fl, fh = widen(np.tan(lo), np.tan(hi))
    return from_is(np.where(pole, -np.inf, fl), np.where(pole, np.inf, fh))


def i_cosh(a):
    lo, hi = to_is(*a)
    mn = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    mx = np.maximum(np.abs(lo), np.abs(hi))
    with np.errstate(over="ignore"):
        fl, fh = widen(np.cosh(mn), np.cosh(mx))
    return from_is(np.maximum(fl, 1.0), fh)


def i_abs(a):
    lo, hi = to_is(*a)
    mn = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    return from_is(mn, np.maximum(np.abs(lo), np.abs(hi)))


def i_sign_hull(a):
    """The set of (generalized) derivatives of |x| over the interval."""
    lo, hi = to_is(*a)
    return from_is(np.where(lo > 0, 1.0, -1.0), np.where(hi < 0, -1.0, 1.0))


# sinc(x) = sin(x)/x (sympy's, unnormalized).  It is even, decreasing on [0, SINC_MONO]
# (its first minimum is at 4.4934..., tan x = x); sinc' is odd, decreasing on [-SINC_D_MONO,
# SINC_D_MONO] (sinc'' < 0 up to 2.0815...).  Outside, the global ranges are used.
SINC_MONO = 4.49
SINC_D_MONO = 2.08


def _sinc_point(x):
    """sin(x)/x with an absolute error bound."""
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(x == 0, 1.0, np.sin(x) / np.where(x == 0, 1.0, x))
    return v, (LIBM_ULPS + 2) * U * np.abs(v) + TINY


def _dsinc_point(x):
    """sinc'(x) = (x cos x - sin x)/x^2 with an absolute error bound: for |x| < 0.5 by its
    alternating series sum_k (-1)^k 2k x^(2k-1)/(2k+1)!, k = 1..7 (the next term bounds the
    truncation error), else by the formula."""
    ax = np.abs(x)
    small = ax < 0.5
    x2 = x * x
    coef = [(-1) ** k * 2 * k / math.factorial(2 * k + 1) for k in range(1, 8)]
    ser = np.zeros_like(x)
    for cf in reversed(coef):
        ser = ser * x2 + cf
    ser = ser * x
    ser_err = 16 * ax ** 15 / math.factorial(17) + 32 * U * (ax / 3) + TINY
    with np.errstate(invalid="ignore", divide="ignore"):
        xs = np.where(small, 1.0, x)
        c, s = xs * np.cos(xs), np.sin(xs)
        direct = (c - s) / (xs * xs)
        dir_err = (LIBM_ULPS + 6) * U * (np.abs(c) + np.abs(s)) / (xs * xs) + 4 * U * np.abs(direct) + TINY
    return np.where(small, ser, direct), np.where(small, ser_err, dir_err)


def i_sinc(a):
    lo, hi = to_is(*a)
    mn = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(np.abs(lo), np.abs(hi)))
    mx = np.maximum(np.abs(lo), np.abs(hi))
    vh, eh = _sinc_point(mn)
    vl, el = _sinc_point(mx)
    ok = mx <= SINC_MONO
    return from_is(np.where(ok, vl - el, -0.2173), np.where(ok, np.minimum(vh + eh, 1.0), 1.0))


def i_dsinc(a):
    lo, hi = to_is(*a)
    ok = (lo >= -SINC_D_MONO) & (hi <= SINC_D_MONO)
    vh, eh = _dsinc_point(np.clip(lo, -SINC_D_MONO, SINC_D_MONO))
    vl, el = _dsinc_point(np.clip(hi, -SINC_D_MONO, SINC_D_MONO))
    return from_is(np.where(ok, vl - el, -0.4363), np.where(ok, vh + eh, 0.4363))


def _d_tan(a):
    return i_add(const(1.0), i_sqr(i_tan(a)))


def _d_atan(a):
    return i_recip(i_add(const(1.0), i_sqr(a)))


def _d_asin(a):
    return i_recip(i_sqrt(i_sub(const(1.0), i_sqr(a))))


def _d_sqrt(a):
    return i_recip(i_mul(const(2.0), i_sqrt(a)))


def _d_tanh(a):
    return i_sub(const(1.0), i_sqr(i_tanh(a)))


# name -> (value enclosure, derivative enclosure)
FUNCS = {
    "sin": (i_sin, i_cos),
    "cos": (i_cos, lambda a: i_neg(i_sin(a))),
    "tan": (i_tan, _d_tan),
    "exp": (i_exp, i_exp),
    "log": (i_log, i_recip),
    "sqrt": (i_sqrt, _d_sqrt),
    "atan": (i_atan, _d_atan),
    "asin": (i_asin, _d_asin),
    "acos": (i_acos, lambda a: i_neg(_d_asin(a))),
    "sinh": (i_sinh, i_cosh),
    "cosh": (i_cosh, i_sinh),
    "tanh": (i_tanh, _d_tanh),
    "sinc": (i_sinc, i_dsinc),
    "Abs": (i_abs, i_sign_hull),
}


# ----------------------------------------------------------------------- jets
def _gx(v):
    """Insert the gradient axis after the batch axis."""
    return v[:, None]


def _pad(x, ndim):
    return x.reshape(x.shape + (1,) * (ndim - x.ndim)) if x.ndim < ndim else x


class Jet:
    """Value and gradient enclosures of a (scalar or matrix) function over a batch of boxes.

    m, r: (K,) + S value midpoints and radii;  gm, gr: (K, D) + S gradients, or None when the
    function does not depend on the variables (a constant)."""

    __slots__ = ("m", "r", "gm", "gr")

    def __init__(self, m, r, gm=None, gr=None):
        self.m, self.r, self.gm, self.gr = m, r, gm, gr

    # ---- construction
    @classmethod
    def constant(cls, value, rad=None):
        v = np.asarray(value, float)[None]
        return cls(v, np.zeros_like(v) if rad is None else np.asarray(rad, float)[None])

    @classmethod
    def variables(cls, center, radius):
        """The D coordinate functions z_i over boxes center +- radius ((K, D) arrays)."""
        K, D = center.shape
        eye = np.broadcast_to(np.eye(D), (K, D, D))
        return [cls(center[:, i], radius[:, i], eye[:, :, i].copy(), np.zeros((K, D)))
                for i in range(D)]

    @property
    def shape(self):
        return self.m.shape[1:]

    @property
    def is_constant(self):
        return self.gm is None

    @property
    def T(self):
        sw = lambda x: None if x is None else np.swapaxes(x, -1, -2)  # noqa: E731
        return Jet(sw(self.m), sw(self.r), sw(self.gm), sw(self.gr))

    def __getitem__(self, idx):
        """Index the trailing (matrix) axes: J[i, :] etc."""
        idx = idx if isinstance(idx, tuple) else (idx,)
        v = (slice(None),) + idx
        g = (slice(None), slice(None)) + idx
        return Jet(self.m[v], self.r[v], None if self.gm is None else self.gm[g],
                   None if self.gr is None else self.gr[g])

    # ---- arithmetic
    def _binary(self, other, op, lin):
        a, b = self, as_jet(other)
        nd = max(a.m.ndim, b.m.ndim)
        am, ar, bm, br = (_pad(a.m, nd), _pad(a.r, nd), _pad(b.m, nd), _pad(b.r, nd))
        m, r = op((am, ar), (bm, br))
        terms = []
        if a.gm is not None:
            terms.append(lin((_pad(a.gm, nd + 1), _pad(a.gr, nd + 1)), (_gx(bm), _gx(br)), "left"))
        if b.gm is not None:
            terms.append(lin((_gx(am), _gx(ar)), (_pad(b.gm, nd + 1), _pad(b.gr, nd + 1)), "right"))
        return Jet(m, r, *_sum(terms))

    def __add__(self, other):
        return self._binary(other, i_add, lambda g, v, side: g if side == "left" else v)

    def __radd__(self, other):
        return self.__add__(other)

    def __neg__(self):
        return Jet(-self.m, self.r, None if self.gm is None else -self.gm, self.gr)

    def __sub__(self, other):
        return self + (-as_jet(other))

    def __rsub__(self, other):
        return as_jet(other) + (-self)

    def __mul__(self, other):
        return self._binary(other, i_mul, lambda a, b, side: i_mul(a, b))

    def __rmul__(self, other):
        return self.__mul__(other)

    def __matmul__(self, other):
        return self._binary(other, i_matmul, lambda a, b, side: i_matmul(a, b))

    def __rmatmul__(self, other):
        return as_jet(other).__matmul__(self)

    def recip(self):
        return self.apply(i_recip, lambda a: i_neg(i_sqr(i_recip(a))))

    def __truediv__(self, other):
        return self * as_jet(other).recip()

    def __rtruediv__(self, other):
        return as_jet(other) * self.recip()

    def ipow(self, n):
        if n < 0:
            return self.ipow(-n).recip()
        if n == 0:
            return Jet.constant(np.ones(self.shape))
        return self.apply(lambda a: i_ipow(a, n),
                          lambda a: i_mul(const(float(n)), i_ipow(a, n - 1)))

    def apply(self, f, df):
        """Elementwise function with value enclosure f and derivative enclosure df."""
        m, r = f((self.m, self.r))
        if self.gm is None:
            return Jet(m, r)
        dm, dr = df((self.m, self.r))
        gm, gr = i_mul((_gx(dm), _gx(dr)), (self.gm, self.gr))
        return Jet(m, r, gm, gr)

    def func(self, name):
        f, df = FUNCS[name]
        return self.apply(f, df)

    def sym(self):
        """(J + J')/2 for a jet of symmetric matrices (encloses the same symmetric values)."""
        def s(m, r):
            mt, rt = np.swapaxes(m, -1, -2), np.swapaxes(r, -1, -2)
            ms = 0.5 * m + 0.5 * mt
            return ms, up(0.5 * r + 0.5 * rt + 2 * U * np.abs(ms))
        m, r = s(self.m, self.r)
        if self.gm is None:
            return Jet(m, r)
        return Jet(m, r, *s(self.gm, self.gr))


def _sum(terms):
    if not terms:
        return None, None
    out = terms[0]
    for t in terms[1:]:
        out = i_add(out, t)
    return out


def as_jet(x):
    if isinstance(x, Jet):
        return x
    return Jet.constant(x)


def stack(entries, shape):
    """Assemble scalar jets (row-major list) into a matrix jet of the given shape."""
    K = max(e.m.shape[0] for e in entries)
    D = next((e.gm.shape[1] for e in entries if e.gm is not None), None)
    m = np.stack([np.broadcast_to(e.m, (K,)) for e in entries], axis=-1).reshape((K,) + shape)
    r = np.stack([np.broadcast_to(e.r, (K,)) for e in entries], axis=-1).reshape((K,) + shape)
    if D is None:
        return Jet(m, r)
    z = np.zeros((K, D))
    gm = np.stack([z if e.gm is None else np.broadcast_to(e.gm, (K, D)) for e in entries], -1)
    gr = np.stack([z if e.gr is None else np.broadcast_to(e.gr, (K, D)) for e in entries], -1)
    return Jet(m, r, gm.reshape((K, D) + shape), gr.reshape((K, D) + shape))


def block(rows):
    """A block matrix jet from a nested list; None entries are zero blocks (their sizes are
    read off the other blocks of their row and column)."""
    heights = [next(b.shape[0] for b in row if b is not None) for row in rows]
    widths = [next(row[j].shape[1] for row in rows if row[j] is not None) for j in range(len(rows[0]))]
    jets = [b for row in rows for b in row if b is not None]
    K = max(b.m.shape[0] for b in jets)
    D = next((b.gm.shape[1] for b in jets if b.gm is not None), None)

    def part(get, lead):
        out = []
        for i, row in enumerate(rows):
            cols = []
            for j, b in enumerate(row):
                x = None if b is None else get(b)
                shape = lead + (heights[i], widths[j])
                cols.append(np.zeros(shape) if x is None else np.broadcast_to(x, shape))
            out.append(np.concatenate(cols, axis=-1))
        return np.concatenate(out, axis=-2)

    m = part(lambda b: b.m, (K,))
    r = part(lambda b: b.r, (K,))
    if D is None:
        return Jet(m, r)
    return Jet(m, r, part(lambda b: b.gm, (K, D)), part(lambda b: b.gr, (K, D)))


def eye(n):
    return Jet.constant(np.eye(n))
