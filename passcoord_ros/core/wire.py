"""The network's topic names (an external plant's too) and message layouts, known without ROS.

The codec (:mod:`passcoord_ros.wire.codec`, ROS-free) writes and reads these as the
bytes of std_msgs types, and :mod:`passcoord_ros.wire.messages` as their message
objects; the bag reader (:mod:`.bag`) decodes them from a recording with
``rosbags`` alone. All take the names and field orders from here.
"""
from __future__ import annotations

from typing import Iterable

COUPLING_FIELDS = ("agent", "run", "epoch", "step", "t", "lambda", "z")
TELEMETRY_FIELDS = ("agent", "step", "t", "y", "u", "d", "d0_hat", "lambda", "z",
                    "age_steps", "rejected", "neighbours", "run", "epoch")
PLANT_FIELDS = ("step", "t", "y")
INPUT_FIELDS = ("step", "t", "u")

#: The types of the run's topics (all from common_interfaces).
TYPES = {"coupling": "std_msgs/msg/Float64MultiArray", "telemetry": "std_msgs/msg/Float64MultiArray",
         "status": "std_msgs/msg/String", "max_error": "std_msgs/msg/Float64", "residual": "std_msgs/msg/Float64",
         "y_star": "std_msgs/msg/Float64MultiArray", "diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
         "rosout": "rcl_interfaces/msg/Log"}
#: Topics whose publishers keep their last sample for late joiners (transient local).
LATCHED_SUFFIXES = ("/coupling", "/status", "/y_star", "/verdict")
#: The sender id the monitor signs its verdict with (agents' ids start at 1).
MONITOR_SENDER = 0


def coupling_topic(agent: int) -> str:
    """Agent ``agent``'s coupling topic, relative to the run's namespace."""
    return f"agent_{agent}/coupling"


def bundle_topic(first: int) -> str:
    """The bundle topic of the process whose first agent is ``first``, relative to the run's namespace."""
    return f"bundle_{first}"


def telemetry_topic(agent: int) -> str:
    """Agent ``agent``'s telemetry topic, relative to the run's namespace."""
    return f"agent_{agent}/telemetry"


def status_topic(agent: int) -> str:
    """Agent ``agent``'s status topic, relative to the run's namespace."""
    return f"agent_{agent}/status"


def run_topics(name: str, ids: Iterable[int]) -> dict[str, str]:
    """Every topic of run ``name`` with agents ``ids`` (absolute names) and its type; ``/rosout`` included."""
    ns = "/" + name
    topics = {"/diagnostics": TYPES["diagnostics"], "/rosout": TYPES["rosout"]}
    for kind in ("max_error", "residual", "y_star"):
        topics[f"{ns}/{kind}"] = TYPES[kind]
    topics[f"{ns}/verdict"] = TYPES["status"]
    for i in ids:
        topics[f"{ns}/{coupling_topic(i)}"] = TYPES["coupling"]
        topics[f"{ns}/{telemetry_topic(i)}"] = TYPES["telemetry"]
        topics[f"{ns}/{status_topic(i)}"] = TYPES["status"]
    return topics


def plant_topics(agent: int, plant) -> tuple[str, str]:
    """The output and input topics of agent ``agent``'s external plant (relative: under agent_<id>/)."""
    def resolve(name: str) -> str:
        return name if name.startswith("/") else f"agent_{agent}/{name}"
    return resolve(plant.output_topic), resolve(plant.input_topic)
