"""Every run ends with its data and its reason; bad input is refused before anything starts.

Real processes where spawn is concerned: signals, outputs that cannot be written (a
small tmpfs made and removed here), divergence, the shared-memory files of killed
agents, the domain a run takes. In process where the command line refuses input.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import yaml

from passcoord_ros.cli import main
from passcoord_ros.core.record import read_record
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate_sampled

from conftest import CONFIG
from rosutil import ROOT, finish, fresh_domain, pids_matching, ros_env, split_run_flags, start_passcoord, wait_for


def strict_json(text: str) -> dict:
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")
    return json.loads(text, parse_constant=refuse)


def assert_prefix_of_reference(record: Path, scenario: Path) -> int:
    """Every agent's rows (y, lambda, z) are the reference's first rows, bit for bit; returns the row count.

    The reference is simulated as far as the record goes (its first steps are the same to the bit).
    """
    scn = load_scenario(scenario)
    data = read_record(record)
    counts = {int(np.count_nonzero(data["agent"] == agent)) for agent in scn.ids}
    assert len(counts) == 1, counts            # rectangular: the steps every agent reached
    rows = counts.pop()
    ref = simulate_sampled(scn.with_t_final(min(max(rows - 1, 1), scn.steps) * scn.dt))
    for n, agent in enumerate(ref.ids):
        mine = data["agent"] == agent
        for column, want in (("y", ref.y), ("lambda", ref.lam), ("z", ref.z)):
            assert rows <= len(want) and np.array_equal(data[column][mine], want[:rows, n]), (agent, column)
    return rows


def agents_started(marker: str) -> list[int]:
    return pids_matching(marker, "passcoord_ros.nodes.agent_node")


def wait_until_stepping(marker: str, rows: int = 20, timeout: float = 90) -> None:
    """Wait until every agent of the run has written ``rows`` rows (its record_dir, read from its command line)."""
    def stepped():
        pids = agents_started(marker)
        if len(pids) < 4:
            return False
        try:
            cmd = Path(f"/proc/{pids[0]}/cmdline").read_bytes().split(b"\0")
        except OSError:
            return False
        run_dir = Path(next(a for a in cmd if a.startswith(b"record_dir:=")).decode().split(":=", 1)[1])
        parts = list(run_dir.glob("agent_*.csv"))
        return len(parts) == 4 and all(p.read_text().count("\n") > rows for p in parts)
    wait_for(stepped, timeout, f"every agent's first {rows} steps")


# -- signals -----------------------------------------------------------------------------------

@pytest.mark.parametrize("signals", [("SIGTERM",), ("SIGHUP",), ("SIGINT", "SIGINT")],
                         ids=["sigterm", "sighup", "double-sigint"])
def test_a_signal_ends_the_run_with_its_record_and_one_reason(network, tmp_path, signals):
    scenario, record = network / "inventory.yaml", tmp_path / "run.csv"
    proc = start_passcoord("spawn", str(scenario), "--record", str(record), "--domain-id", str(fresh_domain()))
    try:
        wait_until_stepping(str(scenario))
        for name in signals:
            proc.send_signal(getattr(signal, name))
            time.sleep(0.1)
    finally:
        code, out, err = finish(proc, 120)
    assert code == 3, err
    why = "interrupted (Ctrl-C)" if signals[0] == "SIGINT" else f"stopped by {signals[0]}"
    assert f"spawn: run failed: {why}" in err
    assert "Traceback" not in err
    rows = assert_prefix_of_reference(record, scenario)
    assert rows > 10 and f"({4 * rows} rows)" in err


def test_spawn_says_at_start_where_the_runs_parts_live_and_which_domain(network, tmp_path):
    scenario = network / "inventory.yaml"
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(fresh_domain()),
               PYTHONPATH=str(ROOT))
    proc = start_passcoord("spawn", str(scenario), "--t-final", "1", env=env)
    code, out, err = finish(proc, 120)
    assert code == 1, err
    first = err.splitlines()[0]
    assert f"ROS domain {env['ROS_DOMAIN_ID']} (ROS_DOMAIN_ID)" in first
    assert f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']} ros2 topic echo /inventory/max_error" in first
    assert "the run's parts and logs: /" in err.splitlines()[1]


def test_a_free_domain_is_one_no_participant_on_this_host_holds():
    import rclpy
    from rclpy.node import Node
    from passcoord_ros.network.plan import choose_domain, domain_in_use
    domain = fresh_domain()
    assert not domain_in_use(domain)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        node = Node("holder", context=ctx)
        assert wait_for(lambda: domain_in_use(domain), 10, "the participant's ports")
        for _ in range(50):
            chosen, why = choose_domain(None, {})
            assert why == "free on this host" and not domain_in_use(chosen) and chosen != domain
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    assert choose_domain(None, {"ROS_DOMAIN_ID": "42"}) == (42, "ROS_DOMAIN_ID")
    assert choose_domain(7, {"ROS_DOMAIN_ID": "42"}) == (7, "--domain-id")


# -- outputs -------------------------------------------------------------------------------------

@contextmanager
def tmpfs(path: Path, size: str, read_only: bool = False):
    """A small tmpfs of the test's own, removed afterwards (skips where mounting is not allowed)."""
    path.mkdir()
    opts = f"size={size}" + (",ro" if read_only else "")
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {made.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


@pytest.mark.parametrize("case,flag", [(case, flag) for flag in ("--record", "--plot")
                                       for case in ("missing-dir", "is-dir", "parent-is-file", "read-only", "too-small")
                                       if (case, flag) != ("too-small", "--plot")])   # a plot's size is unknown before
def test_a_bad_output_path_is_refused_before_anything_starts(network, tmp_path, case, flag):
    scenario = network / "inventory.yaml"
    (tmp_path / "file").write_text("x")
    with tmpfs(tmp_path / "fs", "64k", read_only=case == "read-only") as fs:
        target = {"missing-dir": tmp_path / "nope" / "out", "is-dir": tmp_path, "parent-is-file":
                  tmp_path / "file" / "out", "read-only": fs / "out", "too-small": fs / "out.csv"}[case]
        for cmd in ("simulate", "spawn"):
            proc = start_passcoord(cmd, str(scenario), flag, str(target), "--domain-id", str(fresh_domain())) \
                if cmd == "spawn" else start_passcoord(cmd, str(scenario), flag, str(target))
            code, out, err = finish(proc, 30)
            assert code == 2, err
            assert err.startswith(f"error: {flag}: {target}: ") and len(err.splitlines()) == 1, err
            assert not agents_started(str(scenario))
        assert not (fs / "out").exists()


def test_a_full_disk_during_the_run_names_the_file_and_keeps_the_rows(network, tmp_path):
    scenario = network / "inventory.yaml"
    with tmpfs(tmp_path / "fs", "1m") as fs:
        record = fs / "run.csv"
        proc = start_passcoord("spawn", str(scenario), "--t-final", "10", "--record", str(record),
                               "--domain-id", str(fresh_domain()))
        try:   # it fits at the start (about 0.7 MB); then someone fills the disk
            wait_for(lambda: len(agents_started(str(scenario))) == 4, 60, "the agents")
            subprocess.run(["dd", "if=/dev/zero", f"of={fs / 'filler'}", "bs=64k"], capture_output=True)
        finally:
            code, out, err = finish(proc, 120)
        assert code == 3, err
        line = next(x for x in err.splitlines() if "run failed" in x)
        assert f"{record}: No space left on device; the agents' parts are kept in /" in line
        kept = Path(line.split("kept in ")[1].split()[0].rstrip(")"))
        try:
            parts = sorted(kept.glob("agent_*.csv"))
            assert len(parts) == 4
            ref = simulate_sampled(load_scenario(scenario).with_t_final(10.0))
            for n, agent in enumerate(ref.ids):
                assert np.array_equal(read_record(kept / f"agent_{agent}.csv")["y"], ref.y[:, n])
        finally:
            import shutil
            shutil.rmtree(kept, ignore_errors=True)


# -- divergence and unstable steps ---------------------------------------------------------------

def variant(tmp_path: Path, source: str, edit) -> Path:
    raw = yaml.safe_load((CONFIG / source).read_text())
    raw["graph"] = {"edges": yaml.safe_load((CONFIG / "graphs" / "fig1.yaml").read_text())["edges"]}
    edit(raw)
    path = tmp_path / source
    path.write_text(yaml.safe_dump(raw))
    return path


def rk4_real_limit() -> float:
    """The left end of RK4's stability interval on the real axis: R(q) = 1, q < 0 (a cubic's real root)."""
    roots = np.roots([1 / 24, 1 / 6, 1 / 2, 1])          # R(q) - 1 = q (1 + q/2 + q^2/6 + q^3/24)
    return float(min(r.real for r in roots if abs(r.imag) < 1e-12))


def test_gamma_1e6_and_a_1e12_frequency_are_refused_naming_agent_mode_and_largest_dt(tmp_path, capsys):
    """Refuse both, saying what a closed form predicts, never digits of an eigenvalue solver.

    gamma = 1e6 makes agent 1's plant mode -2 a gamma (f_1'' = 2 a = 0.2; the regulator cancels theta):
    refused by RK4's interval, dt <= 2.785 / (2 a gamma). A 1e12 rad/s sinusoid is refused for sampling:
    it is far above the Nyquist rate pi/dt, decided by one product, whatever the eigenvalues would say.
    """
    def big_gamma(raw):
        raw["controller"]["gamma"] = 1e6

    def fast_sinusoid(raw):
        raw["agents"][1]["sensor"] = {"disturbance": {"terms": [{"amplitude": 1.0, "frequency": 1e12}]}}
    mode = -2 * 0.1 * 1e6
    largest = -rk4_real_limit() / -mode
    nyquist = f"frequency 1e+12 rad/s is not below the Nyquist rate pi/dt = {np.pi / 0.01:.6g} rad/s"
    for edit in (big_gamma, fast_sinusoid):
        path = variant(tmp_path, "inventory.yaml", edit)
        for cmd in (["check"], ["simulate", "--json"], ["spawn", "--json"], ["optimum"]):
            assert main([cmd[0], str(path), *cmd[1:]]) == 2
            out, err = capsys.readouterr()
            assert out == "" and len(err.splitlines()) == 1, err
            if edit is fast_sinusoid:
                assert err.startswith("error: inventory.yaml: agents[1].sensor.disturbance.terms[0].frequency: "
                                      f"agent 2: {nyquist}"), err
                continue
            assert err.startswith("error: inventory.yaml: agents[0]: agent 1: the sampled step is unstable at "
                                  "dt = 0.01: mode "), err
            said_mode = float(err.split(" mode ")[1].split()[0])
            said_dt = float(err.split("needs dt <= ")[1].split()[0])
            assert said_mode == pytest.approx(mode, rel=1e-3)     # printed to 4 digits: -2e+05
            assert said_dt == pytest.approx(largest, rel=5e-3)    # printed to 3 digits: 1.39e-05


def diverging(tmp_path: Path) -> Path:
    """Agent 3's cubic zero dynamics started far out: RK4 at dt = 0.01 leaves the finite world."""
    def far(raw):
        raw["agents"][2]["initial"] = {"x": [0.0, 1000.0, 0.0]}
    return variant(tmp_path, "nonminimum_phase.yaml", far)


def test_divergence_is_named_and_the_json_stays_strict(tmp_path):
    path = diverging(tmp_path)
    proc = subprocess.run([sys.executable, "-W", "error::RuntimeWarning", "-m", "passcoord_ros.cli",
                           "simulate", str(path), "--json"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    summary = strict_json(proc.stdout)
    assert summary["diverged"] is True and summary["converged"] is False
    assert summary["divergence"]["agent"] == 3 and summary["divergence"]["t"] == 0.01
    assert proc.stderr.strip().splitlines() == [
        f"error: {path.name}: diverged at t = 0.01, agent 3 (z1 = {summary['divergence']['value']:g})"]


def test_divergence_over_ros_is_named_by_the_diverging_agent(network, tmp_path):
    path = diverging(network)
    code, out, err = finish(start_passcoord("spawn", str(path), "--json", "--domain-id", str(fresh_domain())), 120)
    assert code == 3 and out == ""
    headline = next(x for x in err.splitlines() if "run failed" in x)
    assert "agent 3 diverged: at t = 0.01 (z1 = " in headline, err


# -- limits and file kinds -------------------------------------------------------------------------

def child_peak_mb(cmd: list[str], timeout: float = 30) -> tuple[subprocess.CompletedProcess, float, float]:
    """Run ``cmd``; its exit, its wall time and its peak RSS (the largest of this test's children)."""
    measure = ("import resource, subprocess, sys; code = subprocess.call(sys.argv[1:]); "
               "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, file=sys.stderr); sys.exit(code)")
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", measure, *cmd], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)
    wall = time.monotonic() - t0
    *lines, peak_kb = proc.stderr.strip().splitlines()
    proc.stderr = "\n".join(lines) + "\n"
    return proc, wall, int(peak_kb) / 1024


def test_huge_files_are_refused_at_once_in_little_memory(tmp_path):
    raw = yaml.safe_load((CONFIG / "inventory.yaml").read_text())
    raw["graph"] = "graphs/big.yaml"
    agent = raw["agents"][0]
    raw["agents"] = [dict(agent, id=i + 1) for i in range(100_000)]
    big = tmp_path / "many.yaml"                # 15.6 MB of JSON (YAML too), written at once
    big.write_text(json.dumps(raw, separators=(", ", ": ")))
    (tmp_path / "graphs").mkdir()
    with open(tmp_path / "graphs" / "big.yaml", "wb") as f:   # 1 GB, sparse: no disk is used
        f.truncate(1 << 30)
    raw["agents"] = [dict(agent, id=i + 1) for i in range(4)]
    small = tmp_path / "gbig.yaml"
    small.write_text(yaml.safe_dump(raw))
    for path, fragment in ((big, "bytes; scenario and graph files are at most 1048576 bytes"),
                           (small, "graph file 'graphs/big.yaml': is 1073741824 bytes")):
        proc, wall, peak = child_peak_mb([sys.executable, "-m", "passcoord_ros.cli", "check", str(path)])
        assert proc.returncode == 2 and fragment in proc.stderr and len(proc.stderr.splitlines()) == 1
        assert peak < 150, (wall, peak)           # read with a bound, never whole


def test_more_agents_than_supported_are_refused_before_they_are_built(tmp_path):
    raw = yaml.safe_load((CONFIG / "inventory.yaml").read_text())
    agent = {"plant": {"type": "integrator"}, "cost": {"type": "quadratic", "a": 1.0}, "resource": 1.0}
    raw["agents"] = [dict(agent, id=i + 1) for i in range(1025)]
    raw["graph"] = {"edges": [[i, i + 1] for i in range(1, 1025)]}
    path = tmp_path / "wide.yaml"
    path.write_text(yaml.safe_dump(raw, default_flow_style=True, width=10**9))
    proc, wall, _ = child_peak_mb([sys.executable, "-m", "passcoord_ros.cli", "check", str(path)])
    assert proc.returncode == 2 and "agents: 1025 agents; at most 1024 are supported" in proc.stderr


@pytest.mark.parametrize("kind", ["fifo", "directory", "char-device", "symlink-loop", "dangling-symlink"])
@pytest.mark.parametrize("which", ["scenario", "graph"])
def test_non_regular_files_are_named_as_what_they_are(tmp_path, capsys, kind, which):
    target = tmp_path / "thing.yaml"
    if kind == "fifo":
        os.mkfifo(target)
    elif kind == "directory":
        target.mkdir()
    elif kind == "char-device":
        target.symlink_to("/dev/zero")
    elif kind == "symlink-loop":
        target.symlink_to(tmp_path / "loop.yaml")
        (tmp_path / "loop.yaml").symlink_to(target)
    else:
        target.symlink_to(tmp_path / "nowhere.yaml")
    what = {"fifo": "is a FIFO (named pipe), not a regular file", "directory": "is a directory, not a regular file",
            "char-device": "is a character device, not a regular file", "symlink-loop": "a symlink loop",
            "dangling-symlink": "a dangling symlink"}[kind]
    if which == "scenario":
        path = target
        expected = f"error: thing.yaml: {what}"
    else:
        raw = yaml.safe_load((CONFIG / "inventory.yaml").read_text())
        raw["graph"] = "thing.yaml"
        path = tmp_path / "scn.yaml"
        path.write_text(yaml.safe_dump(raw))
        expected = f"error: scn.yaml: graph: graph file 'thing.yaml': {what}"
    codes: list[int] = []
    reader = threading.Thread(target=lambda: codes.append(main(["check", str(path)])), daemon=True)
    reader.start()
    reader.join(30)                             # a FIFO opened for reading would block here for ever
    assert codes == [2], "check blocked on it" if reader.is_alive() else codes
    _, err = capsys.readouterr()
    assert err.strip() == expected


# -- key files -------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", ["missing", "directory", "empty", "short"])
def test_a_bad_key_file_is_refused_before_anything_starts(network, tmp_path, capsys, case):
    key = tmp_path / "key"
    if case == "directory":
        key.mkdir()
    elif case == "empty":
        key.write_text("\n")
    elif case == "short":
        key.write_text("0123456789")
    what = {"missing": "no such key file", "directory": "is a directory, not a key file",
            "empty": "the key file is empty", "short": "key too short (10 bytes; use at least 16"}[case]
    scenario = network / "inventory.yaml"
    assert main(["spawn", str(scenario), "--auth-key", str(key), "--domain-id", str(fresh_domain())]) == 2
    _, err = capsys.readouterr()
    assert err.strip().startswith(f"error: --auth-key: {key}: {what}") and len(err.splitlines()) == 1
    assert not agents_started(str(scenario))


def test_a_key_file_readable_by_others_gets_a_warning(tmp_path):
    from passcoord_ros.core.files import read_key
    key = tmp_path / "key"
    key.write_text(os.urandom(16).hex())
    said = []
    key.chmod(0o600)
    read_key(key, said.append)
    assert said == []
    key.chmod(0o644)
    assert read_key(key, said.append) == key.read_bytes().strip()
    assert said == [f"warning: {key}: the key file is readable by others (mode 644); chmod 600 {key}"]


# -- shared memory, summary order ------------------------------------------------------------------

@pytest.mark.serial
def test_shared_memory_files_of_killed_agents_are_removed(network):
    """With a Fast DDS profile of the user's own, LOCALHOST is rmw's (shared memory): killed agents' files go.

    The profile given is the package's readers-only one: it names no transport, so rmw's LOCALHOST
    adds shared memory, as it would for any user profile that does not choose transports. Another
    test runs beside this one (the serial phase runs two at a time): only the files of this run's
    domain count (a port's file is named by its port, which the domain sets), and segments that no
    live process maps.
    """
    import re
    from passcoord_ros.network.shared_memory import _mapped_shm, shm_files
    from passcoord_ros.wire.middleware import PROFILE
    domain = fresh_domain()

    def ours(names: set[str]) -> set[str]:
        """The files of this run's domain, and the segments (named by a uuid, not by a port)."""
        ports = {n: re.search(r"port(\d+)", n) for n in names}
        return {n for n, m in ports.items() if m is None or (int(m.group(1)) - 7400) // 250 == domain}
    before = shm_files()
    scenario = network / "inventory.yaml"
    env = dict(ros_env(), FASTRTPS_DEFAULT_PROFILES_FILE=str(PROFILE))
    proc = start_passcoord("spawn", str(scenario), "--domain-id", str(domain), env=env)
    try:
        victims = wait_for(lambda: (p := agents_started(str(scenario))) and len(p) == 4 and p, 60, "the agents")
        wait_for(lambda: len(ours(shm_files() - before)) >= 8, 60, "the run's shared-memory files")   # not a fixed wait
        during = ours(shm_files() - before)
        for pid in victims[:2]:
            os.kill(pid, signal.SIGKILL)
    finally:
        code, _, err = finish(proc, 120)
    assert code == 3
    assert len(during) >= 8          # the run had made its own
    left = ours(shm_files() - before) - _mapped_shm()
    assert not left, f"{len(left)} shared-memory files left: {sorted(left)[:6]}"


def test_spawn_lists_agents_in_scenario_order(tmp_path):
    from passcoord_ros.bench.scenarios import scale_scenario
    path = scale_scenario(9, 3, tmp_path / "nine.yaml")
    scn = load_scenario(path)
    code, out, err = finish(start_passcoord("spawn", str(path), "--json", "--t-final", "0.5",
                                            "--agents-per-process", "4", "--domain-id", str(fresh_domain())), 180)
    assert code in (0, 1), err
    summary = json.loads(out)
    assert summary["ids"] == list(scn.ids)
    ref = simulate_sampled(scn.with_t_final(0.5))
    assert summary["y"] == [float(v) for v in ref.y[-1]]


FLAKY_PLANT = '''
import numpy as np
from passcoord_ros.core.plants import Plant


class Flaky(Plant):
    """An inventory that raises once its state passes 4 (a user's bug, at run time)."""
    lipschitz = 1.0

    def dynamics(self, x, u):
        if x[0] > 4.0:
            raise ZeroDivisionError("the user's model\\nbroke")
        return np.array([-x[0] + u])

    def output(self, x):
        return float(x[0])

    def steady_state(self, r):
        return np.array([r]), r

    def steady_input(self, r):
        return r

    def describe(self):
        return "flaky"
'''


@pytest.mark.parametrize("scheme", ["sampled", "exact"])
def test_a_user_plant_that_raises_during_the_run_is_named_without_a_traceback(tmp_path, scheme):
    (tmp_path / "flaky.py").write_text(FLAKY_PLANT)

    def flaky(raw):
        raw["agents"][0]["plant"] = {"type": "python", "class": "flaky:Flaky"}
        raw["agents"][0]["initial"] = {"x": [3.9]}
    path = variant(tmp_path, "inventory.yaml", flaky)
    proc = subprocess.run([sys.executable, "-m", "passcoord_ros.cli", "simulate", str(path), "--scheme", scheme,
                           "--t-final", "5", "--json"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 3 and proc.stdout == ""
    assert "Traceback" not in proc.stderr and len(proc.stderr.splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith("error: inventory.yaml: ")
    assert "ZeroDivisionError: the user's model broke" in proc.stderr


@pytest.mark.parametrize("value", ["abc", "-1", "233", "4 2"])
def test_a_bad_ros_domain_id_in_the_environment_is_refused(network, value):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=value, PYTHONPATH=str(ROOT))
    code, out, err = finish(start_passcoord("spawn", str(network / "inventory.yaml"), env=env), 60)
    assert code == 2 and err.strip().startswith("error: ROS_DOMAIN_ID: must be an integer in [0, 232]"), err
    assert not agents_started(str(network / "inventory.yaml"))


# -- the recorder and the monitor are supervised parts of the run (issue 20) --------------------------

@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["sigkill", "sigterm"])
def test_a_recorder_that_dies_ends_the_run_naming_the_bag(network, tmp_path, sig):
    scenario, bag, record = network / "inventory.yaml", tmp_path / "bag", tmp_path / "run.csv"
    proc = start_passcoord("spawn", str(scenario), "--bag", str(bag), "--record", str(record),
                           "--domain-id", str(fresh_domain()))
    try:
        recorder = wait_for(lambda: pids_matching(str(scenario), "passcoord_ros.nodes.bag_node"), 60, "the recorder")[0]
        wait_until_stepping(str(scenario))
        os.kill(recorder, sig)
    finally:
        code, out, err = finish(proc, 120)
    assert code == 3, err
    failed = [line for line in err.splitlines() if "run failed" in line]
    assert len(failed) == 1 and f"the recorder of bag {bag} " in failed[0], err
    assert "died (killed by signal 9)" in failed[0] if sig == signal.SIGKILL else \
        ("died (killed by signal 15)" in failed[0] or "stopped before the run ended" in failed[0])
    assert "Traceback" not in err
    assert 20 < assert_prefix_of_reference(record, scenario) < 12001    # the record of what ran is kept


def test_a_bag_that_cannot_fit_is_refused_before_anything_starts(network, tmp_path):
    scenario = network / "inventory.yaml"
    with tmpfs(tmp_path / "fs", "1m") as fs:     # the 120 s run's bag: a budget of 27.2 MB (core.bag.bag_budget)
        code, out, err = finish(start_passcoord("spawn", str(scenario), "--bag", str(fs / "bag"),
                                                "--domain-id", str(fresh_domain())), 30)
        assert code == 2 and err.startswith(f"error: --bag: {fs / 'bag'}: needs about 27.2 MB"), err
        assert len(err.splitlines()) == 1 and not agents_started(str(scenario)) and not (fs / "bag").exists()


def test_spawn_restarts_a_monitor_killed_or_stopped_and_the_last_one_gives_the_verdict(network, tmp_path):
    """The monitor killed (SIGKILL), its successor stopped (SIGTERM): every death alike, each restarted.

    The run is split as across hosts (agents 1-3 with the monitor, then agent 4 alone), so that
    nobody steps until agent 4 starts, once the third monitor is up: the restarts are awaited, not
    raced against the run's end. That monitor, which saw none of its predecessors, gives the verdict.
    """
    scenario, rec = network / "quick_inventory.yaml", tmp_path
    common = split_run_flags(tmp_path, fresh_domain())

    def monitors() -> list[int]:
        return pids_matching(str(scenario), "passcoord_ros.nodes.monitor_node")
    procs = [start_passcoord("spawn", str(scenario), "--agents", "1,2,3", "--record", str(rec / "a.csv"), *common)]
    seen: list[int] = []
    try:
        for sig in (signal.SIGKILL, signal.SIGTERM):
            monitor = wait_for(lambda: [p for p in monitors() if p not in seen], 60, f"monitor {len(seen) + 1}")[0]
            seen.append(monitor)
            os.kill(monitor, sig)
        wait_for(lambda: [p for p in monitors() if p not in seen], 60, "the third monitor")
        procs.append(start_passcoord("spawn", str(scenario), "--agents", "4", "--monitor-elsewhere",
                                     "--record", str(rec / "b.csv"), *common))
    finally:
        ended = [finish(p, 120) for p in procs]
    (code, _, err), (code4, _, err4) = ended
    assert "spawn: the monitor died (killed by signal 9); restarting it (restart 1)" in err, err
    assert "spawn: the monitor died (" in err and "); restarting it (restart 2)" in err, err
    assert "Traceback" not in err
    assert (code, code4) == (0, 0) and "verdict: converged" in err, (err, err4)
    ref = simulate_sampled(load_scenario(scenario))
    for path, agents in ((rec / "a.csv", (1, 2, 3)), (rec / "b.csv", (4,))):
        data = read_record(path)
        for agent in agents:          # the whole run, to the bit
            assert np.array_equal(data["y"][data["agent"] == agent], ref.y[:, agent - 1]), agent


def listening(port: int) -> bool:
    """Whether a TCP server accepts connections on localhost ``port``."""
    import socket
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1.0):
            return True
    except OSError:
        return False


def test_spawn_serves_the_run_live_to_foxglove_as_a_supervised_child(network, tmp_path):
    """``spawn --foxglove PORT``: the bridge is part of the run's plan; a client receives the run's topics."""
    import asyncio
    import socket
    pytest.importorskip("websockets")
    from test_foxglove import watch
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    scenario = network / "inventory.yaml"
    proc = start_passcoord("spawn", str(scenario), "--t-final", "20", "--foxglove", str(port),
                           "--domain-id", str(fresh_domain()))
    try:
        wait_for(lambda: pids_matching(str(scenario), "passcoord_ros.nodes.foxglove_node", f"port:={port}"), 60,
                 "the bridge")
        # a viewer that connects as soon as the bridge listens (the agents start meanwhile) subscribes to
        # each channel as it is offered, and the session ends with the run
        wait_for(lambda: listening(port), 60, f"the bridge to listen on port {port}")
        channels, received = asyncio.run(watch(port, lambda: None, time.monotonic() + 15))
    finally:
        code, out, err = finish(proc, 240)
    assert code == 1, err                                   # done, not converged at t = 20
    topics = {c["topic"] for c in channels.values()}
    assert {"/inventory/agent_1/telemetry", "/inventory/max_error"} <= topics, topics
    assert received, "no message arrived"
    assert not pids_matching(str(scenario), "passcoord_ros.nodes.foxglove_node")
    assert f"connect to ws://127.0.0.1:{port}" in err and "Traceback" not in err
