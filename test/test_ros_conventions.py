"""What a ROS user expects: declared parameters (rclpy's parameter client), refusals by name,
parameter files keyed by node name and by ``/**``, the verdict on /rosout."""
from __future__ import annotations

import subprocess
import sys
import time

import pytest

from passcoord_ros.node_params import AGENT, MONITOR

from rosutil import ROOT, finish, ros_env, start_passcoord
from test_faults import ros_node, spin_until, start_agent, stop_all  # noqa: F401 - the fixture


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
    cmd = [sys.executable, "-m", "passcoord_ros.agent_node", "--ros-args", "-p", f"scenario:={scenario}",
           "-p", "agent_id:=2", "-p", "mode:=realtime", "-p", "t_final:=60", "--params-file", str(params)]
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(domain)
    procs.append(subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=open(tmp_path / "a2.log", "w"),
                                  stderr=subprocess.STDOUT, start_new_session=True))
    procs.append(subprocess.Popen([sys.executable, "-m", "passcoord_ros.monitor_node", "--ros-args", "-p",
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
        assert desc[0].floating_point_range[0].from_value == pytest.approx(1e-6)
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
    proc = subprocess.run([sys.executable, "-m", f"passcoord_ros.{module}", "--ros-args", *base, *args], cwd=ROOT,
                          env=ros_env(), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(expected), proc.stderr


def test_rosout_carries_the_monitors_verdict_and_an_agents_failure(network, ros_node):
    from rcl_interfaces.msg import Log
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    node, domain, ctx = ros_node
    seen: list[tuple[str, str]] = []
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(Log, "/rosout", lambda m: seen.append((m.name, m.msg)), qos)
    scenario = network / "inventory.yaml"
    proc = start_passcoord("spawn", str(scenario), "--json", "--domain-id", str(domain))
    try:
        spin_until(node, ctx, lambda: proc.poll() is not None, 120, "the run")
        spin_until(node, ctx, lambda: any("verdict" in m for _, m in seen), 10, "the verdict on /rosout")
    finally:
        finish(proc, 30)
    verdict = next(m for n, m in seen if "verdict" in m)
    assert verdict.startswith("verdict: converged: max |y - y*| = ")
    assert any(n == "inventory.monitor" and m.startswith("progress: t = ") for n, m in seen)

    seen.clear()
    proc = start_passcoord("spawn", str(scenario), "--json", "--domain-id", str(domain))
    try:
        from rosutil import pids_matching, wait_for
        import os
        import signal
        victim = wait_for(lambda: pids_matching(str(scenario), "agent_ids:=[3]"), 60, "agent 3")[0]
        time.sleep(3.0)
        os.kill(victim, signal.SIGKILL)
        spin_until(node, ctx, lambda: any("neighbour 3 lost" in m for _, m in seen), 30, "the failure on /rosout")
    finally:
        finish(proc, 60)
    assert any(n in ("inventory.agent_2", "inventory.agent_4") and "agent 3 lost" in m for n, m in seen), seen[-5:]
