"""Readable mathematics of a model: sympy matrices as MathML (for HTML), unicode pretty text
(for PDF and as a fallback) and LaTeX (for copying).

A "math" block is plain data: {"kind": "math", "label", "mathml", "text", "latex"}.
"""
from __future__ import annotations

import html
import re

import numpy as np
import sympy as sp

from ..model.expr import parse_expression

GREEK = {"alpha": "α", "beta": "β", "gamma": "γ", "delta": "δ", "epsilon": "ε", "zeta": "ζ",
         "eta": "η", "theta": "θ", "iota": "ι", "kappa": "κ", "lambda": "λ", "mu": "μ", "nu": "ν",
         "xi": "ξ", "pi": "π", "rho": "ρ", "sigma": "σ", "tau": "τ", "upsilon": "υ", "phi": "φ",
         "chi": "χ", "psi": "ψ", "omega": "ω", "Gamma": "Γ", "Delta": "Δ", "Theta": "Θ",
         "Lambda": "Λ", "Xi": "Ξ", "Pi": "Π", "Sigma": "Σ", "Phi": "Φ", "Psi": "Ψ", "Omega": "Ω"}
_NAME = re.compile(r"([A-Za-z]+?)(\d*)(ddot|dot)?")
_DOTS = {"dot": "\u0307", "ddot": "\u0308"}
_SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")


def display_name(name):
    """theta1dot -> θ̇_1, rho2 -> ρ_2, Mi11 -> Mi_11 (sympy splits on '_' into a subscript)."""
    m = _NAME.fullmatch(name)
    if not m:
        return name
    base, digits, dots = m.groups()
    base = GREEK.get(base, base) + _DOTS.get(dots or "", "")
    return base + ("_" + digits if digits else "")


def plain_name(name):
    """A model name as unicode for running text: Greek letters, dots, subscript digits.

    Parameters
    ----------
    name : str
        A state, input, output or parameter name such as ``theta1dot`` or ``rho2``; a name
        that is not letters, digits and an optional ``dot``/``ddot`` suffix (e.g. ``x_a``)
        is returned as it is.

    Returns
    -------
    str
        The display text.

    Examples
    --------
    >>> from lpvcert.report.mathfmt import plain_name
    >>> plain_name("theta1dot"), plain_name("rho2"), plain_name("Mi11"), plain_name("x_a")
    ('θ̇₁', 'ρ₂', 'Mi₁₁', 'x_a')
    """
    shown = display_name(name)
    if "_" in shown:
        base, sub = shown.split("_", 1)
        return base + (sub.translate(_SUB) if sub.isdigit() else "_" + sub)
    return shown


def _pretty_symbols(expr):
    subs = {s: sp.Symbol(display_name(s.name)) for s in expr.free_symbols if isinstance(s, sp.Symbol)}
    return expr.xreplace(subs)


def _plain_symbols(expr):
    """Symbols renamed for running text: theta1dot -> θ̇₁ (subscript digits, no underscore)."""
    subs = {s: sp.Symbol(plain_name(s.name)) for s in expr.free_symbols if isinstance(s, sp.Symbol)}
    return expr.xreplace(subs)


def round_floats(expr, digits=4):
    """Round every floating-point number of a sympy expression to `digits` significant digits.

    Parameters
    ----------
    expr : sympy.Basic
        The expression or matrix (integers and rationals are left exact).
    digits : int, optional
        Significant digits (4 by default).

    Returns
    -------
    sympy.Basic
        A new expression of the same structure.

    Examples
    --------
    >>> import sympy as sp
    >>> from lpvcert.report.mathfmt import round_floats
    >>> round_floats(sp.Float(0.123456789) * sp.Symbol("x"))
    0.1235*x
    """
    return expr.xreplace({f: sp.Float(f, digits) for f in expr.atoms(sp.Float)})


_FLOAT = re.compile(r"(?<![\w.])\d+\.\d+(?:e[-+]?\d+)?(?![\w.])")
_SUP = str.maketrans("-+0123456789", "⁻⁺⁰¹²³⁴⁵⁶⁷⁸⁹")


def people_number(v, digits=4):
    """4 significant digits, trailing zeros dropped, 2.2·10⁻⁵ outside [1e-3, 1e4)."""
    v = float(v)
    if v == 0 or not np.isfinite(v):
        return str(v) if v else "0"
    if 1e-3 <= abs(v) < 1e4:
        out = f"{v:.{digits}g}"
        return out
    m, e = f"{v:.{digits - 1}e}".split("e")
    m = m.rstrip("0").rstrip(".") if "." in m else m
    return f"{m}·10{str(int(e)).translate(_SUP)}"


def people_text(text, digits=4):
    """Every decimal literal of a printed expression (0.00130000000000000, 2.200e-5) as
    people_number (0.0013, 2.2·10⁻⁵)."""
    return _FLOAT.sub(lambda m: people_number(float(m.group(0)), digits), str(text))


def latex_name(name):
    """theta1dot -> \\dot{\\theta}_{1}: a symbol name as matplotlib mathtext."""
    m = _NAME.fullmatch(name)
    if not m:
        return name.replace("_", r"\_")
    base, digits, dots = m.groups()
    b = ("\\" + base) if base in GREEK else (base if len(base) == 1 else r"\mathrm{" + base + "}")
    if dots:
        b = r"\%s{%s}" % (dots, b)
    return b + ("_{" + digits + "}" if digits else "")


def mathtext_of(expr, digits=4):
    """An expression as matplotlib mathtext (for the PDF), numbers to `digits` digits."""
    e = round_floats(sp.sympify(expr), digits)
    names = {s: latex_name(s.name) for s in e.free_symbols if isinstance(s, sp.Symbol)}
    return sp.latex(e, symbol_names=names, mul_symbol="dot")


def pdf_rows(lhs, expr, digits=4):
    """The PDF's layout of `lhs = expr`: a matrix as rows of cells, otherwise one expression;
    each with a plain-text fallback for what mathtext cannot draw."""
    e = sp.sympify(expr)
    if isinstance(e, sp.MatrixBase):
        cells = [[mathtext_of(e[i, j], digits) for j in range(e.cols)] for i in range(e.rows)]
        plain = [[_plain(_plain_symbols(round_floats(e[i, j], digits))) for j in range(e.cols)]
                 for i in range(e.rows)]
        return {"lhs": lhs, "matrix": cells, "plain": plain}
    return {"lhs": lhs, "expr": mathtext_of(e, digits),
            "plain": _plain(_plain_symbols(round_floats(e, digits)))}


_COMBINING = re.compile(r"<mi>([^<]*?)&#(775|776);</mi>")


def _mathml(expr):
    """Presentation MathML; a combining dot (θ̇) becomes an accent that browsers draw."""
    out = sp.mathml(expr, printer="presentation")
    return _COMBINING.sub(lambda m: f'<mover accent="true"><mi>{m.group(1)}</mi><mo>{"˙" if m.group(2) == "775" else "¨"}</mo></mover>', out)


def number_mathml(v, digits=4):
    """A number as MathML: 1.617·10⁵ as <mn>1.617</mn><mo>·</mo><msup>10 5</msup>."""
    if v == 0:
        return "<mn>0</mn>"
    if v == int(v) and abs(v) < 1e6:
        s = str(int(v))
    elif 1e-3 <= abs(v) < 1e4:
        s = f"{v:.{digits}g}"
    else:
        m, e = f"{v:.{digits - 1}e}".split("e")
        m = m.rstrip("0").rstrip(".")
        sign = "<mo>−</mo>" if m.startswith("-") else ""
        return (f"<mrow>{sign}<mn>{m.lstrip('-')}</mn><mo>·</mo><msup><mn>10</mn><mn>{int(e)}</mn></msup></mrow>")
    return ("<mrow><mo>−</mo><mn>" + s[1:] + "</mn></mrow>") if s.startswith("-") else f"<mn>{s}</mn>"


def number_text(v, digits=4):
    if v == int(v) and abs(v) < 1e6:
        return str(int(v))
    return people_number(v, digits)


def _num_mathtext(v, digits=4):
    if v == int(v) and abs(v) < 1e6:
        return str(int(v))
    if v == 0 or 1e-3 <= abs(v) < 1e4:
        return f"{v:.{digits}g}"
    m, e = f"{v:.{digits - 1}e}".split("e")
    m = m.rstrip("0").rstrip(".")
    return rf"{m} \cdot 10^{{{int(e)}}}"


def basis_text(s):
    """A basis function string of a certificate as one line of text for people.

    Parameters
    ----------
    s : str
        The basis function as stored, e.g. ``"0.95492965855137192*rho1"``; a string sympy
        cannot parse is returned with its decimal numbers shortened only.

    Returns
    -------
    str
        The text: numbers to 4 digits, names by :func:`plain_name`, products as ``·``.

    Examples
    --------
    >>> from lpvcert.report.mathfmt import basis_text
    >>> basis_text("0.95492965855137192*rho1"), basis_text("1")
    ('0.9549·ρ₁', '1')
    """
    try:
        e = sp.sympify(s)
    except (sp.SympifyError, TypeError, SyntaxError):
        return people_text(s)
    if isinstance(e, sp.Symbol):
        return plain_name(e.name)
    subs = {v: sp.Symbol(plain_name(v.name)) for v in e.free_symbols}
    return _plain(round_floats(e.xreplace(subs), 4))


_POWER = re.compile(r"\*\*(\(-?\d+\)|-?\d+)")


def _plain(expr):
    """An expression as one line of text for people: numbers to 4 digits, integer powers as
    superscripts (θ₁², x⁻¹), products as ·, and the minus sign − (U+2212).

    Parameters
    ----------
    expr : sympy.Expr
        The expression.

    Returns
    -------
    str
        The text.
    """
    text = _POWER.sub(lambda m: m.group(1).strip("()").translate(_SUP), sp.sstr(expr))
    text = people_text(text).replace("**", "^").replace("*", "·")
    return re.sub(r"(^|[\s(\[,])-", lambda m: m.group(1) + "−", text)


def numeric_matrix_block(label, lhs, M, digits=4):
    """A math block showing a numeric matrix ``lhs = [...]``, each entry to `digits` digits.

    Parameters
    ----------
    label : str
        The caption shown above the equation.
    lhs : str
        The left-hand side as display text, e.g. ``"P"`` or ``"F(ρ₀)"``.
    M : array_like, shape (r, c) or (c,) or ()
        The matrix (a vector or a scalar is shown as one row); finite entries expected.
    digits : int, optional
        Significant digits (integers below 10⁶ are written in full).

    Returns
    -------
    dict
        ``{"kind": "math", "label", "mathml", "text", "latex", "pdf"}``: presentation MathML
        for HTML, a right-aligned plain-text matrix, LaTeX, and the PDF's cell layout.

    Examples
    --------
    >>> from lpvcert.report.mathfmt import numeric_matrix_block
    >>> b = numeric_matrix_block("Terminal weight", "P", [[1, 0.5], [1e-5, 2]])
    >>> print(b["text"])
    P = [     1     0.5]
        [1·10⁻⁵       2]
    """
    M = np.atleast_2d(np.asarray(M, float))
    rows = "".join("<mtr>" + "".join(f"<mtd>{number_mathml(v, digits)}</mtd>" for v in row) + "</mtr>" for row in M)
    mathml = (f'<math display="block"><mrow><mi>{html.escape(lhs)}</mi><mo>=</mo><mrow><mo>[</mo>'
              f'<mtable columnalign="right">{rows}</mtable><mo>]</mo></mrow></mrow></math>')
    cells = [[number_text(v, digits) for v in row] for row in M]
    pdf = [{"lhs": lhs, "matrix": [[_num_mathtext(v, digits) for v in row] for row in M],
            "plain": [[number_text(v, digits) for v in row] for row in M]}]
    w = max(len(c) for r in cells for c in r)
    lines = ["[" + "  ".join(c.rjust(w) for c in r) + "]" for r in cells]
    text = _prefix("\n".join(lines), f"{lhs} = ")
    latex = f"{lhs} = " + r"\begin{bmatrix}" + r" \\ ".join(" & ".join(r) for r in cells) + r"\end{bmatrix}"
    return {"kind": "math", "label": label, "mathml": mathml, "text": text, "latex": latex, "pdf": pdf}


def math_block(label, lhs, expr, digits=4):
    """A math block showing the equation ``lhs = expr`` with names in their display form.

    Parameters
    ----------
    label : str
        The caption shown above the equation.
    lhs : str
        The left-hand side as display text (e.g. ``"A(ρ)"``); empty for the expression alone.
    expr : sympy.Basic or str
        The right-hand side: an expression or a matrix (anything :func:`sympy.sympify`
        takes).
    digits : int, optional
        Significant digits of its floating-point numbers (4 by default).

    Returns
    -------
    dict
        ``{"kind": "math", "label", "mathml", "text", "latex", "pdf"}``: presentation MathML
        for HTML, a unicode pretty print, LaTeX, and the PDF's layout.

    Raises
    ------
    sympy.SympifyError
        `expr` is a string sympy cannot parse.

    Examples
    --------
    >>> import sympy as sp
    >>> from lpvcert.report.mathfmt import math_block
    >>> b = math_block("System matrix", "A(ρ)", sp.Matrix([[1, sp.Symbol("rho1")]]))
    >>> print(b["text"])
    A(ρ) = [1  ρ₁]
    """
    pdf = [pdf_rows(lhs, expr, digits)]
    e = _pretty_symbols(sp.sympify(expr))
    if digits:
        e = round_floats(e, digits)
    lhs_ml = f"<mi>{html.escape(lhs)}</mi>" if lhs else ""
    eq = "<mo>=</mo>" if lhs else ""
    mathml = f'<math display="block"><mrow>{lhs_ml}{eq}{_mathml(e)}</mrow></math>'
    text = people_text(sp.pretty(e, use_unicode=True, wrap_line=False))
    if lhs:
        text = _prefix(text, f"{lhs} = ")
    return {"kind": "math", "label": label, "mathml": mathml, "text": text,
            "latex": (f"{lhs} = " if lhs else "") + sp.latex(e), "pdf": pdf}


def _prefix(text, prefix):
    """Put `prefix` in front of a multi-line pretty block, on its middle line."""
    lines = text.split("\n")
    mid = (len(lines) - 1) // 2
    pad = " " * len(prefix)
    return "\n".join((prefix if i == mid else pad) + ln for i, ln in enumerate(lines))


def equations_block(label, lines, digits=4):
    """A math block of several short equations, one ``lhs = expr`` per row, aligned on ``=``.

    Parameters
    ----------
    label : str
        The caption shown above the equations.
    lines : iterable of (str, sympy.Basic)
        The (left-hand side as display text, expression) pairs.
    digits : int, optional
        Significant digits of the floating-point numbers.

    Returns
    -------
    dict
        ``{"kind": "math", "label", "mathml", "text", "latex", "pdf"}`` (one MathML table,
        the texts one under the other, the LaTeX rows joined by line breaks).

    Examples
    --------
    >>> import sympy as sp
    >>> from lpvcert.report.mathfmt import equations_block
    >>> print(equations_block("Definitions", [("a", sp.Symbol("x") + 1), ("b", 0.5)])["text"])
    a = x + 1
    b = 0.5
    """
    rows, texts, latex, pdf = [], [], [], []
    for lhs, expr in lines:
        pdf.append(pdf_rows(lhs, expr, digits))
        e = round_floats(_pretty_symbols(sp.sympify(expr)), digits)
        rows.append(f"<mtr><mtd><mi>{html.escape(lhs)}</mi></mtd><mtd><mo>=</mo></mtd>"
                    f"<mtd>{_mathml(e)}</mtd></mtr>")
        texts.append(_prefix(people_text(sp.pretty(e, use_unicode=True, wrap_line=False)), f"{lhs} = "))
        latex.append(f"{lhs} = {sp.latex(e)}")
    mathml = f'<math display="block"><mtable columnalign="right center left">{"".join(rows)}</mtable></math>'
    return {"kind": "math", "label": label, "mathml": mathml, "text": "\n".join(texts),
            "latex": r" \\ ".join(latex), "pdf": pdf}


def text_math(label, mathml_inner, text):
    """A math block of a hand-written equation: its MathML inner markup and its plain text.

    Parameters
    ----------
    label : str
        The caption shown above the equation.
    mathml_inner : str
        The presentation MathML inside ``<math display="block">`` (trusted markup: not
        escaped).
    text : str
        Its plain-text form (the PDF and the HTML's text disclosure).

    Returns
    -------
    dict
        ``{"kind": "math", "label", "mathml", "text", "latex": ""}`` (no LaTeX; no PDF
        layout, so the PDF sets `text`).
    """
    return {"kind": "math", "label": label, "mathml": f'<math display="block">{mathml_inner}</math>',
            "text": text, "latex": ""}


# ---------------------------------------------------------------- the model as written
def written_names(spec):
    """Names usable in the spec's matrices: parameters (and outputs/inputs for IO models) and
    the definitions, all kept as plain symbols (not expanded)."""
    names = {}
    for key in ("parameters", "states", "inputs", "outputs"):
        for n in spec.get(key, []) or []:
            names[n] = sp.Symbol(n)
    for n in (spec.get("definitions") or {}):
        names[n] = sp.Symbol(n)
    return names


def _identifiers(texts):
    import ast
    out = set()
    for t in texts:
        if isinstance(t, str):
            try:
                out |= {n.id for n in ast.walk(ast.parse(t.strip(), mode="eval")) if isinstance(n, ast.Name)}
            except SyntaxError:
                pass
    return out


def written_matrix(spec, key):
    """The matrix `key` of a model file as written, with its definitions kept as symbols.

    Other names a model type allows there (e.g. ``Ts``) become symbols too; functions and
    constants of the model language (``cos``, ``pi``, ...) keep their meaning.

    Parameters
    ----------
    spec : dict
        The model file's data (``parameters``, ``states``, ``inputs``, ``outputs``,
        ``definitions``, ``matrices``).
    key : str
        The matrix's name in ``spec["matrices"]``, e.g. ``"A"``.

    Returns
    -------
    sympy.Matrix
        The matrix of parsed expressions.

    Raises
    ------
    KeyError
        The spec has no matrices or no matrix `key`.
    lpvcert.model.ExpressionError
        An entry that is not a valid expression.

    Examples
    --------
    >>> from lpvcert.report.mathfmt import written_matrix
    >>> spec = {"parameters": ["rho1"], "definitions": {"c": "cos(rho1)"},
    ...         "matrices": {"A": [["1", "c*Ts"], ["0", "rho1"]]}}
    >>> written_matrix(spec, "A")
    Matrix([
    [1, Ts*c],
    [0, rho1]])
    """
    from ..model.expr import CONSTANTS, FUNCTIONS
    rows = spec["matrices"][key]
    names = written_names(spec)
    for n in _identifiers(e for row in rows for e in row) - set(names) - set(FUNCTIONS) - set(CONSTANTS):
        names[n] = sp.Symbol(n)
    return sp.Matrix([[parse_expression(e, names, f"matrices.{key}") for e in row] for row in rows])


def written_definitions(spec):
    """The definitions of a model file as written: (display name, expression) pairs.

    Parameters
    ----------
    spec : dict
        The model file's data; its ``definitions`` maps names to expression strings, which
        may use the parameters, the states, inputs, outputs and the other definitions (kept
        as symbols, not expanded).

    Returns
    -------
    list of (str, sympy.Expr)
        One pair per definition in file order, the name through :func:`plain_name`; empty
        without definitions.

    Raises
    ------
    lpvcert.model.ExpressionError
        A definition that is not a valid expression.

    Examples
    --------
    >>> from lpvcert.report.mathfmt import written_definitions
    >>> written_definitions({"parameters": ["rho1"], "definitions": {"c1": "cos(rho1)"}})
    [('c₁', cos(rho1))]
    """
    from ..model.expr import CONSTANTS, FUNCTIONS
    names = written_names(spec)
    for n in _identifiers((spec.get("definitions") or {}).values()) - set(names) - set(FUNCTIONS) - set(CONSTANTS):
        names[n] = sp.Symbol(n)
    out = []
    for k, v in (spec.get("definitions") or {}).items():
        out.append((plain_name(k), parse_expression(v, names, f"definitions.{k}")))
    return out
