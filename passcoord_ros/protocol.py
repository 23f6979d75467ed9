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


@dataclass(frozen=True)
class Failure:
    """Why a run cannot go on, and the agent at fault (``culprit``; None: nobody in particular)."""

    cause: str            # lost, stalled, restarted, diverged, timeout
    culprit: int | None
    detail: str
    part: str = ""        # "plant": the agent's external plant is at fault, not the agent

    def headline(self) -> str:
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
    if step < 0 or step != int(step) or epoch != int(epoch) or epoch < 0:
        raise Rejected("step", f"step {step:g}, epoch {epoch:g}")
    if abs(lam) > MAX_MAGNITUDE or abs(z) > MAX_MAGNITUDE or abs(t) > MAX_MAGNITUDE:
        raise Rejected("magnitude")
    return Sample(int(agent), int(run_id), int(epoch), int(step), t, lam, z)


@dataclass
class Link:
    """What an agent knows of one neighbour."""

    epoch: int | None = None
    lapsed: bool = False          # a writer on its topic lost liveliness since the epoch was adopted
    lost_since: float | None = None
    heard: float | None = None    # when its last sample was accepted (monotonic)
    status: str = ""
    dropped: bool = False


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
        if j not in self.ids:
            self.ids.append(j)
        self.links.setdefault(j, Link())

    def remove(self, j: int) -> None:
        if j in self.ids:
            self.ids.remove(j)
        self.links.pop(j, None)

    def reject(self, reason: str, run: int | None = None) -> None:
        self.rejected[reason] += 1
        if reason == "run" and run is not None and len(self.other_runs) < 16:
            self.other_runs.add(run)

    def epoch_verdict(self, j: int, s: Sample, wall_s: float, authenticated: bool) -> str:
        """``first``, ``same`` or ``new`` (a new incarnation of j), or raise :class:`Rejected`.

        Changes nothing but the impostor record: :meth:`adopt` takes the epoch.
        """
        link = self.links[j]
        if s.epoch > (wall_s + CLOCK_SKEW_S) * 1e6:
            self.impostors.add(j)
            raise Rejected("future_epoch", f"epoch {s.epoch} is ahead of this host's clock")
        if link.epoch is None:
            return "first"
        if s.epoch == link.epoch:
            return "same"
        if s.epoch < link.epoch:
            raise Rejected("stale_epoch")
        if not (link.lapsed or authenticated):
            self.impostors.add(j)
            raise Rejected("future_epoch", f"agent {j}'s known incarnation is alive")
        return "new"

    def adopt(self, j: int, epoch: int) -> None:
        link = self.links[j]
        link.epoch, link.lapsed = epoch, False

    def heard_from(self, j: int, now: float) -> None:
        link = self.links[j]
        link.heard = now
        link.lost_since = None
        link.dropped = False

    def liveliness(self, j: int, alive_count: int, alive_change: int, now: float) -> None:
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
        return sorted(j for j, link in self.links.items() if link.lost_since is not None)

    def dropped(self) -> list[int]:
        return sorted(j for j, link in self.links.items() if link.dropped)


class LockstepInbox:
    """Lockstep: step k is made from every neighbour's step-k sample, exactly once each.

    Only steps k and k + 1 are held (a neighbour is at most one step ahead), so
    memory is bounded whatever arrives.
    """

    def __init__(self, neighbours: list[int], n_steps: int, stall_timeout: float, now: float) -> None:
        self.nb = Neighbours(list(neighbours))
        self.n_steps = n_steps
        self.stall_timeout = stall_timeout
        self.k = 0
        self.slots: dict[int, dict[int, tuple[float, float]]] = {}
        self.last_progress = now
        self.failure: Failure | None = None

    def offer(self, j: int, s: Sample, now: float, wall_s: float, authenticated: bool = False) -> None:
        """Admit one decoded sample of neighbour j or raise :class:`Rejected`."""
        link = self.nb.links.get(j)
        if link is None:
            raise Rejected("sender", f"agent {j} is no neighbour")
        # the known incarnation (every sample but the first): no clock or restart rule to apply
        verdict = "same" if s.epoch == link.epoch else self.nb.epoch_verdict(j, s, wall_s, authenticated)
        if verdict == "new":
            self._fail(Failure("restarted", j, f"at step {self.k}; lockstep cannot absorb a restart"))
            raise Rejected("restarted")
        if s.step < self.k:
            raise Rejected("stale")
        if s.step > self.k + 1:
            raise Rejected("future")
        slot = self.slots.setdefault(s.step, {})
        if j in slot:
            raise Rejected("conflict" if slot[j] != (s.lam, s.z) else "duplicate")
        if verdict == "first":
            self.nb.adopt(j, s.epoch)
        slot[j] = (s.lam, s.z)
        link.heard = now
        if link.lost_since is not None or link.dropped:
            self.nb.heard_from(j, now)

    def ready(self) -> dict[int, tuple[float, float]] | None:
        """The neighbour values of step k when all are in (and the step is still to make), else None."""
        if self.failure or self.k >= self.n_steps:
            return None
        slot = self.slots.get(self.k, {})
        return slot if len(slot) == len(self.nb.ids) else None

    def stepped(self, now: float) -> None:
        self.slots.pop(self.k, None)
        self.k += 1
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
                return self._fail(Failure("lost", j, f"liveliness lease expired at step {self.k}"))
        if now - self.last_progress > self.stall_timeout:
            waiting = self.waiting()
            culprit = waiting[0] if len(waiting) == 1 else None
            return self._fail(Failure("stalled", culprit, f"no step {self.k} from {waiting} for "
                                                          f"{self.stall_timeout:g} s"))
        return None

    def forget(self, j: int) -> None:
        """Neighbour j is no longer one (a scenario edit): its samples and its rules go."""
        self.nb.remove(j)
        for slot in self.slots.values():
            slot.pop(j, None)

    def waiting(self) -> list[int]:
        slot = self.slots.get(self.k, {})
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
        verdict = self.nb.epoch_verdict(j, s, wall_s, authenticated)
        restarted = verdict == "new"
        prev = None if restarted else self.latest.get(j)
        if prev is not None:
            if s.step <= prev.step:
                raise Rejected("stale" if s.step < prev.step else "duplicate")
            heard = self.nb.links[j].heard
            silent = now - heard if heard is not None else 0.0
            if self.steps_per_s and s.step - prev.step > self.steps_per_s * (MAX_LEAD_S + 2.0 * silent):
                raise Rejected("future", f"step {s.step} leads step {prev.step} by more than it can")
        if verdict != "same":
            self.nb.adopt(j, s.epoch)
        self.latest[j] = s
        self.nb.heard_from(j, now)
        return restarted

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
        link = self.nb.links.get(j)
        if link is None or link.dropped:
            return False
        link.dropped = True
        return True

    def forget(self, j: int) -> None:
        self.latest.pop(j, None)
        self.nb.remove(j)


class PlantLink:
    """An agent's external plant: the measured outputs y_k it sends, checked and held.

    A sample is ``[step, t, y]`` (a simulated plant node, lockstep or realtime) or ``[y]``
    (a hardware driver; realtime only). Refused: wrong length (``plant_length``), not finite
    (``plant_nonfinite``), beyond 1e9 (``plant_magnitude``), a bad step (``plant_step``).
    Lockstep holds steps k and k + 1 only; realtime keeps the newest good value.
    """

    def __init__(self, agent: int, timeout: float, now: float) -> None:
        self.agent = agent
        self.timeout = timeout
        self.by_step: dict[int, float] = {}
        self.latest: float | None = None
        self.latest_step = -1
        self.heard: float | None = None
        self.lost_since: float | None = None
        self.created = now

    def offer(self, values, k: int, now: float, lockstep: bool) -> None:
        """Admit one sample while the agent is at step k, or raise :class:`Rejected`."""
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
        self.latest, self.latest_step = y, step
        self.heard, self.lost_since = now, None

    def take(self, k: int) -> float | None:
        """Lockstep: y_k if it is in (and forget it); None to wait."""
        return self.by_step.pop(k, None)

    def peek(self, k: int) -> float | None:
        return self.by_step.get(k)

    def liveliness(self, alive_count: int, alive_change: int, now: float) -> None:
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
            return Failure("lost", self.agent, f"liveliness lease expired at step {step}", part="plant")
        if lockstep:
            return None
        if self.heard is not None and now - self.heard > self.timeout:
            return Failure("stalled", self.agent, f"no output for {self.timeout:g} s at step {step}", part="plant")
        return None
