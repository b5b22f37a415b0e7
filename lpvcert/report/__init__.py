"""HTML and PDF reports of certificates and their closed-loop runs.

    from lpvcert import report
    doc = report.build(cert, model, runs=[...], cert_path="certificates/x.json")
    report.write(doc, "reports/x.html")           # or .pdf / fmt="pdf"
    report.make("certificates/x.json", runs=["run.json"], fmt="html", out=None) -> (path, verdict)

``make`` verifies the certificate now (grid check and proof, ``prove=False`` for the grid
only) and reports today's verdict: the ``verification`` block stored in the file is never
restated.  A certificate that does not verify gets a report that says so in its headline.

The report is plain data (lpvcert.report.doc) rendered by lpvcert.report.html (one
self-contained file: inline CSS, figures as inline SVG (heat maps rasterized inside them), MathML
for the equations, no scripts) and lpvcert.report.pdf (matplotlib's PDF backend: typeset text
pages with each figure drawn into its page as vectors).
"""
from __future__ import annotations

import os

from .. import methods
from . import content as CT
from . import doc as D
from . import ingredients as ingr
from .runs import RunError, annotate, check_against, load_run, run_section

FORMATS = ("html", "pdf")
__all__ = ["build", "write", "make", "close", "RunError", "FORMATS", "default_out"]


def build(cert, model, runs=(), cert_path=None, cert_sha=None, grid=None, campaigns=()):
    """The report of a checked certificate (and run dicts, campaign sections) as a doc (plain data).

    Parameters
    ----------
    cert : dict
        The certificate as JSON data, its ``verification`` block today's record.
    model : StateSpaceModel or IOModel or VelocityModel
        Its model.
    runs : sequence of dict, optional
        Checked run dicts.
    cert_path : str, optional
        The certificate's path, for the provenance section.
    cert_sha : str, optional
        The SHA-256 of the certificate file.
    grid : int, optional
        Points per axis of the margin maps.
    campaigns : sequence of dict, optional
        Campaign sections (lpvcert.report.campaign.section).

    Returns
    -------
    dict
        The document: title, status, sections of blocks (text, tables, figures).
    """
    ing = ingr.Ingredients(cert, getattr(model, "parameters", []))
    box, pts = ingr.report_grid(model, per_axis=grid, budget=1681)
    ctx = CT.context_of(cert, model, ing, pts)
    margins = CT.margins_of(cert, model, ing, pts)
    runs = [annotate(dict(r), cert_sha, cert["model"]["sha256"]) for r in runs]
    method = cert["method"]
    title = CT._info(method)[0].split(" — ")[0]
    sections = [
        D.section("verdict", "Verdict", [CT.verdict(cert, model, ing, ctx)]),
        CT.model_section(model),
        CT.method_section(cert),
        CT.results_section(cert, model, ing, ctx),
        CT.verification_section(cert, margins, ctx),
    ]
    sections += CT.kind_sections(cert, model, ing, ctx, runs)
    figs = CT.certificate_figures(cert, model, ing, margins, ctx)
    if figs:
        sections.append(D.section("figures", "Figures", figs))
    rs = run_section(runs, cert, model, ing, ctx)
    if rs:
        sections.append(rs)
    sections += list(campaigns)                 # lpvcert.report.campaign.section
    sections.append(CT.provenance_section(cert, cert_path or "—", cert_sha or "—", model))
    return {"title": f"lpvcert certificate report: {model.name}", "subtitle": f"{method} ({title})",
            "status": CT.status_of(cert), "sections": [s for s in sections if s],
            "created": cert.get("created")}


def figures_of(doc):
    """The matplotlib figures of a report document, in order.

    Parameters
    ----------
    doc : dict
        What :func:`build` returns.

    Returns
    -------
    list of matplotlib.figure.Figure
        The figures.
    """
    return [b["figure"] for s in doc["sections"] for b in s["blocks"] if b.get("kind") == "figure"]


def close(doc):
    """Free the matplotlib figures of a doc.

    Parameters
    ----------
    doc : dict
        What :func:`build` returns.
    """
    import matplotlib.pyplot as plt
    for f in figures_of(doc):
        plt.close(f)


def write(doc, path, fmt=None, inputs=()):
    """Write a report document (see :func:`build`) as HTML or PDF, atomically.

    Parameters
    ----------
    doc : object
        What :func:`build` returns.
    path : str or path-like
        The output file.
    fmt : {"html", "pdf"}, optional
        The format; default from the path's extension, else html.
    inputs : sequence of paths
        The command's inputs, never overwritten.

    Raises
    ------
    lpvcert.certificate.OutputError
        When the path is refused or the write fails.

    Returns
    -------
    str
        The path written (``os.fspath(path)``).
    """
    fmt = fmt or os.path.splitext(os.fspath(path))[1].lstrip(".").lower() or "html"
    from ..certificate import atomic_write_bytes, atomic_write_text, check_output
    check_output(path, inputs, "report")
    if fmt == "html":
        from .html import render
        atomic_write_text(path, render(doc), inputs=inputs, what="report")
    elif fmt == "pdf":
        import io
        import zlib

        from .pdf import render_pdf
        buf = io.BytesIO()
        try:
            render_pdf(doc, buf)
        except zlib.error as exc:
            raise OSError(f"cannot compress the PDF: {exc}") from None
        atomic_write_bytes(path, buf.getvalue(), inputs=inputs, what="report")
    else:
        raise ValueError(f"unknown report format {fmt!r} (html or pdf)")
    _readable(path)
    return os.fspath(path)


def _readable(path):
    """Reports are for reading: rw-r--r-- (less the umask), not the 0600 of a temporary file."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o644 & ~mask)


def default_out(cert_path, fmt):
    """The default report path: the certificate's path with the format's extension.

    Parameters
    ----------
    cert_path : str or path-like
        The certificate file.
    fmt : str
        ``"html"`` or ``"pdf"``.

    Returns
    -------
    str
        The path beside the certificate.
    """
    base = os.path.splitext(os.path.basename(os.fspath(cert_path)))[0]
    return os.path.join(os.path.dirname(os.fspath(cert_path)), f"{base}.{fmt}")


def make(cert_path, runs=(), fmt="html", out=None, grid=None, prove=True, progress=None, campaign=None):
    """Verify a certificate now and write its report.

    Verify a certificate now, read its run files (paths or run dicts), write its report;
    returns the path (:func:`make_with_verdict` also returns today's verdict).

    Parameters
    ----------
    cert_path : str or path-like
        The certificate file.
    runs : sequence of path-like or dict, optional
        Run files (or run dicts) of this certificate or of its model, uncertified.
    fmt : str, optional
        ``"html"`` or ``"pdf"``.
    out : str or path-like, optional
        The report file (default: the certificate's path with ``.html`` or ``.pdf``).
    grid : int, optional
        Points per axis of the report's own margin maps (default: about 40 x 40).
    prove : bool, optional
        Prove over the box (default) or the grid check only.
    progress : callable, optional
        Called with progress lines.
    campaign : str or path-like, optional
        A results file of ``lpvcert campaign`` of this certificate.

    Returns
    -------
    str
        The path of the report.

    Raises
    ------
    lpvcert.certificate.CertificateError
        When the certificate cannot be read.
    lpvcert.report.runs.RunError
        When a run file cannot be read or belongs to another certificate or model.
    lpvcert.certificate.OutputError
        When the report cannot be written there.

    Examples
    --------
    >>> from lpvcert import report
    >>> report.make("certificates/example_3_2.corollary-3.1.json", out="example_3_2.html", prove=False)
    'example_3_2.html'
    """
    return make_with_verdict(cert_path, runs, fmt, out, grid, prove, progress, campaign)[0]


HEADLINES = {"proven": "Certified (proven", "sampled": "SAMPLED — not proven", "failed": "NOT certified"}


def make_with_verdict(cert_path, runs=(), fmt="html", out=None, grid=None, prove=True, progress=None, campaign=None):
    """:func:`make`, returning (path, verdict); ``campaign``: a results file of lpvcert campaign.

    Parameters
    ----------
    cert_path : str or path-like
        The certificate file.
    runs : sequence of path-like or dict, optional
        Run files (or run dicts) of this certificate or of its model, uncertified.
    fmt : str, optional
        ``"html"`` or ``"pdf"``.
    out : str or path-like, optional
        The report file (default: the certificate's path with ``.html`` or ``.pdf``).
    grid : int, optional
        Points per axis of the report's own margin maps (default: about 40 x 40).
    prove : bool, optional
        Prove over the box (default) or the grid check only.
    progress : callable, optional
        Called with progress lines.
    campaign : str or path-like, optional
        A results file of ``lpvcert campaign`` of this certificate.

    Returns
    -------
    tuple of (str, lpvcert.verify.Verdict)
        The path of the report and today's verdict.
    """
    from ..certificate import check_output
    out = out or default_out(cert_path, fmt)
    inputs = [cert_path] + [r for r in runs if isinstance(r, (str, os.PathLike))]
    check_output(out, inputs, "report")
    cert = methods.read(cert_path)
    camp = []
    if campaign is not None:
        from .campaign import section as campaign_section
        camp = [campaign_section(campaign, cert.sha256, cert.model_name)]
        inputs.append(campaign)
    run_dicts = [check_against(dict(r) if isinstance(r, dict) else load_run(r), cert.sha256,
                               cert.model_sha256, cert.model) for r in runs]      # before the slow part
    verdict = methods.of(cert).verify(cert, prove=prove, progress=progress)
    data = cert.to_dict()
    data["verification"] = verdict.report                 # today's verdict, never the stored one
    doc = build(data, cert.model, run_dicts, cert_path=os.fspath(cert_path), cert_sha=cert.sha256, grid=grid,
                campaigns=camp)
    try:
        return write(doc, out, fmt, inputs=inputs), verdict
    finally:
        close(doc)

