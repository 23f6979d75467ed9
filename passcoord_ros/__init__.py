"""passcoord_ros: passivity-based distributed optimal coordination (Tang & Yi) on ROS 2.

The numerical core, :mod:`passcoord_ros.core`, imports without rclpy; the ROS
layer (agent and monitor nodes, spawn) lives beside it. The public Python API::

    from passcoord_ros import load_scenario, scenario_from_dict, simulate
    from passcoord_ros import RunOptions, network_plan, spawn_network   # the ROS 2 network
"""
__version__ = "0.1.0"
__all__ = ["ModelError", "NetworkPlan", "NetworkResult", "PasscoordError", "RunFailed", "RunOptions", "RunResult",
           "Scenario", "ScenarioError", "UsageError", "load_scenario", "network_plan", "scenario_from_dict",
           "simulate", "spawn_network"]

#: Every public name is imported on first use, so ``import passcoord_ros`` costs nothing: an executable
#: (:mod:`.nodes.entry`) takes a stop signal quietly from its first line on, before numpy and rclpy load.
_LAZY = {"ModelError": ".core.errors", "PasscoordError": ".core.errors", "ScenarioError": ".core.errors",
         "UsageError": ".core.errors", "Scenario": ".core.scenario", "load_scenario": ".core.scenario",
         "scenario_from_dict": ".core.scenario", "simulate": ".core.simulate", "RunResult": ".core.simulate",
         "NetworkPlan": ".network.plan", "RunOptions": ".network.plan", "network_plan": ".network.plan",
         "spawn_network": ".network.spawn", "RunFailed": ".network.supervisor",
         "NetworkResult": ".network.network_result"}


def __getattr__(name: str):
    """The public names on first use (numpy, scipy, subprocesses: nothing a bare import needs)."""
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module 'passcoord_ros' has no attribute {name!r}")


def __dir__() -> list[str]:
    """The public names (:data:`__all__`) beside the module's own."""
    return sorted(set(globals()) | set(__all__))
