"""passcoord_ros: passivity-based distributed optimal coordination (Tang & Yi) on ROS 2.

The numerical core, :mod:`passcoord_ros.core`, imports without rclpy; the ROS
layer (agent and monitor nodes, spawn) lives beside it. The public Python API::

    from passcoord_ros import load_scenario, scenario_from_dict, simulate
"""
from .core.errors import ModelError, PasscoordError, ScenarioError, UsageError
from .core.scenario import Scenario, load_scenario, scenario_from_dict

__version__ = "0.1.0"
__all__ = ["ModelError", "PasscoordError", "RunResult", "Scenario", "ScenarioError", "UsageError",
           "load_scenario", "scenario_from_dict", "simulate"]


def __getattr__(name: str):
    """``simulate`` and ``RunResult`` on first use: they need scipy, which the agent nodes do not."""
    if name in ("simulate", "RunResult"):
        from .core import simulate as sim
        return getattr(sim, name)
    raise AttributeError(f"module 'passcoord_ros' has no attribute {name!r}")
