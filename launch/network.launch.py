"""Start a scenario's agents and the monitor: ``ros2 launch passcoord_ros network.launch.py scenario:=FILE``.

For full ROS 2 installs; without one, ``passcoord spawn`` starts the same nodes.
Agent ids come from the scenario; every agent node names itself ``/<scenario>/agent_<i>``.
"""
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from passcoord_ros.launch_plan import LAUNCH_ARGUMENTS, network_nodes


def _network(context):
    arg = {name: LaunchConfiguration(name).perform(context) for name in LAUNCH_ARGUMENTS}
    specs = network_nodes(arg["scenario"], arg["mode"], float(arg["t_final"]), float(arg["speed"]),
                          int(arg["agents_per_process"]), int(arg["run_id"]),
                          arg["monitor"].lower() in ("true", "1", "yes"))
    return [Node(package="passcoord_ros", executable=spec.executable, parameters=[spec.parameters],
                 output="screen", emulate_tty=True) for spec in specs]


def generate_launch_description():
    return LaunchDescription(
        [DeclareLaunchArgument(name, description=text, **({"default_value": default} if default else {}))
         for name, (default, text) in LAUNCH_ARGUMENTS.items()]   # no default: required (scenario)
        + [OpaqueFunction(function=_network)])
