"""The raw rclpy floor of a lockstep exchange: what the middleware alone costs.

The very pattern of a lockstep run, and nothing else: one process per agent
on the scenario's graph, one ``Float64MultiArray`` topic per agent with the
coupling's QoS (:func:`coupling_qos` writer, :func:`coupling_reader_qos`
keep-all reader), 7 doubles per round as in a coupling sample, and round k
starts when every neighbour's round k-1 sample is in. The loop is the leanest
rclpy allows: one wait set over the subscriptions, serialized bytes taken and
published (no message objects), the round read in place with ``struct``.

Rate = rounds / the longest agent's time from its own start barrier, the way
``spawn`` computes ``steps_per_s``. A child runs as
``python -m passcoord_ros.bench.floor --agent I --neighbours J,K``; it prints
one JSON line.
"""
from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

ROUNDS = 5000

#: CDR of a Float64MultiArray with an empty layout: header, dim count 0, data_offset, data length 7,
#: 4 bytes of padding (the doubles are 8-aligned).
_HEAD = bytes((0, 1, 0, 0)) + struct.pack("<IIII", 0, 0, 7, 0)
_DATA = struct.Struct("<7d")


def _head(rows: int) -> bytes:
    """The CDR head of a message of ``rows`` samples of 7 doubles (a bundle's size; 1: a coupling sample's)."""
    return bytes((0, 1, 0, 0)) + struct.pack("<IIII", 0, 0, 7 * rows, 0)


#: What the network does beyond the floor, switched on one at a time by ``--extras`` (the factors):
#: ``model``: the agent's AgentModel.step every round; ``events``: liveliness event handlers on the
#: readers, taken in the same wait set (as the agents do); ``profile``: the agents' Fast DDS reader
#: profile (fastdds_profile.xml, DYNAMIC memory, 4 samples).
EXTRAS = ("model", "events", "profile")


class _Model:
    """The agent's own model step, as the floor plus model computes it every round."""

    def __init__(self, scenario: str, agent: int, neighbours: list[int]) -> None:
        from ..core.agent import Coupling
        from ..core.scenario import load_scenario
        scn = load_scenario(scenario)
        self.model, self.state, self.dt = scn.agent(agent), scn.initial[agent].copy(), scn.dt
        self.held = Coupling(float(len(neighbours)), 0.5 * len(neighbours), 0.25 * len(neighbours))

    def step(self, k: int) -> None:
        """Step the model once, at round ``k``."""
        self.state = self.model.step(k * self.dt, self.state, self.dt, self.held)


class _BatchModel:
    """A process's agents' step as one batch (a grouped run's computation), the others' values held."""

    def __init__(self, scenario: str, group: list[int]) -> None:
        from ..core.batch import Batch
        from ..core.scenario import load_scenario
        scn = load_scenario(scenario)
        self.batch = Batch([scn.agent(i) for i in group], scn.initial)
        self.remote = {j: (0.5, 0.25) for j in self.batch.remote}
        self.dt = scn.dt

    def step(self, k: int) -> None:
        """Step every agent of the process once, at round ``k``."""
        self.batch.step(k * self.dt, self.dt, self.remote)


class _Exchange:
    """One floor agent's endpoints: its topic, its neighbours' readers and one wait set over them."""

    def __init__(self, node, agent: int, neighbours: list[int], extras: frozenset[str], rows: int = 1) -> None:
        from std_msgs.msg import Float64MultiArray

        from ..compat import wait_set
        from ..nodes.hotpath import LIVELINESS_CHANGED
        from ..wire.qos import coupling_qos, coupling_reader_qos
        self.msg_type = Float64MultiArray
        self.context = node.context
        self.head, self.pad = _head(rows), bytes(8 * 7 * (rows - 1))   # a round's first row, then zeros
        self.pub = node.create_publisher(Float64MultiArray, f"agent_{agent}", coupling_qos(8))
        events = {}
        if "events" in extras:
            from rclpy.event_handler import SubscriptionEventCallbacks
            events = {"event_callbacks": SubscriptionEventCallbacks(liveliness=lambda _s: None)}
        self.subs = [node.create_subscription(Float64MultiArray, f"agent_{j}", lambda _m: None,
                                              coupling_reader_qos(True), raw=True, **events) for j in neighbours]
        self.live = [h for s in self.subs for h in s.event_handlers if h.event_type == LIVELINESS_CHANGED]
        self.ws = wait_set(len(self.subs), 0, len(self.live), node.context)
        self.handles = [s.handle for s in self.subs]
        self.index = {h.pointer: n for n, h in enumerate(self.handles)}

    def discover(self, deadline: float) -> None:
        """Wait until every neighbour reads this agent's topic and this agent reads every neighbour's."""
        subs = self.subs
        while not (self.pub.get_subscription_count() >= len(subs) and all(s.get_publisher_count() for s in subs)):
            if time.monotonic() > deadline:
                raise TimeoutError("neighbours not discovered")
            time.sleep(0.005)

    def wait(self, heard: list[int]) -> bool:
        """One wait over the readers; take every ready sample into ``heard``. True if the wait was empty."""
        ws = self.ws
        ws.clear_entities()
        for h in self.handles:
            ws.add_subscription(h)
        for h in self.live:
            h.add_to_wait_set(ws)
        ws.wait(int(1e9))
        for h in self.live:
            if h.is_ready(ws):
                h.take_data()
        ready = ws.get_ready_entities("subscription")
        for ptr in ready:
            n = self.index[ptr]
            while (got := self.handles[n].take_message(self.msg_type, True)) is not None:
                heard[n] = int(_DATA.unpack_from(got[0], len(_HEAD))[3]) + 1
        return not ready


def _rounds(ex: _Exchange, agent: int, rounds: int, deadline: float, model: _Model | _BatchModel | None) -> dict:
    """The exchange itself: ``rounds`` rounds, each after every neighbour's previous one is in."""
    heard = [0] * len(ex.subs)   # rounds received from each neighbour
    waits = empty = 0
    t0, cpu0 = time.monotonic(), time.process_time()
    for k in range(rounds):
        if model is not None:
            model.step(k)
        ex.pub.publish(ex.head + _DATA.pack(agent, 0.0, 1.0, k, 0.01 * k, 0.5, 0.25) + ex.pad)
        while min(heard) <= k:
            empty += ex.wait(heard)
            waits += 1
            if time.monotonic() > deadline:
                raise TimeoutError(f"stuck at round {k}: heard {heard}")
    t1, cpu1 = time.monotonic(), time.process_time()
    ex.pub.publish(ex.head + _DATA.pack(agent, 0.0, 1.0, rounds, 0.0, 0.0, 0.0) + ex.pad)  # the neighbours' last wait
    return {"agent": agent, "rounds": rounds, "run_s": t1 - t0, "waits": waits, "empty_waits": empty,
            "cpu_us_per_round": 1e6 * (cpu1 - cpu0) / rounds}


def _paced(ex: _Exchange, agent: int, rounds: int, rate: float, start_wall: float, deadline: float,
           model: _Model | None) -> dict:
    """The realtime pattern: round k at ``start_wall`` + k / rate, with whatever samples are in.

    One wait per round on a guard condition alone (as the agents' clock wait), then every
    ready sample taken, the model stepped, the round published. Ages (rounds behind of the
    oldest neighbour value used) and periods go into the agents' own histograms.
    """
    from rclpy.guard_condition import GuardCondition

    from ..compat import wait_set
    from ..agent.timing import AgeHistogram, PeriodHistogram
    period = 1.0 / rate
    ws = wait_set(0, 1, 0, ex.context)
    guard = GuardCondition(None, None, ex.context)
    latest = [-1] * len(ex.subs)
    ages, periods = AgeHistogram(), PeriodHistogram()
    wall, now = time.time(), time.monotonic()
    step0 = now + (start_wall - wall)                      # the grid in monotonic time
    k = max(0, int((now - step0) / period) + 1) if now > step0 else 0
    joined_at = k
    t0 = cpu0 = None
    while k < rounds:
        due = step0 + k * period
        wait_s = due - time.monotonic()
        if wait_s > 0:
            ws.clear_entities()
            ws.add_guard_condition(guard.handle)
            ws.wait(int(wait_s * 1e9))
        if t0 is None:                                      # from round 0 (or the join), not the wait for it
            t0, cpu0 = time.monotonic(), time.process_time()
        periods.tick(time.monotonic())
        for n, h in enumerate(ex.handles):
            while (got := h.take_message(ex.msg_type, True)) is not None:
                latest[n] = max(latest[n], int(_DATA.unpack_from(got[0], len(_HEAD))[3]))
        if min(latest) >= 0:
            ages.add(k - min(latest))
        if model is not None:
            model.step(k)
        ex.pub.publish(ex.head + _DATA.pack(agent, 0.0, 1.0, k, 0.01 * k, 0.5, 0.25) + ex.pad)
        k += 1
        if time.monotonic() > deadline:
            raise TimeoutError(f"past the deadline at round {k}")
    t1, cpu1 = time.monotonic(), time.process_time()
    done = rounds - joined_at
    guard.destroy()
    return {"agent": agent, "rounds": done, "joined_at": joined_at, "run_s": t1 - t0,
            "cpu_us_per_round": 1e6 * (cpu1 - cpu0) / max(done, 1),
            "step_period_ms": periods.summary_ms(), "age_counts": list(ages.counts)}


def _child(agent: int, neighbours: list[int], rounds: int, timeout: float, namespace: str,
           scenario: str | None = None, extras: frozenset[str] = frozenset(), rate: float = 0.0,
           start_wall: float = 0.0, rows: int = 1, group: list[int] | None = None) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node

    from ..wire.middleware import configure
    # the network's wire (localhost over UDP): the floor is the same pattern on it; readers bounded with "profile"
    configure(bound_readers="profile" in extras)
    # the floor plus the one thing a step must compute: the agent's own model step
    model = None
    if "model" in extras:    # a process of a grouped run: its agents' batch step
        model = _BatchModel(scenario, group) if group else _Model(scenario, agent, neighbours)
    rclpy.init()
    node = None
    try:
        node = Node(f"floor_{agent}", namespace=namespace)
        ex = _Exchange(node, agent, neighbours, extras, rows)
        deadline = time.monotonic() + timeout
        ex.discover(deadline)
        result = (_paced(ex, agent, rounds, rate, start_wall, deadline, model) if rate else
                  _rounds(ex, agent, rounds, deadline, model))
        print(json.dumps(result), flush=True)
        ex.pub.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))
        time.sleep(0.2)
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 3
    except Exception as exc:  # noqa: BLE001 - reported to the parent on stderr
        print(f"floor agent {agent}: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 3
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


class FloorAgent(NamedTuple):
    """A process as the floor's agent: its neighbouring processes, each as ``(id, weight)``."""

    neighbours: list[tuple[int, float]]


class ProcessGraph:
    """A grouped run's processes as the floor's agents, one per process (its first agent id).

    Each one's neighbours are the processes its agents neighbour, and its message holds ``rows``
    samples: its agents that someone outside reads. The floor on it is the raw exchange of a run
    whose processes send each other bundles; with the ``model`` extra, each process also steps
    its ``groups`` agents as one batch every round (the floor plus the grouped run's computation).
    """

    def __init__(self, scn, groups) -> None:
        first = {i: min(g) for g in groups for i in g}
        self.path = scn.path
        self.ids = tuple(min(g) for g in groups)
        outside = {min(g): [i for i in g if any(first[j] != min(g) for j, _ in scn.agent(i).neighbours)]
                   for g in groups}
        self._neighbours = {min(g): sorted({first[j] for i in g for j, _ in scn.agent(i).neighbours} - {min(g)})
                            for g in groups}
        self.rows = {p: max(1, len(agents)) for p, agents in outside.items()}
        self.groups = {min(g): sorted(g) for g in groups}

    def agent(self, p: int) -> "FloorAgent":
        """Process ``p`` as a floor agent: its neighbouring processes."""
        return FloorAgent([(q, 1.0) for q in self._neighbours[p]])


#: Paced floor: round 0 this long after the children are started (they only import rclpy).
PACED_LEAD_S = 6.0


def run_floor(scn, domains, work: Path, marker: str, rounds: int = ROUNDS, timeout: float = 60.0,
              env_extra: dict[str, str] | None = None, extras: tuple[str, ...] = (), rate: float = 0.0,
              rows: dict[int, int] | None = None, groups: dict[int, list[int]] | None = None) -> dict:
    """One floor exchange on ``scn``'s graph, one process per agent; its rate, or ``ok: False`` and why.

    ``rate`` > 0: the realtime pattern at that many rounds per second on one grid (:func:`_paced`).
    ``rows``: each agent's message holds that many samples (a bundle's, :class:`ProcessGraph`);
    ``groups``: with the ``model`` extra, each steps those agents as one batch every round.
    """
    from ..network.supervisor import child_env, stop_processes
    from .procs import popen
    domain = domains.take()
    env = child_env(domain, work)
    env.update(env_extra or {})
    err_path = work / f"floor_{domain}.err"
    procs = []
    start_wall = time.time() + PACED_LEAD_S if rate else 0.0
    try:
        with open(err_path, "wb") as err:
            for i in scn.ids:
                nbrs = ",".join(str(j) for j, _ in scn.agent(i).neighbours)
                procs.append(popen([sys.executable, "-m", "passcoord_ros.bench.floor", "--agent", str(i),
                                    "--neighbours", nbrs, "--rounds", str(rounds), "--timeout", str(timeout),
                                    "--tag", marker, "--scenario", str(scn.path), "--extras", ",".join(extras),
                                    "--rate", str(rate), "--start-wall", str(start_wall),
                                    "--rows", str((rows or {}).get(i, 1)),
                                    "--group", ",".join(str(v) for v in (groups or {}).get(i, ()))],
                                   env, stdout=subprocess.PIPE, stderr=err))
            outs = []
            for p in procs:
                try:
                    out, _ = p.communicate(timeout=timeout + 15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    out, _ = p.communicate(timeout=5)
                outs.append(out)
    finally:
        stop_processes(procs)
    results = [json.loads(ln) for out in outs for ln in out.decode(errors="replace").splitlines()
               if ln.startswith("{")]
    codes = [p.returncode for p in procs]
    if len({r["agent"] for r in results}) != len(scn.ids):   # a teardown that had to be killed still measured
        tail = err_path.read_text(errors="replace").strip().splitlines()[-3:]
        return {"ok": False, "domain": domain, "error": f"exits {codes}: " + " | ".join(tail)}
    run_s = max(r["run_s"] for r in results)
    out = {"ok": True, "domain": domain, "exit_codes": codes, "rounds": rounds, "run_s": run_s,
           "rounds_per_s": rounds / run_s,
           "cpu_us_per_round": sum(r["cpu_us_per_round"] for r in results), "agents": results}
    if rate:
        out.update(paced_figures(results, rate))
    return out


def paced_figures(results: list[dict], rate: float) -> dict:
    """A paced floor's figures from its agents' lines: the slowest rate, pooled ages, the worst periods."""
    from ..agent.timing import age_quantiles
    return {"rate_hz": rate, "rounds_per_s": min(r["rounds"] / r["run_s"] for r in results),
            "joined_at": max(r["joined_at"] for r in results),
            "age_steps": age_quantiles([sum(c) for c in zip(*(r["age_counts"] for r in results))]),
            "step_period_ms": {q: max(r["step_period_ms"][q] for r in results) for q in ("p50", "p99", "max")}}


def main(argv: list[str] | None = None) -> int:
    """One agent of the floor exchange, as the bench starts it."""
    p = argparse.ArgumentParser(prog="python -m passcoord_ros.bench.floor")
    p.add_argument("--agent", type=int, required=True)
    p.add_argument("--neighbours", required=True, help="ids separated by commas")
    p.add_argument("--rounds", type=int, default=3000)
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--namespace", default="/passcoord_floor")
    p.add_argument("--tag", default="", help="the bench's marker, for its /proc scan")
    p.add_argument("--scenario", default=None, help="the scenario whose agent models --extras model steps")
    p.add_argument("--extras", default="", help="what to add to the floor, separated by commas: " + ", ".join(EXTRAS))
    p.add_argument("--rate", type=float, default=0.0, help="paced (realtime) rounds per second; 0: lockstep")
    p.add_argument("--start-wall", type=float, default=0.0, help="paced: wall-clock time of round 0")
    p.add_argument("--rows", type=int, default=1, help="samples of 7 doubles per message (a bundle: its senders)")
    p.add_argument("--group", default="", help="--extras model: the ids of the process's agents, one batch step")
    a = p.parse_args(argv)
    extras = frozenset(v for v in a.extras.split(",") if v)
    if extras - set(EXTRAS) or ("model" in extras and not a.scenario):
        p.error(f"--extras: choose from {', '.join(EXTRAS)} (model needs --scenario)")
    return _child(a.agent, [int(v) for v in a.neighbours.split(",") if v], a.rounds, a.timeout, a.namespace,
                  a.scenario, extras, a.rate, a.start_wall, max(1, a.rows),
                  [int(v) for v in a.group.split(",") if v] or None)


if __name__ == "__main__":
    sys.exit(main())
