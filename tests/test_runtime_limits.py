"""Bounded memory by construction: a horizon whose condensed QP would not fit the runtime's
workspace limit is refused with the controller's own error before anything is allocated (it
was a MemoryError out of the constructor, attack wave 6)."""
import tracemalloc

import pytest

from lpvcert.model import load_model
from lpvcert.runtime import Controller, ControllerError
from lpvcert.runtime.controller import MAX_WORKSPACE_BYTES, _check_size
from lpvcert.runtime.io import IOController
from lpvcert.runtime.velocity import VelocityController, VelocityControllerError

from conftest import EXAMPLES


@pytest.mark.parametrize("cls, model, err", [
    (Controller, "adip.toml", ControllerError),
    (IOController, "robot_io.toml", ControllerError),
    (VelocityController, "robot_velocity.toml", VelocityControllerError),
])
def test_a_horizon_beyond_the_workspace_limit_is_refused_before_allocating(cls, model, err):
    m = load_model(EXAMPLES / model)
    tracemalloc.start()
    try:
        with pytest.raises(err, match=r"horizon 30000 needs a workspace of about [0-9.]+ GiB"):
            cls(m, 30000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64 << 20                      # refused from the sizes, not by running out


def test_the_limit_is_the_estimate_of_the_condensed_qp():
    # N m = 8192 inputs: four 8192^2 float64 matrices are 2 GiB, over the limit with Gamma; half fits
    with pytest.raises(ControllerError):
        _check_size(8192, 1, 1)
    _check_size(4096, 4, 1)
    assert MAX_WORKSPACE_BYTES == 2 << 30


@pytest.mark.skipif(not __import__("lpvcert.runtime._numba", fromlist=["x"]).numba_available(),
                    reason="numba not installed")
@pytest.mark.parametrize("hessian", ["exact", "gauss-newton"])
def test_the_exact_controller_compiles_nothing_inside_a_step(hessian):
    """Every kernel an exact step can call is compiled (or loaded) when the controller is built:
    the condensed path's steps, the unconstrained loop and a hostile state add no signature to
    any of the generated module's functions (a lazy compile inside a step took 27 s on a cold
    cache, attack wave 6)."""
    import numpy as np

    from lpvcert.runtime.exact import ExactController

    m = load_model(EXAMPLES / "example_3_2.toml")
    ctrls = [ExactController.uncertified(m, 6, iterations=3, hessian=hessian, step=step, backend="numba")
             for step in ("condensed", "riccati")]
    ns = ctrls[0].prediction._ns
    fns = {k: v for k, v in ns.items() if hasattr(v, "signatures") and hasattr(v, "py_func")}
    assert {"trajectory", "newton_term", "gauss_newton"} <= set(fns)
    before = {k: len(v.signatures) for k, v in fns.items()}
    assert all(before[k] >= 1 for k in ("trajectory", "newton_term", "gauss_newton"))
    for c in ctrls:
        for x in ([0.2, -0.1], [0.15, -0.05], [np.nan, 0.0], [1e300, -1e300], [0.1, 0.0]):
            c.step(np.array(x))
    after = {k: len(v.signatures) for k, v in fns.items()}
    assert {k: (before[k], after[k]) for k in fns if after[k] != before[k]} == {}
