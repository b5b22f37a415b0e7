"""Verification of theorem-4.1 certificates: Theorem 4.1's assumptions A.1 and A.2 on the box P.

numpy only (sympy for the model's Jacobians); nothing of lpvcert.synthesis is used and nothing
of the certificate is trusted but its data: the cells (paths of a bisection tree of P), and per
cell a gain K_c (m, n), a Lyapunov matrix L_c (n, n) and a contraction gamma_c in (0, 1).

The velocity model (4.10) is rebuilt here from the model's Jacobians Fx, Fu, Hx as interval jets
(lpvcert.verify._interval_expr), with the model's discretization: continuous time, Euler (4.20)
A = [[I, Ts Hx], [0, I + Ts Fx]], B = [0; Fu], or Taylor order k (S = sum_{i<=k} Ts^i Fx^(i-1)/i!,
A = [[I, Hx S], [0, I + S Fx]], B = A [0; Fu]); discrete time (4.8) (linear output) or (4.9).

coverage       the cells' paths form a complete bisection tree of P: every split has both halves,
               no cell twice, no cell inside another, one axis per split; the cells are rebuilt from
               the paths with the midpoint 0.5 lo + 0.5 hi, so neighbours share their face exactly
               and the closed cells cover P.
A.1            on every cell, for every rho in it (cells split further here with the same K_c,
               L_c, gamma_c when they do not close at once):
                   M(rho) = D [[gamma_c^2 L_c, A_cl' L_c], [L_c A_cl, L_c]] D' > 0,
                   A_cl = A(rho) + B(rho) K_c,  D = diag(S, S),  S = L_c^-1/2 (float, any S works:
                   a congruence keeps definiteness, and D M D' > 0 forces D nonsingular)
               by lpvcert.verify.proof.cell_bounds (interval mean-value form, vertex linearization,
               Weyl, rounding-safe lambda_min).  M > 0 gives L_c > 0 and A_cl' L_c A_cl < gamma_c^2 L_c,
               so rho(A_cl(rho)) < gamma_c < 1: (4.10) is stabilizable at rho, with decay margin
               -ln(gamma_c)/Ts per second.
A.2            l <= m, from the model.
terminal_weight  P = alpha Q_1 with alpha > 0 (the terminal offset weight of (4.16a)).

The grid check (``verify``) evaluates the same contraction in floats at the points of a grid of
P (each in its cell) and checks coverage, A.2 and the terminal weight; the proof
(``prove_theorem_4_1``) is the cell proof above.
"""
from __future__ import annotations

import re
import time

import numpy as np
import sympy as sp

from ..certificate import CertificateError
from ._interval import Jet, block, const, i_div
from ._interval_expr import MatrixJets, Unsupported
from .proof import cell_bounds, up

MAX_CELLS = 200_000            # cells a certificate may list
MAX_DEPTH = 64                 # splits along one path
MAX_SUBDEPTH = 30              # further splits of a stored cell in the proof
CHUNK = 512
_TOKEN = re.compile(r"^(\d{1,3})([lh])$")


# ------------------------------------------------------------------ reading the certificate
def _cells(cert, model):
    """[(path tokens, K, L, gamma)] from the certificate (types and shapes checked)."""
    res = cert.get("result") if isinstance(cert, dict) else None
    if not isinstance(res, dict):
        raise CertificateError("result: missing or not an object")
    if getattr(model, "type", None) != "velocity":
        raise CertificateError("a Theorem 4.1 certificate is for a velocity model (model type 'velocity')")
    cells = res.get("cells")
    if not isinstance(cells, list) or not cells or len(cells) > MAX_CELLS:
        raise CertificateError(f"result.cells: must be a list of 1 to {MAX_CELLS} cells")
    n, m, d = model.n, model.m, model.n_rho
    out = []
    for i, c in enumerate(cells):
        where = f"result.cells[{i}]"
        if not isinstance(c, dict):
            raise CertificateError(f"{where}: must be an object")
        path = c.get("path")
        if not isinstance(path, str) or len(path) > 6 * MAX_DEPTH:
            raise CertificateError(f"{where}.path: must be a string of at most {MAX_DEPTH} splits")
        toks = []
        for t in (path.split(".") if path else []):
            mt = _TOKEN.match(t)
            if not mt or int(mt.group(1)) >= d:
                raise CertificateError(f"{where}.path: {t[:12]!r} is not a split 'axis l|h' of the {d} axes")
            toks.append((int(mt.group(1)), mt.group(2)))
        if len(toks) > MAX_DEPTH:
            raise CertificateError(f"{where}.path: more than {MAX_DEPTH} splits")
        K = _matrix(c.get("K"), f"{where}.K", (m, n))
        L = _matrix(c.get("L"), f"{where}.L", (n, n))
        g = c.get("gamma")
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not 0 < float(g) < 1:
            raise CertificateError(f"{where}.gamma: must be a number in (0, 1)")
        out.append((tuple(toks), K, 0.5 * L + 0.5 * L.T, float(g)))
    return out


def _matrix(obj, where, shape):
    try:
        M = np.array(obj, dtype=float)
    except (TypeError, ValueError):
        raise CertificateError(f"{where}: must be a {shape[0]} x {shape[1]} matrix of numbers") from None
    if M.shape != shape or not np.all(np.isfinite(M)):
        raise CertificateError(f"{where}: must be a finite {shape[0]} x {shape[1]} matrix")
    return M


def coverage(paths):
    """'' when the paths are the leaves of a complete bisection tree, else why not."""
    leaves = set(paths)
    if len(leaves) != len(paths):
        return "a cell is listed twice"
    inner = {}
    for p in paths:
        for j in range(len(p)):
            pre, axis = p[:j], p[j][0]
            if inner.setdefault(pre, axis) != axis:
                return f"the cell {_text(pre)} is split along two axes"
    for pre in inner:
        if pre in leaves:
            return f"the cell {_text(pre)} is listed and also split"
    for pre, axis in inner.items():
        for side in "lh":
            ch = pre + ((axis, side),)
            if ch not in leaves and ch not in inner:
                return f"the cell {_text(ch)} is missing: P is not covered"
    if () not in leaves and () not in inner:
        return "no cell covers P"
    return ""


def _text(path):
    return ".".join(f"{a}{s}" for a, s in path) or "P (the whole box)"


def boxes(paths, box):
    """(lo, hi) (k, d) of the cells, rebuilt from the paths (midpoint 0.5 lo + 0.5 hi)."""
    lo = np.repeat(box[None, :, 0], len(paths), axis=0)
    hi = np.repeat(box[None, :, 1], len(paths), axis=0)
    for i, p in enumerate(paths):
        for a, s in p:
            mid = 0.5 * lo[i, a] + 0.5 * hi[i, a]
            if s == "l":
                hi[i, a] = mid
            else:
                lo[i, a] = mid
    return lo, hi


# ------------------------------------------------------------------ the velocity model as jets
class VelocityJets:
    """A(rho), B(rho) of (4.10) as jets, from the model's Jacobians (module doc).

    Parameters
    ----------
    model : VelocityModel
        The model.
    """

    def __init__(self, model):
        Fx, Fu, Hx = model.jacobian_exprs
        syms = model.rho_symbols
        self.model = model
        self.fFx, self.fFu, self.fHx = (MatrixJets(M, syms) for M in (Fx, Fu, Hx))
        self.linear_output = not any(sp.sympify(e).free_symbols for e in Hx)
        self.l, self.nx, self.m = model.l, model.nx, model.m

    @staticmethod
    def _scalar(a, b):
        m, r = i_div(const(float(a)), const(float(b)))
        return Jet(np.array([m]), np.array([r]))

    def __call__(self, z):
        mdl, l, nx = self.model, self.l, self.nx
        Fx, Fu, Hx = self.fFx(z), self.fFu(z), self.fHx(z)
        Il, Ix = Jet.constant(np.eye(l)), Jet.constant(np.eye(nx))
        if mdl.time == "continuous":
            disc = mdl.discretization
            if disc["method"] == "euler":                              # (4.20)
                ts = self._scalar(mdl.Ts, 1.0)
                A = block([[Il, Hx * ts], [None, Ix + Fx * ts]])
                B = block([[Jet.constant(np.zeros((l, self.m)))], [Fu]])
                return A, B
            S, term = None, Ix
            for i in range(1, disc["order"] + 1):
                h = self._scalar(mdl.Ts, i)
                S = term * h if S is None else S + term * h
                term = (term @ Fx) * h
            A = block([[Il, Hx @ S], [None, Ix + S @ Fx]])
            B = A @ block([[Jet.constant(np.zeros((l, self.m)))], [Fu]])
            return A, B
        if self.linear_output:                                         # (4.8)
            return (block([[Il, Hx @ Fx], [None, Fx]]), block([[Hx @ Fu], [Fu]]))
        return (block([[Il, Hx], [None, Fx]]),                         # (4.9)
                block([[Jet.constant(np.zeros((l, self.m)))], [Fu]]))

    def at(self, rho):
        """Float A, B at points rho (k, d) (the jets on degenerate boxes).

        Parameters
        ----------
        rho : array-like
            (k, d).

        Returns
        -------
        tuple of numpy.ndarray
            A (k, n, n) and B (k, n, m).
        """
        z = Jet.variables(np.asarray(rho, float), np.zeros_like(rho, dtype=float))
        A, B = self(z)
        k = len(rho)
        return np.broadcast_to(A.m, (k,) + A.shape).copy(), np.broadcast_to(B.m, (k,) + B.shape).copy()


def _inv_sqrt(L):
    w, V = np.linalg.eigh(L)
    w = np.where(w > 0, w, np.nan)
    return (V / np.sqrt(w)[..., None, :]) @ np.swapaxes(V, -1, -2)


def _stack_const(X):
    X = np.asarray(X, float)
    return Jet(np.concatenate([X, X]), np.zeros((2 * len(X),) + X.shape[1:]))


def cell_condition(vj, lo, hi, K, L, gamma):
    """Lower bounds of lambda_min(M(rho)) (module doc) over the cells (lo, hi) with their K, L,
    gamma; returns (bound, upper bound at the centre, split axis)."""
    c = 0.5 * lo + 0.5 * hi
    rad = up(np.maximum(hi - c, c - lo), 4)
    z = Jet.variables(np.vstack([c, c]), np.vstack([rad, np.zeros_like(rad)]))
    A, B = vj(z)
    S = _inv_sqrt(L)
    S = np.where(np.isfinite(S), S, 0.0)
    Kj, Lj, Sj = _stack_const(K), _stack_const(L), _stack_const(S)
    St = Sj.T
    Acl = A + B @ Kj
    top = Sj @ Lj @ St
    g2 = _stack_const((gamma * gamma)[:, None, None])
    G = Sj @ (Lj @ Acl) @ St
    M = block([[top * g2, G.T], [G, top]]).sym()
    return cell_bounds(M, len(c), rad)


def _split(lo, hi, k):
    mid = 0.5 * lo[k] + 0.5 * hi[k]
    h1, l2 = hi.copy(), lo.copy()
    h1[k], l2[k] = mid, mid
    return (lo, h1), (l2, hi)


def _contraction(A, B, K, L):
    """||L^1/2 A_cl L^-1/2||_2 per point (numpy: Cholesky L = R R', svd of R' A_cl R^-T)."""
    R = np.linalg.cholesky(L)
    Acl = A + B @ K
    W = np.swapaxes(R, -1, -2) @ Acl @ np.linalg.inv(np.swapaxes(R, -1, -2))
    return np.linalg.svd(W, compute_uv=False)[..., 0]


def _terminal(cert, model):
    res = cert["result"]
    try:
        alpha = float(res.get("alpha"))
        P = np.array(res.get("P"), float)
    except (TypeError, ValueError):
        return {"ok": False, "min_margin": None, "note": "result.alpha / result.P missing or not numbers"}
    Q1 = model.Q1
    ok = bool(alpha > 0 and np.isfinite(alpha) and P.shape == Q1.shape and np.array_equal(P, P.T)
              and np.allclose(P, alpha * Q1, rtol=1e-12, atol=0))
    return {"ok": ok, "min_margin": alpha if ok else -1.0, "alpha": alpha,
            "definition": "P = alpha Q1, alpha > 0 (terminal offset weight of (4.16a), Theorem 4.1)"}


def _a2(model):
    l, m = model.l, model.m
    return {"ok": l <= m, "min_margin": float(m - l), "l": l, "m": m,
            "definition": "A.2: l <= m (tracking outputs no more than inputs)"}


def _rate_unit(model):
    return float(model.Ts)


# ------------------------------------------------------------------ the grid check
def verify(cert, model, grid=None, **_options):
    """Sampled check of a Theorem 4.1 certificate.

    Sampled check: coverage, A.1 (float contraction at the points of a grid of P, each with its
    cell's K, L, gamma), A.2, the terminal weight.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : VelocityModel
        Its model.
    grid : int, optional
        Points per axis of P.
    **_options
        Ignored.

    Returns
    -------
    dict
        The verification report.
    """
    t0 = time.perf_counter()
    cells = _cells(cert, model)
    d = model.n_rho
    box = np.asarray(model.parameter_set, float).reshape(d, 2)
    conds = {}
    why = coverage([c[0] for c in cells])
    conds["coverage"] = {"ok": not why, "min_margin": 0.0 if not why else -1.0, "cells": len(cells),
                         "note": why or "the cells tile P", "definition": "the cells form a complete bisection tree of P"}
    k = int(grid) if grid else 3
    from ..params import Box, grid as _grid        # k^d points, at most MAX_GRID_POINTS in total
    pts = _grid(Box(box), k) if d else np.zeros((1, 0))
    lo, hi = boxes([c[0] for c in cells], box)
    # the first cell containing each point (closed cells: a face point belongs to both)
    inside = np.all((pts[:, None, :] >= lo[None] ) & (pts[:, None, :] <= hi[None]), axis=2) if len(pts) * len(cells) < 5e7 \
        else None
    if inside is None:
        idx = np.array([int(np.flatnonzero(np.all((p >= lo) & (p <= hi), axis=1))[0])
                        if np.any(np.all((p >= lo) & (p <= hi), axis=1)) else -1 for p in pts])
    else:
        idx = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
    vj = VelocityJets(model)
    A, B = vj.at(pts)
    margins = np.full(len(pts), -np.inf)
    cont = np.full(len(pts), np.nan)
    for j in np.unique(idx[idx >= 0]):
        sel = np.flatnonzero(idx == j)
        _, K, L, g = cells[j]
        try:
            cj = _contraction(A[sel], B[sel], K, L)
        except np.linalg.LinAlgError:
            continue
        cont[sel] = cj
        margins[sel] = g - cj
    w = int(np.argmin(margins))
    conds["A.1"] = {"ok": bool(np.all(margins > 0)), "min_margin": float(margins[w]),
                    "where": {"rho": pts[w].tolist()}, "contraction_max": float(np.nanmax(cont)) if np.any(np.isfinite(cont)) else None,
                    "definition": "A.1: ||L_c^1/2 (A + B K_c) L_c^-1/2|| < gamma_c < 1 at every grid point (its cell c)"}
    conds["A.2"] = _a2(model)
    conds["terminal_weight"] = _terminal(cert, model)
    failed = [k for k, c in conds.items() if not c["ok"]]
    gmax = max(c[3] for c in cells)
    return {"status": "verified" if not failed else "failed", "conditions": conds, "failed": failed,
            "points": int(len(pts)), "min_margin": float(min(c["min_margin"] for c in conds.values()
                                                                 if c.get("min_margin") is not None)),
            "cells": len(cells), "gamma_max": gmax, "decay_rate_min": float(-np.log(gmax) / _rate_unit(model)),
            "checks": ["coverage", "A.1 (sampled)", "A.2", "terminal_weight"], "time_s": time.perf_counter() - t0}


# ------------------------------------------------------------------ the proof over the box
def prove_theorem_4_1(cert, model, max_cells=200_000, time_budget_s=300.0, progress=None, **_options):
    """The cell proof of A.1 (module doc), with coverage, A.2 and the terminal weight.

    Parameters
    ----------
    cert : dict
        The certificate as JSON data.
    model : VelocityModel
        Its model.
    max_cells : int, optional
        The budget of cell evaluations.
    time_budget_s : float, optional
        The budget of wall time.
    progress : callable, optional
        Called with progress lines.
    **_options
        Ignored.

    Returns
    -------
    dict
        The proof report.
    """
    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    cells = _cells(cert, model)
    d = model.n_rho
    box = np.asarray(model.parameter_set, float).reshape(d, 2)
    paths = [c[0] for c in cells]
    why = coverage(paths)
    conds = {"coverage": {"status": "proven" if not why else "violated", "cells": len(cells),
                          "closed": len(cells) if not why else 0, "open": 0, "worst_bound": None,
                          "definition": "the cells form a complete bisection tree of P", "note": why or "the cells tile P"}}
    a2 = _a2(model)
    conds["A.2"] = {"status": "proven" if a2["ok"] else "violated", "cells": 0, "closed": 0, "open": 0,
                    "worst_bound": a2["min_margin"], "definition": a2["definition"]}
    tw = _terminal(cert, model)
    conds["terminal_weight"] = {"status": "proven" if tw["ok"] else "violated", "cells": 0, "closed": 0, "open": 0,
                                "worst_bound": tw["min_margin"], "definition": tw["definition"]}
    try:
        vj = VelocityJets(model)
    except Unsupported as exc:
        conds["A.1"] = {"status": "open", "cells": 0, "closed": 0, "open": len(cells), "worst_bound": None,
                        "error": str(exc), "definition": "A.1 on every cell"}
        return _proof_report(conds, [], 0, t0, max_cells, time_budget_s, False, cells, model)
    lo, hi = boxes(paths, box)
    owner = np.arange(len(cells))
    depth = np.zeros(len(cells), int)
    K = np.array([c[1] for c in cells]); L = np.array([c[2] for c in cells]); g = np.array([c[3] for c in cells])
    evaluated, closed, opened, worst = 0, 0, [], np.inf
    exhausted = False
    say(f"proof: A.1 on {len(cells)} cells (budget {max_cells} cells, {time_budget_s:.0f} s)")
    while len(lo):
        nlo, nhi, nown, ndep = [], [], [], []
        for a in range(0, len(lo), CHUNK):
            s = slice(a, a + CHUNK)
            o = owner[s]
            if evaluated + len(o) > max_cells or time.perf_counter() - t0 > time_budget_s:
                exhausted = True
                opened += [(-np.inf, int(j), lo[a + i], hi[a + i], False, "budget spent") for i, j in enumerate(o)]
                continue
            try:
                bound, upper, split = cell_condition(vj, lo[s], hi[s], K[o], L[o], g[o])
            except Unsupported as exc:
                opened += [(-np.inf, int(j), lo[a + i], hi[a + i], False, str(exc)) for i, j in enumerate(o)]
                continue
            evaluated += len(o)
            for i, j in enumerate(o):
                b = float(bound[i]) if np.isfinite(bound[i]) else -np.inf
                if b > 0:
                    closed += 1
                    worst = min(worst, b)
                elif upper[i] < 0:
                    opened.append((b, int(j), lo[a + i], hi[a + i], True, "violated at the cell's centre"))
                elif depth[a + i] >= MAX_SUBDEPTH or split[i] < 0:
                    opened.append((b, int(j), lo[a + i], hi[a + i], False, "smallest sub-cell reached"))
                else:
                    (l1, h1), (l2, h2) = _split(lo[a + i], hi[a + i], int(split[i]))
                    nlo += [l1, l2]; nhi += [h1, h2]; nown += [j, j]; ndep += [depth[a + i] + 1] * 2
        lo = np.array(nlo).reshape(-1, d); hi = np.array(nhi).reshape(-1, d)
        owner = np.array(nown, int); depth = np.array(ndep, int)
        if len(lo):
            say(f"  proof: {evaluated} evaluations, {closed} closed, {len(lo)} sub-cells to go")
    violated = any(o[4] for o in opened)
    conds["A.1"] = {"status": "proven" if not opened else ("violated" if violated else "open"),
                    "cells": evaluated, "closed": closed, "open": len(opened),
                    "worst_bound": None if worst == np.inf and not opened else
                    float(min([worst] + [o[0] for o in opened])),
                    "definition": "D [[gamma_c^2 L_c, A_cl' L_c], [L_c A_cl, L_c]] D' > 0 on every cell "
                                  "(A_cl = A(rho) + B(rho) K_c): rho(A_cl) < gamma_c < 1",
                    "variables": "rho"}
    return _proof_report(conds, opened, evaluated, t0, max_cells, time_budget_s, exhausted, cells, model)


def _proof_report(conds, opened, evaluated, t0, max_cells, time_budget_s, exhausted, cells, model):
    opened = sorted(opened, key=lambda o: (not o[4], o[0]))
    ok = ("proven",)
    failed = [k for k, c in conds.items() if c["status"] not in ok]
    bounds = [c["worst_bound"] for k, c in conds.items() if k == "A.1" and c.get("worst_bound") is not None]
    gmax = max(c[3] for c in cells)
    return {
        "status": "proven" if not failed else "sampled",
        "method": "cells of a bisection tree of P, each with its gain: interval mean-value form, vertex "
                  "linearization, Weyl bound, rounding-safe lambda_min",
        "cells": int(evaluated), "closed": int(conds.get("A.1", {}).get("closed", 0)), "open": len(opened),
        "worst_bound": float(min(bounds)) if bounds else None,
        "time_s": round(time.perf_counter() - t0, 3),
        "conditions": conds,
        "open_cells": [{"condition": "A.1", "bound": float(b), "violated": bool(v), "reason": why,
                        "cell": _text(cells[j][0]), "rho": np.column_stack([lo, hi]).tolist(), "refinable": False}
                       for b, j, lo, hi, v, why in opened[:100]],
        "failed": failed,
        "budget": {"max_cells": int(max_cells), "time_budget_s": float(time_budget_s), "exhausted": bool(exhausted)},
        "stored_cells": len(cells),
        "gamma_max": gmax,
        "decay_rate_min": float(-np.log(gmax) / _rate_unit(model)),
        "assumptions": ["IEEE double arithmetic, round to nearest; a-priori rounding-error bounds (no directed rounding)",
                        "numpy's elementary functions accurate to 16 ulps",
                        "A.3 of Theorem 4.1 (a continuous locus of forced equilibria) is assumed, not checked"],
        "supported": True,
    }
