"""One network plan for spawn and launch: the two cannot plan a run differently.

spawn's side is read back from the command lines it would execute (``-p name:=value``
parsed as YAML, as rclpy reads them); launch's side is the specs the launch file turns
into ``launch_ros`` Nodes. The shutdown rules of the launch are tested on their own, and
a launch plan with a simulated topic plant is run launch-free (parameters in a ``/**``
params file, as launch_ros passes them) to its verdict.
"""
from __future__ import annotations

import dataclasses
import json
import shutil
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
from passcoord_ros.core.record import AGENT_COLUMNS
from passcoord_ros.agent.facts import AgentFacts
from passcoord_ros.network.launch_plan import MONITOR_GRACE_S, LaunchEnd, launch_plan, live_children
from passcoord_ros.network.plan import NetworkPlan, RunOptions, network_plan
from passcoord_ros.network.plan import prepare
from passcoord_ros.network.spawn import options_from_args
from passcoord_ros.network.supervisor import Policy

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
        assert cmd[:3] == ["python", "-m", f"passcoord_ros.nodes.{node.executable}"] and cmd[3] == "--ros-args"
        pairs = [cmd[k + 1].split(":=", 1) for k in range(4, len(cmd), 2)]
        assert all(cmd[k] == "-p" for k in range(4, len(cmd), 2))
        out.append((node.executable, {name: yaml.safe_load(text) for name, text in pairs}))
    return out


#: Parameters drawn afresh for each run: present in every plan, equal in none.
PER_RUN = ("run_id", "record_dir", "auth_key_file")


def launch_side(path: Path, **arguments: str) -> list[tuple]:
    """What the launch file starts: each Node's executable and its parameters."""
    return [(n.executable, n.parameters) for n in launch_plan({"scenario": str(path), **arguments}).nodes]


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


def test_spawns_flags_are_defined_once_and_each_lands_where_its_definition_says(tmp_path):
    """The CLI declares exactly plan.SPAWN_ARGUMENTS' flags (and --plot); each lands where it says."""
    from passcoord_ros.network.plan import SPAWN_ARGUMENTS, SPAWN_FLAGS
    parser = build_parser()
    spawn = parser._subparsers._group_actions[0].choices["spawn"]
    declared = {a.option_strings[-1] for a in spawn._actions if a.option_strings} - {"--help", "--plot"}
    assert declared == {f.flag for f in SPAWN_ARGUMENTS}
    key = tmp_path / "k.key"
    key.write_text("ab" * 32)
    key.chmod(0o600)
    scn = load_scenario(CONFIG / "inventory.yaml")
    args = parser.parse_args(["spawn", str(scn.path), "--mode", "realtime", "--inject-loss", "0.25", "--inject-delay",
                              "0.01", "--priority", "10", "--inject-plant-nan", "5", "--inject-plant-noise", "0.5",
                              "--no-monitor", "--no-bundles", "--no-batch", "--json", "--agents", "3,1", "--run-id",
                              "7", "--auth-key", str(key), "--on-death", "drop", "--timeout", "9", "--domain-id", "5"])
    opts = options_from_args(scn, args)
    assert dict(opts.extra_params) == {"drop_probability": 0.25, "delay_s": 0.01, "batch": False, "priority": 10}
    assert dict(opts.plant_params) == {"nan_every": 5, "noise": 0.5}
    assert (opts.monitor, opts.bundles, opts.quiet, opts.only, opts.run_id, opts.auth_key, opts.on_death,
            opts.timeout, opts.domain_id, opts.mode) == (False, False, True, (1, 3), 7, key, "drop", 9.0, 5,
                                                         "realtime")
    assert options_from_args(scn, parser.parse_args(["spawn", str(scn.path)])) == RunOptions()
    with pytest.raises(UsageError, match="^--inject-loss/--inject-delay/--inject-plant-nan: realtime mode only"):
        options_from_args(scn, parser.parse_args(["spawn", str(scn.path), "--inject-loss", "0.1"]))
    assert SPAWN_FLAGS["drop_probability"] == "--inject-loss" and SPAWN_FLAGS["port"] == "--foxglove"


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
    # every agent waits for the monitor's and the recorder's telemetry reader; without them, for none
    assert all(p["telemetry_readers"] == 2 for e, p in spawned + launched if e == "agent_node")
    alone = spawn_side(path, "--no-monitor")
    assert all("telemetry_readers" not in p for e, p in alone if e == "agent_node")
    # a part of a split run whose monitor runs with another part: no monitor here, its reader awaited
    part = spawn_side(path, "--agents", "3,4", "--insecure", "--monitor-elsewhere")
    assert "monitor_node" not in [e for e, _ in part]
    assert [p["telemetry_readers"] for e, p in part if e == "agent_node"] == [1, 1]
    with pytest.raises(UsageError, match="^--monitor-elsewhere: only for a part of a run split across hosts"):
        spawn_side(path, "--monitor-elsewhere")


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

#: Spawn's policy, without its wait for a culprit's facts that these tests never write.
FAST = Policy(culprit_wait_s=0.05)


def _plan(tmp_path, path=CONFIG / "inventory.yaml", **arguments):
    plan = launch_plan({"scenario": str(path), **arguments})
    return dataclasses.replace(plan, run_dir=tmp_path / "run") if tmp_path is not None else plan


def _end(tmp_path, **arguments) -> LaunchEnd:
    return LaunchEnd(_plan(tmp_path, **arguments), FAST)


def _parts(plan, step: int, off: float = 0.0) -> None:
    """Each agent's part as it leaves it: its last row at ``step``, y = y* + ``off``."""
    plan.run_dir.mkdir(parents=True, exist_ok=True)
    for i, y_star in zip(plan.ids, plan.scenario.optimum.y_star):
        rows = [dict(step=k, t=k * plan.scenario.dt, agent=i, y=y_star + off, **{"lambda": 0.0}, z=0.0, u=0.0, d=0.0,
                     d0_hat=0.0, disturbed=0, compensating=0) for k in (0, step)]
        (plan.run_dir / f"agent_{i}.csv").write_text(
            ",".join(AGENT_COLUMNS) + "\n" + "".join(",".join(str(r[c]) for c in AGENT_COLUMNS) + "\n" for r in rows))
        AgentFacts(agent=i, steps=step, done=True, run_s=1.0).write(plan.run_dir)


def _exits_cleanly(end: LaunchEnd) -> list:
    for label in ("agent 1", "agent 2", "agent 3", "agent 4"):
        out = end.exited(label, 0)
    return out + end.exited("monitor", 0)


def test_the_launch_ends_when_the_agents_and_the_monitor_have_ended(tmp_path):
    end = _end(tmp_path)
    for label in ("agent 1", "agent 2", "agent 3"):
        assert end.exited(label, 0) == []
    assert end.exited("monitor", 0) == []                     # agent 4 still runs
    actions = end.exited("agent 4", 0)
    assert actions[0] == ("shutdown", "the run ended")
    assert [k for k, _ in actions[1:]] == ["say", "exit"]     # nothing else alive: the last line now


@pytest.mark.parametrize("off, code, status", [(0.0, 0, "converged"), (1.0, 1, "not converged")])
def test_the_exit_status_and_the_summary_file_follow_the_run(tmp_path, off, code, status):
    """0 converged, 1 not: the exit action, the last line naming summary.json and the status, as spawn's."""
    record = tmp_path / "run.csv"
    end = _end(tmp_path, record=str(record))
    _parts(end.plan, 12000, off)
    actions = _exits_cleanly(end)
    said = [v for k, v in actions if k == "say"]
    summary = end.plan.run_dir / "summary.json"
    verdict = "converged" if code == 0 else "NOT converged"
    assert said == [f"inventory: t = 120 s, 12000 steps: max |y_i - y_i*| = {off:.3g} (tolerance 1e-06): {verdict}; "
                    f"summary: {summary} (exit {code})"]
    assert actions[-1] == ("exit", code) and end.code == code
    facts = json.loads(summary.read_text())
    assert (facts["status"], facts["exit_code"], facts["converged"], facts["steps"]) == (status, code, not off, 12000)
    assert facts["y_star"] == list(end.plan.scenario.optimum.y_star) and facts["record"] == str(record)
    assert [p.name for p in end.plan.run_dir.iterdir()] == ["summary.json"]   # parts, facts and the key gone
    assert len(record.read_text().splitlines()) == 1 + 2 * 4                 # merged as spawn merges


def test_a_monitor_that_missed_the_end_gets_a_grace_then_the_launch_ends(tmp_path):
    end = _end(tmp_path)
    for label in ("agent 1", "agent 2", "agent 3"):
        assert end.exited(label, 0) == []
    assert end.exited("agent 4", 0) == [("shutdown_in", MONITOR_GRACE_S)]
    assert end.timer_fired() == [("shutdown", "the run ended")]
    assert [k for k, _ in end.exited("monitor", -2)] == ["say", "exit"]     # stopped by the shutdown: no failure
    assert end.timer_fired() == []


def test_the_verdict_waits_for_the_last_process(tmp_path):
    end = _end(tmp_path, path=external(tmp_path), bag=str(tmp_path / "bag"))
    for label in ("agent 1", "agent 2", "agent 3"):
        assert end.exited(label, 0) == []
    assert end.exited("agent 4", 0) == [("shutdown_in", MONITOR_GRACE_S)]
    assert end.exited("monitor", 0) == [("shutdown", "the run ended")]
    assert end.exited("plant of agent 2", 0) == [] and end.exited("plant of agent 4", -2) == []
    assert [kind for kind, _ in end.exited("recorder", 0)] == ["say", "exit"]


def test_a_failed_start_ends_the_whole_launch_at_once(tmp_path):
    end = _end(tmp_path)
    actions = end.exited("agent 3", 2)
    assert actions == [("shutdown", "agent 3 died (exit code 2)")]     # spawn's words for it
    for label in ("agent 1", "agent 2", "agent 4"):    # stopped by the shutdown: no second failure
        assert end.exited(label, -2) == []
    assert end.exited("monitor", 0) == [("say", end.final_line()), ("exit", 3)]
    assert end.final_line().startswith(f"run failed: agent 3 died (exit code 2); logs and parts in {end.plan.run_dir}")
    assert end.final_line().endswith(f"; summary: {end.plan.run_dir / 'summary.json'} (exit 3)")
    facts = json.loads((end.plan.run_dir / "summary.json").read_text())
    assert (facts["status"], facts["exit_code"], facts["reason"]) == ("failed", 3, "agent 3 died (exit code 2)")


def test_the_culprit_is_spawns(tmp_path):
    """A process killed by a signal is the culprit; else the agent the failed agents' facts blame, as spawn says."""
    end = _end(tmp_path)
    assert end.exited("agent 2", -9) == [("shutdown", "agent 2 died (killed by signal 9)")]
    end = _end(tmp_path / "b")
    end.plan.run_dir.mkdir(parents=True)
    for i in (1, 3):
        AgentFacts(agent=i, failure="agent 2 lost: liveliness lease expired at step 40",
                   culprit=2).write(end.plan.run_dir)
    assert end.exited("agent 3", 3) == [("shutdown", "agent 2 lost: liveliness lease expired at step 40 "
                                                     "(reported by agents 1, 3)")]


def test_the_watchers_only_watch_the_run_goes_on_without_them(tmp_path):
    """The monitor (or the bridge) dying is no failure of the run, as in spawn once its restarts are spent."""
    end = _end(tmp_path)
    _parts(end.plan, 12000)
    assert [k for k, _ in end.exited("monitor", -9)] == ["log"]
    for label in ("agent 1", "agent 2", "agent 3"):
        assert end.exited(label, 0) == []
    assert [k for k, _ in end.exited("agent 4", 0)] == ["shutdown", "say", "exit"]
    assert end.code == 0


def test_ctrl_c_is_no_failure_of_the_nodes_it_stops(tmp_path):
    end = _end(tmp_path)
    assert end.interrupted() == []
    for label in ("agent 1", "agent 2", "agent 3", "agent 4"):
        assert end.exited(label, 3 if label == "agent 2" else -2) == []
    assert end.exited("monitor", 0) == [("say", end.final_line()), ("exit", 3)]
    assert end.final_line().startswith("interrupted")


@pytest.mark.parametrize("how, reason", [("SIGTERM", "stopped by SIGTERM"), ("SIGINT", "interrupted (Ctrl-C)"),
                                         ("SIGHUP", "stopped by SIGHUP")])
def test_a_stop_signal_says_interrupted_where_the_parts_are_exit_3(tmp_path, how, reason):
    end = _end(tmp_path)
    _parts(end.plan, 412)
    assert end.exited("agent 1", 0) == []
    assert end.interrupted(how) == []                       # the others still run: they get their SIGINT
    assert end.exited("agent 2", 0) == [] and end.exited("agent 3", 0) == [] and end.exited("monitor", 0) == []
    assert end.exited("agent 4", 0) == [("say", end.final_line()), ("exit", 3)]
    summary = end.plan.run_dir / "summary.json"
    assert end.final_line() == (f"interrupted by {how}; every agent reached step 412; the agents' parts are in "
                                f"{end.plan.run_dir}; summary: {summary} (exit 3)")
    facts = json.loads(summary.read_text())
    assert (facts["status"], facts["exit_code"], facts["reason"], facts["steps"]) == ("interrupted", 3, reason, 412)
    assert (end.plan.run_dir / "agent_1.csv").exists() and (end.plan.run_dir / "run.csv").exists()   # kept


def test_a_stop_before_the_nodes_start_ends_the_launch_with_its_last_line(tmp_path):
    end = _end(tmp_path)
    end.interrupted("SIGTERM")
    labels = [n.label for n in end.plan.nodes]
    for label in labels[:-1]:
        assert end.launched(label, will_start=False) == []
    assert end.launched(labels[-1], will_start=False) == [("say", end.final_line()), ("exit", 3)]
    assert end.final_line().startswith("interrupted by SIGTERM before the nodes started; summary: ")


def test_the_launch_arguments_of_spawns_options(tmp_path):
    """foxglove, record, bag and insecure as spawn's --foxglove, --record, --bag, --insecure; bad ones in one line."""
    import socket
    from passcoord_ros.network.launch_plan import _foxglove
    from passcoord_ros.network.spawn import insecure_line
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    plan = _plan(None, record=str(tmp_path / "r.csv"), foxglove=str(port), insecure="true", bag=str(tmp_path / "b"))
    assert plan.record == tmp_path / "r.csv" and plan.foxglove == port and plan.key is None
    assert _foxglove({"foxglove": "true"}) == 8765 and _foxglove({"foxglove": "false"}) is None
    assert plan.bag == tmp_path / "b" and [n.executable for n in plan.nodes].count("foxglove_node") == 1
    assert insecure_line(plan, "launch") == insecure_line(plan).replace("spawn: ", "launch: ", 1)
    assert insecure_line(plan, "launch").startswith(
        f"launch: INSECURE: no key, nothing is signed: anyone in ROS domain {plan.domain} can forge this run's")
    assert _plan(None).foxglove is None
    for arguments, line in [({"foxglove": "70000"}, "foxglove:=70000: must be a TCP port"),
                            ({"record": str(tmp_path / "no" / "r.csv")}, "launch argument record: "),
                            ({"insecure": "maybe"}, "insecure:=maybe: must be true or false")]:
        with pytest.raises(UsageError) as err:
            _plan(None, **arguments)
        assert str(err.value).startswith(line) and "\n" not in str(err.value), err.value


def test_live_children_sees_a_running_child_and_not_a_finished_one():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert child.pid in live_children()
    finally:
        child.kill()
        child.wait()
    assert child.pid not in live_children()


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
    specs = plan.nodes
    assert [s.executable for s in specs].count("plant_node") == 1
    prepare(plan)      # as the launch file does: the run directory and its fresh key
    end = LaunchEnd(plan)
    env = dict(ros_env(), ROS_DOMAIN_ID=str(plan.domain))
    procs = {s.label: subprocess.Popen([sys.executable, "-m", f"passcoord_ros.nodes.{s.executable}", "--ros-args",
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
                    f"(tolerance 1e-06): NOT converged; summary: {end.summary_path} (exit 1)"], (said, logs)
    shutil.rmtree(plan.run_dir, ignore_errors=True)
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
    from passcoord_ros.network.plan import forget_key
    scn = load_scenario(CONFIG / "inventory.yaml")
    plan = network_plan(scn, RunOptions(domain_id=5), run_dir=tmp_path / "run")
    (tmp_path / "run").mkdir(mode=0o700)
    plan.key.write_text("planted" * 8)
    with pytest.raises(UsageError, match="a key is already there; a run's fresh key is never reused"):
        prepare(plan)
    plan.key.unlink()
    prepare(plan)
    assert plan.key.stat().st_mode & 0o777 == 0o600 and len(plan.key.read_text().strip()) == 64
    forget_key(plan)
    assert not plan.key.exists() and (tmp_path / "run").is_dir()
