"""Launch-free integration tests: real agent and monitor processes on localhost, isolated domains.

Every process a test starts carries the test's own scenario path in its
command line; the ``network`` fixture kills whatever still carries it at the
end and fails the test if anything was left.
"""
from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pytest

from passcoord_ros.agent.constants import IDLE_PUBLISH_EVERY
from passcoord_ros.core.record import COLUMNS, read_record
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate, simulate_sampled

from rosutil import fresh_domain, kill_group, long_quick, passcoord, pids_matching, ros_env, start_passcoord, wait_for


def spawn_json(scenario: Path, *flags: str, timeout: float = 400) -> tuple[dict, str]:
    res = passcoord("spawn", str(scenario), "--json", "--domain-id", str(fresh_domain()), *flags,
                    timeout=timeout)
    assert res.returncode in (0, 1), f"spawn failed ({res.returncode}):\n{res.stderr[-4000:]}"
    return json.loads(res.stdout), res.stderr


def assert_equals_reference(record: Path, scenario: Path, t_final: float | None):
    """Every agent's y, lambda and z at every step equal the centralized sampled reference's, to the bit.

    And the whole record (every column: u, d, d0_hat, the flags) is, byte for byte, the record
    ``simulate`` writes of the same scenario and horizon. Returns the reference.
    """
    scn = load_scenario(scenario).with_t_final(t_final)
    reference = record.with_name(record.stem + ".reference.csv")
    ref = simulate(scn, "sampled", reference)
    data = read_record(record)
    assert list(data) == list(COLUMNS)
    for n, agent in enumerate(scn.ids):
        sel = data["agent"] == agent
        assert np.array_equal(data["step"][sel], np.arange(scn.steps + 1))
        for column, want in (("y", ref.y), ("lambda", ref.lam), ("z", ref.z)):
            assert np.array_equal(data[column][sel], want[:, n]), (agent, column)
    assert record.read_bytes() == reference.read_bytes()
    return ref


#: The lockstep network over ROS is compared with the reference over the first INVENTORY_T_FINAL s
#: (2000 steps, no disturbance in this scenario); that the reference reaches the paper's y* within
#: 1e-6 by t = 120 s is test_core.py's (the reference in process, its full horizon).
INVENTORY_T_FINAL = 20.0


def test_lockstep_inventory_equals_the_reference_at_every_step(network, tmp_path):
    record = tmp_path / "a.csv"
    summary, _ = spawn_json(network / "inventory.yaml", "--mode", "lockstep", "--t-final", str(INVENTORY_T_FINAL),
                            "--record", str(record))
    assert summary["mode"] == "lockstep" and summary["steps"] == 2000
    ref = assert_equals_reference(record, network / "inventory.yaml", INVENTORY_T_FINAL)
    assert summary["y"] == [float(v) for v in ref.y[-1]] and summary["y_star"] == ref.y_star.tolist()
    assert summary["max_abs_error"] == ref.max_abs_error and summary["converged"] is False


@pytest.mark.parametrize("name,t_final", [("chua_consensus", 35.0), ("nonminimum_phase", 20.0)])
def test_lockstep_paper_scenarios_equal_the_reference(network, tmp_path, name, t_final):
    """chua_consensus past its disturbance's start at 30 s; nonminimum_phase over its first 20 s."""
    record = tmp_path / "a.csv"
    spawn_json(network / f"{name}.yaml", "--t-final", str(t_final), "--record", str(record))
    assert_equals_reference(record, network / f"{name}.yaml", t_final)


def test_grouped_processes_equal_one_process_per_agent(network, tmp_path):
    """Two chua agents per process (one batch each): the record is simulate's byte for byte, as one per process's.

    (One agent per process: test_lockstep_paper_scenarios_equal_the_reference.)
    """
    record = tmp_path / "k2.csv"
    spawn_json(network / "chua_consensus.yaml", "--t-final", "5", "--record", str(record),
               "--agents-per-process", "2")
    assert_equals_reference(record, network / "chua_consensus.yaml", 5.0)


@pytest.mark.serial
@pytest.mark.parametrize("name,per_process", [("inventory", "1"), ("chua", "1"), ("nonminimum_phase", "1"),
                                              ("inventory", "2")])
def test_realtime_converges_to_the_same_tolerance(network, name, per_process):
    """One agent per process, and two (co-located neighbours through the in-process queue).

    On test/scenarios/quick_*.yaml: the paper's three plants, costs and y*, made to converge within
    their own tolerance in seconds (the paper's horizons are 90 to 200 s); the sampled reference of
    each converges too (checked here, in process), so the realtime run reaches what lockstep does.
    """
    scn = load_scenario(network / f"quick_{name}.yaml")
    assert simulate_sampled(scn).converged
    summary, _ = spawn_json(network / f"quick_{name}.yaml", "--mode", "realtime", "--speed", "4",
                            "--agents-per-process", per_process, timeout=60 + 2 * scn.t_final / 4 + 120)
    assert summary["mode"] == "realtime"
    assert summary["converged"], summary
    assert summary["max_abs_error"] <= scn.tolerance
    assert np.allclose(summary["y_star"], scn.optimum.y_star)
    ages = summary["age_steps"]          # each step an agent took counted once
    # started together, every agent takes (nearly) every step: a fixed 4 s start lead had 46 % here
    assert 0.9 * len(scn.ids) * scn.steps <= ages["n"] <= len(scn.ids) * scn.steps, ages
    assert ages["p50"] <= ages["p99"] <= ages["p99.9"] <= ages["max"] == min(summary["max_age_steps"], 63)


@pytest.mark.serial
def test_killed_agent_makes_spawn_exit_3_naming_it(network, tmp_path):
    scenario = long_quick(network)              # a horizon no run reaches: the kill ends it
    env = ros_env()
    env["TMPDIR"] = str(tmp_path)
    # --record: every step in the parts (without it, a 20000-step run records every 10th)
    proc = start_passcoord("spawn", str(scenario), "--record", str(tmp_path / "run.csv"),
                           "--domain-id", str(fresh_domain()), env=env)
    try:
        victim = wait_for(lambda: pids_matching(str(scenario), "agent_ids:=[3]"), 60, "agent 3 to start")
        wait_for(lambda: any(p.stat().st_size > 50_000 for p in tmp_path.glob("passcoord-*/agent_3.csv")),
                 90, "agent 3 to be under way")
        import os
        os.kill(victim[0], signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
    finally:
        kill_group(proc)
    assert proc.returncode == 3, err
    assert "agent 3 died (killed by signal 9)" in err
    wait_for(lambda: not pids_matching(str(scenario)), 10, "every process to stop")


def test_ctrl_c_leaves_a_complete_well_formed_record(network, tmp_path):
    record = tmp_path / "partial.csv"
    scenario = network / "inventory.yaml"
    env = ros_env()
    env["TMPDIR"] = str(tmp_path)        # spawn's run directory lands here, so progress can be seen
    proc = start_passcoord("spawn", str(scenario), "--record", str(record), "--domain-id", str(fresh_domain()),
                           env=env)
    try:
        wait_for(lambda: any(p.stat().st_size > 100_000 for p in tmp_path.glob("passcoord-*/agent_*.csv")),
                 90, "the agents to be well under way")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        kill_group(proc)
    assert proc.returncode == 3, err
    assert "interrupted" in err
    lines = record.read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS)
    assert len(lines) > 1 + 4 * 10
    assert all(len(line.split(",")) == len(COLUMNS) for line in lines)
    data = read_record(record)
    steps = data["step"]
    assert len(steps) % 4 == 0 and set(np.bincount(steps)) == {4}   # every step has all four agents
    ref = simulate_sampled(load_scenario(scenario).with_t_final(steps.max() * 0.01))
    for n, agent in enumerate((1, 2, 3, 4)):
        assert np.array_equal(data["y"][data["agent"] == agent], ref.y[:, n]), agent   # bit for bit, as README says
    wait_for(lambda: not pids_matching(str(scenario)), 10, "every process to stop")


def _ten_inventories(path: Path) -> Path:
    """10 inventories on a ring with chords; agents 3 and 8 see a sinusoid (stepped alone in a batch)."""
    import yaml
    rng = np.random.default_rng(11)
    agents = []
    for i in range(1, 11):
        a = {"id": i, "plant": {"type": "inventory", "theta": round(float(rng.uniform(1, 4)), 3),
                                "demand": round(float(rng.uniform(1, 4)), 3)},
             "cost": {"type": "quadratic", "a": round(float(rng.uniform(0.1, 0.4)), 3), "b": -0.1},
             "resource": round(float(rng.uniform(1, 4)), 3)}
        if i in (3, 8):
            a["sensor"] = {"disturbance": {"start": 0.5, "terms": [{"amplitude": 0.5, "frequency": 2.0}]}}
        agents.append(a)
    edges = [[i, i % 10 + 1] for i in range(1, 11)] + [[1, 5], [2, 7], [4, 9]]
    doc = {"version": 1, "name": "ten", "graph": {"edges": edges}, "time": {"dt": 0.01, "t_final": 3.0},
           "controller": {"gamma": 1.0, "regulator": True}, "initial": {"seed": 3, "range": [0.0, 6.0]},
           "agents": agents}
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_every_grouping_and_batch_path_equals_the_reference_to_the_bit(network, tmp_path):
    """One batch of 10, batches of 3 across processes, unbatched groups, with and without bundles.

    Every run is signed: with a fresh key (spawn's default), groups of 3 with a key file of the user's.
    (One agent per process: test_lockstep_paper_scenarios_equal_the_reference.)
    """
    scenario = _ten_inventories(network / "ten.yaml")
    key = tmp_path / "key"
    key.write_bytes(bytes(range(32)))
    key.chmod(0o600)
    scn = load_scenario(scenario)
    ref = simulate(scn, "sampled", tmp_path / "reference.csv")
    runs = {"1 process": ["--agents-per-process", "10"],
            "groups of 3, key file": ["--agents-per-process", "3", "--auth-key", str(key)],
            "groups of 5, no batch": ["--agents-per-process", "5", "--no-batch"],
            "groups of 5": ["--agents-per-process", "5"], "groups of 5, no bundles": ["--agents-per-process", "5",
                                                                                      "--no-bundles"]}
    texts, messages = {}, {}
    for name, flags in runs.items():
        record = tmp_path / f"{len(texts)}.csv"
        summary, err = spawn_json(scenario, "--record", str(record), *flags)
        assert summary["steps"] == scn.steps, (name, err[-2000:])
        messages[name] = summary["coupling_messages_per_step"]
        data = read_record(record)
        for n, agent in enumerate(scn.ids):
            sel = data["agent"] == agent
            assert np.array_equal(data["step"][sel], np.arange(scn.steps + 1)), name
            for col, want in (("y", ref.y), ("lambda", ref.lam), ("z", ref.z)):
                assert np.array_equal(data[col][sel], want[:, n]), (name, agent, col)
        texts[name] = record.read_text()
    assert set(texts.values()) == {(tmp_path / "reference.csv").read_text()}      # simulate's record, every column
    # two processes of 5: one bundle each per step, and each agent's own topic every 64th step (ros2 topic echo)
    groups = [set(g) for g in scn.graph.groups(5)]
    boundary = [i for g in groups for i in g if any(j not in g for j, _ in scn.agent(i).neighbours)]
    idle = 10 * (1 / IDLE_PUBLISH_EVERY + 2 / scn.steps)
    assert 2 <= messages["groups of 5"] <= 2 + idle
    assert len(boundary) <= messages["groups of 5, no bundles"] <= len(boundary) + idle
    assert messages["1 process"] <= idle
