"""Linear fractional representations of rational parameter dependence (Section 7.3, Figure 7.4b).

An upper LFT

    F_u(M, Theta) = M22 + M21 Theta (I - M11 Theta)^{-1} M12,
    Theta = diag(delta_b I_{r_b}),   |delta_b| <= 1,

is held as plain numpy data: ``M`` and ``blocks``, a tuple of (parameter index, r_b).  In the
signal picture  d = M11 e + M12 u,  y = M21 e + M22 u,  e = Theta d  (the thesis' d/e channels
of G_Psi^o).  The parameters delta are *normalized*: rho_i = c_i + h_i delta_i maps the box
[c_i - h_i, c_i + h_i] onto [-1, 1] (Remark 7.2).

Building an LFT:

* :func:`from_sympy` turns a sympy matrix, rational in the parameter symbols, into an LFT by
  walking the expression tree (sums, products, integer powers, inverses of LFTs), then merging
  the blocks of equal parameters and reducing;
* :func:`interconnect` closes an *implicit linear system* around component LFTs: the components'
  inputs are a constant linear function of their outputs and of the external inputs.  The
  quasi-LPV prediction is built this way from N copies of the one-step LFT of [A(rho) B(rho)],
  so each lifted parameter enters with the (low) rank it has in one step;
* :func:`reduce` removes the structurally uncontrollable and unobservable parts of each block
  (an n-D Kalman decomposition with block-diagonal, Theta-commuting changes of coordinates), so
  the repetitions r_b stay small.

:func:`reproduction_error` compares an LFT with a direct evaluation at random points of the box
(and beyond it: the LFT is an identity of rational functions, not an approximation on the box).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import sympy as sp


class LFTError(ValueError):
    """The dependence cannot be written as an LFT (not rational, or singular at the centre)."""


RANK_TOL = 1e-10


# ------------------------------------------------------------------------------- the object
@dataclass(frozen=True)
class LFT:
    """F_u(M, Theta); rows of M are (d, y), columns (e, u); ``blocks`` = ((param, r), ...).

    Parameters
    ----------
    M : numpy.ndarray
        (nd + p, nd + q), the constant matrix [[M11, M12], [M21, M22]].
    blocks : tuple of (int, int)
        (parameter index, repetitions) of each diagonal block of Theta.
    p, q : int
        The numbers of outputs and inputs.
    n_delta : int
        The length of the (normalized) parameter vector delta.
    """

    M: np.ndarray
    blocks: tuple
    p: int                 # outputs y
    q: int                 # inputs u
    n_delta: int           # number of normalized parameters delta

    @property
    def nd(self):
        """The size of Theta (the sum of the block repetitions).
        """
        return int(sum(r for _, r in self.blocks))

    @property
    def M11(self):
        """The block of M from Theta's outputs to its inputs, (nd, nd).
        """
        return self.M[:self.nd, :self.nd]

    @property
    def M12(self):
        """The block of M from the external inputs to Theta's inputs, (nd, q).
        """
        return self.M[:self.nd, self.nd:]

    @property
    def M21(self):
        """The block of M from Theta's outputs to the external outputs, (p, nd).
        """
        return self.M[self.nd:, :self.nd]

    @property
    def M22(self):
        """The constant part of the map, (p, q) (its value at delta = 0).
        """
        return self.M[self.nd:, self.nd:]

    @property
    def repetitions(self):
        """{parameter index: total repetitions r_i}."""
        out = {}
        for i, r in self.blocks:
            out[i] = out.get(i, 0) + r
        return out

    def theta(self, delta):
        """Diagonal of Theta at points delta (K, n_delta) -> (K, nd).

        Parameters
        ----------
        delta : array-like
            Normalized parameter points, (K, n_delta).

        Returns
        -------
        numpy.ndarray
            (K, nd), the diagonal of Theta(delta) at each point.
        """
        delta = np.atleast_2d(np.asarray(delta, float))
        idx = np.concatenate([np.full(r, i, dtype=int) for i, r in self.blocks]) if self.blocks \
            else np.zeros(0, dtype=int)
        return delta[:, idx]

    def __call__(self, delta):
        """F_u(M, Theta(delta)) at points delta (K, n_delta) -> (K, p, q)."""
        delta = np.atleast_2d(np.asarray(delta, float))
        K = delta.shape[0]
        if self.nd == 0:
            return np.broadcast_to(self.M22, (K, self.p, self.q)).copy()
        th = self.theta(delta)                                   # (K, nd)
        X = np.eye(self.nd)[None] - self.M11[None] * th[:, None, :]
        Y = np.linalg.solve(X, np.broadcast_to(self.M12, (K,) + self.M12.shape))
        return self.M22[None] + (self.M21[None] * th[:, None, :]) @ Y

    def sizes(self):
        """The sizes of the LFT as JSON data (p, q, nd, n_delta, blocks), for certificates.

        Returns
        -------
        dict
            ``p``, ``q``, ``nd``, ``n_delta`` and ``blocks``.
        """
        return {"p": self.p, "q": self.q, "nd": self.nd, "n_delta": self.n_delta,
                "blocks": [[int(i), int(r)] for i, r in self.blocks]}


def _make(M11, M12, M21, M22, blocks, n_delta):
    M22 = np.atleast_2d(np.asarray(M22, float))
    p, q = M22.shape
    nd = int(sum(r for _, r in blocks))
    M = np.zeros((nd + p, nd + q))
    if nd:
        M[:nd, :nd] = M11
        M[:nd, nd:] = M12
        M[nd:, :nd] = M21
    M[nd:, nd:] = M22
    return LFT(M, tuple((int(i), int(r)) for i, r in blocks if r > 0), p, q, int(n_delta))


# ------------------------------------------------------------------------------- elementary
def constant(D, n_delta):
    D = np.atleast_2d(np.asarray(D, float))
    return _make(None, None, None, D, (), n_delta)


def parameter(i, n_delta, c=0.0, h=1.0):
    """The scalar c + h delta_i:  d = u, y = h e + c u."""
    return _make(np.zeros((1, 1)), np.ones((1, 1)), np.full((1, 1), float(h)), np.full((1, 1), float(c)),
                 ((i, 1),), n_delta)


def _check_compatible(F, G):
    if F.n_delta != G.n_delta:
        raise ValueError("LFTs over different parameter vectors")


def add(F, G):
    """F + G (same shape)."""
    _check_compatible(F, G)
    if (F.p, F.q) != (G.p, G.q):
        raise ValueError(f"cannot add {F.p}x{F.q} and {G.p}x{G.q}")
    M11 = _blkdiag(F.M11, G.M11)
    M12 = np.vstack([F.M12, G.M12])
    M21 = np.hstack([F.M21, G.M21])
    return _make(M11, M12, M21, F.M22 + G.M22, F.blocks + G.blocks, F.n_delta)


def mul(F, G):
    """The product F G (series connection: y = F(G u))."""
    _check_compatible(F, G)
    if F.q != G.p:
        raise ValueError(f"cannot multiply {F.p}x{F.q} by {G.p}x{G.q}")
    M11 = np.block([[F.M11, F.M12 @ G.M21], [np.zeros((G.nd, F.nd)), G.M11]])
    M12 = np.vstack([F.M12 @ G.M22, G.M12])
    M21 = np.hstack([F.M21, F.M22 @ G.M21])
    return _make(M11, M12, M21, F.M22 @ G.M22, F.blocks + G.blocks, F.n_delta)


def scale(c, F):
    return _make(F.M11, F.M12, c * F.M21, c * F.M22, F.blocks, F.n_delta)


def left(L, F):
    """Constant matrix times LFT: L F."""
    L = np.atleast_2d(np.asarray(L, float))
    return _make(F.M11, F.M12, L @ F.M21, L @ F.M22, F.blocks, F.n_delta)


def right(F, R):
    """LFT times constant matrix: F R."""
    R = np.atleast_2d(np.asarray(R, float))
    return _make(F.M11, F.M12 @ R, F.M21, F.M22 @ R, F.blocks, F.n_delta)


def transpose(F):
    """F' = F_u(M', Theta) (push-through: (I - Theta M11')^{-1} Theta = Theta (I - M11' Theta)^{-1}).

    Parameters
    ----------
    F : LFT
        An LFT of a (p, q) matrix.

    Returns
    -------
    LFT
        The LFT of its (q, p) transpose, with the same Theta.
    """
    return _make(F.M11.T, F.M21.T, F.M12.T, F.M22.T, F.blocks, F.n_delta)


def inverse(F):
    """F^{-1} of a square LFT whose value at the centre (delta = 0), M22, is invertible."""
    if F.p != F.q:
        raise ValueError("only square LFTs can be inverted")
    if abs(np.linalg.cond(F.M22)) > 1e12:
        raise LFTError("the expression is singular at the centre of the parameter box; "
                       "its inverse has no LFT about that point")
    Di = np.linalg.inv(F.M22)
    return _make(F.M11 - F.M12 @ Di @ F.M21, F.M12 @ Di, -Di @ F.M21, Di, F.blocks, F.n_delta)


def block(rows):
    """A block matrix of LFTs (a list of rows of LFTs or constant arrays); Theta is the
    block-diagonal of the entries' Thetas (merge and reduce afterwards)."""
    n_delta = next(F.n_delta for row in rows for F in row if isinstance(F, LFT))
    grid = [[F if isinstance(F, LFT) else constant(F, n_delta) for F in row] for row in rows]
    heights = [row[0].p for row in grid]
    widths = [F.q for F in grid[0]]
    for row in grid:
        if [F.q for F in row] != widths or any(F.p != row[0].p for F in row):
            raise ValueError("block rows/columns of unequal sizes")
    r_off = np.concatenate([[0], np.cumsum(heights)]).astype(int)
    c_off = np.concatenate([[0], np.cumsum(widths)]).astype(int)
    ents = [(i, j, F) for i, row in enumerate(grid) for j, F in enumerate(row)]
    nd = sum(F.nd for _, _, F in ents)
    M11 = np.zeros((nd, nd))
    M12 = np.zeros((nd, c_off[-1]))
    M21 = np.zeros((r_off[-1], nd))
    M22 = np.zeros((r_off[-1], c_off[-1]))
    blocks = []
    k = 0
    for i, j, F in ents:
        s = slice(k, k + F.nd)
        M11[s, s] = F.M11
        M12[s, c_off[j]:c_off[j + 1]] = F.M12
        M21[r_off[i]:r_off[i + 1], s] = F.M21
        M22[r_off[i]:r_off[i + 1], c_off[j]:c_off[j + 1]] = F.M22
        blocks += F.blocks
        k += F.nd
    return _make(M11, M12, M21, M22, blocks, n_delta)


def relabel(F, index_map, n_delta):
    """The same LFT over another parameter vector: parameter i becomes index_map[i].

    Parameters
    ----------
    F : LFT
        The LFT.
    index_map : sequence of int
        The new index of each parameter.
    n_delta : int
        The length of the new parameter vector.

    Returns
    -------
    LFT
        The relabelled LFT (M shared by copy).
    """
    return LFT(F.M.copy(), tuple((int(index_map[i]), r) for i, r in F.blocks), F.p, F.q, int(n_delta))


def _blkdiag(*mats):
    mats = [np.zeros((0, 0)) if m is None else (m if np.ndim(m) == 2 else np.atleast_2d(m)) for m in mats]
    rows = sum(m.shape[0] for m in mats)
    cols = sum(m.shape[1] for m in mats)
    out = np.zeros((rows, cols))
    i = j = 0
    for m in mats:
        out[i:i + m.shape[0], j:j + m.shape[1]] = m
        i += m.shape[0]
        j += m.shape[1]
    return out


# ------------------------------------------------------------------------------- structure
def canonical(F):
    """One block per parameter, in increasing parameter order (a permutation of d/e)."""
    if not F.blocks:
        return F
    starts = np.concatenate([[0], np.cumsum([r for _, r in F.blocks])]).astype(int)
    order = sorted(range(len(F.blocks)), key=lambda b: F.blocks[b][0])
    perm, merged = [], []
    for b in order:
        i, r = F.blocks[b]
        perm.extend(range(starts[b], starts[b] + r))
        if merged and merged[-1][0] == i:
            merged[-1] = (i, merged[-1][1] + r)
        else:
            merged.append((i, r))
    perm = np.array(perm, dtype=int)
    return _make(F.M11[np.ix_(perm, perm)], F.M12[perm], F.M21[:, perm], F.M22, merged, F.n_delta)


def _orth(S, tol):
    if S.size == 0:
        return np.zeros((S.shape[0], 0))
    U, s, _ = np.linalg.svd(S, full_matrices=False)
    return U[:, s > tol]


def _reduce_controllable(F, tol):
    """Keep the smallest block-structured subspace V = V_1 + ... + V_q with Im M12 in V and
    M11 V in V; in coordinates diag(T_b) the rest is not excited (d_2 = A22 Theta_2 d_2 = 0)."""
    Fc = canonical(F)
    if Fc.nd == 0:
        return Fc
    starts = np.concatenate([[0], np.cumsum([r for _, r in Fc.blocks])]).astype(int)
    sl = [slice(starts[b], starts[b + 1]) for b in range(len(Fc.blocks))]
    V = [_orth(Fc.M12[s], tol) for s in sl]
    while True:
        Vfull = _blkdiag(*V)
        img = Fc.M11 @ Vfull
        newV = [_orth(np.hstack([V[b], img[s]]), tol) for b, s in enumerate(sl)]
        if all(nv.shape[1] == v.shape[1] for nv, v in zip(newV, V)):
            break
        V = newV
    dims = [v.shape[1] for v in V]
    if sum(dims) == Fc.nd:
        return Fc
    T = np.zeros((Fc.nd, sum(dims)))
    k = 0
    for b, s in enumerate(sl):
        T[s, k:k + dims[b]] = V[b]
        k += dims[b]
    blocks = [(i, d) for (i, _), d in zip(Fc.blocks, dims)]
    return _make(T.T @ Fc.M11 @ T, T.T @ Fc.M12, Fc.M21 @ T, Fc.M22, blocks, Fc.n_delta)


def reduce(F, tol=RANK_TOL):
    """Structured (n-D Kalman) reduction: remove what the inputs cannot excite and what the
    outputs cannot see, block by block; exact wherever F is well posed."""
    scale_ = max(1.0, float(np.abs(F.M).max())) if F.M.size else 1.0
    t = tol * scale_
    G = canonical(F)
    while True:
        nd0 = G.nd
        G = _reduce_controllable(G, t)
        G = transpose(_reduce_controllable(transpose(G), t))
        if G.nd == nd0:
            return G


# ------------------------------------------------------------------------------- interconnection
def interconnect(components, Lb, Lu, Rb, Ru, tol=RANK_TOL, do_reduce=True):
    """Close the implicit linear system around component LFTs.

    Stack the components' outputs b = blkdiag(F_k) a.  The components' inputs and the external
    outputs are   a = Lb b + Lu u,   y = Rb b + Ru u.   Returns the LFT u -> y whose Theta is the
    block-diagonal of the components' Thetas (merged by parameter, reduced).  Needs
    I - Lb M22 invertible (the loop is well posed at delta = 0, e.g. strictly causal).

    Parameters
    ----------
    components : sequence of LFT
        The component LFTs F_k.
    Lb, Lu, Rb, Ru : numpy.ndarray
        The interconnection matrices of a = Lb b + Lu u and y = Rb b + Ru u.
    tol : float, optional
        The rank tolerance of the reduction.
    do_reduce : bool, optional
        Reduce the result (default) or only bring it to canonical form.

    Returns
    -------
    LFT
        The closed interconnection u -> y.

    Raises
    ------
    LFTError
        When I - Lb M22 is singular (the loop is not well posed).
    """
    F = block_diagonal(components)
    Lb, Lu, Rb, Ru = (np.atleast_2d(np.asarray(X, float)) for X in (Lb, Lu, Rb, Ru))
    loop = np.eye(F.q) - Lb @ F.M22
    if np.linalg.cond(loop) > 1e12:
        raise LFTError("the interconnection is not well posed (I - Lb M22 is singular)")
    Z = np.linalg.inv(loop)
    M11 = F.M11 + F.M12 @ Z @ Lb @ F.M21
    M12 = F.M12 @ Z @ Lu
    M21 = Rb @ (F.M21 + F.M22 @ Z @ Lb @ F.M21)
    M22 = Rb @ F.M22 @ Z @ Lu + Ru
    G = _make(M11, M12, M21, M22, F.blocks, F.n_delta)
    return reduce(G, tol) if do_reduce else canonical(G)


def block_diagonal(components):
    rows = []
    for k, F in enumerate(components):
        row = []
        for j, G in enumerate(components):
            row.append(F if j == k else np.zeros((F.p, G.q)))
        rows.append(row)
    return block(rows)


# ------------------------------------------------------------------------------- from sympy
def from_sympy(matrix, symbols, box, tol=RANK_TOL):
    """LFT of a sympy matrix rational in ``symbols``, over the normalized parameters of ``box``
    (rho_i = c_i + h_i delta_i).  Raises LFTError for non-rational dependence."""
    matrix = sp.Matrix(matrix)
    symbols = list(symbols)
    c, h = np.asarray(box.center, float), np.asarray(box.halfwidth, float)
    leaf = {s: parameter(i, len(symbols), c[i], h[i]) for i, s in enumerate(symbols)}
    rows = [[_expr_lft(matrix[i, j], leaf, len(symbols), tol) for j in range(matrix.cols)]
            for i in range(matrix.rows)]
    return reduce(block(rows), tol)


def _expr_lft(e, leaf, n_delta, tol):
    e = sp.sympify(e)
    if not (e.free_symbols & set(leaf)):
        try:
            return constant(float(e), n_delta)
        except TypeError:
            raise LFTError(f"'{e}' is not a number") from None
    if e in leaf:
        return leaf[e]
    if e.is_Add or e.is_Mul:
        parts = [_expr_lft(a, leaf, n_delta, tol) for a in e.args]
        out = parts[0]
        for P in parts[1:]:
            out = reduce(add(out, P) if e.is_Add else mul(out, P), tol)
        return out
    if e.is_Pow:
        base, ex = e.args
        if not ex.is_Integer:
            raise LFTError(f"'{e}': only integer powers are rational (introduce a parameter for it)")
        k = int(ex)
        B = _expr_lft(base, leaf, n_delta, tol)
        out = B
        for _ in range(abs(k) - 1):
            out = reduce(mul(out, B), tol)
        return reduce(inverse(out), tol) if k < 0 else out
    raise LFTError(f"'{e}' is not rational in the parameters "
                   f"({type(e).__name__}); an LFT needs rational dependence: introduce a parameter for it")


def model_step_lft(model, box=None, tol=RANK_TOL):
    """The LFT of the one-step map [A(rho) B(rho)] of a model.

    LFT of the discrete-time one-step map [A(rho) B(rho)] (n x (n+m)) over the model's
    normalized parameters.  Continuous-time models: the Taylor/Euler discretization of
    Section 3.5.1 built in LFT arithmetic,  [A B] = [I 0] + Ts W [Ac Bc],
    W = I + T/2 (I + T/3 (... (I + T/k))),  T = Ts Ac.

    Parameters
    ----------
    model : StateSpaceModel
        The model.
    box : Box, optional
        The parameter box normalized to [-1, 1] (default: the model's parameter set).
    tol : float, optional
        The rank tolerance of the reduction.

    Returns
    -------
    LFT
        The LFT of [A(rho) B(rho)], n x (n + m).
    """
    from . import param_box
    box = param_box(model) if box is None else box
    syms = model.rho_symbols
    n, m = model.n, model.m
    if model.time == "discrete":
        return from_sympy(sp.Matrix.hstack(model.A_expr, model.B_expr), syms, box, tol)
    AcBc = from_sympy(sp.Matrix.hstack(model.A_expr, model.B_expr), syms, box, tol)
    Ts = float(model.Ts)
    order = 1 if model.discretization.get("method") == "euler" else int(model.discretization.get("order", 4))
    Ac = right(AcBc, np.vstack([np.eye(n), np.zeros((m, n))]))
    eye = constant(np.eye(n), AcBc.n_delta)
    W = eye
    for i in range(order, 1, -1):
        W = reduce(add(eye, mul(scale(Ts / i, Ac), W)), tol)
    base = np.hstack([np.eye(n), np.zeros((n, m))])
    return reduce(add(constant(base, AcBc.n_delta), mul(scale(Ts, W), AcBc)), tol)


# ------------------------------------------------------------------------------- checks
def reproduction_error(F, direct, box, samples=200, factor=1.0, seed=0, vertices=True):
    """The largest relative deviation of an LFT from direct evaluation.

    max |F_u(M, Theta(delta)) - direct(rho)| / max(1, |direct|) over random rho in the box
    scaled by ``factor`` about its centre (and its vertices).  ``direct(rho)`` takes (K, d)
    physical parameters and returns (K, p, q).

    Parameters
    ----------
    F : LFT
        The LFT over the normalized parameters of ``box``.
    direct : callable
        ``direct(rho)`` with rho (K, d) returning the matrices (K, p, q).
    box : Box
        The parameter box.
    samples : int, optional
        The number of random points.
    factor : float, optional
        The scaling of the box about its centre.
    seed : int, optional
        The seed of the random points.
    vertices : bool, optional
        Also compare at the vertices of the (scaled) box.

    Returns
    -------
    float
        The largest relative deviation.
    """
    rng = np.random.default_rng(seed)
    d = F.n_delta
    delta = rng.uniform(-factor, factor, size=(samples, d))
    if vertices and d <= 12:
        import itertools
        delta = np.vstack([delta, factor * np.array(list(itertools.product([-1.0, 1.0], repeat=d)))])
    rho = box.denormalize(delta)
    ref = direct(rho)
    val = F(delta)
    err = np.abs(val - ref).reshape(len(delta), -1).max(axis=1)
    scl = np.maximum(1.0, np.abs(ref).reshape(len(delta), -1).max(axis=1))
    return float((err / scl).max())
