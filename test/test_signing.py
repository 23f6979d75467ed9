"""The run's MACs and the raw CDR layout, against rclpy's own serializer and hashlib's BLAKE2b."""
import hashlib
import random
import struct

import pytest

from passcoord_ros.wire.signing import RawLayout, Signer

FIELDS = ("agent", "run", "epoch", "step", "t", "lambda", "z")
KEY = bytes(range(32))


def test_mac_is_keyed_blake2b_of_kind_and_packed_values():
    values = (2.0, 5.0, 7.0, 3.0, 0.03, 1.5, -2.25)
    want = hashlib.blake2b(b"coupling\0" + struct.pack("<7d", *values), key=KEY, digest_size=32).hexdigest()
    assert Signer(KEY).digest("coupling", values) == want
    assert Signer(KEY).verify("coupling", values, want)
    # bound to the kind and to every value
    assert not Signer(KEY).verify("telemetry", values, want)
    assert not Signer(KEY).verify("coupling", values[:-1] + (-2.2500000000000004,), want)
    assert not Signer(b"other" * 8).verify("coupling", values, want)


def test_signed_text_opens_only_with_its_kind_and_key():
    s = Signer(KEY)
    signed = s.sign_text("status", "done|123|2|456")
    assert s.open_text("status", signed) == "done|123|2|456"
    assert s.open_text("telemetry", signed) is None
    assert Signer(b"x" * 32).open_text("status", signed) is None
    assert s.open_text("status", "done|123|2|456") is None           # no MAC
    assert s.open_text("status", signed.replace("done", "leaving")) is None


def cdr_padding(buf: bytes) -> set[int]:
    """The positions of a serialized ``Float64MultiArray``'s alignment padding (CDR, little endian)."""
    pos, pads = 4, set()                   # after the encapsulation header; CDR aligns from there

    def align(n: int) -> None:
        nonlocal pos
        while (pos - 4) % n:
            pads.add(pos)
            pos += 1

    def u32() -> int:
        nonlocal pos
        align(4)
        pos += 4
        return struct.unpack_from("<I", buf, pos - 4)[0]
    for _ in range(u32()):                 # layout.dim: label (with its NUL), size, stride
        length = u32()
        pos += length
        u32()
        u32()
    u32()                                  # layout.data_offset
    if u32():                              # data: its doubles align to 8
        align(8)
    return pads


@pytest.mark.parametrize("signed", [False, True])
def test_raw_layout_is_what_rclpy_reads_and_writes(signed):
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray
    layout = RawLayout(FIELDS, signed)
    rng = random.Random(7)
    for _ in range(200):
        values = tuple(rng.uniform(-1e6, 1e6) for _ in FIELDS)
        mac = Signer(KEY).digest("coupling", values) if signed else ""
        buf = layout.encode(values, mac)
        msg = deserialize_message(buf, Float64MultiArray)
        assert tuple(msg.data) == values
        assert msg.layout.dim[0].label == ",".join(FIELDS)
        assert (msg.layout.dim[-1].label == "blake2b-256:" + mac) if signed else len(msg.layout.dim) == 1
        assert layout.decode(buf) == (values, mac)
        # rclpy's own bytes of that message: ours to the byte but in CDR's alignment padding, which
        # rclpy leaves as its buffer had it (ours is zeroed); such bytes go to the general path (None)
        written = bytes(serialize_message(msg))
        pads = cdr_padding(buf)
        assert len(written) == len(buf) and not any(buf[i] for i in pads)
        assert {i for i in range(len(buf)) if written[i] != buf[i]} <= pads
        assert layout.decode(written) == ((values, mac) if written == buf else None)


def test_raw_layout_refuses_other_shapes():
    signed, plain = RawLayout(FIELDS, True), RawLayout(FIELDS, False)
    values = tuple(float(i) for i in range(7))
    buf = signed.encode(values, "0" * 64)
    assert plain.decode(buf) is None
    assert signed.decode(plain.encode(values)) is None
    assert signed.decode(buf[:-1]) is None
    assert signed.decode(buf + b"\0") is None
    assert signed.decode(buf.replace(b"agent", b"agenT")) is None
    assert signed.decode(buf[:signed._mac_at] + b"\xff" * 64 + buf[signed._mac_at + 64:]) is None


def test_status_is_bound_to_its_run_sender_and_key():
    from passcoord_ros.wire.codec import decode_status, encode_status
    from passcoord_ros.protocol import Rejected

    def reason(data, agent=2, run=77, key=KEY):
        try:
            return decode_status(data, agent, run, key)
        except Rejected as r:
            return r.reason
    signed = encode_status("done", 2, 77, 123, KEY)
    assert reason(signed) == "done"
    assert reason(signed, run=78) == "run" and reason(signed, agent=3) == "sender"
    assert reason("done") == "auth"                                    # a bare forged "done"
    assert reason(encode_status("done", 2, 77, 123)) == "auth"         # well-formed, unsigned
    assert reason(encode_status("leaving", 2, 77, 123, b"wrong" * 8)) == "auth"
    assert reason(encode_status("failed: a|b", 2, 77, 123, KEY)) == "failed: a|b"
    assert reason("x" * 600) == "oversized"
    assert reason(encode_status("done", 2, 77, 123), key=None) == "done"     # without a key: bound only
    assert reason(encode_status("done", 2, 76, 123), key=None) == "run"


def test_plant_samples_are_bound_to_run_agent_and_key():
    """The message objects' check and the agents' raw one (ROS-free, on rclpy's bytes) agree on each."""
    from rclpy.serialization import serialize_message
    from passcoord_ros.wire.codec import decode_plant
    from passcoord_ros.core.wire import PLANT_FIELDS
    from passcoord_ros.wire.messages import check_stamped, encode_stamped
    from passcoord_ros.protocol import Rejected

    def checked(check):
        try:
            return check()
        except Rejected as r:
            return r.reason

    def reason(msg, agent=2, run=77, key=KEY):
        got = checked(lambda: check_stamped(msg, PLANT_FIELDS, agent, run, key))
        raw = checked(lambda: decode_plant(serialize_message(msg), agent, run, key))
        assert raw == (got if isinstance(got, str) else (list(got[0]), got[1]))
        return got
    good = encode_stamped(PLANT_FIELDS, 5, 0.05, 1.25, run=77, agent=2, incarnation=99, key=KEY)
    assert reason(good) == ((5.0, 0.05, 1.25), 99)
    assert reason(good, run=78) == "plant_run" and reason(good, agent=3) == "plant_sender"
    assert reason(encode_stamped(PLANT_FIELDS, 5, 0.05, 1e8)) == "plant_auth"          # the bare forgery
    assert reason(encode_stamped(PLANT_FIELDS, 2**40, 0.05, 10.0, run=77, agent=2, incarnation=99,
                                 key=b"guess" * 8)) == "plant_auth"
    forged = encode_stamped(PLANT_FIELDS, 5, 0.05, 1.25, run=77, agent=2, incarnation=99, key=KEY)
    forged.data[2] = 50.0
    assert reason(forged) == "plant_auth"
    assert reason(encode_stamped(PLANT_FIELDS, 5, 0.05, 1.25), key=None) == ((5.0, 0.05, 1.25), None)
    assert checked(lambda: decode_plant(b"\1\0\0\0", 2, 77)) == "plant_malformed"       # not plain CDR
    assert checked(lambda: decode_plant(b"\0\1\0\0" + bytes(2048), 2, 77)) == "plant_oversized"
