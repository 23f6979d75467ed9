"""Local cost functions ``f_i(y)`` of the resource-allocation problem.

Each agent minimises its own strongly convex cost; the coordination law needs
``f_i'`` (called four times per RK4 step, so :meth:`Cost.grad` is a hot path
on Python floats) and the curvature bounds ``h_low <= f_i'' <= h_high`` that
Assumption 1 of the paper requires (``h_low > 0``) and that the gain design
uses. Costs are built from scenario mappings by :func:`make_cost`; invalid
input raises :class:`~.errors.ModelError` naming the offending field.
"""
from __future__ import annotations

import math
import numbers
from abc import ABC, abstractmethod
from typing import Any, Callable, ClassVar, Mapping

import numpy as np

from .errors import ModelError
from .params import check_number, no_unknown
from .expression import Expression

__all__ = ["Cost", "QuadraticCost", "ExpressionCost", "make_cost", "STRONG_CONVEXITY_MIN"]

#: ``inf f''`` at or below this counts as "not strongly convex" (rounding-level curvature).
STRONG_CONVEXITY_MIN = 1e-9


def _real(field: str, x: object) -> float:
    """``x`` as a finite float, or ModelError(field) for bools, strings, nan, inf, ..."""
    if isinstance(x, np.bool_):
        raise ModelError(field, f"must be a number (got {x!r})")
    if isinstance(x, numbers.Real) and not isinstance(x, (int, float)):
        x = float(x)
    return check_number(x, field)


def _num(x: float) -> str:
    """Compact number text for descriptions: 6 significant digits, no trailing zeros."""
    return f"{x:.6g}"


class Cost(ABC):
    """A strongly convex, twice differentiable cost of one real decision ``y``."""

    kind: ClassVar[str]

    @abstractmethod
    def value(self, y: float) -> float:
        """f(y)."""

    @abstractmethod
    def grad(self, y: float) -> float:
        """f'(y) as a Python float."""

    @abstractmethod
    def hess(self, y: float) -> float:
        """f''(y) as a Python float."""

    @abstractmethod
    def curvature_bounds(self) -> tuple[float, float]:
        """``(h_low, h_high)``: inf and sup of f'' over R (``h_high`` may be ``math.inf``)."""

    @abstractmethod
    def describe(self) -> str:
        """Short human-readable formula, e.g. ``"0.1 y^2 - 0.05 y + 1"``."""

    @classmethod
    def stacked_grad(cls, costs: "list[Cost]") -> "Callable[[np.ndarray], np.ndarray] | None":
        """f'(y) of these costs (all of this class) vectorized over them, or None (:mod:`.batch`)."""
        return None


class QuadraticCost(Cost):
    """``a y^2 + b y + c`` with ``a > 0``; f'' = 2a exactly, so the bounds are (2a, 2a)."""

    kind = "quadratic"

    def __init__(self, a: float, b: float = 0.0, c: float = 0.0) -> None:
        self.a, self.b, self.c = _real("a", a), _real("b", b), _real("c", c)
        if not self.a > 0:
            raise ModelError("a", f"must be > 0 (got {_num(self.a)})")
        self._two_a = 2.0 * self.a

    def value(self, y: float) -> float:
        """f(y)."""
        y = float(y)
        return (self.a * y + self.b) * y + self.c

    def grad(self, y: float) -> float:
        """f'(y)."""
        return self._two_a * float(y) + self.b

    @classmethod
    def stacked_grad(cls, costs: "list[QuadraticCost]"):
        """f'(y) of these costs, vectorized over them, to the bit of :meth:`grad` each."""
        two_a = np.array([c._two_a for c in costs])
        b = np.array([c.b for c in costs])
        return lambda y: two_a * y + b

    def hess(self, y: float) -> float:
        """f''(y)."""
        return self._two_a

    def curvature_bounds(self) -> tuple[float, float]:
        """(inf, sup) of f'' over the reals: h_i and the largest curvature."""
        return self._two_a, self._two_a

    def describe(self) -> str:
        """The cost as ``check`` prints it."""
        text = "y^2" if self.a == 1 else f"{_num(self.a)} y^2"
        for coef, unit in ((self.b, " y"), (self.c, "")):
            if coef:
                mag = abs(coef)
                body = unit.strip() if (mag == 1 and unit) else f"{_num(mag)}{unit}"
                text += f" {'-' if coef < 0 else '+'} {body}"
        return text

    def __repr__(self) -> str:
        return f"QuadraticCost(a={self.a!r}, b={self.b!r}, c={self.c!r})"


def _grid() -> np.ndarray:
    """Sample points for the numerical curvature scan: dense near 0, reaching +-1e6."""
    outer = np.logspace(-3, 4, 2000)
    huge = np.array([1e5, 1e6])
    return np.unique(np.concatenate([np.linspace(-50.0, 50.0, 20001), outer, -outer,
                                     huge, -huge, [0.0]]))


_GRID = _grid()


def _pick(ys: np.ndarray) -> float:
    """A representative bad point for a message: the smallest |y|, or a nearby integer."""
    y_min = float(ys[np.argmin(np.abs(ys))])
    ints = ys[(ys == np.round(ys)) & (np.abs(ys) <= 2 * abs(y_min) + 1)]
    return float(ints[np.argmin(np.abs(ints))]) if ints.size else y_min


def _refine(fun: Callable[[float], float], ys: np.ndarray, i: int) -> tuple[float, float]:
    """Minimise ``fun`` between the grid neighbours of index ``i``; (argmin, min)."""
    from scipy.optimize import minimize_scalar  # lazy: an agent process should not pay for scipy
    best = (float(ys[i]), fun(float(ys[i])))
    if 0 < i < ys.size - 1:
        res = minimize_scalar(fun, bounds=(float(ys[i - 1]), float(ys[i + 1])),
                              method="bounded", options={"xatol": 1e-10})
        if res.success and math.isfinite(res.fun) and res.fun < best[1]:
            best = (float(res.x), float(res.fun))
    return best


def _y(y: float) -> str:
    return f"{y:.6g}"


class ExpressionCost(Cost):
    """A cost given as a formula in ``y`` (see :mod:`.expression`), with exact jets.

    The curvature bounds are computed *numerically*, once, at construction:
    f'' is sampled on a fixed grid covering [-1e6, 1e6] (dense on [-50, 50],
    logarithmic out to 1e4, plus +-1e5 and +-1e6), the minimum is refined with
    a bounded scalar minimisation between the neighbours of the grid argmin,
    and ``h_high`` is reported as ``inf`` if f'' still grows between |y| = 1e5
    and |y| = 1e6. A formula that is non-finite, non-convex or not strongly
    convex on the grid is rejected; features narrower than the grid spacing
    (about 0.005 near 0) can be missed.
    """

    kind = "expression"

    def __init__(self, expr: Expression | str) -> None:
        self.expression = expr if isinstance(expr, Expression) else Expression.parse(expr)
        if not self.expression.depends_on_y:
            raise ModelError("expr", f"does not depend on y ('{self.expression.text.strip()}' "
                                     "is constant, so it has no unique minimiser)")
        self._jet = self.expression.jet
        self._bounds = self._scan()

    def _scan(self) -> tuple[float, float]:
        ys = _GRID
        f, d, h = self.expression.derivatives(ys)
        undefined = np.isnan(f)
        if undefined.any():
            y = _pick(ys[undefined])
            raise ModelError("expr", f"not defined for all real y, e.g. at y = {_y(y)}")
        if not np.isfinite(f).all():
            y = _pick(ys[~np.isfinite(f)])
            raise ModelError("expr", f"not finite for all real y: f({_y(y)}) = {self.value(y):g} "
                                     "(overflow or pole)")
        bad = ~(np.isfinite(d) & np.isfinite(h))
        if bad.any():
            y = _pick(ys[bad])
            raise ModelError("expr", "not twice differentiable for all real y, "
                                     f"e.g. at y = {_y(y)}")
        lo_y, lo = _refine(self.hess, ys, int(np.argmin(h)))
        negative = h < -STRONG_CONVEXITY_MIN
        if negative.any() or lo < -STRONG_CONVEXITY_MIN:
            y = _pick(ys[negative]) if negative.any() else lo_y
            raise ModelError("expr", f"not convex: f''(y) = {self.hess(y):.4g} < 0 at y = {_y(y)}")
        if lo <= STRONG_CONVEXITY_MIN:
            flat = h <= STRONG_CONVEXITY_MIN
            y = _pick(ys[flat]) if flat.any() else lo_y
            raise ModelError("expr", f"not strongly convex: inf f'' = {lo:.3g} (Assumption 1 "
                                     f"needs inf f'' > 0; f''({_y(y)}) = {self.hess(y):.3g})")
        # f'' still growing between |y| = 1e5 and 1e6 is taken as unbounded.
        h_out = h[np.searchsorted(ys, [-1e6, -1e5, 1e5, 1e6])]
        if h_out[0] > h_out[1] * (1 + 1e-9) or h_out[3] > h_out[2] * (1 + 1e-9):
            if max(h_out[0], h_out[3]) >= h.max():
                return lo, math.inf
        hi = -_refine(lambda y: -self.hess(y), ys, int(np.argmax(h)))[1]
        return lo, hi

    def value(self, y: float) -> float:
        """f(y)."""
        return self._jet(y)[0]

    def grad(self, y: float) -> float:
        """f'(y)."""
        return self._jet(y)[1]

    def hess(self, y: float) -> float:
        """f''(y)."""
        return self._jet(y)[2]

    def curvature_bounds(self) -> tuple[float, float]:
        """(inf, sup) of f'' over the reals: h_i and the largest curvature."""
        return self._bounds

    def describe(self) -> str:
        """The cost as ``check`` prints it."""
        return self.expression.text.strip()

    def __repr__(self) -> str:
        return f"ExpressionCost({self.expression.text!r})"


_FIELDS = {"quadratic": ("type", "a", "b", "c"), "expression": ("type", "expr")}


def make_cost(spec: Mapping[str, Any]) -> Cost:
    """Build a cost from its scenario spec.

    ``{"type": "quadratic", "a": .., "b": .., "c": ..}`` or
    ``{"type": "expression", "expr": "..."}`` (``b`` and ``c`` default to 0).
    """
    if not isinstance(spec, Mapping):
        raise ModelError("", f"must be a mapping with a 'type' (got {type(spec).__name__})")
    kinds = ", ".join(_FIELDS)
    if "type" not in spec:
        raise ModelError("type", f"missing (expected one of: {kinds})")
    kind = spec["type"]
    if not isinstance(kind, str) or kind not in _FIELDS:
        raise ModelError("type", f"unknown cost type {kind!r} (expected one of: {kinds})")
    no_unknown(spec, _FIELDS[kind])
    if kind == "quadratic":
        if "a" not in spec:
            raise ModelError("a", "missing (required for a quadratic cost a y^2 + b y + c)")
        return QuadraticCost(spec["a"], spec.get("b", 0.0), spec.get("c", 0.0))
    if "expr" not in spec:
        raise ModelError("expr", "missing (required for an expression cost, e.g. \"(y+3)**2\")")
    return ExpressionCost(Expression.parse(spec["expr"]))
