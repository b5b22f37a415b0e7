"""The certified quantities of a certificate as numpy arrays, evaluated at parameter points.

Everything here is plain numpy on the certificate's JSON data: P(rho) = Y(rho)^-1,
F(rho) = X(rho) Y(rho)^-1 and the terminal set {x : x' E(rho)^-1 x <= 1} with its shape matrix
E(rho) = alpha Y(rho) (Corollary 3.1, Theorem 5.1) or E(rho) = Z(rho) (Theorem 3.2).
"""
from __future__ import annotations

import math

import numpy as np

from ..certificate import decode_pd
from ..params import Basis, grid, param_box


# ---------------------------------------------------------------- parameter-dependent matrices
class PD:
    """A parameter-dependent matrix of a certificate: M(rho) = sum_i basis_i(rho) M_i.

    Parameters
    ----------
    obj : dict
        ``{"basis": [str, ...], "coefficients": [M_0, M_1, ...]}`` as stored in a certificate
        (one r × c matrix per basis function); the basis ``["1"]`` makes a constant matrix.
    parameters : list of str
        The model's parameter names, in the order of the columns of ``rho``.
    where : str, optional
        The field's name, for error messages.

    Raises
    ------
    lpvcert.certificate.CertificateError
        An invalid structure, size or number (see :func:`lpvcert.certificate.decode_pd`).

    Examples
    --------
    >>> from lpvcert.report.ingredients import PD
    >>> M = PD({"basis": ["1", "a"], "coefficients": [[[1.0, 0.0]], [[0.0, 2.0]]]}, ["a"])
    >>> M.shape, M([[0.5], [1.0]]).tolist()
    ((1, 2), [[[1.0, 1.0]], [[1.0, 2.0]]])
    """

    def __init__(self, obj, parameters, where="matrix"):
        strings, self.coefficients = decode_pd(obj, where)
        self.strings = strings
        self.constant = len(strings) == 1 and strings[0].strip() == "1"
        self.basis = None if self.constant else Basis.from_strings(strings, parameters)

    @property
    def shape(self):
        """The matrix size ``(r, c)``."""
        return self.coefficients.shape[1:]

    def __call__(self, rho):
        """The matrix at K parameter points.

        Parameters
        ----------
        rho : array_like, shape (K, d) or (d,)
            The points (one row each, columns in the order of ``parameters``).

        Returns
        -------
        numpy.ndarray, shape (K, r, c)
            M(rho_k) for each point (a fresh array, also for a constant matrix).
        """
        rho = np.atleast_2d(np.asarray(rho, float))
        if self.constant:
            return np.broadcast_to(self.coefficients[0], (rho.shape[0],) + self.shape).copy()
        return np.einsum("kb,brc->krc", self.basis(rho), self.coefficients)


def pd_or_none(result, key, parameters):
    obj = result.get(key)
    if isinstance(obj, dict) and "coefficients" in obj:
        return PD(obj, parameters, where=f"result.{key}")
    if isinstance(obj, list):
        return PD({"basis": ["1"], "coefficients": [obj]}, parameters, where=f"result.{key}")
    return None


def as_float(v, default=None):
    try:
        out = float(v)
    except (TypeError, ValueError):
        return default
    return out


# ---------------------------------------------------------------- terminal ingredients
class Ingredients:
    """Y, X, alpha or Z of a certificate, with P, F and the terminal-set shape matrix.

    Each matrix attribute (``Y``, ``X``, ``Z``, ``F_pd``, ``P_const``) is a :class:`PD`, or
    ``None`` when the certificate's result does not record it; a result field that is a plain
    matrix (nested lists) is read as a constant one.  ``alpha`` is a float or ``None``,
    ``center`` the centre of a translated terminal set (tracking) as an (n,) array or ``None``.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data (``{"method", "result": {...}, ...}``); a missing
        ``result`` gives an object without ingredients.
    parameters : list of str
        The model's parameter names, in the order of the columns of ``rho``.

    Raises
    ------
    lpvcert.certificate.CertificateError
        A matrix of the result that is not a valid parameter-dependent matrix.
    """

    def __init__(self, cert, parameters):
        res = cert.get("result", {})
        self.method = cert.get("method")
        self.parameters = list(parameters)
        self.Y = pd_or_none(res, "Y", parameters)
        self.X = pd_or_none(res, "X", parameters)
        self.Z = pd_or_none(res, "Z", parameters)
        self.F_pd = pd_or_none(res, "F", parameters)      # when recorded, F takes precedence
        self.P_const = pd_or_none(res, "P", parameters) if self.Y is None else None
        self.alpha = as_float(res.get("alpha"))
        self.center = _center(res)

    @property
    def has_feedback(self):
        """Whether the certificate records a feedback F = X Y^-1 (both Y and X present)."""
        return self.Y is not None and self.X is not None

    @property
    def has_set(self):
        """Whether a terminal set can be drawn: Z, or Y with a finite alpha."""
        return self.Z is not None or (self.Y is not None and self.alpha is not None and math.isfinite(self.alpha))

    @property
    def constant(self):
        """Whether every recorded matrix is constant (the basis ``["1"]``)."""
        mats = [m for m in (self.Y, self.X, self.Z, self.P_const, self.F_pd) if m is not None]
        return all(m.constant for m in mats)

    @property
    def set_constant(self):
        """Whether the terminal set's shape matrix does not depend on rho (also True without Y or Z)."""
        return self.Z.constant if self.Z is not None else (self.Y is None or self.Y.constant)

    @property
    def n(self):
        """The state dimension, from Y, Z or P (``None`` when none is recorded)."""
        for m in (self.Y, self.Z, self.P_const):
            if m is not None:
                return m.shape[0]
        return None

    def P(self, rho):
        """The terminal cost matrix P(rho) = Y(rho)^-1, or the recorded constant P.

        Parameters
        ----------
        rho : array_like, shape (K, d)
            The parameter points.

        Returns
        -------
        numpy.ndarray, shape (K, n, n)
            P at each point.

        Raises
        ------
        ValueError
            The certificate records neither Y nor P.
        numpy.linalg.LinAlgError
            Y is singular at a point.
        """
        if self.Y is not None:
            return np.linalg.inv(self.Y(rho))
        if self.P_const is not None:
            return self.P_const(rho)
        raise ValueError("the certificate has no terminal cost")

    def F(self, rho):
        """The terminal feedback F(rho): the recorded F, else X(rho) Y(rho)^-1.

        Parameters
        ----------
        rho : array_like, shape (K, d)
            The parameter points.

        Returns
        -------
        numpy.ndarray, shape (K, m, n)
            F at each point (u = F x).

        Raises
        ------
        TypeError
            Neither F nor both X and Y are recorded (check :attr:`has_feedback` first).
        numpy.linalg.LinAlgError
            Y is singular at a point.
        """
        if self.F_pd is not None:
            return self.F_pd(rho)
        return self.X(rho) @ np.linalg.inv(self.Y(rho))

    def shape_matrix(self, rho):
        """The shape matrix E(rho) of the terminal set {x : (x - c)' E^-1 (x - c) <= 1}.

        E = Z(rho) when the certificate records Z (Theorem 3.2), else alpha Y(rho).

        Parameters
        ----------
        rho : array_like, shape (K, d)
            The parameter points.

        Returns
        -------
        numpy.ndarray, shape (K, n, n)
            E at each point.

        Raises
        ------
        TypeError
            Neither Z nor Y with alpha is recorded (check :attr:`has_set` first).
        """
        if self.Z is not None:
            return self.Z(rho)
        return self.alpha * self.Y(rho)


def _center(res):
    """The centre of a translated terminal set (tracking), if the result records one."""
    for key in ("center", "r_tilde", "reference_state"):
        v = res.get(key)
        if isinstance(v, list) and v and all(isinstance(e, (int, float)) for e in v):
            return np.asarray(v, float)
    return None


# ---------------------------------------------------------------- ellipsoid geometry
def unit_ball_volume(n):
    return math.pi ** (n / 2) / math.gamma(n / 2 + 1)


def ellipsoid_volume(E):
    """Volume of the ellipsoid {x : x' E^-1 x <= 1}: V_n sqrt(det E).

    Parameters
    ----------
    E : array_like, shape (n, n) or (K, n, n)
        A shape matrix or a stack of them (symmetric positive definite).

    Returns
    -------
    float or numpy.ndarray of shape (K,)
        The volume(s), in the state units to the power n; 0 where det E <= 0.

    Examples
    --------
    >>> from lpvcert.report.ingredients import ellipsoid_volume
    >>> round(float(ellipsoid_volume([[4.0, 0.0], [0.0, 1.0]])), 6)   # pi * 2 * 1
    6.283185
    """
    E = np.asarray(E, float)
    sign, logdet = np.linalg.slogdet(E)
    return unit_ball_volume(E.shape[-1]) * np.where(sign > 0, np.exp(0.5 * logdet), 0.0)


def projection(E, i, j):
    """Shape matrix of the projection of {x : x' E^-1 x <= 1} on coordinates (i, j).

    Parameters
    ----------
    E : array_like, shape (n, n)
        The ellipsoid's shape matrix.
    i, j : int
        The two state indices (0-based).

    Returns
    -------
    numpy.ndarray, shape (2, 2)
        The rows and columns i, j of E (the projection of an ellipsoid on a plane).

    Raises
    ------
    IndexError
        An index outside 0..n-1.
    """
    E = np.asarray(E, float)
    return E[np.ix_([i, j], [i, j])]


def ellipse_points(S, center=(0.0, 0.0), count=241):
    """Points on the boundary of the ellipse {z : (z - c)' S^-1 (z - c) <= 1}.

    Parameters
    ----------
    S : array_like, shape (2, 2)
        The shape matrix (symmetrised; negative eigenvalues are clipped to 0, so a singular
        or slightly indefinite S gives a flat ellipse rather than an error).
    center : array_like, shape (2,), optional
        The centre c (the origin by default).
    count : int, optional
        Number of points; the first and the last coincide (a closed curve).

    Returns
    -------
    numpy.ndarray, shape (count, 2)
        The boundary points, in the units of the two coordinates.

    Examples
    --------
    >>> from lpvcert.report.ingredients import ellipse_points
    >>> pts = ellipse_points([[4.0, 0.0], [0.0, 1.0]], center=(1.0, 0.0), count=5)
    >>> pts.shape, [round(float(v), 6) + 0.0 for v in pts.max(axis=0)]
    ((5, 2), [3.0, 1.0])
    """
    S = 0.5 * (np.asarray(S, float) + np.asarray(S, float).T)
    w, V = np.linalg.eigh(S)
    w = np.clip(w, 0.0, None)
    th = np.linspace(0.0, 2.0 * np.pi, count)
    circle = np.stack([np.cos(th), np.sin(th)])
    pts = (V @ (np.sqrt(w)[:, None] * circle)).T
    return pts + np.asarray(center, float)[None, :]


def extent(S, axis):
    """Half-width of the ellipsoid {x : x' S^-1 x <= 1} along a coordinate axis: sqrt(S_jj).

    Parameters
    ----------
    S : array_like, shape (n, n)
        The shape matrix.
    axis : int
        The coordinate index j (0-based).

    Returns
    -------
    float
        The half-width, in the coordinate's unit (NaN if S_jj < 0).
    """
    return float(np.sqrt(np.asarray(S)[axis, axis]))


# ---------------------------------------------------------------- parameter grids
def report_grid(model, per_axis=None, budget=2500):
    """A grid of the parameter box for tables and heat maps (vertices included).

    Parameters
    ----------
    model : StateSpaceModel or IOModel
        The model (its parameter box).
    per_axis : int, optional
        Points per axis; by default the most that keep per_axis^d within `budget`, at least 2.
    budget : int, optional
        The number of points aimed at when `per_axis` is not given.

    Returns
    -------
    tuple of (lpvcert.params.Box, numpy.ndarray)
        The box and the points, shape (per_axis^d, d); a model without parameters gives one
        point of shape (1, 0).
    """
    box = param_box(model)
    d = box.dim
    if d == 0:
        return box, np.zeros((1, 0))
    if per_axis is None:
        per_axis = max(2, int(budget ** (1.0 / d)))
    return box, grid(box, per_axis)


def family_points(model, count=3):
    """A few parameter points for drawing a family of sets: corners and centre of the box.

    Parameters
    ----------
    model : StateSpaceModel or IOModel
        The model (its parameter box).
    count : int, optional
        Points per axis for a box of dimension 1 or 2 (the vertices with 2 for higher
        dimensions); with more than 9 points, 8 vertices and the centre are kept.

    Returns
    -------
    numpy.ndarray, shape (K, d)
        The points, K <= 9 (when count <= 3 or d >= 3); a model without parameters gives one
        point of shape (1, 0).
    """
    box = param_box(model)
    if box.dim == 0:
        return np.zeros((1, 0))
    per = count if box.dim <= 2 else 2
    pts = grid(box, per)
    if len(pts) > 9:
        pts = np.vstack([box.vertices()[:8], box.center[None, :]])
    return pts


def eig_summary(P):
    """Eigenvalues of a stack of symmetric matrices: smallest, largest, worst condition number.

    Parameters
    ----------
    P : numpy.ndarray, shape (K, n, n)
        The matrices (symmetrised before use).

    Returns
    -------
    dict
        ``eig_min`` and ``eig_max`` (floats, over the whole stack), ``cond_max`` (the largest
        eig_max/eig_min of one matrix; ``inf`` when a matrix is not positive definite) and
        ``eigenvalues`` (a (K, n) array, ascending in each row).

    Examples
    --------
    >>> import numpy as np
    >>> from lpvcert.report.ingredients import eig_summary
    >>> s = eig_summary(np.array([np.diag([1.0, 4.0]), np.diag([2.0, 3.0])]))
    >>> s["eig_min"], s["eig_max"], s["cond_max"]
    (1.0, 4.0, 4.0)
    """
    ev = np.linalg.eigvalsh(0.5 * (P + np.swapaxes(P, -1, -2)))
    return {"eig_min": float(ev[:, 0].min()), "eig_max": float(ev[:, -1].max()),
            "cond_max": float((ev[:, -1] / ev[:, 0]).max()) if np.all(ev[:, 0] > 0) else float("inf"),
            "eigenvalues": ev}
