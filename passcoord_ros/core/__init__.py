"""The ROS-free numerical core: graph, costs, plants, sensor, observer, step, optimum, simulator.

Its names are imported on first use, so importing a light module of the package
(``core.errors``) does not load numpy.
"""
__all__ = ["ModelError", "PasscoordError", "Scenario", "ScenarioError", "load_scenario"]

_LAZY = {"ModelError": ".errors", "PasscoordError": ".errors", "ScenarioError": ".errors",
         "Scenario": ".scenario", "load_scenario": ".scenario"}


def __getattr__(name: str):
    """The public names on first use."""
    if name in _LAZY:
        import importlib
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module 'passcoord_ros.core' has no attribute {name!r}")


def __dir__() -> list[str]:
    """The public names (:data:`__all__`) beside the module's own."""
    return sorted(set(globals()) | set(__all__))
