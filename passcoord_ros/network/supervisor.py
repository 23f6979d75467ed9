"""spawn's supervisor: start a :class:`~.plan.NetworkPlan`'s processes, watch them, end the run.

Named policies (:class:`Policy`) say what happens to a child that ends: the same rules
whatever ended it (an exit code, any signal, SIGKILL included):

- an agent process that ends before its agents are done: restarted (realtime, ``on_death:
  restart``, up to ``agent_restarts``), dropped (``drop``), or the run fails naming the culprit;
- the monitor or the Foxglove bridge: restarted up to ``monitor_restarts``, then the run goes on
  without it (they only watch);
- the recorder (``--bag``): the run fails naming the bag (a bag with a hole is no record);
- a plant node that fails: the run fails naming it.

The run's summary (:class:`~.run_summary.RunSummary`) is built once, here, when the run ends;
the Fast DDS files its processes leave in /dev/shm are removed by :mod:`.shared_memory`.
"""
from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from ..core.bag import BAG_INCOMPLETE
from ..core.errors import PasscoordError
from ..core.record import merge_records
from ..agent.facts import AgentFacts
from ..wire.middleware import may_use_shared_memory
from .plan import NetworkPlan, NodePlan, prepare
from .run_summary import BagState, RunSummary, final_rows, summarize
from .shared_memory import clean_shared_memory, shm_files


@dataclass(frozen=True)
class Policy:
    """How the supervisor treats its children: restart limits, timeouts, teardown."""

    agent_restarts: int = 5          # realtime, on_death restart: restarts per agent process
    monitor_restarts: int = 3        # the monitor and the bridge, each
    teardown_grace_s: float = 10.0   # an agent process alive this long after its facts say done is stuck
    stop_grace_s: float = 5.0        # SIGINT, then SIGKILL after this long
    recorder_grace_s: float = 15.0   # the recorder drains what its readers hold before it closes the bag
    monitor_wait_s: float = 3.0      # after the agents: the monitor's time to say the verdict
    culprit_wait_s: float = 2.0      # for the failed agents' facts to name the culprit
    facts_wait_s: float = 5.0        # a monitor that exited 0: for the agents' facts to say done
    start_hang_s: float = 12.0       # an agent process not built this long after it started (plus the next
    start_hang_per_agent_s: float = 0.05   # per agent) hung while starting: killed and started again, once
    poll_s: float = 0.05


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
#: A full disk's account of an incomplete bag, where the recorder's log has none.
BAG_FULL = "the disk filled: the bag is readable up to its last complete chunk"


class RunFailed(PasscoordError):
    """A spawned run that could not finish: why, where its logs are, and what was kept of it."""

    def __init__(self, reason: str, logs: Path, record: Path | None, rows: int,
                 interrupted: bool = False) -> None:
        super().__init__(reason)
        self.reason, self.logs, self.record, self.rows = reason, logs, record, rows
        self.interrupted = interrupted    # a signal stopped it


class Interrupted(Exception):
    """A signal (SIGINT, SIGTERM, SIGHUP) asked the run to stop."""


class SignalGuard:
    """Let the first stop signal interrupt the run; later ones (during teardown) are only noted.

    So nothing computed is lost to an impatient second Ctrl-C.
    """

    def __init__(self) -> None:
        self.first: str | None = None
        self.armed = False
        self._old: dict = {}

    def __enter__(self) -> "SignalGuard":
        if threading.current_thread() is threading.main_thread():
            self._old = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
            self.armed = True
        return self

    def _handle(self, signum, frame) -> None:
        if self.first is None and self.armed:
            self.first = signal.Signals(signum).name
            raise Interrupted(self.first)

    def disarm(self) -> None:
        """From here on signals are noted, never raised: the teardown keeps the data."""
        self.armed = False

    def __exit__(self, *exc) -> None:
        for s, handler in self._old.items():
            signal.signal(s, handler)


def _die_with_parent() -> None:
    """Children get SIGKILL if spawn itself dies, so nothing is ever left running."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def how_it_ended(rc: int) -> str:
    """``killed by signal 9`` or ``exit code 3``."""
    return f"killed by signal {-rc}" if rc < 0 else f"exit code {rc}"


def stop_reason(how: str) -> str:
    """Why a run stopped from outside ended it: ``interrupted (Ctrl-C)``, ``stopped by SIGTERM``, ``stopped: HOW``."""
    if how == "SIGINT":
        return "interrupted (Ctrl-C)"
    return f"stopped by {how}" if how.startswith("SIG") else f"stopped: {how}"


class Child:
    """One process of the run: its command, its log, its process and what became of it."""

    def __init__(self, ids, cmd: list[str], log: Path, role: str = "agents", label: str | None = None) -> None:
        self.ids, self.cmd, self.log, self.role = list(ids), list(cmd), Path(log), role
        self._label = label
        self.proc: subprocess.Popen | None = None
        self.restarts = 0
        self.gone = False       # realtime drop: left the network
        self.reaped = False     # finished, killed when its teardown hung
        self.ended = False      # ended as it should (nothing more to watch)
        self.ended_at: float | None = None
        self.started_at = 0.0   # time.monotonic() of its (last) start
        self.up = False         # an agent process whose timing file says it is built
        self.start_retries = 0  # starts again after hanging while starting

    @classmethod
    def of(cls, node: NodePlan, run_dir: Path, python: str = sys.executable) -> "Child":
        """The child that runs ``node``, logging into ``run_dir``."""
        return cls(node.ids, node.command(python), run_dir / node.log_name, node.role, node.label)

    @property
    def plant(self) -> bool:
        """Whether this process runs a simulated external plant, a plant node, rather than agents."""
        return self.role == "plant"

    @property
    def label(self) -> str:
        """How messages name it."""
        if self._label:
            return self._label
        return ("agent " if len(self.ids) == 1 else "agents ") + ", ".join(map(str, self.ids))

    def start(self, env: dict[str, str], extra: list[str] | None = None, stderr_to_log: bool = True) -> None:
        """Start (or restart) the process, appending to its log."""
        self.started_at = time.monotonic()
        with open(self.log, "ab") as out:
            self.proc = subprocess.Popen(self.cmd + (extra or []), env=env, stdout=out,
                                         stderr=subprocess.STDOUT if stderr_to_log else None,
                                         stdin=subprocess.DEVNULL, start_new_session=True,
                                         preexec_fn=_die_with_parent)

    def poll(self) -> int | None:
        """The exit status, or None while it runs."""
        return self.proc.poll() if self.proc is not None else None

    def built(self, run_dir: Path) -> bool:
        """Whether this agent process says it is built: ``built`` in its ``timing_<first id>.json``.

        Written once its participant, nodes, publishers and readers exist
        (:class:`~passcoord_ros.agent.process_timing.ProcessTiming`), before its first step.
        """
        try:
            return "built" in json.loads((run_dir / f"timing_{min(self.ids)}.json").read_text())
        except (OSError, ValueError, TypeError):
            return False

    def finished_but_stuck(self, run_dir: Path, grace: float = Policy.teardown_grace_s) -> bool:
        """Every agent wrote its facts as done more than ``grace`` seconds ago, yet the process lives.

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
            if facts is None or not facts.done or age < grace:
                return False
        return True

    def tail(self, n: int = 6) -> list[str]:
        """The last ``n`` lines of its log."""
        try:
            return self.log.read_text(errors="replace").strip().splitlines()[-n:]
        except OSError:
            return []


def stop_processes(procs: list, grace: float = 5.0, sig: int = signal.SIGINT) -> None:
    """``sig`` (SIGINT), then SIGKILL whatever is still there after ``grace`` seconds."""
    live = [p for p in procs if p is not None and p.poll() is None]
    for p in live:
        try:
            p.send_signal(sig)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace
    for p in live:
        try:
            p.wait(max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def child_env(domain_id: int, run_dir: Path) -> dict[str, str]:
    """The environment of every child: the run's domain, localhost discovery, this package first."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["ROS_LOG_DIR"] = str(run_dir / "ros_log")
    env["PYTHONUNBUFFERED"] = "1"
    # large buffers (a flood's samples) always come from mmap and go back to the system when freed
    env.setdefault("MALLOC_MMAP_THRESHOLD_", str(256 * 1024))
    here = str(Path(__file__).resolve().parents[2])   # children import this very package
    env["PYTHONPATH"] = here + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


# -- the culprit ---------------------------------------------------------------------------------

def _unique_sorted(values) -> list[int]:
    return sorted(set(values))


def reported_by(culprit: int, reporters) -> str:
    """`` (reported by agents 2, 3)``: each reporter once; nothing if the culprit reported itself alone."""
    by = _unique_sorted(reporters)
    if by == [culprit]:
        return ""
    return f" (reported by agent{'s' if len(by) > 1 else ''} {', '.join(map(str, by))})"


# -- the supervisor -------------------------------------------------------------------------------

@dataclass
class Outcome:
    """What a finished run leaves: its summary, its merged record and where its parts were."""

    summary: RunSummary
    record: Path | None
    run_dir: Path
    rows: int


class Supervisor:
    """Run a :class:`~.plan.NetworkPlan`: start, watch, apply the :class:`Policy`, end, summarize."""

    def __init__(self, plan: NetworkPlan, policy: Policy = Policy(), log=None, shout=None) -> None:
        self.plan, self.policy = plan, policy
        self.log = log or ((lambda *a: None) if plan.quiet else (lambda *a: print(*a, file=sys.stderr)))
        self.shout = shout or (lambda *a: print(*a, file=sys.stderr))   # failures show even when quiet
        self.run_dir = plan.run_dir
        self.env = child_env(plan.domain, self.run_dir)
        self.children = [Child.of(n, self.run_dir) for n in plan.nodes]
        self.failure: str | None = None
        self.bag_incomplete: str | None = None    # the recorder's error when a full disk ended the bag
        self.t0 = 0.0

    # the children by role
    def _role(self, *roles: str) -> list[Child]:
        return [c for c in self.children if c.role in roles]

    @property
    def agents(self) -> list[Child]:
        """The agent processes."""
        return self._role("agents")

    def done(self, ids) -> bool:
        """Every agent of ``ids`` wrote facts that say it finished (or left the network)."""
        return all((f := AgentFacts.read(self.run_dir, i)) is not None and (f.done or f.left) for i in ids)

    def _all_agents_done(self) -> bool:
        return self.done([i for c in self.agents if not c.gone for i in c.ids])

    # starting
    def _start(self, child: Child, extra: list[str] | None = None) -> None:
        child.start(self.env, extra, stderr_to_log=self.plan.quiet or child.role != "monitor")

    def start(self) -> None:
        """Start every process in the plan's order (recorder and monitor first)."""
        self.t0 = time.monotonic()
        for child in self.children:
            self._start(child)

    # watching
    def _side_child_ended(self, child: Child, rc: int) -> None:
        """The monitor, bridge or recorder ended: by the policy, restart, go on without it, or fail."""
        if child.role == "recorder":
            self.recorder_ended(child, rc)
            return
        if rc == 0:   # the verdict said: the agents' facts follow within their linger
            child.ended_at = child.ended_at or time.monotonic()
            if self._all_agents_done():
                child.ended = True
                return
            if time.monotonic() - child.ended_at < self.policy.facts_wait_s:
                return
        child.ended_at = None
        how = how_it_ended(rc) if rc != 0 else "it ended before the agents"
        if child.restarts < self.policy.monitor_restarts:
            child.restarts += 1
            self.shout(f"spawn: the {child.label} died ({how}); restarting it (restart {child.restarts})")
            self._start(child)
        else:
            self.shout(f"spawn: the {child.label} died ({how}) again; the run goes on without it")
            child.ended = True

    def _agents_ended(self, child: Child, rc: int) -> bool:
        """An agent process ended: finished, restarted, dropped or the run's failure. True: it runs on."""
        if rc == 0 and self.done(child.ids):
            child.ended = True
            return False
        how = how_it_ended(rc) if rc != 0 else "exit code 0 before its agents were done"
        realtime = self.plan.mode == "realtime"
        if realtime and self.plan.on_death == "restart" and child.restarts < self.policy.agent_restarts:
            child.restarts += 1
            self.shout(f"spawn: {child.label} died ({how}); restarting it (restart {child.restarts})")
            self._start(child, ["-p", "join:=true"])
            return True
        if realtime and self.plan.on_death == "drop":
            child.gone = True
            self.shout(f"spawn: {child.label} died ({how}); dropped, the others go on")
            return False
        self.failure = self.culprit(child, how)
        return False

    def _hung_starting(self, child: Child) -> bool:
        """An agent process that is not built long after it started: killed and started again, once.

        Fast DDS can hang inside a participant's creation under load (its shared-memory port lock,
        eProsima/Fast-DDS#6117): the process lives, announces nothing, and takes no signal, and
        its neighbours' start would time out naming it missing. Nothing of the run is lost by
        starting it again: it never took part. True: it was started again.
        """
        limit = self.policy.start_hang_s + self.policy.start_hang_per_agent_s * len(child.ids)
        if time.monotonic() - child.started_at < limit:
            return False
        if child.built(self.run_dir):
            child.up = True
            return False
        if child.start_retries >= 1:
            return False
        child.start_retries += 1
        self.shout(f"spawn: {child.label} was not up {limit:g} s after it started (its middleware hung while "
                   f"starting?); killed, and started again")
        child.proc.kill()
        child.proc.wait(5)
        self._start(child)
        return True

    def _check_agent(self, child: Child) -> bool:
        """Watch one agent process; True while it runs."""
        rc = child.poll()
        if rc is None and not child.up and self._hung_starting(child):
            return True
        if rc is None and child.finished_but_stuck(self.run_dir, self.policy.teardown_grace_s):
            self.shout(f"spawn: {child.label} finished but its middleware teardown hangs; killed it")
            child.proc.kill()
            child.proc.wait(5)
            child.reaped = True   # its results are written: not a failure
            return False
        if rc is None:
            return True
        return self._agents_ended(child, rc)

    def _check_plant(self, child: Child) -> None:
        rc = child.poll()
        if rc is None:
            return
        if rc == 0:
            child.ended = True
        else:
            self.failure = self.culprit(child, how_it_ended(rc))

    def step(self) -> bool:
        """One look at every child; True while the run goes on (``failure`` says why not, if so)."""
        for child in self._role("recorder", "monitor", "foxglove"):
            rc = child.poll()
            if not child.ended and rc is not None:
                self._side_child_ended(child, rc)
        for child in self._role("plant"):
            if not child.ended and not self.failure:
                self._check_plant(child)
        running = False
        for child in self.agents:
            if self.failure:
                break
            if not (child.gone or child.reaped or child.ended):
                running = self._check_agent(child) or running
        if self.failure:
            return False
        if running and time.monotonic() - self.t0 > self.plan.timeout:
            self.failure = f"timeout: the run took longer than {self.plan.timeout:g} s"
            return False
        return running

    def watch(self) -> None:
        """Look at the children every ``poll_s`` until the agents are done or the run fails."""
        while self.step():
            time.sleep(self.policy.poll_s)

    # ending
    def teardown(self) -> None:
        """Stop what still runs: on failure at once, else after the monitor's verdict; the recorder last."""
        agents = [c.proc for c in self._role("agents", "plant")]
        if self.failure:
            stop_processes(agents, self.policy.stop_grace_s)
        monitor = self._role("monitor")
        if monitor and monitor[0].proc is not None and not self.failure:
            try:
                monitor[0].proc.wait(self.policy.monitor_wait_s)
            except subprocess.TimeoutExpired:
                pass
        # SIGTERM: a monitor still importing ends without a KeyboardInterrupt traceback on spawn's stderr
        stop_processes([c.proc for c in self._role("monitor", "foxglove")], self.policy.stop_grace_s, signal.SIGTERM)
        stop_processes(agents, self.policy.stop_grace_s)
        for rec in self._role("recorder"):
            ended_before = rec.poll() is not None
            stop_processes([rec.proc], self.policy.recorder_grace_s)
            if not ended_before:
                self.recorder_closed(rec, rec.poll())

    def recorder_ended(self, rec: Child, rc: int) -> None:
        """The recorder ended before the run did: whatever ended it, a bag with a hole is no record of the run."""
        what = f"died ({how_it_ended(rc)})" if rc != 0 else "stopped before the run ended (exit code 0)"
        self.failure = self._recorder_failure(what, rec)

    def recorder_closed(self, rec: Child, rc: int | None) -> None:
        """The recorder, stopped at the run's end: the bag closed, a full disk left it incomplete, or it failed."""
        if rc == BAG_INCOMPLETE:    # a full disk ended the bag, not the run
            self.bag_incomplete = _error_line(rec) or BAG_FULL
            self.shout(f"spawn: bag: {self.plan.bag} is incomplete: {self.bag_incomplete} "
                       f"({' '.join(rec.tail(1))})")
        elif rc not in (0, None) and not self.failure:
            self.failure = self._recorder_failure(f"could not close it ({how_it_ended(rc)})", rec)
        elif rc == 0:
            self.log(f"spawn: bag: {self.plan.bag} ({' '.join(rec.tail(1))})")

    def _recorder_failure(self, what: str, rec: Child) -> str:
        last = _error_line(rec)
        return f"the recorder of bag {self.plan.bag} {what}" + (f": {last}" if last else "")

    def _reports(self) -> list[AgentFacts]:
        """The failed agents' facts, once one names a culprit (or after ``culprit_wait_s``)."""
        agent_ids = _unique_sorted(i for c in self.agents for i in c.ids)
        deadline = time.monotonic() + self.policy.culprit_wait_s
        reports: list[AgentFacts] = []
        while time.monotonic() < deadline:
            reports = [f for i in agent_ids if (f := AgentFacts.read(self.run_dir, i)) and f.failure]
            if any(f.culprit is not None for f in reports):
                break
            time.sleep(0.1)
        return reports

    def culprit(self, first: Child, how: str) -> str:
        """The failure headline (spawn's and the launch's): the agent at fault and why, not the one that noticed first.

        An agent that failed names its culprit in its facts file; a process killed by a
        signal is its own culprit. Waits a moment for the others' facts to be written.
        """
        killed = [c for c in self.children if c.role in ("agents", "plant") and (c.poll() or 0) < 0 and not c.gone]
        if killed:
            return f"{killed[0].label} died ({how_it_ended(killed[0].poll())})" + _tail(killed[0])
        reports = self._reports()
        blamed = [f for f in reports if f.culprit is not None]
        if blamed:
            culprit, _ = Counter(f.culprit for f in blamed).most_common(1)[0]
            headline = next(f.failure for f in blamed if f.culprit == culprit)
            owner = next((c for c in self.agents if culprit in c.ids), first)
            return headline + reported_by(culprit, [f.agent for f in blamed if f.culprit == culprit]) + _tail(owner)
        if reports:
            return f"agent {reports[0].agent}: {reports[0].failure}" + _tail(first)
        return f"{first.label} died ({how})" + _tail(first)

    def _merge(self, parts: list[Path], gone: set[int]) -> tuple[Path, int]:
        """The parts merged into the record (or the run directory's ``run.csv``): where, and its rows."""
        plan = self.plan
        record = plan.record or (self.run_dir / "run.csv")   # the summary reads the parts; this is for failures
        y_star = {i: y for i, y in zip(plan.scenario.ids, plan.scenario.optimum.y_star) if i in plan.ids}
        try:
            rows = merge_records(parts, record, y_star, [i for i in plan.ids if i not in gone]) \
                if parts or plan.record else 0     # a --record is written even if no agent wrote a row
        except OSError as exc:
            kept = f"the agents' parts are kept in {self.run_dir}"
            raise RunFailed(f"{record}: {exc.strerror or exc}; {kept}" +
                            (f" (and {self.failure})" if self.failure else ""), self.run_dir, None, 0) from None
        return record, rows

    def collect(self, wall: float, interrupted: str | None) -> Outcome:
        """Merge the parts into the record, then the summary or :class:`RunFailed` with what was kept."""
        plan = self.plan
        parts = sorted(self.run_dir.glob("agent_*.csv"))
        gone = {i for c in self.agents if c.gone for i in c.ids}
        record, rows = self._merge(parts, gone)
        if interrupted and not self.failure:
            self.failure = stop_reason(interrupted)
        if self.failure:
            raise RunFailed(self.failure, self.run_dir, record if plan.record else None, rows,
                            interrupted=interrupted is not None)
        facts = [f for i in plan.ids if i not in gone and (f := AgentFacts.read(self.run_dir, i)) is not None]
        bag = BagState(str(plan.bag), self.bag_incomplete) if plan.bag else None
        summary = summarize(plan, gone, final_rows(parts), facts, wall, bag)
        return Outcome(summary, record if parts else None, self.run_dir, rows)

    def run(self) -> Outcome:
        """Run the plan to its end; raises :class:`RunFailed` (reason, logs, record) if it cannot."""
        prepare(self.plan)      # the private run directory, and the run's fresh key in it
        with SignalGuard() as guard:
            # the files a killed child may leave, if its middleware uses shared memory at all
            shm_before = shm_files() if may_use_shared_memory(self.env) else None
            try:
                self.start()
                self.watch()
            except Interrupted as exc:
                self.failure = stop_reason(str(exc))
            finally:
                guard.disarm()
                self.teardown()
            wall = time.monotonic() - self.t0
            if shm_before is not None:
                clean_shared_memory(shm_before)
            return self.collect(wall, guard.first)


def _error_line(c: Child) -> str:
    """The last ``error:`` line of a child's log (the recorder's own account), else its last line."""
    lines = c.tail(20)
    errors = [line for line in lines if line.startswith("error: ")]
    return (errors or lines or [""])[-1]


def _tail(c: Child) -> str:
    tail = "\n".join("    " + line for line in c.tail())
    return f"; last log lines of {c.label}:\n{tail}" if tail else ""
