"""Authentication of the run's messages and their CDR bytes, without rclpy.

Every message the computation or the verdict depends on is a ``std_msgs`` message
whose values name its run and its sender; with a key, a MAC (keyed BLAKE2b-256, RFC 7693) over a
kind tag and those values travels beside them, so a message is bound to its kind, its
run and its sender, and nothing forged or copied from another kind is taken:

========== ============================ ===============================================
kind       message                      the values the MAC covers
========== ============================ ===============================================
coupling   Float64MultiArray            ``agent, run, epoch, step, t, lambda, z``
plant      Float64MultiArray            ``step, t, y|u, run, agent, incarnation``
telemetry  Float64MultiArray            every telemetry field (``run`` and ``epoch`` in)
status     String                       ``text|run|agent|epoch``
========== ============================ ===============================================

On a ``Float64MultiArray`` the MAC is the label ``blake2b-256:<hex>`` of
``layout.dim[1]``; on a ``String`` it is the last ``|``-separated field.

:class:`RawLayout` writes and reads the CDR serialization of such a
``Float64MultiArray`` directly (little endian, our own layout), so the signed hot
path builds no message object; :func:`~.codec.read_multiarray` reads any other layout without ROS.
"""
from __future__ import annotations

import hashlib
import hmac
import struct

#: Keyed BLAKE2b is a MAC by design and, in CPython, a third of HMAC-SHA256's cost per sample.
HMAC_PREFIX = "blake2b-256:"
#: The hex digits of a MAC.
DIGEST_HEX = 64
#: The encapsulation of a serialized message: plain CDR, little endian.
CDR_LE = b"\x00\x01\x00\x00"


def kind_tag(kind: str) -> bytes:
    """The bytes a MAC of ``kind`` starts with: the kind's name and a NUL."""
    return kind.encode() + b"\0"


class Signer:
    """The MAC (keyed BLAKE2b-256) of a kind tag and a tuple of doubles under the run's key."""

    def __init__(self, key: bytes) -> None:
        if len(key) > hashlib.blake2b.MAX_KEY_SIZE:
            key = hashlib.sha256(key).digest()
        self._base = hashlib.blake2b(key=key, digest_size=32)

    def digest(self, kind: str, values) -> str:
        """The hex MAC of ``values`` (packed as little-endian doubles) for messages of ``kind``."""
        return self.digest_packed(kind_tag(kind), struct.pack(f"<{len(values)}d", *values))

    def digest_packed(self, prefix: bytes, packed: bytes) -> str:
        """:meth:`digest` of values already packed, ``prefix`` being :func:`kind_tag` of the kind."""
        h = self._base.copy()
        h.update(prefix + packed)
        return h.hexdigest()

    def text_digest(self, kind: str, text: str) -> str:
        """The hex MAC of a text message of ``kind``."""
        h = self._base.copy()
        h.update(kind_tag(kind) + text.encode())
        return h.hexdigest()

    def verify(self, kind: str, values, mac: str) -> bool:
        """Whether ``mac`` is this key's MAC of ``values`` (constant time)."""
        return hmac.compare_digest(mac, self.digest(kind, values))

    def sign_text(self, kind: str, text: str) -> str:
        """``text|<mac>``: a text message with its MAC appended."""
        return f"{text}|{self.text_digest(kind, text)}"

    def open_text(self, kind: str, signed: str) -> str | None:
        """The text of a message signed by :meth:`sign_text`, or None when the MAC is wrong or absent."""
        text, sep, mac = signed.rpartition("|")
        if not sep or len(mac) != DIGEST_HEX:
            return None
        return text if hmac.compare_digest(mac, self.text_digest(kind, text)) else None


def _string(text: str) -> bytes:
    raw = text.encode() + b"\0"
    return struct.pack("<I", len(raw)) + raw + b"\0" * (-len(raw) % 4)


def cdr_dim(label: str, size: int, stride: int) -> bytes:
    """The CDR bytes (little endian, aligned) of a ``std_msgs/MultiArrayDimension``."""
    return _string(label) + struct.pack("<II", size, stride)


class RawLayout:
    """The CDR bytes of a ``Float64MultiArray`` with our field layout and, signed, an HMAC label.

    ``encode`` writes what rclpy's serializer writes (padding zeroed); ``decode``
    reads back only bytes of exactly this shape and returns None for anything else,
    so the caller takes the general path for a foreign serialization.
    """

    def __init__(self, fields: tuple[str, ...], signed: bool) -> None:
        self.n = len(fields)
        self.signed = signed
        label = ",".join(fields)
        body = struct.pack("<I", 2 if signed else 1) + cdr_dim(label, self.n, self.n)
        if signed:
            body += struct.pack("<I", len(HMAC_PREFIX) + DIGEST_HEX + 1) + HMAC_PREFIX.encode()
            self._mac_at = len(CDR_LE) + len(body)
            tail = b"\0" + b"\0" * (-(len(HMAC_PREFIX) + DIGEST_HEX + 1) % 4) + struct.pack("<II", 0, 0)
        else:
            self._mac_at = 0
            tail = b""
        tail += struct.pack("<II", 0, self.n)        # data_offset, data length
        size_so_far = len(body) + (DIGEST_HEX if signed else 0) + len(tail)
        tail += b"\0" * (-size_so_far % 8)           # doubles align to 8 (after the encapsulation)
        self._head = CDR_LE + body
        self._tail = tail
        self._data = struct.Struct(f"<{self.n}d")
        self.size = len(self._head) + (DIGEST_HEX if signed else 0) + len(tail) + self._data.size

    def encode(self, values, mac: str = "") -> bytes:
        """The serialized message: ``values`` and (signed) the hex ``mac``."""
        return self.encode_packed(self._data.pack(*values), mac)

    def encode_packed(self, packed: bytes, mac: str = "") -> bytes:
        """:meth:`encode` of the values already packed (little-endian doubles)."""
        if self.signed:
            return self._head + mac.encode() + self._tail + packed
        return self._head + self._tail + packed

    def decode_signed(self, buf: bytes) -> tuple[tuple[float, ...], str, bytes] | None:
        """``(values, mac, packed values)`` of signed bytes of exactly this layout, else None."""
        if len(buf) != self.size or not buf.startswith(self._head):
            return None
        at = self._mac_at + DIGEST_HEX
        end = at + len(self._tail)
        mac = buf[self._mac_at:at]
        if buf[at:end] != self._tail or not mac.isascii():
            return None
        packed = buf[end:]
        return self._data.unpack(packed), mac.decode("ascii"), packed

    def decode(self, buf: bytes) -> tuple[tuple[float, ...], str] | None:
        """``(values, mac)`` of bytes of exactly this layout (mac '' unsigned), else None."""
        if len(buf) != self.size or not buf.startswith(self._head):
            return None
        if self.signed:
            at = self._mac_at + DIGEST_HEX
            if buf[at:at + len(self._tail)] != self._tail:
                return None
            try:
                mac = buf[self._mac_at:at].decode("ascii")
            except UnicodeDecodeError:
                return None
            return self._data.unpack_from(buf, at + len(self._tail)), mac
        if buf[len(self._head):len(self._head) + len(self._tail)] != self._tail:
            return None
        return self._data.unpack_from(buf, len(self._head) + len(self._tail)), ""
