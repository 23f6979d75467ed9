"""Record a run's topics as a rosbag2 (MCAP storage): ``spawn --bag DIR`` starts this node.

Every topic of the scenario's namespace, ``/diagnostics`` and ``/rosout`` is taken as
serialized CDR and written unchanged with ``rosbags`` (readable by ``ros2 bag info/play``
of a full install, Foxglove and PlotJuggler). Each topic is subscribed reliable (and
transient local where the run latches it), and its connection is added to the bag at its
first message with the QoS profiles its publishers offered then (``offered_qos_profiles``
in metadata.yaml, as rosbag2 writes it, so ``ros2 bag play`` re-offers latched topics).

What is written stays readable if the recorder dies: see :class:`.core.bag.BagWriter`
(chunks closed every 256 KiB or 1 s). A bag that cannot be written (disk full) ends the
recorder with one line naming the bag, exit 3.

    python -m passcoord_ros.bag_node --ros-args -p scenario:=FILE -p bag:=DIR
    python -m passcoord_ros.bag_node --help       # its parameters (node_params.BAG)
"""
from __future__ import annotations

import signal
import sys
import time
from functools import partial
from pathlib import Path

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .core.bag import BagFailed, BagWriter
from .core.errors import PasscoordError, UsageError
from .core.scenario import load_scenario
from .core.wire import LATCHED_SUFFIXES, run_topics
from .hotpath import CouplingLoop, SelfServed, serve_ready
from .node_params import BAG
from .ros_params import declare_all, process_values


#: How often the topics other than coupling are served; each round takes one message per topic.
SERVICE_PERIOD_S = 0.01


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
    """Subscribes to a run's topics and writes every sample, serialized, to an MCAP rosbag2."""

    def __init__(self, name: str, ids, bag: Path) -> None:
        super().__init__("bag_recorder", namespace="/" + name)
        if bag.exists() or bag.is_symlink():
            raise UsageError(f"parameter bag: {bag} exists (rosbag2 writes a new directory)")
        self.writer = BagWriter(bag)
        # what CouplingLoop needs: the coupling topics (many samples) are taken by its wait set,
        # the rest (a few per second) by the executor
        self.subs: dict[int, object] = {}
        self.started, self.done, self.failure, self.entities_version = True, False, None, 0
        self._types = run_topics(name, ids)
        self._conns: dict[str, object] = {}
        self._others = []
        group = SelfServed()
        for topic, msgtype in self._types.items():
            cls = _message_class(msgtype)
            if topic.endswith("/coupling"):
                j = int(topic.rsplit("/", 2)[-2].split("_")[1])
                self.subs[j] = self.create_subscription(cls, topic, partial(self.on_coupling, j), _qos(True),
                                                        raw=True, callback_group=group)
            else:
                latched = topic.endswith(LATCHED_SUFFIXES) or topic == "/rosout"
                self._others.append(self.create_subscription(cls, topic, partial(self._write, topic),
                                                             _qos(latched), raw=True))
        self._coupling_topic = {j: f"/{name}/agent_{j}/coupling" for j in self.subs}

    def on_coupling(self, j: int, data: bytes) -> None:
        """Write one coupling message as it came (hotpath.CouplingLoop calls this)."""
        self._write(self._coupling_topic[j], data)

    def housekeeping(self) -> None:
        """Close a chunk that has been open too long (hotpath.CouplingLoop calls this now and then)."""
        self.writer.tick()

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
        self.writer.write(self._connection(topic), time.time_ns(), data)

    def close(self) -> None:
        """Finish the bag (summary, footer, metadata.yaml)."""
        self.writer.close()


def _message_class(msgtype: str):
    package, _, name = msgtype.split("/")
    module = __import__(f"{package}.msg", fromlist=[name])
    return getattr(module, name)


def main(args: list[str] | None = None) -> int:
    """Record until SIGINT/SIGTERM, drain, close; exit 0, 2 (bad parameters) or 3 (the bag failed)."""
    # no bounded reader profile here: the recorder must hold what it has not written yet;
    # no rclpy signal handler: a stop must not shut the context before the drain below
    from rclpy.signals import SignalHandlerOptions
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *a: stop.append(True))
    node = None
    code = 0
    try:
        p = process_values(BAG, required=("scenario", "bag"))   # --help: usage, exit 0
        scn = load_scenario(p["scenario"])
        node = BagRecorder(scn.name, scn.ids, Path(p["bag"]))
        declare_all(node, BAG)   # ros2 param list/get/describe; its values are the process's (per_process)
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
        # drain: what the readers hold when the run ends (the agents are gone by now) is written too
        idle, deadline = 0, time.monotonic() + 10.0
        while idle < 3 and time.monotonic() < deadline:
            idle = idle + 1 if loop.run_once(0.1) == 0 else 0
            serve_ready(executor)
    except BagFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 3
    except PasscoordError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if node is not None:
            code = _finish(node, code)
        rclpy.try_shutdown()
    return code


def _finish(node: BagRecorder, code: int) -> int:
    """Close the bag (or, after a failure, keep what is written), say how many messages, destroy the node."""
    if code == 3:
        node.writer.abort()
    else:
        try:
            node.close()
        except BagFailed as exc:
            print(f"error: {exc}", file=sys.stderr)
            code = 3
    print(f"bag: {node.count} messages", file=sys.stderr)
    node.destroy_node()
    return code


if __name__ == "__main__":
    sys.exit(main())
