"""Start a scenario's network: ``ros2 launch passcoord_ros network.launch.py scenario:=FILE``.

For full ROS 2 installs; without one, ``passcoord spawn`` runs the same plan
(:func:`passcoord_ros.launch_plan.launch_plan`: agents, plant nodes of simulated
``type: topic`` plants, the recorder, the monitor with ``exit_when_done``). The launch
ends by itself: when the agents and the monitor have ended (last line: the verdict),
or at once when a process fails (last line: the failure).
"""
from launch import LaunchDescription
from launch.actions import (DeclareLaunchArgument, EmitEvent, LogInfo, OpaqueFunction, RegisterEventHandler,
                            TimerAction)
from launch.event_handlers import OnProcessExit, OnShutdown
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from passcoord_ros.launch_plan import LAUNCH_ARGUMENTS, LaunchEnd, launch_plan, node_specs, prepare


def _actions(end, decided):
    """The launch actions of the rules' decisions (:meth:`LaunchEnd.exited`)."""
    out = []
    for kind, value in decided:
        if kind == "shutdown":
            out.append(EmitEvent(event=Shutdown(reason=value)))
        elif kind == "shutdown_in":
            out.append(TimerAction(period=value, actions=[OpaqueFunction(
                function=lambda context: _actions(end, end.timer_fired()))]))
        else:
            out.append(LogInfo(msg=value))
    return out


def _ending(end, label):
    """The on_exit callback of one process: end the launch, and say its last line, as the rules say."""
    return lambda event, context: _actions(end, end.exited(label, event.returncode)) or None


def _network(context):
    plan = launch_plan({name: LaunchConfiguration(name).perform(context) for name in LAUNCH_ARGUMENTS})
    prepare(plan)
    end = LaunchEnd(plan)
    actions = [RegisterEventHandler(OnShutdown(on_shutdown=lambda event, context: end.interrupted()))]
    for spec in node_specs(plan):
        node = Node(package="passcoord_ros", executable=spec.executable, parameters=[spec.parameters],
                    output="screen", emulate_tty=False)   # no tty: the monitor prints no \r progress line
        actions += [node, RegisterEventHandler(OnProcessExit(target_action=node, on_exit=_ending(end, spec.label)))]
    return actions


def generate_launch_description():
    """The launch arguments and the network they plan."""
    return LaunchDescription(
        [DeclareLaunchArgument(name, description=text, **({"default_value": default} if default else {}))
         for name, (default, text) in LAUNCH_ARGUMENTS.items()]   # no default: required (scenario)
        + [OpaqueFunction(function=_network)])
