"""Step periods and sample ages of a realtime agent: fixed-bin histograms, so memory stays bounded over any run."""
from __future__ import annotations

#: 10 us bins up to 100 ms; longer periods land in the last bin (and in ``longest``).
BIN_S = 1e-5
BINS = 10_000


class PeriodHistogram:
    """Intervals between successive :meth:`tick` calls."""

    def __init__(self) -> None:
        self.counts = [0] * (BINS + 1)
        self.n = 0
        self.longest = 0.0
        self._last: float | None = None

    def tick(self, now: float) -> None:
        """Count the interval since the previous call; the first call only starts the clock."""
        last, self._last = self._last, now
        if last is None:
            return
        d = now - last
        self.counts[min(int(d / BIN_S), BINS)] += 1
        self.n += 1
        if d > self.longest:
            self.longest = d

    def percentile(self, q: float) -> float:
        """Return the upper edge, in seconds, of the bin that holds the q-th percentile; 0 without data."""
        if not self.n:
            return 0.0
        rank = q / 100.0 * self.n
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return min((i + 1) * BIN_S, self.longest)
        return self.longest

    def summary_ms(self) -> dict[str, float]:
        """The count, median, 99th percentile and longest period, in milliseconds."""
        return {"n": self.n, "p50": 1e3 * self.percentile(50), "p99": 1e3 * self.percentile(99),
                "max": 1e3 * self.longest}


#: Ages of the neighbour values a step used, in steps: one bin per age up to 62, older ones in bin 63.
AGE_BINS = 64


class AgeHistogram:
    """How old (in steps) the oldest neighbour value of each realtime step was."""

    def __init__(self) -> None:
        self.counts = [0] * AGE_BINS

    def add(self, age: int) -> None:
        """Count one step whose oldest neighbour value was ``age`` steps old (ahead of this agent: 0)."""
        self.counts[min(max(age, 0), AGE_BINS - 1)] += 1


def age_quantiles(counts: list[int]) -> dict[str, float]:
    """The count, median, p99, p99.9 and largest age of (pooled) :class:`AgeHistogram` counts.

    An age in the last bin is reported as ``AGE_BINS - 1`` (that old or older; ``max_age_steps``
    has the exact largest).

    >>> age_quantiles([90, 9, 1] + [0] * 61)
    {'n': 100, 'p50': 0, 'p99': 1, 'p99.9': 2, 'max': 2}
    """
    n = sum(counts)
    out: dict[str, float] = {"n": n}
    for name, q in (("p50", 0.5), ("p99", 0.99), ("p99.9", 0.999)):
        rank, seen = q * n, 0
        for age, c in enumerate(counts):
            seen += c
            if seen >= rank:
                out[name] = age
                break
    out["max"] = max((age for age, c in enumerate(counts) if c), default=0)
    return out
