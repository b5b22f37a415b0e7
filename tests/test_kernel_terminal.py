"""The exact terminal ellipsoid inside the compiled kernel (lpvcert.runtime._numba._ell_qp):

    min 1/2 U'HU + g'U   s.t.  lb <= U <= ub,   (c + G U)' W (c + G U) <= r2 = (1 - margin)^2

(x_N = free_N + G_N U of (3.5) in the terminal set of (3.10)), against Clarabel's conic solve
of the same problem on random instances.  An interior-point solution stays ~1e-8 inside the
cone, so the reference is Clarabel's point polished by Newton's method on its own KKT system
(active bounds and the active cone read off Clarabel's point; numpy dense solves, no code of
the kernel); the polished point is checked to be a KKT point before it is used, and to be
within Clarabel's accuracy of Clarabel's point.
"""
from __future__ import annotations

import numpy as np
import pytest

from lpvcert.runtime._numba import numba_available

pytestmark = pytest.mark.skipif(not numba_available(), reason="numba not available")

MARGIN = 1e-7
R2 = (1.0 - MARGIN) ** 2
INSTANCES = 240


def instance(seed):
    """A random strictly convex box QP (H > 0 with condition up to ~1e3) with an ellipsoid that
    a point of the box reaches (so the problem is feasible); the set is active at the
    optimum in most instances (the unconstrained box optimum is pushed away from it)."""
    rng = np.random.default_rng(1000 + seed)
    nv, n = int(rng.integers(2, 41)), int(rng.integers(1, 6))
    M = rng.normal(size=(nv, nv))
    H = M @ M.T / nv + rng.uniform(1e-3, 1.0) * np.eye(nv)
    lo = rng.uniform(0.1, 2.0, nv)
    lb, ub = -lo, lo * rng.uniform(0.3, 2.0, nv)
    G = rng.normal(size=(n, nv)) * rng.uniform(0.1, 3.0)
    A = rng.normal(size=(n, n))
    W = A @ A.T + rng.uniform(0.01, 1.0) * np.eye(n)
    U0 = rng.uniform(0.6 * lb, 0.6 * ub)               # a strictly feasible point: x_N(U0) near 0
    c = -G @ U0 + 0.2 * rng.normal(size=n) / np.sqrt(np.trace(W))
    g = rng.normal(size=nv) * rng.choice([0.3, 3.0, 30.0])
    return H, g, lb, ub, G, W, c


def tval(W, c, G, U):
    d = c + G @ U
    return float(d @ W @ d)


def objective(H, g, U):
    return float(0.5 * U @ H @ U + g @ U)


def kkt_residual(H, g, lb, ub, G, W, c, U, mu):
    """|| U - clip(U - grad L, lb, ub) ||_inf with grad L = HU + g + 2 mu G'W(c + GU), and the
    complementarity |mu (t - r2)|."""
    gr = H @ U + g + 2.0 * mu * (G.T @ (W @ (c + G @ U)))
    return float(np.abs(U - np.clip(U - gr, lb, ub)).max()), abs(mu * (tval(W, c, G, U) - R2))


def reference(H, g, lb, ub, G, W, c):
    """(U, mu) of the QP: Clarabel's solution, then Newton on the KKT equations of the working
    set it identifies (bounds within 1e-6 of Clarabel's point fixed, the cone active when
    Clarabel's t is within 1e-5 of r2)."""
    from lpvcert.runtime.qp import solve_clarabel

    L = np.linalg.cholesky(W)
    Uc, status = solve_clarabel(H, g, lb, ub, soc=(L, c, G), margin=MARGIN, tol=1e-12)
    assert Uc is not None, status
    U = Uc.copy()
    scale = 1.0 + np.maximum(np.abs(lb), np.abs(ub))
    fixed = (np.abs(U - lb) <= 1e-6 * scale) | (np.abs(U - ub) <= 1e-6 * scale)
    U[fixed] = np.where(np.abs(U - lb) <= np.abs(U - ub), lb, ub)[fixed]
    F = ~fixed
    active = tval(W, c, G, U) >= R2 * (1.0 - 1e-5)
    K, kc = G.T @ W @ G, G.T @ W @ c
    if not active:
        HF = H[np.ix_(F, F)]
        U[F] = np.linalg.solve(HF, -(g[F] + H[np.ix_(F, ~F)] @ U[~F]))
        return Uc, U, 0.0
    v = K @ U + kc                                       # grad t / 2
    r = H @ U + g
    mu = max(0.0, -float(v[F] @ r[F]) / max(float(v[F] @ v[F]), 1e-300) / 2.0)
    for _ in range(50):                                  # Newton on (U_F, mu)
        v = K @ U + kc
        rs = (H @ U + g + 2.0 * mu * v)[F]
        rt = tval(W, c, G, U) - R2
        if max(np.abs(rs).max(initial=0.0), abs(rt)) <= 1e-14:
            break
        J = np.zeros((F.sum() + 1, F.sum() + 1))
        J[:-1, :-1] = (H + 2.0 * mu * K)[np.ix_(F, F)]
        J[:-1, -1] = 2.0 * v[F]
        J[-1, :-1] = 2.0 * v[F]
        step = np.linalg.solve(J, -np.concatenate([rs, [rt]]))
        U[F] += step[:-1]
        mu += step[-1]
    return Uc, U, mu


def solve_kernel(H, g, lb, ub, G, W, c, warm_act=None):
    """The compiled solver as the step kernel calls it: the box QP at mu = 0 first (at_zero),
    or from a warm working set (at_zero False, as after an active iterate)."""
    from lpvcert.runtime._numba import _box_qp, _ell_qp

    nv, n = len(g), len(c)
    u = np.clip(np.zeros(nv), lb, ub)
    act = np.zeros(nv, np.int64)
    Uf, z = np.zeros((nv, nv)), np.zeros(nv)
    idx, jdx = np.zeros(nv, np.int64), np.zeros(nv, np.int64)
    if warm_act is not None:
        act[:] = warm_act
        st, mu, its = _ell_qp(H, g, G, W, c, np.zeros(n), R2, lb, ub, u, act, 10 * nv + 50, Uf, z, idx, jdx, False)
        return st, u, mu, its
    status, _ = _box_qp(H, g, lb, ub, u, act, 10 * nv + 50, Uf, z, idx, jdx)
    assert status == 0
    if tval(W, c, G, u) <= 1.0:
        return 0, u, 0.0, 0
    st, mu, its = _ell_qp(H, g, G, W, c, np.zeros(n), R2, lb, ub, u, act, 10 * nv + 50, Uf, z, idx, jdx, True)
    return st, u, mu, its


def test_ellipsoid_qp_equals_clarabel():
    """>= 200 instances, most with the set active: the kernel's U and objective agree with the
    polished Clarabel solution to 1e-8, U is feasible (box, t <= r2 up to rounding), and it is
    a KKT point (projected gradient of the Lagrangian, complementarity)."""
    active = 0
    worst_U = worst_J = 0.0
    for seed in range(INSTANCES):
        H, g, lb, ub, G, W, c = instance(seed)
        Uc, Uref, mu_ref = reference(H, g, lb, ub, G, W, c)
        pg, comp = kkt_residual(H, g, lb, ub, G, W, c, Uref, mu_ref)
        assert pg <= 1e-10 and comp <= 1e-10 and mu_ref >= -1e-12, (seed, pg, comp, mu_ref)
        assert np.abs(Uref - Uc).max() <= 1e-3, seed                 # the polish stays at Clarabel's point
        assert objective(H, g, Uref) <= objective(H, g, Uc) + 1e-9 * max(1.0, abs(objective(H, g, Uc)))
        st, U, mu, its = solve_kernel(H, g, lb, ub, G, W, c)
        assert st in (0, 1), seed
        assert np.all(U >= lb) and np.all(U <= ub), seed
        assert tval(W, c, G, U) <= R2 * (1.0 + 1e-12), seed
        if st == 1:
            active += 1
            assert mu > 0.0
            assert abs(mu - mu_ref) <= 1e-6 * max(1.0, mu_ref), (seed, mu, mu_ref)
        dU = float(np.abs(U - Uref).max())
        J, Jr = objective(H, g, U), objective(H, g, Uref)
        dJ = abs(J - Jr) / max(1.0, abs(Jr))
        assert dU <= 1e-8, (seed, dU)
        assert dJ <= 1e-8, (seed, dJ)
        pg, comp = kkt_residual(H, g, lb, ub, G, W, c, U, mu)
        assert pg <= 1e-9 and comp <= 1e-9, (seed, pg, comp)
        worst_U, worst_J = max(worst_U, dU), max(worst_J, dJ)
    assert active >= 150, active
    print(f"{active} active of {INSTANCES}; worst |dU| {worst_U:.2e}, worst rel. objective {worst_J:.2e}")


def test_warm_working_set():
    """From the optimal working set the kernel needs one factorization and returns the same
    solution; from a wrong working set (all free, or all at the lower bound) it still ends at
    the optimum (the general path)."""
    n_one = 0
    for seed in range(60):
        H, g, lb, ub, G, W, c = instance(seed)
        st, U, mu, _ = solve_kernel(H, g, lb, ub, G, W, c)
        if st != 1:
            continue
        act = np.where(U <= lb, -1, np.where(U >= ub, 1, 0))
        st2, U2, mu2, its2 = solve_kernel(H, g, lb, ub, G, W, c, warm_act=act)
        assert st2 == 1 and np.abs(U2 - U).max() <= 1e-9 and abs(mu2 - mu) <= 1e-8 * max(1.0, mu)
        n_one += its2 == 1
        for wrong in (np.zeros(len(g), np.int64), -np.ones(len(g), np.int64)):
            st3, U3, mu3, _ = solve_kernel(H, g, lb, ub, G, W, c, warm_act=wrong)
            assert st3 == 1 and np.abs(U3 - U).max() <= 1e-8, seed
    assert n_one >= 30


def test_inactive_from_warm_start_and_unreachable():
    """A warm start where the set is not active returns the box-QP optimum with mu = 0; a set
    no point of the box reaches fails (status -1) without an exception."""
    from lpvcert.runtime._numba import _box_qp

    H, g, lb, ub, G, W, c = instance(4)
    Wbig = W * 1e-12                                     # a huge ellipsoid: never active
    st, U, mu, _ = solve_kernel(H, g, lb, ub, G, Wbig, c, warm_act=np.zeros(len(g), np.int64))
    nv = len(g)
    u0 = np.zeros(nv)
    act = np.zeros(nv, np.int64)
    _box_qp(H, g, lb, ub, u0, act, 10 * nv + 50, np.zeros((nv, nv)), np.zeros(nv), np.zeros(nv, np.int64),
            np.zeros(nv, np.int64))
    assert st == 0 and mu == 0.0 and np.abs(U - u0).max() <= 1e-10
    far = c + 1e3 * (1.0 + np.abs(G).sum()) * np.max(ub - lb) * np.ones(len(c))
    st, U, mu, _ = solve_kernel(H, g, lb, ub, G, W, far)
    assert st == -1


def test_adip_numba_and_numpy_agree_with_active_ellipsoid(monkeypatch):
    """Closed loop on the ADIP from outside the terminal set (N = 40, 2 iterations): the
    compiled engine solves every active step in the kernel (the Python terminal QP is never
    called), and its inputs and predictions agree with the numpy engine's (DAQP multiplier
    search) step by step; the time split (build, qp, terminal, monitors) is filled and never
    exceeds the step's thread CPU time."""
    from lpvcert.runtime import Controller, load_verified
    from lpvcert.runtime import controller as C

    calls = {"numba": 0, "numpy": 0}
    orig = C.Controller._terminal_qp

    def counted(self, *a, **k):
        calls[self.kernel.name] += 1
        return orig(self, *a, **k)

    monkeypatch.setattr(C.Controller, "_terminal_qp", counted)
    v = load_verified("certificates/adip.corollary-3.1.constant.json", prove=False)
    ctrl = {b: Controller(v.model, 40, certificate=v, iterations=2, backend=b) for b in ("numba", "numpy")}
    assert ctrl["numba"].kernel.name == "numba"
    active = 0
    for x0 in ([0.7, 0.0, 0.0, 0.0], [0.5, 0.2, 0.0, 0.1], [-0.6, 0.1, 0.2, 0.0]):
        for c in ctrl.values():
            c.reset()
        x = np.array(x0, float)
        for _ in range(10):
            rb, rn = ctrl["numba"].step(x), ctrl["numpy"].step(x)
            assert not rb.flag and not rn.flag
            assert rb.terminal_active == rn.terminal_active
            assert np.abs(rb.U - rn.U).max() <= 1e-7
            assert np.abs(rb.X - rn.X).max() <= 1e-7
            assert rb.terminal_ok and rn.terminal_ok
            if rb.terminal_active:
                active += 1
                assert rb.time_terminal_s > 0.0
                assert abs(rb.terminal_value - R2) <= 1e-9
            parts = [rb.time_build_s, rb.time_qp_s, rb.time_terminal_s, rb.time_monitors_s]
            assert all(p >= 0.0 for p in parts) and rb.time_build_s > 0.0 and rb.time_monitors_s > 0.0
            assert sum(parts) <= rb.info["elapsed_s"] * (1.0 + 1e-12)
            x = np.asarray(v.model.plant_step(x, rb.u)).ravel()
    assert active >= 5
    assert calls["numba"] == 0                           # every active step solved in the kernel
