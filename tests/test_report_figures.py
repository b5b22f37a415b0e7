"""Report figures for people (issue 15 item 5): colour bars whose labels differ, shapes that
keep their aspect, ticks that do not collide."""
from __future__ import annotations

import itertools

import numpy as np

from lpvcert.report import figures as FG
from lpvcert.report.margins import MAPS


def _grid_margins(values_of):
    pts = np.array(list(itertools.product(np.linspace(-1, 1, 7), np.linspace(-1, 1, 7))))
    out = {"points": pts.tolist()}
    for kind in MAPS:
        out[kind] = values_of(pts).tolist()
    return out


def test_colour_bar_labels_of_a_nearly_uniform_map_differ():
    """A margin from 0.7631 to 0.7637 (the input-bound map of an affine certificate): the
    colour bar spans that range and its tick labels are all different numbers."""
    import matplotlib.pyplot as plt
    fig = FG.margin_maps(_grid_margins(lambda p: 0.7631 + 3e-4 * (p[:, 0] + 1)), ["ρ₁", "ρ₂"])
    try:
        fig.draw_without_rendering()
        bars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
        assert bars
        for cb in bars:
            lo, hi = cb.get_ylim()
            assert abs(lo - 0.7631) < 1e-9 and abs(hi - 0.7637) < 1e-9
            labels = [t.get_text() for t in cb.get_yticklabels() if t.get_text()]
            assert len(labels) >= 3 and len(set(labels)) == len(labels), labels
            values = [float(t.replace("−", "-")) for t in labels]
            assert all(lo - 1e-12 <= v <= hi + 1e-12 for v in values)
    finally:
        plt.close(fig)


def test_bar_format_digits():
    assert FG.bar_format(0.003, 0.016) == "%.3g"
    assert FG.bar_format(0.76312, 0.76371) == "%.6g"
    assert FG.bar_format(5.0, 5.0) == "%.3g"
    for lo, hi in ((1.0, 1.0 + 1e-7), (123.4, 123.5), (-2e-5, -1.9e-5)):
        f = FG.bar_format(lo, hi)
        ticks = [f % v for v in np.linspace(lo, hi, 6)]
        assert len(set(ticks)) == 6, (f, ticks)


def test_a_flag_true_for_single_steps_is_marked():
    """An informative flag (switch) true at 3 of 600 steps: three bars one step wide, each with
    a marker at its centre (a bar of 1/600 of the axis alone would not be seen)."""
    import matplotlib.pyplot as plt
    t = np.arange(600) * 0.01
    flag = [False] * 600
    for k in (0, 200, 400):
        flag[k] = True
    fig, ax = plt.subplots()
    try:
        FG._bool_monitors(ax, t, {"switch": flag}, None, 0, 1)
        (bars,) = ax.collections
        assert len(bars.get_paths()) == 3
        (dots,) = [ln for ln in ax.lines if ln.get_marker() == "o"]
        assert np.allclose(dots.get_xdata(), [0.005, 2.005, 4.005])
    finally:
        plt.close(fig)


def _cloud(rng):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 3))
    for k in range(300):                                  # smooth paths in four outcome colours
        th = np.linspace(0, 4 * np.pi, 100) + rng.uniform(0, 6.3)
        r = np.exp(-np.linspace(0, 3, 100)) * rng.uniform(0.5, 1.5)
        ax.plot(r * np.cos(th), r * np.sin(th), lw=0.8, color=["g", "b", "r", "k"][k % 4])
    (x0,) = ax.plot([0.0], [0.0], "k.")
    return fig, x0


def test_a_cloud_of_trajectories_becomes_one_image_ticks_stay_vector(monkeypatch):
    """300 trajectories of 100 points: one embedded image in the SVG instead of 30 000 vector
    vertices (smaller), while the x(0) marker (a short line) stays vector."""
    import re

    import matplotlib.pyplot as plt

    from lpvcert.report import html as H
    try:
        fig, x0 = _cloud(np.random.default_rng(0))
        svg = H.svg_inline(fig, "cloud", "c")
        assert len(re.findall(r"<image\b", svg)) == 1
        assert x0.get_zorder() == 2 and not x0.get_rasterized()
        monkeypatch.setattr(FG, "DENSE_VERTICES", 10 ** 9)       # the same figure, all vector
        fig2, _ = _cloud(np.random.default_rng(0))
        vector = H.svg_inline(fig2, "cloud", "c")
        assert "<image" not in vector
        assert len(svg) < 0.6 * len(vector), (len(svg), len(vector))
    finally:
        plt.close("all")
