"""One self-contained HTML file: inline CSS, figures as inline SVG (vector; text as paths, so no
fonts are needed; dense heat maps rasterized inside the SVG as PNG data), equations as MathML
(with their plain text and LaTeX under a disclosure), no scripts, no network, no external fonts.
Readable on a phone (fluid layout, tables and equations scroll sideways), printable (print CSS).
"""
from __future__ import annotations

import html
import io
import re

import matplotlib

from . import figures as FG

RASTER_DPI = 150        # the artists a figure rasterizes on purpose (heat maps)
SHOWN_DPI = 130         # CSS pixels per figure inch (shrunk to the column's width when narrower)

CSS = """
:root{--fg:#1d2433;--muted:#5b6475;--line:#d9dee7;--bg:#ffffff;--soft:#f5f7fa;
--ok:#1e7b45;--okbg:#e7f5ec;--bad:#b42318;--badbg:#fdecea;--warn:#a15c00;--warnbg:#fff4e0;--accent:#1f5fa8}
*{box-sizing:border-box}
html{-webkit-text-size-adjust:100%;text-size-adjust:100%}
body{margin:0;color:var(--fg);background:var(--bg);line-height:1.5;
font-family:system-ui,-apple-system,"Segoe UI",Roboto,"Noto Sans","DejaVu Sans",Arial,sans-serif;font-size:16px}
header.top{padding:1.2rem 1rem 0.8rem;border-bottom:1px solid var(--line);background:var(--soft)}
header.top h1{font-size:1.45rem;margin:0 0 .2rem;overflow-wrap:anywhere}
header.top p{margin:0;color:var(--muted)}
.badge{display:inline-block;padding:.1rem .55rem;border-radius:1rem;font-weight:600;font-size:.85rem;margin-left:.4rem}
.badge.ok{background:var(--okbg);color:var(--ok)} .badge.bad{background:var(--badbg);color:var(--bad)}
.badge.warn{background:var(--warnbg);color:var(--warn)}
.wrap{max-width:62rem;margin:0 auto;padding:0 1rem 3rem}
nav.toc{margin:1rem 0;font-size:.92rem}
nav.toc ol{margin:0;padding-left:1.3rem;columns:2 12rem}
nav.toc a{color:var(--accent);text-decoration:none}
section{margin-top:2rem}
h2{font-size:1.2rem;border-bottom:2px solid var(--line);padding-bottom:.2rem;margin:0 0 .8rem}
.verdict{border-left:6px solid;padding:.8rem 1rem;border-radius:.3rem;margin:.5rem 0}
.verdict.ok{border-color:var(--ok);background:var(--okbg)}
.verdict.bad{border-color:var(--bad);background:var(--badbg)}
.verdict.warn{border-color:var(--warn);background:var(--warnbg)}
.verdict p.head{font-size:1.05rem;font-weight:600;margin:0 0 .5rem}
.verdict ul{margin:0;padding-left:1.2rem}
.note{padding:.5rem .8rem;border-radius:.3rem;margin:.6rem 0}
.note.warn{background:var(--warnbg)} .note.bad{background:var(--badbg)} .note.ok{background:var(--okbg)}
.scroll{overflow-x:auto;-webkit-overflow-scrolling:touch;max-width:100%}
table{border-collapse:collapse;margin:.4rem 0 1rem;font-size:.9rem;min-width:50%}
caption{text-align:left;font-weight:600;color:var(--muted);padding:.2rem 0;font-size:.85rem}
th,td{border-bottom:1px solid var(--line);padding:.3rem .55rem;text-align:left;vertical-align:top}
thead th{background:var(--soft)}
table.kv th{font-weight:500;color:var(--muted);white-space:nowrap}
table.kv td{overflow-wrap:anywhere;word-break:break-word}
table.conditions td:nth-child(4){white-space:nowrap}
table.turned td:first-child{color:var(--muted);white-space:nowrap}
.math{margin:.4rem 0 1rem;padding:.4rem .6rem;background:var(--soft);border-radius:.3rem}
.math .label{font-size:.8rem;color:var(--muted)}
math{font-family:"STIX Two Math","Cambria Math","Latin Modern Math","DejaVu Math TeX Gyre",math;font-size:1.05rem}
math[display=block]{margin:.3rem 0;overflow-x:auto;overflow-y:hidden;max-width:100%}
details{font-size:.8rem;color:var(--muted)}
details pre{white-space:pre;overflow-x:auto;font-size:.8rem;background:#fff;padding:.4rem;border:1px solid var(--line)}
figure{margin:1rem 0 1.6rem}
figure svg{display:block;max-width:100%;height:auto;margin:0 auto;border:1px solid var(--line);border-radius:.2rem}
figcaption{font-size:.85rem;color:var(--muted);margin-top:.4rem}
footer{color:var(--muted);font-size:.8rem;border-top:1px solid var(--line);padding:1rem;text-align:center}
@media (max-width:40rem){body{font-size:15px} header.top h1{font-size:1.2rem} nav.toc ol{columns:1}
table{font-size:.82rem} th,td{padding:.25rem .35rem} table.kv th{white-space:normal}}
@page{size:A4;margin:14mm}
@media print{body{font-size:11pt} math{font-size:.85rem} nav.toc,details{display:none} header.top{background:none}
section{break-inside:auto} figure,.math,.verdict,tr{break-inside:avoid} h2{break-after:avoid}
.scroll{overflow:visible} a{color:inherit;text-decoration:none}
.verdict,.badge,.note,thead th{-webkit-print-color-adjust:exact;print-color-adjust:exact}}
"""

STATUS_CLASS = {"proven": "ok", "sampled": "warn", "failed": "bad"}
# the page may load nothing but its own inline styles and data: images (no scripts, no network)
CSP = "default-src 'none'; img-src data:; style-src 'unsafe-inline'; base-uri 'none'; form-action 'none'"


def esc(s):
    return html.escape(str(s), quote=True)


def svg_inline(fig, name, label):
    """The figure as an inline ``<svg>`` element: vector paths (text as paths), ids made
    unique per figure (its name salts matplotlib's id hashes), no date and no metadata
    (reproducible files); the namespace declarations are dropped (HTML puts inline svg and
    xlink:href in their namespaces itself).

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure (prepared for vector output by :func:`lpvcert.report.figures.prepare`).
    name : str
        The figure's name in the report (unique within a report).
    label : str
        Its accessible label (the caption).

    Returns
    -------
    str
        The ``<svg ...>...</svg>`` markup.
    """
    FG.prepare(fig)
    buf = io.BytesIO()
    with matplotlib.rc_context({"svg.hashsalt": f"lpvcert-{name}", "svg.fonttype": "path", "svg.image_inline": True}):
        fig.savefig(buf, format="svg", dpi=RASTER_DPI, metadata={"Date": None})
    text = buf.getvalue().decode("utf-8")
    svg = text[text.index("<svg"):]
    svg = re.sub(r"<metadata>.*?</metadata>\s*", "", svg, count=1, flags=re.S)
    svg = re.sub(r'\s+xmlns(:xlink)?="[^"]*"', "", svg[:svg.index(">") + 1], count=2) + svg[svg.index(">") + 1:]
    w, h = fig.get_size_inches() * SHOWN_DPI
    svg = re.sub(r'width="[0-9.]+pt" height="[0-9.]+pt"', f'width="{w:.0f}" height="{h:.0f}"', svg, count=1)
    return svg.replace("<svg ", f'<svg role="img" aria-label="{esc(label)}" ', 1).strip()


def render_block(b):
    kind = b["kind"]
    if kind == "text":
        return f"<p>{esc(b['text'])}</p>"
    if kind == "note":
        return f'<div class="note {esc(b.get("level", "warn"))}">{esc(b["text"])}</div>'
    if kind == "list":
        head = f"<p>{esc(b['title'])}</p>" if b.get("title") else ""
        return head + "<ul>" + "".join(f"<li>{esc(i)}</li>" for i in b["items"]) + "</ul>"
    if kind == "verdict":
        cls = STATUS_CLASS.get(b["status"], "warn")
        items = "".join(f"<li>{esc(p)}</li>" for p in b["points"])
        return f'<div class="verdict {cls}"><p class="head">{esc(b["headline"])}</p><ul>{items}</ul></div>'
    if kind == "table":
        return render_table(b)
    if kind == "math":
        alt = esc(b["text"])
        latex = f"\n\nLaTeX:\n{esc(b['latex'])}" if b.get("latex") else ""
        return (f'<div class="math"><div class="label">{esc(b["label"])}</div>'
                f'<div class="scroll">{b["mathml"]}</div>'
                f"<details><summary>text</summary><pre>{alt}{latex}</pre></details></div>")
    if kind == "figure":
        svg = svg_inline(b["figure"], b["name"], b["caption"])
        return f'<figure id="fig-{esc(b["name"])}">{svg}<figcaption>{esc(b["caption"])}</figcaption></figure>'
    raise ValueError(f"unknown block kind {kind!r}")


def render_table(b):
    cap = f"<caption>{esc(b['caption'])}</caption>" if b.get("caption") else ""
    head = ""
    if b.get("header"):
        head = "<thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in b["header"]) + "</tr></thead>"
    rows = []
    for r in b["rows"]:
        if b.get("cls") == "kv":
            rows.append(f"<tr><th scope=\"row\">{esc(r[0])}</th>" + "".join(f"<td>{esc(c)}</td>" for c in r[1:]) + "</tr>")
        else:
            rows.append("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in r) + "</tr>")
    return (f'<div class="scroll"><table class="{esc(b.get("cls", ""))}">{cap}{head}<tbody>'
            + "".join(rows) + "</tbody></table></div>")


def render(doc):
    """The report as one self-contained HTML page.

    Inline CSS, a table of contents, one ``<section>`` per doc section, figures as inline SVG
    (:func:`svg_inline`), equations as MathML; a Content-Security-Policy that allows no
    scripts and no network access.

    Parameters
    ----------
    doc : dict
        The report (:mod:`lpvcert.report.doc`): ``{"title", "subtitle", "sections"}`` and
        optionally ``"status"`` (``"proven"``, ``"sampled"`` or ``"failed"`` colour the badge
        green, amber or red; anything else, or none, shows amber).

    Returns
    -------
    str
        The HTML text, ``<!DOCTYPE html>`` to ``</html>`` (write it as UTF-8).

    Raises
    ------
    ValueError
        A block of unknown ``kind``.
    KeyError
        A doc, section or block without one of its required keys.

    Examples
    --------
    >>> from lpvcert.report.doc import section, text
    >>> from lpvcert.report.html import render
    >>> page = render({"title": "T", "subtitle": "S", "status": "proven",
    ...                "sections": [section("a", "A", [text("x < y")])]})
    >>> page.startswith("<!DOCTYPE html>"), "<p>x &lt; y</p>" in page, "<script" in page
    (True, True, False)
    """
    status = doc.get("status", "unknown")
    cls = STATUS_CLASS.get(status, "warn")
    toc = "".join(f'<li><a href="#{esc(s["id"])}">{esc(s["title"])}</a></li>' for s in doc["sections"])
    body = []
    for s in doc["sections"]:
        blocks = "\n".join(render_block(b) for b in s["blocks"])
        body.append(f'<section id="{esc(s["id"])}"><h2>{esc(s["title"])}</h2>\n{blocks}\n</section>')
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<meta name="color-scheme" content="light">
<meta http-equiv="Content-Security-Policy" content="{CSP}">
<link rel="icon" href="data:,">
<title>{esc(doc["title"])}</title>
<style>{CSS}</style>
</head>
<body>
<header class="top"><div class="wrap" style="padding-bottom:0">
<h1>{esc(doc["title"])}</h1>
<p>{esc(doc["subtitle"])} <span class="badge {cls}">{esc(status)}</span></p>
</div></header>
<div class="wrap">
<nav class="toc" aria-label="contents"><ol>{toc}</ol></nav>
<main>
{"".join(body)}
</main>
</div>
<footer>Generated by lpvcert report. Self-contained: no network access, scripts or external fonts.</footer>
</body>
</html>
"""
