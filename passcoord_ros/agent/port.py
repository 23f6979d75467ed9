"""What an agent runtime needs of the world: the port the ROS node (or a test) implements."""
from __future__ import annotations

from typing import TYPE_CHECKING, Mapping, NamedTuple, Protocol

from ..protocol import Failure, Sample

if TYPE_CHECKING:
    from .bundle import BundleRouter


class Matching(NamedTuple):
    """What the middleware has matched so far: the start rule's input.

    ``publishers``: matched publishers per input read through the middleware (neighbour
    ids, and :data:`~.constants.PLANT` for an external plant's output); ``readers``: the
    subscriptions matched on this agent's coupling topic; ``input_readers``: those on its
    plant's input topic (None without an external plant); ``telemetry_readers``: those on its
    telemetry topic (None: not counted).
    """

    publishers: Mapping[int, int]
    readers: int
    input_readers: int | None = None
    telemetry_readers: int | None = None


class AgentPort(Protocol):
    """The agent's side effects, each one call; :class:`~.runtime.AgentRuntime` makes them."""

    def publish(self, sample: Sample, network: bool) -> None:
        """Send this agent's coupling sample: to neighbours in the process, and on its topic if ``network``."""

    def write_row(self, line: str) -> None:
        """Append one record line (``core.record.agent_row``)."""

    def send_telemetry(self, values: tuple[float, ...]) -> None:
        """Publish one telemetry sample (``core.wire.TELEMETRY_FIELDS`` order)."""

    def send_status(self, text: str, final: tuple[int, float] | None = None) -> None:
        """Publish the agent's status (``waiting for neighbours``, ``running``, ``done``, ``failed: ...``).

        ``final``: with ``done`` (and ``leaving``), the agent's last step and its output y there.
        """

    def send_input(self, step: int, t: float, u: float) -> None:
        """External plant: publish the input u_k of step k."""

    def report_failure(self, failure: Failure) -> None:
        """The agent failed (once): say so where a user sees it."""

    def log(self, level: str, text: str) -> None:
        """One line at ``level`` (``debug``, ``info``, ``warn``, ``error``)."""

    def matching(self) -> Matching:
        """What the middleware has matched (start rule)."""

    def reader_count(self) -> int:
        """Subscriptions matched on this agent's coupling topic now."""

    def follow(self, j: int) -> None:
        """Start reading neighbour j (added by a scenario reload)."""

    def unfollow(self, j: int) -> None:
        """Stop reading neighbour j (removed by a scenario reload)."""

    def ended(self) -> None:
        """The agent is done (or left): show its last state (diagnostics), stop its timers."""


class BundleOut(Protocol):
    """A process's outgoing bundle as the batch stepper sees it (``nodes/bundle_link.py`` implements it)."""

    router: "BundleRouter"

    def send(self, k: int, t: float, lam, z) -> None:
        """Publish step ``k``'s rows of the process's agents that neighbours in other processes read."""
