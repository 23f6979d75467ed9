"""Encoding of the network's messages in standard std_msgs types, and their checks.

Coupling (``std_msgs/Float64MultiArray``), ``data`` =
``[agent, run, epoch, step, t, lambda, z]``, named in ``layout.dim[0].label``;
with authentication on, ``layout.dim[1].label`` = ``blake2b-256:<hex>``, the
MAC of :mod:`.signing` over the packed data (run and epoch included). What
``run`` and ``epoch`` mean and which samples an agent takes is
:mod:`.protocol`'s business. Signed or not, the agents' own samples take the
raw path both ways.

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
import hmac
import math
import struct
from dataclasses import dataclass

from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from .core.wire import (COUPLING_FIELDS, INPUT_FIELDS, PLANT_FIELDS, TELEMETRY_FIELDS,  # noqa: F401 - re-exported
                        bundle_topic, coupling_topic, status_topic, telemetry_topic)
from .protocol import MAX_MAGNITUDE, Rejected, Sample, check_values  # noqa: F401 - re-exported
from .signing import _CDR_LE, _DIGEST_HEX, HMAC_PREFIX, RawLayout, Signer, _dim, kind_tag

#: Telemetry is for people and the monitor, so it never throttles the coupling: an agent sends
#: at most every TELEMETRY_MIN_PERIOD_S, and the whole network at most TELEMETRY_BUDGET_HZ.
TELEMETRY_MIN_PERIOD_S = 0.02
TELEMETRY_BUDGET_HZ = 200.0
#: A coupling message is a few hundred bytes; anything much larger is refused unread.
MAX_COUPLING_BYTES = 1024


def telemetry_period(n_agents: int) -> float:
    """Shortest wall-clock time between two telemetry messages of one agent in a network of n."""
    return max(TELEMETRY_MIN_PERIOD_S, n_agents / TELEMETRY_BUDGET_HZ)


def _layout(fields: tuple[str, ...]) -> MultiArrayDimension:
    return MultiArrayDimension(label=",".join(fields), size=len(fields), stride=len(fields))


_RAW_DATA = struct.Struct(f"<{len(COUPLING_FIELDS)}d")


def _raw_head() -> bytes:
    """The CDR bytes of an unsigned coupling message before its doubles (layout, offset, length)."""
    msg = Float64MultiArray(data=array.array("d", [0.0] * len(COUPLING_FIELDS)))
    msg.layout.dim = [_layout(COUPLING_FIELDS)]
    return bytes(serialize_message(msg))[:-_RAW_DATA.size]


_RAW_HEAD = _raw_head()
_RAW_AT = len(_RAW_HEAD)
_RAW_SIZE = _RAW_AT + _RAW_DATA.size
_COUPLING_TAG = kind_tag("coupling")
_TELEMETRY_TAG = kind_tag("telemetry")


_SIGNERS: dict[bytes, Signer] = {}
_RAW_SIGNED = RawLayout(COUPLING_FIELDS, signed=True)


def signer(key: bytes) -> Signer:
    """The (cached) :class:`Signer` of a key."""
    s = _SIGNERS.get(key)
    if s is None:
        if len(_SIGNERS) > 8:
            _SIGNERS.clear()
        s = _SIGNERS[key] = Signer(key)
    return s


def _digest(key: bytes, values) -> str:
    return signer(key).digest("coupling", values)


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
        msg.layout.dim.append(MultiArrayDimension(label=HMAC_PREFIX + _digest(key, values), size=0, stride=0))
    return msg


def encode_coupling_raw(agent: int, run: int, epoch: int, step: int, t: float, lam: float, z: float,
                        key: bytes | None = None) -> bytes:
    """The serialized form of :func:`encode_coupling`, for ``Publisher.publish(bytes)``; signed with ``key``."""
    packed = _RAW_DATA.pack(float(agent), float(run), float(epoch), float(step), float(t), float(lam), float(z))
    if key is None:
        return _RAW_HEAD + packed
    return _RAW_SIGNED.encode_packed(packed, signer(key).digest_packed(_COUPLING_TAG, packed))


def decode_coupling_raw(buf: bytes, expected_agent: int, run: int, key: bytes | None = None) -> Sample:
    """Validate a neighbour's serialized coupling message; raises :class:`Rejected`.

    Oversized buffers are refused unread. The common case (our own layout, little
    endian, no key) is read in place; everything else is deserialized and goes
    through :func:`decode_coupling`.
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
    try:
        msg = deserialize_message(buf, Float64MultiArray)
    except Exception:  # noqa: BLE001 - whatever the middleware says, the bytes are unusable
        raise Rejected("malformed") from None
    return decode_coupling(msg, expected_agent, run, key)


def decode_coupling(msg: Float64MultiArray, expected_agent: int, run: int, key: bytes | None = None) -> Sample:
    """Validate a neighbour's coupling message; raises :class:`Rejected`."""
    data = msg.data
    if len(data) != len(COUPLING_FIELDS):
        raise Rejected("length", f"{len(data)} values, expected {len(COUPLING_FIELDS)}")
    values = tuple(float(v) for v in data)
    if key is not None:
        if not all(math.isfinite(v) for v in values):
            raise Rejected("nonfinite")
        label = msg.layout.dim[-1].label if msg.layout.dim else ""
        if not label.startswith(HMAC_PREFIX) or not hmac.compare_digest(
                label[len(HMAC_PREFIX):], _digest(key, values)):
            raise Rejected("auth")
    return check_values(values, expected_agent, run)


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


_TEL_DATA = struct.Struct(f"<{len(TELEMETRY_FIELDS)}d")
_TEL_RAW = {False: RawLayout(TELEMETRY_FIELDS, signed=False), True: RawLayout(TELEMETRY_FIELDS, signed=True)}


def encode_telemetry_raw(values: tuple[float, ...], key: bytes | None = None) -> bytes:
    """The serialized form of :func:`encode_telemetry`, for ``Publisher.publish(bytes)``: no message object."""
    packed = _TEL_DATA.pack(*values)
    if key is None:
        return _TEL_RAW[False].encode_packed(packed)
    return _TEL_RAW[True].encode_packed(packed, signer(key).digest_packed(_TELEMETRY_TAG, packed))


def decode_telemetry(msg: Float64MultiArray) -> dict[str, float] | None:
    """A telemetry message's fields by name; None when its length is not ours."""
    if len(msg.data) != len(TELEMETRY_FIELDS):
        return None
    return dict(zip(TELEMETRY_FIELDS, (float(v) for v in msg.data)))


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
        body = struct.pack("<I", 3 if signed else 2) + _dim(BUNDLE_ROWS_LABEL, rows, n) \
            + _dim(",".join(COUPLING_FIELDS), _ROW, _ROW)
        self.mac_at = 0
        tail = b""
        if signed:
            body += struct.pack("<I", len(HMAC_PREFIX) + _DIGEST_HEX + 1) + HMAC_PREFIX.encode()
            self.mac_at = len(_CDR_LE) + len(body)
            tail = b"\0" + b"\0" * (-(len(HMAC_PREFIX) + _DIGEST_HEX + 1) % 4) + struct.pack("<II", 0, 0)
        tail += struct.pack("<II", 0, n)
        tail += b"\0" * (-(len(body) + (_DIGEST_HEX if signed else 0) + len(tail)) % 8)
        self.head, self.tail = _CDR_LE + body, tail
        self.data = struct.Struct(f"<{n}d")
        self.size = len(self.head) + (_DIGEST_HEX if signed else 0) + len(tail) + self.data.size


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
    """A bundle's doubles, its shape and MAC checked: in place when the bytes are ours, else deserialized."""
    signed = key is not None
    fixed = _raw_bundle(0, signed).size
    rows, extra = divmod(len(buf) - fixed, 8 * _ROW)
    if 0 < rows <= len(members) and not extra:
        raw = _raw_bundle(rows, signed)
        at = raw.mac_at + _DIGEST_HEX if signed else len(raw.head)
        if buf.startswith(raw.head) and buf[at:at + len(raw.tail)] == raw.tail:
            packed = buf[at + len(raw.tail):]
            if signed:
                mac = buf[raw.mac_at:at]
                if not hmac.compare_digest(mac, signer(key).digest_packed(_BUNDLE_TAG, packed).encode()):
                    raise Rejected("auth")
            return raw.data.unpack(packed)
    try:
        msg = deserialize_message(buf, Float64MultiArray)
    except Exception:  # noqa: BLE001 - whatever the middleware says, the bytes are unusable
        raise Rejected("malformed") from None
    dims, data = msg.layout.dim, msg.data
    n = len(data)
    if len(dims) < 2 or dims[0].label != BUNDLE_ROWS_LABEL or dims[1].size != _ROW or n % _ROW or not n \
            or dims[0].size * _ROW != n:
        raise Rejected("length", f"{n} values")
    values = tuple(data)
    if signed:
        label = dims[2].label if len(dims) > 2 else ""
        mac = signer(key).digest_packed(_BUNDLE_TAG, struct.pack(f"<{n}d", *values))
        if not label.startswith(HMAC_PREFIX) or not hmac.compare_digest(label[len(HMAC_PREFIX):], mac):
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
