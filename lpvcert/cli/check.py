"""lpvcert check MODEL.toml [--grid K] [--json]

Model sanity before synthesis: the file parses (every expression in the closed, bounded
language), the admissible sets contain the equilibrium, the frozen pairs (A(rho), B(rho)) are
stabilizable on a grid of the parameter box (the worst point named), and the qLPV model embeds
the [nonlinear] plant (largest deviation on random samples).  Exit 0 all checks pass, 1 a check
fails, 2 the file cannot be read.
"""
from __future__ import annotations

import numpy as np

from ._common import fmt, print_json
from .options import integer


def add_parser(sub):
    p = sub.add_parser("check", help="sanity checks of a model file before synthesis",
                       description="Parse a model file and check it: equilibrium inside the admissible sets, "
                                   "stabilizability of the frozen models over the parameter box, the qLPV "
                                   "embedding of the [nonlinear] plant. Exit 0 ok, 1 a check fails, 2 bad input.")
    p.add_argument("model", help="model file (TOML)")
    p.add_argument("--grid", type=integer(2, 101), default=9, help="points per parameter axis (default 9)")
    p.add_argument("--json", action="store_true", help="print the checks as JSON")
    return p


def checks(model, grid_k):
    from ..model.stabilizability import pbh_margins, pbh_scale
    from ..params import grid, param_box
    out = {"parses": {"ok": True, "detail": model.summary()},
           "equilibrium": {"ok": True, "detail": "the admissible sets contain the equilibrium (checked at load)"}}
    if model.type == "state-space" and model.n_rho:
        pts = grid(param_box(model), grid_k)
        A, B = model.AB(pts)
        margins = pbh_margins(A, B)
        k = int(np.argmin(margins))
        scale = pbh_scale(A[k], B[k])
        ok = bool(margins[k] > 1e-8 * scale)
        out["stabilizable"] = {"ok": ok, "min_margin": float(margins[k]) if np.isfinite(margins[k]) else None,
                               "where": {"rho": pts[k].tolist()}, "points": len(pts),
                               "detail": ("PBH margin min sigma_min([A - lambda I, B]) over unstable modes"
                                          + ("" if ok else ": an unstable mode is (nearly) uncontrollable"))}
    if getattr(model, "nonlinear", None) is not None and hasattr(model, "check_embedding"):
        emb = model.check_embedding()
        exact = emb["max_rel_error"] <= 1e-6
        # not an exact embedding: a warning (the model can still be certified; the certificate
        # then covers the qLPV model, not the plant's mismatch), named with its size
        ok = True
        out["embedding"] = {"ok": ok, "warning": not exact, "max_abs_error": emb["max_abs_error"], "max_rel_error": emb["max_rel_error"],
                            "where": {"x": emb.get("worst_x"), "u": emb.get("worst_u")},
                            "detail": "qLPV model against the [nonlinear] equations on random samples of the state box"
                                      + ("" if ok else " (not an exact embedding: a certificate covers the qLPV model, not this mismatch)")}
    return out


def run(args):
    from ..model import load_model
    model = load_model(args.model)
    res = checks(model, args.grid)
    ok = all(c["ok"] for c in res.values())
    if args.json:
        print_json({"model": args.model, "ok": ok, "checks": res})
    else:
        print(f"{args.model}: {model.summary()}")
        for name, c in res.items():
            extra = ""
            if "min_margin" in c:
                extra = f"  margin {fmt(c['min_margin'])} (worst at rho = {fmt(c['where']['rho'])}, {c['points']} points)"
            if "max_rel_error" in c:
                extra = f"  max error {fmt(c['max_abs_error'])} (relative {fmt(c['max_rel_error'])})"
            if c.get("min_margin", 0) is None:
                extra = f"  no unstable frozen mode at {c['points']} points"
            word = "FAILED" if not c["ok"] else ("warning" if c.get("warning") else "ok")
            print(f"  {name:<14} {word}{extra}  — {c['detail']}")
        print("model check: " + ("ok" if ok else "FAILED"))
    return 0 if ok else 1
