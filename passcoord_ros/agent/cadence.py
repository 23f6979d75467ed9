"""How often an agent sends what it sends: its samples, its record rows, its telemetry (ROS-free).

Each rule is one small class with its own state, used alike by the agent stepping alone
(:class:`~.runtime.AgentRuntime`) and by the batch stepper (:mod:`passcoord_ros.agent.group`):

- :class:`Publication`: a step's coupling sample goes where someone reads it; where nobody
  outside does, every :data:`~.constants.IDLE_PUBLISH_EVERY` steps only (for a late reader
  or ``ros2 topic echo``, which is looked for on those steps).
- :class:`RecordCadence`: a row every ``record_every`` steps, and the last.
- :class:`TelemetryCadence`: a sample every ``telemetry_every`` steps, at most once per
  ``period`` of wall time, and the last; :class:`TelemetryQueue` finds, among a batch's
  agents, those whose telemetry the rule makes due without asking every one.
"""
from __future__ import annotations

import heapq
from typing import Iterable

from ..protocol import Sample, new_sample
from .constants import IDLE_PUBLISH_EVERY
from .port import AgentPort


class Publication:
    """Agent ``agent``'s coupling samples (of run ``run_id``, incarnation ``epoch``) and where they go.

    Attributes
    ----------
    readers_outside
        A neighbour in another process reads the agent's topic (not through a bundle), or an
        extra reader (a recorder) is expected: every sample goes on the topic.
    via_bus
        A neighbour in the process, not in its batch, reads the samples through the in-process bus.
    bundled
        Neighbours in other processes that read the samples in bundles.
    published
        Samples sent on the topic so far.
    """

    def __init__(self, port: AgentPort, agent: int, run_id: int, epoch: int, n_steps: int,
                 bundled: frozenset[int] = frozenset()) -> None:
        self.port, self.agent, self.run_id, self.epoch, self.n_steps = port, agent, run_id, epoch, n_steps
        self.bundled = bundled
        self.readers_outside = self.via_bus = False
        self.published = 0
        self._echo = False                   # someone outside reads a topic no neighbour outside reads

    def set_readers(self, nbrs: Iterable[int], local: frozenset[int], batched: frozenset[int],
                    extra_readers: int) -> None:
        """Who reads the samples, from the neighbours ``nbrs`` (those in ``local`` share the process)."""
        nbrs = list(nbrs)
        self.readers_outside = any(j not in local and j not in self.bundled for j in nbrs) or extra_readers > 0
        self.via_bus = any(j in local and j not in batched for j in nbrs)

    def sample(self, k: int, t: float, lam: float, z: float) -> Sample:
        """The step-k coupling sample."""
        return new_sample(Sample, (self.agent, self.run_id, self.epoch, k, t, float(lam), float(z)))

    def send(self, k: int, t: float, lam: float, z: float, turn: int = 0) -> None:
        """Send the step-k sample where someone reads it; nobody outside: every IDLE_PUBLISH_EVERY steps.

        ``turn`` staggers the idle steps of a batch's agents; a reader outside (``ros2 topic
        echo``) is looked for on those steps.
        """
        if self.readers_outside:     # the common case: a neighbour in another process
            self.port.publish(self.sample(k, t, lam, z), True)
            self.published += 1
            return
        idle_turn = k >= self.n_steps or (k + turn) % IDLE_PUBLISH_EVERY == 0
        network = (self._echo and not self.bundled) or idle_turn   # bundled: echoed on idle turns only
        if idle_turn:
            self._echo = self.port.reader_count() > 0
        if network or self.via_bus:
            self.port.publish(self.sample(k, t, lam, z), network)
            self.published += network

    @property
    def every_step(self) -> bool:
        """Whether :meth:`send` sends at every step, not only on idle turns and the last."""
        return self.readers_outside or self.via_bus or (self._echo and not self.bundled)


class RecordCadence:
    """Which steps go to the record: every ``every`` steps and the last (``n_steps``), when ``on``.

    Asked at every step by the runtime (:meth:`AgentRuntime._emit`, :meth:`AgentRuntime.emit_batched`);
    the batch stepper visits an agent for its record only on the steps ``every`` divides.
    """

    def __init__(self, on: bool, every: int, n_steps: int) -> None:
        self.on, self.every, self.n_steps = on, every, n_steps

    def due(self, k: int) -> bool:
        """Whether step k goes to the record."""
        return self.on and (k % self.every == 0 or k >= self.n_steps)


class TelemetryCadence:
    """Telemetry every ``every`` steps, at most once per ``period`` seconds; and the last step.

    Time is ``clock.monotonic()`` (a :class:`~.runtime.Clock`), read when asked.
    """

    def __init__(self, every: int, period: float, n_steps: int, clock) -> None:
        self.every, self.period, self.n_steps = every, period, n_steps
        self.clock = clock
        self.last = 0.0                      # when the last sample went out

    def due(self, k: int) -> bool:
        """Whether step k sends telemetry."""
        return k >= self.n_steps or (k % self.every == 0 and self.clock.monotonic() - self.last >= self.period)

    def sent(self) -> None:
        """A sample went out now."""
        self.last = self.clock.monotonic()


class TelemetryQueue:
    """The batch's telemetry: which of ``cadences`` (by batch index) :meth:`TelemetryCadence.due` makes due.

    Telemetry is rate-limited in wall time, so at a step only the agents whose time has come
    are asked: one heap per telemetry period (in steps), ordered by when each may send next.
    """

    def __init__(self, cadences: list[TelemetryCadence]) -> None:
        self.cadences = cadences
        self._queues: dict[int, list[tuple[float, int]]] = {}
        for c, cad in enumerate(cadences):
            if cad.every > 0:
                self._queues.setdefault(cad.every, []).append((cad.last + cad.period, c))
        for queue in self._queues.values():
            heapq.heapify(queue)

    def due(self, k: int) -> list[tuple[list, list[int]]]:
        """Each queue whose period divides step k with the indices due on it, taken off it (:meth:`requeue`)."""
        return [(queue, self._due(queue, k)) for every, queue in self._queues.items() if k % every == 0]

    def _due(self, queue: list[tuple[float, int]], k: int) -> list[int]:
        cadences, due = self.cadences, []
        while queue:
            when, c = queue[0]
            cad = cadences[c]
            if cad.last + cad.period != when:     # it sent since (its last step, a restart): back in its place
                heapq.heapreplace(queue, (cad.last + cad.period, c))
                continue
            if not cad.due(k):
                break
            heapq.heappop(queue)
            due.append(c)
        return due

    def requeue(self, taken: list[tuple[list, list[int]]]) -> None:
        """Put what :meth:`due` took back in place, by when each may send next."""
        cadences = self.cadences
        for queue, due in taken:
            for c in due:
                heapq.heappush(queue, (cadences[c].last + cadences[c].period, c))
