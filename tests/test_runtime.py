"""Unit tests of lpvcert.runtime: prediction, QP, safety, refusal, import cost, CLI."""
from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from lpvcert.model import load_model
from lpvcert.runtime import Controller, StateConstraint, lqr_terminal
from lpvcert.runtime import prediction as pred
from lpvcert.runtime.controller import CertificateRefused, NumpyKernel
from lpvcert.runtime._numba import numba_available

EX32 = "examples/example_3_2.toml"
ADIP = "examples/adip.toml"
BACKENDS = ["numpy"] + (["numba"] if numba_available() else [])


@pytest.fixture(scope="module")
def ex32():
    return load_model(EX32)


@pytest.fixture(scope="module")
def adip():
    return load_model(ADIP)


# ---------------------------------------------------------------- prediction (3.5), (3.7)
@settings(max_examples=25, deadline=None)
@given(N=st.integers(1, 17), n=st.integers(1, 4), m=st.integers(1, 2), seed=st.integers(0, 10_000))
def test_condense_matches_block_by_block(N, n, m, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(N, n, n)) * 0.7
    B = rng.normal(size=(N, n, m))
    Phi, Gam = pred.condense(A, B)
    Phi0, Gam0 = pred.condense_naive(A, B)
    assert np.allclose(Phi, Phi0, atol=1e-12, rtol=1e-10)
    assert np.allclose(Gam, Gam0, atol=1e-12, rtol=1e-10)


def test_qp_objective_is_the_cost(adip):
    rng = np.random.default_rng(3)
    k = NumpyKernel(adip)
    N = 12
    rho = rng.uniform(-0.5, 0.5, (N, 2))
    A, B = k.AB(rho)
    x0, U = rng.normal(size=4), rng.normal(size=(N, 1))
    P = np.diag([5.0, 6, 7, 8])
    xs, us = rng.normal(size=4), rng.normal(size=1)
    for ref in ((None, None), (xs, us)):
        H, g, c, free, Gam = k.build(rho, x0, adip.Q, adip.R, P, *ref)
        X = (free.ravel() + Gam @ U.ravel()).reshape(N, 4)
        J = pred.cost(x0, X, U, adip.Q, adip.R, P, *ref)
        assert np.isclose(0.5 * U.ravel() @ H @ U.ravel() + g @ U.ravel() + c, J, rtol=1e-10)
        assert np.allclose(X, _rollout(A, B, x0, U))


def _rollout(A, B, x, U):
    out = []
    for i in range(len(U)):
        x = A[i] @ x + B[i] @ U[i]
        out.append(x)
    return np.array(out)


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
@pytest.mark.parametrize("path", [EX32, ADIP])
def test_numba_kernel_equals_numpy(path):
    from lpvcert.runtime._numba import NumbaKernel
    m = load_model(path)
    nk, k = NumbaKernel(m), NumpyKernel(m)
    assert nk.exact, getattr(nk, "error", "")
    rng = np.random.default_rng(0)
    box = m.parameter_set
    rho = rng.uniform(box[:, 0], box[:, 1], (25, m.n_rho))
    x0 = rng.normal(size=m.n) * 0.1
    P = np.eye(m.n) * 50
    xs, us = rng.normal(size=m.n) * 0.1, rng.normal(size=m.m) * 0.1
    for ref in ((None, None), (xs, us)):
        for a, b in zip(k.build(rho, x0, m.Q, m.R, P, *ref), nk.build(rho, x0, m.Q, m.R, P, *ref)):
            a, b = np.asarray(a), np.asarray(b)
            assert np.allclose(a, b, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(a).max()))


# ---------------------------------------------------------------- terminal set: exact SOC
@pytest.mark.parametrize("backend", BACKENDS)
def test_terminal_ellipsoid_is_exact(adip, backend):
    """The SOC solve matches a reference conic solve and keeps x_N in the set."""
    cp = pytest.importorskip("cvxpy")
    x0 = np.array([0.25, 0.05, 0.0, 0.0])
    P = lqr_terminal(adip).at(None)["P"]
    free = Controller(adip, 40, terminal=lqr_terminal(adip), iterations=1, terminal_constraint=False,
                      backend=backend).step(x0)
    term = lqr_terminal(adip, alpha=0.25 * free.X[-1] @ P @ free.X[-1])   # active at the box solution
    ctrl = Controller(adip, 40, terminal=term, iterations=1, backend=backend)
    r = ctrl.step(x0)
    assert not r.flag and r.terminal_active
    d = term.at(None)
    assert r.X[-1] @ d["W"] @ r.X[-1] <= 1.0
    # reference: the same QP (fixed scheduling) by cvxpy
    ctrl.reset()
    U0, X0, uN0 = ctrl._candidate(x0, None, None)
    rho, rho_N = ctrl._schedule(x0, X0, U0, uN0)
    H, g, c, free, Gam = ctrl.kernel.build(rho, x0, ctrl.Q, ctrl.R, d["P"], None, None)
    U = cp.Variable(40)
    xN = free[-1] + Gam[-4:] @ U
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(U, cp.psd_wrap(H)) + g @ U),
                      [U <= 0.5, U >= -0.5, cp.sum_squares(d["L"].T @ xN) <= 1])
    prob.solve(solver="CLARABEL")
    from lpvcert.runtime.qp import solve_clarabel
    Ur, status = solve_clarabel(H, g, ctrl.lb, ctrl.ub, soc=(d["L"], free[-1], Gam[-4:]))
    assert status == "optimal"
    f = lambda v: 0.5 * v @ H @ v + g @ v  # noqa: E731
    assert f(Ur) <= prob.value + 1e-6 * abs(prob.value) + 1e-6
    xr = free[-1] + Gam[-4:] @ Ur
    assert xr @ d["W"] @ xr <= 1.0


# ---------------------------------------------------------------- safety
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("certified", [True, False])
def test_failed_qp_applies_candidate(ex32, monkeypatch, certified, backend):
    if certified:                # a real certificate, verified now (a dict is never certified)
        from lpvcert.runtime import load_verified
        v = load_verified("certificates/example_3_2.corollary-3.1.json", prove=False)
        ctrl = Controller(ex32, 8, iterations=2, backend=backend, qp="daqp", certificate=v)
    else:
        ctrl = Controller(ex32, 8, terminal=lqr_terminal(ex32, alpha=0.01), iterations=2, backend=backend, qp="daqp")
    r0 = ctrl.step([-0.05, -0.1])
    assert not r0.flag
    monkeypatch.setattr(ctrl.box, "solve", lambda *a, **k: (None, "infeasible"))
    x1 = ex32.plant_step(np.array([-0.05, -0.1]), r0.u)
    r1 = ctrl.step(x1)
    assert "qp failed" in r1.flag
    assert ("certified feasible candidate" in r1.flag) == certified
    assert np.allclose(r1.u, r0.U[1])                      # the shifted sequence
    assert np.all(np.isfinite(r1.u)) and abs(r1.u[0]) <= 0.1


@pytest.mark.parametrize("backend", BACKENDS)
def test_nan_solution_never_returned(ex32, monkeypatch, backend):
    ctrl = Controller.uncertified(ex32, 6, backend=backend, qp="daqp")
    monkeypatch.setattr(ctrl.box, "solve", lambda *a, **k: (np.full(6, np.nan), "optimal"))
    r = ctrl.step([0.1, 0.1])
    assert np.all(np.isfinite(r.u)) and abs(r.u[0]) <= 0.1 and r.flag
    monkeypatch.setattr(ctrl.box, "solve", lambda *a, **k: (np.full(6, 7.0), "optimal"))
    r = ctrl.step([0.1, 0.1])
    assert abs(r.u[0]) <= 0.1


def test_uncertified_status(ex32):
    ctrl = Controller.uncertified(ex32, 5)
    assert not ctrl.status["certified"] and "uncertified" in ctrl.status["message"]
    ctrl = Controller(ex32, 5, terminal=lqr_terminal(ex32, alpha=1e-3))
    assert not ctrl.status["certified"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_state_constraint_in_qlpv_form(ex32, backend):
    """x1 >= -0.03 on the predictions (3.21); a nonlinear one x1^2 + x2^2 <= 0.2^2 (3.22)."""
    lin = StateConstraint.linear([[-1.0, 0.0]], [0.03])
    circ = StateConstraint(lambda X: (X ** 2).sum(1, keepdims=True), lambda X: 2 * X[:, None, :], [0.04])
    ctrl = Controller.uncertified(ex32, 10, iterations=5, state_constraints=[lin, circ], backend=backend)
    r = ctrl.step([0.05, 0.02])
    assert not r.flag
    assert r.X[:, 0].min() >= -0.03 - 1e-7
    assert r.info["constraint_violation"] <= 1e-6


# ---------------------------------------------------------------- certificates: refusal
@pytest.fixture(scope="module")
def ex32_cert(tmp_path_factory, ex32):
    from lpvcert import certificate as C
    from lpvcert.methods import synthesize
    from lpvcert.methods import grid_report as verify_certificate
    out = synthesize(ex32, "corollary-3.1", grid=5, basis="constant")
    cert = C.build("corollary-3.1", ex32, out.settings, out.result, {"status": "pending"}, out.solver)
    cert["verification"] = verify_certificate(cert, ex32)
    assert cert["verification"]["status"] == "verified"          # the grid checker's own word
    path = tmp_path_factory.mktemp("cert") / "ex32.json"
    C.write(path, cert)
    return path, cert


def test_refuses_tampered_certificates(ex32_cert, tmp_path):
    path, cert = ex32_cert
    ok = Controller.from_certificate(path, horizon=5)
    assert ok.status["certified"]
    bad_hash = copy.deepcopy(cert)
    bad_hash["model"]["spec"]["cost"]["R"] = [[0.01]]
    bad_alpha = copy.deepcopy(cert)
    bad_alpha["result"]["alpha"] = 100 * cert["result"]["alpha"]
    failed = copy.deepcopy(cert)
    failed["verification"]["status"] = "failed"
    from lpvcert.certificate import dumps
    for name, c, why in (("hash", bad_hash, "model.sha256"), ("alpha", bad_alpha, "does not verify")):
        p = tmp_path / f"{name}.json"
        p.write_text(dumps(c))
        with pytest.raises(CertificateRefused, match=why):
            Controller.from_certificate(p, horizon=5)
    # the record in the file is never read: one that says "failed" is verified now, and holds
    p = tmp_path / "failed.json"
    p.write_text(dumps(failed))
    assert Controller.from_certificate(p, horizon=5).certified


# ---------------------------------------------------------------- import cost
def test_import_is_cheap():
    code = ("import sys, lpvcert.runtime as r; from lpvcert.runtime import Controller; "
            "bad = [m for m in ('cvxpy', 'lpvcert.synthesis', 'clarabel', 'daqp', 'numba') if m in sys.modules]; "
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_no_cvxpy_when_running(ex32_cert):
    path, _ = ex32_cert
    code = ("import sys; from lpvcert.runtime import Controller, simulate; "
            f"c = Controller.from_certificate({str(path)!r}, horizon=4); simulate(c, [-0.05, -0.1], 3); "
            "print([m for m in ('cvxpy', 'lpvcert.synthesis') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ---------------------------------------------------------------- CLI
def test_cli_simulate(ex32_cert, tmp_path, capsys):
    from lpvcert.cli import main
    path, _ = ex32_cert
    out = tmp_path / "run.json"
    csvp = tmp_path / "run.csv"
    assert main(["simulate", str(path), "--x0", "-0.05", "-0.1", "--steps", "20", "--horizon", "6",
                 "--out", str(out), "--csv", str(csvp)]) == 0
    run = json.loads(out.read_text())
    assert run["schema"] == "lpvcert.run/1" and run["certificate"] and run["horizon"] == 6
    assert len(run["t"]) == 20 and len(run["x"]) == 21 and len(run["u"]) == 20
    assert len(run["step_time_s"]) == len(run["step_cpu_s"]) == len(run["flags"]) == 20
    assert {"cost", "cost_decrease_ok", "terminal_ok"} <= set(run["monitors"])
    assert len(csvp.read_text().splitlines()) == 21
    capsys.readouterr()
    assert main(["simulate", str(path), "--x0", "-0.05", "-0.1", "--horizon-scan", "15", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["horizon_scan"]["horizon"] is not None


def test_cli_bad_input(ex32_cert, tmp_path, capsys):
    from lpvcert.cli import main
    path, _ = ex32_cert
    assert main(["simulate", str(path), "--x0", "1", "--steps", "3"]) == 2
    assert main(["simulate", EX32, "--x0", "0.1", "0.1", "--steps", "3"]) == 2      # model needs the flag
    assert main(["simulate", str(tmp_path / "nope.json"), "--x0", "0", "0"]) == 2
    bad = tmp_path / "bad.json"
    c = json.loads(path.read_text())
    c["result"]["alpha"] *= 100
    bad.write_text(json.dumps(c))
    assert main(["simulate", str(bad), "--x0", "0", "0", "--steps", "2"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and "refused" in err


def test_cli_model_uncertified(tmp_path):
    from lpvcert.cli import main
    out = tmp_path / "run.json"
    assert main(["simulate", EX32, "--no-terminal-constraint", "--x0", "-0.05", "-0.1", "--steps", "10",
                 "--horizon", "8", "--out", str(out)]) == 0
    run = json.loads(out.read_text())
    assert run["certificate"] is None and run["certified"] is False


# ---------------------------------------------------------------- compiled engine: its own box QP
@pytest.mark.skipif(not numba_available(), reason="numba not installed")
@settings(max_examples=60, deadline=None)
@given(nv=st.integers(1, 30), seed=st.integers(0, 10_000), cond=st.sampled_from([1e1, 1e4, 1e8]),
       warm=st.sampled_from(["cold", "random", "optimal"]))
def test_compiled_box_qp_matches_daqp(nv, seed, cond, warm):
    """The compiled active-set solver gives DAQP's optimum (objective and KKT) from any start."""
    import daqp
    from lpvcert.runtime._numba import _box_qp
    rng = np.random.default_rng(seed)
    Qm, _ = np.linalg.qr(rng.normal(size=(nv, nv)))
    H = (Qm * np.logspace(0, np.log10(cond), nv)) @ Qm.T
    H = 0.5 * (H + H.T)
    g = rng.normal(size=nv) * np.sqrt(cond)
    lb, ub = -rng.uniform(0.1, 1.0, nv), rng.uniform(0.1, 1.0, nv)
    ub[rng.random(nv) < 0.1] = np.inf
    x_ref, _, flag, _ = daqp.solve(H.copy(), g.copy(), np.zeros((0, nv)), ub.copy(), lb.copy(), np.zeros(nv, np.int32))
    assert flag == 1
    u = np.clip(rng.normal(size=nv), lb, ub)
    act = np.zeros(nv, np.int64)
    if warm == "random":
        act = rng.integers(-1, 2, nv).astype(np.int64)
        act[(act > 0) & ~np.isfinite(ub)] = 0
    elif warm == "optimal":
        act = np.where(x_ref >= ub - 1e-9, 1, np.where(x_ref <= lb + 1e-9, -1, 0)).astype(np.int64)
    status, its = _box_qp(H, g, lb, ub, u, act, 10 * nv + 50, np.zeros((nv, nv)), np.zeros(nv),
                          np.zeros(nv, np.int64), np.zeros(nv, np.int64))
    assert status == 0 and its >= 1
    assert np.all(u >= lb) and np.all(u <= ub)
    if cond <= 10:
        assert np.allclose(u, x_ref, atol=1e-7)
    f = lambda v: 0.5 * v @ H @ v + g @ v  # noqa: E731
    assert f(u) <= f(x_ref) + 1e-9 * max(1.0, abs(f(x_ref)))
    grad = H @ u + g                       # KKT: the gradient points out of the box at active bounds
    scale = 1e-6 * (1 + np.abs(g).max())
    free = (u > lb + 1e-9) & (u < ub - 1e-9)
    assert np.all(np.abs(grad[free]) <= scale * cond ** 0.5)
    assert np.all(grad[u <= lb + 1e-9] >= -scale) and np.all(grad[u >= ub - 1e-9] <= scale)
    if warm == "optimal":
        assert its == 1                    # the right working set: one solve


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_compiled_box_qp_refuses_indefinite():
    from lpvcert.runtime._numba import _box_qp
    H = np.diag([1.0, -1.0])
    status, _ = _box_qp(H, np.ones(2), -np.ones(2), np.ones(2), np.zeros(2), np.zeros(2, np.int64), 50,
                        np.zeros((2, 2)), np.zeros(2), np.zeros(2, np.int64), np.zeros(2, np.int64))
    assert status == 1                     # not positive definite: the controller falls back to DAQP


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_compiled_qp_failure_falls_back_to_daqp(ex32, monkeypatch):
    """When the compiled solver gives up (here: no iterations allowed) the step uses DAQP;
    when DAQP fails as well the certified candidate is applied."""
    from lpvcert.runtime import engine as E
    x0 = [-0.05, -0.1]
    ref = Controller(ex32, 8, terminal=lqr_terminal(ex32, alpha=0.01), backend="numba")
    ctrl = Controller(ex32, 8, terminal=lqr_terminal(ex32, alpha=0.01), backend="numba")
    ctrl.ws.iv[E.IV_QP_MAXIT] = 0
    calls = []
    solve = ctrl.box.solve
    monkeypatch.setattr(ctrl.box, "solve", lambda *a, **k: calls.append(1) or solve(*a, **k))
    r0, q0 = ctrl.step(x0), ref.step(x0)
    assert calls and not r0.flag
    assert np.allclose(r0.U, q0.U, atol=1e-7) and np.isclose(r0.cost, q0.cost, rtol=1e-9)
    monkeypatch.setattr(ctrl.box, "solve", lambda *a, **k: (None, "infeasible"))
    r1 = ctrl.step(ex32.plant_step(np.array(x0), r0.u))
    assert "qp failed (infeasible)" in r1.flag and np.allclose(r1.u, r0.U[1])


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
@pytest.mark.parametrize("terminal_constraint", [True, False])
def test_compiled_and_numpy_engines_agree(adip, terminal_constraint):
    """Closed loop from a state where the terminal set is active at first: the same inputs,
    predictions and monitors on both engines."""
    x0 = np.array([0.25, 0.05, 0.0, 0.0])
    P = lqr_terminal(adip).at(None)["P"]
    free = Controller(adip, 30, terminal=lqr_terminal(adip), iterations=1, terminal_constraint=False).step(x0)
    term = lqr_terminal(adip, alpha=0.3 * free.X[-1] @ P @ free.X[-1])
    a, b = (Controller(adip, 30, terminal=term, iterations=2, terminal_constraint=terminal_constraint,
                       backend=be) for be in ("numpy", "numba"))
    assert a.kernel.name == "numpy" and b.kernel.name == "numba"
    x, active = x0, 0
    for k in range(25):
        ra, rb = a.step(x), b.step(x)
        assert not ra.flag and not rb.flag
        assert np.allclose(ra.U, rb.U, atol=1e-6), k
        assert np.allclose(ra.X, rb.X, atol=1e-6)
        assert np.allclose(ra.rho, rb.rho, atol=1e-6) and np.allclose(ra.rho_N, rb.rho_N, atol=1e-6)
        assert np.isclose(ra.cost, rb.cost, rtol=1e-6) and np.isclose(ra.stage_cost, rb.stage_cost, rtol=1e-9)
        for key in ("iterations", "terminal_ok", "rho_in_P", "rho_outside_count", "rho_first_outside",
                    "terminal_active", "cost_decrease_ok", "candidate_ok"):
            assert getattr(ra, key) == getattr(rb, key), (k, key)
        for key in ("terminal_value", "mismatch", "cost_decrease_margin", "delta"):
            va, vb = getattr(ra, key), getattr(rb, key)
            assert (va is None) == (vb is None)
            if va is not None:
                assert np.isclose(va, vb, rtol=1e-4, atol=1e-6), (k, key, va, vb)
        assert rb.build_s > 0 and rb.solve_s > 0 and rb.info["elapsed_s"] > 0
        active += ra.terminal_active
        x = adip.plant_step(x, ra.u)
    assert active >= (1 if terminal_constraint else 0)


def _mid_horizon_controller(ex32, backend):
    """Example 3.2 (rho = x, P = [-0.2, 0.2]^2) from x0 = (0.19, -0.19): x0 and the end of the
    prediction lie in P, x_1..x_4 (0.38 and more) do not."""
    c = Controller.uncertified(ex32, 15, terminal=lqr_terminal(ex32, alpha=0.01), terminal_constraint=False,
                               iterations=2, backend=backend)
    assert c.kernel.name == backend
    return c


@pytest.mark.parametrize("backend", BACKENDS)
def test_rho_in_P_checks_the_whole_predicted_scheduling(ex32, backend):
    from lpvcert.runtime.engine import in_box
    c = _mid_horizon_controller(ex32, backend)
    box = np.asarray(ex32.parameter_set, float).reshape(-1, 2)
    r = c.step(np.array([0.19, -0.19]))
    assert not r.flag
    assert in_box(r.rho[0], box) and in_box(r.rho_N, box)       # rho_0, rho_N in P: the old check passed
    assert not in_box(r.rho[1], box) and np.abs(r.X[0]).max() > 0.3
    assert r.rho_in_P is False and r.rho_first_outside == 1
    out = sum(not in_box(v, box) for v in r.rho) + (not in_box(r.rho_N, box))
    assert r.rho_outside_count >= out >= 3 and r.rho_outside_count <= c.N + 2
    inside = c.step(np.array([0.02, 0.01]))                        # a small state: all of it in P
    assert inside.rho_in_P is True and inside.rho_outside_count == 0 and inside.rho_first_outside is None


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_engines_agree_on_the_predicted_scheduling_monitor(ex32):
    a, b = (_mid_horizon_controller(ex32, be) for be in ("numpy", "numba"))
    x = np.array([0.19, -0.19])
    seen = set()
    for k in range(8):
        ra, rb = a.step(x), b.step(x)
        assert (ra.rho_in_P, ra.rho_outside_count, ra.rho_first_outside) == \
            (rb.rho_in_P, rb.rho_outside_count, rb.rho_first_outside), k
        assert np.allclose(ra.U, rb.U, atol=1e-6)
        seen.add(ra.rho_in_P)
        x = ex32.plant_step(x, ra.u)
    assert seen == {True, False}                                   # it leaves P, then returns


@pytest.mark.parametrize("backend", BACKENDS)
def test_step_accepts_any_state_array(ex32, backend):
    """Lists, integers, views: the same step (the compiled engine never recompiles online)."""
    c1, c2, c3 = (Controller.uncertified(ex32, 6, backend=backend) for _ in range(3))
    big = np.array([[0.05, 9.0], [0.0, 9.0]])
    r1, r2, r3 = c1.step([0.05, 0.0]), c2.step(big[:, 0]), c3.step(np.array([0.05, 0.0], np.float32))
    assert np.allclose(r1.U, r2.U) and np.allclose(r1.U, r3.U, atol=1e-7)
    with pytest.raises(ValueError):
        c1.step([0.1, 0.2, 0.3])


def test_step_result_fields(ex32):
    ctrl = Controller.uncertified(ex32, 6, terminal=lqr_terminal(ex32, alpha=0.01))
    r0 = ctrl.step([0.05, 0.02])
    r1 = ctrl.step(ex32.plant_step(np.array([0.05, 0.02]), r0.u))
    assert r0.cost_decrease_ok is None and r0.mismatch is None and r0.candidate_ok is None
    assert isinstance(r1.cost_decrease_ok, bool) and isinstance(r1.mismatch, float)
    assert isinstance(r1.candidate_ok, bool) and isinstance(r1.terminal_ok, bool)
    assert r1.U.shape == (6, 1) and r1.X.shape == (6, 2) and r1.rho.shape == (6, ex32.n_rho)
    assert r0.U is not r1.U and not np.shares_memory(r0.U, r1.U)       # results are snapshots
    assert "cost=" in repr(r1)


# ---------------------------------------------------------------- the lean numpy engine
@settings(max_examples=30, deadline=None)
@given(N=st.integers(1, 17), n=st.integers(1, 4), m=st.integers(1, 2), seed=st.integers(0, 10_000),
       track=st.booleans())
def test_condenser_equals_condense_and_qp_matrices(N, n, m, seed, track):
    """The lean build (lag doubling with the free response as an extra column, one gather,
    K = S'S with square roots of a semidefinite Q) gives the reference H, g, c, Phi x0, Gamma
    and predictions to rounding."""
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.3 * rng.normal(size=(N, n, n))
    B = rng.normal(size=(N, n, m))
    x0 = rng.normal(size=n)
    Q = np.diag(rng.uniform(0.0, 3.0, n))
    Q[0, 0] = 0.0                                            # semidefinite
    R = np.eye(m) * rng.uniform(0.5, 2.0)
    Pm = rng.normal(size=(n, n))
    P = Pm @ Pm.T + np.eye(n)
    xs, us = (rng.normal(size=n), rng.normal(size=m)) if track else (np.zeros(n), np.zeros(m))
    Phi, Gam = pred.condense(A, B)
    H, g, c, free = pred.qp_matrices(Phi, Gam, x0, Q, R, P, xs, us)
    cd = pred.Condenser(N, n, m)
    cd.weights(Q, P, R)
    cd.target(xs, us)
    K = cd.build(A, B, x0)                                   # S'S: H, g and c at once
    fr, H2, g2 = cd.free, cd.H, cd.g
    x0d = x0 - xs
    c2 = x0d @ Q @ x0d + 0.5 * K[0, 0]
    scale = max(1.0, float(np.abs(H).max()))
    assert np.abs(H2 - H).max() <= 1e-12 * scale and np.array_equal(H2, H2.T)
    assert np.abs(g2 - g).max() <= 1e-12 * scale
    assert abs(c2 - c) <= 1e-12 * max(1.0, abs(c), scale)
    assert np.abs(fr - free).max() <= 1e-12 * max(1.0, float(np.abs(free).max()))
    assert np.abs(cd.gamma(np.empty_like(Gam)) - Gam).max() <= 1e-12 * max(1.0, float(np.abs(Gam).max()))
    U = rng.normal(size=N * m)
    J = x0d @ Q @ x0d + cd.predict(U)                        # the cost from the weighted residual
    X = cd.X
    assert np.allclose(X, _rollout(A, B, x0, U.reshape(N, m)), rtol=1e-11, atol=1e-11)
    assert abs(J - pred.cost(x0, X, U.reshape(N, m), Q, R, P, xs, us)) <= 1e-11 * max(1.0, abs(J))


@pytest.mark.parametrize("path", [ADIP, EX32, "examples/example_7_4.toml"])
def test_lean_kernel_evaluations_equal_the_model_layer(path):
    model = load_model(path)
    k = NumpyKernel(model)
    assert k.exact and k.lean_ok
    rng = np.random.default_rng(7)
    box = np.asarray(model.parameter_set, float).reshape(-1, 2)
    rho = rng.uniform(box[:, 0], box[:, 1], size=(41, model.n_rho))
    A0, B0 = model.AB(rho)
    A, B = np.empty_like(A0), np.empty_like(B0)
    k.AB_into(rho, A, B)
    assert np.abs(A - A0).max() <= 1e-12 * max(1.0, float(np.abs(A0).max()))
    assert np.abs(B - B0).max() <= 1e-12 * max(1.0, float(np.abs(B0).max()))
    A1, B1 = k.AB1(rho[3])
    assert np.allclose(A1, A0[3], rtol=1e-12, atol=1e-14) and np.allclose(B1, B0[3], rtol=1e-12, atol=1e-14)
    x, u = rng.normal(size=(5, model.n)), rng.normal(size=(5, model.m))
    r0 = model.schedule(x, u)
    assert np.allclose(k.schedule_into(x, u, np.empty((5, model.n_rho))), r0, rtol=1e-13, atol=1e-15)
    assert np.allclose(k.schedule1(x[2], u[2], np.empty(model.n_rho)), r0[2], rtol=1e-13, atol=1e-15)


def test_daqp_model_path_equals_daqp_solve():
    """The persistent daqp.Model (box-only QPs) returns what a fresh daqp.solve returns, over a
    sequence of changing QPs with warm starts."""
    daqp = pytest.importorskip("daqp")
    from lpvcert.runtime.qp import BoxQP
    rng = np.random.default_rng(11)
    nv = 20
    lb, ub = -np.full(nv, 0.3), np.full(nv, 0.3)
    box = BoxQP(nv, lb, ub)
    act = np.zeros(nv, np.int64)
    for _ in range(30):
        M = rng.normal(size=(nv, nv))
        H = M @ M.T + 0.5 * np.eye(nv)
        g = 3.0 * rng.normal(size=nv)
        U, status = box.solve(H, g, warm=act)
        assert status == "optimal"
        U0, _, flag, _ = daqp.solve(H.copy(), g.copy(), np.zeros((0, nv)), ub.copy(), lb.copy(), np.zeros(nv, np.int32))
        assert flag == 1 and np.allclose(U, U0, atol=1e-9)
        act = np.where(U >= ub - 1e-9, 1, np.where(U <= lb + 1e-9, -1, 0))


@pytest.mark.parametrize("iterations,terminal_constraint", [(1, False), (2, True)])
def test_lean_numpy_engine_reproduces_the_reference_path(iterations, terminal_constraint):
    """The lean numpy engine against the reference path (condense + qp_matrices, vectorized
    one-point evaluations) on the ADIP closed loop with the certified ellipsoid, active at
    first.  The QP data of the first step (one iteration: the same scheduling) agree to 1e-12
    (relative); the ADIP's H has
    cond ~ 1.6e8 (R = 2000 against Q(2,2) = 1000 over 40 steps), so a rounding-level change
    of H moves the QP solution by ~1e-8: inputs agree to 1e-7, predictions (40 steps of an
    unstable plant) to 1e-6.  The lean
    engine's cost is summed along the prediction and equals pred.cost to 1e-9 (relative); the
    reference's 1/2 U'HU + g'U + c cancels (c ~ 1e6 here): it agrees to 1e-7, as do the stage
    costs (R u^2 with u to 1e-9); the compiled engine agrees with both."""
    from lpvcert.runtime import load_verified
    v = load_verified("certificates/adip.corollary-3.1.constant.json", prove=False)
    opts = dict(iterations=iterations, terminal_constraint=terminal_constraint)
    lean = Controller.from_certificate(v, horizon=40, backend="numpy", **opts)
    ref = Controller.from_certificate(v, horizon=40, backend="numpy", **opts)
    ref.engine.lean = False
    ctrls = [lean, ref] + ([Controller.from_certificate(v, horizon=40, backend="numba", **opts)]
                           if numba_available() else [])
    model = lean.model
    x = np.array([0.7, 0.0, 0.0, 0.0])                      # the ellipsoid active for the first steps
    active = 0
    for k in range(40):
        rs = [c.step(x) for c in ctrls]
        a, b = rs[0], rs[1]
        if k == 0 and iterations == 1:          # the same scheduling: the same QP data
            scale = float(np.abs(ref.ws.H).max())
            assert np.abs(lean.ws.H - ref.ws.H).max() <= 1e-12 * scale
            assert np.abs(lean.ws.g - ref.ws.g).max() <= 1e-12 * scale
            assert np.abs(lean.ws.GN - ref.ws.GN).max() <= 1e-12 * float(np.abs(ref.ws.GN).max())
        assert not a.flag and not b.flag
        assert np.abs(a.u - b.u).max() <= 1e-7 and np.abs(a.U - b.U).max() <= 1e-7, k
        assert np.abs(a.X - b.X).max() <= 1e-6 and np.abs(a.rho_N - b.rho_N).max() <= 1e-6   # 40 unstable steps
        P = lean.ws.P
        Jr = pred.cost(x, a.X, a.U, model.Q, model.R, P)
        assert abs(a.cost - Jr) <= 1e-9 * max(1.0, Jr)
        assert abs(a.cost - b.cost) <= 1e-7 * max(1.0, abs(b.cost))
        assert abs(a.stage_cost - b.stage_cost) <= 1e-7 * max(1.0, b.stage_cost)      # R u^2, u to 1e-9
        for key in ("iterations", "terminal_ok", "rho_in_P", "terminal_active", "cost_decrease_ok", "candidate_ok"):
            assert getattr(a, key) == getattr(b, key), (k, key)
        if len(rs) > 2:
            assert np.abs(rs[2].u - a.u).max() <= 1e-6 and abs(rs[2].cost - a.cost) <= 1e-6 * max(1.0, a.cost)
        assert a.time_build_s > 0 and a.time_qp_s > 0
        active += a.terminal_active
        x = model.plant_step(x, a.u)
    assert active >= (1 if terminal_constraint else 0)
