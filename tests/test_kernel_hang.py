"""A hostile state sequence that hangs one step of the compiled kernel (found in session 5 by a
random hypothesis draw of test_runtime_hostile; not fixed yet).  The affine ADIP certificate,
N = 10, the numba backend: after x = (1000, 1000, 3.6e-6, 0.1) the step at
x = (-1.3e-240, 1000, -1e300, 4.4e-162) never returns (py-spy: CompiledEngine._resolve ->
_run(BUILD), code NEED_TERM each time).  Run in a child process with a time limit, so that the
suite itself cannot hang; slow (it waits for the limit) and a strict xfail until fixed."""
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
assert np.all(np.isfinite(r.u)) and r.flag
print("returned")
"""


@pytest.mark.slow
@pytest.mark.skipif(not numba_available(), reason="numba not installed")
@pytest.mark.xfail(strict=True, reason="one compiled step never returns on this hostile sequence (bounded time)")
def test_hostile_sequence_step_returns():
    try:
        p = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=240)
    except subprocess.TimeoutExpired:
        pytest.fail("the step did not return within 240 s")
    assert p.returncode == 0 and "returned" in p.stdout, p.stderr[-2000:]
