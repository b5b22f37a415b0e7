"""python-control interop: frozen models and the terminal controller as control.StateSpace."""
from __future__ import annotations

import numpy as np
import pytest

control = pytest.importorskip("control")

from lpvcert.certificate import Certificate  # noqa: E402

CERT = "certificates/example_3_2.corollary-3.1.json"


def test_frozen_model_is_the_discrete_model():
    c = Certificate.read(CERT)
    m = c.model
    rho = np.array([0.1, -0.05])
    sys = m.frozen(rho)
    A, B = m.AB(rho[None, :])
    assert sys.isdtime() and np.allclose(sys.A, A[0]) and np.allclose(sys.B, B[0])
    # one step of the StateSpace equals one step of the model
    x0, u = np.array([0.03, -0.02]), np.array([0.01])
    resp = control.forced_response(sys, T=[0, 1], U=np.array([[u[0], 0.0]]), X0=x0, return_x=True)
    assert np.allclose(resp.states[:, 1], A[0] @ x0 + B[0] @ u, atol=1e-14)


def test_terminal_loop_is_schur_on_the_box_corners():
    c = Certificate.read(CERT)
    m = c.model
    for rho in ([-0.2, -0.2], [-0.2, 0.2], [0.2, -0.2], [0.2, 0.2], [0.0, 0.0]):
        cl = m.frozen_closed_loop(rho, c.F(rho))
        A, B = m.AB(np.array([rho]))
        assert np.allclose(cl.A, A[0] + B[0] @ c.F(rho))
        assert np.max(np.abs(control.poles(cl))) < 1.0          # implied by the certified decrease
        # the certified decrease P - Phi' P Phi > 0 at this frozen point (Theorem 3.1, condition 3)
        P = c.P(rho)
        assert np.linalg.eigvalsh(P - cl.A.T @ P @ cl.A).min() > 0


def test_terminal_controller_is_a_static_gain():
    c = Certificate.read(CERT)
    K = c.terminal_controller([0.0, 0.0])
    assert K.nstates == 0 and np.allclose(K.D, c.F([0.0, 0.0]))


def test_lpvcert_check(capsys, tmp_path):
    from lpvcert.cli import main
    assert main(["check", "examples/example_3_2.toml", "--json"]) == 0
    import json
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"] and rep["checks"]["embedding"]["max_rel_error"] < 1e-12
    # an unstable, uncontrollable mode: x2+ = 1.2 x2 with no input
    bad = (open("examples/example_3_2.toml").read()
           .replace('B = [["0.1"], ["0"]]', 'B = [["0.1"], ["0"]]').replace('["1", "0"]]', '["0", "1.2"]]'))
    f = tmp_path / "unstab.toml"
    f.write_text(bad)
    rc = main(["check", str(f), "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert rc == 1 and rep["checks"]["stabilizable"]["ok"] is False
    assert rep["checks"]["stabilizable"]["min_margin"] < 1e-8


def test_terminal_set_membership_is_at_the_scheduling_of_x():
    """X(rho) of a parameter-dependent certificate is taken at rho = varrho(x, F x) by default."""
    c = Certificate.read("certificates/adip.corollary-3.1.affine.json")
    m, ts = c.model, c.terminal_set
    x = np.array([0.012, 0.0, -0.05, 0.3])
    rho = m.schedule(x, c.F(np.zeros(m.n_rho)) @ x)
    assert ts.value(x) == pytest.approx(ts.value(x, rho), rel=1e-12)
    assert c.contains(x) == (x @ c.P(rho) @ x <= c.alpha)
