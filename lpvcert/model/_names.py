"""What every model object derives from its names and spec (one place for the three model
kinds: state-space, input-output, velocity form)."""
from __future__ import annotations

import sympy as sp


class ModelNames:
    """Mixin: symbol lists and the spec hash from ``parameters``, ``states``, ``inputs``, ``spec``."""

    @property
    def m(self):
        return len(self.inputs)

    @property
    def n_rho(self):
        return len(self.parameters)

    @property
    def rho_symbols(self):
        return [sp.Symbol(p) for p in self.parameters]

    @property
    def x_symbols(self):
        return [sp.Symbol(s) for s in self.states]

    @property
    def u_symbols(self):
        return [sp.Symbol(s) for s in self.inputs]

    @property
    def sha256(self):
        from . import spec_sha256
        return spec_sha256(self.spec)
