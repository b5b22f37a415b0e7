"""Terminal ingredients of a state-space certificate, evaluated at arbitrary rho (numpy only).

The certificate stores (docs/internals.md) Y(rho), X(rho) on bases, and either alpha
(Corollary 3.1, terminal set {x : x' P(rho) x <= alpha}) or Z(rho) (Theorem 3.2, terminal set
{x : x' Z(rho)^-1 x <= 1}); an optional F(rho) takes precedence over X(rho) Y(rho)^-1.

The kind of terminal region is read from the result, never from the method's name: a result
with ``Z`` has a Theorem 3.2 region, one with only ``alpha`` a sublevel-set region (Corollary
3.1).  Every certificate is brought to the common form of (3.11):

    Psi(x, rho) = x' P(rho) x,      P = Y^-1
    X(rho)      = {x : x' W(rho) x <= 1},   W = Z^-1,   Z = alpha Y  (Corollary 3.1, (3.15))
    F(rho)      = X(rho) Y(rho)^-1

Use :func:`load_ingredients` once (it parses the basis strings) and call the result at any rho;
:func:`terminal_ingredients` is the one-shot convenience.  The runtime, the reports and the
verifier share this decoding.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy as sp

from ..certificate import CertificateError, decode_pd
from ..model.expr import ExpressionError
from ..params import Basis

SYMMETRY_TOL = 1e-8   # relative asymmetry of a stored Y or Z coefficient that is still rounding


@dataclass
class PDMatrix:
    """M(rho) = sum_i b_i(rho) M_i, decoded from {basis, coefficients}.

    Parameters
    ----------
    name : str
        The ingredient's name (``Y``, ``X``, ``F``, ``Z``).
    basis : lpvcert.params.Basis
        The basis functions.
    coefficients : numpy.ndarray
        (nb, r, c).
    """

    name: str
    basis: Basis
    coefficients: np.ndarray     # (nb, r, c)

    @property
    def shape(self):
        """The matrix shape (r, c).
        """
        return self.coefficients.shape[1:]

    @property
    def is_constant(self):
        """No parameter dependence: every non-constant basis function has a zero coefficient."""
        return all(not e.free_symbols or not np.any(C)
                   for e, C in zip(self.basis.exprs, self.coefficients))

    @property
    def is_affine(self):
        """Whether M(rho) is affine in rho.

        Affine in rho (then a condition linear in M(rho + drho) holds on the box rho + V
        iff it holds at its vertices).
        """
        syms = [sp.Symbol(p) for p in self.basis.parameters]
        for e, C in zip(self.basis.exprs, self.coefficients):
            if not e.free_symbols or not np.any(C):
                continue
            try:
                if sp.Poly(e, *syms).total_degree() > 1:
                    return False
            except sp.PolynomialError:
                return False
        return True

    def __call__(self, rho):
        """rho (K, n_rho) -> (K, r, c)."""
        b = self.basis(as_points(rho, len(self.basis.parameters)))
        return np.einsum("kb,brc->krc", b, self.coefficients)


def as_points(rho, d):
    """rho as a (K, d) array; a 1-D rho is one point."""
    rho = np.asarray(rho, float)
    if rho.ndim <= 1:
        return rho.reshape(1, d)
    if rho.shape[-1] != d:
        raise ValueError(f"rho has {rho.shape[-1]} columns, the model has {d} parameters")
    return rho.reshape(int(np.prod(rho.shape[:-1])), d)


def _decode(result, key, model, shape, symmetric=False):
    if key not in result:
        raise CertificateError(f"result.{key}: missing")
    strings, C = decode_pd(result[key], where=f"result.{key}")
    if C.shape[1:] != shape:
        raise CertificateError(f"result.{key}: coefficients are {C.shape[1]}x{C.shape[2]}, "
                               f"expected {shape[0]}x{shape[1]} for this model")
    try:
        basis = Basis.from_strings(strings, model.parameters)
    except ExpressionError as exc:
        raise CertificateError(f"result.{key}.basis: {exc}") from None
    if symmetric:
        asym = np.abs(C - C.transpose(0, 2, 1)).max(initial=0.0)
        if asym > SYMMETRY_TOL * max(1.0, np.abs(C).max(initial=0.0)):
            raise CertificateError(f"result.{key}: coefficients are not symmetric (max |M - M'| = {asym:.3g})")
        C = 0.5 * (C + C.transpose(0, 2, 1))
    return PDMatrix(key, basis, C)


def _scalar(result, key):
    try:
        v = float(result[key])
    except KeyError:
        raise CertificateError(f"result.{key}: missing") from None
    except (TypeError, ValueError):
        raise CertificateError(f"result.{key}: not a number") from None
    if not np.isfinite(v):
        raise CertificateError(f"result.{key}: must be finite")
    return v


class TerminalIngredients:
    """Decoded state-space terminal ingredients (Y, X or F, and alpha or Z).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel
        Its model.

    Raises
    ------
    lpvcert.certificate.CertificateError
        When an ingredient is missing or has the wrong shape.
    """

    def __init__(self, cert, model):
        res = cert.get("result") if isinstance(cert, dict) else None
        if not isinstance(res, dict):
            raise CertificateError("result: missing or not an object")
        if "Z" not in res and "alpha" not in res:
            raise CertificateError("result: neither alpha (sublevel-set region) nor Z (Theorem 3.2 region): "
                                   "no state-space terminal ingredients")
        n, m = model.n, model.m
        self.method = cert.get("method")      # for reports only
        self.model = model
        self.Y = _decode(res, "Y", model, (n, n), symmetric=True)
        self.F = _decode(res, "F", model, (m, n)) if "F" in res else None
        self.X = _decode(res, "X", model, (m, n)) if self.F is None else None
        if "Z" in res:                         # Theorem 3.2: {x : x' Z^-1 x <= 1}
            self.alpha = None
            self.Z = _decode(res, "Z", model, (n, n), symmetric=True)
        else:                                  # sublevel set {x : x' P x <= alpha} (3.15)
            self.alpha = _scalar(res, "alpha")
            self.Z = None

    # ---- structure
    @property
    def set_matrix(self):
        """The PDMatrix whose positive multiple is Z (Y for Corollary 3.1)."""
        return self.Y if self.Z is None else self.Z

    @property
    def is_constant(self):
        """Parameter-independent Lyapunov matrix and terminal set: rates play no role."""
        return self.Y.is_constant and (self.Z is None or self.Z.is_constant)

    @property
    def is_affine(self):
        """Whether every ingredient is affine in rho (then checks at the rate pairs' vertices cover V).
        """
        return self.Y.is_affine and (self.Z is None or self.Z.is_affine)

    # ---- evaluation
    def Y_at(self, rho):
        """Y(rho) at points rho.

        Parameters
        ----------
        rho : array-like
            (K, n_rho).

        Returns
        -------
        numpy.ndarray
            (K, n, n).
        """
        return self.Y(rho)

    def Z_at(self, rho):
        """Shape matrix of the terminal ellipsoid {x : x' Z^-1 x <= 1}.

        Parameters
        ----------
        rho : array-like
            (K, n_rho).

        Returns
        -------
        numpy.ndarray
            (K, n, n): alpha Y(rho) (sublevel set) or Z(rho).
        """
        return self.alpha * self.Y(rho) if self.Z is None else self.Z(rho)

    def F_at(self, rho, Y=None):
        """F(rho) = X(rho) Y(rho)^-1 (or the stored F).

        Parameters
        ----------
        rho : array-like
            (K, n_rho).
        Y : numpy.ndarray, optional
            Y(rho), when already evaluated.

        Returns
        -------
        numpy.ndarray
            (K, m, n).
        """
        if self.F is not None:
            return self.F(rho)
        Y = self.Y(rho) if Y is None else Y
        return np.swapaxes(np.linalg.solve(Y, np.swapaxes(self.X(rho), 1, 2)), 1, 2)

    def __call__(self, rho):
        """Evaluate at rho ((K, n_rho) -> stacks; (n_rho,) -> single matrices).

        Returns {"rho", "Y", "P", "F", "Z", "W", "alpha" (Corollary 3.1 only)}: P = Y^-1 is the
        terminal weight, {x : x' W x <= 1} the terminal set, u = F x the terminal controller."""
        single = np.ndim(rho) <= 1
        r2 = as_points(rho, self.model.n_rho)
        Y = self.Y(r2)
        Z = self.Z_at(r2)
        out = {"rho": r2, "Y": Y, "P": _sym(np.linalg.inv(Y)), "F": self.F_at(r2, Y),
               "Z": Z, "W": _sym(np.linalg.inv(Z))}
        if self.alpha is not None:
            out["alpha"] = self.alpha
        if single:
            out = {k: (v[0] if isinstance(v, np.ndarray) else v) for k, v in out.items()}
        return out


def _sym(M):
    return 0.5 * (M + np.swapaxes(M, -1, -2))


def load_ingredients(cert, model) -> TerminalIngredients:
    """Decode the terminal ingredients of a state-space certificate.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : StateSpaceModel
        Its model.

    Returns
    -------
    TerminalIngredients
        The decoded ingredients.
    """
    return TerminalIngredients(cert, model)


def terminal_ingredients(cert, model, rho) -> dict:
    """P(rho), F(rho), W(rho) (and alpha, Y, Z) of a certificate at arbitrary rho."""
    return TerminalIngredients(cert, model)(rho)
