"""The start rule: when an agent may take its first step, and which step that is (pure functions)."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Collection, Iterable, NamedTuple

from ..protocol import Cause, Failure
from .constants import PLANT
from .port import Matching

#: :func:`start_verdict`'s answer while the agent must go on waiting.
WAIT = "wait"
#: :func:`start_verdict`'s answer when every input and reader is matched.
START = "start"


def start_verdict(m: Matching, extra_readers: int, joined: bool, waited_s: float, timeout_s: float,
                  agent: int, neighbours: Iterable[int], heard: Collection[int] = (),
                  telemetry_readers: int = 0) -> str | Failure:
    """:data:`START`, :data:`WAIT` or the :class:`Failure` of a start that timed out.

    An agent starts once every input read through the middleware has a publisher, its own
    coupling topic has a reader per such neighbour plus ``extra_readers`` (a recorder), an
    external plant reads its input, its telemetry has ``telemetry_readers`` readers (the
    monitor, a recorder: a short run must not end before the verdict's reader is there), and
    (a realtime join) every neighbour's step is known.
    Past ``timeout_s`` the missing part is named: the plant, one neighbour, or the list.

    ``heard`` (realtime) are the neighbours whose samples already arrived: each is present
    even when its publisher is gone, and its reader is not awaited. Realtime neighbours
    start and end on their own clocks, so they need not all be matched at one moment: one
    that ran and ended before the last was discovered does not keep this agent waiting.
    """
    if _ready(m, extra_readers, telemetry_readers, heard) and joined:
        return START
    if waited_s <= timeout_s:
        return WAIT
    return _timed_out(m, _readers_needed(m, extra_readers, heard), telemetry_readers, timeout_s, agent, neighbours)


def _readers_needed(m: Matching, extra_readers: int, heard: Collection[int]) -> int:
    """The readers the coupling topic needs: one per neighbour read through the middleware, and ``extra_readers``."""
    # co-located neighbours read without the middleware; a heard neighbour now gone reads nothing
    return sum(1 for j, n in m.publishers.items() if j != PLANT and (n > 0 or j not in heard)) + extra_readers


def _ready(m: Matching, extra_readers: int, telemetry_readers: int, heard: Collection[int]) -> bool:
    """Every input has a publisher (or was heard from) and every reader the start waits for is there."""
    matched = all(n > 0 or j in heard for j, n in m.publishers.items())
    read = m.readers >= _readers_needed(m, extra_readers, heard) and (m.input_readers is None or m.input_readers > 0)
    watched = m.telemetry_readers is None or m.telemetry_readers >= telemetry_readers
    return matched and read and watched


def _timed_out(m: Matching, readers: int, telemetry_readers: int, timeout_s: float, agent: int,
               neighbours: Iterable[int]) -> Failure:
    """What was missing when the start timed out: the plant, the readers, the watchers, one neighbour or the list."""
    missing = [j for j, n in m.publishers.items() if n == 0]
    if PLANT in missing or m.input_readers == 0:
        return Failure(Cause.MISSING, agent, f"its topics did not appear within {timeout_s:g} s", part="plant")
    if not missing and m.readers < readers:
        return Failure(Cause.MISSING, None, f"agent {agent}'s coupling topic had {m.readers} of {readers} readers "
                                            f"(its neighbours, a recorder) within {timeout_s:g} s")
    if not missing and m.telemetry_readers is not None and m.telemetry_readers < telemetry_readers:
        return Failure(Cause.MISSING, None, f"the monitor or the recorder: agent {agent}'s telemetry had "
                                            f"{m.telemetry_readers} of {telemetry_readers} readers "
                                            f"within {timeout_s:g} s")
    culprit = missing[0] if len(missing) == 1 else None
    return Failure(Cause.MISSING, culprit, f"neighbours {missing or list(neighbours)} did not appear "
                                           f"within {timeout_s:g} s")


class StartPoint(NamedTuple):
    """Where a started agent begins: its first step, how late it is on the run's grid, whether there is one."""

    k: int
    late_s: float        # seconds after the grid's step 0 (negative: early)
    grid: bool           # realtime with a shared start_time (not a join)


def start_point(lockstep: bool, join: bool, start_time: float, neighbour_steps: Iterable[int], n_steps: int,
                period_s: float, wall_s: float) -> StartPoint:
    """The first step: 0, the neighbours' newest (a realtime join), or the grid's current step (late start)."""
    steps = list(neighbour_steps)
    k = max(steps) if join and not lockstep and steps else 0
    grid = not lockstep and bool(start_time) and not join
    late = wall_s - start_time if grid else 0.0
    if late > 0:
        k = min(n_steps, math.ceil(late / period_s))
    return StartPoint(k, late, grid)


#: Step 0 of a run started together lies this long after the last agent reached its barrier:
#: every agent's loop sees the gate open (it looks every :func:`gate_poll_s`) before it.
START_MARGIN_S = 0.25
GATE_POLL_S = 0.01


def gate_poll_s(agents: int) -> float:
    """How often a gate looks at the marks: 10 ms, up to 50 ms for 1024 agents (a listing of ~3000 files)."""
    return min(0.05, GATE_POLL_S + 4e-5 * agents)


#: A ready mark is a few dozen bytes; anything longer is not one.
MARK_MAX_BYTES = 256


class StartGate:
    """Realtime on one host: step 0 once every agent of the run is at its start barrier.

    Each agent at its barrier writes ``ready_<id>.json`` (run id, wall time) into the run's
    private directory; once all of ``agents`` have, every agent reads the same marks and so
    the same step 0: the latest mark plus :data:`START_MARGIN_S`. A run's grid is thus set by
    its slowest start, not by a guess of how long start-up takes. One gate serves all the
    agents of a process; it lists the directory at most every :func:`gate_poll_s` and reads
    only the marks there.
    """

    def __init__(self, directory: Path, run_id: int, agents: Collection[int]) -> None:
        self.directory, self.run_id = Path(directory), run_id
        self.agents = frozenset(agents)
        self._marks: dict[int, float] = {}
        self._looked = -math.inf
        self._poll_s = gate_poll_s(len(self.agents))
        self._opens: float | None = None

    def mark(self, agent: int, wall_s: float) -> None:
        """Say that ``agent`` is at its barrier: atomically, and only once per run.

        A restarted agent finds its predecessor's mark and leaves it, so it reads the same
        step 0 as everyone (and joins the grid late) instead of moving the run's start.
        """
        path = self.directory / f"ready_{agent}.json"
        tmp = self.directory / f"ready_{agent}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps({"run": self.run_id, "agent": agent, "wall": wall_s}))
        try:
            os.link(tmp, path)          # never over an existing mark, never half a mark
        except FileExistsError:
            pass
        finally:
            tmp.unlink()

    def start_time(self, now: float) -> float | None:
        """Step 0's wall time once every agent is ready, else None (``now``: monotonic seconds)."""
        if self._opens is None and now - self._looked >= self._poll_s:
            self._looked = now
            try:
                present = {e.name for e in os.scandir(self.directory)}   # one listing, not a failed open each
            except OSError:
                present = set()
            for agent in self.missing():
                wall = self._read(agent) if f"ready_{agent}.json" in present else None
                if wall is not None:
                    self._marks[agent] = wall
            if not self.missing():
                self._opens = max(self._marks.values()) + START_MARGIN_S
        return self._opens

    def missing(self) -> list[int]:
        """The agents not (yet) known to be at their barrier."""
        return sorted(self.agents - self._marks.keys())

    def _read(self, agent: int) -> float | None:
        """The wall time in ``agent``'s mark, or None (none yet, or not a mark of this run)."""
        try:
            with open(self.directory / f"ready_{agent}.json", "rb") as f:
                data = f.read(MARK_MAX_BYTES + 1)
            raw = json.loads(data) if len(data) <= MARK_MAX_BYTES else None
        except (OSError, ValueError):
            return None
        if not isinstance(raw, dict) or raw.get("run") != self.run_id or raw.get("agent") != agent:
            return None
        wall = raw.get("wall")
        ok = isinstance(wall, (int, float)) and not isinstance(wall, bool) and math.isfinite(wall) and wall > 0
        return float(wall) if ok else None
