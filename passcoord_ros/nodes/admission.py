"""What an observer of a run takes: the agents' own checks, applied to a topic's raw bytes.

The recorder (and the live view) see every sample published on the run's topics, an
outsider's included. :class:`RunAdmission` holds them to the agents' standard before
they are kept: the size first (unread above it), then, for the signed kinds, the run, the
sender and the MAC exactly as an agent or the monitor checks them (coupling, telemetry,
status, plant outputs and inputs, bundles, the monitor's signed verdict). The monitor's other topics and ``/rosout`` /
``/diagnostics`` are not signed by ROS; they are taken when they are well formed and of
the size such a message has (a ``/rosout`` line of the run's loggers only). A refusal is a
reason (a counter key), never an exception.
"""
from __future__ import annotations

from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64, Float64MultiArray, String

from ..wire.codec import (MAX_COUPLING_BYTES, MAX_STATUS_CHARS, bundle_max_bytes, check_status, decode_bundle,
                          decode_coupling_raw)
from ..core.wire import (INPUT_FIELDS, MONITOR_SENDER, PLANT_FIELDS, bundle_topic, coupling_topic, plant_topics,
                         status_topic, telemetry_topic)
from ..wire.messages import check_stamped, check_telemetry
from ..protocol import Rejected

#: The largest /rosout line kept (a failure's headline with its cause is well under it).
MAX_LOG_BYTES = 8192
#: /diagnostics: an array holds a status per agent; each is well under this many bytes.
DIAGNOSTICS_BYTES_PER_AGENT = 2048


class RunAdmission:
    """Decides, per topic of run ``name``, whether a serialized sample is the run's.

    Parameters
    ----------
    name : str
        The scenario's name (the run's namespace, without the slash).
    agents : dict[int, object]
        Agent id -> its plant (``plant.external``: its output and input topics are checked too).
    run : int
        The run id every signed message must name.
    key : bytes or None
        The run's key (None: unsigned run, checked for run and sender only).
    """

    def __init__(self, name: str, agents: dict, run: int, key: bytes | None) -> None:
        ns = "/" + name
        self.name, self.run, self.key = name, run, key
        self.agents = list(agents)
        self._members = frozenset(self.agents)
        self.n_agents = len(agents)
        self._rules: dict[str, tuple] = {}
        for i, plant in agents.items():
            self._rules[f"{ns}/{coupling_topic(i)}"] = (self._coupling, i)
            self._rules[f"{ns}/{telemetry_topic(i)}"] = (self._telemetry, i)
            self._rules[f"{ns}/{status_topic(i)}"] = (self._status, i)
            self._rules[f"{ns}/{bundle_topic(i)}"] = (self._bundle, None)
            if getattr(plant, "external", False):
                out, inp = plant_topics(i, plant)
                self._rules[_absolute(ns, out)] = (self._plant, (i, PLANT_FIELDS))
                self._rules[_absolute(ns, inp)] = (self._plant, (i, INPUT_FIELDS))
        for kind in ("max_error", "residual"):
            self._rules[f"{ns}/{kind}"] = (self._float, None)
        self._rules[f"{ns}/y_star"] = (self._y_star, None)
        self._rules[f"{ns}/verdict"] = (self._status, MONITOR_SENDER)
        self._rules["/rosout"] = (self._rosout, None)
        self._rules["/diagnostics"] = (self._diagnostics, None)

    @property
    def topics(self) -> list[str]:
        """Every topic this admission has a rule for (absolute names)."""
        return list(self._rules)

    def check(self, topic: str, data: bytes) -> str | None:
        """None when ``data`` on ``topic`` is the run's, else the reason it is refused."""
        rule = self._rules.get(topic)
        if rule is None:
            return "topic"
        fn, arg = rule
        try:
            fn(data, arg)
        except Rejected as r:
            return r.reason
        except Exception:  # noqa: BLE001 - bytes that do not deserialize
            return "malformed"
        return None

    # -- the rules, one per kind -----------------------------------------------------------------
    def _coupling(self, data: bytes, agent: int) -> None:
        if len(data) > MAX_COUPLING_BYTES:
            raise Rejected("oversized")
        decode_coupling_raw(data, agent, self.run, self.key)

    def _telemetry(self, data: bytes, agent: int) -> None:
        if len(data) > MAX_COUPLING_BYTES:
            raise Rejected("oversized")
        check_telemetry(deserialize_message(data, Float64MultiArray), agent, self.run, self.key)

    def _status(self, data: bytes, agent: int) -> None:
        if len(data) > 4 * MAX_STATUS_CHARS:
            raise Rejected("oversized")
        check_status(deserialize_message(data, String).data, agent, self.run, self.key)

    def _bundle(self, data: bytes, _) -> None:
        if len(data) > bundle_max_bytes(self.n_agents):
            raise Rejected("oversized")
        decode_bundle(data, self._members, self.run, self.key)

    def _plant(self, data: bytes, arg) -> None:
        agent, fields = arg
        if len(data) > MAX_COUPLING_BYTES:
            raise Rejected("oversized")
        check_stamped(deserialize_message(data, Float64MultiArray), fields, agent, self.run, self.key)

    def _float(self, data: bytes, _) -> None:
        if len(data) > 64:
            raise Rejected("oversized")
        deserialize_message(data, Float64)

    def _y_star(self, data: bytes, _) -> None:
        if len(data) > MAX_COUPLING_BYTES + 8 * self.n_agents + 64 * self.n_agents:
            raise Rejected("oversized")
        msg = deserialize_message(data, Float64MultiArray)
        if len(msg.data) > self.n_agents:
            raise Rejected("length")

    def _rosout(self, data: bytes, _) -> None:
        if len(data) > MAX_LOG_BYTES:
            raise Rejected("oversized")
        from rcl_interfaces.msg import Log
        msg = deserialize_message(data, Log)
        if not (msg.name == self.name or msg.name.startswith(self.name + ".")):
            raise Rejected("foreign")       # another run's (or anybody's) logger

    def _diagnostics(self, data: bytes, _) -> None:
        if len(data) > DIAGNOSTICS_BYTES_PER_AGENT * (self.n_agents + 2):
            raise Rejected("oversized")
        from diagnostic_msgs.msg import DiagnosticArray
        deserialize_message(data, DiagnosticArray)


def _absolute(ns: str, topic: str) -> str:
    return topic if topic.startswith("/") else f"{ns}/{topic}"
