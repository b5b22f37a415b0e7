"""Parameter box P, rate box V, grids, rate pairs (rho, rho + drho) and bases for
parameter-dependent matrix variables (Remark 3.5: gridding)."""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import sympy as sp

from ..model.errors import ModelError, ResourceLimit
from ..model.expr import MatrixFunction, parse_expression

# ---- size caps (checked before anything is allocated; the CLI may cite them)
MAX_GRID_PER_AXIS = 1000        # grid points on one parameter axis
MAX_GRID_POINTS = 200_000       # grid points in total (also: vertices of a box)
MAX_RATE_PAIRS = 2_000_000      # (rho, rho + drho) candidates before removing duplicates
MAX_BASIS_SIZE = 64             # functions in a basis of a parameter-dependent matrix
MAX_NORMALIZE_POINTS = 10_000   # points used to normalize a user basis function


def _mib(nbytes):
    return f"{nbytes / 2**20:.3g} MiB"


def check_size(field, value, limit, hint="", nbytes=None):
    """Refuse a size above its limit, in one line.

    Refuse ``value > limit`` with one line naming the field, the value, the limit and (when
    given) the memory it would take; raises ResourceLimit (a ModelError).

    Parameters
    ----------
    field : str
        The field or option the value comes from.
    value : int
        The size asked for.
    limit : int
        The largest admissible size.
    hint : str, optional
        Added to the message (what to do instead).
    nbytes : int, optional
        The memory the request would take, named in the message.

    Raises
    ------
    lpvcert.model.ResourceLimit
        When ``value > limit``.
    """
    if value <= limit:
        return
    mem = f", about {_mib(nbytes)} of memory" if nbytes is not None else ""
    raise ResourceLimit(field, f"{value} exceeds the limit {limit}{mem}" + (f" ({hint})" if hint else ""),
                        value, limit)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box; rows are [lower, upper].

    Parameters
    ----------
    bounds : numpy.ndarray
        (d, 2), rows [lower, upper].

    Examples
    --------
    >>> import numpy as np
    >>> from lpvcert.params import Box, grid
    >>> box = Box(np.array([[-1.0, 1.0], [0.0, 2.0]]))
    >>> box.center, grid(box, 3).shape
    (array([0., 1.]), (9, 2))
    """

    bounds: np.ndarray

    @property
    def dim(self):
        """The dimension d of the box.
        """
        return self.bounds.shape[0]

    @property
    def center(self):
        """The centre of the box, (d,).
        """
        return self.bounds.mean(axis=1)

    @property
    def halfwidth(self):
        """Half the edge lengths, (d,).
        """
        return 0.5 * (self.bounds[:, 1] - self.bounds[:, 0])

    def vertices(self):
        """The 2^d vertices of the box.

        Returns
        -------
        numpy.ndarray
            (2^d, d); (1, 0) for a box of dimension 0.
        """
        if self.dim == 0:
            return np.zeros((1, 0))
        check_size("vertices", 2 ** self.dim, MAX_GRID_POINTS, f"2^{self.dim} vertices of the parameter box, "
                   "MAX_GRID_POINTS", nbytes=2 ** self.dim * self.dim * 8)
        return np.array(list(itertools.product(*self.bounds)), dtype=float)

    def normalize(self, rho):
        """Affine map of the box onto [-1, 1]^d.

        Parameters
        ----------
        rho : array-like
            Point(s) in the box, (d,) or (K, d).

        Returns
        -------
        numpy.ndarray
            The normalized point(s), in [-1, 1]^d inside the box.
        """
        return (np.asarray(rho, float) - self.center) / self.halfwidth

    def denormalize(self, z):
        """The inverse of :meth:`normalize`: [-1, 1]^d onto the box.

        Parameters
        ----------
        z : array-like
            Normalized point(s), (d,) or (K, d).

        Returns
        -------
        numpy.ndarray
            The point(s) in the box's coordinates.
        """
        return self.center + np.asarray(z, float) * self.halfwidth

    def contains(self, rho, tol=1e-12):
        """Which points lie in the box (up to ``tol``).

        Parameters
        ----------
        rho : array-like
            Points, (K, d).
        tol : float, optional
            The tolerance on each bound.

        Returns
        -------
        numpy.ndarray of bool
            (K,).
        """
        rho = np.atleast_2d(rho)
        return np.all((rho >= self.bounds[:, 0] - tol) & (rho <= self.bounds[:, 1] + tol), axis=1)


def grid(box: Box, k) -> np.ndarray:
    """k points per axis (an int, or one per axis), vertices always included: (k^d, d).

    Parameters
    ----------
    box : Box
        The box.
    k : int or sequence of int
        Points per axis (at least 2).

    Returns
    -------
    numpy.ndarray
        (prod k, d), the grid points; (1, 0) for a box of dimension 0.

    Raises
    ------
    lpvcert.model.ModelError
        When ``k`` is not an integer >= 2 (per axis) or the grid would exceed its size limit.
    """
    if box.dim == 0:
        return np.zeros((1, 0))
    try:
        ks = [int(k)] * box.dim if np.ndim(k) == 0 else [int(v) for v in k]
    except (TypeError, ValueError, OverflowError):
        raise ModelError(None, "grid", f"points per axis must be integers, got {str(k)[:40]!r}") from None
    if len(ks) != box.dim:
        raise ModelError(None, "grid", f"{len(ks)} values of points per axis for {box.dim} parameters")
    if any(v < 2 for v in ks):
        raise ModelError(None, "grid", "a grid needs at least 2 points per axis (the vertices)")
    for v in ks:
        check_size("grid", v, MAX_GRID_PER_AXIS, "points per axis, MAX_GRID_PER_AXIS")
    total = 1
    for v in ks:
        total *= v
    check_size("grid points", total, MAX_GRID_POINTS, f"{' x '.join(map(str, ks))} points, MAX_GRID_POINTS; "
               "use fewer points per axis", nbytes=total * box.dim * 8)
    axes = [np.linspace(lo, hi, kk) for (lo, hi), kk in zip(box.bounds, ks)]
    return np.array(list(itertools.product(*axes)), dtype=float)


def rate_offsets(rate_box: np.ndarray) -> np.ndarray:
    """The offsets drho of the rate pairs: the vertices of V, and 0.

    drho at the vertices of V, and 0.  Unbounded axes (inf) give +-inf offsets, which the
    clipping into P below turns into the box's own bounds (any rho' in P).

    Parameters
    ----------
    rate_box : numpy.ndarray
        The rate set V, (d, 2).

    Returns
    -------
    numpy.ndarray
        Every combination of {lo_i, 0, hi_i} per axis (up to 3^d rows, duplicates merged per axis).
    """
    rb = np.asarray(rate_box, float)
    axes = []
    for lo, hi in rb:
        vals = {0.0, lo, hi}
        axes.append(sorted(vals))
    return np.array(list(itertools.product(*axes)), dtype=float) if len(rb) else np.zeros((1, 0))


def rate_pairs(points: np.ndarray, box: Box, rate_box: np.ndarray, constant=False):
    """Pairs (rho, rho + drho), drho at the vertices of V and 0, rho + drho clipped into P.

    The clipped points are exactly the vertices of the box (rho + V) intersected with P, so for
    a basis affine in rho checking them covers every admissible successor parameter.
    Returns (rho (K, d), rho_next (K, d), index of rho in ``points`` (K,)).
    Duplicates are removed.  With ``constant`` (a parameter-independent Y) only drho = 0.

    Parameters
    ----------
    points : numpy.ndarray
        The parameter points rho, (K, d).
    box : Box
        The parameter set P.
    rate_box : numpy.ndarray
        The rate set V, (d, 2) (+-inf where unbounded).
    constant : bool, optional
        True when the ingredients are constant (no pairs needed: each point paired with itself).

    Returns
    -------
    tuple of numpy.ndarray
        rho (K', d), rho_next (K', d) and idx (K',), the index of each pair's rho in ``points``.

    Examples
    --------
    >>> import numpy as np
    >>> from lpvcert.params import Box, rate_pairs
    >>> box = Box(np.array([[-1.0, 1.0]]))
    >>> rho, rho_next, idx = rate_pairs(np.array([[0.0]]), box, np.array([[-0.1, 0.1]]))
    >>> sorted(rho_next[:, 0].tolist())
    [-0.1, 0.0, 0.1]
    """
    points = np.atleast_2d(points)
    if constant or box.dim == 0:
        idx = np.arange(points.shape[0])
        return points.copy(), points.copy(), idx
    V = 1
    for lo, hi in np.asarray(rate_box, float):
        V *= len({0.0, float(lo), float(hi)})
    K, d = points.shape
    check_size("rate pairs", K * V, MAX_RATE_PAIRS, f"{K} points x {V} rate offsets, MAX_RATE_PAIRS; use a coarser "
               "grid", nbytes=K * V * d * 8 * 6)
    offs = rate_offsets(rate_box)
    nxt = points[:, None, :] + offs[None, :, :]
    with np.errstate(invalid="ignore"):
        nxt = np.clip(nxt, box.bounds[:, 0], box.bounds[:, 1])
    K, V, d = nxt.shape
    rho = np.repeat(points, V, axis=0)
    rho_next = nxt.reshape(K * V, d)
    idx = np.repeat(np.arange(K), V)
    key = np.round(np.hstack([rho, rho_next]), 12)
    _, keep = np.unique(key, axis=0, return_index=True)
    keep = np.sort(keep)
    return rho[keep], rho_next[keep], idx[keep]


# -------------------------------------------------------------------------------- bases
@dataclass
class Basis:
    """Scalar basis functions b_i(rho) for a parameter-dependent matrix M(rho) = sum_i b_i M_i.

    ``exprs`` are sympy expressions in the model's parameter names, already normalized so that
    each non-constant function ranges over about [-1, 1] on the box (coefficients stay well
    scaled).  The first function is always 1.

    Parameters
    ----------
    exprs : list of sympy.Expr
        The basis functions, the constant 1 first.
    parameters : list of str
        The model's parameter names.
    """

    exprs: list
    parameters: list

    @property
    def size(self):
        """The number of basis functions.
        """
        return len(self.exprs)

    @property
    def is_constant(self):
        """Whether the basis is the constant 1 only.
        """
        return self.size == 1

    @property
    def strings(self):
        """The basis functions as strings (full precision), as stored in certificates.
        """
        return [sp.sstr(e, full_prec=True) for e in self.exprs]

    def __call__(self, rho) -> np.ndarray:
        """Evaluate at points rho (K, d) -> (K, size)."""
        f = getattr(self, "_f", None)
        if f is None:
            f = self._f = MatrixFunction(sp.Matrix(self.exprs), [sp.Symbol(p) for p in self.parameters])
        rho = np.atleast_2d(np.asarray(rho, float))
        return f(rho)[..., 0]

    @classmethod
    def from_strings(cls, strings, parameters):
        """Rebuild a basis from its strings.

        Rebuild a basis from its strings (e.g. a certificate's): bounded like model
        expressions (lpvcert.model.expr limits) and in number (MAX_BASIS_SIZE).

        Parameters
        ----------
        strings : sequence of str
            The basis functions (``Basis.strings``).
        parameters : sequence of str
            The model's parameter names.

        Returns
        -------
        Basis
            The basis.

        Raises
        ------
        lpvcert.model.ModelError
            When the list is empty or too long or an expression is invalid.
        """
        if not isinstance(strings, (list, tuple)) or not strings:
            raise ModelError(None, "basis", "must be a non-empty list of expression strings")
        check_size("basis", len(strings), MAX_BASIS_SIZE, "functions, MAX_BASIS_SIZE")
        names = {p: sp.Symbol(p) for p in parameters}
        return cls([parse_expression(s, names, f"basis[{i}]") for i, s in enumerate(strings)], list(parameters))


def _num(v):
    """A float as an exact-looking sympy number (keeps the basis strings short and exact)."""
    return sp.nsimplify(v, rational=True) if abs(v - round(v, 12)) < 1e-15 else sp.Float(v, 17)


def constant_basis(parameters):
    """The constant basis {1}: parameter-independent ingredients.

    Parameters
    ----------
    parameters : sequence of str
        The model's parameter names.

    Returns
    -------
    Basis
        The basis [1].
    """
    return Basis([sp.Integer(1)], list(parameters))


def affine_basis(parameters, box: Box):
    """1 and the normalized parameters (rho_i - c_i)/h_i, i.e. affine in rho.

    Parameters
    ----------
    parameters : sequence of str
        The model's parameter names.
    box : Box
        The parameter set P.

    Returns
    -------
    Basis
        1 + n_rho functions.
    """
    syms = [sp.Symbol(p) for p in parameters]
    exprs = [sp.Integer(1)]
    for s, c, h in zip(syms, box.center, box.halfwidth):
        exprs.append((s - _num(float(c))) / _num(float(h)))
    return Basis(exprs, list(parameters))


def user_basis(strings, parameters, box: Box, samples=9):
    """A basis of user-given functions of the parameters.

    User-given sympy expressions; each is normalized to [-1, 1] on the box (estimated on a
    samples^d grid); a constant 1 is prepended when missing.

    Parameters
    ----------
    strings : sequence of str
        The functions, as expressions in the parameter names.
    parameters : sequence of str
        The model's parameter names.
    box : Box
        The parameter set P.
    samples : int, optional
        Points per axis of the grid estimating each function's range.

    Returns
    -------
    Basis
        The normalized basis.

    Raises
    ------
    lpvcert.model.ModelError
        When the list is empty, an expression is invalid or constant on the box.
    """
    if not strings:
        raise ModelError(None, "basis", "an empty list of basis functions")
    check_size("basis", len(strings) + 1, MAX_BASIS_SIZE, "functions with the constant 1, MAX_BASIS_SIZE")
    names = {p: sp.Symbol(p) for p in parameters}
    exprs = [parse_expression(s, names, f"basis[{i}]") for i, s in enumerate(strings)]
    while samples > 2 and samples ** box.dim > MAX_NORMALIZE_POINTS:
        samples -= 1
    pts = grid(box, samples) if 2 ** box.dim <= MAX_NORMALIZE_POINTS else \
        np.vstack([box.center, np.random.default_rng(0).uniform(box.bounds[:, 0], box.bounds[:, 1],
                                                                (MAX_NORMALIZE_POINTS, box.dim))])
    out = [sp.Integer(1)]
    for e, s in zip(exprs, strings):
        if e.free_symbols == set():
            continue
        vals = MatrixFunction(sp.Matrix([e]), list(names.values()))(pts)[:, 0, 0]
        lo, hi = float(vals.min()), float(vals.max())
        if not np.isfinite([lo, hi]).all():
            raise ModelError(None, "basis", f"function {str(s)[:60]!r} is not finite on the parameter box")
        if hi - lo < 1e-12:
            continue
        out.append((e - _num((hi + lo) / 2)) / _num((hi - lo) / 2))
    return Basis(out, list(parameters))


def make_basis(kind, parameters, box: Box):
    """'constant', 'affine', or a list of expression strings.

    Parameters
    ----------
    kind : str or sequence of str
        ``"constant"``, ``"affine"``, or a list of expression strings.
    parameters : sequence of str
        The model's parameter names.
    box : Box
        The parameter set P.

    Returns
    -------
    Basis
        The basis.

    Raises
    ------
    lpvcert.model.ModelError
        When ``kind`` is unknown or an expression is invalid.

    Examples
    --------
    >>> from lpvcert.model import load_model
    >>> from lpvcert.params import make_basis, param_box
    >>> m = load_model("examples/example_3_2.toml")
    >>> make_basis("affine", m.parameters, param_box(m)).size
    3
    """
    if isinstance(kind, (list, tuple)):
        return user_basis(kind, parameters, box)
    if kind == "constant":
        return constant_basis(parameters)
    if kind == "affine":
        check_size("basis", len(parameters) + 1, MAX_BASIS_SIZE, "functions 1, rho_1, ..., MAX_BASIS_SIZE")
        return affine_basis(parameters, box)
    raise ModelError(None, "basis", f"unknown basis {str(kind)[:40]!r} (constant, affine, or a list of expressions)")


def param_box(model) -> Box:
    """The parameter set P of a model as a :class:`Box`.

    Parameters
    ----------
    model : StateSpaceModel or IOModel or VelocityModel
        The model.

    Returns
    -------
    Box
        ``Box(model.parameter_set)``.
    """
    return Box(np.asarray(model.parameter_set, float))
