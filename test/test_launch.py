"""The launch file: its plan, its code against stand-ins of ``launch``, and the real thing.

The stand-ins record what the launch file builds and let its callbacks run as launch would
call them: process exits, stop signals through launch's signal manager, the shutdown. The
real thing runs where ``launch_ros`` imports (a full ROS install, or launch and launch_ros
built from source), against an ament prefix the test makes for this checkout.
"""
from __future__ import annotations

import importlib.util
import json
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
import types
import uuid
from pathlib import Path

import pytest

from passcoord_ros.core.scenario import load_scenario, scenario_from_dict
from passcoord_ros.network.launch_plan import LAUNCH_ARGUMENTS, network_nodes

from conftest import CONFIG
from rosutil import ROOT, fresh_domain, ros_env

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


class _LaunchConfiguration:
    def __init__(self, name, default=None):
        self.name, self.default = name, default

    def perform(self, context):
        return context.configurations[self.name]


class _Context:
    """A launch context as the launch file uses it: its arguments, whether it shuts down, its events."""

    def __init__(self, configurations, is_shutdown=False):
        self.configurations, self.is_shutdown, self.emitted = configurations, is_shutdown, []

    def emit_event_sync(self, event):
        self.emitted.append(event)


class _Manager:
    """launch's signal manager: the handler of each signal."""

    def __init__(self):
        self.handlers = {}

    def handle(self, signum, handler):
        old, self.handlers[signum] = self.handlers.get(signum), handler
        return old


def _stand_ins(made: list, manager=None) -> dict[str, types.ModuleType]:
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
    for name in ("OnProcessExit", "OnProcessStart", "OnShutdown"):
        setattr(handlers, name, recorder(name))
    events = types.ModuleType("launch.events")
    events.Shutdown = recorder("Shutdown")
    subs = types.ModuleType("launch.substitutions")
    subs.LaunchConfiguration = _LaunchConfiguration
    utilities = types.ModuleType("launch.utilities")
    management = types.ModuleType("launch.utilities.signal_management")
    management.AsyncSafeSignalManager = type("AsyncSafeSignalManager", (), {
        "_AsyncSafeSignalManager__current": manager})
    utilities.signal_management = management
    launch_ros = types.ModuleType("launch_ros")
    ros_actions = types.ModuleType("launch_ros.actions")
    ros_actions.Node = recorder("Node")
    return {"launch": launch, "launch.actions": actions, "launch.substitutions": subs,
            "launch.event_handlers": handlers, "launch.events": events, "launch.utilities": utilities,
            "launch.utilities.signal_management": management, "launch_ros": launch_ros,
            "launch_ros.actions": ros_actions}


class _Signals:
    """What the launch file does to this process's signals, recorded instead of done."""

    def __init__(self, monkeypatch, mod):
        self.handlers, self.masks, self.threads = {}, [], 0
        monkeypatch.setattr(signal, "signal", lambda sig, handler: self.handlers.__setitem__(sig, handler))
        monkeypatch.setattr(signal, "pthread_sigmask", lambda how, sigs: self.masks.append((how, set(sigs))))
        monkeypatch.setattr(mod, "_hearing_thread", lambda: setattr(self, "threads", self.threads + 1))


def _load_launch_file(monkeypatch, tmp_path, manager=None):
    """The launch file against the stand-ins, its run directories under ``tmp_path``; (module, made)."""
    made: list = []
    for name, module in _stand_ins(made, manager).items():
        monkeypatch.setitem(sys.modules, name, module)
    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path))
    spec = importlib.util.spec_from_file_location("network_launch", LAUNCH_FILE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod, made


def _arguments(**values) -> dict:
    context = {name: default for name, (default, _) in LAUNCH_ARGUMENTS.items()}
    context.update(scenario=str(CONFIG / "inventory.yaml"), **values)
    return context


def _network(ld):
    """The OpaqueFunction that plans the run and returns its actions."""
    return next(a for a in ld.args[0] if a.kind == "OpaqueFunction").kwargs["function"]


def _handlers(entities, kind):
    return [h.args[0] for h in entities if h.kind == "RegisterEventHandler" and h.args[0].kind == kind]


def test_the_launch_file_declares_its_arguments_and_starts_the_plan(monkeypatch, tmp_path):
    mod, made = _load_launch_file(monkeypatch, tmp_path)
    ld = mod.generate_launch_description()
    declared = {a.args[0]: a.kwargs for a in ld.args[0] if a.kind == "DeclareLaunchArgument"}
    assert set(declared) == set(LAUNCH_ARGUMENTS) >= {"foxglove", "record", "bag", "insecure"}
    assert "default_value" not in declared["scenario"]                     # required
    assert declared["mode"]["default_value"] == "lockstep"
    context = _Context(_arguments(mode="realtime"))
    made.clear()
    entities = _network(ld)(context)
    nodes = [n for n in entities if n.kind == "Node"]
    assert [n.kwargs["executable"] for n in nodes] == ["monitor_node"] + ["agent_node"] * 4
    assert [n.kwargs["exec_name"] for n in nodes] == [n.kwargs["executable"] for n in nodes]
    assert all(n.kwargs["package"] == "passcoord_ros" for n in nodes)
    assert [n.kwargs["parameters"][0].get("agent_ids") for n in nodes[1:]] == [[1], [2], [3], [4]]
    exits = _handlers(entities, "OnProcessExit")
    assert [w.kwargs["target_action"] for w in exits] == nodes        # every process's exit is watched
    assert len(_handlers(entities, "OnShutdown")) == 1
    # the rules through the launch file's own callbacks: 4 clean agent exits, then the monitor's
    for w in exits[1:]:
        out = w.kwargs["on_exit"](types.SimpleNamespace(returncode=0), context)
    assert [a.kind for a in out] == ["TimerAction"]                    # the monitor gets its grace
    made.clear()
    out = exits[0].kwargs["on_exit"](types.SimpleNamespace(returncode=0), context)
    assert [a.kind for a in out] == ["EmitEvent", "LogInfo", "OpaqueFunction"]   # shut down; the last line; exit
    assert out[0].kwargs["event"].kwargs["reason"] == "the run ended"
    assert out[1].kwargs["msg"].endswith("summary.json (exit 3)")      # no parts here: no verdict, exit 3


def test_the_launch_file_runs_spawns_options_and_says_insecure_first(monkeypatch, tmp_path):
    from passcoord_ros.network.spawn import insecure_line
    mod, made = _load_launch_file(monkeypatch, tmp_path)
    port = _free_port()
    entities = _network(mod.generate_launch_description())(_Context(_arguments(
        insecure="true", foxglove=str(port), record=str(tmp_path / "run.csv"), bag=str(tmp_path / "bag"))))
    first = entities[0]
    assert first.kind == "LogInfo" and first.kwargs["msg"].startswith(
        "launch: INSECURE: no key, nothing is signed: anyone in ROS domain ")
    assert first.kwargs["msg"].split(": ", 1)[1] == insecure_line(types.SimpleNamespace(
        key=None, domain=int(os.environ.get("ROS_DOMAIN_ID", "0") or 0))).split(": ", 1)[1]
    nodes = [n for n in entities if n.kind == "Node"]
    assert [n.kwargs["executable"] for n in nodes] == ["bag_node", "monitor_node"] + ["agent_node"] * 4 + \
        ["foxglove_node"]
    assert nodes[-1].kwargs["parameters"][0]["port"] == port
    assert all("auth_key_file" not in n.kwargs["parameters"][0] for n in nodes)


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _last(actions):
    """The last line and what the exit action does (with no other child: raises SystemExit)."""
    kinds = [a.kind for a in actions]
    assert kinds[-2:] == ["LogInfo", "OpaqueFunction"], kinds
    return actions[-2].kwargs["msg"], actions[-1].kwargs["function"]


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT", "SIGHUP"])
def test_a_stop_signal_stops_every_node_once_and_the_launch_exits_3(monkeypatch, tmp_path, signame):
    """Each stop signal: one shutdown that sends every node SIGINT; the last line says interrupted; exit 3."""
    manager = _Manager()
    mod, made = _load_launch_file(monkeypatch, tmp_path, manager)
    signals = _Signals(monkeypatch, mod)
    monkeypatch.setattr(mod.shutil, "which", lambda name: f"/usr/bin/{name}")
    context = _Context(_arguments(mode="realtime"))
    entities = _network(mod.generate_launch_description())(context)
    stops = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    assert set(manager.handlers) == set(stops) and set(signals.handlers) == set(stops)   # taken from launch
    assert signals.masks == [(signal.SIG_BLOCK, set(stops))] and signals.threads == 1  # until the nodes started
    nodes = [n for n in entities if n.kind == "Node"]
    assert all(n.kwargs["prefix"][0] == "/usr/bin/setsid " for n in nodes)   # sessions of their own
    for marker in (e for e in entities if e.kind == "OpaqueFunction"):
        assert marker.kwargs["function"](context) is None                  # each will start
    for started in _handlers(entities, "OnProcessStart"):
        started.kwargs["on_start"](None, context)
    assert signals.masks[-1] == (signal.SIG_UNBLOCK, set(stops))            # all started: taken back
    manager.handlers[getattr(signal, signame)](getattr(signal, signame))
    manager.handlers[signal.SIGINT](signal.SIGINT)                          # a second one changes nothing
    assert [(e.kind, e.kwargs) for e in context.emitted] == [
        ("Shutdown", {"reason": f"stopped by {signame}", "due_to_sigint": False})]   # launch sends SIGINT
    (shutdown,) = _handlers(entities, "OnShutdown")
    assert shutdown.kwargs["on_shutdown"](types.SimpleNamespace(reason="stopped by " + signame), context) is None
    exits = _handlers(entities, "OnProcessExit")
    for w in exits[:-1]:
        assert w.kwargs["on_exit"](types.SimpleNamespace(returncode=0), context) is None
    line, leave = _last(exits[-1].kwargs["on_exit"](types.SimpleNamespace(returncode=0), context))
    run_dir = nodes[1].kwargs["parameters"][0]["record_dir"]
    assert line == f"interrupted by {signame}; the agents' parts are in {run_dir}; summary: {run_dir}/summary.json " \
                   "(exit 3)"
    assert json.loads(Path(run_dir, "summary.json").read_text())["status"] == "interrupted"
    monkeypatch.setattr(mod, "live_children", lambda: [12345])
    assert leave(context) is None                   # another process of the launch runs: launch's own status
    monkeypatch.setattr(mod, "live_children", lambda: [])
    with pytest.raises(SystemExit) as leaving:
        leave(context)
    assert leaving.value.code == 3


def test_without_launchs_signal_manager_the_launch_keeps_launchs_own_handling(monkeypatch, tmp_path):
    mod, made = _load_launch_file(monkeypatch, tmp_path, manager=None)
    signals = _Signals(monkeypatch, mod)
    entities = _network(mod.generate_launch_description())(_Context(_arguments()))
    assert signals.handlers == {} and signals.masks == []
    assert all("prefix" not in n.kwargs for n in entities if n.kind == "Node")


def test_a_stop_before_the_launch_file_ran_starts_nothing_and_exits_3(monkeypatch, tmp_path):
    mod, made = _load_launch_file(monkeypatch, tmp_path, _Manager())
    signals = _Signals(monkeypatch, mod)
    context = _Context(_arguments(), is_shutdown=True)
    line, leave = _last(_network(mod.generate_launch_description())(context))
    assert line == "interrupted before the run started: nothing was started (exit 3)"
    assert signals.masks == [] and list(tmp_path.iterdir()) == []            # nothing planned, nothing written
    monkeypatch.setattr(mod, "live_children", lambda: [])
    with pytest.raises(SystemExit):
        leave(context)


def test_a_stop_while_the_nodes_start_ends_with_the_last_line_of_those_that_never_will(monkeypatch, tmp_path):
    """Shut down before the nodes' actions ran: none starts; the launch still says its last line and exits 3."""
    manager = _Manager()
    mod, made = _load_launch_file(monkeypatch, tmp_path, manager)
    signals = _Signals(monkeypatch, mod)
    monkeypatch.setattr(mod.shutil, "which", lambda name: f"/usr/bin/{name}")
    context = _Context(_arguments())
    entities = _network(mod.generate_launch_description())(context)
    manager.handlers[signal.SIGTERM](signal.SIGTERM)
    (shutdown,) = _handlers(entities, "OnShutdown")
    assert shutdown.kwargs["on_shutdown"](types.SimpleNamespace(reason="stopped by SIGTERM"), context) is None
    context.is_shutdown = True
    said = [a for e in entities if e.kind == "OpaqueFunction" for a in e.kwargs["function"](context) or []]
    line, leave = _last(said)
    assert line.startswith("interrupted by SIGTERM before the nodes started; summary: ") and line.endswith("(exit 3)")
    assert signals.masks[-1][0] == signal.SIG_UNBLOCK                        # none will start: taken back


def test_the_real_launch_file_where_launch_ros_imports(monkeypatch, tmp_path):
    pytest.importorskip("launch_ros", reason="launch_ros is not on PyPI: only a full ROS 2 install has it")
    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path))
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
    code = ("import sys, passcoord_ros.nodes.agent_node, passcoord_ros.nodes.monitor_node, passcoord_ros.cli, "
            "passcoord_ros.network.spawn, passcoord_ros.network.launch_plan, passcoord_ros.nodes.entry; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('launch', 'launch_ros')))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


# -- the real launch stack ------------------------------------------------------------------------------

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
#: ``ros2 launch FILE ARGS``, where ros2launch is installed (else the LaunchService above, as it runs one).
ROS2 = "import sys; from ros2cli.cli import main; sys.exit(main())"


def _console_scripts() -> dict[str, str]:
    """setup.py's console scripts of the nodes: executable -> ``module:function``."""
    import re
    text = (ROOT / "setup.py").read_text()
    return dict(re.findall(r'"(\w+_node) = (passcoord_ros\.\w+:\w+)"', text))


def _ament_prefix(tmp_path: Path) -> Path:
    """An ament prefix of this checkout, as colcon would install it.

    The index marker, the launch file, and the nodes as setuptools writes their console
    scripts from setup.py's entry points.
    """
    prefix = tmp_path / "prefix"
    index = prefix / "share" / "ament_index" / "resource_index" / "packages"
    index.mkdir(parents=True)
    (index / "passcoord_ros").write_text("")
    (prefix / "share" / "passcoord_ros" / "launch").mkdir(parents=True)
    (prefix / "share" / "passcoord_ros" / "launch" / LAUNCH_FILE.name).write_text(LAUNCH_FILE.read_text())
    lib = prefix / "lib" / "passcoord_ros"
    lib.mkdir(parents=True)
    for exe, target in _console_scripts().items():
        module, function = target.split(":")
        (lib / exe).write_text(f"#!{sys.executable}\nimport sys\nfrom {module} import {function}\n"
                               f"sys.exit({function}())\n")
        (lib / exe).chmod(0o755)
    return prefix


def _marked(mark: str) -> list[int]:
    """The live processes whose environment carries ``mark`` (everything the launch started)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and f"PASSCOORD_TEST_MARK={mark}".encode() in (entry / "environ").read_bytes():
                found.append(int(entry.name))
        except OSError:
            pass
    return found


class RealLaunch:
    """``ros2 launch`` of the launch file in a process group of its own, its output read line by line."""

    def __init__(self, tmp_path: Path, *arguments: str) -> None:
        pytest.importorskip("launch_ros", reason="launch_ros is not on PyPI: only a full ROS 2 install has it")
        self.mark = uuid.uuid4().hex
        env = ros_env()
        env.update(ROS_DOMAIN_ID=str(fresh_domain()), PASSCOORD_TEST_MARK=self.mark, TMPDIR=str(tmp_path),
                   ROS_LOG_DIR=str(tmp_path / "ros_log"), AMENT_PREFIX_PATH=os.pathsep.join(
                       [str(_ament_prefix(tmp_path))] + [p for p in [env.get("AMENT_PREFIX_PATH")] if p]))
        how = [ROS2, "launch"] if importlib.util.find_spec("ros2launch") else [RUN_LAUNCH]
        self.proc = subprocess.Popen([sys.executable, "-c", *how, str(LAUNCH_FILE), *arguments], cwd=ROOT, env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     start_new_session=True)
        self.lines: list[str] = []
        self._queue: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self._queue.put(line.rstrip("\n"))
        self._queue.put(None)

    def wait_for(self, predicate, timeout: float) -> bool:
        """Read the output until ``predicate(lines so far)`` holds; False if the launch ended or time ran out."""
        deadline = time.monotonic() + timeout
        while not predicate(self.lines):
            try:
                line = self._queue.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                return False
            if line is None:
                return False
            self.lines.append(line)
        return True

    def finish(self, timeout: float) -> tuple[int, list[str]]:
        """The exit status and every line; nothing the launch started may outlive it."""
        try:
            self.wait_for(lambda lines: False, timeout)
            code = self.proc.wait(timeout=10)
        finally:
            left = _marked(self.mark)
            for pid in left + [self.proc.pid]:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        assert not left, f"processes left running: {left}\n" + "\n".join(self.lines[-20:])
        return code, [line for line in self.lines if line.strip()]


def _pair(tmp_path: Path) -> Path:
    """Two integrators that converge within 10 s of simulated time (1000 steps)."""
    path = tmp_path / "pair.yaml"
    scenario_from_dict({"version": 1, "name": "pair", "graph": {"edges": [[1, 2]]}, "controller": {"gamma": 1.0},
                        "time": {"dt": 0.01, "t_final": 10.0},
                        "agents": [{"id": i, "plant": {"type": "integrator"}, "resource": float(i),
                                    "cost": {"type": "quadratic", "a": 1.0}} for i in (1, 2)]}).save(path)
    return path


@pytest.mark.parametrize("case", ["not converged", "converged"])
def test_the_real_launch_exits_with_the_runs_status_and_names_its_summary_last(tmp_path, case):
    """``ros2 launch``: ends by itself, its last line the verdict and the summary file, its status the run's."""
    from passcoord_ros.core.simulate import simulate
    path = CONFIG / "inventory.yaml" if case == "not converged" else _pair(tmp_path)
    t_final = 2.0 if case == "not converged" else 10.0
    record = tmp_path / "run.csv"
    launch = RealLaunch(tmp_path, f"scenario:={path}", f"t_final:={t_final:g}", f"record:={record}")
    code, lines = launch.finish(180)
    scn = load_scenario(path).with_t_final(t_final)
    ref = simulate(scn)
    verdict = "converged" if ref.converged else "NOT converged"
    assert (case == "converged") == ref.converged
    summary = Path(lines[-1].rsplit("summary: ", 1)[-1].rsplit(" (exit", 1)[0])
    assert lines[-1].endswith(f"{scn.name}: t = {t_final:g} s, {scn.steps} steps: max |y_i - y_i*| = "
                              f"{ref.max_abs_error:.3g} (tolerance {scn.tolerance:g}): {verdict}; summary: {summary} "
                              f"(exit {0 if ref.converged else 1})"), lines[-5:]
    assert code == (0 if ref.converged else 1), lines[-5:]
    facts = json.loads(summary.read_text())
    assert (facts["status"], facts["exit_code"], facts["max_abs_error"]) == (case, code, ref.max_abs_error)
    assert len(record.read_text().splitlines()) == 1 + (scn.steps + 1) * len(scn.ids)
    assert "Traceback" not in "\n".join(lines) and not [x for x in lines if "[ERROR]" in x], lines


@pytest.mark.serial
@pytest.mark.parametrize("signame, target, moment", [
    ("SIGTERM", "launch", "running"), ("SIGINT", "group", "starting"),
    ("SIGINT", "launch", "running"), ("SIGTERM", "group", "starting"),
])
def test_a_stop_signal_to_the_real_launch_ends_every_node_cleanly(tmp_path, signame, target, moment):
    """SIGINT or SIGTERM to ``ros2 launch`` or its process group, while the nodes start or run.

    Each node stops cleanly (no traceback, no ``[ERROR]``), nothing is left running, the
    last line says interrupted, exit 3.
    """
    launch = RealLaunch(tmp_path, f"scenario:={CONFIG / 'inventory.yaml'}", "mode:=realtime", "t_final:=60")
    n_nodes = 5
    if moment == "starting":    # every node spawned: each is still importing, or just started
        event = (lambda lines: sum("process started with pid" in x for x in lines) == n_nodes)
    else:                       # the monitor reports the run
        event = (lambda lines: any("progress: t = " in x for x in lines))
    assert launch.wait_for(event, 120), launch.lines[-20:]
    sig = getattr(signal, signame)
    if target == "group":
        os.killpg(launch.proc.pid, sig)
    else:
        launch.proc.send_signal(sig)
    code, lines = launch.finish(60)
    text = "\n".join(lines)
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text[-3000:]
    assert not [x for x in lines if "[ERROR]" in x], text[-3000:]
    assert sum("process has finished cleanly" in x for x in lines) == n_nodes, text[-3000:]
    assert lines[-1].startswith(f"[INFO] [launch.user]: interrupted by {signame}") and "parts are in" in lines[-1] \
        or lines[-1].endswith("before the nodes started"), lines[-3:]
    assert code == 3, lines[-3:]
    summary = Path(lines[-1].rsplit("summary: ", 1)[-1].rsplit(" (exit", 1)[0])
    assert json.loads(summary.read_text())["status"] == "interrupted"
