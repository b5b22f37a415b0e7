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
