"""The centralized optimum y* of min sum f_i(y_i) s.t. sum y_i = sum d_i^0.

KKT: f_i'(y_i*) = mu for one common mu (the paper's nu = -mu). Each f_i' is
strictly increasing, so y_i(mu) = (f_i')^{-1}(mu) is a scalar root, and
sum_i y_i(mu) = total is a monotone 1-D root in mu: exact and cheap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from .costs import Cost


@dataclass(frozen=True)
class Optimum:
    """The centralized optimum: y*, the multiplier nu and the total sum of d_i^0."""

    y_star: np.ndarray
    multiplier: float    # nu in f_i'(y_i*) + nu = 0
    total: float


def _bracket(fun, lo: float, hi: float) -> tuple[float, float]:
    """Widen [lo, hi] until the increasing ``fun`` changes sign on it."""
    for _ in range(200):
        flo, fhi = fun(lo), fun(hi)
        if flo <= 0 <= fhi:
            return lo, hi
        width = hi - lo
        if flo > 0:
            lo -= width
        if fhi < 0:
            hi += width
    raise ArithmeticError("no sign change found: is the cost strongly convex?")


#: A root is taken as found when its bracket is this narrow: 1e-15 plus 4 ulps of it (brentq's usual bounds).
XTOL = 1e-15
RTOL = 4 * float(np.finfo(float).eps)
#: Steps before a root find gives up (bisection alone halves a bracket of 2^200 to 1e-15 in about 260).
MAX_ROOT_STEPS = 500


def increasing_root(fun: Callable[[float], float], lo: float, hi: float,
                    slope: Callable[[float], float] | None = None) -> float:
    """The x in [lo, hi] with fun(x) = 0, for an increasing ``fun`` with fun(lo) <= 0 <= fun(hi).

    Each step is Newton's (``slope`` is fun's derivative) or, without it, the secant through
    the last two points, taken when it lands inside the bracket and the bracket has halved over
    the last two steps; otherwise the bracket is bisected. The bracket shrinks at every
    step, so the search ends; it stops once the step or the bracket is within
    ``XTOL + RTOL |x|``. (scipy's brentq does the same job; its import costs every process that
    solves the optimum 0.5 s of CPU, and this is a few lines on a monotone scalar function.)
    """
    f_lo, f_hi = fun(lo), fun(hi)
    if not f_lo <= 0.0 <= f_hi:     # a NaN at an end too
        raise ArithmeticError(f"no sign change on [{lo:g}, {hi:g}]")
    if f_lo == 0.0:
        return lo
    if f_hi == 0.0:
        return hi
    x_prev, f_prev = (lo, f_lo) if -f_lo < f_hi else (hi, f_hi)
    x = lo - f_lo * (hi - lo) / (f_hi - f_lo)
    widths = [math.inf, math.inf]       # the bracket's width one and two steps back
    for _ in range(MAX_ROOT_STEPS):
        if not lo < x < hi:
            x = 0.5 * (lo + hi)
        fx = fun(x)
        if fx == 0.0:
            return x
        if math.isnan(fx):
            raise ArithmeticError(f"the function is not a number at {x!r}")
        if fx < 0.0:
            lo = x
        else:
            hi = x
        tol = XTOL + RTOL * abs(x)
        if hi - lo <= 2.0 * tol:
            return x
        step = _step(x, fx, x_prev, f_prev, slope)
        guess = x - step
        if math.isfinite(guess) and abs(step) <= tol and lo <= guess <= hi:
            return guess if abs(fun(guess)) < abs(fx) else x     # the nearer of the last two (a NaN: x)
        halving = hi - lo <= 0.5 * widths[1]       # over the last two steps
        widths = [hi - lo, widths[0]]
        x_prev, f_prev = x, fx
        x = guess if math.isfinite(guess) and lo < guess < hi and halving else 0.5 * (lo + hi)
    raise ArithmeticError(f"no root to {XTOL:g} within {MAX_ROOT_STEPS} steps on [{lo:g}, {hi:g}]")


def _step(x: float, fx: float, x_prev: float, f_prev: float, slope: Callable[[float], float] | None) -> float:
    """Newton's step at x (with ``slope``), else the secant's through the last two points; nan if there is none."""
    if slope is not None:
        d = slope(x)
        return fx / d if d > 0.0 and math.isfinite(d) else math.nan
    return fx * (x - x_prev) / (fx - f_prev) if fx != f_prev else math.nan


def inverse_gradient(cost: Cost, mu: float, guess: float = 0.0) -> float:
    """The y with f'(y) = mu."""
    g = lambda y: cost.grad(y) - mu  # noqa: E731
    lo, hi = _bracket(g, guess - 1.0, guess + 1.0)
    return increasing_root(g, lo, hi, getattr(cost, "hess", None))


def solve_optimum(costs: Sequence[Cost], resources: Sequence[float]) -> Optimum:
    """y* and the multiplier for the given costs and private resources d_i^0."""
    total = float(sum(resources))
    guesses = [0.0] * len(costs)

    def excess(mu: float) -> float:
        ys = [inverse_gradient(c, mu, g) for c, g in zip(costs, guesses)]
        guesses[:] = ys
        return sum(ys) - total

    curved = all(hasattr(c, "hess") for c in costs)

    def excess_slope(mu: float) -> float:       # dy_i/dmu = 1 / f_i''(y_i), at the y_i of the last excess(mu)
        return sum(1.0 / c.hess(y) for c, y in zip(costs, guesses))

    mus = [c.grad(total / len(costs)) for c in costs]
    lo, hi = _bracket(excess, min(mus) - 1.0, max(mus) + 1.0)
    mu = increasing_root(excess, lo, hi, excess_slope if curved else None)
    y = np.array([inverse_gradient(c, mu, g) for c, g in zip(costs, guesses)])
    return Optimum(y, -mu, total)
