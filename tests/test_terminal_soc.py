"""The exact terminal ellipsoid without a conic solver (multiplier search over warm-started box
QPs: lpvcert.runtime._numba._soc_qp and lpvcert.runtime.qp.terminal_qp) against Clarabel's
conic solve of the same problem (the SOCSolver path), on random instances:

    min 1/2 U'HU + g'U   s.t.  lb <= U <= ub,   (c + G U)' W (c + G U) <= r2 = (1 - margin)^2.
"""
from __future__ import annotations

import numpy as np
import pytest

from lpvcert.runtime.qp import BoxQP, solve_clarabel, terminal_qp
from lpvcert.runtime._numba import numba_available

MARGIN = 1e-7
R2 = (1.0 - MARGIN) ** 2
INSTANCES = 220


def instance(seed):
    """A random strictly convex box QP with a terminal ellipsoid that some U in the box reaches;
    about four in five have the ellipsoid active at the optimum."""
    rng = np.random.default_rng(seed)
    nv, n = int(rng.integers(2, 31)), int(rng.integers(1, 5))
    M = rng.normal(size=(nv, nv))
    H = M @ M.T / nv + rng.uniform(1e-3, 1.0) * np.eye(nv)
    b = rng.uniform(0.2, 2.0, nv)
    lb, ub = -b, b * rng.uniform(0.5, 1.5, nv)
    G = rng.normal(size=(n, nv))
    A = rng.normal(size=(n, n))
    W = A @ A.T + 0.1 * np.eye(n)
    U0 = rng.uniform(0.5 * lb, 0.5 * ub)                 # inside the box, x_N(U0) = small: feasible
    c = -G @ U0 + 0.1 * rng.normal(size=n) / np.sqrt(np.trace(W))
    g = rng.normal(size=nv) * rng.choice([0.1, 3.0, 30.0])
    return H, g, lb, ub, G, W, c


def objective(H, g, U):
    return 0.5 * U @ H @ U + g @ U


def tval(W, c, G, U):
    d = c + G @ U
    return float(d @ W @ d)


def clarabel(H, g, lb, ub, G, W, c):
    L = np.linalg.cholesky(W)
    U, status = solve_clarabel(H, g, lb, ub, soc=(L, c, G), margin=MARGIN, tol=1e-12)
    assert U is not None, status
    return U


def numpy_solve(H, g, lb, ub, G, W, c, search_only=False):
    """The numpy engine's path: the exact multiplier homotopy from the box QP's optimum
    (terminal_active_set); ``search_only`` the fallback multiplier search over box QPs."""
    box = BoxQP(len(g), lb, ub, primal_tol=1e-12)

    def box_solve(Hm, gm):
        U, status = box.solve(Hm, gm)
        return U, (None if U is None else box.sense[:len(g)] == 0), status

    U0 = None if search_only else box_solve(H, g)[0]
    U, mu, status = terminal_qp(H, g, W, c, G, R2, box_solve, box=None if search_only else (lb, ub, U0))
    assert U is not None, status
    return U, mu


def search_solve(H, g, lb, ub, G, W, c):
    return numpy_solve(H, g, lb, ub, G, W, c, search_only=True)


def numba_solve(H, g, lb, ub, G, W, c):
    from lpvcert.runtime._numba import _box_qp, _soc_qp
    nv, n = len(g), len(c)
    u = np.clip(np.zeros(nv), lb, ub)
    act = np.zeros(nv, np.int64)
    Uf, z = np.zeros((nv, nv)), np.zeros(nv)
    idx, jdx = np.zeros(nv, np.int64), np.zeros(nv, np.int64)
    status, _ = _box_qp(H, g, lb, ub, u, act, 10 * nv + 50, Uf, z, idx, jdx)
    assert status == 0
    if tval(W, c, G, u) <= R2:
        return u, 0.0
    ok, mu, _ = _soc_qp(H, g, G, W, c, np.zeros(n), R2, lb, ub, u, act, 10 * nv + 50, Uf, z, idx, jdx,
                        np.zeros((nv, nv)), np.zeros((nv, nv)), np.zeros(nv), np.zeros(nv), np.zeros(nv),
                        np.zeros(nv), np.zeros(2 * n))
    assert ok
    return u, mu


SOLVERS = ["numpy", "numpy-search"] + (["numba"] if numba_available() else [])


@pytest.mark.parametrize("solver", SOLVERS)
def test_multiplier_search_equals_clarabel(solver):
    solve = {"numpy": numpy_solve, "numpy-search": search_solve}.get(solver, numba_solve)
    t_tol = 1e-8 if solver == "numpy-search" else 1e-9     # the search stops at t >= r2 (1 - 1e-8)
    active = 0
    worst_obj = worst_t = 0.0
    for seed in range(INSTANCES):
        H, g, lb, ub, G, W, c = instance(seed)
        Uc = clarabel(H, g, lb, ub, G, W, c)
        U, mu = solve(H, g, lb, ub, G, W, c)
        assert np.all(U >= lb - 1e-12) and np.all(U <= ub + 1e-12), seed
        t, tc = tval(W, c, G, U), tval(W, c, G, Uc)
        assert t <= R2 * (1 + 1e-12), (seed, t)                     # never outside the set
        J, Jc = objective(H, g, U), objective(H, g, Uc)
        scale = max(1.0, abs(Jc))
        assert abs(J - Jc) <= 1e-8 * scale, (seed, J, Jc)
        if mu > 0:
            active += 1
            assert abs(t - tc) <= 1e-8, (seed, t, tc)                # both on the boundary
            assert abs(t - R2) <= t_tol                               # complementarity
        worst_obj = max(worst_obj, abs(J - Jc) / scale)
        worst_t = max(worst_t, abs(t - tc))
    assert active >= 150                                              # the constraint was active
    print(f"{solver}: {active} active of {INSTANCES}, worst objective {worst_obj:.2e}, worst t {worst_t:.2e}")


def test_inactive_set_returns_box_solution():
    H, g, lb, ub, G, W, c = instance(3)
    W = W * 1e-9                                                       # a huge ellipsoid: inactive
    U, mu = numpy_solve(H, g, lb, ub, G, W, c)
    assert mu == 0.0
    box = BoxQP(len(g), lb, ub, primal_tol=1e-12)
    U0, _ = box.solve(H, g)
    assert np.allclose(U, U0, atol=1e-10)


def test_unreachable_set_fails_cleanly():
    H, g, lb, ub, G, W, c = instance(5)
    c = c + 1e3 * np.linalg.norm(G, 2) * np.max(ub - lb) * np.ones(len(c))   # no U in the box reaches it
    box = BoxQP(len(g), lb, ub)

    def box_solve(Hm, gm):
        U, status = box.solve(Hm, gm)
        return U, (None if U is None else box.sense[:len(g)] == 0), status

    U, mu, status = terminal_qp(H, g, W, c, G, R2, box_solve)
    assert U is None and isinstance(status, str) and status    # a failure with a reason, no exception


@pytest.mark.skipif(not numba_available(), reason="numba not available")
def test_numpy_engine_active_steps_match_compiled_on_adip(monkeypatch):
    """The numpy engine's active-ellipsoid steps on the ADIP: the multiplier search finishes
    them (no Clarabel fallback), in few box QPs (not bisecting on DAQP's rounding noise), and
    the input sequence agrees with the compiled engine's in-kernel search to 1e-7."""
    from lpvcert.runtime import Controller, load_verified
    import lpvcert.runtime.qp as qp

    calls = {"clarabel": 0, "search": 0, "box": 0}
    soc_solve, search = qp.SOCSolver.solve, qp.terminal_qp

    def counted_soc(self, *a, **k):
        calls["clarabel"] += 1
        return soc_solve(self, *a, **k)

    def counted_search(H, g, W, c, G, r2, box_solve, **k):
        calls["search"] += 1

        def counted_box(Hm, gm):
            calls["box"] += 1
            return box_solve(Hm, gm)
        return search(H, g, W, c, G, r2, counted_box, **k)

    monkeypatch.setattr(qp.SOCSolver, "solve", counted_soc)
    monkeypatch.setattr(qp, "terminal_qp", counted_search)
    v = load_verified("certificates/adip.corollary-3.1.constant.json", prove=False)
    ctrl = {b: Controller(v.model, 40, certificate=v, iterations=2, backend=b) for b in ("numpy", "numba")}
    active = 0
    for x0 in ([0.7, 0.0, 0.0, 0.0], [0.5, 0.2, 0.0, 0.1]):
        for c in ctrl.values():
            c.reset()
        x = np.array(x0, float)
        for _ in range(12):
            r, rb = ctrl["numpy"].step(x), ctrl["numba"].step(x)
            assert r.terminal_active == rb.terminal_active
            if r.terminal_active:
                active += 1
                assert not r.flag and not rb.flag
                assert np.abs(np.asarray(r.U) - np.asarray(rb.U)).max() <= 1e-7
                assert np.abs(np.asarray(r.u) - np.asarray(rb.u)).max() <= 1e-7
            x = np.asarray(v.model.plant_step(x, rb.u)).ravel()
    assert active >= 4
    assert calls["clarabel"] == 0                      # neither engine needed the conic solve
    assert calls["search"] >= active
    assert calls["box"] <= 15 * calls["search"]        # was ~20 per search (noise bisection)
