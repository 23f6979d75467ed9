"""The network's messages as std_msgs message objects, and their checks.

Coupling (``std_msgs/Float64MultiArray``), ``data`` =
``[agent, run, epoch, step, t, lambda, z]``, named in ``layout.dim[0].label``;
with authentication on, ``layout.dim[1].label`` = ``blake2b-256:<hex>``, the
MAC of :mod:`.signing` over the packed data (run and epoch included). What
``run`` and ``epoch`` mean and which samples an agent takes is
:mod:`.protocol`'s business.

The agents never build these objects for their own samples: they write and read
the serialized bytes (:mod:`.codec`, ROS-free). The objects here are for what
takes messages: the monitor, plant nodes, a stock publisher, tests.

Telemetry (``std_msgs/Float64MultiArray``), ``data`` in the order of
:data:`~.core.wire.TELEMETRY_FIELDS`, which ``layout.dim[0].label`` also spells out.
"""
from __future__ import annotations

import array
import math
from dataclasses import dataclass

from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from .codec import check_coupling, signer
from .core.wire import COUPLING_FIELDS, TELEMETRY_FIELDS
from .protocol import Rejected, Sample
from .signing import HMAC_PREFIX

#: Telemetry is for people and the monitor, so it never throttles the coupling: an agent sends
#: at most every TELEMETRY_MIN_PERIOD_S, and the whole network at most TELEMETRY_BUDGET_HZ.
TELEMETRY_MIN_PERIOD_S = 0.02
TELEMETRY_BUDGET_HZ = 200.0


def telemetry_period(n_agents: int) -> float:
    """Shortest wall-clock time between two telemetry messages of one agent in a network of n."""
    return max(TELEMETRY_MIN_PERIOD_S, n_agents / TELEMETRY_BUDGET_HZ)


def _layout(fields: tuple[str, ...]) -> MultiArrayDimension:
    return MultiArrayDimension(label=",".join(fields), size=len(fields), stride=len(fields))


def _values(agent: int, run: int, epoch: int, step: int, t: float, lam: float, z: float) -> tuple[float, ...]:
    return (float(agent), float(run), float(epoch), float(step), float(t), float(lam), float(z))


def encode_coupling(agent: int, run: int, epoch: int, step: int, t: float, lam: float, z: float,
                    key: bytes | None = None) -> Float64MultiArray:
    """One coupling sample; ``layout.dim[0].label`` names the fields, ``dim[1]`` carries the HMAC."""
    msg = Float64MultiArray()
    values = _values(agent, run, epoch, step, t, lam, z)
    msg.data = array.array("d", values)
    msg.layout.dim = [_layout(COUPLING_FIELDS)]
    if key is not None:
        msg.layout.dim.append(MultiArrayDimension(label=HMAC_PREFIX + signer(key).digest("coupling", values),
                                                  size=0, stride=0))
    return msg


def decode_coupling(msg: Float64MultiArray, expected_agent: int, run: int, key: bytes | None = None) -> Sample:
    """Validate a neighbour's coupling message (:func:`.codec.check_coupling`); raises :class:`Rejected`."""
    label = msg.layout.dim[-1].label if msg.layout.dim else ""
    mac = label[len(HMAC_PREFIX):] if label.startswith(HMAC_PREFIX) else ""
    return check_coupling(tuple(float(v) for v in msg.data), mac, expected_agent, run, key)


def _sign(msg: Float64MultiArray, kind: str, values, key: bytes | None) -> Float64MultiArray:
    if key is not None:
        msg.layout.dim.append(MultiArrayDimension(label=HMAC_PREFIX + signer(key).digest(kind, values)))
    return msg


def _check_mac(msg: Float64MultiArray, kind: str, values, key: bytes | None) -> None:
    """Raise ``Rejected('auth')`` unless ``msg`` carries this key's MAC of ``values`` (no key: nothing)."""
    if key is None:
        return
    label = msg.layout.dim[-1].label if len(msg.layout.dim) > 1 else ""
    if not label.startswith(HMAC_PREFIX) or not signer(key).verify(kind, values, label[len(HMAC_PREFIX):]):
        raise Rejected("auth")


def encode_telemetry(values: tuple[float, ...], key: bytes | None = None) -> Float64MultiArray:
    """A telemetry sample, ``values`` in the order of :data:`TELEMETRY_FIELDS` (named in the layout).

    ``run`` and ``epoch`` are among the fields; with ``key`` the MAC is ``layout.dim[1].label``.
    """
    msg = Float64MultiArray()
    msg.data = array.array("d", values)
    msg.layout.dim = [_layout(TELEMETRY_FIELDS)]
    return _sign(msg, "telemetry", tuple(float(v) for v in values), key)


def check_telemetry(msg: Float64MultiArray, agent: int, run: int, key: bytes | None = None) -> dict[str, float]:
    """Agent ``agent``'s telemetry of run ``run`` by name, or raise :class:`Rejected` (a counter key)."""
    if len(msg.data) != len(TELEMETRY_FIELDS):
        raise Rejected("length")
    values = tuple(float(v) for v in msg.data)
    if not all(math.isfinite(v) for v in values[:3]):
        raise Rejected("nonfinite")
    _check_mac(msg, "telemetry", values, key)
    tel = dict(zip(TELEMETRY_FIELDS, values))
    if tel["agent"] != agent:
        raise Rejected("sender")
    if tel["run"] != run:
        raise Rejected("run")
    return tel


#: A status message is ``<text>|run=<run>|agent=<id>|epoch=<epoch>``, signed: ``...|<mac>``;
#: ``done`` adds ``|final=<step>:<y>``, the agent's final output (the monitor's verdict rests on it).
MAX_STATUS_CHARS = 512


@dataclass(frozen=True)
class Status:
    """A checked status: its text, the sender's incarnation, and (``done``) its final step and y."""

    text: str
    epoch: int
    final: tuple[int, float] | None = None


def encode_status(text: str, agent: int, run: int, epoch: int, key: bytes | None = None,
                  final: tuple[int, float] | None = None) -> str:
    """The ``std_msgs/String`` data of agent ``agent``'s status ``text`` in run ``run``."""
    body = f"{text}|run={run}|agent={agent}|epoch={epoch}"
    if final is not None:
        body += f"|final={int(final[0])}:{float(final[1])!r}"
    return signer(key).sign_text("status", body) if key is not None else body


def _final_of(body: str) -> tuple[str, tuple[int, float] | None]:
    """The body without its ``|final=`` field, and the field's (step, y); raises Rejected if malformed."""
    head, sep, tail = body.rpartition("|final=")
    if not sep or "|" in tail:
        return body, None
    step, colon, y = tail.partition(":")
    try:
        final = (int(step), float(y))
    except ValueError:
        raise Rejected("malformed") from None
    if not colon or final[0] < 0 or not math.isfinite(final[1]):
        raise Rejected("malformed")
    return head, final


def check_status(data: str, agent: int, run: int, key: bytes | None = None) -> Status:
    """Agent ``agent``'s status in run ``run``, or raise :class:`Rejected` (a counter key)."""
    if len(data) > MAX_STATUS_CHARS:
        raise Rejected("oversized")
    body = data if key is None else signer(key).open_text("status", data)
    if body is None:
        raise Rejected("auth")
    body, final = _final_of(body)
    parts = body.rsplit("|", 3)
    if len(parts) != 4 or not parts[1].startswith("run=") or not parts[2].startswith("agent="):
        raise Rejected("malformed")
    if parts[2] != f"agent={agent}":
        raise Rejected("sender")
    if parts[1] != f"run={run}":
        raise Rejected("run")
    try:
        epoch = int(parts[3].removeprefix("epoch="))
    except ValueError:
        raise Rejected("malformed") from None
    return Status(parts[0], epoch, final)


def decode_status(data: str, agent: int, run: int, key: bytes | None = None) -> str:
    """The text of agent ``agent``'s status in run ``run``, or raise :class:`Rejected`."""
    return check_status(data, agent, run, key).text


def plant_topics(agent: int, plant) -> tuple[str, str]:
    """The output and input topics of agent ``agent``'s external plant (relative: under agent_<id>/)."""
    def resolve(name: str) -> str:
        return name if name.startswith("/") else f"agent_{agent}/{name}"
    return resolve(plant.output_topic), resolve(plant.input_topic)


#: A plant output or input bound to its run: ``[step, t, value, run, agent, incarnation]``.
BOUND_FIELDS = ("run", "agent", "incarnation")


def encode_stamped(fields: tuple[str, ...], step: int, t: float, value: float, run: int | None = None,
                   agent: int = 0, incarnation: int = 0, key: bytes | None = None) -> Float64MultiArray:
    """A plant output or input sample ``[step, t, value]``, its fields named in the layout.

    With ``run``: ``[step, t, value, run, agent, incarnation]`` (the sender's start time, µs),
    and with ``key`` the MAC in ``layout.dim[1].label``.
    """
    values = (float(step), float(t), float(value))
    if run is not None:
        values += (float(run), float(agent), float(incarnation))
        fields = fields + BOUND_FIELDS
    msg = Float64MultiArray(data=array.array("d", values))
    msg.layout.dim = [_layout(fields)]
    return _sign(msg, "plant:" + fields[2], values, key)


def check_stamped(msg: Float64MultiArray, fields: tuple[str, ...], agent: int, run: int,
                  key: bytes | None = None) -> tuple[tuple[float, ...], int | None]:
    """``([step, t, value] or [value], incarnation)`` of a plant message for ``agent`` in ``run``.

    With a key only the bound, signed form is taken; without one the bare forms of a
    hand-written driver (``[step, t, value]``, ``[value]``) too (incarnation None).
    Raises :class:`Rejected` with a ``plant_`` reason.
    """
    values = tuple(float(v) for v in msg.data)
    if len(values) != 6:
        if key is not None:
            raise Rejected("plant_auth", f"{len(values)} values, unsigned")
        return values, None
    if not all(math.isfinite(v) for v in values):
        raise Rejected("plant_nonfinite")
    try:
        _check_mac(msg, "plant:" + fields[2], values, key)
    except Rejected:
        raise Rejected("plant_auth") from None
    if values[4] != agent:
        raise Rejected("plant_sender", f"agent {values[4]:g}")
    if values[3] != run:
        raise Rejected("plant_run")
    return values[:3], int(values[5])
