import os
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


@pytest.fixture
def examples():
    return EXAMPLES


def lti_spec(**over):
    """Example 3.2 linearized at the origin, as an LTI model (no parameters)."""
    spec = {"name": "lti-3.2", "type": "state-space", "time": "discrete", "states": ["x1", "x2"],
            "inputs": ["u"], "parameters": [],
            "matrices": {"A": [["4/3", "-2/3"], ["1", "0"]], "B": [["0.1"], ["0"]]},
            "parameter_set": {}, "input_bounds": {"u": [-0.1, 0.1]},
            "state_bounds": {"x1": [-0.2, 0.2], "x2": [-0.2, 0.2]},
            "cost": {"Q": [[0.4444444444444444, -0.6666666666666666], [-0.6666666666666666, 1.0]], "R": [[0.001]]}}
    spec.update(over)
    return spec
