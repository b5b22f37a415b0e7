"""lpvcert.runtime._numba.numba_cached: whether numba's disk cache holds a function's compiled
code, wherever numba keeps it.  The kernels' "cold" flag (the one-line compile notice) comes from
it: with $NUMBA_CACHE_DIR set numba does not write __pycache__ beside the generated module, and a
test of that directory alone called every later process cold.  A tiny module, compiled in one
subprocess and asked about in another, with the cache beside the file and under
$NUMBA_CACHE_DIR."""
import json
import os
import subprocess
import sys

import pytest

from lpvcert.runtime._numba import numba_available

pytestmark = pytest.mark.skipif(not numba_available(), reason="numba not installed")

MODULE = "from numba import njit\n\n\n@njit(cache=True)\ndef twice(x):\n    return 2.0 * x\n"

SCRIPT = r"""
import importlib.util, json, sys
from lpvcert.runtime._numba import numba_cached
spec = importlib.util.spec_from_file_location("tiny_mod", sys.argv[1])
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
before = numba_cached(mod.twice)
value = mod.twice(1.5) if sys.argv[2] == "call" else None
print(json.dumps({"before": before, "value": value}))
"""


def _run(path, what, env):
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(path), what], env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("where", ["beside", "NUMBA_CACHE_DIR"])
def test_cached_after_one_compile_wherever_numba_keeps_it(tmp_path, where):
    src = tmp_path / "mod" / "tiny_mod.py"
    src.parent.mkdir()
    src.write_text(MODULE)
    env = dict(os.environ)
    env.pop("NUMBA_CACHE_DIR", None)
    if where == "NUMBA_CACHE_DIR":
        env["NUMBA_CACHE_DIR"] = str(tmp_path / "nbcache")
    first = _run(src, "call", env)
    second = _run(src, "ask", env)
    assert first == {"before": False, "value": 3.0}
    assert second["before"] is True
    beside = list((src.parent / "__pycache__").glob("tiny_mod.twice-*.nbi")) if (src.parent / "__pycache__").exists() else []
    assert bool(beside) == (where == "beside")             # the case the old test of __pycache__ missed
    # a changed source makes the cache stale: not cached again
    src.write_text(MODULE.replace("2.0 * x", "3.0 * x") + "\n")
    assert _run(src, "ask", env)["before"] is False


def test_not_a_cached_dispatcher_cannot_be_told():
    from lpvcert.runtime._numba import numba_cached

    assert numba_cached(len) is None
