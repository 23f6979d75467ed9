"""An agent without ROS: its start rule, stepping, faults, records and telemetry, driven through a port.

:class:`~.runtime.AgentRuntime` is one agent of the network as plain Python over the
model (:class:`~passcoord_ros.core.agent.AgentModel`) and the protocol's inboxes
(:mod:`passcoord_ros.protocol`). It talks to the world only through an
:class:`~.port.AgentPort` (publish a sample, write a row, send telemetry and status,
report a failure); the ROS node (:mod:`passcoord_ros.agent_node`) is one such port, a
test's in-memory fake is another. Its parts with a state of their own are small classes the
batch stepper (:mod:`passcoord_ros.group`) uses too: what a step sends and when
(:mod:`.cadence`), the external plant (:mod:`.plant`); the runtime's others are the injected
test faults (:mod:`.inject`) and what it says once about its inputs (:mod:`.notices`). Nothing
here imports rclpy.
"""
from .constants import FULL_CHECK_EVERY, IDLE_PUBLISH_EVERY, PLANT, STALE_AFTER_S
from .options import AgentOptions, options_from
from .port import AgentPort, Matching
from .runtime import AgentRuntime, Clock

__all__ = ["AgentOptions", "AgentPort", "AgentRuntime", "Clock", "FULL_CHECK_EVERY", "IDLE_PUBLISH_EVERY",
           "Matching", "PLANT", "STALE_AFTER_S", "options_from"]
