"""The attacks of the protocol issue, on real processes in a domain of their own.

- forged future-epoch samples in a realtime run: refused, counted, the run converges;
- signed samples of an earlier run replayed before the new run's first message: refused
  (``run``), the new run equals the centralized reference to the bit;
- two spawns of one scenario in one domain at once: kept apart, both equal the reference;
- a flood of 10 MB messages on a neighbour's topic: the neighbour's peak RSS stays bounded;
- a frozen agent (SIGSTOP): STALE on /diagnostics in realtime, named as the culprit in lockstep.
"""
from __future__ import annotations

import array
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from passcoord_ros.core.record import read_record
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate_sampled
from passcoord_ros.wire.messages import encode_coupling

from rosutil import (Spinner, assert_interrupted, diagnostics_watch, finish, forger_qos, interrupt, long_quick,
                     pids_matching, rclpy_duration, refusals, spin_until, split_run_flags, start_passcoord, wait_for,
                     wait_until_all_past, wait_while_running)

#: The bound the README promises for an agent process under a flood of 10 MB samples.
FLOOD_RSS_BOUND_MB = 200.0
#: How many 10 MB samples the flood sends at once: 100 MB, more than the agent may hold (FLOOD_HELD).
FLOOD_SAMPLES = 10
#: What the agent may hold of the flood at its peak, in samples: its reader's 4, one being reassembled,
#: one taken as bytes (to be refused), one not yet given back to the system (4.4 seen, 2026-12-22).
FLOOD_HELD = 7


def coupling_log(node, agent: int, keep_raw: list | None = None, ns: str = "/inventory") -> list[list[float]]:
    """Agent ``agent``'s samples as the test sees them on its topic (its first run and epoch only)."""
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.qos import coupling_reader_qos
    seen: list[list[float]] = []

    def keep(msg) -> None:
        d = [float(v) for v in msg.data]
        if len(d) != 7 or d[0] != agent:
            return
        if not seen or d[1:3] == seen[0][1:3]:
            seen.append(d)
            if keep_raw is not None:
                keep_raw.append(msg)
    node.create_subscription(Float64MultiArray, f"{ns}/agent_{agent}/coupling", keep, coupling_reader_qos(True))
    return seen


def assert_record_is_the_reference(record: Path, scenario: Path, t_final: float | None, whole: bool = True,
                                   agents: tuple[int, ...] | None = None) -> None:
    """Check that each agent's ``y`` in ``record`` equals the reference's at every step.

    The steps are those of the horizon ``t_final`` (None: the scenario's), or, not ``whole`` (a run the test
    ended), as many as the run made (at least one). The agents are ``agents`` (a part of a split run), or all.
    """
    data = read_record(record)
    scn = load_scenario(scenario)
    if not whole:
        t_final = int(data["step"].max()) * scn.dt
    ref = simulate_sampled(scn.with_t_final(t_final))
    for n, agent in enumerate(ref.ids):
        if agents is not None and agent not in agents:
            continue
        y = data["y"][data["agent"] == agent]
        assert y.size > 1 and (y.size == ref.y.shape[0] or not whole), (agent, y.size, ref.y.shape)
        assert np.array_equal(y, ref.y[:y.size, n]), agent


@pytest.mark.serial
def test_forged_future_epochs_in_realtime_are_refused_and_the_run_converges(network, ros_node):
    from std_msgs.msg import Float64MultiArray
    node, domain, ctx = ros_node
    scenario = network / "quick_inventory.yaml"
    scn = load_scenario(scenario).with_t_final(60.0)
    # 7.5 s of wall clock: the forgeries go in the first second, and their refusals are awaited while it runs
    proc = start_passcoord("spawn", str(scenario), "--json", "--mode", "realtime", "--speed", "8", "--t-final", "60",
                           "--domain-id", str(domain), "--insecure")     # the epoch rules without a key
    seen = coupling_log(node, 2, ns="/quick_inventory")
    diag = diagnostics_watch(node)
    pub = node.create_publisher(Float64MultiArray, "/quick_inventory/agent_2/coupling", forger_qos(keep_all=True))
    spin = Spinner(node, ctx)
    sent = 0

    def refused() -> int:
        return sum(refusals(diag.get(f"quick_inventory/agent_{i}/inputs")).get("future_epoch", 0) for i in (1, 3, 4))
    try:   # agent 2's neighbours 1, 3, 4 and this test's own reader
        spin.until(lambda: len(seen) > 20 and pub.get_subscription_count() >= 4, 60, "the start")
        for n in range(40):
            agent, run, epoch, step, t, lam, z = seen[-1]
            ahead = 10**6 * (1 + n) if n % 2 else 10**12     # 1..20 s ahead (a "restart"), or years
            pub.publish(encode_coupling(2, int(run), int(epoch) + ahead, int(step) + 1, t, lam + 100, z - 100))
            sent += 1
            # paced by agent 2's own steps: two genuine samples after each forgery
            spin.until(lambda: seen[-1][3] >= step + 2, 30, "agent 2's next two steps")
        assert pub.wait_for_all_acked(rclpy_duration(10))
        # realtime readers keep the newest sample only, so a forgery can be overwritten before it is read
        wait_while_running(spin, proc, lambda: refused() >= 0.8 * 3 * sent, 60,
                           f"agents 1, 3, 4 refused {0.8 * 3 * sent:g} of the {3 * sent} forgeries they were sent")
    finally:
        spin.close()
        code, out, err = finish(proc, 120)
    assert code == 0 and out.strip(), err[-3000:]
    summary = json.loads(out)
    assert summary["converged"] and summary["steps"] == scn.steps, summary
    assert np.allclose(summary["y"], scn.optimum.y_star, rtol=0, atol=scn.tolerance), summary
    assert summary["impostors"] == [2]
    refused_all = summary["rejected_by_reason"].get("future_epoch", 0)
    assert 0.8 * 3 * sent <= refused_all <= 3 * sent, summary["rejected_by_reason"]
    assert "spawn: someone other than agents [2] wrote on their topics (an impostor" in err


def test_signed_samples_of_an_earlier_run_replayed_first_change_nothing(network, tmp_path, ros_node):
    """Eight signed samples of agent 2 from a first run, replayed to the second run's agents before agent 2 starts.

    The second run is split (agents 1, 3, 4 with the monitor, then agent 2 alone, as across hosts): agent
    2's neighbours take no step until it starts, which the test does once each has refused the replay
    (its ``/diagnostics`` counts): the refusals are awaited, not raced against the run's end.
    """
    from std_msgs.msg import Float64MultiArray
    node, domain, ctx = ros_node
    common = split_run_flags(tmp_path, domain)          # the key both runs are signed with; the second's run id
    key = common[common.index("--auth-key") + 1]
    scenario = network / "quick_inventory.yaml"         # 500 lockstep steps a run
    captured: list = []
    coupling_log(node, 2, captured, ns="/quick_inventory")
    # the first run steps until the test has its eight samples (a run of 500 steps could end, and its
    # agent 2 with it, before this reader matched: the test then waited for samples that never came)
    first = start_passcoord("spawn", str(long_quick(network)), "--json", "--auth-key", key, "--domain-id",
                            str(domain))
    try:
        spin_until(node, ctx, lambda: first.poll() is not None or len(captured) >= 8, 120,
                   "eight samples of the first run's agent 2")
    finally:
        interrupt(first)
    assert len(captured) >= 8, f"the first run ended after {len(captured)} samples of agent 2"
    # The attacker's writer holds eight signed samples of the first run and hands them to every
    # reader that matches it: the new run's agents get them before agent 2's first genuine sample.
    replay = node.create_publisher(Float64MultiArray, "/quick_inventory/agent_2/coupling", forger_qos(8))
    for msg in captured[:8]:
        replay.publish(msg)
    diag = diagnostics_watch(node)                      # the second run's statuses only: the first one is over
    records = [tmp_path / "a.csv", tmp_path / "b.csv"]
    procs = [start_passcoord("spawn", str(scenario), "--json", "--agents", "1,3,4", "--record", str(records[0]),
                             *common)]
    spin = Spinner(node, ctx)
    try:
        wait_while_running(spin, procs[0], lambda: all(
            refusals(diag.get(f"quick_inventory/agent_{i}/inputs")).get("run", 0) > 0 for i in (1, 3, 4)),
            120, "agents 1, 3 and 4 refusing the replay")
        procs.append(start_passcoord("spawn", str(scenario), "--json", "--agents", "2", "--monitor-elsewhere",
                                     "--record", str(records[1]), *common))
        spin.until(lambda: all(p.poll() is not None for p in procs), 120, "the second run's end")
    finally:
        spin.close()
        ended = [finish(p, 30) for p in procs]
    (code, out, err), (code2, out2, err2) = ended
    assert (code, code2) == (0, 0), (err[-2000:], err2[-2000:])
    summary, summary2 = json.loads(out), json.loads(out2)
    assert summary["steps"] == summary2["steps"] == load_scenario(scenario).steps
    assert summary["rejected_by_reason"].get("run", 0) >= 3, summary["rejected_by_reason"]
    assert set(summary["rejected_by_reason"]) == {"run"} and set(summary2["rejected_by_reason"]) <= {"run"}
    assert_record_is_the_reference(records[0], scenario, None, agents=(1, 3, 4))
    assert_record_is_the_reference(records[1], scenario, None, agents=(2,))


def test_forged_bundles_of_a_grouped_signed_run_are_refused_and_change_nothing(network, tmp_path, ros_node):
    """An outsider's writer on a process's bundle topic: unsigned, signed with another key, a row too many."""
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.codec import encode_bundle
    from passcoord_ros.network.plan import RunOptions, network_plan
    from test_run_end import assert_prefix_of_reference
    node, domain, ctx = ros_node
    scenario, record = network / "inventory.yaml", tmp_path / "a.csv"
    plan = network_plan(load_scenario(scenario), RunOptions(per_process=2, domain_id=domain), probe_domain=False)
    first = min(plan.groups[0])
    members = plan.groups[0]
    readers = [i for g in plan.groups[1:] for i in g if any(j in members for j, _ in plan.scenario.agent(i).neighbours)]
    forger = node.create_publisher(Float64MultiArray, f"/inventory/bundle_{first}", forger_qos(8))
    run = plan.run_id      # a forger that guessed the run id (it does not know the key spawn draws)
    for k in range(6):     # the writer hands these to the run's readers as soon as they match
        rows = [(i, run, 1, k, k * 0.01, 50.0, -50.0) for i in members]
        forger.publish(encode_bundle(rows, None if k % 2 else b"x" * 32))
    forger.publish(encode_bundle([(i, run, 1, 6, 0.06, 50.0, -50.0) for i in members + (99,)]))
    forged = 7
    diag = diagnostics_watch(node)
    # the scenario's horizon only bounds the wait: the run is ended once every reader refused every forgery
    proc = start_passcoord("spawn", str(scenario), "--json", "--agents-per-process", "2",
                           "--record", str(record), "--domain-id", str(domain))
    spin = Spinner(node, ctx)

    def refused() -> dict[int, dict[str, int]]:
        return {i: refusals(diag.get(f"inventory/agent_{i}/inputs")) for i in plan.ids}
    try:
        # A reliable writer hands its whole history to each reader; what found the reader full (it
        # holds at most 4 samples) comes again at the writer's next heartbeat: each reader gets all 7.
        wait_while_running(spin, proc, lambda: all(refused()[i].get("auth") == forged for i in readers), 120,
                           f"agents {readers} refused the {forged} forged bundles")
        by_agent = refused()
        stepped = max(int(diag[f"inventory/agent_{i}/inputs"]["step"]) for i in readers)
        # the claim is about the steps after the refusals: wait until every agent said it made one
        wait_until_all_past(spin, proc, diag, [f"inventory/agent_{i}/inputs" for i in plan.ids], stepped)
    finally:
        spin.close()
        code, out, err = interrupt(proc)
    assert_interrupted(code, err)
    assert by_agent == {i: {"auth": forged} if i in readers else {} for i in plan.ids}, by_agent
    assert assert_prefix_of_reference(record, scenario) > stepped   # every step, beyond the last refusal


def waiting_refusers(node) -> set[int]:
    """The agents whose ``/diagnostics`` ever said, before their step 10, that they refused another run.

    A split run's first part goes at most a step or two without the rest (the neighbours' neighbours
    wait); the first run's agents, past step 20 by then, publish statuses of the same names.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    agents: set[int] = set()

    def keep(msg) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            if status.name.endswith("/inputs") and int(values.get("step", "10")) < 10 and refusals(values).get("run"):
                agents.add(int(status.name.rsplit("/", 2)[1].removeprefix("agent_")))
    node.create_subscription(DiagnosticArray, "/diagnostics", keep, 50)
    return agents


@pytest.mark.serial    # start-up within a few seconds: wall-clock bound under load
def test_two_runs_of_one_scenario_in_one_domain_are_kept_apart(network, tmp_path, ros_node):
    """A second run starts while the first steps, and ends before it: each refuses the other's samples.

    Unsigned both, apart by run id alone. The second run is split (agents 1, 2, 3 with the monitor,
    then agent 4 alone, as across hosts): its first part takes no step until agent 4 starts, which the
    test does once each of its agents has refused the first run's samples (its ``/diagnostics``
    counts), an event, not a race against a horizon. The first run's horizon is never reached: it is
    ended (Ctrl-C) once the second is over, so the two overlap by construction; its record is the
    reference through every step it made, the second's all of it.
    """
    from test_run_end import assert_prefix_of_reference
    node, domain, ctx = ros_node
    first_scenario, scenario = long_quick(network), network / "quick_inventory.yaml"
    records = [tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "c.csv"]
    seen = coupling_log(node, 1, ns="/quick_inventory")
    first = start_passcoord("spawn", str(first_scenario), "--json", "--record", str(records[0]),
                            "--domain-id", str(domain), "--insecure")
    common = ("--domain-id", str(domain), "--insecure", "--run-id", str(int.from_bytes(os.urandom(5), "big")))
    waiting = waiting_refusers(node)
    spin = Spinner(node, ctx)
    second = []
    try:
        wait_while_running(spin, first, lambda: len(seen) > 20, 60, "the first run stepping")
        second.append(start_passcoord("spawn", str(scenario), "--json", "--agents", "1,2,3", "--record",
                                      str(records[1]), *common))
        spin.until(lambda: {1, 2, 3} <= waiting or second[0].poll() is not None, 120,
                   "agents 1, 2 and 3 of the second run refusing the first run's samples")
        second.append(start_passcoord("spawn", str(scenario), "--json", "--agents", "4", "--monitor-elsewhere",
                                      "--record", str(records[2]), *common))
        spin.until(lambda: all(p.poll() is not None for p in second), 120, "the second run's end")
        assert first.poll() is None, "the first run ended before the second"
    finally:
        spin.close()
        ended = [finish(p, 30) for p in second]
        first_code, _, first_err = interrupt(first)
    assert_interrupted(first_code, first_err)
    (code, out, err), (code4, out4, err4) = ended
    assert code in (0, 1) and code4 in (0, 1), (err[-2000:], err4[-2000:])
    summary = json.loads(out)
    assert summary["steps"] == json.loads(out4)["steps"] == load_scenario(scenario).steps, summary
    assert summary.get("other_runs"), summary          # it saw the first, and refused it
    assert "another run of quick_inventory was active in domain" in err
    assert_record_is_the_reference(records[1], scenario, None, agents=(1, 2, 3))
    assert_record_is_the_reference(records[2], scenario, None, agents=(4,))
    assert assert_prefix_of_reference(records[0], first_scenario) > 20


def peak_rss_mb(pid: int, field: str = "VmHWM") -> float:
    """The peak resident memory of process ``pid`` since it began (``VmRSS``: its present one), in MB."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def test_a_flood_of_10_mb_messages_keeps_the_neighbours_memory_bounded(network, tmp_path, ros_node):
    """Agent 2 is sent 10 samples of 10 MB at once on agent 1's topic; once it refused them all, the run goes on.

    Its peak stays under the README's bound, and above its memory before the flood by less than
    FLOOD_HELD samples (its reader's 4 and those in transit): it kept none of the others. The run is
    split (agents 1, 2, 3 with the monitor, then agent 4, as across hosts): agents 1-3 wait for agent 4,
    taking and refusing what comes, until the test starts it once the flood is refused; the whole run
    then equals the reference to the bit.
    """
    from std_msgs.msg import Float64MultiArray
    node, domain, ctx = ros_node
    scenario, records = network / "quick_inventory.yaml", (tmp_path / "a.csv", tmp_path / "b.csv")
    common = split_run_flags(tmp_path, domain)
    # the flood's 100 MB take up to 30 s to cross UDP loopback (the test's writer repairs lost fragments
    # at Fast DDS's default 3 s heartbeat): the first part waits longer than that for agent 4, and agent 1
    # (whose only neighbour, agent 2, waits for agent 4 at its start) for agent 2's step 0
    procs = [start_passcoord("spawn", str(scenario), "--json", "--agents", "1,2,3", "--record", str(records[0]),
                             "--start-timeout", "180", *common)]
    diag = diagnostics_watch(node)
    qos = forger_qos(keep_all=True)     # the writer keeps every sample until it is acknowledged
    pub = node.create_publisher(Float64MultiArray, "/quick_inventory/agent_1/coupling", qos)
    big = Float64MultiArray(data=array.array("d", bytes(10_000_000)))
    spin = Spinner(node, ctx)
    sent = 0

    def oversized() -> int:
        return refusals(diag.get("quick_inventory/agent_2/inputs")).get("oversized", 0)
    try:
        victim = wait_for(lambda: pids_matching(str(scenario), "agent_ids:=[2]"), 60, "agent 2")[0]
        spin.until(lambda: pub.get_subscription_count() >= 1, 60, "agent 2's reader")
        before = peak_rss_mb(victim)      # agent 2 waiting for its neighbours, before the flood
        for _ in range(FLOOD_SAMPLES):    # at once: agent 2 holding them all would pass the bound
            pub.publish(big)
            sent += 1
        # its lockstep reader keeps all (a flood cannot push a genuine sample out): each one taken is refused
        wait_while_running(spin, procs[0], lambda: oversized() >= sent, 120, f"agent 2 refusing all {sent} samples")
        assert oversized() == sent
        peak = peak_rss_mb(victim)        # VmHWM: the peak since the process began
        procs.append(start_passcoord("spawn", str(scenario), "--json", "--agents", "4", "--monitor-elsewhere",
                                     "--record", str(records[1]), *common))
        spin.until(lambda: all(p.poll() is not None for p in procs), 120, "the run's end")
    finally:
        spin.close()
        ended = [finish(p, 30) for p in procs]
    assert [code for code, _, _ in ended] == [0, 0], [err[-2000:] for _, _, err in ended]
    print(f"flood: {sent} samples of 10 MB, agent 2 peaked at {peak:.0f} MB ({before:.0f} MB before)")
    assert 0 < peak < FLOOD_RSS_BOUND_MB, f"agent 2 peaked at {peak:.0f} MB under {sent} samples of 10 MB"
    assert peak - before < FLOOD_HELD * 10, f"agent 2 grew from {before:.0f} to {peak:.0f} MB: it held the flood"
    assert_record_is_the_reference(records[0], scenario, None, agents=(1, 2, 3))   # not one bit of it changed
    assert_record_is_the_reference(records[1], scenario, None, agents=(4,))


@pytest.mark.serial
def test_a_frozen_agent_is_stale_in_realtime_and_the_culprit_in_lockstep(network, ros_node):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    node, domain, ctx = ros_node
    scenario = long_quick(network)      # both runs are ended by the test (Ctrl-C) or by the frozen agent
    latest: dict[str, tuple[int, str]] = {}     # the monitor's newest word on each agent: (level, message)
    silent: dict[str, str] = {}                 # who it said was silent, once agent 3 was frozen
    seen3 = coupling_log(node, 3, ns="/quick_inventory")

    def on_diag(msg) -> None:
        for st in msg.status:
            if st.name.startswith("passcoord/") and st.hardware_id.startswith("agent_"):
                latest[st.hardware_id] = (st.level, st.message)
                if frozen and st.level == DiagnosticStatus.STALE:
                    silent.setdefault(st.hardware_id, st.message)
    frozen: list[bool] = []
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
    proc = start_passcoord("spawn", str(scenario), "--json", "--mode", "realtime", "--speed", "4",
                           "--domain-id", str(domain))
    spin = Spinner(node, ctx)
    try:
        victim = wait_for(lambda: pids_matching(str(scenario), "agent_ids:=[3]"), 60, "agent 3")[0]
        # the monitor has heard all four: none STALE (no telemetry yet) any more
        wait_while_running(spin, proc, lambda: len(latest) == 4 and all(
            level != DiagnosticStatus.STALE for level, _ in latest.values()), 60, "the monitor hearing every agent")
        os.kill(victim, signal.SIGSTOP)
        frozen.append(True)
        wait_while_running(spin, proc, lambda: silent, 30, "STALE from the monitor")
        os.kill(victim, signal.SIGCONT)
    finally:
        spin.close()
        code, out, err = interrupt(proc)     # STALE was what this run was for: no need to wait out its horizon
    assert_interrupted(code, err)
    # the frozen agent alone, and for having been silent longer than the monitor's 2 s
    assert list(silent) == ["agent_3"] and silent["agent_3"].startswith("silent for "), silent
    assert float(silent["agent_3"].split()[2]) >= 2.0, silent

    # a reader of its own: samples of the first run still queued in the old one go there
    seen3 = coupling_log(node, 3, ns="/quick_inventory")
    failed = neighbour_failures(node)
    proc = start_passcoord("spawn", str(scenario), "--json", "--domain-id", str(domain))
    spin = Spinner(node, ctx)
    try:
        victim = wait_for(lambda: pids_matching(str(scenario), "agent_ids:=[3]"), 60, "agent 3")[0]
        wait_while_running(spin, proc, lambda: len(seen3) > 20, 90, "agent 3 stepping")   # not a fixed start-up time
        os.kill(victim, signal.SIGSTOP)      # lockstep: its neighbours wait for it, the run cannot end without it
        # once a neighbour has failed over it, agent 3 may go on: spawn's end need not wait out a frozen process
        spin.until(lambda: failed or proc.poll() is not None, 60, "a neighbour of agent 3 failing")
        os.kill(victim, signal.SIGCONT)
    finally:
        spin.close()
        for pid in pids_matching(str(scenario)):
            os.kill(pid, signal.SIGCONT)
        code, out, err = finish(proc, 60)
    assert code == 3
    assert failed and all("agent 3 lost" in text for text in failed.values()), failed
    headline = next(line for line in err.splitlines() if "run failed" in line)
    assert "agent 3 lost" in headline, err


def neighbour_failures(node) -> dict[int, str]:
    """The ``failed: ...`` statuses of agent 3's neighbours 2 and 4 (quick inventory), by agent, as they come."""
    from std_msgs.msg import String
    from passcoord_ros.wire.qos import latched_qos
    failed: dict[int, str] = {}
    for i in (2, 4):
        node.create_subscription(String, f"/quick_inventory/agent_{i}/status",
                                 lambda msg, i=i: failed.setdefault(i, msg.data) if msg.data.startswith("failed")
                                 else None, latched_qos())
    return failed
