"""A hostile state sequence that hung one step of the compiled kernel (found in session 5 by a
random hypothesis draw of test_runtime_hostile).  The affine ADIP certificate, N = 10, the numba
backend: after x = (1000, 1000, 3.6e-6, 0.1), the step at x = (-1.3e-240, 1000, -1e300, 4.4e-162)
built a condensed QP with infinite entries; the exact terminal QP's multiplier search then
started its doubling from mu0 = inf/inf = nan, which max(0, nan) turned into 0, and 0 * 8 never
passes 1e300.  Fixed in _ell_qp (no path on data that is not finite; the doubling is a bounded
loop); tests/test_bounded_loops.py audits every loop of the runtime.  Run in a child process
with a time limit, so that a regression cannot hang the suite."""
import subprocess
import sys

import pytest

from lpvcert.runtime._numba import numba_available

from conftest import ROOT

SCRIPT = r"""
import numpy as np
from lpvcert.runtime import Controller
c = Controller.from_certificate("certificates/adip.corollary-3.1.affine.json", horizon=10, backend="numba",
                                prove=False)
c.step(np.array([1000.0, 1000.0, 3.558609821917674e-06, 0.1]))
r = c.step(np.array([-1.3110245484245607e-240, 1000.0, -1e+300, 4.4038685256838803e-162]))
assert np.all(np.isfinite(r.u)) and r.flag, (r.u, r.flag)
assert "not finite" in r.flag, r.flag
print("returned")
"""


@pytest.mark.skipif(not numba_available(), reason="numba not installed")
def test_hostile_sequence_step_returns():
    try:
        p = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("the step did not return within 240 s")
    assert p.returncode == 0 and "returned" in p.stdout, p.stderr[-2000:]
