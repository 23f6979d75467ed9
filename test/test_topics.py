"""What a stock ROS 2 client sees: every topic in common_interfaces types, with the README's fields.

A plain rclpy subscriber (no passcoord code on the receiving side) reads the
monitor's /diagnostics, max_error, residual, y_star and an agent's telemetry,
coupling and status during a realtime run, and checks the values against the
centrally computed optimum.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64, Float64MultiArray, String

from passcoord_ros.core.scenario import load_scenario

from rosutil import fresh_domain, kill_group, start_passcoord


@pytest.mark.serial
def test_a_stock_client_reads_every_topic_and_sees_the_optimum(network):
    # the quick inventory from initial states 500 times as far: centrally, the error is above 0.1 until
    # t = 18.5 s (4.6 s of wall clock at 4x: the client's first sample sees it), within 1e-5 from t = 36.2 s
    raw = yaml.safe_load((network / "quick_inventory.yaml").read_text())
    raw["initial"]["range"] = [0.0, 3000.0]
    raw["time"]["t_final"] = 42.0
    scenario = network / "quick_inventory_far.yaml"
    scenario.write_text(yaml.safe_dump(raw, sort_keys=False))
    scn = load_scenario(scenario)
    domain = fresh_domain()
    proc = start_passcoord("spawn", str(scenario), "--mode", "realtime", "--speed", "4", "--domain-id", str(domain))
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    node = Node("stock_client", context=ctx)
    got: dict[str, list] = {k: [] for k in ("diag", "err", "res", "star", "tel", "coupling", "status")}
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    node.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, 50)
    node.create_subscription(Float64, "/quick_inventory/max_error", got["err"].append, 10)
    node.create_subscription(Float64, "/quick_inventory/residual", got["res"].append, 10)
    node.create_subscription(Float64MultiArray, "/quick_inventory/y_star", got["star"].append, latched)
    node.create_subscription(Float64MultiArray, "/quick_inventory/agent_1/telemetry", got["tel"].append, 10)
    node.create_subscription(Float64MultiArray, "/quick_inventory/agent_1/coupling", got["coupling"].append, 10)
    node.create_subscription(String, "/quick_inventory/agent_1/status", got["status"].append, latched)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    try:
        deadline = time.monotonic() + 150
        while proc.poll() is None and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        out, err = proc.communicate(timeout=30)
    finally:
        kill_group(proc)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert proc.returncode == 0, err[-2000:]

    assert np.allclose(got["star"][-1].data, scn.optimum.y_star)
    assert got["err"][0].data > 0.1 and got["err"][-1].data < 1e-5           # live, and shrinking to y*
    assert abs(got["res"][-1].data) < 1e-5                                   # sum y = sum d0
    monitor = [s for arr in got["diag"] for s in arr.status if s.name.startswith("passcoord/quick_inventory/")]
    last = {s.name: s for s in monitor}
    ns = "passcoord/quick_inventory"
    assert sorted(last) == [f"{ns}/agent_{i}" for i in scn.ids] + [f"{ns}/delay"]
    delay = {kv.key: kv.value for kv in last["passcoord/quick_inventory/delay"].values}
    assert {"age_p99", "margin_steps", "grade"} <= set(delay) and delay["grade"] == "ok"    # the age beside the margin
    assert [d.label for d in got["star"][-1].layout.dim] == ["agents:1,2,3,4"]
    for i, y_star in zip(scn.ids, scn.optimum.y_star):
        st = last[f"passcoord/quick_inventory/agent_{i}"]
        values = {kv.key: kv.value for kv in st.values}
        assert float(values["y_star"]) == np.float64(f"{y_star:.10g}")
        assert abs(float(values["y"]) - y_star) < 1e-5
        assert (st.level == DiagnosticStatus.OK) == (float(values["error"]) <= scn.tolerance)
    inputs = [s for arr in got["diag"] for s in arr.status if s.name == "quick_inventory/agent_1/inputs"]
    assert inputs and {kv.key for kv in inputs[-1].values} >= {"rejected", "max_age_steps", "lost"}
    tel = got["tel"][-1]
    assert tel.layout.dim[0].label.split(",")[:4] == ["agent", "step", "t", "y"]
    assert tel.data[0] == 1 and abs(tel.data[3] - scn.optimum.y_star[0]) < 1e-5
    coupling = got["coupling"][-1]
    assert len(coupling.data) == 7 and coupling.data[0] == 1
    assert coupling.layout.dim[0].label == "agent,run,epoch,step,t,lambda,z"
    assert got["status"][-1].data.startswith("done|run=")     # bound to its run and sender, signed
