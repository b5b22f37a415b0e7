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
    """A report section: an anchor id, a heading and its blocks, the empty ones dropped.

    Parameters
    ----------
    sid : str
        The section's id (the HTML anchor and the table of contents' link target).
    title : str
        Its heading.
    blocks : iterable of dict or None
        Its blocks in order; the falsy ones (``None``, as :func:`bullets`, :func:`table` or
        :func:`figure` return for nothing to show) are left out.

    Returns
    -------
    dict
        ``{"id": sid, "title": title, "blocks": [block, ...]}``.

    Examples
    --------
    >>> from lpvcert.report.doc import section, text, bullets
    >>> section("s1", "Model", [text("A plant."), None, bullets([])])
    {'id': 's1', 'title': 'Model', 'blocks': [{'kind': 'text', 'text': 'A plant.'}]}
    """
    return {"id": sid, "title": title, "blocks": [b for b in blocks if b]}


def text(s):
    """A paragraph block.

    Parameters
    ----------
    s : str
        The paragraph (plain text; the renderers escape it).

    Returns
    -------
    dict
        ``{"kind": "text", "text": s}``.
    """
    return {"kind": "text", "text": s}


def note(s, level="warn"):
    """A highlighted note block (a warning box in both renderers).

    Parameters
    ----------
    s : str
        The note's text.
    level : {"warn", "bad", "ok"}, optional
        Its colour class: amber (default), red or green.

    Returns
    -------
    dict
        ``{"kind": "note", "text": s, "level": level}``.
    """
    return {"kind": "note", "text": s, "level": level}


def bullets(items, title=None):
    """A bulleted list block, or ``None`` when no item is left.

    Parameters
    ----------
    items : iterable of str
        The items; the falsy ones (empty strings, ``None``) are dropped.
    title : str, optional
        A line shown above the list.

    Returns
    -------
    dict or None
        ``{"kind": "list", "items": [...], "title": title}``, or ``None`` when every item was
        empty (:func:`section` then leaves it out).
    """
    items = [i for i in items if i]
    return {"kind": "list", "items": items, "title": title} if items else None


def table(rows, header=None, caption=None, cls=""):
    """A table block with every cell formatted by :func:`fmt`, or ``None`` for no rows.

    Parameters
    ----------
    rows : iterable of sequence
        The rows, each a sequence of cells (any JSON-like value: numbers, strings, lists,
        dicts, ``None``); every cell is turned into a string by :func:`fmt`.
    header : list of str, optional
        The column headings (none by default).
    caption : str, optional
        The table's caption.
    cls : str, optional
        A CSS class for the HTML renderer and a layout hint for the PDF one: ``"kv"`` (key
        column as row headings), ``"turned"`` (see :func:`records`), ``"conditions"``, or
        ``""`` (default).

    Returns
    -------
    dict or None
        ``{"kind": "table", "header", "rows", "caption", "cls"}`` with ``rows`` a list of lists
        of str, or ``None`` when ``rows`` is empty.

    Examples
    --------
    >>> from lpvcert.report.doc import table
    >>> table([[1, 0.5], ["x", None]], header=["a", "b"])["rows"]
    [['1', '0.5'], ['x', '—']]
    >>> table([]) is None
    True
    """
    rows = [[fmt(c) for c in r] for r in rows]
    if not rows:
        return None
    return {"kind": "table", "header": header, "rows": rows, "caption": caption, "cls": cls}


def kv(pairs, caption=None):
    """A two-column key/value table block; the pairs whose value is ``None`` are left out.

    Parameters
    ----------
    pairs : iterable of (str, object)
        The (key, value) rows; values are formatted by :func:`fmt`.
    caption : str, optional
        The table's caption.

    Returns
    -------
    dict or None
        A table block of class ``"kv"``, or ``None`` when no pair has a value.

    Examples
    --------
    >>> from lpvcert.report.doc import kv
    >>> kv([("states", 4), ("note", None)], caption="Model")["rows"]
    [['states', '4']]
    """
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
    """Key/value rows of a dict, with lists of records pulled out as tables of their own.

    Parameters
    ----------
    pairs : iterable of (str, object)
        The (key, value) items, e.g. ``d.items()``.  A value that :func:`is_records` accepts
        (a list of up to 200 flat dicts) becomes a table of its own (:func:`records`, captioned
        ``"{caption}: {key}"``); every other value becomes a row of :func:`fmt` text.
    caption : str
        The caption of the key/value table.

    Returns
    -------
    list of dict or None
        The key/value table block (``None`` when every value was a list of records) followed by
        one table block per list of records, in order; pass them to :func:`section`, which
        drops the ``None``.
    """
    rows, extra = [], []
    for k, v in pairs:
        if is_records(v):
            extra.append(records(v, f"{caption}: {k}"))
        else:
            rows.append((k, fmt(v)))
    return [kv(rows, caption=caption) if rows else None] + extra


def figure(fig, caption, name):
    """A figure block holding a matplotlib Figure, or ``None`` when there is no figure.

    Parameters
    ----------
    fig : matplotlib.figure.Figure or None
        The figure (one of the :mod:`lpvcert.report.figures` functions, which return ``None``
        when they have nothing to draw).
    caption : str
        Its caption (also the SVG's accessible label in HTML).
    name : str
        Its name, unique within the report: the HTML anchor ``fig-{name}`` and the salt of the
        SVG ids.

    Returns
    -------
    dict or None
        ``{"kind": "figure", "figure": fig, "caption": caption, "name": name}``, or ``None``
        when ``fig`` is ``None``.
    """
    if fig is None:
        return None
    return {"kind": "figure", "figure": fig, "caption": caption, "name": name}


# ---------------------------------------------------------------- value formatting
_SUP = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


def num(v, digits=4):
    """A number as report text: ``digits`` significant digits, powers of ten in superscript.

    Values in [1e-3, 1e4) in magnitude are written in plain ``g`` notation, others as
    ``m·10ⁿ``; the minus sign is U+2212.

    Parameters
    ----------
    v : float, int, bool, numpy scalar, str or None
        The value.  ``None`` gives ``"—"``, a string is returned unchanged, a bool gives
        ``"yes"``/``"no"``, an integer its decimal digits, NaN ``"nan"`` and ±inf ``"∞"`` /
        ``"−∞"``.
    digits : int, optional
        Significant digits of a float (4 by default).

    Returns
    -------
    str
        The text.

    Examples
    --------
    >>> from lpvcert.report.doc import num
    >>> num(3.14159265), num(-2.5), num(0.000123), num(12345.6)
    ('3.142', '−2.5', '1.230·10⁻⁴', '1.235·10⁴')
    >>> num(None), num(True), num(float("inf")), num(7)
    ('—', 'yes', '∞', '7')
    """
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
    """A compact readable string for any JSON value.

    Numbers go through :func:`num`; a small matrix (at most 16 entries) or vector (at most 8)
    is written out, larger ones are summarised ("4×4 matrix", "10 numbers, from 0 to 9"); a
    parameter-dependent matrix ``{"basis", "coefficients"}`` is described by its size and
    basis; other dicts become ``key: value`` pairs (cut at 300 characters, ``{n fields}`` when
    nested deeper than one level) and long or nested lists ``list of n items``.

    Parameters
    ----------
    v : object
        Any JSON value (``None``, str, bool, int, float, numpy scalar, list, tuple, dict);
        anything else is passed to ``str``.
    depth : int, optional
        The nesting depth (internal: the recursion raises it; leave it at 0).

    Returns
    -------
    str
        The text (``"—"`` for ``None``, ``"[]"`` for an empty list).

    Examples
    --------
    >>> from lpvcert.report.doc import fmt
    >>> fmt([[1, 2], [3, 4]]), fmt(list(range(10)))
    ('[1, 2; 3, 4]', '10 numbers, from 0 to 9')
    >>> fmt({"basis": ["1"], "coefficients": [[[1, 0], [0, 1]]]})
    '2×2 matrix, constant'
    """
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
    """The 'where' of a verification condition as readable text.

    Parameters
    ----------
    w : dict or object
        The condition's location, e.g. ``{"rho": [0.5, -1], "input": "u"}``; anything that is
        not a non-empty dict is formatted by :func:`fmt`.

    Returns
    -------
    str
        ``"key = value"`` pairs joined by commas, or ``"—"`` for ``None`` or ``{}``.

    Examples
    --------
    >>> from lpvcert.report.doc import where
    >>> where({"rho": [0.5, -1], "input": "u"})
    'rho = [0.5, -1], input = u'
    >>> where(None)
    '—'
    """
    if not isinstance(w, dict) or not w:
        return fmt(w) if w not in (None, {}) else "—"
    parts = []
    for k, v in w.items():
        parts.append(f"{k} = {fmt(v)}")
    return ", ".join(parts)
