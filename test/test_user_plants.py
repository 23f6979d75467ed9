"""A user's plant code (``type: python``) runs with a time budget and cannot end the process.

SystemExit, KeyboardInterrupt and endless loops from user code become one line naming the agent and
the method: exit 2 while the scenario is checked, 3 when a run fails (simulate or the nodes), never
exit 0 and never a hang (every subprocess here has a timeout).
"""
from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import yaml

from passcoord_ros.core.errors import ScenarioError
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.usercode import UserCodeError, call

from conftest import CONFIG
from rosutil import ROOT, finish, fresh_domain, ros_env, start_passcoord

PLANT = '''
import numpy as np
from passcoord_ros.core.plants import Plant

if MODE == "import_exit":
    raise SystemExit(0)


class Tricky(Plant):
    """An inventory x' = -x + u whose methods misbehave on demand."""
    lipschitz = 1.0

    def __init__(self, scale=1.0):
        self.scale = scale

    def dynamics(self, x, u):
        if x[0] > 4.0:
            if MODE == "exit":
                raise SystemExit(0)
            if MODE == "interrupt":
                raise KeyboardInterrupt
            if MODE == "spin":
                while True:
                    pass
        return np.array([-x[0] + u])

    def steady_state(self, r):
        if MODE == "steady_spin":
            while True:
                pass
        if MODE == "stubborn":
            while True:
                try:
                    while True:
                        pass
                except BaseException:
                    pass
        return np.array([r]), r

    def steady_input(self, r):
        return r
'''


def scenario(tmp_path: Path, mode: str, budget: float | None = 1.0) -> Path:
    """inventory.yaml with agent 1 on the Tricky plant, started at x = 3.9 (it passes 4 in the first steps)."""
    (tmp_path / "tricky.py").write_text(f"MODE = {mode!r}\n" + PLANT)
    raw = yaml.safe_load((CONFIG / "inventory.yaml").read_text())
    raw["graph"] = {"edges": yaml.safe_load((CONFIG / "graphs" / "fig1.yaml").read_text())["edges"]}
    raw["agents"][0]["plant"] = {"type": "python", "class": "tricky:Tricky"}
    if budget is not None:
        raw["agents"][0]["plant"]["budget"] = budget
    raw["agents"][0]["initial"] = {"x": [3.9]}
    path = tmp_path / "tricky.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def cli(*args: str, timeout: float = 60, sigint_ignored: bool = False) -> subprocess.CompletedProcess:
    ignore = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if sigint_ignored else None
    return subprocess.run([sys.executable, "-m", "passcoord_ros.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout, preexec_fn=ignore)


@pytest.mark.parametrize("mode,what", [("exit", "raised SystemExit: 0"),
                                       ("interrupt", "raised KeyboardInterrupt"),
                                       ("spin", "did not return within 1 s (an endless loop?)")])
@pytest.mark.parametrize("sigint", ["handled", "ignored"])
def test_user_code_that_exits_interrupts_or_loops_mid_run_fails_simulate_in_one_line(tmp_path, mode, what, sigint):
    """Also where SIGINT is ignored, as in a job a shell starts in the background (CI runners do).

    There no Ctrl-C can raise KeyboardInterrupt; it used to be taken for one ("interrupted").
    """
    proc = cli("simulate", str(scenario(tmp_path, mode)), "--t-final", "5", "--json",
               sigint_ignored=sigint == "ignored")
    assert proc.returncode == 3 and proc.stdout == ""
    assert proc.stderr.splitlines() == [f"error: tricky.yaml: agent 1's plant at t = 0.02: dynamics() {what}"]


def test_the_exact_scheme_names_the_plant_too(tmp_path):
    proc = cli("simulate", str(scenario(tmp_path, "exit")), "--t-final", "5", "--json", "--scheme", "exact")
    assert proc.returncode == 3 and proc.stdout == ""
    assert proc.stderr.splitlines() == ["error: tricky.yaml: agent 1's plant on [0, 5]: dynamics() raised "
                                        "SystemExit: 0"]


def test_an_endless_loop_in_steady_state_is_refused_by_check_within_its_budget(tmp_path):
    proc = cli("check", str(scenario(tmp_path, "steady_spin")))
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines() == ["error: tricky.yaml: agents[0].plant: agent 1: checking the plant at "
                                        "r = 1: steady_state() did not return within 1 s (an endless loop?)"]


def test_a_loop_that_swallows_the_interruption_still_ends_check_with_one_line(tmp_path):
    proc = cli("check", str(scenario(tmp_path, "stubborn")))
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines() == ["error: agent 1's plant: steady_state() did not return within 1 s and "
                                        "could not be interrupted (exit 2)"]


def test_systemexit_while_importing_the_module_is_a_scenario_error(tmp_path):
    proc = cli("check", str(scenario(tmp_path, "import_exit")))
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.splitlines() == ["error: tricky.yaml: agents[0].plant.class: agent 1: cannot import module "
                                        "'tricky': the module raised SystemExit: 0"]


@pytest.mark.parametrize("budget,fragment", [(-1, "must be > 0"), (1e5, "must be at most 3600 s"),
                                             ("soon", "must be a number")])
def test_a_bad_budget_is_refused(tmp_path, budget, fragment):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(scenario(tmp_path, "none", budget))
    assert exc.value.field == "agents[0].plant.budget" and fragment in exc.value.message


def test_the_guarded_plant_is_still_the_users_class(tmp_path):
    plant = load_scenario(scenario(tmp_path, "none", None)).agent(1).plant
    assert type(plant).__name__ == "Tricky" and type(plant).__mro__[1].__name__ == "Tricky"
    assert plant.scale == 1.0 and plant.dynamics([1.0], 0.5)[0] == -1.0 + 0.5
    assert plant.lipschitz == 1.0 and plant._passcoord_budget == 5.0     # the default budget


def test_the_budget_interrupts_user_code_on_any_thread():
    """Agents step on executor threads: the watchdog reaches them, not only the main thread."""
    caught: list[BaseException] = []

    def spin():
        while True:
            pass

    def worker():
        try:
            call("dynamics()", 0.3, spin, label="agent 7's plant")
        except UserCodeError as exc:
            caught.append(exc)
    t = threading.Thread(target=worker)
    t.start()
    t.join(30)
    assert not t.is_alive() and len(caught) == 1
    assert caught[0].message == "dynamics() did not return within 0.3 s (an endless loop?)"
    assert caught[0].who == "agent 7's plant"


def test_a_sigterm_while_user_code_runs_is_a_stop_but_a_stopped_the_user_raises_is_the_users_error():
    from passcoord_ros.core.errors import Stopped, stop_by_signal
    with pytest.raises(Stopped):                     # the handler ran inside the user's call: a stop
        call("dynamics()", 5.0, stop_by_signal, label="agent 3's plant")

    def forged():
        raise Stopped()
    with pytest.raises(UserCodeError) as err:         # no signal since the call began: the user's own
        call("dynamics()", 5.0, forged, label="agent 3's plant")
    assert err.value.message == "dynamics() raised Stopped" and err.value.who == "agent 3's plant"


def test_systemexit_in_an_agent_nodes_plant_fails_the_run_naming_agent_and_method(network, tmp_path):
    path = scenario(network, "exit")
    code, out, err = finish(start_passcoord("spawn", str(path), "--t-final", "5", "--json",
                                            "--domain-id", str(fresh_domain())), 120)
    assert code == 3 and out == ""
    headline = next(x for x in err.splitlines() if "run failed" in x)
    assert "agent 1 crashed" in headline and "dynamics() raised SystemExit: 0" in headline, err


def test_a_plant_node_whose_user_plant_raises_mid_run_fails_with_exit_3_in_one_line(tmp_path):
    """Exit 2 is for what is wrong before the start; a plant that breaks while it runs is a failed run."""
    path = scenario(tmp_path, "exit")
    raw = yaml.safe_load(path.read_text())
    raw["agents"][0]["plant"] = {"type": "topic", "model": raw["agents"][0]["plant"], "simulated": True}
    raw["agents"][0]["initial"] = {"x": [4.5]}     # alone (u = 0) it decays: it starts where dynamics() breaks
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    env = dict(ros_env(), ROS_DOMAIN_ID=str(fresh_domain()))
    proc = subprocess.run([sys.executable, "-m", "passcoord_ros.nodes.plant_node", "--ros-args",
                           "-p", f"scenario:={path}", "-p", "agent_id:=1", "-p", "mode:=realtime",
                           "-p", "t_final:=5.0"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=60, input="")
    assert proc.returncode == 3, proc.stderr
    assert proc.stderr.splitlines() == ["error: tricky.yaml: agent 1's plant at t = 0: dynamics() raised SystemExit: 0"]
