"""The exact-qLMPC kernels' disk cache (lpvcert.runtime.exact._compiled_namespace).

The generated module is written once into the kernel cache directory ($LPVCERT_CACHE_DIR) and
numba caches its compiled functions beside it: a second process imports the same file and
loads exact_step from numba's cache (cache hits, no misses) instead of compiling it (and
generates no code: the module's name comes from the model and the code's hash), with the same
numbers; the first process says on stderr that it compiles.  Without a writable directory
the module is built in memory.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from lpvcert.model import load_model
from lpvcert.runtime._numba import numba_available

from conftest import EXAMPLES

pytestmark = pytest.mark.skipif(not numba_available(), reason="numba not installed")

SCRIPT = r"""
import json, sys
import numpy as np
from lpvcert.model import load_model
from lpvcert.runtime.exact import ExactController
m = load_model(sys.argv[1])
c = ExactController.uncertified(m, 6, iterations=3, hessian="gauss-newton")
rs = [c.step(np.array([0.2, -0.1])), c.step(np.array([0.15, -0.05]))]
ns = c.prediction._ns
st = ns["exact_step"].stats
print(json.dumps({"cold": bool(c.prediction.cold), "file": ns["__file__"], "u": [r.u.tolist() for r in rs],
                  "U": [r.U.tolist() for r in rs], "flags": [r.flag for r in rs],
                  "hits": sum(st.cache_hits.values()), "misses": sum(st.cache_misses.values()),
                  "generated": c.prediction._psrc is not None}))
"""


def _run(env):
    p = subprocess.run([sys.executable, "-c", SCRIPT, str(EXAMPLES / "example_3_2.toml")], env=env,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1]), p.stderr


def test_second_process_loads_the_cached_exact_kernels(tmp_path):
    from lpvcert.runtime.exact import ExactController

    env = dict(os.environ, LPVCERT_CACHE_DIR=str(tmp_path / "kernels"))
    first, err1 = _run(env)
    second, err2 = _run(env)
    assert first["cold"] and "compiling the exact-qLMPC kernels" in err1 and first["generated"]
    assert not second["generated"]                                 # the module file, no code generation
    assert first["misses"] >= 1 and first["hits"] == 0
    assert not second["cold"] and "exact-qLMPC" not in err2
    assert second["file"] == first["file"] and os.path.dirname(first["file"]) == str(tmp_path / "kernels")
    assert second["hits"] >= 1 and second["misses"] == 0          # exact_step came from numba's cache
    assert second["u"] == first["u"] and second["U"] == first["U"] and first["flags"] == ["", ""]
    # the same steps by the generated code run as Python
    c = ExactController.uncertified(load_model(EXAMPLES / "example_3_2.toml"), 6, iterations=3,
                                    hessian="gauss-newton", backend="python")
    for x, u, U in zip(([0.2, -0.1], [0.15, -0.05]), first["u"], first["U"]):
        r = c.step(np.array(x))
        assert np.abs(r.u - u).max() <= 1e-12 and np.abs(r.U - np.array(U)).max() <= 1e-12


def test_unwritable_cache_builds_the_module_in_memory(monkeypatch, tmp_path):
    """cache_dir() None: the module is exec'd in memory (numba without its disk cache, nothing
    compiled until a step runs); a second prediction of the model reuses it."""
    import lpvcert.runtime._numba as nb
    from lpvcert.runtime.exact import ExactPrediction

    monkeypatch.setattr(nb, "cache_dir", lambda: None)
    for k in [k for k in sys.modules if k.startswith("lpvcert_exact_")]:
        monkeypatch.delitem(sys.modules, k)            # (restored afterwards)
    model = load_model(EXAMPLES / "example_3_2.toml")
    p = ExactPrediction(model, "qlpv", "numba")
    assert "__file__" not in p._ns and p._ns["__name__"].startswith("lpvcert_exact_")
    assert type(p._ns["exact_step"]).__name__ == "CPUDispatcher" and not p._ns["exact_step"].signatures
    assert not p._ns["exact_step"].targetoptions.get("cache")
    q = ExactPrediction(model, "qlpv", "numba")
    assert q._ns is p._ns and not q.cold


def test_damaged_module_file_is_generated_again(monkeypatch, tmp_path):
    """A module file in the cache that does not import (truncated, edited): it is written again
    from the generated source and imported from the file, with the same functions."""
    from lpvcert.runtime import exact

    monkeypatch.setenv("LPVCERT_CACHE_DIR", str(tmp_path))
    for k in [k for k in sys.modules if k.startswith("lpvcert_exact_")]:
        monkeypatch.delitem(sys.modules, k)
    model = load_model(EXAMPLES / "example_3_2.toml")
    p = exact.ExactPrediction(model, "qlpv", "numba")
    path = p._ns["__file__"]
    assert os.path.dirname(path) == str(tmp_path)
    name = p._ns["__name__"]
    monkeypatch.delitem(sys.modules, name)
    with open(path, "w") as fh:
        fh.write("def broken(:\n")
    q = exact.ExactPrediction(model, "qlpv", "numba")
    assert q._ns["__file__"] == path and q._ns["__name__"] == name
    assert type(q._ns["exact_step"]).__name__ == "CPUDispatcher"
    assert open(path).read().rstrip().endswith(f"_LPVCERT_END = {name!r}")


@pytest.mark.parametrize("content", [None, "", "def broken(:\n", "X = 1\n", "X = 1\n_LPVCERT_END = 'other'\n",
                                     "X = 1\n_LPVCERT_END = 'lpvcert_t_mod'"[:-3]])
def test_load_generated_replaces_what_is_not_the_module(tmp_path, content):
    """lpvcert.runtime._numba.load_generated (both kernel caches): a missing, empty, damaged,
    stale (imports, lacks the end mark, or has another module's) or truncated file is written
    again from the source and imported; the damaged text never survives."""
    from lpvcert.runtime._numba import load_generated
    path = tmp_path / "lpvcert_t_mod.py"
    if content is not None:
        path.write_text(content)
    sys.modules.pop("lpvcert_t_mod", None)
    try:
        mod = load_generated("lpvcert_t_mod", str(path), lambda: "X = 41 + 1\n")
        assert mod is not None and mod.X == 42 and mod.__file__ == str(path)
        assert path.read_text() == "X = 41 + 1\n\n_LPVCERT_END = 'lpvcert_t_mod'\n"
        sys.modules.pop("lpvcert_t_mod", None)
        again = load_generated("lpvcert_t_mod", str(path), lambda: "X = 0\n")    # a good file is used as is
        assert again.X == 42
    finally:
        sys.modules.pop("lpvcert_t_mod", None)


def test_load_generated_gives_none_when_the_source_does_not_import(tmp_path):
    from lpvcert.runtime._numba import load_generated
    sys.modules.pop("lpvcert_t_bad", None)
    assert load_generated("lpvcert_t_bad", str(tmp_path / "lpvcert_t_bad.py"), lambda: "raise ValueError('x')\n") is None
    assert "lpvcert_t_bad" not in sys.modules
