"""A process's housekeeping, shared by its agents: one start check, one diagnostics round, one graph scan.

However many agents a process holds, its executor waits on two timers for them (the start
barrier until every agent has started, and the 1 Hz diagnostics round) rather than two per
agent, and the graph is read once per round for the whole process rather than once per agent
and neighbour.

:class:`GraphScan` looks for *foreign publishers*: a publisher on the coupling topic of a
neighbour j of one of the process's agents that is not node ``agent_j`` (or on the bundle
topic of a process it reads, ``bundle_f``, that is not node ``agent_f``). It lists the graph's
nodes once, leaves out the process's own (they publish their own topic only) and asks each
remaining node what it publishes, at most :data:`QUERIES_PER_ROUND` nodes per round; a sweep
starts every :data:`~.agent.constants.FOREIGN_CHECK_EVERY` rounds, and one full sweep is made
when the process's agents are done, before their facts are written. A query per node, not per
topic: one ``get_publishers_info_by_topic`` walks every endpoint of the graph (2 to 12 ms with
1024 agents in one process, measured), so a query per agent and neighbour made the diagnostics
round grow as N squared.
"""
from __future__ import annotations

from collections import Counter, deque
from typing import TYPE_CHECKING, Callable, Iterable, Protocol

from .constants import FOREIGN_CHECK_EVERY
from ..core.wire import bundle_topic, coupling_topic

if TYPE_CHECKING:
    from .bundle import ProcessBundles
    from .runtime import AgentRuntime

#: Nodes of the graph asked what they publish per diagnostics round (a sweep spans rounds).
QUERIES_PER_ROUND = 32
#: The start barrier is applied this often (seconds) until every agent of the process has started.
BARRIER_PERIOD_S = 0.02
#: The diagnostics round's period (seconds): every agent's /diagnostics status once per round.
DIAGNOSTICS_PERIOD_S = 1.0


class Graph(Protocol):
    """The two graph queries the scan makes (an rclpy ``Node`` has both)."""

    def get_node_names_and_namespaces(self) -> list[tuple[str, str]]:
        """Every node of the graph, ``(name, namespace)``."""

    def get_publisher_names_and_types_by_node(self, node_name: str, node_namespace: str) -> list:
        """The ``(topic, types)`` a node publishes."""


def watched_topics(runtimes: Iterable["AgentRuntime"], namespace: str,
                   bundles: "ProcessBundles | None" = None) -> dict[str, list]:
    """Each coupling topic the runtimes read, fully qualified: ``[(j, runtime), ...]`` watching it.

    A neighbour j read through the bundle of the process whose first agent is f adds that
    bundle's topic, ``(f, runtime)``: its one publisher is node ``agent_f``.
    """
    ns = namespace.rstrip("/")
    via = bundles.via if bundles is not None else {}
    watch: dict[str, list] = {}
    for rt in runtimes:
        for j in rt.nbrs:
            watch.setdefault(f"{ns}/{coupling_topic(j)}", []).append((j, rt))
        for first in sorted({via[j] for j in rt.nbrs if j in via}):
            watch.setdefault(f"{ns}/{bundle_topic(first)}", []).append((first, rt))
    return watch


class GraphScan:
    """Foreign publishers on the coupling topics of ``runtimes``' neighbours, for the whole process.

    ``local`` are the ``(name, namespace)`` of the process's own nodes: one occurrence of each
    is left out of a sweep (a node of the same name elsewhere is asked about like any other).
    """

    def __init__(self, graph: Graph, runtimes: list["AgentRuntime"], namespace: str,
                 local: Iterable[tuple[str, str]], per_round: int = QUERIES_PER_ROUND,
                 bundles: "ProcessBundles | None" = None) -> None:
        self.graph, self.runtimes, self.namespace, self.bundles = graph, runtimes, namespace, bundles
        self.local = Counter((name, _ns(ns)) for name, ns in local)
        self.per_round = per_round
        self.rounds = 0
        self.queries = 0                       # nodes asked so far (for tests and the bench)
        self._queue: deque[tuple[str, str]] = deque()
        self._watch: dict[str, list] = {}

    def start_sweep(self) -> None:
        """List the graph's nodes (one query) and queue every one that is not the process's own."""
        self._watch = watched_topics(self.runtimes, self.namespace, self.bundles)
        own = Counter(self.local)
        queue = []
        try:
            listed = self.graph.get_node_names_and_namespaces()
        except Exception:  # noqa: BLE001 - the context is shutting down: nothing to ask
            listed = []
        for name, ns in listed:
            key = (name, _ns(ns))
            if own[key] > 0:
                own[key] -= 1
                continue
            queue.append(key)
        self._queue = deque(queue)

    def run(self, budget: int | None) -> None:
        """Ask up to ``budget`` queued nodes (None: all) what they publish; note the foreign ones."""
        while self._queue and (budget is None or budget > 0):
            name, ns = self._queue.popleft()
            if budget is not None:
                budget -= 1
            self.queries += 1
            try:
                topics = self.graph.get_publisher_names_and_types_by_node(name, ns)
            except Exception:  # noqa: BLE001 - the node left the graph meanwhile
                continue
            for topic, _types in topics:
                for j, rt in self._watch.get(topic, ()):
                    if name != f"agent_{j}":
                        rt.note_foreign(f"{ns.rstrip('/')}/{name}")

    def round(self) -> None:
        """One diagnostics round: a sweep starts every FOREIGN_CHECK_EVERY rounds; a bounded part of it runs."""
        self.rounds += 1
        if self.rounds % FOREIGN_CHECK_EVERY == 1 and not self._queue:
            self.start_sweep()
        self.run(self.per_round)

    def final(self) -> None:
        """One whole sweep now (the agents are done: their facts name what it finds)."""
        self.start_sweep()
        self.run(None)


def _ns(ns: str) -> str:
    return "/" + ns.strip("/") if ns.strip("/") else "/"


class Housekeeper:
    """The process's timers and rounds for its agent nodes (``nodes``, hosted by ``host``).

    ``publish`` sends one round's statuses: ``publish(nodes)`` with the agent nodes whose
    status goes out now. ``on_started(node)`` is called once per agent that passes its start
    barrier.
    """

    def __init__(self, host, nodes: list, publish: Callable[[list], None], namespace: str,
                 per_round: int = QUERIES_PER_ROUND, bundles: "ProcessBundles | None" = None) -> None:
        self.host, self.nodes, self.publish = host, nodes, publish
        local = list(nodes) + ([host] if all(host is not n for n in nodes) else [])
        self.scan = GraphScan(host, [n.rt for n in nodes], namespace,
                              [(n.get_name(), n.get_namespace()) for n in local], per_round, bundles)
        self._waiting = list(nodes)
        self._final_done = False
        self._barrier = host.create_timer(BARRIER_PERIOD_S, self.check_start)
        self._timer = host.create_timer(DIAGNOSTICS_PERIOD_S, self.diagnostics)

    def check_start(self) -> None:
        """Apply the start barrier of every agent still waiting; stop once none is."""
        still = []
        for n in self._waiting:
            if not n.check_start():
                still.append(n)
        self._waiting = still
        if not still:
            self._barrier.cancel()

    def diagnostics(self) -> None:
        """The 1 Hz round: part of the graph scan, every agent's status."""
        if self._final_done:
            self.publish(self.nodes)
            return
        self.scan.round()
        self.publish(self.nodes)

    def ended(self, node) -> None:
        """``node``'s agent finished: its last status now (a batch's: all at once, from :meth:`finish`)."""
        if node.rt.batched and not all(n.rt.done or n.rt.failure for n in self.nodes):
            return      # a batch ends its agents one after the other, in one call: the last one says it
        if all(n.rt.done or n.rt.failure for n in self.nodes):
            self.finish()
            return
        self.publish([node])

    def finish(self) -> None:
        """Every agent is done or failed: one whole graph sweep, then every agent's status (once)."""
        if self._final_done:
            return
        self._final_done = True
        self.scan.final()
        self.publish(self.nodes)

    def close(self) -> None:
        """Stop the timers."""
        for timer in (self._barrier, self._timer):
            timer.cancel()
