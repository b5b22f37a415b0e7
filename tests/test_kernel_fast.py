"""The compiled step kernel's LQ path (issue 12): the box QP by the Riccati recursion (no H,
no Cholesky of H_FF) against the condensed QP (3.7), the controller's direct kernel call, and
the kernel cache key (what it takes from lpvcert.runtime.engine)."""
import numpy as np
import pytest

from lpvcert.runtime import Controller
from lpvcert.runtime import engine as E
from lpvcert.runtime._numba import numba_available

pytestmark = pytest.mark.skipif(not numba_available(), reason="numba not installed")


def _problem(rng, N, n, m, unstable=1.05):
    """A random LTV prediction (A_i near a mildly unstable matrix), weights, box."""
    A0 = rng.normal(size=(n, n))
    A0 *= unstable / max(abs(np.linalg.eigvals(A0)))
    A = A0 + 0.05 * rng.normal(size=(N, n, n))
    B = rng.normal(size=(N, n, m))
    Lq = rng.normal(size=(n, n))
    Q = Lq @ Lq.T + 0.1 * np.eye(n)
    Lr = rng.normal(size=(m, m))
    R = Lr @ Lr.T + 0.5 * np.eye(m)
    Lp = rng.normal(size=(n, n))
    P = Lp @ Lp.T + np.eye(n)
    return A, B, Q, R, P


def _condensed(A, B, x, Q, R, P, xs, us, lb, ub):
    """The condensed QP (3.7) by lpvcert.runtime._numba._build and its box-QP solver."""
    from lpvcert.runtime._numba import _box_qp, _build

    H, g, c, free, Gam = _build(A, B, x, Q, R, P, xs, us, True)
    Nm = g.shape[0]
    u = np.zeros(Nm)
    act = np.zeros(Nm, np.int64)
    st, _ = _box_qp(H, g, lb, ub, u, act, 10 * Nm + 50, np.zeros((Nm, Nm)), np.zeros(Nm),
                    np.zeros(Nm, np.int64), np.zeros(Nm, np.int64))
    return st, u, act, H, g, c


def _riccati(lqbox, A, B, x, Q, R, P, xs, us, lb, ub, u0=None, act0=None):
    N, n, m = B.shape
    Nm = N * m
    u = np.zeros(Nm) if u0 is None else u0.copy()
    act = np.zeros(Nm, np.int64) if act0 is None else act0.copy()
    st, its = lqbox(x, xs, us, A, B, Q, R, P, lb, ub, u, act, 10 * Nm + 50, np.zeros((N, m, n)),
                    np.zeros(Nm), np.zeros(Nm), np.zeros(Nm, np.int64), np.zeros(Nm, np.int64))
    return st, u, act, its


@pytest.mark.parametrize("n,m", [(4, 1), (3, 2), (2, 3)])
def test_riccati_box_qp_equals_condensed(n, m):
    """On random LTV problems with active bounds (and a tracking target), the Riccati box QP
    gives the condensed QP's optimum: the same working set, inputs to 1e-8 (the condensed H
    has cond up to ~1e7 here), and its point is a KKT point of the condensed QP (projected
    gradient H u + g: zero on the free inputs, the right sign on the bounds, relative to the
    gradient's scale); the gradient of the LQ cost by the adjoint equals H u + g.  From a warm
    start (the optimum's working set, perturbed) it ends at the same optimum."""
    from lpvcert.runtime._numba import _lq_functions

    lqbox, lqgrad, rollcost = _lq_functions(n, m)
    rng = np.random.default_rng(7 + n + 10 * m)
    N = 15
    active = 0
    for trial in range(40):
        A, B, Q, R, P = _problem(rng, N, n, m)
        x = 3.0 * rng.normal(size=n)
        xs = 0.3 * rng.normal(size=n) if trial % 2 else np.zeros(n)
        us = 0.1 * rng.normal(size=m) if trial % 2 else np.zeros(m)
        lb = np.full(N * m, -0.5) - 0.2 * rng.random(N * m)
        ub = np.full(N * m, 0.5) + 0.2 * rng.random(N * m)
        st0, u0, a0, H, g, c = _condensed(A, B, x, Q, R, P, xs, us, lb, ub)
        assert st0 == 0
        st1, u1, a1, _ = _riccati(lqbox, A, B, x, Q, R, P, xs, us, lb, ub)
        assert st1 == 0
        assert np.array_equal(a0, a1), trial
        assert np.abs(u1 - u0).max() <= 1e-8, (trial, np.abs(u1 - u0).max())
        active += int((a1 != 0).sum())
        # KKT of the condensed QP at the Riccati point
        G = H @ u1 + g
        scale = np.abs(H).max() * np.abs(u1).max() + np.abs(g).max()
        free = a1 == 0
        assert np.abs(G[free]).max(initial=0.0) <= 1e-10 * scale
        assert (G[a1 < 0] >= -1e-10 * scale).all() and (G[a1 > 0] <= 1e-10 * scale).all()
        assert np.all(u1 >= lb) and np.all(u1 <= ub)
        # the adjoint gradient and the rollout cost are the condensed QP's
        Ga = np.empty(N * m)
        lqgrad(x, xs, us, A, B, Q, R, P, u1, 1.0, Ga, np.empty((N, n)), np.empty(n), np.empty(n))
        assert np.abs(Ga - G).max() <= 1e-10 * scale
        J = rollcost(A, B, x, u1.reshape(N, m), xs, us, Q, R, P, np.empty(n), np.empty(n))
        Jq = 0.5 * u1 @ H @ u1 + g @ u1 + c
        assert abs(J - Jq) <= 1e-9 * max(1.0, abs(J), abs(c))
        # warm start from a perturbed working set
        aw = a1.copy()
        flip = rng.random(N * m) < 0.3
        aw[flip] = rng.integers(-1, 2, size=int(flip.sum()))
        st2, u2, a2, _ = _riccati(lqbox, A, B, x, Q, R, P, xs, us, lb, ub, u1 + 0.1 * rng.normal(size=N * m), aw)
        assert st2 == 0 and np.array_equal(a2, a1) and np.abs(u2 - u1).max() <= 1e-9
    assert active >= 100                                    # the bounds were active often


def test_riccati_is_exact_on_the_adip():
    """The ADIP (N = 40, cond(H) ~ 1e8): the Riccati optimum against the optimum on its working
    set in 40-digit arithmetic (mpmath, the condensed QP formed exactly from the same A_i,
    B_i): 1e-12; the float64 condensed QP is ~1e-9 off (its H carries the rounding of the
    condensing)."""
    mp = pytest.importorskip("mpmath")
    from lpvcert.runtime import load_verified
    from lpvcert.runtime._numba import _lq_functions

    v = load_verified("certificates/adip.corollary-3.1.constant.json", prove=False)
    ctrl = Controller.from_certificate(v, horizon=40, backend="numba", iterations=1, terminal_constraint=False)
    ws = ctrl.ws
    N, n, m = 40, ctrl.n, ctrl.m
    lqbox, _, _ = _lq_functions(n, m)
    rng = np.random.default_rng(3)
    rho = rng.uniform(ws.pbox[:, 0], ws.pbox[:, 1], size=(N, ws.pbox.shape[0]))
    A, B = ctrl.kernel.AB(rho)
    x = np.array([0.9, -0.3, 0.75, 0.45])                 # three inputs at their bounds
    xs, us = np.zeros(n), np.zeros(m)
    Q, R, P = ws.Q.copy(), ws.R.copy(), ws.P.copy()
    st1, u1, a1, _ = _riccati(lqbox, A, B, x, Q, R, P, xs, us, ws.lb, ws.ub)
    st0, u0, a0, _, _, _ = _condensed(A, B, x, Q, R, P, xs, us, ws.lb, ws.ub)
    assert st0 == 0 and st1 == 0 and np.array_equal(a0, a1) and 0 < (a1 != 0).sum() < N * m
    mp.mp.dps = 40
    Am = [mp.matrix(A[i].tolist()) for i in range(N)]
    Bm = [mp.matrix(B[i].tolist()) for i in range(N)]
    Qm, Rm, Pm = mp.matrix(Q.tolist()), mp.matrix(R.tolist()), mp.matrix(P.tolist())
    c, G = mp.matrix(x.tolist()), mp.zeros(n, N * m)
    H, g = mp.zeros(N * m, N * m), mp.zeros(N * m, 1)
    for i in range(N):                                     # x_{i+1} = c + G U, (3.5)
        c, G = Am[i] * c, Am[i] * G
        for r in range(n):
            for a in range(m):
                G[r, i * m + a] += Bm[i][r, a]
        W = Pm if i == N - 1 else Qm
        WG = W * G
        H += 2 * G.T * WG
        g += 2 * WG.T * c
    for i in range(N):
        for a in range(m):
            for b in range(m):
                H[i * m + a, i * m + b] += 2 * Rm[a, b]
    F = [int(j) for j in np.flatnonzero(a1 == 0)]
    C = [int(j) for j in np.flatnonzero(a1 != 0)]
    HFF = mp.matrix([[H[i, j] for j in F] for i in F])
    rhs = mp.matrix([-(g[i, 0] + mp.fsum(H[i, j] * mp.mpf(float(u1[j])) for j in C)) for i in F])
    uref = u1.copy()
    uref[F] = [float(t) for t in mp.lu_solve(HFF, rhs)]
    assert np.abs(u1 - uref).max() <= 1e-12
    assert np.abs(u0 - uref).max() <= 1e-7


def test_adip_closed_loop_riccati_path_matches_the_numpy_engine():
    """The compiled controller (the Riccati path: no terminal set, no state constraints) against
    the numpy engine (condensed QP, DAQP) on the ADIP closed loop from a state that saturates
    the input: every step's U to 1e-7 (the condensed H: cond ~ 1e8), the same monitors, the
    cost to 1e-7; the compiled QP counted its active-set iterations."""
    from lpvcert.runtime import load_verified

    v = load_verified("certificates/adip.corollary-3.1.constant.json", prove=False)
    opts = dict(iterations=2, terminal_constraint=False)
    a = Controller.from_certificate(v, horizon=40, backend="numba", **opts)
    b = Controller.from_certificate(v, horizon=40, backend="numpy", **opts)
    x = np.array([0.9, 0.0, 0.0, 0.0])
    sat = 0
    for k in range(30):
        ra, rb = a.step(x), b.step(x)
        assert not ra.flag and not rb.flag
        assert np.abs(ra.U - rb.U).max() <= 1e-7, (k, np.abs(ra.U - rb.U).max())
        assert abs(ra.cost - rb.cost) <= 1e-7 * max(1.0, abs(rb.cost))
        for key in ("iterations", "rho_in_P", "terminal_active", "cost_decrease_ok", "candidate_ok", "terminal_ok"):
            assert getattr(ra, key) == getattr(rb, key), (k, key)
        assert ra.info["qp_iterations"] >= ra.iterations
        sat += int((np.abs(ra.U) >= a.ub.max() - 1e-12).sum())
        x = a.model.plant_step(x, ra.u)
    assert sat > 0


def test_direct_call_snapshot_and_non_finite_state():
    """The controller's direct kernel call fills the same snapshot as Workspace.snapshot; a
    non-finite state still gives the flagged emergency input (finite, within bounds)."""
    from lpvcert.runtime import load_verified

    v = load_verified("certificates/adip.corollary-3.1.constant.json", prove=False)
    c = Controller.from_certificate(v, horizon=40, backend="numba", iterations=1, terminal_constraint=False)
    assert c._direct is not None
    r = c.step(np.array([0.2, 0.0, 0.1, 0.0]))
    assert np.array_equal(r._s, c.ws.snapshot(E.DONE), equal_nan=True)
    assert np.array_equal(r.U, c.ws.U) and np.array_equal(r.u, c.ws.u) and r.iterations == 1
    r2 = c.step(np.array([np.nan, 0.0, 0.0, 0.0]))
    assert r2.flag and np.isfinite(r2.u).all() and (np.abs(r2.u) <= c.ub.max()).all()
    snap_u = r.u.copy()
    c.step(np.array([0.1, 0.0, 0.0, 0.0]))
    assert np.array_equal(r.u, snap_u)                     # a result is its own copy


def test_kernel_key_depends_on_the_layout_only(monkeypatch):
    """The kernel cache key takes the workspace layout from lpvcert.runtime.engine (its
    constants and layout functions), not the numpy engine's code."""
    from lpvcert.runtime import _numba as NB

    base = NB._layout_text(E)
    monkeypatch.setattr(E.NumpyEngine, "build", lambda self: None)     # the numpy engine edited
    monkeypatch.setattr(E, "rollout", lambda *a: None)
    assert NB._layout_text(E) == base
    monkeypatch.setattr(E, "F_U", E.F_U + 1)                            # an index moved
    assert NB._layout_text(E) != base
    monkeypatch.setattr(E, "F_U", E.F_U - 1)
    assert NB._layout_text(E) == base
    monkeypatch.setattr(E, "SC_SIZE", E.SC_SIZE + 1)
    assert NB._layout_text(E) != base
    monkeypatch.setattr(E, "SC_SIZE", E.SC_SIZE - 1)

    def _float_fields(N, n, m, nr):                                     # the field table changed
        return (("sc", (E.SC_SIZE,)),)

    monkeypatch.setattr(E, "_float_fields", _float_fields)
    assert NB._layout_text(E) != base
