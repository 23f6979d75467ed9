"""Lockstep: the agents of one process step as one batch, one wake-up per step for all of them.

Each agent is still its own runtime (:class:`~passcoord_ros.agent.AgentRuntime`: its
topics, status, diagnostics, record), and each keeps its
:class:`~passcoord_ros.protocol.LockstepInbox`, but only over its neighbours in other
processes: neighbours in the process are read from the
:class:`~passcoord_ros.core.batch.Batch` itself, at step k, without a message. Step k is
taken for every agent at once when every inbox holds step k; then each agent publishes its
sample where someone outside reads it (every :data:`~passcoord_ros.agent.IDLE_PUBLISH_EVERY`
steps where nobody does, for a late reader), writes its record and sends its telemetry at
the usual rates (:mod:`.agent.cadence`, the rules an agent stepping alone follows), all through
the runtime's public methods: the stepper never writes a runtime's fields. A failure flows one
way: the runtime that fails tells its stepper (:meth:`GroupStepper.failed`), which stops the
batch and fails the others.

The batch does per agent what :meth:`AgentModel.step` does, to the bit
(:mod:`.core.batch`), so a grouped run equals ``simulate`` as a one-agent-per-process
run does.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from .cadence import TelemetryQueue
from .constants import FULL_CHECK_EVERY, IDLE_PUBLISH_EVERY
from .runtime import divergence_failure, model_failure
from ..core.batch import AgentRaised, Batch
from ..protocol import MAX_MAGNITUDE, Cause, Failure

if TYPE_CHECKING:
    from .port import BundleOut
    from .runtime import AgentRuntime

#: One call steps at most this long, so the process still serves its executor (parameters,
#: status, Ctrl-C) when nothing outside holds it back (all agents in one process).
BUDGET_S = 0.05


class GroupStepper:
    """Steps ``agents`` (all lockstep, all of one process) together."""

    def __init__(self, agents: list["AgentRuntime"], bundle: "BundleOut | None" = None) -> None:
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
        self._state_of = self.batch.state
        self._loud = self._publishing_each_step()
        self._periodic: dict[int, set[int]] = {}     # a record period -> agents on it
        for c, a in enumerate(agents):
            a.batched_by(self)
            rec = a.record_cadence
            if rec.on and rec.every > 0:
                self._periodic.setdefault(rec.every, set()).add(c)
        self._telemetry = TelemetryQueue([a.telemetry_cadence for a in agents])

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
                        a.fail(a.inbox.failure)
                    return
                remote.update(values)
            t = self.k * dt
            try:
                batch.step(t, dt, remote)
            except AgentRaised as exc:
                culprit = next(a for a in agents if a.model.id == exc.agent)
                culprit.fail(model_failure(exc.agent, t, exc.error))
                return
            self.k = k = self.k + 1
            now = time.monotonic()
            for a in agents:
                a.advance_to(k, now)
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
                a.take_state(batch.state(a.model.id))
                a.finish()

    def _publishing_each_step(self) -> set[int]:
        return {c for c, a in enumerate(self.agents) if a.publication.every_step}

    def _diverged(self, lam: np.ndarray, z: np.ndarray) -> bool:
        if np.max(np.abs(lam)) <= MAX_MAGNITUDE and np.max(np.abs(z)) <= MAX_MAGNITUDE \
                and self.k % FULL_CHECK_EVERY:
            return False
        t = self.k * self.dt
        for a in self.agents:
            failure = divergence_failure(a.model, self.k, t, self.batch.state(a.model.id))
            if failure is not None:
                a.fail(failure)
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
        telemetry = self._telemetry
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
            requeue = telemetry.due(k)
            for _, due in requeue:
                visit.update(due)
            visit = sorted(visit)
        loud, state_of = self._loud, self._state_of
        for c in visit:
            if agents[c].emit_batched(k, t, lam[c], z[c], c, state_of):
                loud.add(c)
            else:
                loud.discard(c)
        if requeue:
            telemetry.requeue(requeue)

    def failed(self, culprit: "AgentRuntime", failure: Failure) -> None:
        """An agent of the batch has failed, as its :meth:`AgentRuntime.fail` says: the batch stops, the others fail.

        The one place that decides what a failure in a batch does: they cannot step without it.
        """
        if self.stopped:
            return
        self.stopped = True
        for a in self.agents:
            a.take_state(self.batch.state(a.model.id))
        for a in self.agents:
            if a is not culprit and not a.failure:
                a.fail(Failure(Cause.STALLED, failure.culprit, f"at step {self.k}: agent {culprit.model.id} of "
                                                               f"the same process failed ({failure.cause})"))
