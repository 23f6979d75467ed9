"""The centralized optimum y* of min sum f_i(y_i) s.t. sum y_i = sum d_i^0.

KKT: f_i'(y_i*) = mu for one common mu (the paper's nu = -mu). Each f_i' is
strictly increasing, so y_i(mu) = (f_i')^{-1}(mu) is a scalar root, and
sum_i y_i(mu) = total is a monotone 1-D root in mu: exact and cheap.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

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


def inverse_gradient(cost: Cost, mu: float, guess: float = 0.0) -> float:
    """The y with f'(y) = mu."""
    from scipy.optimize import brentq  # lazy: agent processes never solve the optimum
    g = lambda y: cost.grad(y) - mu  # noqa: E731
    lo, hi = _bracket(g, guess - 1.0, guess + 1.0)
    return brentq(g, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=500)


def solve_optimum(costs: Sequence[Cost], resources: Sequence[float]) -> Optimum:
    """y* and the multiplier for the given costs and private resources d_i^0."""
    total = float(sum(resources))
    guesses = [0.0] * len(costs)

    def excess(mu: float) -> float:
        ys = [inverse_gradient(c, mu, g) for c, g in zip(costs, guesses)]
        guesses[:] = ys
        return sum(ys) - total

    from scipy.optimize import brentq
    mus = [c.grad(total / len(costs)) for c in costs]
    lo, hi = _bracket(excess, min(mus) - 1.0, max(mus) + 1.0)
    mu = brentq(excess, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=500)
    y = np.array([inverse_gradient(c, mu, g) for c, g in zip(costs, guesses)])
    return Optimum(y, -mu, total)
