"""Start the ROS 2 network without ``ros2 launch``: agent processes and the monitor.

One process per agent by default (``--agents-per-process K`` groups them);
its own ROS domain and localhost discovery unless the environment says
otherwise. Stops everything on completion, on Ctrl-C and when an agent dies.
"""
from __future__ import annotations

import ctypes
import math
import os
import random
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from .core.errors import PasscoordError, UsageError
from .core.record import last_complete_line, merge_records
from .core.scenario import Scenario
from .facts import AgentFacts
from .protocol import RUN_ID_LIMIT, scenario_run_id

#: LOCALHOST discovery finds about 32 processes per host; keep below, monitor included.
MAX_PROCESSES = 30
#: An agent process still alive this long after writing its results is stuck in teardown.
TEARDOWN_GRACE_S = 10.0
#: Without --record, each agent's own part (read for the summary and a failure's last step) holds
#: about this many rows: a row costs about 8 us of the step, so short runs must not write every step.
SUMMARY_ROWS_PER_AGENT = 1000
#: Realtime: step 0 is this long after spawn starts (plus this much per process), so every agent is
#: usually at its start barrier by then and all step on one grid; a later one joins at the current step.
START_ALLOWANCE_S = 3.0
START_PER_PROCESS_S = 0.3
#: Up to this many agents per core, one process each (the default); more only add DDS and
#: scheduling cost, and larger networks get one process per core.
PROCESSES_PER_CORE = 4
#: A monitor that dies is restarted this many times; after that the run goes on without it.
MONITOR_RESTARTS = 3


def _die_with_parent() -> None:
    """Children get SIGKILL if spawn itself dies, so nothing is ever left running."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class Group:
    ids: list[int]
    cmd: list[str]
    log: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    gone: bool = False       # realtime drop: left the network
    reaped: bool = False     # finished, killed when its teardown hung
    plant: bool = False      # a simulated external plant (plant_node), not agents

    @property
    def label(self) -> str:
        if self.plant:
            return f"plant of agent {self.ids[0]}"
        return "agent " + ", ".join(map(str, self.ids)) if len(self.ids) > 1 else f"agent {self.ids[0]}"

    def start(self, env: dict[str, str], extra: list[str] | None = None) -> None:
        out = open(self.log, "ab")
        self.proc = subprocess.Popen(self.cmd + (extra or []), env=env, stdout=out, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True,
                                     preexec_fn=_die_with_parent)
        out.close()

    def finished_but_stuck(self, run_dir: Path) -> bool:
        """Every agent wrote its facts as done more than TEARDOWN_GRACE_S ago, yet the process lives.

        Fast DDS 2.14 can livelock in ``destroy_participant`` when a remote endpoint goes
        away at the same moment (seen in ``set_listener`` spinning); the results are safe
        on disk by then, so the process is killed instead of waited for.
        """
        now = time.time()
        for i in self.ids:
            facts = AgentFacts.read(run_dir, i)
            try:
                age = now - (run_dir / f"agent_{i}.json").stat().st_mtime
            except OSError:
                return False
            if facts is None or not facts.done or age < TEARDOWN_GRACE_S:
                return False
        return True

    def tail(self, n: int = 6) -> list[str]:
        try:
            return self.log.read_text(errors="replace").strip().splitlines()[-n:]
        except OSError:
            return []


def choose_groups(n_agents: int, per_process: int | None, mode: str = "lockstep") -> int:
    """Choose the agents per process: as asked, or one each for a few agents, few processes beyond.

    As asked is raised so the process count fits discovery. Beyond 4 agents per core,
    lockstep puts every agent into one process, where they step as one batch (:mod:`.group`):
    measured on 2 cores, 128 agents make about 1500 steps/s in one process and 250 in two,
    whose every cut edge is a DDS message per step (``passcoord bench``, docs/BENCHMARK.md).
    Realtime agents keep their own timers, so they get one process per core.
    """
    cores = os.cpu_count() or 1
    limit = min(MAX_PROCESSES - 1, max(4, PROCESSES_PER_CORE * cores))
    needed = math.ceil(n_agents / limit)
    if per_process:
        return max(per_process, needed)
    if n_agents <= limit:
        return 1
    return n_agents if mode == "lockstep" else math.ceil(n_agents / cores)


def agent_groups(scn: Scenario, ids: tuple[int, ...], k: int) -> list[list[int]]:
    """Who shares a process: groups of ``k`` that keep most edges inside (see :meth:`Graph.groups`)."""
    if k <= 1:
        return [[i] for i in ids]
    graph = scn.graph.without(set(scn.ids) - set(ids))
    return [sorted(g) for g in graph.groups(k)]


def _stop(procs: list[subprocess.Popen], grace: float = 5.0) -> None:
    """SIGINT, then SIGKILL whatever is still there after ``grace`` seconds."""
    live = [p for p in procs if p is not None and p.poll() is None]
    for p in live:
        try:
            p.send_signal(signal.SIGINT)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace
    for p in live:
        try:
            p.wait(max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


@dataclass
class SpawnPlan:
    scn: Scenario
    mode: str = "lockstep"
    per_process: int | None = None
    domain_id: int | None = None
    record: Path | None = None
    speed: float = 1.0
    timeout: float | None = None
    on_death: str = "stop"
    auth_key: Path | None = None
    telemetry_every: int | None = None
    extra_params: dict[str, object] = field(default_factory=dict)
    keep_dir: bool = False
    quiet: bool = False
    only: tuple[int, ...] | None = None   # run just these agents here (the rest on other hosts)
    monitor: bool = True
    bag: Path | None = None     # record every topic of the run there (rosbag2, MCAP)
    plant_params: dict[str, object] = field(default_factory=dict)   # test-only options of plant nodes
    run_id: int | None = None   # shared by every agent of the run (split runs: give the same one)


def _param(name: str, value: object) -> list[str]:
    if isinstance(value, bool):
        value = "true" if value else "false"
    elif isinstance(value, (list, tuple)):
        value = "[" + ",".join(map(str, value)) + "]"
    return ["-p", f"{name}:={value}"]


def child_env(domain_id: int, run_dir: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["ROS_LOG_DIR"] = str(run_dir / "ros_log")
    env["PYTHONUNBUFFERED"] = "1"
    # large buffers (a flood's samples) always come from mmap and go back to the system when freed
    env.setdefault("MALLOC_MMAP_THRESHOLD_", str(256 * 1024))
    here = str(Path(__file__).resolve().parent.parent)   # children import this very package
    env["PYTHONPATH"] = here + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def default_timeout(plan: SpawnPlan) -> float:
    scn = plan.scn
    if plan.mode == "realtime":
        return 60.0 + 2.0 * scn.t_final / plan.speed
    return 120.0 + 0.02 * scn.steps * max(1.0, len(scn.ids) / 4)


class RunFailed(PasscoordError):
    """A spawned run that could not finish: why, where its logs are, and what was kept of it."""

    def __init__(self, reason: str, logs: Path, record: Path | None, rows: int,
                 interrupted: bool = False) -> None:
        super().__init__(reason)
        self.reason, self.logs, self.record, self.rows = reason, logs, record, rows
        self.interrupted = interrupted    # a signal stopped it


class Interrupted(Exception):
    """A signal (SIGINT, SIGTERM, SIGHUP) asked the run to stop."""


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


class _SignalGuard:
    """Let the first stop signal interrupt the run; later ones (during teardown) are only noted.

    So nothing computed is lost to an impatient second Ctrl-C.
    """

    def __init__(self) -> None:
        self.first: str | None = None
        self.armed = False
        self._old: dict = {}

    def __enter__(self) -> "_SignalGuard":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
            self.armed = True
        return self

    def _handle(self, signum, frame) -> None:
        if self.first is None and self.armed:
            self.first = signal.Signals(signum).name
            raise Interrupted(self.first)

    def disarm(self) -> None:
        self.armed = False

    def __exit__(self, *exc) -> None:
        for s, handler in self._old.items():
            signal.signal(s, handler)


def domain_in_use(domain: int) -> bool:
    """Tell whether some participant on this host holds domain ``domain``'s first unicast ports.

    7400 + 250 d + 10 and + 11: the RTPS well-known ports of participant 0.
    """
    for port in (7410 + 250 * domain, 7411 + 250 * domain):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                return True
    return False


def choose_domain(requested: int | None, environ=os.environ) -> tuple[int, str]:
    """The run's ROS domain and where it came from: the flag, ROS_DOMAIN_ID, or a free one."""
    if requested is not None:
        return requested, "--domain-id"
    text = environ.get("ROS_DOMAIN_ID", "").strip()
    if text:
        if not text.isdigit() or not 0 <= int(text) <= 232:
            raise UsageError(f"ROS_DOMAIN_ID: must be an integer in [0, 232] (got {text!r})")
        return int(text), "ROS_DOMAIN_ID"
    candidates = list(range(1, 102))
    random.shuffle(candidates)
    for d in candidates:
        if not domain_in_use(d):
            return d, "free on this host"
    raise UsageError("no free ROS domain in 1..101 on this host: give --domain-id or ROS_DOMAIN_ID")


SHM_DIR = Path("/dev/shm")


def shm_files() -> set[str]:
    """Fast DDS's shared-memory files (segments, ports, their locks and semaphores)."""
    try:
        return {p.name for p in SHM_DIR.iterdir() if "fastrtps_" in p.name}
    except OSError:
        return set()


def _mapped_shm() -> set[str]:
    """Names under /dev/shm that some live process has mapped or open."""
    used: set[str] = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            for line in (proc / "maps").read_text(errors="replace").splitlines():
                if "/dev/shm/" in line:
                    used.add(line.rsplit("/dev/shm/", 1)[1].split()[0])
            for fd in (proc / "fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("/dev/shm/"):
                    used.add(target[len("/dev/shm/"):])
        except OSError:
            continue
    return used


def clean_shared_memory(before: set[str] | None = None) -> int:
    """Remove the Fast DDS shared-memory files that dead processes left in /dev/shm.

    ``fastdds shm clean`` (it ships in the wheels) removes the zombies it can prove dead by
    their lock files; a killed process also leaves port files without locks, and of those
    this removes the ones made since ``before`` that no live process maps or holds open.
    """
    tool = shutil.which("fastdds") or str(Path(sys.executable).with_name("fastdds"))
    if Path(tool).exists():
        try:
            subprocess.run([tool, "shm", "clean"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           stdin=subprocess.DEVNULL, timeout=20, check=False)
        except (OSError, subprocess.TimeoutExpired):
            pass
    if before is None:
        return 0
    left = shm_files() - before
    if not left:
        return 0
    used = _mapped_shm()
    removed = 0
    for name in left - used:
        try:
            (SHM_DIR / name).unlink()
            removed += 1
        except OSError:
            pass
    return removed


def spawn_network(plan: SpawnPlan) -> dict:
    """Run the network to t_final and return the summary; raises :class:`RunFailed` if it cannot."""
    with _SignalGuard() as guard:
        return _spawn_network(plan, guard)


def _spawn_network(plan: SpawnPlan, guard: _SignalGuard) -> dict:
    scn = plan.scn
    log = (lambda *a: None) if plan.quiet else (lambda *a: print(*a, file=sys.stderr))
    shout = lambda *a: print(*a, file=sys.stderr)  # noqa: E731 - failures are shown even when quiet
    domain, domain_source = choose_domain(plan.domain_id)
    run_dir = Path(tempfile.mkdtemp(prefix=f"passcoord-{scn.name}-"))
    env = child_env(domain, run_dir)
    ids = tuple(plan.only or scn.ids)
    k = choose_groups(len(ids), plan.per_process, plan.mode)
    if plan.per_process and k != plan.per_process:
        log(f"spawn: {len(ids)} agents need {k} agents per process to stay within "
            f"{MAX_PROCESSES} processes (LOCALHOST discovery)")
    if plan.run_id is not None:
        run_id = plan.run_id
    elif plan.only:   # a run split across hosts: every part must agree without being told
        run_id = scenario_run_id(scn.name)
    else:
        run_id = secrets.randbelow(RUN_ID_LIMIT)
    common = _param("scenario", scn.path) + _param("mode", plan.mode) + _param("t_final", float(scn.t_final))
    common += _param("run_id", run_id)
    common += _param("record_dir", run_dir) + _param("speed", float(plan.speed))
    if not plan.record:  # the parts are only for the summary and failures: keep them small
        common += _param("record_every", max(1, math.ceil(scn.steps / SUMMARY_ROWS_PER_AGENT)))
    if plan.telemetry_every:
        common += _param("telemetry_every", plan.telemetry_every)
    if plan.auth_key:
        common += _param("auth_key_file", Path(plan.auth_key).resolve())
    if plan.mode == "realtime" and plan.on_death == "drop":
        common += _param("drop_after", 2.0)
    if plan.mode == "realtime" and not plan.only:   # one step grid for all: ages count lag, not start order
        allowance = START_ALLOWANCE_S + START_PER_PROCESS_S * math.ceil(len(ids) / k)
        common += _param("start_time", round(time.time() + allowance, 6))
    if plan.bag:
        common += _param("extra_readers", 1)   # every agent waits for the recorder: the bag misses no step
    for name, value in plan.extra_params.items():
        common += _param(name, value)
    py = [sys.executable, "-m"]
    plants = [Group([i], py + ["passcoord_ros.plant_node", "--ros-args"] + _param("scenario", scn.path) +
                    _param("agent_id", i) + _param("mode", plan.mode) + _param("t_final", float(scn.t_final)) +
                    _param("speed", float(plan.speed)) +
                    [a for name, v in plan.plant_params.items() for a in _param(name, v)],
                    run_dir / f"plant_{i}.log", plant=True)
              for i in ids if scn.agent(i).plant.external and scn.agent(i).plant.simulated]
    groups = plants + [Group(members, py + ["passcoord_ros.agent_node", "--ros-args"] +
                             _param("agent_ids", members) + common, run_dir / f"agents_{members[0]}.log")
                       for members in agent_groups(scn, ids, k)]
    monitor_cmd = py + ["passcoord_ros.monitor_node", "--ros-args"] + _param("scenario", scn.path) + \
        _param("t_final", float(scn.t_final)) + _param("exit_when_done", True) + \
        (_param("drop_after", 2.0) if plan.mode == "realtime" and plan.on_death == "drop" else []) + \
        _param("progress", not plan.quiet)
    timeout = plan.timeout or default_timeout(plan)
    log(f"spawn: {scn.name}: ROS domain {domain} ({domain_source}); watch it with "
        f"ROS_DOMAIN_ID={domain} ros2 topic echo /{scn.name}/max_error")
    log(f"spawn: {len(ids)} agents in {len(groups)} processes, {plan.mode}, run {run_id}, "
        f"{scn.steps} steps of {scn.dt:g} s; the run's parts and logs: {run_dir}")
    t0 = time.monotonic()
    shm_before = shm_files()
    monitor_log = run_dir / "monitor.log"

    def start_monitor() -> subprocess.Popen:
        with open(monitor_log, "ab") as out:
            return subprocess.Popen(monitor_cmd if plan.monitor else ["true"], env=env, stdout=out,
                                    stderr=subprocess.STDOUT if plan.quiet else None, stdin=subprocess.DEVNULL,
                                    start_new_session=True, preexec_fn=_die_with_parent)
    recorder = None
    if plan.bag:
        with open(run_dir / "bag.log", "ab") as out:
            recorder = subprocess.Popen(py + ["passcoord_ros.bag_node", "--ros-args"] + _param("scenario", scn.path)
                                        + _param("bag", Path(plan.bag).resolve()), env=env, stdout=out,
                                        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                        preexec_fn=_die_with_parent)
    monitor = start_monitor()
    monitor_restarts = 0
    failure: str | None = None
    try:
        for g in groups:
            g.start(env)
        while True:
            running = False
            rc = monitor.poll()
            if plan.monitor and rc not in (None, 0):
                how = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
                if monitor_restarts < MONITOR_RESTARTS:
                    monitor_restarts += 1
                    shout(f"spawn: the monitor died ({how}); restarting it (restart {monitor_restarts})")
                    monitor = start_monitor()
                else:
                    shout(f"spawn: the monitor died ({how}) again; the run goes on without it")
                    plan.monitor = False
            for g in groups:
                if g.gone or g.reaped:
                    continue
                rc = g.proc.poll()
                if rc is None and g.finished_but_stuck(run_dir):
                    shout(f"spawn: {g.label} finished but its middleware teardown hangs; killed it")
                    g.proc.kill()
                    g.proc.wait(5)
                    g.reaped = True   # its results are written: not a failure
                    continue
                if rc is None:
                    running = True
                elif rc != 0:
                    how = f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"
                    if plan.mode == "realtime" and plan.on_death == "restart" and g.restarts < 5 and not g.plant:
                        g.restarts += 1
                        shout(f"spawn: {g.label} died ({how}); restarting it (restart {g.restarts})")
                        g.start(env, _param("join", True))
                        running = True
                    elif plan.mode == "realtime" and plan.on_death == "drop" and not g.plant:
                        g.gone = True
                        shout(f"spawn: {g.label} died ({how}); dropped, the others go on")
                    else:
                        failure = _culprit(groups, g, how, run_dir)
                        break
            if failure or not running:
                break
            if time.monotonic() - t0 > timeout:
                failure = f"timeout: the run took longer than {timeout:g} s"
                break
            time.sleep(0.05)
    except Interrupted as exc:
        failure = "interrupted (Ctrl-C)" if str(exc) == "SIGINT" else f"stopped by {exc}"
    finally:
        guard.disarm()   # from here on, signals are noted, never raised: the teardown keeps the data
        agents = [g.proc for g in groups if g.proc is not None]
        if failure:
            _stop(agents)
        try:
            monitor.wait(3.0 if not failure else 0.0)
        except subprocess.TimeoutExpired:
            pass
        _stop([monitor] + agents)
        if recorder is not None:
            _stop([recorder], grace=15.0)
            log(f"spawn: bag: {plan.bag} ({(run_dir / 'bag.log').read_text(errors='replace').strip()[-80:]})")
    wall = time.monotonic() - t0
    clean_shared_memory(shm_before)
    parts = sorted(run_dir.glob("agent_*.csv"))
    y_star_all = {i: y for i, y in zip(scn.ids, scn.optimum.y_star) if i in ids}
    record = plan.record or (run_dir / "run.csv")   # the summary reads the agents' parts; this is for failures
    try:
        gone = {i for g in groups if g.gone for i in g.ids}
        rows = merge_records(parts, record, y_star_all, [i for i in ids if i not in gone]) if parts else 0
    except OSError as exc:
        kept = f"the agents' parts are kept in {run_dir}"
        raise RunFailed(f"{record}: {exc.strerror or exc}; {kept}" + (f" (and {failure})" if failure else ""),
                        run_dir, None, 0) from None
    if guard.first and not failure:
        failure = f"stopped by {guard.first}"
    if failure:
        raise RunFailed(failure, run_dir, record if plan.record else None, rows, interrupted=guard.first is not None)
    summary = _summary(scn, groups, parts, wall, plan.mode, run_dir)
    if summary.get("other_runs"):
        shout(f"spawn: another run of {scn.name} was active in domain {domain} (run ids "
              f"{', '.join(map(str, summary['other_runs']))}); its samples were refused, the runs kept apart")
    if summary.get("impostors"):
        shout(f"spawn: new epochs from someone other than agents {summary['impostors']} were refused "
              f"while they lived (see rejected_by_reason: future_epoch)")
    if not plan.keep_dir:
        shutil.rmtree(run_dir, ignore_errors=True)
    return summary


def _culprit(groups: list[Group], first: Group, how: str, run_dir: Path) -> str:
    """The failure headline: the agent at fault and why, not the one that noticed first.

    An agent that failed names its culprit in its facts file; a process killed by a
    signal is its own culprit. Waits a moment for the others' facts to be written.
    """
    killed = [g for g in groups if g.proc is not None and (g.proc.poll() or 0) < 0 and not g.gone]
    if killed:
        g = killed[0]
        rc = g.proc.poll()
        return f"{g.label} died (killed by signal {-rc})" + _tail(g)
    deadline = time.monotonic() + 2.0
    reports: list[AgentFacts] = []
    while time.monotonic() < deadline:
        reports = [f for g in groups for i in g.ids if (f := AgentFacts.read(run_dir, i)) and f.failure]
        if any(f.culprit is not None for f in reports):
            break
        time.sleep(0.1)
    blamed = [f for f in reports if f.culprit is not None]
    if blamed:
        culprit, _ = Counter(f.culprit for f in blamed).most_common(1)[0]
        headline = next(f.failure for f in blamed if f.culprit == culprit)
        by = sorted(f.agent for f in blamed if f.culprit == culprit)
        by_text = "" if by == [culprit] else f" (reported by agent {', '.join(map(str, by))})"
        owner = next((g for g in groups if culprit in g.ids), first)
        return f"{headline}{by_text}" + _tail(owner)
    if reports:
        return f"agent {reports[0].agent}: {reports[0].failure}" + _tail(first)
    return f"{first.label} died ({how})" + _tail(first)


def _tail(g: Group) -> str:
    tail = "\n".join("    " + line for line in g.tail())
    return f"; last log lines of {g.label}:\n{tail}" if tail else ""


def _summary(scn: Scenario, groups: list[Group], parts: list[Path], wall: float, mode: str,
             run_dir: Path) -> dict:
    """The run's summary, agents in scenario order (as ``simulate`` and ``optimum`` list them)."""
    final: dict[int, tuple[int, float, float]] = {}
    for part in parts:
        line = last_complete_line(part)
        if line and not line.startswith("step,"):
            f = line.split(",")
            agent = int(f[2])
            if agent not in final or int(f[0]) > final[agent][0]:
                final[agent] = (int(f[0]), float(f[1]), float(f[3]))
    gone = {i for g in groups if g.gone for i in g.ids}
    here = {i for g in groups if not g.gone for i in g.ids}
    ids = [i for i in scn.ids if i in here]
    y_star_of, comps = scn.optimum_of(set(scn.ids) - gone)
    y_star = [y_star_of[i] for i in ids]
    y = [final[i][2] for i in ids]
    err = max(abs(a - b) for a, b in zip(y, y_star))
    facts = [f for i in ids if (f := AgentFacts.read(run_dir, i)) is not None]
    run_s = max((f.run_s for f in facts), default=wall) or wall
    steps = min(final[i][0] for i in ids)
    summary = {"ids": ids, "t": min(final[i][1] for i in ids), "steps": steps, "y": y,
               "y_star": [float(v) for v in y_star], "max_abs_error": err,
               "converged": bool(err <= scn.tolerance), "mode": mode, "wall_s": wall,
               "steps_per_s": steps / run_s if run_s > 0 else 0.0,
               "rejected": sum(sum(f.rejected.values()) for f in facts),
               "rejected_by_reason": dict(sum((Counter(f.rejected) for f in facts), Counter())),
               "max_age_steps": max((f.max_age_steps for f in facts), default=0)}
    periods = [f.step_period_ms for f in facts if f.step_period_ms]
    if periods:    # realtime: the worst agent's
        summary["step_period_ms"] = {q: max(p[q] for p in periods) for q in ("p50", "p99", "max")}
    cpu = {f.pid: f.cpu_s for f in facts}    # one figure per process
    wakes = {f.pid: (f.wakeups, f.empty_wakeups) for f in facts}
    if steps and any(w for w, _ in wakes.values()):
        summary["wakeups_per_step"] = sum(w for w, _ in wakes.values()) / (steps * len(wakes))
        summary["empty_wakeups_per_step"] = sum(e for _, e in wakes.values()) / (steps * len(wakes))
    if steps and ids and all(f.pid for f in facts):
        summary["cpu_us_per_agent_step"] = 1e6 * sum(cpu.values()) / (steps * len(ids))
    other_runs = sorted({r for f in facts for r in f.other_runs})
    if other_runs:
        summary["other_runs"] = other_runs
    impostors = sorted({j for f in facts for j in f.impostors})
    if impostors:
        summary["impostors"] = impostors
    if len(comps) > 1:
        summary["components"] = comps
    return summary


def run_spawn(scn: Scenario, args) -> dict:
    """``passcoord spawn``: build the plan from the command line and run it."""
    plan = SpawnPlan(scn, mode=args.mode, per_process=args.agents_per_process, domain_id=args.domain_id,
                     record=Path(args.record) if args.record else None, speed=args.speed,
                     timeout=args.timeout, on_death=args.on_death,
                     auth_key=Path(args.auth_key) if args.auth_key else None,
                     telemetry_every=args.telemetry_every, quiet=args.json,
                     bag=Path(args.bag) if args.bag else None,
                     plant_params={k: v for k, v in (("nan_every", args.inject_plant_nan),
                                                     ("noise", args.inject_plant_noise)) if v},
                     extra_params={k: v for k, v in (("drop_probability", args.inject_loss),
                                                     ("delay_s", args.inject_delay)) if v})
    if getattr(args, "no_batch", False):
        plan.extra_params["batch"] = False
    if getattr(args, "priority", None):
        if args.mode != "realtime":
            raise UsageError("--priority: realtime only (lockstep waits for its neighbours, not for the clock)")
        plan.extra_params["priority"] = args.priority
    from .core.files import read_key
    if plan.auth_key:
        try:
            read_key(plan.auth_key)
        except UsageError as exc:
            raise UsageError(f"--auth-key: {exc}") from None
    if args.mode == "lockstep" and (args.inject_loss or args.inject_delay or args.inject_plant_nan):
        raise UsageError("--inject-loss/--inject-delay/--inject-plant-nan: realtime mode only "
                         "(lockstep needs every message)")
    if args.agents:
        unknown = sorted(set(args.agents) - set(scn.ids))
        if unknown:
            raise UsageError(f"--agents: {unknown} not in {scn.path.name} (agents: {list(scn.ids)})")
        plan.only = tuple(sorted(args.agents))
    plan.run_id = args.run_id
    plan.monitor = not args.no_monitor
    return spawn_network(plan)
