"""Safe formulas in one variable ``y`` with exact first and second derivatives.

Cost functions may be given as text (``"(y+3)**2"``) in scenario files, so the
text is untrusted: it is parsed with :func:`ast.parse` and walked with a strict
whitelist into a small tree of our own immutable nodes. User text is never
evaluated, executed or compiled to run.

The tree is evaluated with second-order forward-mode jets: every node yields
``(value, d/dy, d2/dy2)``, so gradients and Hessians are exact up to rounding
(no finite differences). Two numerically fragile patterns are rewritten while
building the tree: ``log(exp(a) + exp(b))`` becomes ``logaddexp(a, b)`` (the
paper's ``f3 = ln(e^{-0.1y} + e^{0.3y}) + y^2`` overflows naively for large
``|y|``) and ``log(1 + u)`` becomes ``log1p(u)``.

Two evaluators are built from the tree: one over plain Python floats with the
:mod:`math` module (the ODE right-hand side calls the gradient on scalars, so
this path must take microseconds, not the tens of microseconds numpy needs for
many tiny ufunc calls), and one over numpy arrays. Where the float path raises
(overflow, ``log(0)``, division by zero) or yields a non-finite number, the
numpy path recomputes the point, so both give IEEE results (``inf``/``nan``)
instead of exceptions.
"""
from __future__ import annotations

import ast
import math
import re
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np

from .errors import ModelError

__all__ = ["Expression", "FUNCTIONS", "MAX_LENGTH", "MAX_DEPTH",
           "Node", "Const", "Var", "Add", "Sub", "Mul", "Div", "Pow", "Neg", "Func"]

#: Allowed functions and their number of (positional) arguments.
FUNCTIONS: dict[str, int] = {"exp": 1, "log": 1, "log1p": 1, "sqrt": 1, "logaddexp": 2,
                             "sin": 1, "cos": 1, "tanh": 1, "abs": 1}
MAX_LENGTH = 2000   #: longest accepted text, in characters
MAX_DEPTH = 200     #: deepest accepted tree; keeps recursion far from Python's limit

_FIELD = "expr"
_ALLOWED = ", ".join(FUNCTIONS)

Jet = tuple  # (value, first derivative, second derivative)
ArrayLike = Union[float, np.ndarray]


# --------------------------------------------------------------------------- tree

class Node:
    """Base of the immutable expression tree; ``str()`` renders valid formula text."""

    prec = 9  # binding strength used to place parentheses when rendering


@dataclass(frozen=True)
class Const(Node):
    """A numeric constant."""

    value: float

    @property
    def prec(self) -> int:  # type: ignore[override]
        """Binding strength, for parenthesizing the printed text."""
        return 3 if self.value < 0 else 9

    def __str__(self) -> str:
        return _fmt(self.value)


@dataclass(frozen=True)
class Var(Node):
    """The variable y."""

    def __str__(self) -> str:
        return "y"


@dataclass(frozen=True)
class _Bin(Node):
    left: Node
    right: Node
    sym = "?"
    right_assoc = False  # only ** groups to the right

    def __str__(self) -> str:
        left, right = str(self.left), str(self.right)
        if self.left.prec < self.prec or (self.right_assoc and self.left.prec == self.prec):
            left = f"({left})"
        if self.right.prec < self.prec or (not self.right_assoc and self.right.prec == self.prec):
            right = f"({right})"
        return f"{left} {self.sym} {right}" if self.prec == 1 else f"{left}{self.sym}{right}"


class Add(_Bin):
    """a + b."""

    sym, prec = "+", 1


class Sub(_Bin):
    """a - b."""

    sym, prec = "-", 1


class Mul(_Bin):
    """a * b."""

    sym, prec = "*", 2


class Div(_Bin):
    """a / b."""

    sym, prec = "/", 2


class Pow(_Bin):
    """a ** b."""

    sym, prec, right_assoc = "**", 4, True


@dataclass(frozen=True)
class Neg(Node):
    """-a."""

    operand: Node
    prec = 3

    def __str__(self) -> str:
        inner = str(self.operand)
        return f"-({inner})" if self.operand.prec < 3 else f"-{inner}"


@dataclass(frozen=True)
class Func(Node):
    """A named function of one argument (exp, log, ...)."""

    name: str
    args: tuple

    def __str__(self) -> str:
        return f"{self.name}({', '.join(map(str, self.args))})"


def _fmt(x: float) -> str:
    """Shortest round-trip text of a float, without a trailing ``.0``."""
    if math.isfinite(x) and x == int(x) and abs(x) < 1e16:
        return str(int(x))
    return repr(float(x))


def _depends_on_y(node: Node) -> bool:
    if isinstance(node, Var):
        return True
    if isinstance(node, _Bin):
        return _depends_on_y(node.left) or _depends_on_y(node.right)
    if isinstance(node, Neg):
        return _depends_on_y(node.operand)
    if isinstance(node, Func):
        return any(_depends_on_y(a) for a in node.args)
    return False


# ------------------------------------------------------------------ builders with folding

def _fold(node: Node) -> Node:
    """Replace a node whose children are all constants by its value."""
    with np.errstate(all="ignore"):
        value = float(_compile(node, _NUMPY)(0.0)[0])
    if not math.isfinite(value):
        raise ModelError(_FIELD, f"constant part '{node}' evaluates to {value} "
                                 "(overflow or undefined)")
    return Const(value)


def _binop(cls: type, left: Node, right: Node) -> Node:
    node = cls(left, right)
    return _fold(node) if isinstance(left, Const) and isinstance(right, Const) else node


def _neg(operand: Node) -> Node:
    return Const(-operand.value) if isinstance(operand, Const) else Neg(operand)


def _terms(node: Node) -> list:
    """The summands of a chain of ``+``/``-`` (a subtracted ``b`` becomes ``-b``)."""
    if isinstance(node, Add):
        return _terms(node.left) + _terms(node.right)
    if isinstance(node, Sub):
        return _terms(node.left) + [_neg(t) for t in _terms(node.right)]
    return [node]


def _sum(terms: list) -> Node:
    acc = terms[0]
    for t in terms[1:]:
        acc = _binop(Add, acc, t)
    return acc


def _rewrite_log(arg: Node) -> Node | None:
    """``log(e^a + e^b + c)`` -> nested logaddexp; ``log(1 + u)`` -> ``log1p(u)``."""
    terms = _terms(arg)
    if len(terms) < 2:
        return None
    exps = [t.args[0] for t in terms if isinstance(t, Func) and t.name == "exp"]
    consts = [t.value for t in terms if isinstance(t, Const)]
    rest = [t for t in terms if not isinstance(t, Const)]
    if exps and len(exps) + len(consts) == len(terms) and (not consts or sum(consts) > 0):
        logs = exps + ([Const(math.log(sum(consts)))] if consts else [])
        acc = logs[0]
        for t in logs[1:]:
            acc = _func("logaddexp", (acc, t))
        return acc
    if consts and sum(consts) == 1.0 and rest:
        return _func("log1p", (_sum(rest),))
    return None


def _func(name: str, args: tuple) -> Node:
    if name == "log":
        rewritten = _rewrite_log(args[0])
        if rewritten is not None:
            return rewritten
    node = Func(name, tuple(args))
    return _fold(node) if all(isinstance(a, Const) for a in args) else node


# ------------------------------------------------------------------------------- parser

_BINOPS = {ast.Add: Add, ast.Sub: Sub, ast.Mult: Mul, ast.Div: Div, ast.Pow: Pow}
_BAD_OPS = {ast.FloorDiv: "//", ast.Mod: "%", ast.MatMult: "@", ast.BitAnd: "&",
            ast.BitOr: "|", ast.BitXor: "^", ast.LShift: "<<", ast.RShift: ">>",
            ast.Not: "not", ast.Invert: "~"}
_BAD_NODES = {
    ast.Attribute: "attribute access is", ast.Subscript: "subscripts are",
    ast.Lambda: "lambda expressions are", ast.Compare: "comparisons are",
    ast.IfExp: "conditional expressions (if/else) are", ast.BoolOp: "'and'/'or' are",
    ast.List: "lists are", ast.Tuple: "tuples are", ast.Dict: "dicts are", ast.Set: "sets are",
    ast.ListComp: "comprehensions are", ast.SetComp: "comprehensions are",
    ast.DictComp: "comprehensions are", ast.GeneratorExp: "comprehensions are",
    ast.JoinedStr: "strings are", ast.NamedExpr: "assignments (:=) are",
    ast.Starred: "argument unpacking (*) is", ast.Slice: "slices are",
    ast.Await: "await is", ast.Yield: "yield is", ast.YieldFrom: "yield is",
}


def _fail(node: ast.AST, reason: str, lead: int, col: int | None = None) -> ModelError:
    """Make a ModelError naming the 1-based column of ``node`` (or of 0-based ``col``) in the text."""
    col = getattr(node, "col_offset", None) if col is None else col
    where = f" at column {col + 1 + lead}" if col is not None else ""
    return ModelError(_FIELD, f"{reason}{where}")


def _convert_binop(node: ast.BinOp, d: int, lead: int, src: str) -> Node:
    op = type(node.op)
    if op not in _BINOPS:
        sym = _BAD_OPS.get(op, op.__name__)
        at = src.find(sym, node.left.end_col_offset or 0)
        hint = "use ** for powers" if op is ast.BitXor else "allowed: + - * / **"
        raise _fail(node, f"operator '{sym}' is not allowed ({hint})", lead, at if at >= 0 else None)
    return _binop(_BINOPS[op], _convert(node.left, d, lead, src), _convert(node.right, d, lead, src))


def _convert_unary(node: ast.UnaryOp, d: int, lead: int, src: str) -> Node:
    if isinstance(node.op, ast.UAdd):
        return _convert(node.operand, d, lead, src)
    if isinstance(node.op, ast.USub):
        return _neg(_convert(node.operand, d, lead, src))
    raise _fail(node, f"operator '{_BAD_OPS.get(type(node.op), '?')}' is not allowed", lead)


def _convert_constant(node: ast.Constant, d: int, lead: int, src: str) -> Node:
    v = node.value
    if isinstance(v, bool) or v is None or v is Ellipsis:
        raise _fail(node, f"{v!r} is not allowed (only numbers and y)", lead)
    if isinstance(v, complex):
        raise _fail(node, f"complex numbers are not allowed (got {v!r})", lead)
    if isinstance(v, (str, bytes)):
        raise _fail(node, "strings are not allowed", lead)
    if not isinstance(v, (int, float)):
        raise _fail(node, f"constant {v!r} is not allowed", lead)
    try:
        value = float(v)
    except OverflowError:
        value = math.inf
    if not math.isfinite(value):
        raise _fail(node, "number is too large (overflows to inf)", lead)
    return Const(value)


def _convert_name(node: ast.Name, d: int, lead: int, src: str) -> Node:
    if node.id == "y":
        return Var()
    if node.id in FUNCTIONS:
        raise _fail(node, f"'{node.id}' is a function; call it like {node.id}(y)", lead)
    raise _fail(node, f"unknown name '{node.id}' (the variable is y)", lead)


def _convert_call(node: ast.Call, d: int, lead: int, src: str) -> Node:
    if not isinstance(node.func, ast.Name):
        raise _fail(node, f"only plain calls of {_ALLOWED} are allowed", lead)
    name = node.func.id
    if name == "y":
        raise _fail(node, "'y' is the variable, not a function", lead)
    if name not in FUNCTIONS:
        raise _fail(node, f"function '{name}' is not allowed (allowed: {_ALLOWED})", lead)
    if node.keywords:
        raise _fail(node, f"keyword arguments are not allowed in {name}()", lead)
    if any(isinstance(a, ast.Starred) for a in node.args):
        raise _fail(node, f"argument unpacking (*) is not allowed in {name}()", lead)
    if len(node.args) != FUNCTIONS[name]:
        n = FUNCTIONS[name]
        raise _fail(node, f"{name}() takes {n} argument{'s' if n > 1 else ''} (got {len(node.args)})", lead)
    return _func(name, tuple(_convert(a, d, lead, src) for a in node.args))


_CONVERTERS = {ast.BinOp: _convert_binop, ast.UnaryOp: _convert_unary, ast.Constant: _convert_constant,
               ast.Name: _convert_name, ast.Call: _convert_call}


def _convert(node: ast.AST, depth: int, lead: int, src: str = "") -> Node:
    """Whitelist walk of the Python AST into our tree (folding and rewriting on the way)."""
    if depth > MAX_DEPTH:
        raise ModelError(_FIELD, f"is nested too deeply (more than {MAX_DEPTH} levels)")
    if isinstance(node, ast.Expression):
        return _convert(node.body, depth + 1, lead, src)
    convert = _CONVERTERS.get(type(node))
    if convert is None:
        what = _BAD_NODES.get(type(node), f"'{type(node).__name__}' syntax is")
        raise _fail(node, f"{what} not allowed", lead)
    return convert(node, depth + 1, lead, src)


def _parse(text: object) -> Node:
    if not isinstance(text, str):
        raise ModelError(_FIELD, f"must be a string (got {type(text).__name__})")
    if len(text) > MAX_LENGTH:
        raise ModelError(_FIELD, f"is too long ({len(text)} characters, at most {MAX_LENGTH})")
    if "\x00" in text:
        raise ModelError(_FIELD, "contains a NUL character")
    # One logical line keeps column numbers meaningful and lets YAML block scalars through.
    flat = re.sub(r"\s", " ", text)
    body = flat.lstrip()
    lead = len(flat) - len(body)
    if not body.strip():
        raise ModelError(_FIELD, "is empty (expected a formula in y, e.g. (y+3)**2)")
    try:
        tree = ast.parse(body.rstrip(), mode="eval")
    except SyntaxError as exc:
        src = body.rstrip()
        if not exc.offset or exc.offset > len(src):
            raise ModelError(_FIELD, f"invalid syntax: the formula ends unexpectedly "
                                     f"(at column {len(src) + 1 + lead})") from None
        msg = exc.msg or "invalid syntax"
        if "comma" in msg:
            msg = "missing operator? e.g. write 2*y, not 2 y"
        detail = "" if msg == "invalid syntax" else f" ({msg})"
        raise ModelError(_FIELD, f"invalid syntax at column {exc.offset + lead}{detail}") from None
    except (RecursionError, MemoryError, ValueError):
        raise ModelError(_FIELD, "is nested too deeply or malformed") from None
    try:
        return _convert(tree, 0, lead, body)
    except RecursionError:
        raise ModelError(_FIELD, "is nested too deeply") from None


# --------------------------------------------------------------------------- evaluation

def _s_sign(u: float) -> float:
    return 1.0 if u > 0 else (-1.0 if u < 0 else 0.0)


def _np_expit(x):
    """Logistic function for arrays, stable for any magnitude (tanh form, no scipy needed)."""
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, dtype=float)))


def _s_expit(x: float) -> float:
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


_LN2 = math.log(2.0)


def _s_logaddexp(a: float, b: float) -> float:
    if a == b:
        return a + _LN2
    return max(a, b) + math.log1p(math.exp(-abs(a - b)))


@dataclass(frozen=True)
class _Backend:
    """The functions a compiled expression calls: on Python floats or on numpy arrays."""

    exp: Callable
    log: Callable
    log1p: Callable
    sqrt: Callable
    sin: Callable
    cos: Callable
    tanh: Callable
    abs: Callable
    sign: Callable
    pow: Callable
    expit: Callable
    logaddexp: Callable
    const: Callable


#: Scalar backend: math functions on Python floats (may raise; caller falls back).
_MATH = _Backend(
    exp=math.exp, log=math.log, log1p=math.log1p, sqrt=math.sqrt, sin=math.sin,
    cos=math.cos, tanh=math.tanh, abs=abs, sign=_s_sign, pow=math.pow,
    expit=_s_expit, logaddexp=_s_logaddexp, const=float)
#: Array backend: numpy ufuncs; call under ``np.errstate(all="ignore")``.
_NUMPY = _Backend(
    exp=np.exp, log=np.log, log1p=np.log1p, sqrt=np.sqrt, sin=np.sin, cos=np.cos,
    tanh=np.tanh, abs=np.abs, sign=np.sign, pow=np.power, expit=_np_expit,
    logaddexp=np.logaddexp, const=np.float64)


def _phi(name: str, o: _Backend) -> Callable:
    """``u -> (phi(u), phi'(u), phi''(u))`` for a unary function, in backend ``o``."""
    if name == "exp":
        def phi(u):
            e = o.exp(u)
            return e, e, e
    elif name == "log":
        def phi(u):
            return o.log(u), 1.0 / u, -1.0 / (u * u)
    elif name == "log1p":
        def phi(u):
            w = 1.0 + u
            return o.log1p(u), 1.0 / w, -1.0 / (w * w)
    elif name == "sqrt":
        def phi(u):
            s = o.sqrt(u)
            return s, 0.5 / s, -0.25 / (s * u)
    elif name == "sin":
        def phi(u):
            s = o.sin(u)
            return s, o.cos(u), -s
    elif name == "cos":
        def phi(u):
            c = o.cos(u)
            return c, -o.sin(u), -c
    elif name == "tanh":
        def phi(u):
            t = o.tanh(u)
            q = 1.0 - t * t
            return t, q, -2.0 * t * q
    elif name == "abs":
        def phi(u):
            return o.abs(u), o.sign(u), 0.0
    else:  # pragma: no cover - the parser only admits FUNCTIONS
        raise AssertionError(name)
    return phi


def _affine(node: Node) -> bool:
    """True if ``node`` is ``k*y + c`` in some form, i.e. its second derivative is 0."""
    if isinstance(node, (Var, Const)):
        return True
    if isinstance(node, (Add, Sub)):
        return _affine(node.left) and _affine(node.right)
    if isinstance(node, Mul):
        return ((isinstance(node.left, Const) and _affine(node.right))
                or (isinstance(node.right, Const) and _affine(node.left)))
    if isinstance(node, Div):
        return isinstance(node.right, Const) and _affine(node.left)
    if isinstance(node, Neg):
        return _affine(node.operand)
    return False


def _compile(node: Node, o: _Backend) -> Callable:
    """Nested closures ``y -> (f, f', f'')`` for ``node`` in backend ``o``.

    Constant operands get specialised closures so the common ``k*u``, ``u + c``
    and ``u**2`` cost one closure call instead of a generic product rule.
    """
    if isinstance(node, Const):
        c = o.const(node.value)
        return lambda y: (c, 0.0, 0.0)
    if isinstance(node, Var):
        return lambda y: (y, 1.0, 0.0)
    if isinstance(node, Neg):
        f = _compile(node.operand, o)

        def neg(y):
            v, d, dd = f(y)
            return -v, -d, -dd
        return neg
    if isinstance(node, Func):
        if node.name == "logaddexp":
            return _compile_logaddexp(node, o)
        f, phi = _compile(node.args[0], o), _phi(node.name, o)
        if _affine(node.args[0]):  # u'' == 0: skip the term (saves time, avoids inf*0)
            def func_affine(y):
                u, du, _ = f(y)
                p0, p1, p2 = phi(u)
                return p0, p1 * du, p2 * du * du
            return func_affine

        def func(y):
            u, du, ddu = f(y)
            p0, p1, p2 = phi(u)
            return p0, p1 * du, p2 * du * du + p1 * ddu
        return func
    a, b = node.left, node.right
    if isinstance(node, Pow):
        return _compile_pow(node, o)
    fa, fb = _compile(a, o), _compile(b, o)
    if isinstance(node, (Add, Sub)):
        sgn = 1.0 if isinstance(node, Add) else -1.0
        if isinstance(b, Const):
            c = o.const(sgn * b.value)

            def add_c(y):
                v, d, dd = fa(y)
                return v + c, d, dd
            return add_c
        if isinstance(node, Add):
            def add(y):
                u, du, ddu = fa(y)
                w, dw, ddw = fb(y)
                return u + w, du + dw, ddu + ddw
            return add

        def sub(y):
            u, du, ddu = fa(y)
            w, dw, ddw = fb(y)
            return u - w, du - dw, ddu - ddw
        return sub
    if isinstance(node, Mul):
        if isinstance(a, Const) or isinstance(b, Const):
            k = o.const(a.value if isinstance(a, Const) else b.value)
            g = fb if isinstance(a, Const) else fa

            def mul_c(y):
                v, d, dd = g(y)
                return k * v, k * d, k * dd
            return mul_c

        def mul(y):
            u, du, ddu = fa(y)
            w, dw, ddw = fb(y)
            return u * w, du * w + u * dw, ddu * w + 2.0 * du * dw + u * ddw
        return mul
    if isinstance(node, Div):
        if isinstance(b, Const):
            c = o.const(b.value)

            def div_c(y):
                v, d, dd = fa(y)
                return v / c, d / c, dd / c
            return div_c

        def div(y):  # q = u/w, from u = q w differentiated twice
            u, du, ddu = fa(y)
            w, dw, ddw = fb(y)
            q = u / w
            dq = (du - q * dw) / w
            return q, dq, (ddu - 2.0 * dq * dw - q * ddw) / w
        return div
    raise AssertionError(type(node))  # pragma: no cover


def _compile_pow(node: Pow, o: _Backend) -> Callable:
    base, expo = node.left, node.right
    if not isinstance(expo, Const):
        # u**v = exp(v log u); defined for u > 0 only (nan otherwise).
        return _compile(Func("exp", (Mul(expo, Func("log", (base,))),)), o)
    n = expo.value
    f = _compile(base, o)
    if n == 0.0:
        one = o.const(1.0)
        return lambda y: (one, 0.0, 0.0)
    if n == 1.0:
        return f
    if n == 2.0:
        def square(y):
            u, du, ddu = f(y)
            return u * u, 2.0 * u * du, 2.0 * (du * du + u * ddu)
        return square
    p, n1, n2, nn1 = o.pow, n - 1.0, n - 2.0, n * (n - 1.0)

    def power(y):
        u, du, ddu = f(y)
        d1 = n * p(u, n1)
        return p(u, n), d1 * du, nn1 * p(u, n2) * du * du + d1 * ddu
    return power


def _compile_logaddexp(node: Func, o: _Backend) -> Callable:
    """log(e^a + e^b) with weights s = expit(a-b), 1-s = expit(b-a): stable for huge a, b."""
    fa, fb = _compile(node.args[0], o), _compile(node.args[1], o)
    lae, expit = o.logaddexp, o.expit

    def logaddexp(y):
        a, da, dda = fa(y)
        b, db, ddb = fb(y)
        s, t = expit(a - b), expit(b - a)
        g = da - db
        return lae(a, b), s * da + t * db, s * dda + t * ddb + s * t * g * g
    return logaddexp


# ------------------------------------------------------------------------ public class

class Expression:
    """A parsed, validated formula in ``y`` with exact derivatives.

    ``Expression.parse("(y+3)**2").derivatives(1.0) == (16.0, 8.0, 2.0)``.
    Instances are immutable; ``text`` is the text as given, ``tree`` the
    simplified node tree (``str(expr.tree)`` shows the rewritten form).
    """

    __slots__ = ("text", "tree", "_fast", "_array")

    def __init__(self, text: str, tree: Node) -> None:
        self.text = text
        self.tree = tree
        self._fast = _compile(tree, _MATH)
        self._array = _compile(tree, _NUMPY)

    @classmethod
    def parse(cls, text: str) -> "Expression":
        """Parse ``text``; raises ``ModelError("expr", ...)`` for anything not allowed."""
        return cls(text, _parse(text))

    @property
    def depends_on_y(self) -> bool:
        """False if the formula simplified to a constant or has no ``y`` in it."""
        return _depends_on_y(self.tree)

    def jet(self, y: float) -> tuple[float, float, float]:
        """``(f, f', f'')`` at a scalar ``y`` as Python floats (fast path)."""
        y = float(y)
        try:
            v, d, dd = self._fast(y)
            s = v + d + dd
            if s - s == 0.0:  # all three finite
                return v, d, dd
        except (ArithmeticError, ValueError):
            pass
        with np.errstate(all="ignore"):
            v, d, dd = self._array(np.float64(y))
        return float(v), float(d), float(dd)

    def derivatives(self, y: ArrayLike) -> tuple:
        """``(f, f', f'')``: floats for a scalar ``y``, arrays of ``y``'s shape for arrays."""
        if not isinstance(y, np.ndarray) and np.ndim(y) == 0:
            return self.jet(y)
        arr = np.asarray(y, dtype=float)
        with np.errstate(all="ignore"):
            parts = self._array(arr)
        return tuple(np.array(np.broadcast_to(p, arr.shape), dtype=float) for p in parts)

    def __call__(self, y: ArrayLike) -> ArrayLike:
        """Evaluate at y (a number or an array)."""
        return self.derivatives(y)[0]

    def __repr__(self) -> str:
        return f"Expression.parse({self.text!r})"

    def __str__(self) -> str:
        return self.text

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Expression) and other.tree == self.tree

    def __hash__(self) -> int:
        return hash(self.tree)
