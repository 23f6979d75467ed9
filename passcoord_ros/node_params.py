"""The nodes' parameters, declared once: names, types, defaults, ranges, descriptions.

One schema yields the ``declare_parameter`` calls with their descriptors (so
``ros2 param list/get/describe`` document every node), the validation of the
values (a bad one names the parameter) and the README's table. ROS-free: the
ROS side is :func:`passcoord_ros.ros_params.declare_all`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .core.errors import UsageError

EXECUTORS = ("waitset", "events", "single")


@dataclass(frozen=True)
class Param:
    name: str
    default: Any                   # its type is the parameter's type (bool, int, float, str, list of int)
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = True         # read once at start; changing it later would do nothing

    @property
    def kind(self) -> str:
        if isinstance(self.default, list):
            return "integer_array"
        return {bool: "bool", int: "integer", float: "double", str: "string"}[type(self.default)]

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
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                if self.low is not None and not v >= self.low or self.high is not None and not v <= self.high:
                    raise UsageError(f"parameter {self.name}: must be in [{_fmt(self.low)}, {_fmt(self.high)}] "
                                     f"(got {v!r})")
        return value


def _fmt(v: float | None) -> str:
    if v is None:
        return "..."
    return str(v) if isinstance(v, int) else f"{v:.12g}"


BIG = 1e9

SHARED = (
    Param("scenario", "", "the scenario file (required)"),
    Param("t_final", 0.0, "horizon in simulated seconds; 0: the scenario's", 0.0, BIG),
    Param("drop_after", 0.0, "realtime: drop a neighbour silent this many seconds (0: never)", 0.0, BIG),
    Param("watch_scenario", False, "realtime: follow edits of the scenario file (joins, leaves)"),
)

AGENT = SHARED + (
    Param("agent_id", 0, "the agent this process runs (or agent_ids)", 0, 2 ** 31 - 1),
    Param("agent_ids", [0], "the agents this process runs, e.g. [1,2] ([0]: agent_id)", 0, 2 ** 31 - 1),
    Param("mode", "lockstep", "lockstep (deterministic) or realtime (wall-clock step grid)",
          choices=("lockstep", "realtime")),
    Param("speed", 1.0, "realtime: simulated seconds per wall second", 1e-6, 1e6),
    Param("record_dir", "", "write agent_<id>.csv and agent_<id>.json there ('': none)"),
    Param("record_every", 1, "write every N-th step to the record (and the last)", 1, 2 ** 31 - 1),
    Param("telemetry_every", 0, "telemetry every N steps (0: about 20 per simulated second)", 0, 2 ** 31 - 1),
    Param("executor", "waitset", "lockstep hot path: own wait set, or hand everything to an executor",
          choices=EXECUTORS),
    Param("intra_process", True, "lockstep: neighbours in this process get samples without the middleware"),
    Param("batch", True, "lockstep, own wait set: the agents of this process step as one batch, "
                         "vectorized where their models allow"),
    Param("start_timeout", 30.0, "seconds for the neighbours to appear", 0.1, BIG),
    Param("stall_timeout", 30.0, "lockstep: the longest wait for a step, seconds", 0.1, BIG),
    Param("auth_key_file", "", "HMAC-SHA256 key file for coupling samples ('': none)"),
    Param("run_id", -1, "the run's identity, shared by its agents (-1: derived from the scenario's name)",
          -1, 2 ** 48 - 1),
    Param("join", False, "realtime: take the step from the neighbours (a restart or a join)"),
    Param("priority", 0, "realtime: SCHED_FIFO priority of this process's threads (0: the normal scheduler; "
                         "needs CAP_SYS_NICE or ulimit -r)", 0, 99),
    Param("start_time", 0.0, "realtime: wall-clock time (s since the epoch) of step 0, shared by the run's agents; "
                             "an agent steps k at start_time + k dt / speed (0: at its own start)", 0.0, 1e11),
    Param("extra_readers", 0, "start only once this many readers beyond the neighbours read the coupling "
          "topic (spawn --bag: the recorder)", 0, 64),
    Param("leave_at", 0.0, "realtime: announce leaving and stop at this simulated time (0: never)", 0.0, BIG),
    Param("drop_probability", 0.0, "testing: discard this share of incoming coupling samples", 0.0, 1.0),
    Param("delay_s", 0.0, "testing (realtime): extra delay of incoming coupling samples, s", 0.0, 60.0),
)

MONITOR = SHARED + (
    Param("rate_hz", 4.0, "report rate of /diagnostics, max_error, residual", 0.1, 1000.0),
    Param("progress", True, "print the progress line on stderr (it goes to /rosout either way)"),
    Param("exit_when_done", False, "exit once every agent is done"),
)

#: Parameters rclpy itself declares or reads; never refused as unknown.
RCLPY_OWN = ("use_sim_time", "start_type_description_service")


def validate(schema: tuple[Param, ...], values: dict[str, Any]) -> dict[str, Any]:
    """Every value checked against its parameter; unknown names refused."""
    known = {p.name: p for p in schema}
    unknown = sorted(n for n in values if n not in known and n not in RCLPY_OWN and not n.startswith("qos_overrides."))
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
    rows = []
    for p in schema:
        rng = ", ".join(p.choices) if p.choices else (
            f"[{_fmt(p.low)}, {_fmt(p.high)}]" if p.low is not None or p.high is not None else "")
        default = repr(p.default) if isinstance(p.default, str) else str(p.default).lower() \
            if isinstance(p.default, bool) else str(p.default)
        rows.append(f"| {node} | `{p.name}` | {p.kind} | `{default}` | {rng} | {p.description} |")
    return "\n".join(rows)
