"""Lockstep: the agents of one process step as one batch, one wake-up per step for all of them.

Each agent is still its own node (its topics, parameters, status, diagnostics,
record), and each keeps its :class:`~passcoord_ros.protocol.LockstepInbox`, but
only over its neighbours in other processes: neighbours in the process are read
from the :class:`~passcoord_ros.core.batch.Batch` itself, at step k, without a
message. Step k is taken for every agent at once when every inbox holds step k;
then each agent publishes its sample where someone outside reads it (every
:data:`IDLE_PUBLISH_EVERY` steps where nobody does, for a late reader), writes
its record and sends its telemetry at the usual rates.

The batch does per agent what :meth:`AgentModel.step` does, to the bit
(:mod:`.core.batch`), so a grouped run equals ``simulate`` as a one-agent-per-
process run does.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING

import numpy as np

from .core.batch import AgentRaised, Batch
from .core.divergence import first_divergence
from .core.record import agent_row
from .protocol import MAX_MAGNITUDE, Failure

if TYPE_CHECKING:
    from .agent_node import AgentNode

#: Whole states are checked for divergence every this many steps (lambda and z every step; the
#: agent node's own check uses the same period).
FULL_CHECK_EVERY = 64
#: An agent nobody outside the process reads still publishes every this many steps (the agents
#: take turns, so a step publishes for a few of them), and looks for a new reader then.
IDLE_PUBLISH_EVERY = 64
#: One call steps at most this long, so the process still serves its executor (parameters,
#: status, Ctrl-C) when nothing outside holds it back (all agents in one process).
BUDGET_S = 0.05


class GroupStepper:
    """Steps ``nodes`` (all lockstep, all of one process) together."""

    def __init__(self, nodes: list["AgentNode"]) -> None:
        self.nodes = nodes
        self.batch = Batch([n.model for n in nodes], {n.model.id: n.state for n in nodes})
        self.k = 0
        self.dt, self.n_steps = nodes[0].dt, nodes[0].n_steps
        self.boundary = [n for n in nodes if n.inbox.nb.ids]
        self.stopped = False
        self.more = False        # stopped for the time budget, not for want of inputs
        self.all_started = False
        self._idle_readers = {n.model.id: False for n in nodes}
        for n in nodes:
            n.group = self

    def advance(self) -> None:
        """Take every step whose inputs are all in; finish when the last is made and acknowledged."""
        nodes = self.nodes
        if self.stopped:
            return
        if not self.all_started:
            self.all_started = all(n.started for n in nodes)
            if not self.all_started:
                return
        batch, dt = self.batch, self.dt
        self.more = False
        until = time.monotonic() + BUDGET_S
        while self.k < self.n_steps:
            remote: dict[int, tuple[float, float]] = {}
            for n in self.boundary:
                values = n.inbox.ready()
                if values is None:
                    if n.inbox.failure:
                        self._stop(n, n.inbox.failure)
                    return
                remote.update(values)
            t = self.k * dt
            try:
                batch.step(t, dt, remote)
            except AgentRaised as exc:
                culprit = next(n for n in nodes if n.model.id == exc.agent)
                self._stop(culprit, Failure("crashed", exc.agent, f"its model raised at t = {t:g}: "
                                            f"{type(exc.error).__name__}: {' '.join(str(exc.error).split())}"))
                return
            self.k += 1
            now = time.monotonic()
            for n in nodes:
                n.k = self.k
                n.inbox.stepped(now)
            lam_z = batch.lam_z()
            if self._diverged(*lam_z):
                return
            self._emit(*lam_z)
            if now > until:
                self.more = True
                return
        if all(n.inbox.finished() for n in self.boundary) and not self.stopped:
            self.stopped = True
            for n in nodes:
                n.state = batch.state(n.model.id)
                n._finish()

    def _diverged(self, lam: np.ndarray, z: np.ndarray) -> bool:
        if np.max(np.abs(lam)) <= MAX_MAGNITUDE and np.max(np.abs(z)) <= MAX_MAGNITUDE \
                and self.k % FULL_CHECK_EVERY:
            return False
        t = self.k * self.dt
        for n in self.nodes:
            found = first_divergence(n.model, self.k, t, self.batch.state(n.model.id))
            if found is not None:
                detail = f"at t = {found.t:g} ({found.quantity} = {found.value:g})"
                self._stop(n, Failure("diverged", n.model.id, detail))
                return True
        return False

    def _emit(self, lam: np.ndarray, z: np.ndarray) -> None:
        """Each agent's step-k sample, record row and telemetry."""
        k, t = self.k, self.k * self.dt
        last = k >= self.n_steps
        now = time.monotonic()
        for c, n in enumerate(self.nodes):
            i = n.model.id
            idle_turn = last or (k + c) % IDLE_PUBLISH_EVERY == 0
            if n.inbox.nb.ids or n.opts.extra_readers or self._idle_readers[i] or idle_turn:
                if idle_turn and not n.inbox.nb.ids:   # someone outside reads (ros2 topic echo)?
                    self._idle_readers[i] = n.pub.get_subscription_count() > 0
                n.pub.publish(n.coupling_sample(k, t, lam[c], z[c]))
            if n.record and (k % n.opts.record_every == 0 or last):
                n.record.write(agent_row(n.model, k, t, self.batch.state(i)))
            if last or (k % n.opts.telemetry_every == 0 and now - n._last_tel >= n._tel_period):
                n.state = self.batch.state(i)
                n._telemetry(t)

    def _stop(self, culprit: "AgentNode", failure: Failure) -> None:
        """One agent failed: it fails, and its process neighbours with it (they cannot step without it)."""
        self.stopped = True
        for n in self.nodes:
            n.state = self.batch.state(n.model.id)
        culprit._fail(failure)
        for n in self.nodes:
            if n is not culprit and not n.failure:
                n._fail(Failure("stalled", failure.culprit, f"at step {self.k}: agent {culprit.model.id} of "
                                                            f"the same process failed ({failure.cause})"))
