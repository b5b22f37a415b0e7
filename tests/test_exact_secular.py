"""The compiled exact step's QP with the active terminal ellipsoid, solved by the secular equation
per working set (lpvcert.runtime._numba_exact.terminal_secular), against independent references.

References: a bisection on the multiplier mu over the condensed QP of
lpvcert.runtime.exact.ExactPrediction.qp (DAQP for the box QP of the Lagrangian at each mu,
tests/test_exact_riccati._reference_ellipsoid_qp), and the KKT conditions of the condensed QP
checked here from H, grad J, Gamma_N alone (box, complementarity t = r2, the bound multipliers'
signs).  The instances have bounds active at the solution and working sets that change between
mu = 0 and the optimal mu; some have a box and an ellipsoid that do not meet, which must be
reported as a failure.  Python backend of the generated code (no numba compilation).
"""
import numpy as np
import pytest

from lpvcert.runtime.exact import prediction_for

from test_exact_riccati import _free_adip, _instance, _reference_ellipsoid_qp


@pytest.fixture(scope="module")
def adip():
    return _free_adip()


def _active(v, lo, hi):
    return np.where(np.isclose(v, lo, rtol=0, atol=1e-9), -1, np.where(np.isclose(v, hi, rtol=0, atol=1e-9), 1, 0))


def _kkt_residual(H, grad, G, cN, W, r2, lo_b, hi_b, d, mu):
    """Largest violation of the KKT conditions of min 1/2 d'Hd + grad'd s.t. lo_b <= d <= hi_b,
    e'We <= r2 (e = cN + G d) at (d, mu), relative to the gradient's size."""
    e = cN + G @ d
    gl = H @ d + grad + 2.0 * mu * (G.T @ (W @ e))          # the Lagrangian's gradient
    sc = 1.0 + np.abs(H @ d).max() + np.abs(grad).max() + np.abs(2.0 * mu * (G.T @ (W @ e))).max()
    at_lo = np.isclose(d, lo_b, rtol=0, atol=1e-10)
    at_hi = np.isclose(d, hi_b, rtol=0, atol=1e-10)
    free = ~(at_lo | at_hi)
    r = [np.abs(gl[free]).max(initial=0.0) / sc,               # stationarity on the free inputs
         np.maximum(-gl[at_lo], 0.0).max(initial=0.0) / sc,    # multiplier >= 0 at a lower bound
         np.maximum(gl[at_hi], 0.0).max(initial=0.0) / sc,     # <= 0 at an upper bound
         max(np.max(lo_b - d), np.max(d - hi_b), 0.0),         # the box
         abs(float(e @ W @ e) / r2 - 1.0)]                     # complementarity (mu > 0)
    return max(r)


@pytest.mark.parametrize("hess", ["gauss-newton", "exact"])
def test_secular_path_equals_the_reference_with_changing_working_sets(adip, hess):
    """40 random instances (N = 3..10, bounds at 60-100 % of the largest input of the box QP's solution, the ellipsoid
    shrunk to 30-80 % of its t): the secular path alone (no regula falsi) gives the bisection
    reference's U and mu to 1e-8 and a KKT point of the condensed QP; bounds are active, the
    working set changes between mu = 0 and the optimum; instances where the box and the
    ellipsoid do not meet are reported as failures (status -1, no step)."""
    p = prediction_for(adip, "qlpv", "python")
    rng = np.random.default_rng(5)
    n = adip.n
    compared = changed = active = infeasible = 0
    for k in range(40):
        N = int(rng.integers(3, 11))
        x0, U, Q, R, P, xs, us = _instance(adip, rng, N)
        A = rng.normal(size=(n, n))
        W = A @ A.T + 0.5 * np.eye(n)
        q = p.qp(x0, 0.2 * U, Q, R, P, xs, us, hessian=hess)
        d_free = np.linalg.solve(q["H"], -(q["H"] @ (0.2 * U).ravel() + q["g"]))
        b = float(rng.uniform(0.6, 1.0) * np.abs(0.2 * U.ravel() + d_free).max())
        lb, ub = np.full(N, -b), np.full(N, b)
        U = np.clip(0.2 * U, -b, b)
        q = p.qp(x0, U, Q, R, P, xs, us, hessian=hess)
        grad = q["H"] @ U.ravel() + q["g"]
        G, cN = q["Gamma"][-n:], q["X"][-1] - xs
        lo_b, hi_b = lb - U.ravel(), ub - U.ravel()
        d0, _ = _reference_ellipsoid_qp(q["H"], grad, G, cN, W, np.inf, lo_b, hi_b)
        e0 = cN + G @ d0
        r2 = float(rng.uniform(0.3, 0.8)) * float(e0 @ W @ e0)
        d, mu_ref = _reference_ellipsoid_qp(q["H"], grad, G, cN, W, r2, lo_b, hi_b)
        info = {}
        dU, mu, used = p.terminal_direction(x0, U, Q, R, P, W, r2, xs, us, hessian=hess, lb=lb, ub=ub,
                                            method="secular", info=info)
        if used is not None and used != q["hessian"]:
            continue                                       # the box hid an indefinite direction: not comparable
        if d is None:                                      # the box and the ellipsoid do not meet
            assert dU is None and info["status"] == -1
            infeasible += 1
            continue
        assert dU is not None, info
        assert mu == pytest.approx(mu_ref, rel=1e-8) and mu > 0.0
        assert np.abs(dU.ravel() - d).max() <= 1e-8 * max(np.abs(d).max(), 1.0)
        assert _kkt_residual(q["H"], grad, G, cN, W, r2, lo_b, hi_b, dU.ravel(), mu) <= 1e-8
        compared += 1
        a0, a1 = _active(U.ravel() + d0, lb, ub), _active(U.ravel() + d, lb, ub)
        active += int(np.any(a1 != 0))
        changed += int(np.any(a0 != a1))
    assert compared >= 20 and active >= 10 and changed >= 8 and infeasible >= 2


def test_box_and_ellipsoid_that_do_not_meet_are_reported(adip):
    """Tight bounds around U = 0 and an ellipsoid far from every reachable x_N: the bisection
    reference finds no feasible multiplier, the secular path reports -1 (certified by the
    working set's limit as mu -> inf) and the compiled step's solver (with its fallback) no
    step, for both Hessians."""
    p = prediction_for(adip, "qlpv", "python")
    rng = np.random.default_rng(3)
    n, N = adip.n, 6
    x0, _, Q, R, P, xs, us = _instance(adip, rng, N)
    x0 = np.array([0.8, 0.0, 1.0, 0.0])
    U = np.zeros((N, 1))
    lb, ub = np.full(N, -0.02), np.full(N, 0.02)
    W = np.eye(n)
    for hess in ("gauss-newton", "exact"):
        q = p.qp(x0, U, Q, R, P, xs, us, hessian=hess)
        grad = q["H"] @ U.ravel() + q["g"]
        G, cN = q["Gamma"][-n:], q["X"][-1] - xs
        d0, _ = _reference_ellipsoid_qp(q["H"], grad, G, cN, W, np.inf, lb - U.ravel(), ub - U.ravel())
        e0 = cN + G @ d0
        r2 = 1e-3 * float(e0 @ W @ e0)
        d, _ = _reference_ellipsoid_qp(q["H"], grad, G, cN, W, r2, lb - U.ravel(), ub - U.ravel())
        assert d is None
        for method in ("secular", "auto"):
            info = {}
            dU, mu, used = p.terminal_direction(x0, U, Q, R, P, W, r2, xs, us, hessian=hess, lb=lb, ub=ub,
                                                method=method, info=info)
            assert dU is None and used is None and mu == 0.0
            assert info["status"] == (-1 if method == "secular" else 0)


def test_unbounded_ellipsoid_qp_is_one_secular_solve(adip):
    """Without bounds the working set is empty: the secular path solves the QP with one
    sensitivity pass (no box QP) and agrees with the regula falsi and the reference."""
    p = prediction_for(adip, "qlpv", "python")
    rng = np.random.default_rng(17)
    n = adip.n
    for _ in range(5):
        N = int(rng.integers(3, 9))
        x0, U, Q, R, P, xs, us = _instance(adip, rng, N)
        W = np.diag(rng.uniform(0.5, 5.0, n))
        q = p.qp(x0, U, Q, R, P, xs, us, hessian="gauss-newton")
        grad = q["H"] @ U.ravel() + q["g"]
        G, cN = q["Gamma"][-n:], q["X"][-1] - xs
        e0 = cN - G @ np.linalg.solve(q["H"], grad)
        r2 = 0.2 * float(e0 @ W @ e0)
        d, mu_ref = _reference_ellipsoid_qp(q["H"], grad, G, cN, W, r2, np.full(N, -np.inf), np.full(N, np.inf))
        info = {}
        dU, mu, _ = p.terminal_direction(x0, U, Q, R, P, W, r2, xs, us, hessian="gauss-newton", method="secular",
                                         info=info)
        dR, muR, _ = p.terminal_direction(x0, U, Q, R, P, W, r2, xs, us, hessian="gauss-newton",
                                          method="regula-falsi")
        assert info == {"status": 1, "factorizations": 1}
        assert mu == pytest.approx(mu_ref, rel=1e-8) and muR == pytest.approx(mu_ref, rel=1e-8)
        assert np.abs(dU.ravel() - d).max() <= 1e-8 * max(np.abs(d).max(), 1.0)
        assert np.abs(dR.ravel() - d).max() <= 1e-8 * max(np.abs(d).max(), 1.0)


def test_method_is_checked(adip):
    from lpvcert.runtime.controller import ControllerError

    p = prediction_for(adip, "qlpv", "python")
    x0, U = np.array([0.5, 0.0, 0.0, 0.0]), np.zeros((4, 1))
    with pytest.raises(ControllerError, match="method must be"):
        p.terminal_direction(x0, U, adip.Q, adip.R, adip.Q, np.eye(4), 1e-6, method="bisection")


def test_guessed_working_set_gives_the_reference(adip):
    """The compiled step's warm start (the previous solution's working set tried first): with
    the optimum's own working set as the guess, where it is also the box QP's at mu = 0, the QP
    is solved by one sensitivity pass; with any guess the result is the reference's (U and mu to
    1e-8), and when the ellipsoid is not active at the box QP's solution (r2 above its t) the
    box QP's solution is returned (status 2, mu = 0), for both Hessians."""
    p = prediction_for(adip, "qlpv", "python")
    rng = np.random.default_rng(29)
    n = adip.n
    exact_guess = random_guess = inactive = 0
    for k in range(24):
        hess = ("gauss-newton", "exact")[k % 2]
        N = int(rng.integers(3, 9))
        x0, U, Q, R, P, xs, us = _instance(adip, rng, N)
        A = rng.normal(size=(n, n))
        W = A @ A.T + 0.5 * np.eye(n)
        q = p.qp(x0, 0.2 * U, Q, R, P, xs, us, hessian=hess)
        d_free = np.linalg.solve(q["H"], -(q["H"] @ (0.2 * U).ravel() + q["g"]))
        b = float(rng.uniform(0.6, 1.0) * np.abs(0.2 * U.ravel() + d_free).max())
        lb, ub = np.full(N, -b), np.full(N, b)
        U = np.clip(0.2 * U, -b, b)
        q = p.qp(x0, U, Q, R, P, xs, us, hessian=hess)
        grad = q["H"] @ U.ravel() + q["g"]
        G, cN = q["Gamma"][-n:], q["X"][-1] - xs
        lo_b, hi_b = lb - U.ravel(), ub - U.ravel()
        d0, _ = _reference_ellipsoid_qp(q["H"], grad, G, cN, W, np.inf, lo_b, hi_b)
        e0 = cN + G @ d0
        t0 = float(e0 @ W @ e0)
        if k % 3 == 2:                                     # inactive: the box QP's x_N inside t <= 1 and r2
            sc = 1.0 / (1.2 * t0)
            d, mu_ref, r2 = d0, 0.0, 0.9
        else:
            sc = 1.0
            r2 = float(rng.uniform(0.3, 0.8)) * t0
            d, mu_ref = _reference_ellipsoid_qp(q["H"], grad, G, cN, W, r2, lo_b, hi_b)
        if d is None:
            continue
        Ws = sc * W
        rand = rng.integers(-1, 2, (N, 1))
        for guess in (_active(U.ravel() + d, lb, ub).reshape(N, 1), rand):
            info = {}
            dU, mu, used = p.terminal_direction(x0, U, Q, R, P, Ws, r2, xs, us, hessian=hess, lb=lb, ub=ub,
                                                method="secular", info=info, guess=guess)
            if used != q["hessian"]:
                continue
            assert dU is not None, info
            assert np.abs(dU.ravel() - d).max() <= 1e-8 * max(np.abs(d).max(), 1.0)
            if mu_ref == 0.0:
                assert info["status"] == 2 and mu == 0.0
                inactive += 1
            else:
                assert info["status"] == 1 and mu == pytest.approx(mu_ref, rel=1e-8)
                if guess is rand:
                    random_guess += 1
                elif np.array_equal(guess.ravel(), _active(U.ravel() + d0, lb, ub)):
                    assert info["factorizations"] == 1        # the optimum's and the box QP's: no box QP
                    exact_guess += 1
    assert exact_guess >= 4 and random_guess >= 8 and inactive >= 4


def test_closed_loop_with_the_ellipsoid_active_uses_the_secular_path():
    """The certified ADIP (|tau| <= 0.5), N = 40, Gauss-Newton, 2 iterations, from
    x0 = (0.9, 0, 0, 0): the ellipsoid is active on the first four steps (working sets that
    change along mu and between iterations, the previous one tried first); the one-call step
    solves every terminal-set QP by the secular path (no regula falsi, no hand-back) and gives
    the condensed path's inputs (the runtime's exact terminal-set solve on the condensed QP) to
    1e-8, with the same multiplier."""
    from conftest import EXAMPLES

    from lpvcert.runtime import engine as E
    from lpvcert.runtime import load_verified
    from lpvcert.runtime.exact import ExactController

    v = load_verified(EXAMPLES.parent / "certificates" / "adip.corollary-3.1.constant.json", prove=False)
    cs = {st: ExactController(v.model, 40, certificate=v, tol=1e-8, iterations=2, kkt_tol=1e-6,
                              hessian="gauss-newton", step=st, backend="python") for st in ("riccati", "condensed")}
    x = np.array([0.9, 0.0, 0.0, 0.0])
    changed = 0
    for k in range(4):
        a, b = cs["riccati"].step(x), cs["condensed"].step(x)
        assert not a.flag and not b.flag
        assert a.terminal_active and b.terminal_active
        assert np.abs(a.U - b.U).max() <= 1e-8
        assert cs["riccati"].ws.sc[E.SC_MU] == pytest.approx(cs["condensed"].ws.sc[E.SC_MU], rel=1e-6)
        changed += int(cs["riccati"].ws.iv[E.IV_TERM_ITERS] > 2)    # more than one pass per iteration
        x = v.model.plant_step(x, a.u, substeps=10, use_nonlinear=True)
    assert cs["riccati"].engine.handbacks == 0 and cs["riccati"].engine.terminal_fallbacks == 0
    assert changed >= 1
