"""The coupling protocol, ROS-free: what an agent accepts, when it steps, when it fails, whom it blames.

The agent node turns rclpy callbacks into calls on these classes and carries
out their decisions; every rule lives here and is unit-tested in process.

A coupling sample is ``(agent, run, epoch, step, t, lambda, z)``:

- ``run``: the run's identity, shared by every agent of one run (spawn draws
  it; hand-started nodes take ``-p run_id:=``). A sample of another run is
  refused (``run``) from the very first message, so two runs in one domain
  never mix.
- ``epoch``: the sender's start time (wall clock, microseconds). A restarted
  agent has a larger one. A new epoch is taken only when the previous
  incarnation is gone (one of the topic's writers lost its liveliness since
  the epoch was adopted) or when the sample is authenticated; an epoch from
  the future while the known incarnation lives is refused (``future_epoch``),
  and so is any epoch more than :data:`CLOCK_SKEW_S` ahead of this host's clock.
- ``step``: lockstep takes step k of every neighbour to make its own step k
  (:class:`LockstepInbox`); realtime takes the newest (:class:`RealtimeInbox`).

Without ``--auth-key`` a publisher that copies a neighbour's run, epoch and
next step can race it (it is counted as ``conflict`` when both arrive in
lockstep); with a key every sample is authenticated and nothing else is taken.
"""
from __future__ import annotations

import hashlib
import math
from collections import Counter
from dataclasses import dataclass, field
from enum import Enum
from typing import NamedTuple

#: Coupling values beyond this are refused as absurd (the paper's examples stay below 1e2).
MAX_MAGNITUDE = 1e9
#: An epoch (a start time) this far ahead of the receiver's clock is a forgery or a broken clock.
CLOCK_SKEW_S = 60.0
#: A lost neighbour gets this long to come back before it counts: its last data may be in
#: flight, and a CPU-starved (not dead) process can miss its lease for a moment.
LOST_GRACE_S = 2.0
#: Realtime: how far (in seconds of steps) a sample may lead the previous one of its sender.
MAX_LEAD_S = 5.0
#: Run identities are integers below this (exact in a double).
RUN_ID_LIMIT = 2 ** 48
#: Without a key, a new epoch is a restart only when the known incarnation has been silent this
#: long (and a writer on its topic lapsed): a crashed agent is silent for its whole lease (1 s).
OLD_SILENT_S = 0.5
#: Realtime: this many samples of the known incarnation in a row, step after step, refused as
#: stale mean the sample ahead of them was forged; the genuine stream is taken back, the topic flagged.
RACE_STREAK = 3
#: Realtime: a sample more than this many steps ahead of its predecessor is a jump; the stream
#: behind a jump may take the newest place back (see :data:`RACE_STREAK`).
RACE_JUMP = 2
#: Epochs found to be an impostor's, remembered per neighbour (bounded).
MAX_BANNED_EPOCHS = 16


def scenario_run_id(name: str) -> int:
    """Derive the run of nodes given no ``run_id`` from the scenario's name.

    Hand-started nodes, or a run split across hosts: every part agrees without being told.
    """
    return int.from_bytes(hashlib.sha256(b"passcoord-run\0" + name.encode()).digest()[:6], "big") % RUN_ID_LIMIT


class Rejected(Exception):
    """A coupling sample that must not touch the state; ``reason`` is a counter key."""

    def __init__(self, reason: str, detail: str = "", run: int | None = None) -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.run = run       # for ``run``: the foreign run's identity


class Sample(NamedTuple):
    """One decoded coupling sample (a tuple: cheap to make on the hot path)."""

    agent: int
    run: int
    epoch: int
    step: int
    t: float
    lam: float
    z: float


#: ``new_sample(Sample, fields)``: a Sample without NamedTuple's Python-level ``__new__`` (one per message).
new_sample = tuple.__new__


class Cause(str, Enum):
    """Why a run failed; the value is the word used on the wire, in the facts and in the docs."""

    LOST = "lost"              # liveliness lease expired (killed, partitioned)
    STALLED = "stalled"        # no step (lockstep) or no output (a plant) for the stall timeout
    RESTARTED = "restarted"    # a neighbour came back in a new epoch (lockstep cannot absorb it)
    DIVERGED = "diverged"      # the state left the finite world
    MISSING = "missing"        # neighbours or a plant never appeared within the start timeout
    CRASHED = "crashed"        # the model (a user's plant) raised
    IMPOSTOR = "impostor"      # two different samples for one step on a neighbour's topic
    UNVERIFIED = "unverified"  # a neighbour's samples never verify with this run's key (another key)

    def __str__(self) -> str:
        """Return the word itself (``lost``), as the headlines and JSON show it."""
        return self.value


@dataclass(frozen=True)
class Failure:
    """Why a run cannot go on, and the agent at fault (``culprit``; None: nobody in particular)."""

    cause: Cause          # a Cause, or its word (converted)
    culprit: int | None
    detail: str
    part: str = ""        # "plant": the agent's external plant is at fault, not the agent

    def __post_init__(self) -> None:
        """Take a cause's word (``"lost"``) as the :class:`Cause` it names; an unknown word is an error."""
        object.__setattr__(self, "cause", Cause(self.cause))

    def headline(self) -> str:
        """One line: who failed how, and the detail (``agent 3 lost: liveliness lease expired ...``)."""
        if self.culprit is None:
            who = self.cause
        else:
            who = (f"{self.part} of agent {self.culprit}" if self.part else f"agent {self.culprit}") + " " + self.cause
        return f"{who}: {self.detail}" if self.detail else who


def check_values(values, expected_agent: int, run: int) -> Sample:
    """The checks every sample passes, whatever its encoding; raises :class:`Rejected`."""
    if not math.isfinite(sum(values)) and not all(math.isfinite(v) for v in values):
        raise Rejected("nonfinite")       # a finite sum means every value is finite: one check
    agent, run_id, epoch, step, t, lam, z = values
    if agent != expected_agent:
        raise Rejected("sender", f"agent {agent:g} on agent {expected_agent}'s topic")
    if run_id != run:
        raise Rejected("run", f"run {run_id:.0f}, this run is {run}",
                       int(run_id) if 0 <= run_id < RUN_ID_LIMIT and run_id == int(run_id) else None)
    step_i, epoch_i = int(step), int(epoch)
    if step < 0 or step != step_i or epoch != epoch_i or epoch < 0:
        raise Rejected("step", f"step {step:g}, epoch {epoch:g}")
    if abs(lam) > MAX_MAGNITUDE or abs(z) > MAX_MAGNITUDE or abs(t) > MAX_MAGNITUDE:
        raise Rejected("magnitude")
    return new_sample(Sample, (int(agent), int(run_id), epoch_i, step_i, t, lam, z))


@dataclass
class Link:
    """What an agent knows of one neighbour."""

    epoch: int | None = None
    lapsed: bool = False          # a writer on its topic lost liveliness since the epoch was adopted
    lost_since: float | None = None
    heard: float | None = None    # when its last sample was accepted (monotonic)
    status: str = ""
    dropped: bool = False
    previous: int | None = None   # the epoch an unauthenticated restart replaced (to undo a takeover)
    banned: set = field(default_factory=set)   # epochs found to be an impostor's
    previous_step: int = -1       # the last step heard of that replaced epoch
    behind: int = 0               # realtime: samples refused as stale in a row, each newer than the last
    behind_step: int = -1
    anchor: int = -1              # realtime: the newest step of the stream without a jump ahead
    passed: int = 0               # realtime: samples at or behind the anchor in a row, each just after the last
    passed_step: int = -1
    in_sequence: int = 0          # realtime: samples in a row, each at most RACE_JUMP after the last


@dataclass
class Neighbours:
    """Epochs and liveness of every neighbour: the rules both modes share."""

    ids: list[int]
    links: dict[int, Link] = field(default_factory=dict)
    rejected: Counter = field(default_factory=Counter)
    #: neighbours whose topic carried a new epoch while the known incarnation lived
    impostors: set[int] = field(default_factory=set)
    #: other runs seen on the neighbours' topics (their run ids)
    other_runs: set[int] = field(default_factory=set)

    def __post_init__(self) -> None:
        for j in self.ids:
            self.links.setdefault(j, Link())

    def add(self, j: int) -> None:
        """Make j a neighbour (a scenario edit); known ones are kept as they are."""
        if j not in self.ids:
            self.ids.append(j)
        self.links.setdefault(j, Link())

    def remove(self, j: int) -> None:
        """Forget neighbour j (a scenario edit)."""
        if j in self.ids:
            self.ids.remove(j)
        self.links.pop(j, None)

    def reject(self, reason: str, run: int | None = None, count: int = 1) -> None:
        """Count ``count`` refused samples under ``reason``; ``run``: the foreign run's identity."""
        self.rejected[reason] += count
        if reason == "run" and run is not None and len(self.other_runs) < 16:
            self.other_runs.add(run)

    def epoch_verdict(self, j: int, s: Sample, wall_s: float, authenticated: bool,
                      now: float | None = None) -> str:
        """``first``, ``same``, ``new`` (a new incarnation of j) or ``revert``, or raise :class:`Rejected`.

        Without a key a new epoch is taken only when the known incarnation is gone: a
        writer on the topic lapsed and the known epoch has been silent for
        :data:`OLD_SILENT_S` (at ``now``, monotonic). ``revert``: the incarnation an
        unauthenticated restart replaced still speaks, so that restart was an impostor's
        (:meth:`revert` undoes it). Changes nothing but the impostor record: :meth:`adopt`
        takes the epoch.
        """
        link = self.links[j]
        if s.epoch > (wall_s + CLOCK_SKEW_S) * 1e6:
            self.impostors.add(j)
            raise Rejected("future_epoch", f"epoch {s.epoch} is ahead of this host's clock")
        if link.epoch is None:
            return "first"
        if s.epoch == link.epoch:
            return "same"
        if s.epoch in link.banned:
            raise Rejected("impostor")
        if s.epoch < link.epoch:
            if s.epoch == link.previous and s.step > link.previous_step:
                return "revert"           # the replaced incarnation goes on: it was never gone
            raise Rejected("stale_epoch")
        if authenticated:
            return "new"
        speaking = now is not None and link.heard is not None and now - link.heard < OLD_SILENT_S
        if not link.lapsed or speaking:
            self.impostors.add(j)
            raise Rejected("future_epoch", f"agent {j}'s known incarnation is alive")
        return "new"

    def adopt(self, j: int, epoch: int, restart_unauthenticated: bool = False, last_step: int = -1) -> None:
        """Take ``epoch`` as j's incarnation; an unauthenticated restart keeps the old one to undo it."""
        link = self.links[j]
        link.previous = link.epoch if restart_unauthenticated else None
        link.previous_step = last_step
        link.epoch, link.lapsed = epoch, False

    def revert(self, j: int) -> None:
        """The restart to j's current epoch was an impostor's: ban that epoch, go back to the old one."""
        link = self.links[j]
        if len(link.banned) < MAX_BANNED_EPOCHS:
            link.banned.add(link.epoch)
        link.epoch, link.previous = link.previous, None
        self.impostors.add(j)

    def heard_from(self, j: int, now: float) -> None:
        """A sample of j was taken at ``now``: j is alive and not dropped."""
        link = self.links[j]
        link.heard = now
        link.lost_since = None
        link.dropped = False

    def liveliness(self, j: int, alive_count: int, alive_change: int, now: float) -> None:
        """A liveliness change on j's topic: note a lapse, and since when j has no live writer."""
        link = self.links.get(j)
        if link is None:
            return
        if alive_change < 0:
            link.lapsed = True
        if alive_count == 0 and alive_change < 0:
            if link.lost_since is None:
                link.lost_since = now
        elif alive_count > 0:
            link.lost_since = None

    def lost(self) -> list[int]:
        """Neighbours without a live writer on their topic, in id order."""
        return sorted(j for j, link in self.links.items() if link.lost_since is not None)

    def dropped(self) -> list[int]:
        """Neighbours dropped in realtime (they left or were gone too long), in id order."""
        return sorted(j for j, link in self.links.items() if link.dropped)


class LockstepInbox:
    """Lockstep: step k is made from every neighbour's step-k sample, exactly once each.

    Only steps k and k + 1 are held (a neighbour is at most one step ahead), so
    memory is bounded whatever arrives. With ``delay`` K (the delayed reference,
    ``simulate --delay-steps K``) step k is made from the neighbours' samples of step
    max(k - K, 0): steps max(k - K, 0) to k + K + 1 are held (a neighbour is then at
    most K + 1 steps ahead), each slot until the last step that uses it.
    """

    def __init__(self, neighbours: list[int], n_steps: int, stall_timeout: float, now: float,
                 delay: int = 0, start_timeout: float = 0.0, start_steps: int = 1) -> None:
        self.nb = Neighbours(list(neighbours))
        self.n_steps = n_steps
        self.stall_timeout = stall_timeout
        #: an agent may wait at its start barrier this long (for a part of the run that starts later);
        #: its step 0 then comes that late, and each agent h hops away from it makes step h - 1 and
        #: waits for its step h as long: steps below ``start_steps`` (the run's agent count, more than
        #: any path's hops) are awaited at least ``start_timeout``, and so is any step from a neighbour
        #: never heard from
        self.start_timeout = start_timeout
        self.start_steps = start_steps
        self.delay = delay
        self.k = 0
        self.slots: dict[int, dict[int, tuple[float, float]]] = {}
        self.last_progress = now
        self.failure: Failure | None = None

    def offer(self, j: int, s: Sample, now: float, wall_s: float, authenticated: bool = False) -> bool:
        """Admit one decoded sample of neighbour j or raise :class:`Rejected`.

        False: in lockstep a neighbour's restart is never taken (it fails the run), unlike
        :meth:`RealtimeInbox.offer`'s True.
        """
        link = self.nb.links.get(j)
        if link is None:
            raise Rejected("sender", f"agent {j} is no neighbour")
        # the known incarnation (every sample but the first): no clock or restart rule to apply
        verdict = "same" if s.epoch == link.epoch else self.nb.epoch_verdict(j, s, wall_s, authenticated, now)
        if verdict == "new" and self.k == 0 and authenticated:
            # before the first step nothing used the older epoch: a sample of an earlier run or start,
            # replayed before the genuine one came, gives way to it
            self.forget_samples(j)
            self.nb.adopt(j, s.epoch)
            verdict = "same"
        if verdict == "new":
            self._fail(Failure(Cause.RESTARTED, j, f"at step {self.k}; lockstep cannot absorb a restart"))
            raise Rejected("restarted")
        step = s.step
        if step < self.needed():
            raise Rejected("stale")
        if step > self.k + 1 + self.delay:
            raise Rejected("future")
        slot = self.slots.get(step)
        if slot is None:
            slot = self.slots[step] = {}
        elif j in slot:
            if slot[j] == (s.lam, s.z):
                raise Rejected("duplicate")
            self.nb.impostors.add(j)     # two values for one step: someone else writes on j's topic
            self._fail(Failure(Cause.IMPOSTOR, None, f"two different step {step} samples on agent {j}'s topic: "
                                                     f"a publisher other than agent {j} writes there (run with a key)"))
            raise Rejected("conflict")
        if verdict == "first":
            self.nb.adopt(j, s.epoch)
        slot[j] = (s.lam, s.z)
        link.heard = now
        if link.lost_since is not None or link.dropped:
            self.nb.heard_from(j, now)
        return False

    def needed(self) -> int:
        """The step whose samples step k is made from: k, or max(k - K, 0) with a delay K."""
        return max(self.k - self.delay, 0)

    def ready(self) -> dict[int, tuple[float, float]] | None:
        """The neighbour values of step k when all are in (and the step is still to make), else None."""
        if self.failure or self.k >= self.n_steps:
            return None
        slot = self.slots.get(self.needed())
        if slot is None:
            return None if self.nb.ids else {}
        return slot if len(slot) == len(self.nb.ids) else None

    def stepped(self, now: float) -> None:
        """Step k was made at ``now``: k + 1 is next, and a slot no later step uses goes."""
        used = self.needed()
        self.k += 1
        if self.needed() > used:
            self.slots.pop(used, None)
        self.last_progress = now

    def finished(self) -> bool:
        """Every step made and every neighbour's final sample in."""
        return self.k >= self.n_steps and len(self.slots.get(self.n_steps, {})) == len(self.nb.ids)

    def tick(self, now: float) -> Failure | None:
        """Lost and stalled neighbours; the failure (sticky) or None."""
        if self.failure:
            return self.failure
        for j in self.nb.lost():
            link = self.nb.links[j]
            if now - link.lost_since < LOST_GRACE_S or link.heard is None:
                continue   # one that never spoke is the start and stall timeouts' business
            if j not in self.slots.get(self.n_steps, {}):   # its last step never came
                return self._fail(Failure(Cause.LOST, j, f"liveliness lease expired at step {self.k}"))
        bound = self.stall_bound()
        if now - self.last_progress > bound:
            waiting = self.waiting()
            culprit = waiting[0] if len(waiting) == 1 else None
            return self._fail(Failure(Cause.STALLED, culprit, f"no step {self.k} from {waiting} for "
                                                              f"{bound:g} s" + self._heard_of(waiting)))
        return None

    def stall_bound(self) -> float:
        """How long the awaited step may take: the stall timeout, or the start timeout while a start may hold it."""
        if self.k < self.start_steps or any(self.nb.links[j].heard is None for j in self.waiting()):
            return max(self.stall_timeout, self.start_timeout)
        return self.stall_timeout

    def _heard_of(self, waiting: list[int]) -> str:
        """What a stall's line adds: the awaited neighbours never heard at all, and what was refused."""
        never = [j for j in waiting if self.nb.links[j].heard is None]
        refused = dict(sorted(self.nb.rejected.items()))
        return (f"; never heard from {never}" if never else "") + (f"; refused {refused}" if refused else "")

    def forget(self, j: int) -> None:
        """Neighbour j is no longer one (a scenario edit): its samples and its rules go."""
        self.nb.remove(j)
        for slot in self.slots.values():
            slot.pop(j, None)

    def forget_samples(self, j: int) -> None:
        """Drop what is held of neighbour j (its samples of steps k and k + 1)."""
        for slot in self.slots.values():
            slot.pop(j, None)

    def waiting(self) -> list[int]:
        """Neighbours whose sample for step k (of step k - K with a delay) has not come yet."""
        slot = self.slots.get(self.needed(), {})
        return [j for j in self.nb.ids if j not in slot]

    def _fail(self, failure: Failure) -> Failure:
        if self.failure is None:
            self.failure = failure
        return self.failure


class RealtimeInbox:
    """Realtime: every step uses each neighbour's newest sample, whatever its age.

    A neighbour steps at the same rate (``steps_per_s``), so a sample may lead its
    predecessor by at most ``MAX_LEAD_S`` seconds of steps plus twice the time since
    that predecessor was heard; anything further ahead (``future``) would hold the
    agent on one value while the genuine samples are refused as stale.
    """

    def __init__(self, neighbours: list[int], drop_after: float = 0.0, steps_per_s: float = 0.0) -> None:
        self.nb = Neighbours(list(neighbours))
        self.drop_after = drop_after
        self.steps_per_s = steps_per_s
        self.latest: dict[int, Sample] = {}
        self.failure: Failure | None = None

    def offer(self, j: int, s: Sample, now: float, wall_s: float, authenticated: bool = False) -> bool:
        """Admit one decoded sample or raise :class:`Rejected`; True when j restarted."""
        if j not in self.nb.links:
            raise Rejected("sender", f"agent {j} is no neighbour")
        verdict = self.nb.epoch_verdict(j, s, wall_s, authenticated, now)
        if verdict == "revert":
            self.nb.revert(j)
        restarted = verdict == "new"
        prev = None if restarted or verdict == "revert" else self.latest.get(j)
        if prev is not None:
            self._check_order(j, s, prev, now)
        if verdict in ("first", "new"):
            old = self.latest.get(j)
            self.nb.adopt(j, s.epoch, restarted and not authenticated, old.step if old else -1)
        if prev is None:
            self.nb.links[j].anchor = s.step
        self.latest[j] = s
        self.nb.heard_from(j, now)
        return restarted

    def _check_order(self, j: int, s: Sample, prev: Sample, now: float) -> None:
        """Refuse a sample not after ``prev`` or too far ahead of it; a forged lead does not lock j out."""
        link = self.nb.links[j]
        if s.step > prev.step:
            silent = now - link.heard if link.heard is not None else 0.0
            if self.steps_per_s and s.step - prev.step > self.steps_per_s * (MAX_LEAD_S + 2.0 * silent):
                raise Rejected("future", f"step {s.step} leads step {prev.step} by more than it can")
            # the streak behind (link.behind) is not reset here: a forger that leads each genuine
            # sample is taken between them, and the genuine stream behind still goes on in order
            link.in_sequence = link.in_sequence + 1 if s.step - prev.step <= RACE_JUMP else 0
            if s.step - link.anchor <= RACE_JUMP or link.in_sequence >= RACE_STREAK:
                link.anchor = s.step      # the stream goes on (or a jump was confirmed by its successors)
            return
        if s.step == prev.step:
            if (s.t, s.lam, s.z) == (prev.t, prev.lam, prev.z):
                raise Rejected("duplicate")
            # two different samples of one step: one of them is forged
            self.nb.impostors.add(j)
        if s.step <= link.anchor:
            # behind what the taken stream has passed: a replay, or a second stream on the topic,
            # which an unbroken streak of such samples shows (one of the two streams is forged)
            link.passed = link.passed + 1 if 0 < s.step - link.passed_step <= RACE_JUMP else 1
            link.passed_step = s.step
            if link.passed >= RACE_STREAK:
                self.nb.impostors.add(j)
            raise Rejected("stale")
        in_order = 0 < s.step - link.behind_step <= RACE_JUMP    # the stream behind goes on step by step
        link.behind = link.behind + 1 if in_order else 1
        link.behind_step = s.step
        if link.behind < RACE_STREAK:
            raise Rejected("stale")
        # a stream going on between the sample before the newest and the newest: the newest was forged
        link.behind, link.anchor = 0, s.step
        self.nb.impostors.add(j)

    def values(self, k: int) -> tuple[dict[int, tuple[float, float]], int]:
        """Neighbour values for step k (dropped ones left out) and their largest age in steps."""
        links = self.nb.links
        use = {j: s for j, s in self.latest.items() if not links[j].dropped}
        age = max((k - s.step for s in use.values()), default=0)
        return {j: (s.lam, s.z) for j, s in use.items()}, age

    def stale(self, now: float, after: float) -> list[int]:
        """Neighbours silent (or lost) for more than ``after`` seconds that have not finished."""
        out = []
        for j, link in self.nb.links.items():
            if link.status == "done" or link.dropped:
                continue
            silent = link.heard is not None and now - link.heard > after
            lost = link.lost_since is not None and now - link.lost_since > after
            if silent or lost:
                out.append(j)
        return out

    def tick(self, now: float) -> list[int]:
        """Drop neighbours gone longer than ``drop_after`` (never a finished one); returns new drops."""
        if not self.drop_after:
            return []
        new = self.stale(now, self.drop_after)
        for j in new:
            self.nb.links[j].dropped = True
        return new

    def leaving(self, j: int) -> bool:
        """Neighbour j announced it leaves: drop it; True when it was not dropped already."""
        link = self.nb.links.get(j)
        if link is None or link.dropped:
            return False
        link.dropped = True
        return True

    def forget(self, j: int) -> None:
        """Neighbour j is no longer one (a scenario edit)."""
        self.latest.pop(j, None)
        self.nb.remove(j)


class PlantLink:
    """An agent's external plant: the measured outputs y_k it sends, checked and held.

    A sample is ``[step, t, y]`` (a simulated plant node, lockstep or realtime) or ``[y]``
    (a hardware driver; realtime only). Refused: wrong length (``plant_length``), not finite
    (``plant_nonfinite``), beyond 1e9 (``plant_magnitude``), a bad step (``plant_step``).
    Lockstep holds steps k and k + 1 only; realtime keeps the newest good value, and refuses
    one more than ``max_lead`` steps ahead of the agent (``plant_future``).

    A plant node names its incarnation (its start time) in each bound sample: once one is
    seen, a sample of an older one is a replay (``plant_stale_epoch``); a newer one is
    taken from its first sample on, even a sample refused for another reason.
    """

    def __init__(self, agent: int, timeout: float, now: float, max_lead: int = 0) -> None:
        self.agent = agent
        self.timeout = timeout
        self.max_lead = max_lead       # realtime: the most steps an output may lead the agent (0: any)
        self.by_step: dict[int, float] = {}
        self.latest: float | None = None
        self.latest_step = -1
        self.heard: float | None = None
        self.lost_since: float | None = None
        self.created = now
        self.incarnation = 0           # the newest plant incarnation seen (0: none yet)

    def offer(self, values, k: int, now: float, lockstep: bool, incarnation: int | None = None) -> None:
        """Admit one sample while the agent is at step k, or raise :class:`Rejected`.

        ``incarnation``: the plant's, from a bound sample (None: a bare one, which names none).
        """
        if incarnation is not None:
            if incarnation < self.incarnation:
                raise Rejected("plant_stale_epoch")
            self.incarnation = incarnation
        if len(values) not in (1, 3):
            raise Rejected("plant_length", f"{len(values)} values, expected [step, t, y] or [y]")
        if not all(math.isfinite(v) for v in values):
            raise Rejected("plant_nonfinite")
        y = values[-1]
        if abs(y) > MAX_MAGNITUDE:
            raise Rejected("plant_magnitude")
        step = int(values[0]) if len(values) == 3 else -1
        if len(values) == 3 and (values[0] != step or step < 0):
            raise Rejected("plant_step", f"step {values[0]:g}")
        if lockstep:
            if step < 0:
                raise Rejected("plant_step", "lockstep needs [step, t, y]")
            if step < k or step > k + 1:
                raise Rejected("plant_step", f"step {step} while at {k}")
            if step in self.by_step:
                raise Rejected("plant_duplicate")
            self.by_step[step] = y
        elif step >= 0 and step < self.latest_step:
            raise Rejected("plant_stale")
        elif self.max_lead and step > k + self.max_lead:
            # an output far ahead of the agent would make every genuine one after it stale, and the
            # innocent plant silent: refused, as a neighbour's ``future`` sample is
            raise Rejected("plant_future", f"step {step} while at {k}")
        self.latest, self.latest_step = y, step
        self.heard, self.lost_since = now, None

    def take(self, k: int) -> float | None:
        """Lockstep: y_k if it is in (and forget it); None to wait."""
        return self.by_step.pop(k, None)

    def peek(self, k: int) -> float | None:
        """Lockstep: y_k if it is in (kept), else None."""
        return self.by_step.get(k)

    def liveliness(self, alive_count: int, alive_change: int, now: float) -> None:
        """A liveliness change of the plant's writer: since when it has none alive."""
        if alive_count == 0 and alive_change < 0:
            self.lost_since = self.lost_since or now
        elif alive_count > 0:
            self.lost_since = None

    def tick(self, now: float, finished: bool, step: int, lockstep: bool = False) -> Failure | None:
        """The plant's faults: its writer lost (after the grace), or (realtime) silent past its timeout.

        In lockstep a plant answers each input, so silence while the agent waits is no fault.
        """
        if finished:
            return None
        if self.lost_since is not None and now - self.lost_since >= LOST_GRACE_S and self.heard is not None:
            return Failure(Cause.LOST, self.agent, f"liveliness lease expired at step {step}", part="plant")
        if lockstep:
            return None
        if self.heard is not None and now - self.heard > self.timeout:
            return Failure(Cause.STALLED, self.agent, f"no output for {self.timeout:g} s at step {step}", part="plant")
        return None
