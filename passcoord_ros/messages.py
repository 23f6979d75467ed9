"""Encoding of the network's messages in standard std_msgs types, and their checks.

Coupling (``std_msgs/Float64MultiArray``), ``data`` =
``[agent, epoch, step, t, lambda, z]``; with authentication on,
``layout.dim[0].label`` = ``hmac-sha256:<hex>`` over the packed data.
``epoch`` is the sender's start time in microseconds: a restarted agent
has a larger one, so an old incarnation's messages (or replays) are refused.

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

from std_msgs.msg import Float64MultiArray, MultiArrayDimension

COUPLING_FIELDS = ("agent", "epoch", "step", "t", "lambda", "z")
TELEMETRY_FIELDS = ("agent", "step", "t", "y", "u", "d", "d0_hat", "lambda", "z",
                    "age_steps", "rejected", "neighbours")
#: Coupling values beyond this are refused as absurd (the paper's examples stay below 1e2).
MAX_MAGNITUDE = 1e9
HMAC_PREFIX = "hmac-sha256:"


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


def decode_coupling(msg: Float64MultiArray, expected_agent: int, key: bytes | None = None) -> Coupling:
    """Validate a neighbour's coupling message; raises :class:`Rejected`."""
    data = msg.data
    if len(data) != len(COUPLING_FIELDS):
        raise Rejected("length", f"{len(data)} values, expected {len(COUPLING_FIELDS)}")
    values = tuple(float(v) for v in data)
    if not all(math.isfinite(v) for v in values):
        raise Rejected("nonfinite")
    if key is not None:
        label = msg.layout.dim[0].label if msg.layout.dim else ""
        if not label.startswith(HMAC_PREFIX) or not hmac.compare_digest(
                label[len(HMAC_PREFIX):], _digest(key, values)):
            raise Rejected("auth")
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
