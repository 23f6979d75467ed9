"""Raw rclpy ping-pong between two processes: the one-hop baseline of a lockstep step.

Same message type as the coupling (``Float64MultiArray``, 7 doubles), same QoS
(:func:`coupling_qos`), with ``SingleThreadedExecutor`` or
``rclpy.experimental.EventsExecutor`` (``spin_once`` with a timeout), and
``waitset``: the agents' own hot path (a wait set on the subscription, the
serialized bytes taken and written directly), so the lockstep network is
compared with the fastest one hop this machine's rclpy gives.
A child side runs as ``python -m passcoord_ros.bench.pingpong --role ping|echo``;
``ping`` prints its result as one JSON line.
"""
from __future__ import annotations

import argparse
import array
import json
import subprocess
import sys
import time
from pathlib import Path

from ..network.supervisor import child_env, stop_processes
from .procs import Domains, ProcSampler, log, popen

ROUND_TRIPS = 3000
WARMUP = 300
REPEATS = 2
EXECUTORS = ("single", "events", "waitset")


def _child(role: str, executor_kind: str, count: int, warmup: int, timeout: float) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.experimental import EventsExecutor
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from ..nodes.hotpath import CouplingLoop, SelfServed
    from ..wire.codec import decode_coupling_raw, encode_coupling_raw
    from ..wire.qos import coupling_qos

    rclpy.init()
    node = None
    try:
        node = Node(f"bench_{role}", namespace="/passcoord_bench")
        qos = coupling_qos(8)
        out_topic, in_topic = ("ping", "pong") if role == "ping" else ("pong", "ping")
        pub = node.create_publisher(Float64MultiArray, out_topic, qos)
        executor = EventsExecutor() if executor_kind == "events" else SingleThreadedExecutor()
        deadline = time.monotonic() + timeout
        st = {"seq": 0, "done": False, "sent": 0.0, "t0": 0.0, "t1": 0.0, "cpu0": 0.0, "cpu1": 0.0,
              "lat": [], "resent": 0, "pub_s": 0.0}

        raw = executor_kind == "waitset"

        def send(seq: int) -> None:
            if raw:
                msg = encode_coupling_raw(1, 0, 1, seq, 0.01 * seq, 0.5, 0.25)
            else:
                msg = Float64MultiArray()
                msg.data = array.array("d", (1.0, 0.0, 1.0, float(seq), 0.01 * seq, 0.5, 0.25))
            st["sent"] = t = time.perf_counter()
            pub.publish(msg)
            if st["seq"] >= warmup:
                st["pub_s"] += time.perf_counter() - t

        def on_echo(msg) -> None:
            if raw:
                c = decode_coupling_raw(msg, 1, 0)
                pub.publish(encode_coupling_raw(1, 0, 1, c.step, c.t, c.lam, c.z))
                st["done"] = c.t < 0
                return
            out = Float64MultiArray()
            out.data = msg.data
            pub.publish(out)
            st["done"] = msg.data[3] < 0

        def on_pong(msg) -> None:
            seq = decode_coupling_raw(msg, 1, 0).step if raw else int(msg.data[3])
            if seq != st["seq"]:
                return
            now = time.perf_counter()
            if st["seq"] >= warmup:
                st["lat"].append(now - st["sent"])
            st["seq"] += 1
            if st["seq"] == warmup:
                st["t0"], st["cpu0"] = now, time.process_time()
            if st["seq"] == warmup + count:
                st["t1"], st["cpu1"] = now, time.process_time()
                st["done"] = True
                return
            send(st["seq"])

        callback = on_pong if role == "ping" else on_echo
        sub = node.create_subscription(Float64MultiArray, in_topic, callback, qos, raw=raw,
                                       callback_group=SelfServed() if raw else None)
        executor.add_node(node)
        spin_once = executor.spin_once
        if raw:
            loop = CouplingLoop([_OneSubscription(sub, callback)], executor.context)
            spin_once = lambda timeout_sec: loop.run_once(timeout_sec)  # noqa: E731
        if role == "ping":
            while not (pub.get_subscription_count() and sub.get_publisher_count()):
                executor.spin_once(timeout_sec=0.05)
                if time.monotonic() > deadline:
                    raise TimeoutError("echo side not discovered")
            send(0)
        while not st["done"]:
            spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise TimeoutError(f"{role}: stuck at round trip {st['seq']}")
            if role == "ping" and st["seq"] < warmup and time.perf_counter() - st["sent"] > 1.0:
                st["resent"] += 1   # discovery finished on one side only: say it again
                send(st["seq"])
        if role == "ping":
            if raw:
                pub.publish(encode_coupling_raw(1, 0, 1, 0, -1.0, 0.0, 0.0))
            else:
                stop = Float64MultiArray()
                stop.data = array.array("d", (1.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0))
                pub.publish(stop)
            lat = sorted(st["lat"])
            secs = st["t1"] - st["t0"]
            print(json.dumps({
                "executor": executor_kind, "round_trips": count, "seconds": secs,
                "round_trips_per_s": count / secs,
                "rtt_us_median": 1e6 * lat[len(lat) // 2], "rtt_us_p99": 1e6 * lat[int(0.99 * (len(lat) - 1))],
                "ping_cpu_us_per_round_trip": 1e6 * (st["cpu1"] - st["cpu0"]) / count,
                "publish_us_mean": 1e6 * st["pub_s"] / max(1, count - 1),
                "resent_in_warmup": st["resent"]}), flush=True)
        pub.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))
        return 0
    except (KeyboardInterrupt, ExternalShutdownException):
        return 3
    except Exception as exc:  # noqa: BLE001 - reported to the parent on stderr
        print(f"pingpong {role}: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 3
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


class _OneSubscription:
    """One subscription as the agents' :class:`~passcoord_ros.nodes.hotpath.CouplingLoop` sees a node."""

    started, done, failure, entities_version = True, False, None, 0

    def __init__(self, sub, callback) -> None:
        self.subs = {1: sub}
        self._callback = callback

    def on_coupling(self, j: int, msg: bytes) -> None:
        self._callback(msg)

    def housekeeping(self) -> None:
        pass


def run_pingpong(executor_kind: str, domains: Domains, work: Path, marker: str,
                 timeout: float = 60.0) -> dict:
    """One ping-pong of :data:`ROUND_TRIPS` round trips; its figures, or ``ok: False`` and why."""
    domain = domains.take()
    env = child_env(domain, work)
    base = [sys.executable, "-m", "passcoord_ros.bench.pingpong", "--executor", executor_kind,
            "--timeout", str(timeout), "--tag", marker]
    echo = ping = None
    err_path = work / f"pingpong_{executor_kind}_{domain}.err"
    with ProcSampler(marker) as sampler:
        try:
            with open(err_path, "wb") as err:
                echo = popen(base + ["--role", "echo"], env, stderr=err)
                ping = popen(base + ["--role", "ping"], env, stdout=subprocess.PIPE, stderr=err)
                try:
                    out, _ = ping.communicate(timeout=timeout + 15)
                except subprocess.TimeoutExpired:
                    ping.kill()
                    out, _ = ping.communicate(timeout=5)
        finally:
            stop_processes([ping, echo])
    lines = [ln for ln in out.decode(errors="replace").splitlines() if ln.startswith("{")]
    if ping.returncode != 0 or not lines:
        tail = err_path.read_text(errors="replace").strip().splitlines()[-3:]
        return {"executor": executor_kind, "ok": False, "domain": domain,
                "error": f"exit {ping.returncode}: " + " | ".join(tail)}
    res = json.loads(lines[-1])
    res.update(ok=True, domain=domain)
    pp = sampler.report().get("pingpong")
    if pp:
        res["rss_peak_mb_mean"] = pp["rss_peak_mb_mean"]
    return res


def run_all(domains: Domains, work: Path, marker: str) -> dict:
    """Every variant, interleaved, :data:`REPEATS` times; the best run of each and the faster one."""
    runs: dict[str, list[dict]] = {kind: [] for kind in EXECUTORS}
    for rep in range(REPEATS):
        for kind in EXECUTORS:
            if rep and not runs[kind][-1]["ok"]:
                continue
            r = run_pingpong(kind, domains, work, marker)
            runs[kind].append(r)
            log(f"ping-pong {kind:6s} #{rep + 1}: " + (
                f"{r['round_trips_per_s']:.0f} round trips/s, median RTT {r['rtt_us_median']:.0f} us"
                if r["ok"] else "FAILED: " + r["error"]))
    best = {kind: max((r for r in rs if r["ok"]), key=lambda r: r["round_trips_per_s"], default=None)
            for kind, rs in runs.items()}
    out = {"runs": runs, "best": best}
    ok = [k for k in EXECUTORS if best[k]]
    if ok:
        out["faster"] = max(ok, key=lambda k: best[k]["round_trips_per_s"])
        out["best_round_trips_per_s"] = best[out["faster"]]["round_trips_per_s"]
    if best.get("events") and best.get("single"):
        out["events_over_single"] = best["events"]["round_trips_per_s"] / best["single"]["round_trips_per_s"]
    return out


def main(argv: list[str] | None = None) -> int:
    """One side of a ping-pong, as the bench starts it."""
    p = argparse.ArgumentParser(prog="python -m passcoord_ros.bench.pingpong")
    p.add_argument("--role", choices=("ping", "echo"), required=True)
    p.add_argument("--executor", choices=EXECUTORS, default="single")
    p.add_argument("--count", type=int, default=ROUND_TRIPS)
    p.add_argument("--warmup", type=int, default=WARMUP)
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--tag", default="", help="the bench's marker, for its /proc scan")
    a = p.parse_args(argv)
    return _child(a.role, a.executor, a.count, a.warmup, a.timeout)


if __name__ == "__main__":
    sys.exit(main())
