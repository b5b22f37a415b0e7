"""Fast evaluation of the controller's model: A(rho), B(rho) (discretized) and varrho(x, u).

The model layer evaluates each matrix entry by its own lambdified function; online that costs
too much (about 200 us for 41 points of the ADIP).  Here all entries of [A | B] are one
lambdified function with common subexpressions eliminated, and the Taylor series of the
discretization (Section 3.5.1) is evaluated by Horner's rule:

    S = I + (T/2) Ac (I + (T/3) Ac (... (I + (T/k) Ac)))
    A = I + T Ac S,   B = T S Bc                          (= sum_i (T Ac)^i / i!, ...)

At construction the kernel is compared with the model layer (``model.AB``) on sample
points; a kernel that disagrees is not used (the model layer's evaluation is then used).

The lean path of the numpy engine (lpvcert.runtime.engine) uses three more evaluations, each
checked against the model layer the same way: ``AB_into`` (the non-constant entries only, one
lambdified call for all N points, the Taylor discretization by Horner's rule on stacked arrays
into preallocated buffers), and ``AB1`` / ``schedule1`` at one point with the ``math`` module
(Python floats: a few microseconds instead of one numpy call per operation).
"""
from __future__ import annotations

import math

import numpy as np


def _sinc1(a):
    """sympy's (unnormalized) sinc for Python floats."""
    return math.sin(a) / a if a != 0.0 else 1.0


_MATH_MODULE = [{"sinc": _sinc1}, "math"]


def _sinc_np(x, s=None):
    """sin(x)/x (1 at 0) for arrays in four numpy calls (numpy.sinc(x/pi) takes about seven);
    ``s`` = sin(x) when the caller has it (the monomials call ``lpvsinc(a, sin(a))``, so that
    sin(a) is shared with their other terms)."""
    z = x == 0.0
    if s is None:
        s = np.sin(x)
        s += z                                          # sin(0) + 1 = 1 ...
    else:
        s = s + z
    s /= x + z                                          # ... over 0 + 1
    return s


_MONO_MODULE = [{"lpvsinc": _sinc_np}, "numpy"]


def _into_buffers(f, nout):
    """``f`` (a lambdified function of arrays: assignments, then ``return [e_1, ..., e_k]``)
    rewritten to write e_j into ``out[j]`` and every intermediate result into a buffer of
    its own (``bufs``, allocated once by the caller): the same numpy ufuncs in the same order
    (an operator as its ufunc, ``x**2``, ``x**-1.0``, ``x**0.5`` as numpy's own fast paths
    square, reciprocal, sqrt), so the same numbers without an allocation per operation.

    Parameters
    ----------
    f : function
        The lambdified function (its source is read back with ``inspect``).
    nout : int
        The length of the list it returns.

    Returns
    -------
    (g, nbuf) or None
        ``g(*args, out, bufs)`` and the number of buffers it needs; None when the source has
        another form.
    """
    import ast
    import inspect

    try:
        tree = ast.parse(inspect.getsource(f))
    except (OSError, TypeError, SyntaxError):
        return None
    fdef = tree.body[0]
    if not isinstance(fdef, ast.FunctionDef) or not isinstance(fdef.body[-1], ast.Return):
        return None
    ret = fdef.body[-1].value
    if not isinstance(ret, ast.List) or len(ret.elts) != nout:
        return None
    ufuncs = {ast.Add: "add", ast.Sub: "subtract", ast.Mult: "multiply", ast.Div: "true_divide"}
    fast = {2.0: "square", -1.0: "reciprocal", 0.5: "sqrt"}
    nbuf = [0]
    g = f.__globals__

    def is_num(node):
        return isinstance(node, ast.Constant) and isinstance(node.value, (int, float))

    def call(name, args, out):
        return ast.Call(func=ast.Attribute(value=ast.Name(id="_np", ctx=ast.Load()), attr=name, ctx=ast.Load()),
                        args=args, keywords=[ast.keyword(arg="out", value=out)])

    def target(out):
        if out is not None:
            return out
        nbuf[0] += 1
        return ast.Subscript(value=ast.Name(id="_bufs", ctx=ast.Load()),
                             slice=ast.Constant(nbuf[0] - 1), ctx=ast.Load())

    def conv(node, out=None):
        if isinstance(node, ast.BinOp) and type(node.op) in ufuncs and not (is_num(node.left) and is_num(node.right)):
            return call(ufuncs[type(node.op)], [conv(node.left), conv(node.right)], target(out))
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow) and not is_num(node.left):
            e = node.right
            if isinstance(e, ast.UnaryOp) and isinstance(e.op, ast.USub) and is_num(e.operand):
                ev = -float(e.operand.value)
            elif is_num(e):
                ev = float(e.value)
            else:
                raise ValueError("exponent")
            if ev in fast:
                return call(fast[ev], [conv(node.left)], target(out))
            return call("power", [conv(node.left), ast.Constant(ev)], target(out))
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and not is_num(node.operand):
            return call("negative", [conv(node.operand)], target(out))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and not node.keywords:
            fn = g.get(node.func.id)
            args = [conv(a) for a in node.args]
            if isinstance(fn, np.ufunc) and fn.nin == len(args) and fn.nout == 1:
                return call(node.func.id if hasattr(np, node.func.id) else fn.__name__, args, target(out))
            node = ast.Call(func=node.func, args=args, keywords=[])       # another function: as it is
        elif isinstance(node, (ast.Name, ast.Constant)):
            pass
        else:
            raise ValueError(type(node).__name__)
        if out is None:
            return node
        return call("copyto", [out, node], None) if False else ast.Call(
            func=ast.Attribute(value=ast.Name(id="_np", ctx=ast.Load()), attr="copyto", ctx=ast.Load()),
            args=[out, node], keywords=[])

    try:
        body = []
        for st in fdef.body[:-1]:
            if not (isinstance(st, ast.Assign) and len(st.targets) == 1 and isinstance(st.targets[0], ast.Name)):
                return None
            body.append(ast.Assign(targets=st.targets, value=conv(st.value)))
        for j, e in enumerate(ret.elts):
            out = ast.Subscript(value=ast.Name(id="_out", ctx=ast.Load()), slice=ast.Constant(j), ctx=ast.Load())
            if isinstance(e, (ast.Name, ast.Constant)):        # out[j][...] = e (np.copyto's values)
                body.append(ast.Assign(targets=[ast.Subscript(value=out, slice=ast.Constant(Ellipsis), ctx=ast.Store())],
                                       value=e))
            else:
                body.append(ast.Expr(value=conv(e, out)))
    except ValueError:
        return None
    args = fdef.args
    args.args += [ast.arg(arg="_out"), ast.arg(arg="_bufs")]
    fdef.body = body + [ast.Return(value=ast.Constant(None))]
    fdef.name = "_into"
    fdef.decorator_list = []
    tree = ast.fix_missing_locations(tree)
    ns = dict(g)
    ns["_np"] = np
    try:
        exec(compile(tree, "<lpvcert monomials>", "exec"), ns)
    except Exception:
        return None
    return ns["_into"], nbuf[0]


def _monomial_form(exprs):
    """The expressions as a linear map of monomials: e_j = C[0, j] + sum_i C[i, j] mono_i.

    Each expression's top-level terms are split into a numeric coefficient and the rest (its
    monomial, shared between expressions), so that all entries of [A | B] are one product of
    the stacked monomial values with the coefficient matrix (no numpy call per entry).

    Parameters
    ----------
    exprs : list of sympy expressions
        The entries (scaled as they are to be evaluated).

    Returns
    -------
    (monomials, C) or None
        ``monomials`` the list of distinct non-constant monomials, ``C`` (1 + len(monomials),
        len(exprs)) the coefficients (row 0 the constants); None when a coefficient is not a
        real number.
    """
    import sympy as sp

    monos, index, cols = [], {}, []
    for e in exprs:
        col = {}
        for term in sp.Add.make_args(sp.sympify(e)):
            if not term.free_symbols:
                key, c = 0, term
            else:
                c, rest = term.as_coeff_Mul()
                key = index.get(rest)
                if key is None:
                    monos.append(rest)
                    key = index[rest] = len(monos)
            try:
                col[key] = col.get(key, 0.0) + float(c)
            except (TypeError, ValueError):
                return None
        cols.append(col)
    C = np.zeros((1 + len(monos), len(exprs)))
    for j, col in enumerate(cols):
        for key, c in col.items():
            C[key, j] = c
    return monos, C


class _AugTaylor:
    """The order-k Taylor discretization of K stacked points in preallocated arrays, on the
    augmented matrix E = Ts [[Ac, Bc], [0, 0]] ((n+m) x (n+m)), whose truncated exponential
    p(E) = sum_{i<=k} E^i / i! is [[A, B], [0, I]] (Section 3.5.1), by Horner's rule in E^2
    (Paterson-Stockmeyer with two terms per step):

        p(E) = sum_j E^{2j} (a_j I + b_j E),   a_j = 1/(2j)!,  b_j = 1/(2j+1)!  (0 beyond k)
        Y_J = a_J I + b_J E,   Y_j = E^2 Y_{j+1} + b_j E + a_j I  (j = J-1 .. 0),   Y_0 = p(E)

    on the buffer EE = [E^2 | E | I] (K, q, 3q): E^2 is one batched matmul (its first n
    rows: the last m rows of E are zero), the first Horner block (constant in E^2 when
    b_J = 0) ONE 2-D GEMM of EE as (K q, 3q) with the constant [c I; b I; a I], every later
    step ONE batched matmul EE [Y_{j+1}; b_j I; a_j I] (the identity blocks preset; only the
    first n rows, those of Y_j below being the constant a_j [0 I]).  Order 4: two batched
    matmuls and one GEMM instead of four batched matmuls (elementwise calls on these
    strided (K, q, q) blocks would cost more than the GEMM).  ``EI`` is the view [E | I] (the
    caller writes E into it), ``flat`` the (K, 3 q^2) view of EE with E[i, j] at
    ``i * stride + offset + j``; ``A``, ``B`` are views of Y_0 (or of the ``out`` given to
    the call)."""

    def __init__(self, K, n, m, order):
        q = n + m
        k = int(order)
        self.n, self.q = n, q
        self.EE = EE = np.zeros((K, q, 3 * q))
        I = np.eye(q)
        EE[:, :, 2 * q:] = I
        self.EI = EE[:, :, q:]
        self.flat = EE.reshape(K, 3 * q * q)
        self.stride, self.offset = 3 * q, q
        c = [1.0 / math.factorial(i) for i in range(k + 1)] + [0.0] * 4
        a = [c[2 * j] for j in range(k // 2 + 2)]
        b = [c[2 * j + 1] for j in range(k // 2 + 2)]
        J = k // 2
        if b[J] != 0.0:                                   # Y_J = b_J E + a_J I
            top, Cst = J, np.vstack([0.0 * I, b[J] * I, a[J] * I])
        else:                                             # Y_J = a_J I: Y_{J-1} = a_J E^2 + b E + a I
            top, Cst = J - 1, np.vstack([a[J] * I, b[J - 1] * I, a[J - 1] * I])
        self.need_E2 = b[J] == 0.0 or top >= 1
        self.Cst = Cst
        self.EE2d = EE.reshape(K * q, 3 * q)
        self.Ytop = np.empty((K, q, q))                   # the GEMM's output
        self.Ytop2d = self.Ytop.reshape(K * q, q)
        # S_j = [Y_j; b_{j-1} I; a_{j-1} I] for j = top .. 1 (Y_j written, the rest preset)
        self.S = []
        for j in range(top, 0, -1):
            S = np.zeros((K, 3 * q, q))
            S[:, q:2 * q] = b[j - 1] * I
            S[:, 2 * q:] = a[j - 1] * I
            S[:, n:q, n:] = a[j] * np.eye(m)
            self.S.append(S)
        self.E2top, self.E, self.Erows = EE[:, :n, :q], EE[:, :, q:2 * q], EE[:, :n, :]
        self.Etop = EE[:, :n, q:2 * q]
        self.A, self.B = self.Ytop[:, :n, :n], self.Ytop[:, :n, n:]
        self.S0top = self.S[0][:, :q] if self.S else None
        if self.S:
            self.Y0 = np.zeros((K, n, q))
            self.A, self.B = self.Y0[:, :, :n], self.Y0[:, :, n:]

    def __call__(self, out=None):
        """[A | B] of the K points.

        Parameters
        ----------
        out : ndarray, optional
            (K, n, n + m), where the last product writes [A | B] (else the object's own
            buffer).

        Returns
        -------
        (A, B)
            Views (K, n, n) and (K, n, m) of ``out`` (or of the own buffer).
        """
        if self.need_E2:
            np.matmul(self.Etop, self.E, out=self.E2top)             # E^2 (its last m rows stay 0)
        self.EE2d.dot(self.Cst, out=self.Ytop2d)                     # the first Horner block, one GEMM
        n = self.n
        S = self.S
        if not S:                                                   # order 1 or 2: Y_0 itself
            if out is None:
                return self.A, self.B
            out[...] = self.Ytop[:, :n]
        else:
            self.S0top[...] = self.Ytop
            for j in range(len(S) - 1):                             # over the order, not the horizon
                np.matmul(self.Erows, S[j], out=S[j + 1][:, :n])
            if out is None:
                np.matmul(self.Erows, S[-1], out=self.Y0)
                return self.A, self.B
            np.matmul(self.Erows, S[-1], out=out)
        return out[:, :, :n], out[:, :, n:]


def taylor_discretize(Ac, Bc, Ts, order):
    """Horner form of the order-k Taylor discretization; Ac (K, n, n), Bc (K, n, m)."""
    n = Ac.shape[-1]
    eye = np.eye(n)
    S = eye + (Ts / order) * Ac if order >= 2 else np.broadcast_to(eye, Ac.shape)
    for i in range(order - 1, 1, -1):
        S = eye + (Ts / i) * (Ac @ S)
    A = eye + Ts * (Ac @ S)
    B = Ts * (S @ Bc)
    return A, B


def _next_state_source(n, m, order, nonzero, continuous):
    """Python source of ``f(v, z, out)``: x+ = A x + B u of one point in Python floats, written
    into ``out`` (n,) and returned as a list.

    ``v`` the entries of [A | B] as :meth:`ModelKernel.AB1` evaluates them (row-major A,
    then row-major B; Ts-scaled for a continuous model), ``z`` the list [x; u].  Only the
    entries in ``nonzero`` (not constant zero) enter.  A continuous model applies the
    order-k Taylor series of E = Ts [[Ac, Bc], [0, 0]] (Section 3.5.1) to z by Horner's rule,
    y = z / k!, y = E y + z / i! (i = k-1 .. 0), x+ the first n entries of y (the last m
    entries of E y are zero); a discrete one is one product."""
    nn = n * n
    q = n + m

    def col(j):                                        # (row, column) of entry j in [A | B]
        return (j // n, j % n) if j < nn else ((j - nn) // m, n + (j - nn) % m)

    rows = [[(j, col(j)[1]) for j in nonzero if col(j)[0] == r] for r in range(n)]
    src = ["def _next(v, z, out):"]
    src += [f"    z{i} = z[{i}]" for i in range(q)]
    src += [f"    e{j} = v[{j}]" for j in nonzero]
    if not continuous:
        for r in range(n):
            src.append(f"    y{r} = " + (" + ".join(f"e{j} * z{c}" for j, c in rows[r]) or "0.0"))
    else:
        k = int(order)
        src += [f"    y{i} = {1.0 / math.factorial(k)!r} * z{i}" for i in range(q)]
        for i in range(k - 1, -1, -1):
            ci = 1.0 / math.factorial(i)
            for r in range(n):
                src.append(f"    t{r} = " + " + ".join([f"e{j} * y{c}" for j, c in rows[r]] + [f"{ci!r} * z{r}"]))
            src += [f"    y{r} = t{r}" for r in range(n)]
            src += [f"    y{i2} = {ci!r} * z{i2}" for i2 in range(n, q)]
    src += [f"    out[{r}] = y{r}" for r in range(n)]
    src.append("    return [" + ", ".join(f"y{r}" for r in range(n)) + "]")
    return "\n".join(src) + "\n"


class ModelKernel:
    """A(rho), B(rho) and varrho(x, u) of a state-space model, vectorized over K points.

    Compiles the model's expressions once (sympy lambdify with common subexpressions) and,
    for a continuous-time model, discretizes by the Taylor series of Section 3.5.1.  With
    ``check`` the kernel is compared with the model layer on 16 sample points of the parameter
    box: ``exact`` says whether :meth:`AB` uses the kernel (else the model layer's own
    evaluation), ``lean_ok`` whether the one-point and preallocated evaluations may be used.
    A kernel that disagrees is never used, so construction does not fail on a mismatch.

    Parameters
    ----------
    model : lpvcert.model.StateSpaceModel
        The controller's model (its expressions, parameter box, scheduling map varrho,
        sampling time and discretization method).
    check : bool, optional
        Compare with the model layer now (default True); without it ``exact`` is True and
        ``lean_ok`` False.
    """

    def __init__(self, model, check=True):
        import sympy as sp

        from ..model.expr import _NUMPY_MODULE

        self.model = model
        self.n, self.m, self.n_rho = model.n, model.m, model.n_rho
        entries = list(model.A_expr) + list(model.B_expr)
        self._fAB = sp.lambdify(model.rho_symbols, entries, modules=_NUMPY_MODULE, cse=True)
        xu = model.x_symbols + model.u_symbols
        self._fsched = (sp.lambdify(xu, list(model.scheduling), modules=_NUMPY_MODULE, cse=True)
                        if model.scheduling else None)
        self.sched_uses_u = any(e.free_symbols & set(model.u_symbols) for e in model.scheduling)
        self.continuous = model.time == "continuous"
        disc = model.discretization or {}
        self.method = disc.get("method", "taylor")
        self.order = 1 if self.method == "euler" else int(disc.get("order", 4))
        self.Ts = model.Ts
        self.exact = True
        # the lean path: non-constant entries only, one-point evaluation with the math module
        nn = self.n * self.n
        self._nAB = nn + self.n * self.m
        const = np.zeros(self._nAB)
        var = []
        for j, e in enumerate(entries):
            e = sp.sympify(e)
            if e.free_symbols:
                var.append(j)
            else:
                const[j] = float(e)
        self._var = np.array(var, np.int64)
        self._const = const
        scale = float(model.Ts) if self.continuous else 1.0       # E = Ts [Ac | Bc] (_AugTaylor)
        self._fABv = (sp.lambdify(model.rho_symbols, [scale * sp.sympify(entries[j]) for j in var],
                                  modules=_NUMPY_MODULE, cse=True) if var else None)
        self._scale = scale
        # the entries as a linear map of a few monomials (AB_views: one GEMM writes [A | B])
        form = _monomial_form([scale * sp.sympify(e) for e in entries])
        if form is not None and form[0]:
            monos, self._mono_coef = form
            lpvsinc = sp.Function("lpvsinc")
            self._fmono = sp.lambdify(model.rho_symbols,
                                      [e.replace(sp.sinc, lambda a: lpvsinc(a, sp.sin(a))) for e in monos],
                                      modules=_MONO_MODULE, cse=True)
            self._fmono_into = _into_buffers(self._fmono, len(monos))   # the same calls, into buffers
        else:
            self._fmono = self._mono_coef = None
            self._fmono_into = None
        # varrho a selection of states/inputs: rho = [x | u][:, idx] (schedule_xu: one np.take)
        sym_pos = {s: i for i, s in enumerate(xu)}
        sel = [sym_pos.get(sp.sympify(e)) for e in model.scheduling] if model.scheduling else []
        self._sched_idx = (np.array(sel, np.int64) if sel and all(i is not None for i in sel) else None)
        # varrho selects states only: rho_k = x_k[state_idx] (the engine takes it from X directly)
        self.state_idx = (self._sched_idx if self._sched_idx is not None and (self._sched_idx < self.n).all()
                          else None)
        self._lean = {}
        try:
            self._fAB1 = sp.lambdify(model.rho_symbols, [scale * sp.sympify(e) for e in entries],
                                     modules=_MATH_MODULE, cse=True)
            self._fsched1 = (sp.lambdify(xu, list(model.scheduling), modules=_MATH_MODULE, cse=True)
                             if model.scheduling else None)
        except Exception:                            # pragma: no cover - a function math lacks
            self._fAB1 = self._fsched1 = None
        nonzero = [j for j in range(self._nAB) if j in set(var) or const[j] != 0.0]
        ns = {}
        exec(_next_state_source(self.n, self.m, self.order, nonzero, self.continuous), ns)
        self._fnext1 = ns["_next"]
        self.lean_ok = False
        if check:
            self._check()

    # ---- evaluation
    def ABc(self, rho):
        """The matrices as written (continuous: before discretization), (K, n_rho) -> stacks.

        Parameters
        ----------
        rho : array_like, shape (K, n_rho)
            Scheduling points.

        Returns
        -------
        Ac : ndarray, shape (K, n, n)
            A(rho_k) as written in the model (Ac for a continuous model).
        Bc : ndarray, shape (K, n, m)
            B(rho_k) as written.
        """
        rho = np.asarray(rho, float)
        K = rho.shape[0]
        vals = self._fAB(*rho.T)
        out = np.empty((K, len(vals)))
        for j, v in enumerate(vals):
            out[:, j] = v
        nn = self.n * self.n
        return out[:, :nn].reshape(K, self.n, self.n), out[:, nn:].reshape(K, self.n, self.m)

    def AB(self, rho):
        """Discrete-time A(rho), B(rho) for rho (K, n_rho).

        A continuous model is discretized by the order-k Taylor series of Section 3.5.1
        (Horner form, :func:`taylor_discretize`; order 1 for "euler"); when the kernel failed
        its check the model layer's ``model.AB`` is used instead.

        Parameters
        ----------
        rho : array_like, shape (K, n_rho)
            Scheduling points.

        Returns
        -------
        A : ndarray, shape (K, n, n)
            A(rho_k) of the discrete-time prediction model.
        B : ndarray, shape (K, n, m)
            B(rho_k).
        """
        if not self.exact:
            return self.model.AB(np.asarray(rho, float))
        Ac, Bc = self.ABc(rho)
        if not self.continuous:
            return Ac, Bc
        return taylor_discretize(Ac, Bc, self.Ts, self.order)

    # ---- the lean path (preallocated, checked at construction)
    def AB_into(self, rho, A, B):
        """Discrete-time A(rho), B(rho) of K points into preallocated arrays.

        Parameters
        ----------
        rho : ndarray
            (K, n_rho) scheduling points.
        A, B : ndarray
            Outputs (K, n, n) and (K, n, m).

        Returns
        -------
        (A, B)
            The outputs (see :meth:`AB_views`).
        """
        Av, Bv = self.AB_views(rho)
        np.copyto(A, Av)
        np.copyto(B, Bv)
        return A, B

    def AB_views(self, rho):
        """Discrete-time A(rho), B(rho) of K points as views of the kernel's buffers.

        Parameters
        ----------
        rho : ndarray
            (K, n_rho) scheduling points.

        Returns
        -------
        (A, B)
            (K, n, n) and (K, n, m), valid until the next call with K points: the entries as
            one GEMM of the stacked monomial values (:func:`_monomial_form`; else one call of
            the lambdified non-constant entries), scaled by Ts for a continuous model, the
            constants set once, the Taylor series of :class:`_AugTaylor` on the stacked points.
        """
        return self._AB(rho, None)

    def AB_block(self, rho, out):
        """Discrete-time [A(rho) | B(rho)] of K points into ``out`` (K, n, n + m).

        As :meth:`AB_views`; for a continuous model the Taylor series' last product writes
        ``out`` itself (e.g. the [A_i | B_i] blocks of a ``prediction.Condenser``), a discrete
        one is copied.

        Parameters
        ----------
        rho : ndarray
            (K, n_rho) scheduling points.
        out : ndarray
            (K, n, n + m), written (any strides).

        Returns
        -------
        ndarray
            ``out``.
        """
        A, B = self._AB(rho, out)
        if not self.continuous:
            n = self.n
            np.copyto(out[:, :, :n], A)
            np.copyto(out[:, :, n:], B)
        return out

    def _AB(self, rho, out):
        K = rho.shape[0]
        buf = self._lean.get(K)
        if buf is None:
            buf = self._lean[K] = self._lean_buffers(K)
        flat, pos, tay, A, B, Mt, Cm, into, Ec = buf
        if Mt is not None:                                  # monomials, then one GEMM
            if into is not None:                            # written into the rows of Mt directly
                into[0](*rho.T, Mt[1:], into[1])
            else:
                np.concatenate(self._fmono(*rho.T), out=Mt[1:].reshape(-1))
            if Ec is not None:                              # continuous: the first n rows of E (the rest preset)
                Mt.T.dot(Cm, out=Ec)
                tay.Etop[...] = tay.Ec3
            else:                                           # discrete: all of [A | B]
                Mt.T.dot(Cm, out=flat)
        elif self._fABv is not None:
            vals = self._fABv(*rho.T)
            flat[:, pos] = np.array(vals).T if K > 1 else np.array(vals, float).reshape(1, -1)
        if tay is not None:
            return tay(out)
        return A, B

    def _lean_buffers(self, K):
        """(flat entries, positions of the non-constant entries in it, Taylor or None, A, B,
        monomial values (1 + n_mono, K) or None, coefficients (1 + n_mono, flat width; for a
        continuous model those of E's first n rows only), the monomials' buffered evaluation or
        None, E's first n rows (K, n (n + m)) or None)."""
        n, m = self.n, self.m
        nn = n * n
        if not self.continuous:
            flat = np.empty((K, self._nAB))
            flat[:] = self._const
            place = self._place_all = np.arange(self._nAB)
            tay, A, B = None, flat[:, :nn].reshape(K, n, n), flat[:, nn:].reshape(K, n, m)
        else:
            tay = _AugTaylor(K, n, m, self.order)
            st = tay.stride
            # entry j of [A | B] (row-major A, then row-major B) -> its place in the flat [E^2 | E | I]
            rc = [(j // n, j % n) if j < nn else ((j - nn) // m, n + (j - nn) % m) for j in range(self._nAB)]
            place = np.array([r * st + tay.offset + c for r, c in rc], np.int64)
            tay.flat[:, place] = self._scale * self._const
            self._place_all = place
            flat, A, B = tay.flat, tay.A, tay.B
        Mt = Cm = Ec = None
        if self._fmono is not None and K > 1:
            Mt = np.ones((self._mono_coef.shape[0], K))
            if tay is not None:                             # E's first n rows, row-major (n, n + m)
                Cm = np.zeros((Mt.shape[0], n * (n + m)))
                Cm[:, [r * (n + m) + c for r, c in rc]] = self._mono_coef
                Ec = np.empty((K, n * (n + m)))
                tay.Ec3 = Ec.reshape(tay.Etop.shape)
            else:
                Cm = np.zeros((Mt.shape[0], flat.shape[1]))
                Cm[0] = flat[0]
                Cm[:, place] = self._mono_coef
        into = None
        if Mt is not None and self._fmono_into is not None:     # checked here against the lambdified form
            g, nb = self._fmono_into
            bufs = [np.empty(K) for _ in range(nb)]
            rng = np.random.default_rng(1)
            box = np.asarray(self.model.parameter_set, float).reshape(-1, 2)
            r = np.ascontiguousarray(rng.uniform(box[:, 0], box[:, 1], size=(K, self.n_rho)))
            r[0] = 0.0                                          # sinc's special point
            try:
                mine = np.empty((Mt.shape[0] - 1, K))
                g(*r.T, mine, bufs)
                ref = np.array([np.broadcast_to(v, (K,)) for v in self._fmono(*r.T)], float)
                same = bool(np.array_equal(mine, ref, equal_nan=True))
            except Exception:
                same = False
            if same:
                into = (g, bufs)
        return flat, place[self._var], tay, A, B, Mt, Cm, into, Ec

    def AB1(self, rho):
        """(A, B) at one point.

        Parameters
        ----------
        rho : ndarray
            (n_rho,) one scheduling point.

        Returns
        -------
        (A, B)
            (n, n), (n, m): the entries with the math module (Python floats, scaled by Ts for
            a continuous model), the Taylor series of :class:`_AugTaylor` on one point (views,
            valid until the next call).
        """
        if not self.lean_ok:
            A, B = self.AB(np.asarray(rho, float)[None, :])
            return A[0], B[0]
        vals = self._fAB1(*rho.tolist())
        one = self._lean.get("one")
        if one is None:
            one = self._lean["one"] = self._lean_buffers(1)
        flat, _, tay, A, B = one[:5]
        flat[0, self._place_all] = vals
        if tay is not None:
            tay()
        return A[0], B[0]

    def schedule1(self, x, u, out):
        """varrho(x, u) at one point into out (n_rho,).

        The scheduling map rho = varrho(x, u) with the math module (Python floats) when
        ``lean_ok``, else through :meth:`schedule`.

        Parameters
        ----------
        x : ndarray, shape (n,)
            State.
        u : ndarray, shape (m,)
            Input.
        out : ndarray, shape (n_rho,)
            Written in place (left as is when the model has no scheduling map).

        Returns
        -------
        ndarray, shape (n_rho,)
            ``out``.
        """
        if self._fsched is None:
            return out
        if not self.lean_ok:
            out[:] = self.schedule(x[None, :], u[None, :])[0]
            return out
        out[:] = self._fsched1(*x.tolist(), *u.tolist())
        return out

    def step1(self, rho, x, u, xout, rout):
        """x+ = A(rho) x + B(rho) u and varrho(x+, u) at one point, in Python floats.

        The entries with the math module, the Taylor series applied to [x; u] by Horner's
        rule (:func:`_next_state_source`; no matrices formed), then the scheduling map; the
        model's x_{N+1} and rho_{N+1} of a finished step.  Only when ``lean_ok``.

        Parameters
        ----------
        rho : ndarray, shape (n_rho,)
            The scheduling point (rho_N).
        x : ndarray, shape (n,)
            State (x_N).
        u : ndarray, shape (m,)
            Input (u_N).
        xout : ndarray, shape (n,)
            x+ is written here.
        rout : ndarray, shape (n_rho,)
            varrho(x+, u) is written here (left as is without a scheduling map).

        Returns
        -------
        ndarray, shape (n,)
            ``xout``.
        """
        ul = u.tolist()
        y = self._fnext1(self._fAB1(*rho.tolist()), x.tolist() + ul, xout)
        if self._fsched1 is not None:
            rout[:] = self._fsched1(*y, *ul)
        return xout

    def schedule_into(self, x, u, out):
        """varrho(x, u) for x (K, n), u (K, m) into out (K, n_rho).

        Parameters
        ----------
        x : ndarray, shape (K, n)
            States.
        u : ndarray, shape (K, m)
            Inputs.
        out : ndarray, shape (K, n_rho)
            Written in place (left as is when the model has no scheduling map).

        Returns
        -------
        ndarray, shape (K, n_rho)
            ``out``.
        """
        if self._fsched is None:
            return out
        vals = self._fsched(*x.T, *u.T)
        out[:] = np.array(vals).T if out.shape[0] > 1 else np.array(vals, float).reshape(1, -1)
        return out

    def schedule_xu(self, XU, out):
        """varrho of K points stacked as [x | u] into out.

        One ``np.take`` when varrho selects states and inputs (the common case), else one
        call of the lambdified map with a store per parameter.

        Parameters
        ----------
        XU : ndarray, shape (K, n + m)
            States and inputs side by side.
        out : ndarray, shape (K, n_rho)
            Written in place (left as is when the model has no scheduling map).

        Returns
        -------
        ndarray, shape (K, n_rho)
            ``out``.
        """
        if self._fsched is None:
            return out
        if self._sched_idx is not None:
            return np.take(XU, self._sched_idx, axis=1, out=out)
        for j, v in enumerate(self._fsched(*XU.T)):
            out[:, j] = v
        return out

    def schedule(self, x, u):
        """rho = varrho(x, u) for x (K, n), u (K, m) -> (K, n_rho).

        Parameters
        ----------
        x : ndarray, shape (K, n)
            States.
        u : ndarray, shape (K, m)
            Inputs.

        Returns
        -------
        ndarray, shape (K, n_rho)
            The scheduling parameters rho_k = varrho(x_k, u_k) (a new array, uninitialized
            when the model has no scheduling map).
        """
        K = x.shape[0]
        out = np.empty((K, self.n_rho))
        if self._fsched is None:
            return out
        vals = self._fsched(*x.T, *u.T)
        for j, v in enumerate(vals):
            out[:, j] = v
        return out

    # ---- self-check against the model layer
    def _check(self, samples=16, seed=0):
        rng = np.random.default_rng(seed)
        box = np.asarray(self.model.parameter_set, float).reshape(-1, 2)
        rho = rng.uniform(box[:, 0], box[:, 1], size=(samples, self.n_rho))
        A0, B0 = self.model.AB(rho)
        A1, B1 = self.AB(rho)
        scale = max(1.0, float(np.abs(A0).max()), float(np.abs(B0).max()))
        err = max(float(np.abs(A0 - A1).max()), float(np.abs(B0 - B1).max()))
        self.exact = err <= 1e-10 * scale
        self.check_error = err
        self._eye = np.eye(self.n)
        self.lean_ok = False
        if not self.exact or self._fAB1 is None:
            return
        try:                                             # the lean evaluations, same test
            A2, B2 = np.empty_like(A0), np.empty_like(B0)
            self.AB_into(rho, A2, B2)
            self.lean_ok = True
            A3 = np.array([self.AB1(r)[0].copy() for r in rho])     # (AB1 returns views)
            B3 = np.array([self.AB1(r)[1].copy() for r in rho])
            err2 = max(float(np.abs(A0 - A2).max()), float(np.abs(B0 - B2).max()),
                       float(np.abs(A0 - A3).max()), float(np.abs(B0 - B3).max()))
            xr = rng.uniform(-1.0, 1.0, size=(samples, self.n))
            ur = rng.uniform(-1.0, 1.0, size=(samples, self.m))
            xp0 = np.einsum("kij,kj->ki", A0, xr) + np.einsum("kij,kj->ki", B0, ur)
            xp1 = np.array([self.step1(r, a, b, np.empty(self.n), np.empty(self.n_rho))
                            for r, a, b in zip(rho, xr, ur)])
            err2 = max(err2, float(np.abs(xp0 - xp1).max()) / max(1.0, float(np.abs(xp0).max())))
            if self._fsched is not None:
                xs = rng.uniform(-1.0, 1.0, size=(samples, self.n))
                us = rng.uniform(-1.0, 1.0, size=(samples, self.m))
                r0 = self.model.schedule(xs, us)
                r1 = np.array([self.schedule1(a, b, np.empty(self.n_rho)) for a, b in zip(xs, us)])
                r2 = self.schedule_into(xs, us, np.empty((samples, self.n_rho)))
                r3 = self.schedule_xu(np.hstack([xs, us]), np.empty((samples, self.n_rho)))
                err2 = max(err2, float(np.abs(r0 - r1).max()), float(np.abs(r0 - r2).max()),
                           float(np.abs(r0 - r3).max()))
            self.lean_ok = bool(err2 <= 1e-10 * scale)
        except Exception:
            self.lean_ok = False
