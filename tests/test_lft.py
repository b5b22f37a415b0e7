"""LFT extraction (lpvcert.params.lft): exact reproduction of rational parameter dependence in
and beyond the box, small repetitions, and the augmented plant of Theorem 7.1 built through
the prediction recursions."""
import numpy as np
import pytest
import sympy as sp
from hypothesis import given, settings, strategies as st

from lpvcert.model import load_model, model_from_dict
from lpvcert.params import Box, param_box
from lpvcert.params import lft as L
from lpvcert.synthesis._pdqc import augmented_plant_lft
from lpvcert.verify import dissipation as dv

EX = "examples/example_7_4.toml"


def _direct_of(expr, syms):
    f = sp.lambdify(syms, expr, "numpy")
    return lambda rho: np.array([np.array(f(*p), dtype=float) for p in rho])


def test_example_step_lft_is_minimal_and_exact():
    m = load_model(EX)
    F = L.model_step_lft(m)
    assert F.repetitions == {0: 1, 1: 1}          # each parameter enters A with rank 1
    direct = lambda rho: np.concatenate(m.AB(rho), axis=2)  # noqa: E731
    box = param_box(m)
    assert L.reproduction_error(F, direct, box) < 1e-14
    assert L.reproduction_error(F, direct, box, factor=3.0) < 1e-14


def test_rational_matrix_in_and_beyond_the_box():
    r1, r2 = sp.symbols("rho1 rho2")
    E = sp.Matrix([[1 / (2 + r1 ** 2 * r2 ** 2), r1 ** 2 - 3 * r2],     # no real poles, so the
                   [r2 * r1 / (3 + r1 ** 2), 1 + r1 ** 3 * r2]])         # 3x box is admissible too
    box = Box(np.array([[-0.5, 1.0], [-2.0, 0.5]]))
    F = L.from_sympy(E, [r1, r2], box)
    direct = _direct_of(E, [r1, r2])
    assert L.reproduction_error(F, direct, box, samples=500) < 1e-10
    assert L.reproduction_error(F, direct, box, samples=500, factor=3.0) < 1e-10
    reps = F.repetitions
    assert reps[0] <= 8 and reps[1] <= 5           # 10 and 5 entry by entry, before reduction


def test_non_rational_dependence_is_refused():
    r = sp.Symbol("rho1")
    with pytest.raises(L.LFTError, match="not rational"):
        L.from_sympy(sp.Matrix([[sp.cos(r)]]), [r], Box(np.array([[-1.0, 1.0]])))
    with pytest.raises(L.LFTError, match="integer powers"):
        L.from_sympy(sp.Matrix([[sp.sqrt(2 + r)]]), [r], Box(np.array([[-1.0, 1.0]])))


@settings(max_examples=25, deadline=None)
@given(st.integers(min_value=0, max_value=10 ** 6))
def test_affine_matrices_reduce_to_the_rank_of_their_coefficients(seed):
    rng = np.random.default_rng(seed)
    p, q, d = 3, 4, 2
    syms = sp.symbols("a b")
    ranks = rng.integers(1, 3, size=d)
    coef = [rng.standard_normal((p, r)) @ rng.standard_normal((r, q)) for r in ranks]
    E = sp.Matrix(np.round(rng.standard_normal((p, q)), 3)) + sum(
        (sp.Matrix(np.round(C, 6)) * s for C, s in zip(coef, syms)), sp.zeros(p, q))
    box = Box(np.array([[-1.0, 2.0], [0.5, 1.5]]))
    F = L.from_sympy(E, syms, box)
    assert F.repetitions == {i: int(np.linalg.matrix_rank(np.round(C, 6))) for i, C in enumerate(coef)}
    assert L.reproduction_error(F, _direct_of(E, syms), box, samples=50, factor=3.0) < 1e-10


def test_algebra_and_duplicate_reduction():
    a = L.parameter(0, 2, c=0.3, h=0.5)
    b = L.parameter(1, 2, c=-1.0, h=2.0)
    F = L.block([[L.mul(a, b), L.add(a, b)], [L.inverse(L.add(L.constant(2.0, 2), a)), L.mul(a, a)]])
    delta = np.random.default_rng(1).uniform(-1, 1, (40, 2))
    ra, rb = 0.3 + 0.5 * delta[:, 0], -1.0 + 2.0 * delta[:, 1]
    ref = np.stack([np.stack([ra * rb, ra + rb], 1), np.stack([1 / (2 + ra), ra * ra], 1)], 1)
    assert np.abs(F(delta) - ref).max() < 1e-12
    R = L.reduce(F)
    assert np.abs(R(delta) - ref).max() < 1e-12
    assert R.nd <= F.nd
    T = L.transpose(R)
    assert np.abs(T(delta) - np.swapaxes(ref, 1, 2)).max() < 1e-12
    S = L.reduce(L.block([[R], [R]]))                   # the same subsystem twice: one copy is enough
    assert S.nd == R.nd


def test_continuous_time_taylor_discretization():
    spec = {"name": "ct", "type": "state-space", "time": "continuous", "states": ["x1", "x2"],
            "inputs": ["u"], "parameters": ["p"], "matrices": {"A": [["0", "1"], ["-1/(1 + p**2)", "-0.5*p"]],
                                                                "B": [["0"], ["1 + p"]]},
            "scheduling": {"p": "x1"}, "parameter_set": {"p": [-0.5, 0.5]},
            "discretization": {"method": "taylor", "order": 3, "Ts": 0.1},
            "cost": {"Q": [[1, 0], [0, 1]], "R": [[1]]}}
    m = model_from_dict(spec)
    F = L.model_step_lft(m)
    direct = lambda rho: np.concatenate(m.AB(rho), axis=2)  # noqa: E731
    assert L.reproduction_error(F, direct, param_box(m), samples=200, factor=3.0) < 1e-10


@pytest.mark.parametrize("plant", ["shared", "independent"])
@pytest.mark.parametrize("fact, per_param", [("thesis", 3), ("trajectory", 2)])
def test_augmented_plant_lft_reproduces_G_Psi(plant, fact, per_param):
    m = load_model(EX)
    N = 4
    Q, R = m.Q, m.R
    F = augmented_plant_lft(L.model_step_lft(m), N, m.n, m.m, Q, R, Q, plant, fact)
    bounds = dv.lifted_box(m, N, plant)

    def direct(lifted):
        return dv.direct_plant(m, lifted, N, plant, Q, R, Q, fact)

    box = Box(bounds)
    assert L.reproduction_error(F, direct, box, samples=300) < 1e-10
    assert L.reproduction_error(F, direct, box, samples=300, factor=3.0) < 1e-10
    # each lifted parameter enters with the one-step rank (1) once per recursion it appears in
    assert max(r for _, r in F.blocks) <= per_param
    assert F.n_delta == (N + (plant == "independent")) * m.n_rho
    expected = {"thesis": 2 * (1 + 3 * (N - 1)), "trajectory": 2 * (1 + 2 * (N - 1))}[fact]
    assert F.nd <= expected + (2 if plant == "independent" else 0)
