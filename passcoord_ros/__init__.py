"""passcoord_ros: passivity-based distributed optimal coordination (Tang & Yi) on ROS 2.

The numerical core, :mod:`passcoord_ros.core`, imports without rclpy; the ROS
layer (agent and monitor nodes, spawn) lives beside it.
"""
__version__ = "0.1.0"
