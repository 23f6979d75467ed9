"""The agent node: one agent of the network on ROS 2 (its rules are :mod:`passcoord_ros.agent`'s).

Run one or several agents per process::

    python -m passcoord_ros.nodes.agent_node --ros-args -p scenario:=config/inventory.yaml -p agent_id:=1
    python -m passcoord_ros.nodes.agent_node --ros-args -p scenario:=... -p agent_ids:=[1,2]

:class:`AgentNode` creates the agent's topics and turns their callbacks into calls on its
:class:`~passcoord_ros.agent.AgentRuntime`, for which it is the port (publish, record,
telemetry, status, log). The hot path does not go through an executor (:mod:`.hotpath`,
``-p executor:=waitset``, the default): the process waits on its coupling subscriptions and
their events itself and takes the serialized messages; in realtime it sleeps to the next
step of the run's grid. A ``SingleThreadedExecutor`` serves the rest between waits
(``-p executor:=events|single`` hands everything to one). Lockstep agents that share a
process step as one batch (:mod:`.group`; ``-p batch:=false`` one by one through an
in-process queue, ``-p intra_process:=false`` through the middleware too): the process's
:class:`~.agent.process.ProcessPlan` decides, and :class:`AgentProcess` builds, runs and
closes the process from it.
"""
from __future__ import annotations

import faulthandler
import gc
import os
import signal
import sys
import threading
import time
import traceback
from functools import partial
from typing import Callable

import rclpy
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64MultiArray, String

from ..agent import PLANT, AgentOptions, Matching  # noqa: F401 - AgentOptions: API
from ..agent.constants import RECORDED_DEPTH, telemetry_period
from ..agent.diagnostics import encode_statuses
from ..agent.options import agent_options, process_options
from ..agent.reload import ScenarioWatcher
from ..agent.runtime import record_path
from ..agent.process import ProcessPlan, plan_process
from ..agent.process_timing import ProcessTiming
from ..core.errors import PasscoordError, Stopped, stop_by_signal
from ..core.record import AGENT_COLUMNS, RecordWriter
from ..compat import SlicedExecutor, parameter_overrides
from ..core.scenario import Scenario
from ..agent.bundle import ProcessBundles
from .bundle_link import BundleLink
from ..agent.group import GroupStepper
from .hotpath import CouplingLoop, LocalBus, SelfServed, spin
from ..agent.housekeeping import Housekeeper
from ..wire.codec import encode_coupling_raw, encode_status, encode_telemetry_raw
from ..core.wire import INPUT_FIELDS, coupling_topic, plant_topics, status_topic, telemetry_topic
from ..wire.messages import encode_stamped
from ..wire.middleware import configure
from ..node_params import AGENT, RCLPY_OWN
from ..wire.qos import coupling_qos, coupling_reader_qos, latched_qos, overridable, telemetry_qos
from .ros_params import answer_help, declare_all, descriptor, process_parameters
from ..agent.sched import use_fifo

#: A process end (results written, last samples acknowledged) longer than this is a middleware hang:
#: the stacks are dumped and the process exits with the run's own code (0 for a finished run).
TEARDOWN_LIMIT_S = 30.0
#: A middleware hang that holds the GIL past this is ended by faulthandler (exit 1, stacks).
TEARDOWN_BACKSTOP_S = TEARDOWN_LIMIT_S + 15.0
#: Reliable samples of all the process's agents get this long in all to be acknowledged at the end.
LINGER_S = 2.0
#: A process with more agents than this gives them no parameter services (and no type description
#: service) of their own: one node per process, ``agent_process_<first id>``, serves their parameters
#: (README, Parameters). Each service is two DDS endpoints, and every endpoint created or destroyed
#: in a participant republishes the participant's whole graph: with them, 1024 agents took minutes
#: to start and to end; without, seconds.
SERVICES_MAX_AGENTS = 128


class AgentNode(Node):
    """One agent of the network: its ROS entities, and the port of its :class:`AgentRuntime`."""

    def __init__(self, scn: Scenario, agent_id: int, opts: AgentOptions, plan: ProcessPlan | None = None,
                 bus: LocalBus | None = None, declare: bool = True, lean: bool = False,
                 own_keeper: bool = True, checked: tuple[dict, dict] | None = None) -> None:
        """Agent ``agent_id`` of ``scn``, wired as ``plan`` says (default: alone in its process) over ``bus``."""
        # lean (one of more than SERVICES_MAX_AGENTS in its process): no parameter or type description
        # services, no /diagnostics publisher of its own (the process node has them)
        super().__init__(f"agent_{agent_id}", namespace="/" + scn.name, start_parameter_services=not lean,
                         parameter_overrides=[Parameter("start_type_description_service", value=False)]
                         if lean else None)
        self.param_values: dict = {}
        self._lean = lean
        if declare:   # its own parameters (ros2 param works); a params file may key them by this node's name
            given = _given(self) if checked else None
            # a lean agent given what its process node was given has its values, checked once
            self.param_values = (dict(checked[1]) if checked and given == checked[0] else
                                 declare_all(self, AGENT, declare=not lean))
            opts = agent_options(self.param_values, scn, agent_id, opts)
        model = scn.agent(agent_id)
        plan = plan or ProcessPlan((agent_id,), False, frozenset(), None)
        self.opts, self.bus = opts, bus
        self.link: BundleLink | None = None      # the process's bundles (set by AgentProcess)
        self.model_id = agent_id
        self.subs: dict[int, object] = {}
        self.status_subs: dict[int, object] = {}
        self.entities_version = 0
        self._group = SelfServed() if opts.self_served else None
        self._ticker = None
        self.pub = self.create_publisher(Float64MultiArray, coupling_topic(agent_id), coupling_qos(writer_depth(opts)),
                                         qos_overriding_options=self._overridable(coupling_topic(agent_id)))
        self.tel_pub = self.create_publisher(Float64MultiArray, telemetry_topic(agent_id), telemetry_qos(),
                                             qos_overriding_options=self._overridable(telemetry_topic(agent_id)))
        self.status_pub = self.create_publisher(String, status_topic(agent_id), latched_qos())
        self.diag_pub = None if lean else self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.record = (RecordWriter(record_path(opts.record_dir, agent_id), AGENT_COLUMNS)
                       if opts.record_dir is not None else None)
        if model.plant.external:
            y_topic, u_topic = plant_topics(agent_id, model.plant)
            self.u_pub = self.create_publisher(Float64MultiArray, u_topic, coupling_qos(8))
        self.epoch = time.time_ns() // 1000     # this incarnation: its messages name it from the first
        self.rt = rt = plan.runtime(scn, agent_id, opts, self, epoch=self.epoch,
                                    tel_period=telemetry_period(len(scn.agents)), recording=self.record is not None,
                                    where=f"{scn.name} in ROS domain {self.context.get_domain_id()}")
        self.model, self.on_coupling, self.group_ids = model, rt.on_coupling, rt.batched
        for j in rt.nbrs:
            self.follow(j)
        if rt.external:   # the plant's output joins the coupling samples in the wait set (key PLANT)
            self.subs[PLANT] = self.create_subscription(
                Float64MultiArray, y_topic, partial(rt.on_coupling, PLANT), coupling_reader_qos(rt.lockstep),
                raw=True, callback_group=self._group, event_callbacks=SubscriptionEventCallbacks(
                    liveliness=lambda s: rt.on_plant_liveliness(s.alive_count, s.alive_count_change)))
        if opts.watch_scenario:   # read and checked off the stepping thread, taken at a step boundary
            rt.watch(ScenarioWatcher(scn.path, agent_id))
        # the start barrier and the 1 Hz diagnostics: the process's Housekeeper drives them for all its agents
        self.keeper = (Housekeeper(self, [self], publish_each, self.get_namespace()) if own_keeper else None)

    def _overridable(self, topic: str):
        """The QoS overrides of ``topic``: always, but on a lean agent only when some are given for it.

        rclpy declares three parameters per overridable topic; a lean agent declares none of
        its own (its process node shows them), so it takes overrides only where they exist.
        """
        if not self._lean:
            return overridable()
        prefix = f"qos_overrides.{self.resolve_topic_name(topic)}."
        return overridable() if any(name.startswith(prefix) for name in parameter_overrides(self)) else None

    @property
    def done(self) -> bool:
        """Whether the agent has finished (or left)."""
        return self.rt.done

    @property
    def failure(self) -> str | None:
        """The agent's failure headline, or None."""
        return self.rt.failure

    # -- ROS callbacks -> runtime ----------------------------------------------
    def check_start(self) -> bool:
        """Apply the start barrier (the Housekeeper calls it); True once started or failed."""
        rt = self.rt
        if rt.check_start() or rt.failure:
            if rt.started and not rt.lockstep and not self.opts.self_served:
                self._ticker = self.create_timer(rt.dt / self.opts.speed, rt.tick)
            return True
        return False

    def status(self) -> tuple:
        """Per-agent input health, as its /diagnostics status: what was refused, and why."""
        report = self.rt.report()
        return (int(report.level), f"{self.get_namespace().strip('/')}/agent_{self.model.id}/inputs", report.message,
                f"agent_{self.model.id}", report.values)

    def publish_diagnostics(self) -> None:
        """This agent's status on /diagnostics, one array of its own."""
        self.diag_pub.publish(encode_statuses(*self.get_clock().now().seconds_nanoseconds(), [self.status()]))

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
        self.tel_pub.publish(encode_telemetry_raw(values, self.opts.key))

    def send_status(self, text: str, final: tuple[int, float] | None = None) -> None:
        """Publish the agent's status (latched); ``done`` with its final (step, y)."""
        self.status_pub.publish(String(data=encode_status(text, self.model_id, self.opts.run_id, self.epoch,
                                                          self.opts.key, final)))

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

    def matching(self) -> Matching:
        """Matched publishers per input, readers of the coupling topic and of the plant input.

        A neighbour read through a bundle counts its bundle's publishers, and reads this agent
        once the bundle of this process has every reader it needs.
        """
        publishers = {j: sub.get_publisher_count() for j, sub in self.subs.items()}
        readers = self.pub.get_subscription_count()
        bundled = self.rt.bundled
        if bundled:
            publishers.update((j, self.link.publishers(j)) for j in bundled)
            readers += len(bundled) if self.link.read_by_all() else 0
        return Matching(publishers, readers, self.u_pub.get_subscription_count() if self.rt.external else None,
                        self.tel_pub.get_subscription_count())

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
        if j in rt.bundled:
            return          # in the bundle of j's process (BundleLink)
        self.subs[j] = self.create_subscription(
            Float64MultiArray, coupling_topic(j), partial(rt.on_coupling, j), coupling_reader_qos(rt.lockstep),
            raw=True, callback_group=self._group, qos_overriding_options=self._overridable(coupling_topic(j)),
            event_callbacks=SubscriptionEventCallbacks(
                liveliness=lambda s: rt.on_liveliness(j, s.alive_count, s.alive_count_change),
                message_lost=lambda s: rt.on_lost_messages(j, s.total_count_change)))

    def _on_status(self, j: int, msg: String) -> None:
        """A neighbour's status message: the runtime checks and takes it."""
        self.rt.on_status_data(j, msg.data)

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
        self.keeper.ended(self)

    def save(self, loop: CouplingLoop | None = None) -> None:
        """Flush and close the record, write the run facts: this agent's results on disk."""
        self.rt.close()
        if self.record:
            self.record.close()
        if self.opts.record_dir is not None:
            self.rt.facts(os.getpid(), loop.wakeups if loop else 0, loop.empty_wakeups if loop else 0,
                          self.link.sent if self.link else 0).write(self.opts.record_dir)

    def linger(self, seconds: float) -> None:
        """This agent's reliable samples acknowledged, at most ``seconds`` (its last telemetry is the verdict's)."""
        try:
            for pub in (self.pub, self.status_pub, self.tel_pub):
                pub.wait_for_all_acked(rclpy.duration.Duration(seconds=seconds))
        except Exception:  # noqa: BLE001 - the context may already be shut down
            pass


def writer_depth(opts: AgentOptions) -> int:
    """How many samples an agent's coupling writer keeps for readers that have not acknowledged them.

    A recorder (spawn --bag) must not lose a sample to a full keep-last history while it catches
    up; with a delay K a neighbour may be K + 1 steps behind, and a sample its full reader
    refused is sent again only if still held (acks come at heartbeats: K + 8 lost 6 at K = 20).
    """
    if opts.extra_readers or opts.delay_steps:
        return RECORDED_DEPTH
    return 8 if opts.lockstep else 1


def _given(node: Node) -> dict:
    """The values given to ``node`` (``-p``, ``/**``, its own section), rclpy's own left out."""
    return {name: p.value for name, p in parameter_overrides(node).items() if name not in RCLPY_OWN}


def publish_each(nodes: list[AgentNode]) -> None:
    """Each agent's status in an array of its own, from its own publisher (up to SERVICES_MAX_AGENTS)."""
    for n in nodes:
        n.publish_diagnostics()


class ProcessNode(Node):
    """``agent_process_<first id>``: the parameters, diagnostics and timers of a process of many agents.

    Its parameters are the values every agent of the process uses (``-p``, ``/**``); a value
    one agent has of its own (a params-file section under its name) is ``agent_<id>.<name>``
    here. Its /diagnostics array holds one status per agent, as each agent's own would.
    """

    def __init__(self, scn: Scenario, ids: list[int]) -> None:
        super().__init__(f"agent_process_{min(ids)}", namespace="/" + scn.name)
        self.values = declare_all(self, AGENT)
        #: what it was given and the checked values: an agent given the same has the same values
        self.checked = (_given(self), self.values)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)

    def declare_own(self, nodes: list[AgentNode]) -> None:
        """Declare ``agent_<id>.<name>`` for each value an agent has that differs from the process's."""
        by_name = {p.name: p for p in AGENT}
        for n in nodes:
            for name, value in n.param_values.items():
                if value != self.values.get(name):
                    self.declare_parameter(f"agent_{n.model_id}.{name}", value, descriptor(by_name[name]))

    def publish(self, nodes: list[AgentNode]) -> None:
        """One array with the status of each of ``nodes``."""
        stamp = self.get_clock().now().seconds_nanoseconds()
        self.diag_pub.publish(encode_statuses(*stamp, [n.status() for n in nodes]))


def _read_parameters() -> tuple[Scenario, list[int], AgentOptions, str]:
    """The process's parameters (``-p`` and ``/**`` sections): which agents, which scenario."""
    p, scn = process_parameters("passcoord_agent_process", AGENT)
    return (scn, *process_options(p, scn))


def _stop_on_sigterm(signum, frame) -> None:
    stop_by_signal()


#: Ctrl-C (SIGINT) is a stop asked for: the agent keeps its record and exits 0, as ROS nodes do,
#: so ``ros2 launch`` reports no error for it. SIGTERM stays a stop of the run (exit 3).
_INTERRUPTED: list[bool] = []


def _stop_on_sigint(signum, frame) -> None:
    _INTERRUPTED.append(True)
    raise KeyboardInterrupt


def _context_alive() -> bool:
    """Whether rclpy's context still lives, after a call failed: False, the failure was a signal's stop.

    rclpy's handler shuts the context down from its own thread, and this process's Ctrl-C handler runs
    only at the next Python call: here, if the failed call was the first to see the dead context. Its
    KeyboardInterrupt is then that same stop, not a second failure (it came out as a traceback, exit -2).
    """
    try:
        return rclpy.ok()
    except KeyboardInterrupt:
        return False


class AgentProcess:
    """The agents of one ``agent_node`` process on ROS 2: built from its :class:`ProcessPlan`, run, closed.

    :meth:`build` makes the nodes (and, for more than :data:`SERVICES_MAX_AGENTS`, the
    :class:`ProcessNode` that serves them), their housekeeper, bus, bundles, batch stepper,
    executor and coupling loop; :meth:`run` steps them to the end and gives the exit code;
    :meth:`close` ends them, bounded, every result on disk first. When it started, was built,
    stepped and ended goes to ``timing_<first id>.json`` (:class:`~.agent.process_timing.ProcessTiming`).
    """

    def __init__(self) -> None:
        self.nodes: list[AgentNode] = []
        self.host: ProcessNode | None = None
        self._code = 0                           # the exit status close() leaves with
        self.keeper: Housekeeper | None = None
        self.link: BundleLink | None = None
        self.loop: CouplingLoop | None = None
        self.group: GroupStepper | None = None
        self.executor = None
        #: when the process started, was built, stepped, ended (``timing_<first id>.json``)
        self.timing = ProcessTiming()

    def build(self, scn: Scenario, ids: list[int], opts: AgentOptions, executor_kind: str) -> None:
        """The nodes of agents ``ids``, wired as :func:`plan_process` says, and what serves and steps them."""
        _scheduler(opts)
        plan = plan_process(scn, ids, opts, executor_kind)
        lean = len(ids) > SERVICES_MAX_AGENTS
        host = self.host = ProcessNode(scn, ids) if lean else None
        bus = LocalBus(ids) if plan.bus else None
        nodes = self.nodes
        nodes += [AgentNode(scn, agent_id, opts, plan, bus, lean=lean, own_keeper=False,
                            checked=host.checked if host else None) for agent_id in ids]
        self.timing.record_dir, self.timing.ids = opts.record_dir, tuple(ids)
        keeper = self.keeper = Housekeeper(host or nodes[0], nodes, host.publish if host else publish_each,
                                           "/" + scn.name, bundles=plan.bundles)
        for n in nodes:
            n.keeper = keeper
        if host is not None:
            host.declare_own(nodes)
        link = self.link = self._link(plan.bundles, opts.key)
        self.group = GroupStepper([n.rt for n in nodes], link) if plan.batched else None
        executor = self.executor = EventsExecutor() if executor_kind == "events" else SlicedExecutor()
        for n in nodes + ([host] if host else []):
            executor.add_node(n)
        self.loop = (CouplingLoop(nodes + ([link] if link else []), executor.context, bus)
                     if opts.self_served else None)
        self.timing.write("built")   # on disk now: spawn tells a process that hung while starting by its absence

    def _link(self, bundles: ProcessBundles | None, key: bytes | None) -> BundleLink | None:
        """The process's bundle publisher and readers, known to every node; None without bundles.

        They are node ``agent_<first>``'s (the graph scans of other processes take any other
        publisher of ``bundle_<first>`` for a foreign one), whatever order ``agent_ids`` lists.
        """
        link = None
        if bundles:
            owner = next(n for n in self.nodes if n.model_id == bundles.first)
            link = BundleLink(owner, bundles, [n.rt for n in self.nodes], key, owner._group, owner._overridable)
        for n in self.nodes:
            n.link = link
        return link

    def run(self) -> int:
        """Step the agents to the end; 0, or 3 for a failure or a stop."""
        nodes = self.nodes
        runtimes = [n.rt for n in nodes]
        gc.freeze()   # what start-up built is never garbage: full collections skip it (no long pauses)
        spin(runtimes, self.executor, self.loop, self.group)
        self.timing.stepped(runtimes)
        if not all(rt.done or rt.failure for rt in runtimes):
            if _INTERRUPTED:
                print("stopped by SIGINT (Ctrl-C); the record is kept", file=sys.stderr)
                return 0
            print("error: stopped by a signal", file=sys.stderr)    # the context was shut down under the loop
            return 3
        self.keeper.finish()    # the last graph sweep (the facts name what it finds) and every agent's last status
        failed = [n for n in nodes if n.failure]
        for n in failed:
            print(f"error: agent {n.model.id}: {n.failure}", file=sys.stderr)
        if failed:
            time.sleep(0.5)   # the failure is on /rosout too: let it get there before the node goes
        return 3 if failed else 0

    def close(self, code: int, limit: float = TEARDOWN_LIMIT_S) -> None:
        """End the process's agents: every result on disk, their last samples acknowledged, then exit ``code``.

        Each agent's record is closed and its facts written before anything waits on the
        middleware; then reliable samples get :data:`LINGER_S` in all to be acknowledged, and the
        process exits (:meth:`_leave`) without destroying its DDS entities. A wait longer than
        ``limit`` is a middleware hang: the stacks are dumped and the process exits with ``code``,
        so a finished run stays finished. A hang that holds the GIL is ended by faulthandler at
        :data:`TEARDOWN_BACKSTOP_S` (exit 1).

        Why no middleware teardown: Fast DDS 2.14 can deadlock while entities go (a receive thread
        removing a peer's writer waits for the event thread's timer pass, and the event thread
        waits for the discovery mutex that receive thread holds; eProsima/Fast-DDS#6502 is the same
        class), with the GIL held, in this process or in a peer that is told of the removal. An
        exit announces nothing: peers drop this process's writers when their 1 s liveliness lease
        runs out (as for a killed agent, which they are built to see) and its participant at its
        discovery lease. And each entity destroyed republishes the participant's whole graph
        (minutes for 1024 agents in one process, measured).
        """
        if self.loop is not None:
            self.loop.close()
        faulthandler.dump_traceback_later(TEARDOWN_BACKSTOP_S - TEARDOWN_LIMIT_S + limit, exit=True)
        self._code = code
        watchdog = threading.Timer(limit, lambda: _overrun(self._code, limit))
        watchdog.daemon = True
        watchdog.start()
        if self.keeper is not None:
            self._unless_failing(self.keeper.close, "the last status")
        for n in self.nodes:
            self._unless_failing(partial(n.save, self.loop), f"agent {n.model.id}'s record or facts")
        self.timing.write("results_on_disk")
        deadline = time.monotonic() + LINGER_S
        if self.link is not None and all(n.done for n in self.nodes):
            self.link.close(linger=LINGER_S)     # the last bundles acknowledged, as each agent's samples are
        for n in self.nodes:
            if n.done:
                n.linger(max(0.0, deadline - time.monotonic()))
        self._leave(self._code)

    def _unless_failing(self, step: Callable[[], None], what: str) -> None:
        """Run one step of the end; one that fails (a full disk) is said in one line and makes the exit 3."""
        try:
            step()
        except (OSError, ValueError) as exc:
            print(f"error: {what} could not be written: {exc}", file=sys.stderr)
            self._code = 3

    def _leave(self, code: int) -> None:
        """Exit with ``code`` now, the nodes' DDS entities ending with the process.

        Peers drop its writers at their liveliness lease and the participant at its discovery lease;
        spawn removes the shared-memory files it leaves when its children may use shared memory
        (``shared_memory.clean_shared_memory``).
        """
        self.timing.write("torn_down")
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)


def main(args: list[str] | None = None) -> int:
    """The ``agent_node`` executable: exit 0 done or stopped by Ctrl-C, 2 bad parameters, 3 failed or SIGTERM."""
    answer_help("agent_node", args)   # --help, -h, --ros-args --help: before rclpy, which refuses them
    signal.signal(signal.SIGTERM, _stop_on_sigterm)   # rclpy chains to it after shutting its context down
    signal.signal(signal.SIGINT, _stop_on_sigint)
    configure()
    proc = AgentProcess()
    code = 0
    try:
        rclpy.init(args=args)
        proc.build(*_read_parameters())
        code = proc.run()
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
        if _context_alive():
            raise
        print("stopped by SIGINT (Ctrl-C)" if _INTERRUPTED else "error: stopped by a signal", file=sys.stderr)
        code = 0 if _INTERRUPTED else 3
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)  # a second signal must not abort the teardown
        if sys.exc_info()[0] is not None:
            code = 1                    # a crash: its traceback before the process leaves
            try:
                traceback.print_exc()
            except (OSError, ValueError):
                pass
        proc.close(code, TEARDOWN_LIMIT_S)   # exits the process
    return code


def _scheduler(opts: AgentOptions) -> None:
    """A realtime process with a priority runs under SCHED_FIFO, or says why it cannot."""
    if opts.priority and opts.mode == "realtime":
        why = use_fifo(opts.priority)
        if why:
            print(f"warning: {why}; running with the normal scheduler", file=sys.stderr)


def _overrun(code: int, limit: float) -> None:
    """The end outlived ``limit`` (a middleware hang): the stacks on stderr, then exit ``code``."""
    print(f"warning: the teardown took longer than {limit:g} s; exiting ({code}) without the rest of it "
          f"(what it wrote is on disk)", file=sys.stderr, flush=True)
    faulthandler.dump_traceback(file=sys.stderr, all_threads=True)
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
