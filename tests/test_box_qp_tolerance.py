"""The compiled box QP releases a wrongly held bound whatever the size of the other rows of g.

An unstable plant's free response makes the far rows of g (and their bound multipliers) huge
(max |g| ~ 2e11 on the ADIP from x = [0.9, 0, 0, 0]); a release tolerance taken from max |g|
kept a bound with multiplier -14 held (U off by 2e-3).  Here the optimum u* is constructed
(so it is known exactly): moderate H, some held inputs with multipliers of 1e11, one input
strictly inside its box but held at its lower bound by the warm start."""
from __future__ import annotations

import numpy as np
import pytest

from lpvcert.runtime._numba import numba_available

pytestmark = pytest.mark.skipif(not numba_available(), reason="numba not installed")


def _instance(seed, nv=20):
    rng = np.random.default_rng(seed)
    Qm, _ = np.linalg.qr(rng.standard_normal((nv, nv)))
    H = Qm @ np.diag(rng.uniform(1.0, 10.0, nv)) @ Qm.T             # eigenvalues in [1, 10]
    H = 0.5 * (H + H.T)
    lb, ub = -np.ones(nv), np.ones(nv)
    act = rng.choice([-1, 0, 1], nv)
    j = int(np.flatnonzero(act == 0)[0])                               # free at the optimum
    u = np.where(act < 0, lb, np.where(act > 0, ub, rng.uniform(-0.5, 0.5, nv)))
    u[j] = lb[j] + 0.5
    lam = np.where(act < 0, 1.0, np.where(act > 0, -1.0, 0.0)) * rng.uniform(1.0, 3.0, nv)
    big = np.flatnonzero(act != 0)[:3]
    lam[big] *= 1e11                                                   # huge multipliers (far rows)
    g = -H @ u + lam                                                   # grad = H u* + g = lam
    warm = act.copy()
    warm[j] = -1                                                       # held wrongly by the warm start
    return H, g, lb, ub, u, warm


@pytest.mark.parametrize("seed", range(8))
def test_box_qp_releases_bound_next_to_huge_rows(seed):
    from lpvcert.runtime._numba import _box_qp
    H, g, lb, ub, ustar, warm = _instance(seed)
    nv = len(g)
    u = np.clip(ustar + 0.1, lb, ub)
    act = warm.astype(np.int64)
    scratch = (np.zeros((nv, nv)), np.zeros(nv), np.zeros(nv, np.int64), np.zeros(nv, np.int64))
    st, _ = _box_qp(H, g, lb, ub, u, act, 10 * nv + 50, *scratch)
    assert st == 0
    # the constructed optimum (unique: H > 0); the rounding of g + H u is ~1e-16 * 1e11
    assert np.max(np.abs(u - ustar)) <= 1e-6
