"""Attack wave 5 on issue 12 (ce1a7e5..): the secular terminal-ellipsoid path of the exact
iterations (lpvcert.runtime._numba_exact.terminal_secular / terminal_riccati, reached through
ExactPrediction.terminal_direction and the one-call ExactEngine step) and the numpy engine's
straight-line lean step (engine._make_lean_step, the ast-rewritten monomials of
kernel.AB_block, the Condenser's two lag storages, K by one syrk).

References are independent of the code under test:

* the exact step's QP with the ellipsoid: the condensed QP of the same linearization
  (ExactPrediction.qp: H, grad J, Gamma_N), solved here by a bisection on the multiplier with
  DAQP for every box QP of the Lagrangian; feasibility (do the box and the ellipsoid meet?)
  by the bounded least-squares minimum of t over the box (scipy lsq_linear, BVLS); where the
  problem is ill-conditioned the working set of the reference is re-solved in mpmath (50
  digits); a cross-check of the reference against cvxpy + Clarabel;
* the numpy engine: the condensed QP (3.7) built here with numpy from the model layer's
  A(rho), B(rho) at the step's own scheduling, solved by DAQP; the model layer's A(rho), B(rho)
  one point at a time for AB_block; the compiled (numba) engine on the same closed loop.

Passing tests document what held; xfail(strict=True) tests are bugs found by this attack.
"""
from __future__ import annotations

import itertools
import os
import tomllib

import numpy as np
import pytest

from lpvcert.model import model_from_dict
from lpvcert.runtime import Controller

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EX = os.path.join(ROOT, "examples")
CONST_CERT = os.path.join(ROOT, "certificates", "adip.corollary-3.1.constant.json")
AFF_CERT = os.path.join(ROOT, "certificates", "adip.corollary-3.1.affine.json")


def _numba():
    from lpvcert.runtime._numba import numba_available
    return numba_available()


needs_numba = pytest.mark.skipif(not _numba(), reason="numba not available")


# ----------------------------------------------------------------------------------------------
# models
# ----------------------------------------------------------------------------------------------

def _free_adip():
    with open(os.path.join(EX, "adip.toml"), "rb") as fh:
        spec = tomllib.load(fh)
    spec.pop("input_bounds")
    return model_from_dict(spec)


def _mimo(n, m, name, sched_u=True):
    """A discrete qLPV model with n states and m inputs; rho1 = x1 u1 (input dependent) or x1,
    rho2 = x2."""
    rng = np.random.default_rng(n * 10 + m)
    A = [[f"{v:.4f}" for v in row] for row in (np.eye(n) * 1.02 + 0.08 * rng.normal(size=(n, n)))]
    A[0][0] = "1.02 + 0.1*rho1"
    A[n - 1][0] = f"{A[n - 1][0]} + 0.05*rho2"
    B = [[f"{v:.4f}" for v in row] for row in (0.3 * rng.normal(size=(n, m)))]
    B[0][0] = "0.3 + 0.05*rho2"
    spec = {"name": name, "type": "state-space", "time": "discrete",
            "states": [f"x{i + 1}" for i in range(n)], "inputs": [f"u{j + 1}" for j in range(m)],
            "parameters": ["rho1", "rho2"], "matrices": {"A": A, "B": B},
            "scheduling": {"rho1": "x1*u1" if sched_u else "x1", "rho2": "x2"},
            "parameter_set": {"rho1": [-1.0, 1.0], "rho2": [-1.0, 1.0]},
            "input_bounds": {f"u{j + 1}": [-0.5 - 0.1 * j, 0.4 + 0.2 * j] for j in range(m)},
            "cost": {"Q": np.diag(np.linspace(1.0, 2.0, n)).tolist(), "R": (0.1 * np.eye(m)).tolist()}}
    return model_from_dict(spec)


_CACHE = {}


def _cached(key, make):
    if key not in _CACHE:
        _CACHE[key] = make()
    return _CACHE[key]


def _pred(name):
    from lpvcert.runtime.exact import prediction_for

    def make():
        if name == "adip":
            m = _free_adip()
        else:
            nx, nu = (int(v) for v in name[4:].split("x"))
            m = _mimo(nx, nu, f"w5-exact-{name}")
        return m, prediction_for(m, "qlpv", "python")
    return _cached(("pred", name), make)


@pytest.fixture(scope="module")
def adip_const():
    from lpvcert.runtime import load_verified
    return load_verified(CONST_CERT, prove=False)


# ----------------------------------------------------------------------------------------------
# references for the QP with the terminal ellipsoid
# ----------------------------------------------------------------------------------------------

def _daqp_box(H, g, lo, hi):
    """min 1/2 d'Hd + g'd s.t. lo <= d <= hi by DAQP (scaled; fixed variables eliminated)."""
    import daqp
    fixed = lo == hi
    if fixed.any():
        d = np.where(fixed, lo, 0.0)
        F = ~fixed
        if F.any():
            d[F] = _daqp_box(H[np.ix_(F, F)], g[F] + H[np.ix_(F, fixed)] @ lo[fixed], lo[F], hi[F])
        return d
    nv = len(g)
    s = float(np.abs(H).max())
    x, _, flag, _ = daqp.solve(np.ascontiguousarray(H / s), np.ascontiguousarray(g / s), np.zeros((0, nv)),
                               np.ascontiguousarray(hi, float), np.ascontiguousarray(lo, float),
                               np.zeros(nv, np.int32))
    assert flag == 1, flag
    return np.asarray(x)


def _tmin(G, cN, W, lo, hi):
    """min over the box of (cN + G d)' W (cN + G d): bounded least squares (BVLS)."""
    from scipy.optimize import lsq_linear
    w, V = np.linalg.eigh(0.5 * (W + W.T))
    Sw = (V * np.sqrt(np.maximum(w, 0.0))).T
    fixed = lo == hi
    c = cN + G[:, fixed] @ lo[fixed]
    F = ~fixed
    if not F.any():
        return float(c @ W @ c)
    r = lsq_linear(Sw @ G[:, F], -(Sw @ c), bounds=(lo[F], hi[F]), method="bvls", tol=1e-14)
    e = c + G[:, F] @ r.x
    return float(e @ W @ e)


def _bisect(H, grad, G, cN, W, r2, lo, hi):
    """min 1/2 d'Hd + grad'd s.t. lo <= d <= hi, (cN + G d)' W (cN + G d) <= r2 by bisection on
    the multiplier (t(mu) is nonincreasing), every box QP of the Lagrangian by DAQP."""
    K, kc = G.T @ W @ G, G.T @ W @ cN
    boxed = bool(np.isfinite(lo).any() or np.isfinite(hi).any())

    def solve(mu):
        Hm, gm = H + 2.0 * mu * K, grad + 2.0 * mu * kc
        d = _daqp_box(Hm, gm, lo, hi) if boxed else np.linalg.solve(Hm, -gm)
        e = cN + G @ d
        return d, float(e @ W @ e)

    d, t = solve(0.0)
    if t <= r2:
        return d, 0.0
    a, b = 0.0, 1.0
    while solve(b)[1] > r2:
        a, b = b, 10.0 * b
        assert b < 1e18
    for _ in range(200):
        mid = 0.5 * (a + b)
        if mid <= a or mid >= b:
            break
        if solve(mid)[1] > r2:
            a = mid
        else:
            b = mid
    return solve(b)[0], b


def _reference(H, grad, G, cN, W, r2, lo, hi, margin=1e-6):
    """("infeasible" | "ambiguous" | "ok", d, mu): infeasible when the box's minimum of t is
    above r2 (1 + 1e-9), ambiguous within ``margin`` below r2 (not compared), else the
    bisection's solution."""
    tm = _tmin(G, cN, W, lo, hi)
    if tm > r2 * (1 + 1e-9):
        return "infeasible", None, None
    if tm > r2 * (1 - margin):
        return "ambiguous", None, None
    d, mu = _bisect(H, grad, G, cN, W, r2, lo, hi)
    return "ok", d, mu


def _mp_polish(H, grad, G, cN, W, r2, lo, hi, dref, dps=50):
    """The working set of dref (bounds held where it sits on them, to 1e-9), the QP on it with
    t = r2 solved in mpmath with ``dps`` digits: (d, mu)."""
    import mpmath as mp
    mp.mp.dps = dps
    sc = 1.0 + np.abs(dref).max()
    Alo, Ahi = np.abs(dref - lo) <= 1e-9 * sc, np.abs(dref - hi) <= 1e-9 * sc
    F = ~(Alo | Ahi)
    dA = np.where(Alo, lo, np.where(Ahi, hi, 0.0))
    Hm_, gr_, G_, c_, W_ = (mp.matrix(H.tolist()), mp.matrix(grad.tolist()), mp.matrix(G.tolist()),
                            mp.matrix(cN.tolist()), mp.matrix(W.tolist()))
    K, kc = G_.T * W_ * G_, G_.T * W_ * c_
    fi = [i for i in range(len(grad)) if F[i]]

    def sol(mu):
        d = mp.matrix(dA.tolist())
        if fi:
            Hm = Hm_ + 2 * mu * K
            gm = gr_ + 2 * mu * kc + Hm * d
            A = mp.matrix(len(fi), len(fi))
            b = mp.matrix(len(fi), 1)
            for a, i in enumerate(fi):
                b[a] = -gm[i]
                for c, j in enumerate(fi):
                    A[a, c] = Hm[i, j]
            x = mp.lu_solve(A, b)
            for a, i in enumerate(fi):
                d[i] = x[a]
        return d

    def t(mu):
        e = c_ + G_ * sol(mu)
        return (e.T * W_ * e)[0]

    r2m = mp.mpf(r2)
    if t(0) <= r2m:
        mu = mp.mpf(0)
    else:
        a, b = mp.mpf(0), mp.mpf(1)
        while t(b) > r2m:
            a, b = b, 10 * b
        mu = mp.findroot(lambda v: t(v) - r2m, (a, b), solver="anderson")
    return np.array([float(v) for v in sol(mu)]), float(mu)


def _kkt(H, grad, G, cN, W, r2, lo, hi, d, mu):
    """The largest violation of the KKT conditions of the QP with the ellipsoid at (d, mu)."""
    e = cN + G @ d
    gl = H @ d + grad + 2.0 * mu * (G.T @ (W @ e))
    sc = 1.0 + np.abs(H @ d).max() + np.abs(grad).max() + np.abs(2.0 * mu * (G.T @ (W @ e))).max()
    at_lo = np.isclose(d, lo, rtol=0, atol=1e-10)
    at_hi = np.isclose(d, hi, rtol=0, atol=1e-10)
    free = ~(at_lo | at_hi)
    t = float(e @ W @ e)
    return max(np.abs(gl[free]).max(initial=0.0) / sc, np.maximum(-gl[at_lo & ~at_hi], 0.0).max(initial=0.0) / sc,
               np.maximum(gl[at_hi & ~at_lo], 0.0).max(initial=0.0) / sc, max(np.max(lo - d), np.max(d - hi), 0.0),
               abs(t / r2 - 1.0) if mu > 0 else max(t / r2 - 1.0, 0.0))


def _problem(name, seed, N, bfrac=0.7, hess="gauss-newton", kind=0):
    """A random instance of the exact step's QP: x0, U (in the box), weights, target, bounds,
    and the condensed QP of its linearization (H, grad J, G_N, c_N, the box of the step)."""
    model, p = _pred(name)
    n, m = model.n, model.m
    rng = np.random.default_rng(seed)
    scale = np.array([1.0, 1.0, 3.0, 3.0]) if name == "adip" else np.ones(n)
    x0 = rng.uniform(-1.0, 1.0, n) * scale
    U = rng.normal(size=(N, m)) * (0.2 if name == "adip" else 0.3)
    Q, R, P = model.Q, model.R * rng.uniform(0.05, 1.0), model.Q * rng.uniform(1.0, 100.0)
    xs, us = 0.1 * rng.normal(size=n), 0.02 * rng.normal(size=m)
    q = p.qp(x0, U, Q, R, P, xs, us, hessian=hess)
    d_free = np.linalg.solve(q["H"], -(q["H"] @ U.ravel() + q["g"]))
    big = np.abs((U.ravel() + d_free).reshape(N, m)).max(axis=0)
    frac = bfrac * rng.uniform(0.7, 1.0, m)
    lbi, ubi = -frac * big, frac * big * rng.uniform(0.6, 1.4, m)
    if kind == 1:
        lbi[0] = -np.inf                                 # one-sided
    elif kind == 2 and m > 1:
        lbi[-1], ubi[-1] = -np.inf, np.inf               # one input unbounded
    elif kind == 3:
        lbi[0] = ubi[0] = 0.5 * ubi[0]                   # a zero-width box
    lb, ub = np.tile(lbi, N), np.tile(ubi, N)
    U = np.clip(U.ravel(), lb, ub).reshape(N, m)
    q = p.qp(x0, U, Q, R, P, xs, us, hessian=hess)
    A = rng.normal(size=(n, n))
    W = A @ A.T + 0.3 * np.eye(n)
    H = q["H"]
    grad = H @ U.ravel() + q["g"]
    G, cN = q["Gamma"][-n:], q["X"][-1] - xs
    return dict(p=p, x0=x0, U=U, Q=Q, R=R, P=P, xs=xs, us=us, lb=lb, ub=ub, W=W, H=H, grad=grad, G=G, cN=cN,
                lo=lb - U.ravel(), hi=ub - U.ravel(), hess=hess, qhess=q["hessian"], N=N)


def _box_t(pr, W=None):
    """t of the box QP's solution (the ellipsoid ignored)."""
    W = pr["W"] if W is None else W
    d0 = _daqp_box(pr["H"], pr["grad"], pr["lo"], pr["hi"])
    e0 = pr["cN"] + pr["G"] @ d0
    return float(e0 @ W @ e0)


def _lib(pr, r2, W=None, method="auto", guess=None):
    info = {}
    W = pr["W"] if W is None else W
    dU, mu, used = pr["p"].terminal_direction(pr["x0"], pr["U"], pr["Q"], pr["R"], pr["P"], W, r2, pr["xs"],
                                              pr["us"], hessian=pr["hess"], lb=pr["lb"], ub=pr["ub"],
                                              method=method, info=info, guess=guess)
    return (None if dU is None else dU.ravel()), mu, used, info


def _t_of(pr, d, W=None):
    W = pr["W"] if W is None else W
    e = pr["cN"] + pr["G"] @ d
    return float(e @ W @ e)


def _cond_ok(pr):
    return np.linalg.cond(pr["H"]) < 1e8


# ----------------------------------------------------------------------------------------------
# 1. the secular path against the references: random instances, SISO and MIMO, mixed bounds
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["adip", "mimo3x2", "mimo2x3", "mimo4x3"])
@pytest.mark.parametrize("method", ["auto", "secular"])
def test_terminal_direction_equals_the_bisection_reference(name, method):
    """36 random instances per model (N = 2..11, both Hessians, bounds at 20-100 % of the
    unconstrained step, one-sided bounds, an unbounded input, a zero-width box, the ellipsoid
    shrunk to 5-90 % of the box QP's t): where the box and the ellipsoid meet (by a margin of
    1e-6 in t) the library's U and multiplier equal the bisection reference's to 1e-8; where they
    do not meet the library reports no step (never a U); the secular path alone either solves
    (status 1, same numbers) or reports failure."""
    rng = np.random.default_rng(len(name) * 31 + len(method))
    stats = {"ok": 0, "infeasible": 0, "active": 0}
    for k in range(36):
        N = int(rng.integers(2, 12))
        pr = _problem(name, 1000 + k, N, bfrac=float(rng.uniform(0.2, 1.0)),
                      hess=("gauss-newton", "exact")[k % 2], kind=k % 4)
        if not _cond_ok(pr):
            continue
        t0 = _box_t(pr)
        r2 = float(rng.uniform(0.05, 0.9)) * t0
        st, d, mu_ref = _reference(pr["H"], pr["grad"], pr["G"], pr["cN"], pr["W"], r2, pr["lo"], pr["hi"])
        dU, mu, used, info = _lib(pr, r2, method=method)
        if used is not None and used != pr["qhess"]:
            continue                                     # the box hid an indefinite direction
        if st == "ambiguous":
            continue
        if st == "infeasible":
            assert dU is None, (k, info, _t_of(pr, dU) / r2)
            stats["infeasible"] += 1
            continue
        if dU is None:
            assert method == "secular" and info["status"] == 0, (k, info)
            continue
        assert mu == pytest.approx(mu_ref, rel=1e-8, abs=1e-12), (k, info)
        assert np.abs(dU - d).max() <= 1e-8 * max(1.0, np.abs(d).max()), (k, info)
        assert _t_of(pr, dU) <= r2 * (1 + 1e-10)
        stats["ok"] += 1
        stats["active"] += int(np.any(np.isclose(dU, pr["lo"], atol=1e-12) | np.isclose(dU, pr["hi"], atol=1e-12)))
    assert stats["ok"] >= 12 and stats["infeasible"] >= 1 and stats["active"] >= 6, stats


def test_reference_agrees_with_cvxpy_clarabel():
    """The bisection reference itself against cvxpy + Clarabel (SOC form) on 8 well-scaled
    ADIP instances: the same U to 1e-6 (Clarabel's accuracy) -- the reference is not tuned to the
    library."""
    import cvxpy as cp
    done = 0
    for k in range(12):
        pr = _problem("adip", 50 + k, 6, bfrac=0.8)
        r2 = 0.5 * _box_t(pr)
        st, d, mu = _reference(pr["H"], pr["grad"], pr["G"], pr["cN"], pr["W"], r2, pr["lo"], pr["hi"])
        if st != "ok":
            continue
        Lh = np.linalg.cholesky(pr["H"])
        w, V = np.linalg.eigh(pr["W"])
        Sw = (V * np.sqrt(w)).T
        x = cp.Variable(len(d))
        cons = [cp.sum_squares(Sw @ (pr["cN"] + pr["G"] @ x)) <= r2, x >= pr["lo"], x <= pr["hi"]]
        cp.Problem(cp.Minimize(0.5 * cp.sum_squares(Lh.T @ x) + pr["grad"] @ x), cons).solve(
            solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        assert np.abs(np.asarray(x.value) - d).max() <= 1e-6 * max(1.0, np.abs(d).max())
        done += 1
    assert done >= 5


# ----------------------------------------------------------------------------------------------
# 2. degenerate geometry
# ----------------------------------------------------------------------------------------------

def _W_of(kind, seed, n):
    A = np.random.default_rng(seed + 100).normal(size=(n, n))
    W = A @ A.T + 0.5 * np.eye(n)
    Qo = np.linalg.qr(A)[0]
    if kind == "ill":
        return Qo @ np.diag(np.geomspace(1e-9, 1e3, n)) @ Qo.T
    if kind == "singular":
        return Qo @ np.diag([0.0] + list(np.geomspace(1e-3, 1e3, n - 1))) @ Qo.T
    if kind == "nearly-singular":
        return Qo @ np.diag([1e-15] + [1.0] * (n - 2) + [1e3]) @ Qo.T
    if kind == "huge":
        return 1e12 * W
    if kind == "tiny":
        return 1e-12 * W
    return W


@pytest.mark.parametrize("case", ["just-outside-1e-12", "just-outside-1e-15", "ill-W", "singular-W",
                                  "nearly-singular-W", "huge-W", "tiny-W", "meet-by-1e-6",
                                  "miss-by-1e-6", "miss-by-1e-9", "tiny-r2", "on-boundary"])
def test_degenerate_geometry(case):
    """6 ADIP instances (N = 8, bounds active) per case: the box QP's x_N just outside the
    ellipsoid (t(0) = r2 (1 + 1e-12), 1e-15: a tiny multiplier, or one where a bound's release
    is the root), W with condition 1e12, W singular (rank n - 1: the Cholesky of the secular
    path fails, the fallback solves), nearly singular, scaled by 1e12 or 1e-12, the box and the
    ellipsoid meeting by 1e-6 of t (a multiplier ~1e6), missing by 1e-6 or 1e-9 (no step may be
    reported), r2 = 1e-14 t(0), and the linearization point's x_N on the boundary
    (c_N' W c_N = r2).  Solved instances: U and mu to 1e-8 (mu 1e-6 for the near-miss),
    t <= r2 (1 + 1e-12); infeasible ones: no step."""
    n = 4
    solved = 0
    for seed in range(6):
        pr = _problem("adip", seed + 7, 8, bfrac=0.7)
        W = _W_of({"ill-W": "ill", "singular-W": "singular", "nearly-singular-W": "nearly-singular",
                   "huge-W": "huge", "tiny-W": "tiny"}.get(case, "plain"), seed, n)
        t0 = _box_t(pr, W)
        tm = _tmin(pr["G"], pr["cN"], W, pr["lo"], pr["hi"])
        r2 = {"just-outside-1e-12": t0 / (1 + 1e-12), "just-outside-1e-15": t0 / (1 + 1e-15),
              "meet-by-1e-6": tm * (1 + 1e-6), "miss-by-1e-6": tm * (1 - 1e-6), "miss-by-1e-9": tm * (1 - 1e-9),
              "tiny-r2": 1e-14 * t0, "on-boundary": float(pr["cN"] @ W @ pr["cN"])}.get(case, 0.5 * t0)
        dU, mu, used, info = _lib(pr, r2, W=W)
        if case.startswith("miss") or tm > r2 * (1 + 1e-9):      # the box and the ellipsoid do not meet
            assert dU is None, (seed, info, _t_of(pr, dU, W) / r2)
            continue
        if case == "on-boundary" and t0 <= r2:
            assert dU is not None and mu == 0.0
            solved += 1
            continue
        d, mu_ref = _bisect(pr["H"], pr["grad"], pr["G"], pr["cN"], W, r2, pr["lo"], pr["hi"])
        assert dU is not None, (seed, info)
        assert _t_of(pr, dU, W) <= r2 * (1 + 1e-12)
        if case == "just-outside-1e-15":                 # mu at the rounding floor of t(0) - r2
            assert abs(mu - mu_ref) <= 1e-10 * max(1.0, mu_ref)
        else:
            assert mu == pytest.approx(mu_ref, rel=1e-6 if case == "meet-by-1e-6" else 1e-8, abs=1e-13)
        assert np.abs(dU - d).max() <= 1e-8 * max(1.0, np.abs(d).max()), (seed, info)
        solved += 1
    if case.startswith("miss") or case == "tiny-r2":
        assert solved == 0
    else:
        assert solved >= 3


def _inst_b(seed, N=8, bfrac=0.7):
    """An ADIP instance with the same bound on every input (the box QP saturates several)."""
    model, p = _pred("adip")
    n = model.n
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-1, 1, n) * np.array([1, 1, 3, 3.0])
    U = rng.normal(size=(N, 1)) * 0.2
    Q, R, P = model.Q, model.R * rng.uniform(0.01, 1), model.Q * rng.uniform(1, 100)
    xs, us = 0.1 * rng.normal(size=n), 0.01 * rng.normal(size=1)
    q = p.qp(x0, U, Q, R, P, xs, us)
    b = float(bfrac * np.abs(U.ravel() + np.linalg.solve(q["H"], -(q["H"] @ U.ravel() + q["g"]))).max())
    U = np.clip(U, -b, b)
    q = p.qp(x0, U, Q, R, P, xs, us)
    A = np.random.default_rng(seed + 100).normal(size=(n, n))
    lb, ub = np.full(N, -b), np.full(N, b)
    return dict(p=p, x0=x0, U=U, Q=Q, R=R, P=P, xs=xs, us=us, lb=lb, ub=ub, W=A @ A.T + 0.5 * np.eye(n), H=q["H"],
                grad=q["H"] @ U.ravel() + q["g"], G=q["Gamma"][-n:], cN=q["X"][-1] - xs, lo=lb - U.ravel(),
                hi=ub - U.ravel(), hess="gauss-newton", qhess=q["hessian"], N=N)


@pytest.mark.xfail(strict=True, reason="secular path loses U/mu accuracy when the box and the ellipsoid barely "
                                       "meet (mu ~ 1e7): U off by 3.8e-7 where the conditioning allows 2e-8, mu by 2e-4")
def test_barely_meeting_box_and_ellipsoid_to_rounding():
    """The box and the ellipsoid meeting by 1e-8 of t (r2 = t_min (1 + 1e-8), multiplier 5e4..2e7,
    6 ADIP instances with one bound on every input): the library's U and mu against the mpmath
    solution (50 digits) on the bisection reference's working set, with tolerances of 1e-8 plus
    10x the change of the exact solution when r2 moves by 1e-14 relative (the problem's own
    conditioning, ~5e-7 relative for mu); x_N in the ellipsoid to 1e-13.  Found: instance 5:
    U off by 3.8e-7 (allowed 1.1e-8), mu by -2.0e-4 (allowed 5e-6), t = r2 (1 + 3.9e-12); at a
    gap of 1e-10 U is off by 3e-5 and mu by 14 %.  (The bisection over DAQP box QPs agrees with
    the mpmath solution to 1e-9.)"""
    bad = []
    for seed in range(6):
        pr = _inst_b(seed)
        W = pr["W"]
        tm = _tmin(pr["G"], pr["cN"], W, pr["lo"], pr["hi"])
        r2 = tm * (1 + 1e-8)
        d, mu_ref = _bisect(pr["H"], pr["grad"], pr["G"], pr["cN"], W, r2, pr["lo"], pr["hi"])
        dm, mum = _mp_polish(pr["H"], pr["grad"], pr["G"], pr["cN"], W, r2, pr["lo"], pr["hi"], d)
        dm2, mum2 = _mp_polish(pr["H"], pr["grad"], pr["G"], pr["cN"], W, r2 * (1 + 1e-14), pr["lo"], pr["hi"], d)
        assert np.abs(dm - d).max() <= 1e-8 * max(1.0, np.abs(d).max())   # the two references agree
        dU, mu, used, info = _lib(pr, r2, W=W)
        assert dU is not None, info
        tol = 1e-8 * max(1.0, np.abs(dm).max()) + 10 * np.abs(dm2 - dm).max()
        tol_mu = 1e-8 * mum + 10 * abs(mum2 - mum)
        err = np.abs(dU - dm).max()
        tv = _t_of(pr, dU, W) / r2 - 1.0
        if err > tol or abs(mu - mum) > tol_mu or tv > 1e-13:
            bad.append((seed, err, tol, mu / mum - 1.0, tol_mu / mum, tv))
    assert not bad, bad


# ----------------------------------------------------------------------------------------------
# 3. guessed working sets (warm from a previous, different problem) and the status-2 exit
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("radius", ["step", "raw"])
@pytest.mark.parametrize("name", ["adip", "mimo3x2"])
def test_guess_from_a_previous_different_problem(name, radius):
    """The working set of one instance's solution as the guess for the next (different x0, U,
    weights, bounds, W; N kept; r2 = (1 - 1e-7)^2, W scaled, as in the compiled step, whose
    caller takes t <= 1 as the set inactive, or any r2), as the compiled step does along a
    closed loop: the result is still the reference's (U and mu to 1e-8, or no step when they do not meet)."""
    rng = np.random.default_rng(77)
    prev = None
    compared = 0
    for k in range(30):
        pr = _problem(name, 3000 + k, 7, bfrac=float(rng.uniform(0.3, 1.0)), hess=("gauss-newton", "exact")[k % 2])
        if not _cond_ok(pr):
            continue
        if radius == "step":
            r2 = (1.0 - 1e-7) ** 2                   # the compiled step's radius, W scaled: t(0) = r2 / 0.1..0.9
            pr["W"] = pr["W"] * (r2 / float(rng.uniform(0.1, 0.9)) / _box_t(pr))
        else:
            r2 = float(rng.uniform(0.1, 0.9)) * _box_t(pr)     # any radius (terminal_direction's own)
        st, d, mu_ref = _reference(pr["H"], pr["grad"], pr["G"], pr["cN"], pr["W"], r2, pr["lo"], pr["hi"])
        guess = prev if prev is not None else rng.integers(-1, 2, size=pr["U"].shape)
        dU, mu, used, info = _lib(pr, r2, guess=guess, method=("auto", "secular")[k % 2])
        if used is not None and used != pr["qhess"]:
            continue
        if st == "infeasible":
            assert dU is None, (k, info)
        elif st == "ok" and dU is not None:
            assert mu == pytest.approx(mu_ref, rel=1e-8, abs=1e-12), (k, info)
            assert np.abs(dU - d).max() <= 1e-8 * max(1.0, np.abs(d).max()), (k, info)
            compared += 1
            Uf = pr["U"].ravel() + dU
            prev = np.where(Uf <= pr["lb"] + 1e-12, -1, np.where(Uf >= pr["ub"] - 1e-12, 1, 0)).reshape(pr["U"].shape)
        elif st == "ok":
            assert k % 2 == 1 and info["status"] == 0, (k, info)
    assert compared >= 10


def test_guess_status_two_respects_r2():
    """terminal_direction with r2 = 0.5 and a guessed working set whose own LQ solution lies
    inside t <= r2, the box QP's x_N at t = 0.8 (W scaled): the documented QP is 'subject also to
    (x_N - xs)' W (x_N - xs) <= r2'; without a guess the library solves it (mu > 0); with the
    guess it returned the box QP's solution with t = 0.8 > r2 (status 2, mu = 0), even where the
    reference shows that the box and the ellipsoid do not meet at all (a U reported for an
    infeasible QP).  Found by this attack (xfail), fixed in fafa67d (status 2 only for
    t <= tact = r2 in terminal_direction)."""
    bad = []
    for seed in range(40):
        pr = _problem("adip", seed, 8, bfrac=0.5)
        W = pr["W"] / _box_t(pr) * 0.8
        r2 = 0.5
        st, d, mu_ref = _reference(pr["H"], pr["grad"], pr["G"], pr["cN"], W, r2, pr["lo"], pr["hi"])
        if st == "ambiguous":
            continue
        dn, mun, _, infon = _lib(pr, r2, W=W)                 # no guess: the QP with t <= r2
        if st == "ok":
            assert dn is not None and np.abs(dn - d).max() <= 1e-8 * max(1.0, np.abs(d).max())
        else:
            assert dn is None
        dU, mu, used, info = _lib(pr, r2, W=W, guess=np.zeros(pr["U"].shape, int))
        if dU is not None and _t_of(pr, dU, W) > r2 * (1 + 1e-9):
            bad.append((seed, st, info, round(_t_of(pr, dU, W), 3)))
    assert not bad, bad


# ----------------------------------------------------------------------------------------------
# 4. the closed loop: the one-call step (secular path) vs the condensed path and vs numba
# ----------------------------------------------------------------------------------------------

def _mimo_terminal(model, alpha):
    """Constant terminal ingredients for the MIMO model: a weak terminal weight 0.1 Q, the LQR
    gain at rho = 0 and the set x' (P_lqr / alpha) x <= 1 (small: active from x0 = 0.4)."""
    from scipy.linalg import solve_discrete_are

    from lpvcert.runtime.terminal import Terminal
    A, B = model.AB(np.zeros(model.n_rho))
    P = solve_discrete_are(A, B, model.Q, model.R)
    F = -np.linalg.solve(model.R + B.T @ P @ B, B.T @ P @ A)
    return Terminal.constant_ingredients(0.1 * np.asarray(model.Q), F, W=P / alpha)


@pytest.mark.parametrize("sched_u", [True, False], ids=["rho-of-x-and-u", "rho-of-x"])
@pytest.mark.parametrize("hess", ["gauss-newton", "exact"])
def test_exact_mimo_closed_loop_riccati_equals_condensed(sched_u, hess):
    """A 3-state 2-input model (scheduling on x1 u1 or x1, and x2), a small terminal set active
    on the first steps, iterated to convergence (30 iterations, tol 1e-12): the one-call step
    (Riccati recursion, working sets of two inputs, the secular path) and the condensed path
    give the same inputs to 1e-7 and the same terminal activity over 8 steps; on an active step
    the converged prediction's x_N (the model layer's rollout) lies on the ellipsoid to 1e-7; no
    hand-back, no regula falsi."""
    model = _cached(("mimo-cl", sched_u), lambda: _mimo(3, 2, f"w5-cl-3x2-{int(sched_u)}", sched_u=sched_u))
    term = _mimo_terminal(model, 0.01)
    from lpvcert.runtime.exact import ExactController
    cs = {st: ExactController(model, 8, terminal=term, iterations=30, tol=1e-12, kkt_tol=1e-11, hessian=hess, step=st,
                              backend="python") for st in ("riccati", "condensed")}
    W = np.asarray(cs["riccati"].ws.W)
    x = np.full(model.n, 0.4)
    active = 0
    for k in range(8):
        a, b = cs["riccati"].step(x), cs["condensed"].step(x)
        assert a.flag == "" and b.flag == "", (k, a.flag, b.flag)
        assert a.terminal_active == b.terminal_active, k
        assert np.abs(a.U - b.U).max() <= 1e-7, k
        if a.terminal_active:
            active += 1
            xs = x
            for u in np.asarray(a.U):
                A, B = model.AB(model.schedule(xs, u))
                xs = A @ xs + B @ u
            assert float(xs @ W @ xs) == pytest.approx((1 - 1e-7) ** 2, abs=1e-7), k
        A, B = model.AB(model.schedule(x, a.u))
        x = A @ x + B @ a.u
    assert active >= 2
    assert cs["riccati"].engine.handbacks == 0 and cs["riccati"].engine.terminal_fallbacks == 0


@pytest.mark.parametrize("hess", ["gauss-newton", pytest.param("exact", marks=pytest.mark.slow)])
def test_exact_adip_closed_loop_from_several_states(adip_const, hess):
    """The certified ADIP (N = 40, 2 iterations), from three states (the ellipsoid active on most
    steps, changing working sets, and one start where it is inactive): the one-call step and the
    condensed path give the same inputs to 1e-8 and the same activity over 5 steps (plant: the
    nonlinear equations), with the same multiplier to 1e-6."""
    from lpvcert.runtime import engine as E
    from lpvcert.runtime.exact import ExactController
    v = adip_const
    for x0 in ([0.7, 0.0, 0.5, 0.0], [-0.8, 0.1, 0.0, 0.0], [0.85, -0.05, -0.3, 0.2]):
        cs = {st: ExactController(v.model, 40, certificate=v, tol=1e-8, iterations=2, kkt_tol=1e-6, hessian=hess,
                                  step=st, backend="python") for st in ("riccati", "condensed")}
        x = np.array(x0, float)
        for k in range(5):
            a, b = cs["riccati"].step(x), cs["condensed"].step(x)
            assert a.flag == b.flag == "", (x0, k)
            assert a.terminal_active == b.terminal_active, (x0, k)
            assert np.abs(a.U - b.U).max() <= 1e-8, (x0, k)
            if a.terminal_active:
                assert cs["riccati"].ws.sc[E.SC_MU] == pytest.approx(cs["condensed"].ws.sc[E.SC_MU], rel=1e-6)
            x = v.model.plant_step(x, a.u, substeps=10, use_nonlinear=True)
        assert cs["riccati"].engine.handbacks == 0


def test_exact_adip_tracking_with_the_set_active_riccati_equals_condensed(adip_const):
    """Tracking with the ellipsoid centred at the target: the certified ADIP from (0.9, 0, 0, 0),
    regulation for 2 steps, then (xs, us) = ((0.05, 0, 0, 0), its steady input): the one-call
    step (compiled when numba imports) and the condensed path (Python) give the same inputs to
    1e-7 and the same activity over 7 steps (active on the first five), no hand-back."""
    from lpvcert.runtime.exact import ExactController
    v = adip_const
    model = v.model
    xs = np.array([0.05, 0.0, 0.0, 0.0])
    A, B = model.AB(model.schedule(xs, np.zeros(1)))
    us = np.linalg.lstsq(B, (np.eye(4) - A) @ xs, rcond=None)[0]
    assert np.abs((np.eye(4) - A) @ xs - B @ us).max() <= 1e-12
    cs = {st: ExactController(model, 40, certificate=v, tol=1e-8, iterations=2, kkt_tol=1e-6, hessian="gauss-newton",
                              step=st, backend=("numba" if _numba() else "python") if st == "riccati" else "python")
          for st in ("riccati", "condensed")}
    x = np.array([0.9, 0.0, 0.0, 0.0])
    active = 0
    for k in range(7):
        tgt = (xs, us) if k >= 2 else (None, None)
        a, b = cs["riccati"].step(x, *tgt), cs["condensed"].step(x, *tgt)
        assert a.flag == b.flag == "", k
        assert a.terminal_active == b.terminal_active, k
        assert np.abs(a.U - b.U).max() <= 1e-7, k
        active += int(a.terminal_active)
        x = model.plant_step(x, a.u, substeps=10, use_nonlinear=True)
    assert active >= 4 and cs["riccati"].engine.handbacks == 0


@needs_numba
def test_exact_adip_numba_equals_python_backend_with_the_set_active(adip_const):
    """The compiled one-call exact step (numba) and the same generated code run as Python, on
    the certified ADIP from x0 = (0.9, 0, 0, 0) (the ellipsoid active, 2 GN iterations, N = 40),
    with a nan state at step 3 and a 1e300 state at step 6 (flagged, u finite in the box): the
    same inputs to 1e-10 on every step (flagged ones included), the same flags and activity, the
    same multiplier to 1e-9 on the active steps."""
    from lpvcert.runtime import engine as E
    from lpvcert.runtime.exact import ExactController
    v = adip_const
    cs = [ExactController(v.model, 40, certificate=v, tol=1e-8, iterations=2, kkt_tol=1e-6, hessian="gauss-newton",
                          backend=b) for b in ("numba", "python")]
    x = np.array([0.9, 0.0, 0.0, 0.0])
    active = 0
    for k in range(9):
        xin = {3: np.array([np.nan, 0.0, 0.0, 0.0]), 6: np.array([0.9, 1e300, 0.0, 0.0])}.get(k, x)
        with np.errstate(all="ignore"):
            a, b = cs[0].step(xin), cs[1].step(xin)
        assert a.flag == b.flag, (k, a.flag, b.flag)
        for r in (a, b):
            assert np.all(np.isfinite(r.u)) and np.all(r.u >= cs[0].u_lo) and np.all(r.u <= cs[0].u_hi)
        assert np.abs(a.u - b.u).max() <= 1e-10, k
        if k in (3, 6):
            assert a.flag != ""
            continue
        assert a.terminal_active == b.terminal_active, k
        if a.terminal_active:
            active += 1
            assert np.abs(a.U - b.U).max() <= 1e-10, k
            assert cs[0].ws.sc[E.SC_MU] == pytest.approx(cs[1].ws.sc[E.SC_MU], rel=1e-9)
        x = v.model.plant_step(x, a.u, substeps=10, use_nonlinear=True)
    assert active >= 4


def test_exact_recovers_after_a_transient_wild_state(adip_const):
    """A sensor glitch: x = (0.9, 1000, 0, 0) for one step in the certified ADIP loop (exact,
    numba or python backend alike; the plain qLMPC controller of the same certificate recovers
    on the second step after it).  From the second step after the glitch on, wherever a cold
    exact controller is unflagged at the loop's state, the warm one must be unflagged too.
    Found by this attack (xfail), fixed in d7df1d1 (a warm step that fell back is retried from
    the cold start): steps 4..9 were flagged 'qp failed (clarabel: PrimalInfeasible); applied
    the certified feasible candidate' -- the candidate carried the glitch step's prediction
    (x_N+1 nan, then (-1.3, 5.2, -17.8, 54.6)) -- while a cold controller solved steps 4..8
    unflagged."""
    from lpvcert.runtime.exact import ExactController

    def mk():
        return ExactController(adip_const.model, 40, certificate=adip_const, tol=1e-8, iterations=2, kkt_tol=1e-6,
                               hessian="gauss-newton", backend="numba" if _numba() else "python")
    c = mk()
    x = np.array([0.9, 0.0, 0.0, 0.0])
    bad = []
    for k in range(9):
        xin = np.array([0.9, 1000.0, 0.0, 0.0]) if k == 3 else x
        cold = mk().step(x) if k >= 5 else None
        with np.errstate(all="ignore"):
            r = c.step(xin)
        assert np.all(np.isfinite(r.u)) and np.all(np.abs(r.u) <= 0.5)
        if cold is not None and cold.flag == "" and r.flag != "":
            bad.append((k, r.flag[:60]))
        if k != 3:
            x = adip_const.model.plant_step(x, r.u, substeps=10, use_nonlinear=True)
    assert not bad, bad


def test_exact_soc_margin_closed_loop_riccati_equals_condensed(adip_const):
    """soc_margin = 0.3 (the active set solved to t <= 0.49, the set taken as inactive when the
    box QP's x_N has t <= 1): the one-call step and the condensed path on the same closed loop
    (certified ADIP, N = 40, 2 GN iterations, from (0.9, 0, 0, 0)): the same activity and inputs
    to 1e-7 over 6 steps (kkt_tol 1e-6).  Found by this attack (xfail): at step 3 the box QP's t
    is 0.89; the condensed path takes it (inactive, u = -0.5), the one-call step, which tried
    the previous working set first, returned the t = 0.49 solution (u = -0.426); fixed in
    fafa67d."""
    from lpvcert.runtime.exact import ExactController
    v = adip_const
    cs = {st: ExactController(v.model, 40, certificate=v, tol=1e-8, iterations=2, kkt_tol=1e-6, soc_margin=0.3,
                              hessian="gauss-newton", step=st, backend="python") for st in ("riccati", "condensed")}
    x = np.array([0.9, 0.0, 0.0, 0.0])
    for k in range(6):
        a, b = cs["riccati"].step(x), cs["condensed"].step(x)
        assert a.flag == b.flag == ""
        assert a.terminal_active == b.terminal_active, (k, a.terminal_value, b.terminal_value)
        assert np.abs(a.U - b.U).max() <= 1e-7, k
        x = v.model.plant_step(x, a.u, substeps=10, use_nonlinear=True)


# ----------------------------------------------------------------------------------------------
# 5. the numpy engine: AB_block of hostile models (the ast-rewritten monomials, the GEMM)
# ----------------------------------------------------------------------------------------------

def _hostile(name, A, B, params=("rho1", "rho2"), sched=None, time_="discrete", n=2, m=1, box=None):
    spec = {"name": name, "type": "state-space", "time": time_,
            "states": [f"x{i + 1}" for i in range(n)], "inputs": [f"u{j + 1}" for j in range(m)],
            "parameters": list(params), "matrices": {"A": A, "B": B},
            "scheduling": sched or {p: f"x{i + 1}" for i, p in enumerate(params)},
            "parameter_set": box or {p: [-1.0, 1.0] for p in params},
            "input_bounds": {f"u{j + 1}": [-1.0, 1.0] for j in range(m)},
            "cost": {"Q": np.eye(n).tolist(), "R": (0.1 * np.eye(m)).tolist()}}
    if time_ == "continuous":
        spec["discretization"] = {"method": "taylor", "order": 4, "Ts": 0.05}
    return model_from_dict(spec)


HOSTILE_EXPR = {
    "abs-sign": ([["1 + 0.1*abs(rho1)", "0.2*sign(rho2)"], ["0.05*abs(rho1*rho2)", "0.9 - 0.1*sign(rho1)*abs(rho2)"]],
                 [["0.1 + 0.01*abs(rho2)"], ["1"]]),
    "exp-log": ([["exp(0.1*rho1)", "0.1*log(2 + rho2)"], ["0.01*exp(-rho1**2)", "0.8 + 0.05*log(3 + rho1*rho2)"]],
                [["0.1"], ["0.2*exp(rho2)"]]),
    "powers": ([["1 + 0.1*rho1**3", "0.1*sqrt(1.5 + rho2)"], ["0.01*(2 + rho1)**(-2)", "0.8 + 0.05*(2 + rho2)**(1/3)"]],
               [["0.1*(1.5 + rho1)**0.5"], ["0.2/(2 + rho2)"]]),
    "fractional": ([["1 + 0.1*(2 + rho1)**(-0.5)", "0.1*(3 + rho2)**(2.5)"], ["0.01*(2 + rho1)**(-1.5)",
                                                                           "0.8 + 0.05*rho2**4"]],
                   [["0.1*(2.5 + rho1)**(-1)"], ["0.2"]]),
    "nested": ([["1 + 0.1*sin(cos(exp(0.3*rho1)))", "0.1*tanh(sinh(rho2))"],
                ["0.01*atan2(rho1, 2 + rho2)", "0.8 + 0.05*acos(0.5*rho1)*asin(0.3*rho2)"]],
               [["0.1*cosh(rho1)*atan(rho2)"], ["0.2*tan(0.5*rho1)"]]),
    "sinc-pi-E": ([["1 + 0.1*sinc(pi*rho1)", "0.1*E*rho2"], ["0.01*sinc(rho1)*sin(rho1)", "0.8 + pi*0.01*rho2*sinc(rho2)"]],
                  [["0.1*sinc(rho1 + rho2)"], ["sqrt(2)*0.1"]]),
    "negative-coefficients": ([["1 - 0.1*rho1", "-0.1*rho2*rho1"], ["-0.01*rho1**2", "0.8 - 0.05*rho2/3"]],
                              [["-0.1*rho1"], ["-2*rho2"]]),
    "constants-only": ([["1", "0.1"], ["0", "0.9"]], [["0.1"], ["1"]]),
    "unused-parameter": ([["1 + 0.1*rho1", "0.1"], ["0", "0.9"]], [["0.1"], ["1"]]),
}


def _hostile_model(name, t):
    def make():
        A, B = HOSTILE_EXPR[name]
        if name == "unused-parameter":                   # rho3 = u1 appears nowhere in A, B
            return _hostile(f"w5-{name}-{t}", A, B, params=("rho1", "rho2", "rho3"), time_=t,
                            sched={"rho1": "x1", "rho2": "x2", "rho3": "u1"})
        return _hostile(f"w5-{name}-{t}", A, B, time_=t)
    return _cached(("hostile", name, t), make)


def _many_monomials_model(t, k=8):
    terms = [f"0.001*rho1**{i}*rho2**{j}" for i in range(k) for j in range(k) if i + j > 0]
    A = [["1.0 + " + " + ".join(terms[0::3]), "0.1", "0"], ["0", "0.9 + " + " + ".join(terms[1::3]), "0.1"],
         ["0", "0", "0.8 + " + " + ".join(terms[2::3])]]
    return _cached(("many", t), lambda: _hostile(f"w5-many-{t}", A, [["0.1"], ["0"], ["1"]], time_=t, n=3))


def _many255_model(t):
    """255 monomials rho1^i rho2^j (i, j < 16) spread over the 16 entries of a 4 x 4 A."""
    terms = [f"0.0001*rho1**{i}*rho2**{j}" for i in range(16) for j in range(16) if i + j > 0]
    A = [[("1.0" if r == c else "0.05") + " + " + " + ".join(terms[(r * 4 + c)::16]) for c in range(4)] for r in range(4)]
    return _cached(("many255", t), lambda: _hostile(f"w5-many255-{t}", A, [["0.1"], ["0"], ["0"], ["1"]], time_=t, n=4))


def _hmodel(name, t):
    if name == "many":
        return _many_monomials_model(t)
    if name == "many255":
        return _many255_model(t)
    return _hostile_model(name, t)


def _points(model):
    box = np.asarray(model.parameter_set, float).reshape(-1, 2)
    lo, hi = box[:, 0], box[:, 1]
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    pts = [np.array(c) for c in itertools.product(*box)] + [mid, mid + 1.4 * half, mid - 1.4 * half,
                                                             mid + 0.999 * half, mid + 7.0 * half]
    rng = np.random.default_rng(3)
    pts += list(mid + half * rng.uniform(-1.3, 1.3, size=(9, len(mid))))
    pts += [np.zeros(len(mid)), np.full(len(mid), -0.0), np.full(len(mid), 5e-324), np.full(len(mid), 1e-300)]
    return np.array(pts)


def _ab_ref(model, rho):
    with np.errstate(all="ignore"):
        A0, B0 = model.AB(rho)
    return np.hstack([np.asarray(A0, float), np.asarray(B0, float)])


HOSTILE_IDS = [(nm, t) for t in ("discrete", "continuous") for nm in HOSTILE_EXPR] + [
    ("many", "discrete"), ("many", "continuous"), ("many255", "discrete"), ("many255", "continuous")]


@pytest.mark.parametrize("name,t", HOSTILE_IDS, ids=[f"{a}-{b}" for a, b in HOSTILE_IDS])
def test_AB_block_of_hostile_models_equals_the_model_layer(name, t):
    """kernel.AB_block on K points (the box corners, the centre, points 1.4x and 7x outside the
    box, random ones, 0, -0.0, the smallest denormal, 1e-300) against the model layer's
    A(rho), B(rho) one point at a time, to 1e-12 of the row's scale, for K = all, 2 and 5, for
    models with abs, sign, exp, log, integer, negative and fractional powers, nested functions,
    sinc with pi and E, negative coefficients, constants only, a parameter that appears nowhere
    (scheduled on the input), 63 and 255 monomials; points where the model's [A | B] has a non-finite
    entry are left to the next test."""
    from lpvcert.runtime.controller import NumpyKernel
    model = _hmodel(name, t)
    k = NumpyKernel(model)
    P = _points(model)
    n, m = model.n, model.m
    compared = 0
    for rho in (P, P[:2], P[:5]):
        out = np.full((len(rho), n, n + m), np.nan)
        with np.errstate(all="ignore"):
            k.AB_block(np.ascontiguousarray(rho), out)
        for i, r in enumerate(rho):
            ref = _ab_ref(model, r)
            if not np.isfinite(ref).all():
                continue
            s = max(1.0, float(np.abs(ref).max()))
            assert np.abs(out[i] - ref).max() <= 1e-12 * s, (name, t, r)
            compared += 1
    assert compared >= 20


@pytest.mark.parametrize("name,t", [(a, b) for a, b in HOSTILE_IDS if a not in ("constants-only",)],
                         ids=[f"{a}-{b}" for a, b in HOSTILE_IDS if a not in ("constants-only",)])
def test_rewritten_monomials_equal_the_lambdified_ones_bit_for_bit_everywhere(name, t):
    """Where the ast rewrite of the monomials was accepted (checked only at random points in the
    box), AB_block with it and with the lambdified function (a second kernel, the rewrite
    switched off) give the same numbers bit for bit -- nan, inf and signed zeros included -- at
    points outside the box, at +-inf, nan, -0.0, denormals and 1e300."""
    from lpvcert.runtime.controller import NumpyKernel
    model = _hmodel(name, t)
    k1, k2 = NumpyKernel(model), NumpyKernel(model)
    k2._fmono_into = None
    P = _points(model)
    extra = np.array([[np.inf, 0.5], [-np.inf, -0.5], [np.nan, 0.1], [1e300, -1e300], [-0.0, 0.0],
                      [2.5e-320, -2.5e-320], [3.0, -3.0], [-2.0, -2.5]])
    extra = np.hstack([extra, np.zeros((len(extra), model.n_rho - 2))]) if model.n_rho > 2 else extra
    P = np.vstack([P, extra])
    n, m = model.n, model.m
    a = np.full((len(P), n, n + m), 7.0)
    b = np.full((len(P), n, n + m), 7.0)
    with np.errstate(all="ignore"):
        k1.AB_block(np.ascontiguousarray(P), a)
        k2.AB_block(np.ascontiguousarray(P), b)
    buf = k1._lean.get(len(P))
    used = buf is not None and buf[7] is not None
    assert np.array_equal(a, b, equal_nan=True), (name, t, used)
    assert np.array_equal(np.signbit(a), np.signbit(b)), (name, t, used)


@pytest.mark.parametrize("expr", ["Max(r1, r2)", "Min(r1, r2)", "Piecewise((r1, r1 > 0), (r2, True))",
                                  "Heaviside(r1)", "Abs(r1)*sign(r2)", "exp(r1)*log(r2)", "r1**(-2)",
                                  "r1**Rational(1, 3)", "r1**Float(-0.5)", "r1**2.5", "sqrt(r1)", "1/r1",
                                  "atan2(r1, r2)", "sinc(r1)", "r1**2*r2**-1", "sin(1)*r1", "cos(r2)**2"])
def test_into_buffers_reproduces_or_refuses_sympy_functions(expr):
    """kernel._into_buffers on the lambdified code of a monomial list with functions the
    rewrite may not know (Max, Min, Piecewise, Heaviside, Abs, sign, fractional and negative
    powers, ...): it either refuses (None) or gives the lambdified values bit for bit at 64
    points including +-inf, nan, +-0.0, denormals, 1e300 and negative numbers (in place into
    the given rows, twice in a row: no state kept between calls)."""
    import sympy as sp

    from lpvcert.runtime import kernel as KM
    r1, r2 = sp.symbols("r1 r2")
    e = sp.sympify(expr, locals={"r1": r1, "r2": r2})
    lpvsinc = sp.Function("lpvsinc")
    monos = [e.replace(sp.sinc, lambda a: lpvsinc(a, sp.sin(a))), r1 * r2, r2]
    f = sp.lambdify([r1, r2], monos, modules=KM._MONO_MODULE, cse=True)
    res = KM._into_buffers(f, len(monos))
    if res is None:
        return
    g, nb = res
    rng = np.random.default_rng(9)
    special = np.array([np.inf, -np.inf, np.nan, 0.0, -0.0, 5e-324, -5e-324, 1e300, -1e300, 2.0, -2.0, 0.5])
    v1 = np.concatenate([special, rng.normal(size=20), special[::-1], rng.uniform(-3, 3, 20)])
    v2 = np.concatenate([special[::-1], rng.uniform(-3, 3, 20), special, rng.normal(size=20)])
    K = len(v1)
    bufs = [np.empty(K) for _ in range(nb)]
    for _ in range(2):
        out = np.full((len(monos), K), 3.0)
        with np.errstate(all="ignore"):
            g(v1, v2, out, bufs)
            ref = np.array([np.broadcast_to(np.asarray(v, float), (K,)) for v in f(v1, v2)])
        assert np.array_equal(out, ref, equal_nan=True), expr
        assert np.array_equal(np.signbit(out), np.signbit(ref)), expr
        v1, v2 = v2, v1


@pytest.mark.xfail(strict=True, reason="AB_block (monomial GEMM, K > 1): one infinite monomial makes every entry "
                                       "of [A | B] nan (0 * inf in the GEMM); the model layer's other entries are finite")
def test_AB_block_one_infinite_entry_does_not_poison_the_others():
    """A discrete model with B11 = 0.1/(2.5 + rho1): at rho1 = -2.5 (outside the box [-1, 1])
    the model layer gives B11 = inf and finite values elsewhere; AB_block (K = 3, the GEMM of
    monomials) must give the same finite entries.  Found: every entry of [A | B] at that point
    is nan (the inf monomial times the zero coefficients of the other entries)."""
    from lpvcert.runtime.controller import NumpyKernel
    model = _hostile_model("fractional", "discrete")
    k = NumpyKernel(model)
    P = np.array([[0.1, 0.2], [-2.5, 0.3], [0.5, -0.5]])
    out = np.full((3, model.n, model.n + model.m), 7.0)
    with np.errstate(all="ignore"):
        k.AB_block(P, out)
    ref = _ab_ref(model, P[1])
    assert not np.isfinite(ref).all()                    # the reference: B11 = inf, the rest finite
    fin = np.isfinite(ref)
    assert np.abs(out[1][fin] - ref[fin]).max() <= 1e-12 * max(1.0, float(np.abs(ref[fin]).max()))


# ----------------------------------------------------------------------------------------------
# 6. the numpy engine's closed loop (the straight-line step) vs the compiled engine and vs an
#    independent condensed QP at the step's own scheduling
# ----------------------------------------------------------------------------------------------

def _condensed(model, rho, x0, Q, R, P, xs, us):
    """H, g, free response (N, n) and Gamma blocks (N, n, N m) of (3.7) from the model layer."""
    N = rho.shape[0]
    n, m = model.n, model.m
    A, B = model.AB(np.atleast_2d(rho))
    A, B = np.asarray(A).reshape(N, n, n), np.asarray(B).reshape(N, n, m)
    Phi, G, M = np.zeros((N, n, n)), np.zeros((N, n, N * m)), np.eye(n)
    for i in range(N):
        M = A[i] @ M
        Phi[i] = M
        if i > 0:
            G[i] = A[i] @ G[i - 1]
        G[i][:, i * m:(i + 1) * m] = B[i]
    free = Phi @ x0
    Qb = [Q] * (N - 1) + [P]
    H = 2.0 * np.kron(np.eye(N), R)
    g = -2.0 * np.kron(np.ones(N), R @ us)
    for i in range(N):
        H += 2.0 * G[i].T @ Qb[i] @ G[i]
        g += 2.0 * G[i].T @ Qb[i] @ (free[i] - xs)
    return 0.5 * (H + H.T), g, free, G


def _reference_step(c, r, x0, xs, us):
    """The QP of the controller's last iteration rebuilt here at the step's own scheduling r.rho:
    the box QP by DAQP; if its x_N leaves the terminal set (t > 1), the QP with the ellipsoid
    t <= (1 - soc_margin)^2 by the multiplier bisection.  Returns (U, ellipsoid active)."""
    model = c.model
    xs = np.zeros(model.n) if xs is None else np.asarray(xs, float)
    us = np.zeros(model.m) if us is None else np.asarray(us, float)
    H, g, free, G = _condensed(model, np.asarray(r.rho), x0, c.Q, c.R, np.asarray(c.ws.P), xs, us)
    d0 = _daqp_box(H, g, c.lb, c.ub)
    if not c.use_terminal_set:
        return d0, False
    W = np.asarray(c.ws.W)
    cN = free[-1] - xs
    e = cN + G[-1] @ d0
    if e @ W @ e <= 1.0:
        return d0, False
    d, _ = _bisect(H, g, G[-1], cN, W, (1 - c.soc_margin) ** 2, c.lb, c.ub)
    return d, True


def _target(model, a):
    """A steady-state pair near (x1 = a, 0, ...): us by least squares on (I - A) xs = B us."""
    xs = np.zeros(model.n)
    xs[0] = a
    A, B = model.AB(model.schedule(xs, np.zeros(model.m)))
    return xs, np.linalg.lstsq(B, (np.eye(model.n) - A) @ xs, rcond=None)[0]


def _advance(model, x, u):
    if model.time == "continuous" and model.spec.get("nonlinear"):
        return model.plant_step(x, u, substeps=10, use_nonlinear=True)
    A, B = model.AB(model.schedule(x, u))                # the discrete qLPV model
    return A @ x + B @ u


ENGINE_CASES = [("adip.corollary-3.1.constant", None, [0.3, 0.0, 0.5, 0.0], 30),
                ("adip.corollary-3.1.affine", None, [0.6, 0.0, -0.5, 0.0], 30),
                ("example_3_2.corollary-3.1", None, [0.1, -0.1], 10),
                ("example_3_2.theorem-3.2", None, [-0.1, 0.15], 10),
                (None, "adip_full", [0.2, 0.05, 0.0, 0.1], 25)]


@needs_numba
@pytest.mark.parametrize("cert,mname,x0,N", ENGINE_CASES, ids=[c or m for c, m, _, _ in ENGINE_CASES])
def test_numpy_engine_closed_loop_vs_numba_and_condensed_reference(cert, mname, x0, N):
    """24 closed-loop steps per example (certified ADIP constant/affine, Example 3.2 by
    Corollary 3.1 and Theorem 3.2, uncertified adip_full): regulation, then a
    target (xs, us), another target, regulation again (the straight-line step hands tracking to
    run() and resets the Condenser's target after it), with iterations 2 -> 3 and tol 1e-6 ->
    1e-9 changed in the middle.  The numpy engine equals the compiled engine (U to 1e-7, the
    same flags) and, on every step, the QP rebuilt here at the step's own scheduling from the
    model layer (DAQP; the ellipsoid by the bisection when active) to 1e-7."""
    from lpvcert.model import load_model
    from lpvcert.runtime import load_verified
    if cert:
        v = load_verified(os.path.join(ROOT, "certificates", cert + ".json"), prove=False)
        model = v.model
        cs = [Controller.from_certificate(v, horizon=N, backend=b) for b in ("numpy", "numba")]
    else:
        model = load_model(os.path.join(EX, mname + ".toml"))
        cs = [Controller.uncertified(model, N, backend=b) for b in ("numpy", "numba")]
    x = np.array(x0, float)
    lean_steps = 0
    for k in range(24):
        phase = k // 6
        xs, us = (_target(model, (0.05, -0.03)[phase - 1] * (1 if model.n == 4 else 0.4))
                  if phase in (1, 2) else (None, None))
        if k == 14:
            for c in cs:
                c.L, c.tol = 3, 1e-9
        a, b = (c.step(x, xs=xs, us=us) for c in cs)
        assert a.flag == b.flag, (k, a.flag, b.flag)
        assert np.abs(np.asarray(a.U) - np.asarray(b.U)).max() <= 1e-7, k
        if not a.flag:
            d, _ = _reference_step(cs[0], a, x, xs, us)
            assert np.abs(np.asarray(a.U).ravel() - d).max() <= 1e-7, k
        lean_steps += int(cs[0].engine._lean_step is not None and xs is None)
        x = _advance(model, x, a.u)
    if cert != "adip.corollary-3.1.affine":              # affine W(rho): never the straight-line step
        assert lean_steps >= 6


HOSTILE_LOOP = [("exp-log", "discrete", True), ("fractional", "discrete", True), ("abs-sign", "discrete", True),
                ("unused-parameter", "discrete", True), ("abs-sign", "discrete", False), ("nested", "continuous", False),
                ("sinc-pi-E", "continuous", False), ("exp-log", "continuous", False)]


@pytest.mark.parametrize("name,t,term", HOSTILE_LOOP, ids=[f"{a}-{b}-{'set' if c else 'noset'}" for a, b, c in HOSTILE_LOOP])
def test_numpy_engine_hostile_models_vs_condensed_reference(name, t, term):
    """Hostile models (rewritten monomials: exp/log, fractional and negative powers, negative
    coefficients, abs/sign, nested functions, sinc; a parameter scheduled on the input that
    appears nowhere: no straight-line step), N = 12, 2 iterations, 12 closed-loop steps with a
    target in the middle, with a terminal set x' (P_lqr / 0.05) x <= 1 or without: every
    unflagged step's U equals the QP rebuilt here at the step's own scheduling to 1e-8 (1e-7
    with the ellipsoid active)."""
    from scipy.linalg import solve_discrete_are

    from lpvcert.runtime.terminal import Terminal
    model = _hostile_model(name, t)
    terminal = None
    if term:
        A, B = model.AB(np.zeros(model.n_rho))
        P = solve_discrete_are(A, B, model.Q, model.R)
        F = -np.linalg.solve(model.R + B.T @ P @ B, B.T @ P @ A)
        terminal = Terminal.constant_ingredients(P, F, W=P / 0.05)
    c = Controller(model, 12, terminal=terminal, iterations=2, backend="numpy")
    x = np.array([0.3, -0.2])
    checked = 0
    for k in range(12):
        xs, us = _target(model, 0.05) if 4 <= k < 8 else (None, None)
        with np.errstate(all="ignore"):
            r = c.step(x, xs=xs, us=us)
        if not r.flag:
            d, active = _reference_step(c, r, x, xs, us)
            assert np.abs(np.asarray(r.U).ravel() - d).max() <= (1e-7 if active else 1e-8), k
            checked += 1
        x = _advance(model, x, r.u)
    assert checked >= 8


@pytest.mark.parametrize("horizon", [1, 2, 3, 7, 8, 9, 16, 17, 31, 32, 33, 64, 65, 127])
def test_numpy_engine_horizons_two_lag_storages(horizon):
    """Example 3.2 (certified, terminal set) at horizons giving 1..7 doubling levels of both
    parities (the Condenser's two lag storages, the last level writing the window storage):
    4 closed-loop steps from two states; every unflagged step's U equals the condensed QP rebuilt
    at its scheduling to 1e-9 (the numpy engine) -- and the compiled engine's to 1e-9."""
    from lpvcert.runtime import load_verified
    v = _cached("ex32cert", lambda: load_verified(os.path.join(ROOT, "certificates", "example_3_2.corollary-3.1.json"),
                                                   prove=False))
    backends = ["numpy"] + (["numba"] if _numba() else [])
    cs = [Controller.from_certificate(v, horizon=horizon, backend=b) for b in backends]
    checked = 0
    for x0 in ([0.1, -0.1], [0.3, 0.2]):
        for c in cs:
            c.reset()
        x = np.array(x0)
        for k in range(4):
            with np.errstate(all="ignore"):
                rs = [c.step(x) for c in cs]
            a = rs[0]
            for b in rs[1:]:
                assert a.flag == b.flag
                assert np.abs(np.asarray(a.U) - np.asarray(b.U)).max() <= 1e-9
            if not a.flag:
                d, _ = _reference_step(cs[0], a, x, None, None)
                assert np.abs(np.asarray(a.U).ravel() - d).max() <= 1e-9
                checked += 1
            x = _advance(v.model, x, a.u)
    assert checked >= (2 if horizon <= 2 else 8)


def _daqp_general(H, g, lb, ub, Ai, bi):
    """min 1/2 U'HU + g'U s.t. lb <= U <= ub, Ai U <= bi (DAQP, scaled)."""
    import daqp
    s = float(np.abs(H).max())
    bu = np.concatenate([ub, bi])
    bl = np.concatenate([lb, np.full(len(bi), -1e30)])
    x, _, flag, _ = daqp.solve(np.ascontiguousarray(H / s), np.ascontiguousarray(g / s), np.ascontiguousarray(Ai), bu, bl,
                               np.zeros(len(bu), np.int32))
    assert flag == 1, flag
    return np.asarray(x)


@pytest.mark.parametrize("backend", ["numpy", pytest.param("numba", marks=needs_numba)])
def test_state_constraints_force_the_controller_qp_path(backend):
    """Example 3.2 (certified) with the state constraint x1 + x2 <= b on x_1..x_N, b halfway
    between the unconstrained prediction's maximum and the smallest reachable maximum (an LP):
    the constraint is active, the numpy engine never takes the straight-line step (need_gamma)
    and hands every QP to the controller; U equals DAQP's solution of the condensed QP with the
    constraint rows, built here at the step's scheduling, to 1e-9 (the terminal set inactive
    there), and the predicted states satisfy the constraint to 1e-9."""
    from scipy.optimize import linprog

    from lpvcert.runtime import load_verified
    from lpvcert.runtime.constraints import StateConstraint
    v = _cached("ex32cert", lambda: load_verified(os.path.join(ROOT, "certificates", "example_3_2.corollary-3.1.json"),
                                                   prove=False))
    model, N = v.model, 10
    C = np.array([[1.0, 1.0]])
    x0 = np.array([0.02, -0.02])
    c0 = Controller.from_certificate(v, horizon=N, backend="numpy")
    a = c0.step(x0)
    H, g, free, G = _condensed(model, np.asarray(a.rho), x0, c0.Q, c0.R, np.asarray(c0.ws.P), np.zeros(2), np.zeros(1))
    hmax = float((np.asarray(a.X) @ C.T).max())
    A_ub = np.hstack([np.vstack([C @ G[i] for i in range(N)]), -np.ones((N, 1))])
    lp = linprog(np.r_[np.zeros(N), 1.0], A_ub=A_ub, b_ub=-np.concatenate([C @ free[i] for i in range(N)]),
                 bounds=list(zip(c0.lb, c0.ub)) + [(None, None)])
    b = 0.5 * (hmax + lp.fun)
    assert lp.fun < b < hmax
    c = Controller.from_certificate(v, horizon=N, backend=backend, state_constraints=[StateConstraint.linear(C, [b])])
    x = x0.copy()
    active = 0
    for k in range(8):
        r = c.step(x)
        assert r.flag == "", (k, r.flag)
        X = np.asarray(r.X)
        assert (X @ C.T).max() <= b + 1e-9
        H, g, free, G = _condensed(model, np.asarray(r.rho), x, c.Q, c.R, np.asarray(c.ws.P), np.zeros(2), np.zeros(1))
        Ai = np.vstack([C @ G[i] for i in range(N)])
        bi = np.concatenate([b - C @ free[i] for i in range(N)])
        d = _daqp_general(H, g, c.lb, c.ub, Ai, bi)
        eN = free[-1] + G[-1] @ d
        if eN @ np.asarray(c.ws.W) @ eN <= 1.0:
            assert np.abs(np.asarray(r.U).ravel() - d).max() <= 1e-9, k
        active += int(np.any(Ai @ d >= bi - 1e-12))
        if backend == "numpy":
            assert c.engine._lean_step is None
        x = _advance(model, x, r.u)
    assert active >= 1


HOSTILE_SEQ = [[0.2, 0, 0, 0], [0.19, 0, 0.05, 0], [np.nan, 0, 0, 0], [0.18, 0, 0.05, 0], [0.17, 0, 0, np.inf],
               [0.17, 0, 0, 0], [1e300, 0, 0, 0], [0.16, 0, 0, 0], [5e-324, -0.0, 1e-310, 0], [0.15, 0, 0, 0],
               [0.15, 1e154, 0, 0], [0.14, 0, 0, 0], [0.14, 0, 0, 0], [-np.inf, 0, 0, 0], [0.13, 0, 0, 0],
               [0.13, 0, 0, 0], [0.13, -1e-300, 0, 0]]


@needs_numba
def test_hostile_states_through_the_straight_line_step_vs_numba(adip_const):
    """The certified ADIP (N = 20) fed a sequence with nan, +-inf, 1e300, 1e154, denormals and
    -0.0 between ordinary states (the straight-line step built after the first step, cold again
    only after an emergency): the numpy engine and the compiled engine flag the same steps, and
    apply the same inputs to 1e-9 on every step (hostile ones included), finite and in the box;
    the ordinary steps (but the one right after a finite wild state, flagged by both) are
    unflagged and equal the condensed QP at their scheduling to 1e-7."""
    cs = [Controller.from_certificate(adip_const, horizon=20, backend=b) for b in ("numpy", "numba")]
    wild_before = False
    for k, x in enumerate(HOSTILE_SEQ):
        x = np.array(x, float)
        with np.errstate(all="ignore"):
            a, b = (c.step(x) for c in cs)
        assert bool(a.flag) == bool(b.flag), (k, a.flag, b.flag)
        assert np.all(np.isfinite(a.u)) and np.all(np.abs(a.u) <= 0.5)
        assert np.abs(a.u - b.u).max() <= 1e-9 + 1e-9 * np.abs(b.u).max(), k
        finite = bool(np.isfinite(x).all())
        if not finite:
            assert a.flag
        if finite and np.abs(x).max() < 1.0 and not wild_before:
            assert a.flag == "", (k, a.flag)
            d, _ = _reference_step(cs[0], a, x, None, None)
            assert np.abs(np.asarray(a.U).ravel() - d).max() <= 1e-7, k
        # the step after a finite wild state schedules on the kept prediction simulated from it
        # (both engines flag it: 'qp data not finite'); not this attack's subject
        wild_before = finite and np.abs(x).max() > 1e100
    assert cs[0].engine._lean_step is not None


def test_user_state_array_is_not_kept_or_changed(adip_const):
    """Controller.step uses a float64 C-contiguous state as it is (no copy, 1ee7949): the caller's
    array is not written, and changing it after the step changes neither the result nor the next
    step (against a controller given copies), through the straight-line step and the phase path
    (a read-only array, a strided view, a float32 array alike)."""
    a = Controller.from_certificate(adip_const, horizon=20, backend="numpy")
    b = Controller.from_certificate(adip_const, horizon=20, backend="numpy")
    big = np.zeros((4, 8))
    for k in range(8):
        x = np.array([0.2 - 0.01 * k, 0.0, 0.05, 0.0])
        kind = k % 4
        if kind == 1:
            x.flags.writeable = False
        elif kind == 2:
            big[:, 3] = x
            x = big[:, 3]                                # strided
        elif kind == 3:
            x = x.astype(np.float32)
        keep = np.array(x, float, copy=True)
        ra = a.step(x)
        ua, Ua = ra.u.copy(), np.asarray(ra.U).copy()
        assert np.array_equal(np.asarray(x, float), keep)
        if x.flags.writeable:
            x[...] = 123.0                               # the caller reuses its buffer
        rb = b.step(keep.copy() if kind != 3 else keep.astype(np.float32))
        assert np.array_equal(ua, rb.u) and np.array_equal(Ua, np.asarray(rb.U)), k
        assert np.array_equal(np.asarray(ra.U), Ua)


# ----------------------------------------------------------------------------------------------
# 7. terminal_direction: compiled vs Python, and inputs that are not numbers
# ----------------------------------------------------------------------------------------------

@needs_numba
def test_terminal_direction_numba_equals_python(adip_const):
    """The compiled terminal_secular / terminal_riccati (numba, the certified ADIP model's exact
    module) against the same generated code run as Python on 24 random instances (changing
    working sets, infeasible ones, guesses): the same status and factorization count, U and mu
    to 1e-10 relative."""
    from lpvcert.runtime.exact import prediction_for
    model = adip_const.model
    pn, pp = prediction_for(model, "qlpv", "numba"), prediction_for(model, "qlpv", "python")
    rng = np.random.default_rng(101)
    same = 0
    for k in range(24):
        pr = _problem("adip", 500 + k, int(rng.integers(3, 10)), bfrac=float(rng.uniform(0.3, 1.0)))
        r2 = float(rng.uniform(0.05, 0.9)) * _box_t(pr)
        guess = rng.integers(-1, 2, size=pr["U"].shape) if k % 3 == 0 else None
        outs = []
        for p in (pn, pp):
            q = dict(pr)
            q["p"] = p
            outs.append(_lib(q, r2, guess=guess, method=("auto", "secular")[k % 2]))
        (dn, mun, un, infon), (dp, mup, up, infop) = outs
        assert infon == infop and un == up, (k, infon, infop)
        assert (dn is None) == (dp is None)
        if dn is not None:
            assert np.abs(dn - dp).max() <= 1e-10 * max(1.0, np.abs(dp).max())
            assert mun == pytest.approx(mup, rel=1e-10, abs=1e-14)
            same += 1
    assert same >= 8


@pytest.mark.parametrize("what", ["r2=0", "r2<0", "r2=nan", "W=nan", "W=inf", "x0=nan", "x0=inf", "x0=1e300",
                                  "U=nan", "U=1e300"])
def test_terminal_direction_non_numbers_never_report_a_step(what):
    """terminal_direction with a radius that is not positive or not a number, a W with nan or
    inf, a state or an iterate with nan, inf or 1e300: no step is reported (None, mu = 0), for
    every method, and nothing raises."""
    pr = dict(_problem("adip", 5, 6))
    r2 = 0.5 * _box_t(pr)
    W = None
    if what.startswith("r2"):
        r2 = {"r2=0": 0.0, "r2<0": -1.0, "r2=nan": np.nan}[what]
    elif what.startswith("W"):
        W = np.full((4, 4), np.nan) if what == "W=nan" else np.eye(4) * np.inf
    elif what.startswith("x0"):
        pr["x0"] = pr["x0"].copy()
        pr["x0"][1] = {"x0=nan": np.nan, "x0=inf": np.inf, "x0=1e300": 1e300}[what]
    else:
        pr["U"] = pr["U"].copy()
        pr["U"][2, 0] = np.nan if what == "U=nan" else 1e300
    for method in ("auto", "secular", "regula-falsi"):
        with np.errstate(all="ignore"):
            dU, mu, used, info = _lib(pr, r2, W=W, method=method)
        assert dU is None and mu == 0.0 and used is None, (what, method, info)
