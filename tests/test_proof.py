"""lpvcert.verify.proof: rounding-safe eigenvalues, interval enclosures, cell bounds that never
exceed the true margin, and proofs of the example certificates."""
from __future__ import annotations

import copy
import json
import os

import mpmath
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from lpvcert import certificate as C
from lpvcert.model import load_model, model_from_dict
from lpvcert.verify import proof as PR
from lpvcert.verify import _interval as IV
from lpvcert.verify._interval import Jet
from lpvcert.verify._interval_expr import MatrixJets, discretize_jet

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CERTS = os.path.join(ROOT, "certificates")


def load_cert(name):
    """A committed certificate as a plain dict and its embedded model (hash checked)."""
    with open(os.path.join(CERTS, name)) as fh:
        cert = json.load(fh)
    model = model_from_dict(cert["model"]["spec"])
    assert model.sha256 == cert["model"]["sha256"]
    return cert, model


# ------------------------------------------------------------------ rounding-safe margins
def exact_lambda_min(M):
    with mpmath.workdps(60):
        A = mpmath.matrix(M.tolist())
        return float(min(mpmath.eigsy(A)[0]))


def test_safe_min_eig_brackets_the_exact_eigenvalue():
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 13):
        M = rng.standard_normal((n, n))
        M = M + M.T
        lam, err = PR.safe_min_eig(M[None])
        ex = exact_lambda_min(M)
        assert lam[0] - err[0] <= ex <= lam[0] + err[0]
        assert err[0] < 1e-10 * max(1.0, np.abs(M).max())


def test_noise_margin_is_not_positive():
    """A matrix that is singular up to rounding: its computed lambda_min may come out as +1e-17,
    the proven lower bound must not be positive."""
    rng = np.random.default_rng(0)
    V, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    M = V @ np.diag([0.0, 1, 2, 3, 4, 5]) @ V.T
    M = 0.5 * (M + M.T)
    lam, err = PR.safe_min_eig(M[None])
    assert abs(lam[0]) < 1e-14
    assert lam[0] - err[0] <= 0 <= lam[0] + err[0]
    assert not PR.proves_pd_shift(M[None], np.zeros(1))[0] or exact_lambda_min(M) > 0


def test_safe_min_eig_stacks_and_shapes():
    M = np.stack([np.eye(3), 2 * np.eye(3), -np.eye(3)]).reshape(3, 1, 3, 3)
    lam, err = PR.safe_min_eig(M)
    assert lam.shape == (3, 1) and np.allclose(lam[:, 0], [1, 2, -1])
    assert np.all(err > 0) and np.all(err < 1e-11)
    assert PR.safe_lower(np.full((1, 2, 2), np.nan))[0] == -np.inf


def test_norm2_bound_is_an_upper_bound():
    rng = np.random.default_rng(1)
    E = np.abs(rng.standard_normal((50, 7, 7)))
    E = E + E.transpose(0, 2, 1)
    b = PR.norm2_bound(E)
    true = np.linalg.norm(E, 2, axis=(1, 2))
    assert np.all(b >= true) and np.all(b <= np.sqrt((E ** 2).sum(axis=(1, 2))) * (1 + 1e-12))


# ------------------------------------------------------------------ interval enclosures
FUNCS = ["sin", "cos", "exp", "atan", "tanh", "sinh", "cosh", "sinc", "Abs"]


@settings(max_examples=60, deadline=None)
@given(st.floats(-6, 6), st.floats(0, 3), st.sampled_from(FUNCS))
def test_function_enclosures_contain_sampled_values(m, r, name):
    f, df = IV.FUNCS[name]
    lo, hi = IV.to_is(*f((np.array([m]), np.array([r]))))
    x = np.linspace(m - r, m + r, 101)
    ref = {"sin": np.sin, "cos": np.cos, "exp": np.exp, "atan": np.arctan, "tanh": np.tanh,
           "sinh": np.sinh, "cosh": np.cosh, "sinc": lambda t: np.sinc(t / np.pi), "Abs": np.abs}[name]
    v = ref(x)
    assert np.all(v >= lo[0]) and np.all(v <= hi[0])
    if name not in ("Abs",):
        dlo, dhi = IV.to_is(*df((np.array([m]), np.array([r]))))
        h = 1e-6
        d = (ref(x + h) - ref(x - h)) / (2 * h)
        tol = 1e-6 * (1 + np.abs(d))
        assert np.all(d >= dlo[0] - tol) and np.all(d <= dhi[0] + tol)


def test_sinc_derivative_is_accurate_near_zero():
    x = np.array([0.0, 1e-8, 1e-3, 0.3, 0.49, 0.51, 1.0, 2.0])
    m, r = IV.i_dsinc((x, np.zeros_like(x)))
    with mpmath.workdps(40):
        ex = [float(mpmath.diff(lambda t: mpmath.sin(t) / t if t != 0 else mpmath.mpf(1), mpmath.mpf(v))) for v in x]
    assert np.all(np.abs(np.array(ex) - m) <= r)
    assert np.all(r < 1e-13)


def test_matrix_product_encloses_products():
    rng = np.random.default_rng(2)
    Am, Ar = rng.standard_normal((4, 5)), 0.01 * rng.random((4, 5))
    Bm, Br = rng.standard_normal((5, 3)), 0.01 * rng.random((5, 3))
    m, r = IV.i_matmul((Am, Ar), (Bm, Br))
    for _ in range(50):
        A = Am + Ar * rng.uniform(-1, 1, Am.shape)
        B = Bm + Br * rng.uniform(-1, 1, Bm.shape)
        assert np.all(np.abs(A @ B - m) <= r)


@pytest.fixture(scope="module")
def adip():
    return load_model(os.path.join(ROOT, "examples", "adip.toml"))


def test_adip_discretized_jets_enclose_values_and_gradients(adip):
    """Taylor discretization of Ac(rho), Bc(rho) (cos, sin, sinc, division) on interval jets."""
    rng = np.random.default_rng(0)
    P = adip.parameter_set
    c = rng.uniform(P[:, 0], P[:, 1], (300, 2))
    w = rng.uniform(0, 0.05, (300, 2))
    z = Jet.variables(c, w)
    A, B = discretize_jet(MatrixJets(adip.A_expr, adip.rho_symbols)(z), MatrixJets(adip.B_expr, adip.rho_symbols)(z),
                          adip.Ts, "taylor", 4)
    for _ in range(4):
        p = c + w * rng.uniform(-1, 1, c.shape)
        Ap, Bp = adip.AB(p)
        assert np.all(np.abs(Ap - A.m) <= A.r) and np.all(np.abs(Bp - B.m) <= B.r)
        for i in range(2):
            e = np.zeros(2)
            e[i] = 1e-6
            dA = (adip.AB(p + e)[0] - adip.AB(p - e)[0]) / 2e-6
            assert np.all(np.abs(dA - A.gm[:, i]) <= A.gr[:, i] + 1e-5 * (1 + np.abs(dA)))
    z0 = Jet.variables(c, np.zeros_like(c))
    A0, _ = discretize_jet(MatrixJets(adip.A_expr, adip.rho_symbols)(z0), MatrixJets(adip.B_expr, adip.rho_symbols)(z0),
                           adip.Ts, "taylor", 4)
    assert np.abs(A0.m - adip.AB(c)[0]).max() < 1e-13 and A0.r.max() < 1e-12 and A0.gr.max() < 1e-12


# ------------------------------------------------------------------ cell bounds are lower bounds
def decrease_at(p, rho, rho_next):
    """The scaled (3.16b) matrix of the proof, computed pointwise in plain numpy."""
    ing, model = p.ing, p.model
    A, B = model.AB(rho)
    Y, Yn = ing.Y(rho), ing.Y(rho_next)
    X = ing.X(rho) if ing.X is not None else ing.F(rho) @ Y
    S = p.S.m[0]
    G = S @ (A @ Y + B @ X) @ S.T
    LY = p.L @ Y @ S.T
    RX = p.Rh @ X @ S.T
    K, n, r, m = len(rho), model.n, p.L.shape[0], model.m
    Z = lambda a, b: np.zeros((K, a, b))  # noqa: E731
    I = lambda a: np.broadcast_to(np.eye(a), (K, a, a))  # noqa: E731
    T = lambda M: np.swapaxes(M, 1, 2)  # noqa: E731
    return np.block([[S @ Y @ S.T, T(G), T(LY), T(RX)], [G, S @ Yn @ S.T, Z(n, r), Z(n, m)],
                     [LY, Z(r, n), I(r), Z(r, m)], [RX, Z(m, n), Z(m, r), I(m)]])


@pytest.mark.parametrize("name", ["adip.corollary-3.1.constant.json", "adip.corollary-3.1.affine.json"])
def test_cell_bounds_never_exceed_sampled_margins(name):
    cert, model = load_cert(name)
    p = PR.Problem(cert, model)
    conds, _ = PR.conditions(p)
    dec = next(c for c in conds if c.group == "decrease")
    rng = np.random.default_rng(5)
    P = p.P
    N = 60
    sizes = np.exp(rng.uniform(np.log(1e-3), np.log(0.3), (N, 1))) * (P[:, 1] - P[:, 0])
    lo = rng.uniform(P[:, 0], P[:, 1] - sizes)
    hi = lo + sizes
    if dec.layout == "pair":
        lo, hi = PR._tighten(p, np.hstack([lo, np.maximum(lo - 0.3, P[:, 0])]),
                             np.hstack([hi, np.minimum(hi + 0.3, P[:, 1])]))
    bound, centre, viol, _ = PR._evaluate(p, dec, lo, hi)
    d = p.d
    for k in range(len(lo)):
        z = lo[k] + (hi[k] - lo[k]) * rng.random((40, lo.shape[1]))
        z = np.vstack([z, lo[k], hi[k]])
        rho = z[:, :d]
        nxt = z[:, d:] if dec.layout == "pair" else rho
        lam = np.linalg.eigvalsh(decrease_at(p, rho, nxt))[:, 0]
        assert bound[k] <= lam.min() + 1e-9, (k, bound[k], lam.min())
        mid = 0.5 * (lo[k] + hi[k])
        lam_c = np.linalg.eigvalsh(decrease_at(p, mid[None, :d], (mid[d:] if dec.layout == "pair" else mid)[None]))[0, 0]
        assert abs(centre[k] - lam_c) < 1e-8


def test_every_condition_bound_is_below_its_pointwise_values():
    """For every condition of the affine ADIP certificate (rate pairs, rate consistency,
    successor and input bounds): cell bounds <= lambda_min at points of the cell."""
    cert, model = load_cert("adip.corollary-3.1.affine.json")
    p = PR.Problem(cert, model)
    conds, _ = PR.conditions(p)
    rng = np.random.default_rng(7)
    for cd in conds:
        lo, hi = PR._initial(p, cd.layout)
        for _ in range(5):    # a few random splits of the box
            k = rng.integers(lo.shape[1])
            a1, b1, a2, b2 = PR._split(lo[0], hi[0], k)
            lo, hi = (np.array([a1]), np.array([b1])) if rng.random() < 0.5 else (np.array([a2]), np.array([b2]))
        bound = PR._evaluate(p, cd, lo, hi)[0][0]
        z = lo + (hi - lo) * rng.random((30, lo.shape[1]))
        J = cd.build(PR.Eval(p, Jet.variables(z, np.zeros_like(z)), cd.layout)).sym()
        lam = np.linalg.eigvalsh(J.m)[..., 0] if J.m.shape[0] > 1 else np.linalg.eigvalsh(J.m[0])[:1]
        assert bound <= lam.min() + 1e-12, (cd.name, bound, lam.min())


# ------------------------------------------------------------------ proofs of certificates
@pytest.mark.parametrize("name", ["example_3_2.corollary-3.1.json", "example_3_2.theorem-3.2.json"])
def test_example_3_2_is_proven_with_few_cells(name):
    """Affine in rho with constant ingredients: the vertex linearization is exact, one cell
    per condition closes the box."""
    cert, model = load_cert(name)
    rep = PR.prove(cert, model)
    assert rep["status"] == "proven", rep["failed"]
    assert rep["cells"] <= 10 and rep["open"] == 0 and rep["worst_bound"] > 0
    conds = rep["conditions"]
    assert conds["decrease"]["status"] == "proven" and conds["decrease"]["cells"] == 1
    assert conds["containment"]["status"] == "implied"
    assert conds["rate_consistency"]["status"] == "not_applicable"
    if "Z" in cert["result"]:
        assert conds["invariance"]["status"] == "proven"
    else:
        assert conds["invariance"]["status"] == "implied"
    C.dumps(rep)


def test_tampered_alpha_is_not_proven():
    cert, model = load_cert("example_3_2.corollary-3.1.json")
    bad = copy.deepcopy(cert)
    bad["result"]["alpha"] *= 1.5
    rep = PR.prove(bad, model)
    assert rep["status"] == "sampled"
    assert rep["conditions"]["input_bound"]["status"] == "violated"
    assert rep["conditions"]["decrease"]["status"] == "proven"
    assert rep["open_cells"][0]["violated"] and rep["open_cells"][0]["centre_margin"] < 0


@pytest.fixture(scope="module")
def adip_gridded(adip):
    """The ADIP constant certificate refined until it verifies on the 25x25 grid (81 -> 101
    points), without the proof, with thin margins (the default margins 1e-3 make it provable)."""
    from lpvcert.pipeline import certify
    cert, _, rounds = certify(adip, "corollary-3.1", grid=9, basis="constant", objective=[0.5, 1e4], proof=False,
                              margin=1e-6, bound_margin=1e-6)
    assert cert["verification"]["status"] == "sampled"
    return cert


def test_adip_constant_certificate_gridded_is_not_proven(adip, adip_gridded):
    """It verifies on the 25x25 grid but dips below zero between the points (rho1 ~ +-0.107 on
    the edges rho2 = -+1): never proven."""
    rep = PR.prove(adip_gridded, adip, max_cells=40_000, time_budget_s=60)
    assert rep["status"] == "sampled"
    dec = rep["conditions"]["decrease"]
    assert dec["status"] == "violated" and dec["open"] > 0
    worst = rep["open_cells"][0]
    assert worst["violated"] and worst["condition"] == "decrease"
    rho = np.mean(worst["rho"], axis=1)
    assert 0.05 < abs(rho[0]) < 0.2 and abs(rho[1]) > 0.95
    assert rep["open_bins"] and rep["open_bins"][0]["violated"]
    pts = PR.open_points(rep)
    assert pts.shape[1] == 2 and len(pts) >= 2


def test_unbounded_rates_and_parameter_dependent_ingredients():
    """Affine Y on a model with a rate set: the decrease is proven on the pairs (rho, rho+),
    rate consistency and successor bounds are conditions of their own."""
    spec = {"name": "pd", "states": ["x1", "x2"], "inputs": ["u"], "parameters": ["rho1"],
            "matrices": {"A": [["1", "0.1"], ["-0.02*rho1", "1"]], "B": [["0.005"], ["0.1"]]},
            "scheduling": {"rho1": "x1"}, "parameter_set": {"rho1": [-1, 1]}, "rate_set": {"rho1": [-0.2, 0.2]},
            "input_bounds": {"u": [-1, 1]}, "cost": {"Q": [[1, 0], [0, 1]], "R": [[1]]}}
    model = model_from_dict(spec)
    import scipy.linalg as sl
    A, B = model.AB(np.zeros(1))
    P = 1.2 * sl.solve_discrete_are(A, B, model.Q, model.R)
    F = -np.linalg.solve(model.R + B.T @ P @ B, B.T @ P @ A)
    Y = np.linalg.inv(P)
    Y1 = 1e-3 * Y
    res = {"Y": C.encode_pd(["1", "rho1"], [Y, Y1]), "X": C.encode_pd(["1", "rho1"], [F @ Y, F @ Y1]),
           "alpha": 0.05}
    cert = C.build("corollary-3.1", model, {"grid": 5, "margin": 0.0}, res, {}, {"name": "hand"})
    rep = PR.prove(cert, model, max_cells=20_000, time_budget_s=60)
    conds = rep["conditions"]
    assert conds["decrease"]["variables"] == "rho, rho_next"
    assert conds["decrease"]["status"] == "proven"
    assert "rate_consistency" in conds and conds["rate_consistency"]["status"] in ("proven", "violated", "open")
    assert conds["successor_bound"]["status"] in ("proven", "violated", "open")
    assert rep["rate_pairs"] is True


def test_unsupported_expression_is_reported_not_proven():
    spec = {"name": "sgn", "states": ["x1", "x2"], "inputs": ["u"], "parameters": ["rho1"],
            "matrices": {"A": [["1", "0.1"], ["0.01*sign(rho1)", "1"]], "B": [["0.005"], ["0.1"]]},
            "scheduling": {"rho1": "x1"}, "parameter_set": {"rho1": [-1, 1]},
            "input_bounds": {"u": [-1, 1]}, "cost": {"Q": [[1, 0], [0, 1]], "R": [[1]]}}
    model = model_from_dict(spec)
    res = {"Y": C.encode_const(np.eye(2)), "X": C.encode_const(np.zeros((1, 2))), "alpha": 0.1}
    cert = C.build("corollary-3.1", model, {}, res, {}, {"name": "hand"})
    rep = PR.prove(cert, model)
    assert rep["status"] == "sampled" and rep["supported"] is False
    assert "sign" in rep["notes"][0]


def test_attach_proof_sets_proven_only_when_both_hold():
    proven = {"status": "proven"}
    assert PR.attach_proof({"status": "verified"}, proven)["status"] == "proven"
    assert PR.attach_proof({"status": "failed"}, proven)["status"] == "failed"
    out = PR.attach_proof({"status": "verified"}, {"status": "sampled"})
    assert out["status"] == "verified" and out["proof"]["status"] == "sampled"


@pytest.mark.slow
def test_adip_refined_constant_certificate_is_proven(adip):
    """The issue's target: the ADIP constant certificate proven over the whole box."""
    from lpvcert.pipeline import certify
    cert, _, rounds = certify(adip, "corollary-3.1", grid=9, basis="constant", objective=[0.5, 1e4], proof=True,
                              max_rounds=8)
    v = cert["verification"]
    assert v["status"] == "proven" and v["proof"]["status"] == "proven"
    assert v["proof"]["time_s"] < 300


@pytest.mark.slow
def test_adip_refined_affine_certificate_is_proven(adip):
    """Affine ingredients with rate pairs (rho, rho+): decrease on P x V, rate consistency and
    successor bounds proven too (about 3 minutes, mostly synthesis)."""
    from lpvcert.pipeline import certify
    cert, _, rounds = certify(adip, "corollary-3.1", grid=9, basis="affine", objective=[5.0, 1e4], proof=True,
                              max_rounds=6, time_budget_s=1800)
    v = cert["verification"]
    assert v["status"] == "proven", [r.get("proof") for r in rounds]
    conds = v["proof"]["conditions"]
    assert conds["decrease"]["variables"] == "rho, rho_next"
    assert conds["rate_consistency"]["status"] == "proven"
