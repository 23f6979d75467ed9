"""Whether the sampled step can be stable at the scenario's dt.

Each agent's modes are the eigenvalues of its closed loop (plant, lambda, z,
observer; neighbours held, as the step holds them) linearized at its steady
state for r = d_i^0, before and after the observer's compensation switches on.
A decaying mode mu is resolved by classical RK4 only while |R(mu dt)| <= 1,
R(q) = 1 + q + q^2/2 + q^3/6 + q^4/24; a scenario that breaks this for any mode is
refused with the largest dt that would do.

A computed eigenvalue is only as good as its condition: each mode carries the
radius within which rounding (and the finite-difference Jacobian) may have moved
it, ``kappa_i * EPS_JACOBIAN * ||J||``, kappa_i = |w_i| |v_i| / |w_i^H v_i| from its
left and right eigenvectors (numpy's ``eig`` balances the matrix first). A mode
is decided only when the whole disc lies on one side of RK4's stability boundary;
otherwise :func:`undecided_modes` says so and the run relies on divergence detection.
A disturbance frequency above the sampling's Nyquist rate is refused before any of
this (:func:`check_nyquist`), exactly, whatever the eigenvalues say.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .agent import AgentModel, Coupling
from .errors import ModelError

#: Relative accuracy assumed of the finite-difference Jacobian (central differences, relative
#: step 1e-6: rounding ~1e-10, truncation of a smooth plant ~1e-12; a margin of 100 on top).
EPS_JACOBIAN = 1e-8
#: Points on each mode's uncertainty circle where the RK4 amplification is evaluated.
_CIRCLE = np.exp(2j * np.pi * np.arange(16) / 16)


@dataclass(frozen=True)
class UnstableMode:
    """A decaying mode of ``agent``'s closed loop that RK4 at the scenario's dt amplifies."""

    agent: int
    mode: complex
    largest_dt: float

    def describe(self, dt: float) -> str:
        """The one-line refusal: the agent, the mode and the largest dt that would do."""
        mode = f"{self.mode.real:.4g}" + (f"{self.mode.imag:+.4g}i" if abs(self.mode.imag) > 0 else "")
        return (f"agent {self.agent}: the sampled step is unstable at dt = {dt:g}: mode {mode} of its "
                f"closed loop needs dt <= {self.largest_dt:.3g} (RK4's stability region)")


@dataclass(frozen=True)
class Mode:
    """A computed eigenvalue and the radius of the disc it is known to lie in."""

    value: complex
    radius: float
    condition: float


def rk4_amplification(q: complex) -> float:
    """|R(q)| of classical RK4, R(q) = 1 + q + q^2/2 + q^3/6 + q^4/24."""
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


def check_nyquist(frequency: float, dt: float, field: str, agent: int) -> None:
    """Refuse a sinusoid of ``frequency`` rad/s sampled every ``dt`` s at or above pi/dt.

    Sampled on the step grid such a sinusoid is indistinguishable from a slower one
    (its alias), so no observer at this dt can reject it. The test is one
    floating-point product, the same on every machine.
    """
    if frequency * dt >= math.pi:
        raise ModelError(field, f"agent {agent}: frequency {frequency:g} rad/s is not below the Nyquist rate "
                                f"pi/dt = {math.pi / dt:.6g} rad/s of the step dt = {dt:g} s: sampled every dt "
                                f"it aliases to a slower sinusoid (needs dt < pi/{frequency:g} = "
                                f"{math.pi / frequency:.4g} s)")


def jacobian(model: AgentModel, t: float) -> np.ndarray | None:
    """The agent's closed-loop Jacobian at its steady state for r = d_i^0 (central differences)."""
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
    return jac if np.all(np.isfinite(jac)) else None


def modes_with_radius(jac: np.ndarray) -> list[Mode]:
    """Eigenvalues of ``jac``, each with its condition number and error radius."""
    values, right = np.linalg.eig(jac)
    norm = float(np.linalg.norm(jac, 2))
    try:
        left = np.linalg.inv(right)            # rows: left eigenvectors with w_i^H v_i = 1
    except np.linalg.LinAlgError:
        return [Mode(complex(v), math.inf, math.inf) for v in values]
    out = []
    for i, v in enumerate(values):
        cond = float(np.linalg.norm(left[i, :]) * np.linalg.norm(right[:, i]))
        cond = cond if math.isfinite(cond) else math.inf
        out.append(Mode(complex(v), cond * EPS_JACOBIAN * norm, cond))
    return out


def closed_loop_modes(model: AgentModel, t: float) -> np.ndarray:
    """Eigenvalues of the agent's Jacobian at its steady state for r = d_i^0 (finite differences)."""
    jac = jacobian(model, t)
    return np.array([], dtype=complex) if jac is None else np.linalg.eigvals(jac)


def _verdict(mode: Mode, dt: float) -> bool | None:
    """True: RK4 amplifies it, False: it does not, None: the disc straddles the boundary."""
    points = mode.value + mode.radius * _CIRCLE if math.isfinite(mode.radius) else None
    if points is None:
        return None
    grows = [rk4_amplification(q * dt) > 1.0 + 1e-9 for q in (mode.value, *points)]
    return grows[0] if all(g == grows[0] for g in grows) else None


def _times(model: AgentModel, t_final: float) -> list[float]:
    comp = model.observer.compensate_from
    return [0.0] + ([comp] if 0 < comp <= t_final else [])


def _classified(model: AgentModel, dt: float, t_final: float) -> tuple[list[UnstableMode], list[Mode]]:
    unstable, undecided = [], []
    for t in _times(model, t_final):
        jac = jacobian(model, t)
        for mode in ([] if jac is None else modes_with_radius(jac)):
            if mode.value.real >= 0:
                continue                  # not a decaying mode: the passivity argument's business
            verdict = _verdict(mode, dt)
            if verdict is None:
                undecided.append(mode)
            elif verdict:
                unstable.append(UnstableMode(model.id, mode.value, largest_stable_dt(mode.value, dt)))
    return sorted(unstable, key=lambda m: m.largest_dt), undecided


def unstable_modes(model: AgentModel, dt: float, t_final: float) -> list[UnstableMode]:
    """The agent's decaying modes that RK4 at ``dt`` amplifies, as far as their condition decides."""
    return _classified(model, dt, t_final)[0]


def undecided_modes(model: AgentModel, dt: float, t_final: float) -> list[Mode]:
    """Modes too ill-conditioned to say whether RK4 at ``dt`` amplifies them."""
    return _classified(model, dt, t_final)[1]


def stability_report(model: AgentModel, dt: float, t_final: float) -> tuple[list[UnstableMode], str | None]:
    """The unstable modes and, when some mode cannot be decided, a warning saying so."""
    unstable, undecided = _classified(model, dt, t_final)
    if not undecided:
        return unstable, None
    worst = max(undecided, key=lambda m: m.condition)
    return unstable, (f"agent {model.id}: whether the sampled step is stable at dt = {dt:g} cannot be decided "
                      f"for {len(undecided)} mode(s) of its closed loop (condition number up to "
                      f"{worst.condition:.2g}: rounding may move them across RK4's stability boundary); "
                      f"divergence detection watches the run")
