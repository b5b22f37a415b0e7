"""The PDF report: the same doc as the HTML, laid out on A4 pages with matplotlib's PdfPages
(no dependency beyond matplotlib).  Text flows top to bottom with simple wrapping; tables and
equations are set in a monospaced font; figures are placed in the flow as 150-dpi images."""
from __future__ import annotations

import io
import os
import tempfile
import textwrap

import matplotlib

matplotlib.use("Agg")
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.backends.backend_pdf import PdfPages  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

PAGE_W, PAGE_H = 8.27, 11.69          # A4, inches
LEFT, RIGHT, TOP, BOTTOM = 0.75, 0.75, 0.7, 0.75
WIDTH = PAGE_W - LEFT - RIGHT
SANS, MONO = "DejaVu Sans", "DejaVu Sans Mono"
COLORS = {"ok": ("#1e7b45", "#e7f5ec"), "bad": ("#b42318", "#fdecea"), "warn": ("#a15c00", "#fff4e0")}
STATUS_CLASS = {"proven": "ok", "sampled": "warn", "failed": "bad"}
FIG_DPI = 150


def _chars(size, mono=False, width=WIDTH):
    """How many characters fit on a line of `width` inches at font `size` (points)."""
    return max(20, int(width * 72 / (size * (0.61 if mono else 0.56))))


def _lh(size):
    return size * 1.38 / 72


class Pager:
    def __init__(self, pdf, title):
        self.pdf, self.title, self.fig, self.y, self.pages = pdf, title, None, 0.0, 0
        self.new_page()

    def new_page(self):
        self.finish()
        self.fig = plt.figure(figsize=(PAGE_W, PAGE_H))
        self.pages += 1
        self.y = TOP

    def finish(self):
        if self.fig is None:
            return
        self.fig.text(LEFT / PAGE_W, 0.4 / PAGE_H, self.title, fontsize=7, color="#5b6475", family=SANS)
        self.fig.text(1 - RIGHT / PAGE_W, 0.4 / PAGE_H, f"page {self.pages}", fontsize=7, color="#5b6475",
                      ha="right", family=SANS)
        self.pdf.savefig(self.fig)
        plt.close(self.fig)
        self.fig = None

    def room(self):
        return PAGE_H - BOTTOM - self.y

    def need(self, h):
        """Start a new page unless `h` inches fit (a block taller than a page starts a page)."""
        if h > self.room() and self.y > TOP + 1e-9:
            self.new_page()
        return min(h, self.room())

    def line(self, s, size=9, mono=False, weight="normal", color="#1d2433", x=0.0):
        self.fig.text((LEFT + x) / PAGE_W, 1 - self.y / PAGE_H, s, fontsize=size, family=MONO if mono else SANS,
                      weight=weight, color=color, va="top", ha="left")
        self.y += _lh(size)

    def lines(self, items, size=9, mono=False, weight="normal", color="#1d2433", x=0.0):
        for s in items:
            self.need(_lh(size))
            self.line(s, size, mono, weight, color, x)

    def rule(self, color="#d9dee7", lw=0.6):
        y = 1 - self.y / PAGE_H
        self.fig.add_artist(plt.Line2D([LEFT / PAGE_W, 1 - RIGHT / PAGE_W], [y, y], color=color, lw=lw))

    def box(self, height, face, edge):
        y0 = 1 - (self.y + height) / PAGE_H
        self.fig.add_artist(Rectangle((LEFT / PAGE_W, y0), WIDTH / PAGE_W, height / PAGE_H,
                                      transform=self.fig.transFigure, facecolor=face, edgecolor="none", zorder=-2))
        self.fig.add_artist(Rectangle((LEFT / PAGE_W, y0), 0.05 / PAGE_W, height / PAGE_H,
                                      transform=self.fig.transFigure, facecolor=edge, edgecolor="none", zorder=-1))

    def image(self, arr, w_in, h_in):
        self.need(h_in)
        ax = self.fig.add_axes([(LEFT + (WIDTH - w_in) / 2) / PAGE_W, 1 - (self.y + h_in) / PAGE_H,
                                w_in / PAGE_W, h_in / PAGE_H])
        ax.imshow(arr, interpolation="none")
        ax.set_axis_off()
        self.y += h_in


def wrap(s, width, indent=""):
    out = []
    for para in str(s).split("\n"):
        out += textwrap.wrap(para, width=width, subsequent_indent=indent, break_long_words=True,
                             break_on_hyphens=False) or [""]
    return out


# ---------------------------------------------------------------- blocks
def put_text(pg, b):
    pg.lines(wrap(b["text"], _chars(9)), 9)
    pg.y += 0.06


def put_note(pg, b):
    edge, face = COLORS.get(b.get("level", "warn"), COLORS["warn"])
    ls = wrap(b["text"], _chars(9, width=WIDTH - 0.3))
    h = len(ls) * _lh(9) + 0.12
    pg.need(h)
    pg.box(h, face, edge)
    pg.y += 0.06
    pg.lines(ls, 9, x=0.15)
    pg.y += 0.12


def put_list(pg, b):
    if b.get("title"):
        put_text(pg, {"text": b["title"]})
    for item in b["items"]:
        ls = wrap(item, _chars(9, width=WIDTH - 0.25))
        pg.need(_lh(9) * len(ls))
        pg.line("•", 9, x=0.05)
        pg.y -= _lh(9)
        pg.lines(ls, 9, x=0.22)
    pg.y += 0.06


def put_verdict(pg, b):
    edge, face = COLORS[STATUS_CLASS.get(b["status"], "warn")]
    head = wrap(b["headline"], _chars(10, width=WIDTH - 0.35))
    items = [wrap(p, _chars(8.5, width=WIDTH - 0.6)) for p in b["points"]]
    h = len(head) * _lh(10) + sum(len(i) for i in items) * _lh(8.5) + 0.3
    pg.box(pg.need(h), face, edge)
    pg.y += 0.1
    pg.lines(head, 10, weight="bold", x=0.18)
    pg.y += 0.05
    for ls in items:
        pg.need(_lh(8.5) * len(ls))
        pg.line("•", 8.5, x=0.25)
        pg.y -= _lh(8.5)
        pg.lines(ls, 8.5, x=0.42)
    pg.y += 0.2


def put_table(pg, b, size=7.5):
    rows = [list(map(str, r)) for r in b["rows"]]
    header = list(map(str, b["header"])) if b.get("header") else None
    ncol = max(len(r) for r in rows + ([header] if header else []))
    rows = [r + [""] * (ncol - len(r)) for r in rows]
    total = _chars(size, mono=True)
    widths = _col_widths(([header] if header else []) + rows, ncol, total - 2 * ncol)
    if b.get("caption"):
        pg.need(_lh(8) + _lh(size) * 2)
        pg.lines(wrap(b["caption"], _chars(8)), 8, weight="bold", color="#5b6475")
    if header:
        _table_row(pg, header, widths, size, weight="bold")
        pg.rule()
    for r in rows:
        _table_row(pg, r, widths, size, color_first=b.get("cls") == "kv")
    pg.y += 0.12


def _col_widths(rows, ncol, total):
    need = [max(len(r[c]) for r in rows) for c in range(ncol)]
    if sum(need) <= total:
        return need
    w = [min(n, max(8, total // ncol)) for n in need]
    spare = total - sum(w)
    for c in sorted(range(ncol), key=lambda c: need[c] - w[c]):
        extra = min(need[c] - w[c], spare)
        if extra > 0:
            w[c] += extra
            spare -= extra
    return w


def _table_row(pg, r, widths, size, weight="normal", color_first=False):
    cells = [wrap(c, w) or [""] for c, w in zip(r, widths)]
    height = max(len(c) for c in cells)
    pg.need(height * _lh(size))
    y0 = pg.y
    x = 0.0
    for k, (c, w) in enumerate(zip(cells, widths)):
        pg.y = y0
        color = "#5b6475" if (color_first and k == 0) else "#1d2433"
        for s in c:
            pg.line(s, size, mono=True, weight=weight, color=color, x=x)
        x += (w + 2) * size * 0.61 / 72
    pg.y = y0 + height * _lh(size)


def put_math(pg, b):
    ls = str(b["text"]).split("\n")
    longest = max(len(s) for s in ls) or 1
    size = 8.0
    while size > 4.5 and longest > _chars(size, mono=True, width=WIDTH - 0.3):
        size -= 0.5
    width = _chars(size, mono=True, width=WIDTH - 0.3)
    if longest > width:
        ls = [s[i:i + width] for s in ls for i in range(0, max(len(s), 1), width)]
    h = _lh(7.5) + len(ls) * _lh(size) + 0.12
    pg.box(pg.need(h), "#f5f7fa", "#d9dee7")
    pg.y += 0.04
    pg.line(b["label"], 7.5, color="#5b6475", x=0.15)
    pg.lines(ls, size, mono=True, x=0.15)
    pg.y += 0.14


def put_figure(pg, b):
    fig = b["figure"]
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=FIG_DPI)
    buf.seek(0)
    arr = mpimg.imread(buf, format="png")
    h_px, w_px = arr.shape[:2]
    w_in = min(WIDTH, w_px / FIG_DPI)
    h_in = w_in * h_px / w_px
    cap = wrap(b["caption"], _chars(8))
    max_h = PAGE_H - TOP - BOTTOM - len(cap) * _lh(8) - 0.2
    if h_in > max_h:
        h_in, w_in = max_h, max_h * w_px / h_px
    pg.need(h_in + _lh(8) * min(len(cap), 3))
    pg.image(arr, w_in, h_in)
    pg.y += 0.05
    pg.lines(cap, 8, color="#5b6475")
    pg.y += 0.15


PUT = {"text": put_text, "note": put_note, "list": put_list, "verdict": put_verdict, "table": put_table,
       "math": put_math, "figure": put_figure}


def render_pdf(doc, path):
    """Write the doc as a PDF to a binary file object, or to path (atomically: a temporary
    file, then rename)."""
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
    with PdfPages(target, metadata={"Title": doc["title"], "Subject": doc["subtitle"],
                                    "Creator": "lpvcert report"}) as pdf:
        pg = Pager(pdf, doc["title"])
        pg.lines(wrap(doc["title"], _chars(15)), 15, weight="bold")
        pg.lines([f"{doc['subtitle']}  —  status: {doc.get('status')}"], 10, color="#5b6475")
        pg.y += 0.15
        for s in doc["sections"]:
            pg.need(0.9)
            pg.y += 0.1
            pg.line(s["title"], 12.5, weight="bold")
            pg.rule("#b0b8c6", 0.9)
            pg.y += 0.1
            for b in s["blocks"]:
                PUT[b["kind"]](pg, b)
        pg.finish()
