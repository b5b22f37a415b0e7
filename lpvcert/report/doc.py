"""The report as plain data: sections of blocks, rendered by html.py and pdf.py.

    doc     {"title", "subtitle", "status", "sections": [section]}
    section {"id", "title", "blocks": [block]}
    block   {"kind": "text" | "list" | "table" | "math" | "figure" | "verdict" | "note", ...}

Figures carry the matplotlib Figure itself: the HTML renderer inlines it as SVG, the PDF renderer
draws it into the page with matplotlib's PDF renderer; both vector, after
lpvcert.report.figures.prepare (dense heat maps rasterized, crowded ticks thinned).
"""
from __future__ import annotations

import math

import numpy as np


def section(sid, title, blocks):
    return {"id": sid, "title": title, "blocks": [b for b in blocks if b]}


def text(s):
    return {"kind": "text", "text": s}


def note(s, level="warn"):
    return {"kind": "note", "text": s, "level": level}


def bullets(items, title=None):
    items = [i for i in items if i]
    return {"kind": "list", "items": items, "title": title} if items else None


def table(rows, header=None, caption=None, cls=""):
    rows = [[fmt(c) for c in r] for r in rows]
    if not rows:
        return None
    return {"kind": "table", "header": header, "rows": rows, "caption": caption, "cls": cls}


def kv(pairs, caption=None):
    return table([[k, v] for k, v in pairs if v is not None], caption=caption, cls="kv")


def is_records(v):
    """A list of flat dicts (e.g. refinement rounds, a horizon scan): shown as a table."""
    return (isinstance(v, list) and 0 < len(v) <= 200 and all(isinstance(r, dict) for r in v)
            and all(not isinstance(x, (dict, list)) or _short_list(x) for r in v for x in r.values()))


def _short_list(x):
    return isinstance(x, list) and len(x) <= 4 and all(isinstance(e, (int, float, str)) for e in x)


WIDE = 8          # a table of records with more fields than this (and fewer records) is turned


def records(v, caption):
    """A table of records (flat dicts), one row each; with more than WIDE fields and fewer
    records than fields, turned: one row per field and one column per record (a horizon scan
    of 7 rows and 15 fields reads without sideways scrolling or words broken in narrow columns).

    Parameters
    ----------
    v : list of dict
        The records.
    caption : str
        The table's caption.

    Returns
    -------
    dict
        A table block.
    """
    keys = list(dict.fromkeys(k for r in v for k in r))
    if len(keys) > WIDE and len(v) < len(keys):
        return table([[k] + [r.get(k) for r in v] for k in keys[1:]],
                     header=[keys[0]] + [fmt(r.get(keys[0])) for r in v], caption=caption, cls="turned")
    return table([[r.get(k) for k in keys] for r in v], header=keys, caption=caption)


def fields(pairs, caption):
    """Key/value rows of a dict, with lists of records pulled out as tables of their own."""
    rows, extra = [], []
    for k, v in pairs:
        if is_records(v):
            extra.append(records(v, f"{caption}: {k}"))
        else:
            rows.append((k, fmt(v)))
    return [kv(rows, caption=caption) if rows else None] + extra


def figure(fig, caption, name):
    if fig is None:
        return None
    return {"kind": "figure", "figure": fig, "caption": caption, "name": name}


# ---------------------------------------------------------------- value formatting
_SUP = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def num(v, digits=4):
    if v is None:
        return "—"
    if isinstance(v, str):
        return v
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "∞" if v > 0 else "−∞"
    if v == 0:
        return "0"
    if 1e-3 <= abs(v) < 1e4:
        s = f"{v:.{digits}g}"
    else:
        m, e = f"{v:.{digits - 1}e}".split("e")
        s = f"{m}·10{str(int(e)).translate(_SUP)}"
    return s.replace("-", "−")


def is_matrix(v):
    return (isinstance(v, list) and v and all(isinstance(r, list) and r for r in v)
            and all(isinstance(e, (int, float)) and not isinstance(e, bool) for r in v for e in r))


def is_vector(v):
    return isinstance(v, list) and all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in v)


def fmt(v, depth=0):
    """A compact readable string for any JSON value."""
    if v is None:
        return "—"
    if isinstance(v, str):
        return v
    if isinstance(v, (bool, int, float, np.generic)):
        return num(v)
    if isinstance(v, dict):
        if "basis" in v and "coefficients" in v:
            shape = np.shape(v["coefficients"])
            kind = "constant" if v["basis"] == ["1"] else f"on the basis {', '.join(map(str, v['basis']))}"
            return f"{shape[1] if len(shape) > 1 else '?'}×{shape[2] if len(shape) > 2 else '?'} matrix, {kind}"
        if depth > 1:
            return f"{{{len(v)} fields}}"
        items = [f"{k}: {fmt(x, depth + 1)}" for k, x in v.items()]
        s = "; ".join(items)
        return s if len(s) <= 300 else s[:297] + "…"
    if isinstance(v, (list, tuple)):
        v = list(v)
        if not v:
            return "[]"
        if is_matrix(v):
            r, c = len(v), len(v[0])
            if r * c <= 16:
                return "[" + "; ".join(", ".join(num(e) for e in row) for row in v) + "]"
            return f"{r}×{c} matrix"
        if is_vector(v):
            if len(v) <= 8:
                return "[" + ", ".join(num(e) for e in v) + "]"
            return f"{len(v)} numbers, from {num(min(v))} to {num(max(v))}"
        if all(isinstance(e, str) for e in v) and len(v) <= 12:
            return ", ".join(v)
        if depth > 0 or len(v) > 6:
            return f"list of {len(v)} items"
        return "[" + "; ".join(fmt(e, depth + 1) for e in v) + "]"
    return str(v)


def where(w):
    """The 'where' of a verification condition: {"rho": [...], "input": "u"} -> readable."""
    if not isinstance(w, dict) or not w:
        return fmt(w) if w not in (None, {}) else "—"
    parts = []
    for k, v in w.items():
        parts.append(f"{k} = {fmt(v)}")
    return ", ".join(parts)
