"""Terminal ingredients used online: terminal weight P(rho), terminal controller F(rho) and the
terminal set {x : x' W(rho) x <= 1} (3.11) (Corollary 3.1: W = P / alpha, (3.15); Theorem 3.2:
W = Z^-1).

``Terminal.from_certificate`` decodes a certificate's ``result`` (lpvcert.verify.ingredients
when present, else the format of docs/internals.md); ``Terminal.constant`` takes user-given
matrices (then the controller runs uncertified).  Constant ingredients are evaluated once.
"""
from __future__ import annotations

import numpy as np


class Terminal:
    """P(rho), F(rho), W(rho) and the Cholesky factor L of W = L L' at one rho.

    The terminal ingredients of the stability certificate: terminal weight P(rho) (n, n),
    terminal controller u = F(rho) x with F (m, n), and the terminal set
    {x : x' W(rho) x <= 1} of (3.11).  Build one with :meth:`from_certificate` or
    :meth:`constant_ingredients` rather than directly.

    Parameters
    ----------
    evaluate : callable
        ``evaluate(rho)`` -> dict with "P" (n, n), "F" (m, n) and "W" (n, n) or None; it is
        called once with ``rho=None`` as a probe (constant ingredients, or their value at
        rho = 0).
    n, m : int
        State and input dimensions.
    constant : bool
        Whether the ingredients do not depend on rho; then they are evaluated (and W
        factored) once, here.
    source : str, optional
        "certificate" or "user" (user-given ingredients make the controller uncertified).
    method : str or None, optional
        The certificate's method name, when from a certificate.

    Raises
    ------
    numpy.linalg.LinAlgError
        When the probed W is not positive definite (no Cholesky factor).
    """

    def __init__(self, evaluate, n, m, constant, source="user", method=None):
        self._evaluate = evaluate          # rho (n_rho,) -> dict with P, F, W
        self.n, self.m = n, m
        self.constant = constant
        self.source = source
        self.method = method
        probe = self._complete(evaluate(None))
        self._fixed = probe if constant else None
        self.has_set = probe["W"] is not None

    @staticmethod
    def _complete(d):
        P = np.ascontiguousarray(d["P"], float)
        F = np.ascontiguousarray(d["F"], float)
        W = None if d.get("W") is None else np.ascontiguousarray(d["W"], float)
        L = None if W is None else np.linalg.cholesky(0.5 * (W + W.T))
        return {"P": P, "F": F, "W": W, "L": L}

    def at(self, rho):
        """{"P", "F", "W", "L"} at rho (W and L None when no terminal set is given).

        Parameters
        ----------
        rho : array_like, shape (n_rho,)
            The scheduling parameter (ignored for constant ingredients), in the terminal
            step the parameter rho_N of the last predicted state.

        Returns
        -------
        dict
            "P" (n, n), "F" (m, n), "W" (n, n) or None, and "L" (n, n) lower triangular with
            W = L L' or None.  Constant ingredients return the same (shared) dict each call.
        """
        if self._fixed is not None:
            return self._fixed
        return self._complete(self._evaluate(np.asarray(rho, float)))

    # ---- constructors
    @classmethod
    def constant_ingredients(cls, P, F=None, W=None, alpha=None, m=None):
        """User-given constant ingredients; the terminal set is W or P/alpha (or none).

        Parameters
        ----------
        P : array_like, shape (n, n)
            Terminal weight.
        F : array_like, shape (m, n), optional
            Terminal controller; zeros of shape (m or 1, n) when omitted.
        W : array_like, shape (n, n), optional
            Terminal set {x : x' W x <= 1}; when omitted and ``alpha`` is given, W = P / alpha
            (the level set x' P x <= alpha of Corollary 3.1, (3.15)).
        alpha : float, optional
            Level of the terminal set, used only when ``W`` is None.
        m : int, optional
            Input dimension, used only when ``F`` is None.

        Returns
        -------
        Terminal
            Constant ingredients with ``source="user"`` (a controller using them runs
            uncertified).

        Examples
        --------
        >>> import numpy as np
        >>> from lpvcert.runtime.terminal import Terminal
        >>> t = Terminal.constant_ingredients(2.0 * np.eye(2), alpha=4.0, m=1)
        >>> t.at(None)["W"].tolist(), t.at(None)["F"].shape, t.has_set
        ([[0.5, 0.0], [0.0, 0.5]], (1, 2), True)
        """
        P = np.asarray(P, float)
        n = P.shape[0]
        if F is None:
            F = np.zeros((m or 1, n))
        F = np.atleast_2d(np.asarray(F, float))
        if W is None and alpha is not None:
            W = P / float(alpha)
        d = {"P": P, "F": F, "W": None if W is None else np.asarray(W, float)}
        return cls(lambda rho: d, n, F.shape[0], constant=True, source="user")

    @classmethod
    def from_certificate(cls, cert, model):
        """The terminal ingredients P(rho), F(rho), W(rho) a certificate's ``result`` encodes.

        Decoded by lpvcert.verify.ingredients (Corollary 3.1: W = P / alpha, (3.15);
        Theorem 3.2: W = Z^-1).  The ingredients are constant when every basis has one
        function (then evaluated once).

        Parameters
        ----------
        cert : dict
            The certificate (its "result" and "method" are read).
        model : lpvcert.model.StateSpaceModel
            The certificate's model (n, m, n_rho and the parameter names).

        Returns
        -------
        Terminal
            With ``source="certificate"`` and ``method=cert.get("method")``.

        Raises
        ------
        lpvcert.certificate.CertificateError
            When the result cannot be decoded (missing field, neither alpha nor Z, a
            malformed basis or coefficient array).
        numpy.linalg.LinAlgError
            When W at rho = 0 is not positive definite.
        """
        try:
            from ..verify.ingredients import load_ingredients
        except ImportError:                       # pragma: no cover - verify layer absent
            ing = _Decoded(cert, model)
        else:
            ing = load_ingredients(cert, model)
        constant = bool(ing.is_constant and _controller_constant(ing))
        zero = np.zeros(model.n_rho)

        def evaluate(rho):
            d = ing(zero if rho is None else rho)
            return {"P": d["P"], "F": d["F"], "W": d["W"]}

        return cls(evaluate, model.n, model.m, constant=constant, source="certificate",
                   method=cert.get("method"))


def _controller_constant(ing):
    for name in ("F", "X"):
        M = getattr(ing, name, None)
        if M is not None and hasattr(M, "is_constant") and not M.is_constant:
            return False
    return True


class _Decoded:
    """Minimal decoding of the state-space terminal ingredients (docs/internals.md), used only
    when lpvcert.verify.ingredients is not available."""

    def __init__(self, cert, model):
        from ..certificate import decode_pd
        from ..params import Basis

        res = cert["result"]

        def pd(key):
            strings, C = decode_pd(res[key], where=f"result.{key}")
            return Basis.from_strings(strings, model.parameters), C

        self.Y, self.X = pd("Y"), pd("X")
        self.Z = pd("Z") if "Z" in res else None
        self.alpha = float(res["alpha"]) if self.Z is None else None
        self.is_constant = all(len(b.exprs) == 1 for b, _ in [self.Y, self.X] + ([self.Z] if self.Z else []))
        self.F = None

    @staticmethod
    def _eval(bc, rho):
        basis, C = bc
        return np.einsum("b,brc->rc", basis(np.atleast_2d(rho))[0], C)

    def __call__(self, rho):
        Y = self._eval(self.Y, rho)
        P = np.linalg.inv(Y)
        F = self._eval(self.X, rho) @ P
        Z = self.alpha * Y if self.Z is None else self._eval(self.Z, rho)
        return {"P": 0.5 * (P + P.T), "F": F, "W": np.linalg.inv(Z)}
