"""The report as a reader sees it: the HTML in headless Chromium (no console messages, a
non-blank page, no sideways scrolling on a phone-sized window) and the PDF rendered to PNG pages
by pdftoppm.  Skipped, with the reason, where Chromium or poppler-utils is not installed.
The figures are vectors: inline SVG in the HTML, path operators in the PDF's content streams
(parsed here), images only for artists rasterized on purpose."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import tempfile

import numpy as np
import pytest

from lpvcert import certificate as C
from lpvcert import report

try:
    from . import test_report_data as data
except ImportError:
    import test_report_data as data

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
PDFTOPPM = shutil.which("pdftoppm")
PDFIMAGES = shutil.which("pdfimages")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (Debian package `chromium`)")
needs_poppler = pytest.mark.skipif(PDFTOPPM is None, reason="pdftoppm not installed (Debian package `poppler-utils`)")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--hide-scrollbars",
         "--enable-logging=stderr", "--v=0"]


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    """HTML and PDF of a certificate with a closed-loop run."""
    tmp = tmp_path_factory.mktemp("render")
    cert, model, _ = data.lti_certificate("corollary-3.1")
    path = tmp / "c.json"
    C.write(path, cert)
    run = tmp / "run.json"
    C.atomic_write_json(run, data.run_file(model, cert))
    html = report.make(path, runs=[run], fmt="html", out=tmp / "c.html")
    pdf = report.make(path, runs=[run], fmt="pdf", out=tmp / "c.pdf")
    return tmp, html, pdf


def chromium(url, *extra, timeout=120):
    with tempfile.TemporaryDirectory() as profile:
        proc = subprocess.run([CHROMIUM, *FLAGS, f"--user-data-dir={profile}", *extra, url],
                              capture_output=True, text=True, timeout=timeout)
    return proc


def console_lines(stderr):
    """Messages the page logged to its console (errors, CSP violations, failed loads)."""
    return [ln for ln in stderr.splitlines() if ":CONSOLE" in ln]


def png_pixels(path):
    import matplotlib.image as mpimg
    return mpimg.imread(path)


def non_blank(img):
    """More than a sliver of the page differs from its background colour."""
    rgb = np.asarray(img)[..., :3]
    background = np.median(rgb.reshape(-1, 3), axis=0)
    differs = np.abs(rgb - background).max(axis=-1) > 0.1
    return differs.mean() > 0.01 and rgb.std() > 0.02


@needs_chromium
def test_html_loads_without_console_messages(reports):
    tmp, html, _ = reports
    shot = tmp / "desktop.png"
    proc = chromium(f"file://{html}", "--window-size=1200,2400", f"--screenshot={shot}")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert console_lines(proc.stderr) == []
    assert shot.exists() and non_blank(png_pixels(shot))


@needs_chromium
def test_html_fits_a_phone_and_a_desktop(reports):
    """A copy of the page with a probe script: the document is no wider than the window."""
    tmp, html, _ = reports
    text = open(html).read()
    assert "default-src 'none'" in text
    probe = text.replace("style-src 'unsafe-inline'", "style-src 'unsafe-inline'; script-src 'unsafe-inline'", 1)
    probe = probe.replace("</body>", "<script>addEventListener('load', () => console.log('PROBE ' + JSON.stringify("
                          "{sw: document.documentElement.scrollWidth, iw: innerWidth, "
                          "imgs: [...document.images].filter(i => !(i.complete && i.naturalWidth > 0)).length, "
                          "maths: document.getElementsByTagName('math').length})))</script></body>")
    page = tmp / "probe.html"
    page.write_text(probe)
    for width in (500, 1280):                       # headless Chromium's smallest window is 500 px
        proc = chromium(f"file://{page}", f"--window-size={width},900", "--dump-dom")
        lines = console_lines(proc.stderr)
        probes = [json.loads(re.search(r"PROBE (\{.*?\})", ln).group(1)) for ln in lines if "PROBE" in ln]
        assert len(probes) == 1 and len(lines) == 1, lines
        p = probes[0]
        assert p["sw"] <= p["iw"], f"horizontal overflow at {width}px: {p}"
        assert p["imgs"] == 0 and p["maths"] > 5


@needs_chromium
def test_html_prints_to_pdf(reports):
    """Printing (print CSS) gives a multi-page PDF."""
    tmp, html, _ = reports
    out = tmp / "printed.pdf"
    proc = chromium(f"file://{html}", f"--print-to-pdf={out}", "--no-pdf-header-footer")
    assert proc.returncode == 0 and out.exists()
    assert out.read_bytes().count(b"/Type /Page") >= 3 or out.read_bytes().count(b"/Type/Page") >= 3


@needs_poppler
def test_pdf_renders_to_pages(reports):
    tmp, _, pdf = reports
    prefix = tmp / "page"
    proc = subprocess.run([PDFTOPPM, "-r", "40", "-png", str(pdf), str(prefix)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    pages = sorted(p for p in os.listdir(tmp) if p.startswith("page") and p.endswith(".png"))
    assert len(pages) >= 4
    for p in pages:
        assert non_blank(png_pixels(tmp / p)), p


# ---------------------------------------------------------------- vector figures
def _doc_of(*blocks):
    return {"title": "vector test", "subtitle": "figures", "status": "sampled",
            "sections": [{"id": "f", "title": "Figures", "blocks": list(blocks)}]}


def _line_figure(points=500):
    """A figure with one polyline of `points` vertices (a known number of path segments) and a
    label that only this figure carries."""
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5.0, 3.0))
    t = np.linspace(0.0, 1.0, points)
    zigzag = np.where(np.arange(points) % 2 == 0, 1.0, -1.0) * (1.0 + t)   # nothing to simplify away
    ax.plot(t, zigzag, lw=0.5)
    ax.set_xlabel("zqxvectorlabel")
    return fig


def _heatmap_figure(n=60):
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(4.0, 3.0))
    z = np.add.outer(np.arange(n), np.arange(n)).astype(float)
    ax.pcolormesh(z, rasterized=True)
    return fig


def _pdf_streams(blob):
    """The decompressed streams of a matplotlib PDF (content streams, XObjects, fonts)."""
    import zlib
    out = []
    for m in re.finditer(rb"stream\r?\n", blob):
        start = m.end()
        end = blob.find(b"endstream", start)
        try:
            out.append(zlib.decompress(blob[start:end]))
        except zlib.error:
            out.append(blob[start:end])
    return out


def _rasterized(fig):
    return [a for a in fig.findobj(lambda a: a.get_rasterized() and a.get_visible())]


def test_pdf_figure_is_vector_paths():
    """A 500-vertex line is drawn as PDF path segments (>= 499 lineto operators in the page
    stream), the figure's label is text, and no image is embedded."""
    import io as _io

    import matplotlib.pyplot as plt

    from lpvcert.report import doc as D
    from lpvcert.report import pdf as PDF
    fig = _line_figure(500)
    buf = _io.BytesIO()
    try:
        PDF.render_pdf(_doc_of(D.figure(fig, "a line", "line")), buf)
    finally:
        plt.close(fig)
    blob = buf.getvalue()
    assert blob.startswith(b"%PDF")
    assert b"/Subtype /Image" not in blob
    streams = _pdf_streams(blob)
    linetos = max(len(re.findall(rb"[-\d.]+ [-\d.]+ l\b", s)) for s in streams)
    assert linetos >= 499, linetos
    if shutil.which("pdftotext"):
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "f.pdf")
            open(path, "wb").write(blob)
            text = subprocess.run(["pdftotext", path, "-"], capture_output=True, text=True, timeout=60).stdout
        assert "zqxvectorlabel" in text              # the axis label is text, not pixels


def test_pdf_rasterizes_only_what_asks_for_it():
    """One heat map drawn with rasterized=True: exactly one image in the PDF, and the page is
    otherwise vector (the axes' tick labels are text)."""
    import io as _io

    import matplotlib.pyplot as plt

    from lpvcert.report import doc as D
    from lpvcert.report import pdf as PDF
    line, heat = _line_figure(50), _heatmap_figure()
    buf = _io.BytesIO()
    try:
        PDF.render_pdf(_doc_of(D.figure(line, "a line", "line"), D.figure(heat, "a heat map", "heat")), buf)
    finally:
        plt.close(line)
        plt.close(heat)
    blob = buf.getvalue()
    assert len(re.findall(rb"/Subtype\s*/Image", blob)) == 1


def test_pdf_figure_placed_inside_the_text_area():
    """The placed figure's transformation (q s 0 0 s x y cm) puts it within the margins."""
    import io as _io

    import matplotlib.pyplot as plt

    from lpvcert.report import doc as D
    from lpvcert.report import pdf as PDF
    fig = _line_figure(20)
    buf = _io.BytesIO()
    try:
        PDF.render_pdf(_doc_of(D.figure(fig, "a line", "line")), buf)
    finally:
        plt.close(fig)
    cms = [tuple(float(v) for v in m.groups()) for s in _pdf_streams(buf.getvalue())
           for m in re.finditer(rb"q\s+([-\d.]+) 0 0 ([-\d.]+) ([-\d.]+) ([-\d.]+) cm", s)]
    placed = [c for c in cms if c[0] != 1.0 or c[2] != 0.0]
    assert placed, cms
    s, s2, x, y = placed[0]
    w, h = 5.0 * 72 * s, 3.0 * 72 * s
    assert s == pytest.approx(s2)
    assert PDF.LEFT * 72 - 1e-6 <= x and x + w <= (PDF.PAGE_W - PDF.RIGHT) * 72 + 1e-6
    assert PDF.BOTTOM * 72 - 1e-6 <= y and y + h <= (PDF.PAGE_H - PDF.TOP) * 72 + 1e-6


def test_report_pdf_images_are_the_rasterized_artists(reports):
    """The report's PDF embeds no more images than its figures rasterize on purpose (heat maps
    and colour bars), and its pages are mostly paths: each figure page has path operators."""
    tmp, _, pdf = reports
    blob = open(pdf, "rb").read()
    cert, model = C.read_dict(tmp / "c.json")
    doc = report.build(cert, model, [data.run_file(model, cert)])
    try:
        figs = report.figures_of(doc)
        for f in figs:
            report.figures.prepare(f)
        expected = sum(len(_rasterized(f)) for f in figs)
    finally:
        report.close(doc)
    images = len(re.findall(rb"/Subtype\s*/Image", blob))
    assert images <= expected
    if PDFIMAGES:
        listing = subprocess.run([PDFIMAGES, "-list", str(pdf)], capture_output=True, text=True, timeout=60).stdout
        assert len(listing.strip().splitlines()) - 2 == images
    paths = sum(len(re.findall(rb"\b[lc]\n|[-\d.]+ [-\d.]+ l\b", s)) for s in _pdf_streams(blob))
    assert paths > 2000                  # ellipses (241 points), trajectories, monitors: vectors


def test_html_figures_are_inline_svg(reports):
    """Every figure is an inline <svg>; the only bitmaps are the <image>s of artists rasterized
    on purpose, at most one per such artist, as data: URIs; no <img>, no namespace URLs."""
    tmp, html, _ = reports
    text = open(html).read()
    assert "<img" not in text and "data:image/png;base64" not in text.replace('xlink:href="data:image/png;base64', "")
    figures = re.findall(r'<figure id="fig-([^"]+)">(.*?)</figure>', text, re.S)
    cert, model = C.read_dict(tmp / "c.json")
    doc = report.build(cert, model, [data.run_file(model, cert)])
    try:
        built = report.figures_of(doc)                      # the same figures, in the same order
        assert len(figures) == len(built) >= 5
        for (name, body), fig in zip(figures, built):
            assert body.lstrip().startswith("<svg "), name
            images = re.findall(r"<image\b[^>]*>", body)
            assert all('xlink:href="data:image/png;base64,' in i for i in images)
            fig = report.figures.prepare(fig)
            assert len(images) <= len(_rasterized(fig)), name
            if not _rasterized(fig):
                assert not images, name
    finally:
        report.close(doc)
    # matplotlib's hashed ids (clip paths p..., markers m...) are salted per figure: unique on the
    # page (glyph ids such as DejaVuSans-31 repeat, each time with the same outline)
    hashed = re.findall(r'\bid="([a-z][0-9a-f]{10})"', text)
    assert hashed and len(hashed) == len(set(hashed))


def test_html_svg_has_the_figure_size(reports):
    """The inline svg keeps its viewBox (points) and shows at SHOWN_DPI px per inch."""
    from lpvcert.report import html as H
    import matplotlib.pyplot as plt
    fig = _line_figure(30)
    try:
        svg = H.svg_inline(fig, "t", "cap")
    finally:
        plt.close(fig)
    assert 'viewBox="0 0 360 216"' in svg
    assert f'width="{5 * H.SHOWN_DPI}" height="{3 * H.SHOWN_DPI}"' in svg
    assert "http" not in svg and "<metadata" not in svg


# ---------------------------------------------------------------- figure preparation
def test_crowded_tick_labels_are_thinned():
    """A narrow axis whose default tick labels overlap gets fewer ticks; labels stand apart
    afterwards (measured on a draw)."""
    import matplotlib.pyplot as plt

    from lpvcert.report import figures as FG
    fig, ax = plt.subplots(figsize=(1.3, 2.0))
    ax.set_xlim(-0.00251, 0.00251)
    fig.tight_layout()
    try:
        fig.draw_without_rendering()
        r = fig.canvas.get_renderer()
        assert FG._overlap(ax.xaxis, r, 2.0)               # the premise: matplotlib's default crowds them
        assert FG.uncrowd_ticks(fig) == 1
        fig.draw_without_rendering()
        assert not FG._overlap(ax.xaxis, r, 2.0)
        assert len(FG._shown_labels(ax.xaxis, r)) >= 1
        assert FG.uncrowd_ticks(fig) == 0                     # idempotent
    finally:
        plt.close(fig)


def test_dense_collections_are_rasterized_sparse_ones_not():
    import matplotlib.pyplot as plt

    from lpvcert.report import figures as FG
    fig, (a, b) = plt.subplots(1, 2)
    dense = a.scatter(np.arange(FG.DENSE + 1), np.arange(FG.DENSE + 1))
    sparse = b.scatter(np.arange(10), np.arange(10))
    try:
        FG.prepare(fig)
        assert dense.get_rasterized() and not sparse.get_rasterized()
    finally:
        plt.close(fig)


def test_runs_of_matches_a_plain_scan():
    from lpvcert.report import figures as FG
    rng = np.random.default_rng(3)
    for _ in range(50):
        mask = rng.random(rng.integers(0, 40)) < rng.random()
        expect, k = [], 0
        while k < len(mask):
            if mask[k]:
                j = k
                while j < len(mask) and mask[j]:
                    j += 1
                expect.append((k, j))
                k = j
            else:
                k += 1
        assert FG.runs_of(mask) == expect


def test_monitor_strip_is_one_bar_per_run():
    """A 600-step run: each monitor row is a handful of bars (one per run of equal steps), not
    600 markers; the violated steps are the red bars' extent."""
    import matplotlib.pyplot as plt

    from lpvcert.report import figures as FG
    t = np.arange(600) * 0.01
    ok = [None] + [True] * 599
    bad = [True] * 600
    for k in (100, 101, 102, 400):
        bad[k] = False
    fig, ax = plt.subplots()
    try:
        FG._bool_monitors(ax, t, {"terminal_ok": ok, "cost_decrease_ok": bad}, None, 0, 1)
        bars = [(c.get_facecolor()[0][:3], c.get_paths()) for c in ax.collections]
        assert sum(len(p) for _, p in bars) == 1 + 3 + 2          # one green run; three green + two red
        red = [p for col, p in bars if col[0] > 0.6 and col[1] < 0.4]
        xs = sorted((round(pp.vertices[:, 0].min(), 9), round(pp.vertices[:, 0].max(), 9)) for p in red for pp in p)
        assert xs == [(1.0, 1.03), (4.0, 4.01)]
    finally:
        plt.close(fig)


# ---------------------------------------------------------------- PDF typesetting
def test_pdf_caption_stays_with_its_figure(monkeypatch):
    """A figure near the bottom of a page shrinks (not below FIG_SHRINK) or moves to the next
    page; its caption lines are on the figure's page, right below it."""
    import io as _io

    import matplotlib.pyplot as plt

    from lpvcert.report import doc as D
    from lpvcert.report import pdf as PDF
    placed, lines = [], []
    real_place, real_line = PDF.Pager.place, PDF.Pager.line
    monkeypatch.setattr(PDF.Pager, "place", lambda self, fig, w: (placed.append((self.pages, self.y, w)),
                                                                   real_place(self, fig, w))[1])
    monkeypatch.setattr(PDF.Pager, "line", lambda self, s, *a, **k: (lines.append((s, self.pages, self.y)),
                                                                      real_line(self, s, *a, **k))[1])
    caption = "zcap " * 60
    figs = [_line_figure(20) for _ in range(3)]
    try:
        doc = _doc_of(*(D.figure(f, caption, f"f{k}") for k, f in enumerate(figs)))
        PDF.render_pdf(doc, _io.BytesIO())
    finally:
        for f in figs:
            plt.close(f)
    cap_lines = [ln for ln in lines if ln[0].startswith("zcap")]
    per_fig = len(cap_lines) // 3
    assert per_fig >= 2
    for k, (page, y, w) in enumerate(placed):
        assert w >= PDF.FIG_SHRINK * min(PDF.WIDTH, 5.0) - 1e-9
        mine = cap_lines[k * per_fig:(k + 1) * per_fig]
        assert {p for _, p, _ in mine} == {page}
        assert y < mine[0][2] <= y + w * 3.0 / 5.0 + 0.1


def test_figure_size_shrinks_only_to_save_a_page_break():
    import matplotlib.pyplot as plt

    from lpvcert.report import pdf as PDF
    fig = plt.figure(figsize=(7.2, 6.0))
    try:
        full = PDF.figure_size(fig, 0.3, 20.0)
        assert full[0] == pytest.approx(PDF.WIDTH) and full[1] == pytest.approx(PDF.WIDTH * 6.0 / 7.2)
        w, h = PDF.figure_size(fig, 0.3, 0.3 + 0.9 * full[1])              # 90 % of it fits: shrunk
        assert h == pytest.approx(0.9 * full[1]) and w / h == pytest.approx(7.2 / 6.0)
        assert PDF.figure_size(fig, 0.3, 0.3 + 0.5 * full[1]) == pytest.approx(full)    # too little: next page
    finally:
        plt.close(fig)


def test_pdf_wide_record_table_is_turned_not_broken(monkeypatch):
    """A scan table (7 records of 15 fields) is set with a row per field: no field name or
    number is broken across lines; a key/value table keeps its keys on one line."""
    import io as _io

    from lpvcert.report import doc as D
    from lpvcert.report import pdf as PDF
    fields = ["N", "build_s", "decision_variables", "factorization", "feasible", "lft_blocks", "lft_nd", "lmi_size",
              "margin", "max_repetition", "multiplier_variables", "newton_steps", "plant_parameter", "solve_s", "t_upper"]
    recs = [{f: (k + 1 if f == "N" else 0.0012346 * (k + 1) if f.endswith("_s") else f"val{k}") for f in fields}
            for k in range(7)]
    drawn = []
    real = PDF.Pager.text
    monkeypatch.setattr(PDF.Pager, "text", lambda self, s, *a, **k: (drawn.append(s), real(self, s, *a, **k))[1])
    kv = D.kv([("certificate sha256", "ab" * 40), ("solver: total_time_s", "21.95")], caption="provenance")
    PDF.render_pdf(_doc_of(D.records(recs, "scan"), kv), _io.BytesIO())
    for f in fields + ["0.001235", "0.008642", "certificate sha256", "solver: total_time_s"]:
        assert f in drawn, f
    cells = PDF.transposed(["a", "b", "c"], [["1", "2", "3"], ["4", "5", "6"]])
    assert cells == (["a", "1", "4"], [["b", "2", "5"], ["c", "3", "6"]])


def test_table_cell_of_exactly_its_width_is_not_wrapped():
    from lpvcert.report import pdf as PDF
    cells = [["eigenvalues of P", "2, 4"], ["σ_max(P)", "4"]]
    widths = PDF.column_widths(cells, PDF.WIDTH, 7.5, ["normal", "normal"])
    assert PDF.wrap("2, 4", widths[1] - PDF.CELL_PAD, 7.5) == ["2, 4"]
