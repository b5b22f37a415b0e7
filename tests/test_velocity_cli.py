"""lpvcert simulate / report on velocity-form runs: --kernel numba|numpy give the same run, the run
file references the certificate (sha256, verdict, path) and `report CERT --run RUN` attaches it."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("numba")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROBOT = os.path.join(ROOT, "examples", "robot_velocity.toml")
CERT = os.path.join(ROOT, "certificates", "robot_velocity.theorem-4.1.json")


def _cli(*args, cwd):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", "lpvcert", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=900, env=env)


def test_model_file_both_kernels_same_run(tmp_path):
    runs = {}
    for kernel in ("numba", "numpy"):
        r = _cli("simulate", ROBOT, "--steps", "25", "--horizon", "12", "--kernel", kernel,
                 "--out", f"{kernel}.json", cwd=tmp_path)
        assert r.returncode == 0, r.stdout + r.stderr
        assert f"({kernel}" in r.stdout and "UNCERTIFIED" in r.stdout
        runs[kernel] = json.loads((tmp_path / f"{kernel}.json").read_text())
    a, b = runs["numba"], runs["numpy"]
    assert a["kernel"] == "numba" and b["kernel"] == "numpy"
    assert a["certificate"] is None and a["certified"] is False and a["velocity"]["certificate"] is None
    assert a["velocity"]["kernel_fallbacks"] == 0
    np.testing.assert_allclose(np.array(a["u"]), np.array(b["u"]), atol=1e-7)
    np.testing.assert_allclose(np.array(a["x"]), np.array(b["x"]), atol=1e-8)


def test_certificate_run_file_attaches_to_its_report(tmp_path):
    r = _cli("simulate", CERT, "--sampled", "--steps", "12", "--horizon", "10", "--kernel", "numba",
             "--out", "run.json", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    run = json.loads((tmp_path / "run.json").read_text())
    import hashlib
    sha = hashlib.sha256(open(CERT, "rb").read()).hexdigest()
    assert run["certificate"] == sha and run["verdict"] == "sampled" and run["certified"] is True
    assert os.path.samefile(run["velocity"]["certificate"], CERT)
    assert run["model"]["name"] == "robot-2dof-velocity" and isinstance(run["status"], str)
    r = _cli("report", CERT, "--sampled", "--quiet", "--run", "run.json", "--out", "r.html", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    html = (tmp_path / "r.html").read_text(encoding="utf-8")
    assert "this certificate" in html and "velocity-path-run.json" in html
