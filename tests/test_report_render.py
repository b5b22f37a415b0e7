"""The report as a reader sees it: the HTML in headless Chromium (no console messages, a
non-blank page, no sideways scrolling on a phone-sized window) and the PDF rendered to PNG pages
by pdftoppm.  Skipped, with the reason, where Chromium or poppler-utils is not installed."""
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
