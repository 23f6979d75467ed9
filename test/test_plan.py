"""One network plan for spawn and launch: the two cannot plan a run differently.

spawn's side is read back from the command lines it would execute (``-p name:=value``
parsed as YAML, as rclpy reads them); launch's side is the specs the launch file turns
into ``launch_ros`` Nodes. The shutdown rules of the launch are tested on their own, and
a launch plan with a simulated topic plant is run launch-free (parameters in a ``/**``
params file, as launch_ros passes them) to its verdict.
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from passcoord_ros.agent.bundle import flat_layout
from passcoord_ros.cli import build_parser
from passcoord_ros.core.errors import UsageError
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate
from passcoord_ros.launch_plan import MONITOR_GRACE_S, LaunchEnd, launch_plan, node_specs, prepare
from passcoord_ros.plan import PER_RUN, NetworkPlan, RunOptions, network_plan
from passcoord_ros.plan import prepare as prepare_run
from passcoord_ros.spawn import options_from_args

from conftest import CONFIG
from rosutil import fresh_domain, ros_env
from test_plants import external

SHIPPED = sorted(CONFIG.glob("*.yaml"))


def spawn_side(path: Path, *flags: str) -> list[tuple]:
    """What spawn executes: each command line's executable, and its ``-p`` values read back as YAML."""
    args = build_parser().parse_args(["spawn", str(path), "--domain-id", "5", *flags])
    scn = load_scenario(path)
    plan = network_plan(scn.with_t_final(args.t_final), options_from_args(scn, args))
    out = []
    for node in plan.nodes:
        cmd = node.command("python")
        assert cmd[:3] == ["python", "-m", f"passcoord_ros.{node.executable}"] and cmd[3] == "--ros-args"
        pairs = [cmd[k + 1].split(":=", 1) for k in range(4, len(cmd), 2)]
        assert all(cmd[k] == "-p" for k in range(4, len(cmd), 2))
        out.append((node.executable, {name: yaml.safe_load(text) for name, text in pairs}))
    return out


def launch_side(path: Path, **arguments: str) -> list[tuple]:
    """What the launch file starts: each Node's executable and its parameters."""
    return [(s.executable, s.parameters) for s in node_specs(launch_plan({"scenario": str(path), **arguments}))]


def assert_same_network(spawned: list[tuple], launched: list[tuple]) -> None:
    assert [e for e, _ in spawned] == [e for e, _ in launched]
    for (exe, a), (_, b) in zip(spawned, launched):
        drawn = [k for k in PER_RUN if k in a or k in b]
        assert all(k in a and k in b for k in drawn), (exe, drawn)          # present in both
        assert {k: v for k, v in a.items() if k not in drawn} == {k: v for k, v in b.items() if k not in drawn}


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_launch_and_spawn_plan_every_shipped_scenario_alike(path):
    spawned, launched = spawn_side(path), launch_side(path)
    assert_same_network(spawned, launched)
    scn = load_scenario(path)
    agents = [p for e, p in spawned if e == "agent_node"]
    assert sorted(i for p in agents for i in p["agent_ids"]) == sorted(scn.ids)
    assert [p for e, p in spawned if e == "monitor_node"][0]["exit_when_done"] is True
    assert len({p["run_id"] for p in agents}) == 1                     # one run
    assert_same_network(spawn_side(path, "--mode", "realtime", "--speed", "2.5", "--t-final", "3",
                                   "--telemetry-every", "7", "--agents-per-process", "2"),
                        launch_side(path, mode="realtime", speed="2.5", t_final="3", telemetry_every="7",
                                    agents_per_process="2"))


def test_the_groups_are_the_graphs_in_both(tmp_path):
    """Grouping by graph.groups (edges kept inside), not by consecutive ids."""
    path = CONFIG / "chua_consensus.yaml"
    scn = load_scenario(path)
    expected = [sorted(g) for g in scn.graph.groups(2)]
    for side in (spawn_side(path, "--agents-per-process", "2"), launch_side(path, agents_per_process="2")):
        assert [p["agent_ids"] for e, p in side if e == "agent_node"] == expected


def test_grouped_lockstep_processes_share_one_layout_of_their_batches_in_both(tmp_path):
    """Processes of several agents send each other bundles: each is told the same layout, listing them all."""
    path = CONFIG / "chua_consensus.yaml"
    for side in (spawn_side(path, "--agents-per-process", "2"), launch_side(path, agents_per_process="2")):
        agents = [p for e, p in side if e == "agent_node"]
        assert len(agents) > 1
        assert [p["bundle_layout"] for p in agents] == [flat_layout(p["agent_ids"] for p in agents)] * len(agents)
    for flags in (("--agents-per-process", "1"), ("--agents-per-process", "2", "--no-bundles"),
                  ("--agents-per-process", "2", "--no-batch"), ("--agents-per-process", "2", "--mode", "realtime"),
                  ("--agents-per-process", "2", "--bag", str(tmp_path / "bag"))):
        assert all("bundle_layout" not in p for e, p in spawn_side(path, *flags) if e == "agent_node"), flags


def test_topic_plants_the_key_and_the_recorder_are_in_both_plans(tmp_path):
    path = external(tmp_path)
    key = tmp_path / "key"
    key.write_bytes(b"k" * 32)
    key.chmod(0o600)
    bag = tmp_path / "bag"
    spawned = spawn_side(path, "--auth-key", str(key), "--bag", str(bag))
    launched = launch_side(path, auth_key=str(key), bag=str(bag))
    assert_same_network(spawned, launched)
    executables = [e for e, _ in launched]
    assert executables.count("plant_node") == 2 and executables.count("bag_node") == 1
    assert {p["agent_id"] for e, p in launched if e == "plant_node"} == {2, 4}
    assert all(p["auth_key_file"] == str(key) and p["extra_readers"] == 1 for e, p in launched if e == "agent_node")


def test_a_plan_is_immutable_and_equal_to_itself_rebuilt():
    scn = load_scenario(CONFIG / "inventory.yaml")
    a = network_plan(scn, RunOptions(domain_id=3, run_id=11), run_dir=Path("/tmp/x"))
    b = network_plan(scn, RunOptions(domain_id=3, run_id=11), run_dir=Path("/tmp/x"))
    assert a == b and hash(a) == hash(b)
    with pytest.raises(AttributeError):
        a.mode = "realtime"
    assert isinstance(a, NetworkPlan) and a.groups == ((1,), (2,), (3,), (4,))


@pytest.mark.parametrize("arguments, line", [
    ({"mode": "fast"}, "launch argument mode: must be one of lockstep, realtime (got 'fast')"),
    ({"speed": "1e9", "mode": "realtime"}, "launch argument speed: must be in ["),
    ({"t_final": "abc"}, "t_final:=abc: not a number"),
])
def test_a_bad_launch_argument_ends_the_start_in_one_line(arguments, line):
    with pytest.raises(UsageError) as err:
        launch_plan({"scenario": str(CONFIG / "inventory.yaml"), **arguments})
    assert str(err.value).startswith(line) and "\n" not in str(err.value), err.value


# -- the launch's shutdown rules ---------------------------------------------------------------------

def _plan(tmp_path, path=CONFIG / "inventory.yaml", **arguments):
    plan = launch_plan({"scenario": str(path), **arguments})
    return plan


def test_the_launch_ends_when_the_agents_and_the_monitor_have_ended():
    end = LaunchEnd(_plan(None))
    for label in ("agent 1", "agent 2", "agent 3"):
        assert end.exited(label, 0) == []
    assert end.exited("monitor", 0) == []                     # agent 4 still runs
    actions = end.exited("agent 4", 0)
    assert actions[0] == ("shutdown", "the run ended")
    assert actions[1][0] == "say"                             # nothing else alive: the last line now


def test_a_monitor_that_missed_the_end_gets_a_grace_then_the_launch_ends():
    end = LaunchEnd(_plan(None))
    for label in ("agent 1", "agent 2", "agent 3"):
        assert end.exited(label, 0) == []
    assert end.exited("agent 4", 0) == [("shutdown_in", MONITOR_GRACE_S)]
    assert end.timer_fired() == [("shutdown", "the run ended")]
    assert [k for k, _ in end.exited("monitor", -2)] == ["say"]     # stopped by the shutdown: no failure
    assert end.timer_fired() == []


def test_the_verdict_waits_for_the_last_process(tmp_path):
    end = LaunchEnd(_plan(tmp_path, external(tmp_path), bag=str(tmp_path / "bag")))
    for label in ("agent 1", "agent 2", "agent 3"):
        assert end.exited(label, 0) == []
    assert end.exited("agent 4", 0) == [("shutdown_in", MONITOR_GRACE_S)]
    assert end.exited("monitor", 0) == [("shutdown", "the run ended")]
    assert end.exited("plant of agent 2", 0) == [] and end.exited("plant of agent 4", -2) == []
    assert [kind for kind, _ in end.exited("recorder", 0)] == ["say"]


def test_a_failed_start_ends_the_whole_launch_at_once():
    end = LaunchEnd(_plan(None))
    actions = end.exited("agent 3", 2)
    assert actions == [("shutdown", "agent 3 failed (exit code 2)")]
    for label in ("agent 1", "agent 2", "agent 4"):    # stopped by the shutdown: no second failure
        assert end.exited(label, -2) == []
    assert end.exited("monitor", 0) == [("say", end.final_line())]
    assert end.final_line().startswith("run failed: agent 3 failed (exit code 2); logs and parts in ")


def test_ctrl_c_is_no_failure_of_the_nodes_it_stops():
    end = LaunchEnd(_plan(None))
    end.interrupted()
    for label in ("agent 1", "agent 2", "agent 3", "agent 4"):
        assert end.exited(label, 3 if label == "agent 2" else -2) == []
    assert end.exited("monitor", 0) == [("say", end.final_line())]
    assert end.final_line().startswith("interrupted")


# -- a launched topic plant reaches its verdict, launch-free -------------------------------------------

def _params_file(directory: Path, n: int, parameters: dict) -> Path:
    """The parameters as launch_ros hands them to a Node: a params file under ``/**``."""
    path = directory / f"params_{n}.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": parameters}}))
    return path


def test_a_launch_with_a_simulated_topic_plant_reaches_its_verdict(network, tmp_path, monkeypatch):
    path = external(network, agents=(2,), t_final=2.0)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(fresh_domain()))
    plan = launch_plan({"scenario": str(path)})
    specs = node_specs(plan)
    assert [s.executable for s in specs].count("plant_node") == 1
    prepare(plan)      # as the launch file does: the run directory and its fresh key
    end = LaunchEnd(plan)
    env = dict(ros_env(), ROS_DOMAIN_ID=str(plan.domain))
    procs = {s.label: subprocess.Popen([sys.executable, "-m", f"passcoord_ros.{s.executable}", "--ros-args",
                                        "--params-file", str(_params_file(tmp_path, n, s.parameters))],
                                       env=env, stdout=subprocess.DEVNULL, start_new_session=True,
                                       stderr=open(tmp_path / f"{s.executable}_{n}.log", "wb"))
             for n, s in enumerate(specs)}
    said, deadline, timer = [], time.monotonic() + 240, None
    try:
        while procs and time.monotonic() < deadline:
            for label, proc in list(procs.items()):
                if proc.poll() is not None:
                    del procs[label]
                    decided = end.exited(label, proc.returncode)
                    said += [text for kind, text in decided if kind == "say"]
                    if any(k == "shutdown" for k, _ in decided):
                        for p in procs.values():
                            p.send_signal(2)
                    if any(k == "shutdown_in" for k, _ in decided):
                        timer = time.monotonic() + MONITOR_GRACE_S
            if timer is not None and time.monotonic() > timer:
                timer = None
                if end.timer_fired():
                    for p in procs.values():
                        p.send_signal(2)
            time.sleep(0.05)
    finally:
        for p in procs.values():
            p.kill()
    logs = {p.name: p.read_text()[-600:] for p in tmp_path.glob("*.log")}
    assert not procs, f"the launch did not end: {logs}"
    ref = simulate(load_scenario(path), "split")             # the split scheme: a plant node's run, to the bit
    assert said == [f"inventory: t = 2 s, 200 steps: max |y_i - y_i*| = {ref.max_abs_error:.3g} "
                    f"(tolerance 1e-06): NOT converged"], (said, logs)
    assert np.isfinite(ref.max_abs_error) and not ref.converged


@pytest.mark.parametrize("n, steps, every", [(4, 5000, 5), (4, 800, 1), (1024, 4500, 19), (1024, 200, 1)])
def test_without_a_record_the_summary_parts_stay_small_in_all_whatever_the_size(tmp_path, n, steps, every):
    # at most 1000 rows per agent, and about 250 000 for the whole network
    from passcoord_ros.bench.scenarios import scale_scenario
    scn = load_scenario(scale_scenario(n, seed=1, path=tmp_path / "s.yaml", t_final=steps * 0.01))
    plan = network_plan(scn, RunOptions(mode="lockstep", domain_id=fresh_domain()), run_dir=tmp_path / "run",
                        probe_domain=False)
    assert {p.parameters["record_every"] for p in plan.agent_processes} == {every}
    with_record = network_plan(scn, RunOptions(mode="lockstep", domain_id=fresh_domain(), record=tmp_path / "r.csv"),
                               run_dir=tmp_path / "run2", probe_domain=False)
    assert all("record_every" not in p.parameters for p in with_record.agent_processes)


def test_a_signed_run_split_across_hosts_needs_a_fresh_run_id_given_to_every_part(tmp_path):
    """A run id derived from the shared key is the next run's too: its replayed signed messages would count."""
    key = tmp_path / "k.key"
    key.write_text("ab" * 32)
    key.chmod(0o600)
    scn = load_scenario(CONFIG / "inventory.yaml")
    with pytest.raises(UsageError) as exc:
        network_plan(scn, RunOptions(only=(1, 2), auth_key=str(key), domain_id=5), run_dir=tmp_path / "r")
    line = str(exc.value)
    assert line.startswith("--agents: a run split across hosts needs one fresh --run-id N") and "\n" not in line
    drawn = {int(str(e.value).split("--run-id ")[2].split(",")[0])
             for e in [pytest.raises(UsageError, network_plan, scn, RunOptions(only=(1,), auth_key=str(key),
                                                                               domain_id=5)) for _ in range(3)]}
    assert len(drawn) == 3                                      # a fresh suggestion each time
    plans = [network_plan(scn, RunOptions(only=ids, auth_key=str(key), run_id=99, domain_id=5),
                          run_dir=tmp_path / f"r{ids[0]}") for ids in ((1, 2), (3, 4))]
    assert {p.run_id for p in plans} == {99}


def test_a_key_already_in_the_run_directory_is_never_reused_and_a_failed_run_keeps_no_key(tmp_path):
    from passcoord_ros.plan import forget_key
    scn = load_scenario(CONFIG / "inventory.yaml")
    plan = network_plan(scn, RunOptions(domain_id=5), run_dir=tmp_path / "run")
    (tmp_path / "run").mkdir(mode=0o700)
    plan.key.write_text("planted" * 8)
    with pytest.raises(UsageError, match="a key is already there; a run's fresh key is never reused"):
        prepare_run(plan)
    plan.key.unlink()
    prepare_run(plan)
    assert plan.key.stat().st_mode & 0o777 == 0o600 and len(plan.key.read_text().strip()) == 64
    forget_key(plan)
    assert not plan.key.exists() and (tmp_path / "run").is_dir()
