"""The report of a velocity-form certificate (report_kind "velocity"): the section on what
Theorem 4.1's assumptions certify, and with a run of simulate_velocity the robot's figures
(the Cartesian path with the obstacle, the constraint evaluation on the plant's sub-steps)."""
import numpy as np
import pytest

from lpvcert import report
from lpvcert.model import load_model
from lpvcert.report import velocity as VL
from lpvcert.runtime.velocity import VelocityController, simulate_velocity

CERT = "certificates/robot_velocity.theorem-4.1.json"
ROBOT = "examples/robot_velocity.toml"


def _build(tmp_path, monkeypatch, runs=()):
    """report.make (prove=False), keeping the doc it writes."""
    seen = {}
    real = report.write

    def keep(doc, path, fmt=None, inputs=()):
        seen["doc"] = doc
        return real(doc, path, fmt, inputs)

    monkeypatch.setattr(report, "write", keep)
    out = report.make(CERT, runs=runs, out=str(tmp_path / "r.html"), prove=False)
    return seen["doc"], open(out, encoding="utf-8").read()


def _section(doc, sid):
    return next((s for s in doc["sections"] if s["id"] == sid), None)


def _text(sec):
    out = []
    for b in sec["blocks"]:
        out += [b.get("text") or ""] + list(b.get("items") or []) + [b.get("caption") or ""]
    return " ".join(out)


def test_section_says_what_theorem_4_1_certifies(tmp_path, monkeypatch):
    doc, html = _build(tmp_path, monkeypatch)
    sec = _section(doc, "velocity")
    assert sec is not None and 'id="velocity"' in html
    txt = _text(sec)
    assert "A.1" in txt and "A.2" in txt and "γ = 0.985" in txt and "1.508" in txt   # gamma_max, decay rate
    assert "l = 2 ≤ m = 2" in txt and "A.3" in txt
    cells = next(b for b in sec["blocks"] if b.get("kind") == "table")
    assert len(cells["rows"]) == 1                                               # the certificate's one cell
    assert not [b for b in sec["blocks"] if b.get("kind") == "figure"]           # no run, no figure
    report.close(doc)


@pytest.fixture(scope="module")
def robot_run():
    m = load_model(ROBOT)
    ctrl = VelocityController(m, horizon=15, iterations=3, tol=1e-5)             # the ceiling is active
    return simulate_velocity(ctrl, np.asarray(m.simulation["x0"], float), 30)


def test_run_gets_the_path_figure_with_the_obstacle(tmp_path, monkeypatch, robot_run):
    doc, html = _build(tmp_path, monkeypatch, runs=[robot_run])
    figs = {b["name"]: b["figure"] for b in _section(doc, "velocity")["blocks"] if b.get("kind") == "figure"}
    assert set(figs) == {"velocity-path-run-1", "velocity-constraints-run-1"}
    # the outputs against the set point and the inputs: once, in the closed-loop section
    names = [b["name"] for sec in doc["sections"] for b in sec["blocks"] if b and b.get("kind") == "figure"]
    assert len(names) == len(set(names))
    loop = {b["name"]: b["figure"] for b in _section(doc, "closed-loop")["blocks"] if b.get("kind") == "figure"}
    assert {"outputs-reference", "closed-loop-inputs"} <= set(loop)
    ref = loop["outputs-reference"].lpvcert["runs"][0]
    np.testing.assert_allclose(ref["r"], np.tile([0.0, np.pi / 2], (30, 1)), atol=1e-12)
    np.testing.assert_allclose(ref["y"], robot_run["x"][:, :2], atol=1e-12)
    geo = figs["velocity-path-run-1"].lpvcert
    assert geo["coordinates"] == ("px", "pz") and geo["substeps"]
    ceiling = next(o for o in geo["obstacles"] if o["name"] == "ceiling")
    assert ceiling["active"] and ceiling["drawn"] and ceiling["upper"] == 0.545
    # the path is the end effector over the plant's sub-steps: p_z = l1 cos(t1) + l2 cos(t1 + t2)
    X = robot_run["x_sub"].reshape(-1, 4)
    pz = 0.3048 * np.cos(X[:, 0]) + 0.4064 * np.cos(X[:, 0] + X[:, 1])
    np.testing.assert_allclose(geo["path"][:, 1], pz, atol=1e-12)
    con = {c["name"]: c for c in figs["velocity-constraints-run-1"].lpvcert["constraints"]}
    assert con["ceiling"]["max"] == pytest.approx(pz.max(), abs=1e-12)
    assert "velocity-path-run-1" in html
    report.close(doc)


def test_no_cartesian_definitions_no_path_figure(robot_run):
    m = load_model(ROBOT)
    m.spec = {k: v for k, v in m.spec.items() if k != "definitions"}
    assert VL.cartesian(m) is None
    names = [b["name"] for b in VL.run_figures(robot_run, m, "r")]
    assert names == ["velocity-constraints-r"]


def test_run_file_of_the_certificate_attaches(tmp_path, monkeypatch):
    """A run file of the certified controller references the certificate like the other run
    files (sha256, verdict, path) and `report CERT --run RUN.json` attaches it as this
    certificate's run."""
    import json

    from lpvcert.runtime import load_verified, write_run
    from lpvcert.runtime.velocity import run_file
    v = load_verified(CERT, prove=False)
    ctrl = VelocityController.from_certificate(v, horizon=10, iterations=2)
    m = ctrl.model
    rf = run_file(simulate_velocity(ctrl, np.asarray(m.simulation["x0"], float), 5), ctrl)
    path = tmp_path / "v.run.json"
    write_run(str(path), rf)
    data = json.loads(path.read_text())
    assert data["certificate"] == v.sha256 and data["verdict"] == v.status and data["certified"] is True
    assert data["velocity"]["certificate"] == v.certificate.path and data["model"]["sha256"] == m.sha256
    assert len(data["x_sub"]) == 5 and len(data["reference"]["r"]) == 5
    doc, _ = _build(tmp_path, monkeypatch, runs=[str(path)])
    rows = dict(next(b for b in _section(doc, "closed-loop")["blocks"] if b.get("cls") == "kv")["rows"])
    assert rows["certificate"] == "this certificate" and rows["model"] == "the certified model"
    report.close(doc)
