"""How old the neighbour values a network steps with are, against its delay margin (ROS-free).

Every agent's telemetry carries ``age_steps``: how many steps old the oldest neighbour value
of that step was (0 in lockstep). :class:`DelayWatch` keeps the last :data:`WINDOW` of them
over the whole network and grades their p99 against the scenario's delay margin
(:func:`.core.margin.delay_margin`, the largest K for which the sampled loop linearized at
the optimum stays stable with every neighbour value K steps old): ``ok`` within half of it,
``past_half``, ``past_margin``. The monitor publishes the figures on ``/diagnostics``, warns
once at each grade, and says in its verdict when the ages passed the margin.
"""
from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass

from ..core.margin import AGE_OK, AGE_PAST_HALF, AGE_PAST_MARGIN, age_watch

#: The telemetry ages the quantiles are taken over (the newest, all agents together).
WINDOW = 512


@dataclass(frozen=True)
class MarginFigures:
    """What a watcher needs of a delay margin: its steps and seconds (None if not bounded), its status."""

    steps: int | None
    seconds: float | None
    status: str
    line: str


def margin_figures(text: str | None) -> MarginFigures:
    """The figures of ``passcoord margin --json`` output (None: not computed); ValueError if unreadable."""
    if text is None:
        return MarginFigures(None, None, "not computed", "delay margin: not computed")
    try:
        out = json.loads(text)
        steps, seconds, status = out["margin_steps"], out["margin_s"], str(out["status"])
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"the margin's output is unreadable ({exc})") from None
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 0):
        raise ValueError(f"the margin's output has margin_steps {steps!r}")
    line = (f"delay margin: {steps} steps ({seconds:g} s): values older than that on every edge make the "
            "linearized loop unstable" if steps is not None else f"delay margin: {status}")
    return MarginFigures(steps, seconds, status, line)


class DelayWatch:
    """A sliding window of the network's measured ages, graded against the delay margin.

    ``margin`` is a :class:`MarginFigures` (or a :class:`~.core.margin.DelayMargin`) once
    known, or None.
    """

    def __init__(self, window: int = WINDOW) -> None:
        self.ages: deque[float] = deque(maxlen=window)
        self.margin = None
        self.worst = AGE_OK              # the highest grade seen so far
        self._said: set[str] = set()

    @property
    def margin_steps(self) -> int | None:
        """The margin in steps (None: not known, or not bounded)."""
        return None if self.margin is None else self.margin.steps

    def add(self, age: float) -> None:
        """One agent's measured age at one step (a non-finite or negative one is left out)."""
        if math.isfinite(age) and age >= 0:
            self.ages.append(float(age))

    def quantiles(self) -> dict[str, float]:
        """``n``, ``p50``, ``p99`` and ``max`` of the window (only ``n`` when it is empty)."""
        if not self.ages:
            return {"n": 0}
        ordered = sorted(self.ages)
        n = len(ordered)

        def rank(q: float) -> float:
            return ordered[min(n - 1, max(0, math.ceil(q * n) - 1))]
        return {"n": n, "p50": rank(0.5), "p99": rank(0.99), "max": ordered[-1]}

    def grade(self) -> str:
        """``ok``, ``past_half`` or ``past_margin`` for the window's p99 (``ok`` without a margin)."""
        level = age_watch(self.quantiles().get("p99"), self.margin_steps)
        order = (AGE_OK, AGE_PAST_HALF, AGE_PAST_MARGIN)
        if order.index(level) > order.index(self.worst):
            self.worst = level
        return level

    def news(self) -> str | None:
        """The warning to give now, once per grade (past half, past the margin), or None."""
        level = self.grade()
        if level == AGE_OK or level in self._said:
            return None
        self._said.add(level)
        q, m = self.quantiles(), self.margin
        where = "past half the delay margin" if level == AGE_PAST_HALF else "PAST the delay margin"
        return (f"neighbour values are up to {q['p99']:g} steps old (p99 over the last {q['n']} telemetry "
                f"samples; max {q['max']:g}), {where} of {m.steps} steps ({m.seconds:g} s): "
                + ("the loop is near its edge; less latency or a smaller step rate keeps it safe"
                   if level == AGE_PAST_HALF else "the linearized loop is unstable with values that old"))

    def verdict_note(self) -> str:
        """What the verdict adds when the ages passed the margin at some point ('' otherwise)."""
        if self.worst != AGE_PAST_MARGIN:
            return ""
        return f"; the neighbour values' age passed the delay margin ({self.margin.steps} steps) during the run"

    def values(self) -> list[tuple[str, str]]:
        """The /diagnostics values: the window's quantiles and the margin."""
        q = self.quantiles()
        out = [(f"age_{k}" if k != "n" else "age_samples", f"{v:g}") for k, v in q.items()]
        m = self.margin
        out += [("margin_steps", "" if m is None or m.steps is None else str(m.steps)),
                ("margin_s", "" if m is None or m.seconds is None else f"{m.seconds:g}"),
                ("margin_status", "computing" if m is None else m.status), ("grade", self.grade())]
        return out
