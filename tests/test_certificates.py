"""The committed example certificates still hold for the committed models, and their runs and
reports refer to them (a model or code change that breaks them must regenerate them:
certificates/regenerate.sh, runs/regenerate.sh, reports/make_reports.sh)."""
import json
import pathlib

import pytest

from lpvcert import certificate as C
from lpvcert.model import load_model
from lpvcert.methods import grid_report as verify_certificate

ROOT = pathlib.Path(__file__).resolve().parents[1]
CERTS = sorted((ROOT / "certificates").glob("*.json"))


@pytest.mark.parametrize("path", CERTS, ids=[p.stem for p in CERTS])
def test_committed_certificate_verifies_against_its_example(path):
    cert, model = C.read_dict(path)
    # the embedded model is the example file as committed (same canonical hash)
    example = {m.sha256: m for m in (load_model(f) for f in (ROOT / "examples").glob("*.toml"))}
    assert cert["model"]["sha256"] in example, f"{path.name}: no example model with this hash"
    report = verify_certificate(cert, model)
    assert report["status"] in ("verified", "proven"), report.get("failed")
    assert report["min_margin"] > 0


def test_adip_certificates_are_proven_over_the_box():
    for name in ("adip.corollary-3.1.constant.json", "adip.corollary-3.1.affine.json"):
        cert = json.loads((ROOT / "certificates" / name).read_text())
        proof = cert["verification"]["proof"]
        assert cert["verification"]["status"] == "proven" and proof["open"] == 0


def test_runs_refer_to_committed_certificates():
    digests = {C.file_sha256(p) for p in CERTS}
    runs = sorted((ROOT / "runs").glob("*.run.json"))
    assert runs
    for r in runs:
        assert json.loads(r.read_text())["certificate"] in digests, f"{r.name} is stale: bash runs/regenerate.sh"
