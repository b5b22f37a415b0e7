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
    from .. import __version__
    return __version__


def utc_now():
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")


# ---------------------------------------------------------------- parameter-dependent matrices
def encode_pd(basis_strings, coefficients):
    """{"basis": [...], "coefficients": [M0, M1, ...]} from a list of arrays."""
    coeffs = [np.asarray(c, float).tolist() for c in coefficients]
    if len(coeffs) != len(basis_strings):
        raise ValueError("one coefficient matrix per basis function")
    return {"basis": list(basis_strings), "coefficients": coeffs}


def encode_const(M):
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
    return json.dumps(_clean(obj), indent=1, allow_nan=False)


def atomic_write_text(path, text, inputs=(), what="output"):
    """Write text to path atomically (see lpvcert.certificate.files): never half-written, never
    over an input, a symlink, a device or a folder."""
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
    """
    return atomic_write_text(path, dumps(obj) + "\n", inputs=inputs, what=what)


def file_sha256(path):
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


# ---------------------------------------------------------------- certificates
def build(method, model, settings, result, verification, solver):
    """Assemble the certificate dictionary (plain JSON data); ``method`` is a registered name
    (lpvcert.methods validates it)."""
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
    """Write a certificate dict atomically.  Whether it may be written (what its verdict is) is
    decided by the caller from a verdict computed now (lpvcert.pipeline), never from the dict."""
    return atomic_write_json(path, cert, inputs=inputs, what="certificate")


def read(path):
    """Load a certificate file -> :class:`Certificate` (validated; the model hash is checked by
    the verifier: ``Certificate.hash_ok``)."""
    return Certificate.read(path)


def read_dict(path):
    """(plain JSON dict, model) of a certificate file, for scripts that work on the data; raises
    ModelHashMismatch when the embedded model no longer matches its hash."""
    c = Certificate.read(path)
    if not c.hash_ok:
        raise ModelHashMismatch(f"{path}: model.sha256: the embedded model does not match its hash: the model "
                                "was changed after certification", cert=c.to_dict(), model=c.model)
    return c.to_dict(), c.model
