"""The agent node: one agent of the network on ROS 2 (its rules are :mod:`passcoord_ros.agent`'s).

Run one or several agents per process::

    python -m passcoord_ros.agent_node --ros-args -p scenario:=config/inventory.yaml -p agent_id:=1
    python -m passcoord_ros.agent_node --ros-args -p scenario:=... -p agent_ids:=[1,2]

:class:`AgentNode` creates the agent's topics and turns their callbacks into calls on its
:class:`~passcoord_ros.agent.AgentRuntime`, for which it is the port (publish, record,
telemetry, status, log). The hot path does not go through an executor (:mod:`.hotpath`,
``-p executor:=waitset``, the default): the process waits on its coupling subscriptions and
their events itself and takes the serialized messages; in realtime it sleeps to the next
step of the run's grid. A ``SingleThreadedExecutor`` serves the rest between waits
(``-p executor:=events|single`` hands everything to one). Lockstep agents that share a
process step as one batch (:mod:`.group`; ``-p batch:=false`` one by one through an
in-process queue, ``-p intra_process:=false`` through the middleware too).
"""
from __future__ import annotations

import faulthandler
import gc
import os
import signal
import sys
import time
from dataclasses import replace
from functools import partial
from types import SimpleNamespace

import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Float64MultiArray, String

from .agent import PLANT, AgentOptions, AgentRuntime, Matching, options_from  # noqa: F401 - AgentOptions: API
from .agent.constants import FOREIGN_CHECK_EVERY, RECORDED_DEPTH
from .agent.reload import ScenarioWatcher
from .agent.runtime import record_path
from .core.errors import PasscoordError, UsageError
from .core.record import AGENT_COLUMNS, RecordWriter
from .core.scenario import Scenario
from .group import GroupStepper
from .hotpath import CouplingLoop, LocalBus, SelfServed, spin
from .messages import (INPUT_FIELDS, MAX_COUPLING_BYTES, PLANT_FIELDS, Rejected, check_stamped, coupling_topic,
                       decode_coupling_raw, decode_status, encode_coupling_raw, encode_stamped, encode_status,
                       encode_telemetry, plant_topics, status_topic, telemetry_period, telemetry_topic)
from .middleware import bound_reader_memory
from .node_params import AGENT
from .qos import coupling_qos, coupling_reader_qos, latched_qos, overridable, telemetry_qos
from .ros_params import declare_all, process_parameters
from .sched import use_fifo

#: A teardown (participant destruction) longer than this is a middleware hang: exit 1 with stacks.
TEARDOWN_LIMIT_S = 30.0


class Stopped(Exception):
    """SIGTERM: stop as Ctrl-C does (records kept, exit 3), without a traceback."""


class AgentNode(Node):
    """One agent of the network: its ROS entities, and the port of its :class:`AgentRuntime`."""

    def __init__(self, scn: Scenario, agent_id: int, opts: AgentOptions, bus: LocalBus | None = None,
                 declare: bool = True, group_ids: frozenset[int] = frozenset()) -> None:
        super().__init__(f"agent_{agent_id}", namespace="/" + scn.name)
        if declare:   # its own parameters (ros2 param works); a params file may key them by this node's name
            mine = options_from(declare_all(self, AGENT), scn)
            if mine.mode != opts.mode:
                raise UsageError(f"parameter mode: agent_{agent_id} asks for {mine.mode}, its process runs "
                                 f"{opts.mode} (agents of one process share the mode)")
            opts = replace(mine, self_served=opts.self_served, intra_process=opts.intra_process, batch=opts.batch)
        self.opts, self.bus, self.group_ids = opts, bus, group_ids
        self.model_id = agent_id
        self.subs: dict[int, object] = {}
        self.status_subs: dict[int, object] = {}
        self.entities_version = 0
        self._group = SelfServed() if opts.self_served else None
        self._ticker = None
        self._diag_count = 0
        self._plant_incarnation = 0
        # a recorder (spawn --bag) must not lose a sample to a full keep-last history while it catches up
        depth = RECORDED_DEPTH if opts.extra_readers else 8 if opts.lockstep else 1
        self.pub = self.create_publisher(Float64MultiArray, coupling_topic(agent_id), coupling_qos(depth),
                                         qos_overriding_options=overridable())
        self.tel_pub = self.create_publisher(Float64MultiArray, telemetry_topic(agent_id), telemetry_qos(),
                                             qos_overriding_options=overridable())
        self.status_pub = self.create_publisher(String, status_topic(agent_id), latched_qos())
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.record = (RecordWriter(record_path(opts.record_dir, agent_id), AGENT_COLUMNS)
                       if opts.record_dir is not None else None)
        model = scn.agent(agent_id)
        if model.plant.external:
            y_topic, u_topic = plant_topics(agent_id, model.plant)
            self.u_pub = self.create_publisher(Float64MultiArray, u_topic, coupling_qos(8))
        self.epoch = time.time_ns() // 1000     # this incarnation: its messages name it from the first
        self.rt = rt = AgentRuntime(
            model, scn.initial[agent_id].copy(), scn.dt, scn.steps, opts, self, epoch=self.epoch,
            local=frozenset(bus.local) if bus is not None else group_ids, batched=group_ids,
            tel_period=telemetry_period(len(scn.ids)), recording=self.record is not None,
            where=f"{scn.name} in ROS domain {self.context.get_domain_id()}")
        self.model, self.on_coupling = model, rt.on_coupling
        for j in rt.nbrs:
            self.follow(j)
        if rt.external:   # the plant's output joins the coupling samples in the wait set (key PLANT)
            self.subs[PLANT] = self.create_subscription(
                Float64MultiArray, y_topic, partial(rt.on_coupling, PLANT), coupling_reader_qos(rt.lockstep),
                raw=True, callback_group=self._group, event_callbacks=SubscriptionEventCallbacks(
                    liveliness=lambda s: rt.on_plant_liveliness(s.alive_count, s.alive_count_change)))
        self.create_timer(1.0, self._diagnostics)
        if opts.watch_scenario:   # read and checked off the stepping thread, taken at a step boundary
            rt.watcher = ScenarioWatcher(scn.path, agent_id)
        self._barrier = self.create_timer(0.02, self._check_start)

    @property
    def done(self) -> bool:
        """Whether the agent has finished (or left)."""
        return self.rt.done

    @property
    def failure(self) -> str | None:
        """The agent's failure headline, or None."""
        return self.rt.failure

    # -- ROS callbacks -> runtime ----------------------------------------------
    def _check_start(self) -> None:
        rt = self.rt
        if rt.check_start() or rt.failure:
            self._barrier.cancel()
            if rt.started and not rt.lockstep and not self.opts.self_served:
                self._ticker = self.create_timer(rt.dt / self.opts.speed, rt.tick)

    def _diagnostics(self) -> None:
        """Per-agent input health on /diagnostics: what was refused, and why."""
        self._diag_count += 1
        if self._diag_count % FOREIGN_CHECK_EVERY == 1 or self.rt.done:  # a graph query per neighbour
            self._check_publishers()
        report = self.rt.report()
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        st = DiagnosticStatus(level=bytes([int(report.level)]), message=report.message,
                              name=f"{self.get_namespace().strip('/')}/agent_{self.model.id}/inputs",
                              hardware_id=f"agent_{self.model.id}")
        st.values = [KeyValue(key=k, value=v) for k, v in report.values]
        arr.status.append(st)
        self.diag_pub.publish(arr)

    def _check_publishers(self) -> None:
        """Note publishers on a neighbour's coupling topic that are not that neighbour's node."""
        ns, foreign = self.get_namespace().rstrip("/"), self.rt.foreign
        for j in self.rt.nbrs:
            for info in self.get_publishers_info_by_topic(f"{ns}/{coupling_topic(j)}"):
                if info.node_name != f"agent_{j}" and len(foreign) < 64:   # bounded, whatever joins
                    foreign.add(f"{info.node_namespace.rstrip('/')}/{info.node_name}")

    # -- the runtime's port ------------------------------------------------------
    def publish(self, sample, network: bool) -> None:
        """Send a coupling sample: on the topic if ``network``, to in-process neighbours through the bus."""
        msg = encode_coupling_raw(*sample, key=self.opts.key)    # signed or not, serialized by hand
        if network:
            self.pub.publish(msg)
        if self.bus is not None:
            self.bus.publish(sample.agent, msg)

    def write_row(self, line: str) -> None:
        """Append a line to the agent's record."""
        self.record.write(line)

    def send_telemetry(self, values) -> None:
        """Publish a telemetry sample."""
        self.tel_pub.publish(encode_telemetry(values, self.opts.key))

    def send_status(self, text: str) -> None:
        """Publish the agent's status (latched)."""
        self.status_pub.publish(String(data=encode_status(text, self.model_id, self.opts.run_id, self.epoch,
                                                          self.opts.key)))

    def send_input(self, step: int, t: float, u: float) -> None:
        """Publish the external plant's input of step k."""
        rt = self.rt
        self.u_pub.publish(encode_stamped(INPUT_FIELDS, step, t, u, rt.run_id, rt.model.id, rt.epoch, self.opts.key))

    def report_failure(self, failure) -> None:
        """Log the failure's headline (it reaches /rosout)."""
        self.get_logger().error(failure.headline())

    def log(self, level: str, text: str) -> None:
        """One line on the node's logger.

        rclpy ties a severity to each line that logs (it refuses another one from the same
        line), so each level is logged from a line of its own.
        """
        logger = self.get_logger()
        if level == "debug":
            logger.debug(text)
        elif level == "info":
            logger.info(text)
        elif level in ("warn", "warning"):
            logger.warning(text)
        else:
            logger.error(text)

    def decode(self, data, sender: int):
        """A neighbour's serialized coupling message, checked (raises Rejected)."""
        return decode_coupling_raw(data, sender, self.rt.run_id, self.opts.key)

    def decode_plant(self, data) -> list[float]:
        """The plant's serialized output message as its values (raises Rejected)."""
        if len(data) > MAX_COUPLING_BYTES:
            raise Rejected("plant_oversized")
        try:
            msg = deserialize_message(data, Float64MultiArray)
        except Exception:  # noqa: BLE001 - unusable bytes
            raise Rejected("plant_malformed") from None
        values, incarnation = check_stamped(msg, PLANT_FIELDS, self.model.id, self.rt.run_id, self.opts.key)
        if incarnation is not None:     # a plant node's start time: an older one's outputs are a replay
            if incarnation < self._plant_incarnation:
                raise Rejected("plant_stale_epoch")
            self._plant_incarnation = incarnation
        return list(values)

    def matching(self) -> Matching:
        """Matched publishers per input, readers of the coupling topic and of the plant input."""
        return Matching({j: sub.get_publisher_count() for j, sub in self.subs.items()},
                        self.pub.get_subscription_count(),
                        self.u_pub.get_subscription_count() if self.rt.external else None)

    def reader_count(self) -> int:
        """Readers of the coupling topic now."""
        return self.pub.get_subscription_count()

    def follow(self, j: int) -> None:
        """Subscribe to neighbour j's status and coupling (in-process neighbours: the bus or the batch)."""
        self.entities_version += 1
        if j in self.group_ids:
            return          # stepped in the same batch
        rt = self.rt
        self.status_subs[j] = self.create_subscription(String, status_topic(j), partial(self._on_status, j),
                                                       latched_qos())
        if self.bus is not None and j in self.bus.local:
            self.bus.subscribe(j, self)   # same process: no middleware in between
            return
        self.subs[j] = self.create_subscription(
            Float64MultiArray, coupling_topic(j), partial(rt.on_coupling, j), coupling_reader_qos(rt.lockstep),
            raw=True, callback_group=self._group, qos_overriding_options=overridable(),
            event_callbacks=SubscriptionEventCallbacks(
                liveliness=lambda s: rt.on_liveliness(j, s.alive_count, s.alive_count_change),
                message_lost=lambda s: rt.on_lost_messages(j, s.total_count_change)))

    def _on_status(self, j: int, msg: String) -> None:
        """A neighbour's status, taken only when it is that neighbour's, of this run (and signed)."""
        try:
            text = decode_status(msg.data, j, self.rt.run_id, self.opts.key)
        except Rejected as r:
            self.rt.nb.reject("status_" + r.reason)
            return
        self.rt.on_status(j, text)

    def unfollow(self, j: int) -> None:
        """Destroy neighbour j's subscriptions."""
        self.entities_version += 1
        for table in (self.subs, self.status_subs):
            sub = table.pop(j, None)
            if sub is not None:
                self.destroy_subscription(sub)

    def ended(self) -> None:
        """The agent finished: stop its ticker, show its last diagnostics."""
        if self._ticker is not None:
            self._ticker.cancel()
        self._diagnostics()

    def close(self, linger: float = 2.0, loop: CouplingLoop | None = None) -> None:
        """Flush the record, let reliable messages be acknowledged, write the run facts."""
        if self.rt.watcher is not None:
            self.rt.watcher.close()
        if self.record:
            self.record.close()
        try:
            for pub in (self.pub, self.status_pub):
                pub.wait_for_all_acked(rclpy.duration.Duration(seconds=linger))
        except Exception:  # noqa: BLE001 - the context may already be shut down
            pass
        if self.opts.record_dir is not None:
            self.rt.facts(os.getpid(), loop.wakeups if loop else 0,
                          loop.empty_wakeups if loop else 0).write(self.opts.record_dir)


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


def _layout(scn: Scenario, ids: list[int], opts: AgentOptions) -> tuple[bool, LocalBus | None]:
    """Whether the process's agents step as one batch, and the in-process bus if they step one by one."""
    several = opts.self_served and len(ids) > 1
    batched = (several and opts.lockstep and opts.batch
               and not any(scn.agent(i).plant.external for i in ids))   # realtime agents keep their clocks
    return batched, LocalBus(ids) if several and opts.intra_process and not batched else None


def _stop_on_sigterm(signum, frame) -> None:
    raise Stopped()


#: Ctrl-C (SIGINT) is a stop asked for: the agent keeps its record and exits 0, as ROS nodes do,
#: so ``ros2 launch`` reports no error for it. SIGTERM stays a stop of the run (exit 3).
_INTERRUPTED: list[bool] = []


def _stop_on_sigint(signum, frame) -> None:
    _INTERRUPTED.append(True)
    raise KeyboardInterrupt


def _run(proc: SimpleNamespace) -> int:
    """Build the process's agents (into ``proc``), step them to the end; 0, or 3 for a failure or a stop."""
    scn, ids, opts, executor_kind = _read_parameters()
    if opts.priority and opts.mode == "realtime":
        why = use_fifo(opts.priority)
        if why:
            print(f"warning: {why}; running with the normal scheduler", file=sys.stderr)
    batched, bus = _layout(scn, ids, opts)
    group_ids = frozenset(ids) if batched else frozenset()
    nodes = proc.nodes
    nodes += [AgentNode(scn, agent_id, opts, bus, group_ids=group_ids) for agent_id in ids]
    runtimes = [n.rt for n in nodes]
    group = GroupStepper(runtimes) if batched else None
    executor = EventsExecutor() if executor_kind == "events" else SingleThreadedExecutor()
    for n in nodes:
        executor.add_node(n)
    loop = proc.loop = CouplingLoop(nodes, executor.context, bus) if opts.self_served else None
    gc.freeze()   # what start-up built is never garbage: full collections skip it (no long pauses)
    spin(runtimes, executor, loop, group)
    if not all(rt.done or rt.failure for rt in runtimes):
        if _INTERRUPTED:
            print("stopped by SIGINT (Ctrl-C); the record is kept", file=sys.stderr)
            return 0
        print("error: stopped by a signal", file=sys.stderr)    # the context was shut down under the loop
        return 3
    failed = [n for n in nodes if n.failure]
    for n in failed:
        print(f"error: agent {n.model.id}: {n.failure}", file=sys.stderr)
    if failed:
        time.sleep(0.5)   # the failure is on /rosout too: let it get there before the node goes
    return 3 if failed else 0


def main(args: list[str] | None = None) -> int:
    """The ``agent_node`` executable: exit 0 done or stopped by Ctrl-C, 2 bad parameters, 3 failed or SIGTERM."""
    signal.signal(signal.SIGTERM, _stop_on_sigterm)   # rclpy chains to it after shutting its context down
    signal.signal(signal.SIGINT, _stop_on_sigint)
    bound_reader_memory()
    proc = SimpleNamespace(nodes=[], loop=None)
    code = 0
    try:
        rclpy.init(args=args)
        code = _run(proc)
    except (PasscoordError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except Stopped:
        print("error: stopped by SIGTERM", file=sys.stderr)
        code = 3
    except (KeyboardInterrupt, ExternalShutdownException):
        if _INTERRUPTED:
            print("stopped by SIGINT (Ctrl-C); the record is kept", file=sys.stderr)
        code = 0 if _INTERRUPTED else 3
    except Exception:  # noqa: BLE001 - a signal shut the context down under a wait: that is a stop, not a crash
        if rclpy.ok():
            raise
        print("stopped by SIGINT (Ctrl-C)" if _INTERRUPTED else "error: stopped by a signal", file=sys.stderr)
        code = 0 if _INTERRUPTED else 3
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)  # a second signal must not abort the teardown
        if proc.loop is not None:
            proc.loop.close()
        # Fast DDS can livelock in destroy_participant (holding the GIL); results are on disk by now
        faulthandler.dump_traceback_later(TEARDOWN_LIMIT_S, exit=True)
        for n in proc.nodes:
            n.close(linger=2.0 if n.done else 0.0, loop=proc.loop)
            n.destroy_node()
        rclpy.try_shutdown()
        faulthandler.cancel_dump_traceback_later()
    return code


if __name__ == "__main__":
    sys.exit(main())
