"""Helpers of the launch-free integration tests: isolated domains, processes that never outlive a test."""
from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
_counter = itertools.count()


def _domain_slots() -> tuple[int, int, int]:
    """(offset, this worker, workers): pytest-xdist workers draw from disjoint residues."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID") or str(os.getpid())
    return zlib.crc32(run.encode()) % 1000 * workers, worker, workers


def fresh_domain() -> int:
    """A ROS domain per test, never one another worker of this run uses; runs differ by their id."""
    offset, worker, workers = _domain_slots()
    slots = 99 // workers                  # domains 1..99: their ports stay below the ephemeral range
    return 1 + worker + workers * ((offset // workers + next(_counter)) % slots)


def ros_env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def passcoord(*args: str, timeout: float = 300, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``passcoord ...`` as a real process; killed (with its group) on timeout."""
    code, out, err = finish(start_passcoord(*args, env=env), timeout)
    return subprocess.CompletedProcess(args, code, out, err)


def finish(proc: subprocess.Popen, timeout: float) -> tuple[int, str, str]:
    """Wait for ``proc``; on timeout fail the test. Its process group is killed either way."""
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_group(proc)
        out, err = proc.communicate(timeout=10)
        raise AssertionError(f"{' '.join(map(str, proc.args))} timed out after {timeout} s\n{err[-3000:]}")
    finally:
        kill_group(proc)
    return proc.returncode, out, err


def start_passcoord(*args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "passcoord_ros.cli", *args], cwd=ROOT,
                            env=env or ros_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)


def kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def pids_matching(*texts: str) -> list[int]:
    """Return the PIDs of live processes whose command line contains every one of ``texts``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (entry / "stat").read_text().split(") ")[-1][:1]
        except OSError:
            continue
        if all(t in cmd for t in texts) and state != "Z":
            found.append(int(entry.name))
    return found


def wait_for(predicate, timeout: float, what: str, poll: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def reap(marker: str) -> list[int]:
    """Kill anything left that carries ``marker``; returns what had been left."""
    left = pids_matching(marker)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return left


def spin_until(node, ctx, predicate, timeout: float, what: str) -> None:
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
            if predicate():
                return
    finally:
        ex.remove_node(node)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def rclpy_duration(seconds: float):
    from rclpy.duration import Duration
    return Duration(seconds=seconds)


def forger_qos(depth: int = 8, keep_all: bool = False):
    """The coupling topics' QoS for a writer of the test's own, liveliness asserted by its writes.

    It matches the agents' readers as an agent's writer does (offered MANUAL_BY_TOPIC is stronger than
    the AUTOMATIC they ask for, same 1 s lease). An AUTOMATIC writer with a finite lease would give the
    test's participant Fast DDS's liveliness timer, whose pass can deadlock with a receive thread that
    removes a peer's writer (at every run's end), the GIL held: a hung pytest worker (seen once).
    """
    from rclpy.qos import HistoryPolicy, LivelinessPolicy
    from passcoord_ros.wire.qos import coupling_qos
    qos = coupling_qos(depth)
    qos.liveliness = LivelinessPolicy.MANUAL_BY_TOPIC
    if keep_all:
        qos.history = HistoryPolicy.KEEP_ALL
    return qos


class Spinner:
    """One executor for the test's node, for many short waits in a row (:func:`spin_until` makes one per wait)."""

    def __init__(self, node, ctx) -> None:
        from rclpy.executors import SingleThreadedExecutor
        self.node = node
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(node)

    def until(self, predicate, timeout: float, what: str):
        """Spin until ``predicate()`` is true (its value), at most ``timeout`` seconds, else fail naming ``what``."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            self.executor.spin_once(timeout_sec=0.05)
        raise AssertionError(f"timed out after {timeout} s waiting for {what}")

    def close(self) -> None:
        self.executor.remove_node(self.node)


def diagnostics_watch(node) -> dict[str, dict[str, str]]:
    """The latest ``/diagnostics`` values of every status, by its name (``inventory/agent_2/inputs``).

    An agent's ``inputs`` status counts what it refused (``rejected``, ``rejected.<reason>``) at its
    ``step``: the event a test of refusals waits for, while the run goes on.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    latest: dict[str, dict[str, str]] = {}

    def keep(msg) -> None:
        for status in msg.status:
            latest[status.name] = {kv.key: kv.value for kv in status.values}
    node.create_subscription(DiagnosticArray, "/diagnostics", keep, 50)
    return latest


def refusals(values: dict[str, str] | None) -> dict[str, int]:
    """An agent's refusals by reason, from its ``/diagnostics`` values (``{}``: none yet)."""
    return {k.split(".", 1)[1]: int(v) for k, v in (values or {}).items() if k.startswith("rejected.")}


def wait_while_running(spin: Spinner, proc: subprocess.Popen, predicate, timeout: float, what: str) -> None:
    """Spin until ``predicate()``, the event the test needs, while the run ``proc`` goes on.

    The run's horizon is then only an upper bound: the test ends the run itself (:func:`interrupt`)
    once it has what it needs; a run that ended first fails the test, naming ``what``.
    """
    spin.until(lambda: predicate() or proc.poll() is not None, timeout, what)
    if proc.poll() is not None and not predicate():
        code, _, err = finish(proc, 10)
        raise AssertionError(f"the run ended (exit {code}) before {what}:\n{err[-3000:]}")


def interrupt(proc: subprocess.Popen, timeout: float = 120) -> tuple[int, str, str]:
    """End a run with Ctrl-C, as a user would (it stops with the record of every step all agents reached)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    return finish(proc, timeout)


def assert_interrupted(code: int, err: str) -> None:
    """The run ended as Ctrl-C ends it (exit 3, one reason), and for no other reason."""
    failed = [line for line in err.splitlines() if "run failed" in line]
    assert code == 3 and failed == ["spawn: run failed: interrupted (Ctrl-C)"], err[-3000:]


def split_run_flags(tmp_path: Path, domain: int) -> tuple[str, ...]:
    """The flags every part of one run split in two spawns shares (as across hosts): domain, key, run id.

    A lockstep run split so (``--agents 1,2,3`` with the monitor, then ``--agents 4 --monitor-elsewhere``)
    takes no step until the test starts the second part: what must happen before the run's end
    (a reader discovering the monitor, a monitor's restart) is then awaited as an event, never
    raced against the run's horizon.
    """
    key = tmp_path / "split_run.key"
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)
    return ("--domain-id", str(domain), "--auth-key", str(key), "--run-id", str(int.from_bytes(os.urandom(5), "big")))


#: A lockstep horizon no test run reaches (20000 steps of the quick inventory): the test ends the run itself.
LONG_T_FINAL = 1000.0


def long_quick(network: Path) -> Path:
    """The quick inventory (same name, same topics) with the horizon LONG_T_FINAL, beside it in ``network``."""
    raw = yaml.safe_load((network / "quick_inventory.yaml").read_text())
    raw["time"]["t_final"] = LONG_T_FINAL
    path = network / "quick_inventory_long.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def wait_until_all_past(spin: Spinner, proc: subprocess.Popen, diag: dict, names: list[str], step: int,
                        timeout: float = 120) -> None:
    """Spin until every status in ``names`` (``inventory/agent_1/inputs``) reports a step past ``step``.

    A test whose claim is about the steps after an event (the last refusal) ends the run only then:
    the record keeps the steps every agent reached, and an agent a step behind would make it equal.
    """
    wait_while_running(spin, proc, lambda: all(int(diag.get(n, {}).get("step", -1)) > step for n in names),
                       timeout, f"every agent past step {step}")
