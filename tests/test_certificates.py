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
    assert report["min_margin"] >= 0          # 0 only for exact conditions that hold with equality (A.2: l = m)
    assert all(c.get("ok") is not False for c in report["conditions"].values())


@pytest.mark.parametrize("path", CERTS, ids=[p.stem for p in CERTS])
def test_committed_certificate_is_proven_now(path):
    """Every committed certificate is proven over its whole parameter box by today's verifier
    (the verdict is computed here, not read from the file), and its record says so too."""
    from lpvcert import methods
    verdict = methods.verify_file(path)
    proof = verdict.report.get("proof") or {}
    assert verdict.status == "proven", (verdict.failed, proof.get("failed"), proof.get("open"))
    assert proof.get("open", 0) == 0 and proof.get("worst_bound", 1.0) > 0
    assert json.loads(path.read_text())["verification"]["status"] == "proven"     # regenerated with the proof


def test_runs_refer_to_committed_certificates():
    digests = {C.file_sha256(p) for p in CERTS}
    runs = sorted((ROOT / "runs").glob("*.run.json"))
    assert runs
    for r in runs:
        assert json.loads(r.read_text())["certificate"] in digests, f"{r.name} is stale: bash runs/regenerate.sh"
