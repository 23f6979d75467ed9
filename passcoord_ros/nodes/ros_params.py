"""Declaring a node's parameters from :mod:`.node_params`, with descriptors ``ros2 param`` shows.

Where a value comes from decides what is done with it:

- ``-p NAME:=VALUE`` and ``/**`` sections of a ``--params-file`` reach every node of the
  process (the *shared* values). A shared file serves every kind of node: a name that is
  another node's parameter is ignored, one that no passcoord node knows is refused (a typo).
  A name given with ``-p`` must be the node's own.
- A section under a node's own name reaches that node only; every name in it must be the
  node's. What the process reads before its nodes exist (``per_process`` in the schema:
  the scenario, which agents, the executor) cannot be given there: refused in one line.

So every value ``ros2 param get`` shows is the value in use. Every declared parameter is
fixed once the node runs (:data:`LIVE` lists the exceptions: none), ``use_sim_time``
included; ``ros2 param set`` is refused with the reason.

Checked against rclpy 7.1 (Jazzy): which overrides apply to a node is read from
``Node._parameter_overrides``, the one private attribute used here.
"""
from __future__ import annotations

import sys
import weakref
from functools import partial
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rcl_interfaces.msg import SetParametersResult
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..compat import parameter_overrides
from ..core.errors import UsageError
from ..node_params import NODES, RCLPY_OWN, Param, answer_help, validate

_TYPES = {"bool": ParameterType.PARAMETER_BOOL, "integer": ParameterType.PARAMETER_INTEGER,
          "double": ParameterType.PARAMETER_DOUBLE, "string": ParameterType.PARAMETER_STRING,
          "integer_array": ParameterType.PARAMETER_INTEGER_ARRAY}

#: Parameters that may be changed while a node runs (none: each is read once at start).
LIVE: frozenset[str] = frozenset()

_SHARED: "weakref.WeakKeyDictionary[Any, dict[str, Any]]" = weakref.WeakKeyDictionary()


def descriptor(p: Param) -> ParameterDescriptor:
    """The descriptor ``ros2 param describe`` shows for ``p``: type, meaning, range, read-only."""
    d = ParameterDescriptor(name=p.name, type=_TYPES[p.kind], description=p.description, read_only=p.read_only)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    elif p.text_range:
        d.additional_constraints = p.text_range
    if p.kind == "double" and (p.low is not None or p.high is not None):
        d.floating_point_range = [FloatingPointRange(from_value=float(p.low if p.low is not None else -1e308),
                                                     to_value=float(p.high if p.high is not None else 1e308))]
    elif p.kind == "integer" and (p.low is not None or p.high is not None):
        d.integer_range = [IntegerRange(from_value=int(p.low if p.low is not None else -2 ** 63),
                                        to_value=int(p.high if p.high is not None else 2 ** 63 - 1))]
    return d


def _ros_args(argv: list[str]) -> list[list[str]]:
    """The ``--ros-args`` runs of ``argv`` (each up to ``--`` or the next ``--ros-args``)."""
    runs: list[list[str]] = []
    current: list[str] | None = None
    for arg in argv:
        if arg == "--ros-args":
            current = []
            runs.append(current)
        elif arg == "--":
            current = None
        elif current is not None:
            current.append(arg)
    return runs


def command_line_names(argv: list[str] | None = None) -> set[str]:
    """The names given with ``-p``/``--param`` (``NAME:=VALUE`` or ``NODE:NAME:=VALUE``)."""
    names = set()
    for run in _ros_args(sys.argv if argv is None else argv):
        for flag, rule in zip(run, run[1:]):
            if flag in ("-p", "--param") and ":=" in rule:
                names.add(rule.split(":=", 1)[0].rsplit(":", 1)[-1])
    return names


def overrides(node: Node) -> dict[str, Any]:
    """The parameter values given to this node (command line and parameter files)."""
    return {name: param.value for name, param in parameter_overrides(node).items()}


def shared_overrides(context=None) -> dict[str, Any]:
    """The values every node of the process gets (``-p``, ``/**``), read once by a throwaway node."""
    from rclpy.utilities import get_default_context
    context = context or get_default_context()
    if context not in _SHARED:
        reader = Node("passcoord_parameters", context=context, start_parameter_services=False,
                      enable_rosout=False)
        try:
            _SHARED[context] = overrides(reader)
        finally:
            reader.destroy_node()
    return _SHARED[context]


def _sim_time_refused(value: Any) -> None:
    if value is True:
        raise UsageError("parameter use_sim_time: not supported: the network keeps its own simulated time "
                         "(telemetry field t, the record's t); run it without use_sim_time")


def _per_process_refused(node: Node, schema: tuple[Param, ...], own: dict[str, Any]) -> None:
    for p in schema:
        if p.per_process and p.name in own:
            raise UsageError(f"parameter {p.name}: {node.get_fully_qualified_name()} is given {own[p.name]!r} in a "
                             f"params-file section under its name, but its process reads {p.name} before its "
                             f"nodes exist: give it with -p {p.name}:=VALUE or in a /** section")


def declare_all(node: Node, schema: tuple[Param, ...], declare: bool = True) -> dict[str, Any]:
    """Declare every parameter of ``schema`` on ``node`` and return the checked values.

    ``declare=False`` checks the values alike and declares none (an agent whose process node
    shows them: ``agent_node.ProcessNode``).

    An unknown name given to this node (``-p`` or its own section), a value of the wrong
    type or out of range, or a per-process parameter in its own section is a
    :class:`UsageError` that names the parameter; other nodes' names in ``/**`` are ignored;
    rclpy's own parameters (QoS overrides) pass. From then on every declared parameter is
    fixed (:func:`refuse_changes`).
    """
    given = overrides(node)
    shared = shared_overrides(node.context)
    own = {k: v for k, v in given.items() if k not in shared or shared[k] != v}
    values = validate(schema, {k: v for k, v in given.items() if k not in RCLPY_OWN},
                      strict=set(own) | command_line_names())
    _per_process_refused(node, schema, own)
    if not declare:
        _sim_time_refused(node.get_parameter("use_sim_time").value)
        return values
    fixed = parameter_overrides(node)
    for p in schema:
        value = values[p.name]
        if p.kind == "double" and isinstance(given.get(p.name), int):   # -p t_final:=10 means 10.0
            fixed[p.name] = Parameter(p.name, value=float(value))
        try:
            node.declare_parameter(p.name, value, descriptor(p))
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise UsageError(f"parameter {p.name}: {exc}") from None
    _sim_time_refused(node.get_parameter("use_sim_time").value)
    refuse_changes(node)
    return values


def _fixed(node: Node, params: list[Parameter]) -> SetParametersResult:
    for p in params:
        if node.has_parameter(p.name) and p.name not in LIVE:   # declared: fixed (a new declaration passes)
            return SetParametersResult(successful=False, reason=f"{p.name} is read once at start and cannot "
                                       "change while the node runs; restart the node with the new value")
    return SetParametersResult(successful=True)


def refuse_changes(node: Node) -> None:
    """Refuse every later change of a declared parameter of ``node`` (``use_sim_time`` too)."""
    node.add_on_set_parameters_callback(partial(_fixed, node))


def _executable(schema: tuple[Param, ...]) -> str | None:
    return next((exe for exe, (s, _) in NODES.items() if s is schema), None)


def process_values(schema: tuple[Param, ...], required: tuple[str, ...] = ("scenario",)) -> dict[str, Any]:
    """The process's checked values (``-p``, ``/**``), before its nodes exist.

    ``--help`` prints the executable's usage and exits 0; a missing required
    parameter, an unknown ``-p`` name or a bad value is a :class:`UsageError`.
    """
    exe = _executable(schema)
    if exe:
        answer_help(exe)
    shared = shared_overrides()
    values = validate(schema, {k: v for k, v in shared.items() if k not in RCLPY_OWN},
                      strict=command_line_names())
    _sim_time_refused(shared.get("use_sim_time"))
    missing = [name for name in required if not values[name]]
    if missing:
        raise UsageError(f"parameter {missing[0]} is required (-p {missing[0]}:=VALUE)"
                         + (f"; see {exe} --help" if exe else ""))
    return values


def process_parameters(reader_name: str, schema: tuple[Param, ...]):
    """The process's parameters (``-p`` and ``/**``), and the scenario they name.

    ``scenario`` and ``t_final`` decide what the process's nodes are, so they are read
    before those nodes exist. (``reader_name`` is kept for callers; the values are read
    once per process.)
    """
    from ..core.scenario import load_scenario
    values = process_values(schema)
    scn = load_scenario(values["scenario"])
    return values, scn.with_t_final(values["t_final"] if values.get("t_final", 0) > 0 else None)
