"""A solver that fails is named, in lpvcert's words, before the next one is tried."""
from __future__ import annotations

import cvxpy as cp

from lpvcert.synthesis._lmi import explain, fallback_notice, solve


def test_fallback_is_announced_with_the_reason(monkeypatch):
    lines = []
    x = cp.Variable()
    prob = cp.Problem(cp.Minimize(x), [x >= 1])
    real = cp.Problem.solve

    def flaky(self, solver=None, **kw):
        if solver == "CLARABEL":
            raise cp.error.SolverError("Solver 'CLARABEL' failed. Try another solver, or solve with verbose=True")
        return real(self, solver=solver, **kw)

    monkeypatch.setattr(cp.Problem, "solve", flaky)
    info = solve(prob, solver="CLARABEL", say=lines.append)
    assert info["name"] == "SCS" and info["status"] in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
    assert abs(x.value - 1.0) < 1e-5
    assert len(lines) == 1 and "Clarabel stopped without an answer" in lines[0] and "trying SCS" in lines[0]
    assert "verbose=True" not in lines[0]                 # not the solver's own unactionable hint


def test_explain_names_the_kind_of_failure():
    assert "infeasible" in explain("CLARABEL", "infeasible")
    assert "inaccurate" in explain("SCS", "optimal_inaccurate")
    assert "unbounded" in fallback_notice("CLARABEL", "unbounded", "SCS")
