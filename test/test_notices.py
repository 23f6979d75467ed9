"""What an agent says once about its inputs: each refusal reason, another run, a loss, an impostor; unverified keys."""
from __future__ import annotations

from passcoord_ros.agent.constants import LOST_WARN_AFTER_S, UNVERIFIED_AFTER_S, UNVERIFIED_SAMPLES
from passcoord_ros.agent.notices import InputNotices
from passcoord_ros.protocol import Cause, Neighbours, Rejected


def notices(keyed: bool = True) -> tuple[InputNotices, list[tuple[str, str]]]:
    """Notices over neighbours 2 and 3, and the lines they said."""
    said: list[tuple[str, str]] = []
    return InputNotices(Neighbours([2, 3]), lambda level, text: said.append((level, text)), "inventory", keyed), said


def test_every_refusal_is_counted_and_each_reason_and_other_run_said_once():
    n, said = notices()
    for _ in range(5):
        n.refused(2, Rejected("auth"), 0.0)
        n.refused(3, Rejected("run", run=7), 0.0)
    assert n.nb.rejected == {"auth": 5, "run": 5}
    assert [level for level, _ in said] == ["info", "info", "warn"]
    assert "run id 7" in said[-1][1] and "inventory" in said[-1][1]


def test_a_lost_neighbour_is_said_once_after_the_grace_and_alive_again_once():
    n, said = notices()
    n.nb.links[2].lost_since = 1.0
    n.lost(1.0 + LOST_WARN_AFTER_S / 2, lambda j: False)
    assert said == []
    n.lost(1.0 + LOST_WARN_AFTER_S, lambda j: False)
    n.lost(9.0 + LOST_WARN_AFTER_S, lambda j: False)
    assert said == [("warn", "neighbour 2 lost (no liveliness within the lease)")]
    n.nb.links[2].lost_since = None
    n.alive(2)
    n.alive(2)
    assert said[1:] == [("info", "neighbour 2 alive again")]


def test_a_neighbour_that_ended_cleanly_is_not_said_lost_and_impostors_are_said_once():
    n, said = notices(keyed=False)
    n.nb.links[3].lost_since = 0.0
    n.lost(LOST_WARN_AFTER_S, lambda j: True)
    n.nb.impostors.add(3)
    n.impostors()
    n.impostors()
    assert len(said) == 1 and "neighbour 3's topic has a second writer" in said[0][1] and "run with a key" in said[0][1]


def test_samples_that_never_verify_fail_only_past_both_bounds_and_not_once_heard():
    n, _ = notices()
    for _ in range(UNVERIFIED_SAMPLES):
        n.refused(2, Rejected("auth"), 10.0)
    assert n.unverified(10.0 + UNVERIFIED_AFTER_S / 2) is None
    failure = n.unverified(10.0 + UNVERIFIED_AFTER_S)
    assert failure.cause is Cause.UNVERIFIED and failure.culprit == 2
    n.nb.links[2].heard = 11.0                    # it spoke with the key since: a forger's refusals end nothing
    assert n.unverified(10.0 + UNVERIFIED_AFTER_S) is None
