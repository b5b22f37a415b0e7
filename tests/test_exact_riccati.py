"""The compiled exact-qLMPC step (lpvcert.runtime._numba_exact) against the condensed path.

The Riccati recursion must give the same SQP step as the condensed QP of
lpvcert.runtime.exact (dU = -H^-1 grad J, H the N m x N m Hessian of ExactPrediction.qp), with
the Gauss-Newton and the exact (Newton) Hessian, and fall back to Gauss-Newton exactly when
the condensed Newton Hessian is not positive definite; the vector-Horner point function must
reproduce the generated matrix-Horner Jacobians; the whole compiled step must run the same
closed loop as the condensed iterations (with input bounds: its active-set box QP on the
recursion against DAQP; with the terminal ellipsoid active: its multiplier search on the
recursion against the condensed path's exact terminal-set solve and a bisection reference).  Python backend of the generated code (no numba compilation).
"""
import tomllib

import numpy as np
import pytest

from lpvcert.model import load_model, model_from_dict
from lpvcert.runtime.exact import ExactController, prediction_for

from conftest import EXAMPLES


def _free_adip():
    with open(EXAMPLES / "adip.toml", "rb") as fh:
        spec = tomllib.load(fh)
    spec.pop("input_bounds")
    return model_from_dict(spec)


@pytest.fixture(scope="module")
def adip():
    return _free_adip()


@pytest.fixture(scope="module")
def ex32():
    return load_model(EXAMPLES / "example_3_2.toml")


def _instance(model, rng, N):
    n, m = model.n, model.m
    scale = np.array([1.0, 1.0, 3.0, 3.0]) if n == 4 else np.full(n, 0.2)
    x0 = rng.uniform(-1.0, 1.0, n) * scale
    U = rng.normal(size=(N, m)) * (1.0 if n == 4 else 0.1)
    R = model.R * rng.uniform(0.01, 1.0)
    P = model.Q * rng.uniform(1.0, 100.0)
    xs = 0.1 * rng.normal(size=n)
    us = 0.01 * rng.normal(size=m)
    return x0, U, model.Q, R, P, xs, us


@pytest.mark.parametrize("name,source", [("adip", "qlpv"), ("adip", "nonlinear"), ("ex32", "qlpv")])
def test_riccati_step_equals_condensed_qp_step(name, source, request):
    """30 random instances each: the Riccati step equals -H^-1 grad J of the condensed QP to 1e-9
    (relative), for both Hessians; the Newton Hessian is used exactly when the condensed one is
    positive definite (both kinds of instance occur)."""
    model = request.getfixturevalue(name)
    p = prediction_for(model, source, "python")
    rng = np.random.default_rng(11)
    kinds = set()
    for _ in range(30):
        N = int(rng.integers(1, 9))
        x0, U, Q, R, P, xs, us = _instance(model, rng, N)
        for hess in ("gauss-newton", "exact"):
            q = p.qp(x0, U, Q, R, P, xs, us, hessian=hess)
            grad = q["H"] @ U.ravel() + q["g"]                 # = grad J(U) (the condensed model)
            d = np.linalg.solve(q["H"], -grad)
            dU, g2, used = p.sqp_direction(x0, U, Q, R, P, xs, us, hessian=hess)
            assert used == q["hessian"]
            kinds.add(used)
            assert np.abs(g2.ravel() - grad).max() <= 1e-9 * np.abs(grad).max()
            assert np.abs(dU.ravel() - d).max() <= 1e-9 * max(np.abs(d).max(), 1e-12)
    if name == "adip" and source == "qlpv":
        assert kinds == {"exact", "gauss-newton"}           # the fallback was exercised


@pytest.mark.parametrize("name,source", [("adip", "qlpv"), ("adip", "nonlinear")])
def test_box_riccati_equals_daqp_on_the_condensed_box_qp(name, source, request):
    """40 random instances with input bounds (some inputs starting on a bound): the active-set
    Riccati solution of the box QP equals DAQP's solution of the condensed box QP
    min 1/2 d'Hd + grad'd, lb - U <= d <= ub - U, to 1e-9, with bounds active."""
    from lpvcert.runtime.qp import BoxQP

    model = request.getfixturevalue(name)
    p = prediction_for(model, source, "python")
    rng = np.random.default_rng(7)
    active = compared = 0
    for _ in range(40):
        N = int(rng.integers(2, 10))
        x0, _, Q, R, P, xs, us = _instance(model, rng, N)
        b = rng.uniform(0.05, 0.5)
        U = rng.uniform(-b, b, (N, 1))
        U[rng.random(N) < 0.3] = b
        lb, ub = np.full(N, -b), np.full(N, b)
        for hess in ("gauss-newton", "exact"):
            q = p.qp(x0, U, Q, R, P, xs, us, hessian=hess)
            dU, _, used = p.sqp_direction(x0, U, Q, R, P, xs, us, hessian=hess, lb=lb, ub=ub)
            if used != q["hessian"]:       # the box may hide an indefinite direction: not comparable
                continue
            d, status = BoxQP(N, lb - U.ravel(), ub - U.ravel()).solve(q["H"], q["H"] @ U.ravel() + q["g"], None, None)
            assert d is not None, status
            assert np.abs(dU.ravel() - d).max() <= 1e-9 * max(np.abs(d).max(), 1e-12)
            compared += 1
            active += int(np.sum(np.isclose(U.ravel() + d, lb, rtol=0, atol=1e-12)
                                 | np.isclose(U.ravel() + d, ub, rtol=0, atol=1e-12)))
    assert compared >= 40 and active >= 40


def _reference_ellipsoid_qp(H, grad, G, cN, W, r2, lo_b, hi_b):
    """min 1/2 d'Hd + grad'd s.t. lo_b <= d <= hi_b, (cN + G d)' W (cN + G d) <= r2, by bisection
    on the multiplier mu (the Lagrangian's box QP by DAQP); None when not feasible."""
    from lpvcert.runtime.qp import BoxQP

    box = BoxQP(H.shape[0], lo_b, hi_b) if np.isfinite(lo_b).any() else None
    K, kc = G.T @ W @ G, G.T @ W @ cN

    def solve(mu):
        Hm, gm = H + 2.0 * mu * K, grad + 2.0 * mu * kc
        d = np.linalg.solve(Hm, -gm) if box is None else box.solve(Hm, gm, None, None)[0]
        e = cN + G @ d
        return d, float(e @ W @ e)

    d, t = solve(0.0)
    if t <= r2:
        return d, 0.0
    lo, hi = 0.0, 1.0
    while solve(hi)[1] > r2:
        lo, hi = hi, 10.0 * hi
        if hi > 1e12:
            return None, None
    while hi - lo > 1e-15 * hi:
        mid = 0.5 * (lo + hi)
        if solve(mid)[1] > r2:
            lo = mid
        else:
            hi = mid
    return solve(hi)[0], hi


@pytest.mark.parametrize("hess", ["gauss-newton", "exact"])
def test_terminal_riccati_equals_the_reference_ellipsoid_qp(adip, hess):
    """30 random instances, half with input bounds: the compiled step's QP with the active
    terminal ellipsoid (multiplier search on the Riccati recursion) equals a bisection on the
    multiplier over the condensed QP (DAQP for the box) to 1e-8, multiplier included."""
    p = prediction_for(adip, "qlpv", "python")
    rng = np.random.default_rng(23)
    n = adip.n
    compared = bounded = 0
    for k in range(30):
        N = int(rng.integers(3, 9))
        x0, U, Q, R, P, xs, us = _instance(adip, rng, N)
        U = 0.2 * U
        A = rng.normal(size=(n, n))
        W = A @ A.T + 0.5 * np.eye(n)
        q = p.qp(x0, U, Q, R, P, xs, us, hessian=hess)
        grad = q["H"] @ U.ravel() + q["g"]
        G, cN = q["Gamma"][-n:], q["X"][-1] - xs
        if k % 2:
            b = float(rng.uniform(0.3, 2.0))
            lb, ub = np.full(N, -b), np.full(N, b)
            U = np.clip(U, -b, b)
            q = p.qp(x0, U, Q, R, P, xs, us, hessian=hess)
            grad = q["H"] @ U.ravel() + q["g"]
            G, cN = q["Gamma"][-n:], q["X"][-1] - xs
        else:
            lb = ub = None
        lo_b = np.full(N, -np.inf) if lb is None else lb - U.ravel()
        hi_b = np.full(N, np.inf) if ub is None else ub - U.ravel()
        d0, _ = _reference_ellipsoid_qp(q["H"], grad, G, cN, W, np.inf, lo_b, hi_b)
        e0 = cN + G @ d0
        r2 = 0.3 * float(e0 @ W @ e0)                       # the ellipsoid is active
        d, mu_ref = _reference_ellipsoid_qp(q["H"], grad, G, cN, W, r2, lo_b, hi_b)
        if d is None:
            continue                                       # the box and the ellipsoid do not meet
        dU, mu, used = p.terminal_direction(x0, U, Q, R, P, W, r2, xs, us, hessian=hess, lb=lb, ub=ub)
        if used != q["hessian"]:
            continue
        assert dU is not None
        assert mu == pytest.approx(mu_ref, rel=1e-8) and mu > 0.0
        assert np.abs(dU.ravel() - d).max() <= 1e-8 * max(np.abs(d).max(), 1.0)
        e = cN + G @ dU.ravel()
        assert e @ W @ e <= r2 * (1.0 + 1e-9)
        compared += 1
        bounded += lb is not None and bool(np.any(np.isclose(U.ravel() + d, lb) | np.isclose(U.ravel() + d, ub)))
    assert compared >= 20 and bounded >= 3


@pytest.mark.parametrize("name", ["adip", "ex32"])
def test_vector_horner_jacobians_equal_the_matrix_recursion(name, request):
    model = request.getfixturevalue(name)
    p = prediction_for(model, "qlpv", "python")
    rng = np.random.default_rng(2)
    x0, U, Q, R, P, xs, us = _instance(model, rng, 7)
    X, Jx, Ju = p.jacobians(x0, U)
    X2, Jx2, Ju2, J = p.rollout_jac(x0, U, Q, R, P, xs, us)
    assert np.abs(X2 - X).max() <= 1e-12 * max(1.0, np.abs(X).max())
    assert np.abs(Jx2 - Jx).max() <= 1e-12 * max(1.0, np.abs(Jx).max())
    assert np.abs(Ju2 - Ju).max() <= 1e-12 * max(1.0, np.abs(Ju).max())
    assert J == pytest.approx(p.cost(x0, U, Q, R, P, xs, us), rel=1e-13)


def _loop(ctrl, model, x0, steps):
    x, out = np.asarray(x0, float), []
    for _ in range(steps):
        r = ctrl.step(x)
        out.append(r)
        x = model.plant_step(x, r.u, substeps=10, use_nonlinear=True)
    return out


@pytest.mark.parametrize("hessian", ["exact", "gauss-newton"])
def test_compiled_step_runs_the_condensed_closed_loop(adip, hessian):
    """Unconstrained ADIP swing, N = 10, converged: the one-call step and the condensed path
    give the same inputs, costs and monitors; the converged steps are KKT points."""
    P = 10.0 * adip.Q
    runs = {}
    for step in ("riccati", "condensed"):
        c = ExactController.uncertified(adip, 10, iterations=60, tol=1e-11, P=P, hessian=hessian, step=step,
                                        backend="python")
        runs[step] = _loop(c, adip, [np.pi / 3, 0.0, 0.0, 0.0], 6)
        if step == "riccati":
            assert c.engine.handbacks == 0
    for a, b in zip(runs["riccati"], runs["condensed"]):
        assert not a.flag and not b.flag
        assert np.abs(a.U - b.U).max() <= 1e-8 * max(1.0, np.abs(b.U).max())
        assert a.cost == pytest.approx(b.cost, rel=1e-10)
        assert a.stage_cost == pytest.approx(b.stage_cost, rel=1e-10)
        assert np.abs(a.rho_N - b.rho_N).max() <= 1e-8
        assert (a.rho_in_P, a.rho_outside_count, a.rho_first_outside) == \
            (b.rho_in_P, b.rho_outside_count, b.rho_first_outside)
        assert a.cost_decrease_ok == b.cost_decrease_ok
        if a.mismatch is not None:
            assert a.mismatch == pytest.approx(b.mismatch, rel=1e-6, abs=1e-12)
        assert a.kkt_residual <= 1e-7 * max(1.0, a.cost)


def test_active_bounds_compiled_box_qp_runs_the_condensed_closed_loop(ex32):
    """Example 3.2 with |u| <= 0.1 binding, converged: the compiled step's box QP (active set on
    the Riccati recursion) and the condensed path with DAQP give the same closed loop, within
    the bounds, at KKT points of the box-constrained NMPC problem."""
    runs, ctrls = {}, {}
    for step in ("riccati", "condensed"):
        c = ExactController.uncertified(ex32, 10, iterations=40, tol=1e-12, P=ex32.Q, step=step, backend="python",
                                        kkt_tol=1e-10)
        runs[step] = _loop(c, ex32, [0.2, 0.2], 5)
        ctrls[step] = c
    assert ctrls["riccati"].engine.handbacks == 0
    assert sum(int(np.isclose(np.abs(r.U), 0.1).sum()) for r in runs["riccati"]) >= 3
    for a, b in zip(runs["riccati"], runs["condensed"]):
        assert not a.flag
        assert np.abs(a.U - b.U).max() <= 1e-7
        assert np.all(np.abs(a.U) <= 0.1 + 1e-12)
        assert a.kkt_residual <= 1e-9


def test_certified_exact_controller_keeps_the_terminal_set(ex32):
    """With a verified certificate the compiled step keeps the certificate's terminal weight and
    set: steps whose linearized x_N stays in the set run compiled (bounds binding or not); both
    end in the terminal set within the bounds."""
    from lpvcert.runtime import load_verified

    verified = load_verified(EXAMPLES.parent / "certificates" / "example_3_2.corollary-3.1.json", prove=False)
    c = ExactController(verified.model, 8, certificate=verified, iterations=20, backend="python")
    assert c.certified and c.use_terminal_set and c.engine.riccati
    for x, back in (([0.01, 0.0], 0), ([0.2, 0.2], 0)):        # inside the box / a bound binds
        c.reset()
        h = c.engine.handbacks
        r = c.step(np.array(x))
        assert c.engine.handbacks - h == back
        assert not r.flag and r.terminal_ok
        assert np.all(r.U >= c.lb.reshape(r.U.shape) - 1e-12) and np.all(r.U <= c.ub.reshape(r.U.shape) + 1e-12)


@pytest.mark.parametrize("hessian", ["gauss-newton", "exact"])
def test_active_terminal_ellipsoid_stays_compiled(hessian):
    """The certified ADIP (|tau| <= 0.5), N = 40, 2 iterations, from x0 = (0.7, 0, 0, 0): the
    first three steps end on the terminal ellipsoid; the one-call step solves them itself (no
    hand-back) and gives the condensed path's inputs (runtime exact terminal-set solve) to 1e-8,
    the same multiplier and terminal value."""
    from lpvcert.runtime import engine as E
    from lpvcert.runtime import load_verified

    v = load_verified(EXAMPLES.parent / "certificates" / "adip.corollary-3.1.constant.json", prove=False)
    cs = {st: ExactController(v.model, 40, certificate=v, tol=1e-8, iterations=2, kkt_tol=1e-6, hessian=hessian,
                              step=st, backend="python") for st in ("riccati", "condensed")}
    x = np.array([0.7, 0.0, 0.0, 0.0])
    for k in range(3):
        a, b = cs["riccati"].step(x), cs["condensed"].step(x)
        assert not a.flag and not b.flag
        assert a.terminal_active and b.terminal_active
        assert np.abs(a.U - b.U).max() <= 1e-8
        assert cs["riccati"].ws.sc[E.SC_MU] == pytest.approx(cs["condensed"].ws.sc[E.SC_MU], rel=1e-6)
        assert cs["riccati"].ws.sc[E.SC_MU] > 0.0
        assert a.terminal_value == pytest.approx(b.terminal_value, rel=1e-8)
        x = v.model.plant_step(x, a.u, substeps=10, use_nonlinear=True)
    assert cs["riccati"].engine.handbacks == 0


def test_step_option_is_checked(adip):
    from lpvcert.runtime.controller import ControllerError

    with pytest.raises(ControllerError, match="step must be"):
        ExactController.uncertified(adip, 5, step="dense", backend="python")


def test_compiled_step_never_raises_on_hostile_states():
    """The one-call step with input bounds (the ADIP's |tau| <= 0.5): huge, infinite and nan
    states give a finite input within the bounds (flagged when the step failed), and a normal
    state afterwards a normal step."""
    model = load_model(EXAMPLES / "adip.toml")
    c = ExactController.uncertified(model, 8, iterations=5, backend="python")
    assert c.engine.riccati
    for x in ([1e300, 0, 0, 0], [1e8, 1, 1, 1], [np.inf, 0, 0, 0], [np.nan] * 4, [-1e3, 5, 5, 5]):
        with np.errstate(all="ignore"):
            r = c.step(np.array(x, float))
        assert np.isfinite(r.u).all() and np.all(np.abs(r.u) <= 0.5)
    c.reset()
    r = c.step(np.array([0.3, 0.0, 0.0, 0.0]))
    assert not r.flag and abs(r.u[0]) < 0.5 and r.kkt_residual < 1e-3
