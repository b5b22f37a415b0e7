"""The campaign section of a report, and what reads and shows a campaign's results: the
results table (one CSV row per run, lpvcert.campaign writes it), the outcome tables per
initial-state group and horizon, and the figure in the style of Figure 7.5 (phase portraits at
three horizons for one saturation level; the fraction of converged runs per horizon).

This module sits in the report layer; lpvcert.campaign (above it) runs campaigns and uses the
file format defined here.
"""
from __future__ import annotations

import csv
import io
import itertools
import json
import os
import stat

import numpy as np

from . import doc as D
from .runs import RunError

SCHEMA = "lpvcert.campaign/1"
OUTCOMES = ("converged", "bounded", "diverged", "refused")
COLUMNS = ("run_id", "group", "index", "x0", "horizon", "iterations", "saturation", "disturbance", "steps",
           "outcome", "certified", "reason", "steps_run", "final_norm", "max_norm", "cost", "fallbacks",
           "scheduling_left_P", "max_abs_u", "inputs_within_bounds", "V_decrease_violations", "not_covered",
           "zero_input_steps", "time_s", "cpu_s")
TIME_COLUMNS = ("time_s", "cpu_s")
_INT = ("index", "horizon", "iterations", "steps", "steps_run", "fallbacks", "V_decrease_violations",
        "not_covered", "zero_input_steps")
_FLOAT = ("final_norm", "max_norm", "cost", "scheduling_left_P", "max_abs_u", "time_s", "cpu_s")
_BOOL = ("certified", "inputs_within_bounds")

class CampaignError(RunError):
    """Bad campaign input (a spec, a file): one line, exit code 2."""


# ============================================================================ the results file
def _cell(col, v):
    if v is None:
        return ""
    if col == "x0":
        return " ".join(repr(float(a)) for a in v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _parse(col, text):
    if text == "":
        return None
    if col == "x0":
        return [float(a) for a in text.split()]
    if col in _BOOL:
        return text == "true"
    if col in _INT:
        return int(text)
    if col in _FLOAT:
        return float(text)
    return text


def row_line(row):
    """One results row as a CSV line (the columns in COLUMNS order; floats by ``repr``).

    Parameters
    ----------
    row : dict
        A results row.

    Returns
    -------
    str
        The line, with its newline.
    """
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([_cell(c, row.get(c)) for c in COLUMNS])
    return buf.getvalue()


def header_line():
    """The header line of a results file.

    Returns
    -------
    str
        The column names, comma-separated, with a newline.
    """
    return ",".join(COLUMNS) + "\n"


def _bounded_text(path, **kw):
    """The text of a regular file of at most MAX_CAMPAIGN_BYTES (a device such as /dev/zero, a
    pipe or a larger file is refused before it is read to the end)."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):         # before open(): a FIFO would block it
            raise CampaignError(f"{path}: not a regular file (a device or a pipe)")
        with open(path, **kw) as fh:
            if not stat.S_ISREG(os.fstat(fh.fileno()).st_mode):
                raise CampaignError(f"{path}: not a regular file (a device or a pipe)")
            text = fh.read(MAX_CAMPAIGN_BYTES + 1)
    except OSError as exc:
        raise CampaignError(f"{path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise CampaignError(f"{path}: not UTF-8 text") from None
    if len(text) > MAX_CAMPAIGN_BYTES:
        raise CampaignError(f"{path}: more than the {MAX_CAMPAIGN_BYTES} bytes a campaign file may have")
    return text


def read_results(path):
    """The rows of a results file (a torn last line is ignored); CampaignError when it is not one.

    Parameters
    ----------
    path : str or path-like
        The results file (CSV).

    Returns
    -------
    list of dict
        The rows (an empty list for an empty file).

    Raises
    ------
    CampaignError
        When the file is not a campaign results file or a row is malformed.
    """
    text = _bounded_text(path, newline="")
    if not text.endswith("\n"):
        text = text[:text.rfind("\n") + 1]
    rd = csv.reader(io.StringIO(text))
    head = next(rd, None)
    if head is None:
        return []
    if tuple(head) != COLUMNS:
        raise CampaignError(f"{path}: not an lpvcert campaign results file (its columns differ)")
    rows = []
    for i, rec in enumerate(rd, 2):
        if len(rec) != len(COLUMNS):
            raise CampaignError(f"{path}:{i}: {len(rec)} fields, expected {len(COLUMNS)}")
        try:
            rows.append({c: _parse(c, t) for c, t in zip(COLUMNS, rec)})
        except ValueError as exc:
            raise CampaignError(f"{path}:{i}: {exc}") from None
    return rows


def traj_path(results):
    """The trajectory file beside a results file (``RESULTS.traj.jsonl``).

    Parameters
    ----------
    results : str
        The results file's path.

    Returns
    -------
    str
        The trajectory file's path.
    """
    return os.path.splitext(results)[0] + ".traj.jsonl"


def meta_path(results):
    """The meta file beside a results file (``RESULTS.meta.json``).

    Parameters
    ----------
    results : str
        The results file's path.

    Returns
    -------
    str
        The meta file's path.
    """
    return os.path.splitext(results)[0] + ".meta.json"


def read_trajectories(path, ids=None):
    """{run_id: (K, n) array} from a trajectory file (torn lines ignored).

    Parameters
    ----------
    path : str or path-like
        The trajectory file.
    ids : collection of str, optional
        Only these runs (default: all).

    Returns
    -------
    dict
        run_id -> (K, n) array of states.
    """
    out = {}
    if not os.path.exists(path):
        return out
    with open(path) as fh:
        for line in fh:
            if not line.endswith("\n"):
                break
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if ids is None or rec.get("run_id") in ids:
                out[rec["run_id"]] = np.asarray(rec["x"], float)
    return out


def outcomes_equal(a, b):
    """Rows a and b agree in every column but the time columns (bitwise: the CSV texts).

    Parameters
    ----------
    a, b : dict or list of dict
        Two rows, or two lists of rows (compared as multisets).

    Returns
    -------
    bool
        True when they agree.
    """
    def key(rows):
        return sorted(tuple(_cell(c, r.get(c)) for c in COLUMNS if c not in TIME_COLUMNS) for r in rows)
    return key(a) == key(b)


# ============================================================================ tables
def outcome_table(rows, certified_horizon=None):
    """{group: [{"N", "converged", "bounded", "diverged", "refused", "left_P", "certified", "runs"}]}.

    Parameters
    ----------
    rows : list of dict
        Results rows (:func:`read_results`).
    certified_horizon : int, optional
        The certified N, counted in the ``certified`` column.

    Returns
    -------
    dict
        group -> one dict per horizon N.
    """
    out = {}
    for g in dict.fromkeys(r["group"] for r in rows):
        sel = [r for r in rows if r["group"] == g]
        lines = []
        for N in sorted({r["horizon"] for r in sel}):
            s = [r for r in sel if r["horizon"] == N]
            e = {o: sum(r["outcome"] == o for r in s) for o in OUTCOMES}
            e.update(N=N, runs=len(s), left_P=sum((r["scheduling_left_P"] or 0) > 0 for r in s),
                     certified=sum(bool(r["certified"]) for r in s))
            lines.append(e)
        out[g] = lines
    return out


def markdown_tables(rows):
    """The outcome tables (:func:`outcome_table`) as Markdown, one per initial-state group.

    Parameters
    ----------
    rows : list of dict
        Results rows (:func:`read_results`).

    Returns
    -------
    str
        The tables.
    """
    parts = []
    for g, lines in outcome_table(rows).items():
        parts.append(f"\n### initial conditions: {g}\n")
        parts.append("| N | runs | converged | bounded | diverged | refused | certified | scheduling left P |")
        parts.append("|---|---|---|---|---|---|---|---|")
        for e in lines:
            parts.append(f"| {e['N']} | {e['runs']} | {e['converged']} | {e['bounded']} | {e['diverged']} | "
                         f"{e['refused']} | {e['certified']} | {e['left_P']} |")
    return "\n".join(parts).lstrip("\n")


def all_converge_from(rows):
    """Per group: the smallest N from which every run converges (None if none).

    Parameters
    ----------
    rows : list of dict
        Results rows (:func:`read_results`).

    Returns
    -------
    dict
        group -> N or None.
    """
    out = {}
    for g, lines in outcome_table(rows).items():
        Ns = [e["N"] for e in lines]
        ok = {e["N"]: e["converged"] == e["runs"] for e in lines}
        out[g] = next((N for N in Ns if all(ok[M] for M in Ns if M >= N)), None)
    return out


# ============================================================================ the figure
def figure(rows, meta, trajectories=None, saturation=None, horizons=None):
    """The figure of a campaign in the layout of Figure 7.5.

    Figure 7.5's layout (a matplotlib Figure): phase portraits (one saturation level, two
    states) at the last horizon before every group converges, the first one where all do and the
    certified one; the fraction of converged runs per horizon and initial-state group.

    Parameters
    ----------
    rows : list of dict
        Results rows (:func:`read_results`).
    meta : dict
        The campaign's meta data (sets, certified horizon, region).
    trajectories : dict, optional
        run_id -> states, for the phase portraits.
    saturation : str, optional
        The saturation level of the phase portraits (default 1.0 when present, else the first).
    horizons : sequence of int, optional
        The horizons of the phase portraits (default: chosen as above).

    Returns
    -------
    matplotlib.figure.Figure
        The figure.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trajectories = trajectories or {}
    Ns = sorted({r["horizon"] for r in rows})
    groups = list(dict.fromkeys(r["group"] for r in rows))
    sats = list(dict.fromkeys(r["saturation"] for r in rows))
    sat = saturation if saturation in sats else ("1.0" if "1.0" in sats else sats[0])
    conv = all_converge_from(rows)
    nc = _certified_horizon_of(meta)
    first = [v for v in conv.values() if v is not None]
    n_sim = max(first) if first else Ns[-1]
    shown = horizons or list(dict.fromkeys([max(Ns[0], _prev(Ns, n_sim)), n_sim, nc if nc in Ns else Ns[-1]]))
    n = len(meta.get("states") or [0, 0])
    portraits = n == 2
    cols = (len(shown) if portraits else 0) + 1
    fig, axes = plt.subplots(1, cols, figsize=(4.8 * cols, 4.6), squeeze=False)
    axes = axes[0]
    colour = {"converged": "tab:green", "bounded": "tab:orange", "diverged": "tab:red", "refused": "tab:gray"}
    box = (meta.get("sets") or {}).get("box")
    reg = (meta.get("sets") or {}).get("region")
    if portraits:
        lim = np.array([b if b else 1.0 for b in (box or [1.0, 1.0])], float) * 2.5
        for ax, N in zip(axes, shown):
            for r in rows:
                if r["horizon"] != N or r["saturation"] != sat:
                    continue
                tr = trajectories.get(r["run_id"])
                if tr is not None and len(tr):
                    tr = np.clip(tr, -2 * lim, 2 * lim)
                    ax.plot(tr[:, 0], tr[:, 1], color=colour[r["outcome"]], lw=0.8)
                ax.plot(*r["x0"][:2], "k.", ms=4)
            if box and all(box):
                ax.add_patch(plt.Rectangle((-box[0], -box[1]), 2 * box[0], 2 * box[1], fill=False, ls="--",
                                           label="state box (scheduling in P)"))
            if reg:
                th = np.linspace(0, 2 * np.pi, 200)
                Lc = np.linalg.cholesky(np.linalg.inv(np.asarray(reg["P"]) / reg["level"]))
                e = (Lc @ np.stack([np.cos(th), np.sin(th)])).T
                ax.plot(e[:, 0], e[:, 1], "b-", lw=1.2, label="certified {x'Px <= c}")
            ax.set_xlim(-lim[0], lim[0])
            ax.set_ylim(-lim[1], lim[1])
            cert = any(r["certified"] for r in rows if r["horizon"] == N and r["saturation"] == sat)
            ax.set_title(f"N = {N}, saturation {_sat_text(sat)}" + (" (certified)" if cert else ""))
            ax.set_xlabel((meta.get("states") or ["x1", "x2"])[0])
            ax.set_ylabel((meta.get("states") or ["x1", "x2"])[1])
            ax.legend(loc="upper left", fontsize=7)
    ax = axes[-1]
    for g, ls in zip(groups, itertools.cycle(("-", "--", ":", "-."))):
        frac = [np.mean([r["outcome"] == "converged" for r in rows if r["horizon"] == N and r["group"] == g])
                for N in Ns]
        ax.plot(Ns, frac, ls, marker="o", label=f"converged, x0: {g}")
    if nc is not None:
        ax.axvline(nc, color="b", lw=1, label=f"certified horizon N = {nc}")
    ax.set_xlabel("horizon N")
    ax.set_ylabel(f"fraction of runs ({len(sats)} saturation level{'s' if len(sats) > 1 else ''})")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("closed-loop campaign (Figure 7.5)")
    fig.tight_layout()
    return fig


def _prev(Ns, N):
    lower = [M for M in Ns if M < N]
    return lower[-1] if lower else N


def _certified_horizon_of(meta):
    h = meta.get("certified_horizon")
    return int(h) if isinstance(h, int) else None


def _sat_text(sat):
    if sat == "model":
        return "of the model"
    if sat.startswith("x"):
        return f"{sat[1:]} x the model's"
    return f"|u| <= {float(sat):g}"


def write_figure(path, rows, meta, trajectories=None, saturation=None, inputs=()):
    """The figure as a PNG file (written atomically).

    Parameters
    ----------
    path : str or path-like
        The PNG file.
    rows : list of dict
        Results rows (:func:`read_results`).
    meta : dict
        The campaign's meta data.
    trajectories : dict, optional
        run_id -> states.
    saturation : str, optional
        The saturation level of the phase portraits.
    inputs : sequence of path-like, optional
        Files never overwritten.

    Returns
    -------
    str or path-like
        ``path``.
    """
    import matplotlib.pyplot as plt

    from ..certificate import atomic_write_bytes
    fig = figure(rows, meta, trajectories, saturation)
    try:
        buf = io.BytesIO()
        fig.savefig(buf, dpi=110, format="png")
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buf.getvalue(), inputs=list(inputs), what="figure")
    return path


# ============================================================================ the report section
MAX_CAMPAIGN_BYTES = 200_000_000


def load(path):
    """(rows, meta, trajectories) of a results file and the files beside it."""
    path = os.fspath(path)
    try:
        size = os.path.getsize(path)
    except OSError as exc:
        raise CampaignError(f"{path}: {exc.strerror or exc}") from None
    if size > MAX_CAMPAIGN_BYTES:
        raise CampaignError(f"{path}: {size} bytes, more than the {MAX_CAMPAIGN_BYTES} a report reads")
    rows = read_results(path)
    if not rows:
        raise CampaignError(f"{path}: no runs")
    try:
        meta = json.loads(_bounded_text(meta_path(path))) if os.path.lexists(meta_path(path)) else {}
    except CampaignError:
        raise
    except (ValueError, RecursionError) as exc:
        raise CampaignError(f"{meta_path(path)}: {exc}") from None
    if not isinstance(meta, dict) or meta.get("schema", SCHEMA) != SCHEMA:
        raise CampaignError(f"{meta_path(path)}: not an lpvcert campaign description")
    tp = traj_path(path)
    big = os.path.exists(tp) and (os.path.getsize(tp) > MAX_CAMPAIGN_BYTES or not os.path.isfile(tp))
    trajs = {} if big else read_trajectories(tp, {r["run_id"] for r in rows})
    return rows, meta, trajs


def check_against(meta, cert_sha, model_name, path="<campaign>"):
    """A campaign belongs in a certificate's report when it ran that certificate file (or a
    model of the same name, uncertified: said so in the section)."""
    if meta.get("source_sha256") == cert_sha:
        return "certificate"
    if meta.get("kind") == "model" and meta.get("model") == model_name:
        return "model"
    raise CampaignError(f"{path}: a campaign of {meta.get('source', 'another source')} "
                        f"({meta.get('model', '?')}), not of this certificate")


def section(path, cert_sha, model_name):
    """The report section of a campaign: what ran, outcome tables, the figure.

    Parameters
    ----------
    path : str or path-like
        The campaign's results file.
    cert_sha : str
        The SHA-256 of the report's certificate (the campaign must be of it, or of its model).
    model_name : str
        The certificate's model name.

    Returns
    -------
    dict
        The report section.

    Raises
    ------
    CampaignError
        When the files cannot be read or the campaign is of another certificate or model.
    """
    rows, meta, trajs = load(path)
    kind = check_against(meta, cert_sha, model_name, os.fspath(path))
    counts = {o: sum(r["outcome"] == o for r in rows) for o in OUTCOMES}
    cert_runs = sum(bool(r["certified"]) for r in rows)
    ctx = meta.get("context") or {}
    blocks = [D.text(
        f"{len(rows)} closed-loop runs of {meta.get('source', '?')} ({'this certificate' if kind == 'certificate' else 'the model file, uncertified'}) "
        f"on {meta.get('executor', '?')}: {counts['converged']} converged (max|x| < {ctx.get('converged_tol', '?')}), "
        f"{counts['bounded']} bounded after {ctx.get('steps', '?')} samples, {counts['diverged']} diverged "
        f"(max|x| > {ctx.get('diverged_tol', '?')} or the controller failed), {counts['refused']} refused. "
        f"{cert_runs} run(s) by the certificate's own controller; the others "
        + ("ran uncertified (another horizon or other input bounds than certified)." if ctx.get("uncertified")
           else "were refused."))]
    blocks.append(D.kv([("horizons", ", ".join(str(v) for v in meta.get("horizons", []))),
                        ("iterations", ", ".join(str(v) for v in meta.get("iterations", []))),
                        ("saturation levels", ", ".join(_sat_text(s) for s in meta.get("saturations", []))),
                        ("disturbances", ", ".join(meta.get("disturbances", []))),
                        ("initial states", "; ".join(f"{g['label']} ({len(g['points'])})"
                                                     for g in meta.get("groups", [])))],
                       caption="the campaign"))
    for g, lines in outcome_table(rows).items():
        blocks.append(D.table([[e["N"], e["runs"], e["converged"], e["bounded"], e["diverged"], e["refused"],
                                e["certified"], e["left_P"]] for e in lines],
                              header=["N", "runs", "converged", "bounded", "diverged", "refused", "certified",
                                      "scheduling left P"],
                              caption=f"outcomes per horizon, initial states {g}"))
    conv = all_converge_from(rows)
    blocks.append(D.bullets([f"every run from {g} converges for all N ≥ {N}" if N is not None else
                             f"not every run from {g} converges at the largest horizon" for g, N in conv.items()]))
    blocks.append(D.figure(figure(rows, meta, trajs), "closed-loop campaign in the style of Figure 7.5: phase "
                           "portraits (green converged, orange bounded, red diverged) and the converged fraction "
                           "per horizon", "campaign"))
    return D.section("campaign", "Closed-loop campaign", [b for b in blocks if b])

