"""A delayed lockstep network (``spawn --delay-steps K``) equals ``simulate --delay-steps K`` to the bit (issue 28).

Every agent steps k with its neighbours' lambda, z of step max(k - K, 0), over ROS, signed
(spawn's default): the record's y, lambda and z of every agent at every step are compared
with the delayed reference with ``np.array_equal``: the inventory with K in {1, 5, 20}, Chua's
circuits with K = 5 and the non-minimum-phase agents with K = 20 (each K with each plant and cost
model once), one agent per process and two per process (K = 5: the in-process bus).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from passcoord_ros.core.record import read_record
from passcoord_ros.core.scenario import load_scenario
from passcoord_ros.core.simulate import simulate_sampled
from passcoord_ros.protocol import LockstepInbox, Rejected, Sample

from rosutil import finish, fresh_domain, start_passcoord

T_FINAL = 5.0


@pytest.mark.parametrize("name,delay", [("inventory", 1), ("inventory", 5), ("inventory", 20),
                                        ("chua_consensus", 5), ("nonminimum_phase", 20)])
def test_a_delayed_lockstep_network_equals_the_delayed_reference_to_the_bit(network, tmp_path, name, delay):
    scenario, record = network / f"{name}.yaml", tmp_path / "r.csv"
    per_process = "2" if delay == 5 else "1"
    code, out, err = finish(start_passcoord("spawn", str(scenario), "--json", "--t-final", str(T_FINAL),
                                            "--delay-steps", str(delay), "--agents-per-process", per_process,
                                            "--record", str(record), "--domain-id", str(fresh_domain())), 300)
    assert code in (0, 1), err[-3000:]
    summary = json.loads(out)
    assert summary["steps"] == 500 and summary["rejected"] == 0
    assert "INSECURE" not in err                                        # signed by default
    scn = load_scenario(scenario).with_t_final(T_FINAL)
    ref = simulate_sampled(scn, delay_steps=delay)
    undelayed = simulate_sampled(scn)
    data = read_record(record)
    for n, agent in enumerate(scn.ids):
        sel = data["agent"] == agent
        assert np.array_equal(data["step"][sel], np.arange(scn.steps + 1))
        for col, ref_col in (("y", ref.y), ("lambda", ref.lam), ("z", ref.z)):
            assert np.array_equal(data[col][sel], ref_col[:, n]), (agent, col)
    assert not np.array_equal(ref.lam, undelayed.lam)                  # the delay is there to see


def sample(j: int, step: int, lam: float = 0.5) -> Sample:
    return Sample(j, 1, 7, step, step * 0.01, lam, -lam)


def test_the_delayed_inbox_steps_with_step_k_minus_k_and_holds_a_bounded_window():
    ib = LockstepInbox([2], n_steps=100, stall_timeout=30.0, now=0.0, delay=3)
    for step in range(5):                                   # the neighbour may run K + 1 steps ahead
        ib.offer(2, sample(2, step, lam=step), 0.0, 1.8e9)
    with pytest.raises(Rejected) as r:
        ib.offer(2, sample(2, 5), 0.0, 1.8e9)               # K + 2 ahead: not possible in a genuine run
    assert r.value.reason == "future"
    used = []
    for _ in range(6):
        values = ib.ready()
        used.append(values[2][0])
        ib.stepped(0.0)
        ib.offer(2, sample(2, ib.k + 4, lam=ib.k + 4), 0.0, 1.8e9)   # the newest it may send: k + K + 1
    assert used == [0, 0, 0, 0, 1, 2]                       # step k from the neighbour's step max(k - 3, 0)
    assert len(ib.slots) <= 2 * 3 + 2
    with pytest.raises(Rejected) as r:
        ib.offer(2, sample(2, 1), 0.0, 1.8e9)               # behind the window: a replay
    assert r.value.reason == "stale"


def test_delay_steps_is_lockstep_only_and_one_line(network):
    code, out, err = finish(start_passcoord("spawn", str(network / "inventory.yaml"), "--mode", "realtime",
                                            "--delay-steps", "3", "--domain-id", str(fresh_domain())), 60)
    assert code == 2 and err.strip().startswith("error: --delay-steps: lockstep only") and len(err.splitlines()) == 1
