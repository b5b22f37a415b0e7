"""The report's figures (matplotlib, Agg backend).  Each builder returns a matplotlib Figure
(or None when the certificate has nothing to draw); the geometry each figure shows is kept on
``fig.lpvcert`` (plain data) so tests can check it numerically."""
from __future__ import annotations

import itertools

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import ingredients as ingr  # noqa: E402
from .margins import MAPS, worst_point  # noqa: E402

COLORS = ["#1f5fa8", "#c0392b", "#2e8b57", "#8e44ad", "#d4820f", "#17a2b8", "#6c757d", "#b5651d", "#e83e8c"]
BOUND = dict(color="#444444", ls="--", lw=1.0)
plt.rcParams.update({"font.size": 9, "axes.titlesize": 9, "axes.labelsize": 9, "legend.fontsize": 7.5,
                     "figure.dpi": 100, "savefig.dpi": 130, "axes.grid": True, "grid.alpha": 0.3})


def new_figure(rows, cols, width=7.2, cell=3.0, **kw):
    fig, axes = plt.subplots(rows, cols, figsize=(width, cell * rows + 0.6), squeeze=False, **kw)
    fig.lpvcert = {}
    return fig, axes


def _grid_shape(count):
    cols = min(count, 3)
    return (count + cols - 1) // cols, cols


def equal_aspect(ax, max_ratio=6.0):
    """One unit is as long on both axes (ellipses look like themselves): the axes box shrinks
    to the limits' ratio, or, when that ratio is extreme, the limits grow instead."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    wx, wy = abs(x1 - x0), abs(y1 - y0)
    if wy > max_ratio * wx:
        c, h = (x0 + x1) / 2, wy / max_ratio / 2
        ax.set_xlim(c - h, c + h)
    elif wx > max_ratio * wy:
        c, h = (y0 + y1) / 2, wx / max_ratio / 2
        ax.set_ylim(c - h, c + h)
    ax.set_aspect("equal", adjustable="box")


def mark_binding(ax, x, y=None, pad=0.05):
    """The binding-point marker (gid "binding"), with the limits widened so that it lies well
    inside the axes, never clipped at a corner."""
    (ln,) = ax.plot([x], [y], "x", color="black", ms=8, mew=2, zorder=5, clip_on=False)
    ln.set_gid("binding")
    for get, setl, v in ((ax.get_xlim, ax.set_xlim, x), (ax.get_ylim, ax.set_ylim, y)):
        lo, hi = get()
        d = pad * (hi - lo if hi > lo else 1.0)
        setl(min(lo, v - d), max(hi, v + d))
    return ln


# ---------------------------------------------------------------- output
DENSE = 2000            # a collection with more elements is rasterized in vector output
DENSE_VERTICES = 20000  # axes whose lines hold more vertices (e.g. a campaign's phase portraits)
LINE_Z, RASTER_Z = 1.2, 1.3     # ... draw them below the ticks (1.5) as one image


def prepare(fig):
    """Make a report figure ready for vector output (SVG, PDF), in place and idempotent:
    dense collections (heat maps, scatter clouds with more than DENSE elements) rasterized,
    clouds of long lines (more than DENSE_VERTICES vertices in one axes) rasterized as one
    image, and on every linear axis fewer ticks where the tick labels would overlap.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.

    Returns
    -------
    matplotlib.figure.Figure
        The same figure.
    """
    for ax in _all_axes(fig):
        for coll in ax.collections:
            if _size(coll) > DENSE:
                coll.set_rasterized(True)
        _rasterize_line_cloud(ax)
    uncrowd_ticks(fig)
    return fig


def _rasterize_line_cloud(ax):
    """Hundreds of trajectories in one axes (more than DENSE_VERTICES vertices): the long lines
    go below the ticks and grid and are rasterized together, as one image (axes, ticks, labels
    and short lines such as markers stay vector)."""
    lines = [ln for ln in ax.lines if ln.get_visible()]
    if sum(len(ln.get_xydata()) for ln in lines) <= DENSE_VERTICES:
        return False
    for ln in lines:
        if len(ln.get_xydata()) > 50:
            ln.set_zorder(min(ln.get_zorder(), LINE_Z))
    ax.set_rasterization_zorder(RASTER_Z)
    return True


def _all_axes(fig):
    out = []
    for ax in fig.axes:
        out += [ax] + list(getattr(ax, "child_axes", []))
    return out


def _size(coll):
    offsets = coll.get_offsets()
    return max(len(coll.get_paths()), len(offsets) if offsets is not None else 0)


def uncrowd_ticks(fig, pad=2.0, tries=4):
    """Where tick labels overlap (measured on a draw), the axis gets fewer ticks: a
    MaxNLocator with fewer bins, until the labels stand apart (linear axes only).

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure (drawn without output to measure its labels).
    pad : float
        The least gap between two labels, points.
    tries : int
        At most this many reductions per axis.

    Returns
    -------
    int
        The number of axes whose ticks were reduced.
    """
    from matplotlib.ticker import AutoLocator, MaxNLocator
    changed = set()
    for _ in range(tries):
        fig.draw_without_rendering()
        renderer = fig.canvas.get_renderer()
        crowded = [(ax, axis) for ax in _all_axes(fig) if ax.get_visible()
                   for axis in (ax.xaxis, ax.yaxis)
                   if axis.get_scale() == "linear" and isinstance(axis.get_major_locator(), (AutoLocator, MaxNLocator))
                   and _overlap(axis, renderer, pad * fig.dpi / 72.0)]
        if not crowded:
            break
        for ax, axis in crowded:
            shown = len(_shown_labels(axis, renderer))
            axis.set_major_locator(MaxNLocator(nbins=max(1, shown - 2), steps=[1, 2, 2.5, 5, 10],
                                               min_n_ticks=2 if shown > 3 else 1))
            changed.add(id(ax))
    return len(changed)


def _shown_labels(axis, renderer):
    lo, hi = sorted(axis.get_view_interval())
    tol = 1e-9 * max(1.0, abs(hi - lo))
    boxes = []
    for tick in axis.get_major_ticks():
        lab = tick.label1
        if lo - tol <= tick.get_loc() <= hi + tol and lab.get_visible() and lab.get_text():
            boxes.append(lab.get_window_extent(renderer))
    return boxes


def _overlap(axis, renderer, pad):
    """Two neighbouring tick labels of `axis` closer than `pad` pixels."""
    boxes = _shown_labels(axis, renderer)
    horizontal = axis.axis_name == "x"
    boxes.sort(key=lambda b: b.x0 if horizontal else b.y0)
    for a, b in zip(boxes, boxes[1:]):
        if (b.x0 - a.x1 if horizontal else b.y0 - a.y1) < pad:
            return True
    return False


# ---------------------------------------------------------------- terminal sets
def plot_planes(n, priority, limit=4):
    """Planes (i, j) to project on: pairs of the first `limit` coordinates in priority order
    (scheduled states first)."""
    order = list(dict.fromkeys(list(priority) + list(range(n))))[:limit]
    return [tuple(sorted(p)) for p in itertools.combinations(order, 2)]


def _box_lines(ax, i, j, bounds, label):
    """The admissible set's bounds on coordinates i, j (dashed); bounds {index: xbar}."""
    drawn = False
    for axis, k in ((0, i), (1, j)):
        b = bounds.get(k)
        if b is None or not np.isfinite(b):
            continue
        for s in (-b, b):
            if axis == 0:
                ln = ax.axvline(s, **BOUND)
            else:
                ln = ax.axhline(s, **BOUND)
            ln.set_gid(f"bound:{k}")
            if not drawn:
                ln.set_label(label)
                drawn = True


def terminal_sets(ing, names, bounds, family, family_labels, planes, center=None, title=None):
    """Projections of the terminal set(s) on each plane, with the admissible set's bounds.

    family: parameter points (K, d) at which E(rho) is drawn; bounds: {state index: xbar}."""
    if not planes:
        return None
    rows, cols = _grid_shape(len(planes))
    fig, axes = new_figure(rows, cols, cell=2.6 if cols == 3 else 3.2)
    E = ing.shape_matrix(family)
    c = np.zeros(E.shape[-1]) if center is None else np.asarray(center, float)
    data = {"planes": planes, "shape_matrices": E, "center": c, "family": family, "extents": {}}
    for ax, (i, j) in zip(axes.flat, planes):
        span = [0.0, 0.0]
        for k, Ek in enumerate(E):
            S = ingr.projection(Ek, i, j)
            pts = ingr.ellipse_points(S, c[[i, j]])
            lw, style = (1.8, "-") if k == len(E) - 1 else (1.0, "-")
            ln, = ax.plot(pts[:, 0], pts[:, 1], style, lw=lw, color=COLORS[k % len(COLORS)],
                          label=family_labels[k] if len(E) > 1 else "terminal set")
            ln.set_gid(f"ellipse:{k}:{i}:{j}")
            span = [max(span[0], abs(pts[:, 0] - 0).max()), max(span[1], abs(pts[:, 1]).max())]
            data["extents"][(k, i, j)] = (ingr.extent(S, 0), ingr.extent(S, 1))
        _box_lines(ax, i, j, bounds, "admissible set $\\mathcal{P}_x$")
        bx = [bounds.get(i, np.nan), bounds.get(j, np.nan)]
        lim = [np.nanmax([span[0], bx[0]]) * 1.12, np.nanmax([span[1], bx[1]]) * 1.12]
        ax.set_xlim(-lim[0] + c[i], lim[0] + c[i]) if np.isfinite(lim[0]) and lim[0] > 0 else None
        ax.set_ylim(-lim[1] + c[j], lim[1] + c[j]) if np.isfinite(lim[1]) and lim[1] > 0 else None
        ax.plot([c[i]], [c[j]], "k+", ms=6)
        equal_aspect(ax, max_ratio=2.0)                 # a narrow axis still has room for its ticks
        _zoom_if_tiny(ax, E, c, i, j, lim)
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        ax.ticklabel_format(style="sci", scilimits=(-3, 3))
    for ax in list(axes.flat)[len(planes):]:
        ax.set_visible(False)
    rows = _shared_legend(fig, axes.flat[0])
    if title:
        fig.suptitle(title, fontsize=9.5)
    fig.tight_layout(rect=(0, 0, 1, 1 - (0.15 + 0.17 * rows) / fig.get_size_inches()[1]))
    fig.lpvcert = data
    return fig


def _zoom_if_tiny(ax, E, c, i, j, lim, ratio=0.08):
    """An inset that magnifies the sets when they are tiny against the admissible set."""
    ext = [max(np.sqrt(Ek[i, i]) for Ek in E), max(np.sqrt(Ek[j, j]) for Ek in E)]
    if not all(np.isfinite(lim)) or (ext[0] > ratio * lim[0] and ext[1] > ratio * lim[1]):
        return None
    ins = ax.inset_axes([0.6, 0.6, 0.38, 0.38])
    for k, Ek in enumerate(E):
        pts = ingr.ellipse_points(ingr.projection(Ek, i, j), c[[i, j]])
        ins.plot(pts[:, 0], pts[:, 1], lw=1.6 if k == len(E) - 1 else 0.9, color=COLORS[k % len(COLORS)])
    ins.set_xlim(c[i] - 1.15 * ext[0], c[i] + 1.15 * ext[0])
    ins.set_ylim(c[j] - 1.15 * ext[1], c[j] + 1.15 * ext[1])
    equal_aspect(ins)
    ins.tick_params(labelsize=5.5)
    ins.ticklabel_format(style="sci", scilimits=(-2, 2))
    ins.xaxis.get_offset_text().set_fontsize(5.5)
    ins.yaxis.get_offset_text().set_fontsize(5.5)
    ins.set_title(f"zoom ×{min(lim[0] / ext[0], lim[1] / ext[1]):.0f}", fontsize=6, pad=2)
    ins.set_facecolor("#fbfbfd")
    return ins


def translated_family(ing, names, plane, centers, ref_box, bounds):
    """Figure 5.2 / 5.3b: the terminal set translated to set points r of R, projected on the
    plane of two latent output coordinates, with the box R and the admissible bounds."""
    i, j = plane
    E = ing.shape_matrix(np.zeros((1, len(ing.parameters))))[0]
    S = ingr.projection(E, i, j)
    fig, axes = new_figure(1, 1, width=5.4, cell=4.2)
    ax = axes[0, 0]
    (a, b), (c, d) = ref_box
    ax.fill([a, b, b, a], [c, c, d, d], color="#2e8b57", alpha=0.12, label="admissible set points R")
    for k, r in enumerate(centers):
        pts = ingr.ellipse_points(S, r)
        ln, = ax.plot(pts[:, 0], pts[:, 1], color=COLORS[k % len(COLORS)], lw=1.3,
                      label="terminal set translated to r" if k == 0 else None)
        ln.set_gid(f"ellipse:{k}:{i}:{j}")
        ax.plot(*r, "+", color=COLORS[k % len(COLORS)], ms=6)
    _box_lines(ax, i, j, bounds, "admissible set Pᵧ")
    ax.set_xlabel(names[i])
    ax.set_ylabel(names[j])
    equal_aspect(ax)
    _shared_legend(fig, ax)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    fig.lpvcert = {"plane": plane, "centers": [np.asarray(r) for r in centers], "shape_matrix": S}
    return fig


def _shared_legend(fig, ax):
    h, lab = ax.get_legend_handles_labels()
    uniq = dict(zip(lab, h))
    if not uniq:
        return 0
    ncol = min(len(uniq), 3 if len(uniq) > 4 else 5)
    fig.legend(uniq.values(), uniq.keys(), loc="upper center", ncol=ncol, frameon=False, bbox_to_anchor=(0.5, 1.0))
    return -(-len(uniq) // ncol)


# ---------------------------------------------------------------- margin maps
def margin_maps(margins, params, synth_points=None):
    """Heat maps over the first two parameters (worst over the others) of each margin
    (>= 0 holds): red where a condition fails, the zero level as a black line."""
    kinds = [k for k in MAPS if k in margins and not is_uniform(margins[k])]
    pts = np.asarray(margins["points"], float)
    d = pts.shape[1]
    if not kinds or d == 0:
        return None
    rows, cols = (2, 2) if len(kinds) == 4 else _grid_shape(len(kinds))
    fig, axes = new_figure(rows, cols, cell=2.9 if cols == 3 else 3.2)
    fig.lpvcert = {"kinds": kinds, "worst": {}, "uniform": uniform_maps(margins)}
    for ax, kind in zip(axes.flat, kinds):
        vals = np.asarray(margins[kind], float)
        w = worst_point(vals)
        if d == 1:
            order = np.argsort(pts[:, 0])
            ax.plot(pts[order, 0], vals[order], color=COLORS[0])
            ax.axhline(0.0, **BOUND)
            ax.set_xlabel(params[0])
            if w is not None and np.isfinite(vals[w]):
                mark_binding(ax, pts[w, 0], vals[w])
        else:
            xs, ys, Z = _reduce_2d(pts, vals)
            mesh = ax.pcolormesh(xs, ys, Z.T, shading="nearest", rasterized=True, **_colors(Z))  # an image
            cb = fig.colorbar(mesh, ax=ax, fraction=0.046, pad=0.03, format=bar_format(np.nanmin(Z), np.nanmax(Z)))
            cb.ax.tick_params(labelsize=7)
            if np.nanmin(Z) < 0.0 < np.nanmax(Z):
                ax.contour(xs, ys, Z.T, levels=[0.0], colors="black", linewidths=1.2)
            if synth_points is not None and len(synth_points):
                sp = np.asarray(synth_points, float)
                ax.plot(sp[:, 0], sp[:, 1], ".", color="white", ms=3.5, mec="black", mew=0.4)
            if w is not None and not is_uniform(vals):
                mark_binding(ax, pts[w, 0], pts[w, 1])
            ax.set_xlabel(params[0])
            ax.set_ylabel(params[1])
            ax.grid(False)
        worst = None if w is None else float(vals[w])
        fig.lpvcert["worst"][kind] = (worst, None if w is None else pts[w].tolist())
        ax.set_title(f"{MAPS[kind]}\nsmallest {worst:.4g}" if worst is not None else MAPS[kind])
    for ax in list(axes.flat)[len(kinds):]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig


def bar_format(lo, hi):
    """A colour bar's tick format with enough significant digits that ticks across [lo, hi]
    read differently (a margin from 0.76312 to 0.76371 needs 5, not the 3 of "%.3g").

    Parameters
    ----------
    lo, hi : float
        The range shown.

    Returns
    -------
    str
        A printf format, "%.<d>g" with 3 <= d <= 10.
    """
    span, size = abs(hi - lo), max(abs(lo), abs(hi))
    if not (np.isfinite(span) and span > 0 and size > 0):
        return "%.3g"
    return f"%.{int(min(10, max(3, np.ceil(np.log10(size / span)) + 2)))}g"


def uniform_maps(margins):
    """{kind: value} of the margins that are the same at every parameter point (e.g. the input-
    and state-bound margins of constant ingredients): not drawn, their value is stated."""
    return {k: float(np.nanmin(np.asarray(margins[k], float))) for k in MAPS
            if k in margins and is_uniform(margins[k])}


def is_uniform(vals, rel=1e-9):
    """A map with (numerically) one value everywhere: drawn, it would be a blank block."""
    v = np.asarray(vals, float)
    v = v[np.isfinite(v)]
    return v.size == 0 or float(np.ptp(v)) <= rel * max(1.0, float(np.max(np.abs(v))))


def _colors(Z):
    """Red-yellow-green centred on 0 when the map has negative values, else greens."""
    from matplotlib.colors import TwoSlopeNorm
    lo, hi = np.nanmin(Z), np.nanmax(Z)
    if lo < 0:
        return {"cmap": "RdYlGn", "norm": TwoSlopeNorm(vmin=lo, vcenter=0.0, vmax=max(hi, 1e-12 + abs(lo) * 1e-3))}
    # all holds: the colours span the map's own range (a margin that varies by 2 % is not one
    # dark block); the colour bar and the title give the values
    return {"cmap": "YlGn", "vmin": lo, "vmax": hi if hi > lo else lo + max(abs(lo), 1.0) * 1e-9}


def _reduce_2d(pts, vals):
    """Values on the grid of the first two parameters, the minimum over the others."""
    xs = np.unique(np.round(pts[:, 0], 12))
    ys = np.unique(np.round(pts[:, 1], 12))
    Z = np.full((len(xs), len(ys)), np.inf)
    ix = np.searchsorted(xs, np.round(pts[:, 0], 12))
    iy = np.searchsorted(ys, np.round(pts[:, 1], 12))
    np.minimum.at(Z, (ix, iy), vals)
    Z[~np.isfinite(Z)] = np.nan
    return xs, ys, Z


# ---------------------------------------------------------------- closed loop
def _steps(run):
    x = np.asarray(run["x"], float)
    u = np.asarray(run["u"], float)
    if u.ndim == 1:
        u = u[:, None]
    if x.ndim == 1:
        x = x[:, None]
    t = np.asarray(run.get("t") or np.arange(len(u)) * float(run.get("Ts") or 1.0), float)
    Ts = float(run.get("Ts") or (t[1] - t[0] if len(t) > 1 else 1.0))
    tx = np.append(t, t[-1] + Ts) if len(x) == len(t) + 1 else t[:len(x)]
    return t, tx, x, u


def closed_loop_states(runs, labels, names, bounds):
    """States over time, one panel per state (at most 8), bounds dashed."""
    if not runs:
        return None
    n = np.asarray(runs[0]["x"]).shape[-1] if np.ndim(runs[0]["x"]) == 2 else 1
    shown = list(range(min(n, 8)))
    rows, cols = (len(shown) + 1) // 2, 2 if len(shown) > 1 else 1
    fig, axes = new_figure(rows, cols, cell=2.0)
    for r, (run, lab) in enumerate(zip(runs, labels)):
        t, tx, x, u = _steps(run)
        for ax, j in zip(axes.flat, shown):
            ax.plot(tx, x[:, j], color=COLORS[r % len(COLORS)], lw=1.2, label=lab)
    for ax, j in zip(axes.flat, shown):
        b = bounds.get(j)
        if b is not None and np.isfinite(b):
            ax.axhline(b, **BOUND, label="bound")
            ax.axhline(-b, **BOUND)
        ax.set_ylabel(names[j] if j < len(names) else f"x{j + 1}")
    for ax in list(axes.flat)[len(shown):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("t")
    _shared_legend(fig, axes.flat[0])
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    return fig


def closed_loop_inputs(runs, labels, input_names, input_bounds):
    """Inputs (with their bounds), the cost monitor and the boolean monitors."""
    if not runs:
        return None
    m = np.asarray(runs[0]["u"]).shape[-1] if np.ndim(runs[0]["u"]) == 2 else 1
    strip = max(monitor_rows(r) for r in runs)
    heights = [1.7] * (m + 1) + [max(1.2, 0.26 * strip + 0.6)]     # 0.26 in per monitor row: readable labels
    fig, axes = plt.subplots(m + 2, 1, figsize=(7.2, sum(heights) + 0.6), squeeze=False,
                             gridspec_kw={"height_ratios": heights})
    fig.lpvcert = {"monitor_rows": strip}
    for r, (run, lab) in enumerate(zip(runs, labels)):
        t, tx, x, u = _steps(run)
        col = COLORS[r % len(COLORS)]
        for i in range(m):
            axes[i, 0].step(t, u[:, i], where="post", color=col, lw=1.2, label=lab)
        mon = run.get("monitors") or {}
        cost = np.asarray(mon.get("cost", []), float)
        if cost.size:
            ax = axes[m, 0]
            ok = cost[np.isfinite(cost)]
            ax.plot(t[:len(cost)], cost, color=col, lw=1.2)
            if ok.size and ok.min() > 0:
                ax.set_yscale("log")
        _bool_monitors(axes[m + 1, 0], t, mon, run.get("flags"), r, len(runs))
    for i in range(m):
        lo, hi = input_bounds[i]
        for v in (lo, hi):
            if np.isfinite(v):
                axes[i, 0].axhline(v, **BOUND)
        axes[i, 0].set_ylabel(input_names[i] if i < len(input_names) else f"u{i + 1}")
    axes[m, 0].set_ylabel("cost J(k)")
    axes[-1, 0].set_xlabel("t")
    _shared_legend(fig, axes[0, 0])
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig


def outputs_vs_reference(runs, labels, output_names, output_bounds=None):
    """Input-output runs: each measured output y_i against its reference r_i (the set point
    applied), one panel per output; None when no run has outputs and a reference."""
    runs_l = [(r, lab) for r, lab in zip(runs, labels) if _output_reference(r) is not None]
    if not runs_l:
        return None
    l = _output_reference(runs_l[0][0])[2].shape[1]
    fig, axes = plt.subplots(l, 1, figsize=(7.2, 1.9 * l + 0.7), squeeze=False, sharex=True)
    data = {"outputs": l, "runs": []}
    for q, (run, lab) in enumerate(runs_l):
        t, tx, y, r = _output_reference(run)
        col = COLORS[q % len(COLORS)]
        for i in range(l):
            ax = axes[i, 0]
            ly, = ax.plot(tx[:len(y)], y[:, i], color=col, lw=1.3, label=f"output y ({lab})" if len(runs_l) > 1
                          else "measured output y")
            ly.set_gid(f"output:{q}:{i}")
            lr, = ax.step(t[:len(r)], r[:, i], where="post", color="#444444" if q == 0 else col, ls="--", lw=1.1,
                          label="reference r" if q == 0 else None)
            lr.set_gid(f"reference:{q}:{i}")
        data["runs"].append({"y": y, "r": r})
    for i in range(l):
        axes[i, 0].set_ylabel(output_names[i] if i < len(output_names) else f"y{i + 1}")
        if output_bounds is not None and i < len(output_bounds):
            for v in output_bounds[i]:
                if np.isfinite(v):
                    axes[i, 0].axhline(v, color="#2e8b57", lw=0.8, ls=":")
    axes[-1, 0].set_xlabel("t")
    _shared_legend(fig, axes[0, 0])
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_size_inches()[1]))
    fig.lpvcert = data
    return fig


def _output_reference(run):
    """(t, tx, y (K+1, l), r (K, l)) of a run with outputs and a per-step reference, else None."""
    ref = run.get("reference")
    r = ref.get("applied") or ref.get("r") if isinstance(ref, dict) else None
    if run.get("y") is None or not isinstance(r, list) or not r:
        return None
    try:
        y = np.atleast_2d(np.asarray(run["y"], float))
        r = np.asarray(r, float)
    except (TypeError, ValueError):
        return None
    if r.ndim != 2 or y.ndim != 2 or r.shape[1] != y.shape[1]:
        return None
    t, tx, _, _ = _steps(run)
    return t, tx, y, r


def is_check(name):
    """A boolean monitor that must hold (…_ok, rho_in_P); others (e.g. terminal_active) only inform."""
    return name.endswith("_ok") or "_in_" in name or name == "fallback flag"


def _bool_names(mon):
    return [k for k, v in (mon or {}).items() if isinstance(v, list) and any(isinstance(e, bool) for e in v)
            and all(isinstance(e, bool) or e is None for e in v)]


def monitor_rows(run):
    return len(_bool_names(run.get("monitors"))) + (1 if run.get("flags") else 0)


def runs_of(mask):
    """(start, stop) index pairs of the maximal runs of True in a boolean sequence.

    Parameters
    ----------
    mask : array_like of bool
        The sequence.

    Returns
    -------
    list of tuple of int
        Half-open index ranges [start, stop), in order.
    """
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def _spans(ax, tt, dt, mask, y, height, color):
    """Bars over the steps where `mask` holds (one rectangle per run of steps, each step
    [t_k, t_k + dt)); returns the number of bars."""
    bars = [(tt[a], tt[b - 1] + dt - tt[a]) for a, b in runs_of(mask)]
    if bars:
        ax.broken_barh(bars, (y - height / 2, height), facecolors=color, edgecolors="none")
    return len(bars)


def _bool_monitors(ax, t, mon, flags, r, count):
    """One row per boolean monitor (and the fallback flags): checks green where they hold and
    red (with a x at each violated step when there are few) where violated; informative flags
    grey where true.  Runs of equal steps are drawn as one bar each (a 600-step run stays a few
    dozen shapes, not thousands of markers)."""
    names = _bool_names(mon)
    rows = names + (["fallback flag"] if flags else [])
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    band = 0.8 / max(count, 1)
    for q, name in enumerate(rows):
        vals = [not bool(f) for f in flags] if name == "fallback flag" else mon[name]
        y = q + (r - (count - 1) / 2) * band
        good = np.array([v is True for v in vals])
        bad = np.array([v is False for v in vals])
        tt = t[:len(vals)]
        if is_check(name):
            _spans(ax, tt, dt, good, y, 0.35 * band, "#2e8b57")
            _spans(ax, tt, dt, bad, y, 0.75 * band, "#c0392b")
            if 0 < bad.sum() <= 40:
                ax.plot(tt[bad] + dt / 2, np.full(bad.sum(), y), "x", color="#7a1d12", ms=5, mew=1.2)
        else:
            _spans(ax, tt, dt, good, y, 0.35 * band, "#9aa1ab")
            short = [(a, b) for a, b in runs_of(good) if (b - a) * dt < 0.01 * max(dt * len(tt), dt)]
            if 0 < len(short) <= 40:                   # a flag true for a step or two: visible anyway
                ax.plot([tt[a] + (b - a) * dt / 2 for a, b in short], [y] * len(short), "o", color="#6c757d", ms=3)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels([n.replace("_", " ") for n in rows], fontsize=7.5)
    ax.set_ylim(-0.6, max(len(rows), 1) - 0.4)
    ax.grid(False)
    ax.set_title("monitors (green: holds; red ×: violated; grey: flag true; blank: not evaluated)", loc="left")


def predicted_trajectory(ing, run, names, bounds, plane, rho_of):
    """Figure 3.8b: the prediction at k = 0 and the terminal set it must reach, with the
    closed-loop path, on one plane."""
    pred = prediction_k0(run)
    i, j = plane
    t, tx, x, u = _steps(run)
    fig, axes = new_figure(1, 1, width=5.2, cell=4.0)
    ax = axes[0, 0]
    ax.plot(x[:, i], x[:, j], "-", color="#6c757d", lw=1.0, label="closed loop")
    ax.plot(x[0, i], x[0, j], "ko", ms=4, label="x(0)")
    data = {"plane": plane}
    if pred is not None:
        ax.plot(pred[:, i], pred[:, j], "o-", color=COLORS[0], ms=2.5, lw=1.3, label="prediction at k = 0")
        ax.plot(pred[-1, i], pred[-1, j], "s", color=COLORS[0], ms=5)
        data["prediction"] = pred
    if ing.has_set:
        xN = pred[-1] if pred is not None else x[-1]
        rho = rho_of(xN)
        E = ing.shape_matrix(np.atleast_2d(rho))[0]
        c = ing.center if ing.center is not None else np.zeros(E.shape[0])
        pts = ingr.ellipse_points(ingr.projection(E, i, j), c[[i, j]])
        ln, = ax.plot(pts[:, 0], pts[:, 1], color=COLORS[1], lw=1.8, label="terminal set at ρ(x_N)")
        ln.set_gid(f"ellipse:0:{i}:{j}")
        data["shape_matrix"] = E
    elif ing.P_const is not None:                   # Theorem 7.1: no terminal set; V = x'Px
        P = ing.P_const(np.zeros((1, len(ing.parameters))))[0]
        data["levels"] = _level_sets(ax, P, bounds, x[0], i, j)
    _box_lines(ax, i, j, bounds, "admissible set")
    ax.set_xlabel(names[i])
    ax.set_ylabel(names[j])
    equal_aspect(ax)
    _shared_legend(fig, ax)
    fig.tight_layout(rect=(0, 0, 1, 0.88))
    fig.lpvcert = data
    return fig


def region_level(P, bounds):
    """The largest c with {x : x'Px <= c} inside the box |x_j| <= bounds[j] (None without bounds)."""
    Pi = np.linalg.inv(P)
    idx = [j for j in bounds if np.isfinite(bounds[j]) and j < len(Pi)]
    return min(bounds[j] ** 2 / Pi[j, j] for j in idx) if idx else None


def _level_sets(ax, P, bounds, x0, i, j):
    """Theorem 7.1's sets on plane (i, j): the largest level set of V = x'Px inside the
    certified region (solid, gid ellipse:0) and the level set through x(0) (dotted, ellipse:1)."""
    Pi = np.linalg.inv(P)
    out = {}
    c = region_level(P, bounds)
    v0 = float(np.asarray(x0) @ P @ np.asarray(x0))
    for k, (level, lab, style) in enumerate(((c, "largest level set of V in the region", "-"),
                                             (v0, "level set of V through x(0)", ":"))):
        if level is None or not level > 0:
            continue
        pts = ingr.ellipse_points(level * Pi[np.ix_([i, j], [i, j])])
        ln, = ax.plot(pts[:, 0], pts[:, 1], style, color=COLORS[1 + k], lw=1.6 if k == 0 else 1.2, label=lab)
        ln.set_gid(f"ellipse:{k}:{i}:{j}")
        out["region" if k == 0 else "x0"] = level
    return out


def prediction_k0(run):
    """The predicted state sequence at k = 0 from a run file, if it carries one:
    run["predictions"] as {"x": [K][N+1][n]} or a list [K][N+1][n], or run["prediction_k0"]."""
    p = run.get("prediction_k0")
    if p is None:
        p = run.get("predictions")
        if isinstance(p, dict):
            p = p.get("X") or p.get("x") or p.get("states")
        if isinstance(p, list) and p:
            p = p[0]
    try:
        arr = np.asarray(p, float)
    except (TypeError, ValueError):
        return None
    if arr.ndim != 2 or len(arr) < 1:
        return None
    x0 = np.asarray(run["x"][0], float)
    if arr.shape[1] == x0.size and (len(arr) == run.get("horizon") or not np.allclose(arr[0], x0)):
        arr = np.vstack([x0[None, :], arr])          # the runtime stores x(k+1..k+N): prepend x(k)
    return arr if len(arr) > 1 else None


def translated_sets(ing, run, names, plane, centers):
    """Figure 5.3b: the terminal set translated to each set point, with the path on one plane."""
    i, j = plane
    t, tx, x, u = _steps(run)
    fig, axes = new_figure(1, 1, width=5.2, cell=4.0)
    ax = axes[0, 0]
    ax.plot(x[:, i], x[:, j], "-", color="#6c757d", lw=1.0, label="closed loop")
    E = ing.shape_matrix(np.zeros((1, len(ing.parameters))))[0]
    data = {"plane": plane, "centers": [], "shape_matrix": E}
    for k, c in enumerate(centers):
        c = np.asarray(c, float)
        pts = ingr.ellipse_points(ingr.projection(E, i, j), c[[i, j]])
        ln, = ax.plot(pts[:, 0], pts[:, 1], color=COLORS[k % len(COLORS)], lw=1.4,
                      label="translated terminal sets" if k == 0 else None)
        ln.set_gid(f"ellipse:{k}:{i}:{j}")
        ax.plot(c[i], c[j], "+", color=COLORS[k % len(COLORS)], ms=7)
        data["centers"].append(c)
    ax.set_xlabel(names[i])
    ax.set_ylabel(names[j])
    equal_aspect(ax)
    _shared_legend(fig, ax)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    fig.lpvcert = data
    return fig


# ---------------------------------------------------------------- Theorem 7.1
def dissipation_region(P, names, bounds, planes):
    """The region the certificate covers (the state box where rho lies in P) and the largest
    level set {x'Px <= c} inside it, on each plane."""
    if not planes:
        return None
    Pi = np.linalg.inv(P)
    c = region_level(P, bounds)
    rows, cols = _grid_shape(len(planes))
    fig, axes = new_figure(rows, cols, cell=2.8 if cols == 3 else 3.4)
    fig.lpvcert = {"level": c, "planes": planes}
    for ax, (i, j) in zip(axes.flat, planes):
        bi, bj = bounds.get(i, np.nan), bounds.get(j, np.nan)
        if np.isfinite(bi) and np.isfinite(bj):
            ax.fill([-bi, bi, bi, -bi], [-bj, -bj, bj, bj], color="#2e8b57", alpha=0.15,
                    label="certified region (ρ ∈ P)")
        _box_lines(ax, i, j, bounds, None)
        if c is not None:
            pts = ingr.ellipse_points(c * Pi[np.ix_([i, j], [i, j])])
            ln, = ax.plot(pts[:, 0], pts[:, 1], color=COLORS[0], lw=1.6, label="largest level set of V inside")
            ln.set_gid(f"ellipse:0:{i}:{j}")
        if np.isfinite(bi) and np.isfinite(bj):
            ax.set_xlim(-1.08 * bi, 1.08 * bi)
            ax.set_ylim(-1.08 * bj, 1.08 * bj)
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        equal_aspect(ax)
    for ax in list(axes.flat)[len(planes):]:
        ax.set_visible(False)
    _shared_legend(fig, axes.flat[0])
    fig.tight_layout(rect=(0, 0, 1, 0.92))
    return fig


def horizon_scan(scan, alternative=None):
    """The LMI's best level t* (feasible iff > 0) against the horizon N, or feasibility alone;
    `alternative` another scan (e.g. the other plant-parameter option) drawn beside it."""
    series = [("certificate", scan)] + ([("alternative", alternative)] if alternative else [])
    fig, axes = new_figure(1, 1, width=6.0, cell=2.8)
    ax = axes[0, 0]
    data = {}
    for s_i, (name, rows) in enumerate(series):
        rows = [r for r in rows if isinstance(r, dict) and ("N" in r or "horizon" in r)]
        if not rows:
            continue
        N = np.array([r.get("N", r.get("horizon")) for r in rows], float)
        ok = np.array([bool(r.get("feasible", r.get("ok", False))) for r in rows])
        t = [r.get("t") for r in rows]
        numeric = all(isinstance(v, (int, float)) for v in t)
        y = np.asarray(t, float) if numeric else ok.astype(float)
        col = COLORS[s_i]
        lab = f"{name}" + (f" ({rows[0].get('plant_parameter')})" if rows[0].get("plant_parameter") else "")
        ax.plot(N, y, "-", color=col, lw=0.9, label=lab)
        ax.plot(N[ok], y[ok], "o", color="#2e8b57", ms=5)
        ax.plot(N[~ok], y[~ok], "x", color="#c0392b", ms=6)
        if ok.any() and s_i == 0:
            ax.axvline(N[ok].min(), color="#2e8b57", ls=":", lw=1, label=f"smallest certified N = {int(N[ok].min())}")
        data[name] = {"N": N, "feasible": ok}
        if numeric:
            ax.axhline(0.0, **BOUND)
            ax.set_ylabel("t* of (7.16) (feasible iff > 0)")
            ax.set_yscale("symlog", linthresh=max(1e-9, np.min(np.abs(y[y != 0])) if np.any(y != 0) else 1e-9))
        else:
            ax.set_yticks([0, 1])
            ax.set_yticklabels(["infeasible", "feasible"])
    if not data:
        plt.close(fig)
        return None
    ax.set_xlabel("horizon N")
    ax.legend(loc="best")
    fig.tight_layout()
    fig.lpvcert = data
    return fig
