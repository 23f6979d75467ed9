"""The live view: every topic of a run, served over the Foxglove WebSocket protocol on localhost.

A node that serves the run's topics, known from its scenario (every topic of its agents, plants
and monitor under ``/<scenario>/``, ``/diagnostics`` and ``/rosout``; each channel is there before
any viewer connects, and read once a publisher appears), takes their samples as raw CDR bytes and logs
them unchanged on Foxglove channels named as the ROS topics, with the ROS 2 message definitions
as ``ros2msg`` schemas (``std_msgs/msg/Float64MultiArray``, ``std_msgs/msg/String``,
``diagnostic_msgs/msg/DiagnosticArray``, ``rcl_interfaces/msg/Log`` ...). No ROS install is
needed on either side: the server is the ``foxglove-sdk`` package, the viewer the Foxglove app
(``config/foxglove/passcoord.json`` is a layout for it).

Parameters (``--help`` lists them with ranges, :data:`node_params.FOXGLOVE`):

- ``scenario`` (required): the run's scenario file; its name is the namespace served.
- ``port`` (default 8765): the TCP port; 0 picks a free one. The host is always 127.0.0.1.

- ``run_id``, ``auth_key_file``: the run's identity and key, as the monitor's.

It serves only what the run used: every sample passes the checks an agent or the monitor
applies (:class:`.admission.RunAdmission`: size, run, sender, MAC); an undecodable or forged
sample is counted and dropped, never fatal. It prints ``foxglove: serving /<scenario> on
ws://127.0.0.1:PORT`` on stderr once the server listens, and ends (exit 0) a moment after the
monitor's signed verdict (``<ns>/verdict``; a ``verdict:`` line on ``/rosout`` is anybody's),
or on SIGTERM / Ctrl-C, its last line what it refused; a port in use is one ``error:`` line,
exit 2. How spawn starts it (the same domain as the run, next to the monitor; it needs no other
part)::

    python -m passcoord_ros.nodes.foxglove_node --ros-args -p scenario:=FILE -p port:=8765
"""
from __future__ import annotations

import sys
import threading
import time
from collections import Counter

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .admission import RunAdmission
from ..core.errors import UsageError
from ..core.files import read_key
from ..core.scenario import load_scenario
from ..core.wire import TYPES, run_topics
from ..node_params import FOXGLOVE
from ..protocol import scenario_run_id
from .main import node_main
from .ros_params import declare_all, process_values

HOST = "127.0.0.1"
#: How often the graph is looked at for new topics, and how long the view stays after the verdict.
DISCOVERY_S = 0.5
LINGER_S = 1.5


def topic_qos(node: Node, topic: str) -> QoSProfile:
    """A reader QoS that matches the topic's publishers (latched ones get their history)."""
    pubs = node.get_publishers_info_by_topic(topic)
    latched = any(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in pubs)
    reliable = bool(pubs) and all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in pubs)
    if topic.endswith("/coupling"):   # many samples a second: a live view must never hold back the run
        reliable = False
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100 if latched else 20,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class FoxgloveBridge(Node):
    """Subscribes to a run's topics (raw CDR) and logs every sample on a Foxglove channel."""

    def __init__(self, scenario_name: str, context, admission: RunAdmission) -> None:
        super().__init__("foxglove_bridge", namespace="/" + scenario_name)
        from rosbags.typesys import Stores, get_typestore
        self.params = declare_all(self, FOXGLOVE)
        self.verdict_topic = f"/{scenario_name}/verdict"
        self.admission = admission
        self.refused: Counter = Counter()
        self.context_fox = context
        self.store = get_typestore(Stores.ROS2_JAZZY)
        self.subs: dict[str, object] = {}
        self.verdict_at: float | None = None
        self.count = 0
        self.latched: dict[str, tuple[object, bytes]] = {}   # the last sample of each latched topic
        known = run_topics(scenario_name, admission.agents)     # the rest (plant topics, bundles): arrays
        self.types = {topic: known.get(topic, TYPES["coupling"]) for topic in admission.topics}
        self.channels = {topic: self._channel(topic, msgtype) for topic, msgtype in self.types.items()}
        self.create_timer(DISCOVERY_S, self.discover)

    def _channel(self, topic: str, msgtype: str):
        """The Foxglove channel of ``topic``: made before any viewer connects (see :func:`main`)."""
        import foxglove
        definition, _ = self.store.generate_msgdef(msgtype, ros_version=2)
        schema = foxglove.Schema(name=msgtype, encoding="ros2msg", data=definition.encode())
        return foxglove.Channel(topic, schema=schema, message_encoding="cdr", context=self.context_fox)

    def discover(self) -> None:
        """Read every topic of the run that has a publisher now (with a QoS matching it)."""
        for topic, channel in self.channels.items():
            if topic not in self.subs and self.get_publishers_info_by_topic(topic):
                self.serve(topic, channel)

    def serve(self, topic: str, channel) -> None:
        """Feed ``channel`` from a raw subscription to ``topic``."""
        package, _, name = self.types[topic].split("/")
        cls = getattr(__import__(f"{package}.msg", fromlist=[name]), name)
        qos = topic_qos(self, topic)
        latched = qos.durability == DurabilityPolicy.TRANSIENT_LOCAL and topic != "/rosout"
        self.subs[topic] = self.create_subscription(
            cls, topic, lambda data: self.forward(channel, data, latched, topic), qos, raw=True)

    def forward(self, channel, data: bytes, latched: bool = False, topic: str | None = None) -> None:
        """Log one sample as it came (CDR) if it is the run's; the monitor's signed verdict ends the view."""
        data = bytes(data)
        topic = topic or channel.topic()
        reason = self.admission.check(topic, data)
        if reason is not None:
            self.refused[reason] += 1
            return
        channel.log(data, log_time=time.time_ns())
        self.count += 1
        if latched:
            self.latched[topic] = (channel, data)
        if topic == self.verdict_topic and self.verdict_at is None:
            self.verdict_at = time.monotonic()

    def last_line(self) -> str:
        """What the view served and refused, one line."""
        line = f"foxglove: {self.count} samples served"
        if self.refused:
            reasons = ", ".join(f"{k} {v}" for k, v in self.refused.most_common())
            line += f", {sum(self.refused.values())} refused ({reasons})"
        return line

    def resend(self, topics: set[str]) -> None:
        """Log again the last sample of latched topics a client has just subscribed to (y*, status)."""
        for topic in topics:
            if topic in self.latched:
                channel, data = self.latched[topic]
                channel.log(data, log_time=time.time_ns())


class Subscriptions:
    """Which channels clients have subscribed to since last asked (called from the server's thread)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._new: set[str] = set()

    def on_subscribe(self, client, channel) -> None:
        """A client subscribed to ``channel``: its latched sample is sent again."""
        with self._lock:
            self._new.add(channel.topic)

    def on_unsubscribe(self, client, channel) -> None:
        """A client left ``channel`` (or disconnected): nothing to undo, the channel keeps logging."""

    def take(self) -> set[str]:
        """The topics subscribed to since the last call."""
        with self._lock:
            new, self._new = self._new, set()
        return new


def start_server(port: int, name: str, listener: Subscriptions | None = None, context=None):
    """The Foxglove WebSocket server on 127.0.0.1 and its logging context; a busy port is a UsageError."""
    import foxglove
    context = context if context is not None else foxglove.Context()
    try:
        server = foxglove.start_server(name=f"passcoord {name}", host=HOST, port=port, context=context,
                                       server_listener=listener)
    except Exception as exc:  # noqa: BLE001 - the SDK raises its own error type for a bind failure
        raise UsageError(f"parameter port: cannot serve on {HOST}:{port}: {exc}") from None
    return server, context


def main(args: list[str] | None = None) -> int:
    """Serve the run live until its verdict or a signal (``--help``: its parameters)."""
    node = server = None

    def run() -> int:
        nonlocal node, server
        p = process_values(FOXGLOVE)
        scn = load_scenario(p["scenario"])
        run_id = p["run_id"] if p["run_id"] >= 0 else scenario_run_id(scn.name)
        key = read_key(p["auth_key_file"]) if p["auth_key_file"] else None
        admission = RunAdmission(scn.name, {i: scn.agent(i).plant for i in scn.ids}, run_id, key)
        listener = Subscriptions()
        import foxglove
        # every channel before the server: foxglove-sdk 0.30.3 took a viewer's subscription to a channel
        # advertised while it was connected before it knew the channel ("unknown channel", 2 of 18 here);
        # the channels there when a viewer connects are all known before its messages are read
        node = FoxgloveBridge(scn.name, foxglove.Context(), admission)
        server, _ = start_server(p["port"], scn.name, listener, node.context_fox)
        print(f"foxglove: serving /{scn.name} on ws://{HOST}:{server.port}", file=sys.stderr, flush=True)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        node.discover()
        while rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
            node.resend(listener.take())
            if node.verdict_at is not None and time.monotonic() - node.verdict_at > LINGER_S:
                break
        return 0

    def close(code: int) -> int:
        if server is not None:
            server.stop()
        if node is not None:
            if server is not None:      # a port in use is one line
                print(node.last_line(), file=sys.stderr)
            node.destroy_node()
        return code
    return node_main("foxglove_node", args, run, close, bound_memory=False)


if __name__ == "__main__":
    sys.exit(main())
