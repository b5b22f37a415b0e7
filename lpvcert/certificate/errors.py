"""Errors of the certificate layer."""
from __future__ import annotations


class CertificateError(ValueError):
    """A certificate file is malformed or has the wrong schema (the message names file and field)."""


class ModelHashMismatch(CertificateError):
    """The embedded model does not match its recorded hash.

    The embedded model does not match its recorded sha256: it was changed after certification.
    ``cert`` and ``model`` (rebuilt from the embedded spec as it is now) are attached.

    Parameters
    ----------
    message : str
        The one-line message.
    cert : Certificate, optional
        The certificate that was read.
    model : StateSpaceModel or IOModel or VelocityModel, optional
        The model rebuilt from the embedded spec as it is now.
    """

    def __init__(self, message, cert=None, model=None):
        super().__init__(message)
        self.cert, self.model = cert, model


class OutputError(CertificateError):
    """An output path that cannot or must not be written.

    An output path cannot (or must not) be written: it is an input, a symlink, a device, a
    folder, or the disk is full / not writable.  Nothing was written.
    """
