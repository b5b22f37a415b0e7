"""Issue 11: the named hostile cases of the command line, certificate and run-file surfaces.

Each case runs ``lpvcert.cli.main`` in a forked child (tests/hostile/harness.py: 10 s alarm,
1 GiB address space above the parent) inside a scratch folder holding copies of a model, two
certificates and a run file, and asserts the contract of docs/cli.md: the documented exit code,
one line on stderr naming the problem, no traceback, and no file changed but the requested
output.
"""
import errno
import json
import os
import pathlib
import shutil
import stat
import sys

import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent / "hostile"))
from harness import changed, check_contract, preload, run_cli, snapshot  # noqa: E402

preload()

ROOT = pathlib.Path(__file__).resolve().parents[1]
CERT = ROOT / "certificates" / "example_3_2.corollary-3.1.json"
CERT71 = ROOT / "certificates" / "example_7_4.theorem-7.1.json"
CERTIO = ROOT / "certificates" / "robot_io.theorem-5.1.json"
MODEL = ROOT / "examples" / "example_3_2.toml"
RUN = ROOT / "runs" / "example_3_2.corollary-3.1.run.json"
RUN71 = ROOT / "runs" / "example_7_4.theorem-7.1.run.json"

OK, NO, BAD = 0, 1, 2


@pytest.fixture
def work(tmp_path):
    shutil.copy(CERT, tmp_path / "c.json")
    shutil.copy(CERT71, tmp_path / "c71.json")
    shutil.copy(MODEL, tmp_path / "m.toml")
    shutil.copy(RUN, tmp_path / "r.json")
    shutil.copy(RUN71, tmp_path / "r71.json")
    return tmp_path


def mutate(folder, fn, name="bad.json", src=CERT):
    cert = json.loads(pathlib.Path(src).read_text())
    fn(cert)
    p = pathlib.Path(folder) / name
    p.write_text(json.dumps(cert))
    return name


def text(folder, name, content):
    (pathlib.Path(folder) / name).write_text(content)
    return name


def case(work, argv, code, contains=None, outputs=(), patch=None, one_line=True, setup=None):
    """Run one case and check the contract; -> the Outcome."""
    if setup is not None:
        setup(work)
    before = snapshot(work)
    res = run_cli(argv, cwd=work, patch=patch)
    check_contract(res, code, contains=contains, one_line=one_line, what=" ".join(map(str, argv))[:120])
    diff = changed(before, snapshot(work), allowed=outputs)
    assert not diff, f"files changed: {diff}"
    assert not [p for p in os.listdir(work) if p.startswith(".tmp-")], "a temporary file was left"
    bad_prefix = [l for l in res.lines if "error: lpvcert" in l or "error: error" in l]
    assert not bad_prefix, f"doubled prefix: {bad_prefix}"
    return res


def _set(path, value):
    def fn(c):
        d = c
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return fn


# ------------------------------------------------------------------------ hangs and memory
def _basis(value, key="Y"):
    def fn(c):
        c["result"][key]["basis"][0] = value
    return fn


def _wide_basis(c):
    exprs = []
    for i in range(256):
        e = f"{i + 1}*rho1"
        while len(e) < 380:
            e += f"+{i + 2}*rho2*rho1"
        exprs.append(e[:390].rstrip("+*"))
    C = c["result"]["Y"]["coefficients"][0]
    c["result"]["Y"] = {"basis": exprs, "coefficients": [C] * 256}


def _big_matrix(c):
    c["result"]["Y"] = {"basis": ["1"], "coefficients": [[[1.0 if i == j else 0.0 for j in range(400)]
                                                          for i in range(400)]]}


HANGS = {
    "basis 10**10**10": (_basis("10**10**10"), "result.Y.basis"),
    "basis 10**10**10 in X": (_basis("10**10**10", "X"), "result.X.basis"),
    "basis rho1**99999999": (_basis("rho1**99999999"), "result.Y.basis"),
    "basis factorial": (_basis("factorial(10**6)"), "result.Y.basis"),
    "basis code": (_basis("__import__('os').system('touch pwned')"), "result.Y.basis"),
    "basis afine word": (_basis("afine"), "result.Y.basis"),
    "settings.grid 100000": (_set(["settings", "grid"], 100000), "settings.grid"),
    "settings.grid 1e300": (_set(["settings", "grid"], 1e300), "settings.grid"),
    "settings.horizon 1e9": (_set(["settings", "horizon"], 1e9), "settings.horizon"),
    "settings.grid_points 10^6": (_set(["settings", "grid_points"], [[0.0, 0.0]] * 1_000_000), "settings.grid_points"),
    "settings.grid_points not points": (_set(["settings", "grid_points"], [["a", {}]] * 3), "settings.grid_points"),
    "settings.grid_points outside box": (_set(["settings", "grid_points"], [[5.0, 5.0]]), "settings.grid_points"),
    "256 basis expressions near the size limit": (_wide_basis, "result.Y.basis"),
    "400x400 result matrix": (_big_matrix, "result.Y"),
    "401x401 result matrix": (lambda c: c["result"].__setitem__("P", [[0.0] * 401] * 401), "result.P"),
}


@pytest.mark.parametrize("name", list(HANGS))
def test_certificate_hang_or_blowup_is_one_line(work, name):
    fn, field = HANGS[name]
    bad = mutate(work, fn)
    res = case(work, ["verify", bad, "--quiet"], BAD, contains=field)
    assert not (work / "pwned").exists()
    assert "out of memory" not in res.err


def test_huge_integer_literal_in_certificate(work):
    raw = CERT.read_text().replace('"grid": 5', '"grid": ' + "9" * 50_000, 1)
    text(work, "bad.json", raw)
    case(work, ["verify", "bad.json", "--quiet"], BAD, contains="bad.json")


def test_huge_float_literal_in_certificate(work):
    raw = CERT.read_text().replace('"alpha": ', '"alpha": 1e999999, "x": ', 1)
    text(work, "bad.json", raw)
    case(work, ["verify", "bad.json", "--quiet"], BAD, contains="alpha")


@pytest.mark.parametrize("argv, field", [
    (["verify", "c.json", "--grid", "100000"], "--grid"),
    (["verify", "c.json", "--grid", "1e9"], "--grid"),
    (["verify", "c.json", "--max-cells", "10**9"], "--max-cells"),
    (["synthesize", "m.toml", "--grid", "1000000000"], "--grid"),
    (["synthesize", "m.toml", "--verify-grid", "100000"], "--verify-grid"),
    (["simulate", "c.json", "--x0", "0.1", "0", "--steps", "1000000000000"], "--steps"),
    (["simulate", "c.json", "--x0", "0.1", "0", "--horizon", "1000000000"], "--horizon"),
    (["simulate", "c.json", "--x0", "0.1", "0", "--horizon-scan", "1000000000"], "--horizon-scan"),
    (["simulate", "c.json", "--x0", "0.1", "0", "--iterations", "100000000"], "--iterations"),
    (["simulate", "c.json", "--x0", "0.1", "0", "--grid", "100000"], "--grid"),
    (["report", "c.json", "--grid", "100000"], "--grid"),
])
def test_resource_arguments_are_capped(work, argv, field):
    case(work, argv, BAD, contains=field)


@pytest.mark.parametrize("body, field", [
    ("[synthesis]\ngrid = 1000000000", "grid"),
    ("[synthesis]\ngrid = 100000", "grid"),
    ("[synthesis]\ngrid = 401\n", "grid"),
])
def test_synthesis_defaults_capped(work, body, field):
    src = MODEL.read_text().split("[synthesis]")[0] + body + "\n"
    text(work, "big.toml", src)
    case(work, ["synthesize", "big.toml", "--quiet", "--no-refine", "--sampled", "--out", "o.json"], BAD,
         contains=field)


# ------------------------------------------------------------------------ data loss
@pytest.mark.parametrize("argv", [
    ["synthesize", "m.toml", "--out", "m.toml"],
    ["synthesize", "m.toml", "--out", "./m.toml"],
    ["simulate", "c.json", "--x0", "0.1", "0", "--out", "c.json"],
    ["simulate", "c.json", "--x0", "0.1", "0", "--csv", "c.json"],
    ["simulate", "c.json", "--x0", "0.1", "0", "--out", "o.json", "--csv", "o.json"],
    ["report", "c.json", "--out", "c.json"],
    ["report", "c.json", "--out", "r.json", "--run", "r.json"],
    ["report", "c.json", "--out", "hard.json"],
])
def test_output_is_an_input(work, argv):
    os.link(work / "c.json", work / "hard.json")
    case(work, argv, BAD, contains=["refusing"])


@pytest.mark.parametrize("cmd", ["synthesize", "simulate", "report"])
def test_output_symlink_is_not_replaced(work, cmd):
    (work / "target.txt").write_text("keep me\n")
    os.symlink("target.txt", work / "link.json")
    argv = {"synthesize": ["synthesize", "m.toml", "--out", "link.json"],
            "simulate": ["simulate", "c.json", "--x0", "0.1", "0", "--out", "link.json"],
            "report": ["report", "c.json", "--out", "link.json"]}[cmd]
    case(work, argv, BAD, contains="symbolic link")
    assert os.path.islink(work / "link.json") and (work / "target.txt").read_text() == "keep me\n"


@pytest.mark.parametrize("cmd", ["synthesize", "simulate", "report"])
def test_output_device_is_not_replaced(work, cmd):
    os.symlink("/dev/null", work / "null")
    argv = {"synthesize": ["synthesize", "m.toml", "--out", "/dev/null"],
            "simulate": ["simulate", "c.json", "--x0", "0.1", "0", "--out", "/dev/null"],
            "report": ["report", "c.json", "--out", "/dev/null"]}[cmd]
    case(work, argv, BAD, contains="not a regular file")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


@pytest.mark.parametrize("argv, contains", [
    (["simulate", "c.json", "--x0", "0.1", "0", "--csv", "."], "folder"),
    (["simulate", "c.json", "--x0", "0.1", "0", "--out", "c.json/run.json"], "not a folder"),
    (["synthesize", "m.toml", "--out", "m.toml/c.json"], "not a folder"),
    (["report", "c.json", "--out", "r.json/x.html"], "not a folder"),
    (["report", "c.json", "--out", ""], "empty"),
    (["synthesize", "m.toml", "--out", "x" * 300 + ".json"], "too long"),
])
def test_unwritable_output_is_refused_first(work, argv, contains):
    case(work, argv, BAD, contains=contains)


def _disk_full(where):
    def patch():
        import os as _os
        real = getattr(_os, where)

        def full(*a, **k):
            raise OSError(errno.ENOSPC, "No space left on device")
        setattr(_os, where, full)
        _os._hostile_real = real
    return patch


@pytest.mark.parametrize("where", ["fsync", "replace"])
def test_disk_full_while_writing_a_run(work, where):
    case(work, ["simulate", "c.json", "--sampled", "--kernel", "numpy", "--x0", "0.1", "0", "--steps", "3",
                "--out", "o.json"], BAD, contains="disk is full", patch=_disk_full(where))
    assert not (work / "o.json").exists()


def test_disk_full_while_writing_a_pdf_report(work):
    """The PDF is rendered in memory and written atomically: a full disk is one line (no zlib.error)."""
    def patch():
        _disk_full("fsync")()
        import lpvcert.report as R
        from lpvcert.report import doc as D
        real_build = R.build

        def small(cert, model, runs=(), **kw):      # the write path, without 10 s of figures
            d = real_build.__wrapped__(cert, model, runs, **kw) if hasattr(real_build, "__wrapped__") else None
            return d or {"title": "t", "subtitle": "s", "status": "proven", "created": None,
                         "sections": [D.section("verdict", "Verdict", [D.note("x", "ok")])]}
        R.build = small
    case(work, ["report", "c.json", "--sampled", "--quiet", "--out", "o.pdf"], BAD, contains="disk is full",
         patch=patch)
    assert not (work / "o.pdf").exists()


def test_disk_full_in_python_api_leaves_nothing(tmp_path):
    """A real ENOSPC from the kernel: the temporary file is /dev/full (writes fail with ENOSPC)."""
    from harness import run_call

    def fn():
        import tempfile
        from lpvcert.certificate import OutputError, atomic_write_text
        real = tempfile.mkstemp

        def full(*a, **k):
            fd, name = real(*a, **k)
            os.dup2(os.open("/dev/full", os.O_WRONLY), fd)
            return fd, name
        tempfile.mkstemp = full
        try:
            atomic_write_text(str(tmp_path / "o.txt"), "x" * 100_000)
        except OutputError as exc:
            print(exc)
            return 2
        return 0
    res = run_call(fn)
    assert res.code == 2 and "disk is full" in res.out and "nothing was written" in res.out, res.describe()
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------ tracebacks
def _deny(path_suffix):
    def patch():
        import builtins
        real = builtins.open

        def deny(file, *a, **k):
            if str(file).endswith(path_suffix):
                raise PermissionError(errno.EACCES, "Permission denied", str(file))
            return real(file, *a, **k)
        builtins.open = deny
    return patch


@pytest.mark.parametrize("argv, suffix, contains", [
    (["verify", "c.json", "--quiet"], "c.json", "permission denied"),
    (["synthesize", "m.toml", "--quiet"], "m.toml", "permission denied"),
    (["report", "c.json", "--sampled", "--quiet", "--run", "r.json", "--out", "o.html"], "r.json", "permission denied"),
    (["simulate", "c.json", "--sampled", "--kernel", "numpy", "--x0", "0.1", "0", "--reference", "ref.txt"], "ref.txt",
     "permission denied"),
])
def test_unreadable_input(work, argv, suffix, contains):
    (work / "ref.txt").write_text("0 0.1\n")
    case(work, argv, BAD, contains=contains, patch=_deny(suffix))


@pytest.mark.parametrize("argv", [["verify", "."], ["synthesize", "."], ["simulate", ".", "--x0", "0"],
                                  ["report", "."], ["report", "c.json", "--run", "."]])
def test_folder_as_input(work, argv):
    res = case(work, argv, BAD)
    assert "folder" in res.lines[0] or "directory" in res.lines[0], res.lines


WRONG_TYPES = {
    "settings a list": (_set(["settings"], [1, 2]), "settings"),
    "verification a string": (_set(["verification"], "proven"), "verification"),
    "settings.grid abc": (_set(["settings", "grid"], "abc"), "settings.grid"),
    "settings.grid true": (_set(["settings", "grid"], True), "settings.grid"),
    "settings.horizon NaN string": (_set(["settings", "horizon"], "NaN"), "settings.horizon"),
    "settings.basis a number": (_set(["settings", "basis"], 3), "settings.basis"),
    "settings.margin a string": (_set(["settings", "margin"], "1e-7"), "settings.margin"),
    "settings.bound_margin negative": (_set(["settings", "bound_margin"], -1.0), "settings.bound_margin"),
    "settings.rate_set a string": (_set(["settings", "rate_set"], "x"), "settings.rate_set"),
    "settings.scaling a list": (_set(["settings", "scaling"], [1]), "settings.scaling"),
    "settings.objective a list": (_set(["settings", "objective"], [1]), "settings.objective"),
    "result a list": (_set(["result"], []), "result"),
    "result.alpha a string": (_set(["result", "alpha"], "2.0"), "result.alpha"),
    "result.alpha NaN string": (_set(["result", "alpha"], "NaN"), "result.alpha"),
    "result.alpha negative": (_set(["result", "alpha"], -1.0), "result.alpha"),
    "result.u_max a string": (_set(["result", "u_max"], "0.1"), "result.u_max"),
    "result.Y a list": (_set(["result", "Y"], [[1]]), "result.Y"),
    "result.Y.basis a string": (_set(["result", "Y", "basis"], "1"), "result.Y.basis"),
    "result.Y.coefficients ragged": (_set(["result", "Y", "coefficients"], [[[1, 2], [3]]]), "result.Y.coefficients"),
    "result.Y not square": (_set(["result", "Y", "coefficients"], [[[1, 2, 3], [3, 4, 5]]]), "result.Y"),
    "result.Y strings": (_set(["result", "Y", "coefficients"], [[["1", "0"], ["0", "1"]]]), "result.Y.coefficients"),
    "result.X wrong rows": (_set(["result", "X", "coefficients"], [[[1, 2], [3, 4]]]), "result.X"),
    "model a string": (_set(["model"], "m"), "model"),
    "model.spec missing": (lambda c: c["model"].pop("spec"), "model.spec"),
    "model.spec.states a number": (_set(["model", "spec", "states"], 2), "states"),
    "model.sha256 short": (_set(["model", "sha256"], "abc"), "model.sha256"),
    "method unknown": (_set(["method"], "theorem-9.9"), "method"),
    "method a list": (_set(["method"], ["corollary-3.1"]), "method"),
    "schema wrong": (_set(["schema"], "lpvcert.certificate/2"), "schema"),
    "solver a number": (_set(["solver"], 1), "solver"),
    "lpvcert_version a dict": (_set(["lpvcert_version"], {"a": 1}), "lpvcert_version"),
    "created a list": (_set(["created"], [1]), "created"),
    "top level a list": (lambda c: c.clear(), "schema"),
}


@pytest.mark.parametrize("name", list(WRONG_TYPES))
def test_certificate_field_of_the_wrong_type(work, name):
    fn, field = WRONG_TYPES[name]
    bad = mutate(work, fn)
    case(work, ["verify", bad, "--quiet"], BAD, contains=field)


@pytest.mark.parametrize("raw, contains", [
    ("[" * 100_000 + "]" * 100_000, "nested"),
    ('{"a":' * 100_000 + "1" + "}" * 100_000, "nested"),
    ("", "not valid JSON"),
    ("\x00\xff\xfe", "UTF-8"),
    ("[1, 2", "not valid JSON"),
    ('{"schema": NaN}', "NaN"),
    ("1" * 5000, "bad.json"),
    ('"' + "a" * 1000 + '"', "bad.json"),
])
def test_certificate_raw_text(work, raw, contains):
    p = work / "bad.json"
    p.write_bytes(raw.encode("latin-1") if raw.startswith("\x00") else raw.encode())
    case(work, ["verify", "bad.json", "--quiet"], BAD, contains=contains)


def test_certificate_too_large(work):
    with open(work / "big.json", "wb") as fh:
        fh.truncate(65 * 2 ** 20)
    case(work, ["verify", "big.json", "--quiet"], BAD, contains="at most")


# ------------------------------------------------------------------------ run files
RUN_CASES = {
    "not JSON": ("{", "not valid JSON"),
    "nested": ("[" * 100_000, "nested"),
    "a list": ("[]", "JSON object"),
    "wrong schema": ('{"schema": "x", "x": [[0]], "u": [[0]]}', "schema"),
    "x strings": (json.dumps({"schema": "lpvcert.run/1", "x": [["a", "b"]], "u": [[0]]}), "x"),
    "x ragged": (json.dumps({"schema": "lpvcert.run/1", "x": [[0, 1], [0]], "u": [[0]]}), "x"),
    "x NaN": ('{"schema": "lpvcert.run/1", "x": [[NaN, 0]], "u": [[0]]}', "NaN"),
    "huge int": ('{"schema": "lpvcert.run/1", "x": [[' + "9" * 10_000 + ', 0]], "u": [[0]]}', "bad.run.json"),
    "x 1e999": ('{"schema": "lpvcert.run/1", "x": [[1e999, 0], [0, 0]], "u": [[0]]}', "finite"),
    "monitors a string": (json.dumps({"schema": "lpvcert.run/1", "x": [[0, 0], [0, 0]], "u": [[0]],
                                      "monitors": "green"}), "monitors"),
    "summary a list": (json.dumps({"schema": "lpvcert.run/1", "x": [[0, 0], [0, 0]], "u": [[0]],
                                   "summary": [1]}), "summary"),
    "model a string": (json.dumps({"schema": "lpvcert.run/1", "x": [[0, 0], [0, 0]], "u": [[0]],
                                   "model": "m"}), "model"),
}


@pytest.mark.parametrize("name", list(RUN_CASES))
def test_hostile_run_file(work, name):
    raw, contains = RUN_CASES[name]
    (work / "bad.run.json").write_text(raw)
    case(work, ["report", "c.json", "--sampled", "--quiet", "--run", "bad.run.json", "--out", "o.html"], BAD,
         contains=contains)


def test_run_of_another_model_is_refused(work):
    """report c.json --run other.run.json mixed the numbers of two models."""
    case(work, ["report", "c.json", "--sampled", "--quiet", "--run", "r71.json", "--out", "o.html"], BAD,
         contains=["r71.json", "another", "refusing"])


def test_run_of_another_certificate_is_refused(work):
    run = json.loads(RUN.read_text())
    run["certificate"] = "0" * 64
    (work / "other.run.json").write_text(json.dumps(run))
    case(work, ["report", "c.json", "--sampled", "--quiet", "--run", "other.run.json", "--out", "o.html"], BAD,
         contains=["other.run.json", "certificate"])


def test_run_of_wrong_dimension_is_refused(work):
    run = json.loads(RUN.read_text())
    run["x"] = [r + [0.0] for r in run["x"]]
    (work / "dim.run.json").write_text(json.dumps(run))
    case(work, ["report", "c.json", "--sampled", "--quiet", "--run", "dim.run.json", "--out", "o.html"], BAD,
         contains=["dim.run.json", "x"])


# ------------------------------------------------------------------------ unclear messages
@pytest.mark.parametrize("argv, contains", [
    (["synthesize", "m.toml", "--pmax", "-1"], ["--pmax", "positive"]),
    (["synthesize", "m.toml", "--pmax", "nan"], ["--pmax", "finite"]),
    (["synthesize", "m.toml", "--pmax", "inf"], ["--pmax", "finite"]),
    (["synthesize", "m.toml", "--pmax", "0"], ["--pmax", "positive"]),
    (["synthesize", "m.toml", "--objective", "1,nan"], ["--objective"]),
    (["synthesize", "m.toml", "--objective", "-1,2"], ["--objective"]),
    (["synthesize", "m.toml", "--basis", "afine"], ["--basis", "constant", "affine"]),
    (["synthesize", "m.toml", "--basis", "rho9"], ["--basis", "rho9"]),
    (["synthesize", "m.toml", "--basis", ","], ["--basis"]),
    (["synthesize", "m.toml", "--basis", "10**10**10"], ["--basis"]),
    (["synthesize", "m.toml", "--method", "theorem-7.1", "--horizon", "-3"], ["--horizon"]),
    (["synthesize", "m.toml", "--horizon", "5"], ["--horizon", "not an option"]),
    (["synthesize", "m.toml", "--method", "corolary-3.1"], ["--method", "corollary-3.1"]),
    (["synthesize", "m.toml", "--margin", "2"], ["--margin"]),
    (["simulate", "c.json", "--x0", "0.1", "0", "--horizon", "-3"], ["--horizon"]),
    (["simulate", "c.json", "--x0", "0.1", "0", "--steps", "-1"], ["--steps"]),
    (["simulate", "c.json", "--x0", "0.1", "0", "--steps", "abc"], ["--steps"]),
    (["simulate", "c.json", "--x0", "0.1", "0", "--iterations", "0"], ["--iterations"]),
    (["simulate", "c.json", "--x0", "0.1", "0", "--tol", "nan"], ["--tol"]),
    (["simulate", "c.json", "--x0", "0.1", "0", "--tol", "-1"], ["--tol"]),
    (["simulate", "c.json", "--x0", "nan", "0"], ["--x0"]),
    (["simulate", "c.json", "--x0", "1e999", "0"], ["--x0"]),
    (["simulate", "c.json", "--x0", "abc", "0"], ["--x0"]),
    (["simulate", "c.json", "--x0", "0.1"], ["--x0", "2"]),
    (["simulate", "c.json", "--x0"], ["--x0"]),
    (["simulate", "c.json", "--x0", "0.1", "0", "--terminal-weight-scale", "nan"], ["--terminal-weight-scale"]),
    (["simulate", "c.json", "--x0", "0.1", "0", "--kernel", "fortran"], ["--kernel"]),
    (["simulate", "c.json", "--x0", "0.1", "0", "--reference", "nan"], ["--reference"]),
    (["verify", "c.json", "--grid", "1"], ["--grid"]),
    (["verify", "c.json", "--grid", "-5"], ["--grid"]),
    (["verify", "c.json", "--proof-time", "nan"], ["--proof-time"]),
    (["verify", "c.json", "--bogus"], ["--bogus"]),
    (["verify"], ["certificate"]),
    (["verify", "missing.json"], ["missing.json", "no such file"]),
    (["synthesize", "missing.toml"], ["missing.toml"]),
    (["simulate", "missing.json", "--x0", "0"], ["missing.json"]),
    (["report", "missing.json"], ["missing.json"]),
    (["report", "c.json", "--format", "pdf", "--out", "x.html"], ["--format"]),
    (["report", "c.json", "--run", "missing.run.json"], ["missing.run.json"]),
    (["frobnicate"], ["frobnicate"]),
])
def test_bad_argument_is_one_clear_line(work, argv, contains):
    case(work, argv, BAD, contains=contains)


def test_no_command_prints_usage(work):
    res = case(work, [], BAD, one_line=False)
    assert "usage" in (res.out + res.err).lower()


def test_negative_number_x0_is_a_number(work):
    res = case(work, ["simulate", "c.json", "--sampled", "--kernel", "numpy", "--x0", "-1e-3", "0", "--steps", "2",
                      "--out", "o.json"], OK, outputs=["o.json"], one_line=False)
    run = json.loads((work / "o.json").read_text())
    assert run["x"][0] == [-1e-3, 0.0], res.out


# ------------------------------------------------------------------------ build item 4: simulate
def test_x0_outside_the_box_warns(work):
    res = case(work, ["simulate", "c.json", "--sampled", "--kernel", "numpy", "--x0", "0.5", "0", "--steps", "2"],
               OK, one_line=False)
    warn = [l for l in res.lines if "warning" in l]
    assert len(warn) == 1 and "x0" in warn[0] and "parameter box" in warn[0] and "rho1" in warn[0], res.err


def test_x0_inside_the_terminal_set_does_not_warn(work):
    res = case(work, ["simulate", "c.json", "--sampled", "--kernel", "numpy", "--x0", "0.01", "0", "--steps", "2"],
               OK, one_line=False)
    assert not [l for l in res.lines if "warning" in l], res.err


def test_x0_outside_the_certified_domain_warns(work):
    """Inside the box, outside the terminal set, and the horizon-N problem infeasible at k = 0."""
    res = case(work, ["simulate", "c.json", "--sampled", "--kernel", "numpy", "--x0", "0.2", "-0.2", "--steps", "2",
                      "--horizon", "1"], OK, one_line=False)
    warn = [l for l in res.lines if "warning" in l]
    assert len(warn) == 1 and "x0" in warn[0] and "infeasible" in warn[0], res.err


def test_strict_run_not_green_exits_1_naming_the_monitor(work):
    res = case(work, ["simulate", "c.json", "--sampled", "--kernel", "numpy", "--x0", "0.2", "-0.2", "--steps", "3",
                      "--horizon", "1", "--strict"], NO, one_line=False)
    last = res.lines[-1]
    assert "not green" in last and "strict" in last, res.err
    assert any(w in last for w in ("fallbacks", "terminal", "cost", "rho", "inputs")), last


def test_strict_green_run_exits_0(work):
    case(work, ["simulate", "c.json", "--sampled", "--kernel", "numpy", "--x0", "0.01", "0", "--steps", "3",
                "--strict"], OK, one_line=False)
