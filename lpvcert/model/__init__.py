"""Quasi-LPV models: parse model files safely, evaluate A(rho), B(rho) vectorized, discretize,
simulate the nonlinear plant, check the embedding."""
from __future__ import annotations

import os
import tomllib

from .errors import ModelError
from .expr import ExpressionError, MatrixFunction, parse_expression
from .statespace import StateSpaceModel, canonical_json, discretize, spec_sha256

__all__ = ["ModelError", "ExpressionError", "MatrixFunction", "parse_expression", "StateSpaceModel",
           "load_model", "model_from_dict", "ss_model", "canonical_json", "spec_sha256", "discretize"]

_BUILDERS = {"state-space": StateSpaceModel.from_dict}


def register_model_type(name, builder):
    """Model types other than state-space (e.g. input-output) register their builder here."""
    _BUILDERS[name] = builder


def model_from_dict(spec, source="<dict>"):
    """Build a model from a parsed model-file dictionary (the `spec` of a certificate)."""
    if not isinstance(spec, dict):
        raise ModelError(source, "<top>", "a model must be a table")
    kind = spec.get("type", "state-space")
    if kind == "input-output" and kind not in _BUILDERS:
        from . import io  # noqa: F401  (registers the input-output builder)
    builder = _BUILDERS.get(kind)
    if builder is None:
        raise ModelError(source, "type", f"'{kind}' is not one of {', '.join(sorted(set(_BUILDERS) | {'input-output'}))}")
    return builder(spec, source=source)


def load_model(path):
    """Read a TOML model file (see DESIGN.md); errors name the file, the field and the problem."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ModelError(path, "<file>", "no such file") from None
    except IsADirectoryError:
        raise ModelError(path, "<file>", "is a directory") from None
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(path, "<toml>", f"not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ModelError(path, "<file>", "not a UTF-8 text file") from None
    return model_from_dict(data, source=path)


def ss_model(name, states, inputs, parameters, A, B, scheduling, parameter_set, Q, R, **kw):
    """Build a state-space qLPV model from Python with the vocabulary of the model file:
    ``A``, ``B`` are nested lists of expression strings (or numbers); boxes are dicts
    name -> [lo, hi]; ``Q``, ``R`` nested lists or arrays; further keywords as in the file
    (``C``, ``definitions``, ``rate_set``, ``input_bounds``, ``time``, ``discretization``,
    ``nonlinear``, ``P``, ``synthesis``)."""
    import numpy as np

    tolist = lambda M: np.asarray(M, dtype=float).tolist() if not isinstance(M, list) else M  # noqa: E731
    spec = {"name": name, "type": "state-space", "time": kw.pop("time", "discrete"),
            "states": list(states), "inputs": list(inputs), "parameters": list(parameters),
            "matrices": {"A": A, "B": B}, "scheduling": dict(scheduling),
            "parameter_set": {k: list(v) for k, v in parameter_set.items()},
            "cost": {"Q": tolist(Q), "R": tolist(R)}}
    if "C" in kw:
        spec["matrices"]["C"] = kw.pop("C")
    if "P" in kw:
        spec["cost"]["P"] = tolist(kw.pop("P"))
    for key in ("definitions", "rate_set", "input_bounds", "state_bounds", "discretization",
                "nonlinear", "synthesis", "outputs", "description"):
        if key in kw:
            spec[key] = kw.pop(key)
    if kw:
        raise TypeError(f"unknown keyword(s): {', '.join(kw)}")
    return StateSpaceModel.from_dict(spec, source=f"<ss_model {name}>")
