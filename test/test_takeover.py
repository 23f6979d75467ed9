"""Takeovers without a key (issue 17), in process: never silent, never blaming the genuine agent.

An attacker in the domain reads a neighbour's run and epoch off the wire, and either
lets a writer of its own on that topic die (the topic's liveliness lapses, as a
crashed agent's would) and then speaks with a fresh epoch, or races the genuine
stream with a sample far ahead. The protocol classes must keep the genuine stream,
flag the topic as an impostor's, and name nobody innocent.
"""
from __future__ import annotations

import math

import pytest

from passcoord_ros.protocol import LOST_GRACE_S, RACE_STREAK, Cause, LockstepInbox, RealtimeInbox, Rejected, Sample

RUN, NOW_WALL = 987_654_321, 1.8e9
EPOCH = int((NOW_WALL - 5) * 1e6)
RATE = 100.0          # realtime steps per second


def genuine(step: int, epoch: int = EPOCH) -> Sample:
    return Sample(1, RUN, epoch, step, step / RATE, math.sin(step), math.cos(step))


def forged(step: int, epoch: int) -> Sample:
    return Sample(1, RUN, epoch, step, step / RATE, 60.0, -60.0)


def offer(ib, s: Sample, now: float):
    try:
        return ib.offer(1, s, now, NOW_WALL + now)
    except Rejected as r:
        return r.reason


def lapse(ib, now: float) -> None:
    """The attacker's own writer on agent 1's topic dies: one writer less, agent 1's still alive."""
    ib.nb.liveliness(1, alive_count=1, alive_change=-1, now=now)


def test_realtime_lapse_takeover_while_the_genuine_agent_speaks_is_refused_and_flagged():
    ib = RealtimeInbox([1], steps_per_s=RATE)
    now = 0.0
    for k in range(50):
        now = k / RATE
        assert offer(ib, genuine(k), now) is False
    lapse(ib, now)
    reasons = [offer(ib, forged(51 + n, EPOCH + 10**6), now + 0.001 * n) for n in range(5)]
    assert all(isinstance(r, str) for r in reasons), reasons        # nothing of the forger's taken
    assert ib.nb.impostors == {1}
    for k in range(50, 60):
        assert offer(ib, genuine(k), k / RATE) is False             # the genuine stream goes on
        assert ib.values(k)[0][1] == (genuine(k).lam, genuine(k).z)


def test_realtime_takeover_adopted_in_a_silence_is_undone_by_the_genuine_stream():
    ib = RealtimeInbox([1], steps_per_s=RATE)
    for k in range(50):
        offer(ib, genuine(k), k / RATE)
    now = 49 / RATE + LOST_GRACE_S          # the genuine agent was starved of CPU for a while
    lapse(ib, now)
    assert offer(ib, forged(60, EPOCH + 10**6), now) is True        # looks like a restart, so taken
    assert offer(ib, genuine(60), now + 0.01) is False              # but the old incarnation lives
    assert ib.values(60)[0][1] == (genuine(60).lam, genuine(60).z)
    assert ib.nb.impostors == {1}
    assert offer(ib, forged(61, EPOCH + 10**6), now + 0.02) == "impostor"
    assert offer(ib, genuine(61), now + 0.03) is False


def test_a_genuine_restart_after_the_old_incarnation_is_gone_is_still_taken():
    ib = RealtimeInbox([1], steps_per_s=RATE)
    for k in range(50):
        offer(ib, genuine(k), k / RATE)
    now = 49 / RATE + 1.5                   # crashed: silent for longer than the lease, then lapsed
    ib.nb.liveliness(1, alive_count=0, alive_change=-1, now=now)
    assert offer(ib, genuine(0, EPOCH + 10**7), now + 0.1) is True
    assert offer(ib, genuine(1, EPOCH + 10**7), now + 0.11) is False
    assert ib.nb.impostors == set()


def test_realtime_race_ahead_does_not_lock_the_genuine_stream_out():
    ib = RealtimeInbox([1], steps_per_s=RATE)
    for k in range(50):
        offer(ib, genuine(k), k / RATE)
    assert offer(ib, forged(50 + 400, EPOCH), 0.5) is False        # 4 s of steps ahead: within the lead
    refused = 0
    for k in range(50, 70):
        r = offer(ib, genuine(k), k / RATE)
        refused += r == "stale"
    assert refused <= 3                     # the genuine stream is back within a few samples
    assert ib.values(69)[0][1] == (genuine(69).lam, genuine(69).z)
    assert ib.nb.impostors == {1}


@pytest.mark.parametrize("forged_first", [False, True], ids=["genuine-first", "forged-first"])
@pytest.mark.parametrize("lead", [1, 2, 3, 4, 7])
def test_a_forger_leading_every_genuine_sample_by_a_few_steps_is_flagged(lead, forged_first):
    """After each genuine step k the forger sends step k + lead: flagged whatever the lead.

    Lead 3 used to pass silently: the genuine sample of the step the forger had sent was a
    mere ``duplicate``, which broke the streak behind that flags it.
    """
    ib = RealtimeInbox([1], steps_per_s=RATE)
    for k in range(50):
        offer(ib, genuine(k), k / RATE)
    used_forged = 0
    for k in range(50, 450):
        now = k / RATE
        pair = [forged(k + lead, EPOCH), genuine(k)]
        for n, s in enumerate(pair if forged_first else pair[::-1]):
            offer(ib, s, now + 0.001 * n)
        used_forged += ib.values(k)[0][1] == (60.0, -60.0)
    assert ib.nb.impostors == {1}
    print(lead, forged_first, used_forged)


def test_a_realtime_plant_output_far_ahead_is_refused_and_the_plant_stays_heard():
    from passcoord_ros.protocol import PlantLink
    link = PlantLink(2, timeout=1.0, now=0.0, max_lead=500)
    for k in range(10):
        link.offer([k, k / RATE, 1.0 + k], k, k / RATE, False)
    try:
        link.offer([2.0 ** 40, 0.0, 99.0], 10, 0.1, False)
        raise AssertionError("taken")
    except Rejected as r:
        assert r.reason == "plant_future"
    link.offer([10, 0.1, 11.0], 10, 0.1, False)          # the genuine output after it is no stale one
    assert link.latest == 11.0 and link.tick(0.5, False, 10) is None


def test_lockstep_lapse_takeover_neither_fails_nor_blames_the_genuine_agent():
    ib = LockstepInbox([1], n_steps=100, stall_timeout=30.0, now=0.0)
    for k in range(20):
        assert offer(ib, genuine(k), k * 0.01) is False
        assert ib.ready() == {1: (genuine(k).lam, genuine(k).z)}
        ib.stepped(k * 0.01)
    lapse(ib, 0.2)
    assert isinstance(offer(ib, forged(20, EPOCH + 10**6), 0.2), str)
    assert ib.failure is None and ib.nb.impostors == {1}
    assert offer(ib, genuine(20), 0.21) is False
    assert ib.ready() == {1: (genuine(20).lam, genuine(20).z)}


def test_lockstep_race_is_an_impostor_on_the_topic_never_the_agent():
    ib = LockstepInbox([1], n_steps=100, stall_timeout=30.0, now=0.0)
    offer(ib, genuine(0), 0.0)
    ib.stepped(0.0)
    assert offer(ib, forged(1, EPOCH), 0.01) is False                # the forger wins the race
    assert offer(ib, genuine(1), 0.011) == "conflict"
    failure = ib.tick(0.02)
    assert failure is not None and failure.culprit is None
    assert failure.cause is Cause.IMPOSTOR and "agent 1's topic" in failure.detail
    assert ib.nb.impostors == {1}


def test_randomized_lapses_and_races_never_hold_a_realtime_agent_on_forged_values():
    """Genuine agent 1 at 100 steps/s; the attacker lapses writers, restarts, races ahead, replays."""
    import numpy as np
    rng = np.random.default_rng(17)
    ib = RealtimeInbox([1], steps_per_s=RATE)
    forged_steps = races = locked_out = 0
    events = {"lapse_restart": 0, "race": 0, "replay": 0}
    for k in range(20_000):
        now = k / RATE
        got = offer(ib, genuine(k), now)
        assert got in (False, "stale", "duplicate"), got  # never a restart: agent 1 never restarted
        locked_out += got is not False
        for _ in range(int(rng.poisson(0.3))):
            kind = ("lapse_restart", "race", "replay")[int(rng.integers(3))]
            events[kind] += 1
            if kind == "lapse_restart":
                lapse(ib, now)
                offer(ib, forged(k + int(rng.integers(0, 3)), EPOCH + int(rng.integers(1, 10**7))), now)
            elif kind == "race":
                races += offer(ib, forged(k + int(rng.integers(1, 400)), EPOCH), now) is False
            else:
                old = int(rng.integers(max(0, k - 40), k + 1))
                assert offer(ib, genuine(old), now) in ("stale", "duplicate")
        forged_steps += ib.values(k)[0][1] != (genuine(k).lam, genuine(k).z)
    assert min(events.values()) > 1000
    assert ib.nb.impostors == {1}
    # a race ahead holds the agent for at most the streak; a lapse with a new epoch never
    assert forged_steps <= RACE_STREAK * races, (forged_steps, races)
    assert locked_out <= RACE_STREAK * races, (locked_out, races)
    assert ib.latest[1].epoch == EPOCH


def test_a_signed_replay_of_an_earlier_start_gives_way_to_the_genuine_first_sample():
    """Split runs: an earlier run's signed first samples, replayed before the genuine one, stall nothing."""
    ib = LockstepInbox([1], n_steps=100, stall_timeout=30.0, now=0.0)
    earlier = EPOCH - 600 * 10**6
    old = Sample(1, RUN, earlier, 0, 0.0, 9.0, 9.0)
    assert ib.offer(1, old, 0.0, NOW_WALL, authenticated=True) is False
    assert ib.offer(1, genuine(0), 0.01, NOW_WALL, authenticated=True) is False
    assert ib.failure is None
    assert ib.ready() == {1: (genuine(0).lam, genuine(0).z)}
    ib.stepped(0.02)
    # once a step is made, a newer epoch is a restart (lockstep cannot absorb it), named
    assert offer_signed(ib, genuine(1, EPOCH + 10**6), 0.03) == "restarted"
    assert ib.failure.cause is Cause.RESTARTED and ib.failure.culprit == 1


def offer_signed(ib, s, now):
    try:
        return ib.offer(1, s, now, NOW_WALL + now, authenticated=True)
    except Rejected as r:
        return r.reason
