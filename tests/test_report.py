"""lpvcert report: content, figure geometry, HTML self-containment, PDF, command line."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

from lpvcert import certificate as C
from lpvcert import methods
from lpvcert import report
from lpvcert.cli import main
from lpvcert.report import figures as FG
from lpvcert.report import ingredients as ingr
from lpvcert.report import margins as MG
from lpvcert.report import mathfmt, pdf  # noqa: F401  (report.pdf, report.mathfmt)

try:
    from . import test_report_data as data
except ImportError:  # tests/ is not a package: rootdir-relative import
    import test_report_data as data


@pytest.fixture
def c31(tmp_path):
    cert, model, alpha = data.lti_certificate("corollary-3.1")
    path = tmp_path / "c31.json"
    C.write(path, cert)
    return path, cert, model, alpha


def figures_named(doc):
    return {b["name"]: b["figure"] for s in doc["sections"] for b in s["blocks"] if b["kind"] == "figure"}


def build(path, runs=()):
    cert, model = C.read_dict(path)
    return report.build(cert, model, runs, cert_path=str(path), cert_sha=C.file_sha256(path))


def ellipse_lines(fig):
    return [ln for ax in fig.axes for ln in ax.lines if (ln.get_gid() or "").startswith("ellipse:")]


# ---------------------------------------------------------------- geometry
def test_projection_extent_is_sqrt_alpha_Y_jj(c31):
    path, cert, model, alpha = c31
    doc = build(path)
    try:
        fig = figures_named(doc)["terminal-sets"]
        Y = np.array(cert["result"]["Y"]["coefficients"][0])
        lines = ellipse_lines(fig)
        assert lines
        for ln in lines:
            _, k, i, j = ln.get_gid().split(":")
            x, y = ln.get_xdata(), ln.get_ydata()
            for coord, axis in ((x, int(i)), (y, int(j))):
                half = (coord.max() - coord.min()) / 2
                assert half == pytest.approx(np.sqrt(alpha * Y[axis, axis]), rel=1e-4)
    finally:
        report.close(doc)


def test_projection_matches_sampled_ellipsoid():
    """The projection of {x : x' E^-1 x <= 1} on (i, j) has shape E[(i,j),(i,j)]: its support
    function equals the maximum of c'x over points of the 4-D ellipsoid."""
    rng = np.random.default_rng(1)
    A = rng.normal(size=(4, 4))
    E = A @ A.T + 0.1 * np.eye(4)
    S = ingr.projection(E, 1, 3)
    L = np.linalg.cholesky(E)
    z = rng.normal(size=(20000, 4))
    pts = (L @ (z / np.linalg.norm(z, axis=1, keepdims=True)).T).T      # boundary of the 4-D set
    for th in np.linspace(0, np.pi, 7):
        c = np.array([np.cos(th), np.sin(th)])
        support = np.sqrt(c @ S @ c)
        assert (pts[:, [1, 3]] @ c).max() == pytest.approx(support, rel=2e-2)
        curve = ingr.ellipse_points(S)
        assert (curve @ c).max() == pytest.approx(support, rel=1e-3)


def test_parameter_dependent_family_drawn_at_each_rho():
    cert, model, alpha = data.affine_certificate()
    ing = ingr.Ingredients(cert, model.parameters)
    fam = ingr.family_points(model)
    fig = FG.terminal_sets(ing, ["x1", "x2"], {0: 0.2, 1: 0.2}, fam, [str(p) for p in fam], [(0, 1)])
    lines = ellipse_lines(fig)
    assert len(lines) == len(fam)
    Y0 = np.array(cert["result"]["Y"]["coefficients"][0])
    for ln, rho in zip(lines, fam):
        E = alpha * Y0 * (1 + 0.2 * 5 * rho[0])          # Y(rho) = Y0 + 5 rho1 * 0.2 Y0
        assert (ln.get_xdata().max() - ln.get_xdata().min()) / 2 == pytest.approx(np.sqrt(E[0, 0]), rel=1e-4)
    import matplotlib.pyplot as plt
    plt.close(fig)


def test_admissible_set_lines_at_xbar(c31):
    path, cert, model, alpha = c31
    doc = build(path)
    try:
        fig = figures_named(doc)["terminal-sets"]
        bounds = [ln for ax in fig.axes for ln in ax.lines if (ln.get_gid() or "").startswith("bound:")]
        xs = sorted({abs(float(v)) for ln in bounds for v in np.r_[ln.get_xdata(), ln.get_ydata()]
                     if abs(float(v)) > 0.01 and abs(float(v)) < 1})
        assert xs == [pytest.approx(0.2)]
    finally:
        report.close(doc)


# ---------------------------------------------------------------- margins
def test_margins_agree_with_the_verifier(tmp_path):
    """The report's own numpy margins reproduce lpvcert.verify's minima on its grid."""
    verify = pytest.importorskip("lpvcert.verify.terminal_ss")
    cert, model, _ = data.lti_certificate("corollary-3.1")
    rep = verify.verify(cert, model, grid=7, closed_loop=False)
    ing = ingr.Ingredients(cert, model.parameters)
    from lpvcert.params import grid, param_box
    m = MG.state_space_margins(cert, model, ing, grid(param_box(model), 7))
    for mine, theirs in (("decrease", "decrease"), ("invariance", "invariance"), ("input", "input_bound"),
                         ("state", "state_bound")):
        assert m[mine].min() == pytest.approx(rep["conditions"][theirs]["min_margin"], rel=1e-6, abs=1e-9)


def test_margin_map_marks_the_binding_point():
    cert, model, _ = data.lti_certificate("corollary-3.1")
    ing = ingr.Ingredients(cert, model.parameters)
    box, pts = ingr.report_grid(model, per_axis=9)
    m = MG.state_space_margins(cert, model, ing, pts)
    fig = FG.margin_maps(m, ["rho1", "rho2"])
    worst, where = fig.lpvcert["worst"]["decrease"]
    assert worst == pytest.approx(m["decrease"].min())
    assert where == pts[np.argmin(m["decrease"])].tolist()
    import matplotlib.pyplot as plt
    plt.close(fig)


# ---------------------------------------------------------------- content
@pytest.mark.parametrize("method", ["corollary-3.1", "theorem-3.2"])
def test_html_has_every_part(tmp_path, method):
    cert, model, alpha = data.lti_certificate(method)
    cert["result"]["future_field"] = {"a": 1, "b": [1.0, 2.0]}          # unknown fields render too
    path = tmp_path / "c.json"
    C.write(path, cert)
    run = tmp_path / "run.json"
    C.atomic_write_json(run, data.run_file(model, cert))
    out, verdict = report.make_with_verdict(path, runs=[run], fmt="html", out=tmp_path / "r.html")
    html = open(out).read()
    # the headline is today's verdict, computed independently here
    today = methods.verify_file(path, prove=True).status
    assert verdict.status == today and report.HEADLINES[today] in html
    for part in ("Verdict", "Model", "Parameter box P", "Method and settings",
                 "Results", "eigenvalues of P", "condition of P", "terminal-region volume", "Verification",
                 "where it binds", "Rate-consistency", "Provenance", "sha256", "Closed loop", "future_field",
                 "<math", "mtable"):
        assert part in html, part
    figs = re.findall(r'<figure id="fig-[^"]*"><svg ', html)
    assert len(figs) >= 5                       # sets, maps, states, inputs, prediction (vector)
    assert "<img" not in html
    if method == "corollary-3.1":
        assert "α (terminal level)" in html
    else:
        assert "xᵀZ(ρ)⁻¹x ≤ 1" in html


def test_html_is_self_contained(c31, tmp_path):
    path, *_ = c31
    html = open(report.make(path, out=tmp_path / "r.html")).read()
    assert "<script" not in html.lower()
    assert not re.search(r'(src|href)\s*=\s*"(?!data:|#)', html)       # only data: URIs and anchors
    assert "http://" not in html and "https://" not in html
    assert "@import" not in html
    assert not re.search(r"url\((?!#[A-Za-z0-9_-]+\))", html)             # only the svg's own clip paths
    assert "<svg " in html and "<foreignObject" not in html
    assert 'name="viewport"' in html and "@media print" in html
    assert "Content-Security-Policy" in html


def test_failed_certificate_says_so(tmp_path):
    cert, model, _ = data.lti_certificate(status="proven")        # the file claims proven ...
    cert["result"]["alpha"] *= 100.0                                # ... but the set is 10x too wide
    path = tmp_path / "bad.json"
    C.write(path, cert)
    html = open(report.make(path, out=tmp_path / "bad.html")).read()
    assert "NOT certified" in html and "input_bound" in html
    assert 'class="verdict bad"' in html


def test_report_grid_disagreement_is_flagged(c31):
    """The LQR ingredients at rho = 0 do not decrease V everywhere in the box: the report's own
    denser check must say so even though the (hand-made) verification says verified."""
    path, *_ = c31
    doc = build(path)
    try:
        notes = [b["text"] for s in doc["sections"] for b in s["blocks"] if b["kind"] == "note"]
        assert any("disagrees" in t and "decrease" in t for t in notes)
    finally:
        report.close(doc)


def test_pdf_is_written(c31, tmp_path):
    path, *_ = c31
    out = report.make(path, fmt="pdf", out=tmp_path / "r.pdf")
    blob = open(out, "rb").read()
    assert blob.startswith(b"%PDF") and len(blob) > 20000


# ---------------------------------------------------------------- command line
def test_cli_writes_html_and_pdf(c31, tmp_path, capsys):
    path, *_ = c31
    expect = 0 if methods.verify_file(path).status == "proven" else 1     # exit 1: not proven today
    assert main(["report", str(path), "--out", str(tmp_path / "a.html")]) == expect
    assert (tmp_path / "a.html").read_text().startswith("<!DOCTYPE html>")
    assert main(["report", str(path), "--out", str(tmp_path / "a.pdf"), "--json"]) == expect
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["format"] == "pdf" and out["status"] == methods.verify_file(path).status
    assert (tmp_path / "a.pdf").read_bytes().startswith(b"%PDF")
    assert main(["report", str(path)]) == expect                              # default: beside the cert
    assert path.with_suffix(".html").exists()


@pytest.mark.parametrize("argv, message", [
    (["--run", "missing.json"], "missing.json: no such file"),
    (["--out", "x.pdf", "--format", "html"], "does not match"),
    (["--grid", "1"], "--grid"),
])
def test_cli_bad_input(c31, tmp_path, capsys, argv, message, monkeypatch):
    path, *_ = c31
    monkeypatch.chdir(tmp_path)
    assert main(["report", str(path)] + argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_cli_bad_certificate_and_run(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    assert main(["report", str(bad)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    cert, model, _ = data.lti_certificate()
    good = tmp_path / "good.json"
    C.write(good, cert)
    run = tmp_path / "run.json"
    run.write_text(json.dumps({"schema": "something-else"}))
    assert main(["report", str(good), "--run", str(run)]) == 2
    assert "schema" in capsys.readouterr().err
    assert not (tmp_path / "good.html").exists()


# ---------------------------------------------------------------- other certificate kinds
def test_theorem_7_1_region_and_scan(tmp_path):
    cert, model, P, level = data.dissipation_certificate()
    path = tmp_path / "t71.json"
    C.write(path, cert)
    doc = build(path)
    try:
        figs = figures_named(doc)
        region = figs["region"]
        (ln,) = ellipse_lines(region)
        Pi = np.linalg.inv(P)
        for coord, j in ((ln.get_xdata(), 0), (ln.get_ydata(), 1)):
            assert (coord.max() - coord.min()) / 2 == pytest.approx(np.sqrt(level * Pi[j, j]), rel=1e-4)
        scan = figs["horizon-scan"].lpvcert["certificate"]
        assert scan["N"].tolist() == [1, 2, 3, 4] and scan["feasible"].tolist() == [False, False, False, True]
        html = report.html.render(doc)
        assert "without terminal constraints" in html and "N = 4" in html
    finally:
        report.close(doc)


@pytest.mark.parametrize("method", ["theorem-5.1", "theorem-5.1-tracking"])
def test_input_output_certificates(tmp_path, method):
    cert, model, alpha = data.io_certificate(method)
    path = tmp_path / "io.json"
    C.write(path, cert)
    doc = build(path)
    try:
        figs = figures_named(doc)
        Y = np.array(cert["result"]["Y"]["coefficients"][0])
        for ln in ellipse_lines(figs["terminal-sets"]):
            _, _, i, j = ln.get_gid().split(":")
            half = (ln.get_xdata().max() - ln.get_xdata().min()) / 2
            assert half == pytest.approx(np.sqrt(alpha * Y[int(i), int(i)]), rel=1e-4)
        assert "margin-maps" in figs
        if method == "theorem-5.1-tracking":
            tr = figs["translated-sets"].lpvcert
            assert len(tr["centers"]) == 5
            for ln, c in zip(ellipse_lines(figs["translated-sets"]), tr["centers"]):
                assert (ln.get_xdata().max() + ln.get_xdata().min()) / 2 == pytest.approx(c[0], abs=1e-9)
        html = report.html.render(doc)
        assert "θ₁(k−1)" in html and "Admissible set points R" in html
    finally:
        report.close(doc)


# ---------------------------------------------------------------- figures (issue 15)
def axes_with_ellipses(fig):
    return [ax for ax in fig.axes if any((ln.get_gid() or "").startswith("ellipse:") for ln in ax.lines)]


def test_constant_certificate_has_no_uniform_bound_maps(c31):
    """Constant F and Z: the input- and state-bound margins are one number; no blank blocks,
    the caption states their value instead."""
    path, cert, model, alpha = c31
    doc = build(path)
    try:
        figs = figures_named(doc)
        kinds = figs["margin-maps"].lpvcert["kinds"]
        assert "input" not in kinds and "state" not in kinds and "decrease" in kinds
        for kind in kinds:
            assert not FG.is_uniform(MG.state_space_margins(
                cert, model, ingr.Ingredients(cert, model.parameters),
                ingr.report_grid(model, budget=1681)[1])[kind])
        cap = [b["caption"] for s in doc["sections"] for b in s["blocks"] if b.get("name") == "margin-maps"][0]
        assert "Not drawn" in cap and "input-bound margin" in cap and "constant ingredients" in cap
    finally:
        report.close(doc)


def test_parameter_dependent_certificate_keeps_its_bound_maps():
    cert, model, alpha = data.affine_certificate()
    ing = ingr.Ingredients(cert, model.parameters)
    m = MG.state_space_margins(cert, model, ing, ingr.report_grid(model, per_axis=9)[1])
    fig = FG.margin_maps(m, ["rho1", "rho2"])
    assert {"input", "state"} <= set(fig.lpvcert["kinds"])
    import matplotlib.pyplot as plt
    plt.close(fig)


def test_binding_marker_inside_the_axes_at_a_corner():
    from lpvcert.params import grid, param_box
    cert, model, _ = data.lti_certificate()
    pts = grid(param_box(model), 9)
    vals = 1.0 + pts[:, 0] + pts[:, 1]                 # smallest at the corner (-0.2, -0.2)
    fig = FG.margin_maps({"points": pts, "decrease": vals}, ["rho1", "rho2"])
    ax = fig.axes[0]
    (mk,) = [ln for ln in ax.lines if ln.get_gid() == "binding"]
    x, y = mk.get_xdata()[0], mk.get_ydata()[0]
    assert (x, y) == (pytest.approx(-0.2), pytest.approx(-0.2))
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 < x - 0.04 * (x1 - x0) and y0 < y - 0.04 * (y1 - y0)       # a marker's width inside
    import matplotlib.pyplot as plt
    plt.close(fig)


@pytest.mark.parametrize("which", ["c31", "affine", "t71", "io"])
def test_every_ellipse_axis_has_equal_aspect(tmp_path, which):
    if which == "c31":
        cert, model, _ = data.lti_certificate()
    elif which == "affine":
        cert, model, _ = data.affine_certificate()
    elif which == "t71":
        cert, model, _, _ = data.dissipation_certificate()
    else:
        cert, model, _ = data.io_certificate("theorem-5.1-tracking")
    path = tmp_path / "c.json"
    C.write(path, cert)
    run = data.run_file(model, cert) if which in ("c31", "affine") else None
    doc = build(path, [dict(run, _path="run.json")] if run else [])
    try:
        checked = 0
        for name, fig in figures_named(doc).items():
            fig.canvas.draw()
            for ax in axes_with_ellipses(fig):
                assert ax.get_aspect() == 1.0, name
                (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
                bb = ax.get_window_extent()
                # one data unit is as long on screen along x as along y
                assert (bb.width / (x1 - x0)) == pytest.approx(bb.height / (y1 - y0), rel=0.02), name
                checked += 1
        assert checked >= 1
    finally:
        report.close(doc)


def io_run(model, cert, steps=60):
    """A made-up input-output run: outputs approaching a switching reference."""
    l, n, m = model.l, model.n, model.m
    r = np.array([[0.5, 0.2]] * (steps // 2) + [[-0.3, 0.4]] * (steps - steps // 2))
    y = np.zeros((steps + 1, l))
    for k in range(steps):
        y[k + 1] = y[k] + 0.2 * (r[k] - y[k])
    return {"schema": C.RUN_SCHEMA, "certificate": None, "model": {"name": model.name, "sha256": model.sha256},
            "Ts": float(model.Ts or 1.0), "t": (np.arange(steps) * float(model.Ts or 1.0)).tolist(),
            "x": np.zeros((steps + 1, n)).tolist(), "y": y.tolist(), "u": np.zeros((steps, m)).tolist(),
            "reference": {"r": r.tolist(), "applied": r.tolist()}, "flags": [""] * steps,
            "monitors": {"terminal_ok": [True] * steps}}


def test_io_report_has_output_vs_reference(tmp_path):
    cert, model, _ = data.io_certificate("theorem-5.1-tracking")
    path = tmp_path / "io.json"
    C.write(path, cert)
    run = io_run(model, cert)
    doc = build(path, [dict(run, _path="io.run.json")])
    try:
        fig = figures_named(doc)["outputs-reference"]
        for i in range(model.l):
            (yl,) = [ln for ax in fig.axes for ln in ax.lines if ln.get_gid() == f"output:0:{i}"]
            (rl,) = [ln for ax in fig.axes for ln in ax.lines if ln.get_gid() == f"reference:0:{i}"]
            assert np.allclose(yl.get_ydata(), np.asarray(run["y"])[:, i])
            assert np.allclose(rl.get_ydata(), np.asarray(run["reference"]["applied"])[:, i])
    finally:
        report.close(doc)
    cert, model, _ = data.lti_certificate()            # a state-space run has no such figure
    C.write(path, cert)
    doc = build(path, [dict(data.run_file(model, cert), _path="r.json")])
    try:
        assert "outputs-reference" not in figures_named(doc)
    finally:
        report.close(doc)


def test_theorem_7_1_closed_loop_draws_the_level_set(tmp_path):
    cert, model, P, level = data.dissipation_certificate()
    path = tmp_path / "t71.json"
    C.write(path, cert)
    x = [np.array([0.02, -0.02])]
    for _ in range(20):
        x.append(0.8 * x[-1])
    run = {"schema": C.RUN_SCHEMA, "certificate": None, "model": {"name": model.name, "sha256": model.sha256},
           "Ts": 1.0, "horizon": 4, "x": np.array(x).tolist(), "u": [[0.0]] * 20, "flags": [""] * 20,
           "predictions": {"X": [(np.array(x[1:5])).tolist()]}}
    doc = build(path, [dict(run, _path="t71.run.json")])
    try:
        figs = figures_named(doc)
        (name,) = [k for k in figs if k.startswith("prediction-")]
        fig = figs[name]
        Pi = np.linalg.inv(P)
        (ln,) = [ln for ax in fig.axes for ln in ax.lines if ln.get_gid() == "ellipse:0:0:1"]
        assert fig.lpvcert["levels"]["region"] == pytest.approx(level, rel=1e-9)
        half = (ln.get_xdata().max() - ln.get_xdata().min()) / 2
        assert half == pytest.approx(np.sqrt(level * Pi[0, 0]), rel=1e-4)
        cap = [b["caption"] for s in doc["sections"] for b in s["blocks"] if b.get("name") == name][0]
        assert "terminal set" not in cap and "level set" in cap
    finally:
        report.close(doc)


def test_pdf_text_is_typeset_for_people(tmp_path):
    """pdftotext of the PDF: numbers to 4 significant digits (no 0.500000000000000, no run of
    more than 10 digits outside the sha256 hashes), proportional text, each heading on the page
    of its first block."""
    import shutil
    import subprocess
    if shutil.which("pdftotext") is None:
        pytest.skip("pdftotext not installed (Debian package poppler-utils)")
    from lpvcert.model import load_model
    model = load_model(data.ROOT / "examples" / "adip.toml")        # definitions with long decimals
    doc = {"title": "t", "subtitle": "s", "status": "sampled", "sections": [
        {"id": "m", "title": "Model", "blocks": [
            report.mathfmt.equations_block("definitions", report.mathfmt.written_definitions(model.spec)),
            report.mathfmt.numeric_matrix_block("P", "P", [[0.5, 1 / 3], [1 / 3, 118.86123456789]]),
            report.doc.table([["b", 0.5], ["c", 2.2e-5]], header=["name", "value"])]}]}
    out = tmp_path / "t.pdf"
    report.pdf.render_pdf(doc, out)
    text = subprocess.run(["pdftotext", str(out), "-"], capture_output=True, text=True, check=True).stdout
    assert "0.500000000000000" not in text and "0.001300" not in text
    assert not re.search(r"\d{11,}", text), re.search(r"\d{11,}", text)
    assert "118.9" in text and "0.3333" in text
    for lit in re.findall(r"\d+\.\d+", text):                    # at most 4 significant digits
        assert len(lit.replace(".", "").lstrip("0")) <= 4, lit


def test_pdf_headings_stay_with_their_first_block(monkeypatch):
    """A heading near the bottom of a page moves to the next page with its first block."""
    drawn = []
    from lpvcert.report import pdf as PDF
    real = PDF.Pager.heading

    def spy(self, title):
        drawn.append((title, self.pages, self.y))
        real(self, title)
    monkeypatch.setattr(PDF.Pager, "heading", spy)
    filler = [report.doc.text("word " * 40)] * 17
    doc = {"title": "t", "subtitle": "s", "status": "ok", "sections": [
        {"id": "a", "title": "A", "blocks": filler},
        {"id": "b", "title": "B", "blocks": [report.doc.table([[str(k), "x" * 5] for k in range(12)],
                                                              header=["k", "v"], caption="twelve rows")]}]}
    import io as _io
    pages = []
    monkeypatch.setattr(PDF.Pager, "finish", lambda self, real=PDF.Pager.finish: (pages.append(self.y), real(self)))
    PDF.render_pdf(doc, _io.BytesIO())
    (b,) = [d for d in drawn if d[0] == "B"]
    assert b[2] + PDF.HEADING_H + 0.5 < PDF.PAGE_H - PDF.BOTTOM     # room for the caption and rows below it


def test_pdf_table_columns_fit_the_page():
    from lpvcert.report import pdf as PDF
    cells = [["condition", "details"], ["decrease", "points: 169; rule: margin > 0; definition: " * 4]]
    w = PDF.column_widths(cells, PDF.WIDTH, 7.5, ["bold", "normal"])
    assert sum(w) <= PDF.WIDTH + 1e-9
    assert w[0] >= PDF.text_width("condition", 7.5, "bold")           # the short column is not wrapped
    wide = [[f"column_{k}" for k in range(14)], [f"{k}.123" for k in range(14)]]
    assert PDF.column_widths(wide, PDF.WIDTH, 7.5, ["bold", "normal"]) is None or \
        sum(PDF.column_widths(wide, PDF.WIDTH, 7.5, ["bold", "normal"])) <= PDF.WIDTH + 1e-9
