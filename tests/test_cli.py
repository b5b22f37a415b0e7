"""Command line: synthesize/verify round trip, tampering, and bad input (exit 2, nothing written)."""
import json
import os
import pathlib
import shutil

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from lpvcert import certificate as C
from lpvcert.cli import main
from lpvcert.model import spec_sha256

EX = pathlib.Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(scope="module")
def cert32(tmp_path_factory):
    d = tmp_path_factory.mktemp("cert")
    out = d / "e32.json"
    assert main(["synthesize", str(EX / "example_3_2.toml"), "--out", str(out), "--quiet"]) == 0
    return out


def _tamper(src, dst, fn, rehash=False):
    cert = json.loads(pathlib.Path(src).read_text())
    fn(cert)
    if rehash:
        cert["model"]["sha256"] = spec_sha256(cert["model"]["spec"])
    pathlib.Path(dst).write_text(json.dumps(cert))
    return dst


def test_round_trip(cert32, capsys):
    assert main(["verify", str(cert32)]) == 0
    capsys.readouterr()
    assert main(["verify", str(cert32), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["verified"] is True and rep["report"]["min_margin"] > 0
    cert, model = C.read_dict(cert32)
    assert cert["schema"] == "lpvcert.certificate/1" and cert["method"] == "corollary-3.1"
    assert cert["model"]["sha256"] == model.sha256
    assert cert["verification"]["status"] == "proven"      # the record of the verdict when it was written


@pytest.mark.parametrize("what, fn, rehash, failed", [
    ("alpha x 100", lambda c: c["result"].__setitem__("alpha", c["result"]["alpha"] * 100), False, "input_bound"),
    ("model entry", lambda c: c["model"]["spec"]["matrices"]["B"][0].__setitem__(0, "0.05"), False, "model.sha256"),
    ("model entry, rehashed", lambda c: c["model"]["spec"]["matrices"]["B"][0].__setitem__(0, "0.05"), True, "decrease"),
    ("Y coefficient", lambda c: c["result"]["Y"]["coefficients"][0][0].__setitem__(0, c["result"]["Y"]["coefficients"][0][0][0] * 1.5), False, None),
])
def test_tampering_fails_naming_the_check(cert32, tmp_path, capsys, what, fn, rehash, failed):
    bad = _tamper(cert32, tmp_path / "bad.json", fn, rehash)
    capsys.readouterr()
    assert main(["verify", str(bad)]) == 1, what
    out = capsys.readouterr().out
    assert "NOT VERIFIED" in out
    if failed:
        assert failed in out.split("NOT VERIFIED")[1], out


BASE = (EX / "example_3_2.toml").read_text()

BAD_MODELS = {
    "not toml": ("name = [", "TOML"),
    "missing states": (BASE.replace('states = ["x1", "x2"]\n', ""), "states"),
    "wrong dimensions": (BASE.replace('B = [["0.1"], ["0"]]', 'B = [["0.1", "1"], ["0", "1"]]'), "matrices.B"),
    "non-symmetric Q": (BASE.replace("[-0.6666666666666666, 1.0]]", "[-0.5, 1.0]]"), "cost.Q"),
    "indefinite Q": (BASE.replace("Q = [[0.4444444444444444, -0.6666666666666666], [-0.6666666666666666, 1.0]]",
                                  "Q = [[1.0, 0.0], [0.0, -1.0]]"), "cost.Q"),
    "unknown symbol": (BASE.replace('a11 = "4/3 + 0.2*rho1"', 'a11 = "4/3 + 0.2*rho9"'), "definitions"),
    "parse error": (BASE.replace('a12 = "-2/3 + 0.1*rho2"', 'a12 = "-2/3 + * 0.1"'), "definitions"),
    "code injection": (BASE.replace('rho1 = "x1"', 'rho1 = "__import__(\'os\').getcwd()"'), "scheduling.rho1"),
    "unknown field": (BASE + '\n[bogus]\na = 1\n', "bogus"),
    "empty interval": (BASE.replace("rho1 = [-0.2, 0.2]", "rho1 = [0.2, -0.2]"), "parameter_set.rho1"),
    "missing scheduling": (BASE.replace('rho2 = "x2"\n', ""), "scheduling.rho2"),
    "R not positive": (BASE.replace("R = [[0.001]]", "R = [[0.0]]"), "cost.R"),
    "unknown parameter in box": (BASE.replace("rho2 = [-0.2, 0.2]", "rho3 = [-0.2, 0.2]"), "parameter_set"),
    "bad type": (BASE.replace('type = "state-space"', 'type = "banana"'), "type"),
    "power caret": (BASE.replace('a11 = "4/3 + 0.2*rho1"', 'a11 = "4/3 + rho1^2"'), "definitions"),
}


@pytest.mark.parametrize("kind", sorted(BAD_MODELS))
def test_bad_model_file(tmp_path, capsys, kind):
    text, field = BAD_MODELS[kind]
    f = tmp_path / "bad.toml"
    f.write_text(text)
    out = tmp_path / "out.json"
    assert main(["synthesize", str(f), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(f) in err and field in err, err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists() and os.listdir(tmp_path) == ["bad.toml"]


def test_bad_certificate_inputs(tmp_path, capsys):
    f = tmp_path / "x.json"
    f.write_text("{not json")
    assert main(["verify", str(f)]) == 2
    f.write_text(json.dumps({"schema": "other"}))
    assert main(["verify", str(f)]) == 2
    assert main(["verify", str(tmp_path / "missing.json")]) == 2
    assert "Traceback" not in capsys.readouterr().err


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.one_of(st.text(max_size=300), st.binary(max_size=200).map(lambda b: b.decode("latin-1"))))
def test_garbage_model_files_never_crash(tmp_path, capsys, text):
    f = tmp_path / "g.toml"
    f.write_text(text, encoding="utf-8", errors="replace")
    out = tmp_path / "g.json"
    assert main(["synthesize", str(f), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and not out.exists()


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.dictionaries(st.sampled_from(["a11", "a12"]),
                       st.text(alphabet="x1rho2+-*/() .0123456789_abcdefghijklmnopqrstuvwxyz'[]", max_size=30),
                       min_size=1))
def test_garbage_expressions_never_crash(tmp_path, capsys, defs):
    text = BASE
    for k, v in defs.items():
        text = text.replace(text.split(f"{k} = ")[1].split("\n")[0], json.dumps(v), 1) if f"{k} = " in text else text
    f = tmp_path / "e.toml"
    f.write_text(text)
    rc = main(["synthesize", str(f), "--out", str(tmp_path / "e.json"), "--quiet", "--grid", "2", "--no-refine"])
    assert rc in (0, 1, 2)
    assert "Traceback" not in capsys.readouterr().err


def test_verify_with_proof(cert32, capsys):
    # Example 3.2 with constant ingredients: the proof closes over the whole box in a few cells
    capsys.readouterr()
    assert main(["verify", str(cert32), "--json"]) == 0          # the proof is the default
    rep = json.loads(capsys.readouterr().out)["report"]
    assert rep["status"] == "proven" and rep["proof"]["open"] == 0
    assert rep["proof"]["worst_bound"] > 0


def test_verify_against_an_edited_model(tmp_path, capsys):
    """`verify CERT --model EDITED.toml`: do the certificate's ingredients hold for the edit?"""
    cert = str(EX.parent / "certificates" / "example_3_2.corollary-3.1.json")
    heavy = tmp_path / "heavy.toml"
    heavy.write_text(BASE.replace("R = [[0.001]]", "R = [[10.0]]"))      # (3.16b) cannot hold any more
    light = tmp_path / "light.toml"
    light.write_text(BASE.replace("R = [[0.001]]", "R = [[0.0005]]"))    # a lighter input weight: still holds
    assert main(["verify", cert, "--model", str(heavy), "--json", "--quiet"]) == 1
    rep = json.loads(capsys.readouterr().out)
    assert rep["applies_to"] == "an edited model" and "decrease" in rep["failed"]
    assert main(["verify", cert, "--model", str(light), "--json", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "proven"
    assert main(["verify", cert, "--model", str(EX / "adip.toml"), "--quiet"]) == 2
    before = heavy.read_bytes()
    assert heavy.read_bytes() == before
