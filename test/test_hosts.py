"""Several hosts: agents in network namespaces of the test's own, joined by a veth pair.

DDS must cross the veth (UDPv4 only: shared memory would bypass the network),
with multicast discovery (SUBNET range) and with a Fast DDS discovery server.
The lockstep record must still equal the centralized reference to the bit.
Namespaces, links and processes are made here and removed here, also on failure.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from passcoord_ros.core.record import read_record
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate_sampled

from rosutil import ROOT, fresh_domain

pytestmark = pytest.mark.serial   # wall-clock timing: realtime runs, leases, silences


IP = shutil.which("ip")


def _ip(*args: str) -> None:
    subprocess.run([IP, *args], check=True, capture_output=True, timeout=20)


@pytest.fixture
def two_hosts():
    """Namespaces h1, h2 with 10.231.X.1 and .2 on a veth pair; removed afterwards."""
    if IP is None or os.geteuid() != 0:
        pytest.skip("needs iproute2 and root to make network namespaces")
    tag = f"{os.getpid() % 10000}"
    net = 10 + os.getpid() % 200
    hosts = [f"pc{tag}a", f"pc{tag}b"]
    addrs = [f"10.231.{net}.1", f"10.231.{net}.2"]
    try:
        for h in hosts:
            _ip("netns", "add", h)
        _ip("link", "add", f"v{tag}a", "type", "veth", "peer", "name", f"v{tag}b")
        for h, dev, addr in zip(hosts, (f"v{tag}a", f"v{tag}b"), addrs):
            _ip("link", "set", dev, "netns", h)
            _ip("-n", h, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", h, "link", "set", dev, "up", "multicast", "on")
            _ip("-n", h, "link", "set", "lo", "up")
            _ip("-n", h, "route", "add", "224.0.0.0/4", "dev", dev)
        yield hosts, addrs
    finally:
        for h in hosts:
            subprocess.run([IP, "netns", "pids", h], capture_output=True, timeout=10)
            pids = subprocess.run([IP, "netns", "pids", h], capture_output=True, text=True, timeout=10).stdout
            for pid in pids.split():
                try:
                    os.kill(int(pid), 9)
                except ProcessLookupError:
                    pass
            subprocess.run([IP, "netns", "del", h], capture_output=True, timeout=10)


def _venv_libs() -> str:
    """Library folders of the wheels, for the discovery server binary."""
    prefix = Path(sys.prefix)
    site = next(prefix.glob("lib/python3*/site-packages"))
    return os.pathsep.join([str(prefix / "lib"), str(site / "ros_fastrtps.libs")])


def _run_on(host: str, args: list[str], env: dict, log: Path) -> subprocess.Popen:
    return subprocess.Popen([IP, "netns", "exec", host, *args], cwd=ROOT, env=env,
                            stdout=open(log, "w"), stderr=subprocess.STDOUT)


def summaries_of(runs: list[subprocess.Popen], codes: tuple[int, ...]) -> list[dict]:
    """Each part's ``--json`` summary, its exit status one of ``codes``; every part killed if one is not."""
    outs = []
    try:
        for r in runs:
            out, err = r.communicate(timeout=180)
            assert r.returncode in codes, err[-3000:]
            outs.append(json.loads(out))
    finally:
        for r in runs:
            if r.poll() is None:
                r.kill()
                r.wait(10)
    return outs


@pytest.mark.parametrize("discovery", ["multicast", "server"])
def test_agents_on_two_hosts_equal_the_reference(two_hosts, network, tmp_path, discovery):
    hosts, addrs = two_hosts
    scenario, rec = network / "inventory.yaml", tmp_path / "rec"
    rec.mkdir()
    env = dict(os.environ, ROS_DOMAIN_ID=str(fresh_domain()), FASTDDS_BUILTIN_TRANSPORTS="UDPv4",
               ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", ROS_LOG_DIR=str(tmp_path / "ros_log"),
               PYTHONPATH=str(ROOT))
    procs = []
    try:
        if discovery == "server":
            server_env = dict(env, LD_LIBRARY_PATH=_venv_libs())
            exe = shutil.which("fast-discovery-server", path=str(Path(sys.executable).parent))
            assert exe, "fast-discovery-server ships in the ros-jazzy wheels"
            procs.append(_run_on(hosts[0], [exe, "-i", "0", "-l", addrs[0], "-p", "11811"], server_env,
                                 tmp_path / "server.log"))
            env["ROS_DISCOVERY_SERVER"] = f"{addrs[0]}:11811"
        for agent, host in ((1, hosts[0]), (2, hosts[0]), (3, hosts[1]), (4, hosts[1])):
            procs.append(_run_on(host, [sys.executable, "-m", "passcoord_ros.nodes.agent_node", "--ros-args",
                                        "-p", f"scenario:={scenario}", "-p", f"agent_ids:=[{agent}]",
                                        "-p", "t_final:=10.0", "-p", f"record_dir:={rec}",
                                        "-p", "start_timeout:=60.0"], env, tmp_path / f"a{agent}.log"))
        for p in procs[-4:]:
            p.wait(180)
        logs = "\n".join(f.read_text() for f in tmp_path.glob("a*.log"))
        assert [p.returncode for p in procs[-4:]] == [0, 0, 0, 0], logs[-3000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    ref = simulate_sampled(load_scenario(scenario).with_t_final(10.0))
    for n, agent in enumerate(ref.ids):
        data = read_record(rec / f"agent_{agent}.csv")
        assert np.array_equal(data["y"], ref.y[:, n])


def test_spawn_splits_a_run_across_two_hosts(two_hosts, network, tmp_path):
    """`passcoord spawn --agents 1,2` on one host, `--agents 3,4 --monitor-elsewhere` on the other."""
    hosts, _ = two_hosts
    scenario = network / "inventory.yaml"
    domain = str(fresh_domain())
    env = dict(os.environ, FASTDDS_BUILTIN_TRANSPORTS="UDPv4", ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET",
               PYTHONPATH=str(ROOT))
    key = tmp_path / "shared.key"          # the parts of a split run share one key (signed by default)
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)
    cmd = [sys.executable, "-m", "passcoord_ros.cli", "spawn", str(scenario), "--t-final", "10", "--json",
           "--domain-id", domain, "--auth-key", str(key), "--run-id", str(int.from_bytes(os.urandom(5), "big"))]
    runs = [subprocess.Popen([IP, "netns", "exec", hosts[0], *cmd, "--agents", "1,2",
                              "--record", str(tmp_path / "a.csv")], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True),
            subprocess.Popen([IP, "netns", "exec", hosts[1], *cmd, "--agents", "3,4", "--monitor-elsewhere",
                              "--record", str(tmp_path / "b.csv")], cwd=ROOT, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)]
    outs = summaries_of(runs, (0, 1))
    assert outs[0]["ids"] == [1, 2] and outs[1]["ids"] == [3, 4]
    ref = simulate_sampled(load_scenario(scenario).with_t_final(10.0))
    for path, agents in ((tmp_path / "a.csv", (1, 2)), (tmp_path / "b.csv", (3, 4))):
        data = read_record(path)
        for agent in agents:
            assert np.array_equal(data["y"][data["agent"] == agent], ref.y[:, agent - 1])
        assert np.allclose(data["y_star"][data["agent"] == agents[0]], ref.y_star[agents[0] - 1])


def test_bundles_between_processes_on_two_hosts_equal_the_reference(two_hosts, network, tmp_path):
    """Agents 1, 2 in one process on one host, 3, 4 in one on the other: one signed bundle each per step.

    No foreign publisher on the bundle topics either (the second process lists its agents as
    [4, 3]: its bundle is still node agent_3's).
    """
    hosts, _ = two_hosts
    scenario, rec = network / "inventory.yaml", tmp_path / "rec"
    rec.mkdir()
    key = tmp_path / "shared.key"
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)
    env = dict(os.environ, ROS_DOMAIN_ID=str(fresh_domain()), FASTDDS_BUILTIN_TRANSPORTS="UDPv4",
               ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET", ROS_LOG_DIR=str(tmp_path / "ros_log"), PYTHONPATH=str(ROOT))
    procs = []
    try:
        for ids, host in (("[1,2]", hosts[0]), ("[4,3]", hosts[1])):    # listed in any order
            procs.append(_run_on(host, [sys.executable, "-m", "passcoord_ros.nodes.agent_node", "--ros-args",
                                        "-p", f"scenario:={scenario}", "-p", f"agent_ids:={ids}",
                                        "-p", "bundle_layout:=[1,2,0,3,4]", "-p", f"auth_key_file:={key}",
                                        "-p", "t_final:=10.0", "-p", f"record_dir:={rec}",
                                        "-p", "start_timeout:=60.0"], env, tmp_path / f"p{ids[1]}.log"))
        for p in procs:
            p.wait(180)
        logs = "\n".join(f.read_text() for f in tmp_path.glob("p*.log"))
        assert [p.returncode for p in procs] == [0, 0], logs[-3000:]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    scn = load_scenario(scenario).with_t_final(10.0)
    ref = simulate_sampled(scn)
    for n, agent in enumerate(ref.ids):
        data = read_record(rec / f"agent_{agent}.csv")
        assert np.array_equal(data["y"], ref.y[:, n])
    facts = {a: json.loads((rec / f"agent_{a}.json").read_text()) for a in ref.ids}
    # the coupling crossed the veth as bundles: one per process and step, the own topics only every 64th step
    assert [facts[a]["bundles_sent"] for a in (1, 3)] == [scn.steps + 1] * 2
    assert all(facts[a]["published"] <= scn.steps // 64 + 2 for a in ref.ids)
    assert all(facts[a]["rejected"] == {} for a in ref.ids)
    # each process's graph scan watches the bundle topic it reads: its one publisher is agent_<first>
    assert all(facts[a]["foreign"] == [] for a in ref.ids), {a: facts[a]["foreign"] for a in ref.ids}
