"""An agent without ROS: its start rule, stepping, faults, records and telemetry, driven through a port.

:class:`~.runtime.AgentRuntime` is one agent of the network as plain Python over the
model (:class:`~passcoord_ros.core.agent.AgentModel`) and the protocol's inboxes
(:mod:`passcoord_ros.protocol`). It talks to the world only through an
:class:`~.port.AgentPort` (publish a sample, write a row, send telemetry and status,
report a failure); the ROS node (:mod:`passcoord_ros.nodes.agent_node`) is one such port, a
test's in-memory fake is another. Its parts with a state of their own are small classes the
batch stepper (:mod:`passcoord_ros.agent.group`) uses too: what a step sends and when
(:mod:`.cadence`), the external plant (:mod:`.plant`); the runtime's others are the injected
test faults (:mod:`.inject`) and what it says once about its inputs (:mod:`.notices`). Beside
it: how one process's agents are wired (:mod:`.process`) and stepped as one batch
(:mod:`.group`), the process's shared housekeeping (:mod:`.housekeeping`), what a process tells
spawn when it ends (:mod:`.facts`), its timing (:mod:`.timing`, :mod:`.process_timing`) and
its opt-in realtime scheduling (:mod:`.sched`).

May import: :mod:`passcoord_ros.core`, the ROS-free part of :mod:`passcoord_ros.wire`
(signing, codec) and the root's :mod:`~passcoord_ros.protocol` and
:mod:`~passcoord_ros.node_params`; never rclpy, not even inside a function (the lint test
follows every import).
"""
from .constants import FULL_CHECK_EVERY, IDLE_PUBLISH_EVERY, PLANT, STALE_AFTER_S
from .options import AgentOptions, options_from
from .port import AgentPort, Matching
from .runtime import AgentRuntime, Clock

__all__ = ["AgentOptions", "AgentPort", "AgentRuntime", "Clock", "FULL_CHECK_EVERY", "IDLE_PUBLISH_EVERY",
           "Matching", "PLANT", "STALE_AFTER_S", "options_from"]
