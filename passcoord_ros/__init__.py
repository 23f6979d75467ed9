"""passcoord_ros: passivity-based distributed optimal coordination (Tang & Yi) on ROS 2.

The numerical core, :mod:`passcoord_ros.core`, imports without rclpy; the ROS
layer (agent and monitor nodes, spawn) lives beside it. The public Python API::

    from passcoord_ros import load_scenario, scenario_from_dict, simulate
    from passcoord_ros import RunOptions, network_plan, spawn_network   # the ROS 2 network
"""
from .core.errors import ModelError, PasscoordError, ScenarioError, UsageError
from .core.scenario import Scenario, load_scenario, scenario_from_dict

__version__ = "0.1.0"
__all__ = ["ModelError", "NetworkPlan", "NetworkResult", "PasscoordError", "RunFailed", "RunOptions", "RunResult",
           "Scenario", "ScenarioError", "UsageError", "load_scenario", "network_plan", "scenario_from_dict",
           "simulate", "spawn_network"]

_LAZY = {"simulate": ".core.simulate", "RunResult": ".core.simulate", "NetworkPlan": ".plan",
         "RunOptions": ".plan", "network_plan": ".plan", "spawn_network": ".spawn", "RunFailed": ".supervisor",
         "NetworkResult": ".network_result"}


def __getattr__(name: str):
    """``simulate``, the network API and their results on first use (scipy, subprocesses: not for nodes)."""
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module 'passcoord_ros' has no attribute {name!r}")
