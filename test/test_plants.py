"""Plants outside the agent: controller-only agents and plant nodes standing in for hardware.

The inventory example with agents 2 and 4 on external simulated plants: lockstep equals
``simulate --scheme split`` to the bit; realtime converges, NaN outputs refused and counted;
a killed plant node is the culprit; a plant that never appears is named.
"""
from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml

from passcoord_ros.core.errors import ScenarioError
from passcoord_ros.core.record import read_record
from passcoord_ros.core.scenario import load_scenario, scenario_from_dict
from passcoord_ros.core.simulate import simulate

from conftest import CONFIG
from rosutil import finish, fresh_domain, pids_matching, spin_until, start_passcoord, wait_for


def external(directory: Path, agents=(2, 4), simulated: bool = True, t_final: float | None = None,
             source: Path = CONFIG / "inventory.yaml") -> Path:
    """``source`` (the paper's inventory) with agents ``agents`` on plants of their own (topic plants)."""
    raw = yaml.safe_load(source.read_text())
    raw["graph"] = {"edges": yaml.safe_load((CONFIG / "graphs" / "fig1.yaml").read_text())["edges"]}
    if t_final:
        raw["time"]["t_final"] = t_final
    for a in raw["agents"]:
        if a["id"] in agents:
            a["plant"] = {"type": "topic", "model": a["plant"], "simulated": simulated}
    path = directory / "inventory_external.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def test_the_split_step_holds_u_for_the_plant_and_y_for_the_agent(tmp_path):
    scn = load_scenario(external(tmp_path))
    a = scn.agent(2)
    s = scn.initial[2]
    c = a.coupling({1: (0.3, 0.1), 3: (0.2, -0.1), 4: (0.1, 0.0)})
    y = a.plant.output(s[:1])
    u = a.control(y, s[1])
    theta, demand, dt = a.plant.model.theta, a.plant.model.demand, scn.dt
    x = s[0]                                  # I' = -theta I + u - D with u held: RK4 by hand
    k1 = -theta * x + u - demand
    k2 = -theta * (x + dt / 2 * k1) + u - demand
    k3 = -theta * (x + dt / 2 * k2) + u - demand
    k4 = -theta * (x + dt * k3) + u - demand
    out = a.split_step(0.0, s, dt, c)
    assert out[0] == x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert np.array_equal(out[1:], a.controller_step(0.0, s, dt, c, y)[1:])
    ref, split = simulate(scn), simulate(scn, "split")
    assert split.converged and ref.converged
    assert np.array_equal(split.y[:2, 0], ref.y[:2, 0])     # agent 1 steps as before (until agent 2's differs)
    assert split.y[1, 1] != ref.y[1, 1]                     # agent 2 is split: its plant holds u_0


@pytest.mark.parametrize("plant,field,fragment", [
    ({"type": "topic"}, "agents[0].plant.model", "missing"),
    ({"type": "topic", "model": {"type": "topic"}}, "agents[0].plant.model.type", "cannot be a topic plant"),
    ({"type": "topic", "model": {"type": "integrator"}, "output": "bad topic"}, "agents[0].plant.output",
     "must be a ROS topic name"),
    ({"type": "topic", "model": {"type": "integrator"}, "simulated": "yes"}, "agents[0].plant.simulated",
     "must be true or false"),
    ({"type": "topic", "model": {"type": "inventory", "theta": -1.0, "demand": 0.0}},
     "agents[0].plant.model.theta", "must be > 0"),
])
def test_a_bad_topic_plant_is_refused_naming_the_field(plant, field, fragment):
    raw = {"version": 1, "name": "pair", "graph": {"edges": [[1, 2]]}, "controller": {"gamma": 1.0},
           "time": {"dt": 0.01, "t_final": 1.0},
           "agents": [{"id": i, "plant": plant if i == 1 else {"type": "integrator"}, "resource": 1.0,
                       "cost": {"type": "quadratic", "a": 1.0}} for i in (1, 2)]}
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(raw)
    assert str(err.value).startswith(f"<dict>: {field}: ") and fragment in str(err.value)


@pytest.mark.parametrize("per_process", ["1", "2"], ids=["one-per-process", "grouped"])
def test_lockstep_with_external_plants_equals_the_split_reference_to_the_bit(network, tmp_path, per_process):
    path = external(network, t_final=5.0)
    record = tmp_path / "ext.csv"
    code, out, err = finish(start_passcoord("spawn", str(path), "--json", "--record", str(record),
                                            "--agents-per-process", per_process,
                                            "--domain-id", str(fresh_domain())), 240)
    assert code in (0, 1), err
    assert json.loads(out)["steps"] == 500
    ref = simulate(load_scenario(path), "split")
    data = read_record(record)
    for n, agent in enumerate(ref.ids):
        assert np.array_equal(data["y"][data["agent"] == agent], ref.y[:, n]), agent
        assert np.array_equal(data["lambda"][data["agent"] == agent], ref.lam[:, n]), agent


@pytest.mark.serial
def test_realtime_with_external_plants_converges_and_nan_outputs_are_refused(network):
    path = external(network, source=network / "quick_inventory.yaml")    # six processes at 8x on 2 cores
    scn = load_scenario(path).with_t_final(40.0)
    code, out, err = finish(start_passcoord("spawn", str(path), "--json", "--mode", "realtime", "--speed", "8",
                                            "--t-final", "40", "--inject-plant-nan", "50",
                                            "--domain-id", str(fresh_domain())), 120)
    assert code == 0 and out.strip(), err[-3000:]
    summary = json.loads(out)
    assert summary["converged"] and summary["steps"] == scn.steps, summary
    assert np.allclose(summary["y"], scn.optimum.y_star, rtol=0, atol=scn.tolerance), summary
    sent = 2 * scn.steps / 50                  # 2 plants, every 50th of their outputs NaN
    # realtime readers keep the newest output only: a NaN can be superseded before it is read
    assert summary["rejected_by_reason"].get("plant_nonfinite", 0) >= 0.5 * sent, (sent, summary)
    assert set(summary["rejected_by_reason"]) == {"plant_nonfinite"}


@pytest.mark.serial
def test_a_killed_plant_node_is_the_culprit(network, ros_node):
    from std_msgs.msg import Float64MultiArray
    from passcoord_ros.wire.qos import coupling_reader_qos
    node, domain, ctx = ros_node
    path = external(network)
    steps: list[float] = []       # agent 2's coupling samples: it steps only with its plant's outputs
    node.create_subscription(Float64MultiArray, "/inventory/agent_2/coupling", lambda m: steps.append(m.data[3]),
                             coupling_reader_qos(False))
    proc = start_passcoord("spawn", str(path), "--json", "--domain-id", str(domain))
    try:
        victim = wait_for(lambda: pids_matching(str(path), "passcoord_ros.nodes.plant_node", "agent_id:=2"), 60,
                          "agent 2's plant")[0]
        spin_until(node, ctx, lambda: len(steps) > 20 or proc.poll() is not None, 90, "agent 2 stepping")
        assert proc.poll() is None, "the run ended before the plant was killed"   # 12000 lockstep steps
        os.kill(victim, signal.SIGKILL)      # agent 2 cannot step on without it: the run cannot end well
    finally:
        code, out, err = finish(proc, 120)
    assert code == 3
    headline = next(line for line in err.splitlines() if "run failed" in line)
    assert "plant of agent 2 died (killed by signal 9)" in headline, err


@pytest.mark.serial    # start-up within a few seconds: wall-clock bound under load
def _key_file(tmp_path: Path) -> Path:
    key = tmp_path / "run.key"
    key.write_text(os.urandom(32).hex())
    key.chmod(0o600)
    return key


def test_a_plant_that_never_appears_is_named(network, tmp_path):
    from passcoord_ros.network.spawn import RunFailed, spawn_network
    path = external(network, agents=(3,), simulated=False)
    scn = load_scenario(path)
    # agent 3 alone (its neighbours are not started either): whichever agent of a whole run timed out
    # first was the reason, and under load a neighbour not yet discovered at 3 s could be
    with pytest.raises(RunFailed) as err:
        spawn_network(scn, domain_id=fresh_domain(), quiet=True, extra_params={"start_timeout": 3.0},
                      timeout=120.0, only=(3,), monitor=False, auth_key=_key_file(tmp_path),
                      run_id=int.from_bytes(os.urandom(5), "big"))
    assert "plant of agent 3 missing: its topics did not appear within 3 s" in err.value.reason
