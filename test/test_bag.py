"""The recorder's bag (``spawn --bag``), read back with the ``mcap`` package, not with the writer.

What it wrote stays a readable MCAP when the writer is killed (everything up to the last complete
chunk), a full disk is one line naming the bag and exit 3, ``plot`` reads any complete bag directory
whatever its name (``x.bag`` included) and does so without rclpy, and the bag carries /rosout and
the QoS each topic was offered with.
"""
from __future__ import annotations

import contextlib
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message

from passcoord_ros.core.wire import TELEMETRY_FIELDS

from rosutil import ROOT, finish, fresh_domain, pids_matching, start_passcoord, wait_for

#: A child that writes telemetry messages (every TELEMETRY_FIELDS value) through BagWriter as fast as it can, printing
#: "complete count" each time a chunk is closed (flushed).
WRITER = """
import sys
from pathlib import Path
import numpy as np
from rosbags.typesys import Stores, get_typestore
from passcoord_ros.core.bag import BagWriter
store = get_typestore(Stores.ROS2_JAZZY)
F, L = store.types["std_msgs/msg/Float64MultiArray"], store.types["std_msgs/msg/MultiArrayLayout"]
w = BagWriter(Path(sys.argv[1]))
c = w.connection("/t/agent_1/telemetry", "std_msgs/msg/Float64MultiArray")
limit = int(sys.argv[2]) if len(sys.argv) > 2 else None
k = 0
while limit is None or k < limit:
    values = [1.0, k, 0.01 * k, 3.0 + k % 7, 0.5, 0.0, 1.0, 0.25, 0.0, 0.0, 0.0, 2.0, 7.0, 1.0]
    data = store.serialize_cdr(F(layout=L(dim=[], data_offset=0), data=np.array(values)),
                               "std_msgs/msg/Float64MultiArray")
    done = w.complete
    w.write(c, 1_000_000 + k, data)
    k += 1
    if w.complete != done:
        print(w.complete, w.count, flush=True)
w.close()
print("closed", w.count, flush=True)
"""


def doubles(data: bytes, n: int) -> tuple[float, ...]:
    """The last ``n`` doubles of a little-endian CDR Float64MultiArray (its data sequence)."""
    return struct.unpack(f"<{n}d", bytes(data[-8 * n:]))


def stream_messages(path: Path) -> tuple[dict[int, str], list[Message], bool]:
    """Every record of an MCAP file up to where it ends or is cut off: channels, messages, whether cut."""
    channels: dict[int, str] = {}
    messages: list[Message] = []
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    messages.append(rec)
        except EndOfFile:
            return channels, messages, True
    return channels, messages, False


def writer(bag: Path, *args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-c", WRITER, str(bag), *args], stdout=subprocess.PIPE, text=True,
                            env=env, **kw)


def test_a_killed_writer_leaves_every_complete_chunk_readable(tmp_path):
    bag = tmp_path / "killed"
    proc = writer(bag)
    reported = []
    try:
        while len(reported) < 4:
            line = proc.stdout.readline()
            assert line, "the writer ended early"
            reported.append(tuple(int(v) for v in line.split()))
    finally:
        proc.kill()
        proc.wait(30)
    complete = reported[-1][0]                      # flushed before it was printed
    channels, messages, cut = stream_messages(bag / "killed.mcap")
    assert cut and channels == {1: "/t/agent_1/telemetry"}
    assert len(messages) >= complete
    steps = [doubles(m.data, len(TELEMETRY_FIELDS))[1] for m in messages]
    assert steps == list(range(len(messages)))      # in order, none lost before the open chunk
    assert all(m.log_time == 1_000_000 + k for k, m in enumerate(messages))
    # passcoord plot says what happened in one line (the summary and metadata.yaml never came)
    proc = subprocess.run([sys.executable, "-m", "passcoord_ros.cli", "plot", str(bag), "-o", str(tmp_path / "p.png")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert "the recording did not finish" in proc.stderr


def test_a_closed_bag_is_a_whole_mcap_and_reads_without_rclpy(tmp_path):
    bag = tmp_path / "run.bag"                      # a ROS 2 bag directory whatever its name says
    proc = writer(bag, "3000")
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0 and out.splitlines()[-1] == "closed 3000"
    with open(bag / "run.bag.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 3000
        got = [doubles(m.data, len(TELEMETRY_FIELDS))[1] for _, _, m in reader.iter_messages()]
    assert got == list(range(3000))
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == 3000 and meta["relative_file_paths"] == ["run.bag.mcap"]
    code = ("import sys; sys.modules['rclpy'] = None\n"
            "from passcoord_ros.core.plot import plot_record, read_bag\n"
            f"data = read_bag({str(bag)!r})\n"
            "assert data['t'].size == 3000 and set(data['agent'].tolist()) == {1.0}, data\n"
            f"plot_record({str(bag)!r}, {str(tmp_path / 'bag.png')!r})\n"
            "assert not any(m.startswith(('rclpy', 'std_msgs')) for m in sys.modules if sys.modules[m] is not None)\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "bag.png").stat().st_size > 10_000


@contextlib.contextmanager
def small_disk(tmp_path: Path, size: str = "1m"):
    """A directory on a tmpfs of ``size`` (needs root); None when it cannot be mounted."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        yield None
        return
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def _limit_file_size():
    import resource
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)      # EFBIG instead of the signal
    resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))


def test_a_full_disk_leaves_the_complete_chunks_and_names_the_bag(tmp_path):
    with small_disk(tmp_path) as disk:
        bag = (disk or tmp_path) / "full"
        proc = writer(bag, stderr=subprocess.PIPE, **({} if disk else {"preexec_fn": _limit_file_size}))
        out, err = proc.communicate(timeout=120)
        assert proc.returncode != 0 and "closed" not in out
        complete = int(out.split()[-2])
        channels, messages, cut = stream_messages(bag / "full.mcap")
    assert cut and len(messages) >= complete > 0
    why = "No space left on device" if disk else "File too large"
    assert err.splitlines()[-1].startswith(f"passcoord_ros.core.bag.BagFailed: bag: {bag}: cannot write: {why} "
                                           f"(the MCAP is readable up to its last complete chunk, "), err


def test_the_recorder_on_a_full_disk_says_one_line_and_exits_3(tmp_path, ros_node):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray
    node, domain, ctx = ros_node
    scenario = ROOT / "config" / "inventory.yaml"
    with small_disk(tmp_path) as disk:
        if disk is None:
            pytest.skip("needs root for a small tmpfs")
        bag = disk / "run.bag"
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                   PYTHONPATH=str(ROOT))
        rec = subprocess.Popen([sys.executable, "-m", "passcoord_ros.bag_node", "--ros-args", "-p",
                                f"scenario:={scenario}", "-p", f"bag:={bag}"], env=env, stderr=subprocess.PIPE,
                               text=True)
        try:
            qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
            pub = node.create_publisher(Float64MultiArray, "/inventory/agent_1/coupling", qos)
            wait_for(lambda: pub.get_subscription_count() > 0, 30, "the recorder's subscription")
            msg = Float64MultiArray(data=[0.5] * 1000)              # 8 kB: the 1 MB disk is full after ~130
            deadline = time.monotonic() + 60
            while rec.poll() is None and time.monotonic() < deadline:
                pub.publish(msg)
                time.sleep(0.002)
            code = rec.wait(30)
            err = rec.stderr.read()
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait(10)
    assert code == 3, err
    lines = err.splitlines()
    assert "Traceback" not in err and lines[0].startswith(f"error: bag: {bag}: cannot write: No space left on device")
    assert lines[1:] == [lines[1]] and lines[1].startswith("bag: ") and lines[1].endswith(" messages")


def test_the_run_bag_has_rosout_the_offered_qos_and_plots_under_a_bag_name(network, tmp_path):
    scenario, bag = network / "inventory.yaml", tmp_path / "x.bag"
    code, out, err = finish(start_passcoord("spawn", str(scenario), "--t-final", "2", "--bag", str(bag),
                                            "--domain-id", str(fresh_domain())), 180)
    assert code in (0, 1), err
    with open(bag / "x.bag.mcap", "rb") as f:
        reader = make_reader(f)
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
        counts = reader.get_summary().statistics.channel_message_counts
        ys = [m for _, c, m in reader.iter_messages(topics=["/inventory/y_star"])]
    assert "/rosout" in channels and counts[channels["/rosout"].id] > 0
    assert {f"/inventory/agent_{i}/coupling" for i in (1, 2, 3, 4)} <= set(channels)
    assert ys and doubles(ys[-1].data, 4) == pytest.approx((4.57, 2.41, 1.69, 1.33), abs=5e-3)
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    offered = {t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
               for t in meta["topics_with_message_count"]}
    assert all(offered[t] for t in offered), offered                       # every topic says what it was offered
    for topic in ("/inventory/agent_1/coupling", "/inventory/y_star", "/inventory/agent_2/status"):
        assert {q["durability"] for q in offered[topic]} == {"transient_local"}, (topic, offered[topic])
        assert {q["reliability"] for q in offered[topic]} == {"reliable"}
    assert {q["durability"] for q in offered["/inventory/agent_1/telemetry"]} == {"volatile"}
    for c in channels.values():                                          # the MCAP channels carry it too
        assert "reliability" in c.metadata["offered_qos_profiles"], c.topic
    png = tmp_path / "x.png"
    code, _, err = finish(start_passcoord("plot", str(bag), "-o", str(png)), 120)
    assert code == 0 and png.stat().st_size > 10_000, err


def test_a_recorder_killed_mid_run_leaves_a_readable_mcap(network, tmp_path):
    """Kill the recorder a few seconds into a realtime run: its complete chunks decode.

    Realtime writes about 60 kB/s: chunks close every second, channels first; rosbags' own
    1 MiB chunk, with the schemas inside, would still be open.
    """
    scenario, bag = network / "inventory.yaml", tmp_path / "killed_bag"
    proc = start_passcoord("spawn", str(scenario), "--mode", "realtime", "--bag", str(bag),
                           "--domain-id", str(fresh_domain()))
    try:
        rec = wait_for(lambda: pids_matching(str(scenario), "passcoord_ros.bag_node"), 60, "the recorder")[0]
        mcap = bag / "killed_bag.mcap"
        wait_for(lambda: mcap.exists(), 90, "the recorder's bag")
        time.sleep(5.0)                                 # a few seconds of recording, then the fault
        os.kill(rec, signal.SIGKILL)
    finally:
        finish(proc, 180)
    channels, messages, cut = stream_messages(mcap)
    assert cut and messages
    coupling = [m for m in messages if channels[m.channel_id].endswith("/coupling")]
    assert coupling
    for m in coupling:                                  # each one decodes: [agent, run, epoch, step, t, lambda, z]
        agent, _, _, step, t, lam, z = doubles(m.data, 7)
        assert channels[m.channel_id] == f"/inventory/agent_{int(agent)}/coupling"
        assert t == pytest.approx(0.01 * step) and np.isfinite([lam, z]).all()
