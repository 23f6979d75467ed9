"""Realtime across two hosts (network namespaces joined by a veth pair).

The hosts, their link and their processes are test_hosts.py's ``two_hosts`` fixture's: made here,
removed after, also on failure. The scenario is the quick inventory (test/scenarios/), made to
converge in seconds of realtime.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from passcoord_ros.core.scenario import load_scenario

from rosutil import ROOT, fresh_domain
from test_hosts import IP, summaries_of, two_hosts  # noqa: F401 - the fixture, found by its name

pytestmark = pytest.mark.serial   # realtime: wall-clock timing


def _key(tmp_path):
    key = tmp_path / "shared.key"          # the parts of a split run share one key (signed by default)
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)
    return key


def test_a_realtime_run_split_across_two_hosts_converges_to_its_tolerance(two_hosts, network, tmp_path):  # noqa: F811
    """`spawn --mode realtime --agents 1,2` on one host, `--agents 3,4 --monitor-elsewhere` on the other, over UDP."""
    hosts, _ = two_hosts
    scenario = network / "quick_inventory.yaml"
    scn = load_scenario(scenario)
    env = dict(os.environ, FASTDDS_BUILTIN_TRANSPORTS="UDPv4", ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET",
               PYTHONPATH=str(ROOT))
    # to t = 40 s: the reference is within 1e-4 from t = 20 s, and values a step or two old over the veth
    # slow it down (one run in CI ended NOT converged at the quick scenario's 25 s)
    cmd = [sys.executable, "-m", "passcoord_ros.cli", "spawn", str(scenario), "--mode", "realtime", "--speed", "4",
           "--t-final", "40",
           "--json", "--domain-id", str(fresh_domain()), "--auth-key", str(_key(tmp_path)),
           "--run-id", str(int.from_bytes(os.urandom(5), "big"))]
    runs = [subprocess.Popen([IP, "netns", "exec", host, *cmd, *part], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for host, part in ((hosts[0], ["--agents", "1,2"]), (hosts[1], ["--agents", "3,4", "--monitor-elsewhere"]))]
    outs = summaries_of(runs, (0,))
    assert [o["ids"] for o in outs] == [[1, 2], [3, 4]] and all(o["mode"] == "realtime" for o in outs)
    for out in outs:
        for agent, y in zip(out["ids"], out["y"]):
            assert abs(y - scn.optimum.y_star[agent - 1]) <= scn.tolerance, (agent, y)
    assert outs[0]["converged"], outs[0]       # the monitor's verdict, over all four agents
