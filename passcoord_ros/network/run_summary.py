"""A network run's summary: one typed value, built once by the supervisor when the run ends.

:func:`summarize` builds a :class:`RunSummary` from the agents' typed facts
(:class:`~.facts.AgentFacts`) and the last row of each agent's part (read by column name);
:class:`~.network_result.NetworkResult`, ``passcoord spawn --json`` (:meth:`RunSummary.to_dict`),
the launch's last line and ``summary.json`` (:mod:`.launch_plan`) and the bench read it.
ROS-free.
"""
from __future__ import annotations

import csv
from collections import Counter
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from ..core.errors import EXIT_NOT_CONVERGED, EXIT_OK, PasscoordError
from ..core.record import AGENT_COLUMNS, last_complete_line
from ..agent.facts import AgentFacts
from ..agent.timing import AGE_BINS, age_quantiles


@dataclass(frozen=True)
class BagState:
    """The rosbag2 a run recorded (``--bag``): where, and the recorder's error if a full disk ended it early."""

    path: str
    error: str | None = None

    @property
    def complete(self) -> bool:
        """Whether the bag holds the whole run."""
        return self.error is None

    def to_dict(self) -> dict:
        """``{"path", "complete"}``, and ``error`` when there is one (as ``--json`` prints it)."""
        return {"path": self.path, "complete": self.complete, **({"error": self.error} if self.error else {})}


def _optional(default: Any = None):
    """A field ``to_dict`` leaves out while it holds its default (None, or nothing found)."""
    return field(default=default, metadata={"optional": True})


@dataclass(frozen=True)
class RunSummary:
    """What a finished network run says about itself (``passcoord spawn --json``'s object, typed).

    Attributes
    ----------
    ids : tuple of int
        The agents of this host still in the network at the end (dropped ones left out), in
        scenario order; every sequence below is in this order.
    t : float
        The simulated time the slowest of them reached.
    steps : int
        The step the slowest of them reached.
    y, y_star : tuple of float
        Each agent's last output and its optimum (of the agents still present, per component).
    max_abs_error : float
        max_i |y_i - y_i*|.
    converged : bool
        ``max_abs_error`` is within the scenario's tolerance.
    mode : str
        ``lockstep`` or ``realtime``.
    wall_s : float
        Wall-clock seconds of the whole run, start-up and teardown included.
    steps_per_s : float
        ``steps`` over the longest agent run time.
    rejected : int
        Refused samples, all agents together; ``rejected_by_reason`` counts them by reason.
    max_age_steps : int
        The oldest neighbour sample any agent stepped with, in steps (0 in lockstep).
    step_period_ms : dict, optional
        Realtime: the worst agent's step period, ``p50``, ``p99``, ``max``.
    age_steps : dict, optional
        Realtime: ``n``, ``p50``, ``p99``, ``p99.9``, ``max`` of the neighbour values' ages.
    wakeups_per_step, empty_wakeups_per_step : float, optional
        Returns of each process's coupling wait per step, and those that found no sample.
    coupling_messages_per_step : float, optional
        The coupling messages the processes sent per step (own topics and bundles).
    cpu_us_per_agent_step : float, optional
        CPU of the agent processes per agent and step, in microseconds.
    other_runs, impostors : tuple of int
        Other runs' identities seen in the domain; agents someone else wrote as (empty: none).
    components : tuple of tuple of int, optional
        The connected components, when departures split the network.
    bag : BagState, optional
        The run's rosbag2 (``--bag``).
    """

    ids: tuple[int, ...]
    t: float
    steps: int
    y: tuple[float, ...]
    y_star: tuple[float, ...]
    max_abs_error: float
    converged: bool
    mode: str
    wall_s: float
    steps_per_s: float
    rejected: int = 0
    rejected_by_reason: dict[str, int] = field(default_factory=dict)
    max_age_steps: int = 0
    step_period_ms: dict[str, float] | None = _optional()
    age_steps: dict[str, float] | None = _optional()
    wakeups_per_step: float | None = _optional()
    empty_wakeups_per_step: float | None = _optional()
    coupling_messages_per_step: float | None = _optional()
    cpu_us_per_agent_step: float | None = _optional()
    other_runs: tuple[int, ...] = _optional(())
    impostors: tuple[int, ...] = _optional(())
    components: tuple[tuple[int, ...], ...] | None = _optional()
    bag: BagState | None = _optional()

    @property
    def status(self) -> str:
        """``converged`` or ``not converged``."""
        return "converged" if self.converged else "not converged"

    @property
    def exit_code(self) -> int:
        """The run's exit status: 0 converged, 1 not converged."""
        return EXIT_OK if self.converged else EXIT_NOT_CONVERGED

    def verdict(self, tolerance: float) -> str:
        """``max |y_i - y_i*| = ... (tolerance ...): converged`` (see :func:`verdict_line`)."""
        return verdict_line(self.max_abs_error, self.converged, tolerance)

    def to_dict(self) -> dict:
        """The summary as ``passcoord spawn --json`` prints it: lists, and no optional field left empty."""
        out: dict = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.metadata.get("optional") and not value:
                continue
            out[f.name] = _plain(value)
        return out


def _plain(value: Any) -> Any:
    """A value as JSON carries it: tuples as lists, a bag as its dict, mappings copied."""
    if isinstance(value, BagState):
        return value.to_dict()
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return dict(value)
    return value


def verdict_line(max_abs_error: float, converged: bool, tolerance: float) -> str:
    """The verdict as ``passcoord`` prints it: ``max |y_i - y_i*| = ... (tolerance ...): converged``."""
    verdict = "converged" if converged else "NOT converged"
    return f"max |y_i - y_i*| = {max_abs_error:.3g} (tolerance {tolerance:g}): {verdict}"


# -- the agents' last rows ------------------------------------------------------------------------

@dataclass(frozen=True)
class FinalRow:
    """An agent's last recorded step: step, t and y, read by column name."""

    step: int
    t: float
    y: float


def final_rows(parts: list[Path]) -> dict[int, FinalRow]:
    """The last complete row of each agent in its part files, by the parts' column names."""
    out: dict[int, FinalRow] = {}
    for part in parts:
        line = last_complete_line(part)
        if not line or line.startswith("step,"):
            continue
        row = dict(zip(AGENT_COLUMNS, next(csv.reader([line]))))
        agent, step = int(row["agent"]), int(row["step"])
        if agent not in out or step > out[agent].step:
            out[agent] = FinalRow(step, float(row["t"]), float(row["y"]))
    return out


# -- the agents' facts ------------------------------------------------------------------------------

def _messages_sent(facts: list[AgentFacts]) -> int:
    """The coupling messages the processes sent: on the agents' own topics, and their bundles (once per process)."""
    def count(v) -> int:
        return v if type(v) is int and v >= 0 else 0
    return sum(count(f.published) for f in facts) + sum({f.pid: count(f.bundles_sent) for f in facts}.values())


def _process_figures(facts: list[AgentFacts], steps: int, n_agents: int) -> dict:
    """Wake-ups and CPU per step, one figure per process (agents grouped in one share it)."""
    out: dict = {}
    wakes = {f.pid: (f.wakeups, f.empty_wakeups) for f in facts}
    if steps and any(w for w, _ in wakes.values()):
        out["wakeups_per_step"] = sum(w for w, _ in wakes.values()) / (steps * len(wakes))
        out["empty_wakeups_per_step"] = sum(e for _, e in wakes.values()) / (steps * len(wakes))
    if steps and facts:
        out["coupling_messages_per_step"] = _messages_sent(facts) / steps
    if steps and n_agents and facts and all(f.pid for f in facts):
        out["cpu_us_per_agent_step"] = 1e6 * sum({f.pid: f.cpu_s for f in facts}.values()) / (steps * n_agents)
    return out


def _age_counts_ok(counts) -> bool:
    """A facts file's ``age_counts``: AGE_BINS counts, each an int >= 0 (anything else is left out)."""
    return (isinstance(counts, list) and len(counts) == AGE_BINS
            and all(type(c) is int and c >= 0 for c in counts))


def _counters(facts: list[AgentFacts], steps: int, n_agents: int) -> dict:
    """What the agents' facts add to the summary: rejections, lag, periods, wake-ups, CPU, intruders."""
    out: dict = {"rejected": sum(sum(f.rejected.values()) for f in facts),
                 "rejected_by_reason": dict(sum((Counter(f.rejected) for f in facts), Counter())),
                 "max_age_steps": max((f.max_age_steps for f in facts), default=0)}
    periods = [f.step_period_ms for f in facts if f.step_period_ms]
    if periods:    # realtime: the worst agent's
        out["step_period_ms"] = {q: max(p[q] for p in periods) for q in ("p50", "p99", "max")}
    ages = [f.age_counts for f in facts if _age_counts_ok(f.age_counts)]
    if ages:       # realtime: every agent's steps pooled
        out["age_steps"] = age_quantiles([sum(c) for c in zip(*ages)])
    out.update(_process_figures(facts, steps, n_agents))
    for name in ("other_runs", "impostors"):
        out[name] = tuple(sorted({v for f in facts for v in getattr(f, name)}))
    return out


def summarize(plan, gone: set[int], rows: dict[int, FinalRow], facts: list[AgentFacts], wall: float,
              bag: BagState | None = None) -> RunSummary:
    """The summary of ``plan``'s run (a :class:`~.plan.NetworkPlan`), agents in scenario order.

    ``gone``: the agents dropped from the network; ``rows``: each agent's last row
    (:func:`final_rows`); ``facts``: the agents' facts; ``wall``: the run's wall-clock seconds.
    """
    scn = plan.scenario
    ids = [i for i in plan.ids if i not in gone]
    missing = [i for i in ids if i not in rows]
    if missing:
        raise PasscoordError(f"agent {missing[0]} wrote no record row")
    y_star_of, comps = scn.optimum_of(set(scn.ids) - gone)
    y_star = [float(y_star_of[i]) for i in ids]
    y = [rows[i].y for i in ids]
    err = max(abs(a - b) for a, b in zip(y, y_star))
    run_s = max((f.run_s for f in facts), default=wall) or wall
    steps = min(rows[i].step for i in ids)
    return RunSummary(tuple(ids), min(rows[i].t for i in ids), steps, tuple(y), tuple(y_star), err,
                      bool(err <= scn.tolerance), plan.mode, wall, steps / run_s if run_s > 0 else 0.0,
                      components=tuple(tuple(c) for c in comps) if len(comps) > 1 else None, bag=bag,
                      **_counters(facts, steps, len(ids)))
