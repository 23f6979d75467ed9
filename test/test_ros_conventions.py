"""What a ROS user expects of parameters, logging and bags.

Declared parameters (rclpy's parameter client), refusals by name, parameter files
keyed by node name and by ``/**``, the verdict on /rosout, QoS overrides, bags.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from passcoord_ros.node_params import AGENT, MONITOR

from rosutil import ROOT, finish, ros_env, spin_until, split_run_flags, start_passcoord
from test_faults import start_agent, stop_all


def call(node, ctx, future, what: str, timeout: float = 15.0):
    spin_until(node, ctx, future.done, timeout, what)
    return future.result()


def test_every_agent_and_the_monitor_declare_their_parameters(network, tmp_path, ros_node):
    from rcl_interfaces.msg import ParameterType
    from rclpy.parameter_client import AsyncParameterClient
    node, domain, ctx = ros_node
    scenario = network / "inventory.yaml"
    params = tmp_path / "params.yaml"
    params.write_text("/inventory/agent_2:\n  ros__parameters:\n    stall_timeout: 7.5\n"
                      "/**:\n  ros__parameters:\n    telemetry_every: 3\n")
    procs = [start_agent(scenario, i, domain, tmp_path / f"a{i}.log", mode="realtime", t_final=60.0)
             for i in (1, 3, 4)]
    cmd = [sys.executable, "-m", "passcoord_ros.nodes.agent_node", "--ros-args", "-p", f"scenario:={scenario}",
           "-p", "agent_id:=2", "-p", "mode:=realtime", "-p", "t_final:=60", "--params-file", str(params)]
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(domain)
    procs.append(subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=open(tmp_path / "a2.log", "w"),
                                  stderr=subprocess.STDOUT, start_new_session=True))
    procs.append(subprocess.Popen([sys.executable, "-m", "passcoord_ros.nodes.monitor_node", "--ros-args", "-p",
                                   f"scenario:={scenario}", "-p", "rate_hz:=2.0"], cwd=ROOT, env=env,
                                  stdout=open(tmp_path / "m.log", "w"), stderr=subprocess.STDOUT,
                                  start_new_session=True))
    try:
        agent = AsyncParameterClient(node, "/inventory/agent_2")
        assert agent.wait_for_services(30.0), (tmp_path / "a2.log").read_text()[-2000:]
        names = call(node, ctx, agent.list_parameters(), "list").result.names
        assert {p.name for p in AGENT} <= set(names)
        got = call(node, ctx, agent.get_parameters(["stall_timeout", "telemetry_every", "mode", "t_final"]),
                   "get").values
        assert (got[0].double_value, got[1].integer_value, got[2].string_value, got[3].double_value) == \
            (7.5, 3, "realtime", 60.0)     # node-keyed file, /** file, -p, and an integer -p for a double
        desc = call(node, ctx, agent.describe_parameters(["speed", "mode"]), "describe").descriptors
        assert desc[0].type == ParameterType.PARAMETER_DOUBLE and desc[0].read_only
        assert desc[0].description == next(p.description for p in AGENT if p.name == "speed")
        assert desc[0].floating_point_range[0].from_value == pytest.approx(next(p.low for p in AGENT
                                                                                if p.name == "speed"))
        assert "lockstep, realtime" in desc[1].additional_constraints
        monitor = AsyncParameterClient(node, "/inventory/monitor")
        assert monitor.wait_for_services(30.0)
        names = call(node, ctx, monitor.list_parameters(), "list").result.names
        assert {p.name for p in MONITOR} <= set(names)
        assert call(node, ctx, monitor.get_parameters(["rate_hz"]), "get").values[0].double_value == 2.0
    finally:
        stop_all(procs)


@pytest.mark.parametrize("module", ["agent_node", "monitor_node"])
@pytest.mark.parametrize("args,expected", [
    (["-p", "stal_timeout:=1"], "error: unknown parameter 'stal_timeout'"),
    (["-p", "mod:=realtime"], "error: unknown parameter 'mod'"),
    (["-p", "agent_id:=one"], "error: parameter agent_id: expected integer (got 'one')"),
    (["-p", "rate_hz:=-1.0"], "error: parameter rate_hz: must be in [0.1, 1000] (got -1.0)"),
    (["-p", "use_sim_time:=true"], "error: parameter use_sim_time: not supported"),
], ids=["typo", "typo-mode", "bad-int", "range", "sim-time"])
def test_unknown_and_bad_parameters_are_refused_by_name(network, module, args, expected):
    scenario = network / "inventory.yaml"
    own = {"agent_node": AGENT, "monitor_node": MONITOR}[module]
    name = args[1].split(":=")[0]
    if name not in {p.name for p in own} | {"stal_timeout", "mod", "use_sim_time"}:
        expected = f"error: unknown parameter '{name}'"
    base = ["-p", f"scenario:={scenario}"] + (["-p", "agent_id:=1"] if module == "agent_node" and
                                              name != "agent_id" else [])
    proc = subprocess.run([sys.executable, "-m", f"passcoord_ros.nodes.{module}", "--ros-args", *base, *args], cwd=ROOT,
                          env=ros_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(expected), proc.stderr


def test_rosout_carries_the_monitors_verdict_and_an_agents_failure(network, ros_node, tmp_path):
    from rcl_interfaces.msg import Log
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    node, domain, ctx = ros_node
    seen: list[tuple[str, str]] = []
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(Log, "/rosout", lambda m: seen.append((m.name, m.msg)), qos)
    scenario = network / "quick_inventory.yaml"   # converges in 500 steps: its verdict in seconds
    # A run of 500 steps may end before a reader that joins it discovers the monitor (nobody can wait for a
    # reader it does not know): agent 4, without which nobody steps, starts once this reader heard the monitor.
    common = ("--json", *split_run_flags(tmp_path, domain))
    first = start_passcoord("spawn", str(scenario), "--agents", "1,2,3", *common)
    procs = [first]
    try:
        spin_until(node, ctx, lambda: any(n == "quick_inventory.monitor" for n, _ in seen) or first.poll() is not None,
                   60, "the monitor's first line on /rosout")
        procs.append(start_passcoord("spawn", str(scenario), "--agents", "4", "--monitor-elsewhere", *common))
        spin_until(node, ctx, lambda: all(p.poll() is not None for p in procs), 120, "the run")
        spin_until(node, ctx, lambda: any("verdict" in m for _, m in seen), 10, "the verdict on /rosout")
    finally:
        for p in procs:
            finish(p, 30)
    verdict = next(m for n, m in seen if "verdict" in m)
    assert verdict.startswith("verdict: converged: max |y - y*| = ")
    assert any(n == "quick_inventory.monitor" and m.startswith("progress: t = ") for n, m in seen)

    seen.clear()
    from std_msgs.msg import Float64MultiArray
    samples3: list = []
    node.create_subscription(Float64MultiArray, "/quick_inventory/agent_3/coupling", samples3.append, 10)
    # a horizon no run reaches: it ends by agent 3's failure, whenever the test gets to freeze it
    proc = start_passcoord("spawn", str(scenario), "--json", "--t-final", "1000", "--domain-id", str(domain))
    try:
        from rosutil import pids_matching, wait_for
        victim = wait_for(lambda: pids_matching(str(scenario), "agent_ids:=[3]"), 60, "agent 3")[0]
        spin_until(node, ctx, lambda: len(samples3) > 20, 90, "agent 3 stepping")   # not a fixed start-up time
        os.kill(victim, signal.SIGSTOP)     # frozen: its neighbours find out, and say so
        spin_until(node, ctx, lambda: any("agent 3 lost" in m for _, m in seen), 30, "the failure on /rosout")
    finally:
        for pid in pids_matching(str(scenario)):
            os.kill(pid, signal.SIGCONT)
        finish(proc, 60)
    neighbours = ("quick_inventory.agent_2", "quick_inventory.agent_4")
    assert any(n in neighbours and "agent 3 lost" in m for n, m in seen), seen[-5:]


def test_a_bag_of_the_run_equals_its_record_to_the_bit(network, tmp_path):
    import numpy as np
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    from passcoord_ros.core.record import read_record
    from passcoord_ros.core.wire import COUPLING_FIELDS, TELEMETRY_FIELDS
    from rosutil import fresh_domain
    scenario, bag, record = network / "inventory.yaml", tmp_path / "run_bag", tmp_path / "run.csv"
    code, out, err = finish(start_passcoord("spawn", str(scenario), "--t-final", "5", "--bag", str(bag), "--record",
                                            str(record), "--agents-per-process", "2", "--domain-id",
                                            str(fresh_domain())), 180)
    assert code in (0, 1), err
    assert (bag / "metadata.yaml").is_file() and list(bag.glob("*.mcap"))
    coupling: dict[int, dict[int, tuple[float, float]]] = {}
    telemetry: dict[int, dict[int, float]] = {}
    topics = set()
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            topics.add(conn.topic)
            if conn.topic.endswith(("/coupling", "/telemetry")):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic.endswith("/coupling"):
                    v = dict(zip(COUPLING_FIELDS, msg.data))
                    coupling.setdefault(int(v["agent"]), {})[int(v["step"])] = (v["lambda"], v["z"])
                else:
                    v = dict(zip(TELEMETRY_FIELDS, msg.data))
                    telemetry.setdefault(int(v["agent"]), {})[int(v["step"])] = v["y"]
    # (max_error and residual come at the monitor's report rate: a 0.3 s run may end before one)
    assert {"/diagnostics", "/inventory/y_star", "/inventory/agent_3/status"} <= topics
    data = read_record(record)
    for agent in (1, 2, 3, 4):
        sel = data["agent"] == agent
        steps = data["step"][sel].astype(int)
        assert sorted(coupling[agent]) == list(range(501)) == steps.tolist()   # every step, grouped or not
        assert np.array_equal(np.array([coupling[agent][k] for k in steps]),
                              np.column_stack([data["lambda"][sel], data["z"][sel]]))
        y_at = dict(zip(steps.tolist(), data["y"][sel]))
        # telemetry is rate-limited in wall time, so its count depends on the machine; the last step is always sent
        assert 500 in telemetry[agent] and len(telemetry[agent]) >= 2
        assert all(y == y_at[k] for k, y in telemetry[agent].items())
    png = tmp_path / "bag.png"
    code, _, err = finish(start_passcoord("plot", str(bag), "-o", str(png)), 60)
    assert code == 0 and png.stat().st_size > 10_000, err


def test_qos_overrides_reach_the_coupling_and_telemetry_topics(network, tmp_path, ros_node):
    from rclpy.qos import ReliabilityPolicy
    node, domain, ctx = ros_node
    scenario = network / "inventory.yaml"
    override = "qos_overrides./inventory/agent_1/telemetry.publisher.reliability"
    proc = start_agent(scenario, 1, domain, tmp_path / "a1.log", start_timeout=30.0, **{override: "best_effort"})
    try:
        def infos():
            return node.get_publishers_info_by_topic("/inventory/agent_1/telemetry")
        spin_until(node, ctx, lambda: bool(infos()) and bool(node.get_publishers_info_by_topic(
            "/inventory/agent_1/coupling")), 30, "agent 1's telemetry and coupling publishers")   # each its own time
        assert infos()[0].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        coupling = node.get_publishers_info_by_topic("/inventory/agent_1/coupling")
        assert coupling[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE   # the rest as documented
    finally:
        stop_all([proc])


def test_qos_overrides_reach_the_bundle_topics(network, tmp_path, ros_node):
    from rclpy.qos import ReliabilityPolicy
    node, domain, ctx = ros_node
    scenario = network / "inventory.yaml"
    topic = "/inventory/bundle_1"
    overrides = {f"qos_overrides.{topic}.publisher.reliability": "best_effort",
                 "qos_overrides./inventory/bundle_3.subscription.depth": "16"}
    proc = start_agent(scenario, 1, domain, tmp_path / "a12.log", start_timeout=30.0, agent_ids="[1,2]",
                       bundle_layout="[1,2,0,3,4]", **overrides)
    try:
        # both endpoints discovered: the reader may be seen after the writer (a race at load)
        spin_until(node, ctx, lambda: bool(node.get_publishers_info_by_topic(topic))
                   and bool(node.get_subscriptions_info_by_topic("/inventory/bundle_3")), 30,
                   "the bundle publisher and reader")
        assert node.get_publishers_info_by_topic(topic)[0].qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        readers = node.get_subscriptions_info_by_topic("/inventory/bundle_3")
        assert readers and readers[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE    # as documented
    finally:
        stop_all([proc])


def test_the_readme_parameter_table_is_the_schemas():
    from passcoord_ros.node_params import readme_tables
    text = (ROOT / "README.md").read_text()
    table = text.split("<!-- parameters:begin -->\n", 1)[1].split("<!-- parameters:end -->", 1)[0]
    assert table.strip() == readme_tables()     # python -m passcoord_ros.node_params prints it


def _catches_sigterm(pid: int) -> bool:
    """Whether the process has its SIGTERM handler installed (rclpy.init has run)."""
    try:
        caught = next(line for line in open(f"/proc/{pid}/status") if line.startswith("SigCgt:"))
    except (OSError, StopIteration):
        return False
    return bool(int(caught.split()[1], 16) & (1 << (signal.SIGTERM - 1)))


def _big_scenario(directory, external_plant: bool):
    import yaml
    from passcoord_ros.bench.scenarios import scale_scenario
    path = scale_scenario(1024, 3, directory / "big.yaml")     # loading it takes seconds: a wide start-up
    if external_plant:
        raw = yaml.safe_load(path.read_text())
        raw["agents"][0]["plant"] = {"type": "topic", "model": raw["agents"][0]["plant"]}
        path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


@pytest.mark.parametrize("module", ["monitor_node", "plant_node"])
@pytest.mark.parametrize("when", ["starting", "running"])
def test_sigterm_ends_the_monitor_and_a_plant_node_without_a_traceback(network, tmp_path, module, when):
    import os
    from rosutil import fresh_domain, wait_for
    if when == "starting":
        scenario = _big_scenario(network, module == "plant_node")
    else:
        from test_plants import external
        scenario = external(network, agents=(1,)) if module == "plant_node" else network / "inventory.yaml"
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(fresh_domain())
    args = ["-p", f"scenario:={scenario}"] + (["-p", "agent_id:=1"] if module == "plant_node" else [])
    proc = subprocess.Popen([sys.executable, "-m", f"passcoord_ros.nodes.{module}", "--ros-args", *args], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        wait_for(lambda: _catches_sigterm(proc.pid), 60, "rclpy.init")
        if when == "running":
            time.sleep(3.0)     # its node is up and serving (the small scenario loads at once)
        os.kill(proc.pid, signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0 and "Traceback" not in out and "error" not in out.lower(), out[-3000:]


def test_the_rclpy_check_at_import_reads_only_the_distributions_named_like_rclpy(monkeypatch):
    """The rclpy version check (every agent and monitor process makes it at start-up) finds what a full scan finds.

    Without reading every installed distribution's file list: ``packages_distributions`` cost each
    process 0.15 to 0.45 s of CPU, in every run of the suite.
    """
    import importlib.metadata
    from passcoord_ros import compat
    names = importlib.metadata.packages_distributions().get("rclpy", [])
    everything = sorted({importlib.metadata.version(n) for n in names}, key=compat._parse, reverse=True)
    assert everything                                       # the wheels here provide rclpy

    def scan():
        raise AssertionError("read every distribution's file list")
    monkeypatch.setattr(importlib.metadata, "packages_distributions", scan)
    assert compat.installed_versions() == everything
