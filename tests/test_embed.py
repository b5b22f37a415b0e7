"""Exact qLPV embeddings of nonlinear equations by factorization (sympy)."""
import numpy as np
import sympy as sp

from lpvcert.model import model_from_dict
from lpvcert.model.embed import embedding_spec, factorize


def test_pendulum_gives_sinc_as_in_example_2_2():
    th, w, u = sp.symbols("theta omega u")
    A, B = factorize([w, -(9.81 / 0.5) * sp.sin(th) + u], ["theta", "omega"], ["u"])
    assert sp.simplify(A[1, 0] - (-(9.81 / 0.5) * sp.sinc(th))) == 0
    assert A[0, 1] == 1 and B[1, 0] == 1


def test_example_3_2_recovered_and_exact():
    spec = embedding_spec("e32", {"x1": "(4/3 + 0.2*x1)*x1 + (-2/3 + 0.1*x2)*x2 + 0.1*u", "x2": "x1"},
                          ["x1", "x2"], ["u"], {"x1": [-0.2, 0.2], "x2": [-0.2, 0.2]},
                          {"Q": [[1, 0], [0, 1]], "R": [[1]]})
    m = model_from_dict(spec)
    assert m.parameters == ["rho_x1", "rho_x2"]
    # the factorization reproduces the thesis' ad-hoc model exactly: A = [[4/3 + 0.2 rho1, -2/3 + 0.1 rho2], [1, 0]]
    np.testing.assert_allclose(m.A(np.array([0.1, -0.2])), [[4 / 3 + 0.02, -2 / 3 - 0.02], [1, 0]], atol=1e-12)
    assert m.check_embedding(samples=300)["max_abs_error"] < 1e-13


def test_continuous_pendulum_embedding_checks_against_ode():
    spec = embedding_spec("pend", {"theta": "omega", "omega": "-19.62*sin(theta) - 0.1*omega + u"},
                          ["theta", "omega"], ["u"], {"theta": [-3, 3]}, {"Q": [[1, 0], [0, 1]], "R": [[1]]},
                          time="continuous", discretization={"method": "taylor", "order": 4, "Ts": 0.01})
    m = model_from_dict(spec)
    rep = m.check_embedding(samples=300, box=np.array([[-3, 3], [-2, 2]]))
    assert rep["max_abs_error"] < 1e-12
