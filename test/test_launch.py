"""The launch file: its plan, its code against stand-ins of ``launch``, and the real thing.

The real thing runs where ``launch_ros`` imports (a full ROS install).
"""
from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

import pytest

from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.launch_plan import LAUNCH_ARGUMENTS, network_nodes

from conftest import CONFIG
from rosutil import ROOT

LAUNCH_FILE = ROOT / "launch" / "network.launch.py"


def test_the_plan_starts_every_agent_of_the_scenario_and_the_monitor():
    specs = network_nodes(str(CONFIG / "inventory.yaml"), mode="realtime", t_final=10.0)
    agents = [s for s in specs if s.executable == "agent_node"]
    assert [s.parameters["agent_ids"] for s in agents] == [[1], [2], [3], [4]]
    assert {s.parameters["run_id"] for s in agents} == {agents[0].parameters["run_id"]}   # one run
    assert all(s.parameters["mode"] == "realtime" and s.parameters["t_final"] == 10.0 for s in agents)
    monitor = [s for s in specs if s.executable == "monitor_node"]
    assert len(monitor) == 1 and monitor[0].parameters["exit_when_done"] is True
    assert Path(monitor[0].parameters["scenario"]).is_absolute()
    grouped = network_nodes(str(CONFIG / "inventory.yaml"), agents_per_process=3, monitor=False)
    scn = load_scenario(CONFIG / "inventory.yaml")
    assert [s.parameters["agent_ids"] for s in grouped] == [sorted(g) for g in scn.graph.groups(3)]
    assert network_nodes(str(CONFIG / "inventory.yaml"), run_id=7)[-1].parameters["run_id"] == 7


def _stand_ins(made: list) -> dict[str, types.ModuleType]:
    """Minimal ``launch`` / ``launch_ros`` modules that record what the launch file builds."""
    def recorder(kind):
        def make(*args, **kwargs):
            obj = types.SimpleNamespace(kind=kind, args=args, kwargs=kwargs)
            made.append(obj)
            return obj
        return make
    launch = types.ModuleType("launch")
    launch.LaunchDescription = recorder("LaunchDescription")
    actions = types.ModuleType("launch.actions")
    for name in ("DeclareLaunchArgument", "OpaqueFunction", "EmitEvent", "LogInfo", "RegisterEventHandler",
                 "TimerAction"):
        setattr(actions, name, recorder(name))
    handlers = types.ModuleType("launch.event_handlers")
    handlers.OnProcessExit = recorder("OnProcessExit")
    handlers.OnShutdown = recorder("OnShutdown")
    events = types.ModuleType("launch.events")
    events.Shutdown = recorder("Shutdown")
    subs = types.ModuleType("launch.substitutions")

    class LaunchConfiguration:
        def __init__(self, name):
            self.name = name

        def perform(self, context):
            return context[self.name]
    subs.LaunchConfiguration = LaunchConfiguration
    launch_ros = types.ModuleType("launch_ros")
    ros_actions = types.ModuleType("launch_ros.actions")
    ros_actions.Node = recorder("Node")
    return {"launch": launch, "launch.actions": actions, "launch.substitutions": subs,
            "launch.event_handlers": handlers, "launch.events": events,
            "launch_ros": launch_ros, "launch_ros.actions": ros_actions}


def test_the_launch_file_declares_its_arguments_and_starts_the_plan(monkeypatch):
    made: list = []
    for name, module in _stand_ins(made).items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("network_launch", LAUNCH_FILE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ld = mod.generate_launch_description()
    declared = {a.args[0]: a.kwargs for a in ld.args[0] if a.kind == "DeclareLaunchArgument"}
    assert set(declared) == set(LAUNCH_ARGUMENTS)
    assert "default_value" not in declared["scenario"]                     # required
    assert declared["mode"]["default_value"] == "lockstep"
    opaque = next(a for a in ld.args[0] if a.kind == "OpaqueFunction")
    context = {name: default for name, (default, _) in LAUNCH_ARGUMENTS.items()}
    context.update(scenario=str(CONFIG / "inventory.yaml"), mode="realtime")
    made.clear()
    entities = opaque.kwargs["function"](context)
    nodes = [n for n in entities if n.kind == "Node"]
    assert [n.kwargs["executable"] for n in nodes] == ["monitor_node"] + ["agent_node"] * 4
    assert all(n.kwargs["package"] == "passcoord_ros" for n in nodes)
    assert [n.kwargs["parameters"][0].get("agent_ids") for n in nodes[1:]] == [[1], [2], [3], [4]]
    watched = [h.args[0] for h in entities if h.kind == "RegisterEventHandler"]
    exits = [w for w in watched if w.kind == "OnProcessExit"]
    assert [w.kwargs["target_action"] for w in exits] == nodes        # every process's exit is watched
    assert sum(w.kind == "OnShutdown" for w in watched) == 1
    # the rules through the launch file's own callbacks: 4 clean agent exits, then the monitor's
    for w in exits[1:]:
        out = w.kwargs["on_exit"](types.SimpleNamespace(returncode=0), context)
    assert [a.kind for a in out] == ["TimerAction"]                    # the monitor gets its grace
    made.clear()
    out = exits[0].kwargs["on_exit"](types.SimpleNamespace(returncode=0), context)
    assert [a.kind for a in out] == ["EmitEvent", "LogInfo"]           # shut down; the verdict last
    assert out[0].kwargs["event"].kwargs["reason"] == "the run ended"


def test_the_real_launch_file_where_launch_ros_imports():
    pytest.importorskip("launch_ros", reason="launch_ros is not on PyPI: only a full ROS 2 install has it")
    from launch import LaunchContext
    from launch.actions import DeclareLaunchArgument, OpaqueFunction
    spec = importlib.util.spec_from_file_location("network_launch", LAUNCH_FILE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ld = mod.generate_launch_description()
    names = {e.name for e in ld.entities if isinstance(e, DeclareLaunchArgument)}
    assert names == set(LAUNCH_ARGUMENTS)
    context = LaunchContext()
    context.launch_configurations.update({k: v for k, (v, _) in LAUNCH_ARGUMENTS.items()})
    context.launch_configurations["scenario"] = str(CONFIG / "inventory.yaml")
    opaque = next(e for e in ld.entities if isinstance(e, OpaqueFunction))
    from launch_ros.actions import Node
    nodes = [e for e in opaque.execute(context) if isinstance(e, Node)]
    assert len(nodes) == 5


def test_the_package_does_not_import_launch_at_run_time():
    import subprocess
    code = ("import sys, passcoord_ros.agent_node, passcoord_ros.monitor_node, passcoord_ros.cli, "
            "passcoord_ros.spawn, passcoord_ros.launch_plan; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('launch', 'launch_ros')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


RUN_LAUNCH = """
import sys
import launch
from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
service = launch.LaunchService()
service.include_launch_description(launch.LaunchDescription([IncludeLaunchDescription(
    PythonLaunchDescriptionSource(sys.argv[1]), launch_arguments=[a.split(":=", 1) for a in sys.argv[2:]])]))
sys.exit(service.run())
"""


def test_the_real_launch_ends_by_itself_with_the_verdict_last():
    """``ros2 launch passcoord_ros network.launch.py``: ends when the run ends, its last line the verdict."""
    pytest.importorskip("launch_ros", reason="launch_ros is not on PyPI: only a full ROS 2 install has it")
    import subprocess
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    try:
        get_package_prefix("passcoord_ros")
    except PackageNotFoundError:
        pytest.skip("passcoord_ros is not installed in an ament prefix (colcon build)")
    from passcoord_ros.core.simulate import simulate
    from rosutil import fresh_domain, ros_env
    env = dict(ros_env(), ROS_DOMAIN_ID=str(fresh_domain()))
    out = subprocess.run([sys.executable, "-c", RUN_LAUNCH, str(LAUNCH_FILE), f"scenario:={CONFIG / 'inventory.yaml'}",
                          "t_final:=2"], env=env, capture_output=True, text=True, timeout=180)
    ref = simulate(load_scenario(CONFIG / "inventory.yaml").with_t_final(2.0))
    lines = [x for x in (out.stdout + out.stderr).splitlines() if x.strip()]
    assert out.returncode == 0, lines[-10:]
    assert lines[-1].endswith(f"inventory: t = 2 s, 200 steps: max |y_i - y_i*| = {ref.max_abs_error:.3g} "
                              f"(tolerance 1e-06): NOT converged"), lines[-5:]
    assert "Traceback" not in out.stdout + out.stderr
