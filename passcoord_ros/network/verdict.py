"""What an observer of a run believes, and the verdict it gives: ROS-free rules of the monitor.

The monitor takes an agent's telemetry only after the checks an agent applies to a
neighbour's sample (size, run, sender, MAC: :func:`messages.check_telemetry`), and then
only in step order (:class:`TelemetryBook`): per agent, a sample replaces the one it
holds only if it is of a later incarnation (epoch), or of the same one and a later step.
A replay of the run's own genuine samples is therefore refused as ``order``, however
often it is sent, and the progress line never goes back in time.

The verdict (:func:`decide`) is taken from facts of the run, not from whatever arrived
last: each agent sends the telemetry of its last step whatever its rate limit, before its
``done`` status, and the verdict is computed from those final samples, so in lockstep it
equals spawn's summary (the agents' last record rows) to the bit.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

from ..protocol import CLOCK_SKEW_S, Rejected

#: After every agent said it ended, how long the monitor waits for a final telemetry sample
#: still on its way before it says which agents' final state it never got.
FINAL_GRACE_S = 2.0


@dataclass
class TelemetryBook:
    """Every agent's newest telemetry sample by (epoch, step); an older one never replaces it.

    ``last_step`` is the run's last step: an agent's sample of that step is its final state.
    """

    last_step: int
    wall_clock: object = time.time
    latest: dict[int, dict[str, float]] = field(default_factory=dict)

    def offer(self, agent: int, tel: dict[str, float]) -> bool:
        """Take agent ``agent``'s checked sample if it is newer; False for a plain duplicate.

        Raises :class:`Rejected` (``order``) for a sample older than the one held, and
        (``future_epoch``) for an incarnation that starts beyond the clock skew from now.
        """
        epoch, step = tel["epoch"], tel["step"]
        if epoch > (self.wall_clock() + CLOCK_SKEW_S) * 1e6:
            raise Rejected("future_epoch")
        held = self.latest.get(agent)
        if held is not None:
            mine = (held["epoch"], held["step"])
            if (epoch, step) == mine:
                return False
            if (epoch, step) < mine:
                raise Rejected("order")
        self.latest[agent] = tel
        return True

    def get(self, agent: int) -> dict[str, float] | None:
        """The newest sample of ``agent``, or None."""
        return self.latest.get(agent)

    def __contains__(self, agent: int) -> bool:
        return agent in self.latest

    def is_final(self, agent: int) -> bool:
        """Whether the sample held for ``agent`` is of the run's last step."""
        tel = self.latest.get(agent)
        return tel is not None and tel["step"] >= self.last_step

    def missing_final(self, agents) -> list[int]:
        """The agents among ``agents`` whose final sample has not been taken."""
        return sorted(i for i in agents if not self.is_final(i))


@dataclass(frozen=True)
class Verdict:
    """The monitor's verdict: from every agent's final sample, or naming whose it lacks."""

    converged: bool
    max_error: float | None          # None: no sample at all
    tolerance: float
    agents: tuple[int, ...]          # the agents it is about
    missing: tuple[int, ...] = ()    # agents whose final sample never came (the figure is not final)
    steps: tuple[int, ...] = ()      # the step of each agent's sample used, in ``agents`` order

    @property
    def final(self) -> bool:
        """Whether the verdict rests on every agent's final sample."""
        return not self.missing and self.max_error is not None

    def line(self) -> str:
        """Say the verdict as the monitor logs it: one line, under 400 characters."""
        if self.max_error is None:
            return "verdict: no telemetry received"
        if self.missing:
            return (f"verdict: undecided: no final telemetry from agents {few(self.missing)}; "
                    f"max |y - y*| = {self.max_error!r} at their last steps {few(self.steps)} "
                    f"(tolerance {self.tolerance:g}) over agents {few(self.agents)}")
        word = "converged" if self.converged else "NOT converged"
        return (f"verdict: {word}: max |y - y*| = {self.max_error!r} (tolerance {self.tolerance:g}) "
                f"over agents {few(self.agents)} at their final step")


def few(values, most: int = 12) -> str:
    """A list as Python prints it, or its first and last few and how many (a line stays short)."""
    values = list(values)
    if len(values) <= most:
        return str(values)
    head, tail = ", ".join(map(str, values[:4])), ", ".join(map(str, values[-2:]))
    return f"[{head}, ..., {tail}] ({len(values)})"


def decide(book: TelemetryBook, active, y_star: dict[int, float], tolerance: float) -> Verdict:
    """The verdict over the ``active`` agents from the samples ``book`` holds.

    ``converged`` only when every active agent's final sample is in and each is within
    ``tolerance`` of its y*; a verdict with ``missing`` agents is never ``converged``.
    """
    agents = tuple(sorted(active))
    heard = [i for i in agents if i in book]
    if not heard:
        return Verdict(False, None, tolerance, agents, tuple(agents))
    errors = [abs(book.get(i)["y"] - y_star[i]) for i in heard]
    worst = float(max(errors))
    missing = tuple(book.missing_final(agents))
    steps = tuple(int(book.get(i)["step"]) for i in heard)
    return Verdict(not missing and worst <= tolerance, worst, tolerance, agents, missing, steps)
