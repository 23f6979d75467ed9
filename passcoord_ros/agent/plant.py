"""An agent's external plant, as the agent sees it: the outputs y_k it waits for and their faults (ROS-free).

:class:`ExternalPlant` holds the protocol's :class:`~passcoord_ros.protocol.PlantLink` (the
outputs, checked) and the y the agent last measured; it says when a step may be taken (lockstep:
y_k is in; realtime: the plant has spoken) and when the plant has failed the run.
"""
from __future__ import annotations

from ..protocol import MAX_LEAD_S, Cause, Failure, PlantLink


class ExternalPlant:
    """Agent ``agent``'s external plant (its ``timeout``), from ``now``; lockstep or realtime at ``steps_per_s``.

    Attributes
    ----------
    link
        The outputs received (:class:`~passcoord_ros.protocol.PlantLink`).
    y
        The output the agent last measured (its row and telemetry show it); None until one is taken.
    """

    def __init__(self, agent: int, timeout: float, now: float, lockstep: bool, steps_per_s: float) -> None:
        lead = 0 if lockstep else max(1, int(steps_per_s * MAX_LEAD_S))
        self.link = PlantLink(agent, timeout, now, lead)
        self.agent, self.lockstep = agent, lockstep
        self.y: float | None = None

    def offer(self, values, k: int, now: float, incarnation: int | None = None) -> None:
        """One output message's values while the agent is at step k (raises :class:`Rejected`)."""
        self.link.offer(values, k, now, self.lockstep, incarnation)

    def liveliness(self, alive_count: int, alive_change: int, now: float) -> None:
        """A liveliness change of the plant's writer."""
        self.link.liveliness(alive_count, alive_change, now)

    def ready(self, k: int) -> bool:
        """Whether step k may be taken: lockstep, y_k is in; realtime, the plant has spoken."""
        return (self.link.peek(k) if self.lockstep else self.link.latest) is not None

    def take(self, k: int) -> float:
        """The y of step k (:meth:`ready`), now the measured one (lockstep: forgotten by the link)."""
        self.y = y = self.link.take(k) if self.lockstep else self.link.latest
        return y

    def last(self, k: int) -> float | None:
        """The y of the last step k for the last row (lockstep: y_k; realtime: the newest), measured; None to wait."""
        y = self.link.peek(k) if self.lockstep else self.link.latest
        if y is not None:
            self.y = y
        return y

    def failure(self, now: float, done: bool, k: int, waiting_since: float | None, stall_timeout: float
                ) -> Failure | None:
        """The plant's fault now, or None: its writer lost, realtime silence, or a lockstep stall.

        ``waiting_since``: lockstep, every neighbour's step-k value is in and the agent has made
        no progress since then (None: it waits for a neighbour, not for the plant).
        """
        found = self.link.tick(now, done, k, self.lockstep)
        if (found is None and self.lockstep and waiting_since is not None and self.link.peek(k) is None
                and now - waiting_since > stall_timeout):
            found = Failure(Cause.STALLED, self.agent, f"no output for step {k} for {stall_timeout:g} s",
                            part="plant")
        return found

    def silent_s(self, now: float) -> float:
        """Realtime: seconds since the plant last spoke (0 before it has, and in lockstep)."""
        heard = self.link.heard
        return now - heard if not self.lockstep and heard is not None else 0.0
