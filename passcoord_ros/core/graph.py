"""The communication graph: undirected, weighted, connected (Assumption 2).

Agents are named by positive integer ids; matrices are indexed in the sorted
order of those ids, the same order every other part of the package uses.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from .errors import ModelError


@dataclass(frozen=True)
class Graph:
    """An undirected weighted graph on agent ids.

    ``edges`` maps each unordered pair ``(i, j)`` with ``i < j`` to ``a_ij > 0``.
    """

    ids: tuple[int, ...]
    edges: Mapping[tuple[int, int], float]

    def weight(self, i: int, j: int) -> float:
        """a_ij (0 if i and j are not neighbours)."""
        return self.edges.get((min(i, j), max(i, j)), 0.0)

    def neighbours(self, i: int) -> tuple[tuple[int, float], ...]:
        """``((j, a_ij), ...)`` sorted by ``j``: the order of every coupling sum."""
        out = [(b if a == i else a, w) for (a, b), w in self.edges.items() if i in (a, b)]
        return tuple(sorted(out))

    def laplacian(self) -> np.ndarray:
        """The weighted Laplacian, rows and columns in id order."""
        index = {k: n for n, k in enumerate(self.ids)}
        lap = np.zeros((len(self.ids), len(self.ids)))
        for (i, j), w in self.edges.items():
            a, b = index[i], index[j]
            lap[a, b] -= w
            lap[b, a] -= w
            lap[a, a] += w
            lap[b, b] += w
        return lap

    def components(self) -> list[list[int]]:
        """Connected components, each a sorted list of ids, largest first."""
        adj: dict[int, set[int]] = {k: set() for k in self.ids}
        for i, j in self.edges:
            adj[i].add(j)
            adj[j].add(i)
        seen: set[int] = set()
        comps = []
        for start in self.ids:
            if start in seen:
                continue
            stack, comp = [start], []
            seen.add(start)
            while stack:
                k = stack.pop()
                comp.append(k)
                for n in adj[k] - seen:
                    seen.add(n)
                    stack.append(n)
            comps.append(sorted(comp))
        return sorted(comps, key=lambda c: (-len(c), c))

    def is_connected(self) -> bool:
        """Whether the graph is one connected component."""
        return len(self.components()) == 1

    def algebraic_connectivity(self) -> float:
        """Fiedler value lambda_2(L): > 0 exactly when the graph is connected."""
        if len(self.ids) < 2:
            return 0.0
        return float(np.linalg.eigvalsh(self.laplacian())[1])

    def groups(self, size: int) -> list[list[int]]:
        """The ids in groups of at most ``size`` with few edges between groups.

        Recursive spectral bisection: split along the Fiedler vector (or between
        components), into parts whose sizes are multiples of ``size``, each split
        improved by Kernighan-Lin swaps. Agents that
        share a process exchange their samples without the middleware, so every
        edge kept inside a group is a message the network does not send.
        """
        if size < 1:
            raise ValueError(f"size: must be >= 1 (got {size})")
        if len(self.ids) <= size:
            return [list(self.ids)] if self.ids else []
        comps = self.components()
        if len(comps) > 1:
            order = [k for comp in comps for k in comp]
        else:
            fiedler = np.linalg.eigh(self.laplacian())[1][:, 1]
            order = [self.ids[n] for n in np.argsort(fiedler, kind="stable")]
        n_groups = -(-len(order) // size)
        cut = (n_groups // 2) * size
        left, right = self._refine(order[:cut], order[cut:])
        return self.without(right).groups(size) + self.without(left).groups(size)

    def _refine(self, left: list[int], right: list[int], max_swaps: int = 1000) -> tuple[set[int], set[int]]:
        """Kernighan-Lin swaps: exchange the pair that cuts the most edge weight, while any does."""
        index = {k: n for n, k in enumerate(self.ids)}
        w = np.zeros((len(self.ids), len(self.ids)))
        for (i, j), a in self.edges.items():
            w[index[i], index[j]] = w[index[j], index[i]] = a
        side = np.zeros(len(self.ids), dtype=bool)
        side[[index[k] for k in right]] = True
        for _ in range(max_swaps):
            a_idx, b_idx = np.flatnonzero(~side), np.flatnonzero(side)
            if not len(a_idx) or not len(b_idx):
                break
            ext = np.where(side[None, :] != side[:, None], w, 0.0).sum(axis=1)
            gain_node = ext - (w.sum(axis=1) - ext)       # external - internal weight
            gain = gain_node[a_idx][:, None] + gain_node[b_idx][None, :] - 2.0 * w[np.ix_(a_idx, b_idx)]
            best = np.unravel_index(int(np.argmax(gain)), gain.shape)
            if gain[best] <= 1e-12:
                break
            side[a_idx[best[0]]], side[b_idx[best[1]]] = True, False
        return ({self.ids[n] for n in np.flatnonzero(~side)}, {self.ids[n] for n in np.flatnonzero(side)})

    def without(self, removed: Iterable[int]) -> "Graph":
        """The graph induced on the agents that remain after ``removed`` leave."""
        gone = set(removed)
        return Graph(
            tuple(k for k in self.ids if k not in gone),
            {e: w for e, w in self.edges.items() if not gone.intersection(e)},
        )


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _agent_id(v: Any, field: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ModelError(field, f"must be an agent id (a positive integer), got {v!r}")
    if v <= 0:
        raise ModelError(field, f"must be a positive integer (got {v})")
    return v


def _parse_edge(item: Any, field: str) -> tuple[int, int, float]:
    if isinstance(item, list):
        pair, weight = item, 1.0
    elif isinstance(item, dict):
        unknown = set(item) - {"between", "weight"}
        if unknown:
            key = sorted(map(str, unknown))[0]
            key = key if key.isprintable() else repr(key)
            raise ModelError(f"{field}.{key}", "unknown field (expected between, weight)")
        if "between" not in item:
            raise ModelError(f"{field}.between", "missing (a pair of agent ids)")
        pair = item["between"]
        weight = item.get("weight", 1.0)
        if not _is_number(weight) or not abs(weight) <= sys.float_info.max:  # nan, inf, huge int
            raise ModelError(f"{field}.weight", f"must be a finite number (got {weight!r})")
        if weight <= 0:
            raise ModelError(f"{field}.weight", f"must be > 0 (got {weight})")
        field = f"{field}.between"
    else:
        raise ModelError(field, f"must be a pair [i, j] or {{between: [i, j], weight: w}} (got {item!r})")
    if not isinstance(pair, list) or len(pair) != 2:
        raise ModelError(field, f"must be a pair of agent ids (got {pair!r})")
    i = _agent_id(pair[0], f"{field}[0]")
    j = _agent_id(pair[1], f"{field}[1]")
    if i == j:
        raise ModelError(field, f"self-loop on agent {i}")
    return i, j, float(weight)


#: The most edges a graph may have (16 per agent of the largest network).
MAX_EDGES = 16 * 1024


def graph_from_edges(edges: Any, ids: Iterable[int]) -> Graph:
    """Validate an ``edges:`` list against the agent ids and build the graph.

    Raises :class:`ModelError` with a path under ``edges`` for a malformed
    edge, an edge to an unknown agent, a duplicate edge, or a disconnected graph.
    """
    ids = tuple(sorted(ids))
    known = set(ids)
    if not isinstance(edges, list):
        raise ModelError("edges", f"must be a list of edges (got {type(edges).__name__})")
    if len(edges) > MAX_EDGES:
        raise ModelError("edges", f"{len(edges)} edges; at most {MAX_EDGES} are supported")
    out: dict[tuple[int, int], float] = {}
    for n, item in enumerate(edges):
        i, j, w = _parse_edge(item, f"edges[{n}]")
        for k in (i, j):
            if k not in known:
                raise ModelError(f"edges[{n}]", f"unknown agent {k} (agents: {', '.join(map(str, ids))})")
        key = (min(i, j), max(i, j))
        if key in out:
            raise ModelError(f"edges[{n}]", f"duplicate edge {key[0]}-{key[1]}")
        out[key] = w
    graph = Graph(ids, out)
    comps = graph.components()
    if len(comps) > 1:
        text = "; ".join("{" + ", ".join(map(str, c)) + "}" for c in comps)
        raise ModelError("edges", f"graph is not connected (Assumption 2); components: {text}")
    return graph


def random_connected_graph(ids: Iterable[int], extra_edges: int, seed: int) -> Graph:
    """A random spanning tree plus ``extra_edges`` random chords, unit weights."""
    ids = tuple(sorted(ids))
    rng = np.random.default_rng(seed)
    order = list(rng.permutation(ids))
    edges: dict[tuple[int, int], float] = {}
    for n in range(1, len(order)):
        a, b = int(order[n]), int(order[rng.integers(0, n)])
        edges[(min(a, b), max(a, b))] = 1.0
    tries = 0
    while len(edges) < len(ids) - 1 + extra_edges and tries < 100 * (extra_edges + 1):
        a, b = (int(v) for v in rng.choice(ids, 2, replace=False))
        edges.setdefault((min(a, b), max(a, b)), 1.0)
        tries += 1
    return Graph(ids, edges)
