"""Theorem 7.1: the independent verifier and the proof refuse forged certificates; the committed
certificate's (7.16) is proven with the grid verifier's margin."""
import copy
import json
import os

import numpy as np
import pytest

from lpvcert.model import model_from_dict
from lpvcert.verify import dissipation as dv
from lpvcert.verify.proof_dissipation import prove_dissipation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = {"samples": 300, "max_vertices": 2 ** 14}


@pytest.fixture(scope="module")
def committed():
    with open(os.path.join(ROOT, "certificates", "example_7_4.theorem-7.1.json")) as fh:
        cert = json.load(fh)
    return cert, model_from_dict(cert["model"]["spec"])


def test_committed_certificate_lmi_proven_and_lft_open(committed):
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
    assert pr["status"] == "sampled" and lft["status"] == "open"
    assert lft["sampled_max_abs_error"] < 1e-6 * lft["absorbable_error"]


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
