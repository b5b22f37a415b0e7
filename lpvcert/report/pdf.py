"""The PDF report: the same doc as the HTML, typeset on A4 pages with matplotlib's PDF backend
(no dependency beyond matplotlib).

Text is set in a proportional font (DejaVu Sans) and wrapped on its measured width; tables get
column widths measured from their cells (each column at least its longest word, the rest of
the line shared in proportion to what the cells need, as a browser does); formulas are drawn
with matplotlib's mathtext, matrices as cells between drawn brackets; a section heading always
stays with the first lines of its first block, a figure with its whole caption.

Figures are vector graphics: each report figure is drawn by matplotlib's own PDF renderer into
the content stream of the page, translated and scaled into its slot (``_draw_figure``), so its
lines, text and markers stay paths; only artists a figure rasterizes on purpose (heat maps,
``rasterized=True``) become images, at RASTER_DPI."""
from __future__ import annotations

import functools
import os
import re
import tempfile

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.backends.backend_agg import RendererAgg  # noqa: E402
from matplotlib.backends.backend_mixed import MixedModeRenderer  # noqa: E402
from matplotlib.backends.backend_pdf import Op, PdfFile, RendererPdf  # noqa: E402
from matplotlib.font_manager import FontProperties  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from . import figures as FG  # noqa: E402

PAGE_W, PAGE_H = 8.27, 11.69          # A4, inches
LEFT, RIGHT, TOP, BOTTOM = 0.75, 0.75, 0.7, 0.75
WIDTH = PAGE_W - LEFT - RIGHT
SANS = "DejaVu Sans"
INK, MUTED, RULE = "#1d2433", "#5b6475", "#d9dee7"
COLORS = {"ok": ("#1e7b45", "#e7f5ec"), "bad": ("#b42318", "#fdecea"), "warn": ("#a15c00", "#fff4e0")}
STATUS_CLASS = {"proven": "ok", "sampled": "warn", "failed": "bad"}
RASTER_DPI = 200                       # artists rasterized on purpose (heat maps)
FIG_SHRINK = 0.8                       # a figure may shrink to this to fill the rest of a page
CELL_PAD = 0.09                        # inches between table columns
_RENDERER = RendererAgg(10, 10, 72)    # 72 dpi: text extents in points


# ---------------------------------------------------------------- measuring
@functools.lru_cache(maxsize=65536)
def text_width(s, size, weight="normal", math=False):
    """Width in inches of `s` set at `size` points (mathtext when `math`)."""
    if not s:
        return 0.0
    prop = FontProperties(family=SANS, size=size, weight=weight)
    w, _, _ = _RENDERER.get_text_width_height_descent(s, prop, ismath=math)
    return w / 72.0


@functools.lru_cache(maxsize=16384)
def math_extent(s, size):
    """(width, height, descent) in inches of mathtext `$s$`, or None when mathtext cannot draw it."""
    try:
        prop = FontProperties(family=SANS, size=size)
        w, h, d = _RENDERER.get_text_width_height_descent(f"${s}$", prop, ismath=True)
    except Exception:  # noqa: BLE001 - any parse failure: the caller draws the plain text
        return None
    return w / 72.0, h / 72.0, d / 72.0


def _lh(size):
    return size * 1.36 / 72


def wrap(s, width, size=9, weight="normal"):
    """Lines of `s` no wider than `width` inches at `size` points (words broken only when a
    single word is wider than the line)."""
    out = []
    for para in str(s).split("\n"):
        words = para.split(" ")
        line = ""
        for w in words:
            cand = w if not line else line + " " + w
            if text_width(cand, size, weight) <= width + 1e-6:          # a cell's own width, rounded
                line = cand
                continue
            if line:
                out.append(line)
            while text_width(w, size, weight) > width + 1e-6 and len(w) > 1:     # a word wider than the line
                k = len(w)
                while k > 1 and text_width(w[:k], size, weight) > width + 1e-6:
                    k -= 1
                out.append(w[:k])
                w = w[k:]
            line = w
        out.append(line)
    return out


def longest_word(s, size, weight="normal"):
    return max((text_width(w, size, weight) for w in str(s).split()), default=0.0)


# ---------------------------------------------------------------- pages
class Pager:
    """The page being set, with its text, rules, placed figures and vertical position.

    A matplotlib figure holds the page's text and rules, the report figures are placed on it
    (drawn as vectors when the page is written), and ``y`` is the vertical position (inches
    from the top edge of the A4 page).  All x coordinates of the drawing methods are inches
    from the left margin, all y coordinates inches from the top edge.

    Parameters
    ----------
    pdf : matplotlib.backends.backend_pdf.PdfFile
        The open PDF file the pages go to.
    title : str
        The running footer of every page.
    """

    def __init__(self, pdf, title):
        self.pdf, self.title, self.fig, self.y, self.pages = pdf, title, None, 0.0, 0
        self.placed = []               # (figure, x, y, scale) of the report figures on this page
        self.pending = None            # a heading waiting for its first block
        self.new_page()

    def new_page(self):
        """Write the current page (if any) and start an empty one."""
        self.finish()
        self.fig = plt.figure(figsize=(PAGE_W, PAGE_H))
        self.fig.patch.set_visible(False)          # the placed figures lie under the page's text
        self.pages += 1
        self.y = TOP

    def finish(self):
        """Add the footer and write the page with its placed figures to the PDF."""
        if self.fig is None:
            return
        self.fig.text(LEFT / PAGE_W, 0.4 / PAGE_H, self.title, fontsize=7, color=MUTED, family=SANS)
        self.fig.text(1 - RIGHT / PAGE_W, 0.4 / PAGE_H, f"page {self.pages}", fontsize=7, color=MUTED,
                      ha="right", family=SANS)
        try:
            write_page(self.pdf, self.fig, self.placed)
        finally:
            plt.close(self.fig)
            self.fig, self.placed = None, []

    def room(self):
        """The height left on the page below ``y``, inches (negative past the bottom margin).

        Returns
        -------
        float
            Inches from ``y`` to the bottom margin.
        """
        return PAGE_H - BOTTOM - self.y

    def need(self, h):
        """Make room for `h` inches: a new page unless they (and a pending heading) fit.

        The pending section heading, if any, is then drawn, so it stays with its first block.
        On an empty page nothing is turned (a block taller than a page gets a page of its own).

        Parameters
        ----------
        h : float
            The height needed, inches.

        Returns
        -------
        float
            The height available for it: ``h``, or less when ``h`` is more than a whole page.
        """
        head = HEADING_H if self.pending else 0.0
        if h + head > self.room() and self.y > TOP + 1e-9:
            self.new_page()
        if self.pending:
            title, self.pending = self.pending, None
            self.heading(title)
        return min(h, self.room())

    def heading(self, title):
        """Draw a section heading (12.5 pt bold) with a rule under it, at ``y``.

        Parameters
        ----------
        title : str
            The heading's text.
        """
        self.y += 0.1
        self.line(title, 12.5, weight="bold")
        self.rule("#b0b8c6", 0.9)
        self.y += 0.1

    def text(self, s, x, y, size=9, weight="normal", color=INK, math=False, **kw):
        """Draw one piece of text at (x, y) on the page; ``y`` is left unchanged.

        Parameters
        ----------
        s : str
            The text (not wrapped: see :func:`wrap`).
        x, y : float
            Its anchor, inches from the left margin and from the top edge.
        size : float, optional
            Font size, points (9 by default).
        weight : str, optional
            Font weight, e.g. ``"bold"``.
        color : str, optional
            Its colour.
        math : bool, optional
            Set `s` as matplotlib mathtext (wrapped in ``$...$``).
        **kw
            Passed to ``Figure.text``; ``va`` defaults to ``"top"`` and ``ha`` to ``"left"``.
        """
        self.fig.text((LEFT + x) / PAGE_W, 1 - y / PAGE_H, f"${s}$" if math else s, fontsize=size,
                      family=SANS, weight=weight, color=color, va=kw.pop("va", "top"), ha=kw.pop("ha", "left"),
                      **kw)

    def line(self, s, size=9, weight="normal", color=INK, x=0.0):
        """Draw a line of text at ``y`` and move ``y`` down one line height (1.36 × size).

        Parameters
        ----------
        s : str
            The line (not wrapped, no page break: see :meth:`lines`).
        size : float, optional
            Font size, points.
        weight : str, optional
            Font weight.
        color : str, optional
            Its colour.
        x : float, optional
            Indent from the left margin, inches.
        """
        self.text(s, x, self.y, size, weight, color)
        self.y += _lh(size)

    def lines(self, items, size=9, weight="normal", color=INK, x=0.0):
        """Draw lines of text one under the other, turning the page when one does not fit.

        Parameters
        ----------
        items : iterable of str
            The lines (e.g. from :func:`wrap`).
        size : float, optional
            Font size, points.
        weight : str, optional
            Font weight.
        color : str, optional
            Their colour.
        x : float, optional
            Indent from the left margin, inches.
        """
        for s in items:
            self.need(_lh(size))
            self.line(s, size, weight, color, x)

    def rule(self, color=RULE, lw=0.6, x0=0.0, x1=WIDTH):
        """Draw a horizontal rule at ``y`` (``y`` is left unchanged).

        Parameters
        ----------
        color : str, optional
            Its colour (light grey by default).
        lw : float, optional
            Line width, points.
        x0, x1 : float, optional
            Its ends, inches from the left margin (the text width by default).
        """
        y = 1 - self.y / PAGE_H
        self.fig.add_artist(plt.Line2D([(LEFT + x0) / PAGE_W, (LEFT + x1) / PAGE_W], [y, y], color=color, lw=lw))

    def vline(self, x, y0, y1, color=INK, lw=0.8):
        """Draw a vertical segment (the stem of a matrix bracket).

        Parameters
        ----------
        x : float
            Inches from the left margin.
        y0, y1 : float
            Its ends, inches from the top edge.
        color : str, optional
            Its colour.
        lw : float, optional
            Line width, points.
        """
        self.fig.add_artist(plt.Line2D([(LEFT + x) / PAGE_W] * 2, [1 - y0 / PAGE_H, 1 - y1 / PAGE_H],
                                       color=color, lw=lw, solid_capstyle="butt"))

    def hseg(self, x0, x1, y, color=INK, lw=0.8):
        """Draw a horizontal segment (the serif of a matrix bracket).

        Parameters
        ----------
        x0, x1 : float
            Its ends, inches from the left margin.
        y : float
            Inches from the top edge.
        color : str, optional
            Its colour.
        lw : float, optional
            Line width, points.
        """
        self.fig.add_artist(plt.Line2D([(LEFT + x0) / PAGE_W, (LEFT + x1) / PAGE_W], [1 - y / PAGE_H] * 2,
                                       color=color, lw=lw, solid_capstyle="butt"))

    def box(self, height, face, edge):
        """Draw a shaded box the text width wide from ``y`` down, with a coloured left edge.

        The background of a verdict, a note or a formula; drawn under the text (``y`` is left unchanged).

        Parameters
        ----------
        height : float
            Its height, inches.
        face : str
            The fill colour.
        edge : str
            The colour of the 0.05 in bar on its left.
        """
        y0 = 1 - (self.y + height) / PAGE_H
        self.fig.add_artist(Rectangle((LEFT / PAGE_W, y0), WIDTH / PAGE_W, height / PAGE_H,
                                      transform=self.fig.transFigure, facecolor=face, edgecolor="none", zorder=-2))
        self.fig.add_artist(Rectangle((LEFT / PAGE_W, y0), 0.05 / PAGE_W, height / PAGE_H,
                                      transform=self.fig.transFigure, facecolor=edge, edgecolor="none", zorder=-1))

    def place(self, fig, w_in):
        """Place the report figure `fig` at ``y``, `w_in` inches wide (aspect kept), centred.

        It is drawn as vector graphics when the page is written; ``y`` moves below it.  No page
        break: call :meth:`need` first.

        Parameters
        ----------
        fig : matplotlib.figure.Figure
            The figure (left unchanged).
        w_in : float
            Its width on the page, inches.

        Returns
        -------
        float
            Its height on the page, inches.
        """
        fw, fh = fig.get_size_inches()
        scale = w_in / fw
        h_in = fh * scale
        self.placed.append((fig, LEFT + (WIDTH - w_in) / 2, PAGE_H - (self.y + h_in), scale))
        self.y += h_in
        return h_in


# ---------------------------------------------------------------- vector output
def write_page(pdf, page, placed):
    """One page of the PDF: the placed report figures first (each in its own graphics state),
    then the page figure (text, rules, boxes; transparent background) on top.

    Parameters
    ----------
    pdf : matplotlib.backends.backend_pdf.PdfFile
        The open file.
    page : matplotlib.figure.Figure
        The page (A4) with its text.
    placed : list of (Figure, float, float, float)
        Each figure with the lower-left corner of its slot (inches from the page's lower-left
        corner) and its scale.
    """
    pdf.newPage(PAGE_W, PAGE_H)
    try:
        for fig, x, y, scale in placed:
            _draw_figure(pdf, fig, x * 72.0, y * 72.0, scale, clip=True)
        _draw_figure(pdf, page, 0.0, 0.0, 1.0, clip=False)
    finally:
        pdf.endStream()


def _draw_figure(pdf, fig, x, y, scale, clip):
    """Draw `fig` with matplotlib's PDF renderer into the current page, its lower-left corner
    at (x, y) points and scaled by `scale` (a ``q cm ... Q`` group, clipped to its slot).

    The renderer culls and clips against the file's page size, so the file's size is the
    figure's while it draws; the figure's dpi is 72 (PDF points) as in matplotlib's own savefig.
    """
    w, h = fig.get_size_inches()
    pdf.output(Op.gsave)
    pdf.output(scale, 0, 0, scale, x, y, Op.concat_matrix)
    if clip:
        pdf.output(0, 0, w * 72.0, h * 72.0, Op.rectangle, Op.clip, Op.endpath)
    page_size, dpi = (pdf.width, pdf.height), fig.dpi
    pdf.width, pdf.height = w, h
    fig.dpi = 72
    try:
        renderer = MixedModeRenderer(fig, w, h, RASTER_DPI, RendererPdf(pdf, RASTER_DPI, h, w))
        fig.draw(renderer)
        renderer.finalize()
    finally:
        fig.dpi = dpi
        pdf.width, pdf.height = page_size
        pdf.output(Op.grestore)


HEADING_H = 0.2 + _lh(12.5)


# ---------------------------------------------------------------- blocks
def put_text(pg, b, size=9):
    ls = wrap(b["text"], WIDTH, size)
    pg.need(_lh(size) * min(len(ls), 3))         # a heading keeps at least three lines
    pg.lines(ls, size)
    pg.y += 0.06


def put_note(pg, b):
    edge, face = COLORS.get(b.get("level", "warn"), COLORS["warn"])
    ls = wrap(b["text"], WIDTH - 0.3, 9)
    h = len(ls) * _lh(9) + 0.12
    pg.box(pg.need(h), face, edge)
    pg.y += 0.06
    pg.lines(ls, 9, x=0.15)
    pg.y += 0.12


def _bulleted(pg, items, size, x):
    for item in items:
        ls = wrap(item, WIDTH - x - 0.2, size)
        pg.need(_lh(size) * min(len(ls), 2))
        pg.text("•", x, pg.y, size)
        pg.lines(ls, size, x=x + 0.17)


def put_list(pg, b):
    if b.get("title"):
        put_text(pg, {"text": b["title"]})
    pg.need(_lh(9) * 2)
    _bulleted(pg, b["items"], 9, 0.05)
    pg.y += 0.06


def put_verdict(pg, b):
    edge, face = COLORS[STATUS_CLASS.get(b["status"], "warn")]
    head = wrap(b["headline"], WIDTH - 0.35, 10, "bold")
    items = [wrap(p, WIDTH - 0.62, 8.5) for p in b["points"]]
    h = len(head) * _lh(10) + sum(len(i) for i in items) * _lh(8.5) + 0.3
    pg.box(pg.need(h), face, edge)
    pg.y += 0.1
    pg.lines(head, 10, weight="bold", x=0.18)
    pg.y += 0.05
    for ls in items:
        pg.text("•", 0.25, pg.y, 8.5)
        pg.lines(ls, 8.5, x=0.42)
    pg.y += 0.2


# ---------------------------------------------------------------- tables
def column_widths(cells, total, size, weights, keep=()):
    """Widths (inches) of the columns of `cells` (rows of strings) within `total`.

    The natural widths when everything fits; else each column gets its longest word plus a
    share of the rest in proportion to what it still needs.  Narrow columns, and the columns
    in `keep` (e.g. the keys of a key/value table) while they take at most 40 % of the line,
    are never wrapped.

    Parameters
    ----------
    cells : list of list of str
        The rows (header first, if any), all of one length.
    total : float
        The line width, inches.
    size : float
        The font size, points.
    weights : list of str
        The font weight of each row.
    keep : sequence of int
        Columns kept at their natural width when they are not too wide.

    Returns
    -------
    list of float or None
        The widths, or None when even the longest words do not fit.
    """
    ncol = len(cells[0])
    natural = [max(text_width(r[c], size, weights[k]) for k, r in enumerate(cells)) + CELL_PAD
               for c in range(ncol)]
    if sum(natural) <= total:
        return natural
    whole = [natural[c] <= 0.12 * total or (c in keep and natural[c] <= 0.4 * total) for c in range(ncol)]
    least = [natural[c] if whole[c] else
             min(natural[c], max(longest_word(r[c], size, weights[k]) for k, r in enumerate(cells)) + CELL_PAD)
             for c in range(ncol)]
    if sum(least) > total:
        return None
    spare = total - sum(least)
    want = [n - m for n, m in zip(natural, least)]
    tot = sum(want) or 1.0
    return [m + spare * w / tot for m, w in zip(least, want)]


def table_layout(cells, weights, keep=(), sizes=(7.5, 7.0, 6.5, 6.0)):
    """The font size and column widths of a table: the largest size in `sizes` at which no
    word is broken, else None.

    Parameters
    ----------
    cells : list of list of str
        The rows (header first, if any).
    weights : list of str
        The font weight of each row.
    keep : sequence of int
        Columns not to wrap (see :func:`column_widths`).
    sizes : sequence of float
        The font sizes to try, largest first.

    Returns
    -------
    tuple or None
        (size, widths), or None.
    """
    for size in sizes:
        widths = column_widths(cells, WIDTH, size, weights, keep)
        if widths is not None:
            return size, widths
    return None


def transposed(header, rows):
    """A table of records (one row each) turned so that each record is a column and each
    field a row: a scan of 7 horizons with 15 fields reads as 15 rows of 8 cells instead of
    15 columns broken word by word.

    Parameters
    ----------
    header : list of str
        The field names.
    rows : list of list of str
        The records.

    Returns
    -------
    tuple
        (header, rows) of the turned table: the header is "" and the records' first fields.
    """
    cols = [[h] + [r[k] for r in rows] for k, h in enumerate(header)]
    return [header[0]] + [r[0] for r in rows], cols[1:]


def put_table(pg, b):
    rows = [[str(c) for c in r] for r in b["rows"]]
    header = [str(h) for h in b["header"]] if b.get("header") else None
    ncol = max(len(r) for r in rows + ([header] if header else []))
    rows = [r + [""] * (ncol - len(r)) for r in rows]
    if header:
        header = header + [""] * (ncol - len(header))
    kv = b.get("cls") == "kv"
    keep = (0,) if kv or b.get("cls") == "turned" else ()
    cells = ([header] if header else []) + rows
    weights = (["bold"] if header else []) + ["normal"] * len(rows)
    lay = table_layout(cells, weights, keep)
    if lay is None and header and len(rows) + 1 < ncol:     # many fields, few records: turned
        th, tr = transposed(header, rows)
        tcells = [th] + tr
        tlay = table_layout(tcells, ["bold"] + ["normal"] * len(tr), keep=(0,))
        if tlay is not None:
            header, rows, cells, lay, keep = th, tr, tcells, tlay, (0,)
            weights = ["bold"] + ["normal"] * len(rows)
    if lay is None:                            # words broken inside the cells
        size = 5.5
        widths = column_widths(cells, WIDTH, size, weights, keep) or [WIDTH / ncol] * ncol
    else:
        size, widths = lay
    lay = [[wrap(c, w - CELL_PAD, size, wt) for c, w in zip(r, widths)] for r, wt in zip(cells, weights)]
    heights = [max(len(c) for c in r) * _lh(size) + 0.03 for r in lay]
    cap = wrap(b["caption"], WIDTH, 8, "bold") if b.get("caption") else []
    first = len(cap) * _lh(8) + sum(heights[:3])
    pg.need(first)
    if cap:
        pg.lines(cap, 8, weight="bold", color=MUTED)
        pg.y += 0.02
    for k, (r, h) in enumerate(zip(lay, heights)):
        is_head = header is not None and k == 0
        pg.need(h)
        if header is not None and k > 0 and pg.y == TOP:        # a new page repeats the header
            _row(pg, lay[0], widths, size, "bold", heights[0], kv=False)
            pg.rule(x1=sum(widths))
        _row(pg, r, widths, size, "bold" if is_head else "normal", h, kv=kv or bool(keep))
        if is_head:
            pg.rule(x1=sum(widths))
        elif not kv and k < len(lay) - 1:
            pg.rule("#eef1f5", 0.4, 0.0, sum(widths))
    pg.y += 0.12


def _row(pg, cells, widths, size, weight, h, kv=False):
    y0 = pg.y + 0.015
    x = 0.0
    for k, (c, w) in enumerate(zip(cells, widths)):
        color = MUTED if (kv and k == 0) else INK
        for q, s in enumerate(c):
            pg.text(s, x, y0 + q * _lh(size), size, weight, color)
        x += w
    pg.y += h


# ---------------------------------------------------------------- formulas
def _cell(pg, s, plain, size):
    """(width, height, draw(x, y_top)) of a formula cell: mathtext, else plain text."""
    ext = math_extent(s, size) if s else None
    if ext is not None:
        w, h, d = ext
        return w, max(h, _lh(size)), lambda x, y: pg.text(s, x, y + (max(h, _lh(size)) - h) / 2, size, math=True)
    w = text_width(plain, size)
    return w, _lh(size), lambda x, y: pg.text(plain, x, y, size)


def _formula_layout(pg, item, size):
    """Width, height and a draw(x, y) of one `lhs = expr` row of a math block."""
    lhs = (item.get("lhs") or "") and f"{item['lhs']} = "
    lw = text_width(lhs, size) if lhs else 0.0
    if "matrix" in item:
        cells = [[_cell(pg, s, p, size) for s, p in zip(row, prow)]
                 for row, prow in zip(item["matrix"], item.get("plain") or item["matrix"])]
        ncol = max(len(r) for r in cells)
        colw = [max(r[c][0] for r in cells if c < len(r)) for c in range(ncol)]
        rowh = [max(c[1] for c in r) + 0.04 for r in cells]
        gap, br = 0.16, 0.07
        w = lw + br + sum(colw) + gap * (ncol - 1) + 2 * br + 0.04
        h = sum(rowh) + 0.04

        def draw(x, y):
            if lhs:
                pg.text(lhs, x, y + h / 2, size, va="center")
            x0 = x + lw
            x1 = x0 + br + sum(colw) + gap * (ncol - 1) + br
            for xb, tick in ((x0, br * 0.6), (x1, -br * 0.6)):       # the brackets, drawn
                pg.vline(xb, y, y + h, lw=0.8)
                pg.hseg(xb, xb + tick, y, lw=0.8)
                pg.hseg(xb, xb + tick, y + h, lw=0.8)
            yy = y + 0.02
            for r, rh in zip(cells, rowh):
                xx = x0 + br
                for (cw, ch, dr), wcol in zip(r, colw):
                    dr(xx + (wcol - cw), yy + (rh - ch) / 2)              # right-aligned numbers
                    xx += wcol + gap
                yy += rh
        return w, h, draw
    w, h, dr = _cell(pg, item.get("expr"), item.get("plain") or "", size)

    def draw1(x, y):
        if lhs:
            pg.text(lhs, x, y + h / 2, size, va="center")
        dr(x + lw, y)
    return lw + w, h, draw1


MATH_SIZES = (9.0, 8.5, 8.0, 7.5, 7.0, 6.5, 6.0)   # a numeric matrix may go down to 6 pt
TEXT_MIN = 7.0             # a formula smaller than this is not read: its plain text instead
FRAC_MIN = 8.5             # an inline fraction's parts are set at ~70 %: not below 6 pt


def _row_layout(pg, it, size, avail):
    """(width, height, draw) of one formula row at `size` when it fits `avail` legibly, else
    None.  A formula that is a fraction is first tried as a display fraction (\\dfrac: its parts
    at full size); an inline fraction only at FRAC_MIN points or more."""
    expr = it.get("expr") or ""
    if "matrix" not in it and size < TEXT_MIN:
        return None
    if "matrix" not in it and re.match(r"-?\s*\\frac", expr):
        lay = _formula_layout(pg, dict(it, expr=expr.replace(r"\frac", r"\dfrac", 1)), size)
        if lay[0] <= avail:
            return lay
    if "matrix" not in it and r"\frac" in expr and size < FRAC_MIN:
        return None
    lay = _formula_layout(pg, it, size)
    return lay if lay[0] <= avail else None


def math_size(pg, items, avail):
    """The font size of a math block: the largest of MATH_SIZES at which every row that can be
    set legibly at all is set; the other rows become wrapped plain text.

    Parameters
    ----------
    pg : Pager
        The pager (for the layouts' draw functions).
    items : list of dict
        The block's rows ({"lhs", "expr" or "matrix", "plain"}).
    avail : float
        The width available, inches.

    Returns
    -------
    tuple
        (size, layouts): the size and each row's (width, height, draw) at that size, None for
        the rows set as plain text.
    """
    possible = [any(_row_layout(pg, it, size, avail) is not None for size in MATH_SIZES) for it in items]
    lays = [None] * len(items)
    for size in MATH_SIZES:
        lays = [_row_layout(pg, it, size, avail) if ok else None for it, ok in zip(items, possible)]
        if all(lay is not None for lay, ok in zip(lays, possible) if ok):
            return size, lays
    return MATH_SIZES[-1], lays


def _plain_rows(pg, it, avail, size=7.5):
    """(width, height, draw) of a formula as its plain text, wrapped."""
    plain = it.get("plain")
    if isinstance(plain, list):
        plain = "[" + "; ".join(", ".join(r) for r in plain) + "]"
    text = (f"{it['lhs']} = " if it.get("lhs") else "") + str(plain)
    ls = wrap(text, avail, size)
    return (avail, len(ls) * _lh(size),
            lambda x, y, ls=ls: [pg.text(s, x, y + q * _lh(size), size) for q, s in enumerate(ls)])


def put_math(pg, b):
    """A math block: its label and rows in a shaded box; a block taller than the rest of the
    page continues on the next one (its first rows stay with a pending heading)."""
    items = b.get("pdf")
    if not items:                       # hand-written equations: their plain text, proportional
        items = [{"lhs": "", "expr": None, "plain": s} for s in str(b["text"]).split("\n") if s.strip()]
    avail = WIDTH - 0.3
    _, lays = math_size(pg, items, avail)
    rows = [lay if lay is not None else _plain_rows(pg, it, avail) for it, lay in zip(items, lays)]
    gap, label_h = 0.06, 0.04 + _lh(7.5)
    pg.need(label_h + sum(r[1] + gap for r in rows[:3]) + 0.1)      # the label with its first rows
    k, label = 0, True
    while k < len(rows):
        head = label_h if label else 0.04
        h, j = head + 0.06, k
        while j < len(rows) and h + rows[j][1] + gap <= pg.room():
            h += rows[j][1] + gap
            j += 1
        if j == k:
            if pg.y > TOP + 1e-9:                  # not one more row here: the next page
                pg.new_page()
                continue
            h, j = min(h + rows[k][1] + gap, pg.room()), k + 1      # a row taller than a page
        pg.box(h, "#f5f7fa", "#d9dee7")
        pg.y += 0.04
        if label:
            pg.line(b["label"], 7.5, color=MUTED, x=0.15)
            label = False
        for w, hh, draw in rows[k:j]:
            draw(0.15, pg.y)
            pg.y += hh + gap
        pg.y += 0.06
        k = j
        if k < len(rows):
            pg.new_page()
    pg.y += 0.08


def figure_size(fig, caption_h, room):
    """Width and height (inches) of a figure on the page: at most the text width and a page
    less its caption; shrunk (not below FIG_SHRINK) to the `room` left on the page when that
    saves a page break.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.
    caption_h : float
        The height of its caption, inches (kept on the figure's page).
    room : float
        The height left on the current page, inches.

    Returns
    -------
    tuple of float
        (width, height) in inches, the figure's aspect kept.
    """
    fw, fh = fig.get_size_inches()
    w_in = min(WIDTH, fw)
    h_in = w_in * fh / fw
    max_h = PAGE_H - TOP - BOTTOM - caption_h - HEADING_H
    if h_in > max_h:
        h_in, w_in = max_h, max_h * fw / fh
    fit = room - caption_h
    if fit < h_in <= fit / FIG_SHRINK:
        h_in, w_in = fit, fit * fw / fh
    return w_in, h_in


def put_figure(pg, b):
    fig = FG.prepare(b["figure"])
    cap = wrap(b["caption"], WIDTH, 8)
    cap_h = 0.05 + len(cap) * _lh(8)
    room = pg.room() - (HEADING_H if pg.pending else 0.0)
    w_in, h_in = figure_size(fig, cap_h, room)
    if h_in + cap_h > room:                       # the next page: full size again
        w_in, h_in = figure_size(fig, cap_h, PAGE_H - TOP - BOTTOM - (HEADING_H if pg.pending else 0.0))
    pg.need(h_in + cap_h)                         # the whole caption stays with its figure
    pg.place(fig, w_in)
    pg.y += 0.05
    for s in cap:
        pg.line(s, 8, color=MUTED)
    pg.y += 0.15


PUT = {"text": put_text, "note": put_note, "list": put_list, "verdict": put_verdict, "table": put_table,
       "math": put_math, "figure": put_figure}


def render_pdf(doc, path):
    """Write the report as a PDF (A4, vector figures) to a path or a binary file object.

    A path is written atomically: to a temporary file in the same folder (created if missing),
    then renamed; on any error the temporary file is removed and nothing is left at `path`.

    Parameters
    ----------
    doc : dict
        The report (:mod:`lpvcert.report.doc`): ``{"title", "subtitle", "sections"}`` and
        optionally ``"status"``; the title and subtitle also go to the PDF metadata.
    path : str, os.PathLike or binary file object
        Where to write: an object with a ``write`` method (e.g. ``io.BytesIO``) is written
        to directly.

    Returns
    -------
    str or file object
        `path` as a string, or the file object itself.

    Raises
    ------
    KeyError
        A doc, section or block without one of its required keys, or a block of unknown
        ``kind``.
    OSError
        The folder cannot be created or the file written.

    Examples
    --------
    >>> import io
    >>> from lpvcert.report.doc import section, text
    >>> from lpvcert.report.pdf import render_pdf
    >>> buf = render_pdf({"title": "T", "subtitle": "S", "sections": [section("a", "A", [text("x")])]},
    ...                  io.BytesIO())
    >>> buf.getvalue()[:5]
    b'%PDF-'
    """
    if hasattr(path, "write"):
        _pages(doc, path)
        return path
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".pdf", dir=folder)
    os.close(fd)
    try:
        _pages(doc, tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _pages(doc, target):
    pdf = PdfFile(target, metadata={"Title": doc["title"], "Subject": doc["subtitle"],
                                    "Creator": "lpvcert report"})
    try:
        pg = Pager(pdf, doc["title"])
        pg.lines(wrap(doc["title"], WIDTH, 15, "bold"), 15, weight="bold")
        pg.lines([f"{doc['subtitle']}  —  status: {doc.get('status')}"], 10, color=MUTED)
        pg.y += 0.15
        for s in doc["sections"]:
            pg.pending = s["title"]
            for b in s["blocks"]:
                PUT[b["kind"]](pg, b)
            if pg.pending:                      # a section without blocks
                pg.need(0.0)
        pg.finish()
        pdf.finalize()
    finally:
        pdf.close()
