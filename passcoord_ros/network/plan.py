"""The network plan: one typed, immutable description of a run, built once from the scenario and options.

``passcoord spawn`` executes it (:mod:`.supervisor` starts each :class:`NodePlan`'s
command line); ``launch/network.launch.py`` turns the same plan into ``launch_ros``
actions (:mod:`.launch_plan`). Both read the processes, the nodes in each with their
parameters, the plant nodes of simulated ``type: topic`` plants, the recorder, the key,
the grouping, the domain, the run id and the monitor's settings from here, so they
cannot plan the network differently. ROS-free: building a plan starts nothing.

Examples
--------
>>> from passcoord_ros import load_scenario
>>> plan = network_plan(load_scenario("config/inventory.yaml"), RunOptions(domain_id=7))
>>> [n.label for n in plan.nodes]
['monitor', 'agent 1', 'agent 2', 'agent 3', 'agent 4']
"""
from __future__ import annotations

import contextlib
import math
import os
import random
import secrets
import socket
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

from .. import node_params
from ..node_params import DOMAIN_RANGE, ON_DEATH, PORT_MAX
from ..agent.bundle import flat_layout
from ..core.errors import UsageError
from ..core.scenario import Scenario
from ..protocol import RUN_ID_LIMIT, scenario_run_id

#: LOCALHOST discovery finds about 32 processes per host; keep below, monitor included.
MAX_PROCESSES = 30
#: Without --record, each agent's own part (read for the summary and a failure's last step) holds
#: about this many rows, and the network about SUMMARY_ROWS in all: a row costs about 8 us of the
#: step, so short runs must not write every step, nor a thousand agents a thousand rows each.
SUMMARY_ROWS_PER_AGENT = 1000
SUMMARY_ROWS = 250_000
#: Up to this many agents per core, one process each (the default); more only add DDS and
#: scheduling cost, and larger networks get one process per core.
PROCESSES_PER_CORE = 4
#: Realtime ``on_death: drop``: a neighbour silent this long is dropped (agents and monitor).
DROP_AFTER_S = 2.0


@dataclass(frozen=True)
class SpawnFlag:
    """One of ``passcoord spawn``'s flags and what it sets.

    ``option`` is the :class:`RunOptions` field the flag fills; for ``extra_params`` and
    ``plant_params``, the flag's value is an agent's or a simulated plant's node parameter
    ``param``. ``param`` is also the node parameter a refusal names the flag by (``--speed``
    for ``speed``). A ``--no-X`` flag, given, sets its option or parameter False.
    """

    flag: str
    option: str | None = None
    param: str | None = None

    @property
    def name(self) -> str:
        """What the flag sets: its node parameter where it goes to a node's own, else its option."""
        return self.param if self.option in (None, "extra_params", "plant_params") else self.option

    @property
    def dest(self) -> str:
        """The attribute argparse gives the flag's value (``--inject-loss``: ``inject_loss``)."""
        return self.flag[2:].replace("-", "_")

    @property
    def negated(self) -> bool:
        """A ``--no-X`` flag: given, it sets its option or parameter False."""
        return self.flag.startswith("--no-")


#: ``passcoord spawn``'s flags, each with what it sets: the one definition. The CLI declares spawn's
#: flags by these names (``cli.spawn_arguments``), spawn turns them into options by it
#: (``spawn.options_from_args``), and every refusal names its flag by it (:data:`SPAWN_FLAGS`).
SPAWN_ARGUMENTS = (
    SpawnFlag("--t-final", param="t_final"),           # the scenario's horizon, set where it is read
    SpawnFlag("--record", "record"),
    SpawnFlag("--json", "quiet"),
    SpawnFlag("--mode", "mode", "mode"),
    SpawnFlag("--agents-per-process", "per_process"),
    SpawnFlag("--no-bundles", "bundles"),
    SpawnFlag("--domain-id", "domain_id"),
    SpawnFlag("--speed", "speed", "speed"),
    SpawnFlag("--timeout", "timeout"),
    SpawnFlag("--on-death", "on_death"),
    SpawnFlag("--auth-key", "auth_key", "auth_key_file"),
    SpawnFlag("--insecure", "insecure"),
    SpawnFlag("--telemetry-every", "telemetry_every", "telemetry_every"),
    SpawnFlag("--agents", "only"),
    SpawnFlag("--run-id", "run_id", "run_id"),
    SpawnFlag("--no-monitor", "monitor"),
    SpawnFlag("--monitor-elsewhere", "monitor_elsewhere"),
    SpawnFlag("--foxglove", "foxglove", "port"),
    SpawnFlag("--bag", "bag", "bag"),
    # the agents' own parameters, in their command lines' order
    SpawnFlag("--inject-loss", "extra_params", "drop_probability"),
    SpawnFlag("--inject-delay", "extra_params", "delay_s"),
    SpawnFlag("--no-batch", "extra_params", "batch"),
    SpawnFlag("--start-timeout", "extra_params", "start_timeout"),
    SpawnFlag("--delay-steps", "extra_params", "neighbour_delay_steps"),
    SpawnFlag("--priority", "extra_params", "priority"),
    # the simulated plants' own
    SpawnFlag("--inject-plant-nan", "plant_params", "nan_every"),
    SpawnFlag("--inject-plant-noise", "plant_params", "noise"),
)
#: Each of :data:`SPAWN_ARGUMENTS` by what it sets (``SPAWN_FLAG["drop_probability"].flag``: ``--inject-loss``).
SPAWN_FLAG = {f.name: f for f in SPAWN_ARGUMENTS}
#: The flag of each run option and node parameter spawn sets from one (for the one-line refusals).
SPAWN_FLAGS = {name: f.flag for f in SPAWN_ARGUMENTS for name in (f.option, f.param)
               if name and name not in ("extra_params", "plant_params")}


def _frozen(value: Any) -> Any:
    """Lists become tuples, so every parameter value of a plan is hashable and immutable."""
    if isinstance(value, (list, tuple)):
        return tuple(_frozen(v) for v in value)
    if isinstance(value, Path):
        return str(value)
    return value


def _thawed(value: Any) -> Any:
    return [_thawed(v) for v in value] if isinstance(value, tuple) else value


def ros_value(value: Any) -> str:
    """A parameter value as ``-p name:=VALUE`` writes it (YAML, as rclpy reads it)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(ros_value(v) for v in value) + "]"
    if isinstance(value, float):
        text = repr(value)
        if not math.isfinite(value):
            return {"inf": ".inf", "-inf": "-.inf"}.get(text, ".nan")
        mantissa, e, exponent = text.partition("e")
        return text if "." in mantissa or not e else f"{mantissa}.0e{exponent}"   # 1e-05 is a string in YAML
    return str(value)


@dataclass(frozen=True)
class NodePlan:
    """One process of the run: which executable, for which agents, with which parameters."""

    role: str                                  # agents, plant, monitor, recorder, foxglove
    executable: str                            # the module under passcoord_ros, e.g. agent_node
    params: tuple[tuple[str, Any], ...]        # in command-line order; lists as tuples
    ids: tuple[int, ...] = ()

    @property
    def parameters(self) -> dict[str, Any]:
        """The parameters as a dict (lists as lists), as a launch file or a params file gives them."""
        return {k: _thawed(v) for k, v in self.params}

    @property
    def label(self) -> str:
        """How messages name this process: ``agent 3``, ``agent 1, 2``, ``plant of agent 2``, ``monitor``."""
        if self.role == "agents":
            return ("agent " if len(self.ids) == 1 else "agents ") + ", ".join(map(str, self.ids))
        if self.role == "plant":
            return f"plant of agent {self.ids[0]}"
        return {"foxglove": "Foxglove bridge"}.get(self.role, self.role)

    @property
    def log_name(self) -> str:
        """The file name of the process's log in the run directory."""
        if self.role == "agents":
            return f"agents_{self.ids[0]}.log"
        if self.role == "plant":
            return f"plant_{self.ids[0]}.log"
        return {"recorder": "bag.log"}.get(self.role, f"{self.role}.log")

    def ros_args(self) -> list[str]:
        """``--ros-args -p name:=value ...``."""
        out = ["--ros-args"]
        for name, value in self.params:
            out += ["-p", f"{name}:={ros_value(value)}"]
        return out

    def command(self, python: str = sys.executable) -> list[str]:
        """The command line that starts this process."""
        return [python, "-m", f"passcoord_ros.nodes.{self.executable}"] + self.ros_args()


@dataclass(frozen=True)
class MonitorSettings:
    """What the monitor is told: whether it exits at the verdict, prints progress, drops the silent."""

    exit_when_done: bool = True
    progress: bool = True
    drop_after: float = 0.0


def _pairs(value: Mapping[str, Any] | tuple | None) -> tuple[tuple[str, Any], ...]:
    items = value.items() if isinstance(value, Mapping) else (value or ())
    return tuple((str(k), _frozen(v)) for k, v in items)


@dataclass(frozen=True)
class RunOptions:
    """Everything about a run that is not in the scenario: ``passcoord spawn``'s flags, as data.

    Parameters
    ----------
    mode : str
        ``lockstep`` (deterministic) or ``realtime`` (a wall-clock step grid).
    per_process : int, optional
        Agents per process (default: chosen from the size, see :func:`choose_groups`).
    domain_id : int, optional
        The ROS domain (default: ``ROS_DOMAIN_ID``, else a free one on this host).
    record, bag : Path, optional
        The merged CSV record; a rosbag2 directory recording every topic.
    speed : float
        Realtime: simulated seconds per wall second.
    timeout : float, optional
        Wall-clock limit of the run (default: generous, from the horizon).
    on_death : str
        Realtime: ``stop``, ``restart`` or ``drop`` an agent that dies.
    auth_key : Path, optional
        The run's key file, shared by every part of a run split across hosts (default: a fresh
        random key written into the run's directory, mode 0600).
    insecure : bool
        Run without a key: nothing is signed (an outsider in the domain can forge messages;
        takeovers are flagged, see the README's security section).
    extra_params, plant_params : mapping
        More agent parameters, test-only plant parameters.
    only : tuple of int, optional
        Run just these agents here (the rest on other hosts).
    monitor : bool
        Start the run's monitor here.
    monitor_elsewhere : bool
        A part of a split run (``only``) whose monitor runs in another part: no monitor here, and
        the agents start once that monitor reads their telemetry, so its verdict has their final
        samples (without it, a short run can end before the monitor discovers them).
    foxglove : int, optional
        Serve the run's topics on this localhost port (Foxglove WebSocket).
    bundles : bool
        Lockstep, agents grouped into several processes: each process sends its neighbouring
        processes one bundle per step instead of a message per cut edge (``bundle_layout``).
    """

    mode: str = "lockstep"
    per_process: int | None = None
    domain_id: int | None = None
    record: Path | None = None
    speed: float = 1.0
    timeout: float | None = None
    on_death: str = "stop"
    auth_key: Path | None = None
    telemetry_every: int | None = None
    extra_params: tuple[tuple[str, Any], ...] = ()
    keep_dir: bool = False
    quiet: bool = False
    only: tuple[int, ...] | None = None
    monitor: bool = True
    monitor_elsewhere: bool = False
    bag: Path | None = None
    plant_params: tuple[tuple[str, Any], ...] = ()
    run_id: int | None = None
    foxglove: int | None = None
    insecure: bool = False
    bundles: bool = True

    def __post_init__(self) -> None:
        """Mappings become tuples of pairs, paths become Paths: the options are immutable."""
        object.__setattr__(self, "extra_params", _pairs(self.extra_params))
        object.__setattr__(self, "plant_params", _pairs(self.plant_params))
        for name in ("record", "auth_key", "bag"):
            value = getattr(self, name)
            if value is not None and not isinstance(value, Path):
                object.__setattr__(self, name, Path(value))
        if self.only is not None:
            object.__setattr__(self, "only", tuple(self.only))


@dataclass(frozen=True)
class NetworkPlan:
    """A run, planned: its processes in start order and what the supervisor needs to run them.

    Built by :func:`network_plan`; executed by :func:`passcoord_ros.spawn_network` or a launch file.
    """

    scenario: Scenario = field(compare=False, repr=False)
    scenario_path: Path
    mode: str
    run_id: int
    domain: int
    domain_source: str
    run_dir: Path
    groups: tuple[tuple[int, ...], ...]
    nodes: tuple[NodePlan, ...]
    monitor: MonitorSettings | None
    timeout: float
    on_death: str = "stop"
    key: Path | None = None
    record: Path | None = None
    bag: Path | None = None
    only: tuple[int, ...] | None = None
    quiet: bool = False
    keep_dir: bool = False
    foxglove: int | None = None
    asked_per_process: int | None = None
    fresh_key: bool = False      # the key is drawn for this run: :func:`prepare` writes it

    @property
    def ids(self) -> tuple[int, ...]:
        """The agents run here, in scenario order."""
        members = {i for g in self.groups for i in g}     # a set: 1024 agents in one group, N x N otherwise
        return tuple(i for i in self.scenario.ids if i in members)

    def role(self, role: str) -> tuple[NodePlan, ...]:
        """Select the processes of one role: ``agents``, ``plant``, ``monitor``, ``recorder`` or ``foxglove``."""
        return tuple(n for n in self.nodes if n.role == role)

    @property
    def agent_processes(self) -> tuple[NodePlan, ...]:
        """The agent processes."""
        return self.role("agents")

    def node(self, role: str) -> NodePlan | None:
        """The one process of ``role`` (monitor, recorder, foxglove), or None."""
        found = self.role(role)
        return found[0] if found else None

    @property
    def per_process(self) -> int:
        """The most agents in one process."""
        return max((len(g) for g in self.groups), default=1)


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


def check_domain(value: int, where: str) -> int:
    """``value`` if it is a ROS domain id (:data:`~.node_params.DOMAIN_RANGE`); else one line naming ``where``."""
    low, high = DOMAIN_RANGE
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise UsageError(f"{where}: must be an integer in [{low}, {high}] (got {value!r})")
    return value


def choose_domain(requested: int | None, environ=os.environ, probe: bool = True) -> tuple[int, str]:
    """The run's ROS domain and where it came from: the flag, ROS_DOMAIN_ID, or a free one.

    ``probe`` False (a launch file): without flag or variable, the middleware's default, 0.
    """
    if requested is not None:
        flag = SPAWN_FLAGS["domain_id"]
        return check_domain(requested, flag), flag
    text = environ.get("ROS_DOMAIN_ID", "").strip()
    if text:
        low, high = DOMAIN_RANGE
        if not text.isdigit() or not low <= int(text) <= high:
            raise UsageError(f"ROS_DOMAIN_ID: must be an integer in [{low}, {high}] (got {text!r})")
        return int(text), "ROS_DOMAIN_ID"
    if not probe:
        return 0, "the default"
    candidates = list(range(1, 102))
    random.shuffle(candidates)
    for d in candidates:
        if not domain_in_use(d):
            return d, "free on this host"
    raise UsageError(f"no free ROS domain in 1..101 on this host: give {SPAWN_FLAGS['domain_id']} or ROS_DOMAIN_ID")


def default_timeout(scn: Scenario, mode: str, speed: float) -> float:
    """A generous wall-clock limit of a run: twice its realtime length, or the lockstep step count's."""
    if mode == "realtime":
        return 60.0 + 2.0 * scn.t_final / speed
    return 120.0 + 0.02 * scn.steps * max(1.0, len(scn.ids) / 4)


def _schema(executable: str) -> tuple | None:
    return {"agent_node": node_params.AGENT, "monitor_node": node_params.MONITOR,
            "plant_node": getattr(node_params, "PLANT", None), "bag_node": getattr(node_params, "BAG", None),
            "foxglove_node": getattr(node_params, "FOXGLOVE", None)}.get(executable)


def check_node(node: NodePlan, flags: Mapping[str, str]) -> None:
    """Check every parameter of ``node`` against its node's schema (:mod:`.node_params`).

    One schema for the command line and the nodes: a value the node would refuse is
    refused here, before anything starts, in one line naming the flag (``flags``) it came from.
    """
    schema = _schema(node.executable)
    if schema is None:
        return
    try:
        node_params.validate(schema, node.parameters)
    except UsageError as exc:
        text = str(exc)
        for name, flag in flags.items():
            prefix = f"parameter {name}: "
            if text.startswith(prefix):
                raise UsageError(f"{flag}: {text[len(prefix):]}") from None
        raise


#: A record row is about this many bytes (12 columns of round-trip floats).
RECORD_ROW_BYTES = 170


def check_outputs(scn: Scenario, record: Path | None, bag: Path | None, flags: Mapping[str, str]) -> None:
    """The record and the bag can be written and fit (a bag is a new directory): before anything starts.

    Each refusal names the flag (``flags["record"]``, ``flags["bag"]``) the path came from.
    """
    from ..core.bag import bag_budget
    from ..core.files import check_output
    if record is not None:
        check_output(record, flags["record"], RECORD_ROW_BYTES * (scn.steps + 1) * len(scn.ids))
    if bag is not None:
        bag = Path(bag)
        if bag.is_symlink() and not bag.exists():
            raise UsageError(f"{flags['bag']}: {bag}: is a dangling symbolic link (a bag is a new directory)")
        if bag.exists() or bag.is_symlink():
            raise UsageError(f"{flags['bag']}: {bag}: exists (a bag is a new directory)")
        check_output(bag, flags["bag"], bag_budget(scn))   # the most the recorder writes


def _check_key(opts: RunOptions, flags: Mapping[str, str]) -> None:
    """A key or ``insecure``, never both; a given key file is one (checked here, not in every agent)."""
    key_flag = flags.get("auth_key_file", "auth_key")
    if opts.auth_key and opts.insecure:
        raise UsageError(f"{flags.get('insecure', 'insecure')}: a run with {key_flag} is signed; "
                         "give one or the other")
    if opts.auth_key:
        from ..core.files import read_key
        try:
            read_key(opts.auth_key)
        except UsageError as exc:
            raise UsageError(f"{key_flag}: {exc}") from None


def _check_options(opts: RunOptions, scn: Scenario, flags: Mapping[str, str]) -> None:
    """The options' own rules, each refusal naming the flag (``flags``) the option came from."""
    _check_key(opts, flags)
    if opts.on_death not in ON_DEATH:
        raise UsageError(f"{flags.get('on_death', 'on_death')}: must be one of {', '.join(ON_DEATH)} "
                         f"(got {opts.on_death!r})")
    if opts.only:
        unknown = sorted(set(opts.only) - set(scn.ids))
        if unknown:
            raise UsageError(f"{flags.get('only', 'only')}: {unknown} not in {scn.path.name} "
                             f"(agents: {list(scn.ids)})")
        if opts.auth_key and opts.run_id is None:
            # an identity derived from the key alone would be the next run's too: its signed
            # messages, replayed, would count there
            run_id = flags.get("run_id", "run_id")
            raise UsageError(f"{flags.get('only', 'only')}: a run split across hosts needs one fresh {run_id} N given "
                             f"to every part (e.g. {run_id} {secrets.randbelow(RUN_ID_LIMIT)}, drawn now; never reuse "
                             "one with the same key)")
    if opts.monitor_elsewhere and not opts.only:
        raise UsageError(f"{flags.get('monitor_elsewhere', 'monitor_elsewhere')}: only for a part of a run split "
                         f"across hosts ({flags.get('only', 'only')} I,J,...); the monitor runs with another part")
    if opts.foxglove is not None and not 1 <= opts.foxglove <= PORT_MAX:
        raise UsageError(f"{flags.get('port', 'foxglove')}: must be a TCP port in [1, {PORT_MAX}] "
                         f"(got {opts.foxglove})")


def _run_id(opts: RunOptions, scn: Scenario) -> int:
    if opts.run_id is not None:
        return opts.run_id
    if opts.only:                     # --insecure: the scenario's name is all the parts share
        return scenario_run_id(scn.name)
    return secrets.randbelow(RUN_ID_LIMIT)


def _keyed(opts: RunOptions, run_dir: Path, flags: Mapping[str, str]) -> tuple[RunOptions, bool]:
    """The options with the run's key file: given, or a fresh one in the run's directory (insecure: none)."""
    if opts.auth_key or opts.insecure:
        return opts, False
    if opts.only:
        raise UsageError(f"{flags.get('only', 'only')}: the parts of a run split across hosts need one key: give "
                         f"every part the same {flags.get('auth_key_file', 'auth_key')} FILE (passcoord key FILE "
                         f"writes one), or {flags.get('insecure', 'insecure')}")
    return replace(opts, auth_key=Path(run_dir) / RUN_KEY_NAME), True


#: The name of a run's fresh key file in its directory.
RUN_KEY_NAME = "run.key"


def prepare(plan: NetworkPlan) -> None:
    """Make the run's private directory and, when the plan draws one, write its fresh key (mode 0600).

    The key never appears on a command line, in a parameter dump or in a log: the nodes get its path.
    """
    plan.run_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    if plan.fresh_key and plan.key is not None:
        try:     # a key already there is an earlier run's (or planted): a fresh key is never reused
            fd = os.open(plan.key, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            raise UsageError(f"{plan.key}: a key is already there; a run's fresh key is never reused "
                             "(give another run directory)") from None
        with os.fdopen(fd, "w") as f:
            f.write(secrets.token_hex(32) + "\n")


def forget_key(plan: NetworkPlan) -> None:
    """Remove the run's fresh key from its directory (a failed run keeps its logs there, not its key)."""
    if plan.fresh_key and plan.key is not None:
        with contextlib.suppress(OSError):
            plan.key.unlink()


def _agent_common(scn: Scenario, opts: RunOptions, run_id: int, run_dir: Path) -> list[tuple[str, Any]]:
    realtime = opts.mode == "realtime"
    common: list[tuple[str, Any]] = [("scenario", str(scn.path)), ("mode", opts.mode),
                                     ("t_final", float(scn.t_final)), ("run_id", run_id),
                                     ("record_dir", str(run_dir)), ("speed", float(opts.speed))]
    if not opts.record:  # the parts are only for the summary and failures: keep them small
        rows = max(1, min(SUMMARY_ROWS_PER_AGENT, SUMMARY_ROWS // len(scn.ids)))
        common.append(("record_every", max(1, math.ceil(scn.steps / rows))))
    if opts.telemetry_every is not None:
        common.append(("telemetry_every", opts.telemetry_every))
    if opts.auth_key:
        common.append(("auth_key_file", str(Path(opts.auth_key).resolve())))
    if realtime and opts.on_death == "drop":
        common.append(("drop_after", DROP_AFTER_S))
    if realtime and not opts.only:   # one step grid for all, set by the slowest start: ages count lag only
        common.append(("start_together", True))
    if opts.bag:
        common.append(("extra_readers", 1))   # every agent waits for the recorder: the bag misses no step
    watchers = int(opts.monitor or opts.monitor_elsewhere) + int(bool(opts.bag))
    if watchers:   # and for the monitor's (and the recorder's) reader of its telemetry: no verdict missed
        common.append(("telemetry_readers", watchers))
    common += list(opts.extra_params)
    return common


def _bundle_layout(scn: Scenario, opts: RunOptions, groups) -> tuple[tuple[str, Any], ...]:
    """``bundle_layout`` for a lockstep run of several processes, listing those that step as one batch.

    Not with ``--bag`` (the recorder reads every agent's own topic at every step), nor where
    the agents step one by one (``--no-batch``, another executor, external plants).
    """
    extra = dict(opts.extra_params)
    if (not opts.bundles or opts.mode != "lockstep" or opts.bag or len(groups) < 2 or "bundle_layout" in extra
            or extra.get("batch") is False or extra.get("executor", "waitset") != "waitset"):
        return ()
    batched = [g for g in groups if len(g) > 1 and not any(scn.agent(i).plant.external for i in g)]
    return (("bundle_layout", flat_layout(batched)),) if len(batched) > 1 else ()


def _side_nodes(scn: Scenario, opts: RunOptions, ids: tuple[int, ...], run_id: int,
                monitor: MonitorSettings | None) -> tuple[list[NodePlan], list[NodePlan]]:
    """The plant nodes, and the recorder, monitor and bridge (in start order)."""
    path = str(scn.path)
    bound = (("run_id", run_id),) + ((("auth_key_file", str(Path(opts.auth_key).resolve())),)
                                     if opts.auth_key else ())   # the run's messages name it, signed
    plants = [NodePlan("plant", "plant_node", (("scenario", path), ("agent_id", i), ("mode", opts.mode),
                                               ("t_final", float(scn.t_final)), ("speed", float(opts.speed)))
                       + bound + opts.plant_params, (i,))
              for i in ids if scn.agent(i).plant.external and scn.agent(i).plant.simulated]
    side = []
    if opts.bag:
        side.append(NodePlan("recorder", "bag_node", (("scenario", path), ("t_final", float(scn.t_final)),
                                                      ("bag", str(Path(opts.bag).absolute())),
                                                      ("expect_monitor", monitor is not None)) + bound))
    if monitor is not None:
        params = [("scenario", path), ("t_final", float(scn.t_final)), ("exit_when_done", monitor.exit_when_done)]
        if monitor.drop_after:
            params.append(("drop_after", monitor.drop_after))
        params.append(("progress", monitor.progress))
        side.append(NodePlan("monitor", "monitor_node", tuple(params) + bound))
    if opts.foxglove is not None:
        side.append(NodePlan("foxglove", "foxglove_node", (("scenario", path), ("port", opts.foxglove)) + bound))
    return plants, side


def new_run_dir(name: str) -> Path:
    """A fresh name for a run's parts and logs under the temporary directory (made by who runs the plan)."""
    return Path(tempfile.gettempdir()) / f"passcoord-{name}-{secrets.token_hex(4)}"


def network_plan(scn: Scenario, options: RunOptions | None = None, *, run_dir: Path | None = None,
                 now: float | None = None, probe_domain: bool = True,
                 flags: Mapping[str, str] = SPAWN_FLAGS) -> NetworkPlan:
    """Plan a run of ``scn`` with ``options``: every process, node and parameter, checked.

    Parameters
    ----------
    scn : Scenario
        The scenario (its ``t_final`` is the run's horizon).
    options : RunOptions, optional
        The run's options (default: lockstep, one process per agent up to 4 per core).
    run_dir : Path, optional
        Where the agents write their parts and facts (default: a new private temporary directory).
    now : float, optional
        Wall-clock time of the plan (realtime: step 0 is a few seconds later).
    probe_domain : bool
        Without domain id and ``ROS_DOMAIN_ID``, pick a free domain on this host (False: domain 0).
    flags : mapping
        The option each node parameter came from, for the one-line refusals.

    Returns
    -------
    NetworkPlan
        The run, planned; nothing started yet. A value a node would refuse raises
        :class:`UsageError` naming its flag.

    Examples
    --------
    >>> from passcoord_ros import load_scenario
    >>> plan = network_plan(load_scenario("config/inventory.yaml"), RunOptions(mode="realtime", domain_id=3))
    >>> plan.groups, plan.monitor.exit_when_done
    (((1,), (2,), (3,), (4,)), True)
    """
    opts = options or RunOptions()
    _check_options(opts, scn, flags)
    ids = tuple(opts.only or scn.ids)
    k = choose_groups(len(ids), opts.per_process, opts.mode)
    groups = tuple(tuple(g) for g in agent_groups(scn, ids, k))
    run_dir = run_dir if run_dir is not None else new_run_dir(scn.name)
    now = time.time() if now is None else now
    opts, fresh_key = _keyed(opts, run_dir, flags)
    run_id = _run_id(opts, scn)
    drop = DROP_AFTER_S if opts.mode == "realtime" and opts.on_death == "drop" else 0.0
    monitor = MonitorSettings(True, not opts.quiet, drop) if opts.monitor and not opts.monitor_elsewhere else None
    domain, source = choose_domain(opts.domain_id, probe=probe_domain)
    common = tuple(_agent_common(scn, opts, run_id, run_dir)) + _bundle_layout(scn, opts, groups)
    plants, side = _side_nodes(scn, opts, ids, run_id, monitor)
    agents = [NodePlan("agents", "agent_node", (("agent_ids", g),) + common, g) for g in groups]
    first = [n for n in side if n.role in ("recorder", "monitor")]   # up before the agents look for them
    nodes = tuple(first + plants + agents + [n for n in side if n not in first])
    for node in nodes:
        check_node(node, flags)
    return NetworkPlan(scn, Path(scn.path), opts.mode, run_id, domain, source, Path(run_dir), groups, nodes,
                       monitor, opts.timeout or default_timeout(scn, opts.mode, opts.speed), opts.on_death,
                       Path(opts.auth_key).resolve() if opts.auth_key else None, opts.record, opts.bag,
                       opts.only, opts.quiet, opts.keep_dir, opts.foxglove, opts.per_process, fresh_key)
