"""The proof's progress lines carry the fraction of its budget used (cells or time, whichever
is larger), so that the console (lpvcert.cli._common.Progress) shows a percentage and an ETA;
a plain one-argument callback still gets every line."""
from __future__ import annotations

import json
import os

from lpvcert.cli._common import Progress
from lpvcert.model import model_from_dict
from lpvcert.verify import proof as PR

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CERT = os.path.join(ROOT, "certificates", "example_3_2.corollary-3.1.json")


def _cert():
    with open(CERT) as fh:
        cert = json.load(fh)
    return cert, model_from_dict(cert["model"]["spec"])


def test_proof_pass_lines_carry_a_fraction_of_the_budget():
    cert, model = _cert()
    seen = []
    rep = PR.prove(cert, model, max_cells=1000, time_budget_s=300.0,
                   progress=lambda text, fraction=None: seen.append((text, fraction)))
    assert rep["status"] == "proven"
    passes = [(t, f) for t, f in seen if "proof pass" in t]
    assert passes and all(f is not None and 0.0 <= f <= 1.0 for _, f in passes)
    fr = [f for _, f in passes]
    assert fr == sorted(fr)                               # the budget used only grows
    # cells used, at least (the time part is tiny here): rep["cells"] of 1000
    assert fr[-1] >= rep["cells"] / 1000 - 1e-12
    assert seen[0][1] == 0.0                              # the opening line starts the task


def test_console_shows_a_percentage_for_proof_passes(capsys):
    cert, model = _cert()
    lines = []
    say = Progress(quiet=True)
    PR.prove(cert, model, max_cells=1000, progress=lambda text, fraction=None: lines.append(say(text, fraction=fraction)))
    assert any("proof pass" in ln and "%" in ln for ln in lines)


def test_a_one_argument_callback_still_gets_every_line():
    cert, model = _cert()
    seen = []
    PR.prove(cert, model, progress=seen.append)
    assert any("proof pass" in t for t in seen) and all(isinstance(t, str) for t in seen)
