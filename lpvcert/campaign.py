"""Closed-loop campaigns: many runs of a certificate's (or a model's) controller, on a process
pool or Dask, resumable, with a results table and a Figure 7.5-style figure.

A campaign is the product of initial states x0 (named groups: samples on the boundary of the
state box or of a certificate's region, a grid, a file, literal points), horizons N, iteration
counts L, input saturation levels and disturbances.  Each run is one closed loop of ``steps``
samples with the model's plant (lpvcert.runtime's controllers; the loop of
lpvcert.runtime.closedloop with disturbances and early stops) and ends

    converged   max|x| < converged_tol (default 1e-8): stopped there
    diverged    max|x| > diverged_tol (default 10), a non-finite state, or the controller failed
    bounded     neither, after ``steps`` samples
    refused     the certificate does not cover the run (another horizon, other input bounds, ...)
                and ``uncertified`` was not asked for; the reason is recorded

A run is *certified* when a verified certificate's own controller ran it (Method.controller:
the certificate's horizon rules, its input bounds); with ``uncertified=True`` every other run
uses ``Controller.uncertified`` on the run's model (terminal-constraint-free qLMPC, the model's
terminal weight) and says so in its row.

Results: one CSV row per run (COLUMNS), keyed by ``run_id``, a hash of everything that
determines the run (source file hash, x0, N, L, tol, saturation, disturbance, steps, plant,
kernel, thresholds, the uncertified policy).  Rows are appended as runs finish, one
``os.write`` of a whole line on an O_APPEND descriptor (then fsync), so an interrupted campaign
keeps every finished run and a rerun of the same command skips them; a torn last line is cut
off before appending.  At the end the file is rewritten atomically in the campaign's run order,
so the table is the same whatever the executor (the time columns aside).  Trajectories go to
``RESULTS.traj.jsonl`` (same rules), the campaign's description to ``RESULTS.meta.json``.

Executors (:func:`executor`): a local process pool (concurrent.futures.ProcessPoolExecutor,
spawn) by default, Dask (distributed.Client) given a scheduler address, or this process
(``workers=0``).  A run depends only on its parameters (fresh controller, numpy engine, seeded
noise), so the outcomes are bitwise the same on every executor.  The certificate is verified
once in the calling process (its proof over the box on the executor: :func:`verify`); a
VerifiedCertificate never crosses a process boundary, so each worker process re-checks the
certificate on the grid before it builds controllers.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import threading
import time

import numpy as np

from .report.campaign import (COLUMNS, OUTCOMES, SCHEMA, TIME_COLUMNS, CampaignError, all_converge_from,  # noqa: F401
                              figure, header_line, markdown_tables, meta_path, outcome_table, outcomes_equal,
                              read_results, read_trajectories, row_line, traj_path, write_figure)

MAX_RUNS = 1_000_000            # runs of one campaign
MAX_POINTS = 100_000            # initial states of one group
MAX_TRAJECTORY_STEPS = 100_000  # stored samples per run (the run itself is not cut)


# ============================================================================ the source
class Source:
    """A certificate or model file a campaign runs.

    A certificate or model file: ``kind`` ("certificate" | "model"), ``path``, ``sha256`` of
    the file, ``model``, ``certificate`` (lpvcert.certificate.Certificate or None).

    Parameters
    ----------
    path : str or path-like
        A certificate (JSON) or model (TOML) file.

    Raises
    ------
    lpvcert.report.campaign.CampaignError
        When the file cannot be read or is neither a certificate nor a model.
    """

    def __init__(self, path):
        from .certificate import CertificateError
        from .model import load_model

        self.path = os.fspath(path)
        try:
            with open(self.path, "rb") as fh:
                data = fh.read()
        except OSError as exc:
            raise CampaignError(f"{self.path}: {exc.strerror or exc}") from None
        self.sha256 = hashlib.sha256(data).hexdigest()
        self.certificate = None
        if self.path.lower().endswith(".json"):
            from . import methods
            try:
                self.certificate = methods.read(self.path)
            except CertificateError as exc:
                raise CampaignError(str(exc)) from None
            self.kind, self.model = "certificate", self.certificate.model
        else:
            self.kind, self.model = "model", load_model(self.path)
        if getattr(self.model, "type", "state-space") != "state-space":
            raise CampaignError(f"{self.path}: campaigns run state-space models ({self.model.name} is "
                                f"{self.model.type}); use lpvcert simulate for input-output models")

    @property
    def method(self):
        """The certificate's method (lpvcert.methods.Method), or None for a model file.
        """
        if self.certificate is None:
            return None
        from . import methods
        return methods.of(self.certificate)

    def region(self):
        """{"P", "level"} of a certificate that records a region {x'Px <= c}, else None.

        Returns
        -------
        dict or None
            ``{"P": list of lists, "level": c}``.
        """
        if self.certificate is None:
            return None
        res = self.certificate.result
        reg, P = res.get("region"), res.get("P")
        if not isinstance(reg, dict) or "level" not in reg or P is None:
            return None
        try:
            P = np.asarray(P, float).reshape(self.model.n, self.model.n)
            c = float(reg["level"])
        except (TypeError, ValueError):
            return None
        return {"P": P.tolist(), "level": c} if np.all(np.isfinite(P)) and c > 0 else None

    def state_box(self):
        """The state box of the campaign's initial states.

        Symmetric bounds per state that keep the scheduling in P (affine scheduling, (3.8))
        and the model's [state_bounds]; None where a state is unbounded.

        Returns
        -------
        list of float or None
            xbar_j per state (None where unbounded).
        """
        b = self.model.scheduled_state_bounds()
        return [float(b[j]) if j in b and np.isfinite(b[j]) else None for j in range(self.model.n)]


# ============================================================================ the product
def parse_range(text):
    """'1-12', '1,3,5', '2-4,8' -> sorted unique positive integers.

    Parameters
    ----------
    text : str
        Ranges and numbers separated by commas.

    Returns
    -------
    list of int
        The numbers.

    Raises
    ------
    lpvcert.report.campaign.CampaignError
        When the text is not made of positive whole numbers and ranges, or has too many values.

    Examples
    --------
    >>> from lpvcert.campaign import parse_range
    >>> parse_range("2-4,8,3")
    [2, 3, 4, 8]
    """
    out = set()
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                if b < a or b - a > 100_000:
                    raise ValueError
                out.update(range(a, b + 1))
            elif part:
                out.add(int(part))
        except ValueError:
            raise CampaignError(f"{text[:40]!r}: expected whole numbers like 1-12 or 1,3,5") from None
    if not out or min(out) < 1:
        raise CampaignError(f"{text[:40]!r}: expected positive whole numbers")
    return sorted(out)


def _scale(spec):
    body, _, s = spec.partition("*")
    if not s:
        return body, 1.0
    try:
        v = float(s)
    except ValueError:
        raise CampaignError(f"{spec[:40]!r}: the scale after '*' must be a number") from None
    if not (math.isfinite(v) and v > 0):
        raise CampaignError(f"{spec[:40]!r}: the scale must be positive")
    return body, v


def _count(text, spec, default):
    if not text:
        return default
    try:
        k = int(text)
    except ValueError:
        raise CampaignError(f"{spec[:40]!r}: {text[:20]!r} is not a whole number") from None
    if not 1 <= k <= MAX_POINTS:
        raise CampaignError(f"{spec[:40]!r}: {k} is outside [1, {MAX_POINTS}]")
    return k


def _box_or_fail(source, spec):
    box = source.state_box()
    if any(b is None for b in box):
        free = [source.model.states[j] for j, b in enumerate(box) if b is None]
        raise CampaignError(f"{spec[:40]!r}: the state box of {source.model.name} is unbounded in "
                            f"{', '.join(free)} (no affine scheduling, no [state_bounds]): give points or a file")
    return np.array(box, float)


def _directions(n, k):
    """k unit directions: angles 2 pi i / k in the plane; seeded normal samples otherwise."""
    if n == 1:
        return np.array([[1.0], [-1.0]] * ((k + 1) // 2))[:k]
    if n == 2:
        a = np.linspace(0, 2 * np.pi, k, endpoint=False)
        return np.stack([np.cos(a), np.sin(a)], 1)
    d = np.random.default_rng(0).standard_normal((k, n))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def initial_states(specs, source):
    """[(group, [x0, ...])] from specs 'LABEL=SPEC' or 'SPEC' (the label is then the spec):

    box[:K][*S]     the points of the K-per-axis grid (default 3) on the boundary of the state
                    box (vertices and edge midpoints for K = 3), scaled by S
    grid:K[*S]      the whole K-per-axis grid of the state box, scaled by S
    region:K[*S]    K points on the boundary of the certificate's region {x'Px = c} (angles in
                    the plane), scaled by S
    file:PATH       one initial state per line (numbers separated by commas or blanks; # comments)
    X1,X2,...       one point

    Parameters
    ----------
    specs : sequence of str
        The group specifications.
    source : Source
        The certificate or model (its state box, region and dimension).

    Returns
    -------
    list of tuple
        (label, list of x0 arrays), one per group.

    Raises
    ------
    lpvcert.report.campaign.CampaignError
        When a spec is invalid, gives no point or non-finite points, a state needed is unbounded,
        or two groups share a label.
    """
    n = source.model.n
    groups = []
    for raw in specs:
        label, eq, spec = str(raw).partition("=")
        if not eq:
            label, spec = raw, raw
        label, spec = label.strip(), spec.strip()
        if spec.startswith("file:"):
            pts = _read_points(spec[5:], n)
        elif spec.split(":")[0].split("*")[0] in ("box", "grid", "region"):
            body, s = _scale(spec)
            kind, _, arg = body.partition(":")
            if kind == "region":
                reg = source.region()
                if reg is None:
                    raise CampaignError(f"{spec[:40]!r}: {source.path} records no region {{x'Px <= c}}")
                P, c = np.asarray(reg["P"]), reg["level"]
                d = _directions(n, _count(arg, spec, 8))
                pts = np.array([v * math.sqrt(c / float(v @ P @ v)) for v in d]) * s
            else:
                k = _count(arg, spec, 3)
                if k < 2 or k ** n > MAX_POINTS:
                    raise CampaignError(f"{spec[:40]!r}: {k} points per axis in {n} dimensions is outside "
                                        f"[2, {MAX_POINTS}] points")
                b = _box_or_fail(source, spec)
                axes = [np.linspace(-bj, bj, k) for bj in b]
                idx = itertools.product(range(k), repeat=n)
                pts = np.array([[axes[j][i[j]] for j in range(n)] for i in idx
                                if kind == "grid" or any(v in (0, k - 1) for v in i)]) * s
        else:
            pts = _read_numbers(spec, n, f"initial state {spec[:40]!r}")[None]
        if len(pts) == 0:
            raise CampaignError(f"initial states {spec[:40]!r}: no points")
        if not np.all(np.isfinite(pts)):
            raise CampaignError(f"initial states {spec[:40]!r}: not finite")
        groups.append((label, [np.asarray(p, float) for p in pts]))
    if len({g for g, _ in groups}) != len(groups):
        raise CampaignError("initial-state groups must have distinct labels (LABEL=SPEC)")
    return groups


def _read_numbers(text, n, what):
    parts = [p for p in text.replace(",", " ").split() if p]
    try:
        v = np.array([float(p) for p in parts], float)
    except ValueError:
        raise CampaignError(f"{what}: expected {n} numbers") from None
    if v.shape != (n,):
        raise CampaignError(f"{what}: expected {n} numbers, got {len(v)}")
    return v


def _read_points(path, n):
    try:
        with open(path) as fh:
            lines = fh.read(10_000_000).splitlines()
    except OSError as exc:
        raise CampaignError(f"{path}: {exc.strerror or exc}") from None
    pts = []
    for i, line in enumerate(lines, 1):
        line = line.split("#", 1)[0].strip()
        if line:
            pts.append(_read_numbers(line, n, f"{path}:{i}"))
        if len(pts) > MAX_POINTS:
            raise CampaignError(f"{path}: more than {MAX_POINTS} initial states")
    return np.array(pts).reshape(-1, n)


def parse_saturation(text):
    """Parse an input saturation level.

    'model' (the model's input bounds), a number s (|u_j| <= s for every input) or 'xK' (the
    model's bounds scaled by K); returned as canonical text.

    Parameters
    ----------
    text : str
        The saturation level.

    Returns
    -------
    str
        ``"model"``, ``repr(s)`` or ``"x" + repr(K)``.

    Raises
    ------
    lpvcert.report.campaign.CampaignError
        When the level is not ``model``, a positive number or ``xK``.
    """
    t = str(text).strip().lower()
    if t == "model":
        return "model"
    scaled = t.startswith("x")
    try:
        v = float(t[1:] if scaled else t)
    except ValueError:
        raise CampaignError(f"saturation {text[:40]!r}: 'model', a positive number or xK") from None
    if not (math.isfinite(v) and v > 0):
        raise CampaignError(f"saturation {text[:40]!r}: must be positive and finite")
    return ("x" if scaled else "") + repr(v)


def parse_disturbance(text, n):
    """Parse a disturbance of the simulated plant.

    'none', 'const:W1,..,Wn' (added to every x_{k+1}), 'impulse:W1,..,Wn@K' (at step K only),
    'noise:SIGMA' (Gaussian, seeded by the run's hash); returned as canonical text.

    Parameters
    ----------
    text : str
        The disturbance.
    n : int
        The state dimension (the length of W).

    Returns
    -------
    str
        The canonical text.

    Raises
    ------
    lpvcert.report.campaign.CampaignError
        When the text is not one of the forms or W has the wrong length or is not finite.
    """
    t = str(text).strip()
    if t == "none":
        return t
    kind, _, arg = t.partition(":")
    if kind == "noise":
        try:
            s = float(arg)
        except ValueError:
            raise CampaignError(f"disturbance {t[:40]!r}: noise:SIGMA with a number SIGMA") from None
        if not (math.isfinite(s) and s >= 0):
            raise CampaignError(f"disturbance {t[:40]!r}: SIGMA must be finite and >= 0")
        return f"noise:{s!r}"
    if kind in ("const", "impulse"):
        vec, at, k = arg.partition("@")
        w = _read_numbers(vec, n, f"disturbance {t[:40]!r}")
        if not np.all(np.isfinite(w)):
            raise CampaignError(f"disturbance {t[:40]!r}: not finite")
        body = ",".join(repr(float(v)) for v in w)
        if kind == "const":
            if at:
                raise CampaignError(f"disturbance {t[:40]!r}: const takes no @K")
            return f"const:{body}"
        try:
            k = int(k)
        except ValueError:
            raise CampaignError(f"disturbance {t[:40]!r}: impulse:W@K with a step K") from None
        if k < 0:
            raise CampaignError(f"disturbance {t[:40]!r}: K must be >= 0")
        return f"impulse:{body}@{k}"
    raise CampaignError(f"disturbance {t[:40]!r}: none | const:W | impulse:W@K | noise:SIGMA")


class Plan:
    """The runs of a campaign (in order) and its settings (``context``, what every run shares).

    Parameters
    ----------
    source : Source or str or path-like
        The certificate or model file.
    x0 : sequence of str
        The initial-state group specs (:func:`initial_states`).
    horizons : sequence of int
        The horizons N (``lpvcert campaign`` fills in the certified horizon, else the model's,
        when ``--horizons`` is not given).
    iterations : sequence of int, optional
        qLMPC iterations per step.
    saturations : sequence of str, optional
        Input saturation levels (:func:`parse_saturation`).
    disturbances : sequence of str, optional
        Disturbances (:func:`parse_disturbance`).
    steps : int, optional
        Samples per run.
    tol : float, optional
        The iteration tolerance.
    uncertified : bool, optional
        Run what the certificate does not cover uncertified instead of refusing it.
    converged_tol, diverged_tol : float, optional
        The outcome thresholds on max|x|.
    plant : str, optional
        ``"nonlinear"`` or ``"qlpv"`` (default: nonlinear when present).
    kernel : str, optional
        ``"numpy"`` or ``"numba"``.
    prove : bool, optional
        Prove the certificate over the box before running (else the grid check only).

    Raises
    ------
    lpvcert.report.campaign.CampaignError
        When a setting is invalid or the product has no runs or too many.
    """

    def __init__(self, source, x0, horizons, iterations=(2,), saturations=("model",), disturbances=("none",),
                 steps=100, tol=1e-6, uncertified=False, converged_tol=1e-8, diverged_tol=10.0, plant=None,
                 kernel="numpy", prove=True):
        self.source = source if isinstance(source, Source) else Source(source)
        src = self.source
        self.groups = initial_states(x0, src) if x0 and isinstance(x0[0], str) else list(x0)
        self.horizons = [int(v) for v in horizons]
        self.iterations = [int(v) for v in iterations]
        self.saturations = [parse_saturation(s) for s in saturations]
        self.disturbances = [parse_disturbance(d, src.model.n) for d in disturbances]
        if plant not in (None, "nonlinear", "qlpv"):
            raise CampaignError(f"plant {plant!r}: nonlinear or qlpv")
        if kernel not in ("numpy", "numba"):
            raise CampaignError(f"kernel {kernel!r}: numpy or numba")
        for name, v in (("steps", steps), ("tol", tol), ("converged_tol", converged_tol),
                        ("diverged_tol", diverged_tol)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise CampaignError(f"{name} {v!r}: must be a finite number >= 0")
        self.context = {"source": src.path, "source_sha256": src.sha256, "kind": src.kind,
                        "steps": int(steps), "tol": float(tol), "uncertified": bool(uncertified),
                        "converged_tol": float(converged_tol), "diverged_tol": float(diverged_tol),
                        "plant": plant, "kernel": kernel}
        self.prove = bool(prove)
        n = (sum(len(p) for _, p in self.groups) * len(self.horizons) * len(self.iterations)
             * len(self.saturations) * len(self.disturbances))
        if n > MAX_RUNS:
            raise CampaignError(f"{n} runs: more than {MAX_RUNS} in one campaign")
        if n == 0:
            raise CampaignError("the campaign has no runs")
        self.runs = []
        for sat in self.saturations:
            for dist in self.disturbances:
                for L in self.iterations:
                    for N in self.horizons:
                        for g, pts in self.groups:
                            for i, x0v in enumerate(pts):
                                self.runs.append(self._run(g, i, x0v, N, L, sat, dist))

    def _run(self, group, index, x0, N, L, sat, dist):
        r = {"group": group, "index": index, "x0": [float(v) for v in x0], "horizon": N, "iterations": L,
             "saturation": sat, "disturbance": dist}
        key = {k: self.context[k] for k in ("source_sha256", "steps", "tol", "uncertified", "converged_tol",
                                            "diverged_tol", "plant", "kernel")}
        text = json.dumps({**key, **{k: r[k] for k in r}}, sort_keys=True, allow_nan=False)
        r["run_id"] = hashlib.sha256(text.encode()).hexdigest()[:20]
        return r

    def meta(self):
        """The campaign's description for ``RESULTS.meta.json``: source, groups, product axes, settings.

        Returns
        -------
        dict
            JSON data.
        """
        src = self.source
        return {"schema": SCHEMA, "source": src.path, "source_sha256": src.sha256, "kind": src.kind,
                "model": src.model.name, "states": list(src.model.states),
                "method": None if src.method is None else src.method.name,
                "certified_horizon": _certified_horizon(src),
                "model_input_bounds": np.asarray(src.model.input_bounds, float).tolist(),
                "groups": [{"label": g, "points": [p.tolist() for p in pts]} for g, pts in self.groups],
                "horizons": self.horizons, "iterations": self.iterations, "saturations": self.saturations,
                "disturbances": self.disturbances, "context": self.context, "runs": len(self.runs),
                "sets": {"box": src.state_box(), "region": src.region()}}


def _certified_horizon(src):
    if src.certificate is None:
        return None
    h = src.certificate.result.get("horizon")
    return int(h) if isinstance(h, (int, float)) and not isinstance(h, bool) else None


# ============================================================================ one run (in a worker)
_CACHE = {}
_LOCK = threading.Lock()


def _worker_source(ctx):
    """(model, VerifiedCertificate or None, note) of the campaign's source in this process: read
    once, the file hash checked against the campaign's, the certificate re-checked on the grid."""
    key = (ctx["source"], ctx["source_sha256"])
    with _LOCK:
        if key in _CACHE:
            return _CACHE[key]
        src = Source(ctx["source"])
        if src.sha256 != ctx["source_sha256"]:
            raise CampaignError(f"{ctx['source']}: the file changed during the campaign")
        verified, note = None, ""
        if src.certificate is not None:
            from .runtime.controller import CertificateRefused, load_verified
            try:
                verified = load_verified(src.path, prove=False)
            except CertificateRefused as exc:
                note = str(exc)
        _CACHE[key] = (src.model, verified, note)
        return _CACHE[key]


def _run_model(model, sat):
    """The model with the saturation level's input bounds (the model itself when unchanged)."""
    if sat == "model":
        return model
    base = np.asarray(model.input_bounds, float)
    if sat.startswith("x"):
        new = base * float(sat[1:])
    else:
        s = float(sat)
        new = np.tile([-s, s], (model.m, 1))
    if np.array_equal(new, base):
        return model
    key = ("model", model.sha256, sat)
    with _LOCK:
        if key not in _CACHE:
            from .model import model_from_dict
            spec = json.loads(json.dumps(model.spec))
            spec["input_bounds"] = {u: [float(lo), float(hi)] for u, (lo, hi) in zip(model.inputs, new)}
            _CACHE[key] = model_from_dict(spec)
        return _CACHE[key]


def _controller(ctx, run):
    """(controller or None, certified, reason)."""
    from .runtime import Controller
    from .runtime.controller import ControllerError

    model, verified, note = _worker_source(ctx)
    mrun = _run_model(model, run["saturation"])
    opts = {"iterations": run["iterations"], "tol": ctx["tol"], "backend": ctx["kernel"]}
    reason = note
    if verified is not None and mrun is model:
        from . import methods
        try:
            return methods.of(verified).controller(verified, horizon=run["horizon"], **opts), True, ""
        except ControllerError as exc:
            reason = str(exc)
    elif verified is not None:
        reason = (f"input bounds {np.asarray(mrun.input_bounds).tolist()} are not the certified "
                  f"{np.asarray(model.input_bounds).tolist()}")
    elif ctx["kind"] == "model":
        reason = "a model file has no certificate"
    if not ctx["uncertified"]:
        return None, False, reason + (" (uncertified runs: --uncertified)" if ctx["kind"] == "model" else "")
    try:
        return Controller.uncertified(mrun, run["horizon"], **opts), False, reason
    except ControllerError as exc:
        return None, False, f"uncertified controller: {exc}"


def _disturbance(spec, n, run_id, steps):
    """(K, n) additive disturbances of the plant state, deterministic per run."""
    W = np.zeros((steps, n))
    if spec == "none" or steps == 0:
        return W
    kind, _, arg = spec.partition(":")
    if kind == "noise":
        rng = np.random.default_rng(int(run_id[:16], 16))
        return float(arg) * rng.standard_normal((steps, n))
    vec, _, k = arg.partition("@")
    w = np.array([float(v) for v in vec.split(",")])
    if kind == "const":
        W[:] = w
    elif int(k) < steps:
        W[int(k)] = w
    return W


def run_one(ctx, run):
    """One closed loop -> (row, trajectory); never raises for a failing controller or plant.

    Parameters
    ----------
    ctx : dict
        The plan's ``context``.
    run : dict
        One run of the plan (group, x0, horizon, iterations, saturation, disturbance).

    Returns
    -------
    tuple of (dict, dict)
        The results row and the trajectory.
    """
    w0, c0 = time.perf_counter(), time.thread_time()
    row = {k: None for k in COLUMNS}
    row.update({k: run[k] for k in ("run_id", "group", "index", "horizon", "iterations", "saturation",
                                    "disturbance")})
    row["x0"], row["steps"] = list(run["x0"]), ctx["steps"]
    x = np.asarray(run["x0"], float)
    traj = [x.tolist()]
    ctrl, certified, reason = _controller(ctx, run)
    row["certified"], row["reason"] = certified, reason
    if ctrl is None:
        row.update(outcome="refused", steps_run=0)
    else:
        row.update(_loop(ctx, run, ctrl, x, traj))
        if row["reason"] and row.get("_why"):
            row["reason"] = f"{row['reason']}; {row['_why']}"
        elif row.get("_why"):
            row["reason"] = row["_why"]
        row.pop("_why", None)
    row["time_s"], row["cpu_s"] = time.perf_counter() - w0, time.thread_time() - c0
    return row, traj


def _loop(ctx, run, ctrl, x, traj):
    from .runtime.controller import ControllerError

    model = ctrl.model
    steps = ctx["steps"]
    W = _disturbance(run["disturbance"], model.n, run["run_id"], steps)
    lo, hi = model.parameter_set[:, 0], model.parameter_set[:, 1]
    ub = np.asarray(model.input_bounds, float)
    Q, R = np.asarray(model.Q, float), np.asarray(model.R, float)
    use_nl = None if ctx["plant"] is None else ctx["plant"] == "nonlinear"
    outcome, why = "bounded", ""
    cost = max_u = 0.0
    fallbacks = left = vdec = uncovered = zero = applied = 0
    within, prevV, max_norm = True, None, float(np.abs(x).max())
    for k in range(steps):
        try:
            with np.errstate(all="ignore"):
                r = ctrl.step(x)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError, ControllerError) as exc:
            outcome, why = "diverged", f"controller failed at step {k}: {type(exc).__name__}: {exc}"[:300]
            break
        u = np.asarray(r.u, float)
        rho = np.asarray(r.rho, float)
        left += bool(getattr(r, "clipped", 0) or np.any(rho < lo - 1e-12) or np.any(rho > hi + 1e-12))
        fallbacks += bool(r.flag)
        within &= bool(np.all(u >= ub[:, 0] - 1e-12) and np.all(u <= ub[:, 1] + 1e-12))
        max_u = max(max_u, float(np.abs(u).max(initial=0.0)))
        V = getattr(r, "V", None)
        if V is not None:
            if prevV is not None and not (V < prevV or prevV <= 1e-300):
                vdec += 1
            prevV = V
            uncovered += r.covered is False
            zero += r.applied == "zero"
        with np.errstate(all="ignore"):
            cost += float(x @ Q @ x + u @ R @ u)
            x = np.asarray(model.plant_step(x, u, use_nonlinear=use_nl), float) + W[k]
        applied += 1
        if len(traj) <= MAX_TRAJECTORY_STEPS:
            traj.append(x.tolist())
        if not np.all(np.isfinite(x)):
            outcome, why = "diverged", f"state not finite at step {k + 1}"
            break
        nx = float(np.abs(x).max())
        max_norm = max(max_norm, nx)
        if nx > ctx["diverged_tol"]:
            outcome = "diverged"
            break
        if nx < ctx["converged_tol"]:
            outcome = "converged"
            break
    done = applied
    fin = float(np.abs(x).max()) if np.all(np.isfinite(x)) else math.inf
    out = {"outcome": outcome, "_why": why, "steps_run": int(done), "final_norm": fin,
           "max_norm": max_norm if math.isfinite(max_norm) else math.inf, "cost": cost,
           "fallbacks": fallbacks, "scheduling_left_P": left / max(1, done), "max_abs_u": max_u,
           "inputs_within_bounds": within}
    if getattr(ctrl, "certified", False) and hasattr(ctrl, "V"):
        out.update(V_decrease_violations=vdec, not_covered=uncovered, zero_input_steps=zero)
    return out


def run_batch(payload):
    """Worker entry point: (context, [run, ...]) -> [(row, trajectory), ...].

    Parameters
    ----------
    payload : tuple
        (context, list of runs).

    Returns
    -------
    list of tuple
        (row, trajectory) per run, in order.
    """
    ctx, runs = payload
    return [run_one(ctx, r) for r in runs]


# ============================================================================ executors
class InProcess:
    """Everything in this process, in order."""

    name, workers = "in-process", 1

    def map(self, fn, items):
        """``[fn(item) for item in items]``, in the order of the items.

        Parameters
        ----------
        fn : callable
            A picklable function of one item.
        items : iterable
            The items.

        Returns
        -------
        list
            The results.
        """
        return [fn(it) for it in items]

    def map_unordered(self, fn, items):
        """``fn(item)`` for every item, yielded as each finishes (in any order).

        Parameters
        ----------
        fn : callable
            A picklable function of one item.
        items : iterable
            The items.

        Yields
        ------
        object
            The results.
        """
        for it in items:
            yield fn(it)

    def close(self, cancel=False):
        """Release the executor's workers.

        Parameters
        ----------
        cancel : bool, optional
            Cancel what has not run yet instead of waiting for it.
        """
        pass


class LocalPool:
    """concurrent.futures.ProcessPoolExecutor (spawned processes).

    Parameters
    ----------
    workers : int, optional
        The number of processes (default: min(2, cores)).
    """

    name = "process pool"

    def __init__(self, workers=None):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor
        self.workers = int(workers or min(2, os.cpu_count() or 1))
        self.pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=mp.get_context("spawn"))

    def map(self, fn, items):
        """``[fn(item) for item in items]``, in the order of the items.

        Parameters
        ----------
        fn : callable
            A picklable function of one item.
        items : iterable
            The items.

        Returns
        -------
        list
            The results.
        """
        return list(self.pool.map(fn, items))

    def map_unordered(self, fn, items):
        """``fn(item)`` for every item, yielded as each finishes (in any order).

        Parameters
        ----------
        fn : callable
            A picklable function of one item.
        items : iterable
            The items.

        Yields
        ------
        object
            The results.
        """
        from concurrent.futures import as_completed
        futs = [self.pool.submit(fn, it) for it in items]
        for f in as_completed(futs):
            yield f.result()

    def close(self, cancel=False):
        """Release the executor's workers.

        Parameters
        ----------
        cancel : bool, optional
            Cancel what has not run yet instead of waiting for it.
        """
        self.pool.shutdown(wait=True, cancel_futures=cancel)


class DaskPool:
    """A Dask distributed scheduler (``address`` tcp://...; its workers need lpvcert installed).

    Parameters
    ----------
    address : str
        The scheduler's address, ``tcp://HOST:PORT``.
    timeout : float, optional
        Seconds to wait for the connection.

    Raises
    ------
    lpvcert.report.campaign.CampaignError
        When dask.distributed is not installed or the scheduler cannot be reached.
    """

    name = "dask"

    def __init__(self, address, timeout=30):
        try:
            from distributed import Client
        except ImportError:
            raise CampaignError("--scheduler needs dask's distributed (pip install 'lpvcert[dask]')") from None
        try:
            self.client = Client(address, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise CampaignError(f"scheduler {address}: cannot connect ({exc})") from None
        self.address = address
        self.workers = max(1, sum(w.get("nthreads", 1) for w in self.client.scheduler_info()["workers"].values()))
        self.name = f"dask {address}"

    def map(self, fn, items):
        """``[fn(item) for item in items]``, in the order of the items.

        Parameters
        ----------
        fn : callable
            A picklable function of one item.
        items : iterable
            The items.

        Returns
        -------
        list
            The results.
        """
        futs = [self.client.submit(fn, it, pure=False) for it in items]
        return self.client.gather(futs)

    def map_unordered(self, fn, items):
        """``fn(item)`` for every item, yielded as each finishes (in any order).

        Parameters
        ----------
        fn : callable
            A picklable function of one item.
        items : iterable
            The items.

        Yields
        ------
        object
            The results.
        """
        from distributed import as_completed
        futs = [self.client.submit(fn, it, pure=False) for it in items]
        try:
            with self.client.as_current():
                done = as_completed(futs)
            for f in done:
                yield f.result()
        finally:
            for f in futs:
                f.cancel()

    def close(self, cancel=False):
        """Release the executor's workers.

        Parameters
        ----------
        cancel : bool, optional
            Cancel what has not run yet instead of waiting for it.
        """
        self.client.close()


def executor(workers=None, scheduler=None):
    """Dask given a scheduler address; this process for workers=0; else a local process pool.

    Parameters
    ----------
    workers : int, optional
        0: this process; K: K spawned processes (default min(2, cores)).
    scheduler : str, optional
        A Dask scheduler address (``tcp://...``); takes precedence over ``workers``.

    Returns
    -------
    InProcess or LocalPool or DaskPool
        The executor; close it with ``close()``.
    """
    if scheduler:
        return DaskPool(scheduler)
    if workers == 0:
        return InProcess()
    return LocalPool(workers)


# ============================================================================ the results file
class _Appender:
    """Whole lines appended by single writes on an O_APPEND descriptor, fsynced."""

    def __init__(self, path, header=None):
        self.path = path
        if os.path.exists(path):
            with open(path, "rb+") as fh:           # cut a torn last line
                data = fh.read()
                if data and not data.endswith(b"\n"):
                    fh.truncate(data.rfind(b"\n") + 1)
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        if header and os.fstat(self.fd).st_size == 0:
            self.write(header)

    def write(self, text):
        data = text.encode("utf-8")
        n = os.write(self.fd, data)
        if n != len(data):
            raise OSError(f"{self.path}: short write")
        os.fsync(self.fd)

    def close(self):
        os.close(self.fd)


# ============================================================================ running it
def _batches(runs, workers):
    size = max(1, min(16, len(runs) // max(1, 4 * workers)))
    return [runs[a:a + size] for a in range(0, len(runs), size)]


def run(plan, out, ex=None, progress=None, trajectories=True, inputs=()):
    """Run a campaign.

    Run the plan's runs that ``out`` does not have yet; returns (rows in plan order, stats).
    ``progress(done, total, skipped)`` after every finished batch.

    Parameters
    ----------
    plan : Plan
        The campaign.
    out : str or path-like
        The results table (CSV); its trajectories and meta files are written beside it.
    ex : executor, optional
        Where the runs go (default: this process).
    progress : callable, optional
        ``progress(done, total, skipped)``.
    trajectories : bool, optional
        Also write the trajectories (``RESULTS.traj.jsonl``).
    inputs : sequence of path-like, optional
        Files the outputs must never overwrite.

    Returns
    -------
    tuple of (list of dict, dict)
        The rows in plan order, and stats (runs, ran, skipped, wall_s, counts per outcome).

    Examples
    --------
    >>> from lpvcert import campaign as C
    >>> plan = C.Plan("certificates/example_7_4.theorem-7.1.json", ["box"], [7], steps=150, prove=False)
    >>> rows, stats = C.run(plan, "campaign.csv", C.executor(workers=0))
    >>> stats["runs"], sorted({r["outcome"] for r in rows})
    (8, ['converged'])
    """
    from .certificate import atomic_write_json, atomic_write_text, check_output

    for p in (out, traj_path(out), meta_path(out)):
        check_output(p, [plan.source.path, *inputs], "campaign output")
    existing = read_results(out) if os.path.exists(out) else []
    done = {r["run_id"]: r for r in existing}
    pending = [r for r in plan.runs if r["run_id"] not in done]
    skipped = len(plan.runs) - len(pending)
    own = ex is None
    ex = ex or executor()
    t0 = time.perf_counter()
    meta = {**plan.meta(), "executor": ex.name, "workers": ex.workers}
    atomic_write_json(meta_path(out), {**meta, "status": "running"})
    rows_out = _Appender(out, header_line())
    traj_out = _Appender(traj_path(out)) if trajectories else None
    total, finished, interrupted = len(plan.runs), skipped, False
    if progress:
        progress(finished, total, skipped)
    try:
        for batch in ex.map_unordered(run_batch, [(plan.context, b) for b in _batches(pending, ex.workers)]):
            for row, tr in batch:
                if traj_out is not None:
                    tr = [[float(f"{v:.9g}") for v in xk] for xk in tr]
                    traj_out.write(json.dumps({"run_id": row["run_id"], "x": tr}, allow_nan=True) + "\n")
                rows_out.write(row_line(row))
                done[row["run_id"]] = row
                finished += 1
            if progress:
                progress(finished, total, skipped)
    except BaseException:
        interrupted = True
        ex.close(cancel=True)
        raise
    finally:
        rows_out.close()
        if traj_out is not None:
            traj_out.close()
        if own and not interrupted:
            ex.close()
    ordered = [done[r["run_id"]] for r in plan.runs]
    ids = {r["run_id"] for r in plan.runs}
    rest = [r for r in existing if r["run_id"] not in ids]
    atomic_write_text(out, header_line() + "".join(row_line(r) for r in ordered + rest), inputs=[plan.source.path])
    wall = time.perf_counter() - t0
    stats = {"runs": total, "ran": len(pending), "skipped": skipped, "wall_s": wall,
             "counts": {o: sum(r["outcome"] == o for r in ordered) for o in OUTCOMES}}
    atomic_write_json(meta_path(out), {**meta, "status": "done", **stats})
    return ordered, stats


# ============================================================================ the proof on an executor
def _proof_problem(text, digest):
    key = ("proof", digest)
    with _LOCK:
        if key not in _CACHE:
            from .model import model_from_dict
            from .verify import proof
            cert = json.loads(text)
            model = model_from_dict(cert["model"]["spec"])
            p = proof.Problem(cert, model)
            conds, _ = proof.conditions(p)
            _CACHE[key] = (p, conds)
        return _CACHE[key]


def proof_cells(payload):
    """Worker entry point of the proof on an executor.

    Worker entry point of the proof: (certificate JSON, its hash, [(condition, lo, hi)]) ->
    what lpvcert.verify.proof._evaluate returns per job (or the exception it raised).

    Parameters
    ----------
    payload : tuple
        (certificate JSON, its hash, list of (condition, lo, hi) jobs).

    Returns
    -------
    list
        One result (or exception) per job.
    """
    text, digest, jobs = payload
    from .verify import proof
    p, conds = _proof_problem(text, digest)
    out = []
    for i, lo, hi in jobs:
        try:
            out.append(proof._evaluate(p, conds[i], lo, hi))
        except proof.Unsupported as exc:
            out.append(exc)
    return out


def cell_map(ex, cert_dict, pieces=None):
    """A ``cell_map`` that runs the proof's cells on an executor.

    A ``cell_map`` for lpvcert.verify.proof.prove: every chunk of a pass is cut into pieces
    spread over the executor's workers, the pieces' results joined back per chunk.

    Parameters
    ----------
    ex : executor
        The executor.
    cert_dict : dict
        The certificate as JSON data.
    pieces : int, optional
        Pieces per chunk (default: the executor's workers).

    Returns
    -------
    callable
        ``cell_map(jobs) -> results``.
    """
    text = json.dumps(cert_dict, sort_keys=True)
    digest = hashlib.sha256(text.encode()).hexdigest()
    pieces = pieces or 2 * ex.workers

    def mapper(jobs):
        cells = sum(len(lo) for _, lo, _ in jobs)
        size = max(1, -(-cells // max(1, pieces)))
        parts, owner = [], []
        for j, (i, lo, hi) in enumerate(jobs):
            for a in range(0, len(lo), size):
                parts.append((i, lo[a:a + size], hi[a:a + size]))
                owner.append(j)
        tasks = [(text, digest, parts[a:a + 1]) for a in range(len(parts))]
        results = [r[0] for r in ex.map(proof_cells, tasks)]
        out = [[] for _ in jobs]
        for j, r in zip(owner, results):
            out[j].append(r)
        return [_join(rs) for rs in out]
    return mapper


def _join(rs):
    for r in rs:
        if isinstance(r, Exception):
            return r
    if len(rs) == 1:
        return rs[0]
    return tuple(np.concatenate([r[k] for r in rs]) for k in range(len(rs[0])))


def verify(source, ex=None, prove=True, proof_budget=None, progress=None):
    """Today's verdict on a certificate file, its proof run on an executor.

    Today's verdict on a certificate file (lpvcert.verify via its method), its proof's cells
    evaluated on the executor when the method's prover takes a ``cell_map`` (others run here).

    Parameters
    ----------
    source : Source or str or path-like
        The certificate file.
    ex : executor, optional
        Where the proof's cells are evaluated.
    prove : bool, optional
        Prove over the box (default) or the grid check only.
    proof_budget : dict, optional
        ``max_cells`` and ``time_budget_s``.
    progress : callable, optional
        Called with progress lines.

    Returns
    -------
    lpvcert.verify.Verdict
        Today's verdict.

    Raises
    ------
    lpvcert.report.campaign.CampaignError
        When the source is a model file.
    """
    import inspect

    from . import methods
    src = source if isinstance(source, Source) else Source(source)
    if src.certificate is None:
        raise CampaignError(f"{src.path}: a model file, not a certificate")
    M = methods.of(src.certificate)
    budget = dict(proof_budget or {})
    prover = methods._resolve(M.prover)
    if prove and ex is not None and prover is not None and "cell_map" in inspect.signature(prover).parameters:
        budget["cell_map"] = cell_map(ex, src.certificate.to_dict())
    return M.verify(src.certificate, prove=prove, proof_budget=budget or None, progress=progress)
