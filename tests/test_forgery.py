"""Certificates that cannot lie: every forgery of the issue is refused, by the verifier, the
runtime, simulate and report.  Verdicts are computed now; nothing in a file, a dict or a keyword
makes a certificate certified."""
from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from lpvcert import methods
from lpvcert.certificate import Certificate, CertificateError
from lpvcert.cli import main
from lpvcert.model import spec_sha256
from lpvcert.verify import VerifiedCertificate

ROOT = pathlib.Path(__file__).resolve().parents[1]
CERT32 = ROOT / "certificates" / "example_3_2.corollary-3.1.json"


def _edit(tmp_path, fn, rehash=False, src=CERT32, name="forged.json"):
    c = json.loads(src.read_text())
    fn(c)
    if rehash:
        c["model"]["sha256"] = spec_sha256(c["model"]["spec"])
    out = tmp_path / name
    out.write_text(json.dumps(c))
    return out


def _claims_proven(c):
    c["verification"] = {"status": "proven", "proof": {"status": "proven", "open": 0}, "min_margin": 1.0,
                         "conditions": {}, "failed": []}


def _scale(key, k):
    def fn(c):
        c["result"][key] = c["result"][key] * k
    return fn


def _scale_pd(key, k):
    def fn(c):
        c["result"][key]["coefficients"] = (np.asarray(c["result"][key]["coefficients"]) * k).tolist()
    return fn


def _set_R(c):
    c["model"]["spec"]["cost"]["R"] = [[10.0]]      # heavier input weight: (3.16b) no longer holds


def _method_32(c):
    c["method"] = "theorem-3.2"


FORGERIES = {
    "alpha x 100": (_scale("alpha", 100.0), False),
    "X x 3": (_scale_pd("X", 3.0), False),
    "R changed, hash recomputed": (_set_R, True),
    "method theorem-3.2 without Z": (_method_32, False),
    "input box excludes 0, hash recomputed": (
        lambda c: c["model"]["spec"]["input_bounds"].__setitem__("u", [0.05, 0.1]), True),
}


@pytest.mark.parametrize("what", sorted(FORGERIES))
def test_forgeries_claiming_proven_are_refused_everywhere(tmp_path, capsys, what):
    fn, rehash = FORGERIES[what]
    bad = _edit(tmp_path, lambda c: (fn(c), _claims_proven(c)), rehash)
    before = bad.read_bytes()
    assert main(["verify", str(bad)]) in (1, 2), what
    out = capsys.readouterr()
    assert "PROVEN" not in out.out.split("verdict:")[-1] and "Traceback" not in out.err
    assert main(["simulate", str(bad), "--x0", "0.01", "0.01", "--steps", "3"]) in (1, 2)
    assert "Traceback" not in capsys.readouterr().err
    html = tmp_path / "r.html"
    rc = main(["report", str(bad), "--out", str(html)])
    assert rc in (1, 2)
    if rc == 1:                     # a report was written: its headline says so
        text = html.read_text()
        assert "NOT certified" in text and "Certified (proven" not in text
    assert bad.read_bytes() == before          # never overwritten


def test_the_stored_verdict_is_never_read(tmp_path, capsys):
    # a good certificate whose file claims "proven": with a one-cell proof budget the verdict
    # computed now is SAMPLED, whatever the file says
    forged = _edit(tmp_path, _claims_proven)
    assert main(["verify", str(forged), "--max-cells", "1", "--json"]) == 1
    rep = json.loads(capsys.readouterr().out)
    assert rep["status"] == "sampled" and rep["verified"] is False
    # and a file claiming "failed" is still proven today
    failed = _edit(tmp_path, lambda c: c.__setitem__("verification", {"status": "failed"}), name="f.json")
    assert main(["verify", str(failed), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "proven"


def test_verified_certificate_has_no_public_constructor():
    c = Certificate.read(CERT32)
    with pytest.raises(TypeError):
        VerifiedCertificate(c, "proven", {})
    v = methods.of(c).verify(c)
    assert v.status == "proven" and isinstance(v.verified, VerifiedCertificate)
    with pytest.raises(AttributeError):
        v.verified.status = "proven"
    with pytest.raises(AttributeError):
        c.method = "theorem-3.2"
    with pytest.raises(TypeError):
        Certificate()


def test_controllers_take_only_verified_certificates():
    from lpvcert.runtime import Controller, lqr_terminal, load_verified
    from lpvcert.runtime.controller import ControllerError
    v = load_verified(str(CERT32))
    model = v.model
    for fake in ({"sha256": "x", "method": "corollary-3.1"}, Certificate.read(CERT32), "certified"):
        with pytest.raises(ControllerError):
            Controller(model, 5, certificate=fake)
    ctrl = Controller(model, 5, certificate=v)
    assert ctrl.certified and ctrl.status["certified"]
    longer = ctrl.with_horizon(9, iterations=3)           # what the guarantee allows
    assert longer.certified and longer.N == 9
    foreign = ctrl.with_horizon(5, terminal=lqr_terminal(model, alpha=10))
    assert not foreign.certified and foreign.status["message"].startswith("UNCERTIFIED")
    assert "terminal" in foreign.status["message"]
    heavier = ctrl.with_horizon(5, P=np.eye(2))
    assert not heavier.certified


def test_a_certificate_of_another_model_is_refused():
    from lpvcert.model import load_model
    from lpvcert.runtime import Controller, load_verified
    from lpvcert.runtime.controller import ControllerError
    v = load_verified(str(CERT32))
    other = load_model(ROOT / "examples" / "example_7_4.toml")
    with pytest.raises(ControllerError):
        Controller(other, 5, certificate=v)


def test_certificate_validation_names_the_field(tmp_path):
    for fn, field in [(lambda c: c.__setitem__("settings", []), "settings"),
                      (lambda c: c.__setitem__("verification", "ok"), "verification"),
                      (lambda c: c["settings"].__setitem__("grid", "abc"), "settings.grid"),
                      (lambda c: c["result"].__setitem__("alpha", -1.0), "result.alpha"),
                      (lambda c: c["result"]["Y"]["coefficients"][0][0].__setitem__(0, "nan"), "result.Y")]:
        p = _edit(tmp_path, fn)
        with pytest.raises(CertificateError, match=field.replace(".", r"\.")):
            Certificate.read(p)
