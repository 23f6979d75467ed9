"""Bundles: one coupling message per process and step between batched lockstep processes (ROS-free).

Without them every edge cut by a process boundary is one DDS message per step: 128 agents
make about 1100 steps/s in one process and 55 in eight (docs/BENCHMARK.md). With a
``bundle_layout`` every batched process sends the step-k samples of all its agents that
have neighbours in other listed processes as one message on ``bundle_<first id>``, and
reads the bundles of the listed processes its agents neighbour. Each row of a bundle is
a whole coupling sample (``agent, run, epoch, step, t, lambda, z``) and goes through the
reading agent's own :class:`~passcoord_ros.protocol.LockstepInbox`, as a sample from the
neighbour's topic would.

An edge goes through bundles only when both its processes are in the layout (every
process of a run is given the same one; spawn does that); every other edge keeps the
agent's own coupling topic, every step. An agent whose outside neighbours all read it
through bundles still publishes its own topic every
:data:`~.constants.IDLE_PUBLISH_EVERY` steps, for ``ros2 topic echo``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping

from ..core.errors import UsageError

#: The layout's separator between two processes' agent ids (agent ids are positive).
SEPARATOR = 0


def parse_layout(values: Iterable[int], known: Iterable[int]) -> tuple[tuple[int, ...], ...]:
    """The processes of a flat layout ``[1, 2, 0, 3, 4]`` (ids, 0 between processes); checked.

    Raises :class:`UsageError` (one line) for an unknown or repeated id, or a process of
    one agent (it has its own coupling topic: nothing to bundle).
    """
    known_ids, seen = set(known), set()
    groups: list[tuple[int, ...]] = []
    current: list[int] = []
    for v in list(values) + [SEPARATOR]:
        if v == SEPARATOR:
            if len(current) == 1:
                raise UsageError(f"parameter bundle_layout: process [{current[0]}] has one agent "
                                 f"(list only processes of two or more)")
            if current:
                groups.append(tuple(sorted(current)))
            current = []
            continue
        if v not in known_ids:
            raise UsageError(f"parameter bundle_layout: agent {v} is not in the scenario")
        if v in seen:
            raise UsageError(f"parameter bundle_layout: agent {v} is listed twice")
        seen.add(v)
        current.append(v)
    return tuple(groups)


def flat_layout(groups: Iterable[Iterable[int]]) -> list[int]:
    """The flat parameter value of ``groups`` (the inverse of :func:`parse_layout`)."""
    flat: list[int] = []
    for g in groups:
        if flat:
            flat.append(SEPARATOR)
        flat += sorted(g)
    return flat


@dataclass(frozen=True)
class ProcessBundles:
    """What one process sends and reads as bundles.

    ``first``: its first agent id (its bundle topic); ``senders``: its agents in its bundle
    (each has a neighbour that reads it through a bundle); ``sources``: the first id of each
    process whose bundle it reads, with that process's agents; ``via``: each neighbour read
    through a bundle, and that bundle's first id.
    """

    first: int
    senders: tuple[int, ...]
    sources: Mapping[int, frozenset[int]]
    via: Mapping[int, int]

    def reached(self, agent: int, neighbours: Iterable[int]) -> frozenset[int]:
        """The neighbours of ``agent`` (one of this process's) read through bundles."""
        return frozenset(j for j in neighbours if j in self.via)


def process_bundles(layout: tuple[tuple[int, ...], ...], ids: Iterable[int],
                    neighbours: Mapping[int, Iterable[int]]) -> ProcessBundles | None:
    """The bundles of the process running ``ids`` (each agent's ``neighbours``), or None (none of its own).

    Raises :class:`UsageError` when the layout lists some of the process's agents but not as
    one process of exactly those agents.
    """
    own = tuple(sorted(ids))
    mine = [g for g in layout if set(g) & set(own)]
    if not mine:
        return None
    if mine != [own]:
        raise UsageError(f"parameter bundle_layout: this process runs agents {list(own)}, the layout "
                         f"lists {[list(g) for g in mine]}")
    process_of = {j: g[0] for g in layout if g != own for j in g}
    via = {j: process_of[j] for i in own for j in neighbours[i] if j in process_of}
    sources = {first: frozenset(g) for g in layout if (first := g[0]) in via.values()}
    senders = tuple(i for i in own if any(j in process_of for j in neighbours[i]))
    return ProcessBundles(own[0], senders, sources, via)


class BundleRouter:
    """Between a process's bundles and its agents (``runtimes``, in batch order): what goes out, what comes in.

    :meth:`samples` makes a step's rows (one per sender); :meth:`deliver` hands a received
    bundle's rows to every agent that reads them (:meth:`AgentRuntime.admit`), then lets the
    batch step once; :meth:`refuse` counts a bundle refused whole with each agent that reads it.
    """

    def __init__(self, plan: ProcessBundles, runtimes: list) -> None:
        self.plan, self.runtimes = plan, runtimes
        #: each source's readers: (runtime, the neighbours it reads in that source's bundle)
        self.readers = {first: [(rt, [j for j in rt.nbrs if plan.via.get(j) == first]) for rt in runtimes
                                if any(plan.via.get(j) == first for j in rt.nbrs)] for first in plan.sources}
        senders = set(plan.senders)
        self.rows = [(c, rt) for c, rt in enumerate(runtimes) if rt.model.id in senders]
        self.group = None              # the GroupStepper that steps these agents
        self.sent = self.taken = 0

    @property
    def done(self) -> bool:
        """Every agent of the process done or failed: nothing more to read."""
        return all(rt.done or rt.failure for rt in self.runtimes)

    def samples(self, k: int, t: float, lam, z) -> list:
        """The step-k rows: each sender's sample, ``lam[c]``, ``z[c]`` by batch index."""
        self.sent += 1
        return [rt.publication.sample(k, t, lam[c], z[c]) for c, rt in self.rows]

    def deliver(self, first: int, samples) -> None:
        """A bundle's rows from the process of ``first`` to their readers; then the batch steps."""
        self.taken += 1
        by_agent = {s.agent: s for s in samples}
        for rt, js in self.readers[first]:
            for j in js:
                s = by_agent.get(j)
                if s is not None:
                    rt.admit(j, s, step=False)
        if self.group is not None:
            self.group.advance()

    def refuse(self, first: int, rejected, topic: str) -> None:
        """A bundle from the process of ``first`` refused whole: counted by each agent that reads it."""
        for rt, js in self.readers[first]:
            rt.refused(js[0], rejected, topic)

    def liveliness(self, first: int, alive_count: int, alive_change: int) -> None:
        """A liveliness change of the bundle of ``first``: of each neighbour it carries."""
        for rt, js in self.readers[first]:
            for j in js:
                rt.on_liveliness(j, alive_count, alive_change)

    def lost(self, first: int, count: int) -> None:
        """The middleware lost ``count`` bundles of ``first``."""
        for rt, js in self.readers[first]:
            rt.on_lost_messages(js[0], count)
