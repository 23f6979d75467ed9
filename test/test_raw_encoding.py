"""The hand-written CDR of telemetry and coupling is rclpy's serialization of the message form.

rclpy leaves CDR padding uninitialised, so the bytes are compared as rclpy reads them back, by
length, and where the doubles lie.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from passcoord_ros.wire.codec import decode_coupling_raw, encode_coupling_raw, encode_telemetry_raw, read_multiarray
from passcoord_ros.core.wire import TELEMETRY_FIELDS
from passcoord_ros.wire.messages import encode_coupling, encode_telemetry
from passcoord_ros.protocol import Rejected

KEY = b"k" * 32


def same_message(ours: bytes, msg: Float64MultiArray) -> bool:
    theirs = bytes(serialize_message(msg))
    n = 8 * len(msg.data)
    return len(ours) == len(theirs) and ours[-n:] == theirs[-n:] and deserialize_message(ours, type(msg)) == msg


@pytest.mark.parametrize("key", [None, KEY])
def test_raw_telemetry_is_the_serialized_message(key):
    values = tuple(float(i) * 1.25 - 3.0 for i in range(len(TELEMETRY_FIELDS)))
    values = (7.0, 12.0, -0.0, math.pi, *values[4:])
    assert same_message(encode_telemetry_raw(values, key), encode_telemetry(values, key))


@pytest.mark.parametrize("key", [None, KEY])
def test_raw_coupling_is_the_serialized_message_and_decodes_back(key):
    fields = (3, 2 ** 47 + 5, 1_700_000_000_123_456, 41, 0.41, -1.5e-300, -0.0)
    raw = encode_coupling_raw(*fields, key=key)
    assert same_message(raw, encode_coupling(*fields, key=key))
    assert tuple(decode_coupling_raw(raw, 3, fields[1], key)) == fields


def test_a_signed_coupling_with_one_changed_byte_is_refused():
    raw = bytearray(encode_coupling_raw(3, 9, 7, 5, 0.05, 0.5, 0.25, key=KEY))
    for at in (len(raw) - 1, len(raw) - 56, 60):   # a value, the first value, the MAC
        forged = bytearray(raw)
        forged[at] ^= 0x01
        with pytest.raises(Rejected):
            decode_coupling_raw(bytes(forged), 3, 9, KEY)
    forged = bytearray(raw)
    forged[60] = 0xC3                              # not ASCII: the general path refuses it too
    with pytest.raises(Rejected):
        decode_coupling_raw(bytes(forged), 3, 9, KEY)


def test_the_general_path_reads_any_serialized_array_as_rclpy_does_and_refuses_what_it_cannot_read():
    """:func:`read_multiarray` (ROS-free) against rclpy's deserializer: random arrays, their prefixes, noise."""
    rng = np.random.default_rng(26)
    labels = ["", "agent,run,epoch,step,t,lambda,z", "agents", "blake2b-256:" + "ab" * 32, "ä→x", "a" * 301]
    for _ in range(300):
        msg = Float64MultiArray(data=[float(v) for v in rng.normal(size=int(rng.integers(0, 40))) * 10.0 ** 5])
        msg.layout.dim = [MultiArrayDimension(label=labels[int(rng.integers(len(labels)))],
                                              size=int(rng.integers(0, 2 ** 32)), stride=int(rng.integers(0, 99)))
                          for _ in range(int(rng.integers(0, 4)))]
        msg.layout.data_offset = int(rng.integers(0, 9))
        buf = bytes(serialize_message(msg))
        dims, values = read_multiarray(buf)
        assert [tuple(d) for d in dims] == [(d.label, d.size, d.stride) for d in msg.layout.dim]
        assert values == tuple(msg.data)
        for cut in (buf[:int(rng.integers(0, len(buf)))], buf[:len(buf) - 1]):    # (rclpy pads the end to 8)
            assert_read_as_rclpy_reads(cut)
        assert_read_as_rclpy_reads(bytes(rng.integers(0, 256, size=int(rng.integers(0, 300)), dtype=np.uint8)))


def assert_read_as_rclpy_reads(buf: bytes) -> None:
    try:
        msg = deserialize_message(buf, Float64MultiArray)
    except Exception:  # noqa: BLE001 - whatever it raises, the bytes are unusable
        msg = None
    read = read_multiarray(buf)
    assert (read is None) == (msg is None), buf.hex()
    if msg is not None:
        assert read == (tuple((d.label, d.size, d.stride) for d in msg.layout.dim), tuple(msg.data)), buf.hex()
