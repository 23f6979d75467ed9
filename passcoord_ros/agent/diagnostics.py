"""An agent's input health, as the fields of its ``/diagnostics`` status (pure: the node sends them)."""
from __future__ import annotations

import struct
from enum import IntEnum
from typing import NamedTuple


class Level(IntEnum):
    """``diagnostic_msgs/DiagnosticStatus`` levels."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


class Report(NamedTuple):
    """One agent's status: level, one-line message and the key/value pairs ``ros2 topic echo`` shows."""

    level: Level
    message: str
    values: tuple[tuple[str, str], ...]


def _ids(ids) -> str:
    return ",".join(map(str, ids))


def input_report(nb, step: int, max_age: int, stale: list[int], plant_silent_s: float | None,
                 foreign: set[str], middleware_lost: int = 0) -> Report:
    """The report from the agent's neighbour table ``nb`` (``protocol.Neighbours``) and what it saw.

    STALE when a neighbour or the plant has been silent, WARN when anything was refused,
    lost or seen that does not belong (another run, an impostor, a foreign publisher), else OK.
    """
    bad = sum(nb.rejected.values())
    lost, dropped, impostors = nb.lost(), nb.dropped(), sorted(nb.impostors)
    level = (Level.STALE if stale or plant_silent_s is not None else
             Level.WARN if bad or lost or foreign or impostors else Level.OK)
    parts = [f"{bad} coupling messages rejected" if bad else "inputs clean"]
    if stale:
        parts.append(f"stale {stale}")
    if plant_silent_s is not None:
        parts.append(f"plant silent {plant_silent_s:.1f} s")
    if lost:
        parts.append(f"lost {lost}")
    if dropped:
        parts.append(f"dropped {dropped}")
    if impostors:
        parts.append(f"impostors on the topics of {impostors}")
    if nb.other_runs:
        parts.append(f"another run active ({len(nb.other_runs)})")
    if foreign:
        parts.append(f"foreign publishers {sorted(foreign)}")
    values = tuple((f"rejected.{k}", str(v)) for k, v in sorted(nb.rejected.items())) + (
        ("rejected", str(bad)), ("step", str(step)), ("max_age_steps", str(max_age)),
        ("stale", _ids(stale)), ("lost", _ids(lost)), ("dropped", _ids(dropped)),
        ("impostors", _ids(impostors)), ("foreign_publishers", ",".join(sorted(foreign))),
        ("middleware_lost", str(middleware_lost)))
    return Report(level, "; ".join(parts), values)


_U32 = struct.Struct("<I")
_STAMP = struct.Struct("<iI")
#: CDR little-endian encapsulation (what rclpy's serializer writes first).
_HEADER = b"\x00\x01\x00\x00"
#: Padding to the next multiple of 4, by the length modulo 4.
_PAD = (b"", b"\0\0\0", b"\0\0", b"\0")
#: Encoded strings (length, bytes, NUL) seen before: names, keys and most values repeat every round.
_ENCODED: dict[str, bytes] = {}
_MAX_ENCODED = 1 << 16


def _piece(text: str) -> bytes:
    piece = _ENCODED.get(text)
    if piece is None:
        data = text.encode("utf-8") + b"\0"
        piece = _U32.pack(len(data)) + data
        if len(_ENCODED) < _MAX_ENCODED:
            _ENCODED[text] = piece
    return piece


def encode_statuses(sec: int, nanosec: int, statuses: list[tuple[int, str, str, str, tuple]]) -> bytes:
    """A serialized ``diagnostic_msgs/DiagnosticArray`` of ``(level, name, message, hardware_id, values)``.

    The bytes ``rclpy.serialization.serialize_message`` writes for the same message (tested),
    made without building one Python message object per status and key: a process of 1024
    agents sends one such array per second.
    """
    buf = bytearray(_STAMP.pack(sec, nanosec))
    buf += _piece("")                                  # header.frame_id
    buf += _PAD[len(buf) & 3]
    buf += _U32.pack(len(statuses))
    for level, name, message, hardware_id, values in statuses:
        buf.append(level)
        for text in (name, message, hardware_id):
            buf += _PAD[len(buf) & 3]
            buf += _piece(text)
        buf += _PAD[len(buf) & 3]
        buf += _U32.pack(len(values))
        for key, value in values:
            buf += _PAD[len(buf) & 3]
            buf += _piece(key)
            buf += _PAD[len(buf) & 3]
            buf += _piece(value)
    return _HEADER + bytes(buf)
