"""Faults injected for testing into an agent's incoming samples: dropped (seeded) or held back, bounded."""
from __future__ import annotations

from passcoord_ros.agent.constants import MAX_DELAYED
from passcoord_ros.agent.inject import InjectedFaults


class At:
    """A clock standing at ``t`` until told otherwise."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def monotonic(self) -> float:
        """The time it stands at."""
        return self.t


def test_nothing_injected_takes_every_sample_as_it_comes():
    faults = InjectedFaults(0.0, 0.0, seed=1)
    assert not faults.on
    assert not faults.takes(2, b"x", At()) and faults.lost == 0


def test_drops_are_seeded_and_counted():
    clock = At()
    runs = []
    for _ in range(2):
        faults = InjectedFaults(0.3, 0.0, seed=7)
        runs.append([faults.takes(2, i, clock) for i in range(1000)])
        assert faults.lost == sum(runs[-1]) and 200 < faults.lost < 400
    assert runs[0] == runs[1]                       # the same seed drops the same samples


def test_held_samples_come_back_when_due_and_beyond_the_bound_are_lost():
    clock = At(10.0)
    faults = InjectedFaults(0.0, 0.5, seed=1)
    assert faults.takes(2, "a", clock)
    clock.t = 10.2
    assert faults.takes(3, "b", clock)
    assert faults.due(10.4) == []
    assert faults.due(10.5) == [(10.5, 2, "a")] and [j for _, j, _ in faults.held] == [3]
    assert faults.due(11.0) == [(10.7, 3, "b")] and faults.held == []
    faults.held = [(99.0, 2, None)] * MAX_DELAYED
    assert faults.takes(2, "c", clock) and faults.lost == 1 and len(faults.held) == MAX_DELAYED
