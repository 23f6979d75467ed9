"""Record a run's topics as a rosbag2 (MCAP storage): ``spawn --bag DIR`` starts this node.

Every topic of the scenario's namespace and ``/diagnostics`` is taken as serialized
CDR and written unchanged with ``rosbags`` (readable by ``ros2 bag info/play`` of a
full install, Foxglove and PlotJuggler). Topics are found by graph discovery and
subscribed with the QoS their publishers offer (reliable, transient-local coupling
included), so the recording sees what a neighbour sees.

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

from .core.errors import PasscoordError, UsageError
from .core.scenario import load_scenario
from .messages import coupling_topic, status_topic, telemetry_topic
from .hotpath import CouplingLoop, SelfServed, serve_ready
from .node_params import BAG
from .ros_params import declare_all, process_values

#: The types of the run's topics (all from common_interfaces).
TYPES = {"coupling": "std_msgs/msg/Float64MultiArray", "telemetry": "std_msgs/msg/Float64MultiArray",
         "status": "std_msgs/msg/String", "max_error": "std_msgs/msg/Float64", "residual": "std_msgs/msg/Float64",
         "y_star": "std_msgs/msg/Float64MultiArray", "diagnostics": "diagnostic_msgs/msg/DiagnosticArray"}


def run_topics(name: str, ids) -> dict[str, str]:
    """Every topic of a run and its type."""
    ns = "/" + name
    topics = {"/diagnostics": TYPES["diagnostics"]}
    for kind in ("max_error", "residual", "y_star"):
        topics[f"{ns}/{kind}"] = TYPES[kind]
    for i in ids:
        topics[f"{ns}/{coupling_topic(i)}"] = TYPES["coupling"]
        topics[f"{ns}/{telemetry_topic(i)}"] = TYPES["telemetry"]
        topics[f"{ns}/{status_topic(i)}"] = TYPES["status"]
    return topics


def _qos(latched: bool) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class BagRecorder(Node):
    """Subscribes to a run's topics and writes every sample, serialized, to an MCAP rosbag2."""

    def __init__(self, name: str, ids, bag: Path) -> None:
        super().__init__("bag_recorder", namespace="/" + name)
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
        if bag.exists():
            raise UsageError(f"parameter bag: {bag} exists (rosbag2 writes a new directory)")
        self.writer = Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP)
        self.writer.open()
        store = get_typestore(Stores.ROS2_JAZZY)
        self.count = 0
        # what CouplingLoop needs: the coupling topics (many samples) are taken by its wait set,
        # the rest (a few per second) by the executor
        self.subs: dict[int, object] = {}
        self.started, self.done, self.failure, self.entities_version = True, False, None, 0
        self._coupling_conn: dict[int, object] = {}
        self._others = []
        group = SelfServed()
        for topic, msgtype in run_topics(name, ids).items():
            conn = self.writer.add_connection(topic, msgtype, typestore=store)
            latched = topic.endswith(("/coupling", "/status", "/y_star"))
            cls = _message_class(msgtype)
            if topic.endswith("/coupling"):
                j = int(topic.rsplit("/", 2)[-2].split("_")[1])
                self._coupling_conn[j] = conn
                self.subs[j] = self.create_subscription(cls, topic, partial(self.on_coupling, j), _qos(True),
                                                        raw=True, callback_group=group)
            else:
                self._others.append(self.create_subscription(cls, topic, partial(self._write, conn),
                                                             _qos(latched), raw=True))

    def on_coupling(self, j: int, data: bytes) -> None:
        """Write one coupling message as it came (hotpath.CouplingLoop calls this)."""
        self._write(self._coupling_conn[j], data)

    def housekeeping(self) -> None:
        pass

    def _write(self, conn, data: bytes) -> None:
        self.writer.write(conn, time.time_ns(), data)
        self.count += 1

    def close(self) -> None:
        self.writer.close()


def _message_class(msgtype: str):
    package, _, name = msgtype.split("/")
    module = __import__(f"{package}.msg", fromlist=[name])
    return getattr(module, name)


def main(args: list[str] | None = None) -> int:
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
            loop.run_once(0.05)
            if time.monotonic() >= next_service:
                next_service = time.monotonic() + 0.05
                serve_ready(executor)
        # drain: what the readers hold when the run ends (the agents are gone by now) is written too
        idle, deadline = 0, time.monotonic() + 10.0
        while idle < 3 and time.monotonic() < deadline:
            idle = idle + 1 if loop.run_once(0.1) == 0 else 0
            serve_ready(executor)
    except PasscoordError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        if node is not None:
            node.close()
            print(f"bag: {node.count} messages", file=sys.stderr)
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
