"""Encoding of the network's messages in standard std_msgs types, and their checks.

Coupling (``std_msgs/Float64MultiArray``), ``data`` =
``[agent, epoch, step, t, lambda, z]``; with authentication on,
``layout.dim[0].label`` = ``hmac-sha256:<hex>`` over the packed data.
``epoch`` is the sender's start time in microseconds: a restarted agent
has a larger one, so an old incarnation's messages (or replays) are refused.

On the wire a coupling message is the CDR serialization of that
``Float64MultiArray``; the agents write and read those bytes directly
(:func:`encode_coupling_raw`, :func:`decode_coupling_raw`), which skips
building a Python message object for every sample. Any other valid
serialization (a stock publisher's, one with an HMAC label) takes the
general path through :func:`decode_coupling`.

Telemetry (``std_msgs/Float64MultiArray``), ``data`` in the order of
:data:`TELEMETRY_FIELDS`, which ``layout.dim[0].label`` also spells out.
"""
from __future__ import annotations

import array
import hashlib
import hmac
import math
import struct
from dataclasses import dataclass
from pathlib import Path

from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

COUPLING_FIELDS = ("agent", "epoch", "step", "t", "lambda", "z")
TELEMETRY_FIELDS = ("agent", "step", "t", "y", "u", "d", "d0_hat", "lambda", "z",
                    "age_steps", "rejected", "neighbours")
#: Coupling values beyond this are refused as absurd (the paper's examples stay below 1e2).
MAX_MAGNITUDE = 1e9
HMAC_PREFIX = "hmac-sha256:"
#: Telemetry is for people and the monitor, so it never throttles the coupling: an agent sends
#: at most every TELEMETRY_MIN_PERIOD_S, and the whole network at most TELEMETRY_BUDGET_HZ.
TELEMETRY_MIN_PERIOD_S = 0.02
TELEMETRY_BUDGET_HZ = 200.0


def telemetry_period(n_agents: int) -> float:
    """Shortest wall-clock time between two telemetry messages of one agent in a network of n."""
    return max(TELEMETRY_MIN_PERIOD_S, n_agents / TELEMETRY_BUDGET_HZ)
#: CDR (little endian) of a Float64MultiArray with no dimensions and 6 doubles: encapsulation
#: header, dim count 0, data_offset 0, data length 6, 4 bytes of padding to 8-byte alignment.
_RAW_HEAD = b"\x00\x01\x00\x00" + struct.pack("<III", 0, 0, 6) + b"\x00" * 4
_RAW_DATA = struct.Struct("<6d")
_RAW_SIZE = len(_RAW_HEAD) + _RAW_DATA.size


class Rejected(Exception):
    """A coupling message that must not touch the state; ``reason`` is a counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class Coupling:
    agent: int
    epoch: int
    step: int
    t: float
    lam: float
    z: float


def load_key(path: str | Path) -> bytes:
    """The shared HMAC key, from a file (never from the command line)."""
    key = Path(path).read_bytes().strip()
    if len(key) < 16:
        raise ValueError(f"{path}: key too short ({len(key)} bytes; use at least 16)")
    return key


def _digest(key: bytes, values) -> str:
    return hmac.new(key, struct.pack(f"<{len(values)}d", *values), hashlib.sha256).hexdigest()


def encode_coupling(agent: int, epoch: int, step: int, t: float, lam: float, z: float,
                    key: bytes | None = None) -> Float64MultiArray:
    msg = Float64MultiArray()
    values = (float(agent), float(epoch), float(step), float(t), float(lam), float(z))
    msg.data = array.array("d", values)
    if key is not None:
        msg.layout.dim = [MultiArrayDimension(label=HMAC_PREFIX + _digest(key, values), size=6, stride=6)]
    return msg


def encode_coupling_raw(agent: int, epoch: int, step: int, t: float, lam: float, z: float) -> bytes:
    """The serialized form of :func:`encode_coupling` (no key), for ``Publisher.publish(bytes)``."""
    return _RAW_HEAD + _RAW_DATA.pack(float(agent), float(epoch), float(step), float(t), float(lam), float(z))


def decode_coupling_raw(buf: bytes, expected_agent: int, key: bytes | None = None) -> Coupling:
    """Validate a neighbour's serialized coupling message; raises :class:`Rejected`.

    The common case (6 doubles, no layout, little endian) is read in place;
    everything else is deserialized and goes through :func:`decode_coupling`.
    """
    if (key is None and len(buf) == _RAW_SIZE and buf[:2] == b"\x00\x01"
            and buf[4:8] == b"\x00\x00\x00\x00" and buf[12:16] == b"\x06\x00\x00\x00"):
        return _checked(_RAW_DATA.unpack_from(buf, len(_RAW_HEAD)), expected_agent)
    try:
        msg = deserialize_message(buf, Float64MultiArray)
    except Exception:  # noqa: BLE001 - whatever the middleware says, the bytes are unusable
        raise Rejected("malformed") from None
    return decode_coupling(msg, expected_agent, key)


def decode_coupling(msg: Float64MultiArray, expected_agent: int, key: bytes | None = None) -> Coupling:
    """Validate a neighbour's coupling message; raises :class:`Rejected`."""
    data = msg.data
    if len(data) != len(COUPLING_FIELDS):
        raise Rejected("length", f"{len(data)} values, expected {len(COUPLING_FIELDS)}")
    values = tuple(float(v) for v in data)
    if key is not None:
        if not all(math.isfinite(v) for v in values):
            raise Rejected("nonfinite")
        label = msg.layout.dim[0].label if msg.layout.dim else ""
        if not label.startswith(HMAC_PREFIX) or not hmac.compare_digest(
                label[len(HMAC_PREFIX):], _digest(key, values)):
            raise Rejected("auth")
    return _checked(values, expected_agent)


def _checked(values: tuple[float, ...], expected_agent: int) -> Coupling:
    if not math.isfinite(sum(values)) and not all(math.isfinite(v) for v in values):  # a finite sum: all finite
        raise Rejected("nonfinite")
    agent, epoch, step, t, lam, z = values
    if agent != expected_agent:
        raise Rejected("sender", f"agent {agent:g} on agent {expected_agent}'s topic")
    if step < 0 or step != int(step) or epoch != int(epoch) or epoch < 0:
        raise Rejected("step", f"step {step:g}, epoch {epoch:g}")
    if abs(lam) > MAX_MAGNITUDE or abs(z) > MAX_MAGNITUDE or abs(t) > MAX_MAGNITUDE:
        raise Rejected("magnitude")
    return Coupling(int(agent), int(epoch), int(step), t, lam, z)


def encode_telemetry(values: tuple[float, ...]) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.data = array.array("d", values)
    msg.layout.dim = [MultiArrayDimension(label=",".join(TELEMETRY_FIELDS), size=len(values), stride=len(values))]
    return msg


def decode_telemetry(msg: Float64MultiArray) -> dict[str, float] | None:
    if len(msg.data) != len(TELEMETRY_FIELDS):
        return None
    return dict(zip(TELEMETRY_FIELDS, (float(v) for v in msg.data)))


def coupling_topic(agent: int) -> str:
    return f"agent_{agent}/coupling"


def telemetry_topic(agent: int) -> str:
    return f"agent_{agent}/telemetry"


def status_topic(agent: int) -> str:
    return f"agent_{agent}/status"
