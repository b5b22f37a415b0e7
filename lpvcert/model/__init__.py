"""Quasi-LPV models: parse model files safely, evaluate A(rho), B(rho) vectorized, discretize,
simulate the nonlinear plant, check the embedding."""
from __future__ import annotations

import os
import re
import tomllib

from .errors import ModelError, ResourceLimit, echo
from .expr import ExpressionError, MatrixFunction, parse_expression
from .statespace import StateSpaceModel, canonical_json, discretize, spec_sha256

__all__ = ["ModelError", "ExpressionError", "ResourceLimit", "MAX_MODEL_FILE_BYTES", "MatrixFunction", "parse_expression", "StateSpaceModel",
           "load_model", "model_from_dict", "ss_model", "canonical_json", "spec_sha256", "discretize"]

_BUILDERS = {"state-space": StateSpaceModel.from_dict}


def register_model_type(name, builder):
    """Model types other than state-space (e.g. input-output) register their builder here.

    Parameters
    ----------
    name : str
        The value of the model file's ``type`` key (e.g. ``"input-output"``).
    builder : callable
        ``builder(spec, source=...)`` returning the model of a parsed model-file dictionary.
    """
    _BUILDERS[name] = builder


MAX_MODEL_FILE_BYTES = 2 * 1024 * 1024   # a model file is read only below this size


def model_from_dict(spec, source="<dict>"):
    """Build a model from a parsed model-file dictionary (the `spec` of a certificate).

    Parameters
    ----------
    spec : dict
        The parsed model file (TOML tables as dicts), or a certificate's ``model.spec``.
    source : str, optional
        The name used in error messages.

    Returns
    -------
    StateSpaceModel or IOModel or VelocityModel
        The model of the spec's ``type``.

    Raises
    ------
    ModelError
        When the spec is not a table, names an unknown type, is nested too deeply or has a bad
        table or key.

    Examples
    --------
    >>> import tomllib
    >>> from lpvcert.model import model_from_dict
    >>> with open("examples/example_3_2.toml", "rb") as f:
    ...     m = model_from_dict(tomllib.load(f), source="example_3_2.toml")
    >>> m.n, m.m, m.n_rho
    (2, 1, 2)
    """
    if not isinstance(spec, dict):
        raise ModelError(source, None, "a model must be a table")
    kind = spec.get("type", "state-space")
    if kind == "input-output" and kind not in _BUILDERS:
        from . import io  # noqa: F401  (registers the input-output builder)
    if kind == "velocity" and kind not in _BUILDERS:
        from . import velocity  # noqa: F401  (registers the velocity-form builder, Chapter 4)
    builder = _BUILDERS.get(kind) if isinstance(kind, str) else None
    if builder is None:
        raise ModelError(source, "type", f"{echo(kind, 40)} is not one of "
                         f"{', '.join(sorted(set(_BUILDERS) | {'input-output', 'velocity'}))}")
    try:
        return builder(spec, source=source)
    except RecursionError:
        raise ModelError(source, None, "the model is nested too deeply to process") from None


def _toml_line(exc):
    m = re.search(r"\(at line (\d+), column (\d+)\)", str(exc))
    return (f"line {m.group(1)}", str(exc)[:m.start()].strip()) if m else (None, str(exc))


def load_model(path):
    """Read and validate a TOML model file.

    Read a TOML model file (docs/model-file.md); every problem is one ModelError line
    ``<file>: <field>: <problem>``.  The size is checked before reading (MAX_MODEL_FILE_BYTES).

    Parameters
    ----------
    path : str or path-like
        The model file.

    Returns
    -------
    StateSpaceModel or IOModel
        An IOModel for ``type = "input-output"``.

    Raises
    ------
    ModelError
        When the file cannot be read or a table or key is bad.

    Examples
    --------
    >>> from lpvcert.model import load_model
    >>> m = load_model("examples/example_3_2.toml")
    >>> m.states, m.parameter_set.shape
    (['x1', 'x2'], (2, 2))
    """
    try:
        path = os.fspath(path)
    except TypeError:
        raise ModelError("<model>", None, f"a model path must be a string, got {type(path).__name__}") from None
    try:
        isdir = os.path.isdir(path)
        size = None if isdir else os.stat(path).st_size
    except FileNotFoundError:
        raise ModelError(path, None, "cannot read: no such file") from None
    except (OSError, ValueError) as exc:
        raise ModelError(path, None, f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    if isdir:
        raise ModelError(path, None, "cannot read: is a directory, not a model file")
    if size > MAX_MODEL_FILE_BYTES:
        raise ResourceLimit(None, f"the file has {size} bytes, the limit is {MAX_MODEL_FILE_BYTES} "
                            "(MAX_MODEL_FILE_BYTES)", size, MAX_MODEL_FILE_BYTES, "MAX_MODEL_FILE_BYTES").at(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_MODEL_FILE_BYTES + 1)
    except FileNotFoundError:
        raise ModelError(path, None, "cannot read: no such file") from None
    except IsADirectoryError:
        raise ModelError(path, None, "cannot read: is a directory, not a model file") from None
    except PermissionError:
        raise ModelError(path, None, "cannot read: permission denied") from None
    except (OSError, ValueError) as exc:      # ValueError: e.g. a NUL byte in the path
        raise ModelError(path, None, f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    if len(raw) > MAX_MODEL_FILE_BYTES:
        raise ResourceLimit(None, f"the file has more than {MAX_MODEL_FILE_BYTES} bytes (MAX_MODEL_FILE_BYTES)",
                            len(raw), MAX_MODEL_FILE_BYTES, "MAX_MODEL_FILE_BYTES").at(path)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ModelError(path, f"line {line}", "not UTF-8 text (a model file is a UTF-8 TOML file)") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        where, msg = _toml_line(exc)
        if where is None and "end of document" in msg:
            where = f"line {text.count(chr(10)) + 1}"
        raise ModelError(path, where, f"not valid TOML: {msg}") from None
    except RecursionError:
        raise ModelError(path, None, "not valid TOML: arrays or tables nested too deeply") from None
    return model_from_dict(data, source=path)


def ss_model(name, states, inputs, parameters, A, B, scheduling, parameter_set, Q, R, **kw):
    """Build a state-space qLPV model from Python, with the model file's vocabulary.

    Build a state-space qLPV model from Python with the vocabulary of the model file:
    ``A``, ``B`` are nested lists of expression strings (or numbers); boxes are dicts
    name -> [lo, hi]; ``Q``, ``R`` nested lists or arrays; further keywords as in the file
    (``C``, ``definitions``, ``rate_set``, ``input_bounds``, ``time``, ``discretization``,
    ``nonlinear``, ``P``, ``synthesis``).

    Parameters
    ----------
    name : str
        The model's name.
    states, inputs, parameters : list of str
        The names of the states, inputs and scheduling parameters.
    A, B : nested lists of str or float
        The entries of A(rho) (n x n) and B(rho) (n x m) as expressions in the parameters.
    scheduling : dict
        parameter name -> expression in the states and inputs (rho = varrho(x, u)).
    parameter_set : dict
        parameter name -> [lo, hi], the box P.
    Q, R : array-like
        The stage-cost weights (n x n, m x m).
    **kw
        Further model-file keys (``C``, ``definitions``, ``rate_set``, ``input_bounds``, ``time``,
        ``discretization``, ``nonlinear``, ``P``, ``synthesis``).

    Returns
    -------
    StateSpaceModel
        The model, exactly as if read from the equivalent model file.

    Raises
    ------
    TypeError
        When a keyword is not a model-file key.
    ModelError
        When an entry is invalid (one line naming the field).

    Examples
    --------
    >>> from lpvcert.model import ss_model
    >>> m = ss_model("toy", ["x1", "x2"], ["u"], ["rho"], A=[[1, 0.1], [0, "1 + 0.1*rho"]], B=[[0], [0.1]],
    ...              scheduling={"rho": "x1"}, parameter_set={"rho": [-1, 1]}, Q=[[1, 0], [0, 1]], R=[[1]])
    >>> m.AB([0.5])[0]
    array([[1.  , 0.1 ],
           [0.  , 1.05]])
    """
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
