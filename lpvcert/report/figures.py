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
    """A report figure with a grid of axes and an empty ``fig.lpvcert`` record.

    Parameters
    ----------
    rows, cols : int
        The grid of axes.
    width : float, optional
        The figure's width, inches (7.2: the report's column).
    cell : float, optional
        The height of one row of axes, inches (the figure is ``cell * rows + 0.6`` high).
    **kw
        Passed to :func:`matplotlib.pyplot.subplots` (e.g. ``sharex=True``).

    Returns
    -------
    tuple of (matplotlib.figure.Figure, numpy.ndarray)
        The figure and its axes as a (rows, cols) array (also for 1 × 1).

    Examples
    --------
    >>> import matplotlib.pyplot as plt
    >>> from lpvcert.report.figures import new_figure
    >>> fig, axes = new_figure(2, 3)
    >>> axes.shape, fig.get_size_inches().tolist(), fig.lpvcert
    ((2, 3), [7.2, 6.6], {})
    >>> plt.close(fig)
    """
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
    """Make a report figure ready for vector output (SVG, PDF), in place and idempotent.

    Dense collections (heat maps, scatter clouds with more than DENSE elements) are
    rasterized, clouds of long lines (more than DENSE_VERTICES vertices in one axes) are
    rasterized as one image, and every linear axis gets fewer ticks where the tick labels
    would overlap.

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
    """The coordinate planes (i, j) to project sets on: pairs of the first `limit` coordinates.

    Parameters
    ----------
    n : int
        The state dimension.
    priority : iterable of int
        The coordinates to take first (e.g. the bounded, scheduled states); the others
        follow in index order.
    limit : int, optional
        How many coordinates to pair (4: up to 6 planes).

    Returns
    -------
    list of tuple of int
        The planes, each ``(i, j)`` with ``i < j``; empty when ``n < 2`` or ``limit < 2``.

    Examples
    --------
    >>> from lpvcert.report.figures import plot_planes
    >>> plot_planes(4, [2], limit=3)
    [(0, 2), (1, 2), (0, 1)]
    >>> plot_planes(1, [])
    []
    """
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

    One panel per plane (up to 3 per row): the ellipse {x : (x - c)' E(rho)^-1 (x - c) <= 1}
    projected on (x_i, x_j) for each parameter point of `family` (the last one drawn bold),
    the bounds |x_j| <= xbar_j dashed, and an inset magnifying the sets when they are tiny
    against the bounds.  ``fig.lpvcert`` records ``planes``, ``shape_matrices`` (K, n, n),
    ``center``, ``family`` and ``extents`` (``{(k, i, j): (half-width on i, half-width on
    j)}``).

    Parameters
    ----------
    ing : lpvcert.report.ingredients.Ingredients
        The certificate's ingredients, with a terminal set (``ing.has_set``).
    names : list of str
        The state names (axis labels), indexed by state.
    bounds : dict of int to float
        ``{state index: xbar}``, the admissible set's symmetric bounds (state units).
    family : numpy.ndarray, shape (K, d)
        The parameter points at which E(rho) is drawn.
    family_labels : list of str
        One legend label per point (unused for K = 1: "terminal set").
    planes : list of (int, int)
        The planes, e.g. from :func:`plot_planes`.
    center : array_like, shape (n,), optional
        The sets' centre (the origin by default).
    title : str, optional
        A title over the panels.

    Returns
    -------
    matplotlib.figure.Figure or None
        The figure, or ``None`` for no planes.

    Raises
    ------
    TypeError
        The certificate has no terminal set.
    """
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
    """The terminal set translated to set points r of R (Figures 5.2 and 5.3b), on one plane.

    The set's shape matrix at rho = 0 (a constant set) is projected on the plane of two
    latent output coordinates and drawn around each centre, with the box R of admissible set
    points (shaded) and the admissible set's bounds (dashed).  ``fig.lpvcert`` records
    ``plane``, ``centers`` and ``shape_matrix`` (the projected 2 × 2 matrix).

    Parameters
    ----------
    ing : lpvcert.report.ingredients.Ingredients
        The certificate's ingredients, with a terminal set.
    names : list of str
        The latent-state names (axis labels).
    plane : tuple of (int, int)
        The two coordinates (i, j).
    centers : iterable of array_like, shape (2,)
        The set points, in the plane's coordinates (e.g. the corners of R).
    ref_box : sequence of two (lo, hi) pairs
        The box R on the two coordinates, output units.
    bounds : dict of int to float
        ``{latent index: bound}`` (dashed lines where finite).

    Returns
    -------
    matplotlib.figure.Figure
        The figure (5.4 in wide).

    Raises
    ------
    TypeError
        The certificate has no terminal set.
    """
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
    """Maps of each terminal-condition margin over the parameter box (a margin >= 0 holds).

    With two or more parameters, heat maps over the first two (the worst value over the
    others), red where a condition fails and the zero level as a black line; with one
    parameter, the margin against it.  The binding (smallest) point is marked ×, and each
    panel's title gives the smallest value.  Maps with one value everywhere are left out
    (:func:`uniform_maps` gives their values).  ``fig.lpvcert`` records ``kinds``, ``worst``
    (``{kind: (smallest value, its parameter point)}``) and ``uniform``.

    Parameters
    ----------
    margins : dict
        From :func:`lpvcert.report.margins.state_space_margins`: ``"points"`` (K, d) and a
        (K,) array of dimensionless margins per kind of :data:`lpvcert.report.margins.MAPS`.
    params : list of str
        The parameter names (axis labels).
    synth_points : array_like, shape (S, d), optional
        Parameter points to mark (white dots on the heat maps), e.g. where the synthesis
        imposed its LMIs.

    Returns
    -------
    matplotlib.figure.Figure or None
        The figure, or ``None`` when every map is uniform or the model has no parameters.

    Raises
    ------
    KeyError
        `margins` without ``"points"``.
    """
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
    """The margins that have the same value at every parameter point, with that value.

    E.g. the input- and state-bound margins of constant ingredients: :func:`margin_maps`
    does not draw them; the report states their value.

    Parameters
    ----------
    margins : dict
        From :func:`lpvcert.report.margins.state_space_margins`.

    Returns
    -------
    dict of str to float
        ``{kind: value}`` (the smallest, NaN ignored; NaN when a map has no finite value).

    Examples
    --------
    >>> from lpvcert.report.figures import uniform_maps
    >>> uniform_maps({"points": [[0.0], [1.0]], "decrease": [0.1, 0.2], "input": [0.5, 0.5]})
    {'input': 0.5}
    """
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
    """Closed-loop states over time, one panel per state (the first 8), bounds dashed.

    Parameters
    ----------
    runs : list of dict
        The run files (:func:`lpvcert.report.runs.load_run`): ``x`` (K+1, n) or (K, n),
        ``u`` (K, m) or (K,), and optionally ``t`` (K,) and ``Ts`` (the time axis; the step
        index k when neither is given).
    labels : list of str
        One legend label per run.
    names : list of str
        The state names (panel labels; ``x1``, ``x2``, ... beyond the list).
    bounds : dict of int to float
        ``{state index: symmetric bound}`` drawn as ±bound where finite.

    Returns
    -------
    matplotlib.figure.Figure or None
        The figure (two panels per row), or ``None`` for no runs; the state count is the
        first run's.
    """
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
    """Applied inputs with their bounds, the cost monitor and the boolean monitors over time.

    One panel per input (steps, bounds dashed), one of the cost monitor J(k) (log scale when
    it stays positive), and a strip with one row per boolean monitor and for the fallback
    flags: checks (:func:`is_check`) green where they hold and red where violated, other
    flags grey where true.  ``fig.lpvcert`` records ``monitor_rows``.

    Parameters
    ----------
    runs : list of dict
        The run files (:func:`lpvcert.report.runs.load_run`): ``x`` (K+1, n) or (K, n),
        ``u`` (K, m) or (K,), and optionally ``t`` (K,) and ``Ts`` (the time axis; the step
        index k when neither is given).  Their ``monitors`` (``{"cost": [...], name: [bool
        or None, ...]}``) and ``flags`` (the fallback steps) are drawn when present.
    labels : list of str
        One legend label per run.
    input_names : list of str
        The input names (``u1``, ``u2``, ... beyond the list).
    input_bounds : array_like, shape (m, 2)
        Lower and upper bound of each input (±inf: none).

    Returns
    -------
    matplotlib.figure.Figure or None
        The figure, or ``None`` for no runs; the input count is the first run's.
    """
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
    """Measured outputs of input-output runs against the reference applied, one panel per output.

    The outputs y_i solid, the references r_i as dashed steps, the admissible set points R
    dotted.  ``fig.lpvcert`` records ``outputs`` (l) and ``runs`` (``{"y", "r"}`` arrays
    per drawn run).

    Parameters
    ----------
    runs : list of dict
        The run files; those with ``y`` (K+1, l) and a ``reference`` ``{"applied": [K][l]}``
        (or ``"r"``) of the same width are drawn, the others skipped.
    labels : list of str
        One label per run.
    output_names : list of str
        The output names (``y1``, ``y2``, ... beyond the list).
    output_bounds : array_like, shape (l, 2), optional
        The box R: lower and upper set point of each output (the model's
        ``reference_set``).

    Returns
    -------
    matplotlib.figure.Figure or None
        The figure, or ``None`` when no run has outputs and a reference.
    """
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
    """Whether a boolean monitor is a check that must hold, or a flag that only informs.

    Parameters
    ----------
    name : str
        The monitor's name in a run file.

    Returns
    -------
    bool
        True for checks (names ending in ``_ok``, containing ``_in_``, or ``"fallback
        flag"``), False for informative flags (e.g. ``terminal_active``).

    Examples
    --------
    >>> from lpvcert.report.figures import is_check
    >>> is_check("cost_ok"), is_check("rho_in_P"), is_check("terminal_active")
    (True, True, False)
    """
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
    """The prediction at k = 0 and the terminal set it must reach, with the closed-loop path.

    Figure 3.8b on one plane: the path x(k), x(0), the predicted sequence (if the run
    carries one, :func:`prediction_k0`) and the terminal set at rho(x_N) around the set's
    centre; for a certificate without a terminal set but a constant P (Theorem 7.1), the
    largest level set of V = x'Px inside the bounds and the level set through x(0) instead.
    ``fig.lpvcert`` records ``plane`` and, when drawn, ``prediction``, ``shape_matrix``
    (n, n) or ``levels``.

    Parameters
    ----------
    ing : lpvcert.report.ingredients.Ingredients
        The certificate's ingredients.
    run : dict
        One run file (see :func:`closed_loop_states`).
    names : list of str
        The state names (axis labels).
    bounds : dict of int to float
        ``{state index: symmetric bound}``.
    plane : tuple of (int, int)
        The two state coordinates (i, j).
    rho_of : callable
        ``rho_of(x)``: the parameter point (d,) of a state (n,), where the terminal set is
        evaluated.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (5.2 in wide).
    """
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
    """The predicted state sequence at k = 0 from a run file, if it carries one.

    Read from ``run["prediction_k0"]`` ([N+1][n]), else the first entry of
    ``run["predictions"]`` (a list [K][N+1][n], or a dict with it under ``"X"``, ``"x"`` or
    ``"states"``).  The runtime stores x(1..N) only: x(0) is put in front when the sequence
    has ``run["horizon"]`` rows or does not start at x(0).

    Parameters
    ----------
    run : dict
        The run file (with ``x``).

    Returns
    -------
    numpy.ndarray, shape (N+1, n), or None
        The predicted states, or ``None`` when the run has no (numeric, 2-D) prediction or
        it has a single state.

    Examples
    --------
    >>> from lpvcert.report.figures import prediction_k0
    >>> run = {"x": [[1.0, 0.0], [0.5, 0.0]], "horizon": 2, "predictions": [[[0.5, 0.0], [0.2, 0.0]]]}
    >>> prediction_k0(run).tolist()
    [[1.0, 0.0], [0.5, 0.0], [0.2, 0.0]]
    >>> prediction_k0({"x": [[1.0, 0.0]]}) is None
    True
    """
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
    """The terminal set translated to each set point, with the closed-loop path (Figure 5.3b).

    The set's shape matrix at rho = 0 (a constant set) is drawn around each centre on one
    plane.  ``fig.lpvcert`` records ``plane``, ``centers`` and ``shape_matrix`` (n, n).

    Parameters
    ----------
    ing : lpvcert.report.ingredients.Ingredients
        The certificate's ingredients, with a terminal set.
    run : dict
        One run file (see :func:`closed_loop_states`).
    names : list of str
        The state names (axis labels).
    plane : tuple of (int, int)
        The two coordinates (i, j).
    centers : iterable of array_like, shape (n,)
        The sets' centres, full (latent) state vectors.

    Returns
    -------
    matplotlib.figure.Figure
        The figure (5.2 in wide).

    Raises
    ------
    TypeError
        The certificate has no terminal set.
    """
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
    """The region a Theorem 7.1 certificate covers and the largest level set of V inside it.

    On each plane, the state box where rho lies in the parameter set (shaded, bounds dashed)
    and the ellipse {x : x'Px <= c} with the largest c inside it.  ``fig.lpvcert`` records
    ``level`` (c, ``None`` without bounds) and ``planes``.

    Parameters
    ----------
    P : numpy.ndarray, shape (n, n)
        The constant storage matrix (symmetric positive definite).
    names : list of str
        The state names (axis labels).
    bounds : dict of int to float
        ``{state index: symmetric bound}`` of the region.
    planes : list of (int, int)
        The planes, e.g. from :func:`plot_planes`.

    Returns
    -------
    matplotlib.figure.Figure or None
        The figure, or ``None`` for no planes.

    Raises
    ------
    numpy.linalg.LinAlgError
        `P` is singular.
    """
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
    """A horizon scan: the LMI's best level t* (feasible iff > 0) against the horizon N.

    Feasible horizons are marked by green dots, infeasible ones by red crosses, the smallest
    certified N by a dotted line; rows without a numeric ``t`` show feasibility alone
    (0 / 1).  ``fig.lpvcert`` records ``{series: {"N", "feasible"}}`` per drawn series.

    Parameters
    ----------
    scan : list of dict
        The scan's rows, each with ``N`` (or ``horizon``), ``feasible`` (or ``ok``) and
        optionally ``t`` and ``plant_parameter``; other rows are ignored.
    alternative : list of dict, optional
        Another scan drawn beside it (e.g. the other plant-parameter option).

    Returns
    -------
    matplotlib.figure.Figure or None
        The figure, or ``None`` when no row has a horizon (the empty figure is closed).

    Examples
    --------
    >>> import matplotlib.pyplot as plt
    >>> from lpvcert.report.figures import horizon_scan
    >>> fig = horizon_scan([{"N": 1, "feasible": False, "t": -0.1}, {"N": 2, "feasible": True, "t": 0.3}])
    >>> fig.lpvcert["certificate"]["feasible"].tolist()
    [False, True]
    >>> plt.close(fig)
    >>> horizon_scan([]) is None
    True
    """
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
