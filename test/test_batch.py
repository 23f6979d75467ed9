"""A batch of agents steps to the same bits as every agent stepped alone, whatever the grouping."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from passcoord_ros.core.batch import Batch, vectorizable
from passcoord_ros.core.scenario import load_scenario, scenario_from_dict

from conftest import CONFIG


def _alone(scn, steps: int) -> dict[int, np.ndarray]:
    """The reference: AgentModel.coupling and AgentModel.step, agent by agent (what simulate does)."""
    states = {i: scn.initial[i].copy() for i in scn.ids}
    for k in range(steps):
        values = {a.id: (states[a.id][a.plant.n_states], states[a.id][a.plant.n_states + 1]) for a in scn.agents}
        states = {a.id: a.step(k * scn.dt, states[a.id], scn.dt, a.coupling(values)) for a in scn.agents}
    return states


def _batched(scn, groups: list[list[int]], steps: int) -> dict[int, np.ndarray]:
    """Each group a Batch; the others' values passed in as a process would get them from the network."""
    batches = [Batch([scn.agent(i) for i in g], {i: scn.initial[i] for i in g}) for g in groups]
    for k in range(steps):
        shown = {}
        for b in batches:
            lam, z = b.lam_z()
            shown.update({i: (lam[n], z[n]) for n, i in enumerate(b.ids)})
        for b in batches:
            b.step(k * scn.dt, scn.dt, {j: shown[j] for j in b.remote})
    return {i: s for b in batches for i, s in b.states().items()}


def _inventory_network(n: int, seed: int, disturbed: tuple[int, ...] = ()) -> dict:
    rng = np.random.default_rng(seed)
    edges = [[i, i + 1] for i in range(1, n)] + [[1, n], [2, max(3, n - 1)]]
    agents = []
    for i in range(1, n + 1):
        a = {"id": i, "plant": {"type": "inventory", "theta": float(rng.uniform(1, 4)),
                                "demand": float(rng.uniform(1, 4))},
             "cost": {"type": "quadratic", "a": float(rng.uniform(0.1, 0.4)), "b": float(rng.uniform(-0.2, 0))},
             "resource": float(rng.uniform(1, 4))}
        if i in disturbed:
            a["sensor"] = {"disturbance": {"start": 0.05, "terms": [{"amplitude": 0.5, "frequency": 2.0}]}}
        agents.append(a)
    return {"version": 1, "name": f"inv{n}", "graph": {"edges": edges}, "time": {"dt": 0.01, "t_final": 5.0},
            "controller": {"gamma": 1.0, "regulator": True}, "initial": {"seed": seed, "range": [0.0, 6.0]},
            "agents": agents}


def _kind(raw: dict, plant: dict) -> dict:
    raw = copy.deepcopy(raw)
    for a in raw["agents"]:
        a["plant"] = dict(plant)
    return raw


SCENARIOS = {
    "inventory_8": lambda: scenario_from_dict(_inventory_network(8, 3)),
    "inventory_8_two_disturbed": lambda: scenario_from_dict(_inventory_network(8, 4, disturbed=(2, 5))),
    "integrator_6": lambda: scenario_from_dict(_kind(_inventory_network(6, 5), {"type": "integrator"})),
    "chua_6": lambda: scenario_from_dict(_kind(_inventory_network(6, 6), {"type": "chua"})),
    "nonminimum_phase_6": lambda: scenario_from_dict(_kind(_inventory_network(6, 7), {"type": "nonminimum_phase"})),
    "paper_chua": lambda: load_scenario(CONFIG / "chua_consensus.yaml"),
    "paper_inventory": lambda: load_scenario(CONFIG / "inventory.yaml"),
}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_a_batch_equals_every_agent_alone_to_the_bit(name):
    scn = SCENARIOS[name]()
    ids = list(scn.ids)
    steps = 300
    want = _alone(scn, steps)
    rng = np.random.default_rng(len(name))
    shuffled = list(rng.permutation(ids))
    groupings = [[ids], [[i] for i in ids], [ids[: len(ids) // 2], ids[len(ids) // 2:]],
                 [[int(i) for i in shuffled[:3]], [int(i) for i in shuffled[3:]]]]
    for groups in groupings:
        got = _batched(scn, groups, steps)
        for i in ids:
            assert np.array_equal(got[i], want[i]), (name, groups, i, got[i] - want[i])
        # and it moved: a batch that did nothing would also "agree" with a reference that did nothing
        assert any(not np.array_equal(want[i], scn.initial[i]) for i in ids)


def test_which_agents_are_vectorized():
    inv = SCENARIOS["inventory_8_two_disturbed"]()
    assert [vectorizable(a) for a in inv.agents] == [i not in (2, 5) for i in inv.ids]
    b = Batch(inv.agents, inv.initial)
    assert sorted(b.ids[c] for c in b.singles) == [2, 5] and len(b.groups) == 1
    chua = SCENARIOS["paper_chua"]()        # agents 1-3 see sinusoids (observers of dimension 3)
    assert [vectorizable(a) for a in chua.agents] == [False, False, False, True]


def test_a_batch_refuses_nothing_silently_when_a_remote_value_is_missing():
    scn = SCENARIOS["inventory_8"]()
    b = Batch([scn.agent(1), scn.agent(2)], scn.initial)
    assert b.remote == sorted({j for i in (1, 2) for j, _ in scn.agent(i).neighbours} - {1, 2})
    with pytest.raises(KeyError):
        b.step(0.0, scn.dt, {})


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_the_batched_scheme_equals_the_sampled_reference_to_the_bit(name, tmp_path):
    from passcoord_ros.core.simulate import simulate
    scn = SCENARIOS[name]().with_t_final(2.0)
    want, got = simulate(scn, record=tmp_path / "a.csv"), simulate(scn, "batched", record=tmp_path / "b.csv")
    for field in ("t", "y", "lam", "z", "u", "d", "d0_hat"):
        assert np.array_equal(getattr(got, field), getattr(want, field)), field
    assert all(np.array_equal(got.states[i], want.states[i]) for i in scn.ids)
    assert (tmp_path / "b.csv").read_bytes() == (tmp_path / "a.csv").read_bytes()
    assert got.summary() == want.summary() and not np.array_equal(want.y[-1], want.y[0])


def test_the_batched_scheme_stops_where_the_reference_does_and_names_the_same_agent():
    from passcoord_ros.core.simulate import simulate
    raw = _kind(_inventory_network(6, 8), {"type": "nonminimum_phase"})
    raw["agents"][2]["initial"] = {"x": [0.0, 1000.0, 0.0]}     # cubic zero dynamics far out: it blows up
    scn = scenario_from_dict(raw).with_t_final(1.0)
    want, got = simulate(scn), simulate(scn, "batched")
    assert want.diverged is not None and got.diverged == want.diverged
    assert np.array_equal(got.y, want.y)


def test_the_batched_scheme_refuses_external_plants_in_one_line():
    from passcoord_ros.core.simulate import simulate
    raw = _inventory_network(5, 9)
    raw["agents"][0]["plant"] = {"type": "topic", "model": raw["agents"][0]["plant"]}
    with pytest.raises(ValueError, match="no external plant"):
        simulate(scenario_from_dict(raw), "batched")
