"""Whether the sampled step can be stable at the scenario's dt.

Each agent's modes are the eigenvalues of its closed loop (plant, lambda, z,
observer; neighbours held, as the step holds them) linearized at its steady
state for r = d_i^0, before and after the observer's compensation switches on.
A decaying mode mu is resolved by classical RK4 only while |R(mu dt)| <= 1,
R(q) = 1 + q + q^2/2 + q^3/6 + q^4/24; a scenario that breaks this for any mode is
refused with the largest dt that would do.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .agent import AgentModel, Coupling


@dataclass(frozen=True)
class UnstableMode:
    agent: int
    mode: complex
    largest_dt: float

    def describe(self, dt: float) -> str:
        mode = f"{self.mode.real:.4g}" + (f"{self.mode.imag:+.4g}i" if abs(self.mode.imag) > 0 else "")
        return (f"agent {self.agent}: the sampled step is unstable at dt = {dt:g}: mode {mode} of its "
                f"closed loop needs dt <= {self.largest_dt:.3g} (RK4's stability region)")


def rk4_amplification(q: complex) -> float:
    return abs(1 + q + q * q / 2 + q ** 3 / 6 + q ** 4 / 24)


def largest_stable_dt(mu: complex, dt: float) -> float:
    """The largest h <= dt with |R(mu h')| <= 1 for every h' <= h (bisection along the ray)."""
    if rk4_amplification(mu * dt) <= 1.0 + 1e-12:
        return dt
    lo, hi = 0.0, dt
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if rk4_amplification(mu * mid) <= 1.0 + 1e-12:
            lo = mid
        else:
            hi = mid
    return lo


def closed_loop_modes(model: AgentModel, t: float) -> np.ndarray:
    """Eigenvalues of the agent's Jacobian at its steady state for r = d_i^0 (finite differences)."""
    r = model.sensor.d0
    x, u = model.plant.steady_state(r)
    lam = u - model.control(r, 0.0)          # the control law is affine in lambda with slope 1
    degree = sum(a for _, a in model.neighbours)
    c = Coupling(degree, degree * lam, 0.0)
    s0 = model.pack(x, lam, 0.0, np.zeros(model.observer.dim))
    n = s0.size
    jac = np.empty((n, n))
    with np.errstate(all="ignore"):
        for k in range(n):
            h = 1e-6 * max(1.0, abs(s0[k]))
            up, down = s0.copy(), s0.copy()
            up[k] += h
            down[k] -= h
            jac[:, k] = (model.derivative(t, up, c) - model.derivative(t, down, c)) / (2 * h)
    if not np.all(np.isfinite(jac)):
        return np.array([], dtype=complex)
    return np.linalg.eigvals(jac)


def unstable_modes(model: AgentModel, dt: float, t_final: float) -> list[UnstableMode]:
    """The agent's decaying modes that RK4 at ``dt`` would amplify instead."""
    times = [0.0] + ([model.observer.compensate_from] if 0 < model.observer.compensate_from <= t_final else [])
    out = []
    for t in times:
        for mu in closed_loop_modes(model, t):
            if mu.real < 0 and rk4_amplification(mu * dt) > 1.0 + 1e-9:
                out.append(UnstableMode(model.id, complex(mu), largest_stable_dt(complex(mu), dt)))
    return sorted(out, key=lambda m: m.largest_dt)
