"""Bundles: the layout, what each process sends and reads, and the bundle's bytes, hostile ones included."""
from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from passcoord_ros.agent.bundle import flat_layout, parse_layout, process_bundles
from passcoord_ros.core.errors import UsageError
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.wire.codec import bundle_max_bytes, decode_bundle, encode_bundle
from passcoord_ros.core.wire import COUPLING_FIELDS
from passcoord_ros.protocol import Rejected
from passcoord_ros.wire.signing import HMAC_PREFIX, Signer, kind_tag

CONFIG = Path(__file__).resolve().parent.parent / "config"
KEY = b"k" * 32
RUN = 77


def rows(agents, step=5, run=RUN):
    return [(a, run, 1000 + a, step, step * 0.01, 0.5 * a - 1.0, -0.25 * a) for a in agents]


# -- the layout ---------------------------------------------------------------------------------

def test_a_layout_reads_back_as_written():
    groups = ((1, 2, 5), (3, 4))
    assert flat_layout(groups) == [1, 2, 5, 0, 3, 4]
    assert parse_layout([1, 2, 5, 0, 3, 4], range(1, 6)) == groups
    assert parse_layout([0], range(1, 6)) == ()           # the parameter's default: none


@pytest.mark.parametrize("value,message", [
    ([1, 2, 0, 9, 3], "agent 9 is not in the scenario"),
    ([1, 2, 0, 2, 3], "agent 2 is listed twice"),
    ([1, 2, 0, 3], "process [3] has one agent"),
])
def test_a_bad_layout_is_refused_in_one_line(value, message):
    with pytest.raises(UsageError) as exc:
        parse_layout(value, range(1, 5))
    assert message in str(exc.value) and "\n" not in str(exc.value)
    assert str(exc.value).startswith("parameter bundle_layout: ")


def test_each_process_reads_the_bundles_of_the_processes_it_neighbours():
    scn = load_scenario(CONFIG / "inventory.yaml")            # Fig. 1: 1-2, 2-3, 2-4, 3-4
    nbrs = {i: [j for j, _ in scn.agent(i).neighbours] for i in scn.ids}
    layout = ((1, 2), (3, 4))
    a, b = (process_bundles(layout, g, nbrs) for g in layout)
    assert (a.first, a.senders, dict(a.sources), dict(a.via)) == (1, (2,), {3: frozenset({3, 4})}, {3: 3, 4: 3})
    assert (b.first, b.senders, dict(b.sources), dict(b.via)) == (3, (3, 4), {1: frozenset({1, 2})}, {2: 1})
    assert a.reached(1, nbrs[1]) == frozenset() and a.reached(2, nbrs[2]) == {3, 4}
    # a process the layout does not list sends and reads no bundles (its edges keep their topics)
    assert process_bundles(((3, 4),), (1, 2), nbrs) is None


def test_a_process_the_layout_lists_otherwise_is_refused():
    nbrs = {1: [2], 2: [1, 3], 3: [2]}
    with pytest.raises(UsageError, match=r"this process runs agents \[1, 2\], the layout lists \[\[1, 2, 3\]\]"):
        process_bundles(((1, 2, 3),), (1, 2), nbrs)


# -- the bytes ----------------------------------------------------------------------------------

@pytest.mark.parametrize("key", [None, KEY])
@pytest.mark.parametrize("n", [1, 2, 16])
def test_a_bundle_is_a_standard_message_and_reads_back_as_sent(key, n):
    sent = rows(range(1, n + 1))
    data = encode_bundle(sent, key)
    msg = deserialize_message(data, Float64MultiArray)           # what ros2 topic echo shows
    assert [d.label for d in msg.layout.dim[:2]] == ["agents", ",".join(COUPLING_FIELDS)]
    assert msg.layout.dim[0].size == n and list(msg.data) == [float(v) for r in sent for v in r]
    assert (len(msg.layout.dim) == 3) == (key is not None)
    members = frozenset(range(1, n + 2))
    assert [tuple(s) for s in decode_bundle(data, members, RUN, key)] == [tuple(map(type(0.0), r)) for r in sent]
    # another serialization of the same message (rclpy's, its padding not zeroed) reads the same
    assert decode_bundle(bytes(serialize_message(msg)), members, RUN, key) == decode_bundle(data, members, RUN, key)


def _message(values, labels=("agents", ",".join(COUPLING_FIELDS)), mac=None) -> bytes:
    msg = Float64MultiArray(data=[float(v) for v in values])
    n = len(values) // 7
    msg.layout.dim = [MultiArrayDimension(label=labels[0], size=n, stride=len(values)),
                      MultiArrayDimension(label=labels[1], size=7, stride=7)]
    if mac is not None:
        msg.layout.dim.append(MultiArrayDimension(label=mac))
    return bytes(serialize_message(msg))


def _signed(values, key=KEY) -> bytes:
    packed = struct.pack(f"<{len(values)}d", *values)
    return _message(values, mac=HMAC_PREFIX + Signer(key).digest_packed(kind_tag("bundle"), packed))


@pytest.mark.parametrize("case,data,reason", [
    ("wrong key", lambda: encode_bundle(rows([1, 2]), b"x" * 32), "auth"),
    ("unsigned", lambda: encode_bundle(rows([1, 2])), "auth"),
    ("one double changed", lambda: bytearray(encode_bundle(rows([1, 2]), KEY))[:-8] + struct.pack("<d", 9.0),
     "auth"),
    ("signed as a coupling sample", lambda: _message(
        [v for r in rows([1]) for v in r],
        mac=HMAC_PREFIX + Signer(KEY).digest("coupling", [float(v) for v in rows([1])[0]])), "auth"),
    ("a row of another process", lambda: _signed([float(v) for r in rows([1, 9]) for v in r]), "sender"),
    ("one agent twice", lambda: _signed([float(v) for r in rows([1, 1]) for v in r]), "sender"),
    ("more rows than agents", lambda: _signed([float(v) for r in rows([1, 2, 3, 4]) for v in r]), "length"),
    ("another run", lambda: _signed([float(v) for r in rows([1, 2], run=RUN + 1) for v in r]), "run"),
    ("not a bundle's layout", lambda: _message([float(v) for v in rows([1])[0]], labels=("x", "y")), "length"),
    ("a ragged row", lambda: _signed([float(v) for v in rows([1])[0]][:6]), "length"),
    ("nonfinite", lambda: _signed([math.nan] + [float(v) for v in rows([1])[0]][1:]), "nonfinite"),
    ("garbage", lambda: b"\x00\x01\x00\x00" + b"\xff" * 64, "malformed"),
    ("oversized", lambda: b"\x00" * (bundle_max_bytes(3) + 1), "oversized"),
])
def test_a_hostile_bundle_is_refused_whole_naming_the_reason(case, data, reason):
    with pytest.raises(Rejected) as exc:
        decode_bundle(bytes(data()), frozenset({1, 2, 3}), RUN, KEY)
    assert exc.value.reason == reason, case
