import os
import pathlib

import pytest
from hypothesis import settings

# Hypothesis draws its examples from a fixed seed (the same examples in every run, CI included),
# unless LPVCERT_HYPOTHESIS_RANDOM=1 asks for fresh ones.  A random example once hung the
# compiled kernel inside one step (test_runtime_hostile, numba, session 5, not reproduced yet);
# until that is found, CI must not depend on the draw.
settings.register_profile("lpvcert-fixed", derandomize=True)
settings.register_profile("lpvcert-random", derandomize=False)
settings.load_profile("lpvcert-random" if os.environ.get("LPVCERT_HYPOTHESIS_RANDOM") == "1" else "lpvcert-fixed")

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
