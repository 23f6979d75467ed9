"""Start the ROS 2 network without ``ros2 launch``: agent processes and the monitor.

One process per agent by default (``--agents-per-process K`` groups them);
its own ROS domain and localhost discovery unless the environment says
otherwise. Stops everything on completion, on Ctrl-C and when an agent dies.
"""
from __future__ import annotations

import ctypes
from collections import Counter
import json
import math
import os
import random
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from .core.record import last_complete_line, merge_records
from .core.scenario import Scenario
from .protocol import RUN_ID_LIMIT, scenario_run_id

#: LOCALHOST discovery finds about 32 processes per host; keep below, monitor included.
MAX_PROCESSES = 30
#: An agent process still alive this long after writing its results is stuck in teardown.
TEARDOWN_GRACE_S = 10.0
#: Without --record, the agents' own parts (read for the summary) hold about this many rows.
SUMMARY_ROWS = 500_000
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

    @property
    def label(self) -> str:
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
            path = run_dir / f"agent_{i}.json"
            try:
                if now - path.stat().st_mtime < TEARDOWN_GRACE_S or not json.loads(path.read_text()).get("done"):
                    return False
            except (OSError, ValueError):
                return False
        return True

    def tail(self, n: int = 6) -> list[str]:
        try:
            return self.log.read_text(errors="replace").strip().splitlines()[-n:]
        except OSError:
            return []


def choose_groups(n_agents: int, per_process: int | None) -> int:
    """Agents per process: as asked (raised so the process count fits discovery); by default
    one per process for a few agents, and one process per core beyond that.

    Agents of one process exchange their samples directly (:mod:`.hotpath`) and the
    process count is what costs (DDS hops, scheduling): with one process per core and
    groups that keep most edges inside, 128 agents step about 2x faster than with 4 per core.
    """
    cores = os.cpu_count() or 1
    limit = min(MAX_PROCESSES - 1, max(4, PROCESSES_PER_CORE * cores))
    needed = math.ceil(n_agents / limit)
    if per_process:
        return max(per_process, needed)
    return 1 if n_agents <= limit else math.ceil(n_agents / cores)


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
    here = str(Path(__file__).resolve().parent.parent)   # children import this very package
    env["PYTHONPATH"] = here + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def default_timeout(plan: SpawnPlan) -> float:
    scn = plan.scn
    if plan.mode == "realtime":
        return 60.0 + 2.0 * scn.t_final / plan.speed
    return 120.0 + 0.02 * scn.steps * max(1.0, len(scn.ids) / 4)


def spawn_network(plan: SpawnPlan) -> dict | None:
    """Run the network to t_final; the summary dict, or None if the run failed."""
    scn = plan.scn
    log = (lambda *a: None) if plan.quiet else (lambda *a: print(*a, file=sys.stderr))
    shout = lambda *a: print(*a, file=sys.stderr)  # noqa: E731 - failures are shown even when quiet
    domain = plan.domain_id if plan.domain_id is not None else random.randint(1, 101)
    run_dir = Path(tempfile.mkdtemp(prefix=f"passcoord-{scn.name}-"))
    env = child_env(domain, run_dir)
    ids = tuple(plan.only or scn.ids)
    k = choose_groups(len(ids), plan.per_process)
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
        common += _param("record_every", max(1, math.ceil(scn.steps * len(ids) / SUMMARY_ROWS)))
    if plan.telemetry_every:
        common += _param("telemetry_every", plan.telemetry_every)
    if plan.auth_key:
        common += _param("auth_key_file", Path(plan.auth_key).resolve())
    if plan.mode == "realtime" and plan.on_death == "drop":
        common += _param("drop_after", 2.0)
    for name, value in plan.extra_params.items():
        common += _param(name, value)
    py = [sys.executable, "-m"]
    groups = [Group(members, py + ["passcoord_ros.agent_node", "--ros-args"] +
                    _param("agent_ids", members) + common, run_dir / f"agents_{members[0]}.log")
              for members in agent_groups(scn, ids, k)]
    monitor_cmd = py + ["passcoord_ros.monitor_node", "--ros-args"] + _param("scenario", scn.path) + \
        _param("t_final", float(scn.t_final)) + _param("exit_when_done", True) + \
        (_param("drop_after", 2.0) if plan.mode == "realtime" and plan.on_death == "drop" else []) + _param("progress", not plan.quiet)
    timeout = plan.timeout or default_timeout(plan)
    log(f"spawn: {scn.name}: {len(ids)} agents in {len(groups)} processes, {plan.mode}, "
        f"domain {domain}, run {run_id}, {scn.steps} steps of {scn.dt:g} s")
    t0 = time.monotonic()
    monitor_log = run_dir / "monitor.log"

    def start_monitor() -> subprocess.Popen:
        with open(monitor_log, "ab") as out:
            return subprocess.Popen(monitor_cmd if plan.monitor else ["true"], env=env, stdout=out,
                                    stderr=subprocess.STDOUT if plan.quiet else None, stdin=subprocess.DEVNULL,
                                    start_new_session=True, preexec_fn=_die_with_parent)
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
                    if plan.mode == "realtime" and plan.on_death == "restart" and g.restarts < 5:
                        g.restarts += 1
                        shout(f"spawn: {g.label} died ({how}); restarting it (restart {g.restarts})")
                        g.start(env, _param("join", True))
                        running = True
                    elif plan.mode == "realtime" and plan.on_death == "drop":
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
    except KeyboardInterrupt:
        failure = "interrupted (Ctrl-C)"
    finally:
        agents = [g.proc for g in groups if g.proc is not None]
        if failure:
            _stop(agents)
        try:
            monitor.wait(3.0 if not failure else 0.0)
        except subprocess.TimeoutExpired:
            pass
        _stop([monitor] + agents)
    wall = time.monotonic() - t0
    parts = sorted(run_dir.glob("agent_*.csv"))
    record = plan.record or (run_dir / "run.csv")   # the summary reads the agents' parts; this is for failures
    y_star_all = {i: y for i, y in zip(scn.ids, scn.optimum.y_star) if i in ids}
    rows = merge_records(parts, record, y_star_all) if parts else 0
    if failure:
        shout(f"spawn: run failed: {failure}")
        if plan.record:
            shout(f"spawn: record of the steps every agent reached: {record} ({rows} rows)")
        shout(f"spawn: logs kept in {run_dir}")
        return None
    summary = _summary(scn, groups, parts, wall, plan.mode)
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
    reports: list[dict] = []
    while time.monotonic() < deadline:
        reports = []
        for g in groups:
            for i in g.ids:
                try:
                    facts = json.loads((run_dir / f"agent_{i}.json").read_text())
                except (OSError, ValueError):
                    continue
                if facts.get("failure"):
                    reports.append(facts)
        if any(f.get("culprit") is not None for f in reports):
            break
        time.sleep(0.1)
    blamed = [f for f in reports if f.get("culprit") is not None]
    if blamed:
        votes = Counter(f["culprit"] for f in blamed)
        culprit, _ = votes.most_common(1)[0]
        f = next(f for f in blamed if f["culprit"] == culprit)
        by = sorted(r["agent"] for r in blamed if r["culprit"] == culprit)
        by_text = "" if by == [culprit] else f" (reported by agent {', '.join(map(str, by))})"
        owner = next((g for g in groups if culprit in g.ids), first)
        return f"{f['failure']}{by_text}" + _tail(owner)
    if reports:
        return f"agent {reports[0]['agent']}: {reports[0]['failure']}" + _tail(first)
    return f"{first.label} died ({how})" + _tail(first)


def _tail(g: Group) -> str:
    tail = "\n".join("    " + line for line in g.tail())
    return f"; last log lines of {g.label}:\n{tail}" if tail else ""


def _summary(scn: Scenario, groups: list[Group], parts: list[Path], wall: float, mode: str) -> dict:
    final: dict[int, tuple[int, float, float]] = {}
    for part in parts:
        line = last_complete_line(part)
        if line and not line.startswith("step,"):
            f = line.split(",")
            agent = int(f[2])
            if agent not in final or int(f[0]) > final[agent][0]:
                final[agent] = (int(f[0]), float(f[1]), float(f[3]))
    gone = {i for g in groups if g.gone for i in g.ids}
    ids = [i for g in groups if not g.gone for i in g.ids]
    y_star_of, comps = scn.optimum_of(set(scn.ids) - gone)
    y_star = [y_star_of[i] for i in ids]
    y = [final[i][2] for i in ids]
    err = max(abs(a - b) for a, b in zip(y, y_star))
    facts = []
    for i in ids:
        path = parts[0].parent / f"agent_{i}.json"
        if path.exists():
            facts.append(json.loads(path.read_text()))
    run_s = max((f["run_s"] for f in facts), default=wall) or wall
    steps = min(final[i][0] for i in ids)
    summary = {"ids": ids, "t": min(final[i][1] for i in ids), "steps": steps, "y": y,
            "y_star": [float(v) for v in y_star], "max_abs_error": err,
            "converged": bool(err <= scn.tolerance), "mode": mode, "wall_s": wall,
            "steps_per_s": steps / run_s if run_s > 0 else 0.0,
            "rejected": sum(sum(f["rejected"].values()) for f in facts),
            "rejected_by_reason": dict(sum((Counter(f["rejected"]) for f in facts), Counter())),
            "max_age_steps": max((f["max_age_steps"] for f in facts), default=0)}
    other_runs = sorted({r for f in facts for r in f.get("other_runs", ())})
    if other_runs:
        summary["other_runs"] = other_runs
    impostors = sorted({j for f in facts for j in f.get("impostors", ())})
    if impostors:
        summary["impostors"] = impostors
    if len(comps) > 1:
        summary["components"] = comps
    return summary


def run_spawn(scn: Scenario, args) -> dict | None:
    """``passcoord spawn``: build the plan from the command line and run it."""
    plan = SpawnPlan(scn, mode=args.mode, per_process=args.agents_per_process, domain_id=args.domain_id,
                     record=Path(args.record) if args.record else None, speed=args.speed,
                     timeout=args.timeout, on_death=args.on_death,
                     auth_key=Path(args.auth_key) if args.auth_key else None,
                     telemetry_every=args.telemetry_every, quiet=args.json,
                     extra_params={k: v for k, v in (("drop_probability", args.inject_loss),
                                                     ("delay_s", args.inject_delay)) if v})
    from .core.errors import UsageError
    from .core.files import read_key
    if plan.auth_key:
        try:
            read_key(plan.auth_key)
        except UsageError as exc:
            raise UsageError(f"--auth-key: {exc}") from None
    if args.mode == "lockstep" and (args.inject_loss or args.inject_delay):
        raise UsageError("--inject-loss/--inject-delay: realtime mode only (lockstep needs every message)")
    if args.agents:
        unknown = sorted(set(args.agents) - set(scn.ids))
        if unknown:
            raise UsageError(f"--agents: {unknown} not in {scn.path.name} (agents: {list(scn.ids)})")
        plan.only = tuple(sorted(args.agents))
    plan.run_id = args.run_id
    plan.monitor = not args.no_monitor
    return spawn_network(plan)
