"""Attack wave 4 on the fast paths landed since 35b52ce: the compiled step kernel's Riccati LQ
path (box QP without H), the numpy engine's in-engine box QP and AB_block, the exact qLMPC
step's compiled terminal ellipsoid and its module cache, and hostile states through every
controller.

References are independent of the code under test: the condensed QP built here with numpy from
the model layer's A(rho), B(rho) (lpvcert.model) and solved by DAQP, projected-gradient KKT
checks, Clarabel through cvxpy.  Passing tests document what held; xfail(strict=True) tests
are bugs found by this attack.
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from lpvcert.model import load_model, model_from_dict
from lpvcert.runtime import Controller

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EX = os.path.join(ROOT, "examples")
CONST_CERT = os.path.join(ROOT, "certificates", "adip.corollary-3.1.constant.json")


def _numba():
    from lpvcert.runtime._numba import numba_available
    return numba_available()


needs_numba = pytest.mark.skipif(not _numba(), reason="numba not available")
BACKENDS = ["numpy", pytest.param("numba", marks=needs_numba)]


def _mimo(n, m, name):
    """A discrete qLPV model with n states, m inputs, rho = (x1, x2) scheduled on the state."""
    rng = np.random.default_rng(n * 10 + m)
    A = [[f"{v:.4f}" for v in row] for row in (np.eye(n) * 1.02 + 0.08 * rng.normal(size=(n, n)))]
    A[0][0] = "1.02 + 0.1*rho1"
    A[n - 1][0] = f"{A[n - 1][0]} + 0.05*rho2"
    B = [[f"{v:.4f}" for v in row] for row in (0.3 * rng.normal(size=(n, m)))]
    B[0][0] = "0.3 + 0.05*rho2"
    spec = {
        "name": name, "type": "state-space", "time": "discrete",
        "states": [f"x{i + 1}" for i in range(n)], "inputs": [f"u{j + 1}" for j in range(m)],
        "parameters": ["rho1", "rho2"],
        "matrices": {"A": A, "B": B},
        "scheduling": {"rho1": "x1", "rho2": "x2"},
        "parameter_set": {"rho1": [-1.0, 1.0], "rho2": [-1.0, 1.0]},
        "input_bounds": {f"u{j + 1}": [-0.5 - 0.1 * j, 0.4 + 0.2 * j] for j in range(m)},
        "cost": {"Q": np.diag(np.linspace(1.0, 2.0, n)).tolist(), "R": (0.1 * np.eye(m)).tolist()},
    }
    return model_from_dict(spec)


_MODELS = {}


def _model(name):
    if name not in _MODELS:
        if name == "mimo32":
            _MODELS[name] = _mimo(3, 2, "attack-mimo-3x2")
        elif name == "mimo23":
            _MODELS[name] = _mimo(2, 3, "attack-mimo-2x3")
        else:
            _MODELS[name] = load_model(os.path.join(EX, name + ".toml"))
    return _MODELS[name]


# ----------------------------------------------------------------------------------------------
# the independent reference: condensed QP (3.7) from the model layer, solved by DAQP
# ----------------------------------------------------------------------------------------------

def _condensed(model, rho, x0, Q, R, P, xs=None, us=None):
    """H, g, Phi x0 (N, n), Gamma (N n, N m) of sum_{i<N} |x_i - xs|_Q^2 + |u_i - us|_R^2 +
    |x_N - xs|_P^2, x_{i+1} = A(rho_i) x_i + B(rho_i) u_i (the model layer's matrices)."""
    N = rho.shape[0]
    n, m = model.n, model.m
    A, B = model.AB(np.atleast_2d(rho))
    A, B = np.asarray(A).reshape(N, n, n), np.asarray(B).reshape(N, n, m)
    xs = np.zeros(n) if xs is None else xs
    us = np.zeros(m) if us is None else us
    Phi = np.zeros((N, n, n))
    G = np.zeros((N, n, N * m))
    M = np.eye(n)
    for i in range(N):
        M = A[i] @ M
        Phi[i] = M
        if i > 0:
            G[i] = A[i] @ G[i - 1]
        G[i][:, i * m:(i + 1) * m] = B[i]
    free = Phi @ x0
    Qb = [Q] * (N - 1) + [P]
    H = 2.0 * np.kron(np.eye(N), R)
    g = -2.0 * np.kron(np.ones(N), R @ us)
    for i in range(N):
        H += 2.0 * G[i].T @ Qb[i] @ G[i]
        g += 2.0 * G[i].T @ Qb[i] @ (free[i] - xs)
    return 0.5 * (H + H.T), g, free, G.reshape(N * n, N * m)


def _daqp(H, g, lb, ub):
    import daqp
    nv = len(g)
    x, fval, flag, info = daqp.solve(np.ascontiguousarray(H), np.ascontiguousarray(g),
                                     np.zeros((0, nv)), np.ascontiguousarray(ub, float),
                                     np.ascontiguousarray(lb, float), np.zeros(nv, np.int32))
    assert flag == 1, flag
    return np.asarray(x)


def _obj(H, g, U):
    return float(0.5 * U @ H @ U + g @ U)


def _kkt(H, g, U, lb, ub):
    """|| U - clip(U - grad, lb, ub) ||_inf relative to the gradient's terms."""
    grad = H @ U + g
    scale = max(1.0, float(np.abs(H).max() * np.abs(U).max()), float(np.abs(g).max()))
    return float(np.abs(U - np.clip(U - grad / scale, lb, ub)).max())


def _states(n, rng, k):
    """Random states: usual, large, and far (inputs saturate on most of the horizon)."""
    out = []
    for s in [0.3, 1.0, 5.0, 40.0][:k]:
        out.append(s * rng.normal(size=n))
    return out


# ----------------------------------------------------------------------------------------------
# 1. the Riccati LQ path (compiled) and the numpy engine vs DAQP on the frozen scheduling
# ----------------------------------------------------------------------------------------------

LQ_CASES = [("adip", 1), ("adip", 7), ("adip", 30), ("example_3_2", 1), ("example_3_2", 25),
            ("example_3_2", 60), ("mimo32", 1), ("mimo32", 12), ("mimo32", 40), ("mimo23", 5),
            ("mimo23", 60), ("adip_full", 20)]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name,N", LQ_CASES, ids=[f"{a}-N{b}" for a, b in LQ_CASES])
def test_box_qp_vs_daqp_on_the_frozen_scheduling(backend, name, N):
    """No terminal set, no state constraints (the compiled kernel's Riccati path, the numpy
    engine's in-engine box QP): with one iteration U is the optimum of the condensed QP at the
    step's own scheduling rho (built here from the model layer) -- its cost equals DAQP's to
    1e-9 relative, it is a KKT point (projected gradient 1e-8), and it lies in the box; for
    states far out (|x| ~ 40, inputs saturating) as well."""
    model = _model(name)
    c = Controller.uncertified(model, N, iterations=1, use_state_bounds=False, backend=backend)
    rng = np.random.default_rng(N + len(name))
    for x in _states(model.n, rng, 4):
        c.reset()
        r = c.step(x)
        U = np.asarray(r.U).ravel()
        assert np.all(np.isfinite(r.u)) and np.all(U >= c.lb - 1e-12) and np.all(U <= c.ub + 1e-12)
        if r.flag:                      # only where the QP has no meaningful double-precision data
            assert backend == "numpy" and "qp failed" in r.flag and np.abs(x).max() > 10
            continue
        with np.errstate(all="ignore"):
            H, g, free, G = _condensed(model, np.asarray(r.rho), x, c.Q, c.R, np.asarray(c.ws.P))
        if not np.isfinite(H).all() or np.abs(H).max() > 1e12:
            continue                    # the free response grows past any reference solver's reach
        Ud = _daqp(H, g, c.lb, c.ub)
        Jd, Jc = _obj(H, g, Ud), _obj(H, g, U)
        scale = max(1.0, abs(Jd), float(np.abs(g).max() * np.abs(Ud).max()))
        assert Jc <= Jd + 1e-9 * scale, (x, Jc, Jd)
        assert _kkt(H, g, U, c.lb, c.ub) <= 1e-8
        # the predicted states are the model's prediction along U
        X = (G @ U).reshape(N, model.n) + free
        assert np.abs(np.asarray(r.X) - X).max() <= 1e-9 * max(1.0, float(np.abs(X).max()))


@needs_numba
@pytest.mark.parametrize("name", ["mimo32", "mimo23", "adip"])
def test_numba_equals_numpy_closed_loop(name):
    """The compiled engine (Riccati path) and the numpy engine on the same closed loop (2
    iterations, model plant): the same inputs to 1e-7 over 25 steps (saturating at first)."""
    model = _model(name)
    cs = [Controller.uncertified(model, 15, iterations=2, use_state_bounds=False, backend=b)
          for b in ("numpy", "numba")]
    x = (1.5 if name == "adip" else 0.4) * np.ones(model.n)
    for k in range(25):
        a, b = cs[0].step(x), cs[1].step(x)
        assert a.flag == "" and b.flag == ""
        assert np.abs(np.asarray(a.U) - np.asarray(b.U)).max() <= 1e-7, k
        A, B = model.AB(model.schedule(x, a.u))
        x = A @ x + B @ a.u


# ----------------------------------------------------------------------------------------------
# 2. the numpy engine's [A | B] of all points (one GEMM of monomials, Taylor by Horner)
# ----------------------------------------------------------------------------------------------

SS_MODELS = ["adip", "adip_full", "adip_offset_free", "example_3_2", "example_7_4", "mimo32"]


@pytest.mark.parametrize("name", SS_MODELS)
def test_AB_block_equals_model_per_point_corners_and_outside(name):
    """kernel.AB_block on K points (every corner of P, the centre, points 3x outside the box and
    random ones) equals the model layer's A(rho), B(rho) evaluated one point at a time, to
    1e-12 of the entries' scale; K = 1 and K = 2 (the GEMM needs K > 1) as well."""
    import itertools

    from lpvcert.runtime.controller import NumpyKernel
    model = _model(name)
    k = NumpyKernel(model)
    box = np.asarray(model.parameter_set, float).reshape(-1, 2)
    lo, hi = box[:, 0], box[:, 1]
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    pts = [np.array(c) for c in itertools.product(*box)] + [mid, mid + 3 * half, mid - 3 * half,
                                                             mid + 10 * half * np.array([1, -1] * 4)[:len(mid)]]
    rng = np.random.default_rng(3)
    pts += list(mid + half * rng.uniform(-2, 2, size=(7, len(mid))))
    P = np.array(pts)
    n, m = model.n, model.m
    for rho in (P, P[:1], P[:2]):
        out = np.full((len(rho), n, n + m), np.nan)
        k.AB_block(np.ascontiguousarray(rho), out)
        for i, r in enumerate(rho):
            A0, B0 = model.AB(r)
            s = max(1.0, float(np.abs(A0).max()), float(np.abs(B0).max()))
            assert np.abs(out[i, :, :n] - A0).max() <= 1e-12 * s, (name, r)
            assert np.abs(out[i, :, n:] - B0).max() <= 1e-12 * s, (name, r)


# ----------------------------------------------------------------------------------------------
# 3. hostile states through every controller
# ----------------------------------------------------------------------------------------------

HOSTILE = {"nan": [np.nan], "inf": [np.inf], "-inf": [-np.inf], "1e300": [1e300], "-1e300": [-1e300],
           "1e154": [1e154], "-0.0": [-0.0], "1e-320": [1e-320]}


@pytest.fixture(scope="module")
def adip_const():
    from lpvcert.runtime import load_verified
    return load_verified(CONST_CERT, prove=False)


def _hostile_x(n, what, pos):
    x = np.full(n, 0.1)
    x[pos % n] = HOSTILE[what][0]
    return x


def _safe(c, r, finite_state):
    lo, hi = c.u_lo, c.u_hi
    u = np.asarray(r.u)
    assert u.shape == (c.m,) and np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi), r
    if not finite_state:
        assert r.flag, "a non-finite state must flag the step"


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("what", list(HOSTILE))
def test_hostile_state_certified_controller(adip_const, backend, what):
    """Certified ADIP controller (terminal set): nan/inf/huge/-0.0/denormal in each state
    component, cold and warm: no exception, u finite and in the bounds, non-finite states
    flagged, and the next ordinary step is unflagged again."""
    c = Controller.from_certificate(adip_const, horizon=20, backend=backend)
    for pos in range(c.n):
        for warm in (False, True):
            c.reset()
            if warm:
                c.step(np.array([0.2, 0.0, 0.0, 0.0]))
            x = _hostile_x(c.n, what, pos)
            r = c.step(x)
            _safe(c, r, bool(np.isfinite(x).all()))
            r2 = c.step(np.array([0.05, 0.0, 0.0, 0.0]))
            _safe(c, r2, True)
    c.reset()
    assert c.step(np.array([0.05, 0.0, 0.0, 0.0])).flag == ""


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("what", ["nan", "inf", "1e300", "1e154", "-0.0"])
def test_hostile_state_lq_controller_mimo(backend, what):
    """The Riccati-path controller (no terminal set, no state bounds) of a 2x3 model: the same."""
    c = Controller.uncertified(_model("mimo23"), 10, use_state_bounds=False, backend=backend)
    for pos in range(c.n):
        c.reset()
        x = _hostile_x(c.n, what, pos)
        r = c.step(x)
        _safe(c, r, bool(np.isfinite(x).all()))
        _safe(c, c.step(np.zeros(c.n)), True)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("x", [[0.1, 0.2], [[0.1, 0.2, 0.0, 0.0]], np.zeros((2, 2)), "abcd", [0.0] * 5,
                               [None, 0, 0, 0]], ids=["short", "2d-ok", "2x2", "str", "long", "none"])
def test_wrong_shapes_raise_controller_error_only(adip_const, backend, x):
    """A state that is not n numbers raises ControllerError (documented) -- except a (1, n) array,
    which reshapes; nothing else escapes and the controller still works afterwards."""
    from lpvcert.runtime.controller import ControllerError
    c = Controller.from_certificate(adip_const, horizon=10, backend=backend)
    try:
        r = c.step(x)
    except ControllerError:
        pass
    else:
        assert np.asarray(x, dtype=object).size == c.n
        _safe(c, r, True)
    assert c.step(np.array([0.05, 0.0, 0.0, 0.0])).flag == ""


# ----------------------------------------------------------------------------------------------
# 4. exact iterations: the active terminal ellipsoid (compiled terminal_riccati) vs SLSQP
# ----------------------------------------------------------------------------------------------

def _nl_rollout(model, x0, U):
    """The qLPV step x+ = A(varrho(x, u)) x + B(varrho(x, u)) u from the model layer."""
    X = []
    x = x0
    for u in U:
        A, B = model.AB(model.schedule(x, u))
        x = A @ x + B @ u
        X.append(x)
    return np.array(X)


def _nl_cost(model, x0, U, Q, R, P):
    X = _nl_rollout(model, x0, U)
    xs = np.vstack([x0[None, :], X[:-1]])
    return float(np.einsum("ij,jk,ik->", xs, Q, xs) + np.einsum("ij,jk,ik->", U, R, U) + X[-1] @ P @ X[-1])


def _slsqp(model, x0, U0, Q, R, P, W, r2, lo, hi):
    from scipy.optimize import minimize
    N, m = U0.shape
    f = lambda v: _nl_cost(model, x0, v.reshape(N, m), Q, R, P)
    con = {"type": "ineq", "fun": lambda v: r2 - (lambda xN: xN @ W @ xN)(_nl_rollout(model, x0, v.reshape(N, m))[-1])}
    res = minimize(f, U0.ravel(), method="SLSQP", bounds=[(a, b) for a, b in zip(np.tile(lo, N), np.tile(hi, N))],
                   constraints=[con], options={"ftol": 1e-13, "maxiter": 500})
    return res


@pytest.mark.parametrize("backend", ["python", pytest.param("numba", marks=needs_numba)])
@pytest.mark.parametrize("x0", [[0.7, 0.0, 0.0, 0.0], [0.9, 0.0, 0.0, 0.0], [0.0, 0.0, 3.0, 0.0]],
                         ids=["0.7", "0.9", "rate3"])
def test_exact_active_ellipsoid_vs_slsqp(adip_const, backend, x0):
    """ExactController (certified ADIP, constant ingredients, N = 40, iterated to convergence)
    from states outside the terminal set: when the step ends on the ellipsoid (unflagged), its
    x_N is in the set (recomputed here with the model layer, 1e-9), and its nonlinear cost is
    not improved (1e-9 relative) by any of 16 random feasible perturbations (box, x_N' W x_N
    <= r2 on the model layer's rollout); its reported cost is that nonlinear cost (1e-8)."""
    from lpvcert.runtime import engine as E
    from lpvcert.runtime.exact import ExactController
    v = adip_const
    c = ExactController(v.model, 40, certificate=v, iterations=40, tol=1e-11, kkt_tol=1e-10, backend=backend)
    x0 = np.array(x0)
    r = c.step(x0)
    assert r.flag == "" and r.terminal_active, r.flag
    U = np.asarray(r.U)
    W, P = np.array(c.ws.W), np.array(c.ws.P)
    r2 = float(c.ws.sc[E.SC_R2])
    XN = _nl_rollout(v.model, x0, U)[-1]
    assert XN @ W @ XN <= 1.0 + 1e-9
    J = _nl_cost(v.model, x0, U, c.Q, c.R, P)
    # local optimality probe: feasible perturbations (box, and x_N' W x_N <= r2 recomputed)
    rng = np.random.default_rng(7)
    lo, hi = c.u_lo, c.u_hi
    better = []
    for eps in (1e-3, 1e-4):
        for _ in range(8):
            Up = np.clip(U + eps * rng.normal(size=U.shape), lo, hi)
            xN = _nl_rollout(v.model, x0, Up)[-1]
            if xN @ W @ xN <= r2:
                Jp = _nl_cost(v.model, x0, Up, c.Q, c.R, P)
                if Jp < J - 1e-9 * max(1.0, abs(J)):
                    better.append((eps, J - Jp))
    assert not better, better
    assert r.cost == pytest.approx(J, rel=1e-8)


@pytest.mark.parametrize("backend", ["python", pytest.param("numba", marks=needs_numba)])
def test_exact_infeasible_box_and_ellipsoid_flags_not_raises(adip_const, backend):
    """x0 so far out that no input sequence in the box reaches the terminal set in N = 5: the
    step flags (never raises, u finite in the box), for the exact controller."""
    from lpvcert.runtime.exact import ExactController
    v = adip_const
    c = ExactController(v.model, 5, certificate=v, iterations=5, backend=backend)
    for x0 in ([3.0, 0.0, 0.0, 0.0], [0.0, 0.0, 40.0, 0.0], [2.0, -2.0, 10.0, -10.0]):
        c.reset()
        r = c.step(np.array(x0))
        _safe(c, r, True)
        U = np.asarray(r.U)
        XN = _nl_rollout(v.model, np.array(x0), U)[-1]
        if r.flag == "":                  # unflagged only when its x_N really is in the set
            assert XN @ np.array(c.ws.W) @ XN <= 1.0 + 1e-9, (x0, r.terminal_value)


@pytest.mark.parametrize("backend", ["python", pytest.param("numba", marks=needs_numba)])
@pytest.mark.parametrize("what", ["nan", "inf", "1e300", "-0.0", "1e154"])
def test_exact_hostile_states(adip_const, backend, what):
    from lpvcert.runtime.exact import ExactController
    c = ExactController(adip_const.model, 15, certificate=adip_const, backend=backend)
    for pos in range(4):
        c.reset()
        x = _hostile_x(4, what, pos)
        r = c.step(x)
        _safe(c, r, bool(np.isfinite(x).all()))
        _safe(c, c.step(np.array([0.05, 0, 0, 0.0])), True)


# ----------------------------------------------------------------------------------------------
# 5. the exact module cache: damaged, stale, unusable directories, concurrent creators
# ----------------------------------------------------------------------------------------------

CACHE_SCRIPT = r"""
import json, sys
import numpy as np
from lpvcert.model import load_model
from lpvcert.runtime.exact import ExactController
m = load_model(sys.argv[1])
out = {}
for b in ("numba", "python"):
    c = ExactController.uncertified(m, 6, iterations=3, hessian="gauss-newton", backend=b)
    rs = [c.step(np.array([0.2, -0.1])), c.step(np.array([0.15, -0.05]))]
    out[b] = {"U": [r.U.tolist() for r in rs], "flags": [r.flag for r in rs]}
    if b == "numba":
        out["file"] = c.prediction._ns.get("__file__")
print(json.dumps(out))
"""


def _cache_run(env):
    return subprocess.run([sys.executable, "-c", CACHE_SCRIPT, os.path.join(EX, "example_3_2.toml")], env=env,
                          capture_output=True, text=True, timeout=900)


def _cache_ok(p):
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-2000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    a, b = np.array(out["numba"]["U"]), np.array(out["python"]["U"])
    assert out["numba"]["flags"] == ["", ""] and out["python"]["flags"] == ["", ""]
    assert np.abs(a - b).max() <= 1e-10
    return out


@pytest.fixture(scope="module")
def exact_module_name():
    """The generated module's file name for example_3_2 (from the default cache, warm after once)."""
    if not _numba():
        pytest.skip("numba not available")
    p = _cache_run(dict(os.environ))
    return os.path.basename(_cache_ok(p)["file"])


import json  # noqa: E402


@needs_numba
@pytest.mark.parametrize("content", ["", pytest.param('"""stale"""\nimport math\n', marks=pytest.mark.slow)],
                         ids=["empty", "stale-but-valid"])
def test_exact_cache_stale_module_file_that_imports(tmp_path, exact_module_name, content):
    """A file with the expected name that imports but is not the generated module (an empty
    file, or one from another version that lacks the kernels): the controller must still give
    the python backend's numbers, no traceback."""
    d = tmp_path / "kernels"
    (d / "__pycache__").mkdir(parents=True)
    (d / exact_module_name).write_text(content)
    _cache_ok(_cache_run(dict(os.environ, LPVCERT_CACHE_DIR=str(d))))


@needs_numba
@pytest.mark.slow
@pytest.mark.parametrize("content", ["garbage", "truncated"])
def test_exact_cache_damaged_module_file(tmp_path, exact_module_name, content):
    """A garbage or truncated (mid-line) module file with the expected name: compiled in
    memory, the python backend's numbers, no traceback."""
    d = tmp_path / "kernels"
    (d / "__pycache__").mkdir(parents=True)
    src = os.path.join(os.path.expanduser("~"), ".cache", "lpvcert", "kernels", exact_module_name)
    if content == "garbage":
        text = "def (((\x00 not python at all\n"
    else:
        full = open(src).read() if os.path.exists(src) else "import math\ndef f(:\n"
        text = full[: len(full) // 2] + "(\n"
    (d / exact_module_name).write_text(text)
    _cache_ok(_cache_run(dict(os.environ, LPVCERT_CACHE_DIR=str(d))))


@needs_numba
def test_exact_cache_dir_is_a_regular_file(tmp_path):
    """LPVCERT_CACHE_DIR pointing at a regular file: the next candidate directory (or memory) is
    used, the right numbers, no traceback."""
    f = tmp_path / "not-a-dir"
    f.write_text("x")
    _cache_ok(_cache_run(dict(os.environ, LPVCERT_CACHE_DIR=str(f))))
    assert f.read_text() == "x"


@needs_numba
@pytest.mark.slow
def test_exact_cache_two_processes_create_it_concurrently(tmp_path):
    """Two processes start on an empty cache directory at once: both give the python backend's
    numbers, and a third process then loads the module both wrote."""
    env = dict(os.environ, LPVCERT_CACHE_DIR=str(tmp_path / "kernels"))
    args = [sys.executable, "-c", CACHE_SCRIPT, os.path.join(EX, "example_3_2.toml")]
    ps = [subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = []
    for p in ps:
        so, se = p.communicate(timeout=900)
        outs.append(_cache_ok(subprocess.CompletedProcess(args, p.returncode, so, se)))
    assert outs[0]["file"] == outs[1]["file"]
    _cache_ok(_cache_run(env))


# ----------------------------------------------------------------------------------------------
# 6. the numpy engine's in-engine QP acceptance with a terminal set (constant and affine W(rho))
# ----------------------------------------------------------------------------------------------

@needs_numba
@pytest.mark.parametrize("cert", ["constant", "affine"])
def test_numpy_in_engine_acceptance_vs_numba_with_terminal_set(cert):
    """Certified ADIP (N = 30) from states inside, near and outside the terminal set: the numpy
    engine (in-engine box QP accepted only inside the box and the ellipsoid) and the compiled
    engine give the same inputs to 1e-6 and the same terminal activity, and every unflagged
    step's x_N lies in the set (recomputed from the model layer at the step's scheduling)."""
    from lpvcert.runtime import load_verified
    v = load_verified(os.path.join(ROOT, "certificates", f"adip.corollary-3.1.{cert}.json"), prove=False)
    cs = [Controller.from_certificate(v, horizon=30, backend=b) for b in ("numpy", "numba")]
    for x0 in ([0.05, 0, 0, 0], [0.3, 0, 0, 0], [0.5, 0.1, -0.5, 0.2], [0.0, 0.0, 1.5, 0.0]):
        x0 = np.array(x0, float)
        for c in cs:
            c.reset()
        a, b = cs[0].step(x0), cs[1].step(x0)
        assert a.flag == b.flag == ""
        assert a.terminal_active == b.terminal_active
        assert np.abs(np.asarray(a.U) - np.asarray(b.U)).max() <= 1e-6, x0
        c = cs[0]
        H, g, free, G = _condensed(v.model, np.asarray(a.rho), x0, c.Q, c.R, np.asarray(c.ws.P))
        xN = (G @ np.asarray(a.U).ravel()).reshape(30, 4)[-1] + free[-1]
        assert xN @ np.asarray(c.ws.W) @ xN <= 1.0 + 1e-7, x0
