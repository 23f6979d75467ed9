"""Bad ROS parameters of the nodes: one `error:` line, exit 2, no traceback, nothing started."""
from __future__ import annotations

import subprocess
import sys

import pytest

from rosutil import ROOT, fresh_domain, ros_env

INV = str(ROOT / "config" / "inventory.yaml")


@pytest.mark.parametrize("node,params,fragment", [
    ("agent_node", ["scenario:=" + INV, "agent_id:=99"], "parameter agent_id: 99 is not in inventory.yaml"),
    ("agent_node", ["scenario:=nope.yaml", "agent_id:=1"], "nope.yaml: no such file"),
    ("agent_node", ["agent_id:=1"], "parameter scenario is required"),
    ("agent_node", ["scenario:=" + INV], "parameter agent_id (or agent_ids) is required"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "mode:=fast"],
     "parameter mode: must be one of lockstep, realtime"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "executor:=multi"],
     "parameter executor: must be one of waitset, events, single"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "t_final:=0.015"], "multiple of dt"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "auth_key_file:=/nonexistent/key"], "/nonexistent/key"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "mode:=realtime", "start_time:=99999999999.0"],
     "parameter start_time: "),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "mode:=realtime", "priority:=100"], "priority"),
    ("monitor_node", ["scenario:=nope.yaml"], "nope.yaml: no such file"),
], ids=lambda v: v if isinstance(v, str) and len(v) < 14 else None)
def test_bad_node_parameter_is_one_line(node, params, fragment):
    args = [sys.executable, "-m", f"passcoord_ros.{node}", "--ros-args"]
    for p in params:
        args += ["-p", p]
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(fresh_domain())
    res = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], res.stderr
    assert "Traceback" not in res.stderr + res.stdout
