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
