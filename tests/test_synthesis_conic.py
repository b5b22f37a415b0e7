"""The native conic backend (lpvcert.synthesis._conic): log det by exponential cones, exact
equilibration, the conditioning line and the fallback notice."""
from __future__ import annotations

import re

import numpy as np
import pytest

from lpvcert.synthesis import _conic
from lpvcert.synthesis._conic import ConicProblem, Layout


def _logdet_problem(W, D=None):
    """max t s.t. Z <= W (an LMI), log det Z >= t: the optimum is Z = W, t = log det W.  With
    D, the cap is written as D (W - Z) D >= 0 (an exact congruence of the same constraint)."""
    n = len(W)
    D = np.eye(n) if D is None else D
    lay = Layout()
    lay.sym("Z", n)
    lay.scalar("t")
    lay.logdet("ld", n, 1)
    p = ConicProblem(lay)
    p.add_psd("cap", lambda v: (D @ (W - v["Z"]) @ D)[None], [{}], uses=["Z"])
    p.add_logdet("ld", lambda v: v["Z"][None], lambda v: np.atleast_1d(v["t"]), [{}], uses=["Z", "t"])
    p.set_objective(lambda v: -v["t"], uses=["t"])
    return p


W = np.array([[4.0, 1.0, 0.0], [1.0, 9.0, 2.0], [0.0, 2.0, 5.0]])


@pytest.mark.parametrize("solver", ["CLARABEL", "SCS"])
@pytest.mark.parametrize("equilibrate", [False, True])
def test_log_det_by_exponential_cones_is_exact(solver, equilibrate):
    p = _logdet_problem(W)
    z, info = p.solve(solver=solver, fallback=False, equilibrate=equilibrate)
    assert info["status"] == "optimal" and info["size"]["exp_cones"] == 3
    v = p.values(z)
    assert v["t"] == pytest.approx(np.linalg.slogdet(W)[1], abs=1e-6)
    assert np.allclose(v["Z"], W, atol=1e-5)


def test_equilibration_is_exact_on_a_badly_scaled_congruence():
    # the cap written with D = diag(1e4, 1, 1e-3): the same feasible set, data spanning 1e14
    D = np.diag([1e4, 1.0, 1e-3])
    p = _logdet_problem(W, D)
    z, info = p.solve(fallback=False, equilibrate=True)
    assert info["equilibration"]["span_before"] > 1e13
    assert info["equilibration"]["span_after"] < 1e2          # the congruence undone
    assert info["status"] == "optimal"
    assert p.values(z)["t"] == pytest.approx(np.linalg.slogdet(W)[1], abs=1e-6)
    assert info["attempts"][0]["residual"] < 1e-8


def test_residual_measures_the_violation_in_the_original_data():
    p = _logdet_problem(W)
    z, _ = p.solve(fallback=False)
    assert p.residual(z) < 1e-8
    bad = z.copy()
    bad[p.layout.index("Z")] += 0.5                  # Z_11 = W_11 + 0.5: W - Z has eigenvalue ~ -0.5
    ev = np.linalg.eigvalsh(W - p.layout.unpack(bad)["Z"])
    assert p.residual(bad) == pytest.approx(-ev[0] / max(1.0, np.abs(ev).max()), rel=1e-6)


def test_lower_triangular_stack_unpacks():
    lay = Layout()
    lay.lower("D", 3, count=2)
    z = np.arange(1.0, 13.0)
    D = lay.unpack(z)["D"]
    assert D.shape == (2, 3, 3)
    assert np.all(np.triu(D[0], 1) == 0) and D[0][np.tril_indices(3)].tolist() == [1, 2, 3, 4, 5, 6]
    assert D[1][2, 2] == 12.0


def test_failed_attempt_prints_the_conditioning_line_then_the_notice(monkeypatch):
    lines = []

    def broken(*a, **k):
        return None, "solver error: insufficient progress", 30
    monkeypatch.setattr(_conic, "_solve_clarabel", broken)
    p = _logdet_problem(W, np.diag([1e3, 1.0, 1.0]))
    z, info = p.solve(say=lines.append)
    assert [a["name"] for a in info["attempts"]] == ["CLARABEL", "CLARABEL", "SCS"]
    assert [a["equilibrated"] for a in info["attempts"]] == [False, True, False]
    assert info["status"] in ("optimal", "optimal_inaccurate")
    assert p.values(z)["t"] == pytest.approx(np.linalg.slogdet(W)[1], abs=1e-4)
    # each failure: the diagnosis first, in one line, then the notice of what is tried next
    assert len(lines) >= 4 and all("\n" not in s for s in lines)
    assert lines[0].lstrip().startswith("numerical trouble (solver error: insufficient progress)")
    span = float(re.search(r"LMI coefficients span (\S+) in 'cap'", lines[0]).group(1))
    assert span >= 1e6                                 # D W D: 4e6 down to the coefficient 1
    assert "Clarabel stopped without an answer" in lines[1] and "trying Clarabel on the equilibrated data" in lines[1]
    assert "whole problem" in lines[2] and "equilibrated" in lines[2]
    assert "trying SCS" in lines[3]
    assert info["attempts"][0]["conditioning"] == lines[0].strip()


def test_a_clean_infeasibility_is_not_retried_equilibrated():
    lay = Layout()
    lay.scalar("x")
    p = ConicProblem(lay)
    p.add_nonneg("x >= 1", lambda v: np.atleast_1d(v["x"] - 1.0), [{}], uses=["x"])
    p.add_nonneg("x <= 0", lambda v: np.atleast_1d(-v["x"]), [{}], uses=["x"])
    z, info = p.solve(fallback=False)
    assert z is None and info["status"] == "infeasible" and len(info["attempts"]) == 1
