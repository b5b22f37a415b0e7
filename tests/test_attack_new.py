"""Attacks on the new parts: theorem-4.1 velocity certificates, Theorem 7.1 and IO proofs, offset-free
tracking, `lpvcert campaign`, `lpvcert check`, `lpvcert verify --model`, the exact controller.

Every forged certificate must be failed or refused (never proven); every hostile input must give the
documented exit code with one line on stderr and no traceback, within the harness's time and memory
limits (tests/hostile/harness.py)."""
import copy
import json
import math
import pathlib
import shutil
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / "hostile"))
from harness import changed, check_contract, preload, run_cli, snapshot  # noqa: E402

from lpvcert import methods
from lpvcert.certificate import Certificate, CertificateError
from lpvcert.model import ModelError

preload()

ROOT = pathlib.Path(__file__).resolve().parents[1]
C41 = ROOT / "certificates" / "robot_velocity.theorem-4.1.json"
C71 = ROOT / "certificates" / "example_7_4.theorem-7.1.json"
CIO = ROOT / "certificates" / "robot_io.theorem-5.1.json"
CIOT = ROOT / "certificates" / "robot_io.theorem-5.1-tracking.json"
MV = ROOT / "examples" / "robot_velocity.toml"
M74 = ROOT / "examples" / "example_7_4.toml"
MOF = ROOT / "examples" / "adip_offset_free.toml"
OK, NO, BAD = 0, 1, 2


def load(p):
    return json.loads(pathlib.Path(p).read_text())


def status_of(d, prove=True, **kw):
    """Today's status of a certificate dict, or 'refused' when it cannot be read."""
    try:
        cert = Certificate.from_json(copy.deepcopy(d))
        return methods.of(cert).verify(cert, prove=prove, **kw).status
    except (CertificateError, ModelError):
        return "refused"


# ------------------------------------------------------------------ theorem-4.1 forgeries (grid check)
def _v(f):
    d = load(C41)
    f(d["result"])
    return d


def _set(key, value):
    def f(r):
        r[key] = value
    return f


def _cell(key, value):
    def f(r):
        r["cells"][0][key] = value
    return f


V_FORGERIES = {
    "gamma-too-small": _cell("gamma", 0.5),
    "gamma-one": _cell("gamma", 1.0),
    "gamma-nan-string": _cell("gamma", "nan"),
    "gamma-bool": _cell("gamma", True),
    "K-zero": _cell("K", [[0.0] * 6, [0.0] * 6]),
    "L-negative": lambda r: r["cells"][0].__setitem__("L", (-np.array(r["cells"][0]["L"])).tolist()),
    "L-huge-shape": _cell("L", [[1.0] * 7] * 7),
    "no-cells": _set("cells", []),
    "half-tree": _cell("path", "0l"),
    "two-halves-same": lambda r: r.__setitem__("cells", [dict(r["cells"][0], path="0l"), dict(r["cells"][0], path="00l")]),
    "axis-out-of-range": _cell("path", "9l"),
    "alpha-negative": lambda r: (r.__setitem__("alpha", -2.0), r.__setitem__("P", (-np.array(r["P"])).tolist())),
    "P-not-alpha-Q1": lambda r: r.__setitem__("P", (2 * np.array(r["P"])).tolist()),
    "alpha-missing": lambda r: r.pop("alpha"),
    "P-nan": lambda r: r.__setitem__("P", [["nan", 0.0], [0.0, "nan"]]),
    "cells-not-list": _set("cells", {"path": ""}),
}


@pytest.mark.parametrize("name", sorted(V_FORGERIES))
def test_velocity_forgery_not_certified(name):
    assert status_of(_v(V_FORGERIES[name]), prove=False) in ("failed", "refused"), name


def test_velocity_gamma_string_is_not_read_as_number():
    d = _v(_cell("gamma", "0.99"))
    assert status_of(d, prove=False) in ("failed", "refused")


def test_velocity_model_edit_fails_hash():
    d = load(C41)
    d["model"]["spec"]["scheduling_set"]["omega1"] = [-60.0, 60.0]
    assert status_of(d, prove=False) == "failed"


def test_velocity_verify_grid_bomb_is_bad_input(tmp_path):
    """--grid 30 on a 6-D box is 7e8 points: refused before allocating (was: tens of GiB)."""
    res = run_cli(["verify", C41, "--sampled", "--grid", "30", "--quiet"], cwd=tmp_path)
    check_contract(res, BAD, contains="grid")


def test_velocity_proof_budget_gives_not_proven():
    d = load(C41)
    cert = Certificate.from_json(d)
    v = methods.of(cert).verify(cert, prove=True, proof_budget={"max_cells": 5, "time_budget_s": 5})
    assert v.status != "proven"
