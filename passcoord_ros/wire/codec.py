"""The codec, ROS-free: the serialized bytes of coupling, telemetry, bundle and plant messages, status texts.

Each of these messages is a ``std_msgs/Float64MultiArray`` on the wire (the layouts of
:mod:`.core.wire`, the MAC of :mod:`.signing`). The agents write and read their CDR bytes
directly: :func:`encode_coupling_raw` and :func:`decode_coupling_raw`, :func:`encode_bundle`
and :func:`decode_bundle`, :func:`encode_telemetry_raw`, :func:`decode_plant` (an external
plant's output), with no message object and no rclpy. Bytes of our own layout are read in
place; any other valid serialization (a stock publisher's, one with an HMAC label, big
endian) is read by :func:`read_multiarray`, a plain-CDR reader of that one type, and checked
by the same rules. What a sample's ``run`` and ``epoch`` mean and which samples an agent
takes is :mod:`.protocol`'s business. A status (``std_msgs/String``) is a text:
:func:`encode_status` writes its ``data``, :func:`check_status` reads it. :mod:`.messages`
builds and reads the message objects, for what takes them (the monitor, plant nodes, tests).
"""
from __future__ import annotations

import hmac
import math
import struct
from dataclasses import dataclass
from typing import NamedTuple

from ..core.wire import COUPLING_FIELDS, PLANT_FIELDS, TELEMETRY_FIELDS
from ..protocol import Rejected, Sample, check_values
from .signing import CDR_LE, DIGEST_HEX, HMAC_PREFIX, RawLayout, Signer, cdr_dim, kind_tag

#: A coupling message is a few hundred bytes; anything much larger is refused unread.
MAX_COUPLING_BYTES = 1024

_SIGNERS: dict[bytes, Signer] = {}


def signer(key: bytes) -> Signer:
    """The (cached) :class:`Signer` of a key."""
    s = _SIGNERS.get(key)
    if s is None:
        if len(_SIGNERS) > 8:
            _SIGNERS.clear()
        s = _SIGNERS[key] = Signer(key)
    return s


# -- any Float64MultiArray: the general path ----------------------------------------------------

class Dim(NamedTuple):
    """One ``std_msgs/MultiArrayDimension``."""

    label: str
    size: int
    stride: int


class _Reader:
    """Plain CDR (either byte order) from ``buf``, aligned from the end of its encapsulation."""

    def __init__(self, buf: bytes, little: bool) -> None:
        self.buf, self.at = buf, 4
        self.u32 = struct.Struct("<I" if little else ">I")
        self.order = "<" if little else ">"

    def align(self, n: int) -> None:
        self.at += -(self.at - 4) % n

    def uint(self) -> int:
        self.align(4)
        (v,) = self.u32.unpack_from(self.buf, self.at)
        self.at += 4
        return v

    def string(self) -> str:
        n = self.uint()
        raw = self.buf[self.at:self.at + n]
        if len(raw) != n:
            raise ValueError("short string")
        self.at += n
        return (raw[:-1] if raw.endswith(b"\0") else raw).decode("utf-8")

    def doubles(self, n: int) -> tuple[float, ...]:
        if not n:
            return ()                     # an empty sequence is not aligned
        self.align(8)
        values = struct.unpack_from(f"{self.order}{n}d", self.buf, self.at)
        self.at += 8 * n
        return values


def read_multiarray(buf: bytes) -> tuple[tuple[Dim, ...], tuple[float, ...]] | None:
    """The dimensions and values of a serialized ``Float64MultiArray`` (plain CDR), or None for other bytes."""
    if len(buf) < 4 or buf[0] != 0 or buf[1] not in (0, 1):
        return None
    r = _Reader(buf, little=buf[1] == 1)
    try:
        n = r.uint()
        if 12 * n > len(buf):
            return None
        dims = tuple(Dim(r.string(), r.uint(), r.uint()) for _ in range(n))
        r.uint()                           # data_offset
        n = r.uint()
        if 8 * n > len(buf):
            return None
        return dims, r.doubles(n)
    except (struct.error, ValueError):     # short, or a label that is not UTF-8
        return None


def _label_mac(dims: tuple[Dim, ...], at: int) -> str:
    """The MAC in the label of dimension ``at`` (after the prefix), or '' when it carries none."""
    label = dims[at].label if len(dims) > at else ""
    return label[len(HMAC_PREFIX):] if label.startswith(HMAC_PREFIX) else ""


# -- coupling -----------------------------------------------------------------------------------

_RAW_DATA = struct.Struct(f"<{len(COUPLING_FIELDS)}d")
_RAW_PLAIN = RawLayout(COUPLING_FIELDS, signed=False)
_RAW_HEAD = _RAW_PLAIN.encode((0.0,) * len(COUPLING_FIELDS))[:-_RAW_DATA.size]
_RAW_AT = len(_RAW_HEAD)
_RAW_SIZE = _RAW_AT + _RAW_DATA.size
_RAW_SIGNED = RawLayout(COUPLING_FIELDS, signed=True)
_COUPLING_TAG = kind_tag("coupling")


def encode_coupling_raw(agent: int, run: int, epoch: int, step: int, t: float, lam: float, z: float,
                        key: bytes | None = None) -> bytes:
    """The serialized coupling message, for ``Publisher.publish(bytes)``; signed with ``key``.

    ``data`` = ``[agent, run, epoch, step, t, lambda, z]``, named in ``layout.dim[0].label``;
    with ``key`` the MAC is ``layout.dim[1].label``. Byte for byte what rclpy's serializer
    writes for ``messages.encode_coupling``.
    """
    packed = _RAW_DATA.pack(float(agent), float(run), float(epoch), float(step), float(t), float(lam), float(z))
    if key is None:
        return _RAW_HEAD + packed
    return _RAW_SIGNED.encode_packed(packed, signer(key).digest_packed(_COUPLING_TAG, packed))


def decode_coupling_raw(buf: bytes, expected_agent: int, run: int, key: bytes | None = None) -> Sample:
    """Validate a neighbour's serialized coupling message; raises :class:`Rejected`.

    Oversized buffers are refused unread. Our own layout (little endian) is read in
    place; everything else is read by :func:`read_multiarray` and goes through
    :func:`check_coupling`.
    """
    if len(buf) > MAX_COUPLING_BYTES:
        raise Rejected("oversized", f"{len(buf)} bytes")
    if key is None and len(buf) == _RAW_SIZE and buf.startswith(_RAW_HEAD):
        return check_values(_RAW_DATA.unpack_from(buf, _RAW_AT), expected_agent, run)
    if key is not None and (raw := _RAW_SIGNED.decode_signed(buf)) is not None:
        values, mac, packed = raw
        if not math.isfinite(sum(values)):
            raise Rejected("nonfinite")
        # the MAC covers the packed values: these very bytes (finite doubles unpack and pack back exactly)
        if not hmac.compare_digest(mac, signer(key).digest_packed(_COUPLING_TAG, packed)):
            raise Rejected("auth")
        return check_values(values, expected_agent, run)
    read = read_multiarray(buf)
    if read is None:
        raise Rejected("malformed")
    dims, values = read
    return check_coupling(values, _label_mac(dims, len(dims) - 1) if dims else "", expected_agent, run, key)


def check_coupling(values: tuple[float, ...], mac: str, expected_agent: int, run: int,
                   key: bytes | None = None) -> Sample:
    """A coupling message's ``values`` and the MAC its last label carries (or ''), checked; raises Rejected."""
    if len(values) != len(COUPLING_FIELDS):
        raise Rejected("length", f"{len(values)} values, expected {len(COUPLING_FIELDS)}")
    if key is not None:
        if not all(math.isfinite(v) for v in values):
            raise Rejected("nonfinite")
        if not mac or not hmac.compare_digest(mac, signer(key).digest("coupling", values)):
            raise Rejected("auth")
    return check_values(values, expected_agent, run)


# -- telemetry ----------------------------------------------------------------------------------

_TEL_DATA = struct.Struct(f"<{len(TELEMETRY_FIELDS)}d")
_TEL_RAW = {False: RawLayout(TELEMETRY_FIELDS, signed=False), True: RawLayout(TELEMETRY_FIELDS, signed=True)}
_TELEMETRY_TAG = kind_tag("telemetry")


def encode_telemetry_raw(values: tuple[float, ...], key: bytes | None = None) -> bytes:
    """The serialized telemetry message (``values`` in :data:`TELEMETRY_FIELDS` order), signed with ``key``."""
    packed = _TEL_DATA.pack(*values)
    if key is None:
        return _TEL_RAW[False].encode_packed(packed)
    return _TEL_RAW[True].encode_packed(packed, signer(key).digest_packed(_TELEMETRY_TAG, packed))


# -- bundles ------------------------------------------------------------------------------------

#: A bundle row is a whole coupling sample; the layout's first dimension counts the rows.
BUNDLE_ROWS_LABEL = "agents"
_BUNDLE_TAG = kind_tag("bundle")
_ROW = len(COUPLING_FIELDS)


def bundle_max_bytes(rows: int) -> int:
    """The largest bundle of ``rows`` samples accepted (headers, labels and a MAC, with room)."""
    return 512 + 8 * _ROW * rows


class _RawBundle:
    """The CDR bytes of a bundle of ``rows`` samples, as rclpy's serializer writes them (built once per size)."""

    def __init__(self, rows: int, signed: bool) -> None:
        n = rows * _ROW
        body = struct.pack("<I", 3 if signed else 2) + cdr_dim(BUNDLE_ROWS_LABEL, rows, n) \
            + cdr_dim(",".join(COUPLING_FIELDS), _ROW, _ROW)
        self.mac_at = 0
        tail = b""
        if signed:
            body += struct.pack("<I", len(HMAC_PREFIX) + DIGEST_HEX + 1) + HMAC_PREFIX.encode()
            self.mac_at = len(CDR_LE) + len(body)
            tail = b"\0" + b"\0" * (-(len(HMAC_PREFIX) + DIGEST_HEX + 1) % 4) + struct.pack("<II", 0, 0)
        tail += struct.pack("<II", 0, n)
        tail += b"\0" * (-(len(body) + (DIGEST_HEX if signed else 0) + len(tail)) % 8)
        self.head, self.tail = CDR_LE + body, tail
        self.data = struct.Struct(f"<{n}d")
        self.size = len(self.head) + (DIGEST_HEX if signed else 0) + len(tail) + self.data.size


_BUNDLES: dict[tuple[int, bool], _RawBundle] = {}


def _raw_bundle(rows: int, signed: bool) -> _RawBundle:
    raw = _BUNDLES.get((rows, signed))
    if raw is None:
        if len(_BUNDLES) > 64:
            _BUNDLES.clear()
        raw = _BUNDLES[rows, signed] = _RawBundle(rows, signed)
    return raw


def encode_bundle(samples, key: bytes | None = None) -> bytes:
    """The serialized ``Float64MultiArray`` of a bundle: ``samples`` (coupling samples) row after row.

    ``layout.dim[0]`` counts the rows (``agents``), ``dim[1]`` names a row's fields, and with
    ``key`` ``dim[2].label`` is the MAC (kind ``bundle``) over all the doubles. Written by
    hand, byte for byte what rclpy's serializer writes (no message object).
    """
    raw = _raw_bundle(len(samples), key is not None)
    packed = raw.data.pack(*[v for s in samples for v in s])
    if key is None:
        return raw.head + raw.tail + packed
    return raw.head + signer(key).digest_packed(_BUNDLE_TAG, packed).encode() + raw.tail + packed


def _bundle_values(buf: bytes, members: frozenset[int], key: bytes | None) -> tuple[float, ...]:
    """A bundle's doubles, its shape and MAC checked: in place when the bytes are ours, else read generally."""
    signed = key is not None
    fixed = _raw_bundle(0, signed).size
    rows, extra = divmod(len(buf) - fixed, 8 * _ROW)
    if 0 < rows <= len(members) and not extra:
        raw = _raw_bundle(rows, signed)
        at = raw.mac_at + DIGEST_HEX if signed else len(raw.head)
        if buf.startswith(raw.head) and buf[at:at + len(raw.tail)] == raw.tail:
            packed = buf[at + len(raw.tail):]
            if signed:
                mac = buf[raw.mac_at:at]
                if not hmac.compare_digest(mac, signer(key).digest_packed(_BUNDLE_TAG, packed).encode()):
                    raise Rejected("auth")
            return raw.data.unpack(packed)
    read = read_multiarray(buf)
    if read is None:
        raise Rejected("malformed")
    dims, values = read
    n = len(values)
    if len(dims) < 2 or dims[0].label != BUNDLE_ROWS_LABEL or dims[1].size != _ROW or n % _ROW or not n \
            or dims[0].size * _ROW != n:
        raise Rejected("length", f"{n} values")
    if signed:
        mac = signer(key).digest_packed(_BUNDLE_TAG, struct.pack(f"<{n}d", *values))
        label = _label_mac(dims, 2)
        if not label or not hmac.compare_digest(label, mac):
            raise Rejected("auth")
    return values


def decode_bundle(buf: bytes, members: frozenset[int], run: int, key: bytes | None = None) -> list[Sample]:
    """The samples of a bundle from the process of ``members``, each checked; raises :class:`Rejected`.

    Refused whole: more bytes than :func:`bundle_max_bytes` of ``members`` (unread), an
    unreadable message, a layout or length that is not a bundle's, a wrong or missing MAC
    (with ``key``), more rows than ``members``, a row of an agent not in ``members`` or one
    agent twice; each row then passes :func:`~.protocol.check_values` (its run, its numbers).
    """
    if len(buf) > bundle_max_bytes(len(members)):
        raise Rejected("oversized", f"{len(buf)} bytes")
    values = _bundle_values(buf, members, key)
    n = len(values)
    if n > _ROW * len(members):
        raise Rejected("length", f"{n // _ROW} rows from {len(members)} agents")
    if not math.isfinite(sum(values)):
        raise Rejected("nonfinite")
    samples, seen = [], set()
    for at in range(0, n, _ROW):
        row = values[at:at + _ROW]
        agent = row[0]
        if agent not in members or agent in seen:
            raise Rejected("sender", f"agent {agent:g} in a bundle of agents {sorted(members)}")
        seen.add(agent)
        samples.append(check_values(row, int(agent), run))
    return samples


# -- plant outputs and inputs -------------------------------------------------------------------

#: A plant output or input bound to its run: ``[step, t, value, run, agent, incarnation]``.
BOUND_FIELDS = ("run", "agent", "incarnation")


def check_stamped_values(values: tuple[float, ...], mac: str, fields: tuple[str, ...], agent: int, run: int,
                         key: bytes | None = None) -> tuple[tuple[float, ...], int | None]:
    """``([step, t, value] or [value], incarnation)`` of a plant message's ``values`` for ``agent`` in ``run``.

    ``mac`` is what the message's last label (of two or more) carries, or ''. With a key
    only the bound, signed form is taken; without one the bare forms of a hand-written
    driver (``[step, t, value]``, ``[value]``) too (incarnation None). Raises
    :class:`Rejected` with a ``plant_`` reason.
    """
    if len(values) != 6:
        if key is not None:
            raise Rejected("plant_auth", f"{len(values)} values, unsigned")
        return values, None
    if not all(math.isfinite(v) for v in values):
        raise Rejected("plant_nonfinite")
    if key is not None and not signer(key).verify("plant:" + fields[2], values, mac):
        raise Rejected("plant_auth")
    if values[4] != agent:
        raise Rejected("plant_sender", f"agent {values[4]:g}")
    if values[3] != run:
        raise Rejected("plant_run")
    return values[:3], int(values[5])


def decode_plant(buf: bytes, agent: int, run: int, key: bytes | None = None) -> tuple[list[float], int | None]:
    """Agent ``agent``'s serialized plant output as its values and the plant's incarnation (None: not named).

    Raises :class:`Rejected`; which incarnation is taken is :class:`~.protocol.PlantLink`'s rule.
    """
    if len(buf) > MAX_COUPLING_BYTES:
        raise Rejected("plant_oversized")
    read = read_multiarray(buf)
    if read is None:
        raise Rejected("plant_malformed")
    dims, values = read
    mac = _label_mac(dims, len(dims) - 1) if len(dims) > 1 else ""
    values, incarnation = check_stamped_values(values, mac, PLANT_FIELDS, agent, run, key)
    return list(values), incarnation


# -- status (std_msgs/String) ------------------------------------------------------------------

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
