"""What ``launch/network.launch.py`` starts and when it ends, computed without ``launch`` (not on PyPI).

The launch file builds the same :class:`~.plan.NetworkPlan` as ``passcoord spawn`` (from its
launch arguments instead of flags), turns each :class:`NodeSpec` into a ``launch_ros`` Node,
and asks a :class:`LaunchEnd` at every process exit whether the launch ends now:

- every agent process and the monitor have exited cleanly: the launch ends, its last line the
  verdict (computed from the agents' facts and records, as spawn's summary);
- any process fails (an exit code other than 0, a signal): the launch ends at once, its last line
  that failure (the culprit from the agents' facts where they name one).

Keeping this here lets it be tested where ``launch_ros`` does not import.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from .core.errors import PasscoordError, UsageError
from .core.scenario import load_scenario
from .facts import AgentFacts
from .plan import NetworkPlan, RunOptions, network_plan

#: The launch arguments, their defaults and meaning (``ros2 launch ... --show-args`` prints them).
LAUNCH_ARGUMENTS = {
    "scenario": ("", "the scenario file (required)"),
    "mode": ("lockstep", "lockstep or realtime"),
    "t_final": ("0.0", "horizon in simulated seconds (0: the scenario's)"),
    "speed": ("1.0", "realtime: simulated seconds per wall second"),
    "agents_per_process": ("0", "agents that share one process (0: chosen as passcoord spawn does)"),
    "run_id": ("-1", "the run's identity (-1: a fresh random one)"),
    "monitor": ("true", "start the monitor"),
    "telemetry_every": ("0", "telemetry every N steps (0: about 20 per simulated second)"),
    "auth_key": ("''", "the run's key file signing every message ('': a fresh random key for this run)"),
    "insecure": ("false", "run without a key: nothing is signed (anyone in the domain can forge messages)"),
    "bag": ("''", "record every topic as a rosbag2 (MCAP) in this new directory ('': none)"),
}

#: The launch argument each node parameter comes from (for the one-line refusals).
LAUNCH_FLAGS = {name: f"launch argument {arg}" for name, arg in (
    ("t_final", "t_final"), ("speed", "speed"), ("mode", "mode"), ("run_id", "run_id"),
    ("telemetry_every", "telemetry_every"), ("auth_key_file", "auth_key"), ("bag", "bag"))}


@dataclass(frozen=True)
class NodeSpec:
    """A ``launch_ros.actions.Node`` as plain data: executable, parameters, how messages name it."""

    executable: str                      # agent_node, monitor_node, plant_node, bag_node
    parameters: dict = field(default_factory=dict)
    label: str = ""
    role: str = "agents"


def _number(args: Mapping[str, str], name: str, kind):
    text = str(args.get(name, LAUNCH_ARGUMENTS[name][0])).strip()
    try:
        return kind(text)
    except ValueError:
        raise UsageError(f"{name}:={text}: not {'an integer' if kind is int else 'a number'}") from None


def _text(args: Mapping[str, str], name: str) -> str:
    text = str(args.get(name, LAUNCH_ARGUMENTS[name][0])).strip()
    return "" if text in ("''", '""') else text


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
    monitor = _text(args, "monitor").lower()
    if monitor not in ("true", "false", "1", "0", "yes", "no"):
        raise UsageError(f"monitor:={monitor}: must be true or false")
    every = _number(args, "telemetry_every", int)
    insecure = _text(args, "insecure").lower()
    if insecure not in ("true", "false", "1", "0", "yes", "no"):
        raise UsageError(f"insecure:={insecure}: must be true or false")
    opts = RunOptions(mode=_text(args, "mode"), per_process=per_process or None, speed=_number(args, "speed", float),
                      run_id=run_id if run_id >= 0 else None, monitor=monitor in ("true", "1", "yes"),
                      telemetry_every=every or None, auth_key=_text(args, "auth_key") or None,
                      bag=_text(args, "bag") or None, insecure=insecure in ("true", "1", "yes"))
    if opts.insecure and opts.auth_key:
        raise UsageError("insecure:=true: a run with auth_key:= is signed; give one or the other")
    if opts.auth_key is not None:   # as spawn does: a bad key ends the start here, not in every agent
        from .core.files import read_key
        try:
            read_key(opts.auth_key)
        except UsageError as exc:
            raise UsageError(f"launch argument auth_key: {exc}") from None
    if opts.bag is not None and (opts.bag.exists() or opts.bag.is_symlink()):
        raise UsageError(f"bag:={opts.bag}: exists (a bag is a new directory)")
    return network_plan(scn, opts, probe_domain=False, flags=LAUNCH_FLAGS)


def node_specs(plan: NetworkPlan) -> list[NodeSpec]:
    """The plan's processes as launch specs, in start order."""
    return [NodeSpec(n.executable, n.parameters, n.label, n.role) for n in plan.nodes]


def network_nodes(scenario: str, mode: str = "lockstep", t_final: float = 0.0, speed: float = 1.0,
                  agents_per_process: int = 0, run_id: int = -1, monitor: bool = True) -> list[NodeSpec]:
    """The launch's processes for these arguments (see :func:`launch_plan`)."""
    return node_specs(launch_plan({"scenario": scenario, "mode": mode, "t_final": str(t_final),
                                   "speed": str(speed), "agents_per_process": str(agents_per_process),
                                   "run_id": str(run_id), "monitor": str(monitor).lower()}))


#: After the agents have ended, the monitor's time to say its verdict before the launch ends anyway.
MONITOR_GRACE_S = 3.0


class LaunchEnd:
    """The launch's shutdown rules: given each process exit, whether the launch ends, and its last line.

    :meth:`exited` returns what the launch file does, in order: ``("shutdown", reason)`` once the
    agents and the monitor have ended or anything failed; ``("shutdown_in", seconds)`` when the
    agents have ended and the monitor still runs (it may have missed their end); ``("say", line)``
    (the verdict or the failure) when the last process is gone, so that line is the launch's last.
    """

    def __init__(self, plan: NetworkPlan) -> None:
        self.plan = plan
        self.agents = {n.label for n in plan.nodes if n.role == "agents"}
        self.monitor = {n.label for n in plan.nodes if n.role == "monitor"}
        self.alive = {n.label for n in plan.nodes}
        self.failure: str | None = None
        self.ended = False

    def exited(self, label: str, returncode: int) -> list[tuple[str, object]]:
        """A process ended: the launch's actions now (``shutdown``, ``shutdown_in``, ``say``)."""
        self.alive.discard(label)
        was_agent = label in self.agents
        actions: list[tuple[str, object]] = []
        if not self.ended:               # during a shutdown, an exit (SIGINT asked it) is no failure
            if returncode != 0:
                how = f"killed by signal {-returncode}" if returncode < 0 else f"exit code {returncode}"
                self.failure = self._culprit() or f"{label} failed ({how})"
            self.agents.discard(label)
            self.monitor.discard(label)
            if self.failure or not (self.agents or self.monitor):
                self.ended = True
                actions.append(("shutdown", self.failure or "the run ended"))
            elif not self.agents and was_agent:
                actions.append(("shutdown_in", MONITOR_GRACE_S))
        if self.ended and not self.alive:
            actions.append(("say", self.final_line()))
        return actions

    def timer_fired(self) -> list[tuple[str, object]]:
        """The monitor's grace is over: end the launch (the verdict comes from the agents' own facts)."""
        if self.ended:
            return []
        self.ended = True
        return [("shutdown", "the run ended")]

    def interrupted(self) -> None:
        """The launch was stopped from outside (Ctrl-C): no verdict, every exit from here is asked for."""
        if not self.ended:
            self.ended, self.failure = True, "interrupted"

    def _culprit(self) -> str | None:
        reports = [f for i in self.plan.ids if (f := AgentFacts.read(self.plan.run_dir, i)) and f.failure]
        blamed = [f for f in reports if f.culprit is not None] or reports
        return blamed[0].failure if blamed else None

    def final_line(self) -> str:
        """The launch's last line: the verdict, or the failure."""
        if self.failure == "interrupted":
            return f"interrupted; the agents' parts are in {self.plan.run_dir}"
        if self.failure:
            return f"run failed: {self.failure}; logs and parts in {self.plan.run_dir}"
        from .supervisor import final_rows, summarize, verdict_line
        parts = sorted(self.plan.run_dir.glob("agent_*.csv"))
        facts = [f for i in self.plan.ids if (f := AgentFacts.read(self.plan.run_dir, i)) is not None]
        try:
            summary = summarize(self.plan, set(), final_rows(parts), facts, 0.0)
        except (PasscoordError, OSError, ValueError) as exc:
            return f"run ended without a verdict: {exc}; parts in {self.plan.run_dir}"
        shutil.rmtree(self.plan.run_dir, ignore_errors=True)
        return f"{self.plan.scenario.name}: t = {summary['t']:g} s, {summary['steps']} steps: " + \
            verdict_line(summary, self.plan.scenario.tolerance)


def prepare(plan: NetworkPlan) -> Path:
    """Make the run directory the agents write their parts and facts into, and the run's fresh key in it."""
    from .plan import prepare as prepare_run
    prepare_run(plan)
    return plan.run_dir
