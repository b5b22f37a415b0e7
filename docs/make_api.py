"""Write docs/api.md, the reference of lpvcert's public Python API, from its docstrings.

Usage: ``python docs/make_api.py [OUT]`` (default: docs/api.md next to this script).  Only the
standard library (inspect, importlib): for each listed object its signature, the first paragraph
of its docstring and its numpydoc sections (Parameters, Returns, Yields, Raises, Examples) when
present; classes with their public methods and properties.  tests/test_api_docs.py checks that
the committed page equals what this script writes and that every listed object has a docstring;
tests/test_docs_examples.py runs every Examples section as a doctest.
"""
from __future__ import annotations

import importlib
import inspect
import re
import sys
from pathlib import Path

# document this checkout, not whatever lpvcert happens to be installed
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

# module -> the public objects the page lists (a class brings its public methods and properties)
API = [
    ("lpvcert.model", ["load_model", "model_from_dict", "ss_model", "io_model", "ModelError",
                       "StateSpaceModel"]),
    ("lpvcert.model.io", ["IOModel", "io_model"]),
    ("lpvcert.model.velocity", ["VelocityModel"]),
    ("lpvcert.params", ["Box", "grid", "rate_pairs", "Basis", "make_basis", "param_box"]),
    ("lpvcert.certificate", ["Certificate", "TerminalSet", "build", "write", "read", "read_dict",
                             "atomic_write_text", "atomic_write_json", "atomic_write_bytes", "check_output",
                             "CertificateError", "ModelHashMismatch", "OutputError"]),
    ("lpvcert.methods", ["Method", "get", "of", "names", "register", "default_for", "read", "verify_file",
                         "synthesize", "grid_report", "OPTIONS"]),
    ("lpvcert.verify", ["check", "Verdict", "VerifiedCertificate", "PROVEN", "SAMPLED", "FAILED"]),
    ("lpvcert.verify.proof", ["prove"]),
    ("lpvcert.pipeline", ["certify", "Certified", "write"]),
    ("lpvcert.runtime", ["load_verified", "controller_for", "Controller", "StepResult", "IOController",
                         "DissipativeController", "simulate", "write_run", "write_csv", "horizon_scan",
                         "select_backend", "BackendUnavailable", "CertificateRefused", "ControllerError"]),
    ("lpvcert.report", ["make", "make_with_verdict", "build", "write"]),
    ("lpvcert.campaign", ["Source", "Plan", "parse_range", "initial_states", "parse_saturation",
                          "parse_disturbance", "executor", "run", "verify"]),
]

# the classes whose public methods and properties are listed one by one (the others: the class)
MEMBERS = {"StateSpaceModel", "IOModel", "VelocityModel", "Box", "Basis", "Certificate", "TerminalSet", "Method", "Verdict", "VerifiedCertificate",
           "Controller", "IOController", "DissipativeController"}
SECTIONS = ("Parameters", "Returns", "Yields", "Raises", "Examples")
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def objects():
    """``(qualified name, object, kind)`` for every object the page lists, in page order; kind
    is "module", "class", "function", "method", "property" or "constant"."""
    out = []
    for modname, names in API:
        mod = importlib.import_module(modname)
        out.append((modname, mod, "module"))
        for name in names:
            if not hasattr(mod, name):
                continue                      # listed where present (e.g. io_model)
            obj = getattr(mod, name)
            qual = f"{modname}.{name}"
            if inspect.isclass(obj):
                out.append((qual, obj, "class"))
                if name in MEMBERS:
                    out += members(qual, obj)
            elif callable(obj):
                out.append((qual, obj, "function"))
            else:
                out.append((qual, obj, "constant"))
    return out


def members(qual, cls):
    """The public methods and properties a class defines itself (not those of object/Exception)."""
    out = []
    for name, raw in cls.__dict__.items():
        if name.startswith("_"):
            continue
        if isinstance(raw, property):
            out.append((f"{qual}.{name}", raw, "property"))
        elif isinstance(raw, (staticmethod, classmethod)):
            out.append((f"{qual}.{name}", getattr(cls, name), "method"))      # bound: no cls
        elif inspect.isfunction(raw):
            out.append((f"{qual}.{name}", raw, "method"))
    return out


def signature(obj, kind):
    """The call signature as text ('' when there is none)."""
    if kind in ("module", "property", "constant"):
        return ""
    try:
        sig = str(inspect.signature(obj))
    except (TypeError, ValueError):
        return ""
    return _ADDRESS.sub("", sig)


def doc_of(obj, kind):
    """The object's own docstring (a constant has none of its own: '')."""
    if kind == "constant":
        return ""
    if kind == "property":
        return inspect.cleandoc(obj.__doc__ or "")         # doc= or the getter's docstring
    if kind == "class":
        return inspect.cleandoc(obj.__dict__.get("__doc__") or "")
    return inspect.cleandoc(getattr(obj, "__doc__", None) or "")


def summary(doc):
    """The first paragraph of a docstring, on one line."""
    para = []
    for line in doc.strip().splitlines():
        if not line.strip():
            break
        para.append(line.strip())
    return " ".join(para)


def description(doc):
    """The extended description of a docstring: the paragraphs after the summary, before the
    first numpydoc section.

    Parameters
    ----------
    doc : str
        A cleaned docstring.

    Returns
    -------
    list of str
        Markdown lines: each prose paragraph on one line, indented or tabular paragraphs as
        ``text`` blocks.
    """
    lines = doc.strip().splitlines()
    for i, line in enumerate(lines):
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        if line.strip() and re.fullmatch(r"-{3,}", nxt.strip() or "x"):
            lines = lines[:i]
            break
    paras, cur = [], []
    for line in lines:
        if line.strip():
            cur.append(line)
        elif cur:
            paras.append(cur)
            cur = []
    if cur:
        paras.append(cur)
    out = []
    for para in paras[1:]:                           # paras[0] is the summary
        if any(line.startswith(" ") for line in para[1:]) or para[0].startswith(" "):
            out += ["```text", *para, "```", ""]
        else:
            out += [" ".join(line.strip() for line in para), ""]
    return out


def sections(doc, names=SECTIONS):
    """The numpydoc sections of a docstring.

    Parameters
    ----------
    doc : str
        A cleaned docstring (``inspect.cleandoc``).
    names : tuple of str, optional
        The section titles to keep (default: those the page shows).

    Returns
    -------
    dict
        ``{section title: its text}`` in the order of the docstring.
    """
    lines, out, cur = doc.splitlines(), {}, None
    for i, line in enumerate(lines):
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        if line.strip() and re.fullmatch(r"-{3,}", nxt.strip() or "x"):
            cur = line.strip()
            out[cur] = []
            continue
        if re.fullmatch(r"-{3,}", line.strip()):
            continue
        if cur is not None:
            out[cur].append(line)
    return {k: "\n".join(v).strip("\n") for k, v in out.items() if k in names}


def constant_text(obj):
    """A constant's value, shortened for the page."""
    if isinstance(obj, dict):
        return "a dict with the keys " + ", ".join(f"`{k}`" for k in obj)
    text = _ADDRESS.sub("", repr(obj))
    return f"`{text if len(text) <= 80 else text[:77] + '...'}`"


def render():
    """The text of docs/api.md."""
    out = ["# lpvcert Python API", "",
           "Generated by `python docs/make_api.py` from the docstrings (do not edit by hand; "
           "`tests/test_api_docs.py` checks it is up to date).  The layers and how the stages "
           "fit together: [internals.md](internals.md).", ""]
    for qual, obj, kind in objects():
        doc = doc_of(obj, kind)
        if kind == "module":
            out += [f"## `{qual}`", "", summary(doc), ""]
            continue
        level = "####" if kind in ("method", "property") else "###"
        label = {"class": "class", "function": "function", "method": "method", "property": "property",
                 "constant": "constant"}[kind]
        out += [f"{level} `{qual}` ({label})", ""]
        sig = signature(obj, kind)
        if sig:
            out += ["```text", f"{qual.rsplit('.', 1)[-1]}{sig}", "```", ""]      # a signature, not a script
        if kind == "constant":
            out += [constant_text(obj), ""]
            continue
        out += [summary(doc), ""] + description(doc)
        for name, text in sections(doc).items():
            fence = "```pycon" if name == "Examples" else "```text"          # Examples: doctests
            out += [f"**{name}**", "", fence, text, "```", ""]
    return "\n".join(out).rstrip("\n") + "\n"


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    out = Path(argv[0]) if argv else Path(__file__).resolve().parent / "api.md"
    out.write_text(render())
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
