"""Step periods of a realtime agent: a fixed-bin histogram, so memory stays bounded over any run."""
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
