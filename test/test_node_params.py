"""Bad ROS parameters of the nodes: one `error:` line, exit 2, no traceback, nothing started."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rosutil import ROOT, fresh_domain, ros_env

INV = str(ROOT / "config" / "inventory.yaml")


@pytest.mark.parametrize("node,params,fragment", [
    ("agent_node", ["scenario:=" + INV, "agent_id:=99"], "parameter agent_id: 99 is not in inventory.yaml"),
    ("agent_node", ["scenario:=nope.yaml", "agent_id:=1"], "nope.yaml: no such file"),
    ("agent_node", ["agent_id:=1"], "parameter scenario is required"),
    ("agent_node", ["scenario:=" + INV], "parameter agent_id (or agent_ids) is required"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "mode:=fast"],
     "parameter mode: must be one of lockstep, realtime"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "executor:=multi"],
     "parameter executor: must be one of waitset, events, single"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "t_final:=0.015"], "multiple of dt"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "auth_key_file:=/nonexistent/key"], "/nonexistent/key"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "mode:=realtime", "start_time:=99999999999.0"],
     "parameter start_time: "),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "mode:=realtime", "priority:=100"], "priority"),
    ("agent_node", ["scenario:=" + INV, "agent_id:=1", "mode:=realtime", "start_together:=true"],
     "parameter start_together: needs record_dir"),
    ("agent_node", ["scenario:=" + INV, "agent_ids:=[1,2]", "bundle_layout:=[1,2,0,3]"],
     "parameter bundle_layout: process [3] has one agent"),
    ("agent_node", ["scenario:=" + INV, "agent_ids:=[1,2]", "bundle_layout:=[1,2,3,0,4,5]"],
     "parameter bundle_layout: agent 5 is not in the scenario"),
    ("agent_node", ["scenario:=" + INV, "agent_ids:=[1,2]", "bundle_layout:=[1,3,0,2,4]"],
     "this process runs agents [1, 2], the layout lists [[1, 3], [2, 4]]"),
    ("agent_node", ["scenario:=" + INV, "agent_ids:=[1,2]", "bundle_layout:=[1,2,0,3,4]", "batch:=false"],
     "whose agents do not step as one batch"),
    ("agent_node", ["scenario:=" + INV, "agent_ids:=[1,2]", "bundle_layout:=[1,2,0,3,4]", "mode:=realtime"],
     "parameter bundle_layout: lockstep only"),
    ("monitor_node", ["scenario:=nope.yaml"], "nope.yaml: no such file"),
], ids=lambda v: v if isinstance(v, str) and len(v) < 14 else None)
def test_bad_node_parameter_is_one_line(node, params, fragment):
    args = [sys.executable, "-m", f"passcoord_ros.nodes.{node}", "--ros-args"]
    for p in params:
        args += ["-p", p]
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(fresh_domain())
    res = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], res.stderr
    assert "Traceback" not in res.stderr + res.stdout


EXECUTABLES = ("agent_node", "monitor_node", "plant_node", "bag_node", "foxglove_node")


@pytest.mark.parametrize("exe", EXECUTABLES)
@pytest.mark.parametrize("how", ["module", "console_script"])
def test_every_executable_answers_help_with_its_usage_and_parameters(exe, how):
    from passcoord_ros.node_params import NODES
    script = Path(sys.executable).parent / exe
    if how == "console_script" and not script.exists():
        pytest.skip(f"{exe} not installed as a console script (pip install -e . installs it)")
    cmd = [str(script)] if how == "console_script" else [sys.executable, "-m", f"passcoord_ros.nodes.{exe}"]
    env = ros_env()
    env["ROS_DOMAIN_ID"] = str(fresh_domain())
    res = subprocess.run([*cmd, "--help"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert res.stdout.startswith(f"usage: ros2 run passcoord_ros {exe} --ros-args -p scenario:=FILE")
    schema, _ = NODES[exe]
    for p in schema:
        assert f"  {p.name} " in res.stdout and p.description in res.stdout and p.range_text in res.stdout


def test_every_parameter_has_a_documented_range_and_one_meaning_across_nodes():
    from passcoord_ros.node_params import ALL, NODES
    for schema, _ in NODES.values():
        for p in schema:
            assert p.range_text, p.name
            same = ALL[p.name]
            assert (p.kind, p.low, p.high, p.choices, p.default) == \
                (same.kind, same.low, same.high, same.choices, same.default), p.name


@pytest.mark.parametrize("name,value,fragment", [
    ("telemetry_every", 2 ** 31, "parameter telemetry_every: must be in [0, 2147483647] (got 2147483648)"),
    ("speed", 1e9, "parameter speed: must be in [0.001, 1000] (got 1000000000.0)"),
    ("delay_s", 1e9, "parameter delay_s: must be in [0, 60]"),
    ("domain_id", 999, "parameter domain_id: must be in [0, 232] (got 999)"),
    ("domain_id", -1, "parameter domain_id: must be in [0, 232] (got -1)"),
    ("port", 70000, "parameter port: must be in [0, 65535]"),
    ("mode", "fast", "parameter mode: must be one of lockstep, realtime (got 'fast')"),
    ("record_every", 0, "parameter record_every: must be in [1, 2147483647] (got 0)"),
    ("agent_id", True, "parameter agent_id: expected integer (got True)"),
    ("speed", float("nan"), "parameter speed: must be in"),
    ("stal_timeout", 1.0, "unknown parameter 'stal_timeout'"),
])
def test_check_value_refuses_out_of_range_in_one_line(name, value, fragment):
    from passcoord_ros.core.errors import UsageError
    from passcoord_ros.node_params import check_value
    with pytest.raises(UsageError) as err:
        check_value(name, value)
    assert str(err.value).startswith(fragment) and "\n" not in str(err.value)


@pytest.mark.parametrize("name,value", [("telemetry_every", 0), ("speed", 4), ("delay_s", 0.5), ("domain_id", 232),
                                        ("domain_id", 0), ("port", 8765), ("t_final", 10)])
def test_check_value_takes_values_in_range(name, value):
    from passcoord_ros.node_params import check_value
    assert check_value(name, value) is None


def _console_scripts() -> dict[str, str]:
    """setup.py's console scripts of the nodes (what ``ros2 run`` and ``ros2 launch`` start): exe -> module:function."""
    import re
    return dict(re.findall(r'"(\w+_node) = (passcoord_ros\.[\w.]+:\w+)"', (ROOT / "setup.py").read_text()))


def _as_console_script(exe: str) -> list[str]:
    module, function = _console_scripts()[exe].split(":")
    return [sys.executable, "-c", f"import sys; from {module} import {function}; sys.exit({function}())"]


HELP_FLAGS = {"ros-args--help": ["--ros-args", "--help"], "ros-args-h": ["--ros-args", "-h"], "h": ["-h"],
              "after-a-param": ["--ros-args", "-p", "scenario:=x.yaml", "--help"]}


@pytest.mark.parametrize("exe", EXECUTABLES)
@pytest.mark.parametrize("flags", HELP_FLAGS.values(), ids=HELP_FLAGS.keys())
def test_every_executable_as_ros2_run_starts_it_answers_ros_args_help(exe, flags):
    """``ros2 run passcoord_ros EXE --ros-args --help``: the usage, exit 0 (rcl would refuse --help: a traceback)."""
    from passcoord_ros.node_params import NODES
    assert set(_console_scripts()) == set(EXECUTABLES)
    env = dict(ros_env(), ROS_DOMAIN_ID=str(fresh_domain()))
    res = subprocess.run([*_as_console_script(exe), *flags], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert res.stdout.startswith(f"usage: ros2 run passcoord_ros {exe} --ros-args -p scenario:=FILE")
    assert all(f"  {p.name} " in res.stdout for p in NODES[exe][0])


@pytest.mark.parametrize("exe", ["agent_node", "monitor_node", "plant_node", "bag_node", "foxglove_node"])
def test_every_node_module_answers_ros_args_help_too(exe):
    env = dict(ros_env(), ROS_DOMAIN_ID=str(fresh_domain()))
    res = subprocess.run([sys.executable, "-m", f"passcoord_ros.nodes.{exe}", "--ros-args", "--help"], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert res.stdout.startswith(f"usage: ros2 run passcoord_ros {exe}")


def test_help_is_asked_outside_or_inside_the_ros_arguments():
    from passcoord_ros.node_params import wants_help
    assert wants_help(["--help"]) and wants_help(["--ros-args", "--help"])
    assert wants_help(["--ros-args", "-p", "a:=1", "-h"])
    assert not wants_help(["--ros-args", "-p", "scenario:=help.yaml"]) and not wants_help([])


@pytest.mark.parametrize("exe", ["monitor_node", "agent_node"])
@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_a_stop_while_the_interpreter_starts_is_one_line_and_exit_0(exe, signame):
    """A stop that reaches a node before it could handle one is one line and exit 0.

    It waits, blocked, as a launch starts its nodes, and the entry point takes it quietly
    (a Ctrl-C was a KeyboardInterrupt traceback).
    """
    import signal
    stops = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    env = dict(ros_env(), ROS_DOMAIN_ID=str(fresh_domain()))
    proc = subprocess.Popen([*_as_console_script(exe), "--ros-args", "-p", f"scenario:={INV}", "-p", "agent_id:=1"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.pthread_sigmask(signal.SIG_BLOCK, stops))
    proc.send_signal(getattr(signal, signame))      # pending until the entry point takes it
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert err == f"stopped by {signame} while starting\n" and out == ""
