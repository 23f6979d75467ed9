"""What one agent costs, without network traffic.

* :func:`import_footprint`: RSS of a fresh process after each layer a real agent
  process loads (numpy, rclpy, a node, ``passcoord_ros.nodes.agent_node``, the
  scenario, one :class:`AgentNode`, a second one), and whether scipy got loaded;
* :func:`hot_path_costs`: microseconds per call of what the agent node does per step.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

from ..network.supervisor import child_env, stop_processes
from .procs import Domains, popen

FOOTPRINT_CODE = r"""
import json, sys
from pathlib import Path
def rss():
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024
out = [('python', rss())]
import numpy
out.append(('+ numpy', rss()))
import rclpy
from std_msgs.msg import Float64MultiArray
out.append(('+ rclpy, std_msgs', rss()))
rclpy.init()
from rclpy.node import Node
reader = Node('bench_footprint')
out.append(('+ rclpy.init, 1 plain node', rss()))
from passcoord_ros.nodes.agent_node import AgentNode, AgentOptions
out.append(('+ import passcoord_ros.nodes.agent_node', rss()))
from passcoord_ros.core.scenario import load_scenario
scn = load_scenario(sys.argv[1])
out.append(('+ load_scenario(inventory.yaml)', rss()))
nodes = [AgentNode(scn, scn.ids[0], AgentOptions())]
out.append(('+ AgentNode 1 (its publishers, subscriptions)', rss()))
nodes.append(AgentNode(scn, scn.ids[1], AgentOptions()))
out.append(('+ AgentNode 2 in the same process', rss()))
out.append(('modules loaded', len(sys.modules)))
out.append(('scipy modules loaded', len([m for m in sys.modules if m == 'scipy' or m.startswith('scipy.')])))
for n in nodes + [reader]:
    n.destroy_node()
rclpy.shutdown()
print(json.dumps(out))
"""


def import_footprint(scenario: Path, domains: Domains, work: Path) -> list | None:
    """``[(layer, MB cumulative), ..., ('modules loaded', n), ('scipy modules loaded', n)]``."""
    proc = popen([sys.executable, "-c", FOOTPRINT_CODE, str(scenario)], child_env(domains.take(), work),
                 stdout=subprocess.PIPE)
    try:
        out, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        stop_processes([proc])
        return None
    try:
        return json.loads(out.decode().strip().splitlines()[-1])
    except (ValueError, IndexError):
        return None


def hot_path_costs(scn, repeats: int = 3000) -> dict:
    """Microseconds per call of the agent node's per-step work (best of 5 batches each)."""
    from ..core.record import agent_row
    from ..wire.codec import decode_coupling_raw, encode_coupling_raw
    from ..wire.messages import decode_coupling, encode_coupling, encode_telemetry
    a = scn.agents[1] if len(scn.agents) > 1 else scn.agents[0]
    s = scn.initial[a.id].copy()
    values = {j: (0.5, 0.25) for j, _ in a.neighbours}
    msg = encode_coupling(2, 9, 123, 7, 0.07, 0.5, 0.25)
    key = bytes(range(32))   # a fixed key: what a sample costs to sign and check, not a secret
    raw, signed = encode_coupling_raw(2, 9, 123, 7, 0.07, 0.5, 0.25), encode_coupling_raw(2, 9, 123, 7, 0.07, 0.5,
                                                                                          0.25, key=key)

    def timeit(fn, batches: int = 5) -> float:
        """Best of ``batches``: a preempted batch on a busy machine says nothing about the code."""
        fn()
        n = max(1, repeats // batches)
        best = math.inf
        for _ in range(batches):
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best = min(best, (time.perf_counter() - t0) / n)
        return 1e6 * best

    c = a.coupling(values)
    return {
        "model.step (RK4)": timeit(lambda: a.step(0.07, s, scn.dt, c)),
        "model.coupling": timeit(lambda: a.coupling(values)),
        "encode_coupling": timeit(lambda: encode_coupling(2, 9, 123, 7, 0.07, 0.5, 0.25)),
        "decode_coupling": timeit(lambda: decode_coupling(msg, 2, 9)),
        "encode_coupling_raw": timeit(lambda: encode_coupling_raw(2, 9, 123, 7, 0.07, 0.5, 0.25)),
        "decode_coupling_raw": timeit(lambda: decode_coupling_raw(raw, 2, 9)),
        "encode_coupling_raw signed": timeit(lambda: encode_coupling_raw(2, 9, 123, 7, 0.07, 0.5, 0.25, key=key)),
        "decode_coupling_raw signed": timeit(lambda: decode_coupling_raw(signed, 2, 9, key)),
        "agent_row (CSV record)": timeit(lambda: agent_row(a, 7, 0.07, s)),
        "telemetry (model + encode)": timeit(lambda: (a.telemetry(0.07, s), encode_telemetry(tuple(
            float(v) for v in range(12))))),
    }
