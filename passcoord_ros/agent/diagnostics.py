"""An agent's input health, as the fields of its ``/diagnostics`` status (pure: the node sends them)."""
from __future__ import annotations

from enum import IntEnum
from typing import NamedTuple


class Level(IntEnum):
    """``diagnostic_msgs/DiagnosticStatus`` levels."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


class Report(NamedTuple):
    """One agent's status: level, one-line message and the key/value pairs ``ros2 topic echo`` shows."""

    level: Level
    message: str
    values: tuple[tuple[str, str], ...]


def _ids(ids) -> str:
    return ",".join(map(str, ids))


def input_report(nb, step: int, max_age: int, stale: list[int], plant_silent_s: float | None,
                 foreign: set[str], middleware_lost: int = 0) -> Report:
    """The report from the agent's neighbour table ``nb`` (``protocol.Neighbours``) and what it saw.

    STALE when a neighbour or the plant has been silent, WARN when anything was refused,
    lost or seen that does not belong (another run, an impostor, a foreign publisher), else OK.
    """
    bad = sum(nb.rejected.values())
    lost, dropped, impostors = nb.lost(), nb.dropped(), sorted(nb.impostors)
    level = (Level.STALE if stale or plant_silent_s is not None else
             Level.WARN if bad or lost or foreign or impostors else Level.OK)
    parts = [f"{bad} coupling messages rejected" if bad else "inputs clean"]
    if stale:
        parts.append(f"stale {stale}")
    if plant_silent_s is not None:
        parts.append(f"plant silent {plant_silent_s:.1f} s")
    if lost:
        parts.append(f"lost {lost}")
    if dropped:
        parts.append(f"dropped {dropped}")
    if impostors:
        parts.append(f"new epochs refused on {impostors}")
    if nb.other_runs:
        parts.append(f"another run active ({len(nb.other_runs)})")
    if foreign:
        parts.append(f"foreign publishers {sorted(foreign)}")
    values = tuple((f"rejected.{k}", str(v)) for k, v in sorted(nb.rejected.items())) + (
        ("rejected", str(bad)), ("step", str(step)), ("max_age_steps", str(max_age)),
        ("stale", _ids(stale)), ("lost", _ids(lost)), ("dropped", _ids(dropped)),
        ("impostors", _ids(impostors)), ("foreign_publishers", ",".join(sorted(foreign))),
        ("middleware_lost", str(middleware_lost)))
    return Report(level, "; ".join(parts), values)
