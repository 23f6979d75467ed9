"""One agent of the network as plain Python: start, steps, faults, housekeeping, end.

:class:`AgentRuntime` holds the agent's model, state and inbox and makes every
decision; its side effects go through an :class:`~.port.AgentPort`. Every step goes
through :meth:`AgentModel.step` (or ``controller_step`` with an external plant), the
function the centralized simulator calls, so a lockstep run equals the reference to
the last bit. Time comes from a :class:`Clock`, so a test can drive stalls and losses.
What a step sends and when is :mod:`.cadence`'s, the external plant :mod:`.plant`'s; a batch's
stepper (:mod:`passcoord_ros.agent.group`) drives its agents through :meth:`AgentRuntime.advance_to`,
:meth:`~AgentRuntime.emit_batched` and :meth:`~AgentRuntime.take_state`, and is told of a failure.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from ..wire.codec import decode_coupling_raw, decode_plant, decode_status
from ..core.divergence import first_divergence
from ..core.record import agent_row
from .facts import AgentFacts
from ..protocol import MAX_MAGNITUDE, Cause, Failure, LockstepInbox, RealtimeInbox, Rejected, Sample
from .timing import AgeHistogram, PeriodHistogram
from .cadence import Publication, RecordCadence, TelemetryCadence
from .constants import FULL_CHECK_EVERY, MAX_FOREIGN, PLANT, STALE_AFTER_S
from .diagnostics import Report, input_report
from .inject import InjectedFaults
from .notices import InputNotices
from .options import AgentOptions
from .plant import ExternalPlant
from .port import AgentPort
from .start import START, WAIT, StartGate, start_point, start_verdict

if TYPE_CHECKING:
    from ..core.agent import AgentModel
    from .reload import ScenarioWatcher


class Clock:
    """Where the runtime reads time: monotonic and wall-clock seconds, and the process's CPU seconds."""

    monotonic: Callable[[], float] = staticmethod(time.monotonic)
    wall: Callable[[], float] = staticmethod(time.time)
    wall_ns: Callable[[], int] = staticmethod(time.time_ns)
    cpu: Callable[[], float] = staticmethod(time.process_time)


def record_path(directory: Path, agent: int) -> Path:
    """``agent_<id>.csv`` in ``directory``, or ``agent_<id>_r<n>.csv`` when a predecessor wrote one."""
    path, n = directory / f"agent_{agent}.csv", 1
    while path.exists():   # a restarted agent keeps what its predecessor wrote
        path = directory / f"agent_{agent}_r{n}.csv"
        n += 1
    return path


def model_failure(agent: int, t: float, exc: BaseException) -> Failure:
    """The failure of a model (a user's plant) that raised at time t."""
    return Failure(Cause.CRASHED, agent, f"its model raised at t = {t:g}: {type(exc).__name__}: "
                                         f"{' '.join(str(exc).split())}")


def divergence_failure(model, k: int, t: float, state: np.ndarray) -> Failure | None:
    """The failure of a state past the bound at step k, or None."""
    found = first_divergence(model, k, t, state)
    if found is None:
        return None
    return Failure(Cause.DIVERGED, model.id, f"at t = {found.t:g} ({found.quantity} = {found.value:g})")


class AgentRuntime:
    """Agent ``model.id``, from its initial ``state``, stepping ``n_steps`` of ``dt`` through ``port``.

    Parameters
    ----------
    model, state, dt, n_steps
        The agent's model, its initial state and the run's step grid.
    opts
        Mode, timeouts, outputs and injected faults.
    port
        Its side effects (:class:`~.port.AgentPort`).
    local
        Neighbours in the same process (read without the middleware).
    batched
        Those of them stepped in the same batch (:mod:`passcoord_ros.agent.group`): not in the inbox.
    bundled
        Neighbours in other processes that read this agent's samples, and send theirs, in bundles
        (:mod:`.bundle`): its own topic is then published every IDLE_PUBLISH_EVERY steps only.
    tel_period
        The shortest wall-clock time between two telemetry samples.
    recording
        Whether rows are written (``port.write_row``).
    clock
        Where time is read (:class:`Clock`).
    epoch
        This incarnation's start time, microseconds (default: now).
    where
        The run as warnings name it (``inventory in ROS domain 7``).

    Attributes
    ----------
    model, dt, n_steps, opts, lockstep, local, batched, bundled, run_id, epoch
        As given (``run_id`` and ``lockstep`` from ``opts``); read-only.
    nbrs
        The neighbours' ids (a reload may change them).
    external
        Whether the plant is external; then ``plant`` is its :class:`~.plant.ExternalPlant`, else None.
    k, state
        The step the agent is at and its state there (batched: as :meth:`take_state` last gave it).
    started, done, left, failure, fault
        Where it is: past its start barrier, finished (``left``: left the run early), failed
        (``failure``: the headline, ``fault``: the :class:`~passcoord_ros.protocol.Failure`).
    t_start, t_end
        Monotonic times of its start and end (0 until then).
    next_tick
        Realtime, paced by the process's loop (:meth:`tick_paced`): when its next step is due.
    step_period
        Realtime: wall-clock seconds between two steps.
    inbox
        Its neighbours' samples (:class:`~passcoord_ros.protocol.LockstepInbox` or ``RealtimeInbox``);
        a batch's stepper asks it whether step k's inputs are in.
    publication, record_cadence, telemetry_cadence
        What a step sends and when (:mod:`.cadence`), shared with the batch stepper.
    foreign
        Foreign publishers seen on its neighbours' topics (:meth:`note_foreign`).
    injected
        The faults injected for testing into its incoming samples (:class:`~.inject.InjectedFaults`).
    notices
        What it says once about its inputs (:class:`~.notices.InputNotices`).
    """

    def __init__(self, model: "AgentModel", state: np.ndarray, dt: float, n_steps: int, opts: AgentOptions,
                 port: AgentPort, *, local: frozenset[int] = frozenset(), batched: frozenset[int] = frozenset(),
                 bundled: frozenset[int] = frozenset(),
                 tel_period: float = 0.0, recording: bool = False, clock: Clock = Clock(),
                 epoch: int | None = None, where: str = "this run", gate: StartGate | None = None,
                 agents: int = 1) -> None:
        self.model, self.state, self.dt, self.n_steps = model, state, dt, n_steps
        self.opts, self.port, self.clock, self.where = opts, port, clock, where
        self.lockstep = opts.lockstep
        self.step_period = dt / opts.speed
        self.k = 0
        self.nbrs = [j for j, _ in model.neighbours]
        self.local, self.batched, self.bundled = local, batched, bundled
        self.epoch = clock.wall_ns() // 1000 if epoch is None else epoch
        self.run_id = opts.run_id
        now = clock.monotonic()
        self.t_created = now
        remote = [j for j in self.nbrs if j not in batched]
        # agents: the run's agent count, beyond any path's hops (a late start delays step h at h hops)
        self.inbox = (LockstepInbox(remote, n_steps, opts.stall_timeout, now, opts.delay_steps, opts.start_timeout,
                                    agents) if self.lockstep
                      else RealtimeInbox(self.nbrs, opts.drop_after, opts.speed / dt))
        self.nb = self.inbox.nb
        self.external = bool(model.plant.external)
        self.plant = (ExternalPlant(model.id, model.plant.timeout, now, self.lockstep, opts.speed / dt)
                      if self.external else None)
        self.publication = Publication(port, model.id, self.run_id, self.epoch, n_steps, bundled)
        self.record_cadence = RecordCadence(recording, opts.record_every, n_steps)
        self.telemetry_cadence = TelemetryCadence(opts.telemetry_every, tel_period, n_steps, clock)
        self.max_age = self.middleware_lost = 0
        self.started = self.done = self.left = False
        self.failure: str | None = None
        self.fault: Failure | None = None
        self.t_start = self.t_end = self.cpu_start = self.cpu_end = 0.0
        self.periods = PeriodHistogram()     # realtime: wall time between steps
        self.ages = AgeHistogram()           # realtime: the oldest neighbour value of each step, in steps
        self.next_tick = 0.0                 # realtime, paced by the process's loop: when the next step is due
        self._stepper = None                 # the GroupStepper that steps this agent (group.py), if any
        self._watcher: ScenarioWatcher | None = None
        # realtime, started together (spawn on one host): step 0 once the whole run is at its barriers
        self.gate = gate if not self.lockstep else None     # a restart too: it joins the same grid
        self.start_time = opts.start_time        # step 0's wall time (0: this agent's own start)
        self._marked = False
        self.foreign: set[str] = set()
        self.injected = InjectedFaults(opts.drop_probability, opts.delay_s, opts.seed + model.id)
        self.notices = InputNotices(self.nb, port.log, where, opts.key is not None)
        self._nx = model.plant.n_states      # lambda and z are state[nx], state[nx + 1]
        self._set_readers()
        port.send_status("waiting for neighbours")

    def _set_readers(self) -> None:
        self.publication.set_readers(self.nbrs, self.local, self.batched, self.opts.extra_readers)

    # -- start ----------------------------------------------------------------
    def check_start(self) -> bool:
        """Apply the start rule once (:func:`~.start.start_verdict`); True once started."""
        if self.started or self.failure:
            return self.started
        now = self.clock.monotonic()
        heard = () if self.lockstep else self.inbox.latest.keys()
        joined = self.lockstep or not self.opts.join or self.gate is not None or all(j in heard for j in self.nbrs)
        verdict = start_verdict(self.port.matching(), self.opts.extra_readers, joined, now - self.t_created,
                                self.opts.start_timeout, self.model.id, self.nbrs, heard, self.opts.telemetry_readers)
        if verdict == WAIT:
            self._check_keys(now)
            return False
        if verdict != START:
            self.fail(verdict)
            return False
        if self.gate is not None and not self._through_gate(now):
            return False
        self.port.log("debug", f"start barrier passed: neighbours {self.nbrs} matched; run {self.run_id}, "
                               f"epoch {self.epoch}, {self.opts.mode}")
        self.start()
        return True

    def _through_gate(self, now: float) -> bool:
        """Mark this agent ready (once) and take step 0's time once every agent is; past the timeout, fail."""
        if not self._marked:
            self.gate.mark(self.model.id, self.clock.wall())
            self._marked = True
        opens = self.gate.start_time(now)
        if opens is not None:
            self.start_time = opens
            return True
        if now - self.t_created > self.opts.start_timeout:
            missing = self.gate.missing()
            self.fail(Failure(Cause.MISSING, missing[0] if len(missing) == 1 else None,
                              f"agents {missing} did not reach their start barrier within "
                              f"{self.opts.start_timeout:g} s"))
        return False

    def start(self) -> None:
        """Take the first step's place and go: lockstep steps what it can, realtime sets its first tick."""
        opts = self.opts
        period = self.step_period
        latest = [c.step for c in self.inbox.latest.values()] if not self.lockstep else []
        wall, now = self.clock.wall(), self.clock.monotonic()    # read together: the grid in monotonic time
        point = start_point(self.lockstep, opts.join and self.gate is None, self.start_time, latest, self.n_steps,
                            period, wall)
        self.k = point.k
        if point.late_s > 0:
            self.port.log("warn", f"started {point.late_s:.3f} s after the run's start time: joins at step {self.k}")
        self.started = True
        self.t_start = self.clock.monotonic()
        self.cpu_start = self.clock.cpu()
        self.port.send_status("running")
        if self.lockstep:
            self.inbox.last_progress = self.t_start
            self.emit()
            self.advance()
            return
        self.emit()
        # on the grid, step k + 1 is due at step 0's time plus (k + 1) periods, however long the
        # start itself took (a first log line through /rosout took 0.3 s on a loaded host)
        step0 = now - point.late_s if point.grid else self.t_start - self.k * period
        self.next_tick = step0 + (self.k + 1) * period
        if point.late_s < 0 and opts.self_served:
            self.t_start = step0                   # run_s counts from step 0, not from the wait for it

    # -- incoming -------------------------------------------------------------
    def on_coupling(self, j: int, data, delayed: bool = False) -> None:
        """One message on neighbour j's coupling topic (or, j = PLANT, the plant's output)."""
        if j == PLANT:
            self.on_plant(data)
            return
        injected = self.injected
        if injected.on and not delayed and injected.takes(j, data, self.clock):
            return
        try:
            sample = decode_coupling_raw(data, j, self.run_id, self.opts.key)
        except Rejected as r:
            self.refused(j, r)
            return
        self.admit(j, sample)

    def admit(self, j: int, sample: Sample, step: bool = True) -> None:
        """One decoded sample of neighbour j (from its topic or a bundle) to the inbox; then steps if ``step``."""
        clock = self.clock
        try:
            if self.inbox.offer(j, sample, clock.monotonic(), clock.wall(), self.opts.key is not None):
                self.port.log("info", f"neighbour {j} restarted (new epoch)")
        except Rejected as r:
            self.refused(j, r)
            return
        if step and self.lockstep and self.started:
            self.advance()

    def refused(self, j: int, r: Rejected, topic: str = "") -> None:
        """A sample of j (or a bundle with j's, on ``topic``) refused: counted, said once, a failure applied."""
        self.notices.refused(j, r, self.clock.monotonic(), topic)
        if self.lockstep and self.inbox.failure and not self.failure:
            self.fail(self.inbox.failure)

    def on_lost_messages(self, j: int, count: int) -> None:
        """The middleware reports ``count`` samples on j's topic that never reached this reader.

        Counted apart from the refusals: in realtime a writer keeps its newest sample only, so
        samples superseded before delivery are lost by design; in lockstep (keep-all) a loss
        means a reader was full, a flood.
        """
        if count <= 0:
            return
        if not self.middleware_lost:
            # realtime: a newer sample superseded them, which is the design (the newest is used):
            # nothing for the user; lockstep: a reader was full, a flood, which is
            self.port.log("debug" if not self.lockstep else "warn",
                          f"the middleware lost {count} samples on agent {j}'s topic before they reached "
                          f"this agent (counted as middleware_lost)"
                          + ("" if self.lockstep else ": superseded by newer ones, as realtime keeps the newest"))
        self.middleware_lost += count

    def on_plant(self, data) -> None:
        """One message on the external plant's output topic."""
        try:
            values, incarnation = decode_plant(data, self.model.id, self.run_id, self.opts.key)
            self.plant.offer(values, self.k, self.clock.monotonic(), incarnation)
        except Rejected as r:
            self.notices.refused(PLANT, r, self.clock.monotonic())
            return
        if self.lockstep and self.started:
            self.advance()

    def on_plant_liveliness(self, alive_count: int, alive_change: int) -> None:
        """A liveliness change of the plant's writer."""
        self.plant.liveliness(alive_count, alive_change, self.clock.monotonic())

    def on_liveliness(self, j: int, alive_count: int, alive_change: int) -> None:
        """A liveliness change on j's coupling topic (the warning, if any, comes from :meth:`housekeeping`)."""
        self.nb.liveliness(j, alive_count, alive_change, self.clock.monotonic())
        self.notices.alive(j)

    def on_status_data(self, j: int, data: str) -> None:
        """Neighbour j's status message (its ``data``), taken only when j's, of this run (and signed)."""
        try:
            text = decode_status(data, j, self.run_id, self.opts.key)
        except Rejected as r:
            self.nb.reject("status_" + r.reason)
            return
        self.on_status(j, text)

    def on_status(self, j: int, text: str) -> None:
        """Neighbour j's status; a realtime ``leaving`` drops it."""
        link = self.nb.links.get(j)
        if link is None:
            return
        link.status = text[:200]
        if text == "leaving" and not self.lockstep and self.inbox.leaving(j):
            self.port.log("info", f"neighbour {j} left the network; dropped")

    def ended_cleanly(self, j: int) -> bool:
        """Neighbour j said it is done or leaving, or (lockstep) its last step is in: its going is no loss."""
        link = self.nb.links.get(j)
        if link is not None and (link.status in ("done", "leaving") or link.dropped):
            return True
        return self.lockstep and j in self.inbox.slots.get(self.n_steps, {})

    # -- stepping -------------------------------------------------------------
    def _step_with(self, values: dict[int, tuple[float, float]]) -> bool:
        """One step of the model; False (and failed) when the model raised or the state diverged."""
        model = self.model
        c = model.coupling(values)
        k = self.k
        t = k * self.dt
        try:
            if self.external:
                y = self.plant.take(k)
                self.port.send_input(k, t, model.control(y, float(self.state[self._nx])))
                # y_k is known only now: step k's row and telemetry go out with it, before the step
                rec = self.record_cadence
                if rec.on and k % rec.every == 0:
                    self.port.write_row(agent_row(model, k, t, self.state, y))
                if self.telemetry_cadence.due(k):
                    self.telemetry(t)
                self.state = state = model.controller_step(t, self.state, self.dt, c, y)
            else:
                self.state = state = model.step(t, self.state, self.dt, c)
        except Exception as exc:  # noqa: BLE001 - a user's plant may raise anything: name it, stop cleanly
            self.fail(model_failure(model.id, t, exc))
            return False
        self.k = k = k + 1
        nx = self._nx
        lam, z = state.item(nx), state.item(nx + 1)
        if self._diverged(lam, z):
            return False
        self._emit(k, k * self.dt, lam, z)
        return True

    def _diverged(self, lam: float, z: float) -> bool:
        """Check lambda and z every step (neighbours would refuse them), the whole state now and then."""
        if abs(lam) <= MAX_MAGNITUDE and abs(z) <= MAX_MAGNITUDE and self.k % FULL_CHECK_EVERY:
            return False
        failure = divergence_failure(self.model, self.k, self.k * self.dt, self.state)
        if failure is None:
            return False
        self.fail(failure)
        return True

    def advance(self) -> None:
        """Lockstep: take every step whose neighbour data is complete; finish after the last."""
        if self._stepper is not None:
            self._stepper.advance()
            return
        inbox = self.inbox
        while (values := inbox.ready()) is not None:
            if self.external and not self.plant.ready(self.k):
                return      # y_k not in yet: its arrival calls this again
            if not self._step_with(values):
                return
            inbox.stepped(self.clock.monotonic())
        if inbox.failure and not self.failure:
            self.fail(inbox.failure)
        if inbox.k >= self.n_steps and not self.done and not self.failure and inbox.finished():
            if self.external:
                y = self.plant.last(self.k)
                if y is None:
                    return  # the plant's last output, for the last row
                if self.record_cadence.on:
                    self.port.write_row(agent_row(self.model, self.k, self.k * self.dt, self.state, y))
            self.finish()

    def tick_paced(self) -> None:
        """Realtime, paced by the process's loop: the step due at :attr:`next_tick`; the next is one period on."""
        self.tick()
        self.next_tick += self.step_period

    def tick(self) -> None:
        """Realtime: one step with the latest neighbour values, whatever their age."""
        now = self.clock.monotonic()
        self.periods.tick(now)
        if self.injected.held:
            for _, j, data in self.injected.due(now):
                self.on_coupling(j, data, delayed=True)
        if self.opts.leave_at and self.k * self.dt >= self.opts.leave_at:
            self.left = True
            self.finish(status="leaving")
            return
        if self.k >= self.n_steps:
            self.finish()
            return
        if self.external and not self.plant.ready(self.k):
            return          # no output from the plant yet
        values, age = self.inbox.values(self.k)
        if age > self.max_age:
            self.max_age = age
        self.ages.add(age)
        self._step_with(values)

    # -- stepped in a batch (group.py) ------------------------------------------
    def batched_by(self, stepper) -> None:
        """From now on ``stepper`` (a :class:`~passcoord_ros.agent.group.GroupStepper`) takes this agent's steps.

        :meth:`advance` is then the stepper's, and :meth:`fail` tells it
        (``stepper.failed(runtime, failure)``): the failure of one agent of a batch stops the batch.
        """
        self._stepper = stepper

    def advance_to(self, k: int, now: float) -> None:
        """Batched: the batch made this agent's step k - 1 at ``now``; it is at step k."""
        self.k = k
        self.inbox.stepped(now)

    def take_state(self, state: np.ndarray) -> None:
        """Batched: ``state`` (the batch's) is this agent's from now (its end, its failure)."""
        self.state = state

    def emit_batched(self, k: int, t: float, lam: float, z: float, turn: int, state_of) -> bool:
        """Batched: step k's sample, row and telemetry, as :meth:`emit` sends them; whether it now publishes each step.

        ``turn`` staggers a batch's idle steps (:meth:`.cadence.Publication.send`);
        ``state_of(agent)`` is the agent's state in the batch, read when a row or telemetry needs it.
        """
        publication = self.publication
        publication.send(k, t, lam, z, turn)
        record = self.record_cadence.due(k)
        telemetry = self.telemetry_cadence.due(k)
        if record or telemetry:
            self.state = state_of(self.model.id)
            if record:
                self.port.write_row(agent_row(self.model, k, t, self.state))
            if telemetry:
                self.telemetry(t)
        return publication.every_step

    # -- what a step sends -------------------------------------------------------
    def emit(self) -> None:
        """The current step's sample, record row and telemetry."""
        nx = self._nx
        self._emit(self.k, self.k * self.dt, self.state.item(nx), self.state.item(nx + 1))

    def _emit(self, k: int, t: float, lam: float, z: float) -> None:
        self.publication.send(k, t, lam, z)
        if self.external:
            return    # its row and telemetry of step k go out when y_k comes (_step_with, the end)
        if self.record_cadence.due(k):
            self.port.write_row(agent_row(self.model, k, t, self.state))
        if self.telemetry_cadence.due(k):
            self.telemetry(t)

    def telemetry(self, t: float) -> float | None:
        """Send one telemetry sample of the current state and return its y (an external plant: once it has spoken)."""
        y = self.plant.y if self.external else None
        if self.external and y is None:
            return None
        self.telemetry_cadence.sent()
        tel = self.model.telemetry(t, self.state, y)
        nx = self.model.plant.n_states
        dropped, lost = self.nb.dropped(), self.nb.lost()
        live = len([j for j in self.nbrs if j not in dropped and j not in lost])
        age = 0 if self.lockstep else self.inbox.values(self.k)[1]
        self.port.send_telemetry((
            float(self.model.id), float(self.k), t, tel.y, tel.u, tel.d, tel.d0_hat,
            float(self.state[nx]), float(self.state[nx + 1]), float(age),
            float(sum(self.nb.rejected.values())), float(live), float(self.run_id), float(self.epoch)))
        return tel.y

    # -- housekeeping ---------------------------------------------------------
    def housekeeping(self) -> None:
        """Between steps: a reload to apply, lost neighbours, stalls, drops, a silent plant."""
        if self.done or self.failure or not self.started:
            return
        if self._watcher is not None:
            update = self._watcher.take()
            if update is not None:
                self.apply_update(update)
        now = self.clock.monotonic()
        self.notices.lost(now, self.ended_cleanly)
        self.notices.impostors()
        if self._check_keys(now):
            return
        if self.external:
            waiting = self.lockstep and self.inbox.ready() is not None    # for the plant alone
            failure = self.plant.failure(now, self.done, self.k, self.inbox.last_progress if waiting else None,
                                         self.opts.stall_timeout)
            if failure:
                self.fail(failure)
                return
        if self.lockstep:
            failure = self.inbox.tick(now)
            if failure:
                self.fail(failure)
            return
        for j in self.inbox.tick(now):
            self.port.log("warn", f"neighbour {j} dropped after {self.opts.drop_after:g} s without "
                                  f"liveliness or samples")

    def _check_keys(self, now: float) -> bool:
        """Fail when a neighbour's samples never verify (:meth:`.notices.InputNotices.unverified`); True then."""
        failure = self.notices.unverified(now)
        if failure is not None:
            self.fail(failure)
        return failure is not None

    def watch(self, watcher: "ScenarioWatcher") -> None:
        """Take the scenario reloads ``watcher`` reads, at step boundaries (:meth:`housekeeping`)."""
        self._watcher = watcher

    def close(self) -> None:
        """Release what the agent holds besides its port (the scenario watcher's child)."""
        if self._watcher is not None:
            self._watcher.close()

    def note_foreign(self, name: str) -> None:
        """Node ``name`` publishes on a neighbour's topic (or bundle) and is not that neighbour: a foreign publisher."""
        if len(self.foreign) < MAX_FOREIGN:
            self.foreign.add(name)

    def apply_update(self, update) -> None:
        """A reload's outcome (:class:`~.reload.Update`): new neighbours, or the refusal said in one line."""
        if update.error:
            self.port.log("error", f"scenario update refused, the running scenario stays: {update.error}")
            return
        if update.absent:
            return
        new = [j for j, _ in update.neighbours]
        for j in set(self.nbrs) - set(new):
            self.port.unfollow(j)
            self.inbox.forget(j)
        for j in set(new) - set(self.nbrs):
            self.nb.add(j)
            self.port.follow(j)
        if new != self.nbrs:
            self.port.log("info", f"scenario updated: neighbours {self.nbrs} -> {new}")
        else:
            self.port.log("info", f"scenario reloaded ({update.agents} agents): neighbours unchanged")
        self.model.neighbours = tuple(update.neighbours)
        self.nbrs = new
        self._set_readers()

    def stale(self) -> list[int]:
        """Neighbours this agent has not heard from (or seen alive) for STALE_AFTER_S."""
        now = self.clock.monotonic()
        if not self.lockstep:
            return self.inbox.stale(now, STALE_AFTER_S)
        lost = [j for j in self.nb.lost() if now - self.nb.links[j].lost_since > STALE_AFTER_S]
        waiting = self.inbox.waiting() if self.started and now - self.inbox.last_progress > STALE_AFTER_S else []
        return sorted(set(lost) | set(waiting))

    def report(self) -> Report:
        """The /diagnostics fields of this agent's inputs now."""
        running = not self.done and not self.failure
        silent = self.plant.silent_s(self.clock.monotonic()) if self.external and running else 0.0
        return input_report(self.nb, self.k, self.max_age, self.stale() if running else [],
                            silent if silent > STALE_AFTER_S else None, self.foreign, self.middleware_lost)

    # -- end ------------------------------------------------------------------
    def finish(self, status: str = "done") -> None:
        """The agent is done (or leaves): last row and telemetry, status, diagnostics."""
        if self.external and not self.lockstep and self.plant.last(self.k) is not None:
            if self.record_cadence.on:     # the row and the final telemetry: the same y
                self.port.write_row(agent_row(self.model, self.k, self.k * self.dt, self.state, self.plant.y))
        self.done = True
        self.t_end = self.clock.monotonic()
        self.cpu_end = self.clock.cpu()
        y = self.telemetry(self.k * self.dt)
        # the final state rides on the status too: a flood on the telemetry topic can push the final
        # sample out of the monitor's queue before it is taken, not the latched status as well
        self.port.send_status(status, None if y is None else (self.k, y))
        self.port.ended()

    def fail(self, failure: Failure) -> None:
        """The run cannot go on here: fail, once; a batch's stepper is told (its others cannot step without it)."""
        if self.failure is not None:
            return
        self.fault = failure
        self.failure = failure.headline()
        self.port.report_failure(failure)
        self.port.send_status("failed: " + self.failure)
        if self._stepper is not None:
            self._stepper.failed(self, failure)

    def facts(self, pid: int = 0, wakeups: int = 0, empty_wakeups: int = 0, bundles_sent: int = 0) -> AgentFacts:
        """What this agent tells spawn when it ends (``agent_<id>.json``)."""
        fault, started = self.fault, self.started
        return AgentFacts(
            agent=self.model.id, steps=self.k, done=self.done, failure=self.failure,
            cause=fault.cause if fault else None, culprit=fault.culprit if fault else None,
            run_s=(self.t_end or self.clock.monotonic()) - self.t_start if started else 0.0,
            cpu_s=(self.cpu_end or self.clock.cpu()) - self.cpu_start if started else 0.0,
            pid=pid, step_period_ms=self.periods.summary_ms() if self.periods.n else {},
            wakeups=wakeups, empty_wakeups=empty_wakeups, rejected=dict(self.nb.rejected),
            max_age_steps=self.max_age, age_counts=list(self.ages.counts) if self.periods.n else [],
            left=self.left, lost_injected=self.injected.lost,
            middleware_lost=self.middleware_lost,
            foreign=sorted(self.foreign), impostors=sorted(self.nb.impostors),
            other_runs=sorted(self.nb.other_runs), published=self.publication.published, bundles_sent=bundles_sent)
