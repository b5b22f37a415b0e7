"""Run one hostile case in a forked child with a time and a memory limit, and prove that it
changed no file but the requested output.

    res = run_cli(["verify", "c.json"], cwd=folder)     # -> Outcome(code, out, err, ...)
    res = run_call(fn, cwd=folder)                       # any callable; its return value is ignored

The child is forked after lpvcert is imported (no interpreter start per case), gets
``RLIMIT_AS`` = its current address space + ``MEMORY_LIMIT`` and ``signal.alarm(TIME_LIMIT)``
(the default action of SIGALRM ends it even inside C code); the parent kills it if it outlives
the alarm.  stdout and stderr go to files, also at the file-descriptor level.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import resource
import signal
import sys
import tempfile
import time

def preload():
    """Import what the commands import, once in the parent, so that each forked case starts warm."""
    import importlib
    for name in ("lpvcert.cli", "lpvcert.cli.synthesize", "lpvcert.cli.verify", "lpvcert.cli.simulate",
                 "lpvcert.cli.report", "lpvcert.certificate", "lpvcert.methods", "lpvcert.verify",
                 "lpvcert.pipeline", "lpvcert.runtime", "lpvcert.report", "lpvcert.model", "lpvcert.params"):
        importlib.import_module(name)
    import lpvcert.methods as M
    for name in M.names():                      # the lazily imported verifiers and controllers
        meth = M.get(name)
        for attr in ("synthesis", "grid_check", "prover", "controller_factory"):
            ref = getattr(meth, attr, None)
            if isinstance(ref, str) and ":" in ref:
                try:
                    importlib.import_module(ref.split(":")[0])
                except ImportError:
                    pass
    # the lazy imports and caches of the model and certificate readers
    import glob
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
    from lpvcert.certificate import Certificate
    from lpvcert.model import load_model
    for path in sorted(glob.glob(os.path.join(root, "certificates", "*.json")))[:8]:
        try:
            Certificate.read(path)
        except Exception:                       # noqa: BLE001 - warming up only
            pass
    for path in sorted(glob.glob(os.path.join(root, "examples", "*.toml"))):
        try:
            load_model(path)
        except Exception:                       # noqa: BLE001
            pass
    # the compiled kernel of the certificates the cases simulate (a cold numba cache compiles for
    # longer than a case's time limit; compiled here once, the forked cases inherit it)
    from lpvcert.runtime import Controller
    for path in ("example_3_2.corollary-3.1.json", "example_7_4.theorem-7.1.json"):
        try:
            Controller.uncertified(Certificate.read(os.path.join(root, "certificates", path)).model, 3)
        except Exception:                       # noqa: BLE001 - warming up only
            pass


TIME_LIMIT = 10                 # seconds per case (a resource bound, not a speed assertion)
MEMORY_LIMIT = 1 << 30          # bytes of address space above the parent's current usage


@dataclasses.dataclass
class Outcome:
    code: int | None            # exit code, None when killed by a signal
    out: str
    err: str
    signal: int | None
    maxrss_kb: int

    @property
    def lines(self):
        """stderr lines that are not progress lines ("[   0.1 s] ...")."""
        return [l for l in self.err.splitlines() if l.strip() and not l.lstrip().startswith("[")]

    def describe(self):
        return f"code {self.code}, signal {self.signal}, maxrss {self.maxrss_kb} kB, stderr {self.err[-800:]!r}"


def _vm_size():
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def run_call(fn, cwd=None, time_limit=TIME_LIMIT, memory_limit=MEMORY_LIMIT):
    """Run ``fn()`` (returning an exit code, or None for 0) in a forked child; -> Outcome."""
    fd_out, p_out = tempfile.mkstemp(prefix="hostile-out-")
    fd_err, p_err = tempfile.mkstemp(prefix="hostile-err-")
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:                                            # the child
        code = 3
        try:
            os.dup2(fd_out, 1)
            os.dup2(fd_err, 2)
            sys.stdout = open(1, "w", closefd=False, buffering=1)
            sys.stderr = open(2, "w", closefd=False, buffering=1)
            if cwd is not None:
                os.chdir(cwd)
            if memory_limit:
                lim = _vm_size() + memory_limit
                resource.setrlimit(resource.RLIMIT_AS, (lim, lim))
            signal.signal(signal.SIGALRM, signal.SIG_DFL)
            signal.alarm(time_limit)
            rc = fn()
            code = 0 if rc is None else int(rc)
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        except BaseException:                               # noqa: BLE001 - reported to the parent
            import traceback
            traceback.print_exc()
            code = 99
        finally:
            try:
                sys.stdout.flush()
                sys.stderr.flush()
            finally:
                os._exit(code & 0xFF)
    os.close(fd_out)
    os.close(fd_err)
    deadline = time.monotonic() + time_limit + 5
    while True:
        wpid, status, ru = os.wait4(pid, os.WNOHANG)
        if wpid:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            wpid, status, ru = os.wait4(pid, 0)
            break
        time.sleep(0.005)
    with open(p_out, errors="replace") as fh:
        out = fh.read()
    with open(p_err, errors="replace") as fh:
        err = fh.read()
    os.unlink(p_out)
    os.unlink(p_err)
    if os.WIFSIGNALED(status):
        return Outcome(None, out, err, os.WTERMSIG(status), ru.ru_maxrss)
    return Outcome(os.WEXITSTATUS(status), out, err, None, ru.ru_maxrss)


def run_cli(argv, cwd=None, patch=None, **kw):
    """``lpvcert.cli.main(argv)`` in a child; ``patch()`` runs first in the child (monkeypatching
    there leaves the test process untouched)."""
    def fn():
        if patch is not None:
            patch()
        from lpvcert.cli import main
        return main([str(a) for a in argv])
    return run_call(fn, cwd=cwd, **kw)


# ---------------------------------------------------------------------- folder snapshots
def snapshot(folder):
    """{relative path: (kind, size, sha256 or link target)} of everything below ``folder``."""
    snap = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = os.path.join(root, name)
            rel = os.path.relpath(p, folder)
            st = os.lstat(p)
            if os.path.islink(p):
                snap[rel] = ("link", 0, os.readlink(p))
            elif os.path.isdir(p):
                snap[rel] = ("dir", 0, "")
            elif os.path.isfile(p):
                with open(p, "rb") as fh:
                    snap[rel] = ("file", st.st_size, hashlib.sha256(fh.read()).hexdigest())
            else:
                snap[rel] = ("special", st.st_mode, "")
    return snap


def changed(before, after, allowed=()):
    """Paths created, deleted or modified between two snapshots, except ``allowed``."""
    allowed = {os.path.normpath(a) for a in allowed}
    keys = set(before) | set(after)
    return sorted(k for k in keys if before.get(k) != after.get(k) and os.path.normpath(k) not in allowed)


def check_contract(res, code, *, one_line=True, contains=None, what=""):
    """The issue's contract: the documented exit code, one line on stderr, no traceback."""
    label = f"{what}: " if what else ""
    assert res.signal is None, f"{label}killed by signal {res.signal} (time or memory limit): {res.describe()}"
    assert "Traceback" not in res.err, f"{label}traceback: {res.err[-2000:]}"
    assert res.code == code, f"{label}expected exit {code}: {res.describe()}"
    if one_line and code != 0:
        assert len(res.lines) == 1, f"{label}expected one line on stderr: {res.lines}"
    if contains:
        text = " ".join(res.lines) if code != 0 else res.err + res.out
        for c in ([contains] if isinstance(contains, str) else contains):
            assert c.lower() in text.lower(), f"{label}{c!r} not in {text!r}"
