"""The disturbed sensor d_i(t) = d_i^0 + sum_j A_ij sin(w_ij t + phi_ij)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from .errors import ModelError
from .params import check_number, mapping, no_unknown


@dataclass(frozen=True)
class Disturbance:
    """Sinusoids that switch on at ``start``; nothing before."""

    start: float = 0.0
    amplitudes: tuple[float, ...] = ()
    frequencies: tuple[float, ...] = ()
    phases: tuple[float, ...] = ()

    def __call__(self, t: float) -> float:
        """The disturbance at time t (0 before it starts)."""
        if t < self.start or not self.amplitudes:
            return 0.0
        return sum(a * math.sin(w * t + p)
                   for a, w, p in zip(self.amplitudes, self.frequencies, self.phases))

    @property
    def active(self) -> bool:
        """Whether the disturbance has any term."""
        return bool(self.amplitudes)


@dataclass(frozen=True)
class Sensor:
    """What agent i measures: its private d_i^0 plus the disturbance."""

    d0: float
    disturbance: Disturbance = field(default_factory=Disturbance)

    def measure(self, t: float) -> float:
        """d_i(t) = d_i^0 + the disturbance at t."""
        return self.d0 + self.disturbance(t)


def make_disturbance(spec: Any) -> Disturbance:
    """From ``{start: 30, terms: [{amplitude, frequency, phase}, ...]}``."""
    spec = mapping(spec, "")
    no_unknown(spec, ("start", "terms"))
    start = check_number(spec.get("start", 0.0), "start", nonnegative=True)
    terms = spec.get("terms", [])
    if not isinstance(terms, list):
        raise ModelError("terms", f"must be a list of {{amplitude, frequency, phase}} (got {terms!r})")
    amps, freqs, phases = [], [], []
    for n, term in enumerate(terms):
        where = f"terms[{n}]"
        try:
            term = mapping(term, "")
            no_unknown(term, ("amplitude", "frequency", "phase"))
            if "amplitude" not in term or "frequency" not in term:
                raise ModelError("amplitude" if "amplitude" not in term else "frequency", "missing (a number)")
            amps.append(check_number(term["amplitude"], "amplitude"))
            if term["frequency"] == 0 and not isinstance(term["frequency"], bool):
                raise ModelError("frequency", "frequency 0 is unobservable: a sinusoid of frequency 0 is a "
                                              "constant that duplicates d_i^0")
            freqs.append(check_number(term["frequency"], "frequency", positive=True))
            phases.append(check_number(term.get("phase", 0.0), "phase"))
        except ModelError as exc:
            raise exc.under(where) from None
    return Disturbance(start, tuple(amps), tuple(freqs), tuple(phases))
