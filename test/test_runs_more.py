"""Runs the other tests leave out (issue 30): a user's Python plant and integrator plants over ROS, bit for bit.

Each lockstep network run is compared with ``simulate`` at every step of every agent with
``np.array_equal``, as the README claims for every lockstep path; the non-minimum-phase
optimum is checked against an independent solver (scipy's SLSQP on the costs written here
by hand, not through the scenario's expression engine).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from passcoord_ros.core.record import read_record
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate_sampled

from conftest import CONFIG
from rosutil import finish, fresh_domain, start_passcoord

#: A tank with leakage, x' = -theta x + u (passive, Lipschitz theta), written as a user would.
TANK = '''
import numpy as np
from passcoord_ros.core.plants import Plant


class Tank(Plant):
    """A leaky tank x' = -theta x + u, y = x."""

    def __init__(self, theta=0.5):
        self.theta = float(theta)

    @property
    def lipschitz(self):
        return self.theta

    def dynamics(self, x, u):
        return np.array([-self.theta * x[0] + u])

    def steady_state(self, r):
        return np.array([r]), self.theta * r

    def steady_input(self, r):
        return self.theta * r
'''


def inventory_with(tmp_path: Path, plants: dict[int, dict], t_final: float) -> Path:
    raw = yaml.safe_load((CONFIG / "inventory.yaml").read_text())
    raw["graph"] = {"edges": yaml.safe_load((CONFIG / "graphs" / "fig1.yaml").read_text())["edges"]}
    raw["time"]["t_final"] = t_final
    for a in raw["agents"]:
        if a["id"] in plants:
            a["plant"] = plants[a["id"]]
            a.pop("initial", None)
    path = tmp_path / "more.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def assert_bit_equal(record: Path, scenario: Path) -> None:
    scn = load_scenario(scenario)
    ref = simulate_sampled(scn)
    data = read_record(record)
    for n, agent in enumerate(scn.ids):
        sel = data["agent"] == agent
        assert np.array_equal(data["step"][sel], np.arange(scn.steps + 1)), agent
        for col, ref_col in (("y", ref.y), ("lambda", ref.lam), ("z", ref.z)):
            assert np.array_equal(data[col][sel], ref_col[:, n]), (agent, col)


@pytest.mark.parametrize("plants", [
    {1: {"type": "python", "class": "tank:Tank", "params": {"theta": 0.7}}},
    {2: {"type": "integrator"}, 4: {"type": "integrator"}},
], ids=["python-plant", "integrators"])
def test_lockstep_runs_of_user_and_integrator_plants_equal_simulate_to_the_bit(network, tmp_path, plants):
    (network / "tank.py").write_text(TANK)
    scenario, record = inventory_with(network, plants, 10.0), tmp_path / "r.csv"
    code, out, err = finish(start_passcoord("spawn", str(scenario), "--json", "--record", str(record),
                                            "--domain-id", str(fresh_domain())), 300)
    assert code in (0, 1), err[-3000:]
    summary = json.loads(out)
    assert summary["steps"] == 1000 and summary["rejected"] == 0
    assert_bit_equal(record, scenario)


def test_the_nonminimum_phase_optimum_is_an_independent_solvers():
    from scipy.optimize import minimize
    scn = load_scenario(CONFIG / "nonminimum_phase.yaml")
    costs = [lambda y: (y + 3) ** 2,
             lambda y: y ** 2 * np.log(1 + y ** 2) + (y + 1) ** 2,
             lambda y: np.log(np.exp(-0.1 * y) + np.exp(0.3 * y)) + y ** 2,
             lambda y: y ** 2 / (25 * np.sqrt(y ** 2 + 1)) + (y - 3) ** 2]
    d0 = [a.sensor.d0 for a in scn.agents]
    assert d0 == [1.0, 2.0, 3.0, 4.0]
    res = minimize(lambda y: sum(f(v) for f, v in zip(costs, y)), np.zeros(4), method="SLSQP",
                   constraints=[{"type": "eq", "fun": lambda y: np.sum(y) - sum(d0)}],
                   options={"ftol": 1e-14, "maxiter": 500})
    assert res.success, res.message
    assert np.allclose(scn.optimum.y_star, res.x, atol=1e-6), (scn.optimum.y_star, res.x)
