"""The monitor's verdict is the run's (issue 25): from every agent's final signed state, in step order.

Its rules are ROS-free (``passcoord_ros.network.verdict``) and tested here on their own; then on real
processes: in lockstep the monitor's figure equals spawn's summary (the agents' last record
rows) to the bit, at two tolerances on either side of it, and a replay of the run's own
genuine telemetry is refused as ``order`` and changes nothing.
"""
from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import pytest

from passcoord_ros.core.record import read_record
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.protocol import Rejected
from passcoord_ros.network.verdict import TelemetryBook, decide

from rosutil import finish, fresh_domain, kill_group, passcoord, spin_until, start_passcoord

NOW_S = 1.8e9
EPOCH = 1.7e15


def tel(step: int, y: float, epoch: float = EPOCH) -> dict[str, float]:
    return {"step": float(step), "y": y, "epoch": epoch, "t": step * 0.01}


def book(last: int = 100) -> TelemetryBook:
    return TelemetryBook(last, wall_clock=lambda: NOW_S)


def test_an_older_sample_never_replaces_a_newer_one():
    b = book()
    assert b.offer(1, tel(10, 1.0))
    with pytest.raises(Rejected) as r:
        b.offer(1, tel(5, 9.0))                       # a replay of an earlier step
    assert r.value.reason == "order"
    assert b.get(1)["y"] == 1.0
    assert b.offer(1, tel(10, 1.0)) is False          # the same step again: not taken, not an offence
    assert b.offer(1, tel(11, 2.0)) and b.get(1)["y"] == 2.0


def test_a_later_incarnation_replaces_and_an_earlier_one_is_refused():
    b = book()
    b.offer(1, tel(80, 1.0))
    assert b.offer(1, tel(3, 5.0, epoch=EPOCH + 1e6))            # restarted: its steps start again
    with pytest.raises(Rejected):
        b.offer(1, tel(90, 1.0))                                  # the old incarnation's later step
    with pytest.raises(Rejected) as r:
        b.offer(2, tel(1, 1.0, epoch=(NOW_S + 3600) * 1e6))       # an incarnation of the future
    assert r.value.reason == "future_epoch"


def test_the_verdict_is_converged_only_on_every_final_sample():
    y_star = {1: 1.0, 2: 2.0}
    b = book(100)
    b.offer(1, tel(100, 1.001))
    b.offer(2, tel(60, 2.0))
    v = decide(b, {1, 2}, y_star, 0.01)
    assert not v.converged and not v.final and v.missing == (2,)
    assert v.line().startswith("verdict: undecided: no final telemetry from agents [2]")
    b.offer(2, tel(100, 2.02))
    v = decide(b, {1, 2}, y_star, 0.01)
    assert v.final and not v.converged and v.max_error == pytest.approx(0.02)
    assert decide(b, {1, 2}, y_star, 0.05).converged
    assert decide(book(), {1}, y_star, 0.05).line() == "verdict: no telemetry received"


# -- on real processes ------------------------------------------------------------------------------

VERDICT = re.compile(r"verdict: (converged|NOT converged): max \|y - y\*\| = (\S+) ")


def monitor_verdict(err: str) -> tuple[str, float]:
    found = VERDICT.findall(err)
    assert len(found) == 1, err[-3000:]
    return found[0][0], float(found[0][1])


def record_error(record: Path, scenario: Path) -> float:
    """The max |y_i - y_i*| over every agent's last record row: spawn's summary, computed here."""
    scn = load_scenario(scenario)
    data = read_record(record)
    last = data["step"].max()
    rows = {int(a): y for a, s, y in zip(data["agent"], data["step"], data["y"]) if s == last}
    return max(abs(rows[i] - y_star) for i, y_star in zip(scn.ids, scn.optimum.y_star))


def with_tolerance(network: Path, tol: float) -> Path:
    text = (network / "quick_inventory.yaml").read_text()
    path = network / f"quick_inventory_tol{tol:g}.yaml"
    path.write_text(re.sub(r"(?m)^  tolerance: .*$", f"  tolerance: {tol!r}", text))
    return path


@pytest.mark.parametrize("tol,word,code", [(0.06, "converged", 0), (0.03, "NOT converged", 1)])
def test_the_lockstep_verdict_equals_spawns_summary_to_the_bit(network, tmp_path, tol, word, code):
    """Quick inventory at t = 8: max error 0.0473, converged at 0.06, not at 0.03: monitor and spawn agree exactly."""
    scenario, record = with_tolerance(network, tol), tmp_path / "r.csv"
    res = passcoord("spawn", str(scenario), "--mode", "lockstep", "--t-final", "8", "--record", str(record),
                    "--domain-id", str(fresh_domain()))
    assert res.returncode == code, res.stderr[-3000:]
    said, figure = monitor_verdict(res.stderr)
    assert said == word
    exact = record_error(record, scenario)
    assert 0.03 < exact < 0.06                          # between the two tolerances: the verdict flips there
    assert figure == exact
    assert f"max |y_i - y_i*| = {exact:.3g} (tolerance {tol:g}): {word}" in res.stdout


def test_a_replay_of_the_runs_own_telemetry_changes_nothing(network, tmp_path, ros_node):
    """Agent 2's first genuine telemetry samples, re-sent at 500 Hz for the whole run: refused as ``order``."""
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.qos import telemetry_qos
    node, domain, ctx = ros_node
    scenario, record = network / "inventory.yaml", tmp_path / "r.csv"
    captured: list = []
    node.create_subscription(Float64MultiArray, "/inventory/agent_2/telemetry",
                             lambda m: len(captured) < 3 and captured.append(m), telemetry_qos())
    replay = node.create_publisher(Float64MultiArray, "/inventory/agent_2/telemetry", telemetry_qos())
    proc = start_passcoord("spawn", str(scenario), "--mode", "lockstep", "--t-final", "30", "--record",
                           str(record), "--domain-id", str(domain))
    stop, sent = threading.Event(), [0]
    try:
        spin_until(node, ctx, lambda: len(captured) == 3, 120, "agent 2's first telemetry")

        def loop():
            while not stop.is_set():
                try:
                    replay.publish(captured[sent[0] % 3])
                except Exception:  # noqa: BLE001 - the context may be going down
                    return
                sent[0] += 1
                time.sleep(0.002)
        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        code, out, err = finish(proc, 400)
    finally:
        stop.set()
    assert code in (0, 1), err[-3000:]
    assert sent[0] > 100
    assert "refused telemetry on agent 2's topic (order)" in err     # the replay reached the monitor
    progress = [float(m) for m in re.findall(r"progress: t = (\S+) /", err)]
    assert progress == sorted(progress), progress                   # never back in time
    said, figure = monitor_verdict(err)
    exact = record_error(record, scenario)        # t = 30: 0.0197, not yet within 1e-6
    assert figure == exact and said == ("converged" if exact <= 1e-6 else "NOT converged")
    assert code == (0 if said == "converged" else 1)


def test_the_verdict_line_of_a_large_network_stays_short_enough_to_be_signed():
    from passcoord_ros.core.wire import MONITOR_SENDER
    from passcoord_ros.wire.codec import MAX_STATUS_CHARS, check_status, encode_status
    ids = range(1, 1025)
    b = book(10)
    for i in ids:
        b.offer(i, tel(10 if i % 2 else 4, 1.0))
    v = decide(b, set(ids), dict.fromkeys(ids, 1.0), 0.1)
    line = v.line()
    assert "(1024)" in line and "(512)" in line and len(line) < 400
    signed = encode_status(line, MONITOR_SENDER, 7, 1, b"k" * 32)
    assert len(signed) <= MAX_STATUS_CHARS and check_status(signed, MONITOR_SENDER, 7, b"k" * 32).text == line


def test_a_monitor_whose_agents_never_appear_says_whom_it_waits_for_and_labels_y_star(tmp_path, ros_node):
    """A hand-started monitor alone: every few seconds one line naming the agents; y_star says whose entries."""
    import os
    import subprocess
    import sys
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.qos import latched_qos
    from rosutil import ROOT, ros_env
    node, domain, ctx = ros_node
    got = []
    node.create_subscription(Float64MultiArray, "/inventory/y_star", got.append, latched_qos())
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(domain)
    log = tmp_path / "monitor.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "passcoord_ros.nodes.monitor_node", "--ros-args", "-p",
                                 f"scenario:={ROOT / 'config' / 'inventory.yaml'}"], cwd=ROOT, env=env,
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        spin_until(node, ctx, lambda: got and "waiting for agents [1, 2, 3, 4]" in log.read_text(), 60,
                   "the monitor's waiting line and y_star")
    finally:
        os.killpg(proc.pid, 15)
        proc.wait(30)
    assert [d.label for d in got[-1].layout.dim] == ["agents:1,2,3,4"] and got[-1].layout.dim[0].size == 4
    assert proc.returncode == 0 and "Traceback" not in log.read_text()


@pytest.mark.serial     # realtime: the ages measured depend on the machine having its cores
def test_a_realtime_run_with_injected_delay_past_half_the_margin_gets_the_monitors_warning(network):
    """0.18 s of injected latency at 4x (80 steps/s): about 14 steps of age, past half the quick inventory's margin.

    The run's horizon is one no run reaches: the warning is the event awaited, then Ctrl-C.
    """
    import signal
    from passcoord_ros.core.margin import margin_of_file
    from rosutil import long_quick
    scenario = long_quick(network)
    margin, speed, delay = margin_of_file(scenario), 4.0, 0.18
    age = delay * speed / load_scenario(scenario).dt              # steps of age the delay alone makes
    assert margin.steps / 2 < age < margin.steps, (margin.steps, age)   # past half, short of the margin
    proc = start_passcoord("spawn", str(scenario), "--mode", "realtime", "--speed", str(speed),
                           "--inject-delay", str(delay), "--domain-id", str(fresh_domain()))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
    reader.start()
    said = f"the delay margin of {margin.steps} steps"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None and not any(said in line for line in list(lines)):
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGINT)       # the event is in: the run need not go on
        try:
            proc.wait(60)
        finally:
            kill_group(proc)
        reader.join(10)
    warned = [line for line in lines if said in line]
    assert warned and "[WARN]" in warned[0] and "[quick_inventory.monitor]" in warned[0], "".join(lines)[-3000:]
    assert "past half the delay margin" in warned[0] or "PAST the delay margin" in warned[0]


def test_the_delay_watch_grades_the_windows_p99_and_says_each_grade_once():
    from types import SimpleNamespace
    from passcoord_ros.network.delay_watch import DelayWatch
    w = DelayWatch(window=100)
    assert w.news() is None and w.grade() == "ok"                 # no margin yet: nothing to compare
    w.margin = SimpleNamespace(steps=100, seconds=1.0, status="bounded")
    for age in range(100):
        w.add(age % 10)
    assert w.quantiles() == {"n": 100, "p50": 4.0, "p99": 9.0, "max": 9.0} and w.news() is None
    for _ in range(100):
        w.add(60.0)
    assert "past half the delay margin of 100 steps" in w.news() and w.news() is None
    w.add(float("nan"))
    for _ in range(100):
        w.add(150.0)
    assert "PAST the delay margin of 100 steps" in w.news() and w.news() is None
    for _ in range(100):
        w.add(0.0)
    assert w.grade() == "ok" and "passed the delay margin (100 steps)" in w.verdict_note()   # it did, once


def test_an_earlier_runs_signed_statuses_and_telemetry_count_for_nothing_in_the_next(tmp_path, ros_node):
    """Split runs share a key, not a run id (each is given a fresh one): run 1's signed done, replayed, is run 1's."""
    import os
    import subprocess
    import sys
    from std_msgs.msg import Float64MultiArray, String
    from passcoord_ros.core.wire import TELEMETRY_FIELDS
    from passcoord_ros.wire.codec import encode_status
    from passcoord_ros.wire.messages import encode_telemetry
    from passcoord_ros.wire.qos import latched_qos, telemetry_qos
    from rosutil import ROOT, ros_env
    node, domain, ctx = ros_node
    key_file = tmp_path / "shared.key"
    key_file.write_bytes(os.urandom(32).hex().encode())
    key_file.chmod(0o600)
    key = key_file.read_bytes().strip()
    earlier, this = 1111, 2222
    status = {i: node.create_publisher(String, f"/inventory/agent_{i}/status", latched_qos()) for i in (1, 2, 3, 4)}
    tel = {i: node.create_publisher(Float64MultiArray, f"/inventory/agent_{i}/telemetry", telemetry_qos())
           for i in (1, 2, 3, 4)}
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(domain)
    log = tmp_path / "monitor.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "passcoord_ros.nodes.monitor_node", "--ros-args", "-p",
                                 f"scenario:={ROOT / 'config' / 'inventory.yaml'}", "-p", f"run_id:={this}",
                                 "-p", f"auth_key_file:={key_file}", "-p", "exit_when_done:=true"],
                                cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        spin_until(node, ctx, lambda: all(p.get_subscription_count() for p in (*status.values(), *tel.values())),
                   60, "the monitor's readers")
        epoch = 1_700_000_000_000_000
        for i in (1, 2, 3, 4):          # run 1's genuine end: its final states and its done, signed
            values = [0.0] * len(TELEMETRY_FIELDS)
            for name, v in (("agent", i), ("step", 12000), ("y", 4.0), ("run", earlier), ("epoch", epoch)):
                values[TELEMETRY_FIELDS.index(name)] = float(v)
            tel[i].publish(encode_telemetry(tuple(values), key))
            status[i].publish(String(data=encode_status("done", i, earlier, epoch, key, final=(12000, 4.0))))
        said = lambda kind: re.search(rf"refused {kind} on agent \d's topic \(run\)", log.read_text())  # noqa: E731
        spin_until(node, ctx, lambda: said("status") and said("telemetry"), 60, "the refusals (once per reason)")
        y_star = load_scenario(ROOT / "config" / "inventory.yaml").optimum.y_star
        for n, i in enumerate((1, 2, 3, 4)):      # this run's own end: every agent exactly at y*
            status[i].publish(String(data=encode_status("done", i, this, epoch + 10**9, key,
                                                        final=(12000, float(y_star[n])))))
        proc.wait(60)                             # exit_when_done: it ends after its verdict
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 15)
            proc.wait(30)
    verdicts = VERDICT.findall(log.read_text())
    assert verdicts == [("converged", "0.0")], log.read_text()[-2000:]   # run 1's y = 4.0 counted nowhere
