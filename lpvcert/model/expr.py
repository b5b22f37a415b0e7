"""Safe expression parsing and vectorized numeric evaluation.

A model file can never execute code: expressions are parsed with Python's ``ast`` module and
translated node by node into sympy objects.  Only numbers, declared names, the arithmetic
operators ``+ - * / **`` and a closed list of elementary functions are accepted; attribute
access, subscripts, keyword arguments, lambdas, comprehensions etc. are rejected.  Nothing is
passed to ``eval``.

Every input is hostile, so the parser has resource limits by construction, each checked BEFORE
the work it bounds (the MAX_* constants below; every message names the field, the value and the
limit):

* the text: at most MAX_EXPRESSION_CHARS characters, bracket nesting and runs of unary signs
  scanned before ``ast.parse`` (Python's own parser recurses on them);
* the syntax tree: nesting depth at most MAX_NESTING (long sums and products are flat chains,
  built iteratively);
* numbers: exact numbers at most MAX_NUMBER_BITS bits in numerator and denominator, floats
  finite; powers with a numeric exponent |p| <= MAX_EXPONENT (no ``10**10**10``);
* the result, after substituting definitions: at most MAX_EXPR_NODES nodes counted as a tree
  (what printing and lambdify cost; MAX_MATRIX_NODES per matrix, MAX_MODEL_NODES per model)
  and depth MAX_EXPR_DEPTH, counted on the shared graph
  without expanding anything; no complex, infinite or undefined constants (``1/0``,
  ``sqrt(-1)``, ``acos(2)``);
* definitions: at most MAX_DEFINITIONS, resolved in one topological order, each parsed once.
"""
from __future__ import annotations

import ast
import cmath
import math
from collections import deque
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np
import sympy as sp

from .errors import ExpressionError, ResourceLimit, clip, echo

__all__ = ["ExpressionError", "ResourceLimit", "parse_expression", "parse_definitions", "measure", "check_total",
           "MatrixFunction", "lambdify_vector", "FUNCTIONS", "CONSTANTS"]

# ---- resource limits (documented in the module docstring; the CLI may cite them)
MAX_EXPRESSION_CHARS = 4000   # characters of one expression
MAX_NESTING = 40              # brackets / nested operators / calls in one expression's text
MAX_UNARY_RUN = 4             # consecutive unary signs, e.g. '- -x'
MAX_EXPONENT = 64             # |p| of a numeric exponent
MAX_NUMBER_BITS = 1100        # bits of an exact number's numerator and denominator (~1e331)
MAX_EXPR_NODES = 10000        # tree size of an expression after substituting definitions
MAX_MATRIX_NODES = 20000      # the same summed over one matrix / table of expressions
MAX_MODEL_NODES = 50000       # ... and over all expressions of a model (what compiling costs)
MAX_EXPR_DEPTH = 60           # depth of that tree (printers and lambdify recurse on it)
MAX_DEFINITIONS = 5000        # entries of one [definitions] table
MAX_CONST_NODES = 32          # larger constant sub-expressions are replaced by their value

# Closed function namespace: name -> (sympy function, number of arguments).
FUNCTIONS: dict[str, tuple[Callable, int]] = {
    "sin": (sp.sin, 1), "cos": (sp.cos, 1), "tan": (sp.tan, 1),
    "asin": (sp.asin, 1), "acos": (sp.acos, 1), "atan": (sp.atan, 1), "atan2": (sp.atan2, 2),
    "sinh": (sp.sinh, 1), "cosh": (sp.cosh, 1), "tanh": (sp.tanh, 1),
    "exp": (sp.exp, 1), "log": (sp.log, 1), "sqrt": (sp.sqrt, 1), "abs": (sp.Abs, 1),
    "sinc": (sp.sinc, 1), "sign": (sp.sign, 1),
}
CONSTANTS = {"pi": sp.pi, "E": sp.E}

_ADD_FAMILY = (ast.Add, ast.Sub)
_MUL_FAMILY = (ast.Mult, ast.Div)
_FORBIDDEN_ATOMS = {sp.S.ComplexInfinity: "division by zero (complex infinity)",
                    sp.S.NaN: "an undefined value (nan)", sp.S.Infinity: "an infinite value",
                    sp.S.NegativeInfinity: "an infinite value", sp.S.ImaginaryUnit: "a complex value"}


def _family(op):
    if isinstance(op, _ADD_FAMILY):
        return _ADD_FAMILY
    if isinstance(op, _MUL_FAMILY):
        return _MUL_FAMILY
    return None


def _names_list(names, k=12):
    s = sorted(names)
    return ", ".join(s[:k]) + (f", ... ({len(s)} in all)" if len(s) > k else "") if s else "none"


# ------------------------------------------------------------------------------ text -> ast
def _prescan(text: str, where: str) -> None:
    """Bounds checked on the raw text, before Python's (recursive) parser sees it."""
    if len(text) > MAX_EXPRESSION_CHARS:
        raise ResourceLimit(where, f"expression {echo(text)} is too long: {len(text)} characters, "
                            f"the limit is {MAX_EXPRESSION_CHARS} (MAX_EXPRESSION_CHARS)",
                            len(text), MAX_EXPRESSION_CHARS, "MAX_EXPRESSION_CHARS")
    depth = top = run = top_run = 0
    for ch in text:
        if ch in "([{":
            depth += 1
            top = max(top, depth)
        elif ch in ")]}":
            depth -= 1
        if ch in "+-~":
            run += 1
            top_run = max(top_run, run)
        elif not ch.isspace():
            run = 0
    if top > MAX_NESTING:
        raise ResourceLimit(where, f"expression {echo(text)} nests brackets {top} deep, the limit is "
                            f"{MAX_NESTING} (MAX_NESTING)", top, MAX_NESTING, "MAX_NESTING")
    if top_run > MAX_UNARY_RUN:
        raise ResourceLimit(where, f"expression {echo(text)} has {top_run} signs in a row, the limit is "
                            f"{MAX_UNARY_RUN} (MAX_UNARY_RUN)", top_run, MAX_UNARY_RUN, "MAX_UNARY_RUN")


def _ast_depth(tree) -> int:
    """Nesting depth of the syntax tree, iteratively; a chain a + b - c + ... (or a * b / c)
    counts as one level, since :func:`_build` builds such chains without recursion."""
    top = 0
    stack = [(tree, 1)]
    while stack:
        node, d = stack.pop()
        top = max(top, d)
        if top > MAX_NESTING:
            return top
        if isinstance(node, ast.BinOp):
            fam = _family(node.op)
            same = fam is not None and isinstance(node.left, ast.BinOp) and isinstance(node.left.op, fam)
            stack.append((node.left, d if same else d + 1))
            stack.append((node.right, d + 1))
        else:
            stack.extend((c, d + 1) for c in ast.iter_child_nodes(node))
    return top


def _parse_tree(text: str, where: str):
    """Text -> ast expression node, with every bound on the text checked first."""
    _prescan(text, where)
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(where, f"cannot parse {echo(text)}: {exc.msg}") from None
    except (RecursionError, MemoryError, ValueError):
        raise ResourceLimit(where, f"expression {echo(text)} is too deeply nested to parse",
                            None, MAX_NESTING, "MAX_NESTING") from None
    d = _ast_depth(tree.body)
    if d > MAX_NESTING:
        raise ResourceLimit(where, f"expression {echo(text)} nests operators more than {MAX_NESTING} deep "
                            f"(MAX_NESTING)", d, MAX_NESTING, "MAX_NESTING")
    return tree.body


# ------------------------------------------------------------------------------ numbers
def _check_number(v, where, text):
    """An exact number within MAX_NUMBER_BITS, a float finite; complex/infinite refused."""
    if v in _FORBIDDEN_ATOMS:
        raise ExpressionError(where, f"{echo(text)} gives {_FORBIDDEN_ATOMS[v]}: entries must be finite real numbers")
    if v.is_Rational:
        bits = max(abs(int(v.p)).bit_length(), abs(int(v.q)).bit_length())
        if bits > MAX_NUMBER_BITS:
            raise ResourceLimit(where, f"{echo(text)} gives a number of {bits} bits, the limit is "
                                f"{MAX_NUMBER_BITS} bits (MAX_NUMBER_BITS, about 1e331)", bits,
                                MAX_NUMBER_BITS, "MAX_NUMBER_BITS")
    elif v.is_Float:
        if not math.isfinite(float(v)):
            raise ExpressionError(where, f"{echo(text)} gives a number beyond the floating-point range "
                                  f"(not finite)")


def _check_exponent(p, where, text):
    if p.is_Number and (p in _FORBIDDEN_ATOMS or abs(p) > MAX_EXPONENT):
        raise ResourceLimit(where, f"{echo(text)}: exponent {echo(p, 30)} exceeds the limit |p| <= {MAX_EXPONENT} "
                            f"(MAX_EXPONENT)", p, MAX_EXPONENT, "MAX_EXPONENT")


# ------------------------------------------------------------------------------ ast -> sympy
def parse_expression(text, names: Mapping[str, sp.Expr], where: str = "expression") -> sp.Expr:
    """Parse ``text`` (a string or a number) into a sympy expression.

    ``names`` maps every admissible identifier (symbols and definitions) to its sympy value.
    ``where`` names the place in the model file for error messages.

    Parameters
    ----------
    text : str or int or float
        The expression as written in the model file.
    names : mapping of str to sympy.Expr
        Every identifier the expression may use (symbols and definitions) and its value.
    where : str, optional
        The field of the model file, for error messages.

    Returns
    -------
    sympy.Expr
        The parsed expression.

    Raises
    ------
    ExpressionError
        When the text is not in the closed expression language or names an unknown identifier.
    ResourceLimit
        When the text or its tree exceeds a size limit.

    Examples
    --------
    >>> import sympy as sp
    >>> from lpvcert.model.expr import parse_expression
    >>> rho = sp.Symbol("rho")
    >>> parse_expression("1 + 0.5*cos(rho)", {"rho": rho})
    0.5*cos(rho) + 1
    """
    return _parse(text, names, where, {})


def _parse(text, names, where, memo):
    if isinstance(text, bool):
        raise ExpressionError(where, f"expected a number or an expression string, got {text!r}")
    if isinstance(text, (int, float)):
        if isinstance(text, float) and not math.isfinite(text):
            raise ExpressionError(where, f"number {text!r} is not finite")
        v = sp.Integer(text) if isinstance(text, int) else sp.Float(text)
        _check_number(v, where, str(text)[:80])
        return v
    if not isinstance(text, str):
        raise ExpressionError(where, f"expected a number or an expression string, got {type(text).__name__}")
    tree = _parse_tree(text, where)
    return _finish(_build(tree, names, where, text, memo), where, text, memo)


def _finish(expr, where, text, memo):
    measure(expr, where, text, memo)
    return expr


def _collapse(out, where, text, memo):
    """Measure a freshly built node (limits enforced while building, not after) and replace a
    constant sub-expression of more than MAX_CONST_NODES nodes by its value: sympy's automatic
    simplification asks assumptions of constants through evalf, which walks trees (exponential
    on the shared graph that definitions build)."""
    size, _ = measure(out, where, text, memo)
    val = memo[id(out)][2]
    if val is not None and size > MAX_CONST_NODES and not out.is_Number:
        out = sp.Float(val.real)
        memo[id(out)] = (1, 1, complex(val.real), out)
    return out


def _build(node, names, where, text, memo):
    rec = lambda n: _build(n, names, where, text, memo)  # noqa: E731
    done = lambda e: _collapse(e, where, text, memo)  # noqa: E731
    if isinstance(node, ast.Constant):
        v = node.value
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ExpressionError(where, f"{echo(text)}: only numeric constants are allowed")
        if isinstance(v, float) and not math.isfinite(v):
            raise ExpressionError(where, f"{echo(text)}: number literal is not finite")
        out = sp.Integer(v) if isinstance(v, int) else sp.Float(v)
        _check_number(out, where, text)
        return out
    if isinstance(node, ast.Name):
        if node.id in names:
            return names[node.id]
        if node.id in CONSTANTS:
            return CONSTANTS[node.id]
        raise ExpressionError(where, f"{echo(text)}: unknown symbol '{node.id}' (known: {_names_list(names)})")
    if isinstance(node, ast.BinOp):
        if isinstance(node.op, ast.BitXor):
            raise ExpressionError(where, f"{echo(text)}: '^' is not a power, write '**'")
        fam = _family(node.op)
        if fam is not None:                 # a flat chain a op b op c ...: built iteratively
            ops = []
            while isinstance(node, ast.BinOp) and isinstance(node.op, fam):
                ops.append((node.op, node.right))
                node = node.left
            first = rec(node)
            terms = [first]
            for op, right in reversed(ops):
                r = rec(right)
                if isinstance(op, ast.Sub):
                    r = -r
                elif isinstance(op, ast.Div):
                    r = sp.Integer(1) / r
                terms.append(r)
            out = sp.Add(*terms) if fam is _ADD_FAMILY else sp.Mul(*terms)
            if out.is_Number:
                _check_number(out, where, text)
            return done(out)
        if isinstance(node.op, ast.Pow):
            base = rec(node.left)
            p = rec(node.right)
            _check_exponent(p, where, text)
            if base.is_Number and p.is_Number:   # bound the size of the result before computing it
                if base.is_Rational and p.is_Rational:
                    bits = max(abs(int(base.p)).bit_length(), abs(int(base.q)).bit_length())
                    if bits * abs(float(p)) > MAX_NUMBER_BITS + 64:
                        raise ResourceLimit(where, f"{echo(text)}: the power has about {int(bits * abs(float(p)))} bits, "
                                            f"the limit is {MAX_NUMBER_BITS} (MAX_NUMBER_BITS)",
                                            int(bits * abs(float(p))), MAX_NUMBER_BITS, "MAX_NUMBER_BITS")
            out = base ** p
            if out.is_Number:
                _check_number(out, where, text)
            return done(out)
        raise ExpressionError(where, f"{echo(text)}: operator {type(node.op).__name__} is not allowed")
    if isinstance(node, ast.UnaryOp):
        if isinstance(node.op, ast.USub):
            return done(-rec(node.operand))
        if isinstance(node.op, ast.UAdd):
            return rec(node.operand)
        raise ExpressionError(where, f"{echo(text)}: operator {type(node.op).__name__} is not allowed")
    if isinstance(node, ast.Call):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            fname = node.func.id if isinstance(node.func, ast.Name) else type(node.func).__name__
            raise ExpressionError(where, f"{echo(text)}: function {echo(fname, 30)} is not allowed "
                                  f"(allowed: {', '.join(sorted(FUNCTIONS))})")
        if node.keywords:
            raise ExpressionError(where, f"{echo(text)}: keyword arguments are not allowed")
        fn, nargs = FUNCTIONS[node.func.id]
        if len(node.args) != nargs:
            raise ExpressionError(where, f"{echo(text)}: {node.func.id} takes {nargs} argument(s)")
        return done(fn(*[rec(a) for a in node.args]))
    raise ExpressionError(where, f"{echo(text)}: {type(node).__name__} is not allowed in an expression")


# ------------------------------------------------------------------------------ the result
def measure(expr, where="expression", text=None, memo=None):
    """(tree size, depth) of ``expr`` counted on its shared graph (linear in distinct nodes,
    never expanding), refusing results over MAX_EXPR_NODES / MAX_EXPR_DEPTH, forbidden atoms
    (zoo, nan, oo, I), exponents over MAX_EXPONENT, oversized numbers and constant
    sub-expressions that are not finite reals (``acos(2)``, ``(-2)**(1/3)``).  Constants are
    evaluated once per distinct node in complex double precision (sympy's evalf walks trees,
    exponential on a shared graph)."""
    memo = {} if memo is None else memo     # id -> (size, depth, value or None if not constant, obj)
    shown = text if text is not None else "the expression"
    stack = [(expr, False)]
    while stack:
        e, done = stack.pop()
        k = id(e)
        if k in memo:
            continue
        if not done:
            if e.is_Atom:
                if e.is_Number or e in _FORBIDDEN_ATOMS:
                    _check_number(e, where, shown)
                memo[k] = (1, 1, None if e.is_Symbol else _atom_value(e), e)
                continue
            if e.is_Pow:
                _check_exponent(e.exp, where, shown)
            stack.append((e, True))
            stack.extend((a, False) for a in e.args if id(a) not in memo)
            continue
        kids = [memo[id(a)] for a in e.args]
        size = 1 + sum(c[0] for c in kids)
        depth = 1 + max((c[1] for c in kids), default=0)
        if size > MAX_EXPR_NODES:
            raise ResourceLimit(where, f"{echo(shown)} has {size} nodes after substituting definitions, the "
                                f"limit is {MAX_EXPR_NODES} (MAX_EXPR_NODES)", size, MAX_EXPR_NODES, "MAX_EXPR_NODES")
        if depth > MAX_EXPR_DEPTH:
            raise ResourceLimit(where, f"{echo(shown)} nests {depth} levels deep after substituting definitions, "
                                f"the limit is {MAX_EXPR_DEPTH} (MAX_EXPR_DEPTH)", depth, MAX_EXPR_DEPTH, "MAX_EXPR_DEPTH")
        val = None
        if all(c[2] is not None for c in kids):
            val = _node_value(e, [c[2] for c in kids])
            if not (math.isfinite(val.real) and math.isfinite(val.imag)):
                raise ExpressionError(where, f"{echo(shown)}: {echo(e, 30)} is not finite")
            if val.imag != 0 and abs(val.imag) > 1e-12 * max(1.0, abs(val.real)):
                raise ExpressionError(where, f"{echo(shown)}: {echo(e, 30)} is not real "
                                      f"(value {val.real:.6g}{val.imag:+.6g}i)")
        memo[k] = (size, depth, val, e)
    return memo[id(expr)][:2]


def _atom_value(e):
    try:
        return complex(float(e))
    except OverflowError:
        return complex(math.copysign(math.inf, 1 if e > 0 else -1))
    except (TypeError, ValueError):
        return complex(e.evalf(17))


def _sinc(z):
    return cmath.sin(z) / z if z != 0 else 1.0


_CMATH = {sp.sin: cmath.sin, sp.cos: cmath.cos, sp.tan: cmath.tan, sp.asin: cmath.asin,
          sp.acos: cmath.acos, sp.atan: cmath.atan, sp.sinh: cmath.sinh, sp.cosh: cmath.cosh,
          sp.tanh: cmath.tanh, sp.exp: cmath.exp, sp.log: cmath.log, sp.Abs: abs, sp.sinc: _sinc,
          sp.sign: lambda z: complex((z.real > 0) - (z.real < 0))}


def _node_value(e, vals):
    """The complex value of a constant node from its children's values (inf when it overflows)."""
    try:
        with np.errstate(all="ignore"):
            if e.is_Add:
                return complex(sum(vals))
            if e.is_Mul:
                out = 1 + 0j
                for v in vals:
                    out *= v
                return out
            if e.is_Pow:
                b, p = vals
                if b == 0 and p.real < 0:
                    return complex(math.inf)
                return complex(b ** p)
            fn = _CMATH.get(e.func)
            if fn is not None:
                return complex(fn(*vals))
            if e.func is sp.atan2:
                y, x = vals
                if y.imag or x.imag:
                    return complex(0, math.inf)
                return complex(math.atan2(y.real, x.real))
            return complex(e.evalf(17))       # a constant sympy made of something else (rare)
    except (OverflowError, ZeroDivisionError):
        return complex(math.inf)
    except (ValueError, TypeError, ArithmeticError):
        return complex(math.nan)


def check_total(exprs, where, limit=MAX_MATRIX_NODES, limit_name="MAX_MATRIX_NODES"):
    """Refuse a list of expressions whose tree sizes sum to more than ``limit``.

    Parameters
    ----------
    exprs : iterable of sympy.Expr
        The expressions.
    where : str
        The field of the model file, for the error message.
    limit : int, optional
        The largest admissible sum of tree sizes.
    limit_name : str, optional
        The name of the limit in the error message.

    Returns
    -------
    int
        The total number of nodes.

    Raises
    ------
    ResourceLimit
        When the total exceeds ``limit``.
    """
    total = sum(measure(e, where)[0] for e in exprs)
    if total > limit:
        raise ResourceLimit(where, f"the expressions have {total} nodes in all after substituting definitions, "
                            f"the limit is {limit} ({limit_name})", total, limit, limit_name)
    return total


def parse_definitions(defs: Mapping[str, object], base: Mapping[str, sp.Expr], where: str) -> dict:
    """Parse the ``[definitions]`` table: named expressions that may use each other.

    Parse a table of named definitions; each may use the others (resolved in dependency
    order, so the order of the table does not matter; cycles are an error).  Each text is
    parsed once and the order is found once (Kahn's algorithm): linear in the table.

    Parameters
    ----------
    defs : mapping of str to str or number
        The ``[definitions]`` table: name -> expression.
    base : mapping of str to sympy.Expr
        The identifiers the definitions may use besides each other.
    where : str
        The table's field name, for error messages.

    Returns
    -------
    dict of str to sympy.Expr
        Every definition in terms of the ``base`` identifiers.

    Raises
    ------
    ExpressionError
        When a name is invalid or taken, an expression is bad, or the definitions form a cycle.
    ResourceLimit
        When the table has too many definitions.
    """
    if len(defs) > MAX_DEFINITIONS:
        raise ResourceLimit(where, f"{len(defs)} definitions, the limit is {MAX_DEFINITIONS} (MAX_DEFINITIONS)",
                            len(defs), MAX_DEFINITIONS, "MAX_DEFINITIONS")
    for key in defs:
        if not isinstance(key, str) or not key.isidentifier():
            raise ExpressionError(f"{where}.{clip(key, 30)}", "not a valid name")
        if key in base or key in FUNCTIONS or key in CONSTANTS:
            raise ExpressionError(f"{where}.{key}", "name clashes with a symbol, function or constant")
    trees, deps = {}, {}
    for key, value in defs.items():
        field = f"{where}.{key}"
        if isinstance(value, str):
            trees[key] = _parse_tree(value, field)
            deps[key] = {n.id for n in ast.walk(trees[key]) if isinstance(n, ast.Name)} & defs.keys()
        else:
            deps[key] = set()
    users = {k: [] for k in defs}
    missing = {}
    for key, used in deps.items():
        missing[key] = len(used)
        for u in used:
            users[u].append(key)
    order = []
    ready = deque(k for k in defs if missing[k] == 0)
    while ready:
        k = ready.popleft()
        order.append(k)
        for v in users[k]:
            missing[v] -= 1
            if missing[v] == 0:
                ready.append(v)
    if len(order) != len(defs):
        cyc = sorted(k for k in defs if missing[k] > 0)
        raise ExpressionError(where, f"definitions {_names_list(cyc, 8)} depend on each other in a cycle")
    names = dict(base)
    out = {}
    memo = {}          # shared: each node of the definitions' graph is measured once
    for key in order:
        field = f"{where}.{key}"
        value = defs[key]
        if key in trees:
            expr = _finish(_build(trees[key], names, field, value, memo), field, value, memo)
        else:
            expr = _parse(value, names, field, memo)
        names[key] = expr
        out[key] = expr
    return out


# ---------------------------------------------------------------------------------------------
# Numeric evaluation

# sympy's sinc is sin(x)/x (unnormalized); its numpy printer already emits numpy.sinc(x/pi)
# (numpy's sinc is normalized), so no override is needed (tests/test_model.py checks the values)
_NUMPY_MODULE = ["numpy"]


class MatrixFunction:
    """A matrix of sympy expressions compiled once for vectorized evaluation.

    ``f(values)`` with ``values`` of shape (K, nvars) returns an array of shape (K, r, c);
    a 1-D ``values`` of length nvars returns (r, c).

    Parameters
    ----------
    matrix : sympy.Matrix
        The r x c matrix of expressions.
    variables : sequence of sympy.Symbol
        The symbols, in the order of the columns of ``values``.
    """

    def __init__(self, matrix: sp.Matrix, variables: Sequence[sp.Symbol]):
        self.matrix = sp.Matrix(matrix)
        self.variables = list(variables)
        self.shape = self.matrix.shape
        entries = list(self.matrix)
        self._const = np.zeros(len(entries))
        self._funcs = []
        for idx, e in enumerate(entries):
            free = e.free_symbols
            unknown = free - set(self.variables)
            if unknown:
                raise ExpressionError(None, f"expression {echo(e)} uses symbols {sorted(map(str, unknown))} "
                                      f"that are not variables here")
            if not free:
                self._const[idx] = float(e)
            else:
                self._funcs.append((idx, sp.lambdify(self.variables, e, modules=_NUMPY_MODULE)))

    def __call__(self, values) -> np.ndarray:
        v = np.asarray(values, dtype=float)
        single = v.ndim == 1
        v = np.atleast_2d(v)
        K = v.shape[0]
        out = np.broadcast_to(self._const, (K, self._const.size)).copy()
        cols = [v[:, i] for i in range(v.shape[1])]
        for idx, f in self._funcs:
            out[:, idx] = np.broadcast_to(f(*cols), (K,))
        out = out.reshape(K, *self.shape)
        return out[0] if single else out


def lambdify_vector(exprs: Iterable[sp.Expr], variables: Sequence[sp.Symbol]) -> MatrixFunction:
    return MatrixFunction(sp.Matrix(list(exprs)), variables)
