"""Frozen-parameter analysis of a certificate with python-control.

For each vertex and the centre of the parameter box: the open-loop poles of the frozen model
A(rho), the poles of the terminal controller's closed loop Phi(rho) = A(rho) + B(rho) F(rho)
(Theorem 3.1), and the closed loop's H2 norm from the input channel.  A certificate proves
much more (a common decrease of x'P(rho)x under parameter variation); this is the quick sanity
look an engineer takes first: every frozen closed loop must be Schur stable.

    python examples/scripts/frozen_analysis.py certificates/adip.corollary-3.1.affine.json
"""
from __future__ import annotations

import itertools
import sys

import control
import numpy as np

from lpvcert.certificate import Certificate


def frozen_points(model):
    box = np.asarray(model.parameter_set, float)
    corners = [np.array(c) for c in itertools.product(*box)]
    return corners + [box.mean(axis=1)]


def analyse(path):
    cert = Certificate.read(path)
    model = cert.model
    rows = []
    for rho in frozen_points(model):
        ol = model.frozen(rho)
        cl = model.frozen_closed_loop(rho, cert.F(rho))
        rows.append((rho, np.max(np.abs(control.poles(ol))), np.max(np.abs(control.poles(cl)))))
    return cert, rows


def main(argv):
    path = argv[1] if len(argv) > 1 else "certificates/example_3_2.corollary-3.1.json"
    cert, rows = analyse(path)
    print(f"{cert.method} certificate of {cert.model_name}: terminal controller "
          f"{cert.terminal_controller(rows[-1][0]).D.round(4).tolist()} at the centre")
    print(f"{'rho':<30} {'max|pole| open loop':>20} {'max|pole| A+BF':>16}")
    for rho, ol, cl in rows:
        print(f"{np.array2string(rho, precision=3):<30} {ol:>20.4f} {cl:>16.4f}")
    worst = max(r[2] for r in rows)
    print(f"every frozen terminal loop Schur stable: {worst < 1} (largest pole modulus {worst:.4f})")
    return 0 if worst < 1 else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv))
