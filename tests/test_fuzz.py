"""Issue 11, build item 5: the fuzz suite.

Hypothesis strategies for hostile model files, certificates (mutations of the committed
certificates: type changes, deletions, huge numbers, NaN strings, deep nesting, basis
expressions, raw-text corruption), run files, command-line arguments of every command and
runtime states.  Every input runs in a forked child (tests/hostile/harness.py: 10 s alarm,
RLIMIT_AS 1 GiB above the parent) in a scratch folder that is snapshotted before and after:
the case must end with a documented exit code (0, 1, 2; never 3, a signal or a traceback),
with one line on stderr when it fails, and change no file but the outputs it asked for.

The short budget (the default run) fuzzes a few hundred distinct inputs; ``-m slow`` runs the
same properties with ten times as many.  ``test_zz_distinct_inputs`` prints the count.
"""
import copy
import hashlib
import json
import math
import os
import pathlib
import shutil
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / "hostile"))
from harness import changed, preload, run_call, run_cli, snapshot  # noqa: E402

preload()

ROOT = pathlib.Path(__file__).resolve().parents[1]
CERTS = {"c32": ROOT / "certificates" / "example_3_2.corollary-3.1.json",
         "c32z": ROOT / "certificates" / "example_3_2.theorem-3.2.json",
         "c71": ROOT / "certificates" / "example_7_4.theorem-7.1.json",
         "cio": ROOT / "certificates" / "robot_io.theorem-5.1.json"}
MODELS = {"m32": ROOT / "examples" / "example_3_2.toml", "mio": ROOT / "examples" / "robot_io.toml"}
RUN = ROOT / "runs" / "example_3_2.corollary-3.1.run.json"

SEEN = {}                                   # kind -> set of sha256 of the distinct inputs


def seen(kind, data):
    h = hashlib.sha256(data if isinstance(data, bytes) else repr(data).encode()).hexdigest()
    SEEN.setdefault(kind, set()).add(h)


def fuzz_settings(n):
    return settings(max_examples=n, deadline=None, database=None, derandomize=True,
                    suppress_health_check=list(HealthCheck))


FAST = {"cert": 120, "verify": 20, "text": 40, "model": 70, "cli": 50, "run": 40, "state": 40}


def budget(kind, slow=False):
    return FAST[kind] * (10 if slow else 1)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    for k, p in CERTS.items():
        shutil.copy(p, d / f"{k}.json")
    for k, p in MODELS.items():
        shutil.copy(p, d / f"{k}.toml")
    shutil.copy(RUN, d / "r.json")
    return d


def contract(res, what, codes=(0, 1, 2)):
    """No signal (time/memory limit), no traceback, a documented exit code, and one line on
    stderr for a failure (exit 1 may also be a plain 'no' on stdout)."""
    assert res.signal is None, f"{what}: killed by signal {res.signal}: {res.describe()}"
    assert "Traceback" not in res.err, f"{what}: traceback\n{res.err[-3000:]}"
    assert res.code in codes, f"{what}: exit {res.code}: {res.describe()}"
    errors = [l for l in res.lines if "warning:" not in l]
    if res.code == 2:
        assert len(errors) == 1, f"{what}: expected one line: {res.lines}"
    if res.code == 1:
        assert len(errors) <= 1, f"{what}: expected at most one line: {res.lines}"


def isolated(folder, fn, outputs=(), what=""):
    """Run fn in a child in ``folder``; nothing but ``outputs`` may change; -> Outcome."""
    before = snapshot(folder)
    res = run_call(fn, cwd=folder)
    diff = changed(before, snapshot(folder), allowed=outputs)
    for p in diff:                                   # clean up before failing (the folder is shared)
        full = os.path.join(folder, p)
        if os.path.isfile(full) and p not in before:
            os.unlink(full)
    assert not diff, f"{what}: files changed: {diff}"
    return res


# ------------------------------------------------------------------------ hostile values
HOSTILE_EXPR = ["10**10**10", "rho1**99999999", "(" * 500 + "rho1" + ")" * 500, "rho1" + "*rho1" * 300,
                "factorial(100000)", "__import__('os').system('touch pwned')", "lambda: 0", "rho1.__class__",
                "exp(exp(exp(1000)))", "1/0", "zoo", "nan", "oo", "I", "rho1 +", "", " ", "afine", "rho9",
                "1e999999", "9" * 5000, "sqrt(-1)", "log(0)", "rho1 if 1 else 0", "Piecewise((1, rho1 > 0))",
                "x1", "u", "\x00", "rho1\nrho2", "é", "rho1; import os", "[rho1]", "{}", "rho1**(1/3)"]

HUGE_INT = int("9" * 400)


DEEP = "__lpvcert_fuzz_deep_%d__"


def deep(depth):
    """A value nested ``depth`` brackets deep: a marker here, brackets in the JSON text (dumps)."""
    return DEEP % depth


def dumps(obj):
    import re
    text = json.dumps(obj, allow_nan=True)
    return re.sub(r'"__lpvcert_fuzz_deep_(\d+)__"', lambda m: "[" * int(m.group(1)) + "0" + "]" * int(m.group(1)), text)


hostile_value = st.one_of(
    st.sampled_from([None, True, False, 0, -1, 1, 2, 401, 402, 100000, 10 ** 9, 1e9, -1e-300, 1e308, -1e308,
                     HUGE_INT, 1.5, "abc", "NaN", "nan", "inf", "-inf", "Infinity", "1e999", "", "0x10", " 1",
                     [], {}, [[]], [[1, 2], [3]], [["1", "0"], ["0", "1"]], {"basis": ["1"]},
                     {"basis": ["1"], "coefficients": []}, "x" * 100_000]),
    st.sampled_from(HOSTILE_EXPR),
    st.builds(deep, st.integers(30, 100_000)),
    st.builds(lambda n: [0.0] * n, st.sampled_from([0, 1, 3, 401, 100_000, 1_000_000])),
    st.builds(lambda n, m: [[1.0] * m for _ in range(n)], st.integers(0, 450), st.integers(0, 450)),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2 ** 70), 2 ** 70),
    st.text(max_size=30),
)


def paths_of(obj, prefix=(), out=None, limit=4000):
    """Every path (tuple of keys/indexes) into a JSON object, lists sampled (first, second, last)."""
    out = [] if out is None else out
    if len(out) >= limit:
        return out
    out.append(prefix)
    if isinstance(obj, dict):
        for k, v in obj.items():
            paths_of(v, prefix + (k,), out, limit)
    elif isinstance(obj, list) and obj:
        for i in sorted({0, min(1, len(obj) - 1), len(obj) - 1}):
            paths_of(obj[i], prefix + (i,), out, limit)
    return out


def get_at(obj, path):
    for k in path:
        obj = obj[k]
    return obj


def apply(obj, path, op, value):
    obj = copy.deepcopy(obj)
    if not path:
        return value if op == "set" else obj
    parent = get_at(obj, path[:-1])
    key = path[-1]
    if op == "delete":
        del parent[key]
    elif op == "set":
        parent[key] = value
    elif op == "wrap":
        parent[key] = [parent[key]]
    elif op == "stringify":
        parent[key] = json.dumps(parent[key])[:1000]
    elif op == "scale":
        v = parent[key]
        parent[key] = v * 1e300 if isinstance(v, (int, float)) and not isinstance(v, bool) else value
    elif op == "negate":
        v = parent[key]
        parent[key] = -v if isinstance(v, (int, float)) and not isinstance(v, bool) else value
    return obj


CERT_DATA = {k: json.loads(p.read_text()) for k, p in CERTS.items()}
CERT_PATHS = {k: [p for p in paths_of(v) if p] for k, v in CERT_DATA.items()}


@st.composite
def cert_mutation(draw, certs=None):
    which = draw(st.sampled_from(sorted(certs or CERT_DATA)))
    cert = CERT_DATA[which]
    muts = []
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(CERT_PATHS[which]))
        # the interesting parts more often: settings, result, bases
        if draw(st.booleans()):
            focus = [p for p in CERT_PATHS[which] if p[0] in ("settings", "result")]
            path = draw(st.sampled_from(focus))
        op = draw(st.sampled_from(["delete", "set", "set", "set", "wrap", "stringify", "scale", "negate"]))
        value = draw(hostile_value)
        if draw(st.integers(0, 4)) == 0 and which != "c71":          # a basis expression
            key = draw(st.sampled_from(["Y", "X"]))
            path, op = ("result", key, "basis", draw(st.integers(0, 2))), "set"
            value = draw(st.sampled_from(HOSTILE_EXPR))
        muts.append((path, op, value))
    return which, muts


def mutated_text(which, muts):
    obj = CERT_DATA[which]
    for path, op, value in muts:
        try:
            obj = apply(obj, path, op, value)
        except (KeyError, IndexError, TypeError):
            pass
    return dumps(obj)


def _read_case(folder, data):
    """The validation stage (what every command does first): lpvcert.methods.read, failures
    classified as the CLI does."""
    (folder / "bad.json").write_bytes(data)
    seen("certificate", data)

    def fn():
        from lpvcert import methods
        from lpvcert.cli import _line, classify
        try:
            methods.read("bad.json")
        except BaseException as exc:             # noqa: BLE001 - classified like lpvcert.cli.main
            code, text = classify(exc)
            print(f"lpvcert verify: {'error' if code == 2 else 'internal error'}: {_line(text)}", file=sys.stderr)
            return code
        return 0
    res = isolated(folder, fn, what="read")
    contract(res, f"reading a mutated certificate ({len(data)} bytes)", codes=(0, 2))


def _verify_case(folder, data):
    """End to end: lpvcert verify on the grid (the proof is the verifier's own budget)."""
    (folder / "bad.json").write_bytes(data)
    seen("certificate", data)
    argv = ["verify", "bad.json", "--sampled", "--quiet", "--grid", "3"]
    res = isolated(folder, lambda: __import__("lpvcert.cli", fromlist=["main"]).main(argv), what="verify")
    contract(res, f"verify of a mutated certificate ({len(data)} bytes)")
    assert not (folder / "pwned").exists()


@fuzz_settings(budget("cert"))
@given(case=cert_mutation(certs=("c32", "c32z", "c71")))
def test_mutated_certificates(folder, case):
    _read_case(folder, mutated_text(*case).encode())


@fuzz_settings(budget("verify"))
@given(case=cert_mutation(certs=("c32",)))
def test_mutated_certificates_verified(folder, case):
    _verify_case(folder, mutated_text(*case).encode())


@pytest.mark.slow
@fuzz_settings(budget("cert", slow=True))
@given(case=cert_mutation())
def test_mutated_certificates_verified_long(folder, case):
    _verify_case(folder, mutated_text(*case).encode())


@st.composite
def text_corruption(draw):
    which = draw(st.sampled_from(sorted(CERTS)))
    raw = CERTS[which].read_bytes()
    kind = draw(st.sampled_from(["truncate", "insert", "replace", "nest", "bom", "number"]))
    pos = draw(st.integers(0, len(raw)))
    if kind == "truncate":
        return raw[:pos]
    if kind == "insert":
        return raw[:pos] + draw(st.binary(min_size=1, max_size=20)) + raw[pos:]
    if kind == "replace":
        return raw[:pos] + draw(st.sampled_from([b"NaN", b"Infinity", b"-Infinity", b"1e999", b"\xff", b"\x00",
                                                 b"}", b"]", b'"', b"9" * 6000])) + raw[pos + 1:]
    if kind == "nest":
        d = draw(st.integers(60, 200_000))
        return b"[" * d + b"]" * draw(st.sampled_from([0, d]))
    if kind == "bom":
        return b"\xef\xbb\xbf" + raw
    return raw.replace(b'"alpha": ', b'"alpha": ' + draw(st.sampled_from([b"1" * 5000 + b", \"z\": ", b"-0, \"z\": ",
                                                                            b"1e-400, \"z\": "])), 1)


@fuzz_settings(budget("text"))
@given(data=text_corruption())
def test_corrupted_certificate_text(folder, data):
    _read_case(folder, data)


# ------------------------------------------------------------------------ model files
MODEL_TEXT = {k: p.read_text() for k, p in MODELS.items()}


@st.composite
def model_mutation(draw):
    which = draw(st.sampled_from(sorted(MODEL_TEXT)))
    lines = MODEL_TEXT[which].splitlines()
    for _ in range(draw(st.integers(1, 3))):
        i = draw(st.integers(0, len(lines) - 1))
        line = lines[i]
        kind = draw(st.sampled_from(["value", "value", "expr", "delete", "dup", "section", "grid"]))
        if kind == "value" and "=" in line:
            v = draw(st.sampled_from(['"abc"', "nan", "inf", "-inf", "1e999", "[]", "{}", "[[1, 2], [3]]",
                                      "[-1e308, 1e308]", '"' + "x" * 5000 + '"', "1" * 5000, "true", "0",
                                      "[" * 2000 + "]" * 2000, '"10**10**10"', "[0.2, -0.2]", '["1", "0"]']))
            lines[i] = line.split("=")[0] + "= " + v
        elif kind == "expr" and "=" in line:
            lines[i] = line.split("=")[0] + "= " + json.dumps(draw(st.sampled_from(HOSTILE_EXPR)))
        elif kind == "delete":
            del lines[i]
        elif kind == "dup":
            lines.insert(i, line)
        elif kind == "section":
            lines.insert(i, draw(st.sampled_from(["[bogus]", "[synthesis]", "[[x]]", "[matrices", "a.b.c = 1"])))
        else:
            lines.append(draw(st.sampled_from(["[synthesis]\ngrid = 1000000000", "[synthesis]\ngrid = -3",
                                               "[synthesis]\nhorizon = 1e9", "[synthesis]\nbasis = \"afine\"",
                                               "[synthesis]\npmax = nan", "[synthesis]\nobjective = [1]"])))
        if not lines:
            lines = [""]
    return "\n".join(lines) + "\n"


def _model_case(folder, text):
    (folder / "bad.toml").write_text(text)
    seen("model", text)

    def fn():
        from lpvcert.cli import _line
        from lpvcert.model import ModelError, load_model
        try:
            load_model("bad.toml")
        except ModelError as exc:
            print(f"lpvcert: error: {_line(exc)}", file=sys.stderr)
            return 2
        return 0
    res = isolated(folder, fn, what="load_model")
    contract(res, "load_model of a mutated model file", codes=(0, 2))


@fuzz_settings(budget("model"))
@given(text=model_mutation())
def test_mutated_model_files(folder, text):
    _model_case(folder, text)


@pytest.mark.slow
@fuzz_settings(budget("model", slow=True))
@given(text=model_mutation())
def test_mutated_model_files_long(folder, text):
    _model_case(folder, text)


# ------------------------------------------------------------------------ command-line arguments
NUMBERS = ["0", "1", "2", "3", "-1", "-3", "-1e-3", "1e-3", "nan", "inf", "-inf", "1e999", "abc", "", "10**9",
           "1000000000", "401", "402", "99999999999999999999", "0x10", "--", "-", "1,2", "1e308", "."]
PATHS = ["c32.json", "c71.json", "cio.json", "m32.toml", "r.json", ".", "missing.json", "/dev/null", "/dev/zero",
         "c32.json/x", "out/", "", "x" * 300, "o.json", "o.csv", "o.html", "o.pdf", "/proc/self/status"]

OPTIONS = {
    "verify": {"--grid": NUMBERS, "--max-cells": NUMBERS, "--proof-time": NUMBERS, "--json": None,
               "--bogus": None, "--sampled": None},
    "synthesize": {"--grid": NUMBERS, "--pmax": NUMBERS, "--basis": ["afine", "constant,", ",", "rho9", "10**10**10",
                                                                     "rho1" * 200, "affine"],
                   "--method": ["corolary-3.1", "theorem-7.1", "theorem-5.1", "x"], "--horizon": NUMBERS,
                   "--objective": ["1,nan", "-1,2", "1", "pmax", "1,2,3"], "--margin": NUMBERS,
                   "--out": PATHS, "--max-rounds": NUMBERS, "--time-budget": NUMBERS, "--verify-grid": NUMBERS},
    "simulate": {"--x0": NUMBERS, "--steps": NUMBERS, "--horizon": NUMBERS, "--iterations": NUMBERS,
                 "--tol": NUMBERS, "--horizon-scan": NUMBERS, "--reference": NUMBERS + ["1,2@0;3@x", "0.1@1e9"],
                 "--terminal-weight-scale": NUMBERS, "--grid": NUMBERS, "--kernel": ["numpy", "numba", "x"],
                 "--plant": ["model", "nonlinear", "x"], "--out": PATHS, "--csv": PATHS, "--strict": None,
                 "--no-terminal-constraint": None},
    "report": {"--run": PATHS, "--format": ["html", "pdf", "x"], "--out": PATHS, "--grid": NUMBERS},
}
# what makes a valid call cheap: synthesis never reaches the solver, reports never render
BASE = {"verify": ["--sampled", "--quiet", "--grid", "3"],
        "synthesize": ["--quiet", "--grid", "100000"],
        "simulate": ["--sampled", "--kernel", "numpy", "--steps", "2"],
        "report": ["--sampled", "--quiet", "--run", "bad.run.json"]}


@st.composite
def cli_call(draw):
    cmd = draw(st.sampled_from(sorted(OPTIONS)))
    src = draw(st.sampled_from(PATHS[:6] + ["missing.json"]))
    argv = [cmd, src]
    opts = OPTIONS[cmd]
    for _ in range(draw(st.integers(1, 4))):
        flag = draw(st.sampled_from(sorted(opts)))
        argv.append(flag)
        vals = opts[flag]
        if vals is not None:
            for _ in range(draw(st.integers(1, 2)) if flag in ("--x0", "--reference", "--run") else 1):
                argv.append(draw(st.sampled_from(vals)))
    return argv + BASE[cmd]


def _outputs(argv):
    outs = []
    for i, a in enumerate(argv[:-1]):
        if a in ("--out", "--csv"):
            outs.append(argv[i + 1])
    return [os.path.normpath(o) for o in outs if o and not o.startswith("/")]


def _cli_case(folder, argv):
    (folder / "bad.run.json").write_text('{"schema": "lpvcert.run/1", "x": [[0, 0]], "u": []}')
    seen("cli", tuple(argv))
    outs = _outputs(argv) + ["bad.run.json"]
    existed = {o for o in outs if os.path.lexists(folder / o)}
    res = isolated(folder, lambda: __import__("lpvcert.cli", fromlist=["main"]).main(argv), outputs=outs,
                   what=" ".join(argv))
    contract(res, " ".join(argv)[:200])
    for o in outs:
        if o not in existed and os.path.isfile(folder / o):
            os.unlink(folder / o)
    assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")


@fuzz_settings(budget("cli"))
@given(argv=cli_call())
def test_random_arguments(folder, argv):
    _cli_case(folder, argv)


@pytest.mark.slow
@fuzz_settings(budget("cli", slow=True))
@given(argv=cli_call())
def test_random_arguments_long(folder, argv):
    _cli_case(folder, argv)


# ------------------------------------------------------------------------ run files
RUN_DATA = json.loads(RUN.read_text())
RUN_DATA = {k: (v[:6] if isinstance(v, list) else v) for k, v in RUN_DATA.items() if k != "predictions"}
RUN_PATHS = [p for p in paths_of(RUN_DATA) if p]


@st.composite
def run_mutation(draw):
    obj = RUN_DATA
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(RUN_PATHS))
        try:
            obj = apply(obj, path, draw(st.sampled_from(["delete", "set", "set", "wrap", "stringify", "scale"])),
                        draw(hostile_value))
        except (KeyError, IndexError, TypeError):
            pass
    return dumps(obj)


def _run_case(folder, text):
    (folder / "bad.run.json").write_text(text)
    seen("run", text)

    def fn():
        from lpvcert.certificate import Certificate
        from lpvcert.cli import _line
        from lpvcert.report.runs import RunError, check_against, load_run
        cert = Certificate.read("c32.json")
        try:
            check_against(load_run("bad.run.json"), cert.sha256, cert.model_sha256, cert.model)
        except RunError as exc:
            print(f"lpvcert report: error: {_line(exc)}", file=sys.stderr)
            return 2
        return 0
    contract(isolated(folder, fn, what="load_run"), "load_run of a mutated run file", codes=(0, 2))


@fuzz_settings(budget("run"))
@given(text=run_mutation())
def test_mutated_run_files(folder, text):
    _run_case(folder, text)


# ------------------------------------------------------------------------ runtime states
@pytest.fixture(scope="module")
def controller():
    from lpvcert.runtime import controller_for, load_verified
    return controller_for(load_verified(str(CERTS["c32"]), prove=False), backend="numpy")


state_value = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, 1e300, -1e300,
                                                                                         5e-324, 0.2, -0.2, 1e3]))


@fuzz_settings(budget("state"))
@given(x=st.one_of(st.lists(state_value, min_size=2, max_size=2), st.lists(state_value, max_size=4)))
def test_runtime_steps_on_hostile_states(controller, x):
    """The runtime's contract: step() returns a finite input within the bounds for every state of
    the right size (nan, inf, huge, outside the box), and a ControllerError for a wrong size."""
    seen("state", tuple(x))

    def fn():
        from lpvcert.runtime.controller import ControllerError
        controller.reset()
        for _ in range(2):
            try:
                r = controller.step(np.asarray(x, float))
            except ControllerError as exc:
                print(f"lpvcert: error: {exc}", file=sys.stderr)
                return 2
            u = np.asarray(r.u, float)
            lo, hi = controller.model.input_bounds[:, 0], controller.model.input_bounds[:, 1]
            if not (np.all(np.isfinite(u)) and np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)):
                print(f"u = {u} is not finite within the bounds", file=sys.stderr)
                return 3
        return 0
    res = run_call(fn)
    contract(res, f"step({x})", codes=(0,) if len(x) == 2 else (2,))


@pytest.mark.parametrize("x0", ["0.19 0.19", "-0.2 0.2", "1e300 0", "-1e-300 5e-324", "0.5 -0.5", "1e6 1e6"])
def test_simulate_hostile_initial_states(folder, x0):
    argv = ["simulate", "c32.json", "--sampled", "--kernel", "numpy", "--steps", "3", "--x0", *x0.split()]
    seen("cli", tuple(argv))
    res = isolated(folder, lambda: __import__("lpvcert.cli", fromlist=["main"]).main(argv), what=x0)
    contract(res, " ".join(argv), codes=(0,))


def test_zz_distinct_inputs():
    """The count of distinct hostile inputs of this file (printed; at least 300 in the short run)."""
    counts = {k: len(v) for k, v in SEEN.items()}
    total = sum(counts.values())
    print(f"\nfuzz: {total} distinct hostile inputs: {counts}")
    if len(counts) >= 5:                        # the whole file ran
        assert total >= 300, counts
