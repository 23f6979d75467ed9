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

    @property
    def n_state(self) -> int:
        return self._nx + 2 + self.observer.dim

    def split(self, s: np.ndarray) -> tuple[np.ndarray, float, float, np.ndarray]:
        nx = self._nx
        return s[:nx], float(s[nx]), float(s[nx + 1]), s[nx + 2:]

    def pack(self, x: np.ndarray, lam: float, z: float, eta: np.ndarray) -> np.ndarray:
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
        """One classical RK4 step over [t, t + dt] with the neighbours held at ``c``."""
        f = self.derivative
        k1 = f(t, s, c)
        k2 = f(t + 0.5 * dt, s + (0.5 * dt) * k1, c)
        k3 = f(t + 0.5 * dt, s + (0.5 * dt) * k2, c)
        k4 = f(t + dt, s + dt * k3, c)
        return s + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def telemetry(self, t: float, s: np.ndarray) -> Telemetry:
        x, lam, _, eta = self.split(s)
        y = self.plant.output(x)
        d = self.sensor.measure(t)
        return Telemetry(y, self.control(y, lam), d, d - float(self._de @ eta),
                         self.sensor.disturbance.active and t >= self.sensor.disturbance.start,
                         t >= self._t_comp)
