"""The agent node: plant, disturbed sensor, observer and lambda/z dynamics of one agent.

Run one or several agents per process::

    python -m passcoord_ros.agent_node --ros-args -p scenario:=config/inventory.yaml -p agent_id:=1
    python -m passcoord_ros.agent_node --ros-args -p scenario:=... -p agent_ids:=[1,2]

Every step goes through :meth:`AgentModel.step`, the function the centralized
simulator calls, so a lockstep run equals the reference to the last bit.

The hot path does not go through an executor (:mod:`.hotpath`): the process
waits on its coupling subscriptions and their liveliness events itself, takes
the serialized messages and steps (``-p executor:=waitset``, the default, chosen
by ``passcoord bench``); in realtime it sleeps to the next step of the run's
shared grid and takes whatever arrived. A ``SingleThreadedExecutor`` serves the
rest (timers, status, parameters) between waits. ``-p executor:=events|single``
hands everything to that executor instead. Lockstep agents that share a
process step as one batch (:mod:`.group`; ``-p batch:=false`` steps them one by
one, neighbours' samples through an in-process queue, ``-p intra_process:=false``
through the middleware too).
"""
from __future__ import annotations

import faulthandler
import gc
import math
import os
import signal
import sys
import time
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path

import numpy as np
import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message, serialize_message
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Float64MultiArray, String

from .core.divergence import first_divergence
from .facts import AgentFacts
from .core.errors import PasscoordError, UsageError
from .core.record import AGENT_COLUMNS, RecordWriter, agent_row
from .core.scenario import Scenario, load_scenario
from .core.files import read_key as load_key
from .middleware import bound_reader_memory
from .node_params import AGENT
from .ros_params import declare_all, process_parameters
from .group import FULL_CHECK_EVERY, GroupStepper
from .sched import use_fifo
from .timing import PeriodHistogram
from .hotpath import CouplingLoop, LocalBus, SelfServed, spin
from .messages import (INPUT_FIELDS, MAX_COUPLING_BYTES, Rejected, coupling_topic, decode_coupling_raw,
                       encode_coupling, encode_coupling_raw, encode_stamped, encode_telemetry,
                       plant_topics, status_topic, telemetry_period, telemetry_topic)
from .protocol import MAX_MAGNITUDE, Failure, LockstepInbox, PlantLink, RealtimeInbox, scenario_run_id
from .qos import coupling_qos, coupling_reader_qos, latched_qos, overridable, telemetry_qos

#: The key of the plant's output among an agent's subscriptions (neighbours are ids >= 1).
PLANT = -1
#: Coupling history when a recorder reads too: this many samples may wait for it.
RECORDED_DEPTH = 4096
#: A neighbour silent (or without liveliness) this long shows STALE on /diagnostics.
STALE_AFTER_S = 2.0
#: A teardown (participant destruction) longer than this is a middleware hang: exit 1 with stacks.
TEARDOWN_LIMIT_S = 30.0
#: An agent whose coupling topic has no reader (its neighbours share its process) still
#: publishes every this many steps, so a late reader finds a recent sample.
IDLE_PUBLISH_EVERY = 16
#: Realtime: a run's start_time may lie at most this far ahead of the clock.
MAX_START_LEAD_S = 3600.0
#: Foreign publishers are looked for on every this many diagnostics rounds (1 s each).
FOREIGN_CHECK_EVERY = 5


@dataclass
class AgentOptions:
    mode: str = "lockstep"                # or "realtime"
    record_dir: Path | None = None
    telemetry_every: int = 5
    record_every: int = 1                 # write every this many steps to the record (and the last)
    speed: float = 1.0                    # realtime: simulated seconds per wall second
    start_timeout: float = 30.0           # neighbours must appear within this
    stall_timeout: float = 30.0           # lockstep: no step for this long is a failure
    drop_after: float = 0.0               # realtime: drop a lost neighbour after this (0: never)
    join: bool = False                    # realtime: take the step from the neighbours (restart/join)
    start_time: float = 0.0               # realtime: wall-clock time of step 0 (0: this agent's own start)
    priority: int = 0                     # realtime: SCHED_FIFO priority of the process (0: normal)
    key: bytes | None = None
    drop_probability: float = 0.0         # test-only: discard this share of incoming coupling
    delay_s: float = 0.0                  # test-only: extra delay of incoming coupling (realtime)
    leave_at: float = 0.0                 # announce "leaving" and stop at this simulated time (0: never)
    watch_scenario: bool = False          # realtime: reload the scenario file when it changes
    seed: int = 0
    run_id: int = 0                       # the run's identity, shared by all its agents
    extra_readers: int = 0                # readers beyond the neighbours the start waits for (a recorder)
    self_served: bool = False             # lockstep: coupling taken by CouplingLoop
    intra_process: bool = True            # lockstep, self-served: co-located neighbours via LocalBus
    batch: bool = True                    # lockstep, self-served: the process's agents step as one batch


class AgentNode(Node):
    """One agent of the network; see the README for its topics."""

    def __init__(self, scn: Scenario, agent_id: int, opts: AgentOptions, bus: LocalBus | None = None,
                 declare: bool = True, group_ids: frozenset[int] = frozenset()) -> None:
        super().__init__(f"agent_{agent_id}", namespace="/" + scn.name)
        if declare:   # its own parameters (ros2 param works); a params file may key them by this node's name
            mine = options_from(declare_all(self, AGENT), scn)
            if mine.mode != opts.mode:
                raise UsageError(f"parameter mode: agent_{agent_id} asks for {mine.mode}, its process runs "
                                 f"{opts.mode} (agents of one process share the mode)")
            opts = replace(mine, self_served=opts.self_served, intra_process=opts.intra_process, batch=opts.batch)
        self.model = scn.agent(agent_id)
        self.opts = opts
        self.state = scn.initial[agent_id].copy()
        self.dt, self.n_steps = scn.dt, scn.steps
        self.k = 0
        self.nbrs = [j for j, _ in self.model.neighbours]
        self.group = None               # the GroupStepper that steps this agent with its process (group.py)
        self.group_ids = group_ids      # neighbours in that group are read from the batch, not the network
        remote = [j for j in self.nbrs if j not in group_ids]
        self.epoch = time.time_ns() // 1000
        self.run_id = opts.run_id
        self.lockstep = opts.mode == "lockstep"
        self.t_created = time.monotonic()
        self.inbox = (LockstepInbox(remote, self.n_steps, opts.stall_timeout, self.t_created) if self.lockstep
                      else RealtimeInbox(self.nbrs, opts.drop_after, opts.speed / scn.dt))
        self.nb = self.inbox.nb
        self.lost_injected = 0
        self.max_age = 0
        self.started = self.done = self.left = False
        self.failure: str | None = None
        self.fault: Failure | None = None
        self._warned_runs: set[int] = set()
        self.t_start = self.t_end = 0.0
        self.cpu_start = self.cpu_end = 0.0
        self.periods = PeriodHistogram()     # realtime: wall time between steps
        self.next_tick = 0.0                 # realtime, self-served: when the next step is due
        self._last_tel = 0.0
        self._tel_period = telemetry_period(len(scn.ids))
        self._rng = np.random.default_rng(opts.seed + agent_id)
        self._group = SelfServed() if opts.self_served else None
        self.bus = bus
        self.entities_version = 0
        # a recorder (spawn --bag) must not lose a sample to a full keep-last history while it catches up
        depth = RECORDED_DEPTH if opts.extra_readers else 8 if opts.mode == "lockstep" else 1
        self.pub = self.create_publisher(Float64MultiArray, coupling_topic(agent_id), coupling_qos(depth),
                                         qos_overriding_options=overridable())
        self.tel_pub = self.create_publisher(Float64MultiArray, telemetry_topic(agent_id), telemetry_qos(),
                                             qos_overriding_options=overridable())
        self.status_pub = self.create_publisher(String, status_topic(agent_id), latched_qos())
        self._depth = depth
        self.subs: dict[int, object] = {}
        self.status_subs: dict[int, object] = {}
        for j in self.nbrs:
            self._subscribe(j)
        self.external = bool(self.model.plant.external)
        self.plant_link = PlantLink(agent_id, self.model.plant.timeout, self.t_created) if self.external else None
        self.y_meas: float | None = None
        if self.external:   # the plant's output joins the coupling samples in the wait set (key PLANT)
            y_topic, u_topic = plant_topics(agent_id, self.model.plant)
            self.u_pub = self.create_publisher(Float64MultiArray, u_topic, coupling_qos(8))
            self.subs[PLANT] = self.create_subscription(
                Float64MultiArray, y_topic, partial(self._on_coupling, PLANT), coupling_reader_qos(self.lockstep),
                raw=True, callback_group=self._group,
                event_callbacks=SubscriptionEventCallbacks(liveliness=self._on_plant_liveliness))
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.create_timer(1.0, self._diagnostics)
        self._delayed: list[tuple[float, int, bytes]] = []
        self._scenario_path = scn.path
        self._scenario_mtime = scn.path.stat().st_mtime if opts.watch_scenario else 0.0
        self.foreign: set[str] = set()
        self._diag_count = 0
        self.record = None
        if opts.record_dir is not None:
            path = opts.record_dir / f"agent_{agent_id}.csv"
            n = 1
            while path.exists():  # a restarted agent keeps what its predecessor wrote
                path = opts.record_dir / f"agent_{agent_id}_r{n}.csv"
                n += 1
            self.record = RecordWriter(path, AGENT_COLUMNS)
        self._status("waiting for neighbours")
        self._barrier = self.create_timer(0.02, self._check_barrier)
        self._ticker = None

    # -- start --------------------------------------------------------------
    def _check_barrier(self) -> None:
        """Start once every neighbour's publisher and subscriber are matched."""
        matched = all(sub.get_publisher_count() > 0 for sub in self.subs.values())
        remote = len([j for j in self.subs if j != PLANT])      # co-located neighbours read through the bus
        heard = self.pub.get_subscription_count() >= remote + self.opts.extra_readers
        if self.external:
            heard = heard and self.u_pub.get_subscription_count() > 0
        if not self.lockstep and self.opts.join:
            heard = heard and all(j in self.inbox.latest for j in self.nbrs)
        if not (matched and heard):
            if time.monotonic() - self.t_created > self.opts.start_timeout:
                missing = [j for j, sub in self.subs.items() if sub.get_publisher_count() == 0]
                if PLANT in missing or (self.external and not self.u_pub.get_subscription_count()):
                    self._fail(Failure("missing", self.model.id, f"its topics did not appear within "
                                       f"{self.opts.start_timeout:g} s", part="plant"))
                    return
                culprit = missing[0] if len(missing) == 1 else None
                self._fail(Failure("missing", culprit, f"neighbours {missing or self.nbrs} did not appear "
                                                       f"within {self.opts.start_timeout:g} s"))
            return
        self._barrier.cancel()
        self.get_logger().debug(f"start barrier passed: neighbours {self.nbrs} matched; run {self.run_id}, "
                                f"epoch {self.epoch}, {self.opts.mode}")
        if self.opts.join and not self.lockstep and self.inbox.latest:
            self.k = max(c.step for c in self.inbox.latest.values())
        period = self.dt / self.opts.speed
        late = 0.0
        grid = not self.lockstep and bool(self.opts.start_time) and not self.opts.join
        if grid:
            # the run's shared grid: step k at start_time + k period, for every agent alike
            late = time.time() - self.opts.start_time
            if late > 0:
                self.k = min(self.n_steps, math.ceil(late / period))
                self.get_logger().warn(f"started {late:.3f} s after the run's start time: joins at step {self.k}")
        self.started = True
        self.t_start = time.monotonic()
        self.cpu_start = time.process_time()
        if self.lockstep:
            self.inbox.last_progress = self.t_start
        self._status("running")
        self._emit()
        if self.lockstep:
            self._advance()
        elif self.opts.self_served:   # the process's loop calls _tick at next_tick (hotpath.spin)
            self.next_tick = self.t_start + (self.k * period - late if grid else 0.0) + period
            if late < 0:
                self.t_start -= late          # run_s counts from step 0, not from the wait for it
        else:
            self._ticker = self.create_timer(self.dt / self.opts.speed, self._tick)

    # -- incoming -------------------------------------------------------------
    def _subscribe(self, j: int) -> None:
        self.entities_version += 1
        if j in self.group_ids:
            return          # stepped in the same batch
        self.status_subs[j] = self.create_subscription(String, status_topic(j), partial(self._on_status, j),
                                                       latched_qos())
        if self.bus is not None and j in self.bus.local:
            self.bus.subscribe(j, self)   # same process: no middleware in between
            return
        self.subs[j] = self.create_subscription(
            Float64MultiArray, coupling_topic(j), partial(self._on_coupling, j),
            coupling_reader_qos(self.lockstep), raw=True, callback_group=self._group,
            qos_overriding_options=overridable(),
            event_callbacks=SubscriptionEventCallbacks(liveliness=partial(self._on_liveliness, j)))

    def _unsubscribe(self, j: int) -> None:
        self.entities_version += 1
        for table in (self.subs, self.status_subs):
            sub = table.pop(j, None)
            if sub is not None:
                self.destroy_subscription(sub)
        self.inbox.forget(j)

    def _on_status(self, j: int, msg: String) -> None:
        link = self.nb.links.get(j)
        if link is None:
            return
        link.status = msg.data[:200]
        if msg.data == "leaving" and not self.lockstep and self.inbox.leaving(j):
            self.get_logger().info(f"neighbour {j} left the network; dropped")

    def _on_plant(self, msg: bytes) -> None:
        try:
            if len(msg) > MAX_COUPLING_BYTES:
                raise Rejected("plant_oversized")
            try:
                values = [float(v) for v in deserialize_message(msg, Float64MultiArray).data]
            except Exception:  # noqa: BLE001 - unusable bytes
                raise Rejected("plant_malformed") from None
            self.plant_link.offer(values, self.k, time.monotonic(), self.lockstep)
        except Rejected as r:
            self.nb.reject(r.reason)
            self.get_logger().debug(f"refused a plant output: {r}", throttle_duration_sec=1.0)
            return
        if self.lockstep and self.started:
            self._advance()

    def _on_plant_liveliness(self, status) -> None:
        self.plant_link.liveliness(status.alive_count, status.alive_count_change, time.monotonic())

    def _on_coupling(self, j: int, msg: bytes, delayed: bool = False) -> None:
        if j == PLANT:
            self._on_plant(msg)
            return
        if not delayed:
            if self.opts.drop_probability and self._rng.random() < self.opts.drop_probability:
                self.lost_injected += 1
                return
            if self.opts.delay_s > 0:
                if len(self._delayed) < 10_000:   # bounded, whatever arrives
                    self._delayed.append((time.monotonic() + self.opts.delay_s, j, msg))
                return
        try:
            sample = decode_coupling_raw(msg, j, self.run_id, self.opts.key)
            if self.inbox.offer(j, sample, time.monotonic(), time.time(), self.opts.key is not None):
                self.get_logger().info(f"neighbour {j} restarted (new epoch)")
        except Rejected as r:
            self.nb.reject(r.reason, r.run)
            self.get_logger().debug(f"refused a sample on agent {j}'s topic: {r}", throttle_duration_sec=1.0)
            if r.run is not None and r.run not in self._warned_runs:
                self._warned_runs.add(r.run)
                self.get_logger().warn(
                    f"another run (run id {r.run}) of {self.get_namespace().strip('/')} is active in ROS "
                    f"domain {self.context.get_domain_id()}; its samples are refused (counted as run)")
            if self.lockstep and self.inbox.failure and not self.failure:
                self._fail(self.inbox.failure)
            return
        if self.lockstep and self.started:
            self._advance()

    def _on_liveliness(self, j: int, status) -> None:
        link = self.nb.links.get(j)
        was_lost = link is not None and link.lost_since is not None
        self.nb.liveliness(j, status.alive_count, status.alive_count_change, time.monotonic())
        if link is None:
            return
        if link.lost_since is not None and not was_lost:
            self.get_logger().warn(f"neighbour {j} lost (no liveliness within the lease)")
        elif was_lost and link.lost_since is None:
            self.get_logger().info(f"neighbour {j} alive again")

    # -- stepping -------------------------------------------------------------
    def _step_with(self, values: dict[int, tuple[float, float]]) -> bool:
        """One step of the model; False (and failed) when the state diverged."""
        c = self.model.coupling(values)
        t = self.k * self.dt
        try:
            if self.external:
                y = self.plant_link.take(self.k) if self.lockstep else self.plant_link.latest
                self.y_meas = y
                u = self.model.control(y, float(self.state[self.model.plant.n_states]))
                self.u_pub.publish(encode_stamped(INPUT_FIELDS, self.k, t, u))
                if self.record and self.k % self.opts.record_every == 0:
                    self.record.write(agent_row(self.model, self.k, t, self.state, y))
                self.state = self.model.controller_step(t, self.state, self.dt, c, y)
            else:
                self.state = self.model.step(t, self.state, self.dt, c)
        except Exception as exc:  # noqa: BLE001 - a user's plant may raise anything: name it, stop cleanly
            self._fail(Failure("crashed", self.model.id, f"its model raised at t = {self.k * self.dt:g}: "
                               f"{type(exc).__name__}: {' '.join(str(exc).split())}"))
            return False
        self.k += 1
        if self._diverged():
            return False
        self._emit()
        return True

    def _diverged(self) -> bool:
        """Check lambda and z every step (neighbours would refuse them), the whole state now and then."""
        nx = self.model.plant.n_states
        lam, z = self.state[nx], self.state[nx + 1]
        if abs(lam) <= MAX_MAGNITUDE and abs(z) <= MAX_MAGNITUDE and self.k % FULL_CHECK_EVERY:
            return False
        found = first_divergence(self.model, self.k, self.k * self.dt, self.state)
        if found is None:
            return False
        self._fail(Failure("diverged", self.model.id, f"at t = {found.t:g} ({found.quantity} = {found.value:g})"))
        return True

    def _advance(self) -> None:
        """Lockstep: take every step whose neighbour data is complete."""
        if self.group is not None:
            self.group.advance()
            return
        inbox = self.inbox
        while (values := inbox.ready()) is not None:
            if self.external and self.plant_link.peek(self.k) is None:
                return      # y_k not in yet: its arrival calls this again
            if not self._step_with(values):
                return
            inbox.stepped(time.monotonic())
        if inbox.failure and not self.failure:
            self._fail(inbox.failure)
        if not self.done and not self.failure and inbox.finished():
            if self.external:
                y = self.plant_link.peek(self.k)
                if y is None:
                    return  # the plant's last output, for the last row
                self.y_meas = y
                if self.record:
                    self.record.write(agent_row(self.model, self.k, self.k * self.dt, self.state, y))
            self._finish()

    def _tick(self) -> None:
        """Realtime: one step with the latest neighbour values, whatever their age."""
        self.periods.tick(time.monotonic())
        if self._delayed:
            now = time.monotonic()
            due = [m for m in self._delayed if m[0] <= now]
            self._delayed = [m for m in self._delayed if m[0] > now]
            for _, j, msg in due:
                self._on_coupling(j, msg, delayed=True)
        if self.opts.leave_at and self.k * self.dt >= self.opts.leave_at:
            self._status("leaving")
            self.left = True
            self._finish(status="leaving")
            return
        if self.k >= self.n_steps:
            self._finish()
            return
        if self.external and self.plant_link.latest is None:
            return          # no output from the plant yet
        values, age = self.inbox.values(self.k)
        self.max_age = max(self.max_age, age)
        self._step_with(values)

    def coupling_sample(self, k: int, t: float, lam: float, z: float) -> bytes | Float64MultiArray:
        """This agent's step-k sample: serialized bytes, or a signed message with a key."""
        if self.opts.key is None:
            return encode_coupling_raw(self.model.id, self.run_id, self.epoch, k, t, lam, z)
        return encode_coupling(self.model.id, self.run_id, self.epoch, k, t, lam, z, self.opts.key)

    def _emit(self) -> None:
        t = self.k * self.dt
        nx = self.model.plant.n_states
        sample = self.coupling_sample(self.k, t, self.state[nx], self.state[nx + 1])
        # nobody reading (all neighbours in this process): keep the history fresh, not every step
        if (self.bus is None or self.opts.key is not None or self.k % IDLE_PUBLISH_EVERY == 0
                or self.k >= self.n_steps or self.pub.get_subscription_count() > 0):
            self.pub.publish(sample)
        if self.bus is not None:
            self.bus.publish(self.model.id, sample if isinstance(sample, bytes) else serialize_message(sample))
        if self.record and not self.external and (self.k % self.opts.record_every == 0 or self.k >= self.n_steps):
            self.record.write(agent_row(self.model, self.k, t, self.state))
        if self.k >= self.n_steps or (self.k % self.opts.telemetry_every == 0
                                      and time.monotonic() - self._last_tel >= self._tel_period):
            self._telemetry(t)

    def _telemetry(self, t: float) -> None:
        if self.external and self.y_meas is None:
            return
        self._last_tel = time.monotonic()
        tel = self.model.telemetry(t, self.state, self.y_meas if self.external else None)
        nx = self.model.plant.n_states
        dropped, lost = self.nb.dropped(), self.nb.lost()
        live = len([j for j in self.nbrs if j not in dropped and j not in lost])
        age = 0 if self.lockstep else self.inbox.values(self.k)[1]
        self.tel_pub.publish(encode_telemetry((
            float(self.model.id), float(self.k), t, tel.y, tel.u, tel.d, tel.d0_hat,
            float(self.state[nx]), float(self.state[nx + 1]), float(age),
            float(sum(self.nb.rejected.values())), float(live))))

    # -- housekeeping ---------------------------------------------------------
    def housekeeping(self) -> None:
        """Called between executor rounds: lost neighbours, stalls, drops."""
        if self.done or self.failure or not self.started:
            return
        now = time.monotonic()
        if self.external:
            failure = self.plant_link.tick(now, self.done, self.k, self.lockstep)
            if (failure is None and self.lockstep and self.inbox.ready() is not None
                    and self.plant_link.peek(self.k) is None
                    and now - self.inbox.last_progress > self.opts.stall_timeout):
                failure = Failure("stalled", self.model.id, f"no output for step {self.k} for "
                                  f"{self.opts.stall_timeout:g} s", part="plant")
            if failure:
                self._fail(failure)
                return
        if self.lockstep:
            failure = self.inbox.tick(now)
            if failure:
                self._fail(failure)
            return
        for j in self.inbox.tick(now):
            self.get_logger().warn(f"neighbour {j} dropped after {self.opts.drop_after:g} s without "
                                   f"liveliness or samples")

    def stale(self) -> list[int]:
        """Neighbours this agent has not heard from (or seen alive) for STALE_AFTER_S."""
        now = time.monotonic()
        if not self.lockstep:
            return self.inbox.stale(now, STALE_AFTER_S)
        lost = [j for j in self.nb.lost() if now - self.nb.links[j].lost_since > STALE_AFTER_S]
        waiting = self.inbox.waiting() if self.started and now - self.inbox.last_progress > STALE_AFTER_S else []
        return sorted(set(lost) | set(waiting))

    def _status(self, text: str) -> None:
        self.status_pub.publish(String(data=text))

    def _finish(self, status: str = "done") -> None:
        if self.external and not self.lockstep and self.record and self.plant_link.latest is not None:
            self.record.write(agent_row(self.model, self.k, self.k * self.dt, self.state, self.plant_link.latest))
        self.done = True
        self.t_end = time.monotonic()
        self.cpu_end = time.process_time()
        if self._ticker is not None:
            self._ticker.cancel()
        self._telemetry(self.k * self.dt)
        self._status(status)
        self._diagnostics()

    def _diagnostics(self) -> None:
        """Per-agent input health on /diagnostics: what was refused, and why."""
        self._diag_count += 1
        if self._diag_count % FOREIGN_CHECK_EVERY == 1 or self.done:  # a graph query per neighbour
            self._check_publishers()
        if self.opts.watch_scenario:
            self._reload_if_changed()
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        nb = self.nb
        bad = sum(nb.rejected.values())
        lost, dropped = nb.lost(), nb.dropped()
        stale = [] if self.done or self.failure else self.stale()
        link = self.plant_link
        plant_silent = (not self.lockstep and link is not None and not self.done and not self.failure
                        and link.heard is not None and time.monotonic() - link.heard > STALE_AFTER_S)
        level = (DiagnosticStatus.STALE if stale or plant_silent else
                 DiagnosticStatus.WARN if bad or lost or self.foreign or nb.impostors else DiagnosticStatus.OK)
        text = (f"{bad} coupling messages rejected" if bad else "inputs clean") + \
            (f"; stale {stale}" if stale else "") + \
            (f"; plant silent {time.monotonic() - link.heard:.1f} s" if plant_silent else "") + \
            (f"; lost {lost}" if lost else "") + \
            (f"; dropped {dropped}" if dropped else "") + \
            (f"; new epochs refused on {sorted(nb.impostors)}" if nb.impostors else "") + \
            (f"; another run active ({len(nb.other_runs)})" if nb.other_runs else "") + \
            (f"; foreign publishers {sorted(self.foreign)}" if self.foreign else "")
        st = DiagnosticStatus(level=level, name=f"{self.get_namespace().strip('/')}/agent_{self.model.id}/inputs",
                              message=text, hardware_id=f"agent_{self.model.id}")
        st.values = [KeyValue(key=f"rejected.{k}", value=str(v)) for k, v in sorted(nb.rejected.items())]
        st.values += [KeyValue(key="rejected", value=str(bad)), KeyValue(key="step", value=str(self.k)),
                      KeyValue(key="max_age_steps", value=str(self.max_age)),
                      KeyValue(key="stale", value=",".join(map(str, stale))),
                      KeyValue(key="lost", value=",".join(map(str, lost))),
                      KeyValue(key="dropped", value=",".join(map(str, dropped))),
                      KeyValue(key="impostors", value=",".join(map(str, sorted(nb.impostors)))),
                      KeyValue(key="foreign_publishers", value=",".join(sorted(self.foreign)))]
        arr.status.append(st)
        self.diag_pub.publish(arr)

    def _check_publishers(self) -> None:
        """Note publishers on a neighbour's coupling topic that are not that neighbour's node."""
        ns = self.get_namespace().rstrip("/")
        for j in self.nbrs:
            for info in self.get_publishers_info_by_topic(f"{ns}/{coupling_topic(j)}"):
                if info.node_name != f"agent_{j}" and len(self.foreign) < 64:   # bounded, whatever joins
                    self.foreign.add(f"{info.node_namespace.rstrip('/')}/{info.node_name}")

    def _reload_if_changed(self) -> None:
        """Realtime joins and leaves: pick up neighbours added to or removed from the scenario."""
        try:
            mtime = self._scenario_path.stat().st_mtime
            if mtime == self._scenario_mtime:
                return
            self._scenario_mtime = mtime
            scn = load_scenario(self._scenario_path)
        except (OSError, PasscoordError) as exc:
            self.get_logger().error(f"scenario update ignored: {exc}")
            return
        if self.model.id not in scn.ids:
            return
        new = scn.agent(self.model.id)
        new_nbrs = [j for j, _ in new.neighbours]
        for j in set(self.nbrs) - set(new_nbrs):
            self._unsubscribe(j)
        for j in set(new_nbrs) - set(self.nbrs):
            self.nb.add(j)
            self._subscribe(j)
        if new_nbrs != self.nbrs:
            self.get_logger().info(f"scenario updated: neighbours {self.nbrs} -> {new_nbrs}")
        self.model.neighbours = new.neighbours
        self.nbrs = new_nbrs

    def _fail(self, failure: Failure) -> None:
        if self.group is not None and not self.group.stopped:
            self.group._stop(self, failure)    # its process neighbours cannot step without it
            return
        if self.failure is None:
            self.fault = failure
            self.failure = failure.headline()
            self.get_logger().error(self.failure)
            self._status("failed: " + self.failure)

    def close(self, linger: float = 2.0, loop: CouplingLoop | None = None) -> None:
        """Flush the record, let reliable messages be acknowledged, write the run facts."""
        if self.record:
            self.record.close()
        try:
            for pub in (self.pub, self.status_pub):
                pub.wait_for_all_acked(rclpy.duration.Duration(seconds=linger))
        except Exception:  # noqa: BLE001 - the context may already be shut down
            pass
        if self.opts.record_dir is not None:
            fault = self.fault
            AgentFacts(
                agent=self.model.id, steps=self.k, done=self.done, failure=self.failure,
                cause=fault.cause if fault else None, culprit=fault.culprit if fault else None,
                run_s=(self.t_end or time.monotonic()) - self.t_start if self.started else 0.0,
                cpu_s=(self.cpu_end or time.process_time()) - self.cpu_start if self.started else 0.0,
                pid=os.getpid(), step_period_ms=self.periods.summary_ms() if self.periods.n else {},
                wakeups=loop.wakeups if loop else 0, empty_wakeups=loop.empty_wakeups if loop else 0,
                rejected=dict(self.nb.rejected), max_age_steps=self.max_age, left=self.left,
                lost_injected=self.lost_injected, foreign=sorted(self.foreign),
                impostors=sorted(self.nb.impostors), other_runs=sorted(self.nb.other_runs),
            ).write(self.opts.record_dir)


def options_from(p: dict, scn: Scenario) -> AgentOptions:
    """An agent's options from its checked parameter values (:data:`node_params.AGENT`)."""
    lead = p["start_time"] - time.time()
    if lead > MAX_START_LEAD_S:   # a step grid that far off would hold the agent without a word
        raise UsageError(f"parameter start_time: {lead:.0f} s ahead of this host's clock "
                         f"(at most {MAX_START_LEAD_S:g} s)")
    return AgentOptions(
        mode=p["mode"], record_dir=Path(p["record_dir"]) if p["record_dir"] else None,
        telemetry_every=p["telemetry_every"] or max(1, round(0.05 / scn.dt)), record_every=p["record_every"],
        speed=p["speed"], start_timeout=p["start_timeout"], stall_timeout=p["stall_timeout"],
        drop_after=p["drop_after"], join=p["join"], start_time=p["start_time"], priority=p["priority"],
        key=load_key(p["auth_key_file"]) if p["auth_key_file"] else None,
        drop_probability=p["drop_probability"], delay_s=p["delay_s"], leave_at=p["leave_at"],
        watch_scenario=p["watch_scenario"], seed=scn.seed, extra_readers=p["extra_readers"],
        run_id=p["run_id"] if p["run_id"] >= 0 else scenario_run_id(scn.name))


def _read_parameters() -> tuple[Scenario, list[int], AgentOptions, str]:
    """The process's parameters (``-p`` and ``/**`` sections): which agents, which scenario."""
    p, scn = process_parameters("passcoord_agent_process", AGENT)
    ids = [v for v in p["agent_ids"] if v] or ([p["agent_id"]] if p["agent_id"] else [])
    if not ids:
        raise PasscoordError("parameter agent_id (or agent_ids) is required")
    for agent_id in ids:
        if agent_id not in scn.ids:
            raise PasscoordError(f"parameter agent_id: {agent_id} is not in {scn.path.name} "
                                 f"(agents: {list(scn.ids)})")
    opts = options_from(p, scn)
    executor = p["executor"]
    opts.self_served = executor == "waitset"
    opts.intra_process = p["intra_process"]
    opts.batch = p["batch"]
    return scn, ids, opts, executor


def main(args: list[str] | None = None) -> int:
    bound_reader_memory()
    rclpy.init(args=args)
    nodes: list[AgentNode] = []
    loop = None
    code = 0
    try:
        scn, ids, opts, executor_kind = _read_parameters()
        if opts.priority and opts.mode == "realtime":
            why = use_fifo(opts.priority)
            if why:
                print(f"warning: {why}; running with the normal scheduler", file=sys.stderr)
        batched = (opts.mode == "lockstep" and opts.self_served and opts.batch and len(ids) > 1
                   and not any(scn.agent(i).plant.external for i in ids))   # realtime agents keep their clocks
        bus = (LocalBus(ids) if opts.self_served and opts.intra_process and len(ids) > 1 and not batched
               else None)
        group_ids = frozenset(ids) if batched else frozenset()
        nodes = [AgentNode(scn, agent_id, opts, bus, group_ids=group_ids) for agent_id in ids]
        group = GroupStepper(nodes) if batched else None
        use_events = executor_kind == "events"
        executor = EventsExecutor() if use_events else SingleThreadedExecutor()
        for n in nodes:
            executor.add_node(n)
        loop = CouplingLoop(nodes, executor.context, bus) if opts.self_served else None
        gc.freeze()   # what start-up built is never garbage: full collections skip it (no long pauses)
        spin(nodes, executor, loop, group)
        failed = [n for n in nodes if n.failure]
        for n in failed:
            print(f"error: agent {n.model.id}: {n.failure}", file=sys.stderr)
        if failed:
            time.sleep(0.5)   # the failure is on /rosout too: let it get there before the node goes
        code = 3 if failed else 0
    except PasscoordError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 3
    except Exception:  # noqa: BLE001 - a signal shut the context down under a wait: that is a stop, not a crash
        if rclpy.ok():
            raise
        print("error: stopped by a signal", file=sys.stderr)
        code = 3
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not abort the teardown
        if loop is not None:
            loop.close()
        # Fast DDS can livelock in destroy_participant (holding the GIL); results are on disk by now
        faulthandler.dump_traceback_later(TEARDOWN_LIMIT_S, exit=True)
        for n in nodes:
            n.close(linger=2.0 if n.done else 0.0, loop=loop)
            n.destroy_node()
        rclpy.try_shutdown()
        faulthandler.cancel_dump_traceback_later()
    return code


if __name__ == "__main__":
    sys.exit(main())
