"""Exact qLMPC iterations (lpvcert.runtime.exact) and the KKT monitor (lpvcert.runtime.kkt).

Every number is checked against an independent computation: central finite differences of
the prediction map, of J and of grad J; the vectorized numpy implementation of the Jacobians
against the generated scalar code; CasADi/IPOPT on the same discrete problem (its model built
here from the sympy expressions, its derivatives by CasADi's AD).  The python backend of the
generated code is used (no numba compilation in the tests).
"""
import tomllib

import numpy as np
import pytest

from lpvcert.model import load_model, model_from_dict
from lpvcert.runtime import Controller, simulate
from lpvcert.runtime.exact import ExactController, prediction_for
from lpvcert.runtime.kkt import VectorizedPrediction, gradient, kkt_residual

from conftest import EXAMPLES


@pytest.fixture(scope="module")
def adip():
    return load_model(EXAMPLES / "adip.toml")


@pytest.fixture(scope="module")
def ex32():
    return load_model(EXAMPLES / "example_3_2.toml")


def _fd_jac(f, z, h=1e-6):
    cols = []
    for k in range(len(z)):
        e = np.zeros(len(z))
        e[k] = h
        cols.append((f(z + e) - f(z - e)) / (2 * h))
    return np.array(cols).T


@pytest.mark.parametrize("name,source", [("adip", "qlpv"), ("ex32", "qlpv"), ("adip", "nonlinear"),
                                         ("ex32", "nonlinear")])
def test_jacobians_match_central_differences(name, source, request):
    m = request.getfixturevalue(name)
    p = prediction_for(m, source, "python")
    rng = np.random.default_rng(3)
    x0 = rng.uniform(-0.15, 0.15, m.n) if name == "ex32" else np.array([0.9, -0.3, 0.6, -0.4])
    U = rng.uniform(-0.3, 0.3, (4, m.m))
    X, Jx, Ju = p.jacobians(x0, U)
    Xa = np.vstack([x0, X[:-1]])
    for i in range(4):
        fx = _fd_jac(lambda x: p.f(x, U[i]), Xa[i])
        fu = _fd_jac(lambda u: p.f(Xa[i], u), U[i])
        assert np.abs(fx - Jx[i]).max() <= 1e-6 * max(1.0, np.abs(Jx[i]).max())
        assert np.abs(fu - Ju[i]).max() <= 1e-6 * max(1e-3, np.abs(Ju[i]).max())
    if source == "qlpv":
        # the map is the runtime's own prediction model: A(rho(x,u)) x + B(rho(x,u)) u (3.25)
        from lpvcert.runtime.kernel import ModelKernel
        k = ModelKernel(m)
        A, B = k.AB(k.schedule(Xa, U))
        assert np.abs(np.einsum("kij,kj->ki", A, Xa) + np.einsum("kij,kj->ki", B, U) - X).max() <= 1e-12
        # an independent implementation (vectorized numpy, lambdified sympy derivatives)
        Xv, Jxv, Juv = VectorizedPrediction(m).jacobians(x0, U)
        assert np.abs(Xv - X).max() <= 1e-12 and np.abs(Jxv - Jx).max() <= 1e-10 and np.abs(Juv - Ju).max() <= 1e-10


def test_gradient_and_exact_hessian_match_finite_differences(adip):
    p = prediction_for(adip, "qlpv", "python")
    v = VectorizedPrediction(adip)
    x0 = np.array([np.pi / 3, 0.2, 0.3, -0.5])
    U = 0.3 * np.random.default_rng(1).normal(size=(6, 1))
    Q, R, P = adip.Q, adip.R, 3.0 * adip.Q
    E = np.eye(6)[:, :, None]
    h = 1e-6
    g, _ = gradient(v, x0, U, Q, R, P)
    gfd = np.array([(p.cost(x0, U + h * E[i], Q, R, P) - p.cost(x0, U - h * E[i], Q, R, P)) / (2 * h) for i in range(6)])
    assert np.abs(gfd - g).max() <= 1e-6 * np.abs(g).max()
    q = p.qp(x0, U, Q, R, P, hessian="exact")
    assert q["hessian"] == "exact"
    Hfd = np.array([(gradient(v, x0, U + h * E[i], Q, R, P)[0] - gradient(v, x0, U - h * E[i], Q, R, P)[0]) / (2 * h)
                    for i in range(6)])
    assert np.abs(Hfd - q["H"]).max() <= 1e-6 * np.abs(Hfd).max()
    # the QP model at U: value J(U), gradient grad J(U) (Gauss-Newton and exact Hessian alike)
    for hess in ("exact", "gauss-newton"):
        q = p.qp(x0, U, Q, R, P, hessian=hess)
        Uf = U.ravel()
        assert abs(0.5 * Uf @ q["H"] @ Uf + q["g"] @ Uf + q["c"] - p.cost(x0, U, Q, R, P)) <= 1e-9 * p.cost(x0, U, Q, R, P)
        assert np.abs(q["H"] @ Uf + q["g"] - g).max() <= 1e-8 * np.abs(g).max()


# ------------------------------------------------------------------ CasADi/IPOPT on the same problem
def _casadi_map(model):
    """x+ = A(rho(x,u)) x + B(rho(x,u)) u from the sympy expressions, by CasADi (independent of
    the generated code); Taylor discretization for continuous time."""
    ca = pytest.importorskip("casadi")
    import sympy as sp

    x = ca.SX.sym("x", model.n)
    u = ca.SX.sym("u", model.m)

    def conv(e, sub):
        if e in sub:
            return sub[e]
        if e.is_Number or e in (sp.pi, sp.E):
            return float(e)
        args = [conv(a, sub) for a in e.args]
        if e.is_Add:
            return sum(args[1:], args[0])
        if e.is_Mul:
            out = args[0]
            for a in args[1:]:
                out = out * a
            return out
        if e.is_Pow:
            return args[0] ** args[1]
        if isinstance(e, sp.sinc):
            z = args[0]
            zs = ca.if_else(ca.fabs(z) < 1e-6, 1.0, z)
            return ca.if_else(ca.fabs(z) < 1e-6, 1 - z ** 2 / 6, ca.sin(zs) / zs)
        return {sp.sin: ca.sin, sp.cos: ca.cos, sp.exp: ca.exp, sp.tanh: ca.tanh}[e.func](*args)

    xu = {**{s: x[i] for i, s in enumerate(model.x_symbols)}, **{s: u[i] for i, s in enumerate(model.u_symbols)}}
    rho = {s: conv(sp.sympify(e), xu) for s, e in zip(model.rho_symbols, model.scheduling)}
    n, m = model.n, model.m
    A = ca.SX(n, n)
    B = ca.SX(n, m)
    for i in range(n):
        for j in range(n):
            A[i, j] = conv(sp.sympify(model.A_expr[i * n + j]), rho)
        for j in range(m):
            B[i, j] = conv(sp.sympify(model.B_expr[i * m + j]), rho)
    if model.time == "continuous":
        k, T = int(model.discretization.get("order", 4)), model.Ts
        term, Ad, Bd = ca.SX.eye(n), ca.SX.eye(n), ca.SX.zeros(n, m)
        for i in range(1, k + 1):                     # sum (T A)^i / i!,  sum T^i A^(i-1) B / i!
            Bd = Bd + (T / i) * ca.mtimes(term, B)
            term = (T / i) * ca.mtimes(term, A)
            Ad = Ad + term
        A, B = Ad, Bd
    return ca.Function("f", [x, u], [ca.mtimes(A, x) + ca.mtimes(B, u)])


def _ipopt(model, x0, N, P, lb, ub, U0, tol=1e-13):
    import casadi as ca

    f = _casadi_map(model)
    n, m = model.n, model.m
    U = ca.SX.sym("U", m, N)
    J, x = 0, ca.DM(x0)
    Q, R = ca.DM(model.Q), ca.DM(model.R)
    for i in range(N):                                # single shooting: J(U) of (A.1) itself
        J += ca.mtimes([x.T, Q, x]) + ca.mtimes([U[:, i].T, R, U[:, i]])
        x = f(x, U[:, i])
    J += ca.mtimes([x.T, ca.DM(P), x])
    S = ca.nlpsol("s", "ipopt", {"x": ca.vec(U), "f": J},
                  {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes", "tol": tol}})
    sol = S(x0=np.asarray(U0, float).ravel(), lbx=lb, ubx=ub)
    assert S.stats()["success"]
    return np.asarray(sol["x"]).reshape(N, m)


def test_exact_open_loop_equals_ipopt_and_is_a_kkt_point(ex32):
    """Example 3.2, N = 10, input bounds |u| <= 0.1 active: the converged exact iteration (box
    QP by the runtime, exact Hessian) equals IPOPT's solution of the same discrete NMPC problem,
    its KKT residual is < 1e-8; the standard qLMPC's fixed point is farther from both."""
    N, x0 = 10, np.array([0.2, 0.2])
    P = ex32.Q
    ctrl = ExactController.uncertified(ex32, N, iterations=50, tol=1e-13, P=P, backend="python")
    r = ctrl.step(x0)
    assert not r.flag
    assert r.kkt_residual < 1e-8
    lb, ub = ctrl.lb, ctrl.ub
    assert np.any(np.isclose(r.U.ravel(), lb)) or np.any(np.isclose(r.U.ravel(), ub))    # the box binds
    Ui = _ipopt(ex32, x0, N, P, lb, ub, r.U * 0.0)
    assert np.abs(r.U - Ui).max() <= 1e-6
    std = Controller.uncertified(ex32, N, iterations=200, tol=1e-14, P=P, backend="numpy")
    rs = std.step(x0)
    assert rs.delta <= 1e-12                          # converged: its fixed point
    assert rs.kkt_residual > 1e-5 and rs.kkt_residual > 1e3 * max(r.kkt_residual, 1e-12)
    assert np.abs(rs.U - Ui).max() > 1e2 * np.abs(r.U - Ui).max()
    # the monitor is the projected gradient of (A.1): recomputed here from a fresh prediction
    v = VectorizedPrediction(ex32)
    assert rs.kkt_residual == pytest.approx(kkt_residual(v, x0, rs.U, ex32.Q, ex32.R, P, lb, ub), rel=1e-9)


def test_unconstrained_adip_exact_equals_ipopt(adip):
    """ADIP without input bounds (the benchmark's problem, N = 12): the compiled-loop path
    (Newton-SQP, no QP solver) agrees with IPOPT to 1e-6 and is a KKT point; Gauss-Newton
    converges to the same point."""
    with open(EXAMPLES / "adip.toml", "rb") as fh:
        spec = tomllib.load(fh)
    spec.pop("input_bounds")
    m = model_from_dict(spec)
    N, x0, P = 12, np.array([np.pi / 3, 0.0, 0.0, 0.0]), 10.0 * m.Q
    ctrl = ExactController.uncertified(m, N, iterations=100, tol=1e-12, P=P, backend="python")
    r = ctrl.step(x0)
    assert not r.flag and r.kkt_residual < 1e-8 * max(1.0, r.cost)
    Ui = _ipopt(m, x0, N, P, np.full(N, -np.inf), np.full(N, np.inf), 0.0 * r.U, tol=1e-10)
    assert np.abs(r.U - Ui).max() <= 1e-6
    U2, _, info = ctrl.prediction.solve(x0, r.U * 0.9, m.Q, m.R, P, maxit=300, tol=1e-12, hessian="gauss-newton")
    assert np.abs(U2 - Ui).max() <= 1e-6
    assert "prediction: exact qLMPC" in ctrl.status["message"] and ctrl.status["certified"] is False


def test_kkt_monitor_in_run_files(ex32):
    ctrl = Controller.uncertified(ex32, 8, iterations=3, backend="numpy")
    run = simulate(ctrl, [0.15, -0.1], 4)
    k = run["monitors"]["kkt_residual"]
    assert len(k) == 4 and all(isinstance(v, float) and v >= 0 for v in k)


def test_exact_controller_with_certificate_keeps_its_terminal_ingredients(ex32):
    from lpvcert.runtime import load_verified

    verified = load_verified(EXAMPLES.parent / "certificates" / "example_3_2.corollary-3.1.json", prove=False)
    c = ExactController(verified.model, 8, certificate=verified, iterations=20, backend="python")
    ref = Controller.from_certificate(verified, horizon=8, backend="numpy")
    assert np.array_equal(c.ws.P, ref.ws.P) and np.array_equal(c.ws.W, ref.ws.W) and c.use_terminal_set
    st = c.status
    assert st["certified"] and "prediction: exact qLMPC" in st["message"] and st["prediction"] == "exact-qlpv"
    r = c.step(np.array([0.1, -0.05]))
    assert not r.flag and r.terminal_ok
