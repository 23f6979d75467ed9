"""The hand-written CDR of telemetry and coupling is rclpy's serialization of the message form.

rclpy leaves CDR padding uninitialised, so the bytes are compared as rclpy reads them back, by
length, and where the doubles lie.
"""
from __future__ import annotations

import math

import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray

from passcoord_ros.messages import (TELEMETRY_FIELDS, Rejected, decode_coupling_raw, encode_coupling,
                                    encode_coupling_raw, encode_telemetry, encode_telemetry_raw)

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
