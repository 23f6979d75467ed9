"""The recorder's bag (``spawn --bag``), read back with the ``mcap`` package, not with the writer.

What it wrote stays a readable MCAP when the writer is killed (everything up to the last complete
chunk), a full disk is one line naming the bag and ends the bag, not the run, ``plot`` reads any complete bag directory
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

from rosutil import ROOT, finish, forger_qos, fresh_domain, pids_matching, start_passcoord, wait_for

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
    """Every record of an MCAP file up to where it ends or is cut off: channels, messages, whether cut.

    ``mcap``'s reader raises ``EndOfFile`` when a cut falls between records and ``struct.error``
    when it falls inside one (a short read of a fixed field); either is a cut only if the reader
    stopped at the end of the file, not inside it (that would be a corrupt record, and raises).
    """
    channels: dict[int, str] = {}
    messages: list[Message] = []
    with open(path, "rb") as f:
        try:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    messages.append(rec)
        except (EndOfFile, struct.error):
            if f.tell() != path.stat().st_size:
                raise
            return channels, messages, True
    return channels, messages, False


def coupling_on_disk(path: Path) -> bool:
    """Whether the (growing) MCAP file holds a coupling sample in a closed chunk already."""
    try:
        channels, messages, _ = stream_messages(path)
    except Exception:           # noqa: BLE001 - a record being written: nothing readable yet
        return False
    return any(channels.get(m.channel_id, "").endswith("/coupling") for m in messages)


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


class Lines:
    """A child's stderr lines, read as they come by a thread (a test waits for one of them)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        import threading
        self.lines: list[str] = []
        self.thread = threading.Thread(target=lambda: self.lines.extend(line.rstrip("\n") for line in proc.stderr),
                                       daemon=True)
        self.thread.start()

    def has(self, prefix: str) -> bool:
        return any(line.startswith(prefix) for line in list(self.lines))


def test_the_recorder_on_a_full_disk_ends_the_bag_not_itself_and_exits_4_when_stopped(tmp_path, ros_node):
    """Signed telemetry of the run fills a 256 kB disk: one error line, the recorder goes on; forgeries are counted."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.messages import check_telemetry, encode_telemetry
    from passcoord_ros.wire.qos import telemetry_qos
    node, domain, ctx = ros_node
    scenario, key_file, run = ROOT / "config" / "inventory.yaml", tmp_path / "run.key", 4242
    key_file.write_bytes(os.urandom(32).hex().encode())
    key_file.chmod(0o600)
    key = key_file.read_bytes().strip()
    with small_disk(tmp_path, "256k") as disk:
        if disk is None:
            pytest.skip("needs root for a small tmpfs")
        bag = disk / "run.bag"
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                   PYTHONPATH=str(ROOT))
        rec = subprocess.Popen([sys.executable, "-m", "passcoord_ros.nodes.bag_node", "--ros-args", "-p",
                                f"scenario:={scenario}", "-p", f"bag:={bag}", "-p", f"run_id:={run}",
                                "-p", f"auth_key_file:={key_file}"], env=env, stderr=subprocess.PIPE, text=True)
        lines = Lines(rec)
        try:
            pub = node.create_publisher(Float64MultiArray, "/inventory/agent_1/telemetry", telemetry_qos())
            wait_for(lambda: pub.get_subscription_count() > 0, 30, "the recorder's subscription")
            forged = [0.0] * len(TELEMETRY_FIELDS)
            forged[0], forged[TELEMETRY_FIELDS.index("run")] = 1.0, float(run)
            deadline, k = time.monotonic() + 120, 0
            while not lines.has("error: bag") and rec.poll() is None and time.monotonic() < deadline:
                values = [1.0, float(k), 0.01 * k, 3.0, 0.5, 0.0, 1.0, 0.25, 0.0, 0.0, 0.0, 2.0, float(run), 1.0]
                pub.publish(encode_telemetry(tuple(values), key))
                if k % 20 == 0:
                    pub.publish(encode_telemetry(tuple(forged)))                # unsigned: refused
                k += 1
                time.sleep(0.0005)
            assert lines.has("error: bag"), lines.lines
            time.sleep(0.5)
            assert rec.poll() is None, lines.lines                    # the bag ended, not the recorder
            rec.send_signal(signal.SIGTERM)
            code = rec.wait(30)
            lines.thread.join(10)
            bag_copy = tmp_path / "kept.mcap"
            bag_copy.write_bytes((bag / "run.bag.mcap").read_bytes())
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait(10)
    err = "\n".join(lines.lines)
    assert code == 4, err
    assert "Traceback" not in err
    errors = [line for line in lines.lines if line.startswith("error: ")]
    assert len(errors) == 1 and errors[0].startswith(f"error: bag: {bag}: cannot write: No space left on device")
    assert errors[0].endswith("the run goes on, its bag is incomplete")
    last = lines.lines[-1]
    assert last.startswith("bag: ") and last.endswith(", incomplete") and " refused (auth " in last, last
    channels, messages, cut = stream_messages(bag_copy)       # what the full disk kept: the run's samples only
    assert cut and messages
    for m in messages:
        check_telemetry(deserialize_message(bytes(m.data), Float64MultiArray), 1, run, key)   # raises if forged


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
    """Kill the recorder once a chunk of coupling samples is on disk in a realtime run: its complete chunks decode.

    Realtime writes about 60 kB/s: chunks close every second, channels first; rosbags' own
    1 MiB chunk, with the schemas inside, would still be open.
    """
    scenario, bag = network / "inventory.yaml", tmp_path / "killed_bag"
    proc = start_passcoord("spawn", str(scenario), "--mode", "realtime", "--bag", str(bag),
                           "--domain-id", str(fresh_domain()))
    try:
        rec = wait_for(lambda: pids_matching(str(scenario), "passcoord_ros.nodes.bag_node"), 60, "the recorder")[0]
        mcap = bag / "killed_bag.mcap"
        wait_for(lambda: mcap.exists() and coupling_on_disk(mcap), 90, "a closed chunk of coupling samples")
        os.kill(rec, signal.SIGKILL)                    # the fault, once there is something to keep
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


def _rosout_lines(bag: Path) -> list[tuple[str, str]]:
    """(logger name, text) of every /rosout message in a closed bag."""
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    mcap = next(bag.glob("*.mcap"))
    with open(mcap, "rb") as f:
        out = []
        for _, channel, message in make_reader(f).iter_messages(topics=["/rosout"]):
            log = store.deserialize_cdr(message.data, "rcl_interfaces/msg/Log")
            out.append((log.name, log.msg))
    return out


def test_the_bag_of_a_short_run_has_rosout_and_the_verdict_beside_two_cpu_hogs(network, tmp_path):
    """The recorder is matched on /rosout (and every topic it records) before the agents take step 0."""
    scenario, bag = network / "inventory.yaml", tmp_path / "short"
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        code, out, err = finish(start_passcoord("spawn", str(scenario), "--t-final", "2", "--bag", str(bag),
                                                "--domain-id", str(fresh_domain())), 300)
    finally:
        for h in hogs:
            h.kill()
            h.wait(10)
    assert code in (0, 1), err
    lines = _rosout_lines(bag)
    assert any(name == "inventory.monitor" and text.startswith("verdict: ") for name, text in lines), lines


def test_a_recorder_stalled_when_the_verdict_is_given_still_gets_it_its_rosout_line_and_y_star(network, tmp_path):
    """The recorder stopped (SIGSTOP) from the agents' end until 4 s later: the monitor waits for it.

    With a fixed linger the monitor went before the stalled reader had taken its last samples,
    and the bag lacked /rosout and the verdict (4 runs in 4 of this test); a recorder matched
    with the monitor's topics only after the agents' start lacked y*.
    """
    scenario, bag = network / "inventory.yaml", tmp_path / "stalled"
    env = dict(os.environ, TMPDIR=str(tmp_path))                       # the run's directory lands here
    proc = start_passcoord("spawn", str(scenario), "--t-final", "2", "--bag", str(bag),
                           "--domain-id", str(fresh_domain()), env=env)
    try:
        recorder = wait_for(lambda: pids_matching(str(scenario), "bag_node"), 60, "the recorder")[0]
        wait_for(lambda: len(list(tmp_path.glob("passcoord-*/agent_*.json"))) == 4, 120, "the agents' ends", 0.005)
        os.kill(recorder, signal.SIGSTOP)
        try:
            time.sleep(4.0)       # the fault: a reader stalled while the monitor decides and goes
        finally:
            os.kill(recorder, signal.SIGCONT)
        code, out, err = finish(proc, 120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code in (0, 1), err
    assert any(name == "inventory.monitor" and text.startswith("verdict: ") for name, text in _rosout_lines(bag)), err
    with open(next(bag.glob("*.mcap")), "rb") as f:
        latched = ["/inventory/verdict", "/inventory/y_star"]
        topics = [c.topic for _, c, _ in make_reader(f).iter_messages(topics=latched)]
    assert sorted(topics) == latched, err


def test_a_flood_of_100_kB_samples_neither_fills_the_disk_nor_reaches_the_bag(network, tmp_path, ros_node):
    """100 kB samples at 200 Hz on a coupling topic during a --bag run on a 16 MB disk: refused, counted, not written.

    The run's exit status is the reference's (lockstep is deterministic), the bag closes whole
    with every genuine coupling sample of every step.
    """
    import threading
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.core.scenario import load_scenario
    from passcoord_ros.core.simulate import simulate_sampled
    node, domain, ctx = ros_node
    scenario = network / "quick_inventory.yaml"       # 500 lockstep steps: the flood runs from seconds before
    scn = load_scenario(scenario)
    ref = simulate_sampled(scn)
    expected = 0 if np.max(np.abs(ref.y[-1] - scn.optimum.y_star)) <= scn.tolerance else 1
    pub = node.create_publisher(Float64MultiArray, "/quick_inventory/agent_1/coupling", forger_qos(4))
    big = Float64MultiArray(data=[0.5] * 12_500)                         # 100 kB
    stop, sent = threading.Event(), [0]

    def flood():
        while not stop.is_set():
            try:
                pub.publish(big)
            except Exception:  # noqa: BLE001 - the context may be going down
                return
            sent[0] += 1
            time.sleep(0.005)
    with small_disk(tmp_path, "16m") as disk:
        if disk is None:
            pytest.skip("needs root for a small tmpfs")
        bag = disk / "flooded"
        thread = threading.Thread(target=flood, daemon=True)
        thread.start()
        try:
            code, out, err = finish(start_passcoord("spawn", str(scenario), "--bag", str(bag),
                                                    "--domain-id", str(domain)), 300)
        finally:
            stop.set()
            thread.join(10)
        assert code == expected, err[-3000:]
        assert sent[0] > 100
        said = [line for line in err.splitlines() if line.startswith(f"spawn: bag: {bag} (bag: ")]
        assert said and "refused (oversized" in said[0], err[-3000:]
        with open(bag / "flooded.mcap", "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            topics = {c.id: c.topic for c in summary.channels.values()}
            counts = {topics[k]: v for k, v in summary.statistics.channel_message_counts.items()}
            biggest = max(len(m.data) for _, _, m in reader.iter_messages())
    assert biggest < 20_000, biggest
    for i in scn.ids:
        assert counts[f"/quick_inventory/agent_{i}/coupling"] == scn.steps + 1, counts


def test_telemetry_record_and_bag_agree_on_every_step_with_topic_plants(network, tmp_path):
    """Agents 2 and 4 behind topic plants, lockstep: each telemetry y and plant output in the bag is the record's.

    Telemetry every step (rate-limited in wall-clock time), the plant topics recorded.
    """
    from passcoord_ros.core.record import read_record
    from passcoord_ros.core.scenario import load_scenario
    from passcoord_ros.core.wire import plant_topics
    from test_plants import external
    path = external(network, t_final=3.0)
    scn = load_scenario(path)
    bag, record = tmp_path / "plants", tmp_path / "r.csv"
    code, out, err = finish(start_passcoord("spawn", str(path), "--bag", str(bag), "--record", str(record),
                                            "--telemetry-every", "1", "--domain-id", str(fresh_domain())), 300)
    assert code in (0, 1), err[-3000:]
    data = read_record(record)
    y = {(int(a), int(k)): v for a, k, v in zip(data["agent"], data["step"], data["y"])}
    outputs = {f"/inventory/{plant_topics(i, scn.agent(i).plant)[0]}": i for i in (2, 4)}
    y_i, step_i, agent_i = (TELEMETRY_FIELDS.index(f) for f in ("y", "step", "agent"))
    pairs = {"telemetry": 0, "plant": 0}
    with open(bag / "plants.mcap", "rb") as f:
        for _, channel, m in make_reader(f).iter_messages():
            if channel.topic.endswith("/telemetry"):
                values = doubles(m.data, len(TELEMETRY_FIELDS))
                assert values[y_i] == y[int(values[agent_i]), int(values[step_i])], (channel.topic, values)
                pairs["telemetry"] += 1
            elif channel.topic in outputs:
                step, t, out_y = doubles(m.data, 6)[:3]
                assert out_y == y[outputs[channel.topic], int(step)], (channel.topic, step)
                pairs["plant"] += 1
    # the recorder takes the plant topics with the other non-coupling ones (up to 100 samples a second
    # each), so a fast lockstep bag holds some of them: every one it holds is the record's
    assert pairs["telemetry"] > 4 * 10 and pairs["plant"] > 10, pairs
