"""What an agent says once about its inputs, and the one input failure it finds by waiting (ROS-free).

Every refusal is counted (the protocol's :class:`~passcoord_ros.protocol.Neighbours`); each
reason, each other run, each lost neighbour and each impostor is said once, so a flood costs a
count, not a log line. A neighbour whose samples never verify fails the agent, but only after
:data:`~.constants.UNVERIFIED_AFTER_S` with :data:`~.constants.UNVERIFIED_SAMPLES` refusals.
"""
from __future__ import annotations

from typing import Callable

from ..protocol import Cause, Failure, Rejected
from .constants import LOST_WARN_AFTER_S, UNVERIFIED_AFTER_S, UNVERIFIED_SAMPLES


class InputNotices:
    """The once-said notices about the inputs in ``nb`` (a neighbour table), through ``log(level, text)``.

    Parameters
    ----------
    nb
        The inbox's :class:`~passcoord_ros.protocol.Neighbours` (links, refusals, impostors).
    log
        Where a notice goes (:meth:`~.port.AgentPort.log`).
    where
        The run as warnings name it (``inventory in ROS domain 7``).
    keyed
        Whether the run has a key (an impostor's samples are then refused).
    """

    def __init__(self, nb, log: Callable[[str, str], None], where: str, keyed: bool) -> None:
        self.nb, self.log, self.where, self.keyed = nb, log, where, keyed
        self._reasons: set[str] = set()
        self._runs: set[int] = set()
        self._lost: set[int] = set()
        self._impostors: set[int] = set()
        self._unverified: dict[int, list] = {}   # neighbour -> [samples refused as auth, first at]

    def refused(self, j: int, r: Rejected, now: float, topic: str = "") -> None:
        """A sample of j (or a bundle with j's, on ``topic``) refused at ``now``: counted, each reason said once."""
        nb = self.nb
        nb.reject(r.reason, r.run)
        if r.reason == "auth" and nb.links.get(j) is not None and nb.links[j].heard is None:
            seen = self._unverified.setdefault(j, [0, now])
            seen[0] += 1
        if r.reason not in self._reasons:
            self._reasons.add(r.reason)
            where = topic or f"agent {j}'s topic"
            self.log("info", f"refused a sample on {where}: {r} (counted as {r.reason}; "
                             f"further ones are counted without a word)")
        if r.run is not None and r.run not in self._runs:
            self._runs.add(r.run)
            self.log("warn", f"another run (run id {r.run}) of {self.where} is active; "
                             f"its samples are refused (counted as run)")

    def alive(self, j: int) -> None:
        """Neighbour j's liveliness changed: said alive again if it was said lost and is no longer."""
        link = self.nb.links.get(j)
        if link is not None and link.lost_since is None and j in self._lost:
            self._lost.discard(j)
            self.log("info", f"neighbour {j} alive again")

    def lost(self, now: float, ended_cleanly: Callable[[int], bool]) -> None:
        """Warn once per loss of a neighbour that did not end cleanly (after LOST_WARN_AFTER_S)."""
        for j, link in self.nb.links.items():
            if (link.lost_since is not None and j not in self._lost
                    and now - link.lost_since >= LOST_WARN_AFTER_S and not ended_cleanly(j)):
                self._lost.add(j)
                self.log("warn", f"neighbour {j} lost (no liveliness within the lease)")

    def impostors(self) -> None:
        """Warn once per neighbour whose topic another writer speaks on (an impostor, caught by the protocol)."""
        for j in sorted(self.nb.impostors - self._impostors):
            self._impostors.add(j)
            self.log("warn", f"neighbour {j}'s topic has a second writer (an impostor: a new epoch while "
                             "it lives, two samples of one step, or a second stream behind); "
                             + ("refused" if self.keyed else
                                "without a key the values used may be its: run with a key"))

    def unverified(self, now: float) -> Failure | None:
        """The failure of a neighbour never heard from whose samples do not verify: its part has another key."""
        for j, (count, since) in self._unverified.items():
            link = self.nb.links.get(j)
            if link is None or link.heard is not None:
                continue
            if count >= UNVERIFIED_SAMPLES and now - since >= UNVERIFIED_AFTER_S:
                return Failure(Cause.UNVERIFIED, j, f"its samples did not verify with this run's key for "
                                                    f"{now - since:.0f} s ({count} refused): every part of a run "
                                                    "split across hosts needs the same --auth-key FILE")
        return None
