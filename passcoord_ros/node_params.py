"""The nodes' parameters, declared once: names, types, defaults, ranges, descriptions.

One schema yields the ``declare_parameter`` calls with their descriptors (so
``ros2 param list/get/describe`` document every node), the validation of the
values (a bad one names the parameter), each executable's ``--help`` and the
README's table. ROS-free: the ROS side is :mod:`passcoord_ros.nodes.ros_params`.

Every parameter has a range: numbers an interval, strings a set of choices or
what the text must be, booleans true/false. :func:`check_value` checks one value
by name against it (the CLI checks its flags with it, before anything starts).

    python -m passcoord_ros.node_params        # the README's parameter table
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass, replace
from typing import Any

from .core.errors import UsageError
from .protocol import RUN_ID_LIMIT

EXECUTORS = ("waitset", "events", "single")
#: How a network runs: deterministic steps, or a wall-clock step grid.
MODES = ("lockstep", "realtime")
#: Realtime, an agent process that dies: the run stops, the process is restarted, or its agents are dropped.
ON_DEATH = ("stop", "restart", "drop")
#: ROS domain ids a participant may take (the RTPS port formula's range).
DOMAIN_RANGE = (0, 232)
#: The TCP ports; the Foxglove bridge's default one.
PORT_MAX = 65535
FOXGLOVE_PORT = 8765


@dataclass(frozen=True)
class Param:
    """One parameter: its name, default (whose type is the parameter's), meaning and range.

    ``per_process`` marks what a process reads before its nodes exist (which scenario,
    which agents, the executor): it can be given with ``-p`` or in a ``/**`` section,
    never in a section under one node's name. ``text_range`` documents a string's range.
    """

    name: str
    default: Any                   # its type is the parameter's type (bool, int, float, str, list of int)
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = True         # read once at start; changing it later would do nothing
    per_process: bool = False
    text_range: str = ""

    @property
    def kind(self) -> str:
        """The ROS parameter type: bool, integer, double, string or integer_array."""
        if isinstance(self.default, list):
            return "integer_array"
        return {bool: "bool", int: "integer", float: "double", str: "string"}[type(self.default)]

    @property
    def range_text(self) -> str:
        """The range as the README and ``--help`` show it."""
        if self.choices:
            return ", ".join(self.choices)
        if self.low is not None or self.high is not None:
            return f"[{_fmt(self.low)}, {_fmt(self.high)}]"
        return "true, false" if self.kind == "bool" else self.text_range

    def check(self, value: Any) -> Any:
        """``value`` if it is valid for this parameter; raises :class:`UsageError` naming it."""
        if self.kind == "double" and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        expected = {"bool": bool, "integer": int, "double": float, "string": str, "integer_array": list}[self.kind]
        if not isinstance(value, expected) or (expected is int and isinstance(value, bool)):
            raise UsageError(f"parameter {self.name}: expected {self.kind.replace('_', ' ')} "
                             f"(got {value!r})")
        if self.kind == "integer_array" and not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise UsageError(f"parameter {self.name}: expected a list of integers (got {value!r})")
        if self.choices and value not in self.choices:
            raise UsageError(f"parameter {self.name}: must be one of {', '.join(self.choices)} (got {value!r})")
        for v in (value if isinstance(value, list) else [value]):
            self._check_range(v)
        return value

    def _check_range(self, v: Any) -> None:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if self.low is not None and not v >= self.low or self.high is not None and not v <= self.high:
                raise UsageError(f"parameter {self.name}: must be in [{_fmt(self.low)}, {_fmt(self.high)}] "
                                 f"(got {v!r})")


def _fmt(v: float | None) -> str:
    if v is None:
        return "..."
    return str(v) if isinstance(v, int) else f"{v:.12g}"


def _process(*params: Param) -> tuple[Param, ...]:
    return tuple(replace(p, per_process=True) for p in params)


BIG = 1e9
INT32 = 2 ** 31 - 1

SCENARIO = Param("scenario", "", "the scenario file (required)", text_range="a scenario file (YAML)",
                 per_process=True)
T_FINAL = Param("t_final", 0.0, "horizon in simulated seconds; 0: the scenario's", 0.0, BIG)
MODE = Param("mode", "lockstep", "lockstep (deterministic) or realtime (wall-clock step grid)", choices=MODES)
SPEED = Param("speed", 1.0, "realtime: simulated seconds per wall second", 1e-3, 1e3)
AUTH_KEY_FILE = Param("auth_key_file", "", "key file signing every message of the run: coupling, plant, telemetry, "
                      "status ('': unauthenticated)", text_range="a key file (mode 0600), or ''")
RUN_ID = Param("run_id", -1, "the run's identity, shared by its nodes (-1: derived from the scenario's name)",
               -1, RUN_ID_LIMIT - 1)

SHARED = (
    SCENARIO, T_FINAL,
    Param("drop_after", 0.0, "realtime: drop a neighbour silent this many seconds (0: never)", 0.0, BIG),
    Param("watch_scenario", False, "realtime: follow edits of the scenario file (joins, leaves)"),
)

AGENT = SHARED[:1] + _process(T_FINAL) + SHARED[2:] + _process(
    Param("agent_id", 0, "the agent this process runs (or agent_ids)", 0, INT32),
    Param("agent_ids", [0], "the agents this process runs, e.g. [1,2] ([0]: agent_id)", 0, INT32),
    MODE, SPEED,
) + (
    Param("record_dir", "", "write agent_<id>.csv and agent_<id>.json there ('': none)",
          text_range="a directory, or ''"),
    Param("record_every", 1, "write every N-th step to the record (and the last)", 1, INT32),
    Param("telemetry_every", 0, "telemetry every N steps (0: about 20 per simulated second)", 0, INT32),
) + _process(
    Param("executor", "waitset", "lockstep hot path: own wait set, or hand everything to an executor",
          choices=EXECUTORS),
    Param("intra_process", True, "lockstep: neighbours in this process get samples without the middleware"),
    Param("batch", True, "lockstep, own wait set: the agents of this process step as one batch, "
                         "vectorized where their models allow"),
    Param("bundle_layout", [0], "lockstep, batched: the run's processes, their agent ids with 0 between them "
                                "(e.g. [1,2,0,3,4]); listed processes send each other one bundle per step "
                                "([0]: none; spawn's default for grouped runs)", 0, INT32),
) + (
    Param("start_timeout", 30.0, "seconds for the neighbours to appear", 0.1, BIG),
    Param("stall_timeout", 30.0,
          "lockstep: the longest wait for a step, seconds (start_timeout if longer: the first N steps, a neighbour "
          "never heard)",
          0.1, BIG),
    AUTH_KEY_FILE, RUN_ID,
    Param("join", False, "realtime: take the step from the neighbours (a restart or a join)"),
) + _process(
    Param("priority", 0, "realtime: SCHED_FIFO priority of this process's threads (0: the normal scheduler; "
                         "needs CAP_SYS_NICE or ulimit -r)", 0, 99),
    Param("start_time", 0.0, "realtime: wall-clock time (s since the epoch) of step 0, shared by the run's agents; "
                             "an agent steps k at start_time + k dt / speed (0: at its own start)", 0.0, 1e11),
    Param("start_together", False, "realtime, one host: step 0 once every agent of the scenario has marked "
                                   "its start barrier in record_dir (spawn's default; overrides start_time)"),
) + (
    Param("neighbour_delay_steps", 0, "lockstep: step k with the neighbours' values of step k - K (the delayed "
          "reference of simulate --delay-steps K; one agent stepped at a time, no batch)", 0, 100_000),
    Param("extra_readers", 0, "start only once this many readers beyond the neighbours read the coupling "
          "topic (spawn --bag: the recorder)", 0, 64),
    Param("telemetry_readers", 0, "start only once this many readers read the telemetry topic (spawn: the "
          "monitor, and the recorder with --bag), so that the verdict is given on every step", 0, 64),
    Param("leave_at", 0.0, "realtime: announce leaving and stop at this simulated time (0: never)", 0.0, BIG),
    Param("drop_probability", 0.0, "testing: discard this share of incoming coupling samples", 0.0, 1.0),
    Param("delay_s", 0.0, "testing (realtime): extra delay of incoming coupling samples, s", 0.0, 60.0),
)

MONITOR = SHARED + (
    Param("rate_hz", 4.0, "report rate of /diagnostics, max_error, residual", 0.1, 1000.0),
    Param("progress", True, "print the progress line on stderr (it goes to /rosout either way)"),
    Param("exit_when_done", False, "exit once every agent is done"),
    AUTH_KEY_FILE, RUN_ID,
)

PLANT = (
    SCENARIO, T_FINAL,
    Param("agent_id", 0, "the agent whose plant (type: topic) this node runs (required)", 0, INT32,
          per_process=True),
    MODE, SPEED,
    Param("noise", 0.0, "testing: standard deviation of Gaussian noise on y", 0.0, BIG),
    Param("delay_steps", 0, "testing (realtime): input delay, steps", 0, 1_000_000),
    Param("nan_every", 0, "testing: every N-th output is NaN (0: never)", 0, INT32),
    AUTH_KEY_FILE, RUN_ID,
)

BAG = (
    SCENARIO, T_FINAL,
    Param("bag", "", "the rosbag2 directory to write (required; must not exist)",
          text_range="a new directory", per_process=True),
    Param("max_bytes", 0, "the most bytes the bag takes; past it samples are counted, not written "
                          "(0: twice the run's estimate plus 8 MB)", 0, 2 ** 62),
    Param("expect_monitor", False, "let the agents start only once the monitor's topics are matched too "
                                   "(spawn: when the run has a monitor)", per_process=True),
    AUTH_KEY_FILE, RUN_ID,
)

FOXGLOVE = (
    SCENARIO,
    Param("port", FOXGLOVE_PORT, "TCP port of the Foxglove WebSocket server on 127.0.0.1 (0: any free port)",
          0, PORT_MAX, per_process=True),
    AUTH_KEY_FILE, RUN_ID,
)

#: Not a node parameter: the ROS domain (ROS_DOMAIN_ID, the CLI's --domain-id); checked by :func:`check_value`.
DOMAIN_ID = Param("domain_id", 0, "the ROS domain (ROS_DOMAIN_ID)", *DOMAIN_RANGE)

#: Every executable, its parameters and its command line.
NODES = {
    "agent_node": (AGENT, "-p scenario:=FILE -p agent_id:=N (or agent_ids:=[N,...])"),
    "monitor_node": (MONITOR, "-p scenario:=FILE"),
    "plant_node": (PLANT, "-p scenario:=FILE -p agent_id:=N"),
    "bag_node": (BAG, "-p scenario:=FILE -p bag:=DIR"),
    "foxglove_node": (FOXGLOVE, f"-p scenario:=FILE [-p port:={FOXGLOVE_PORT}]"),
}

#: Parameters rclpy itself declares or reads; never refused as unknown.
RCLPY_OWN = ("use_sim_time", "start_type_description_service")


def _by_name() -> dict[str, Param]:
    out: dict[str, Param] = {DOMAIN_ID.name: DOMAIN_ID}
    for schema, _ in NODES.values():
        for p in schema:
            out.setdefault(p.name, p)
    return out


#: Every parameter of every node, by name (a name means the same on every node that has it).
ALL = _by_name()


def check_value(name: str, value: Any) -> None:
    """Check one value against the range of the parameter ``name`` (of any node, or ``domain_id``).

    Parameters
    ----------
    name : str
        A parameter name of :data:`ALL`, e.g. ``"telemetry_every"``, ``"speed"``, ``"delay_s"``,
        ``"domain_id"``.
    value : Any
        The value as the node would get it (an int for an integer, a float or int for a double).

    Raises
    ------
    UsageError
        One line naming the parameter, its range and the value (or the unknown name).
    """
    if name not in ALL:
        raise UsageError(f"unknown parameter {name!r}")
    ALL[name].check(value)


def _is_rclpy_own(name: str) -> bool:
    return name in RCLPY_OWN or name.startswith("qos_overrides.")


def validate(schema: tuple[Param, ...], values: dict[str, Any], strict: set[str] | None = None) -> dict[str, Any]:
    """Every value checked against its parameter; unknown names refused.

    A name unknown to ``schema`` is refused if it is in ``strict`` (given to this node by
    name, or with ``-p``; all names when ``strict`` is None) or if no passcoord node knows
    it (a typo); otherwise it is another node's (a shared ``/**`` file) and ignored.
    """
    known = {p.name: p for p in schema}
    unknown = sorted(n for n in values if n not in known and not _is_rclpy_own(n)
                     and (strict is None or n in strict or n not in ALL))
    if unknown:
        raise UsageError(f"unknown parameter {unknown[0]!r}" + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1
                         else "") + f"; known: {', '.join(sorted(known))}")
    out = {p.name: p.default for p in schema}
    for name, value in values.items():
        if name in known:
            out[name] = known[name].check(value)
    return out


def readme_table(node: str, schema: tuple[Param, ...]) -> str:
    """The README's rows for ``node``: name, type, default, range, meaning."""
    return "\n".join(f"| {node} | `{p.name}` | {p.kind} | `{_default(p)}` | {p.range_text} | {p.description} |"
                     for p in schema)


def _default(p: Param) -> str:
    if isinstance(p.default, str):
        return repr(p.default)
    return str(p.default).lower() if isinstance(p.default, bool) else str(p.default)


def readme_tables() -> str:
    """The README's whole parameter table: header and every node's rows."""
    rows = ["| node | parameter | type | default | range | meaning |", "|---|---|---|---|---|---|"]
    rows += [readme_table(exe.removesuffix("_node"), schema) for exe, (schema, _) in NODES.items()]
    return "\n".join(rows)


def usage(executable: str) -> str:
    """``--help`` of an executable: its command line and its parameters with type, default and range."""
    schema, line = NODES[executable]
    width = max(len(p.name) for p in schema)
    lines = [f"usage: ros2 run passcoord_ros {executable} --ros-args {line} [-p NAME:=VALUE ...]",
             f"   or: python -m passcoord_ros.nodes.{executable} --ros-args {line} ...",
             "", "parameters (-p NAME:=VALUE, or a --params-file; all read once at start):"]
    for p in schema:
        where = " (per process: -p or /**)" if p.per_process else ""
        lines.append(f"  {p.name:<{width}}  {p.kind:<13} default {_default(p)}; {p.range_text}{where}")
        lines.append(f"  {'':<{width}}  {p.description}")
    return "\n".join(lines)


#: What asks an executable for its usage, outside ``--ros-args`` or inside it.
HELP_FLAGS = ("-h", "--help")


def wants_help(argv: list[str] | None = None) -> bool:
    """Whether ``-h``/``--help`` is among the arguments, outside ``--ros-args`` or inside it.

    ``--ros-args --help`` is what a ROS user types; rcl has no such flag and would refuse
    it (``UnknownROSArgsError``), so it is answered before rclpy starts. A ROS argument
    never is a bare ``-h``: every flag that takes a value takes one ``NAME:=VALUE`` token.
    """
    argv = sys.argv[1:] if argv is None else argv
    return any(arg in HELP_FLAGS for arg in argv)


def answer_help(executable: str, argv: list[str] | None = None) -> None:
    """On ``--help``, ``-h`` or ``--ros-args --help``: print the executable's usage and parameters, exit 0."""
    if wants_help(argv):
        try:
            sys.stdout.write(usage(executable) + "\n")
            sys.stdout.flush()
        except BrokenPipeError:   # --help | head
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        raise SystemExit(0)


if __name__ == "__main__":
    print(readme_tables())
