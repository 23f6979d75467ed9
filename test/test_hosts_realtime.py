"""Realtime across two hosts (network namespaces joined by a veth pair).

The hosts, their link and their processes are test_hosts.py's ``two_hosts`` fixture's: made here,
removed after, also on failure. The scenario is the quick inventory (test/scenarios/), made to
converge in seconds of realtime.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from passcoord_ros.core.scenario import load_scenario

from rosutil import LONG_T_FINAL, ROOT, fresh_domain, wait_for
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


def _latest_y(run_dirs: list[Path]) -> dict[int, float]:
    """Each agent's newest y in the record part it writes as it runs (complete lines only)."""
    latest: dict[int, float] = {}
    for run_dir in run_dirs:
        for part in run_dir.glob("passcoord-*/agent_*.csv"):
            lines = part.read_text().split("\n")[1:-1]     # the header; the last line may be half written
            if lines:
                fields = lines[-1].split(",")
                latest[int(fields[2])] = float(fields[3])
    return latest


def _component_optimum(scenario: Path, members: tuple[int, ...]) -> dict[int, float]:
    """From the file, closed form for costs a y^2 + b y + c: y_i = (lam - b_i) / (2 a_i), sum y = sum d^0."""
    agents = {a["id"]: a for a in yaml.safe_load(scenario.read_text())["agents"] if a["id"] in members}
    a = {i: ag["cost"]["a"] for i, ag in agents.items()}
    b = {i: ag["cost"]["b"] for i, ag in agents.items()}
    total = sum(ag["resource"] for ag in agents.values())
    lam = (total + sum(b[i] / (2 * a[i]) for i in members)) / sum(1 / (2 * a[i]) for i in members)
    return {i: (lam - b[i]) / (2 * a[i]) for i in members}


def test_a_partition_across_hosts_leaves_each_side_at_its_own_optimum(two_hosts, network, tmp_path):  # noqa: F811
    """The link between the hosts cut once the four converged: each side converges to its own optimum.

    Realtime, agents 1, 2 (and the monitor) on one host, 3, 4 on the other, ``--on-death drop``:
    when the veth goes down each agent drops the neighbours it no longer hears, and each side
    conserves its own sum of d_i^0. The optimum of each side is the quadratic costs' closed form
    (not the code's solver). Every step waits for its event in the agents' own record parts: the
    four at the whole network's y*, then each side at its own; both parts are then interrupted.
    """
    hosts, _ = two_hosts
    scenario = network / "quick_inventory.yaml"
    scn = load_scenario(scenario)
    whole = dict(zip(scn.ids, scn.optimum.y_star))
    sides = {**_component_optimum(scenario, (1, 2)), **_component_optimum(scenario, (3, 4))}
    assert all(abs(whole[i] - sides[i]) > 0.5 for i in scn.ids)     # the cut must move every agent
    run_dirs = [tmp_path / "h1", tmp_path / "h2"]
    cmd = [sys.executable, "-m", "passcoord_ros.cli", "spawn", str(scenario), "--mode", "realtime", "--speed", "4",
           "--t-final", str(LONG_T_FINAL), "--on-death", "drop", "--json", "--domain-id", str(fresh_domain()),
           "--auth-key", str(_key(tmp_path)), "--run-id", str(int.from_bytes(os.urandom(5), "big"))]
    runs = []
    # --record: every agent writes every step into its part (flushed every 256 rows), which the test reads
    for host, run_dir, part in ((hosts[0], run_dirs[0], ["--agents", "1,2"]),
                                (hosts[1], run_dirs[1], ["--agents", "3,4", "--monitor-elsewhere"])):
        part = [*part, "--record", str(tmp_path / f"{run_dir.name}.csv")]
        run_dir.mkdir()
        env = dict(os.environ, FASTDDS_BUILTIN_TRANSPORTS="UDPv4", ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET",
                   PYTHONPATH=str(ROOT), TMPDIR=str(run_dir))
        runs.append(subprocess.Popen([IP, "netns", "exec", host, *cmd, *part], cwd=ROOT, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))

    def within(target: dict[int, float]) -> bool:
        assert all(r.poll() is None for r in runs), [r.poll() for r in runs]    # neither part may end first
        latest = _latest_y(run_dirs)
        return len(latest) == 4 and all(abs(latest[i] - target[i]) <= scn.tolerance for i in scn.ids)
    try:
        wait_for(lambda: within(whole), 120, "the four agents at the whole network's y*", 0.2)
        veth = subprocess.run([IP, "-n", hosts[0], "-o", "link", "show", "type", "veth"], capture_output=True,
                              text=True, check=True, timeout=10).stdout.split(":")[1].strip().split("@")[0]
        subprocess.run([IP, "-n", hosts[0], "link", "set", veth, "down"], check=True, timeout=10)
        wait_for(lambda: within(sides), 180, "each side at its own optimum", 0.2)
        for r in runs:
            r.send_signal(signal.SIGINT)
        ended = [r.communicate(timeout=120) for r in runs]
    finally:
        for r in runs:
            if r.poll() is None:
                r.kill()
                r.wait(10)
    for r, (_, err) in zip(runs, ended):
        assert r.returncode == 3 and "spawn: run failed: interrupted (Ctrl-C)" in err, err[-3000:]
    print("after the cut:", {i: round(y, 6) for i, y in sorted(_latest_y(run_dirs).items())})
