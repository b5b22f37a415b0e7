"""The certificate: versioned JSON that anyone can re-check without trusting the solver.

Layout (DESIGN.md): schema, method, model {name, sha256, spec}, settings, result,
verification, solver, lpvcert_version, created.  A parameter-dependent matrix is stored as
{"basis": [expr strings], "coefficients": [M0, M1, ...]}: M(rho) = sum_i basis_i(rho) M_i.
Files are written atomically (temporary file in the same folder, fsync, rename).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import tempfile

import numpy as np

from ..model import ModelError, model_from_dict, spec_sha256

SCHEMA = "lpvcert.certificate/1"
RUN_SCHEMA = "lpvcert.run/1"
METHODS = ("corollary-3.1", "theorem-3.2", "theorem-5.1", "theorem-5.1-tracking", "theorem-7.1")


class CertificateError(ValueError):
    """A certificate file is malformed, has the wrong schema, or its model hash does not hold."""


class ModelHashMismatch(CertificateError):
    """The embedded model does not match its recorded sha256: it was changed after certification.
    ``cert`` and ``model`` (rebuilt from the embedded spec as it is now) are attached."""

    def __init__(self, message, cert=None, model=None):
        super().__init__(message)
        self.cert, self.model = cert, model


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


def decode_pd(obj, where="matrix"):
    """-> (basis strings, coefficients array (nb, r, c)); checks the shape."""
    if not isinstance(obj, dict) or "basis" not in obj or "coefficients" not in obj:
        raise CertificateError(f"{where}: expected {{basis, coefficients}}")
    basis = obj["basis"]
    try:
        C = np.array(obj["coefficients"], dtype=float)
    except (ValueError, TypeError):
        raise CertificateError(f"{where}: coefficients are not equally sized numeric matrices") from None
    if C.ndim != 3 or C.shape[0] != len(basis):
        raise CertificateError(f"{where}: need one coefficient matrix per basis function")
    if not np.all(np.isfinite(C)):
        raise CertificateError(f"{where}: coefficients must be finite")
    return list(basis), C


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


def atomic_write_text(path, text):
    """Write text to path atomically: nothing half-written is ever left at path."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=os.path.basename(path), dir=folder)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)      # mkstemp creates 0600; give the file the usual mode
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_write_json(path, obj):
    atomic_write_text(path, dumps(obj) + "\n")


def file_sha256(path):
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


# ---------------------------------------------------------------- certificates
def build(method, model, settings, result, verification, solver):
    """Assemble the certificate dictionary (plain JSON data)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method}")
    return _clean({
        "schema": SCHEMA,
        "method": method,
        "model": {"name": model.name, "sha256": spec_sha256(model.spec), "spec": model.spec},
        "settings": settings,
        "result": result,
        "verification": verification,
        "solver": solver,
        "lpvcert_version": lpvcert_version(),
        "created": utc_now(),
    })


def write(path, cert, allow_unverified=False):
    status = (cert.get("verification") or {}).get("status")
    if status not in ("verified", "proven") and not allow_unverified:
        raise CertificateError(f"{path}: the certificate did not verify (status {status!r}); "
                               "refusing to write it as a certificate (use --allow-unverified to keep it)")
    atomic_write_json(path, cert)


def read(path):
    """Load a certificate; check the schema, the fields and the model hash.
    Returns (cert dict, model object rebuilt from the embedded spec)."""
    path = os.fspath(path)
    try:
        with open(path) as fh:
            cert = json.load(fh)
    except FileNotFoundError:
        raise CertificateError(f"{path}: no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CertificateError(f"{path}: not valid JSON: {exc}") from None
    return check(cert, path)


def check(cert, path="<certificate>"):
    if not isinstance(cert, dict):
        raise CertificateError(f"{path}: a certificate is a JSON object")
    if cert.get("schema") != SCHEMA:
        raise CertificateError(f"{path}: schema: {cert.get('schema')!r} is not {SCHEMA!r}")
    for key in ("method", "model", "settings", "result", "verification", "solver"):
        if key not in cert:
            raise CertificateError(f"{path}: {key}: missing")
    if cert["method"] not in METHODS:
        raise CertificateError(f"{path}: method: {cert['method']!r} is not one of {', '.join(METHODS)}")
    mod = cert["model"]
    if not isinstance(mod, dict) or not {"name", "sha256", "spec"} <= set(mod):
        raise CertificateError(f"{path}: model: needs name, sha256 and spec")
    digest = spec_sha256(mod["spec"])
    try:
        model = model_from_dict(mod["spec"], source=f"{path}: model.spec")
    except ModelError as exc:
        raise CertificateError(str(exc)) from None
    if digest != mod["sha256"]:
        raise ModelHashMismatch(f"{path}: model.sha256: the embedded model does not match its hash "
                                f"(recorded {str(mod['sha256'])[:12]}..., computed {digest[:12]}...): "
                                "the model was changed after certification", cert=cert, model=model)
    return cert, model
