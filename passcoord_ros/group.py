"""Lockstep: the agents of one process step as one batch, one wake-up per step for all of them.

Each agent is still its own runtime (:class:`~passcoord_ros.agent.AgentRuntime`: its
topics, status, diagnostics, record), and each keeps its
:class:`~passcoord_ros.protocol.LockstepInbox`, but only over its neighbours in other
processes: neighbours in the process are read from the
:class:`~passcoord_ros.core.batch.Batch` itself, at step k, without a message. Step k is
taken for every agent at once when every inbox holds step k; then each agent publishes its
sample where someone outside reads it (every :data:`~passcoord_ros.agent.IDLE_PUBLISH_EVERY`
steps where nobody does, for a late reader), writes its record and sends its telemetry at
the usual rates, all through the runtime's public methods.

The batch does per agent what :meth:`AgentModel.step` does, to the bit
(:mod:`.core.batch`), so a grouped run equals ``simulate`` as a one-agent-per-process
run does.
"""
from __future__ import annotations

import heapq
import time
from typing import TYPE_CHECKING

import numpy as np

from .agent.constants import FULL_CHECK_EVERY, IDLE_PUBLISH_EVERY
from .agent.runtime import divergence_failure, model_failure
from .core.batch import AgentRaised, Batch
from .protocol import MAX_MAGNITUDE, Cause, Failure

if TYPE_CHECKING:
    from .agent.runtime import AgentRuntime
    from .bundle_link import BundleLink

#: One call steps at most this long, so the process still serves its executor (parameters,
#: status, Ctrl-C) when nothing outside holds it back (all agents in one process).
BUDGET_S = 0.05


class GroupStepper:
    """Steps ``agents`` (all lockstep, all of one process) together."""

    def __init__(self, agents: list["AgentRuntime"], bundle: "BundleLink | None" = None) -> None:
        self.agents = agents
        self.bundle = bundle       # the samples neighbours in other processes read, as one message per step
        if bundle is not None:
            bundle.router.group = self
        self.batch = Batch([a.model for a in agents], {a.model.id: a.state for a in agents})
        self.k = 0
        self.dt, self.n_steps = agents[0].dt, agents[0].n_steps
        self.boundary = [a for a in agents if a.inbox.nb.ids]
        self.stopped = False
        self.more = False        # stopped for the time budget, not for want of inputs
        self.all_started = False
        self._loud = self._publishing_each_step()
        self._periodic: dict[int, set[int]] = {}     # a record period -> agents on it
        # a telemetry period (steps) -> (when due, agent) of each agent on it: telemetry is also
        # rate-limited in wall time, so a step looks only at the agents whose time has come
        self._telemetry: dict[int, list[tuple[float, int]]] = {}
        for c, a in enumerate(agents):
            a.group = self
            if a.recording and a.opts.record_every > 0:
                self._periodic.setdefault(a.opts.record_every, set()).add(c)
            if a.opts.telemetry_every > 0:
                self._telemetry.setdefault(a.opts.telemetry_every, []).append((a.last_tel + a.tel_period, c))
        for queue in self._telemetry.values():
            heapq.heapify(queue)

    def advance(self) -> None:
        """Take every step whose inputs are all in; finish when the last is made and acknowledged."""
        agents = self.agents
        if self.stopped:
            return
        if not self.all_started:
            self.all_started = all(a.started for a in agents)
            if not self.all_started:
                return
            self._loud = self._publishing_each_step()     # as step 0 left them
            if self.bundle is not None:
                self.bundle.send(0, 0.0, *self.batch.lam_z())
        batch, dt = self.batch, self.dt
        self.more = False
        until = time.monotonic() + BUDGET_S
        while self.k < self.n_steps:
            remote: dict[int, tuple[float, float]] = {}
            for a in self.boundary:
                values = a.inbox.ready()
                if values is None:
                    if a.inbox.failure:
                        self.stop(a, a.inbox.failure)
                    return
                remote.update(values)
            t = self.k * dt
            try:
                batch.step(t, dt, remote)
            except AgentRaised as exc:
                culprit = next(a for a in agents if a.model.id == exc.agent)
                self.stop(culprit, model_failure(exc.agent, t, exc.error))
                return
            self.k += 1
            now = time.monotonic()
            for a in agents:
                a.k = self.k
                a.inbox.stepped(now)
            lam_z = batch.lam_z()
            if self._diverged(*lam_z):
                return
            self._emit(*lam_z)
            if now > until:
                self.more = True
                return
        if all(a.inbox.finished() for a in self.boundary) and not self.stopped:
            self.stopped = True
            for a in agents:
                a.state = batch.state(a.model.id)
                a.finish()

    def _publishing_each_step(self) -> set[int]:
        return {c for c, a in enumerate(self.agents) if a.publishes_each_step}

    def _diverged(self, lam: np.ndarray, z: np.ndarray) -> bool:
        if np.max(np.abs(lam)) <= MAX_MAGNITUDE and np.max(np.abs(z)) <= MAX_MAGNITUDE \
                and self.k % FULL_CHECK_EVERY:
            return False
        t = self.k * self.dt
        for a in self.agents:
            failure = divergence_failure(a.model, self.k, t, self.batch.state(a.model.id))
            if failure is not None:
                self.stop(a, failure)
                return True
        return False

    def _emit(self, lam: np.ndarray, z: np.ndarray) -> None:
        """Each agent's step-k sample, record row and telemetry, as its own runtime would send them.

        Only the agents with something to send at step k are visited (a thousand agents of
        one process mostly have nothing): those that publish every step, those on their idle
        turn, those whose record or telemetry period divides k; every agent at the last step.
        """
        k, t = self.k, self.k * self.dt
        if self.bundle is not None:
            self.bundle.send(k, t, lam, z)
        agents = self.agents
        requeue: list[tuple[list, list[int]]] = []
        if k >= self.n_steps:
            visit = range(len(agents))
        else:
            if k % IDLE_PUBLISH_EVERY == 0:
                self._loud = self._publishing_each_step()
            idle = range(-k % IDLE_PUBLISH_EVERY, len(agents), IDLE_PUBLISH_EVERY)
            visit = self._loud.union(idle)
            for every, members in self._periodic.items():
                if k % every == 0:
                    visit.update(members)
            for every, queue in self._telemetry.items():
                if k % every == 0:
                    due = self._telemetry_due(queue, k)
                    visit.update(due)
                    requeue.append((queue, due))
            visit = sorted(visit)
        for c in visit:
            a = agents[c]
            a.publish_step(k, t, lam[c], z[c], turn=c)
            if a.publishes_each_step:
                self._loud.add(c)
            else:
                self._loud.discard(c)
            record, telemetry = a.record_due(k), a.telemetry_due(k)
            if record or telemetry:
                a.state = self.batch.state(a.model.id)
                if record:
                    a.write_row(k, t)
                if telemetry:
                    a.telemetry(t)
        for queue, due in requeue:
            for c in due:
                heapq.heappush(queue, (agents[c].last_tel + agents[c].tel_period, c))

    def _telemetry_due(self, queue: list[tuple[float, int]], k: int) -> list[int]:
        """The agents of ``queue`` whose telemetry is due at step k, taken off it (they go back once sent)."""
        agents, due = self.agents, []
        while queue:
            when, c = queue[0]
            a = agents[c]
            if a.last_tel + a.tel_period != when:     # it sent since (its last step, a restart): back in its place
                heapq.heapreplace(queue, (a.last_tel + a.tel_period, c))
                continue
            if not a.telemetry_due(k):
                break
            heapq.heappop(queue)
            due.append(c)
        return due

    def stop(self, culprit: "AgentRuntime", failure: Failure) -> None:
        """One agent failed: it fails, and its process neighbours with it (they cannot step without it)."""
        self.stopped = True
        for a in self.agents:
            a.state = self.batch.state(a.model.id)
        culprit.fail(failure)
        for a in self.agents:
            if a is not culprit and not a.failure:
                a.fail(Failure(Cause.STALLED, failure.culprit, f"at step {self.k}: agent {culprit.model.id} of "
                                                               f"the same process failed ({failure.cause})"))
