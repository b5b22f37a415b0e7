"""PDF typesetting of formulas (issue 15 item 5): sizes a reader can read, display fractions,
long formulas as wrapped text for people; the plain text of an expression."""
from __future__ import annotations

import io

import sympy as sp

from lpvcert.report import mathfmt as MF
from lpvcert.report import pdf as PDF


def _pager():
    buf = io.BytesIO()
    pdf = PDF.PdfFile(buf)
    return PDF.Pager(pdf, "t"), pdf


def test_plain_text_has_superscripts_subscripts_and_minus_signs():
    t1, t2 = sp.symbols("theta1dot theta2")
    e = -2.5e-7 * t1 ** 2 * sp.cos(t2) + t2 ** -1 - 3
    text = MF._plain(MF._plain_symbols(MF.round_floats(e, 4)))
    assert "θ̇₁²" in text and "cos(θ₂)" in text and "2.5·10⁻⁷" in text
    assert "**" not in text and "_" not in text and " - " not in text and "−" in text
    assert MF._plain(sp.Symbol("x") ** 3) == "x³"


def test_a_fraction_is_set_as_a_display_fraction():
    """M22/det: its parts at the full size (\\dfrac), so the row is taller than an inline
    fraction of the same size."""
    pg, pdf = _pager()
    item = MF.pdf_rows("Mi₁₁", sp.Symbol("M22") / sp.Symbol("det"))
    size, (lay,) = PDF.math_size(pg, [item], PDF.WIDTH - 0.3)
    assert size == PDF.MATH_SIZES[0]
    inline = PDF._formula_layout(pg, item, size)
    assert lay[1] > inline[1] * 1.2
    neg = MF.pdf_rows("Mi₁₂", -sp.Symbol("M12") / sp.Symbol("det"))
    (_, (lay2,)) = PDF.math_size(pg, [neg], PDF.WIDTH - 0.3)
    assert lay2[1] > PDF._formula_layout(pg, neg, size)[1] * 1.2


def test_a_formula_too_wide_to_read_is_wrapped_text_the_others_keep_their_size():
    """A long fraction fits the line only below FRAC_MIN points (its parts unreadable): that row
    is plain text, the short rows of the same block stay at the full size."""
    pg, pdf = _pager()
    x = sp.symbols("x1:13")
    long = sum((k + 1.2345) * xi * sp.sin(x[(k + 1) % 12]) for k, xi in enumerate(x)) / (1.5 - sp.cos(x[0]) ** 2)
    rows = [MF.pdf_rows("dx₁/dt", x[1]), MF.pdf_rows("dx₂/dt", long)]
    avail = PDF.WIDTH - 0.3
    assert PDF._formula_layout(pg, rows[1], PDF.MATH_SIZES[-1])[0] > avail or \
        PDF._row_layout(pg, rows[1], PDF.MATH_SIZES[-1], avail) is None
    size, lays = PDF.math_size(pg, rows, avail)
    assert size == PDF.MATH_SIZES[0]
    assert lays[0] is not None and lays[1] is None
    w, h, _ = PDF._plain_rows(pg, rows[1], avail)
    assert h >= 2 * PDF._lh(7.5)                          # wrapped over lines, not shrunk
    for line in PDF.wrap(rows[1]["lhs"] + " = " + rows[1]["plain"], avail, 7.5):
        assert PDF.text_width(line, 7.5) <= avail + 1e-6


def test_matrix_rows_shrink_together():
    """A matrix too wide at 9 pt is set at the largest size at which it fits."""
    pg, pdf = _pager()
    M = [[1.234567e-5 * (k + 1) * (-1) ** k for k in range(7)]]
    block = MF.numeric_matrix_block("m", "X", M)
    size, (lay,) = PDF.math_size(pg, block["pdf"], PDF.WIDTH - 0.3)
    assert lay is not None and lay[0] <= PDF.WIDTH - 0.3
    assert size < PDF.MATH_SIZES[0]
    bigger = PDF.MATH_SIZES[PDF.MATH_SIZES.index(size) - 1]
    assert PDF._formula_layout(pg, block["pdf"][0], bigger)[0] > PDF.WIDTH - 0.3


def test_wide_records_are_turned_narrow_ones_not():
    from lpvcert.report import doc as D
    fields = ["N"] + [f"field_{k}" for k in range(14)]
    recs = [{f: (n if f == "N" else n * 10 + k) for k, f in enumerate(fields)} for n in range(1, 8)]
    t = D.records(recs, "scan")
    assert t["cls"] == "turned" and t["header"] == ["N"] + [str(n) for n in range(1, 8)]
    assert [r[0] for r in t["rows"]] == fields[1:]
    assert t["rows"][2] == ["field_2"] + [str(n * 10 + 3) for n in range(1, 8)]     # field_2 is column 3
    few = D.records([{"pass": k, "volume": 0.5 * k} for k in range(5)], "passes")
    assert few["cls"] == "" and few["header"] == ["pass", "volume"] and len(few["rows"]) == 5


def test_a_tall_math_block_continues_on_the_next_page(monkeypatch):
    """40 definitions after half a page of text: the block starts on page 1 (no half-empty
    page), continues on page 2 in a box of its own, and every row is drawn once."""
    from lpvcert.report import doc as D
    boxes, texts = [], []
    real_box, real_text = PDF.Pager.box, PDF.Pager.text
    monkeypatch.setattr(PDF.Pager, "box", lambda self, h, f, e: (boxes.append((self.pages, self.y, h)),
                                                                 real_box(self, h, f, e))[1])
    monkeypatch.setattr(PDF.Pager, "text", lambda self, s, *a, **k: (texts.append((s, self.pages)),
                                                                     real_text(self, s, *a, **k))[1])
    x = sp.symbols("x1:41")
    block = MF.equations_block("definitions", [(f"zdef{k}", xi + 1) for k, xi in enumerate(x)])
    doc = {"title": "t", "subtitle": "s", "status": "sampled", "sections": [
        {"id": "a", "title": "A", "blocks": [D.text("word " * 600), block]}]}
    PDF.render_pdf(doc, io.BytesIO())
    pages = sorted({p for p, _, _ in boxes})
    assert pages == [1, 2], boxes
    for page, y, h in boxes:
        assert y + h <= PDF.PAGE_H - PDF.BOTTOM + 1e-9
    drawn = [s for s, _ in texts if s.startswith("zdef")]
    assert sorted(drawn) == sorted(f"zdef{k} = " for k in range(40))
