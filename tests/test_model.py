"""Model layer: safe parsing, vectorized evaluation, discretization, embedding check."""
import numpy as np
import pytest
import sympy as sp

from lpvcert.model import ExpressionError, ModelError, discretize, load_model, parse_expression, ss_model
from lpvcert.model.expr import MatrixFunction


def test_parser_builds_sympy_without_eval():
    x = sp.Symbol("x")
    e = parse_expression("4/3 + 0.2*x**2 - sinc(x) + pi", {"x": x})
    assert sp.simplify(e - (sp.Rational(4, 3) + sp.Float(0.2) * x ** 2 - sp.sinc(x) + sp.pi)) == 0


@pytest.mark.parametrize("text", [
    "__import__('os').system('true')", "x.__class__", "(lambda: 1)()", "[1, 2]", "x[0]",
    "open('f')", "x if x else 1", "eval('1')", "sin(x, y=1)", "x ^ 2", "'abc'", "x == 1",
])
def test_parser_rejects_code(text):
    with pytest.raises(ExpressionError):
        parse_expression(text, {"x": sp.Symbol("x")}, "test")


def test_sinc_is_unnormalized():
    f = MatrixFunction(sp.Matrix([[sp.sinc(sp.Symbol("r"))]]), [sp.Symbol("r")])
    r = np.array([[0.0], [0.5], [np.pi]])
    np.testing.assert_allclose(f(r)[:, 0, 0], [1.0, np.sin(0.5) / 0.5, 0.0], atol=1e-15)


def test_example_3_2_matrices_and_exact_embedding(examples):
    m = load_model(examples / "example_3_2.toml")
    rho = np.array([[0.1, -0.2], [0.0, 0.0]])
    A, B = m.AB(rho)
    np.testing.assert_allclose(A[0], [[4 / 3 + 0.02, -2 / 3 - 0.02], [1, 0]], atol=1e-14)
    np.testing.assert_allclose(B[1], [[0.1], [0]])
    rep = m.check_embedding(samples=500)
    assert rep["max_abs_error"] < 1e-14           # the qLPV form of Example 3.2 is exact


def test_taylor_discretization_matches_expm():
    import scipy.linalg as sla
    rng = np.random.default_rng(0)
    Ac, Bc = rng.normal(size=(1, 3, 3)), rng.normal(size=(1, 3, 1))
    Ts = 0.01
    A4, B4 = discretize(Ac, Bc, Ts, "taylor", 4)
    M = sla.expm(np.block([[Ac[0], Bc[0]], [np.zeros((1, 4))]]) * Ts)
    # the order-4 series has an O((Ts*|Ac|)^5 / 5!) error
    assert np.abs(A4[0] - M[:3, :3]).max() < 1e-9
    assert np.abs(B4[0] - M[:3, 3:]).max() < 1e-11
    A1, B1 = discretize(Ac, Bc, Ts, "euler")
    np.testing.assert_allclose(A1[0], np.eye(3) + Ts * Ac[0])


def test_adip_model_and_simplified_embedding(examples):
    m = load_model(examples / "adip.toml")
    assert (m.n, m.m, m.n_rho, m.time) == (4, 1, 2, "continuous")
    A, B = m.AB(np.zeros((1, 2)))
    # upright equilibrium is unstable: the discrete A has an eigenvalue outside the unit circle
    assert np.abs(np.linalg.eigvals(A[0])).max() > 1.0
    # near theta2 = 0 the simplified qLPV model matches the full equations of motion closely
    box = np.array([[-0.5, 0.5], [-0.01, 0.01], [-0.5, 0.5], [-0.05, 0.05]])
    rep = m.check_embedding(samples=400, box=box)
    assert rep["max_rel_error"] < 0.05
    # vectorized: thousands of points at once, consistent with point-wise evaluation
    rho = np.random.default_rng(1).uniform(-1, 1, size=(2000, 2))
    A, B = m.AB(rho)
    A7, B7 = m.AB(rho[7])
    np.testing.assert_allclose(A[7], A7, rtol=1e-14)


def test_python_constructor_equals_file(examples):
    m = ss_model("example-3.2", ["x1", "x2"], ["u"], ["rho1", "rho2"],
                 A=[["4/3 + 0.2*rho1", "-2/3 + 0.1*rho2"], ["1", "0"]], B=[["0.1"], ["0"]],
                 scheduling={"rho1": "x1", "rho2": "x2"},
                 parameter_set={"rho1": [-0.2, 0.2], "rho2": [-0.2, 0.2]},
                 Q=[[4 / 9, -2 / 3], [-2 / 3, 1]], R=[[0.001]], input_bounds={"u": [-0.1, 0.1]})
    f = load_model(examples / "example_3_2.toml")
    rho = np.random.default_rng(2).uniform(-0.2, 0.2, (50, 2))
    np.testing.assert_allclose(m.A(rho), f.A(rho), atol=1e-15)
    assert m.scheduled_state_bounds() == f.scheduled_state_bounds() == {0: 0.2, 1: 0.2}


def test_definition_order_is_irrelevant_and_cycles_rejected():
    base = dict(name="d", states=["x"], inputs=["u"], parameters=["r"], B=[["1"]],
                scheduling={"r": "x"}, parameter_set={"r": [-1, 1]}, Q=[[1]], R=[[1]])
    m = ss_model(A=[["c"]], definitions={"c": "b + 1", "b": "2*r"}, **base)
    assert m.A(np.array([0.5]))[0, 0] == pytest.approx(2.0)
    with pytest.raises(ModelError, match="cycle"):
        ss_model(A=[["a"]], definitions={"a": "b", "b": "a"}, **base)
