"""Theorem 7.1: the independent verifier and the proof refuse forged certificates; the committed
certificate is proven: (7.16) with the grid verifier's margin, and the stored LFT against the
verifier's own exact expansion of the model's prediction."""
import copy
import json
import os

import numpy as np
import pytest

from lpvcert.model import model_from_dict
from lpvcert.verify import dissipation as dv
from lpvcert.verify import lft_exact as lx
from lpvcert.verify.proof_dissipation import prove_dissipation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = {"samples": 300, "max_vertices": 2 ** 14}


@pytest.fixture(scope="module")
def committed():
    with open(os.path.join(ROOT, "certificates", "example_7_4.theorem-7.1.json")) as fh:
        cert = json.load(fh)
    return cert, model_from_dict(cert["model"]["spec"])


def test_committed_certificate_proven(committed):
    """(7.16) rounding-safe, and the stored LFT proven within what its margin absorbs."""
    cert, model = committed
    rep = dv.verify(cert, model, **FAST)
    assert rep["status"] == "verified", rep["failed"]
    pr = prove_dissipation(copy.deepcopy(cert), model)
    lmi = pr["conditions"]["lmi_7_16"]
    assert lmi["status"] == "proven"
    # the rounding-safe bound is below the float eigenvalue margin, and only by rounding
    m = rep["conditions"]["lmi_7_16"]["min_margin"]
    assert 0 < lmi["worst_bound"] <= m and m - lmi["worst_bound"] < 1e-10
    # (7.16) implies the dissipation inequality at every lifted parameter: the independent
    # sampled check (no LFT, no (7.13)) must not be tighter than the proven LMI margin
    assert rep["conditions"]["dissipation_sampled"]["min_margin"] >= lmi["worst_bound"] - 1e-12
    assert rep["conditions"]["dissipation_sampled"]["all_vertices"]
    lft = pr["conditions"]["lft_exactness"]
    assert pr["status"] == "proven" and lft["status"] == "proven", lft
    # the proven bound is above what sampling sees and well below what the margin absorbs
    assert lft["sampled_max_rel_error"]["box"] <= lft["eps"] < 0.25 * lft["absorbable_error"]
    assert 0 < lft["margin_after_lft"] < lmi["worst_bound"]
    assert pr["worst_bound"] == lft["margin_after_lft"]


def _poly_at(G, mono, delta):
    """sum_alpha C_alpha delta^alpha of a truncated PolyMat at a point."""
    e = np.stack([mono.exponent(G.keys, i) for i in range(mono.nvar)], axis=1)
    w = np.prod(delta[None, :] ** e, axis=1)
    return np.einsum("k,kij->ij", w, G.m)


def test_exact_expansion_reproduces_the_model_and_the_lft(committed):
    """The verifier's own expansion of G_Psi, evaluated at random points, matches the direct
    evaluation within its proven tail, and the stored LFT within the proven eps."""
    cert, model = committed
    data = dv.read_certificate(cert, model)
    box = dv.lifted_box(model, data["N"], data["plant"])
    c, h = box.mean(axis=1), 0.5 * (box[:, 1] - box[:, 0])
    mono, G = lx.model_prediction(model, data, 4, c, h)
    tail = G.prof[5:].sum(axis=0).max()
    rng = np.random.default_rng(5)
    dist = lx.lft_distance(model, data, degrees=(4,))
    for _ in range(20):
        delta = rng.uniform(-1, 1, size=box.shape[0])
        ref = dv.direct_plant(model, (c + h * delta)[None], data["N"], data["plant"], data["Q"], data["R"],
                              data["Pf"], data["factorization"])[0]
        val = _poly_at(G, mono, delta)
        assert np.abs(val - ref).max() <= tail + 1e-12
        fu = dv.lft_eval(data["M"], data["blocks"], *ref.shape, delta[None])[0]
        assert np.abs(fu - ref).max() <= dist["max_entry"]


@pytest.mark.parametrize("scale", [pytest.param(1e-7, marks=pytest.mark.slow), 1e-5,
                                   pytest.param(1e-3, marks=pytest.mark.slow)])
def test_perturbed_lft_is_bounded_and_refused_beyond_what_the_margin_absorbs(committed, scale):
    """A perturbed entry of M22 (the x+ row: F_u moves by exactly that much everywhere) is seen by
    the exact comparison: eps covers it, and the proof closes only while the LMI margin absorbs
    it (absorbable about 2.5e-6 here)."""
    cert, model = committed
    bad = copy.deepcopy(cert)
    M = np.asarray(bad["result"]["lft"]["M"])
    nd = bad["result"]["lft"]["nd"]
    M[nd, nd] += scale
    bad["result"]["lft"]["M"] = M.tolist()
    pr = prove_dissipation(bad, model)
    lft = pr["conditions"]["lft_exactness"]
    assert lft["eps"] >= scale
    if scale < 0.1 * lft["absorbable_error"]:
        assert pr["status"] == "proven"
    else:
        assert pr["status"] == "sampled" and lft["status"] == "open" and lft["margin_after_lft"] < 0


def test_non_polynomial_model_is_not_covered(committed):
    cert, model = committed
    spec = copy.deepcopy(cert["model"]["spec"])
    spec["definitions"]["a11"] = "4/3 + 0.2*sin(rho1)"
    other = model_from_dict(spec)
    data = dv.read_certificate(cert, other)
    rep = lx.lft_distance(other, data)
    assert rep["supported"] is False and "polynomial" in rep["reason"]


def _tamper(cert, what):
    bad = copy.deepcopy(cert)
    r = bad["result"]
    if what == "D_sign":
        for b in r["multiplier"]["blocks"]:
            b["D"] = (-np.asarray(b["D"])).tolist()
    elif what == "tau_x10":
        r["tau"] *= 10
    elif what == "tau_neg":
        r["tau"] = -r["tau"]
    elif what == "P_x2":
        r["P"] = (2 * np.asarray(r["P"])).tolist()
    elif what == "lft_entry":
        M = np.asarray(r["lft"]["M"])
        M[M.shape[0] - 1, M.shape[1] - 1] += 1e-3
        r["lft"]["M"] = M.tolist()
    return bad


@pytest.mark.parametrize("what", ["D_sign", "tau_x10", "tau_neg", "P_x2"])
def test_forged_multiplier_or_storage_is_refused(committed, what):
    cert, model = committed
    bad = _tamper(cert, what)
    rep = dv.verify(bad, model, **FAST)
    assert rep["status"] == "failed" and "lmi_7_16" in rep["failed"]
    assert prove_dissipation(bad, model)["conditions"]["lmi_7_16"]["status"] == "violated"


def test_tau_scaled_breaks_the_independent_dissipation_check(committed):
    """The sampled check is written from (7.11) (supply 2 v'w - 2 w'Hw), not from the
    synthesis's (7.13) multiplier: a scaled tau must fail it on its own."""
    cert, model = committed
    for what in ("tau_x10", "tau_neg"):
        rep = dv.verify(_tamper(cert, what), model, **FAST)
        assert "dissipation_sampled" in rep["failed"]


def test_sampled_check_agrees_with_an_explicit_quadratic_form(committed):
    """At random lifted parameters and random (x, w), V(x+) - V(x) + tau s(v, w) computed by
    hand from Phi, Gamma (direct recursion) is <= -margin |(x, w)|^2."""
    cert, model = committed
    data = dv.read_certificate(cert, model)
    rng = np.random.default_rng(3)
    box = dv.lifted_box(model, data["N"], data["plant"])
    pts = rng.uniform(box[:, 0], box[:, 1], size=(50, box.shape[0]))
    mg = dv.dissipation_margins(model, data, pts)
    N, n, m = data["N"], model.n, model.m
    for k in range(len(pts)):
        rho = pts[k].reshape(N, -1)
        A = [model.AB(r)[0] for r in rho]
        B = [model.AB(r)[1] for r in rho]
        for _ in range(5):
            x, w = rng.normal(size=n), rng.normal(size=N * m)
            xs, cost_grad = [x], None
            xf = [x]
            for j in range(N):                  # free response Phi x and forced response Gamma w
                xf.append(A[j] @ xf[-1])
            xg = [np.zeros(n)]
            for j in range(N):
                xg.append(A[j] @ xg[-1] + B[j] @ w[j * m:(j + 1) * m])
            Qs = [data["Q"]] * (N - 1) + [data["Pf"]]
            v_dot_w = sum(-2 * (xg[j + 1] @ Qs[j] @ xf[j + 1]) for j in range(N))     # w'K_x x
            wHw = 2 * (sum(w[j * m:(j + 1) * m] @ data["R"] @ w[j * m:(j + 1) * m] for j in range(N))
                       + sum(xg[j + 1] @ Qs[j] @ xg[j + 1] for j in range(N)))
            xp = A[0] @ x + B[0] @ w[:m]
            lhs = xp @ data["P"] @ xp - x @ data["P"] @ x + data["tau"] * (2 * v_dot_w - 2 * wHw)
            assert lhs <= -mg[k] * (x @ x + w @ w) + 1e-10


def test_perturbed_lft_is_refused(committed):
    cert, model = committed
    rep = dv.verify(_tamper(cert, "lft_entry"), model, **FAST)
    assert "lft_reproduction" in rep["failed"]


def test_malformed_certificates_give_one_line(committed):
    cert, model = committed
    for edit in (lambda r: r.pop("P"), lambda r: r.update(P=[[1, 2]]), lambda r: r.update(horizon=10 ** 9),
                 lambda r: r["lft"].update(blocks=[["a", 1]]), lambda r: r.update(tau="x")):
        bad = copy.deepcopy(cert)
        edit(bad["result"])
        rep = dv.verify(bad, model, **FAST)
        assert rep["status"] == "failed" and rep["failed"] == ["format"]
        assert "result." in rep["conditions"]["format"]["error"]
        assert prove_dissipation(bad, model)["status"] == "sampled"
