"""The ROS 2 nodes: every module of the package that imports rclpy, as thin adapters.

One module per executable (file name = executable name: :mod:`.agent_node`,
:mod:`.monitor_node`, :mod:`.plant_node`, :mod:`.bag_node`, :mod:`.foxglove_node`), the
console scripts' entry (:mod:`.entry`) and the one ``main`` they share (:mod:`.main`), and
the ROS side of the agents' process: the bundles' link (:mod:`.bundle_link`), the hot path
(:mod:`.hotpath`), an observer's admission of raw samples (:mod:`.admission`) and the
parameters' declaration (:mod:`.ros_params`).

May import: everything of the package (:mod:`passcoord_ros.core`, :mod:`~passcoord_ros.wire`,
:mod:`~passcoord_ros.agent`, :mod:`~passcoord_ros.network`, the root) and ROS; nothing outside
this folder imports it but the benchmark and the CLI's lazy ``plant`` verb. Nothing is imported here:
:mod:`.entry` answers a stop signal before numpy and rclpy load.
"""
__all__ = ["admission", "agent_node", "bag_node", "bundle_link", "entry", "foxglove_node", "hotpath", "main",
           "monitor_node", "plant_node", "ros_params"]
