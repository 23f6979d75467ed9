"""A run seen from outside: planned, started, supervised, summed up; no rclpy.

The typed plan of a run (:mod:`.plan`) and what the launch file makes of it
(:mod:`.launch_plan`); ``passcoord spawn``'s supervisor (:mod:`.supervisor`), its Fast DDS
shared-memory hygiene (:mod:`.shared_memory`) and its entry (:mod:`.spawn`); the run's
summary (:mod:`.run_summary`) and result (:mod:`.network_result`); the monitor's ROS-free
rules (:mod:`.verdict`, :mod:`.delay_watch`) and the Foxglove layout (:mod:`.foxglove_layout`).

May import: :mod:`passcoord_ros.core`, :mod:`passcoord_ros.agent`, the ROS-free part of
:mod:`passcoord_ros.wire`, and the root's :mod:`~passcoord_ros.protocol` and
:mod:`~passcoord_ros.node_params`; never rclpy, not even inside a function (the lint test
follows every import). The nodes it starts are named by module path, never imported.
Nothing is imported here, so each module costs only what it uses.
"""
__all__ = ["delay_watch", "foxglove_layout", "launch_plan", "network_result", "plan", "run_summary",
           "shared_memory", "spawn", "supervisor", "verdict"]
