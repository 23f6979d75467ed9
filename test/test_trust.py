"""Trusted by default (issue 17): the attacks of an outsider in the domain, on real processes.

Under spawn's defaults every run has a fresh key, so forged plant outputs and inputs,
forged coupling after a writer's lapse, and forged status and telemetry are refused and
counted, and the run equals the reference. Under ``--insecure`` a takeover is never
silent: the forger's epoch is refused while the genuine agent speaks, the topic is
flagged as an impostor's, and nobody innocent is blamed.
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from passcoord_ros.core.record import read_record
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate

from rosutil import (Spinner, assert_interrupted, diagnostics_watch, finish, forger_qos, interrupt, refusals,
                     spin_until, start_passcoord, wait_until_all_past, wait_while_running)
from test_plants import external


def assert_equals(record: Path, ref) -> None:
    data = read_record(record)
    for n, agent in enumerate(ref.ids):
        assert np.array_equal(data["y"][data["agent"] == agent], ref.y[:, n]), agent
        assert np.array_equal(data["lambda"][data["agent"] == agent], ref.lam[:, n]), agent


def summary_of(out: str, err: str) -> dict:
    """Return spawn's JSON summary, or fail with its stderr."""
    assert out.strip(), err[-3000:]
    return json.loads(out)


class Forger:
    """Publishes on a run's topics from the test's own node, from a thread, until stopped."""

    def __init__(self, node, ctx) -> None:
        self.node, self.ctx = node, ctx
        self.stop = threading.Event()
        self.sent = 0
        self.thread: threading.Thread | None = None

    def run(self, period: float, action) -> None:
        def loop():
            while not self.stop.is_set():
                try:
                    action()
                    self.sent += 1
                except Exception:  # noqa: BLE001 - the context may be going down
                    return
                time.sleep(period)
        self.thread = threading.Thread(target=loop, daemon=True)
        self.thread.start()

    def join(self) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join(5)


def coupling_watch(node, agent: int, ns: str = "/inventory") -> list[list[float]]:
    """Every sample on agent ``agent``'s coupling topic in namespace ``ns``, as it comes."""
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.qos import coupling_reader_qos
    seen: list[list[float]] = []
    node.create_subscription(Float64MultiArray, f"{ns}/agent_{agent}/coupling",
                             lambda m: seen.append([float(v) for v in m.data]), coupling_reader_qos(False))
    return seen


def test_forged_plant_outputs_and_inputs_change_nothing_under_the_default_key(network, tmp_path, ros_node):
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.core.wire import INPUT_FIELDS, PLANT_FIELDS
    from passcoord_ros.core.wire import plant_topics
    from passcoord_ros.wire.messages import encode_stamped
    node, domain, ctx = ros_node
    path = external(network, t_final=10.0)
    scn = load_scenario(path)
    y_topic, u_topic = (f"/{scn.name}/{t}" for t in plant_topics(2, scn.agent(2).plant))
    y_pub = node.create_publisher(Float64MultiArray, y_topic, forger_qos(8))
    u_pub = node.create_publisher(Float64MultiArray, u_topic, forger_qos(8))
    forged = {"n": 0}

    def forge():   # the forgeries: y = 50 and 10, a step 2^40 ahead, u = 1e8 (bare and bound)
        n = forged["n"] = forged["n"] + 1
        y_pub.publish(encode_stamped(PLANT_FIELDS, n, 0.01 * n, 50.0))
        y_pub.publish(encode_stamped(PLANT_FIELDS, 2 ** 40, 0.0, 10.0, run=0, agent=2, incarnation=1))
        u_pub.publish(encode_stamped(INPUT_FIELDS, n, 0.01 * n, 1e8))
    record = tmp_path / "rec.csv"
    proc = start_passcoord("spawn", str(path), "--json", "--record", str(record), "--domain-id", str(domain))
    forger = Forger(node, ctx)
    try:
        spin_until(node, ctx, lambda: y_pub.get_subscription_count() >= 1, 60, "agent 2's plant reader")
        forger.run(0.01, forge)
        code, out, err = finish(proc, 240)
    finally:
        forger.join()
    assert code in (0, 1), err
    summary = summary_of(out, err)
    assert forger.sent > 50
    refused = summary["rejected_by_reason"]
    assert refused.get("plant_auth", 0) > 0, refused
    assert set(refused) <= {"plant_auth"}, refused
    assert_equals(record, simulate(scn, "split"))


@pytest.mark.serial
@pytest.mark.parametrize("insecure", [False, True], ids=["default-key", "insecure"])
def test_the_lapse_takeover_is_refused_and_never_blames_the_genuine_agent(network, tmp_path, ros_node, insecure):
    """A writer of the attacker's on agent 2's topic goes away, then 'agent 2' speaks with a fresh epoch."""
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.messages import encode_coupling
    from test_run_end import assert_prefix_of_reference
    node, domain, ctx = ros_node
    scenario = network / "inventory.yaml"
    seen = coupling_watch(node, 2)
    diag = diagnostics_watch(node)
    record = tmp_path / "rec.csv"
    # the scenario's horizon only bounds the wait: the run is ended once each of agent 2's readers refused the takeover
    proc = start_passcoord("spawn", str(scenario), "--json", "--record", str(record),
                           "--domain-id", str(domain), *(["--insecure"] if insecure else []))
    forger = Forger(node, ctx)
    spin = Spinner(node, ctx)

    def refused_by_every_reader() -> bool:
        for i in (1, 3, 4):
            values = diag.get(f"inventory/agent_{i}/inputs", {})
            refused = refusals(values)
            if insecure and not (refused.get("future_epoch", 0) > 0 and values.get("impostors") == "2"):
                return False
            if not insecure and not (refused.get("auth", 0) > 0 and "future_epoch" not in refused):
                return False
        return True
    try:
        spin.until(lambda: len(seen) > 20, 90, "agent 2's samples")
        agent, run, epoch, step = seen[-1][:4]
        decoy = node.create_publisher(Float64MultiArray, "/inventory/agent_2/coupling", forger_qos(8))
        decoy.publish(encode_coupling(2, int(run), int(epoch), int(step), 0.0, 0.0, 0.0))
        spin.until(lambda: decoy.get_subscription_count() >= 3, 30, "the decoy's readers")
        # its liveliness goes, as a crashed agent 2's would: the readers see the decoy leave before
        # they match the forger's new writer, whose discovery comes after the decoy's on the same channel
        node.destroy_publisher(decoy)
        pub = node.create_publisher(Float64MultiArray, "/inventory/agent_2/coupling", forger_qos(8))
        fresh = int(epoch) + 10 ** 6

        def forge():
            k = int(seen[-1][3]) + 1 if seen else 0
            pub.publish(encode_coupling(2, int(run), fresh, k, 0.01 * k, 585.0, -585.0))
        forger.run(0.02, forge)
        wait_while_running(spin, proc, refused_by_every_reader, 120, "agents 1, 3 and 4 refused the new epoch")
        stepped = max(int(diag[f"inventory/agent_{i}/inputs"]["step"]) for i in (1, 3, 4))
        wait_until_all_past(spin, proc, diag, [f"inventory/agent_{i}/inputs" for i in (1, 2, 3, 4)], stepped)
    finally:
        forger.join()
        spin.close()
        code, out, err = interrupt(proc)
    assert forger.sent > 0
    assert_interrupted(code, err)                    # nobody blamed: no failure but the test's own Ctrl-C
    assert "agent 2 restarted" not in err, err
    assert assert_prefix_of_reference(record, scenario) > stepped   # every step, beyond the refusals seen


@pytest.mark.serial
def test_forged_status_and_telemetry_leave_the_verdict_unchanged(network, ros_node):
    from std_msgs.msg import Float64, Float64MultiArray, String
    from passcoord_ros.core.wire import TELEMETRY_FIELDS
    from passcoord_ros.wire.codec import encode_status
    from passcoord_ros.wire.messages import encode_telemetry
    from passcoord_ros.wire.qos import latched_qos, telemetry_qos
    node, domain, ctx = ros_node
    scenario = network / "quick_inventory.yaml"
    scn = load_scenario(scenario)
    seen = coupling_watch(node, 1, ns="/quick_inventory")
    errors: list[float] = []        # the monitor's max |y - y*|, 4 times a second
    node.create_subscription(Float64, "/quick_inventory/max_error", lambda m: errors.append(m.data), 50)
    status = {i: node.create_publisher(String, f"/quick_inventory/agent_{i}/status", latched_qos())
              for i in (1, 2, 3, 4)}
    tel = {i: node.create_publisher(Float64MultiArray, f"/quick_inventory/agent_{i}/telemetry", telemetry_qos())
           for i in (1, 2, 3, 4)}
    # 7.5 s of wall clock: the monitor's progress lines (one at once, then every 5 s), its max_error 30 times
    proc = start_passcoord("spawn", str(scenario), "--mode", "realtime", "--speed", "4", "--t-final", "30",
                           "--domain-id", str(domain))   # not --json: the monitor's lines come to stderr
    forger = Forger(node, ctx)
    spin = Spinner(node, ctx)
    try:
        spin.until(lambda: len(seen) > 5, 90, "the start")
        run, epoch = int(seen[-1][1]), int(seen[-1][2])

        def forge():
            for i in (1, 2, 3, 4):     # bare words, and well-formed but unsigned ones of this very run
                status[i].publish(String(data="leaving" if i % 2 else "done"))
                status[i].publish(String(data=encode_status("leaving", i, run, epoch)))
                values = [0.0] * len(TELEMETRY_FIELDS)
                values[0], values[TELEMETRY_FIELDS.index("y")] = float(i), 100.0
                values[TELEMETRY_FIELDS.index("run")] = float(run)
                tel[i].publish(encode_telemetry(tuple(values)))
        forger.run(0.05, forge)
        spin.until(lambda: proc.poll() is not None, 120, "the run's end")    # this node takes max_error meanwhile
        code, out, err = finish(proc, 30)
    finally:
        spin.close()
        forger.join()
    assert forger.sent > 20
    assert code == 0, err
    final = float(out.split("max |y_i - y_i*| = ")[1].split()[0])
    assert final <= scn.tolerance, out             # the agents' own result: within the tolerance of y*
    # forged y = 100 would show as an error near 98, at any report while the forgeries went on
    assert len(errors) > 10 and max(errors) < 10, errors
    progress = [float(line.split("max |y - y*| = ")[1].split()[0]) for line in err.splitlines()
                if "progress:" in line and "max |y - y*| = " in line]
    # a forged done or leaving would show as an early verdict or a partition
    assert progress and max(progress[len(progress) // 2:]) < 0.1, progress
    assert "partitioned" not in err and "announced it leaves" not in err, err
    lines = err.splitlines()
    verdicts = [n for n, line in enumerate(lines) if "verdict:" in line]
    last_progress = max(n for n, line in enumerate(lines) if "progress:" in line)
    assert all(n > last_progress for n in verdicts), err     # no verdict while the run goes on
    assert "refused status" in err and "refused telemetry" in err


@pytest.mark.serial
def test_two_realtime_runs_with_one_run_id_in_one_domain_have_separate_verdicts(network):
    from rosutil import fresh_domain
    scenario, domain = network / "quick_inventory.yaml", fresh_domain()
    scn = load_scenario(scenario).with_t_final(40.0)
    # started together, 10 s of wall clock each: they overlap for far longer than a start-up's skew; at --speed 8
    # (160 steps/s) two runs beside other tests fell behind on 2 cores (ages of 63 steps, 1e-3 from y* at t = 40)
    procs = [start_passcoord("spawn", str(scenario), "--json", "--mode", "realtime", "--speed", "4", "--t-final", "40",
                             "--run-id", "4242", "--domain-id", str(domain)) for _ in range(2)]
    results = [finish(p, 120) for p in procs]
    for code, out, err in results:
        summary = summary_of(out, err)
        assert summary["steps"] == scn.steps, summary
        # each run's agents refused the other's samples (signed under another key)
        assert summary["rejected_by_reason"].get("auth", 0) > 0, summary
        # and each reaches y* of its own, within the scenario's tolerance (the whole summary if not: its ages,
        # step periods and refusals are what says why; pytest would cut the dict short)
        assert code == 0 and summary["converged"], json.dumps(summary) + "\n" + err[-2000:]
        assert np.allclose(summary["y"], scn.optimum.y_star, rtol=0, atol=scn.tolerance), summary


def test_the_agents_log_takes_every_level_in_any_order(capfd):
    """Log every level in any order: rclpy refuses a second severity from one logging line (agents crashed)."""
    from types import SimpleNamespace
    from rclpy.logging import LoggingSeverity, get_logger
    from passcoord_ros.nodes.agent_node import AgentNode
    logger = get_logger("test_levels")
    logger.set_level(LoggingSeverity.DEBUG)
    port = SimpleNamespace(get_logger=lambda: logger)
    levels = ("info", "warning", "debug", "error", "warn", "info")
    for level in levels:
        AgentNode.log(port, level, f"a {level} line")
    lines = [line for line in capfd.readouterr().err.splitlines() if "[test_levels]" in line]
    shown = {"info": "INFO", "warning": "WARN", "warn": "WARN", "debug": "DEBUG", "error": "ERROR"}
    assert [(line.split("]")[0].lstrip("["), line.split(": ", 1)[1]) for line in lines] == \
        [(shown[level], f"a {level} line") for level in levels], lines      # each line once, at its level, in order


@pytest.mark.serial
def test_two_hosts_with_mismatched_keys_fail_at_once_in_one_line(network, tmp_path):
    from rosutil import fresh_domain
    scenario, domain = network / "inventory.yaml", fresh_domain()
    keys = []
    for name in ("a.key", "b.key"):
        code, _, err = finish(start_passcoord("key", str(tmp_path / name)), 30)
        assert code == 0, err
        keys.append(tmp_path / name)
    procs = [start_passcoord("spawn", str(scenario), "--agents", "1,2", "--auth-key", str(keys[0]),
                             "--domain-id", str(domain), "--run-id", "777"),
             start_passcoord("spawn", str(scenario), "--agents", "3,4", "--auth-key", str(keys[1]), "--no-monitor",
                             "--domain-id", str(domain), "--run-id", "777")]
    results = [finish(p, 120) for p in procs]
    for code, out, err in results:     # named as the key mismatch, not a neighbour missing or a stall
        assert code == 3, err
        headline = [line for line in err.splitlines() if "run failed" in line]
        assert len(headline) == 1 and "unverified" in headline[0] and "--auth-key" in headline[0], err
