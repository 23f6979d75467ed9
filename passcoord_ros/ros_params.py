"""Declaring a node's parameters from :mod:`.node_params`, with descriptors ``ros2 param`` shows.

Checked against rclpy 7.1 (Jazzy): which overrides apply to a node (``-p``,
``--params-file`` sections ``/**`` and the node's own name) is read from
``Node._parameter_overrides``, the one private attribute used here.
"""
from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter

from .core.errors import UsageError
from .node_params import RCLPY_OWN, Param, validate

_TYPES = {"bool": ParameterType.PARAMETER_BOOL, "integer": ParameterType.PARAMETER_INTEGER,
          "double": ParameterType.PARAMETER_DOUBLE, "string": ParameterType.PARAMETER_STRING,
          "integer_array": ParameterType.PARAMETER_INTEGER_ARRAY}


def descriptor(p: Param) -> ParameterDescriptor:
    d = ParameterDescriptor(name=p.name, type=_TYPES[p.kind], description=p.description, read_only=p.read_only)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    if p.kind == "double" and (p.low is not None or p.high is not None):
        d.floating_point_range = [FloatingPointRange(from_value=float(p.low if p.low is not None else -1e308),
                                                     to_value=float(p.high if p.high is not None else 1e308))]
    elif p.kind == "integer" and (p.low is not None or p.high is not None):
        d.integer_range = [IntegerRange(from_value=int(p.low if p.low is not None else -2 ** 63),
                                        to_value=int(p.high if p.high is not None else 2 ** 63 - 1))]
    return d


def overrides(node: Node) -> dict[str, Any]:
    """The parameter values given to this node (command line and parameter files)."""
    return {name: param.value for name, param in getattr(node, "_parameter_overrides", {}).items()}


def declare_all(node: Node, schema: tuple[Param, ...]) -> dict[str, Any]:
    """Declare every parameter of ``schema`` on ``node`` and return the checked values.

    An unknown name, a value of the wrong type or out of range is a :class:`UsageError`
    that names the parameter; rclpy's own parameters (``use_sim_time``, QoS overrides) pass.
    """
    given = overrides(node)
    values = validate(schema, {k: v for k, v in given.items() if k not in RCLPY_OWN})
    fixed = getattr(node, "_parameter_overrides", {})
    for p in schema:
        value = values[p.name]
        if p.kind == "double" and isinstance(given.get(p.name), int):   # -p t_final:=10 means 10.0
            fixed[p.name] = Parameter(p.name, value=float(value))
        try:
            node.declare_parameter(p.name, value, descriptor(p))
        except (InvalidParameterTypeException, InvalidParameterValueException) as exc:
            raise UsageError(f"parameter {p.name}: {exc}") from None
    if node.get_parameter("use_sim_time").value:
        raise UsageError("parameter use_sim_time: not supported: the network keeps its own simulated time "
                         "(telemetry field t, the record's t); run it without use_sim_time")
    return values


def process_parameters(reader_name: str, schema: tuple[Param, ...]):
    """Read a process's parameters with a throwaway node, and load the scenario they name.

    ``scenario`` and ``t_final`` decide what the process's nodes are, so they are read
    before those nodes exist (from ``-p`` and ``/**`` sections).
    """
    from .core.scenario import load_scenario
    reader = Node(reader_name, start_parameter_services=False)
    try:
        values = declare_all(reader, schema)
    finally:
        reader.destroy_node()
    if not values["scenario"]:
        raise UsageError("parameter scenario is required (-p scenario:=FILE)")
    scn = load_scenario(values["scenario"])
    return values, scn.with_t_final(values["t_final"] if values["t_final"] > 0 else None)


def given_parameters(reader_name: str) -> dict[str, Any]:
    """The values given to this process (``-p``, ``/**`` sections), read by a throwaway node."""
    reader = Node(reader_name, start_parameter_services=False)
    try:
        return overrides(reader)
    finally:
        reader.destroy_node()
