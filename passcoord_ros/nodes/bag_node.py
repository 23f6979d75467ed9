"""Record a run's topics as a rosbag2 (MCAP storage): ``spawn --bag DIR`` starts this node.

Every topic of the scenario's namespace, ``/diagnostics`` and ``/rosout`` is taken as
serialized CDR and written unchanged with ``rosbags`` (readable by ``ros2 bag info/play``
of a full install, Foxglove and PlotJuggler). Each topic is subscribed reliable (and
transient local where the run latches it), and its connection is added to the bag at its
first message with the QoS profiles its publishers offered then (``offered_qos_profiles``
in metadata.yaml, as rosbag2 writes it, so ``ros2 bag play`` re-offers latched topics).

It keeps only what the run used: every sample passes the checks an agent or the monitor
applies (:class:`.admission.RunAdmission`: size, run, sender, MAC; a ``/rosout`` line of the
run's loggers), and what is refused is counted, never written; the plant topics of external
plants are recorded too. It stays within a byte budget it states at start
(:func:`.core.bag.bag_budget`, or ``-p max_bytes:=``): past it, samples are counted, not
written. It starts its coupling readers (which the agents wait for before step 0) only once
its other readers are matched with the run's publishers seen so far, /rosout included, so a
bag never misses the start of a topic it records.

What is written stays readable if the recorder dies: see :class:`.core.bag.BagWriter`
(chunks closed every 256 KiB or 1 s). A bag that cannot be written (disk full) ends the
bag, not the run: the recorder says it in one line naming the bag and the error, goes on
reading (and counting) until it is stopped, and then exits 4 (:data:`BAG_INCOMPLETE`).

    python -m passcoord_ros.nodes.bag_node --ros-args -p scenario:=FILE -p bag:=DIR
    python -m passcoord_ros.nodes.bag_node --help       # its parameters (node_params.BAG)
"""
from __future__ import annotations

import signal
import sys
import time
from collections import Counter
from functools import partial
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .admission import RunAdmission
from ..core.bag import BAG_INCOMPLETE, BagFailed, BagWriter, bag_budget
from ..core.errors import UsageError
from ..core.files import read_key
from ..core.scenario import load_scenario
from ..core.wire import LATCHED_SUFFIXES, TYPES, run_topics
from ..protocol import scenario_run_id
from .hotpath import CouplingLoop, SelfServed, serve_ready
from ..node_params import BAG
from .main import node_main
from .ros_params import declare_all, process_values


#: How often the topics other than coupling are served; each round takes one message per topic.
SERVICE_PERIOD_S = 0.01
#: The monitor's topics (under the run's namespace), published from its start on.
MONITOR_TOPICS = ("max_error", "residual", "y_star", "verdict")
#: A message takes about this many bytes of the bag beyond its payload (MCAP record, index).
MESSAGE_OVERHEAD_BYTES = 40


def _qos(latched: bool) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def offered_qos(profile: QoSProfile):
    """A publisher's rclpy QoS profile as the rosbags ``Qos`` that metadata.yaml records."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def span(d) -> QosTime:
        ns = d.nanoseconds
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)
    return Qos(QosHistory(int(profile.history)), int(profile.depth), QosReliability(int(profile.reliability)),
               QosDurability(int(profile.durability)), span(profile.deadline), span(profile.lifespan),
               QosLiveliness(int(profile.liveliness)), span(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


class BagRecorder(Node):
    """Subscribes to a run's topics and writes every sample that is the run's, serialized, to an MCAP rosbag2.

    Parameters
    ----------
    name : str
        The scenario's name (the namespace recorded).
    admission : RunAdmission
        The run's checks: only what passes is written.
    bag : Path
        The bag directory; it must not exist.
    budget : int
        The most bytes the bag may take; past it samples are counted, not written.
    """

    def __init__(self, name: str, admission: RunAdmission, bag: Path, budget: int,
                 expect_monitor: bool = False) -> None:
        super().__init__("bag_recorder", namespace="/" + name)
        if bag.exists() or bag.is_symlink():
            raise UsageError(f"parameter bag: {bag} exists (rosbag2 writes a new directory)")
        self.writer = BagWriter(bag)
        self.admission, self.budget, self.expect_monitor = admission, budget, expect_monitor
        self.bytes = 0                    # what the written messages take, about
        self.refused: Counter = Counter()
        self.over_budget = 0
        self.incomplete: str | None = None   # the write error that ended the bag (the run goes on)
        # what CouplingLoop needs: the coupling topics (many samples) are taken by its wait set,
        # the rest (a few per second) by the executor
        self.subs: dict[int, object] = {}
        self.started, self.done, self.failure, self.entities_version = True, False, None, 0
        self._types = dict(run_topics(name, admission.agents))
        plant_topics = [t for t in admission.topics if t not in self._types]    # outputs and inputs: latched
        self._types.update((t, TYPES["coupling"]) for t in plant_topics)
        self._conns: dict[str, object] = {}
        self._others: dict[str, object] = {}
        self._coupling_topic: dict[int, str] = {}
        for topic, msgtype in self._types.items():
            if not topic.endswith("/coupling"):
                latched = topic.endswith(LATCHED_SUFFIXES) or topic == "/rosout" or topic in plant_topics
                self._others[topic] = self.create_subscription(_message_class(msgtype), topic,
                                                               partial(self._write, topic), _qos(latched), raw=True)

    @property
    def recording_coupling(self) -> bool:
        """Whether the coupling readers exist (the agents wait for them before step 0)."""
        return bool(self.subs)

    def matched(self) -> bool:
        """Whether the readers are matched with the run's publishers: every agent's, /rosout's included.

        Each agent node (``agent_<i>``) must be seen publishing on ``/rosout`` and its status
        topic, and every reader matched with as many publishers as the graph shows on its
        topic; only then may the agents start, so that the bag has each topic from step 0.
        With ``expect_monitor``, the monitor too, on /rosout and each of its topics: it latches y*
        once at its start, and it waits at its end for the readers matched with its verdict only.
        """
        ns = "/" + self.admission.name
        loggers = {(i.node_namespace, i.node_name) for i in self.get_publishers_info_by_topic("/rosout")}
        if any((ns, f"agent_{i}") not in loggers for i in self.admission.agents):
            return False
        if self.expect_monitor and (ns, "monitor") not in loggers:
            return False
        return all(sub.get_publisher_count() >= max(self._least_publishers(topic), self.count_publishers(topic))
                   for topic, sub in self._others.items())

    def _least_publishers(self, topic: str) -> int:
        """How many publishers ``topic`` has at least once the run's nodes are up (before anybody's step 0)."""
        if topic.endswith("/status"):
            return 1
        if self.expect_monitor and topic.rsplit("/", 1)[-1] in MONITOR_TOPICS:
            return 1
        return 0

    def start_coupling(self) -> None:
        """Create the coupling readers: from now on the agents may start (their start gate counts them)."""
        group = SelfServed()
        for topic, msgtype in self._types.items():
            if topic.endswith("/coupling"):
                j = int(topic.rsplit("/", 2)[-2].split("_")[1])
                self._coupling_topic[j] = topic
                self.subs[j] = self.create_subscription(_message_class(msgtype), topic, partial(self.on_coupling, j),
                                                        _qos(True), raw=True, callback_group=group)
        self.entities_version += 1

    def on_coupling(self, j: int, data: bytes) -> None:
        """Write one coupling message as it came (hotpath.CouplingLoop calls this)."""
        self._write(self._coupling_topic[j], data)

    def housekeeping(self) -> None:
        """Close a chunk that has been open too long (hotpath.CouplingLoop calls this now and then)."""
        if self.incomplete is None:
            try:
                self.writer.tick()
            except BagFailed as exc:
                self._end_bag(exc)

    @property
    def count(self) -> int:
        """Messages written so far."""
        return self.writer.count

    def _connection(self, topic: str):
        """The bag's connection for ``topic``, added at its first message with what its publishers offer."""
        conn = self._conns.get(topic)
        if conn is None:
            offered = []
            for info in self.get_publishers_info_by_topic(topic):
                q = offered_qos(info.qos_profile)
                if q not in offered:
                    offered.append(q)
            conn = self._conns[topic] = self.writer.connection(topic, self._types[topic], offered)
        return conn

    def _write(self, topic: str, data: bytes) -> None:
        reason = self.admission.check(topic, data)
        if reason is not None:
            self.refused[reason] += 1
            return
        if self.incomplete is not None:
            return
        size = len(data) + MESSAGE_OVERHEAD_BYTES
        if self.bytes + size > self.budget:
            if not self.over_budget:
                print(f"bag: its budget of {self.budget / 1e6:.1f} MB is reached after {self.count} messages: "
                      "the rest is counted, not written", file=sys.stderr)
            self.over_budget += 1
            return
        try:
            self.writer.write(self._connection(topic), time.time_ns(), data)
        except BagFailed as exc:
            self._end_bag(exc)
            return
        self.bytes += size

    def _end_bag(self, exc: BagFailed) -> None:
        """The bag cannot be written any more: say so once; the run goes on without it."""
        self.incomplete = str(exc)
        self.writer.abort()
        print(f"error: {exc}; the run goes on, its bag is incomplete", file=sys.stderr)

    def last_line(self) -> str:
        """What the recorder kept and refused, one line: ``bag: N messages, M refused (reason n, ...)``."""
        line = f"bag: {self.count} messages"
        if self.refused:
            reasons = ", ".join(f"{k} {v}" for k, v in self.refused.most_common())
            line += f", {sum(self.refused.values())} refused ({reasons})"
        if self.over_budget:
            line += f", {self.over_budget} over its budget"
        if self.incomplete is not None:
            line += ", incomplete"
        return line

    def close(self) -> None:
        """Finish the bag (summary, footer, metadata.yaml); after a write error, keep what is written."""
        if self.incomplete is None:
            self.writer.close()


def _message_class(msgtype: str):
    package, _, name = msgtype.split("/")
    module = __import__(f"{package}.msg", fromlist=[name])
    return getattr(module, name)


def main(args: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM, drain, close; exit 0, 2 (bad parameters), 3 (the bag failed) or 4 (incomplete)."""
    # no bounded reader profile here: the recorder must hold what it has not written yet;
    # no rclpy signal handler: a stop must not shut the context before the drain below
    from rclpy.signals import SignalHandlerOptions
    node = None

    def run() -> int:
        nonlocal node
        stop = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *a: stop.append(True))
        p = process_values(BAG, required=("scenario", "bag"))   # --help: usage, exit 0
        scn = load_scenario(p["scenario"])
        scn = scn.with_t_final(p["t_final"] if p["t_final"] > 0 else None)
        run_id = p["run_id"] if p["run_id"] >= 0 else scenario_run_id(scn.name)
        key = read_key(p["auth_key_file"]) if p["auth_key_file"] else None
        admission = RunAdmission(scn.name, {i: scn.agent(i).plant for i in scn.ids}, run_id, key)
        budget = p["max_bytes"] if p["max_bytes"] > 0 else bag_budget(scn)
        node = BagRecorder(scn.name, admission, Path(p["bag"]), budget, p["expect_monitor"])
        declare_all(node, BAG)   # ros2 param list/get/describe; its values are the process's (per_process)
        print(f"bag: recording {len(node._types)} topics of /{scn.name} into {p['bag']}, at most "
              f"{budget / 1e6:.1f} MB", file=sys.stderr)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        loop = CouplingLoop([node], executor.context)
        next_service = 0.0
        while rclpy.ok() and not stop:
            loop.run_once(SERVICE_PERIOD_S)
            if time.monotonic() >= next_service:     # one message per topic and round: 100 per topic and s
                next_service = time.monotonic() + SERVICE_PERIOD_S
                serve_ready(executor)
                node.housekeeping()
                if not node.recording_coupling and node.matched():
                    node.start_coupling()
        # drain: what the readers hold when the run ends (the agents are gone by now) is written too
        idle, deadline = 0, time.monotonic() + 10.0
        while idle < 3 and time.monotonic() < deadline:
            idle = idle + 1 if loop.run_once(0.1) == 0 else 0
            serve_ready(executor)
        return 0

    def close(code: int) -> int:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        return _finish(node, code) if node is not None else code
    return node_main("bag_node", args, run, close, failures=(BagFailed,), bound_memory=False,
                     signal_handler_options=SignalHandlerOptions.NO)


def _finish(node: BagRecorder, code: int) -> int:
    """Close the bag (or, after a failure, keep what is written), say what it kept, destroy the node."""
    if code == 3:
        node.writer.abort()
    else:
        try:
            node.close()
        except BagFailed as exc:
            print(f"error: {exc}", file=sys.stderr)
            code = 3
        if code == 0 and node.incomplete is not None:
            code = BAG_INCOMPLETE
    print(node.last_line(), file=sys.stderr)
    node.destroy_node()
    return code


if __name__ == "__main__":
    sys.exit(main())
