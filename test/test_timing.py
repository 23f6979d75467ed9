"""Realtime pacing without ROS: the step-period histogram and the catch-up on the shared grid."""
from __future__ import annotations

import numpy as np

from passcoord_ros.nodes.hotpath import MAX_BURST, tick_due
from passcoord_ros.agent.timing import BIN_S, PeriodHistogram


def test_the_period_histogram_agrees_with_numpy_to_its_bin_width():
    rng = np.random.default_rng(5)
    periods = np.concatenate([rng.normal(1e-3, 5e-5, 20_000).clip(1e-4), rng.uniform(2e-3, 9e-3, 300), [0.25]])
    h = PeriodHistogram()
    t = 0.0
    h.tick(t)
    for p in periods:
        t += float(p)
        h.tick(t)
    assert h.n == periods.size and abs(h.longest - periods.max()) < 1e-9
    for q in (50, 90, 99):
        want = np.percentile(periods, q)
        assert abs(h.percentile(q) - want) <= 2 * BIN_S, (q, h.percentile(q), want)
    assert h.summary_ms()["max"] == 1e3 * h.longest      # beyond the last bin: kept exactly
    assert PeriodHistogram().percentile(99) == 0.0


class _Agent:
    """What tick_due needs of an agent node; records the steps it is made to take."""

    def __init__(self, next_tick: float, period: float = 1e-3) -> None:
        self.started, self.done, self.failure = True, False, None
        self.next_tick, self.period = next_tick, period
        self.k = 0

    def tick_paced(self) -> None:
        self.k += 1
        self.next_tick += self.period


def test_a_late_agent_catches_up_on_the_grid_in_bounded_bursts():
    period = 1e-3
    on_time, late = _Agent(0.001), _Agent(0.001)
    now = 0.001
    tick_due([on_time, late], now)
    assert on_time.k == late.k == 1
    # the late one was away for 20 periods: it takes the missed steps, at most MAX_BURST per call
    now += 20 * period
    tick_due([late], now)
    assert late.k == 1 + MAX_BURST
    while late.next_tick <= now:
        tick_due([late], now)
    assert late.k == 21 and abs(late.next_tick - (now + period)) < 1e-9    # back on the grid, not behind it
    # a stopped or unstarted agent is never stepped
    gone = _Agent(0.0)
    gone.done = True
    tick_due([gone], 1.0)
    assert gone.k == 0


class _Log(_Agent):
    """An agent that notes, in a shared log, each step it takes."""

    def __init__(self, name: str, log: list, next_tick: float) -> None:
        super().__init__(next_tick)
        self.name, self.log = name, log

    def tick_paced(self) -> None:
        super().tick_paced()
        self.log.append((self.name, self.k))


class _Bus:
    def __init__(self, log: list) -> None:
        self.log = log

    def drain(self) -> int:
        self.log.append(("bus", 0))
        return 0


def test_late_agents_of_one_process_catch_up_a_step_each_in_turn_the_queue_delivered_between():
    # one agent's 8 steps in a row left its process neighbours 7 steps behind it (ages of 7)
    period, log = 1e-3, []
    a, b = _Log("a", log, 0.001), _Log("b", log, 0.001)
    tick_due([a, b], 0.001 + 2 * period, _Bus(log))
    assert log == [("a", 1), ("b", 1), ("bus", 0), ("a", 2), ("b", 2), ("bus", 0), ("a", 3), ("b", 3), ("bus", 0)]


def test_age_quantiles_of_pooled_counts_are_the_ranked_ages():
    from passcoord_ros.agent.timing import AGE_BINS, AgeHistogram, age_quantiles
    h = AgeHistogram()
    for age in [0] * 990 + [1] * 9 + [5]:
        h.add(age)
    h.add(10 ** 6)                                         # older than the last bin: counted there
    h.add(-3)                                              # a neighbour ahead: a fresh value, age 0
    assert h.counts[AGE_BINS - 1] == 1 and h.counts[0] == 991 and sum(h.counts) == 1002
    q = age_quantiles([h.counts[0] - 1] + h.counts[1:AGE_BINS - 1] + [0])   # the 1000 steps without the two
    assert q == {"n": 1000, "p50": 0, "p99": 0, "p99.9": 1, "max": 5}
    assert age_quantiles([0] * AGE_BINS) == {"n": 0, "p50": 0, "p99": 0, "p99.9": 0, "max": 0}


def test_a_process_timing_file_names_each_stage_once_written_and_nothing_without_a_directory(tmp_path):
    import json
    from passcoord_ros.agent.process_timing import ProcessTiming
    ProcessTiming(None, (3, 4)).write("torn_down")          # no record directory: nothing, no error
    timing = ProcessTiming(tmp_path, (4, 3))
    timing.built()
    timing.write("results_on_disk")
    got = json.loads((tmp_path / "timing_3.json").read_text())
    assert got["process_start"] <= got["built"] <= got["results_on_disk"]
    assert got["agents"] == 2 and got["pid"] > 0 and "cpu_results_on_disk" in got
    assert [p.name for p in tmp_path.iterdir()] == ["timing_3.json"]
