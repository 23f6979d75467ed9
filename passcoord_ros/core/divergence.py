"""Divergence: a state that left the finite world, found and named (ROS-free, no scipy)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: A state beyond this (or not finite) has diverged: the agents' coupling checks refuse
#: lambda and z beyond it too (``protocol.MAX_MAGNITUDE``).
DIVERGENCE_BOUND = 1e9


@dataclass(frozen=True)
class Divergence:
    """Where a run left the finite world: the first agent and quantity past the bound."""

    t: float
    step: int
    agent: int
    quantity: str
    value: float

    def describe(self) -> str:
        """The divergence in words, as the error line gives it."""
        return f"diverged at t = {self.t:g}, agent {self.agent} ({self.quantity} = {self.value:g})"

    def as_dict(self) -> dict:
        """The divergence as the ``--json`` object's ``divergence`` field."""
        return {"t": self.t, "step": self.step, "agent": self.agent, "quantity": self.quantity,
                "value": self.value if math.isfinite(self.value) else None}


def strict(value):
    """``value`` with every non-finite float replaced by None, for strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict(v) for v in value]
    return value


def first_divergence(model, k: int, t: float, s: np.ndarray) -> Divergence | None:
    """The first state of agent ``model`` beyond DIVERGENCE_BOUND (or not finite), or None."""
    bad = np.flatnonzero(~(np.abs(s) <= DIVERGENCE_BOUND))
    if not bad.size:
        return None
    n, nx = int(bad[0]), model.plant.n_states
    names = model.plant.state_names
    what = (names[n] if n < len(names) else f"x[{n}]") if n < nx else \
        ("lambda", "z")[n - nx] if n < nx + 2 else f"eta[{n - nx - 2}]"
    return Divergence(t, k, model.id, what, float(s[n]))
