"""One agent's closed loop (equation ctrl:robust) and its sampled-data step.

State layout of agent i: ``s = [x_i (n states), lambda_i, z_i, eta_i (2k+1)]``.

The neighbours enter only through the weighted sums ``sum_j a_ij lambda_j`` and
``sum_j a_ij z_j`` (and the degree ``sum_j a_ij``), held constant over a step.
:meth:`AgentModel.coupling` computes them in one fixed order, and
:meth:`AgentModel.step` integrates one step with classical RK4; the ROS agent
node and the centralized simulator both call exactly these two functions, so
their trajectories agree to the last bit.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping, NamedTuple

import numpy as np

from .costs import Cost
from .observer import Observer
from .plants import Plant
from .sensor import Sensor


class Coupling(NamedTuple):
    """What an agent needs from its neighbours for one step."""

    degree: float       # sum_j a_ij over the neighbours taken into account
    lam_sum: float      # sum_j a_ij lambda_j(t_k)
    z_sum: float        # sum_j a_ij z_j(t_k)


class Telemetry(NamedTuple):
    """What an agent reports of itself at one time (telemetry, records)."""

    y: float
    u: float
    d: float
    d0_hat: float
    disturbed: bool
    compensating: bool


@dataclass
class AgentModel:
    """Plant, cost, sensor, observer and gains of agent ``id``."""

    id: int
    plant: Plant
    cost: Cost
    sensor: Sensor
    observer: Observer
    gamma: float
    regulator: bool = True
    neighbours: tuple[tuple[int, float], ...] = ()
    _nx: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._nx = self.plant.n_states
        self._a = self.observer.A
        self._l = np.asarray(self.observer.gain, dtype=float)
        self._de = self.observer.De
        self._t_comp = self.observer.compensate_from
        # the list-based step's copies: with a 1-state observer (no sinusoids) floats beat small
        # arrays by ~1.5x; with harmonic pairs the array matmul wins (measured)
        self._fast = bool(self.plant.takes_sequences) and self.observer.dim <= 1
        self._a_rows = [[float(v) for v in row] for row in np.atleast_2d(self._a)] if self._a.size else []
        self._l_list = [float(v) for v in np.ravel(self._l)]
        self._de_list = [float(v) for v in np.ravel(self._de)]

    @property
    def n_state(self) -> int:
        """Length of the agent's state vector."""
        return self._nx + 2 + self.observer.dim

    def split(self, s: np.ndarray) -> tuple[np.ndarray, float, float, np.ndarray]:
        """The state as (x, lambda, z, eta)."""
        nx = self._nx
        return s[:nx], float(s[nx]), float(s[nx + 1]), s[nx + 2:]

    def pack(self, x: np.ndarray, lam: float, z: float, eta: np.ndarray) -> np.ndarray:
        """The state vector of (x, lambda, z, eta)."""
        return np.concatenate([np.asarray(x, dtype=float), [lam, z], np.asarray(eta, dtype=float)])

    def control(self, y: float, lam: float) -> float:
        """u_i = -gamma f_i'(y_i) + lambda_i + u_i(y_i); the baseline drops u_i(y_i)."""
        u = -self.gamma * self.cost.grad(y) + lam
        if self.regulator:
            u += self.plant.steady_input(y)
        return u

    def coupling(self, values: Mapping[int, tuple[float, float]]) -> Coupling:
        """Weighted neighbour sums from ``{j: (lambda_j, z_j)}``; absent neighbours are skipped."""
        degree = lam_sum = z_sum = 0.0
        for j, a in self.neighbours:
            v = values.get(j)
            if v is not None:
                degree += a
                lam_sum += a * v[0]
                z_sum += a * v[1]
        return Coupling(degree, lam_sum, z_sum)

    def derivative(self, t: float, s: np.ndarray, c: Coupling) -> np.ndarray:
        """Return s', the closed loop's derivative at (t, s), the neighbours' sums held at ``c``."""
        nx = self._nx
        x = s[:nx]
        lam = s[nx]
        z = s[nx + 1]
        eta = s[nx + 2:]
        y = self.plant.output(x)
        d = self.sensor.measure(t)
        lam_v = c.degree * lam - c.lam_sum
        z_v = c.degree * z - c.z_sum
        out = np.empty_like(s)
        out[:nx] = self.plant.dynamics(x, self.control(y, lam))
        comp = float(self._de @ eta) if t >= self._t_comp else 0.0
        out[nx] = -lam_v - z_v + d - y - comp
        out[nx + 1] = lam_v
        out[nx + 2:] = self._a @ eta + self._l * d
        return out

    def step(self, t: float, s: np.ndarray, dt: float, c: Coupling) -> np.ndarray:
        """One classical RK4 step over [t, t + dt] with the neighbours held at ``c``.

        The agent node and the centralized simulator both call this, so they agree
        to the bit; built-in plants take the list-based path (about 1.5x faster).
        """
        if self._fast:
            return self._step_list(t, s, dt, c)
        f = self.derivative
        k1 = f(t, s, c)
        k2 = f(t + 0.5 * dt, s + (0.5 * dt) * k1, c)
        k3 = f(t + 0.5 * dt, s + (0.5 * dt) * k2, c)
        k4 = f(t + dt, s + dt * k3, c)
        return s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def _step_list(self, t: float, s: np.ndarray, dt: float, c: Coupling) -> np.ndarray:
        """RK4 on floats (built-in plants, observers of dimension <= 1; see ``Plant.takes_sequences``).

        :meth:`derivative`'s equations, each sum taken left to right from 0 as Python's ``sum``
        would, with the lookups done once; :mod:`.batch` does these operations on arrays.
        """
        nx = self._nx
        degree, lam_sum, z_sum = c
        output, dynamics, grad, measure = self.plant.output, self.plant.dynamics, self.cost.grad, self.sensor.measure
        steady = self.plant.steady_input if self.regulator else None
        gamma, t_comp = self.gamma, self._t_comp
        one = self.observer.dim == 1
        if one:
            a0, l0, de0 = self._a_rows[0][0], self._l_list[0], self._de_list[0]

        def f(tt: float, x: list[float]) -> list[float]:
            xs = x[:nx]
            lam = x[nx]
            y = output(xs)
            d = measure(tt)
            lam_v = degree * lam - lam_sum
            z_v = degree * x[nx + 1] - z_sum
            u = -gamma * grad(y) + lam
            if steady is not None:
                u += steady(y)
            if one:
                e = x[nx + 2]
                comp = 0 + de0 * e if tt >= t_comp else 0.0
                return [*dynamics(xs, u), -lam_v - z_v + d - y - comp, lam_v, 0 + a0 * e + l0 * d]
            comp = 0 if tt >= t_comp else 0.0
            return [*dynamics(xs, u), -lam_v - z_v + d - y - comp, lam_v]

        s0 = s.tolist()
        h = 0.5 * dt
        k1 = f(t, s0)
        k2 = f(t + h, [a + h * b for a, b in zip(s0, k1)])
        k3 = f(t + h, [a + h * b for a, b in zip(s0, k2)])
        k4 = f(t + dt, [a + dt * b for a, b in zip(s0, k3)])
        w = dt / 6.0
        return np.array([a + w * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(s0, k1, k2, k3, k4)])

    # -- the split scheme: the plant outside the agent ---------------------------------------
    def plant_step(self, x: np.ndarray, u: float, dt: float) -> np.ndarray:
        """One RK4 step of the plant alone with u held (zero-order hold): what a plant node does."""
        g = self.plant.dynamics
        x = np.asarray(x, dtype=float)
        k1 = np.asarray(g(x, u), dtype=float)
        k2 = np.asarray(g(x + (0.5 * dt) * k1, u), dtype=float)
        k3 = np.asarray(g(x + (0.5 * dt) * k2, u), dtype=float)
        k4 = np.asarray(g(x + dt * k3, u), dtype=float)
        return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def _controller_derivative(self, t: float, q: np.ndarray, c: Coupling, y: float) -> np.ndarray:
        """d/dt of (lambda, z, eta) with the output held at the sampled y."""
        lam, z, eta = q[0], q[1], q[2:]
        d = self.sensor.measure(t)
        lam_v = c.degree * lam - c.lam_sum
        z_v = c.degree * z - c.z_sum
        comp = float(self._de @ eta) if t >= self._t_comp else 0.0
        out = np.empty_like(q)
        out[0] = -lam_v - z_v + d - y - comp
        out[1] = lam_v
        out[2:] = self._a @ eta + self._l * d
        return out

    def controller_step(self, t: float, s: np.ndarray, dt: float, c: Coupling, y: float) -> np.ndarray:
        """The agent's own part of a split step: RK4 over (lambda, z, eta) with y_i(t_k) held.

        ``s`` is the full state; its plant part is returned unchanged (the plant steps itself).
        """
        nx = self._nx
        q = s[nx:]
        f = self._controller_derivative
        k1 = f(t, q, c, y)
        k2 = f(t + 0.5 * dt, q + (0.5 * dt) * k1, c, y)
        k3 = f(t + 0.5 * dt, q + (0.5 * dt) * k2, c, y)
        k4 = f(t + dt, q + dt * k3, c, y)
        return np.concatenate([s[:nx], q + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)])

    def split_step(self, t: float, s: np.ndarray, dt: float, c: Coupling) -> np.ndarray:
        """Both halves of a split step, as the agent and its plant node take them (the reference).

        y_k = h(x_k), u_k = control(y_k, lambda_k) held over the step; the plant steps x with
        u_k, the agent steps (lambda, z, eta) with y_k.
        """
        nx = self._nx
        y = self.plant.output(s[:nx])
        u = self.control(y, float(s[nx]))
        out = self.controller_step(t, s, dt, c, y)
        out[:nx] = self.plant_step(s[:nx], u, dt)
        return out

    def telemetry(self, t: float, s: np.ndarray, y: float | None = None) -> Telemetry:
        """Outputs of the agent at (t, s); ``y`` is the measured output of an external plant."""
        x, lam, _, eta = self.split(s)
        if y is None:
            y = self.plant.output(x)
        d = self.sensor.measure(t)
        return Telemetry(y, self.control(y, lam), d, d - float(self._de @ eta),
                         self.sensor.disturbance.active and t >= self.sensor.disturbance.start,
                         t >= self._t_comp)
