"""The typed, immutable certificate: a JSON file parsed and validated once.

``Certificate.read(path)`` (or ``Certificate.from_json(obj)``) checks every field a consumer
relies on -- types, shapes, finiteness, sizes -- and raises :class:`CertificateError` naming the
file and the field otherwise.  What it does *not* do is decide whether the certificate holds:
the ``verification`` block of the file is kept as :attr:`Certificate.record` (what was checked
when it was written) and is never trusted; a verdict comes only from
:func:`lpvcert.verify.check`, which returns a :class:`lpvcert.verify.VerifiedCertificate`.

The accessors give what users need without dict digging::

    c = Certificate.read("certificates/adip.corollary-3.1.affine.json")
    c.P(rho), c.F(rho), c.alpha, c.terminal_set.contains(x, rho), c.model, c.settings

A certificate whose embedded model no longer matches its recorded sha256 still loads
(``hash_ok`` is False) so that the verifier can say what the change does; it never verifies.
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
import re

import numpy as np

from ..model import ModelError, model_from_dict, spec_sha256
from .errors import CertificateError

SCHEMA = "lpvcert.certificate/1"
MAX_FILE_BYTES = 64 * 2 ** 20       # a certificate file larger than this is refused unread
MAX_DEPTH = 64                      # JSON nesting depth
MAX_DIM = 400                       # rows/columns of a stored matrix
MAX_BASIS = 64                      # basis functions of a parameter-dependent matrix (= params.MAX_BASIS_SIZE)
MAX_BASIS_CHARS = 400               # characters of one basis expression
MAX_GRID = 401                      # settings.grid (points per axis)
MAX_HORIZON = 2000                  # settings.horizon / result.horizon
MAX_GRID_POINTS = 20_000            # settings.grid_points (synthesis points, refinement included)
MAX_LIST = 100_000                  # entries of any other list the verifier reads (rate_set, u_max, ...)
_METHOD_RE = re.compile(r"^[a-z][a-z0-9.\-]{0,63}$")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_STRING_RE = re.compile(r'"(?:[^"\\]|\\.)*"', re.S)

# result fields holding a parameter-dependent matrix {basis, coefficients}
PD_FIELDS = ("Y", "X", "Z", "F")
SQUARE_PD = ("Y", "Z")


def _err(where, what):
    return CertificateError(f"{where}: {what}")


# ------------------------------------------------------------------------------ raw JSON
def _nesting_depth(text):
    """Deepest bracket nesting of a JSON text, strings ignored (linear, no recursion)."""
    bare = _STRING_RE.sub("", text)
    b = np.frombuffer(bare.encode("utf-8", "replace"), dtype=np.uint8)
    step = np.zeros(b.shape, dtype=np.int64)
    step[(b == ord("[")) | (b == ord("{"))] = 1
    step[(b == ord("]")) | (b == ord("}"))] = -1
    return int(np.max(np.cumsum(step), initial=0))


def load_json_text(text, where):
    """json.loads with a depth limit checked before parsing (hostile files: no recursion)."""
    if _nesting_depth(text) > MAX_DEPTH:
        raise _err(where, f"JSON nested deeper than {MAX_DEPTH} levels")
    try:
        return json.loads(text, parse_constant=_reject_constant)
    except CertificateError:
        raise
    except (json.JSONDecodeError, RecursionError) as exc:
        raise _err(where, f"not valid JSON ({exc})") from None
    except ValueError as exc:                   # e.g. an integer of more than 4300 digits
        raise _err(where, f"not valid JSON: {str(exc).split(';')[0]}") from None


def _reject_constant(name):
    raise CertificateError(f"non-standard JSON constant {name}")


def read_json_file(path, what="certificate"):
    """Read a JSON file of bounded size; every failure is a CertificateError naming the file.

    Parameters
    ----------
    path : str or path-like
        The file.
    what : str, optional
        What the file is, named in error messages.

    Returns
    -------
    tuple of (object, str)
        The parsed JSON data and the SHA-256 of the file's bytes.

    Raises
    ------
    CertificateError
        When the file is missing, a folder, too large, not UTF-8 or not valid (bounded) JSON.
    """
    path = os.fspath(path)
    try:
        size = os.stat(path).st_size
    except FileNotFoundError:
        raise CertificateError(f"{path}: no such file") from None
    except OSError as exc:
        raise CertificateError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    if os.path.isdir(path):
        raise CertificateError(f"{path}: is a folder, not a {what} file")
    if size > MAX_FILE_BYTES:
        raise CertificateError(f"{path}: {size} bytes; a {what} file is at most {MAX_FILE_BYTES} bytes")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise CertificateError(f"{path}: cannot read the {what}: {exc.strerror or exc}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise CertificateError(f"{path}: a {what} file is at most {MAX_FILE_BYTES} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise CertificateError(f"{path}: not UTF-8 text (is it a {what}?)") from None
    return load_json_text(text, path), hashlib.sha256(raw).hexdigest()


# ------------------------------------------------------------------------------ field checks
def _dict(obj, where):
    if not isinstance(obj, dict):
        raise _err(where, f"must be a JSON object, got {type(obj).__name__}")
    return obj


def _string(obj, where, max_len=10_000):
    if not isinstance(obj, str):
        raise _err(where, f"must be a string, got {type(obj).__name__}")
    if len(obj) > max_len:
        raise _err(where, f"longer than {max_len} characters")
    return obj


def _number(obj, where, positive=False):
    if isinstance(obj, bool) or not isinstance(obj, (int, float)):
        raise _err(where, f"must be a number, got {type(obj).__name__}")
    v = float(obj)
    if not np.isfinite(v):
        raise _err(where, "must be finite")
    if positive and v <= 0:
        raise _err(where, f"must be positive, got {v:g}")
    return v


def _integer(obj, where, lo, hi):
    if isinstance(obj, bool) or not isinstance(obj, (int, float)) or float(obj) != int(obj):
        raise _err(where, f"must be an integer, got {obj!r:.40}")
    v = int(obj)
    if not lo <= v <= hi:
        raise _err(where, f"{v} is outside [{lo}, {hi}]")
    return v


def matrix(obj, where, square=False, max_dim=MAX_DIM):
    """A finite 2-D numeric matrix (list of equally long lists) -> ndarray."""
    if not isinstance(obj, list) or not obj or not all(isinstance(r, list) for r in obj):
        raise _err(where, "must be a matrix (a list of rows)")
    if len(obj) > max_dim or any(len(r) > max_dim for r in obj):
        raise _err(where, f"larger than {max_dim} x {max_dim}")
    for i, r in enumerate(obj):
        if not all(type(v) in (int, float) for v in r):
            bad = next(v for v in r if type(v) not in (int, float))
            raise _err(f"{where}[{i}]", f"entries must be numbers, got {type(bad).__name__} {str(bad)[:20]!r}")
    try:
        M = np.array(obj, dtype=float)
    except (ValueError, TypeError):
        raise _err(where, "rows must be equally long lists of numbers") from None
    if M.ndim != 2 or M.shape[1] == 0:
        raise _err(where, "rows must be equally long lists of numbers")
    if not np.all(np.isfinite(M)):
        raise _err(where, "entries must be finite")
    if square and M.shape[0] != M.shape[1]:
        raise _err(where, f"must be square, got {M.shape[0]} x {M.shape[1]}")
    return M


def decode_pd(obj, where="matrix"):
    """{"basis": [...], "coefficients": [M0, M1, ...]} -> (basis strings, (nb, r, c) array).

    Parameters
    ----------
    obj : dict
        ``{"basis": [...], "coefficients": [...]}`` as stored in a certificate.
    where : str, optional
        The field, for error messages.

    Returns
    -------
    tuple of (list of str, numpy.ndarray)
        The basis strings and the (nb, r, c) coefficient array.

    Raises
    ------
    CertificateError
        When the structure, the sizes or the numbers are invalid (non-finite, ragged, too many).
    """
    if not isinstance(obj, dict) or "basis" not in obj or "coefficients" not in obj:
        raise _err(where, "expected {basis, coefficients}")
    basis = obj["basis"]
    if not isinstance(basis, list) or not basis or len(basis) > MAX_BASIS:
        raise _err(f"{where}.basis", f"must be a list of 1 to {MAX_BASIS} expression strings")
    for i, s in enumerate(basis):
        _string(s, f"{where}.basis[{i}]", MAX_BASIS_CHARS)
    coeffs = obj["coefficients"]
    if not isinstance(coeffs, list) or len(coeffs) != len(basis):
        raise _err(f"{where}.coefficients", "need one coefficient matrix per basis function")
    mats = [matrix(c, f"{where}.coefficients[{i}]") for i, c in enumerate(coeffs)]
    if len({M.shape for M in mats}) != 1:
        raise _err(f"{where}.coefficients", "the coefficient matrices differ in size")
    return list(basis), np.stack(mats)


def _check_result(result, where, n, m):
    """Generic typing of the result fields consumers read (method-specific fields are checked
    by the method's verifier; unknown fields are kept as they are)."""
    out = {}
    for key in PD_FIELDS:
        if key in result:
            _, C = decode_pd(result[key], f"{where}.{key}")
            r, c = C.shape[1:]
            if key in SQUARE_PD and r != c:
                raise _err(f"{where}.{key}", f"must be square, got {r} x {c}")
            out[key] = C.shape[1:]
    if "Y" in out and n is not None and out["Y"][0] != n:
        raise _err(f"{where}.Y", f"is {out['Y'][0]} x {out['Y'][0]}; the model's state has dimension {n}")
    for key in ("X", "F"):
        if key in out and "Y" in out and out[key] != (out[key][0], out["Y"][0]):
            raise _err(f"{where}.{key}", f"must have {out['Y'][0]} columns (the size of Y)")
        if key in out and m is not None and out[key][0] != m:
            raise _err(f"{where}.{key}", f"must have {m} rows (the model's inputs)")
    if "Z" in out and "Y" in out and out["Z"] != out["Y"]:
        raise _err(f"{where}.Z", "must have the size of Y")
    if "alpha" in result:
        _number(result["alpha"], f"{where}.alpha", positive=True)
    if "P" in result:
        matrix(result["P"], f"{where}.P", square=True)
    if "tau" in result:
        _number(result["tau"], f"{where}.tau")
    if "horizon" in result:
        _integer(result["horizon"], f"{where}.horizon", 1, MAX_HORIZON)
    for key in ("alpha_tilde", "t", "sigma_max_P", "cond_P", "volume_min", "objective_value",
                "lambda_min_P", "lambda_max_P"):
        if key in result and result[key] is not None:
            _number(result[key], f"{where}.{key}")
    if "u_max" in result:
        u = result["u_max"]
        if not isinstance(u, list) or (m is not None and len(u) != m):
            raise _err(f"{where}.u_max", f"must be a list of {m if m is not None else 'the'} input bounds")
        for i, v in enumerate(u):
            _extended(v, f"{where}.u_max[{i}]")
    for key in ("xbar", "bounds", "tracking", "permutation", "multiplier", "lft", "weights", "margin", "region",
                "alternative"):
        if key in result and result[key] is not None:
            _dict(result[key], f"{where}.{key}")
    for key in ("latent_state", "box", "scan", "refinement", "volume_at"):
        if key in result and result[key] is not None:
            if not isinstance(result[key], list) or len(result[key]) > MAX_LIST:
                raise _err(f"{where}.{key}", f"must be a list of at most {MAX_LIST} entries")


def _grid_count(obj, where, dim):
    """settings.grid and the like: points per axis, one integer or one per parameter axis."""
    if isinstance(obj, list):
        if dim is not None and len(obj) != dim:
            raise _err(where, f"has {len(obj)} entries; the model has {dim} parameters")
        for i, v in enumerate(obj):
            _integer(v, f"{where}[{i}]", 2, MAX_GRID)
    else:
        _integer(obj, where, 2, MAX_GRID)


def _points(obj, where, box):
    """A list of parameter points (each of the model's dimension, finite, inside the box)."""
    if not isinstance(obj, list) or len(obj) > MAX_GRID_POINTS:
        raise _err(where, f"must be a list of at most {MAX_GRID_POINTS} points")
    if not obj:
        return
    dim = None if box is None else box.shape[0]
    for i, p in enumerate(obj):
        if not isinstance(p, list) or (dim is not None and len(p) != dim) or \
                any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in p):
            raise _err(f"{where}[{i}]", f"must be a list of {dim if dim is not None else 'the'} numbers "
                                        "(one per parameter)")
    P = np.asarray(obj, float)
    if P.ndim != 2 or not np.all(np.isfinite(P)):
        raise _err(where, "points must be lists of finite numbers")
    if box is not None and dim:
        tol = 1e-9 * (1.0 + np.abs(box).max())
        bad = np.flatnonzero(np.any((P < box[:, 0] - tol) | (P > box[:, 1] + tol), axis=1))
        if bad.size:
            raise _err(f"{where}[{int(bad[0])}]", f"{P[bad[0]].tolist()} lies outside the parameter box")


def _bound_pairs(obj, where, dim):
    """rate_set: [[lo, hi], ...] with numbers or the strings 'inf' / '-inf'."""
    if not isinstance(obj, list) or (dim is not None and len(obj) != dim):
        raise _err(where, f"must be a list of {dim if dim is not None else 'the'} [low, high] pairs")
    for i, pr in enumerate(obj):
        if not isinstance(pr, list) or len(pr) != 2:
            raise _err(f"{where}[{i}]", "must be a pair [low, high]")
        lo, hi = (_extended(v, f"{where}[{i}]") for v in pr)
        if not lo <= hi:
            raise _err(f"{where}[{i}]", f"low {lo:g} is above high {hi:g}")


def _extended(v, where):
    if isinstance(v, str) and v in ("inf", "-inf"):
        return float(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v != v:
        raise _err(where, f"must be a number or 'inf' / '-inf', got {v!r:.40}")
    return float(v)


# settings the verifiers, the runtime or the report read, with their types
_SETTINGS_NONNEG = ("margin", "bound_margin", "backoff", "reference_backoff", "tol")
_SETTINGS_HORIZONS = ("horizon", "min_horizon", "start_horizon", "requested_horizon")
_SETTINGS_GRIDS = ("grid", "reference_grid", "reference_bound_grid")
_SETTINGS_STRINGS = ("solver", "plant_parameter", "factorization", "normalization", "lyapunov")


def _check_settings(settings, where, model=None):
    box = None
    if model is not None and getattr(model, "parameter_set", None) is not None:
        try:
            box = np.asarray(model.parameter_set, float).reshape(-1, 2)
        except (TypeError, ValueError):
            box = None
    dim = None if box is None else box.shape[0]
    for key in _SETTINGS_GRIDS:
        if settings.get(key) is not None:
            _grid_count(settings[key], f"{where}.{key}", dim if key == "grid" else None)
    for key in _SETTINGS_HORIZONS:
        if settings.get(key) is not None:
            _integer(settings[key], f"{where}.{key}", 1, MAX_HORIZON)
    for key in _SETTINGS_NONNEG:
        if settings.get(key) is not None:
            v = _number(settings[key], f"{where}.{key}")
            if v < 0:
                raise _err(f"{where}.{key}", f"must be >= 0, got {v:g}")
    for key in _SETTINGS_STRINGS:
        if settings.get(key) is not None:
            _string(settings[key], f"{where}.{key}", 400)
    if settings.get("max_passes") is not None:
        _integer(settings["max_passes"], f"{where}.max_passes", 0, 1000)
    if settings.get("basis") is not None:
        b = settings["basis"]
        if isinstance(b, list):
            if len(b) > MAX_BASIS:
                raise _err(f"{where}.basis", f"more than {MAX_BASIS} functions")
            for i, e in enumerate(b):
                _string(e, f"{where}.basis[{i}]", MAX_BASIS_CHARS)
        else:
            _string(b, f"{where}.basis", MAX_BASIS * MAX_BASIS_CHARS)
    for key in ("objective", "scaling"):
        if settings.get(key) is not None:
            _dict(settings[key], f"{where}.{key}")
    if settings.get("refinement") is not None and not isinstance(settings["refinement"], list):
        raise _err(f"{where}.refinement", "must be a list")
    if settings.get("rate_set") is not None:
        _bound_pairs(settings["rate_set"], f"{where}.rate_set", dim)
    if settings.get("grid_points") is not None:
        _points(settings["grid_points"], f"{where}.grid_points", box)


def _parse_bases(result, where, model):
    """Parse every basis of the result now (bounded by the expression parser's limits), so a
    hostile expression is refused here, naming its field, and never reaches an evaluation."""
    from ..params import Basis
    parsed = {}
    params = list(getattr(model, "parameters", None) or [])
    for key in PD_FIELDS:
        if key not in result:
            continue
        strings, C = decode_pd(result[key], f"{where}.{key}")
        try:
            parsed[key] = (Basis.from_strings(strings, params), C)
        except (ModelError, ValueError, TypeError, RecursionError, MemoryError, OverflowError) as exc:
            raise _err(f"{where}.{key}.basis", _plain(exc)) from None
    return parsed


def _plain(exc):
    text = str(exc)
    return text[:300] if text else type(exc).__name__


# ------------------------------------------------------------------------------ the object
class Certificate:
    """A parsed, validated, immutable certificate (see the module docstring).

    Attributes: ``method`` (name), ``model`` (rebuilt from the embedded spec), ``model_name``,
    ``model_sha256`` (recorded), ``hash_ok`` (the embedded spec still hashes to it), ``path``,
    ``sha256`` (of the file bytes, or of the canonical JSON when built in memory),
    ``lpvcert_version``, ``created``.  ``settings``, ``result``, ``record`` (the file's
    verification block: a record, never a verdict), ``solver`` and ``to_dict()`` return fresh
    copies, so nothing a caller does changes the certificate.

    Parameters
    ----------
    *_, **__
        Refused: a Certificate is made by :meth:`Certificate.read` or :meth:`Certificate.from_json`.

    Examples
    --------
    >>> from lpvcert.certificate import Certificate
    >>> c = Certificate.read("certificates/example_3_2.corollary-3.1.json")
    >>> c.method, c.model.n, c.P([0.0, 0.0]).shape
    ('corollary-3.1', 2, (2, 2))
    """

    __slots__ = ("_data", "method", "model", "model_name", "model_sha256", "hash_ok", "path",
                 "sha256", "lpvcert_version", "created", "_cache")

    def __init__(self, *_, **__):
        raise TypeError("use Certificate.read(path) or Certificate.from_json(obj)")

    def __setattr__(self, name, value):
        raise AttributeError("a Certificate is immutable")

    def __delattr__(self, name):
        raise AttributeError("a Certificate is immutable")

    # -------------------------------------------------------------- construction
    @classmethod
    def read(cls, path):
        """Read and validate a certificate file (types, shapes, finiteness, sizes, depth).

        Parameters
        ----------
        path : str or path-like
            The certificate file.

        Returns
        -------
        Certificate
            Validated once, immutable; its ``record`` is never a verdict (lpvcert.verify decides).

        Raises
        ------
        CertificateError
            When the file cannot be read or is not a valid certificate.

        Examples
        --------
        >>> from lpvcert.certificate import Certificate
        >>> c = Certificate.read("certificates/example_3_2.corollary-3.1.json")
        >>> c.method, c.hash_ok
        ('corollary-3.1', True)
        """
        obj, digest = read_json_file(path)
        return cls.from_json(obj, path=os.fspath(path), sha256=digest)

    @classmethod
    def from_json(cls, obj, path=None, sha256=None):
        """Validate certificate data already parsed from JSON (see :meth:`read`).

        Parameters
        ----------
        obj : dict
            The certificate data.
        path : str, optional
            The file it came from, named in error messages.
        sha256 : str, optional
            The file's hash, if read from a file.

        Returns
        -------
        Certificate

        Raises
        ------
        CertificateError
            When the data is not a valid certificate.
        """
        where = path or "<certificate>"
        _dict(obj, where)
        if obj.get("schema") != SCHEMA:
            raise _err(f"{where}: schema", f"{str(obj.get('schema'))[:60]!r} is not {SCHEMA!r}")
        for key in ("method", "model", "settings", "result", "verification", "solver"):
            if key not in obj:
                raise _err(f"{where}: {key}", "missing")
        method = _string(obj["method"], f"{where}: method", 64)
        if not _METHOD_RE.match(method):
            raise _err(f"{where}: method", f"{method!r} is not a method name")
        mod = _dict(obj["model"], f"{where}: model")
        for key in ("name", "sha256", "spec"):
            if key not in mod:
                raise _err(f"{where}: model.{key}", "missing")
        name = _string(mod["name"], f"{where}: model.name", 200)
        recorded = _string(mod["sha256"], f"{where}: model.sha256", 64)
        if not _HEX64.match(recorded):
            raise _err(f"{where}: model.sha256", "must be 64 hexadecimal digits")
        spec = _dict(mod["spec"], f"{where}: model.spec")
        for key in ("settings", "result", "verification", "solver"):
            _dict(obj[key], f"{where}: {key}")
        try:
            model = model_from_dict(copy.deepcopy(spec), source=f"{where}: model.spec")
        except ModelError as exc:
            raise CertificateError(str(exc)) from None
        try:
            digest = spec_sha256(spec)
        except (TypeError, ValueError) as exc:
            raise _err(f"{where}: model.spec", f"cannot be hashed: {exc}") from None
        _check_settings(obj["settings"], f"{where}: settings", model)
        _check_result(obj["result"], f"{where}: result", getattr(model, "n", None), getattr(model, "m", None))
        bases = _parse_bases(obj["result"], f"{where}: result", model)
        for key in ("lpvcert_version", "created"):
            if key in obj and obj[key] is not None:
                _string(obj[key], f"{where}: {key}", 200)
        self = object.__new__(cls)
        text = json.dumps(obj, sort_keys=True, allow_nan=False)
        s = object.__setattr__
        s(self, "_data", text)
        s(self, "method", method)
        s(self, "model", model)
        s(self, "model_name", name)
        s(self, "model_sha256", recorded)
        s(self, "hash_ok", digest == recorded)
        s(self, "path", path)
        s(self, "sha256", sha256 or hashlib.sha256(text.encode()).hexdigest())
        s(self, "lpvcert_version", str(obj.get("lpvcert_version", "")))
        s(self, "created", str(obj.get("created", "")))
        s(self, "_cache", dict(bases))
        return self

    # -------------------------------------------------------------- data (fresh copies)
    def to_dict(self):
        """The certificate as plain JSON data (a fresh copy).

        Returns
        -------
        dict
            A copy; changing it does not change the certificate.
        """
        return json.loads(self._data)

    def _part(self, key):
        return self.to_dict()[key]

    settings = property(lambda self: self._part("settings"), doc="the synthesis settings (a fresh copy)")
    result = property(lambda self: self._part("result"), doc="the result block: ingredients and reported numbers (a fresh copy)")
    record = property(lambda self: self._part("verification"),
                      doc="the verification block stored in the file: a record, never trusted")
    solver = property(lambda self: self._part("solver"), doc="what the solver reported (a fresh copy)")

    def __repr__(self):
        return (f"Certificate({self.method}, model {self.model_name!r}, "
                f"{os.path.basename(self.path) if self.path else 'in memory'}, sha256 {self.sha256[:12]}...)")

    # -------------------------------------------------------------- ingredients
    def _pd(self, key):
        if key not in self._cache:
            from ..params import Basis
            res = self.to_dict()["result"]
            if key not in res:
                self._cache[key] = None
            else:
                strings, C = decode_pd(res[key], f"result.{key}")
                try:
                    basis = Basis.from_strings(strings, self.model.parameters)
                except (ModelError, ValueError) as exc:
                    raise CertificateError(f"{self.path or '<certificate>'}: result.{key}.basis: {exc}") from None
                self._cache[key] = (basis, C)
        return self._cache[key]

    def _eval(self, key, rho):
        pd = self._pd(key)
        if pd is None:
            return None
        basis, C = pd
        r = np.atleast_2d(np.asarray(rho if rho is not None else np.zeros(len(self.model.parameters)), float))
        b = basis(r)                                   # (K, nb)
        M = np.einsum("kb,brc->krc", b, C)
        return M[0] if np.ndim(rho) <= 1 else M

    def Y(self, rho=None):
        """Y(rho) (P(rho) = Y(rho)^-1), or None.

        Parameters
        ----------
        rho : array-like, optional
            A parameter point (n_rho,) or points (K, n_rho); default: rho = 0.

        Returns
        -------
        numpy.ndarray or None
            (n, n) at one point, (K, n, n) at K points; None when the certificate stores no Y.
        """
        return self._eval("Y", rho)

    def P(self, rho=None):
        """The terminal weight P(rho).

        The terminal weight P(rho) = Y(rho)^-1 (or the constant P of a certificate that
        stores P itself, e.g. Theorem 7.1).

        Parameters
        ----------
        rho : array-like, optional
            A parameter point (n_rho,) or points (K, n_rho); default: rho = 0.

        Returns
        -------
        numpy.ndarray or None
            (n, n) at one point, (K, n, n) at K points; None when the certificate has no terminal weight.
        """
        Y = self.Y(rho)
        if Y is not None:
            return np.linalg.inv(Y)
        res = self.result
        return matrix(res["P"], "result.P") if "P" in res else None

    def F(self, rho=None):
        """The terminal controller F(rho) = X(rho) Y(rho)^-1 (a stored F takes precedence).

        Parameters
        ----------
        rho : array-like, optional
            A parameter point (n_rho,) or points (K, n_rho); default: rho = 0.

        Returns
        -------
        numpy.ndarray or None
            (m, n) at one point, (K, m, n) at K points; None when there is no terminal controller.
        """
        F = self._eval("F", rho)
        if F is not None:
            return F
        X, Y = self._eval("X", rho), self.Y(rho)
        if X is None or Y is None:
            return None
        return np.linalg.solve(np.swapaxes(Y, -1, -2), np.swapaxes(X, -1, -2)).swapaxes(-1, -2)

    def terminal_controller(self, rho=None):
        """The terminal controller u = F(rho) x as a ``control.StateSpace``.

        The terminal controller u = F(rho) x as a static-gain ``control.StateSpace`` (no
        states; D = F(rho)), sampled like the model.

        Parameters
        ----------
        rho : array-like, optional
            The parameter point where F is frozen (default: rho = 0).

        Returns
        -------
        control.StateSpace or None
            The static gain D = F(rho); None when the certificate has no terminal controller.
        """
        import control
        F = self.F(rho)
        if F is None:
            return None
        Ts = getattr(self.model, "Ts", None)
        return control.ss(np.zeros((0, 0)), np.zeros((0, F.shape[1])), np.zeros((F.shape[0], 0)), F,
                          Ts if Ts else True)

    @property
    def alpha(self):
        """The level of the terminal set {x : x'P(rho)x <= alpha} (Corollary 3.1), or None."""
        a = self.result.get("alpha")
        return None if a is None else float(a)

    @property
    def terminal_set(self):
        """The terminal region as a :class:`TerminalSet`, or None when the certificate has none."""
        if self.alpha is not None and self._pd("Y") is not None:
            return TerminalSet(self, "sublevel")
        if self._pd("Z") is not None:
            return TerminalSet(self, "Z")
        return None

    def contains(self, x, rho=None):
        """Whether x lies in the terminal set X(rho).

        x in the terminal set X(rho) (False when there is none); ``rho`` defaults to the
        scheduling at x, varrho(x, F x) (state-space models).

        Parameters
        ----------
        x : array-like
            A state (n,).
        rho : array-like, optional
            The parameter point (default: the scheduling at x).

        Returns
        -------
        bool
            True when x lies in X(rho).
        """
        ts = self.terminal_set
        return bool(ts is not None and ts.contains(x, rho))


class TerminalSet:
    """X(rho) = {x : x' W(rho) x <= 1}: W = P(rho)/alpha (sublevel set, (3.15)) or Z(rho)^-1 (Theorem 3.2).

    Parameters
    ----------
    cert : Certificate
        The certificate whose terminal set this is.
    kind : str
        ``"sublevel"`` (P/alpha) or ``"Z"`` (Z^-1).
    """

    def __init__(self, cert, kind):
        self.cert, self.kind = cert, kind

    def W(self, rho=None):
        """The set's matrix W(rho): the set is {x : x' W(rho) x <= 1} (P/alpha or Z^-1).

        Parameters
        ----------
        rho : array-like, optional
            A parameter point (n_rho,) or points (K, n_rho); default: rho = 0.

        Returns
        -------
        numpy.ndarray
            (n, n) at one point, (K, n, n) at K points.
        """
        if self.kind == "sublevel":
            return self.cert.P(rho) / self.cert.alpha
        return np.linalg.inv(self.cert._eval("Z", rho))

    def value(self, x, rho=None):
        """The value x' W(rho) x (the set is where it is at most 1).

        x' W(rho) x; ``rho`` defaults to the scheduling at x (varrho(x, F x) of a
        state-space model, where the terminal controller acts), else the box centre.

        Parameters
        ----------
        x : array-like
            A state (n,).
        rho : array-like, optional
            The parameter point (default: the scheduling at x).

        Returns
        -------
        float
            x' W(rho) x (the set is where it is at most 1).
        """
        x = np.asarray(x, float)
        if rho is None:
            rho = self._rho_at(x)
        return float(x @ self.W(rho) @ x)

    def _rho_at(self, x):
        model = self.cert.model
        box = np.asarray(getattr(model, "parameter_set", np.zeros((0, 2))), float)
        centre = box.mean(axis=1) if box.size else None
        if getattr(model, "type", None) != "state-space" or not hasattr(model, "schedule"):
            return centre
        F = self.cert.F(centre)
        rho = np.asarray(model.schedule(x, F @ x if F is not None else None), float).reshape(-1)
        return rho

    def contains(self, x, rho=None):
        """Whether x lies in the terminal set at ``rho`` (default: the scheduling at x, see :meth:`value`).

        Parameters
        ----------
        x : array_like, shape (n,)
            The state.
        rho : array_like, shape (n_rho,), optional
            The scheduling parameter at which the set is taken.

        Returns
        -------
        bool
        """
        return self.value(x, rho) <= 1.0

    def __repr__(self):
        return f"TerminalSet({self.kind})"
