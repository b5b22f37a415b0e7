"""The certificate: versioned JSON that anyone can re-check without trusting the solver.

Layout (docs/certificate.md): schema, method, model {name, sha256, spec}, settings, result,
verification, solver, lpvcert_version, created.  A parameter-dependent matrix is stored as
{"basis": [expr strings], "coefficients": [M0, M1, ...]}: M(rho) = sum_i basis_i(rho) M_i.

:class:`Certificate` (lpvcert.certificate.schema) is the typed, immutable, validated object;
the ``verification`` block of a file is a record and never a verdict (lpvcert.verify decides).
Files are written atomically and only to regular files that are not inputs (files.py).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math

import numpy as np

from ..model import spec_sha256
from .errors import CertificateError, ModelHashMismatch, OutputError
from .files import atomic_write_bytes, atomic_write_text as _atomic_write_text, check_output
from .schema import SCHEMA, Certificate, TerminalSet, decode_pd, read_json_file

RUN_SCHEMA = "lpvcert.run/1"


def lpvcert_version():
    """The version of lpvcert recorded in certificates.

    Returns
    -------
    str
        ``lpvcert.__version__``.
    """
    from .. import __version__
    return __version__


def utc_now():
    """The current UTC time, to the second, as ISO 8601 with a ``Z`` suffix.

    Returns
    -------
    str
        For example ``2026-01-01T12:00:00Z``.
    """
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# ---------------------------------------------------------------- parameter-dependent matrices
def encode_pd(basis_strings, coefficients):
    """{"basis": [...], "coefficients": [M0, M1, ...]} from a list of arrays.

    Parameters
    ----------
    basis_strings : sequence of str
        The basis functions of the parameter dependence (``basis.strings``).
    coefficients : sequence of array-like
        One coefficient matrix per basis function.

    Returns
    -------
    dict
        ``{"basis": [...], "coefficients": [...]}`` as JSON data.

    Raises
    ------
    ValueError
        When the numbers of basis functions and matrices differ.
    """
    coeffs = [np.asarray(c, float).tolist() for c in coefficients]
    if len(coeffs) != len(basis_strings):
        raise ValueError("one coefficient matrix per basis function")
    return {"basis": list(basis_strings), "coefficients": coeffs}


def encode_const(M):
    """A constant matrix in the parameter-dependent encoding (the basis ``["1"]``).

    Parameters
    ----------
    M : array-like
        The matrix.

    Returns
    -------
    dict
        ``{"basis": ["1"], "coefficients": [M]}``.
    """
    return encode_pd(["1"], [M])


# ---------------------------------------------------------------- JSON helpers
def _clean(obj):
    """Make numpy objects JSON-serializable; non-finite floats become strings."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else ("inf" if v > 0 else "-inf" if v < 0 else "nan")
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def dumps(obj) -> str:
    """The JSON text of ``obj`` as lpvcert writes it (numpy values converted, non-finite floats as strings).

    Parameters
    ----------
    obj : object
        JSON-like data (dicts, lists, numbers, strings, numpy arrays).

    Returns
    -------
    str
        Indented JSON text.
    """
    return json.dumps(_clean(obj), indent=1, allow_nan=False)


def atomic_write_text(path, text, inputs=(), what="output"):
    """Write text to a file atomically.

    Write text to path atomically (see lpvcert.certificate.files): never half-written, never
    over an input, a symlink, a device or a folder.

    Parameters
    ----------
    path : str or path-like
        The output file (checked by :func:`check_output`).
    text : str
        The content (written as UTF-8).
    inputs : sequence of path-like, optional
        The command's inputs, never overwritten.
    what : str, optional
        What the file is, named in error messages.

    Returns
    -------
    str
        The path written.

    Raises
    ------
    OutputError
        When the path is an input, a symbolic link, a device or a folder, or the write fails
        (a full disk is named as such); nothing is left half-written.
    """
    return _atomic_write_text(path, text, inputs=inputs, what=what)


def atomic_write_json(path, obj, inputs=(), what="output"):
    """Write ``obj`` as JSON (numpy values converted, non-finite floats as strings) atomically.

    Parameters
    ----------
    path : str or path-like
        The output file.
    obj : object
        JSON-like data.
    inputs : sequence of paths
        The command's inputs, never overwritten.
    what : str
        What the file is, named in error messages.

    Raises
    ------
    OutputError
        When the path is refused (an input, a symlink, a device, a folder) or the write fails.

    Returns
    -------
    str
        The path written.
    """
    return atomic_write_text(path, dumps(obj) + "\n", inputs=inputs, what=what)


def file_sha256(path):
    """The SHA-256 of a file's bytes, in hex.

    Parameters
    ----------
    path : str or path-like
        The file.

    Returns
    -------
    str
        64 hexadecimal digits.
    """
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


# ---------------------------------------------------------------- certificates
def build(method, model, settings, result, verification, solver):
    """Assemble a certificate as JSON data.

    Assemble the certificate dictionary (plain JSON data); ``method`` is a registered name
    (lpvcert.methods validates it).

    Parameters
    ----------
    method : str
        The method name.
    model : StateSpaceModel or IOModel or VelocityModel
        The model; its spec is embedded with its hash.
    settings, result, verification, solver : dict
        The sections of the certificate (certificate.md): the synthesis settings, the
        certified ingredients, the record of today's verification and the solver record.

    Returns
    -------
    dict
        The certificate as JSON data (schema ``lpvcert.certificate/1``).
    """
    return _clean({
        "schema": SCHEMA,
        "method": str(method),
        "model": {"name": model.name, "sha256": spec_sha256(model.spec), "spec": model.spec},
        "settings": settings,
        "result": result,
        "verification": verification,
        "solver": solver,
        "lpvcert_version": lpvcert_version(),
        "created": utc_now(),
    })


def write(path, cert, inputs=()):
    """Write a certificate dict atomically.

    Write a certificate dict atomically.  Whether it may be written (what its verdict is) is
    decided by the caller from a verdict computed now (lpvcert.pipeline), never from the dict.

    Parameters
    ----------
    path : str or path-like
        The certificate file (checked by :func:`check_output`).
    cert : dict
        The certificate (from :func:`build`).
    inputs : sequence of path-like, optional
        The command's inputs, never overwritten.

    Returns
    -------
    str
        The path written.

    Raises
    ------
    OutputError
        When the path is an input, a symbolic link, a device or a folder, or the write fails.
    """
    return atomic_write_json(path, cert, inputs=inputs, what="certificate")


def read(path):
    """Read and validate a certificate file.

    Load a certificate file -> :class:`Certificate` (validated; the model hash is checked by
    the verifier: ``Certificate.hash_ok``).

    Parameters
    ----------
    path : str or path-like
        The certificate file.

    Returns
    -------
    Certificate
        Validated once, immutable.

    Raises
    ------
    CertificateError
        When the file cannot be read or is not a valid certificate.

    Examples
    --------
    >>> from lpvcert.certificate import read
    >>> c = read("certificates/example_3_2.corollary-3.1.json")
    >>> c.method, c.hash_ok
    ('corollary-3.1', True)
    """
    return Certificate.read(path)


def read_dict(path):
    """A certificate file's JSON data and model, for scripts.

    (plain JSON dict, model) of a certificate file, for scripts that work on the data; raises
    ModelHashMismatch when the embedded model no longer matches its hash.

    Parameters
    ----------
    path : str or path-like
        The certificate file.

    Returns
    -------
    tuple of (dict, StateSpaceModel or IOModel or VelocityModel)
        The certificate as JSON data and its model rebuilt from the embedded spec.

    Raises
    ------
    CertificateError
        When the file is not a valid certificate.
    ModelHashMismatch
        When the embedded model does not match its hash.
    """
    c = Certificate.read(path)
    if not c.hash_ok:
        raise ModelHashMismatch(f"{path}: model.sha256: the embedded model does not match its hash: the model "
                                "was changed after certification", cert=c.to_dict(), model=c.model)
    return c.to_dict(), c.model
