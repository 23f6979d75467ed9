"""What ``launch/network.launch.py`` starts and when it ends, computed without ``launch`` (not on PyPI).

The launch file builds the same :class:`~.plan.NetworkPlan` as ``passcoord spawn`` (from its
launch arguments instead of flags), turns each :class:`~.plan.NodePlan` into a ``launch_ros`` Node,
and asks a :class:`LaunchEnd` at every process exit whether the launch ends now. Its rules are
spawn's (the :class:`~.supervisor.Supervisor`'s culprit, record and summary, imported):

- every agent process and the monitor have exited cleanly: the launch ends, its last line the
  verdict (from the agents' records, as spawn's summary), exit 0 converged, 1 not converged;
- an agent or plant process fails (an exit code other than 0, a signal), or the recorder ends
  before the run: the launch ends at once, its last line that failure (the culprit from the
  agents' facts where they name one), exit 3; the monitor and the Foxglove bridge only watch:
  the run goes on without them;
- a stop from outside (SIGINT, SIGTERM, SIGHUP to the launch or its process group): every node
  gets one SIGINT and stops cleanly, the last line says the run was interrupted and where its
  parts are, exit 3.

Whatever the end, the run directory keeps ``summary.json`` (spawn's ``--json`` object plus
``status`` and ``exit_code``; for a failure ``reason``, the steps reached, the record), and the
last line names it with the exit status, for where ``ros2 launch`` cannot carry that status
(its own is 0 or 1): ``...; summary: DIR/summary.json (exit 1)``.

Keeping this here lets it be tested where ``launch_ros`` does not import.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import time
from pathlib import Path
from typing import Mapping

from ..core.errors import EXIT_FAILED, PasscoordError, UsageError
from ..core.scenario import load_scenario
from ..node_params import FOXGLOVE_PORT, PORT_MAX
from .plan import NetworkPlan, NodePlan, RunOptions, check_outputs, forget_key, network_plan
from .run_summary import final_rows
from .supervisor import STOP_SIGNALS, Policy, RunFailed, Supervisor, how_it_ended, stop_reason

#: The launch arguments, their defaults and meaning (``ros2 launch ... --show-args`` prints them).
LAUNCH_ARGUMENTS = {
    "scenario": ("", "the scenario file (required)"),
    "mode": (RunOptions.mode, "lockstep or realtime"),
    "t_final": ("0.0", "horizon in simulated seconds (0: the scenario's)"),
    "speed": (str(RunOptions.speed), "realtime: simulated seconds per wall second"),
    "agents_per_process": ("0", "agents that share one process (0: chosen as passcoord spawn does)"),
    "run_id": ("-1", "the run's identity (-1: a fresh random one)"),
    "monitor": ("true", "start the monitor"),
    "telemetry_every": ("0", "telemetry every N steps (0: about 20 per simulated second)"),
    "auth_key": ("''", "the run's key file signing every message ('': a fresh random key for this run)"),
    "insecure": ("false", "run without a key: nothing is signed (anyone in the domain can forge messages)"),
    "bag": ("''", "record every topic as a rosbag2 (MCAP) in this new directory ('': none)"),
    "record": ("''", "write every agent's every step into this CSV file, as spawn --record ('': none)"),
    "foxglove": ("''", f"serve the run live to Foxglove on this localhost port ('': no bridge; true: {FOXGLOVE_PORT})"),
}

#: The launch argument each node parameter comes from (for the one-line refusals).
LAUNCH_FLAGS = {name: f"launch argument {arg}" for name, arg in (
    ("t_final", "t_final"), ("speed", "speed"), ("mode", "mode"), ("run_id", "run_id"),
    ("telemetry_every", "telemetry_every"), ("auth_key_file", "auth_key"), ("bag", "bag"), ("port", "foxglove"),
    ("insecure", "insecure"), ("record", "record"))}

#: The run's summary in its directory, named in the launch's last line.
SUMMARY_NAME = "summary.json"
#: The signals a launch takes as a stop of the run: spawn's (Ctrl-C, SIGTERM, SIGHUP).
LAUNCH_STOP_SIGNALS = STOP_SIGNALS
_TRUE, _FALSE = ("true", "1", "yes"), ("false", "0", "no")


def _number(args: Mapping[str, str], name: str, kind):
    text = str(args.get(name, LAUNCH_ARGUMENTS[name][0])).strip()
    try:
        return kind(text)
    except ValueError:
        raise UsageError(f"{name}:={text}: not {'an integer' if kind is int else 'a number'}") from None


def _text(args: Mapping[str, str], name: str) -> str:
    text = str(args.get(name, LAUNCH_ARGUMENTS[name][0])).strip()
    return "" if text in ("''", '""') else text


def _flag(args: Mapping[str, str], name: str) -> bool:
    text = _text(args, name).lower()
    if text not in _TRUE + _FALSE:
        raise UsageError(f"{name}:={text}: must be true or false")
    return text in _TRUE


def _foxglove(args: Mapping[str, str]) -> int | None:
    """``foxglove:=`` as spawn's ``--foxglove [PORT]``: '' or false none, true the default port, or a port."""
    text = _text(args, "foxglove").lower()
    if text in ("",) + _FALSE:
        return None
    if text in _TRUE:
        return FOXGLOVE_PORT
    port = _number(args, "foxglove", int)
    if not 1 <= port <= PORT_MAX:
        raise UsageError(f"foxglove:={port}: must be a TCP port in [1, {PORT_MAX}], true or ''")
    return port


def _check_outputs(opts: RunOptions, scn) -> None:
    """The record and the bag can be written, the bridge's port is free: as spawn checks, before anything starts."""
    from .spawn import check_port
    check_outputs(scn, opts.record, opts.bag, LAUNCH_FLAGS)
    if opts.foxglove is not None:
        check_port(opts.foxglove, "launch argument foxglove")


def launch_plan(args: Mapping[str, str]) -> NetworkPlan:
    """The network plan of a launch: the launch arguments (strings) as spawn's options.

    A bad argument raises :class:`UsageError` in one line naming it (``mode:=fast: ...``).
    The domain is the environment's (``ROS_DOMAIN_ID``), as for any launched node.
    """
    scenario = _text(args, "scenario")
    if not scenario:
        raise UsageError("scenario:= is required (scenario:=FILE)")
    t_final = _number(args, "t_final", float)
    if not 0 <= t_final < float("inf"):
        raise UsageError(f"t_final:={t_final:g}: must be a finite number >= 0")
    scn = load_scenario(scenario)            # validated here: a bad file stops the launch with its one line
    scn = scn.with_t_final(t_final if t_final > 0 else None)
    run_id = _number(args, "run_id", int)
    per_process = _number(args, "agents_per_process", int)
    if per_process < 0:
        raise UsageError(f"agents_per_process:={per_process}: must be >= 0")
    every = _number(args, "telemetry_every", int)
    record = _text(args, "record")
    opts = RunOptions(mode=_text(args, "mode"), per_process=per_process or None, speed=_number(args, "speed", float),
                      run_id=run_id if run_id >= 0 else None, monitor=_flag(args, "monitor"),
                      telemetry_every=every or None, auth_key=_text(args, "auth_key") or None,
                      bag=_text(args, "bag") or None, insecure=_flag(args, "insecure"),
                      record=Path(record).absolute() if record else None, foxglove=_foxglove(args))
    _check_outputs(opts, scn)
    return network_plan(scn, opts, probe_domain=False, flags=LAUNCH_FLAGS)


def network_nodes(scenario: str, mode: str = "lockstep", t_final: float = 0.0, speed: float = 1.0,
                  agents_per_process: int = 0, run_id: int = -1, monitor: bool = True) -> tuple[NodePlan, ...]:
    """The launch's processes for these arguments (see :func:`launch_plan`)."""
    return launch_plan({"scenario": scenario, "mode": mode, "t_final": str(t_final), "speed": str(speed),
                        "agents_per_process": str(agents_per_process), "run_id": str(run_id),
                        "monitor": str(monitor).lower()}).nodes


#: After the agents have ended, the monitor's time to say its verdict before the launch ends anyway.
MONITOR_GRACE_S = 3.0


class _Exited:
    """A launched process that has ended, as the supervisor's rules read one (``poll()``: its status)."""

    def __init__(self, returncode: int) -> None:
        self.returncode = returncode

    def poll(self) -> int:
        """Its exit status (negative: the signal that ended it)."""
        return self.returncode


def signal_name(signum: int) -> str:
    """``SIGTERM`` for 15."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class LaunchEnd:
    """The launch's end: given each process exit, whether the launch ends, its last line and its exit status.

    :meth:`exited` returns what the launch file does, in order: ``("shutdown", reason)`` once the
    agents and the monitor have ended or anything failed; ``("shutdown_in", seconds)`` when the
    agents have ended and the monitor still runs (it may have missed their end); ``("log", line)``
    for a watcher that died (the run goes on); and, when the last process is gone, ``("say",
    line)`` (verdict, failure or interruption, naming the summary file) then ``("exit", code)``
    (0 converged, 1 not converged, 3 failed or interrupted). ``policy`` is spawn's (the wait for
    the culprit's facts).
    """

    def __init__(self, plan: NetworkPlan, policy: Policy = Policy()) -> None:
        self.plan = plan
        self.supervisor = Supervisor(plan, policy, log=lambda *a: None, shout=lambda *a: None)
        self.children = {c.label: c for c in self.supervisor.children}
        self.agents = {n.label for n in plan.nodes if n.role == "agents"}
        self.watchers = {n.label for n in plan.nodes if n.role == "monitor"}
        self.alive = {n.label for n in plan.nodes}
        self.interruption: str | None = None
        self.ended = False
        self.code: int | None = None
        self.started = time.monotonic()
        self._last: list[tuple[str, object]] | None = None

    @property
    def failure(self) -> str | None:
        """Why the run failed (spawn's wording), or None."""
        return self.supervisor.failure

    @property
    def summary_path(self) -> Path:
        """Where the run's summary is written when the launch ends."""
        return self.plan.run_dir / SUMMARY_NAME

    def exited(self, label: str, returncode: int) -> list[tuple[str, object]]:
        """A process ended: the launch's actions now (``shutdown``, ``shutdown_in``, ``log``, ``say``, ``exit``)."""
        child = self.children[label]
        child.proc = _Exited(returncode)
        self.alive.discard(label)
        actions: list[tuple[str, object]] = []
        if not self.ended:               # during a shutdown, an exit (the SIGINT asked it) is no failure
            was_agent = label in self.agents
            actions += self._judge(child, returncode)
            self.agents.discard(label)
            self.watchers.discard(label)
            if self.failure or not (self.agents or self.watchers):
                self.ended = True
                actions.append(("shutdown", self.failure or "the run ended"))
            elif not self.agents and was_agent:
                actions.append(("shutdown_in", MONITOR_GRACE_S))
        elif child.role == "recorder":
            self.supervisor.recorder_closed(child, returncode)
        return actions + self._end_if_gone()

    def _judge(self, child, returncode: int) -> list[tuple[str, object]]:
        """Spawn's rules for a process that ended before the run did."""
        sup = self.supervisor
        if child.role == "recorder":
            sup.recorder_ended(child, returncode)
        elif returncode != 0 and child.role in ("agents", "plant"):
            sup.failure = sup.culprit(child, how_it_ended(returncode))
        elif returncode != 0:              # the monitor, the bridge: they only watch
            return [("log", f"launch: the {child.label} died ({how_it_ended(returncode)}); the run goes on "
                     "without it (the verdict comes from the agents' records)")]
        return []

    def launched(self, label: str, will_start: bool) -> list[tuple[str, object]]:
        """A node's action ran: its process starts, or never will (the launch was already shutting down)."""
        if will_start:
            return []
        self.alive.discard(label)
        return self._end_if_gone()

    def timer_fired(self) -> list[tuple[str, object]]:
        """The monitor's grace is over: end the launch (the verdict comes from the agents' own facts)."""
        if self.ended:
            return []
        self.ended = True
        return [("shutdown", "the run ended")]

    def interrupted(self, how: str = "SIGINT") -> list[tuple[str, object]]:
        """The launch was stopped from outside (``SIGINT``, ``SIGTERM``, ``SIGHUP`` or a reason): no verdict.

        Every exit from here on is one the stop asked for. The last line comes when the last
        process has gone (at once if none runs).
        """
        if not self.ended:
            self.ended, self.interruption = True, how
            if not self.failure:       # what ends the run from here on is no failure of its own
                self.supervisor.failure = stop_reason(how)
        return self._end_if_gone()

    def _end_if_gone(self) -> list[tuple[str, object]]:
        if self.ended and not self.alive and self._last is None:
            line, code = self._finish()
            self._last = [("say", line), ("exit", code)]
            return list(self._last)
        return []

    def final_line(self) -> str:
        """The launch's last line (once every process has gone): verdict, failure or interruption."""
        if self._last is None:
            self._last = [("say", self._finish()[0]), ("exit", self.code)]
        return str(self._last[0][1])

    def _finish(self) -> tuple[str, int]:
        """Collect the run as spawn does, write the summary, and the last line with its exit status."""
        sup = self.supervisor
        wall = time.monotonic() - self.started
        try:
            outcome = sup.collect(wall, self.interruption)
        except RunFailed as exc:
            return self._failed(exc)
        except (PasscoordError, OSError, ValueError) as exc:
            return self._written({"status": "failed", "reason": f"the run ended without a verdict: {exc}"},
                                 EXIT_FAILED, f"run ended without a verdict: {exc}; parts in {self.plan.run_dir}")
        summary = outcome.summary
        facts = dict(summary.to_dict(), status=summary.status,
                     record=str(self.plan.record) if self.plan.record else None)
        line = (f"{self.plan.scenario.name}: t = {summary.t:g} s, {summary.steps} steps: "
                + summary.verdict(self.plan.scenario.tolerance))
        out = self._written(facts, summary.exit_code, line)
        self._clean_up()
        return out

    def _failed(self, exc: RunFailed) -> tuple[str, int]:
        """The summary and last line of a run that failed or was stopped."""
        rows = final_rows(sorted(self.plan.run_dir.glob("agent_*.csv")))
        steps = min(r.step for r in rows.values()) if rows and set(rows) >= set(self.plan.ids) else None
        forget_key(self.plan)     # as spawn: the logs and parts stay for the user, the run's key goes with it
        facts = {"status": "interrupted" if self.interruption else "failed", "reason": exc.reason,
                 "steps": steps, "record": str(exc.record) if exc.record else None, "rows": exc.rows}
        where = self.plan.run_dir
        if self.interruption:
            reached = f"; every agent reached step {steps}" if steps is not None else ""
            started = any(c.proc is not None for c in self.children.values())
            line = (f"interrupted by {self.interruption}{reached}; the agents' parts are in {where}" if started
                    else f"interrupted by {self.interruption} before the nodes started")
        else:
            line = f"run failed: {exc.reason}; logs and parts in {where}"
        if exc.record is not None:
            line += f"; record of the steps every agent reached: {exc.record} ({exc.rows} rows)"
        return self._written(facts, EXIT_FAILED, line)

    def _written(self, facts: dict, code: int, line: str) -> tuple[str, int]:
        """Write ``summary.json`` (strict JSON, whole or not at all) and name it in the line."""
        from ..core.simulate import strict
        plan = self.plan
        self.code = code
        body = {"status": facts["status"], "exit_code": code, "scenario": plan.scenario.name, "ids": list(plan.ids),
                "mode": plan.mode, "run_id": plan.run_id, **facts, "run_dir": str(plan.run_dir)}
        try:
            plan.run_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
            tmp = self.summary_path.with_suffix(".json.tmp")
            tmp.write_text(json.dumps(strict(body), allow_nan=False) + "\n")   # one line, as spawn --json
            tmp.replace(self.summary_path)
        except OSError as exc:
            return f"{line}; the summary could not be written ({exc.strerror or exc}) (exit {code})", code
        return f"{line}; summary: {self.summary_path} (exit {code})", code

    def _clean_up(self) -> None:
        """A run that ended: its directory keeps only the summary (parts, facts, logs and the fresh key go)."""
        for entry in self.plan.run_dir.iterdir():
            if entry.name == SUMMARY_NAME or (self.plan.record and entry == self.plan.record):
                continue
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)


def live_children(pid: int | None = None) -> list[int] | None:
    """The processes still running whose parent is ``pid`` (this one); None where /proc cannot say.

    The launch carries its exit status only when nothing else it started still runs (a
    launch that includes this one may have processes of its own).
    """
    parent = os.getpid() if pid is None else pid
    found = []
    try:
        entries = list(Path("/proc").iterdir())
    except OSError:
        return None
    for entry in entries:
        if not entry.name.isdigit():
            continue
        try:
            state, ppid = (entry / "stat").read_text().rsplit(")", 1)[1].split()[:2]
        except (OSError, ValueError):
            continue
        if int(ppid) == parent and state != "Z":
            found.append(int(entry.name))
    return found
