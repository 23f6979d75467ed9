"""The live view: a run's topics over the Foxglove WebSocket protocol, read by a plain WebSocket client.

Agents and monitor of config/inventory.yaml run launch-free with the bridge on a free localhost
port; the client subscribes to every channel it is offered, and the CDR it receives is decoded
with rosbags (not rclpy): y* equals the centrally solved optimum, telemetry is the agents'.
"""
from __future__ import annotations

import asyncio
import json
import re
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.wire import TELEMETRY_FIELDS

from rosutil import ROOT, fresh_domain, ros_env, wait_for
from test_faults import start_agent, stop_all

websockets = pytest.importorskip("websockets")
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]   # the SDK 0.30 speaks the first
MESSAGE_DATA = 0x01


def start_node(module: str, domain: int, log: Path, *params: str) -> subprocess.Popen:
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_LOG_DIR"] = str(log.parent / "ros_log")
    args = [sys.executable, "-m", f"passcoord_ros.nodes.{module}", "--ros-args"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(args, cwd=ROOT, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


async def watch(port: int, start_run, deadline: float, statuses: list | None = None
                ) -> tuple[dict[int, dict], list[tuple[int, bytes]]]:
    """Connect, start the run, subscribe to every channel offered; until the server ends the session.

    The server's status messages (an error for a refused subscription) go to ``statuses``.
    """
    channels: dict[int, dict] = {}
    received: list[tuple[int, bytes]] = []
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        start_run()
        try:
            while time.monotonic() < deadline:
                try:
                    frame = await asyncio.wait_for(ws.recv(), 5.0)
                except asyncio.TimeoutError:
                    continue
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "advertise":
                        new = [c for c in op["channels"] if c["id"] not in channels]
                        channels.update({c["id"]: c for c in new})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c["id"], "channelId": c["id"]} for c in new]}))
                    elif op["op"] == "status" and statuses is not None:
                        statuses.append(op)
                elif frame[0] == MESSAGE_DATA:
                    sub_id, _ = struct.unpack_from("<IQ", frame, 1)
                    received.append((sub_id, frame[13:]))
        except websockets.ConnectionClosed:
            pass
    return channels, received


@pytest.mark.serial    # start-up within a few seconds: wall-clock bound under load
def test_the_live_view_serves_every_topic_of_the_run_as_ros2_cdr(network, tmp_path):
    from rosbags.typesys import Stores, get_typestore
    from passcoord_ros.core.optimum import solve_optimum
    store = get_typestore(Stores.ROS2_JAZZY)
    scenario = network / "inventory.yaml"
    domain = fresh_domain()
    bridge_log = tmp_path / "bridge.log"
    bridge = start_node("foxglove_node", domain, bridge_log, f"scenario:={scenario}", "port:=0")
    procs = [bridge]

    def start_run():
        procs.append(start_node("monitor_node", domain, tmp_path / "monitor.log", f"scenario:={scenario}",
                                "exit_when_done:=true", "t_final:=4.0"))
        procs.extend(start_agent(scenario, i, domain, tmp_path / f"a{i}.log", mode="realtime", t_final=4.0)
                     for i in (1, 2, 3, 4))
    try:
        line = wait_for(lambda: re.search(r"foxglove: serving /inventory on ws://127\.0\.0\.1:(\d+)",
                                          bridge_log.read_text()), 60, "the bridge's server")
        statuses: list[dict] = []
        channels, received = asyncio.run(watch(int(line.group(1)), start_run, time.monotonic() + 150, statuses))
        bridge.wait(30)       # it ends by itself after the monitor's verdict
    finally:
        stop_all(procs)
    assert bridge.returncode == 0, bridge_log.read_text()[-2000:]
    assert "Callback failed" not in bridge_log.read_text()    # every server callback handled (unsubscribe too)
    # every subscription taken: channels advertised while the viewer was connected were refused now and
    # then ("Unknown channel ID"), and the view lacked a topic
    assert statuses == [], statuses
    by_topic = {c["topic"]: c for c in channels.values()}
    ns = "/inventory"
    expected = {"/rosout": "rcl_interfaces/msg/Log", "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
                f"{ns}/y_star": "std_msgs/msg/Float64MultiArray", f"{ns}/max_error": "std_msgs/msg/Float64"}
    for i in (1, 2, 3, 4):
        expected.update({f"{ns}/agent_{i}/telemetry": "std_msgs/msg/Float64MultiArray",
                         f"{ns}/agent_{i}/coupling": "std_msgs/msg/Float64MultiArray",
                         f"{ns}/agent_{i}/status": "std_msgs/msg/String"})
    for topic, msgtype in expected.items():
        c = by_topic.get(topic)
        assert c is not None, (topic, sorted(by_topic))
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("cdr", msgtype, "ros2msg")
        assert c["schema"] == store.generate_msgdef(msgtype, ros_version=2)[0]
    decoded: dict[str, list] = {}
    for sub_id, payload in received:
        c = channels[sub_id]
        decoded.setdefault(c["topic"], []).append(store.deserialize_cdr(payload, c["schemaName"]))
    scn = load_scenario(scenario)
    y_star = solve_optimum([a.cost for a in scn.agents], [a.sensor.d0 for a in scn.agents]).y_star
    assert decoded[f"{ns}/y_star"], "no y* received"
    assert np.allclose(decoded[f"{ns}/y_star"][-1].data, y_star, rtol=1e-12, atol=0)
    tel = [dict(zip(TELEMETRY_FIELDS, m.data)) for m in decoded[f"{ns}/agent_1/telemetry"]]
    assert tel and all(v["agent"] == 1 and 0.0 <= v["t"] <= 4.0 + 1e-9 for v in tel)
    assert [v["step"] for v in tel] == sorted(v["step"] for v in tel)
    assert any(m.msg.startswith("verdict: ") for m in decoded["/rosout"])
    assert all(m.data >= 0 for m in decoded[f"{ns}/max_error"])


def test_the_layout_file_plots_the_runs_topics():
    from passcoord_ros.network.foxglove_layout import layout_text
    text = (ROOT / "config" / "foxglove" / "passcoord.json").read_text()
    assert text == layout_text("inventory", [1, 2, 3, 4])    # python -m passcoord_ros.network.foxglove_layout writes it
    config = json.loads(text)["configById"]
    paths = [p["value"] for panel in config.values() for p in panel.get("paths", [])]
    y = TELEMETRY_FIELDS.index("y")
    assert f"/inventory/agent_3/telemetry.data[{y}]" in paths and "/inventory/y_star.data[2]" in paths
    assert "/inventory/max_error.data" in paths
    assert sum("telemetry.data" in p and f"[{TELEMETRY_FIELDS.index('lambda')}]" in p for p in paths) == 4


def test_a_port_in_use_is_one_line(tmp_path):
    import socket
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        env = ros_env()
        env["ROS_DOMAIN_ID"] = str(fresh_domain())
        res = subprocess.run([sys.executable, "-m", "passcoord_ros.nodes.foxglove_node", "--ros-args", "-p",
                              f"scenario:={ROOT / 'config' / 'inventory.yaml'}", "-p", f"port:={port}"],
                             cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    lines = res.stderr.strip().splitlines()
    expected = f"error: parameter port: cannot serve on 127.0.0.1:{port}"
    assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith(expected), res.stderr


def test_the_bridge_survives_undecodable_and_forged_samples_and_ends_on_the_signed_verdict(tmp_path, ros_node):
    """An undecodable /rosout sample, a forged ``verdict:`` line, an unsigned verdict: counted, never fatal."""
    import os
    from rcl_interfaces.msg import Log
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String
    from passcoord_ros.core.wire import MONITOR_SENDER
    from passcoord_ros.wire.codec import encode_status
    node, domain, ctx = ros_node
    key_file, run = tmp_path / "run.key", 4242
    key_file.write_bytes(os.urandom(32).hex().encode())
    key_file.chmod(0o600)
    key = key_file.read_bytes().strip()
    latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    rosout = node.create_publisher(Log, "/rosout", latched)
    verdict = node.create_publisher(String, "/inventory/verdict", latched)
    rosout.publish(b"\x00\x01\x00\x00" + b"\xff" * 40)                       # not a Log: undecodable CDR
    rosout.publish(Log(name="inventory.monitor", msg="verdict: converged: max |y - y*| = 0"))   # anybody's line
    verdict.publish(String(data=encode_status("verdict: converged", MONITOR_SENDER, run, 1)))  # unsigned
    log = tmp_path / "bridge.log"
    bridge = start_node("foxglove_node", domain, log, f"scenario:={ROOT / 'config' / 'inventory.yaml'}", "port:=0",
                        f"run_id:={run}", f"auth_key_file:={key_file}")
    try:
        wait_for(lambda: rosout.get_subscription_count() > 0 and verdict.get_subscription_count() > 0, 60,
                 "the bridge's readers")
        assert bridge.poll() is None, log.read_text()[-2000:]
        verdict.publish(String(data=encode_status("verdict: converged", MONITOR_SENDER, run, 1, key)))
        bridge.wait(60)                              # it ends by itself after the signed verdict
    finally:
        stop_all([bridge])
    text = log.read_text()
    assert bridge.returncode == 0 and "Traceback" not in text, text[-2000:]
    last = text.strip().splitlines()[-1]
    # served: the forged line (a run's logger name: served, but it ends nothing) and the signed verdict
    assert last.startswith("foxglove: 2 samples served") and "malformed 1" in last, last
    assert "auth 1" in last, last
