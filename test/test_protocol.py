"""The coupling protocol in process: every rule, each attack of the issue, and randomized floods.

The protocol classes are driven with events (samples, liveliness changes, the
clock) and their decisions compared with what the genuine neighbours sent:
no hostile sample may change what an agent steps with.
"""
from __future__ import annotations

import math
import struct
import time
from collections import Counter

import numpy as np
import pytest
from rclpy.serialization import serialize_message

from passcoord_ros.wire.codec import decode_coupling_raw, encode_coupling_raw
from passcoord_ros.wire.messages import encode_coupling
from passcoord_ros.protocol import (CLOCK_SKEW_S, LOST_GRACE_S, LockstepInbox, RealtimeInbox, Rejected,
                                    Sample)

RUN, NOW_WALL = 123_456_789, 1.8e9          # a run id, and "now" on the wall clock (s)
EPOCH = {1: int((NOW_WALL - 5) * 1e6), 3: int((NOW_WALL - 4) * 1e6)}   # neighbours started 5 and 4 s ago


def genuine(j: int, step: int, epoch: int | None = None, run: int = RUN) -> Sample:
    """Neighbour j's sample of ``step``: values that no attacker could guess."""
    return Sample(j, run, EPOCH[j] if epoch is None else epoch, step, 0.01 * step,
                  math.sin(step + j), math.cos(3 * step - j))


def reason_of(fn) -> str | None:
    try:
        fn()
    except Rejected as r:
        return r.reason
    return None


# -- lockstep rules ----------------------------------------------------------------------------

def lockstep(n_steps: int = 100) -> LockstepInbox:
    return LockstepInbox([1, 3], n_steps, stall_timeout=30.0, now=0.0)


def test_lockstep_steps_only_with_every_neighbours_sample_of_that_step():
    ib = lockstep()
    ib.offer(1, genuine(1, 0), 0.0, NOW_WALL)
    assert ib.ready() is None
    ib.offer(1, genuine(1, 1), 0.0, NOW_WALL)              # one ahead is held
    assert reason_of(lambda: ib.offer(1, genuine(1, 2), 0.0, NOW_WALL)) == "future"
    ib.offer(3, genuine(3, 0), 0.0, NOW_WALL)
    assert ib.ready() == {1: (genuine(1, 0).lam, genuine(1, 0).z), 3: (genuine(3, 0).lam, genuine(3, 0).z)}
    ib.stepped(0.1)
    assert reason_of(lambda: ib.offer(3, genuine(3, 0), 0.0, NOW_WALL)) == "stale"
    assert reason_of(lambda: ib.offer(1, genuine(1, 1), 0.0, NOW_WALL)) == "duplicate"
    forged = Sample(1, RUN, EPOCH[1], 1, 0.01, 7.0, 7.0)
    assert reason_of(lambda: ib.offer(1, forged, 0.0, NOW_WALL)) == "conflict"
    assert ib.ready() is None and set(ib.slots) == {1}     # nothing beyond k + 1 is ever held


def test_lockstep_future_epoch_while_the_neighbour_lives_is_refused_and_reported():
    ib = lockstep()
    ib.offer(1, genuine(1, 0), 0.0, NOW_WALL)
    for n in range(5):   # the attack: five well-formed samples with an epoch from the future
        assert reason_of(lambda: ib.offer(1, genuine(1, 0, epoch=EPOCH[1] + 10**6 * (n + 1)), 0.0,
                                          NOW_WALL)) in ("future_epoch", "duplicate")
    assert reason_of(lambda: ib.offer(1, genuine(1, 1, epoch=EPOCH[1] + 10**9), 0.0, NOW_WALL)) \
        == "future_epoch"
    assert ib.nb.impostors == {1} and ib.failure is None
    ib.offer(1, genuine(1, 1), 0.0, NOW_WALL)               # the genuine agent 1 is still taken
    ib.offer(3, genuine(3, 0), 0.0, NOW_WALL)
    assert ib.ready()[1] == (genuine(1, 0).lam, genuine(1, 0).z)


def test_an_epoch_ahead_of_the_clock_is_refused_even_as_the_first_sample():
    ib = lockstep()
    far = int((NOW_WALL + CLOCK_SKEW_S + 1) * 1e6)
    assert reason_of(lambda: ib.offer(1, genuine(1, 0, epoch=far), 0.0, NOW_WALL)) == "future_epoch"
    ib.offer(1, genuine(1, 0), 0.0, NOW_WALL)
    assert ib.nb.links[1].epoch == EPOCH[1]


def test_another_runs_samples_are_refused_from_the_first_one():
    from passcoord_ros.protocol import check_values
    other = genuine(1, 0, run=RUN + 1)
    values = (other.agent, other.run, other.epoch, other.step, other.t, other.lam, other.z)
    with pytest.raises(Rejected) as err:
        check_values(values, 1, RUN)
    assert err.value.reason == "run" and err.value.run == RUN + 1


def test_lockstep_restart_after_a_lapse_fails_naming_the_restarted_agent():
    ib = lockstep()
    ib.offer(1, genuine(1, 0), 0.0, NOW_WALL)
    ib.nb.liveliness(1, 0, -1, 1.0)                          # its writer lost liveliness
    assert reason_of(lambda: ib.offer(1, genuine(1, 1, epoch=EPOCH[1] + 10**7), 1.5, NOW_WALL)) == "restarted"
    assert (ib.failure.cause, ib.failure.culprit) == ("restarted", 1)


def test_lockstep_lost_neighbour_fails_after_the_grace_naming_it():
    ib = lockstep()
    ib.offer(1, genuine(1, 0), 0.0, NOW_WALL)
    ib.offer(3, genuine(3, 0), 0.0, NOW_WALL)
    ib.nb.liveliness(3, 0, -1, 10.0)
    assert ib.tick(10.0 + LOST_GRACE_S / 2) is None
    ib.nb.liveliness(3, 1, 1, 10.0 + LOST_GRACE_S / 2)        # a starved process, back in time
    assert ib.tick(10.0 + 2 * LOST_GRACE_S) is None
    ib.nb.liveliness(3, 0, -1, 20.0)
    f = ib.tick(20.0 + LOST_GRACE_S + 0.1)
    assert (f.cause, f.culprit) == ("lost", 3) and "agent 3 lost" in f.headline()


def test_lockstep_stall_names_the_one_neighbour_it_waits_for():
    ib = lockstep()
    ib.offer(1, genuine(1, 0), 0.0, NOW_WALL)
    assert ib.tick(29.0) is None
    f = ib.tick(30.5)
    assert (f.cause, f.culprit) == ("stalled", 3) and ib.waiting() == [3]
    assert f.detail.endswith("no step 0 from [3] for 30 s; never heard from [3]"), f.detail    # the stall's facts


def test_a_neighbour_never_heard_may_take_the_start_timeout_and_a_heard_one_the_stall_timeout():
    # a split run: agent 3 waits at its start barrier for a part that starts later (spawn --start-timeout 180);
    # until it has spoken, its step 0 may take that long; once it has, a missing step is a stall after 30 s
    ib = LockstepInbox([1, 3], 100, stall_timeout=30.0, now=0.0, start_timeout=180.0)
    ib.offer(1, genuine(1, 0), 0.0, NOW_WALL)
    assert ib.tick(150.0) is None
    f = ib.tick(180.5)
    assert (f.cause, f.culprit) == ("stalled", 3)
    assert f.detail.endswith("no step 0 from [3] for 180 s; never heard from [3]"), f.detail
    # a chain 1 - 2 - 3 with 3 at its barrier: 2 made step 0 (it has 1's), so 1 has heard 2; 2's step 1 waits
    # for 3, and comes as late: steps below the run's agent count are awaited as long as a start, later ones not
    ib = LockstepInbox([1, 3], 100, stall_timeout=30.0, now=0.0, start_timeout=180.0, start_steps=3)
    t = 0.0
    for k in range(3):
        for j in (1, 3):
            ib.offer(j, genuine(j, k), t, NOW_WALL)
        ib.stepped(t)
        if k == 0:
            assert ib.tick(t + 150.0) is None       # step 1 late, both heard: a start may still hold it
            t += 150.0
    ib.offer(1, genuine(1, 3), t, NOW_WALL)
    assert ib.k == 3 and ib.tick(t + 29.5) is None
    f = ib.tick(t + 30.5)
    assert f.detail == "no step 3 from [3] for 30 s", f.detail


def test_a_stall_says_what_was_refused_meanwhile():
    ib = lockstep()
    ib.offer(1, genuine(1, 0), 0.0, NOW_WALL)
    ib.nb.reject("auth", count=2)
    f = ib.tick(30.5)
    assert f.detail.endswith("never heard from [3]; refused {'auth': 2}"), f.detail


def test_lockstep_finishes_with_every_final_sample():
    ib = lockstep(n_steps=2)
    for k in range(3):
        for j in (1, 3):
            ib.offer(j, genuine(j, k), 0.0, NOW_WALL)
        if ib.ready() is not None:
            ib.stepped(0.0)
    assert ib.k == 2 and ib.ready() is None and ib.finished()


# -- realtime rules ----------------------------------------------------------------------------

def test_realtime_future_epoch_is_taken_only_after_the_old_incarnation_is_gone():
    ib = RealtimeInbox([1, 3])
    ib.offer(1, genuine(1, 10), 0.0, NOW_WALL)
    new = genuine(1, 0, epoch=EPOCH[1] + 10**7)
    for _ in range(5):
        assert reason_of(lambda: ib.offer(1, new, 0.1, NOW_WALL)) == "future_epoch"
    assert ib.latest[1] == genuine(1, 10) and ib.nb.impostors == {1}
    ib.nb.liveliness(1, 0, -1, 1.0)                          # killed: its lease expired
    assert ib.offer(1, new, 2.0, NOW_WALL) is True           # the restart is taken
    assert ib.latest[1] == new
    assert reason_of(lambda: ib.offer(1, genuine(1, 10), 2.1, NOW_WALL)) == "stale_epoch"   # its last, again


def test_realtime_authenticated_new_epoch_is_a_restart_at_once():
    ib = RealtimeInbox([1])
    ib.offer(1, genuine(1, 10), 0.0, NOW_WALL, authenticated=True)
    assert ib.offer(1, genuine(1, 0, epoch=EPOCH[1] + 1), 0.1, NOW_WALL, authenticated=True) is True


def test_realtime_values_age_and_drops():
    ib = RealtimeInbox([1, 3], drop_after=2.0)
    ib.offer(1, genuine(1, 5), 0.0, NOW_WALL)
    ib.offer(3, genuine(3, 7), 0.0, NOW_WALL)
    values, age = ib.values(9)
    assert set(values) == {1, 3} and age == 4
    assert reason_of(lambda: ib.offer(3, genuine(3, 6), 0.1, NOW_WALL)) == "stale"
    ib.nb.links[1].status = "done"                           # a finished neighbour's last values stand
    assert ib.stale(3.0, 2.0) == [3] and ib.tick(3.0) == [3]
    values, _ = ib.values(10)
    assert set(values) == {1}
    ib.offer(3, genuine(3, 8), 3.5, NOW_WALL)                 # back: taken again
    assert set(ib.values(10)[0]) == {1, 3}


# -- randomized: 100,000 hostile events against a genuine run -----------------------------------

def hostile(rng: np.random.Generator, j: int, k: int, sent: list[Sample], key: bytes | None, lead: int = 0):
    """Make one hostile serialized sample on j's topic while the receiver is at step k.

    Returns it with the reason the protocol must give. The attacker sees every
    genuine sample, but has no key.
    """
    g = genuine(j, k)
    kinds = ["run", "sender", "nonfinite", "magnitude", "step", "future", "future_epoch", "clock_epoch",
             "stale_epoch", "oversized", "malformed", "replay"]
    if key is not None:
        kinds += ["forged", "forged_wrong_key"]
    kind = kinds[int(rng.integers(len(kinds)))]
    values = [float(g.agent), float(g.run), float(g.epoch), float(g.step), g.t, g.lam, g.z]
    expect = kind
    if kind == "run":
        values[1] = float(rng.choice([RUN - 1, RUN + 1, 0, 2**47]))
    elif kind == "sender":
        values[0] = float(rng.choice([2, 4, 99]))
    elif kind == "nonfinite":
        values[int(rng.integers(7))] = float(rng.choice([math.nan, math.inf, -math.inf]))
    elif kind == "magnitude":
        values[5] = float(rng.choice([1e12, -1e15]))
    elif kind == "step":
        values[3] = float(k) + 0.5
    elif kind == "future":
        values[3] = float(k + 2 + lead + int(rng.integers(0, 10**6)))
    elif kind in ("future_epoch", "clock_epoch"):
        ahead = 1 + int(rng.integers(0, 10**7)) if kind == "future_epoch" else int((CLOCK_SKEW_S + 10) * 1e6)
        values[2] = float(EPOCH[j] + ahead)
        values[5] += 1.0
        expect = "future_epoch"
    elif kind == "stale_epoch":
        values[2] = float(EPOCH[j] - 1 - int(rng.integers(0, 10**9)))
        values[5] += 1.0
    elif kind == "replay":
        old = sent[-1 - int(rng.integers(0, min(len(sent), 40)))]
        values = [float(old.agent), float(old.run), float(old.epoch), float(old.step), old.t, old.lam, old.z]
        expect = "stale" if old.step < k else "duplicate"
    elif kind == "forged":
        values[5] += 1.0
        expect = "auth"
    if kind == "oversized":
        return encode_coupling_raw(*map(int, values[:4]), *values[4:]) + bytes(int(rng.integers(2000, 20000))), \
            "oversized"
    if kind == "malformed":
        return bytes(rng.integers(0, 256, size=int(rng.integers(0, 300)), dtype=np.uint8)), "malformed"
    if key is None and expect in ("nonfinite", "magnitude", "step", "run", "sender", "future", "future_epoch",
                                  "stale_epoch", "stale", "duplicate"):
        head = encode_coupling_raw(1, 0, 0, 0, 0.0, 0.0, 0.0)[:-56]
        return head + struct.pack("<7d", *values), expect
    # signed: a replay carries the genuine HMAC, anything changed would need the key
    sign = key if kind in ("replay",) else (b"wrong-key-but-long-enough-0123" if kind == "forged_wrong_key"
                                            else None)
    msg = encode_coupling(1, 0, 0, 0, 0.0, 0.0, 0.0, sign)
    msg.data = values
    if sign is not None:
        msg = encode_coupling(*[int(v) if n < 4 and math.isfinite(v) and v == int(v) else v
                                for n, v in enumerate(values)], key=sign)
    if kind == "forged_wrong_key":
        expect = "auth"
    elif key is not None and kind not in ("replay",):
        expect = "auth" if expect not in ("nonfinite",) else "nonfinite"
    return bytes(serialize_message(msg)), expect


def genuine_bytes(s: Sample, key: bytes | None) -> bytes:
    if key is None:
        return encode_coupling_raw(s.agent, s.run, s.epoch, s.step, s.t, s.lam, s.z)
    return bytes(serialize_message(encode_coupling(s.agent, s.run, s.epoch, s.step, s.t, s.lam, s.z, key)))


@pytest.mark.parametrize("key", [None, b"0123456789abcdef0123456789abcdef"], ids=["no-key", "hmac"])
def test_randomized_hostile_flood_never_changes_a_lockstep_trajectory(key):
    rng = np.random.default_rng(2026)
    n_hostile = 30_000         # every kind of refusal occurs (checked below): most 2,400-2,900 times, duplicates 40-50
    n_steps = 2_000
    ib = LockstepInbox([1, 3], n_steps, stall_timeout=30.0, now=0.0)
    expected: Counter = Counter()
    stepped: list[dict] = []
    sent = {1: [], 3: []}
    next_step = {1: 0, 3: 0}
    t0 = time.perf_counter()
    events = 0
    while ib.k < n_steps:
        # the genuine senders are at most one step ahead of the receiver
        for j in (1, 3):
            if next_step[j] <= ib.k + 1 and rng.random() < 0.5:
                s = genuine(j, next_step[j])
                sent[j].append(s)
                decoded = decode_coupling_raw(genuine_bytes(s, key), j, RUN, key)
                ib.offer(j, decoded, 0.0, NOW_WALL, key is not None)
                next_step[j] += 1
        for _ in range(int(rng.poisson(n_hostile / (2 * n_steps)))):
            j = int(rng.choice([1, 3]))
            if not sent[j]:
                continue
            data, reason = hostile(rng, j, ib.k, sent[j], key)
            try:
                ib.offer(j, decode_coupling_raw(data, j, RUN, key), 0.0, NOW_WALL, key is not None)
                got = None
            except Rejected as r:
                got = r.reason
            assert got == reason, (reason, got)
            expected[reason] += 1
            events += 1
        while (values := ib.ready()) is not None:
            stepped.append(values)
            ib.stepped(0.0)
    rate = events / (time.perf_counter() - t0)
    assert events >= n_hostile and ib.failure is None
    for k, values in enumerate(stepped):   # exactly the genuine values, step by step
        assert values == {j: (genuine(j, k).lam, genuine(j, k).z) for j in (1, 3)}
    assert len(stepped) == n_steps
    always = {"nonfinite", "oversized", "malformed", "duplicate", "stale"}
    assert set(expected) == always | ({"auth"} if key else {"run", "sender", "future", "future_epoch", "stale_epoch",
                                                            "magnitude", "step"})
    print(f"{events} hostile events at {rate:,.0f}/s: {dict(expected)}")


def test_randomized_hostile_flood_never_reaches_a_realtime_agents_values():
    """Realtime takes the newest sample: after every genuine one, it is what the agent uses."""
    rng = np.random.default_rng(7)
    ib = RealtimeInbox([1, 3], steps_per_s=100.0)     # dt = 0.01, speed 1: 500 steps lead at most
    sent = {1: [], 3: []}
    counts: Counter = Counter()
    for step in range(20_000):
        j = 1 + 2 * (step % 2)
        s = genuine(j, step // 2)
        sent[j].append(s)
        ib.offer(j, decode_coupling_raw(genuine_bytes(s, None), j, RUN), 0.0, NOW_WALL)
        for _ in range(5):
            h = int(rng.choice([1, 3]))
            if not sent[h]:
                continue
            data, _ = hostile(rng, h, sent[h][-1].step + 1, sent[h], None, lead=500)
            with pytest.raises(Rejected) as err:
                ib.offer(h, decode_coupling_raw(data, h, RUN), 0.0, NOW_WALL)
            counts[err.value.reason] += 1
        assert ib.latest[j] == s
    assert counts["future_epoch"] > 0 and counts["run"] > 0 and ib.nb.impostors == {1, 3}


def test_a_neighbour_removed_from_the_scenario_is_forgotten_in_both_modes():
    ib = lockstep()
    ib.offer(1, genuine(1, 0), 0.0, NOW_WALL)
    ib.forget(3)
    assert ib.ready() == {1: (genuine(1, 0).lam, genuine(1, 0).z)}        # no longer waits for agent 3
    assert reason_of(lambda: ib.offer(3, genuine(3, 0), 0.0, NOW_WALL)) == "sender"
    rt = RealtimeInbox([1, 3])
    rt.offer(3, genuine(3, 4), 0.0, NOW_WALL)
    rt.forget(3)
    assert rt.values(5) == ({}, 0)


def test_a_plants_outputs_are_checked_and_held():
    from passcoord_ros.protocol import PlantLink
    link = PlantLink(2, timeout=5.0, now=0.0)
    link.offer([0.0, 0.0, 1.5], 0, 0.1, lockstep=True)
    link.offer([1.0, 0.01, 1.6], 0, 0.1, lockstep=True)                 # one ahead is held
    for values, reason in (([2.0, 0.02, 1.7], "plant_step"), ([0.0, 0.0, 9.9], "plant_duplicate"),
                           ([1.7], "plant_step"), ([0.5, 0.0, 1.0], "plant_step"),
                           ([0.0, float("nan"), 1.0], "plant_nonfinite"), ([0.0, 0.0, 1e12], "plant_magnitude"),
                           ([1.0, 2.0], "plant_length")):
        assert reason_of(lambda: link.offer(values, 0, 0.2, lockstep=True)) == reason, values
    assert link.take(0) == 1.5 and link.take(0) is None and link.peek(1) == 1.6
    rt = PlantLink(2, timeout=5.0, now=0.0)
    rt.offer([1.25], 0, 0.1, lockstep=False)                            # a hardware driver: just y
    assert reason_of(lambda: rt.offer([float("inf")], 0, 0.2, lockstep=False)) == "plant_nonfinite"
    assert rt.latest == 1.25                                            # the last good value stands
    assert rt.tick(5.0, False, 10) is None
    f = rt.tick(5.2, False, 10)
    assert f.headline().startswith("plant of agent 2 stalled: no output for 5 s")
    assert rt.tick(5.2, False, 10, lockstep=True) is None               # lockstep: silence is waiting
    rt.liveliness(0, -1, 6.0)
    assert rt.tick(6.0 + LOST_GRACE_S, False, 10, lockstep=True).headline().startswith("plant of agent 2 lost")


def test_a_plant_nodes_older_incarnation_is_a_replay_and_a_newer_one_is_taken_from_its_first_sample():
    from passcoord_ros.protocol import PlantLink
    link = PlantLink(2, timeout=5.0, now=0.0, max_lead=100)
    link.offer([0.0, 0.0, 1.5], 0, 0.1, lockstep=False, incarnation=1_000)
    link.offer([1.0, 0.01, 1.6], 1, 0.2, lockstep=False)                # a bare sample names none: taken
    assert reason_of(lambda: link.offer([2.0, 0.02, 9.9], 1, 0.3, lockstep=False, incarnation=999)) == \
        "plant_stale_epoch"
    assert link.latest == 1.6 and link.incarnation == 1_000
    # a restarted plant node (a later start): its first sample moves the incarnation on, even refused
    assert reason_of(lambda: link.offer([0.0, 0.0, 7.0], 1, 0.4, lockstep=False, incarnation=2_000)) == "plant_stale"
    assert link.incarnation == 2_000
    assert reason_of(lambda: link.offer([3.0, 0.03, 9.9], 1, 0.5, lockstep=False, incarnation=1_000)) == \
        "plant_stale_epoch"
    link.offer([2.0, 0.02, 1.7], 1, 0.6, lockstep=False, incarnation=2_000)
    assert link.latest == 1.7
