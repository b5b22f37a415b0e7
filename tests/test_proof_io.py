"""prove_io (Theorem 5.1 and (5.19)) and the bound checks on the actual boxes: forged
certificates are refused by the grid check and the proof; cell bounds never exceed the
independently computed pointwise margins."""
import copy
import json
import os

import numpy as np
import pytest

from lpvcert.model import model_from_dict
from lpvcert.verify import io_terminal, proof as PR, terminal_ss
from lpvcert.verify.proof_io import IOProblem, _decrease, _IOEval, conditions, prove_io
from lpvcert.verify._interval import Jet

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load(name):
    with open(os.path.join(ROOT, "certificates", name)) as fh:
        cert = json.load(fh)
    return cert, model_from_dict(cert["model"]["spec"])


@pytest.fixture(scope="module")
def regulation():
    return load("robot_io.theorem-5.1.json")


def test_constant_conditions_proven_and_decrease_bound_below_pointwise(regulation):
    cert, model = regulation
    rep = prove_io(copy.deepcopy(cert), model, tracking=False, max_cells=400, time_budget_s=30)
    for k in ("positivity", "input_bound", "parameter_bound", "past_input_bound"):
        assert rep["conditions"][k]["status"] == "proven", k
    # the proven lower bounds of the scaled input condition sit below the grid margin's square-root form
    grid = io_terminal.verify(cert, model, grid=9, closed_loop_check=False, tracking=False)
    assert grid["status"] == "verified"
    # cell bounds of the decrease never exceed lambda_min at sampled points of the cell (a sound bound)
    p = IOProblem(cert, model, False)
    conditions(p)
    rng = np.random.default_rng(0)
    c = rng.uniform(p.P[:, 0], p.P[:, 1], size=(6, 2))
    rad = np.full((6, 2), 0.02)
    Z = Jet.variables(np.vstack([c, c]), np.vstack([rad, np.zeros_like(rad)]))
    J = _decrease(_IOEval(p, Z, "rho")).sym()
    bound, _, _ = PR.cell_bounds(J, 6, rad)
    for k in range(6):
        pts = c[k] + rad[k] * rng.uniform(-1, 1, size=(20, 2))
        Zp = Jet.variables(np.vstack([pts, pts]), np.zeros((40, 2)))
        Mp = _decrease(_IOEval(p, Zp, "rho")).sym().m[:20]
        assert bound[k] <= np.linalg.eigvalsh(Mp)[:, 0].min() + 1e-12
    # and the decrease matrix is definite exactly where the grid verifier's P-form is
    dec = io_terminal.decrease_margins(io_terminal.ingredients(cert, model, False), model, c)
    Zc = Jet.variables(np.vstack([c, c]), np.zeros((12, 2)))
    Mc = _decrease(_IOEval(p, Zc, "rho")).sym().m[:6]
    assert np.all((np.linalg.eigvalsh(Mc)[:, 0] > 0) == (dec > 0))


@pytest.mark.parametrize("what", ["alpha_x100", "Y_edit", "X_edit"])
def test_forged_io_certificates_are_refused(regulation, what):
    cert, model = regulation
    bad = copy.deepcopy(cert)
    r = bad["result"]
    if what == "alpha_x100":
        r["alpha"] *= 100
        r.pop("alpha_tilde", None)
    elif what == "Y_edit":
        Y = np.asarray(r["Y"]["coefficients"], float)
        Y[0, 0, 0] *= 0.5
        r["Y"]["coefficients"] = Y.tolist()
    else:
        X = np.asarray(r["X"]["coefficients"], float)
        X[0, 0, 0] *= 1.02                     # the constant coefficient of K's first row
        r["X"]["coefficients"] = X.tolist()
    grid = io_terminal.verify(bad, model, grid=9, closed_loop_check=False, tracking=False)
    assert grid["status"] == "failed"
    rep = prove_io(bad, model, tracking=False, max_cells=300, time_budget_s=30)
    assert rep["status"] == "sampled"
    if what == "alpha_x100":
        assert rep["conditions"]["input_bound"]["status"] == "violated"
        assert rep["conditions"]["parameter_bound"]["status"] == "violated"
    else:
        assert rep["conditions"]["decrease"]["status"] == "violated"


# ------------------------------------------------------------------ the decrease, independently
def _direct_decrease(p, model, ing, rho):
    """D [[Y - Y Qx Y, (Phi Y)'], [Phi Y, Y]] D' at points, from the model's numeric A_hat, B_hat
    and the basis (numpy; no jets, no expansion)."""
    Y, W = ing["Y"], p.dec.W
    A, B = model.AB(rho)
    X = np.einsum("kb,bij->kij", ing["X_basis"](rho), ing["X_coeffs"])
    G = A @ Y + B @ X
    Cy, Cu = io_terminal.selectors(model)
    Qx = Cy.T @ model.Q @ Cy + Cu.T @ model.R @ Cu
    top = np.broadcast_to(Y - Y @ Qx @ Y, G.shape)
    M = np.block([[top, np.swapaxes(G, 1, 2)], [G, np.broadcast_to(Y, G.shape)]])
    D = np.kron(np.eye(2), W)
    return D @ M @ D.T


@pytest.mark.parametrize("name", ["robot_io.theorem-5.1.json", "robot_io.theorem-5.1-tracking.json"])
def test_decrease_expansion_is_the_model_and_cell_bounds_are_sound(name):
    cert, model = load(name)
    ing = io_terminal.ingredients(cert, model, None)
    p = IOProblem(cert, model, None)
    rng = np.random.default_rng(1)
    pts = rng.uniform(p.P[:, 0], p.P[:, 1], size=(40, 2))
    Z = Jet.variables(pts, np.zeros_like(pts))
    M = _decrease(_IOEval(p, Z, "rho")).sym()
    direct = _direct_decrease(p, model, ing, pts)
    scale = np.abs(direct).max()
    assert np.abs(M.m - direct).max() <= 1e-9 * scale          # the exact expansion is A_hat Y + B_hat X
    assert np.all(M.r <= 1e-9 * scale)
    # positive definite exactly where the grid verifier's P-form decrease is positive
    dec = io_terminal.decrease_margins(ing, model, pts)
    assert np.all((np.linalg.eigvalsh(direct)[:, 0] > 0) == (dec > 0))
    # cell bounds (cells of every size, up to the whole box) never exceed lambda_min sampled in the cell
    for half in (np.pi, 0.5, 0.05, 0.01):
        c = rng.uniform(p.P[:, 0] + half, p.P[:, 1] - half, size=(8, 2)) if half < np.pi else np.zeros((1, 2))
        lo, hi = c - half, c + half
        cd = [k for k in conditions(p)[0] if k.group == "decrease"][0]
        bound, _, _, _ = PR._evaluate(p, cd, lo, hi)
        for k in range(len(c)):
            s = rng.uniform(lo[k], hi[k], size=(60, 2))
            s = np.vstack([s, lo[k], hi[k], [lo[k, 0], hi[k, 1]], [hi[k, 0], lo[k, 1]]])
            assert bound[k] <= np.linalg.eigvalsh(_direct_decrease(p, model, ing, s))[:, 0].min() + 1e-12


def test_centred_sinc_enclosures_contain_the_function():
    from lpvcert.verify.proof_io import _DSINC, _SINC
    rng = np.random.default_rng(2)
    m = rng.uniform(-8, 8, 400)
    r = rng.choice([0.0, 1e-3, 0.05, 0.5, 3.0], 400)
    for enc, f in ((_SINC, lambda x: np.sinc(x / np.pi)),
                   (_DSINC, lambda x: np.where(x == 0, 0.0, (x * np.cos(x) - np.sin(x)) / np.where(x == 0, 1, x) ** 2))):
        em, er = enc((m, r))
        x = m[:, None] + r[:, None] * np.linspace(-1, 1, 41)[None]
        v = f(x)
        assert np.all(np.abs(v - em[:, None]) <= er[:, None] * (1 + 1e-12) + 1e-15)
        small = r <= 0.05
        assert np.all(er[small] <= 0.5 * r[small] + 1e-14)     # tight on small cells anywhere (|x| up to 8)


@pytest.mark.parametrize("name,tracking", [("robot_io.theorem-5.1.json", False),
                                           ("robot_io.theorem-5.1-tracking.json", True)])
def test_robot_certificates_are_proven(name, tracking):
    cert, model = load(name)
    rep = prove_io(cert, model, tracking=tracking)
    assert rep["status"] == "proven", rep["failed"]
    dec = rep["conditions"]["decrease"]
    assert dec["status"] == "proven" and dec["worst_bound"] > 0 and dec["open"] == 0
    assert rep["cells"] < 20_000                               # far inside the default budget of 200000


def test_io_input_box_excluding_the_steady_input_fails_with_reason(regulation):
    cert, model = regulation
    m2 = copy.copy(model)
    m2.input_bounds = np.array([[0.05, 0.1], [-5.0, 5.0]])
    grid = io_terminal.verify(cert, m2, grid=9, closed_loop_check=False, tracking=False)
    assert "input_bound" in grid["failed"] and "tau1" in grid["conditions"]["input_bound"]["reason"]
    rep = prove_io(cert, m2, tracking=False, max_cells=50, time_budget_s=10)
    assert rep["conditions"]["input_bound[tau1]"]["status"] == "violated" and rep["status"] == "sampled"


def test_state_space_input_box_excluding_zero_fails_with_reason():
    cert, model = load("example_3_2.corollary-3.1.json")
    m2 = copy.copy(model)
    m2.input_bounds = np.array([[0.05, 0.1]])
    rep = terminal_ss.verify(cert, m2, closed_loop=False)
    assert "input_bound" in rep["failed"] and "does not contain 0" in rep["conditions"]["input_bound"]["reason"]
    pr = PR.prove(cert, m2, max_cells=100, time_budget_s=10)
    assert pr["status"] == "sampled" and pr["conditions"]["input_bound[u]"]["status"] == "violated"
    # the symmetric box that the old rule min(|lo|, |hi|) = 0.05 stood for: its margin is what
    # the real box [-0.05, 0.1] (0 inside) gives, so only the sign of lo matters
    m3 = copy.copy(model)
    m3.input_bounds = np.array([[-0.05, 0.1]])
    a = terminal_ss.verify(cert, m3, closed_loop=False)["conditions"]["input_bound"]["min_margin"]
    m4 = copy.copy(model)
    m4.input_bounds = np.array([[-0.05, 0.05]])
    b = terminal_ss.verify(cert, m4, closed_loop=False)["conditions"]["input_bound"]["min_margin"]
    assert a == pytest.approx(b, abs=1e-12)


def test_tracking_reference_set_conditions_close(regulation):
    cert, model = load("robot_io.theorem-5.1-tracking.json")
    rep = prove_io(cert, model, tracking=True, max_cells=2000, time_budget_s=60)
    ref = rep["conditions"]["reference_set"]
    assert ref["status"] == "proven" and ref["worst_bound"] > 0
    for k in ("input_bound", "parameter_bound", "past_input_bound"):
        assert rep["conditions"][k]["status"] == "proven", k
