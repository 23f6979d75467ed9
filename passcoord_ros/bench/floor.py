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

ROUNDS = 5000
PAIRS = 5

#: CDR of a Float64MultiArray with an empty layout: header, dim count 0, data_offset, data length 7,
#: 4 bytes of padding (the doubles are 8-aligned).
_HEAD = bytes((0, 1, 0, 0)) + struct.pack("<IIII", 0, 0, 7, 0)
_DATA = struct.Struct("<7d")


#: What the network does beyond the floor, switched on one at a time by ``--extras`` (the factors):
#: ``model``: the agent's AgentModel.step every round; ``events``: liveliness event handlers on the
#: readers, taken in the same wait set (as the agents do); ``profile``: the agents' Fast DDS reader
#: profile (fastdds_profile.xml, DYNAMIC memory, 4 samples).
EXTRAS = ("model", "events", "profile")


def _child(agent: int, neighbours: list[int], rounds: int, timeout: float, namespace: str,
           scenario: str | None = None, extras: frozenset[str] = frozenset()) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from ..qos import coupling_qos, coupling_reader_qos

    model = None
    if "profile" in extras:
        from ..middleware import bound_reader_memory
        bound_reader_memory()
    if "model" in extras:    # the floor plus the one thing a step must compute: the agent's own model step
        from ..core.agent import Coupling
        from ..core.scenario import load_scenario
        scn = load_scenario(scenario)
        model, state, dt = scn.agent(agent), scn.initial[agent].copy(), scn.dt
        held = Coupling(float(len(neighbours)), 0.5 * len(neighbours), 0.25 * len(neighbours))
    rclpy.init()
    node = None
    try:
        node = Node(f"floor_{agent}", namespace=namespace)
        pub = node.create_publisher(Float64MultiArray, f"agent_{agent}", coupling_qos(8))
        events = {}
        if "events" in extras:
            from rclpy.event_handler import SubscriptionEventCallbacks
            events = {"event_callbacks": SubscriptionEventCallbacks(liveliness=lambda _s: None)}
        subs = [node.create_subscription(Float64MultiArray, f"agent_{j}", lambda _m: None,
                                         coupling_reader_qos(True), raw=True, **events) for j in neighbours]
        from ..compat import wait_set
        from ..hotpath import LIVELINESS_CHANGED
        live = [h for s in subs for h in s.event_handlers if h.event_type == LIVELINESS_CHANGED]
        ws = wait_set(len(subs), 0, len(live), node.context)
        handles = [s.handle for s in subs]
        index = {h.pointer: n for n, h in enumerate(handles)}
        deadline = time.monotonic() + timeout
        while not (pub.get_subscription_count() >= len(subs) and all(s.get_publisher_count() for s in subs)):
            if time.monotonic() > deadline:
                raise TimeoutError("neighbours not discovered")
            time.sleep(0.005)
        heard = [0] * len(subs)   # rounds received from each neighbour
        waits = empty = 0
        t0, cpu0 = time.monotonic(), time.process_time()
        for k in range(rounds):
            if model is not None:
                state = model.step(k * dt, state, dt, held)
            pub.publish(_HEAD + _DATA.pack(agent, 0.0, 1.0, k, 0.01 * k, 0.5, 0.25))
            while min(heard) <= k:
                ws.clear_entities()
                for h in handles:
                    ws.add_subscription(h)
                for h in live:
                    h.add_to_wait_set(ws)
                ws.wait(int(1e9))
                for h in live:
                    if h.is_ready(ws):
                        h.take_data()
                ready = ws.get_ready_entities("subscription")
                waits += 1
                empty += not ready
                for ptr in ready:
                    n = index[ptr]
                    while (got := handles[n].take_message(Float64MultiArray, True)) is not None:
                        heard[n] = int(_DATA.unpack_from(got[0], len(_HEAD))[3]) + 1
                if time.monotonic() > deadline:
                    raise TimeoutError(f"stuck at round {k}: heard {heard}")
        t1, cpu1 = time.monotonic(), time.process_time()
        pub.publish(_HEAD + _DATA.pack(agent, 0.0, 1.0, rounds, 0.0, 0.0, 0.0))  # the neighbours' last wait
        print(json.dumps({"agent": agent, "rounds": rounds, "run_s": t1 - t0, "waits": waits, "empty_waits": empty,
                          "cpu_us_per_round": 1e6 * (cpu1 - cpu0) / rounds}), flush=True)
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))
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


def run_floor(scn, domains, work: Path, marker: str, rounds: int = ROUNDS, timeout: float = 60.0,
              env_extra: dict[str, str] | None = None, extras: tuple[str, ...] = ()) -> dict:
    """One floor exchange on ``scn``'s graph, one process per agent; its rate, or ``ok: False`` and why."""
    from ..spawn import _stop, child_env
    from .procs import popen
    domain = domains.take()
    env = child_env(domain, work)
    env.update(env_extra or {})
    err_path = work / f"floor_{domain}.err"
    procs = []
    try:
        with open(err_path, "wb") as err:
            for i in scn.ids:
                nbrs = ",".join(str(j) for j, _ in scn.agent(i).neighbours)
                procs.append(popen([sys.executable, "-m", "passcoord_ros.bench.floor", "--agent", str(i),
                                    "--neighbours", nbrs, "--rounds", str(rounds), "--timeout", str(timeout),
                                    "--tag", marker, "--scenario", str(scn.path), "--extras", ",".join(extras)],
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
        _stop(procs)
    results = [json.loads(ln) for out in outs for ln in out.decode(errors="replace").splitlines()
               if ln.startswith("{")]
    codes = [p.returncode for p in procs]
    if len({r["agent"] for r in results}) != len(scn.ids):   # a teardown that had to be killed still measured
        tail = err_path.read_text(errors="replace").strip().splitlines()[-3:]
        return {"ok": False, "domain": domain, "error": f"exits {codes}: " + " | ".join(tail)}
    run_s = max(r["run_s"] for r in results)
    return {"ok": True, "domain": domain, "exit_codes": codes, "rounds": rounds, "run_s": run_s,
            "rounds_per_s": rounds / run_s,
            "cpu_us_per_round": sum(r["cpu_us_per_round"] for r in results), "agents": results}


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
    a = p.parse_args(argv)
    extras = frozenset(v for v in a.extras.split(",") if v)
    if extras - set(EXTRAS) or ("model" in extras and not a.scenario):
        p.error(f"--extras: choose from {', '.join(EXTRAS)} (model needs --scenario)")
    return _child(a.agent, [int(v) for v in a.neighbours.split(",") if v], a.rounds, a.timeout, a.namespace,
                  a.scenario, extras)


if __name__ == "__main__":
    sys.exit(main())


def run_pairs(inventory: Path, domains, work: Path, pairs: int = PAIRS, rounds: int = ROUNDS) -> dict:
    """Floor and network in turn, ``pairs`` times: each pair's ratio, and their median.

    The network is the paper's 4 agents through spawn as a user runs it (lockstep, one
    process per agent, monitor on), ``rounds`` steps.
    """
    import statistics

    from ..core.scenario import load_scenario
    from .network import run_network
    from .procs import log
    from .scenarios import copy_scenario
    scn = load_scenario(copy_scenario(inventory, work / "floor_pairs"))
    net_scn = scn.with_t_final(round(rounds * scn.dt, 9))
    out: list[dict] = []
    for n in range(pairs):
        f = run_floor(scn, domains, work, str(work), rounds)
        fm = run_floor(scn, domains, work, str(work), rounds, extras=("model",))
        r = run_network(net_scn, domains, f"pair {n + 1} network", 1, timeout=120.0, attempts=2)
        ratio = r["steps_per_s"] / f["rounds_per_s"] if f["ok"] and r["ok"] else None
        model_ratio = fm["rounds_per_s"] / f["rounds_per_s"] if f["ok"] and fm["ok"] else None
        out.append({"floor": f, "floor_with_model": fm, "network": r, "ratio": ratio,
                    "floor_with_model_ratio": model_ratio})
        log(f"pair {n + 1}/{pairs}: floor " + (f"{f['rounds_per_s']:.0f} rounds/s" if f["ok"] else "FAILED") +
            ", floor + model " + (f"{fm['rounds_per_s']:.0f}" if fm["ok"] else "FAILED") +
            ", network " + (f"{r['steps_per_s']:.0f} steps/s" if r["ok"] else "FAILED") +
            (f", ratio {ratio:.2f}" if ratio else ""))
    ratios = [p["ratio"] for p in out if p["ratio"]]
    floors = [p["floor"]["rounds_per_s"] for p in out if p["floor"]["ok"]]
    nets = [p["network"]["steps_per_s"] for p in out if p["network"]["ok"]]
    with_model = [p["floor_with_model_ratio"] for p in out if p["floor_with_model_ratio"]]
    return {"pairs": out, "rounds": rounds, "median_ratio": statistics.median(ratios) if ratios else None,
            "median_floor_with_model_ratio": statistics.median(with_model) if with_model else None,
            "median_floor_rounds_per_s": statistics.median(floors) if floors else None,
            "median_network_steps_per_s": statistics.median(nets) if nets else None}


#: The factor runs: the floor, each extra alone, all of them; then the network without its monitor.
FACTORS = ((), ("model",), ("events",), ("profile",), EXTRAS)


def run_factors(inventory: Path, domains, work: Path, repeats: int = 2, rounds: int = ROUNDS) -> dict:
    """The floor with what the network adds, one factor at a time, interleaved ``repeats`` times.

    Each figure is the median of its runs, also as a fraction of the plain floor's median; the
    network without its monitor (``--no-monitor``) closes the table, so the monitor's share shows
    against the pairs' network (monitor on).
    """
    import statistics

    from ..core.scenario import load_scenario
    from .network import run_network
    from .procs import log
    from .scenarios import copy_scenario
    scn = load_scenario(copy_scenario(inventory, work / "floor_factors"))
    net_scn = scn.with_t_final(round(rounds * scn.dt, 9))
    runs: dict[str, list[dict]] = {}
    for _ in range(repeats):
        for extras in FACTORS:
            name = "+".join(extras) or "floor"
            runs.setdefault(name, []).append(run_floor(scn, domains, work, str(work), rounds, extras=extras))
        r = run_network(net_scn, domains, "network without monitor", 1, timeout=120.0, monitor=False)
        runs.setdefault("network, no monitor", []).append(
            {"ok": r["ok"], "rounds_per_s": r.get("steps_per_s"), "error": r.get("error"),
             "cpu_us_per_round": 4 * r["cpu_us_per_agent_step"] if r.get("cpu_us_per_agent_step") else None})
    out = {}
    for name, rs in runs.items():
        ok = [r for r in rs if r["ok"]]
        out[name] = {"rounds_per_s": statistics.median(r["rounds_per_s"] for r in ok) if ok else None,
                     "cpu_us_per_round": statistics.median(r["cpu_us_per_round"] for r in ok
                                                           if r.get("cpu_us_per_round")) if ok else None,
                     "runs": [r.get("rounds_per_s") for r in rs], "failed": [r.get("error") for r in rs if not r["ok"]]}
    base = out["floor"]["rounds_per_s"]
    for v in out.values():
        v["of_floor"] = v["rounds_per_s"] / base if base and v["rounds_per_s"] else None
    log("factors: " + ", ".join(f"{k} {v['of_floor']:.2f}" for k, v in out.items() if v["of_floor"]))
    return out
