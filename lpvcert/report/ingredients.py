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
    """A parameter-dependent matrix of a certificate: sum_i basis_i(rho) M_i."""

    def __init__(self, obj, parameters, where="matrix"):
        strings, self.coefficients = decode_pd(obj, where)
        self.strings = strings
        self.constant = len(strings) == 1 and strings[0].strip() == "1"
        self.basis = None if self.constant else Basis.from_strings(strings, parameters)

    @property
    def shape(self):
        return self.coefficients.shape[1:]

    def __call__(self, rho):
        """rho (K, d) -> (K, r, c)."""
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
    """Y, X, alpha or Z of a certificate, with P, F and the terminal-set shape matrix."""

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
        return self.Y is not None and self.X is not None

    @property
    def has_set(self):
        return self.Z is not None or (self.Y is not None and self.alpha is not None and math.isfinite(self.alpha))

    @property
    def constant(self):
        mats = [m for m in (self.Y, self.X, self.Z, self.P_const, self.F_pd) if m is not None]
        return all(m.constant for m in mats)

    @property
    def set_constant(self):
        return self.Z.constant if self.Z is not None else (self.Y is None or self.Y.constant)

    @property
    def n(self):
        for m in (self.Y, self.Z, self.P_const):
            if m is not None:
                return m.shape[0]
        return None

    def P(self, rho):
        if self.Y is not None:
            return np.linalg.inv(self.Y(rho))
        if self.P_const is not None:
            return self.P_const(rho)
        raise ValueError("the certificate has no terminal cost")

    def F(self, rho):
        if self.F_pd is not None:
            return self.F_pd(rho)
        return self.X(rho) @ np.linalg.inv(self.Y(rho))

    def shape_matrix(self, rho):
        """E(rho): the terminal set is {x : (x - c)' E^-1 (x - c) <= 1}."""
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
    """Volume of {x : x' E^-1 x <= 1} = V_n sqrt(det E); E may be a stack (K, n, n)."""
    E = np.asarray(E, float)
    sign, logdet = np.linalg.slogdet(E)
    return unit_ball_volume(E.shape[-1]) * np.where(sign > 0, np.exp(0.5 * logdet), 0.0)


def projection(E, i, j):
    """Shape matrix of the projection of {x : x' E^-1 x <= 1} on coordinates (i, j)."""
    E = np.asarray(E, float)
    return E[np.ix_([i, j], [i, j])]


def ellipse_points(S, center=(0.0, 0.0), count=241):
    """Boundary of {z : (z - c)' S^-1 (z - c) <= 1} in the plane: (count, 2)."""
    S = 0.5 * (np.asarray(S, float) + np.asarray(S, float).T)
    w, V = np.linalg.eigh(S)
    w = np.clip(w, 0.0, None)
    th = np.linspace(0.0, 2.0 * np.pi, count)
    circle = np.stack([np.cos(th), np.sin(th)])
    pts = (V @ (np.sqrt(w)[:, None] * circle)).T
    return pts + np.asarray(center, float)[None, :]


def extent(S, axis):
    """Half-width of the ellipsoid {x : x' S^-1 x <= 1} along coordinate axis: sqrt(S_jj)."""
    return float(np.sqrt(np.asarray(S)[axis, axis]))


# ---------------------------------------------------------------- parameter grids
def report_grid(model, per_axis=None, budget=2500):
    """A grid of the parameter box for tables and heat maps (vertices included)."""
    box = param_box(model)
    d = box.dim
    if d == 0:
        return box, np.zeros((1, 0))
    if per_axis is None:
        per_axis = max(2, int(budget ** (1.0 / d)))
    return box, grid(box, per_axis)


def family_points(model, count=3):
    """A few parameter points for drawing a family of sets: the corners and the centre of the
    box (count points per axis, at most 9 points)."""
    box = param_box(model)
    if box.dim == 0:
        return np.zeros((1, 0))
    per = count if box.dim <= 2 else 2
    pts = grid(box, per)
    if len(pts) > 9:
        pts = np.vstack([box.vertices()[:8], box.center[None, :]])
    return pts


def eig_summary(P):
    """Eigenvalues of a stack of symmetric matrices: (min eig, max eig, max condition)."""
    ev = np.linalg.eigvalsh(0.5 * (P + np.swapaxes(P, -1, -2)))
    return {"eig_min": float(ev[:, 0].min()), "eig_max": float(ev[:, -1].max()),
            "cond_max": float((ev[:, -1] / ev[:, 0]).max()) if np.all(ev[:, 0] > 0) else float("inf"),
            "eigenvalues": ev}
