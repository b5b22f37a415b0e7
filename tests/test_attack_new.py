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


# ------------------------------------------------------------------ Theorem 7.1 forgeries (with the proof)
def _r71(f):
    d = load(C71)
    f(d["result"], d)
    return d


def _scale(path, c):
    def f(r, d):
        obj = r
        for k in path[:-1]:
            obj = obj[k]
        obj[path[-1]] = (c * np.array(obj[path[-1]], float)).tolist()
    return f


F71 = {
    "horizon+1": lambda r, d: (r.__setitem__("horizon", 8), d["settings"].__setitem__("horizon", 8)),
    "horizon-bool": lambda r, d: r.__setitem__("horizon", True),
    "plant-independent": lambda r, d: r.__setitem__("plant_parameter", "independent"),
    "factorization-trajectory": lambda r, d: r.__setitem__("factorization", "trajectory"),
    "box-shrunk": lambda r, d: r.__setitem__("box", [[-0.01, 0.01], [-0.1, 0.1]]),
    "box-grown": lambda r, d: r.__setitem__("box", [[-0.5, 0.5], [-0.1, 0.1]]),
    "P_terminal*2": _scale(["weights", "P_terminal"], 2.0),
    "Q*2": _scale(["weights", "Q"], 2.0),
    # found: R*2 was PROVEN (the LMI holds for the QP with 2R) although the model's cost is R:
    # verify said "proven" for a controller the runtime refuses; now the 'weights' condition fails
    "R*2": _scale(["weights", "R"], 2.0),
    "R*0.5": _scale(["weights", "R"], 0.5),
    "tau-negative": lambda r, d: r.__setitem__("tau", -r["tau"]),
    "tau-nan-string": lambda r, d: r.__setitem__("tau", "nan"),
    "P*0.5": _scale(["P"], 0.5),
    "P-nan-strings": lambda r, d: r.__setitem__("P", [["nan", "nan"], ["nan", "nan"]]),
    "blocks-fewer-repetitions": lambda r, d: r["lft"]["blocks"].__setitem__(2, [2, 2]),
    "blocks-swapped": lambda r, d: r["lft"]["blocks"].__setitem__(slice(0, 2), r["lft"]["blocks"][1::-1]),
    "blocks-other-parameter": lambda r, d: r["lft"]["blocks"].__setitem__(0, [1, 1]),
    "blocks-bool": lambda r, d: r["lft"]["blocks"].__setitem__(0, [True, 1]),
    # found: [0, 1.5] was read as [0, 1] (int() truncation) and PROVEN; now a format error
    "blocks-float-repetition": lambda r, d: r["lft"]["blocks"].__setitem__(0, [0, 1.5]),
    "blocks-huge-repetition": lambda r, d: r["lft"]["blocks"].__setitem__(0, [0, 10 ** 9]),
    "blocks-negative-index": lambda r, d: r["lft"]["blocks"].__setitem__(0, [-1, 1]),
    "blocks-string": lambda r, d: r["lft"].__setitem__("blocks", "ab"),
    "multiplier-D-negative": lambda r, d: r["multiplier"]["blocks"][0].__setitem__("D", [[-1.0]]),
    "multiplier-G-not-skew": lambda r, d: r["multiplier"]["blocks"][2].__setitem__(
        "G", (np.array(r["multiplier"]["blocks"][2]["G"]) + 1e-3 * np.eye(3)).tolist()),
    "multiplier-one-less": lambda r, d: r["multiplier"]["blocks"].pop(),
    "multiplier-size": lambda r, d: r["multiplier"]["blocks"][0].__setitem__("D", [[1.0, 0.0], [0.0, 1.0]]),
    "M-perturbed": lambda r, d: r["lft"]["M"][-1].__setitem__(0, r["lft"]["M"][-1][0] + 1e-3),
    "M-nan-string": lambda r, d: r["lft"]["M"][0].__setitem__(0, "nan"),
    "no-lft": lambda r, d: r.pop("lft"),
    "no-box": lambda r, d: r.pop("box"),
    "no-weights": lambda r, d: r.pop("weights"),
    "no-multiplier": lambda r, d: r.pop("multiplier"),
    "model-box-edited": lambda r, d: d["model"]["spec"]["parameter_set"].__setitem__("rho1", [-0.5, 0.5]),
}


@pytest.mark.parametrize("name", sorted(F71))
def test_theorem_7_1_forgery_not_proven(name):
    assert status_of(_r71(F71[name])) in ("failed", "refused"), name


def test_theorem_7_1_untouched_is_proven():
    assert status_of(load(C71)) == "proven"


# ------------------------------------------------------------------ IO forgeries (with the proof)
def _io(f, path=CIOT):
    d = load(path)
    f(d["result"], d)
    return d


FIO = {
    "alpha*2": lambda r, d: r.__setitem__("alpha", 2 * r["alpha"]),
    "alpha*1.01": lambda r, d: r.__setitem__("alpha", 1.01 * r["alpha"]),
    "Y*2": _scale(["Y", "coefficients"], 2.0),
    "X*0": _scale(["X", "coefficients"], 0.0),
    "latent-swap": lambda r, d: r.__setitem__("latent_state", r["latent_state"][::-1]),
    "bounds-u*10": _scale(["bounds", "u"], 10.0),
    "tracking-missing": lambda r, d: r.pop("tracking"),
    "reference-grid-huge": lambda r, d: d["settings"].__setitem__("reference_grid", 10 ** 6),
    "horizon-huge": lambda r, d: d["settings"].__setitem__("horizon", 10 ** 6),
    "model-reference-set-grown": lambda r, d: d["model"]["spec"].__setitem__(
        "reference_set", {k: [3 * v[0], 3 * v[1]] for k, v in d["model"]["spec"]["reference_set"].items()}),
}


@pytest.mark.parametrize("name", sorted(FIO))
def test_io_forgery_not_proven(name):
    assert status_of(_io(FIO[name])) in ("failed", "refused"), name


# ------------------------------------------------------------------ campaign and report --campaign
CAMPAIGN = ["--sampled", "--quiet", "--workers", "0", "--steps", "3"]


@pytest.fixture
def camp(tmp_path):
    shutil.copy(C71, tmp_path / "c71.json")
    (tmp_path / "x.txt").write_text("0.01 0.01\n")
    return tmp_path


@pytest.mark.parametrize("outs", [
    ["--out", "a.csv", "--figure", "a.csv"],            # found: the PNG replaced the results table (exit 0)
    ["--out", "a.png"],                                 # found: the default figure a.png replaced the table
    ["--out", "a.csv", "--figure", "a.meta.json"],
    ["--out", "a.csv", "--figure", "./a.traj.jsonl"],
    ["--out", "a.csv", "--figure", "x.txt"],            # found: the x0 file (an input) was overwritten
])
def test_campaign_outputs_never_overwrite_each_other_or_inputs(camp, outs):
    before = snapshot(camp)
    res = run_cli(["campaign", "c71.json", "--x0", "g=file:x.txt", *outs, *CAMPAIGN], cwd=camp)
    check_contract(res, BAD)
    assert snapshot(camp) == before


@pytest.mark.parametrize("spec", ["file:nonexistent", "file:/dev/zero", "grid:100000", "region:10000000",
                                  "box*nan", "1,2,3", "file:c71.json"])
def test_campaign_hostile_x0(camp, spec):
    res = run_cli(["campaign", "c71.json", "--x0", spec, "--out", "a.csv", "--no-figure", *CAMPAIGN], cwd=camp)
    check_contract(res, BAD)


@pytest.mark.parametrize("extra", [["--horizons", "1-100000000"], ["--horizons", "5-1"],
                                   ["--disturbance", "const:nan"], ["--disturbance", "noise:-1"],
                                   ["--saturation", "0"], ["--saturation", "x-1"]])
def test_campaign_hostile_axes(camp, extra):
    res = run_cli(["campaign", "c71.json", "--x0", "0.01,0.01", "--out", "a.csv", "--no-figure", *extra, *CAMPAIGN],
                  cwd=camp)
    check_contract(res, BAD)


def test_report_campaign_from_devices_and_fifos(camp):
    """found: `report --campaign /dev/zero` read without bound (killed); a FIFO blocked open()."""
    import os
    os.mkfifo(camp / "ff.csv")
    for src in ["/dev/zero", "ff.csv"]:
        res = run_cli(["report", "c71.json", "--campaign", src, "--sampled", "--out", "z.html"], cwd=camp)
        check_contract(res, BAD, contains="regular file")
    res = run_cli(["campaign", "c71.json", "--x0", "0.01,0.01", "--out", "a.csv", *CAMPAIGN], cwd=camp)
    check_contract(res, OK)
    os.symlink("/dev/zero", camp / "a.traj.jsonl.tmp")
    os.replace(camp / "a.meta.json", camp / "a.meta.json.bak")
    os.symlink("/dev/zero", camp / "a.meta.json")
    res = run_cli(["report", "c71.json", "--campaign", "a.csv", "--sampled", "--out", "z.html"], cwd=camp)
    check_contract(res, BAD, contains="regular file")


def test_theorem_7_1_settings_horizon_must_equal_the_certified_horizon(tmp_path):
    import json as _json
    from lpvcert import methods as _methods
    from lpvcert.certificate import Certificate as _C
    c = _json.loads(open("certificates/example_7_4.theorem-7.1.json").read())
    c["settings"]["horizon"] = c["result"]["horizon"] + 2
    p = tmp_path / "h.json"
    p.write_text(_json.dumps(c))
    cert = _C.read(p)
    v = _methods.of(cert).verify(cert, prove=False)
    assert v.status == "failed" and "format" in v.failed
