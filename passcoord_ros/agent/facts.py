"""What an agent process tells spawn when it ends: one typed record, written and read by name."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from ..protocol import Cause


@dataclass
class AgentFacts:
    """``agent_<id>.json`` in the run directory: the agent node writes it, spawn reads it."""

    agent: int
    steps: int = 0
    done: bool = False
    failure: str | None = None       # the headline, e.g. "agent 3 lost: liveliness lease expired at step 812"
    cause: Cause | None = None       # lost, stalled, restarted, diverged, missing, crashed, impostor
    culprit: int | None = None       # the agent at fault
    run_s: float = 0.0               # wall seconds from the start barrier to the last step
    cpu_s: float = 0.0               # CPU seconds of the agent's process (all threads) over run_s
    pid: int = 0                     # the agent's process (agents grouped in one share it)
    step_period_ms: dict[str, float] = field(default_factory=dict)   # realtime: n, p50, p99, max
    wakeups: int = 0                 # returns from the process's coupling wait (hotpath.CouplingLoop)
    empty_wakeups: int = 0           # of those, with no sample ready
    rejected: dict[str, int] = field(default_factory=dict)
    max_age_steps: int = 0
    age_counts: list[int] = field(default_factory=list)   # realtime: timing.AgeHistogram's counts
    left: bool = False
    lost_injected: int = 0
    middleware_lost: int = 0         # samples the middleware reported lost before this agent took them
    foreign: list[str] = field(default_factory=list)
    impostors: list[int] = field(default_factory=list)
    other_runs: list[int] = field(default_factory=list)
    published: int = 0               # samples sent on its own coupling topic
    bundles_sent: int = 0            # bundles its process sent (agents grouped in one share it)

    def __post_init__(self) -> None:
        """Take a cause's word as its :class:`~passcoord_ros.protocol.Cause` (an unknown word stays text)."""
        if self.cause is not None and not isinstance(self.cause, Cause):
            try:
                self.cause = Cause(self.cause)
            except ValueError:
                pass

    def write(self, directory: Path) -> Path:
        """Write ``agent_<id>.json`` in ``directory`` atomically; its path."""
        path = directory / f"agent_{self.agent}.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(asdict(self)))
        tmp.replace(path)     # never a half-written file for the reader
        return path

    @classmethod
    def read(cls, directory: Path, agent: int) -> "AgentFacts | None":
        """The facts of ``agent``, or None if it wrote none (yet) or they are unreadable."""
        try:
            raw = json.loads((directory / f"agent_{agent}.json").read_text())
        except (OSError, ValueError):
            return None
        if not isinstance(raw, dict):
            return None
        known = {f.name for f in fields(cls)}
        try:
            return cls(**{k: v for k, v in raw.items() if k in known})
        except TypeError:
            return None
