"""Many agents' sampled-data step at once: the agents of one process, vectorized over them.

A :class:`Batch` owns the states of some agents and steps them all with the
neighbour values of step k: its own agents' values straight from their states,
the others' (agents in other processes) as given. Agents whose models allow it
(built-in plants, quadratic costs, an observer of dimension <= 1, no sinusoids)
are stepped as arrays, one row per state component, a column per agent: for
each agent these are the very floating-point operations of
:meth:`AgentModel.step`'s list path, in the same order, so a batch equals every
agent stepped alone, to the bit, whatever the grouping (``test_batch.py``).
The other agents are stepped one by one with :meth:`AgentModel.step`.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from .agent import AgentModel


def vectorizable(model: AgentModel) -> bool:
    """Whether ``model`` can join a vectorized group (else it is stepped alone)."""
    plant, cost = model.plant, model.cost
    return (bool(plant.takes_sequences) and not plant.external and model.observer.dim <= 1
            and not model.sensor.disturbance.active and type(plant).stacked([plant]) is not None
            and type(cost).stacked_grad([cost]) is not None)


def _key(model: AgentModel) -> tuple:
    return type(model.plant), type(model.cost), model.plant.n_states, model.observer.dim, bool(model.regulator)


class _Group:
    """Agents of one kind as arrays; ``columns`` are their positions in the batch."""

    def __init__(self, models: list[AgentModel], columns: list[int]) -> None:
        m0 = models[0]
        self.columns = np.array(columns, dtype=np.intp)
        self.nx, self.dim, self.regulator = m0.plant.n_states, m0.observer.dim, bool(m0.regulator)
        self.plant = type(m0.plant).stacked([m.plant for m in models])
        self.grad = type(m0.cost).stacked_grad([m.cost for m in models])
        self.neg_gamma = np.array([-m.gamma for m in models])
        self.d = np.array([m.sensor.measure(0.0) for m in models])   # no sinusoids: d0 + 0.0 at any t
        if self.dim:
            self.a = np.array([m._a_rows[0][0] for m in models])
            self.gain = np.array([m._l_list[0] for m in models])
            self.de = np.array([m._de_list[0] for m in models])
            self.t_comp = np.array([m._t_comp for m in models])
        self.state = np.zeros((m0.n_state, len(models)))
        # neighbour slots (filled by Batch): weights, indices into the value vector, degree
        self.weights: np.ndarray = np.zeros((0, len(models)))
        self.index: np.ndarray = np.zeros((0, len(models)), dtype=np.intp)
        self.degree: np.ndarray = np.zeros(len(models))

    def derivative(self, t: float, s: list[np.ndarray], lam_sum: np.ndarray, z_sum: np.ndarray) -> list:
        nx = self.nx
        x, lam, z, eta = s[:nx], s[nx], s[nx + 1], s[nx + 2:]
        y = self.plant.output(x)
        lam_v = self.degree * lam - lam_sum
        z_v = self.degree * z - z_sum
        u = self.neg_gamma * self.grad(y) + lam
        if self.regulator:
            u = u + self.plant.steady_input(y)
        dx = self.plant.dynamics(x, u)
        if self.dim:
            e = eta[0]
            comp = np.where(t >= self.t_comp, 0.0 + self.de * e, 0.0)
            return [*dx, -lam_v - z_v + self.d - y - comp, lam_v, 0.0 + self.a * e + self.gain * self.d]
        return [*dx, -lam_v - z_v + self.d - y, lam_v]

    def step(self, t: float, dt: float, lam_sum: np.ndarray, z_sum: np.ndarray) -> None:
        f = self.derivative
        s0 = list(self.state)
        h = 0.5 * dt
        k1 = f(t, s0, lam_sum, z_sum)
        k2 = f(t + h, [a + h * b for a, b in zip(s0, k1)], lam_sum, z_sum)
        k3 = f(t + h, [a + h * b for a, b in zip(s0, k2)], lam_sum, z_sum)
        k4 = f(t + dt, [a + dt * b for a, b in zip(s0, k3)], lam_sum, z_sum)
        w = dt / 6.0
        self.state = np.array([a + w * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                               for a, b1, b2, b3, b4 in zip(s0, k1, k2, k3, k4)])


class Batch:
    """The agents ``models`` with their states, stepped together.

    ``remote`` names the neighbours outside the batch; :meth:`step` takes their
    ``(lambda, z)`` at step k. A neighbour that is neither in the batch nor in
    ``remote`` is an error at construction.
    """

    def __init__(self, models: Sequence[AgentModel], states: Mapping[int, np.ndarray]) -> None:
        self.models = list(models)
        self.ids = [m.id for m in self.models]
        self.column = {i: n for n, i in enumerate(self.ids)}
        self.nx = np.array([m.plant.n_states for m in self.models], dtype=np.intp)
        local = set(self.ids)
        self.remote = sorted({j for m in self.models for j, _ in m.neighbours if j not in local})
        slot = {**self.column, **{j: len(self.ids) + n for n, j in enumerate(self.remote)}}
        self._pad = len(slot)                        # the value vector's last entry: 0, weight 0
        kinds: dict[tuple, list[int]] = {}
        self.singles: list[int] = []                 # columns stepped one by one
        for n, m in enumerate(self.models):
            if vectorizable(m):
                kinds.setdefault(_key(m), []).append(n)
            else:
                self.singles.append(n)
        self.groups = []
        for cols in kinds.values():
            g = _Group([self.models[n] for n in cols], cols)
            g.state = np.column_stack([np.asarray(states[self.ids[n]], dtype=float) for n in cols])
            width = max(len(self.models[n].neighbours) for n in cols)
            g.weights = np.zeros((width, len(cols)))
            g.index = np.full((width, len(cols)), self._pad, dtype=np.intp)
            for c, n in enumerate(cols):
                for s, (j, a) in enumerate(self.models[n].neighbours):
                    g.weights[s, c], g.index[s, c] = a, slot[j]
            degree = np.zeros(len(cols))
            for s in range(width):          # in neighbour order, as AgentModel.coupling sums
                degree = degree + g.weights[s]
            g.degree = degree
            self.groups.append(g)
        self._where = {n: (g, c) for g in self.groups for c, n in enumerate(g.columns.tolist())}
        self._single_state = {n: np.asarray(states[self.ids[n]], dtype=float).copy() for n in self.singles}
        self._values_lam = np.zeros(self._pad + 1)
        self._values_z = np.zeros(self._pad + 1)

    # -- what the agents of the batch show their neighbours ------------------------------------
    def lam_z(self) -> tuple[np.ndarray, np.ndarray]:
        """(lambda, z) of every agent of the batch, in the order of :attr:`ids`."""
        lam = np.empty(len(self.ids))
        z = np.empty(len(self.ids))
        for g in self.groups:
            lam[g.columns] = g.state[g.nx]
            z[g.columns] = g.state[g.nx + 1]
        for n, s in self._single_state.items():
            lam[n], z[n] = s[self.nx[n]], s[self.nx[n] + 1]
        return lam, z

    def state(self, agent: int) -> np.ndarray:
        """A copy of one agent's state."""
        n = self.column[agent]
        if n in self._single_state:
            return self._single_state[n].copy()
        g, c = self._where[n]
        return g.state[:, c].copy()

    def outputs(self) -> np.ndarray:
        """The output y of every agent of the batch, in the order of :attr:`ids` (each plant's own)."""
        y = np.empty(len(self.ids))
        for g in self.groups:
            y[g.columns] = g.plant.output(list(g.state[:g.nx]))
        for n, s in self._single_state.items():
            y[n] = self.models[n].plant.output(s[:self.nx[n]])
        return y

    def snapshot(self) -> list[np.ndarray]:
        """Every state now, as arrays to keep: one per vectorized group, then one per single agent.

        :meth:`unpack` turns a list of snapshots into each agent's history.
        """
        return [g.state.copy() for g in self.groups] + [self._single_state[n].copy() for n in self.singles]

    def unpack(self, snapshots: list[list[np.ndarray]]) -> dict[int, np.ndarray]:
        """Each agent's states over the snapshots, ``(len(snapshots), n_state)``, by id."""
        out: dict[int, np.ndarray] = {}
        for p, g in enumerate(self.groups):
            stack = np.array([snap[p] for snap in snapshots])       # (K, n_state, columns)
            for c, n in enumerate(g.columns.tolist()):
                out[self.ids[n]] = np.ascontiguousarray(stack[:, :, c])
        for q, n in enumerate(self.singles, start=len(self.groups)):
            out[self.ids[n]] = np.array([snap[q] for snap in snapshots])
        return out

    def states(self) -> dict[int, np.ndarray]:
        """Every agent's state, by id."""
        return {i: self.state(i) for i in self.ids}

    # -- one step ----------------------------------------------------------------------------
    def step(self, t: float, dt: float, remote: Mapping[int, tuple[float, float]] | None = None,
             lam_z: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Step every agent over [t, t + dt] with the values of step k (its own and ``remote``'s)."""
        vl, vz = self._values_lam, self._values_z
        lam, z = lam_z if lam_z is not None else self.lam_z()
        n = len(self.ids)
        vl[:n], vz[:n] = lam, z
        if self.remote:
            remote = remote or {}
            for s, j in enumerate(self.remote, start=n):
                vl[s], vz[s] = remote[j]
        for g in self.groups:
            lam_sum = np.zeros(g.degree.size)
            z_sum = np.zeros(g.degree.size)
            for w, idx in zip(g.weights, g.index):
                lam_sum = lam_sum + w * vl[idx]
                z_sum = z_sum + w * vz[idx]
            g.step(t, dt, lam_sum, z_sum)
        if self.singles:
            values = {i: (vl[c], vz[c]) for i, c in self.column.items()}
            values.update({j: (vl[s], vz[s]) for s, j in enumerate(self.remote, start=n)})
            for c in self.singles:
                m = self.models[c]
                try:
                    self._single_state[c] = m.step(t, self._single_state[c], dt, m.coupling(values))
                except Exception as exc:  # noqa: BLE001 - a user's plant: say whose
                    raise AgentRaised(m.id, exc) from exc


class AgentRaised(Exception):
    """The model of agent ``agent`` raised ``error`` inside a batch step."""

    def __init__(self, agent: int, error: BaseException) -> None:
        super().__init__(f"agent {agent}: {type(error).__name__}: {error}")
        self.agent, self.error = agent, error
