"""What ``launch/network.launch.py`` starts, computed without ``launch`` (not on PyPI).

The launch file turns each :class:`NodeSpec` into a ``launch_ros.actions.Node``;
keeping the plan here lets it be tested where ``launch_ros`` does not import.
"""
from __future__ import annotations

import math
import secrets
import time
from dataclasses import dataclass, field
from pathlib import Path

from .core.scenario import load_scenario
from .protocol import RUN_ID_LIMIT

#: The launch arguments, their defaults and meaning (``ros2 launch ... --show-args`` prints them).
LAUNCH_ARGUMENTS = {
    "scenario": ("", "the scenario file (required)"),
    "mode": ("lockstep", "lockstep or realtime"),
    "t_final": ("0.0", "horizon in simulated seconds (0: the scenario's)"),
    "speed": ("1.0", "realtime: simulated seconds per wall second"),
    "agents_per_process": ("1", "agents that share one process"),
    "run_id": ("-1", "the run's identity (-1: a fresh random one)"),
    "monitor": ("true", "start the monitor"),
}


@dataclass(frozen=True)
class NodeSpec:
    executable: str                      # agent_node or monitor_node
    parameters: dict = field(default_factory=dict)
    label: str = ""


def network_nodes(scenario: str, mode: str = "lockstep", t_final: float = 0.0, speed: float = 1.0,
                  agents_per_process: int = 1, run_id: int = -1, monitor: bool = True) -> list[NodeSpec]:
    """Agent processes (consecutive ids, ``agents_per_process`` each) and the monitor."""
    scn = load_scenario(scenario)            # validated here: a bad file stops the launch with its one line
    path = str(Path(scenario).resolve())
    run = run_id if run_id >= 0 else secrets.randbelow(RUN_ID_LIMIT)
    common = {"scenario": path, "mode": mode, "t_final": float(t_final), "speed": float(speed), "run_id": run}
    ids = list(scn.ids)
    k = max(1, agents_per_process)
    if mode == "realtime":   # one step grid for the run, as spawn gives it
        from .spawn import START_ALLOWANCE_S, START_PER_PROCESS_S
        common["start_time"] = round(time.time() + START_ALLOWANCE_S + START_PER_PROCESS_S * math.ceil(len(ids) / k),
                                     6)
    specs = [NodeSpec("agent_node", dict(common, agent_ids=ids[n:n + k]), f"agents {ids[n:n + k]}")
             for n in range(0, len(ids), k)]
    assert len(specs) == math.ceil(len(ids) / k)
    if monitor:
        specs.append(NodeSpec("monitor_node", {"scenario": path, "t_final": float(t_final)}, "monitor"))
    return specs
