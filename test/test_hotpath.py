"""The lockstep hot path: raw coupling bytes, the in-process bus, grouping by graph cuts.

The byte layout is checked against rclpy's own serializer, the groups against
graphs whose best cut is known by construction, and every hot-path variant of a
real network run against the centralized reference.
"""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray

from passcoord_ros.core.graph import Graph, random_connected_graph
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.nodes.hotpath import LocalBus
from passcoord_ros.wire.codec import decode_coupling_raw, encode_coupling_raw
from passcoord_ros.wire.messages import decode_coupling, encode_coupling
from passcoord_ros.network.plan import agent_groups, choose_groups
from passcoord_ros.protocol import Rejected
from passcoord_ros.network.spawn import spawn_network

from rosutil import ROOT, fresh_domain
from test_network import assert_equals_reference


def test_raw_encoding_is_rclpys_serialization():
    rng = np.random.default_rng(3)
    for _ in range(200):
        agent, epoch, step = int(rng.integers(1, 500)), int(rng.integers(0, 2**50)), int(rng.integers(0, 10**7))
        run = int(rng.integers(0, 2**48))
        t, lam, z = (float(v) for v in rng.normal(size=3) * 100)
        ours = encode_coupling_raw(agent, run, epoch, step, t, lam, z)
        msg = encode_coupling(agent, run, epoch, step, t, lam, z)
        theirs = serialize_message(msg)
        assert len(ours) == len(theirs)
        assert deserialize_message(ours, Float64MultiArray) == msg        # rclpy reads our bytes as the message
        assert ours[-56:] == theirs[-56:]                                 # the doubles, in place
        fast, general = decode_coupling_raw(ours, agent, run), decode_coupling(msg, agent, run)
        assert fast == general and (fast.lam, fast.z, fast.step, fast.run) == (lam, z, step, run)
    assert msg.layout.dim[0].label == "agent,run,epoch,step,t,lambda,z"


def test_raw_decoding_refuses_what_the_general_path_refuses():
    good = encode_coupling_raw(2, 9, 7, 5, 0.05, 0.5, 0.25)
    head = good[:-56]
    cases = {
        "nonfinite": head + struct.pack("<7d", 2, 9, 7, 5, 0.05, math.nan, 0.25),
        "sender": head + struct.pack("<7d", 3, 9, 7, 5, 0.05, 0.5, 0.25),
        "run": head + struct.pack("<7d", 2, 8, 7, 5, 0.05, 0.5, 0.25),
        "step": head + struct.pack("<7d", 2, 9, 7, 5.5, 0.05, 0.5, 0.25),
        "magnitude": head + struct.pack("<7d", 2, 9, 7, 5, 0.05, 1e300, 1e300),
        "malformed": good[:30],
        "oversized": good + b"\x00" * 2000,
        "length": serialize_message(Float64MultiArray(data=[2.0, 9.0, 7.0, 5.0, 0.05, 0.5])),
    }
    for reason, data in cases.items():
        with pytest.raises(Rejected) as err:
            decode_coupling_raw(data, 2, 9)
        assert err.value.reason == reason, reason


def test_raw_decoding_checks_the_hmac_label():
    key = b"k" * 32
    signed = serialize_message(encode_coupling(2, 9, 7, 5, 0.05, 0.5, 0.25, key))
    assert decode_coupling_raw(signed, 2, 9, key).lam == 0.5
    with pytest.raises(Rejected) as err:
        decode_coupling_raw(encode_coupling_raw(2, 9, 7, 5, 0.05, 0.5, 0.25), 2, 9, key)   # unsigned
    assert err.value.reason == "auth"
    forged_run = serialize_message(encode_coupling(2, 8, 7, 5, 0.05, 0.5, 0.25, key))
    relabelled = deserialize_message(forged_run, Float64MultiArray)
    relabelled.data[1] = 9.0                      # the run is covered by the HMAC
    with pytest.raises(Rejected) as err:
        decode_coupling_raw(serialize_message(relabelled), 2, 9, key)
    assert err.value.reason == "auth"


class _Agent:
    def __init__(self, bus: LocalBus, me: int, nbrs: list[int], steps: int) -> None:
        self.me, self.nbrs, self.steps, self.bus = me, nbrs, steps, bus
        self.k, self.got, self.done, self.failure = 0, {}, False, None
        for j in nbrs:
            bus.subscribe(j, self)

    def on_coupling(self, j: int, data: bytes) -> None:
        step = decode_coupling_raw(data, j, 0).step
        self.got.setdefault(step, set()).add(j)
        while len(self.got.get(self.k, ())) == len(self.nbrs) and self.k < self.steps:
            self.k += 1
            self.bus.publish(self.me, encode_coupling_raw(self.me, 0, 1, self.k, 0.0, 0.0, 0.0))
        self.done = self.k >= self.steps


def test_local_bus_runs_a_long_chain_without_recursion():
    """A path of 300 agents stepping 50 times through one queue: no recursion, nobody left behind."""
    bus = LocalBus(range(1, 301))
    agents = [_Agent(bus, i, [j for j in (i - 1, i + 1) if 1 <= j <= 300], 50) for i in range(1, 301)]
    for a in agents:
        bus.publish(a.me, encode_coupling_raw(a.me, 0, 1, 0, 0.0, 0.0, 0.0))
    delivered = bus.drain()
    assert all(a.k == 50 for a in agents)
    assert delivered == 2 * 299 * 51   # every edge, both ways, steps 0..50


def test_groups_cut_between_cliques():
    """Four 8-cliques in a ring of single edges: groups of 8 are the cliques (cut 4 edges)."""
    edges = {}
    for c in range(4):
        ids = range(8 * c + 1, 8 * c + 9)
        edges.update({(i, j): 1.0 for i in ids for j in ids if i < j})
        edges[(8 * c + 8, (8 * c + 9) if c < 3 else 1)] = 1.0
    edges = {(min(a, b), max(a, b)): w for (a, b), w in edges.items()}
    g = Graph(tuple(range(1, 33)), edges)
    got = sorted(sorted(x) for x in g.groups(8))
    assert got == [list(range(8 * c + 1, 8 * c + 9)) for c in range(4)]
    assert sorted(sorted(x) for x in g.groups(16)) in (
        [list(range(1, 17)), list(range(17, 33))], [list(range(1, 9)) + list(range(25, 33)), list(range(9, 25))])


@pytest.mark.parametrize("n,k", [(128, 64), (128, 16), (50, 7), (9, 4)])
def test_groups_partition_and_beat_consecutive_ids(n, k):
    g = random_connected_graph(range(1, n + 1), extra_edges=n // 2, seed=n + k)
    groups = g.groups(k)
    assert sorted(i for grp in groups for i in grp) == list(range(1, n + 1))
    assert max(len(grp) for grp in groups) <= k and len(groups) == math.ceil(n / k)
    where = {i: n_ for n_, grp in enumerate(groups) for i in grp}
    inside = sum(where[a] == where[b] for a, b in g.edges)
    consecutive = sum((a - 1) // k == (b - 1) // k for a, b in g.edges)
    assert inside > consecutive


def test_spawn_groups_large_lockstep_networks_into_one_batch_and_realtime_ones_per_core(monkeypatch):
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert choose_groups(4, None) == 1 and choose_groups(8, None) == 1
    assert choose_groups(9, None) == 9 and choose_groups(128, None) == 128     # lockstep: one batch
    assert choose_groups(9, None, "realtime") == 5 and choose_groups(128, None, "realtime") == 64
    assert choose_groups(128, 2) == 16      # at most 4 agent processes per core
    scn = load_scenario_for_groups()
    groups = agent_groups(scn, scn.ids, 2)
    assert sorted(i for grp in groups for i in grp) == list(scn.ids)


def load_scenario_for_groups():
    from pathlib import Path
    return load_scenario(Path(__file__).resolve().parents[1] / "config" / "inventory.yaml")


@pytest.mark.serial    # the executors' waits: a 1 s liveliness lease lapsed at the start under load
@pytest.mark.parametrize("params", [{"executor": "events"}, {"executor": "single"}, {"intra_process": False}])
def test_every_hot_path_variant_equals_the_reference(network, tmp_path, params):
    """The default (own wait set, in-process bus) is tested everywhere else; here the others."""
    scn = load_scenario(network / "chua_consensus.yaml").with_t_final(3.0)
    record = tmp_path / "v.csv"
    run = spawn_network(scn, per_process=2, domain_id=fresh_domain(), record=record, quiet=True,
                        extra_params=params, timeout=240.0)
    assert run.steps == scn.steps
    assert_equals_reference(record, network / "chua_consensus.yaml", 3.0)


def test_spawn_reaps_a_finished_agent_whose_teardown_hangs(tmp_path):
    """Fast DDS can livelock in destroy_participant: an agent whose results are written is killed."""
    import json
    import os
    import time

    from passcoord_ros.network.supervisor import Child, Policy
    g = Child([3, 4], ["true"], tmp_path / "log")
    assert not g.finished_but_stuck(tmp_path)                       # nothing written yet
    old = time.time() - Policy.teardown_grace_s - 1
    for i, done in ((3, True), (4, False)):
        (tmp_path / f"agent_{i}.json").write_text(json.dumps({"agent": i, "done": done}))
        os.utime(tmp_path / f"agent_{i}.json", (old, old))
    assert not g.finished_but_stuck(tmp_path)                       # agent 4 did not finish
    (tmp_path / "agent_4.json").write_text(json.dumps({"agent": 4, "done": True}))
    assert not g.finished_but_stuck(tmp_path)                       # just written: give it time
    os.utime(tmp_path / "agent_4.json", (old, old))
    assert g.finished_but_stuck(tmp_path)


def test_spawn_starts_again_an_agent_process_that_hung_while_starting(tmp_path):
    """A process not built by the limit (Fast DDS can hang creating a participant) is killed and started once more.

    Agent 3's process never writes its timing file; agent 4's says it is built. Only 3 is started again,
    once: a second hang is left to the neighbours' start timeout, which names it missing.
    """
    import json
    import sys
    import time

    from passcoord_ros.core.scenario import load_scenario
    from passcoord_ros.network.plan import RunOptions, network_plan
    from passcoord_ros.network.supervisor import Policy, Supervisor
    plan = network_plan(load_scenario(ROOT / "config" / "inventory.yaml"), RunOptions(domain_id=3), run_dir=tmp_path)
    said: list[str] = []
    sup = Supervisor(plan, Policy(start_hang_s=0.3, start_hang_per_agent_s=0.0), shout=said.append)
    hung, up = (next(c for c in sup.agents if c.ids == [i]) for i in (3, 4))
    for c in (hung, up):
        c.cmd = [sys.executable, "-c", "import time; time.sleep(60)"]
        sup._start(c)
    try:
        (tmp_path / "timing_4.json").write_text(json.dumps({"process_start": 0.0, "built": 1.0}))
        assert sup._check_agent(hung) and sup._check_agent(up) and not said      # within the limit: nothing
        first = hung.proc
        time.sleep(0.4)
        assert sup._check_agent(hung) and sup._check_agent(up)
        assert first.poll() is not None and hung.proc is not first and hung.proc.poll() is None   # killed, again
        assert up.up and hung.start_retries == 1 and said == [
            "spawn: agent 3 was not up 0.3 s after it started (its middleware hung while starting?); "
            "killed, and started again"]
        second = hung.proc
        time.sleep(0.4)
        assert sup._check_agent(hung) and hung.proc is second and len(said) == 1    # once only
    finally:
        for c in (hung, up):
            c.proc.kill()
            c.proc.wait(5)


def test_compat_refuses_an_rclpy_outside_the_checked_range_in_one_line():
    """The private rclpy API is checked against one range, the same as package.xml's bound."""
    import subprocess
    import sys
    import xml.etree.ElementTree as ET

    from passcoord_ros import compat
    from rosutil import ROOT
    assert compat.mismatch(compat.installed_versions()[0]) is None            # what is installed here passes
    for version in ("8.0.0", "7.0.3", "6.1"):
        why = compat.mismatch(version)
        assert why.startswith(f"rclpy {version} is not supported: passcoord_ros needs rclpy >= 7.1, < 8.0")
    assert "Executor._wait_for_ready_callbacks" in compat.mismatch("7.1.6", [compat.PRIVATE[1]])
    dep = next(e for e in ET.parse(ROOT / "package.xml").getroot().findall("exec_depend") if e.text == "rclpy")
    assert (dep.get("version_gte"), dep.get("version_lt")) == ("7.1.0", "8.0.0")
    assert compat.SUPPORTED == ((7, 1), (8, 0))
    fake = ("import importlib.metadata as m\n"
            "real = m.version\n"
            "m.version = lambda name: '8.1.0' if 'rclpy' in name else real(name)\n"
            "import passcoord_ros.nodes.hotpath\n")
    proc = subprocess.run([sys.executable, "-c", fake], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines()[-1].startswith(
        "passcoord_ros.compat.RclpyMismatch: rclpy 8.1.0 is not supported: passcoord_ros needs rclpy >= 7.1, < 8.0")


@pytest.mark.parametrize("executor", ["waitset", "events"])
def test_the_benchs_raw_ping_pong_completes_every_round_trip(tmp_path, executor):
    """The bench's secondary baseline, as ``passcoord bench`` runs it.

    The own wait set variant serves its subscription through the agents' CouplingLoop: a
    receiver without ``on_coupling`` had it fail.
    """
    from types import SimpleNamespace

    from passcoord_ros.bench.pingpong import ROUND_TRIPS, run_pingpong
    res = run_pingpong(executor, SimpleNamespace(take=fresh_domain), tmp_path, str(tmp_path), timeout=60.0)
    assert res["ok"], res.get("error")
    assert res["round_trips"] == ROUND_TRIPS and res["seconds"] > 0
