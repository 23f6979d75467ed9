"""The agent node: plant, disturbed sensor, observer and lambda/z dynamics of one agent.

Run one or several agents per process::

    python -m passcoord_ros.agent_node --ros-args -p scenario:=config/inventory.yaml -p agent_id:=1
    python -m passcoord_ros.agent_node --ros-args -p scenario:=... -p agent_ids:=[1,2]

Every step goes through :meth:`AgentModel.step`, the function the centralized
simulator calls, so a lockstep run equals the reference to the last bit.

Lockstep's hot path does not go through an executor (:mod:`.hotpath`): the
process waits on its coupling subscriptions itself, takes the serialized
messages and steps (``-p executor:=waitset``, the default, chosen by
``passcoord bench``); a ``SingleThreadedExecutor`` serves the rest (timers,
status, liveliness events) between waits. ``-p executor:=events|single``
hands everything to that executor instead. Neighbours in the same process
get each other's samples directly (``-p intra_process:=false`` sends them
through the middleware too).
"""
from __future__ import annotations

import faulthandler
import json
import signal
import sys
import time
from collections import Counter
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.serialization import serialize_message
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Float64MultiArray, String

from .core.errors import PasscoordError
from .core.record import AGENT_COLUMNS, RecordWriter, agent_row
from .core.scenario import Scenario, load_scenario
from .hotpath import CouplingLoop, LocalBus, SelfServed, spin
from .messages import (Coupling, Rejected, coupling_topic, decode_coupling_raw, encode_coupling,
                       encode_coupling_raw, encode_telemetry, load_key, status_topic, telemetry_period,
                       telemetry_topic)
from .qos import coupling_qos, coupling_reader_qos, latched_qos, telemetry_qos

#: A lost neighbour gets this long to come back before it counts: its last data may be in
#: flight, and a CPU-starved (not dead) process can miss its lease for a moment.
LOST_GRACE_S = 2.0
EXECUTORS = ("waitset", "events", "single")
#: A teardown (participant destruction) longer than this is a middleware hang: exit 1 with stacks.
TEARDOWN_LIMIT_S = 30.0
#: An agent whose coupling topic has no reader (its neighbours share its process) still
#: publishes every this many steps, so a late reader finds a recent sample.
IDLE_PUBLISH_EVERY = 16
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
    key: bytes | None = None
    drop_probability: float = 0.0         # test-only: discard this share of incoming coupling
    delay_s: float = 0.0                  # test-only: extra delay of incoming coupling (realtime)
    leave_at: float = 0.0                 # announce "leaving" and stop at this simulated time (0: never)
    watch_scenario: bool = False          # realtime: reload the scenario file when it changes
    seed: int = 0
    self_served: bool = False             # lockstep: coupling taken by CouplingLoop
    intra_process: bool = True            # lockstep, self-served: co-located neighbours via LocalBus


class AgentNode(Node):
    """One agent of the network; see the README for its topics."""

    def __init__(self, scn: Scenario, agent_id: int, opts: AgentOptions, bus: LocalBus | None = None) -> None:
        # no parameter services: an agent reads its parameters once, at start (12 fewer endpoints)
        super().__init__(f"agent_{agent_id}", namespace="/" + scn.name, start_parameter_services=False)
        self.model = scn.agent(agent_id)
        self.opts = opts
        self.state = scn.initial[agent_id].copy()
        self.dt, self.n_steps = scn.dt, scn.steps
        self.k = 0
        self.nbrs = [j for j, _ in self.model.neighbours]
        self.epoch = time.time_ns() // 1000
        self.inbox: dict[int, dict[int, tuple[float, float]]] = {}
        self.latest: dict[int, Coupling] = {}
        self.epochs: dict[int, int] = {}
        self.lost: dict[int, float] = {}
        self.heard: dict[int, float] = {}
        self.nbr_status: dict[int, str] = {}
        self.dropped: set[int] = set()
        self.rejected: Counter[str] = Counter()
        self.lost_injected = 0
        self.max_age = 0
        self.started = self.done = self.left = False
        self.failure: str | None = None
        self.t_created = time.monotonic()
        self.t_start = self.t_end = 0.0
        self.last_progress = time.monotonic()
        self._last_tel = 0.0
        self._tel_period = telemetry_period(len(scn.ids))
        self._rng = np.random.default_rng(opts.seed + agent_id)
        self._group = SelfServed() if opts.self_served else None
        self.bus = bus
        self.entities_version = 0
        depth = 8 if opts.mode == "lockstep" else 1
        self.pub = self.create_publisher(Float64MultiArray, coupling_topic(agent_id), coupling_qos(depth))
        self.tel_pub = self.create_publisher(Float64MultiArray, telemetry_topic(agent_id), telemetry_qos())
        self.status_pub = self.create_publisher(String, status_topic(agent_id), latched_qos())
        self._depth = depth
        self.subs: dict[int, object] = {}
        self.status_subs: dict[int, object] = {}
        for j in self.nbrs:
            self._subscribe(j)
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
        heard = self.pub.get_subscription_count() >= len(self.subs)
        if self.opts.mode == "realtime" and self.opts.join:
            heard = heard and all(j in self.latest for j in self.nbrs)
        if not (matched and heard):
            if time.monotonic() - self.t_created > self.opts.start_timeout:
                missing = [j for j, sub in self.subs.items() if sub.get_publisher_count() == 0]
                self._fail(f"neighbours {missing or self.nbrs} did not appear within "
                           f"{self.opts.start_timeout:g} s")
            return
        self._barrier.cancel()
        if self.opts.join and self.latest:
            self.k = max(c.step for c in self.latest.values())
        self.started = True
        self.t_start = self.last_progress = time.monotonic()
        self._status("running")
        self._emit()
        if self.opts.mode == "realtime":
            self._ticker = self.create_timer(self.dt / self.opts.speed, self._tick)
        else:
            self._advance()

    # -- incoming -------------------------------------------------------------
    def _subscribe(self, j: int) -> None:
        self.entities_version += 1
        self.status_subs[j] = self.create_subscription(String, status_topic(j), partial(self._on_status, j),
                                                       latched_qos())
        if self.bus is not None and j in self.bus.local:
            self.bus.subscribe(j, self)   # same process: no middleware in between
            return
        self.subs[j] = self.create_subscription(
            Float64MultiArray, coupling_topic(j), partial(self._on_coupling, j),
            coupling_reader_qos(self.opts.mode == "lockstep"), raw=True, callback_group=self._group,
            event_callbacks=SubscriptionEventCallbacks(liveliness=partial(self._on_liveliness, j)))

    def _unsubscribe(self, j: int) -> None:
        self.entities_version += 1
        for table in (self.subs, self.status_subs):
            sub = table.pop(j, None)
            if sub is not None:
                self.destroy_subscription(sub)
        self.latest.pop(j, None)
        self.lost.pop(j, None)
        self.heard.pop(j, None)
        self.dropped.discard(j)

    def _on_status(self, j: int, msg: String) -> None:
        self.nbr_status[j] = msg.data
        if msg.data == "leaving" and j not in self.dropped:
            self.dropped.add(j)
            self.get_logger().info(f"neighbour {j} left the network; dropped")

    def _on_coupling(self, j: int, msg: bytes, delayed: bool = False) -> None:
        if not delayed:
            if self.opts.drop_probability and self._rng.random() < self.opts.drop_probability:
                self.lost_injected += 1
                return
            if self.opts.delay_s > 0:
                self._delayed.append((time.monotonic() + self.opts.delay_s, j, msg))
                return
        try:
            c = decode_coupling_raw(msg, j, self.opts.key)
            self._accept(j, c)
        except Rejected as r:
            self.rejected[r.reason] += 1
            return
        if self.opts.mode == "lockstep" and self.started:
            self._advance()

    def _accept(self, j: int, c: Coupling) -> None:
        """Admit a decoded message or raise :class:`Rejected`; only then may state change."""
        known = self.epochs.get(j)
        if known is not None and c.epoch < known:
            raise Rejected("stale_epoch")
        if known is not None and c.epoch > known:
            if self.opts.mode == "lockstep":
                raise Rejected("restarted", f"agent {j} restarted; lockstep cannot absorb it")
            self.get_logger().info(f"neighbour {j} restarted (new epoch)")
            self.latest.pop(j, None)
        self.epochs[j] = c.epoch
        self.heard[j] = time.monotonic()
        if j in self.lost:
            del self.lost[j]
        if j in self.dropped:
            self.dropped.discard(j)
            self.get_logger().info(f"neighbour {j} is back")
        if self.opts.mode == "lockstep":
            if c.step < self.k:
                raise Rejected("stale")
            if c.step > self.k + 1:
                raise Rejected("future")
            slot = self.inbox.setdefault(c.step, {})
            if j in slot:
                raise Rejected("duplicate")
            slot[j] = (c.lam, c.z)
        else:
            prev = self.latest.get(j)
            if prev is not None and c.step <= prev.step:
                raise Rejected("stale" if c.step < prev.step else "duplicate")
            self.latest[j] = c

    def _on_liveliness(self, j: int, status) -> None:
        if status.alive_count == 0 and status.alive_count_change < 0:
            self.lost.setdefault(j, time.monotonic())
            self.get_logger().warn(f"neighbour {j} lost (no liveliness within the lease)")
        elif status.alive_count > 0 and j in self.lost:
            del self.lost[j]   # a starved process missed its lease and is back
            self.get_logger().info(f"neighbour {j} alive again")

    # -- stepping -------------------------------------------------------------
    def _step_with(self, values: dict[int, tuple[float, float]]) -> None:
        c = self.model.coupling(values)
        self.state = self.model.step(self.k * self.dt, self.state, self.dt, c)
        self.k += 1
        self.last_progress = time.monotonic()
        self._emit()

    def _advance(self) -> None:
        """Lockstep: take every step whose neighbour data is complete."""
        need = len(self.nbrs)
        while self.k < self.n_steps and not self.failure:
            slot = self.inbox.get(self.k)
            if slot is None and need:
                return
            if need and len(slot) < need:
                return
            self.inbox.pop(self.k, None)
            self._step_with(slot or {})
        if self.k >= self.n_steps and not self.done:
            final = self.inbox.get(self.n_steps, {})
            if len(final) == need:
                self._finish()

    def _tick(self) -> None:
        """Realtime: one step with the latest neighbour values, whatever their age."""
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
        values = {j: (c.lam, c.z) for j, c in self.latest.items() if j not in self.dropped}
        if values:
            self.max_age = max(self.max_age, max(self.k - c.step for j, c in self.latest.items()
                                                 if j not in self.dropped))
        self._step_with(values)

    def _emit(self) -> None:
        t = self.k * self.dt
        nx = self.model.plant.n_states
        lam, z = self.state[nx], self.state[nx + 1]
        if self.opts.key is None:
            data = encode_coupling_raw(self.model.id, self.epoch, self.k, t, lam, z)
            # nobody reading (all neighbours in this process): keep the history fresh, not every step
            if (self.bus is None or self.k % IDLE_PUBLISH_EVERY == 0 or self.k >= self.n_steps
                    or self.pub.get_subscription_count() > 0):
                self.pub.publish(data)
        else:
            msg = encode_coupling(self.model.id, self.epoch, self.k, t, lam, z, self.opts.key)
            self.pub.publish(msg)
            data = serialize_message(msg) if self.bus is not None else b""
        if self.bus is not None:
            self.bus.publish(self.model.id, data)
        if self.record and (self.k % self.opts.record_every == 0 or self.k >= self.n_steps):
            self.record.write(agent_row(self.model, self.k, t, self.state))
        if self.k >= self.n_steps or (self.k % self.opts.telemetry_every == 0
                                      and time.monotonic() - self._last_tel >= self._tel_period):
            self._telemetry(t)

    def _telemetry(self, t: float) -> None:
        self._last_tel = time.monotonic()
        tel = self.model.telemetry(t, self.state)
        nx = self.model.plant.n_states
        live = len([j for j in self.nbrs if j not in self.dropped and j not in self.lost])
        age = max((self.k - c.step for c in self.latest.values()), default=0) if self.latest else 0
        self.tel_pub.publish(encode_telemetry((
            float(self.model.id), float(self.k), t, tel.y, tel.u, tel.d, tel.d0_hat,
            float(self.state[nx]), float(self.state[nx + 1]), float(age),
            float(sum(self.rejected.values())), float(live))))

    # -- housekeeping ---------------------------------------------------------
    def housekeeping(self) -> None:
        """Called between executor rounds: lost neighbours, stalls."""
        if self.done or self.failure or not self.started:
            return
        now = time.monotonic()
        for j, since in list(self.lost.items()):
            if now - since < LOST_GRACE_S or j not in self.heard:
                continue   # one that never spoke is the start and stall timeouts' business
            if self.opts.mode == "lockstep":
                if j not in self.inbox.get(self.n_steps, {}):  # its last step never came
                    self._fail(f"neighbour {j} lost at step {self.k} (liveliness lease expired)")
                    return
            elif (self.opts.drop_after and now - since >= self.opts.drop_after and j not in self.dropped
                  and self.nbr_status.get(j) != "done"):  # a finished neighbour's last values stand
                self.dropped.add(j)
                self.get_logger().warn(f"neighbour {j} dropped after {self.opts.drop_after:g} s without liveliness")
        if self.opts.mode == "realtime" and self.opts.drop_after:
            for j, when in self.heard.items():
                if (j not in self.dropped and now - when > self.opts.drop_after
                        and self.nbr_status.get(j) != "done"):
                    self.dropped.add(j)
                    self.get_logger().warn(f"neighbour {j} dropped: silent for {now - when:.1f} s")
        if self.opts.mode == "lockstep" and now - self.last_progress > self.opts.stall_timeout:
            waiting = [j for j in self.nbrs if j not in self.inbox.get(self.k, {})]
            self._fail(f"stalled at step {self.k} for {self.opts.stall_timeout:g} s waiting for {waiting}")

    def _status(self, text: str) -> None:
        self.status_pub.publish(String(data=text))

    def _finish(self, status: str = "done") -> None:
        self.done = True
        self.t_end = time.monotonic()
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
        bad = sum(self.rejected.values())
        level = DiagnosticStatus.WARN if bad or self.lost or self.foreign else DiagnosticStatus.OK
        text = (f"{bad} coupling messages rejected" if bad else "inputs clean") + \
            (f"; lost {sorted(self.lost)}" if self.lost else "") + \
            (f"; dropped {sorted(self.dropped)}" if self.dropped else "") + \
            (f"; foreign publishers {sorted(self.foreign)}" if self.foreign else "")
        st = DiagnosticStatus(level=level, name=f"{self.get_namespace().strip('/')}/agent_{self.model.id}/inputs",
                              message=text, hardware_id=f"agent_{self.model.id}")
        st.values = [KeyValue(key=f"rejected.{k}", value=str(v)) for k, v in sorted(self.rejected.items())]
        st.values += [KeyValue(key="rejected", value=str(bad)), KeyValue(key="step", value=str(self.k)),
                      KeyValue(key="max_age_steps", value=str(self.max_age)),
                      KeyValue(key="lost", value=",".join(map(str, sorted(self.lost)))),
                      KeyValue(key="dropped", value=",".join(map(str, sorted(self.dropped)))),
                      KeyValue(key="foreign_publishers", value=",".join(sorted(self.foreign)))]
        arr.status.append(st)
        self.diag_pub.publish(arr)

    def _check_publishers(self) -> None:
        """Note publishers on a neighbour's coupling topic that are not that neighbour's node."""
        ns = self.get_namespace().rstrip("/")
        for j in self.nbrs:
            for info in self.get_publishers_info_by_topic(f"{ns}/{coupling_topic(j)}"):
                if info.node_name != f"agent_{j}":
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
            self._subscribe(j)
        if new_nbrs != self.nbrs:
            self.get_logger().info(f"scenario updated: neighbours {self.nbrs} -> {new_nbrs}")
        self.model.neighbours = new.neighbours
        self.nbrs = new_nbrs

    def _fail(self, reason: str) -> None:
        if self.failure is None:
            self.failure = reason
            self.get_logger().error(reason)
            self._status("failed: " + reason)

    def close(self, linger: float = 2.0) -> None:
        """Flush the record, let reliable messages be acknowledged, write the run facts."""
        if self.record:
            self.record.close()
        try:
            for pub in (self.pub, self.status_pub):
                pub.wait_for_all_acked(rclpy.duration.Duration(seconds=linger))
        except Exception:  # noqa: BLE001 - the context may already be shut down
            pass
        if self.opts.record_dir is not None:
            facts = {"agent": self.model.id, "steps": self.k, "done": self.done, "failure": self.failure,
                     "run_s": (self.t_end or time.monotonic()) - self.t_start if self.started else 0.0,
                     "rejected": dict(self.rejected), "max_age_steps": self.max_age,
                     "left": self.left, "lost_injected": self.lost_injected, "foreign": sorted(self.foreign)}
            (self.opts.record_dir / f"agent_{self.model.id}.json").write_text(json.dumps(facts))


def _read_parameters() -> tuple[Scenario, list[int], AgentOptions, str]:
    """Parameters come from ``--ros-args -p``; a throwaway node reads them."""
    reader = Node("passcoord_agent_params", automatically_declare_parameters_from_overrides=True)
    try:
        p = {name: param.value for name, param in reader.get_parameters_by_prefix("").items()}
    finally:
        reader.destroy_node()
    if "scenario" not in p:
        raise PasscoordError("parameter scenario is required (-p scenario:=FILE)")
    scn = load_scenario(p["scenario"])
    t_final = float(p.get("t_final", 0.0) or 0.0)
    scn = scn.with_t_final(t_final if t_final > 0 else None)
    ids = p.get("agent_ids") or ([p["agent_id"]] if "agent_id" in p else None)
    if not ids:
        raise PasscoordError("parameter agent_id (or agent_ids) is required")
    ids = [int(v) for v in ids]
    for agent_id in ids:
        if agent_id not in scn.ids:
            raise PasscoordError(f"agent_id {agent_id} is not in {scn.path.name} (agents: {list(scn.ids)})")
    mode = str(p.get("mode", "lockstep"))
    if mode not in ("lockstep", "realtime"):
        raise PasscoordError(f"parameter mode must be lockstep or realtime (got {mode!r})")
    record_dir = Path(p["record_dir"]) if p.get("record_dir") else None
    key = load_key(p["auth_key_file"]) if p.get("auth_key_file") else None
    opts = AgentOptions(
        mode=mode, record_dir=record_dir,
        telemetry_every=int(p.get("telemetry_every", 0) or max(1, round(0.05 / scn.dt))),
        record_every=max(1, int(p.get("record_every", 1))),
        speed=float(p.get("speed", 1.0)), start_timeout=float(p.get("start_timeout", 30.0)),
        stall_timeout=float(p.get("stall_timeout", 30.0)), drop_after=float(p.get("drop_after", 0.0)),
        join=bool(p.get("join", False)), key=key, drop_probability=float(p.get("drop_probability", 0.0)),
        delay_s=float(p.get("delay_s", 0.0)), leave_at=float(p.get("leave_at", 0.0)),
        watch_scenario=bool(p.get("watch_scenario", False)), seed=scn.seed)
    executor = str(p.get("executor", "waitset"))
    if executor not in EXECUTORS:
        raise PasscoordError(f"parameter executor must be one of {', '.join(EXECUTORS)} (got {executor!r})")
    opts.self_served = executor == "waitset" and mode == "lockstep"
    opts.intra_process = bool(p.get("intra_process", True))
    return scn, ids, opts, executor


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    nodes: list[AgentNode] = []
    loop = None
    code = 0
    try:
        scn, ids, opts, executor_kind = _read_parameters()
        bus = LocalBus(ids) if opts.self_served and opts.intra_process and len(ids) > 1 else None
        nodes = [AgentNode(scn, agent_id, opts, bus) for agent_id in ids]
        # realtime is paced by the clock, not the middleware: the default there stays the events executor
        use_events = executor_kind == "events" or (executor_kind == "waitset" and not opts.self_served)
        executor = EventsExecutor() if use_events else SingleThreadedExecutor()
        for n in nodes:
            executor.add_node(n)
        loop = CouplingLoop(nodes, executor.context, bus) if opts.self_served else None
        spin(nodes, executor, loop)
        failed = [n for n in nodes if n.failure]
        for n in failed:
            print(f"error: agent {n.model.id}: {n.failure}", file=sys.stderr)
        code = 3 if failed else 0
    except PasscoordError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 3
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not abort the teardown
        if loop is not None:
            loop.close()
        # Fast DDS can livelock in destroy_participant (holding the GIL); results are on disk by now
        faulthandler.dump_traceback_later(TEARDOWN_LIMIT_S, exit=True)
        for n in nodes:
            n.close(linger=2.0 if n.done else 0.0)
            n.destroy_node()
        rclpy.try_shutdown()
        faulthandler.cancel_dump_traceback_later()
    return code


if __name__ == "__main__":
    sys.exit(main())
