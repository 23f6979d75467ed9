"""Parameter files as ROS users write them: one ``/**`` file for every node kind, sections per node.

What ``ros2 param get`` shows is what a node uses, wherever it came from (``-p``, ``/**``, a
section under its name); what a process reads before its nodes exist is refused under a node's
name with where to give it; other nodes' names in ``/**`` are ignored, typos refused by name;
nothing can be set while a node runs (``use_sim_time`` included).
"""
from __future__ import annotations

import statistics
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from passcoord_ros.core.record import read_record
from passcoord_ros.node_params import AGENT, MONITOR, PLANT

from rosutil import ROOT, fresh_domain, ros_env, spin_until
from test_faults import stop_all
from test_plants import external


def params_file(path: Path, sections: dict[str, dict]) -> Path:
    path.write_text(yaml.safe_dump({name: {"ros__parameters": p} for name, p in sections.items()}))
    return path


def start(module: str, domain: int, log: Path, *ros_args: str) -> subprocess.Popen:
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_LOG_DIR"] = str(log.parent / "ros_log")
    return subprocess.Popen([sys.executable, "-m", f"passcoord_ros.nodes.{module}", "--ros-args", *ros_args], cwd=ROOT,
                            env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)


def run_once(module: str, *ros_args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(fresh_domain())
    return subprocess.run([sys.executable, "-m", f"passcoord_ros.nodes.{module}", "--ros-args", *ros_args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout)


def one_error_line(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def test_one_shared_file_serves_agents_monitor_and_plant_and_sections_under_a_name_are_used(
        network, tmp_path, ros_node):
    from diagnostic_msgs.msg import DiagnosticArray
    node, domain, ctx = ros_node
    scenario = external(network, agents=(2,))
    records = tmp_path / "rec"
    records.mkdir()
    params = params_file(tmp_path / "params.yaml", {
        "/**": {"scenario": str(scenario), "t_final": 10.0, "mode": "realtime",    # agents, monitor, plant
                "record_dir": str(records), "start_timeout": 60.0,               # agents only
                "progress": False,                                               # the monitor's
                "noise": 0.0},                                                   # the plant's
        "/inventory/monitor": {"rate_hz": 1.0, "exit_when_done": True},
        "/inventory/agent_3": {"record_every": 7},
    })
    stamps: list[float] = []

    def on_diag(msg):
        if msg.status and msg.status[0].name.startswith("passcoord/"):   # the monitor's, not an agent's
            stamps.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
    monitor = start("monitor_node", domain, tmp_path / "monitor.log", "--params-file", str(params))
    procs = [monitor, start("plant_node", domain, tmp_path / "plant.log", "-p", "agent_id:=2", "--params-file",
                            str(params))]
    procs += [start("agent_node", domain, tmp_path / f"agent_{i}.log", "-p", f"agent_id:={i}", "--params-file",
                    str(params)) for i in (1, 2, 3, 4)]
    try:
        spin_until(node, ctx, lambda: all(p.poll() is not None for p in procs), 120, "the run's end")
    finally:
        stop_all(procs)
    logs = [log.read_text()[-1500:] for log in sorted(tmp_path.glob("*.log"))]
    assert [p.returncode for p in procs] == [0] * 6, logs
    assert "verdict: " in (tmp_path / "monitor.log").read_text()   # exit_when_done from its section: it ended
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    assert len(gaps) >= 2 and 0.75 <= statistics.median(gaps) <= 1.5, gaps   # rate_hz 1 from its section (not 4)
    for agent in (1, 3, 4):      # t_final and record_dir from /**, record_every 7 from agent_3's section
        data = read_record(records / f"agent_{agent}.csv")
        steps = data["step"].astype(int).tolist()
        assert steps[-1] == 1000
        assert steps[:-1] == list(range(0, 1000, 7 if agent == 3 else 1))


@pytest.mark.parametrize("module,args,section,name", [
    ("agent_node", ["-p", "agent_id:=2"], {"/inventory/agent_2": {"t_final": 2.0}}, "t_final"),
    ("agent_node", ["-p", "agent_id:=2"], {"/inventory/agent_2": {"executor": "single"}}, "executor"),
    ("monitor_node", [], {"/inventory/monitor": {"scenario": "other.yaml"}}, "scenario"),
], ids=["agent-t_final", "agent-executor", "monitor-scenario"])
def test_a_per_process_parameter_under_a_node_name_is_refused_saying_where_to_give_it(
        network, tmp_path, module, args, section, name):
    scenario = network / "inventory.yaml"
    params = params_file(tmp_path / "p.yaml", section)
    line = one_error_line(run_once(module, "-p", f"scenario:={scenario}", *args, "--params-file", str(params)))
    assert line.startswith(f"error: parameter {name}: /inventory/") and f"-p {name}:=" in line and "/**" in line


@pytest.mark.parametrize("module,sections,refused", [
    ("agent_node", {"/**": {"stal_timeout": 1.0}}, "stal_timeout"),               # a typo known to no node
    ("agent_node", {"/inventory/agent_1": {"rate_hz": 2.0}}, "rate_hz"),          # not its own, under its name
    ("monitor_node", {"/inventory/monitor": {"stall_timeout": 2.0}}, "stall_timeout"),
    ("monitor_node", {"/**": {"rat_hz": 2.0}}, "rat_hz"),
], ids=["agent-typo-shared", "agent-other-own", "monitor-other-own", "monitor-typo-shared"])
def test_a_name_that_is_not_the_nodes_own_is_refused_by_name(network, tmp_path, module, sections, refused):
    scenario = network / "inventory.yaml"
    params = params_file(tmp_path / "p.yaml", sections)
    line = one_error_line(run_once(module, "-p", f"scenario:={scenario}", "-p", "agent_id:=1", "--params-file",
                                   str(params)) if module == "agent_node" else
                          run_once(module, "-p", f"scenario:={scenario}", "--params-file", str(params)))
    assert line.startswith(f"error: unknown parameter {refused!r}")


def test_another_nodes_parameter_in_the_shared_file_is_ignored_by_an_agent(network, tmp_path):
    scenario = network / "inventory.yaml"
    params = params_file(tmp_path / "p.yaml", {"/**": {"rate_hz": 2.0, "exit_when_done": True, "noise": 0.1,
                                                       "start_timeout": 0.5}})
    res = run_once("agent_node", "-p", f"scenario:={scenario}", "-p", "agent_id:=1", "--params-file", str(params))
    # alone, it waits start_timeout (from the same file) for its neighbours and says so: it started
    assert res.returncode == 3 and "unknown parameter" not in res.stderr, res.stderr[-2000:]
    assert "0.5 s" in res.stderr


def test_no_parameter_can_be_set_while_a_node_runs_and_the_plant_node_has_parameter_services(
        network, tmp_path, ros_node):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    node, domain, ctx = ros_node
    scenario = external(network, agents=(2,))
    procs = [start("monitor_node", domain, tmp_path / "m.log", "-p", f"scenario:={scenario}"),
             start("agent_node", domain, tmp_path / "a1.log", "-p", f"scenario:={scenario}", "-p", "agent_id:=1",
                   "-p", "start_timeout:=120.0"),           # at its start barrier: its neighbours never come
             start("plant_node", domain, tmp_path / "p2.log", "-p", f"scenario:={scenario}", "-p", "agent_id:=2",
                   "-p", "noise:=0.25")]

    def call(future, what):
        spin_until(node, ctx, future.done, 20, what)
        return future.result()
    try:
        for name, schema in (("monitor", MONITOR), ("agent_1", AGENT), ("plant_2", PLANT)):
            client = AsyncParameterClient(node, f"/inventory/{name}")
            assert client.wait_for_services(60.0), name
            listed = set(call(client.list_parameters(), "list").result.names)
            assert {p.name for p in schema} | {"use_sim_time"} <= listed, name
            for param in (Parameter("use_sim_time", value=True), Parameter(schema[1].name, value=3.0)):
                result = call(client.set_parameters([param]), "set").results[0]
                assert not result.successful, (name, param.name)
            assert call(client.get_parameters(["use_sim_time"]), "get").values[0].bool_value is False
        plant = AsyncParameterClient(node, "/inventory/plant_2")
        assert call(plant.get_parameters(["noise", "agent_id"]), "get").values[0].double_value == 0.25
        assert all(p.poll() is None for p in procs), "a node died"
    finally:
        stop_all(procs)


def test_a_refused_change_says_why(network, tmp_path, ros_node):
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    node, domain, ctx = ros_node
    proc = start("monitor_node", domain, tmp_path / "m.log", "-p", f"scenario:={network / 'inventory.yaml'}")
    try:
        client = AsyncParameterClient(node, "/inventory/monitor")
        assert client.wait_for_services(60.0)
        future = client.set_parameters([Parameter("use_sim_time", value=True)])
        spin_until(node, ctx, future.done, 20, "set")
        reason = future.result().results[0].reason
        assert "use_sim_time" in reason and "cannot change while the node runs" in reason
    finally:
        stop_all([proc])
