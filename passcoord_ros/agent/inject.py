"""Faults injected for testing into an agent's incoming samples: dropped, or held back (ROS-free)."""
from __future__ import annotations

import numpy as np

from .constants import MAX_DELAYED


class InjectedFaults:
    """Each incoming sample dropped with ``drop_probability`` (draws seeded by ``seed``), else held ``delay_s``.

    Attributes
    ----------
    on
        Whether any fault is injected (neither: every sample is taken as it comes).
    lost
        Samples dropped, and samples beyond the :data:`~.constants.MAX_DELAYED` held.
    held
        The samples held back, ``(due, j, data)``.
    """

    def __init__(self, drop_probability: float, delay_s: float, seed: int) -> None:
        self.drop_probability, self.delay_s = drop_probability, delay_s
        self.on = bool(drop_probability) or delay_s > 0
        self.lost = 0
        self.held: list[tuple[float, int, object]] = []
        self._rng = np.random.default_rng(seed)

    def takes(self, j: int, data, clock) -> bool:
        """Drop j's message (counted) or hold it back from ``clock.monotonic()``; True when it is not taken now."""
        if self.drop_probability and self._rng.random() < self.drop_probability:
            self.lost += 1
            return True
        if self.delay_s > 0:
            if len(self.held) < MAX_DELAYED:
                self.held.append((clock.monotonic() + self.delay_s, j, data))
            else:
                self.lost += 1
            return True
        return False

    def due(self, now: float) -> list[tuple[float, int, object]]:
        """The held samples due at ``now``, no longer held."""
        due = [m for m in self.held if m[0] <= now]
        self.held = [m for m in self.held if m[0] > now]
        return due
