"""Attack wave 3 on the numerical code landed since abd99d6 (a hostile user and a numerical
analyst): the compiled exact terminal ellipsoid (_numba._ell_qp), the numpy homotopy
(qp.terminal_active_set) and Cholesky-first box QP, non-finite states through Controller.step,
the exact qLMPC step (Riccati vs condensed vs scipy), the velocity-form step (compiled and
numpy), and run files of velocity certificates fed to `lpvcert report` / `lpvcert simulate`.

Passing tests document what held up (numbers checked against references); tests marked
xfail(strict=True) are bugs found by this attack: they XPASS (and fail) once fixed.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ADIP_CERT = os.path.join(ROOT, "certificates", "adip.corollary-3.1.affine.json")
VEL_CERT = os.path.join(ROOT, "certificates", "robot_velocity.theorem-4.1.json")
VEL_MODEL = os.path.join(ROOT, "examples", "robot_velocity.toml")

MARGIN = 1e-7
R2 = (1.0 - MARGIN) ** 2


def _numba():
    from lpvcert.runtime._numba import numba_available
    return numba_available()


needs_numba = pytest.mark.skipif(not _numba(), reason="numba not available")


# ----------------------------------------------------------------------------------------------
# 1./2. the exact terminal ellipsoid: compiled _ell_qp and the numpy homotopy vs Clarabel
# ----------------------------------------------------------------------------------------------

def _tval(W, c, G, U):
    d = c + G @ U
    return float(d @ W @ d)


def _obj(H, g, U):
    return float(0.5 * U @ H @ U + g @ U)


def _box_opt(H, g, lb, ub, scratch=None):
    from lpvcert.runtime._numba import _box_qp
    nv = len(g)
    u = np.clip(np.zeros(nv), lb, ub)
    act = np.zeros(nv, np.int64)
    if scratch is None:
        scratch = _scratch(nv)
    st, _ = _box_qp(H, g, lb, ub, u, act, 10 * nv + 50, *scratch)
    assert st == 0
    return u, act


def _scratch(nv):
    return np.zeros((nv, nv)), np.zeros(nv), np.zeros(nv, np.int64), np.zeros(nv, np.int64)


def _kernel(H, g, lb, ub, G, W, c):
    """As the step kernel calls it: box QP, then _ell_qp when t > 1 (engine's test)."""
    from lpvcert.runtime._numba import _ell_qp
    nv, n = len(g), len(c)
    scratch = _scratch(nv)                 # shared with the box QP, as in the step kernel
    u, act = _box_opt(H, g, lb, ub, scratch)
    if _tval(W, c, G, u) <= 1.0:
        return 0, u, 0.0
    st, mu, _ = _ell_qp(H, g, G, W, c, np.zeros(n), R2, lb, ub, u, act, 10 * nv + 50, *scratch, True)
    return st, u, mu


def _homotopy(H, g, lb, ub, G, W, c):
    from lpvcert.runtime.qp import terminal_active_set
    u, act = _box_opt(H, g, lb, ub)
    if _tval(W, c, G, u) <= R2:
        return u, 0.0
    U, mu, _ = terminal_active_set(H, g, lb, ub, W, np.linalg.cholesky(W), c, G, R2, act)
    return U, mu


def _clarabel(H, g, lb, ub, G, W, c):
    cp = pytest.importorskip("cvxpy")
    U = cp.Variable(len(g))
    L = np.linalg.cholesky(W)
    pr = cp.Problem(cp.Minimize(0.5 * cp.quad_form(U, cp.psd_wrap(H)) + g @ U),
                    [U >= lb, U <= ub, cp.sum_squares(L.T @ (c + G @ U)) <= R2])
    try:
        pr.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    except cp.error.SolverError:
        return "error", None
    return pr.status, (None if U.value is None else np.array(U.value))


def _base(seed=0, nv=6, n=2):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(nv, nv))
    H = M @ M.T + 0.1 * np.eye(nv)
    g = rng.normal(size=nv) * 5
    G = rng.normal(size=(n, nv))
    return rng, H, g, -np.ones(nv), np.ones(nv), G


def _degenerate(name):
    rng, H, g, lb, ub, G = _base()
    n, nv = G.shape
    if name == "tiny-set-at-corner":             # x_N = 0 only at the corner ub, set radius 1e-3
        return H, g, lb, ub, G, 1e6 * np.eye(n), -G @ ub
    if name == "W-nearly-singular":              # cond(W) = 1e10
        return H, g, lb, ub, G, np.diag([1.0, 1e-10]), rng.normal(size=n) * 3
    if name == "H-cond-1e8":
        Q, _ = np.linalg.qr(rng.normal(size=(nv, nv)))
        H = Q @ np.diag(np.geomspace(1e-4, 1e4, nv)) @ Q.T
        return (H + H.T) / 2, g, lb, ub, G, np.eye(n), -G @ (0.3 * ub) + 0.5
    if name == "alpha-1e-8":                     # W = P / alpha, alpha tiny
        return H, g, lb, ub, G, np.eye(n) / 1e-8, -G @ (0.2 * ub) + 1e-5
    if name == "G-row-zero":                     # x_N[1] does not depend on U
        G = G.copy()
        G[1] = 0.0
        return H, g, lb, ub, G, np.eye(n), np.array([0.5, 0.9])
    if name == "lb-equals-ub":
        lb, ub = lb.copy(), ub.copy()
        lb[0] = ub[0] = 0.3
        return H, g, lb, ub, G, np.eye(n), -G @ (0.2 * ub) + 0.3
    if name == "ball-touching-corner":           # the set meets the box in a 1e-6 sliver at ub
        nv = 4
        rng = np.random.default_rng(1)
        M = rng.normal(size=(nv, nv))
        H = M @ M.T + 0.1 * np.eye(nv)
        lb, ub = -np.ones(nv), np.ones(nv)
        c = -(ub + (np.sqrt(R2) - 1e-6) * np.ones(nv) / 2.0)
        return H, rng.uniform(1, 5, nv), lb, ub, np.eye(nv), np.eye(nv), c
    raise KeyError(name)


DEGENERATE = ["tiny-set-at-corner", "W-nearly-singular", "H-cond-1e8", "alpha-1e-8", "G-row-zero",
              "lb-equals-ub", "ball-touching-corner"]


@needs_numba
@pytest.mark.parametrize("name", DEGENERATE)
def test_ell_qp_degenerate_equals_clarabel(name):
    """The compiled exact-ellipsoid QP on degenerate instances: solved with the set active
    (status 1, mu > 0), feasible (box exactly, t <= r2 to 1e-12), its U within 1e-7 of
    Clarabel's (tol 1e-12) and its objective never above Clarabel's by more than 1e-9."""
    H, g, lb, ub, G, W, c = _degenerate(name)
    status, Uc = _clarabel(H, g, lb, ub, G, W, c)
    st, U, mu = _kernel(H, g, lb, ub, G, W, c)
    assert st == 1 and mu > 0.0, (st, mu)
    assert np.all(U >= lb) and np.all(U <= ub)
    assert _tval(W, c, G, U) <= R2 * (1.0 + 1e-12)
    if status == "optimal":
        assert np.abs(U - Uc).max() <= 1e-7, np.abs(U - Uc).max()
    assert _obj(H, g, U) <= _obj(H, g, Uc) + 1e-9 * max(1.0, abs(_obj(H, g, Uc)))


@pytest.mark.parametrize("name", [d for d in DEGENERATE if d != "ball-touching-corner"])
def test_homotopy_degenerate_equals_clarabel(name):
    """qp.terminal_active_set on the same instances: when it returns a point (None means the
    caller falls back), it is feasible and within 1e-7 of Clarabel's; it returns a point on
    all but the tiny-radius instance."""
    H, g, lb, ub, G, W, c = _degenerate(name)
    status, Uc = _clarabel(H, g, lb, ub, G, W, c)
    assert status in ("optimal", "optimal_inaccurate")
    U, mu = _homotopy(H, g, lb, ub, G, W, c)
    assert U is not None, name
    assert np.all(U >= lb) and np.all(U <= ub) and _tval(W, c, G, U) <= R2 * (1.0 + 1e-12)
    assert np.abs(U - Uc).max() <= 1e-7 and mu > 0.0


def test_homotopy_tiny_alpha_falls_back_not_wrong():
    """alpha = 1e-12 (W = I/alpha): the homotopy gives up (None) rather than return a point
    outside the set; Clarabel still solves it -- the numpy engine pays the fallback here."""
    rng, H, g, lb, ub, G = _base()
    W, c = np.eye(2) / 1e-12, -G @ (0.2 * ub)
    U, _ = _homotopy(H, g, lb, ub, G, W, c)
    assert U is None or _tval(W, c, G, U) <= R2
    status, Uc = _clarabel(H, g, lb, ub, G, W, c)
    assert status == "optimal" and _tval(W, c, G, Uc) <= 1.0 + 1e-6


@needs_numba
def test_ell_qp_tiny_alpha_exact():
    """The compiled solver does solve alpha = 1e-12 (to 1e-9 of Clarabel)."""
    rng, H, g, lb, ub, G = _base()
    W, c = np.eye(2) / 1e-12, -G @ (0.2 * ub)
    st, U, mu = _kernel(H, g, lb, ub, G, W, c)
    _, Uc = _clarabel(H, g, lb, ub, G, W, c)
    assert st == 1 and _tval(W, c, G, U) <= R2 * (1 + 1e-12) and np.abs(U - Uc).max() <= 1e-8


@needs_numba
@pytest.mark.parametrize("case", ["far", "G-zero-outside", "G-row-zero-unreachable"])
def test_ell_qp_infeasible_is_a_status_not_a_point(case):
    """An ellipsoid no point of the box reaches: Clarabel says infeasible, the kernel -1 and the
    homotopy None (no exception, no fake point)."""
    rng, H, g, lb, ub, G = _base()
    if case == "far":
        c = -G @ ub + 100.0
    elif case == "G-zero-outside":
        G, c = 0.0 * G, np.array([2.0, 0.1])
    else:
        G = G.copy()
        G[1] = 0.0
        c = np.array([0.5, 1.5])
    W = np.eye(2)
    status, _ = _clarabel(H, g, lb, ub, G, W, c)
    assert status == "infeasible"
    assert _kernel(H, g, lb, ub, G, W, c)[0] == -1
    assert _homotopy(H, g, lb, ub, G, W, c)[0] is None


@needs_numba
def test_ell_qp_already_inside_is_the_box_optimum():
    rng, H, g, lb, ub, G = _base()
    W, c = np.eye(2), np.full(2, 0.01)
    g = np.zeros_like(g)
    st, U, mu = _kernel(H, g, lb, ub, G, W, c)
    assert st == 0 and mu == 0.0 and np.abs(U).max() <= 1e-12
    U2, mu2 = _homotopy(H, g, lb, ub, G, W, c)
    assert mu2 == 0.0 and np.abs(U2).max() <= 1e-12


def test_box_qp_cholesky_first_tolerance_and_ill_conditioning():
    """The Cholesky-first box QP: an unconstrained optimum 5e-10 beyond ub is accepted as is
    (primal_tol 1e-9; the engine's POST clips); with cond(H) = 1e8 the result is the optimum
    (projected gradient 1e-10 relative, objective within 1e-12 of Clarabel's)."""
    from lpvcert.runtime.qp import BoxQP, solve_clarabel
    H = np.diag([2.0, 1.0, 1.0, 1.0])
    g = -H @ np.array([1 + 5e-10, 0.2, 0.0, 0.0])
    U, s = BoxQP(4, -np.ones(4), np.ones(4)).solve(H, g)
    assert s == "optimal" and 0.0 < U[0] - 1.0 <= 1e-9
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.normal(size=(8, 8)))
    H = Q @ np.diag(np.geomspace(1e-4, 1e4, 8)) @ Q.T
    H = (H + H.T) / 2
    g = rng.normal(size=8) * 1e-3
    U, s = BoxQP(8, -np.ones(8), np.ones(8)).solve(H, g)
    assert s == "optimal"
    assert np.abs(U - np.clip(U - (H @ U + g), -1, 1)).max() <= 1e-10
    Uc, _ = solve_clarabel(H, g, -np.ones(8), np.ones(8))
    assert _obj(H, g, U) <= _obj(H, g, Uc) + 1e-12
    Hbad = H.copy()
    Hbad[0, 0] = -1.0                                   # indefinite: Cholesky refuses, no exception
    U, s = BoxQP(8, -np.ones(8), np.ones(8)).solve(Hbad, g)
    assert U is None or np.all(np.abs(U) <= 1 + 1e-9)


# ----------------------------------------------------------------------------------------------
# 2. Controller.step with non-finite / huge states (numpy and numba engines, exact controller)
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def adip_verified():
    from lpvcert.runtime import load_verified
    return load_verified(ADIP_CERT, prove=False)


BAD_X = [[np.nan, 0, 0, 0], [np.inf, 0, 0, 0], [0, 0, 0, -np.inf], [1e300, 0, 0, 0]]
GOOD_X = np.array([0.02, 0.0, 0.0, 0.0])


def _check_flagged(r, lo, hi):
    assert np.all(np.isfinite(r.u)) and np.all(r.u >= lo - 1e-12) and np.all(r.u <= hi + 1e-12)
    assert r.flag, "a failed step must be flagged"


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_controller_step_non_finite_state_flagged(adip_verified, backend):
    from lpvcert.runtime import Controller
    c = Controller(adip_verified.model, 6, certificate=adip_verified, backend=backend)
    lo, hi = adip_verified.model.input_bounds[:, 0], adip_verified.model.input_bounds[:, 1]
    u_fresh = Controller(adip_verified.model, 6, certificate=adip_verified, backend=backend).step(GOOD_X).u
    with np.errstate(all="ignore"):
        for x in BAD_X:
            r = c.step(np.array(x, float))
            _check_flagged(r, lo, hi)
            assert r.kkt_residual is None or np.isfinite(r.kkt_residual)
    c = Controller(adip_verified.model, 6, certificate=adip_verified, backend=backend)
    for x in BAD_X[:3]:                                      # a NaN/inf state does not poison the next steps
        c.step(GOOD_X)
        with np.errstate(all="ignore"):
            c.step(np.array(x, float))
        r = c.step(GOOD_X)
        assert not r.flag and abs(r.u[0] - u_fresh[0]) <= 1e-6


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_controller_recovers_after_huge_finite_state(adip_verified, backend):
    """One step at a huge finite state (theta1 = 1e8) used to poison the controller: the fallback
    scheduled the candidate on the stale shifted prediction, so every later step failed too.
    The fallback now simulates the candidate from the measured state (Controller._simulate)."""
    from lpvcert.runtime import Controller
    u_fresh = Controller(adip_verified.model, 6, certificate=adip_verified, backend=backend).step(GOOD_X).u
    c = Controller(adip_verified.model, 6, certificate=adip_verified, backend=backend)
    c.step(GOOD_X)
    with np.errstate(all="ignore"):
        assert c.step(np.array([1e8, 0.0, 0.0, 0.0])).flag
        rs = [c.step(GOOD_X) for _ in range(12)]
    assert not rs[-1].flag and abs(rs[-1].u[0] - u_fresh[0]) <= 1e-6


@pytest.mark.parametrize("step", ["riccati", "condensed"])
def test_exact_controller_non_finite_state_flagged(adip_verified, step):
    from lpvcert.runtime.exact import ExactController
    c = ExactController(adip_verified.model, 5, certificate=adip_verified, step=step, backend="python")
    with np.errstate(all="ignore"):
        for x in BAD_X:
            _check_flagged(c.step(np.array(x, float)), -0.5, 0.5)


# ----------------------------------------------------------------------------------------------
# 3. exact qLMPC: Riccati step vs condensed vs scipy (large swings, bounds active)
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("x0", [[2.5, 0.0, 0.0, 0.0], [2.5, 0.0, -3.0, 0.0], [0.6, -0.4, 4.0, -4.0],
                                [1.0, 1.0, 2.0, 2.0]])
def test_exact_riccati_vs_condensed_vs_scipy(adip_verified, x0):
    """N = 5, uncertified (no terminal set), Newton-SQP: the Riccati and condensed steps give
    the same U (1e-9); it is a KKT point (1e-9) and no worse than L-BFGS-B (bounds) from four
    starts (cost to 1e-9 relative, U to 1e-6); [0.6, -0.4, 4, -4] has u_0 at the bound."""
    from scipy.optimize import minimize
    from lpvcert.runtime.exact import ExactController
    m = adip_verified.model
    out = {}
    for step in ("riccati", "condensed"):
        c = ExactController.uncertified(m, 5, step=step, iterations=50, backend="python")
        r = c.step(np.array(x0))
        _, x, P, xs, us = r._kkt
        assert not r.flag and r.kkt_residual <= 1e-9
        out[step] = (c, r, P, xs, us)
    (c, r, P, xs, us), (_, r2, *_) = out["riccati"], out["condensed"]
    assert np.abs(r.U - r2.U).max() <= 1e-9
    f = lambda U: c.prediction.cost(np.array(x0), U.reshape(5, 1), c.Q, c.R, P, xs, us)  # noqa: E731
    best = min((minimize(f, U0, method="L-BFGS-B", bounds=[tuple(m.input_bounds[0])] * 5,
                         options=dict(ftol=1e-15, gtol=1e-12, maxiter=2000))
                for U0 in (np.zeros(5), np.full(5, 0.5), np.full(5, -0.5))), key=lambda s: s.fun)
    J = f(r.U.ravel())
    assert J <= best.fun + 1e-9 * abs(best.fun)
    assert np.abs(best.x - r.U.ravel()).max() <= 1e-6
    if x0[2] == 4.0:
        assert abs(r.U[0, 0] + 0.5) <= 1e-12


# ----------------------------------------------------------------------------------------------
# 4. velocity-form step: non-finite states, degenerate QPs
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def robot():
    from lpvcert.model import model_from_dict
    with open(VEL_MODEL, "rb") as fh:
        return model_from_dict(tomllib.load(fh))


def _vel_step(robot, backend, x):
    from lpvcert.runtime.velocity import VelocityController
    c = VelocityController(robot, horizon=6, iterations=3, backend=backend)
    with np.errstate(all="ignore"):
        return c.step(np.array(x, float), np.zeros(2))


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_velocity_huge_finite_state_flagged(robot, backend):
    """x = [1e20, 0, 0, 0] (finite): the QP is infeasible, the step is flagged and holds
    u_{k-1} (finite, within |tau| <= 2.5)."""
    r = _vel_step(robot, backend, [1e20, 0, 0, 0])
    assert r.flag and np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 2.5)


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
@pytest.mark.parametrize("x", [[np.nan, 0, 0, 0], [0, 0, np.inf, 0]], ids=["nan", "inf"])
def test_velocity_non_finite_state_flagged(robot, backend, x):
    r = _vel_step(robot, backend, x)
    assert r.flag and np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 2.5)


@needs_numba
def test_velocity_numba_1e308_state_flagged(robot):
    r = _vel_step(robot, "numba", [1e308, 0, 0, 0])
    assert r.flag and np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 2.5)


def _gi(H, g, E, e, Ci, lo, hi, maxit=10000):
    from lpvcert.runtime import _numba_velocity as NV
    n, nr = len(g), len(lo)
    x = np.zeros(n)
    ws = [np.zeros((n, n)) for _ in range(3)] + [np.zeros(n) for _ in range(4)]
    st, it, _ = NV.gi_qp(H, g, E, e, np.ascontiguousarray(Ci, float), lo.copy(), hi.copy(), np.ones(nr, np.int64),
                         np.zeros((nr, 2), np.int8), x, *ws, np.zeros(n, np.int64), np.zeros(n), maxit, 1e-9)
    return st, x, it


def _gi_ref(H, g, E, e, Ci, lo, hi):
    cp = pytest.importorskip("cvxpy")
    x = cp.Variable(len(g))
    cons = [E @ x == e] if len(e) else []
    fl, fh = np.isfinite(lo), np.isfinite(hi)
    if fh.any():
        cons.append(Ci[fh] @ x <= hi[fh])
    if fl.any():
        cons.append(Ci[fl] @ x >= lo[fl])
    p = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, H) + g @ x), cons)
    p.solve(solver="CLARABEL", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    return p.status, x.value


def _gi_cases():
    rng = np.random.default_rng(0)
    n = 5
    M = rng.normal(size=(n, n))
    H, g = M @ M.T + 0.5 * np.eye(n), rng.normal(size=n) * 5
    E0, e0 = np.zeros((0, n)), np.zeros(0)
    a = rng.normal(size=n)
    inf = np.inf
    return H, g, {
        "dup10": (E0, e0, np.tile(a, (10, 1)), np.full(10, -inf), np.full(10, -0.5)),
        "near-parallel": (E0, e0, np.vstack([a, a + 1e-12 * rng.normal(size=n), a + 1e-9 * rng.normal(size=n)]),
                          np.full(3, -inf), np.full(3, -0.5)),
        "lo-eq-hi": (E0, e0, np.vstack([a, np.eye(n)[0]]), np.array([0.3, -inf]), np.array([0.3, 0.1])),
        "dup-eq": (np.vstack([a, a]), np.array([0.3, 0.3]), np.eye(n), np.full(n, -1.0), np.full(n, 1.0)),
        "all-active": (E0, e0, np.eye(n), np.full(n, 2.0), np.full(n, 3.0)),
        "dup-eq-contradictory": (np.vstack([a, a]), np.array([0.3, 0.4]), np.eye(n), np.full(n, -1.0), np.full(n, 1.0)),
        "eq-outside-box": (a[None], np.array([10.0]), np.eye(n), np.full(n, -0.1), np.full(n, 0.1)),
        "lo-gt-hi": (E0, e0, a[None], np.array([1.0]), np.array([0.0])),
    }


@needs_numba
@pytest.mark.parametrize("case", ["dup10", "near-parallel", "lo-eq-hi", "dup-eq", "all-active",
                                  "dup-eq-contradictory", "eq-outside-box", "lo-gt-hi"])
def test_goldfarb_idnani_degenerate_sets(case):
    """Degenerate row sets (10 copies of an active row, rows parallel to 1e-12, lo = hi, a
    duplicated equality, every bound active) give Clarabel's minimizer to 1e-9; contradictory
    sets (inconsistent duplicate equalities, an equality outside the box, lo > hi) are
    QP_INFEASIBLE in a bounded number of iterations."""
    from lpvcert.runtime import _numba_velocity as NV
    H, g, cases = _gi_cases()
    E, e, Ci, lo, hi = cases[case]
    st, x, it = _gi(H, g, E, e, Ci, lo, hi)
    status, xr = _gi_ref(H, g, E, e, Ci, lo, hi)
    if status == "infeasible":
        assert st == NV.QP_INFEASIBLE and it <= 20
    else:
        assert st == NV.QP_OK and np.abs(x - xr).max() <= 1e-9


@needs_numba
def test_goldfarb_idnani_zero_row_does_not_raise():
    from lpvcert.runtime import _numba_velocity as NV
    H, g, _ = _gi_cases()
    st, _, _ = _gi(H, g, np.zeros((0, 5)), np.zeros(0), np.zeros((1, 5)), np.array([-np.inf]), np.array([-1.0]))
    assert st == NV.QP_INFEASIBLE


@needs_numba
def test_goldfarb_idnani_iteration_bound():
    """maxit = 3 on a QP that needs more: QP_MAXIT within the bound, never a hang."""
    from lpvcert.runtime import _numba_velocity as NV
    H = np.eye(8)
    st, _, it = _gi(H, np.full(8, -10.0), np.zeros((0, 8)), np.zeros(0), np.eye(8), np.full(8, -1.0),
                    np.full(8, 1.0), maxit=3)
    assert st == NV.QP_MAXIT and it <= 3 + 1          # (the count may include the final check)


@needs_numba
@pytest.mark.parametrize("x", [[0.0, 0.0, 0.0, 0.0], [np.pi, 0.0, 0.0, 0.0], [0.0, -np.pi / 2, 0.0, 0.0]],
                         ids=["straight-up-in-ceiling", "hanging", "start"])
def test_velocity_ceiling_numba_equals_numpy(robot, x):
    """With the ceiling: straight up (p_z = 0.71 > 0.545, the row's gradient zero) the QP is
    infeasible in both paths (flagged, u_{k-1} held); elsewhere both give the same u (1e-9)."""
    from lpvcert.runtime.velocity import VelocityController
    x = np.array(x)
    r = [VelocityController(robot, horizon=6, iterations=3, constraints=("ceiling",), backend=b)
         .step(x, robot.equilibrium_input(x)) for b in ("numba", "numpy")]
    assert r[0].flag == r[1].flag
    assert np.abs(r[0].u - r[1].u).max() <= 1e-9
    assert np.all(np.isfinite(r[0].u)) and np.all(np.abs(r[0].u) <= 2.5)
    if x[1] == 0.0 and x[0] == 0.0:
        assert "infeasible" in r[0].flag


# ----------------------------------------------------------------------------------------------
# 5./6. velocity run files vs `lpvcert report`, hostile `lpvcert simulate`
# ----------------------------------------------------------------------------------------------

def _cli(*args, cwd):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-m", "lpvcert", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=900, env=env)


def _one_line_no_traceback(r, code):
    err = r.stderr.strip().splitlines()
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout
    return err


@pytest.mark.parametrize("args,code,what", [
    (["--x0", "nan", "0", "0", "0"], 2, "not a finite number"),
    (["--x0", "0", "0", "0"], 2, "4 finite numbers"),
    (["--x0", "0", "0", "0", "0", "--steps", "99999999999999999999"], 2, "outside [0, 1000000]"),
    (["--x0", "0", "0", "0", "0", "--horizon", "100000"], 2, "outside [1, 2000]"),
    (["--x0", "0", "0", "0", "0", "--kernel", "fortran"], 2, "kernel"),
])
def test_simulate_velocity_certificate_hostile_arguments(tmp_path, args, code, what):
    r = _cli("simulate", VEL_CERT, "--sampled", *args, cwd=tmp_path)
    err = _one_line_no_traceback(r, code)
    assert len(err) == 1 and err[0].startswith("lpvcert simulate: error:") and what in err[0], err


@pytest.fixture(scope="module")
def vel_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("velrun")
    r = _cli("simulate", VEL_CERT, "--sampled", "--x0", "0", "-1.5707963", "0", "0", "--steps", "3",
             "--horizon", "6", "--kernel", "numba" if _numba() else "numpy", "--out", "run.json", cwd=d)
    assert r.returncode == 0, r.stdout + r.stderr
    return d, json.loads((d / "run.json").read_text())


@pytest.mark.parametrize("edit", ["sha-zero", "sha-of-adip", "sha-flipped"])
def test_report_refuses_run_of_another_certificate(vel_run, edit):
    """A run whose certificate sha256 was edited (zeros, another real certificate's, one hex
    digit flipped) is refused (exit 2, one line), no report written."""
    import hashlib
    d, run = vel_run
    run = json.loads(json.dumps(run))
    if edit == "sha-zero":
        run["certificate"] = "0" * 64
    elif edit == "sha-of-adip":
        run["certificate"] = hashlib.sha256(open(ADIP_CERT, "rb").read()).hexdigest()
    else:
        s = run["certificate"]
        run["certificate"] = s[:-1] + ("0" if s[-1] != "0" else "1")
    (d / f"{edit}.json").write_text(json.dumps(run))
    r = _cli("report", VEL_CERT, "--sampled", "--quiet", "--run", f"{edit}.json", "--out", f"{edit}.html", cwd=d)
    err = _one_line_no_traceback(r, 2)
    assert len(err) == 1 and "another certificate" in err[0]
    assert not (d / f"{edit}.html").exists()


def test_report_does_not_echo_a_forged_proven_verdict(vel_run):
    """A run of this (sampled) certificate with its verdict edited to "proven" and another
    certificate's path: the report verifies now (SAMPLED, exit 0 with --sampled), shows the
    run as this certificate's, and never states "PROVEN" as the verdict."""
    import html as _html
    import re
    d, run = vel_run
    run = json.loads(json.dumps(run))
    assert run["verdict"] == "sampled"
    run["verdict"] = "proven"
    run["velocity"]["certificate"] = ADIP_CERT
    (d / "forged.json").write_text(json.dumps(run))
    r = _cli("report", VEL_CERT, "--sampled", "--quiet", "--run", "forged.json", "--out", "f.html", "--json", cwd=d)
    _one_line_no_traceback(r, 0)
    assert json.loads(r.stdout.strip().splitlines()[-1])["status"] == "sampled"
    text = _html.unescape(re.sub(r"<[^>]+>", " ", re.sub(r"<svg.*?</svg>", "", (d / "f.html").read_text(), flags=re.S)))
    assert "Verdict SAMPLED" in re.sub(r"\s+", " ", text)
    assert "PROVEN" not in text.replace("NOT PROVEN", "")


@needs_numba
@pytest.mark.xfail(strict=True, raises=ZeroDivisionError, reason="bug (low, unreachable from the step kernel, "
                   "which passes the box QP's own scratch): _ell_qp(at_zero=True) with fresh 'scratch' arrays "
                   "(docstring: scratch of the box-QP solver) raises ZeroDivisionError instead of status -1")
def test_ell_qp_fresh_scratch_does_not_raise():
    from lpvcert.runtime._numba import _ell_qp
    H, g, lb, ub, G, W, c = _degenerate("tiny-set-at-corner")
    nv, n = len(g), len(c)
    u, act = _box_opt(H, g, lb, ub)
    st, mu, _ = _ell_qp(H, g, G, W, c, np.zeros(n), R2, lb, ub, u, act, 10 * nv + 50, *_scratch(nv), True)
    assert st in (-1, 1)


@needs_numba
def test_velocity_set_point_behind_the_ceiling_both_paths_agree(robot):
    """Set point y_sp = [0, 0] (arm straight up: p_z = 0.71, behind the ceiling 0.545): 60
    steps, N = 8; the compiled and numpy paths give the same inputs (1e-9), never fall back,
    and the plant's end effector stays below the ceiling; inputs within |tau| <= 2.5."""
    from lpvcert.runtime.velocity import VelocityController, simulate_velocity
    runs = []
    for b in ("numba", "numpy"):
        c = VelocityController(robot, horizon=8, iterations=3, tol=1e-5, constraints=("ceiling",), backend=b)
        runs.append((c, simulate_velocity(c, np.array([0.0, -np.pi / 2, 0.0, 0.0]), 60, setpoints=[(0, [0.0, 0.0])])))
    (cn, a), (_, b) = runs
    assert cn.kernel_fallbacks == 0
    np.testing.assert_allclose(a["u"], b["u"], atol=1e-9)
    X = np.array(a["x"])
    assert np.max(0.3048 * np.cos(X[:, 0]) + 0.4064 * np.cos(X[:, 0] + X[:, 1])) <= 0.55
    assert np.all(np.abs(np.array(a["u"])) <= 2.5 + 1e-9)
