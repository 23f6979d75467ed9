"""The ROS-free numerical core: graph, costs, plants, sensor, observer, step, optimum, simulator."""
from .errors import ModelError, PasscoordError, ScenarioError
from .scenario import Scenario, load_scenario

__all__ = ["ModelError", "PasscoordError", "Scenario", "ScenarioError", "load_scenario"]
