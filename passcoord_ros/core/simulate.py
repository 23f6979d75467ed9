"""The centralized reference simulator.

``sampled`` runs the network's own scheme: every agent holds its neighbours'
lambda_j(t_k), z_j(t_k) over the step and integrates with RK4, through the very
:meth:`AgentModel.step` the ROS agent node calls. ``exact`` integrates the
continuous closed loop with scipy's solve_ivp, to measure the sampling error.

``delay_steps`` K makes it the delayed reference: agent i steps at k with its
neighbours' lambda_j, z_j of step k - K (their initial values while k - K < 0), as
a realtime agent steps with values K steps old; its own state is never delayed.
K = 0 is the undelayed scheme, the same operations on the same numbers.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np

from .divergence import DIVERGENCE_BOUND, Divergence, first_divergence, strict  # noqa: F401 - re-exported
from .errors import PasscoordError, UsageError
from .record import COLUMNS, RecordWriter, agent_row, with_y_star
from .scenario import Scenario
from .usercode import UserCodeError

Progress = Callable[[int, int], None]


class ModelFailure(PasscoordError):
    """An agent's model (a user's plant, typically) raised during the run."""


def _guarded_step(a, t: float, s: np.ndarray, dt: float, c, split: bool = False) -> np.ndarray:
    try:
        if split and a.plant.external:
            return a.split_step(t, s, dt, c)
        return a.step(t, s, dt, c)
    except UserCodeError as exc:
        raise ModelFailure(f"agent {a.id}'s plant at t = {t:g}: {exc.message}") from None
    except Exception as exc:  # noqa: BLE001 - user code may raise anything; name it, no traceback
        raise ModelFailure(f"agent {a.id}'s model raised at t = {t:g}: {type(exc).__name__}: "
                           f"{' '.join(str(exc).split())}") from None


def _divergence(agents, k: int, t: float, states: dict, y_row: np.ndarray) -> Divergence | None:
    for n, a in enumerate(agents):
        found = first_divergence(a, k, t, states[a.id])
        if found:
            return found
        if not abs(y_row[n]) <= DIVERGENCE_BOUND:
            return Divergence(t, k, a.id, "y", float(y_row[n]))
    return None


@dataclass
class RunResult:
    """Every signal of a run over its time grid, agents in scenario order.

    Arrays of shape ``(K+1, N)``: ``y``, ``lam``, ``z`` and (computed on first use)
    ``u``, ``d``, ``d0_hat``; per agent, ``x[i]`` and ``eta[i]`` of shape ``(K+1, n)``.
    ``diverged`` says where the run left the finite world, if it did.
    """

    ids: tuple[int, ...]
    t: np.ndarray              # (K+1,)
    y: np.ndarray              # (K+1, N)
    lam: np.ndarray
    z: np.ndarray
    y_star: np.ndarray
    tolerance: float
    diverged: Divergence | None = None
    states: dict[int, np.ndarray] = field(default_factory=dict, repr=False)   # (K+1, n_state) per agent
    models: tuple = field(default=(), repr=False)
    delay_steps: int = 0       # the neighbours' values were this many steps old (0: undelayed)

    @property
    def x(self) -> dict[int, np.ndarray]:
        """Plant states per agent, ``(K+1, n_x)``."""
        return {m.id: self.states[m.id][:, :m.plant.n_states] for m in self.models}

    @property
    def eta(self) -> dict[int, np.ndarray]:
        """Observer states per agent, ``(K+1, 2k+1)``."""
        return {m.id: self.states[m.id][:, m.plant.n_states + 2:] for m in self.models}

    @cached_property
    def _telemetry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u, d, d0 = (np.empty_like(self.y) for _ in range(3))
        for n, m in enumerate(self.models):
            for k, (t, s) in enumerate(zip(self.t, self.states[m.id])):
                tel = m.telemetry(float(t), s)
                u[k, n], d[k, n], d0[k, n] = tel.u, tel.d, tel.d0_hat
        return u, d, d0

    @property
    def u(self) -> np.ndarray:
        """The control inputs u_i(t_k)."""
        return self._telemetry[0]

    @property
    def d(self) -> np.ndarray:
        """The disturbed measurements d_i(t_k)."""
        return self._telemetry[1]

    @property
    def d0_hat(self) -> np.ndarray:
        """The observers' estimates of d_i^0."""
        return self._telemetry[2]

    def plot(self, ax=None):
        """y_i(t) with y_i* dashed, into ``ax`` (a matplotlib Axes) or a new figure.

        Returns the figure; never touches matplotlib's backend (a notebook shows it as is).

        Examples
        --------
        >>> fig = simulate(load_scenario("config/inventory.yaml").with_t_final(10.0)).plot()
        >>> fig.savefig("inventory.png")
        """
        if ax is None:
            from matplotlib.figure import Figure
            fig = Figure(figsize=(7, 4))
            ax = fig.add_subplot()
        else:
            fig = ax.figure
        for n, agent in enumerate(self.ids):
            color = f"C{n % 10}"
            ax.plot(self.t, self.y[:, n], color=color, label=f"$y_{{{agent}}}$")
            ax.axhline(self.y_star[n], color=color, ls="--", lw=0.8)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("output $y_i$  (dashed: $y_i^*$)")
        if len(self.ids) <= 12:
            ax.legend(fontsize=8, ncol=2)
        ax.grid(alpha=0.3)
        return fig

    def to_dataframe(self):
        """One row per agent per step: t, agent, y, y_star, lambda, z, u, d, d0_hat (pandas).

        Examples
        --------
        >>> df = simulate(load_scenario("config/inventory.yaml").with_t_final(1.0)).to_dataframe()
        >>> df.shape
        (404, 9)
        """
        import pandas as pd
        n_t, n_a = self.y.shape
        cols = {"t": np.repeat(self.t, n_a), "agent": np.tile(np.array(self.ids), n_t),
                "y": self.y.ravel(), "y_star": np.tile(self.y_star, n_t), "lambda": self.lam.ravel(),
                "z": self.z.ravel()}
        if self.models:
            cols.update(u=self.u.ravel(), d=self.d.ravel(), d0_hat=self.d0_hat.ravel())
        return pd.DataFrame(cols)

    @property
    def steps(self) -> int:
        """Steps of the run."""
        return len(self.t) - 1

    @property
    def errors(self) -> np.ndarray:
        """|y_i - y_i*| over the run, (K+1, N)."""
        return np.abs(self.y - self.y_star)

    @property
    def max_abs_error(self) -> float:
        """max_i |y_i - y_i*| at the end."""
        return float(np.max(np.abs(self.y[-1] - self.y_star)))

    @property
    def converged(self) -> bool:
        """Whether the run ended within the tolerance without diverging."""
        return self.diverged is None and bool(self.max_abs_error <= self.tolerance)

    def summary(self) -> dict:
        """The run in the ``--json`` form: strict JSON (non-finite numbers are null)."""
        out = {"ids": list(self.ids), "t": float(self.t[-1]), "steps": self.steps,
               "y": [float(v) for v in self.y[-1]], "y_star": [float(v) for v in self.y_star],
               "max_abs_error": self.max_abs_error, "converged": self.converged,
               "diverged": self.diverged is not None}
        if self.delay_steps:
            out["delay_steps"] = self.delay_steps
        if self.diverged is not None:
            out["divergence"] = self.diverged.as_dict()
        return strict(out)


def _result(scn: Scenario, t: np.ndarray, y, lam, z, diverged: Divergence | None = None,
            states: dict[int, np.ndarray] | None = None, delay_steps: int = 0) -> RunResult:
    return RunResult(scn.ids, t, np.asarray(y), np.asarray(lam), np.asarray(z),
                     scn.optimum.y_star.copy(), scn.tolerance, diverged, states or {}, tuple(scn.agents),
                     delay_steps)


def check_delay_steps(delay_steps) -> int:
    """``delay_steps`` as an int >= 0, or one :class:`UsageError` line saying what it must be."""
    if isinstance(delay_steps, bool) or not isinstance(delay_steps, (int, np.integer)) or delay_steps < 0:
        raise UsageError(f"delay_steps: must be an integer >= 0 (got {delay_steps!r})")
    return int(delay_steps)


def simulate_sampled(scn: Scenario, record: Path | None = None, progress: Progress | None = None,
                     split: bool = False, delay_steps: int = 0) -> RunResult:
    """The network's sampled-data scheme, step by step; rows go to ``record`` as they come.

    ``split``: agents whose plant is external (``type: topic``) take split steps, as they do
    over ROS with a plant node: u held over the step for the plant, y held for the agent.
    ``delay_steps`` K: every agent steps at k with its neighbours' lambda, z of step
    max(k - K, 0) (the module's docstring).
    """
    delay = check_delay_steps(delay_steps)
    agents = scn.agents
    n_steps, dt = scn.steps, scn.dt
    states = {a.id: scn.initial[a.id].copy() for a in agents}
    nx = {a.id: a.plant.n_states for a in agents}
    y_star = dict(zip(scn.ids, scn.optimum.y_star))
    ys = np.empty((n_steps + 1, len(agents)))
    lams, zs = np.empty_like(ys), np.empty_like(ys)
    history = {a.id: np.empty((n_steps + 1, a.n_state)) for a in agents}
    writer = RecordWriter(record, COLUMNS) if record else None
    every = max(1, n_steps // 100)
    k = 0
    diverged = None
    try:
        for k in range(n_steps + 1):
            t = k * dt
            for n, a in enumerate(agents):
                s = states[a.id]
                history[a.id][k] = s
                with np.errstate(all="ignore"):
                    ys[k, n] = a.plant.output(s[:nx[a.id]])
                lams[k, n], zs[k, n] = s[nx[a.id]], s[nx[a.id] + 1]
                if writer:
                    writer.write(with_y_star(agent_row(a, k, t, s), y_star[a.id]))
            if k % 64 == 0 or not (np.all(np.abs(lams[k]) <= DIVERGENCE_BOUND)
                                   and np.all(np.abs(ys[k]) <= DIVERGENCE_BOUND)):
                diverged = _divergence(agents, k, t, states, ys[k])
                if diverged:
                    break
            if k == n_steps:
                break
            src = max(k - delay, 0)
            values = {a.id: (lams[src, n], zs[src, n]) for n, a in enumerate(agents)}
            with np.errstate(all="ignore"):
                states = {a.id: _guarded_step(a, t, states[a.id], dt, a.coupling(values), split) for a in agents}
            if progress and k % every == 0:
                progress(k, n_steps)
    finally:
        if writer:
            writer.close()
    if progress:
        progress(n_steps, n_steps)
    t = np.arange(k + 1) * dt
    return _result(scn, t, ys[:k + 1], lams[:k + 1], zs[:k + 1], diverged,
                   {i: h[:k + 1] for i, h in history.items()}, delay)


def simulate_batched(scn: Scenario, record: Path | None = None, progress: Progress | None = None,
                     delay_steps: int = 0) -> RunResult:
    """The sampled scheme with every agent in one :class:`~.batch.Batch`, as a lockstep process steps.

    :func:`simulate_sampled`'s numbers to the bit, in a fraction of its time for a large network
    (``delay_steps`` too: the batch takes the neighbours' values of step max(k - K, 0)).
    """
    from .batch import AgentRaised, Batch
    delay = check_delay_steps(delay_steps)
    agents = scn.agents
    if any(a.plant.external for a in agents):
        raise ValueError("the batched scheme steps no external plant (use sampled or split)")
    n_steps, dt = scn.steps, scn.dt
    batch = Batch(agents, {a.id: scn.initial[a.id] for a in agents})
    y_star = dict(zip(scn.ids, scn.optimum.y_star))
    ys = np.empty((n_steps + 1, len(agents)))
    lams, zs = np.empty_like(ys), np.empty_like(ys)
    snapshots = []
    writer = RecordWriter(record, COLUMNS) if record else None
    every = max(1, n_steps // 100)
    k, diverged = 0, None
    try:
        for k in range(n_steps + 1):
            t = k * dt
            snapshots.append(batch.snapshot())
            with np.errstate(all="ignore"):
                ys[k] = batch.outputs()
            lam, z = batch.lam_z()
            lams[k], zs[k] = lam, z
            if writer:
                for a, s in zip(agents, batch.states().values()):
                    writer.write(with_y_star(agent_row(a, k, t, s), y_star[a.id]))
            if k % 64 == 0 or not (np.all(np.abs(lam) <= DIVERGENCE_BOUND)
                                   and np.all(np.abs(ys[k]) <= DIVERGENCE_BOUND)):
                diverged = _divergence(agents, k, t, batch.states(), ys[k])
                if diverged:
                    break
            if k == n_steps:
                break
            try:
                src = max(k - delay, 0)             # k itself undelayed: lams[k], zs[k] are lam, z
                with np.errstate(all="ignore"):
                    batch.step(t, dt, lam_z=(lams[src], zs[src]))
            except AgentRaised as exc:
                if isinstance(exc.error, UserCodeError):
                    raise ModelFailure(f"agent {exc.agent}'s plant at t = {t:g}: {exc.error.message}") from None
                raise ModelFailure(f"agent {exc.agent}'s model raised at t = {t:g}: {type(exc.error).__name__}: "
                                   f"{' '.join(str(exc.error).split())}") from None
            if progress and k % every == 0:
                progress(k, n_steps)
    finally:
        if writer:
            writer.close()
    if progress:
        progress(n_steps, n_steps)
    return _result(scn, np.arange(k + 1) * dt, ys[:k + 1], lams[:k + 1], zs[:k + 1], diverged,
                   batch.unpack(snapshots), delay)


def _breakpoints(scn: Scenario) -> list[float]:
    """Times where the closed loop switches: disturbances on, compensation on."""
    times = {0.0, scn.t_final}
    for a in scn.agents:
        for t in (a.sensor.disturbance.start, a.observer.compensate_from):
            if 0.0 < t < scn.t_final:
                times.add(t)
    return sorted(times)


def simulate_exact(scn: Scenario, record: Path | None = None, progress: Progress | None = None,
                   rtol: float = 1e-10, atol: float = 1e-12) -> RunResult:
    """solve_ivp (DOP853) on the continuous closed loop, sampled on the same grid."""
    from scipy.integrate import solve_ivp     # here: its import is 0.9 s of CPU that no other scheme needs
    agents = scn.agents
    sizes = [a.n_state for a in agents]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    nx = [a.plant.n_states for a in agents]

    def rhs(t: float, big: np.ndarray) -> np.ndarray:
        parts = [big[offsets[n]:offsets[n + 1]] for n in range(len(agents))]
        values = {a.id: (p[nx[n]], p[nx[n] + 1]) for n, (a, p) in enumerate(zip(agents, parts))}
        return np.concatenate([a.derivative(t, p, a.coupling(values)) for a, p in zip(agents, parts)])

    grid = np.arange(scn.steps + 1) * scn.dt
    big = np.concatenate([scn.initial[a.id] for a in agents])
    out = np.empty((len(grid), big.size))
    out[0] = big
    cuts = _breakpoints(scn)
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        mask = (grid > lo) & (grid <= hi)
        t_eval = np.append(grid[mask], hi) if not mask.any() or grid[mask][-1] != hi else grid[mask]
        try:
            sol = solve_ivp(rhs, (lo, hi), big, method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol)
        except UserCodeError as exc:
            raise ModelFailure(f"{exc.who} on [{lo:g}, {hi:g}]: {exc.message}") from None
        except Exception as exc:  # noqa: BLE001 - a user's plant raised inside the integrator
            raise ModelFailure(f"the model raised on [{lo:g}, {hi:g}]: {type(exc).__name__}: "
                               f"{' '.join(str(exc).split())}") from None
        if not sol.success:
            raise ModelFailure(f"solve_ivp failed on [{lo:g}, {hi:g}]: {sol.message}")
        out[mask] = sol.y.T[:int(mask.sum())]
        big = sol.y[:, -1]
        if progress:
            progress(int(np.searchsorted(grid, hi)), scn.steps)
    ys = np.empty((len(grid), len(agents)))
    lams, zs = np.empty_like(ys), np.empty_like(ys)
    for n, a in enumerate(agents):
        block = out[:, offsets[n]:offsets[n + 1]]
        ys[:, n] = [a.plant.output(row[:nx[n]]) for row in block]
        lams[:, n], zs[:, n] = block[:, nx[n]], block[:, nx[n] + 1]
    if record:
        y_star = dict(zip(scn.ids, scn.optimum.y_star))
        with RecordWriter(record, COLUMNS) as w:
            for k, t in enumerate(grid):
                for n, a in enumerate(agents):
                    w.write(with_y_star(agent_row(a, k, float(t), out[k, offsets[n]:offsets[n + 1]]),
                                        y_star[a.id]))
    return _result(scn, grid, ys, lams, zs, None,
                   {a.id: out[:, offsets[n]:offsets[n + 1]] for n, a in enumerate(agents)})


def simulate(scn: Scenario, scheme: str = "sampled", record: Path | None = None,
             progress: Progress | None = None, delay_steps: int = 0) -> RunResult:
    """The centralized reference run of a scenario.

    Parameters
    ----------
    scn : Scenario
        From :func:`load_scenario` or :func:`scenario_from_dict`.
    scheme : {"sampled", "split", "batched", "exact"}
        ``sampled`` (default) is the network's own scheme: every agent holds its
        neighbours' values over a step and takes one RK4 step, the very function the
        agent nodes call (a lockstep ROS run equals it to the bit). ``split`` is the same
        for agents whose plant is external (``type: topic``) as they run with a plant
        node: the plant holds u_k over the step, the agent holds y_k. ``exact`` integrates
        the continuous closed loop (solve_ivp, DOP853) on the same grid. ``batched`` is
        ``sampled`` computed as one vectorized batch, as a lockstep process of many agents
        steps them: the same numbers to the bit, many times faster for a large network (no
        external plants).
    record : Path, optional
        Also write the run as CSV (the ``--record`` format).
    progress : callable, optional
        Called as ``progress(k, K)`` now and then.
    delay_steps : int, optional
        The delayed reference (default 0: none): every agent steps at k with its
        neighbours' lambda_j, z_j of step k - delay_steps (their initial values before
        that), as a realtime agent steps with stale values; its own state is current.
        0 is the undelayed scheme to the bit. Not for ``exact`` (a continuous loop).

    Returns
    -------
    RunResult
        Every signal over t; ``diverged`` is set (and the run cut there) if a state left
        the finite world.

    Examples
    --------
    >>> from passcoord_ros import load_scenario, simulate
    >>> run = simulate(load_scenario("config/inventory.yaml"))
    >>> run.converged, run.max_abs_error < 1e-6
    (True, True)
    """
    delay = check_delay_steps(delay_steps)
    if scheme == "sampled":
        return simulate_sampled(scn, record, progress, delay_steps=delay)
    if scheme == "split":
        return simulate_sampled(scn, record, progress, split=True, delay_steps=delay)
    if scheme == "exact":
        if delay:
            raise UsageError("delay_steps: the exact scheme integrates the continuous loop, which has no "
                             "steps to delay (use sampled, split or batched)")
        return simulate_exact(scn, record, progress)
    if scheme == "batched":
        return simulate_batched(scn, record, progress, delay_steps=delay)
    raise ValueError(f"unknown scheme {scheme!r} (expected sampled, split, batched or exact)")
