"""Processes of the bench: domains, environments, start and clean-up, ``/proc`` sampling.

Every child the bench starts (its own or spawn's) carries the bench's work
directory in its command line; that string is the marker by which the
sampler finds them and by which leftovers are killed, by pid, at the end.
Children die with the bench (spawn's ``_die_with_parent``); they are stopped
with the supervisor's ``stop_processes`` and get its ``child_env``.
"""
from __future__ import annotations

import os
import platform
import re
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from ..network.supervisor import _die_with_parent

#: Domains 1..101 are what spawn and the tests pick at random; stay clear of them.
DOMAIN_RANGE = (160, 230)
SAMPLE_PERIOD_S = 0.1
#: Command-line markers of the processes the sampler accounts for, by kind.
KINDS = (("passcoord_ros.nodes.agent_node", "agent"), ("passcoord_ros.nodes.monitor_node", "monitor"),
         ("passcoord_ros.bench.pingpong", "pingpong"))

_CLK_TCK = os.sysconf("SC_CLK_TCK")


class Interrupts:
    """Ctrl-C stops the bench, not just the current run: spawn turns it into a failed run.

    While active, SIGINT is remembered and raised as usual; :meth:`check` raises it again
    after spawn has swallowed it.
    """

    def __init__(self) -> None:
        self.seen = False
        self._old = None

    def _handler(self, signum, frame) -> None:
        self.seen = True
        raise KeyboardInterrupt

    def __enter__(self) -> "Interrupts":
        self.seen = False
        self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        signal.signal(signal.SIGINT, self._old)

    def check(self) -> None:
        """Raise KeyboardInterrupt if Ctrl-C came while active."""
        if self.seen:
            raise KeyboardInterrupt


INTERRUPTS = Interrupts()


def log(text: str) -> None:
    """One progress line on stderr."""
    print(f"bench: {text}", file=sys.stderr, flush=True)


class Domains:
    """A fresh ROS domain per run, so no run discovers another's leftovers."""

    def __init__(self) -> None:
        lo, hi = DOMAIN_RANGE
        self._next = lo + (os.getpid() * 7) % (hi - lo + 1)

    def take(self) -> int:
        """The next domain of the bench's range."""
        d = self._next
        lo, hi = DOMAIN_RANGE
        self._next = lo if d >= hi else d + 1
        return d


def use_this_checkout() -> None:
    """Put this package's root first on PYTHONPATH, so every child (spawn's too) imports it."""
    root = str(Path(__file__).resolve().parents[2])
    old = os.environ.get("PYTHONPATH")
    if not old or old.split(os.pathsep)[0] != root:
        os.environ["PYTHONPATH"] = root + (os.pathsep + old if old else "")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"


def popen(cmd: list[str], env: dict[str, str], stdout=subprocess.DEVNULL,
          stderr=subprocess.DEVNULL) -> subprocess.Popen:
    """A child that dies with the bench; call from the main thread (PDEATHSIG is per thread)."""
    return subprocess.Popen(cmd, env=env, stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL,
                            start_new_session=True, preexec_fn=_die_with_parent)


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def kill_leftovers(marker: str) -> list[int]:
    """SIGKILL, by pid, every other process whose command line holds ``marker``; their pids."""
    me = os.getpid()
    left = [int(n) for n in os.listdir("/proc") if n.isdigit() and int(n) != me and marker in _cmdline(int(n))]
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    return left


def _read_status(pid: int) -> dict[str, int]:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmHWM:", "VmRSS:")):
                    key, value = line.split(":", 1)
                    out[key] = int(value.split()[0])
    except OSError:
        pass
    return out


def _read_cpu(pid: int) -> float | None:
    """User + system CPU seconds of ``pid``."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            rest = f.read().rsplit(")", 1)[1].split()
        return (int(rest[11]) + int(rest[12])) / _CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


def _read_pss(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _steady_rate(samples: list[tuple[float, float]], run_s: float | None) -> float | None:
    """CPU cores used in the middle 70 % of the last ``run_s`` seconds of a process's life."""
    if len(samples) < 4:
        return None
    t_end = samples[-1][0]
    span = run_s if run_s and run_s > 0 else t_end - samples[0][0]
    lo, hi = t_end - 0.85 * span, t_end - 0.15 * span
    inside = [s for s in samples if lo <= s[0] <= hi]
    if len(inside) < 3 or inside[-1][0] - inside[0][0] < 0.3:
        return None
    return (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])


class ProcSampler(threading.Thread):
    """Samples peak RSS, peak PSS and CPU time of the marked agent, monitor and ping-pong processes."""

    def __init__(self, marker: str, period: float = SAMPLE_PERIOD_S) -> None:
        super().__init__(daemon=True, name="proc-sampler")
        self.marker = marker
        self.period = period
        self.procs: dict[int, dict] = {}
        self._halt = threading.Event()
        self._lock = threading.Lock()

    def __enter__(self) -> "ProcSampler":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._halt.set()
        self.join(5)

    def run(self) -> None:
        """Sample the marked processes every ``period`` seconds until the context ends."""
        while not self._halt.is_set():
            self._sample()
            self._halt.wait(self.period)

    def _identify(self, pid: int) -> dict | None:
        cmd = _cmdline(pid)
        if self.marker not in cmd:
            return None
        kind = next((k for text, k in KINDS if text in cmd), None)
        if kind is None:
            return None
        m = re.search(r"agent_ids:=\[([0-9, ]*)\]", cmd)
        ids = [int(v) for v in m.group(1).split(",") if v.strip()] if m else []
        m = re.search(r"record_dir:=(\S+)", cmd)
        return {"kind": kind, "ids": ids, "record_dir": m.group(1) if m else None,
                "hwm_kb": 0, "pss_kb": 0, "cpu": []}

    def _sample(self) -> None:
        now = time.monotonic()
        for name in os.listdir("/proc"):
            if not name.isdigit():
                continue
            pid = int(name)
            info = self.procs.get(pid)
            if info is None:
                info = self._identify(pid)
                if info is None:
                    continue
                with self._lock:
                    self.procs[pid] = info
            st, cpu = _read_status(pid), _read_cpu(pid)
            if not st or cpu is None:
                continue
            info["hwm_kb"] = max(info["hwm_kb"], st.get("VmHWM", 0), st.get("VmRSS", 0))
            if len(info["cpu"]) % 5 == 0:  # smaps_rollup costs more; a coarser peak is enough
                info["pss_kb"] = max(info["pss_kb"], _read_pss(pid) or 0)
            info["cpu"].append((now, cpu))

    def record_dir(self) -> str | None:
        """The record directory the agents were given (spawn's run directory)."""
        with self._lock:
            return next((i["record_dir"] for i in self.procs.values() if i["record_dir"]), None)

    def report(self, run_s: float | None = None, n_agents: int = 0, steps_per_s: float | None = None) -> dict:
        """Per kind: processes, peak RSS/PSS, CPU total and steady cores; CPU us per agent-step."""
        out: dict = {}
        with self._lock:
            procs = list(self.procs.values())
        for kind in ("agent", "monitor", "pingpong"):
            mine = [i for i in procs if i["kind"] == kind and i["hwm_kb"]]
            if not mine:
                continue
            hwm = [i["hwm_kb"] / 1024 for i in mine]
            pss = [i["pss_kb"] / 1024 for i in mine if i["pss_kb"]]
            rates = [r for r in (_steady_rate(i["cpu"], run_s) for i in mine) if r is not None]
            out[kind] = {"processes": len(mine), "agents_per_process": sorted({len(i["ids"]) for i in mine}),
                         "rss_peak_mb_mean": statistics.fmean(hwm), "rss_peak_mb_max": max(hwm),
                         "pss_peak_mb_total": sum(pss) if pss else None,
                         "cpu_s_total": sum(i["cpu"][-1][1] for i in mine),
                         "cpu_cores_steady": sum(rates) if rates else None}
        a = out.get("agent")
        if a and a["cpu_cores_steady"] and steps_per_s and n_agents:
            a["cpu_us_per_agent_step"] = 1e6 * a["cpu_cores_steady"] / (steps_per_s * n_agents)
        return out


def python_loop_ns(iterations: int = 1_000_000, repeats: int = 3) -> float:
    """CPU ns per iteration of a bare Python loop, best of ``repeats``: a machine's speed in one figure."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.thread_time()
        total = 0
        for i in range(iterations):
            total += i
        best = min(best, time.thread_time() - t0)
    return 1e9 * best / iterations


def machine_info() -> dict:
    """Cores, CPU model, RAM, versions and the load average when the bench starts."""
    from importlib import metadata

    def first(path: str, prefix: str) -> str:
        try:
            return next((ln.split(":", 1)[1].strip() for ln in Path(path).read_text().splitlines()
                         if ln.startswith(prefix)), "")
        except OSError:
            return ""

    versions = {}
    for dist in ("rclpy", "ros-fastrtps", "ros-rmw-fastrtps-cpp", "numpy"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    mem = first("/proc/meminfo", "MemTotal:")
    return {"nproc": len(os.sched_getaffinity(0)), "cpu_count": os.cpu_count(),
            "cpu_model": first("/proc/cpuinfo", "model name"),
            "mem_total_mb": int(mem.split()[0]) // 1024 if mem else None,
            "python": platform.python_version(), "kernel": platform.release(),
            "rclpy": versions.get("rclpy"), "versions": versions,
            "rmw": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp (default)"),
            "loadavg_at_start": list(os.getloadavg()), "python_loop_ns": round(python_loop_ns(), 1)}
