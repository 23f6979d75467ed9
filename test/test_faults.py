"""Faults and hostile input on real processes: every assertion against an independent optimum.

- malformed / replayed / forged coupling messages: rejected, counted, no state change
  (the lockstep record still equals the centralized reference to the bit);
- lockstep: a killed agent is detected by its neighbours within the liveliness lease;
- realtime: kill -9 and restart, announced leave, partition, join at runtime, 10 % loss.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from passcoord_ros.core.record import read_record
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate_sampled
from passcoord_ros.wire.messages import decode_coupling
from passcoord_ros.protocol import Rejected
from passcoord_ros.nodes.agent_node import TEARDOWN_BACKSTOP_S

from rosutil import (LONG_T_FINAL, ROOT, Spinner, assert_interrupted, diagnostics_watch, finish, forger_qos,
                     fresh_domain, interrupt, kill_group, pids_matching, refusals, ros_env, start_passcoord, wait_for,
                     wait_until_all_past, wait_while_running)


#: How long a stopped agent may take to exit: its teardown's own bound (a middleware hang past it is
#: ended by the agent, its stacks dumped into its log, its exit code kept), and a margin.
STOP_BOUND_S = TEARDOWN_BACKSTOP_S + 10.0


def malformed(rng: np.random.Generator, history: list[list[float]]):
    """One hostile or broken coupling message on agent 1's topic, built from its real ones."""
    from std_msgs.msg import Float64MultiArray
    agent, run, epoch, step, t, lam, z = history[-1]
    kind = rng.integers(0, 11)
    data = [agent, run, epoch, step + 1, t, lam, z]
    if kind == 0:
        n = int(rng.choice([0, 1, 2, 5, 6, 12]))
        data = list(rng.normal(size=n))
    elif kind == 1:
        data[int(rng.integers(0, 7))] = float("nan")
    elif kind == 2:
        data[int(rng.integers(0, 7))] = float(rng.choice([np.inf, -np.inf]))
    elif kind == 3:
        data[0] = float(rng.choice([2, 3, 4, 99, -1]))          # not the expected sender
    elif kind == 4:
        data[3] = float(rng.choice([-1.0, 2.5, -1e6]))         # impossible step
    elif kind == 5:
        data[5] = float(rng.choice([1e12, -1e15]))              # absurd magnitude
    elif kind == 6:
        data[3] = step + 1000 + float(rng.integers(0, 10**6))   # far-future step
    elif kind == 7:
        data[2] = epoch - 1 - float(rng.integers(0, 10**6))     # an older incarnation (replay)
    elif kind == 8:
        data[1] = run + 1 + float(rng.integers(0, 10**6))       # another run
    elif kind == 9:
        data[2] = epoch + 1 + float(rng.integers(0, 10**6))     # a "restart" while agent 1 lives
    else:                                                         # a faithful replay of a used step
        data = list(history[-2 - int(rng.integers(0, min(50, len(history) - 1)))])
    return Float64MultiArray(data=[float(v) for v in data])


#: A hostile sample goes on a neighbour's topic after every this many of its genuine steps: readers hold
#: at most 4 samples (middleware.READER_MAX_SAMPLES), so a burst could fill agent 2's and wait there for
#: the writer's next heartbeat (3 s); paced by the run itself, it never does, however fast the machine.
PACE_STEPS = 2


def inject_paced(spin, seen: list[list[float]], count: int, publish) -> int:
    """Call ``publish()`` ``count`` times, each after agent 1's next PACE_STEPS genuine steps; the number sent."""
    for _ in range(count):
        last = seen[-1][3]
        spin.until(lambda: seen[-1][3] >= last + PACE_STEPS, 60, f"agent 1's next {PACE_STEPS} steps")
        publish()
    return count


def wait_until_agent_2_counted(spin, diag: dict, proc, sent: int, what: str) -> dict[str, str]:
    """Wait until agent 2's /diagnostics count ``sent`` refusals (every sample sent, taken and refused); its values."""
    inputs = "inventory/agent_2/inputs"
    wait_while_running(spin, proc, lambda: diag.get(inputs, {}).get("rejected") == str(sent), 120,
                       f"agent 2 counted the {sent} {what}")
    return dict(diag[inputs])


def test_fuzz_1000_malformed_messages_change_nothing_and_are_all_counted(network, tmp_path, ros_node):
    from std_msgs.msg import Float64MultiArray
    from test_run_end import assert_prefix_of_reference
    node, domain, ctx = ros_node
    scenario, record = network / "inventory.yaml", tmp_path / "fuzz.csv"
    proc = start_passcoord("spawn", str(scenario), "--json", "--record", str(record),
                           "--domain-id", str(domain), "--insecure")   # every reason, not just auth
    seen = real_coupling_log(node)
    diag = diagnostics_watch(node)
    # keep-all: a keep-last writer would overwrite unacknowledged injections, and they would never arrive
    pub = node.create_publisher(Float64MultiArray, "/inventory/agent_1/coupling", forger_qos(keep_all=True))
    spin = Spinner(node, ctx)
    try:
        spin.until(lambda: len(seen) > 50 and pub.get_subscription_count() >= 2, 60, "the start")
        rng = np.random.default_rng(11)
        sent = inject_paced(spin, seen, 1200, lambda: pub.publish(malformed(rng, seen)))
        inputs = wait_until_agent_2_counted(spin, diag, proc, sent, "malformed messages")
    finally:
        spin.close()
        code, out, err = interrupt(proc)
    assert_interrupted(code, err)
    assert set(refusals(inputs)) >= {"length", "nonfinite", "sender", "step", "magnitude", "future", "stale_epoch",
                                     "stale", "run", "future_epoch"}, inputs
    # the record of every step, to the bit, beyond the one agent 2 had reached with all 1200 refused
    # equal to the reference to the bit through the step at which agent 2 had refused them all
    assert assert_prefix_of_reference(record, scenario) >= int(inputs["step"])


def real_coupling_log(node, key: bytes | None = None) -> list[list[float]]:
    """Agent 1's genuine messages (the test's own injections on the topic are filtered out)."""
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.qos import coupling_reader_qos
    seen: list[list[float]] = []

    def keep(msg) -> None:
        d = [float(v) for v in msg.data]
        if key is not None:
            try:
                decode_coupling(msg, 1, msg.data[1], key)
            except Rejected:
                return
        if len(d) != 7 or not all(np.isfinite(d)) or d[0] != 1 or max(abs(v) for v in d[4:]) > 1e9:
            return
        if not seen or (d[1:3] == seen[0][1:3] and 0 < d[3] - seen[-1][3] < 500):
            seen.append(d)
    node.create_subscription(Float64MultiArray, "/inventory/agent_1/coupling", keep, coupling_reader_qos(False))
    return seen


def test_forged_messages_are_rejected_with_authentication(network, tmp_path, ros_node):
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.messages import encode_coupling
    from test_run_end import assert_prefix_of_reference
    node, domain, ctx = ros_node
    key = tmp_path / "key"
    key.write_bytes(os.urandom(32).hex().encode())
    key.chmod(0o600)
    scenario, record = network / "inventory.yaml", tmp_path / "auth.csv"
    proc = start_passcoord("spawn", str(scenario), "--json", "--record", str(record),
                           "--auth-key", str(key), "--domain-id", str(domain))
    seen = real_coupling_log(node, key.read_bytes().strip())
    diag = diagnostics_watch(node)
    # keep-all: a keep-last writer would overwrite unacknowledged injections, and they would never arrive
    pub = node.create_publisher(Float64MultiArray, "/inventory/agent_1/coupling", forger_qos(keep_all=True))
    wrong_key = b"not-the-key-but-long-enough-0123456789"
    forged = {"n": 0}

    def forge() -> None:
        agent, run, epoch, step, t, lam, z = seen[-1]
        # A well-formed next-step message: without authentication it would be taken.
        pub.publish(encode_coupling(int(agent), int(run), int(epoch), int(step) + 1, t + 0.01, lam + 5.0, z - 5.0,
                                    key=wrong_key if forged["n"] % 2 else None))
        forged["n"] += 1
    spin = Spinner(node, ctx)
    try:
        spin.until(lambda: len(seen) > 50 and pub.get_subscription_count() >= 2, 60, "the start")
        sent = inject_paced(spin, seen, 300, forge)
        inputs = wait_until_agent_2_counted(spin, diag, proc, sent, "forgeries")
        others = {i: refusals(diag.get(f"inventory/agent_{i}/inputs")) for i in (1, 3, 4)}
        wait_until_all_past(spin, proc, diag, [f"inventory/agent_{i}/inputs" for i in (1, 2, 3, 4)],
                            int(inputs["step"]))
    finally:
        spin.close()
        code, out, err = interrupt(proc)
    assert_interrupted(code, err)
    assert str(key.read_text()) not in out + err          # the key is never printed
    assert refusals(inputs) == {"auth": sent}, inputs     # every forgery taken, and refused as a forgery
    assert others == {1: {}, 3: {}, 4: {}}, others        # nobody else read them, nobody refused anything else
    assert assert_prefix_of_reference(record, scenario) > int(inputs["step"])


def start_agent(scenario: Path, agent_id: int, domain: int, log: Path, **params) -> subprocess.Popen:
    args = [sys.executable, "-m", "passcoord_ros.nodes.agent_node", "--ros-args", "-p", f"scenario:={scenario}",
            "-p", f"agent_ids:=[{agent_id}]"]
    for k, v in params.items():
        v = ("true" if v else "false") if isinstance(v, bool) else v
        args += ["-p", f"{k}:={v}"]
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_LOG_DIR"] = str(log.parent / "ros_log")
    return subprocess.Popen(args, cwd=ROOT, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def stop_all(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            kill_group(p)
            p.wait(5)


def final_outputs(record_dir: Path) -> dict[int, float]:
    out: dict[int, tuple[int, float]] = {}
    for part in record_dir.glob("agent_*.csv"):
        data = read_record(part)
        if data["step"].size:
            agent, step = int(data["agent"][-1]), int(data["step"][-1])
            if agent not in out or step > out[agent][0]:
                out[agent] = (step, float(data["y"][-1]))
    return {k: v[1] for k, v in out.items()}


def records_under_way(rec: Path, agents, rows: int = 1) -> bool:
    """Whether each of ``agents`` has flushed ``rows`` rows (steps made) to its record in ``rec``, beyond the header."""
    def rows_of(path: Path) -> int:
        try:
            return path.read_bytes().count(b"\n") - 1
        except OSError:
            return 0
    return all(rows_of(rec / f"agent_{i}.csv") >= rows for i in agents)


@pytest.mark.serial
def test_lockstep_neighbours_detect_a_killed_agent_within_the_lease(network, tmp_path):
    """Agent 3 killed mid-run: its neighbours 2 and 4 fail at once, naming it lost by its liveliness lease.

    Their stall timeout (15 s, on each agent's own clock) is below the DDS participant lease (20 s): had
    the 1 s liveliness lease not told them, they would have failed ``stalled``, or only ever learnt of
    it from the participant lease. That they fail ``lost``, naming agent 3 at the step they waited on,
    is what the lease guarantees.
    """
    scenario, domain = network / "quick_inventory.yaml", fresh_domain()
    rec = tmp_path / "rec"
    rec.mkdir()
    n_steps = round(LONG_T_FINAL / load_scenario(scenario).dt)
    procs = [start_agent(scenario, i, domain, tmp_path / f"a{i}.log", mode="lockstep", record_dir=str(rec),
                         t_final=LONG_T_FINAL, stall_timeout=15.0) for i in (1, 2, 3, 4)]
    try:
        wait_for(lambda: records_under_way(rec, (2, 3, 4)), 60, "the run to be under way")
        assert procs[2].poll() is None, "agent 3 ended before it was killed"
        procs[2].send_signal(signal.SIGKILL)
        for i in (2, 4):   # agent 3's neighbours
            procs[i - 1].wait(60)
    finally:
        stop_all(procs)
    assert procs[2].returncode == -signal.SIGKILL
    killed_at = read_record(rec / "agent_3.csv")["step"][-1]     # a step agent 3 made (flushed before the kill)
    for i in (2, 4):
        log = (tmp_path / f"a{i}.log").read_text()
        assert procs[i - 1].returncode == 3, log[-2000:]
        assert "neighbour 3 lost" in log, log[-2000:]
        facts = json.loads((rec / f"agent_{i}.json").read_text())
        assert (facts["cause"], facts["culprit"], facts["done"]) == ("lost", 3, False), facts
        prefix = "agent 3 lost: liveliness lease expired at step "
        assert facts["failure"].startswith(prefix), facts
        step = int(facts["failure"][len(prefix):])
        # the step it waited on for agent 3's sample: past the steps agent 3 was seen to make, long before the end
        assert killed_at < step == facts["steps"] < n_steps, (killed_at, facts)


def coupling_steps(node, agent: int) -> list[tuple[int, int]]:
    """(epoch, step) of each of ``agent``'s samples on its coupling topic, as the test's own reader takes them."""
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.qos import coupling_reader_qos
    seen: list[tuple[int, int]] = []

    def keep(msg) -> None:
        if len(msg.data) >= 7 and msg.data[0] == agent:
            seen.append((int(msg.data[2]), int(msg.data[3])))
    node.create_subscription(Float64MultiArray, f"/quick_inventory/agent_{agent}/coupling", keep,
                             coupling_reader_qos(False))
    return seen


@pytest.mark.serial
def test_realtime_kill9_and_restart_reconverges(network, tmp_path, ros_node):
    """Agent 3 killed (-9) and restarted from its initial state: all four get back within the tolerance.

    The events are awaited, not a settling time: the monitor's ``max_error`` rising far above the
    tolerance once the new agent 3 (a new epoch, from its initial state) is heard, then falling
    within it. How long that takes in realtime depends on how long the restart took (the others
    step on with agent 3's last values meanwhile); the horizon only bounds the wait, and the run
    is ended (Ctrl-C) once the monitor saw it. The record, not the monitor, is then checked: at
    its last step every agent is within the tolerance of y*.
    """
    from std_msgs.msg import Float64
    node, domain, ctx = ros_node
    scenario, record = network / "quick_inventory.yaml", tmp_path / "rec.csv"
    scn = load_scenario(scenario)
    seen = {i: coupling_steps(node, i) for i in scn.ids}
    errors: list[float] = []
    node.create_subscription(Float64, "/quick_inventory/max_error", lambda m: errors.append(m.data), 50)
    proc = start_passcoord("spawn", str(scenario), "--json", "--mode", "realtime", "--speed", "8",
                           "--t-final", str(LONG_T_FINAL), "--record", str(record), "--on-death", "restart",
                           "--domain-id", str(domain))
    spin = Spinner(node, ctx)
    three = seen[3]
    try:
        victim = wait_for(lambda: pids_matching(str(scenario), "agent_ids:=[3]"), 60, "agent 3")
        wait_while_running(spin, proc, lambda: three and three[-1][1] >= 40, 60, "agent 3 stepping")
        os.kill(victim[0], signal.SIGKILL)
        # its successor speaks with a new epoch, from its initial state, at the network's current step
        wait_while_running(spin, proc, lambda: any(e != three[0][0] for e, _ in three), 60, "agent 3 restarted")
        mark = len(errors)
        wait_while_running(spin, proc, lambda: any(e > 100 * scn.tolerance for e in errors[mark:]), 60,
                           "the monitor seeing the restarted agent 3 far from y*")
        mark = next(k for k in range(mark, len(errors)) if errors[k] > 100 * scn.tolerance)
        # five figures in a row within it: settled, not an oscillation passing through
        wait_while_running(spin, proc, lambda: len(errors) - mark >= 5 and max(errors[-5:]) <= scn.tolerance, 240,
                           f"the monitor's max |y - y*| back within {scn.tolerance:g}")
        restart = next(k for e, k in three if e != three[0][0])
        # one more second of steps, so that the record's last step every agent wrote is past that
        beyond = max(s[-1][1] for s in seen.values()) + round(1.0 / scn.dt)
        wait_while_running(spin, proc, lambda: all(seen[i][-1][1] >= beyond for i in scn.ids), 60,
                           f"every agent at step {beyond}")
    finally:
        spin.close()
        code, out, err = interrupt(proc)
    assert "agent 3 died (killed by signal 9); restarting it" in err
    assert_interrupted(code, err)
    data = read_record(record)
    last = min(int(data["step"][data["agent"] == i].max()) for i in scn.ids)
    assert last >= beyond, (last, beyond)
    y = [float(data["y"][(data["agent"] == i) & (data["step"] == last)][0]) for i in scn.ids]
    assert np.allclose(y, scn.optimum.y_star, rtol=0, atol=scn.tolerance), (restart, last, y)
    print(f"restarted at step {restart}; within {scn.tolerance:g} by step {last} (the record's last)")


@pytest.mark.serial
@pytest.mark.parametrize("leaver,remaining", [(1, {2, 3, 4}), (2, {1, 3, 4})], ids=["leave", "partition"])
def test_realtime_leave_reconverges_to_the_optimum_of_the_rest(network, tmp_path, leaver, remaining):
    scenario, domain = network / "quick_inventory.yaml", fresh_domain()
    rec = tmp_path / "rec"
    rec.mkdir()
    # centrally, from the initial state, the rest 2, 3, 4 are within 1e-4 of their optimum by t = 14 s, the lone
    # agent 1 of the partition by t = 35 s: the leave at t = 5 s has 25 and 45 s to it
    # one grid (step 0 once all four are at their start barrier): agents started one by one would
    # otherwise each step on from its own start, seconds apart on a loaded host, a good part of such a run
    common = dict(mode="realtime", speed=8.0, record_dir=str(rec), drop_after=2.0, start_together=True,
                  t_final=30.0 if leaver == 1 else 50.0)
    procs = [start_agent(scenario, i, domain, tmp_path / f"a{i}.log",
                         **(dict(common, leave_at=5.0) if i == leaver else common)) for i in (1, 2, 3, 4)]
    try:
        for p in procs:
            p.wait(120)
    finally:
        stop_all(procs)
    assert [p.returncode for p in procs] == [0, 0, 0, 0]
    y = final_outputs(rec)
    scn = load_scenario(scenario)
    y_star, comps = scn.optimum_of(remaining)
    if leaver == 2:
        assert sorted(map(sorted, comps)) == [[1], [3, 4]]   # partitioned: each part its own optimum
    for i in remaining:   # within the scenario's tolerance, 25 s (leave) or 45 s (partition) after it
        assert abs(y[i] - y_star[i]) <= scn.tolerance, (i, y[i], y_star[i])
    for j, _ in scn.agent(leaver).neighbours:   # each of its neighbours was told, and went on without it
        assert f"neighbour {leaver} left the network" in (tmp_path / f"a{j}.log").read_text(), j


def last_step(path: Path) -> int:
    """The step of the last whole row flushed to a record so far (-1: none yet)."""
    try:
        data = path.read_bytes()
    except OSError:
        return -1
    rows = data[:data.rfind(b"\n")].split(b"\n")[1:]     # a row being written has no newline yet
    return int(rows[-1].split(b",", 1)[0]) if rows else -1


def outputs_at(rec: Path, agents, step: int) -> dict[int, float]:
    """Each agent's y at ``step``, from its record in ``rec``."""
    out = {}
    for i in agents:
        data = read_record(rec / f"agent_{i}.csv")
        out[i] = float(data["y"][data["step"] == step][0])
    return out


@pytest.mark.serial
def test_realtime_join_at_runtime_converges_to_the_enlarged_optimum(network, tmp_path):
    """Agent 5 joins the running four; all five are within the tolerance of the enlarged optimum 45 s after.

    The horizon only bounds the run: it is ended (Ctrl-C) once every agent has stepped 45 s past the join,
    however long agent 5 took to start and be discovered.
    """
    scenario, domain = network / "quick_inventory.yaml", fresh_domain()
    raw = yaml.safe_load(scenario.read_text())
    before = load_scenario(scenario).optimum.y_star
    rec = tmp_path / "rec"
    rec.mkdir()
    settle = 45.0    # centrally, the enlarged network is within 1e-4 by t = 37 s from its initial state
    common = dict(mode="realtime", speed=8.0, record_dir=str(rec), watch_scenario=True, t_final=LONG_T_FINAL)
    # agents 1-4 on one grid (step 0 once all four are at their start barrier); agent 5 takes its step from them
    procs = [start_agent(scenario, i, domain, tmp_path / f"a{i}.log", start_together=True, **common)
             for i in (1, 2, 3, 4)]
    logs = [tmp_path / f"a{i}.log" for i in (1, 2, 3, 4)]
    try:   # join once all four step, once each of them has taken the enlarged file (agent 4 gains neighbour 5)
        wait_for(lambda: records_under_way(rec, (1, 2, 3, 4)), 60, "steps")
        raw["graph"] = {"edges": [[1, 2], [2, 3], [2, 4], [3, 4], [4, 5]]}
        raw["agents"].append({"id": 5, "plant": {"type": "inventory", "theta": 2.0, "demand": 1.0},
                              "cost": {"type": "quadratic", "a": 0.25, "b": 0.1, "c": 0.0}, "resource": 3.0})
        grown = tmp_path / "grown.yaml"
        grown.write_text(yaml.safe_dump(raw))
        os.replace(grown, scenario)
        wait_for(lambda: all("scenario reloaded (5 agents)" in log.read_text() for log in logs[:3])
                 and "scenario updated: neighbours [2, 3] -> [2, 3, 5]" in logs[3].read_text(), 60, "the reload")
        procs.append(start_agent(scenario, 5, domain, tmp_path / "a5.log", join=True, **common))
        joined = wait_for(lambda: last_step(rec / "agent_5.csv") >= 0 and read_record(rec / "agent_5.csv")["step"][0],
                          90, "agent 5 stepping")
        enlarged = load_scenario(scenario)
        until = int(joined) + round(settle / enlarged.dt)
        wait_for(lambda: all(last_step(rec / f"agent_{i}.csv") >= until for i in enlarged.ids), 90,
                 f"every agent at step {until}")
        assert all(p.poll() is None for p in procs), "an agent ended before the test's end of the run"
    finally:
        stop_all(procs)
    assert [p.returncode for p in procs] == [0] * 5        # each stopped as asked (Ctrl-C), nothing failed
    y = outputs_at(rec, enlarged.ids, until)
    for i, ys in zip(enlarged.ids, enlarged.optimum.y_star):   # within the scenario's tolerance
        assert abs(y[i] - ys) <= enlarged.tolerance, (i, y[i], ys)
    assert abs(y[1] - enlarged.optimum.y_star[0]) < 0.01 * abs(enlarged.optimum.y_star[0] - before[0])
    assert abs(sum(y.values()) - 13.0) < enlarged.tolerance


@pytest.mark.serial
def test_realtime_converges_under_10_percent_message_loss(network):
    scenario = network / "quick_inventory.yaml"
    scn = load_scenario(scenario)
    proc = start_passcoord("spawn", str(scenario), "--json", "--mode", "realtime", "--speed", "8",
                           "--inject-loss", "0.1", "--domain-id", str(fresh_domain()))
    code, out, err = finish(proc, 120)
    assert code == 0 and out.strip(), err[-3000:]
    summary = json.loads(out)
    assert summary["converged"] and summary["steps"] == scn.steps, summary
    assert np.allclose(summary["y"], scn.optimum.y_star, rtol=0, atol=scn.tolerance)


# -- ends, signals and reloads (issues 18 and 20) ------------------------------------------------

@pytest.mark.serial
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_clean_end_warns_of_no_lost_neighbour(network, tmp_path, mode):
    """Neighbours that said done and then went are not lost (the SIGKILL case above still warns).

    Realtime agents started by hand end on their own clocks, so the first to end goes while
    its neighbours still step.
    """
    scenario, domain = network / "inventory.yaml", fresh_domain()
    procs = [start_agent(scenario, i, domain, tmp_path / f"a{i}.log", mode=mode, t_final=12.0, speed=4.0)
             for i in (1, 2, 3, 4)]
    try:
        for p in procs:
            p.wait(120)
    finally:
        stop_all(procs)
    logs = {i: (tmp_path / f"a{i}.log").read_text() for i in (1, 2, 3, 4)}
    assert [p.returncode for p in procs] == [0, 0, 0, 0], {i: t[-1500:] for i, t in logs.items()}
    for text in logs.values():
        assert "lost (no liveliness" not in text and "WARN" not in text, text[-2000:]


@pytest.mark.serial
def test_sigterm_ends_an_agent_with_exit_3_no_traceback_and_its_record_kept(network, tmp_path):
    scenario, domain = network / "quick_inventory.yaml", fresh_domain()
    rec = tmp_path / "rec"
    rec.mkdir()
    n_steps = round(LONG_T_FINAL / load_scenario(scenario).dt)
    procs = [start_agent(scenario, i, domain, tmp_path / f"a{i}.log", mode="lockstep", record_dir=str(rec),
                         t_final=LONG_T_FINAL) for i in (1, 2, 3, 4)]
    try:   # a few flushes of its record (every 256 rows) in: the run is under way, far from its end
        wait_for(lambda: records_under_way(rec, (1,), rows=600), 60, "the run to be under way")
        procs[0].send_signal(signal.SIGTERM)
        procs[0].wait(30)
    finally:
        stop_all(procs)
    assert procs[0].returncode == 3
    text = (tmp_path / "a1.log").read_text()
    assert "Traceback" not in text and "error: stopped by SIGTERM" in text, text[-2000:]
    facts = json.loads((rec / "agent_1.json").read_text())
    data = read_record(rec / "agent_1.csv")
    assert not facts["done"] and 600 <= facts["steps"] < n_steps
    assert np.array_equal(data["step"], np.arange(data["step"].size)) and data["step"][-1] >= facts["steps"] - 1
    scn = load_scenario(scenario)
    ref = simulate_sampled(scn.with_t_final(data["step"].size * scn.dt))   # the steps kept, and one more
    assert np.array_equal(data["y"], ref.y[:data["step"].size, 0])      # what it kept is the run, to the bit


def big_inventory(path: Path, n: int = 1024) -> dict:
    """The inventory scenario grown to ``n`` agents; agents 1-3 keep their neighbours (4 gains 5)."""
    raw = yaml.safe_load(path.read_text())
    raw["graph"] = {"edges": [[1, 2], [2, 3], [2, 4], [3, 4], [4, 5]] + [[i, i + 1] for i in range(5, n)]
                    + [[i, i + 7] for i in range(5, n - 7, 9)]}
    for i in range(5, n + 1):
        raw["agents"].append({"id": i, "plant": {"type": "inventory", "theta": 1.0 + i % 3, "demand": 1.0 + i % 4},
                              "cost": {"type": "quadratic", "a": 0.1 + 0.01 * (i % 7), "b": -0.05, "c": 1.0},
                              "resource": 1.0 + i % 5})
    return raw


@pytest.mark.serial
def test_a_large_scenario_reload_mid_run_is_taken_and_every_agent_steps_on_through_it(network, tmp_path):
    """Agent 4's neighbours 2 and 3 watch the file, agent 4 does not: both take the 1024-agent file mid-run.

    How long a step may wait meanwhile is a speed figure, not asserted here. (A bad file's refusal,
    by the same child process, is tested in test_agent_runtime.py.) The reload must be taken while
    every agent still steps (the horizon, 200 s at 8x, is a cap, not a wait), then every agent's
    record must grow by 100 more steps before all are stopped, as Ctrl-C would: exit 0.
    """
    scenario, domain = network / "quick_inventory.yaml", fresh_domain()
    rec = tmp_path / "rec"
    rec.mkdir()
    procs = [start_agent(scenario, i, domain, tmp_path / f"a{i}.log", mode="realtime", speed=8.0,
                         t_final=200.0, record_dir=str(rec), start_together=True, watch_scenario=i in (2, 3))
             for i in (1, 2, 3, 4)]
    logs = [tmp_path / f"a{i}.log" for i in (2, 3)]

    def all_say(text: str) -> bool:
        return all(text in log.read_text() for log in logs)

    def rows(i: int) -> int:
        return (rec / f"agent_{i}.csv").read_bytes().count(b"\n") - 1
    try:
        wait_for(lambda: records_under_way(rec, (1, 2, 3, 4)), 60, "the run to be under way")
        big = tmp_path / "big.yaml"
        big.write_text(json.dumps(big_inventory(scenario)))     # YAML is a superset of JSON, written in no time
        os.replace(big, scenario)
        wait_for(lambda: all_say("scenario reloaded (1024 agents): neighbours unchanged")
                 or any(p.poll() is not None for p in procs), 150, "the large reload")
        assert all(p.poll() is None for p in procs), "an agent ended before the large reload was taken"
        taken = {i: rows(i) for i in (1, 2, 3, 4)}
        wait_for(lambda: all(rows(i) >= taken[i] + 100 for i in taken) or any(p.poll() is not None for p in procs),
                 120, "every agent to step on after the reload")
        assert all(p.poll() is None for p in procs), "an agent ended after the large reload"
        for p in procs:
            p.send_signal(signal.SIGINT)
        codes = [p.wait(STOP_BOUND_S) for p in procs]
    finally:
        stop_all(procs)
    assert codes == [0, 0, 0, 0], [log.read_text()[-2000:] for log in logs]
    assert all(rows(i) >= taken[i] + 100 for i in taken)


@pytest.mark.serial
def test_ctrl_c_stops_agents_as_asked_exit_0_without_a_traceback(network, tmp_path):
    """What ``ros2 launch`` sends on Ctrl-C: a stopped agent is no error (exit 0), its record kept."""
    domain = fresh_domain()
    procs = [start_agent(network / "inventory.yaml", i, domain, tmp_path / f"a{i}.log", mode="realtime",
                         record_dir=str(tmp_path)) for i in (1, 2, 3, 4)]
    try:
        wait_for(lambda: all((tmp_path / f"agent_{i}.csv").exists() and (tmp_path / f"agent_{i}.csv").stat().st_size
                             > 2000 for i in (1, 2, 3, 4)), 90, "the agents stepping")
        for p in procs:
            p.send_signal(signal.SIGINT)
        codes = [p.wait(STOP_BOUND_S) for p in procs]
    finally:
        stop_all(procs)
    logs = [(tmp_path / f"a{i}.log").read_text() for i in (1, 2, 3, 4)]
    assert codes == [0, 0, 0, 0], logs
    assert all("Traceback" not in log and "stopped by SIGINT" in log for log in logs), logs


def test_ctrl_c_whose_handler_runs_after_the_context_failed_a_call_is_still_a_stop(monkeypatch, capsys):
    """The handler of rclpy shuts the context down (from its thread) before Python runs the agent's.

    A call of the loop then fails on the dead context, and the agent's handler (KeyboardInterrupt) runs
    only in main's handling of that failure: it is the same Ctrl-C, a stop (exit 0), not a crash (a
    traceback, exit -2: seen on one agent of four stopped together).
    """
    import rclpy
    from passcoord_ros.nodes import agent_node

    def run(proc):                  # the loop's publish on the context rclpy's handler has shut down
        raise RuntimeError("Failed to publish: publisher's context is invalid")

    def ok(**_):                    # the first bytecode run after it: the agent's pending handler
        agent_node._stop_on_sigint(signal.SIGINT, None)
    monkeypatch.setattr(agent_node, "_INTERRUPTED", [])
    monkeypatch.setattr(agent_node, "_read_parameters", lambda: ())
    monkeypatch.setattr(agent_node.AgentProcess, "build", lambda proc: None)
    monkeypatch.setattr(agent_node.AgentProcess, "run", run)
    monkeypatch.setattr(agent_node.AgentProcess, "close", lambda *a: None)
    monkeypatch.setattr(rclpy, "init", lambda **_: None)
    monkeypatch.setattr(rclpy, "ok", ok)
    monkeypatch.setattr(agent_node, "configure", lambda: None)   # the test's environment stays
    monkeypatch.setattr(signal, "signal", lambda *a: None)       # the test's own process keeps its handlers
    try:
        code = agent_node.main([])
    except KeyboardInterrupt:
        pytest.fail("the Ctrl-C came out of the agent's main as a KeyboardInterrupt (exit -2, a traceback)")
    assert code == 0
    assert "stopped by SIGINT" in capsys.readouterr().err


def test_no_process_of_a_run_maps_fast_dds_shared_memory_so_a_killed_one_leaves_none_behind(network, ros_node):
    """With LOCALHOST discovery every agent and the monitor talk over UDP: none maps Fast DDS shared memory.

    Shared memory outlives a killed process in /dev/shm, and a port whose reader did not wake
    within a second on a loaded host is replaced under it (wire/middleware.py): matched,
    nothing delivered. rmw_fastrtps adds it for LOCALHOST (the test's environment, as
    spawn's default) whatever FASTDDS_BUILTIN_TRANSPORTS says; the processes must take it away.
    """
    from std_msgs.msg import Float64MultiArray
    node, domain, ctx = ros_node
    from rosutil import long_quick
    scenario = long_quick(network)
    seen: list = []
    node.create_subscription(Float64MultiArray, "/quick_inventory/agent_1/coupling", seen.append, 10)
    proc = start_passcoord("spawn", str(scenario), "--json", "--domain-id", str(domain))
    spin = Spinner(node, ctx)
    try:
        wait_while_running(spin, proc, lambda: len(seen) > 20, 90, "the run stepping")
        pids = pids_matching(str(scenario), "passcoord_ros.nodes.")
        maps = {}
        for pid in pids:
            try:
                maps[pid] = [line.split()[-1] for line in Path(f"/proc/{pid}/maps").read_text().splitlines()
                             if "/dev/shm/fastrtps" in line]
            except OSError:
                continue
    finally:
        spin.close()
        code, _, err = interrupt(proc)
    assert_interrupted(code, err)
    assert len(maps) == 5, (pids, maps)           # four agents and the monitor, each read
    assert all(not files for files in maps.values()), maps


def test_the_profile_a_process_takes_is_localhost_over_udp_with_or_without_bounded_readers():
    """What configure() sets for each kind of node, and that a user's own profile changes nothing."""
    import xml.etree.ElementTree as ET
    from passcoord_ros.wire import middleware as mw
    for bound, want in ((True, mw.PROFILE_LOCALHOST), (False, mw.LOCALHOST_PROFILE)):
        env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
        assert mw.configure(bound, env) == want
        assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(want)
        assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"
        assert ("RMW_FASTRTPS_USE_QOS_FROM_XML" in env) == bound
    env = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}      # across hosts: discovery as the user asked
    assert mw.configure(True, env) == mw.PROFILE and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert mw.configure(False, {"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}) is None
    mine = {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/mine.xml", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    assert mw.configure(True, dict(mine)) is None
    env = dict(mine)
    mw.configure(True, env)
    assert env == mine

    def children(path):
        profiles = ET.parse(path).getroot().find("{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}profiles")
        for e in profiles.iter():
            e.tail = (e.tail or "").strip()
        return sorted(ET.tostring(e) for e in profiles)
    # spawn cleans /dev/shm after a run only where its processes may have used shared memory
    assert not mw.may_use_shared_memory({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"})
    assert mw.may_use_shared_memory({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    assert mw.may_use_shared_memory(mine)
    # the combined file is the two others, element for element
    assert children(mw.PROFILE_LOCALHOST) == sorted(children(mw.PROFILE) + children(mw.LOCALHOST_PROFILE))
