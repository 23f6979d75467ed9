"""``passcoord bench``: the ROS 2 network against raw rclpy, on this machine, in one run.

1. Raw rclpy ping-pong between two processes: the coupling's message type
   (``Float64MultiArray``, 6 doubles) and QoS (:func:`coupling_qos`), with the
   agent node's executor style (``SingleThreadedExecutor`` + ``spin_once``
   loop), and the same with ``rclpy.experimental.EventsExecutor``.
2. The paper's 4-agent inventory network in lockstep, one process per agent
   and grouped (2 and 4 agents per process): steps/s and steps/s per
   ping-pong round trip/s (a step needs one hop, a round trip two: target >= 1).
3. Scale: N agents (default 4, 16, 64, 128) on a random connected graph,
   grouping chosen by spawn; large N get fewer steps so the run stays short.
   ``--converge``: a separate run of the largest N to convergence (1e-3).
4. CPU and peak memory of the agent processes, sampled from ``/proc``.

Prints a table (stdout), progress (stderr), and writes everything as JSON.

    passcoord bench [--sizes 4,16,64,128] [--steps 2000] [--json-out bench.json]
    python -m passcoord_ros.bench [same flags] [--converge]
"""
from __future__ import annotations

import argparse
import array
import ctypes
import json
import math
import os
import platform
import random
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

#: Targets (see the README): a step needs one hop, a round trip two.
TARGET_RATIO = 1.0
TARGET_RSS_PER_PROCESS_MB = 80.0
TARGET_EXTRA_PER_AGENT_MB = 15.0
TARGET_CONVERGE_WALL_S = 600.0

PINGPONG_ROUND_TRIPS = 3000
PINGPONG_WARMUP = 300
PINGPONG_REPEATS = 2
#: Seconds of stepping allowed to one scale run; larger N get fewer steps to fit.
SCALE_BUDGET_S = 70.0
MIN_STEPS = 200
#: Horizon of the generated scenarios (the --converge run goes up to it).
SCALE_T_FINAL = 1500.0
SCALE_TOLERANCE = 1e-3
#: Convergence must hold this many steps before the --converge run calls it converged.
CONVERGE_HOLD_STEPS = 500
#: Domains 1..101 are what spawn and the tests pick at random; stay clear of them.
DOMAIN_RANGE = (160, 230)
SAMPLE_PERIOD_S = 0.1

_CLK_TCK = os.sysconf("SC_CLK_TCK")


def _log(text: str) -> None:
    print(f"bench: {text}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------
# child processes that never outlive the bench

def _die_with_parent() -> None:
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _popen(cmd: list[str], env: dict[str, str], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL):
    """Started from the main thread (PDEATHSIG follows the thread that forks)."""
    return subprocess.Popen(cmd, env=env, stdout=stdout, stderr=stderr, stdin=subprocess.DEVNULL,
                            start_new_session=True, preexec_fn=_die_with_parent)


def _stop(procs, grace: float = 3.0) -> None:
    live = [p for p in procs if p is not None and p.poll() is None]
    for p in live:
        try:
            p.send_signal(signal.SIGINT)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + grace
    for p in live:
        try:
            p.wait(max(0.05, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def pids_with(marker: str, *texts: str) -> list[int]:
    """Live processes (not this one) whose command line contains ``marker`` and every ``text``."""
    out = []
    me = os.getpid()
    for name in os.listdir("/proc"):
        if not name.isdigit() or int(name) == me:
            continue
        cmd = _cmdline(int(name))
        if marker in cmd and all(t in cmd for t in texts):
            out.append(int(name))
    return out


def _kill_leftovers(marker: str) -> list[int]:
    """SIGKILL, by pid, whatever still runs with the bench's marker; returns those pids."""
    left = pids_with(marker)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    return left


class Domains:
    """A fresh ROS domain per run."""

    def __init__(self) -> None:
        lo, hi = DOMAIN_RANGE
        self._next = lo + (os.getpid() * 7) % (hi - lo + 1)

    def take(self) -> int:
        d = self._next
        lo, hi = DOMAIN_RANGE
        self._next = lo if d >= hi else d + 1
        return d


def _ros_env(domain: int, log_dir: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_LOG_DIR"] = str(log_dir)
    env["PYTHONUNBUFFERED"] = "1"
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


# ---------------------------------------------------------------------------
# /proc sampling

def _read_status(pid: int) -> dict[str, int]:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(("VmHWM:", "VmRSS:")):
                    key, value = line.split(":", 1)
                    out[key] = int(value.split()[0])
    except OSError:
        pass
    return out


def _read_cpu(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            rest = f.read().rsplit(")", 1)[1].split()
        return (int(rest[11]) + int(rest[12])) / _CLK_TCK
    except (OSError, IndexError, ValueError):
        return None


def _read_pss(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


class ProcSampler(threading.Thread):
    """Samples RSS peak, PSS and CPU time of the run's agent and monitor processes."""

    def __init__(self, marker: str, period: float = SAMPLE_PERIOD_S) -> None:
        super().__init__(daemon=True, name="proc-sampler")
        self.marker = marker
        self.period = period
        self.procs: dict[int, dict] = {}
        self._halt = threading.Event()
        self._lock = threading.Lock()

    def run(self) -> None:
        while not self._halt.is_set():
            self.sample()
            self._halt.wait(self.period)

    def stop(self) -> None:
        self._halt.set()
        self.join(5)

    def sample(self) -> None:
        now = time.monotonic()
        for name in os.listdir("/proc"):
            if not name.isdigit():
                continue
            pid = int(name)
            info = self.procs.get(pid)
            if info is None:
                cmd = _cmdline(pid)
                if self.marker not in cmd:
                    continue
                if "passcoord_ros.agent_node" in cmd:
                    kind = "agent"
                elif "passcoord_ros.monitor_node" in cmd:
                    kind = "monitor"
                elif "passcoord_ros.bench pingpong" in cmd:
                    kind = "pingpong"
                else:
                    continue
                m = re.search(r"agent_ids:=\[([0-9, ]*)\]", cmd)
                ids = [int(v) for v in m.group(1).split(",") if v.strip()] if m else []
                m = re.search(r"record_dir:=(\S+)", cmd)
                info = {"kind": kind, "ids": ids, "record_dir": m.group(1) if m else None,
                        "hwm_kb": 0, "rss_kb": 0, "pss_kb": 0, "cpu": [], "first": now, "last": now}
                with self._lock:
                    self.procs[pid] = info
            st = _read_status(pid)
            cpu = _read_cpu(pid)
            if not st or cpu is None:
                continue
            info["hwm_kb"] = max(info["hwm_kb"], st.get("VmHWM", 0))
            info["rss_kb"] = max(info["rss_kb"], st.get("VmRSS", 0))
            if len(info["cpu"]) % 5 == 0:  # smaps_rollup costs more; a coarser peak is enough
                pss = _read_pss(pid)
                if pss:
                    info["pss_kb"] = max(info["pss_kb"], pss)
            info["cpu"].append((now, cpu))
            info["last"] = now

    def agent_pids(self) -> list[int]:
        with self._lock:
            return [pid for pid, i in self.procs.items() if i["kind"] == "agent"]

    def record_dir(self) -> str | None:
        with self._lock:
            for i in self.procs.values():
                if i["record_dir"]:
                    return i["record_dir"]
        return None

    def report(self, run_s: float | None, n_agents: int, steps_per_s: float | None) -> dict:
        """Per-kind memory and CPU; steady CPU from the middle of the stepping window."""
        def rate(samples: list[tuple[float, float]]) -> float | None:
            if len(samples) < 4:
                return None
            t_end = samples[-1][0]
            span = run_s if run_s and run_s > 0 else t_end - samples[0][0]
            lo, hi = t_end - 0.85 * span, t_end - 0.15 * span
            inside = [s for s in samples if lo <= s[0] <= hi]
            if len(inside) < 3 or inside[-1][0] - inside[0][0] < 0.3:
                return None
            return (inside[-1][1] - inside[0][1]) / (inside[-1][0] - inside[0][0])

        out: dict = {}
        for kind in ("agent", "monitor", "pingpong"):
            procs = [i for i in self.procs.values() if i["kind"] == kind]
            if not procs:
                continue
            hwm = [i["hwm_kb"] / 1024 for i in procs]
            pss = [i["pss_kb"] / 1024 for i in procs if i["pss_kb"]]
            cpu_total = sum(i["cpu"][-1][1] for i in procs if i["cpu"])
            rates = [rate(i["cpu"]) for i in procs]
            steady = sum(r for r in rates if r is not None) if any(r is not None for r in rates) else None
            per_proc = [len(i["ids"]) for i in procs]
            out[kind] = {"processes": len(procs), "agents_per_process": sorted(set(per_proc)),
                         "rss_peak_mb_mean": statistics.fmean(hwm), "rss_peak_mb_max": max(hwm),
                         "rss_peak_mb_total": sum(hwm),
                         "pss_peak_mb_mean": statistics.fmean(pss) if pss else None,
                         "pss_peak_mb_total": sum(pss) if pss else None,
                         "cpu_s_total": cpu_total, "cpu_cores_steady": steady}
        a = out.get("agent")
        if a and a["cpu_cores_steady"] and steps_per_s:
            a["cpu_us_per_agent_step"] = 1e6 * a["cpu_cores_steady"] / (steps_per_s * n_agents)
        return out


# ---------------------------------------------------------------------------
# 1. raw rclpy ping-pong

def _pingpong_child(role: str, executor_kind: str, count: int, warmup: int, timeout: float) -> int:
    """One side of the ping-pong; ``ping`` prints its result as one JSON line."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray

    from .qos import coupling_qos

    rclpy.init()
    node = None
    try:
        node = Node(f"bench_{role}", namespace="/passcoord_bench")
        qos = coupling_qos(8)
        out_topic, in_topic = ("ping", "pong") if role == "ping" else ("pong", "ping")
        pub = node.create_publisher(Float64MultiArray, out_topic, qos)
        if executor_kind == "events":
            from rclpy.experimental import EventsExecutor
            executor = EventsExecutor()
        else:
            executor = SingleThreadedExecutor()
        deadline = time.monotonic() + timeout
        st = {"seq": 0, "done": False, "sent": 0.0, "t0": 0.0, "t1": 0.0, "cpu0": 0.0, "cpu1": 0.0,
              "lat": [], "resent": 0, "pub_s": 0.0}

        def send(seq: int) -> None:
            msg = Float64MultiArray()
            msg.data = array.array("d", (1.0, 1.0, float(seq), 0.01 * seq, 0.5, 0.25))
            st["sent"] = t = time.perf_counter()
            pub.publish(msg)
            if st["seq"] >= warmup:
                st["pub_s"] += time.perf_counter() - t

        if role == "echo":
            def on_msg(msg) -> None:
                out = Float64MultiArray()
                out.data = msg.data
                pub.publish(out)
                if msg.data[2] < 0:
                    st["done"] = True
        else:
            def on_msg(msg) -> None:
                if int(msg.data[2]) != st["seq"]:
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
        sub = node.create_subscription(Float64MultiArray, in_topic, on_msg, qos)
        executor.add_node(node)
        if role == "ping":
            while not (pub.get_subscription_count() and sub.get_publisher_count()):
                executor.spin_once(timeout_sec=0.05)
                if time.monotonic() > deadline:
                    raise TimeoutError("echo side not discovered")
            send(0)
        while not st["done"]:
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise TimeoutError(f"{role}: stuck at round trip {st['seq']}")
            if role == "ping" and st["seq"] < warmup and time.perf_counter() - st["sent"] > 1.0:
                st["resent"] += 1
                send(st["seq"])
        if role == "ping":
            stop = Float64MultiArray()
            stop.data = array.array("d", (1.0, 1.0, -1.0, 0.0, 0.0, 0.0))
            pub.publish(stop)
            pub.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))
            lat = sorted(st["lat"])
            secs = st["t1"] - st["t0"]
            print(json.dumps({
                "executor": executor_kind, "round_trips": count, "seconds": secs,
                "round_trips_per_s": count / secs,
                "rtt_us_median": 1e6 * lat[len(lat) // 2], "rtt_us_p99": 1e6 * lat[int(0.99 * (len(lat) - 1))],
                "ping_cpu_us_per_round_trip": 1e6 * (st["cpu1"] - st["cpu0"]) / count,
                "publish_us_mean": 1e6 * st["pub_s"] / max(1, count - 1),
                "resent_in_warmup": st["resent"]}), flush=True)
        else:
            pub.wait_for_all_acked(rclpy.duration.Duration(seconds=1.0))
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


def run_pingpong(executor_kind: str, domains: Domains, work: Path, marker: str,
                 count: int = PINGPONG_ROUND_TRIPS, warmup: int = PINGPONG_WARMUP,
                 timeout: float = 60.0) -> dict:
    domain = domains.take()
    env = _ros_env(domain, work / "ros_log")
    base = [sys.executable, "-m", "passcoord_ros.bench", "pingpong", "--executor", executor_kind,
            "--count", str(count), "--warmup", str(warmup), "--timeout", str(timeout), "--tag", marker]
    echo = ping = None
    err_path = work / f"pingpong_{executor_kind}_{domain}.err"
    sampler = ProcSampler(marker)
    sampler.start()
    try:
        with open(err_path, "wb") as err:
            echo = _popen(base + ["--role", "echo"], env, stderr=err)
            ping = _popen(base + ["--role", "ping"], env, stdout=subprocess.PIPE, stderr=err)
            try:
                out, _ = ping.communicate(timeout=timeout + 15)
            except subprocess.TimeoutExpired:
                ping.kill()
                out, _ = ping.communicate(timeout=5)
        lines = [ln for ln in out.decode(errors="replace").splitlines() if ln.startswith("{")]
        if ping.returncode != 0 or not lines:
            tail = err_path.read_text(errors="replace").strip().splitlines()[-3:]
            return {"executor": executor_kind, "ok": False, "domain": domain,
                    "error": f"exit {ping.returncode}: " + " | ".join(tail)}
        res = json.loads(lines[-1])
        res.update(ok=True, domain=domain)
        pp = sampler.report(None, 0, None).get("pingpong")
        if pp:
            res["rss_peak_mb_mean"] = pp["rss_peak_mb_mean"]
        return res
    finally:
        _stop([ping, echo])
        sampler.stop()


# ---------------------------------------------------------------------------
# scenarios

def _find_inventory() -> Path:
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "config" / "inventory.yaml", Path.cwd() / "config" / "inventory.yaml",
                 here / "config" / "inventory.yaml"):
        if cand.is_file():
            return cand
    raise FileNotFoundError("config/inventory.yaml not found (run from a checkout)")


def copy_scenario(src: Path, dst_dir: Path) -> Path:
    """Copy a scenario and its graph file into ``dst_dir`` (a run-unique path for the /proc scan)."""
    import yaml
    dst_dir.mkdir(parents=True, exist_ok=True)
    dst = dst_dir / src.name
    shutil.copyfile(src, dst)
    raw = yaml.safe_load(src.read_text(encoding="utf-8"))
    if isinstance(raw, dict) and isinstance(raw.get("graph"), str):
        g_dst = dst_dir / raw["graph"]
        g_dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src.parent / raw["graph"], g_dst)
    return dst


def scale_scenario(n: int, seed: int, path: Path, t_final: float = SCALE_T_FINAL) -> Path:
    """An inventory network of ``n`` agents on a random connected graph, parameters from ``seed``."""
    import numpy as np
    import yaml

    from .core.graph import random_connected_graph
    rng = np.random.default_rng(seed)
    ids = list(range(1, n + 1))
    graph = random_connected_graph(ids, extra_edges=n // 2, seed=seed)

    def u(lo: float, hi: float) -> float:
        return round(float(rng.uniform(lo, hi)), 4)

    agents = []
    for i in ids:
        agents.append({"id": i, "plant": {"type": "inventory", "theta": u(1, 4), "demand": u(1, 4)},
                       "cost": {"type": "quadratic", "a": u(0.1, 0.4), "b": u(-0.2, 0.0), "c": 1.0},
                       "resource": u(1, 4)})
    doc = {"version": 1, "name": f"bench_n{n}",
           "description": f"benchmark: {n} inventories on a random connected graph (seed {seed})",
           "graph": {"edges": [[a, b] for a, b in sorted(graph.edges)]},
           "time": {"dt": 0.01, "t_final": t_final},
           "controller": {"gamma": 1.0, "regulator": True},
           "initial": {"seed": seed, "range": [0.0, 6.0]},
           "convergence": {"tolerance": SCALE_TOLERANCE},
           "agents": agents}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False, default_flow_style=None), encoding="utf-8")
    return path


def reference_convergence(scn, tol: float, horizon: float) -> dict:
    """Time to within ``tol`` of y* of the continuous closed loop, by its matrix exponential.

    Valid for an affine, time-invariant closed loop (inventory plants, quadratic costs, no
    disturbance); anything else gives ``{"available": False}``.
    """
    import numpy as np
    from scipy.linalg import expm
    agents = scn.agents
    sizes = [a.n_state for a in agents]
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    nx = [a.plant.n_states for a in agents]
    dim = int(off[-1])

    def rhs(t: float, big: np.ndarray) -> np.ndarray:
        parts = [big[off[n]:off[n + 1]] for n in range(len(agents))]
        values = {a.id: (p[nx[n]], p[nx[n] + 1]) for n, (a, p) in enumerate(zip(agents, parts))}
        return np.concatenate([a.derivative(t, p, a.coupling(values)) for a, p in zip(agents, parts)])

    def outputs(big: np.ndarray) -> np.ndarray:
        return np.array([a.plant.output(big[off[n]:off[n] + nx[n]]) for n, a in enumerate(agents)])

    t_ref = 1.0
    b = rhs(t_ref, np.zeros(dim))
    cols = [rhs(t_ref, e) - b for e in np.eye(dim)]
    A = np.array(cols).T
    c0 = outputs(np.zeros(dim))
    C = np.array([outputs(e) - c0 for e in np.eye(dim)]).T
    z0 = np.concatenate([scn.initial[a.id] for a in agents])
    probe = np.random.default_rng(0).uniform(-3, 3, dim)
    if not (np.allclose(rhs(t_ref, probe), A @ probe + b, atol=1e-8)
            and np.allclose(rhs(t_ref + 7.3, probe), A @ probe + b, atol=1e-8)
            and np.allclose(outputs(probe), C @ probe + c0, atol=1e-10)):
        return {"available": False}
    M = np.zeros((dim + 1, dim + 1))
    M[:dim, :dim], M[:dim, dim] = A, b
    y_star = np.asarray(scn.optimum.y_star)
    coarse = 1.0
    phi = expm(M * coarse)
    z = np.append(z0, 1.0)
    last_bad, t, err = None, 0.0, math.inf
    states = [(0.0, z.copy())]
    while t < horizon - 1e-9:
        z = phi @ z
        t += coarse
        err = float(np.max(np.abs(C @ z[:dim] + c0 - y_star)))
        if err > tol:
            last_bad = t
        states.append((t, z.copy()))
    if err > tol:
        return {"available": True, "converged": False, "horizon_s": horizon, "error_at_horizon": err}
    if last_bad is None:
        return {"available": True, "converged": True, "t_converge_s": 0.0}
    # refine inside the last coarse interval that still had an error above tol
    t, z = next((tt, zz) for tt, zz in states if abs(tt - last_bad) < 1e-9)
    fine = expm(M * scn.dt)
    while True:
        z = fine @ z
        t += scn.dt
        if float(np.max(np.abs(C @ z[:dim] + c0 - y_star))) <= tol:
            break
    eig = np.linalg.eigvals(A)
    slow = max((float(v.real) for v in eig if v.real < -1e-9), default=0.0)
    return {"available": True, "converged": True, "t_converge_s": round(t, 6),
            "steps": int(round(t / scn.dt)), "slowest_decay_rate": -slow}


# ---------------------------------------------------------------------------
# 2./3. network runs through spawn

def run_network(scn, domains: Domains, label: str, per_process: int | None,
                timeout: float | None = None, attempts: int = 2) -> dict:
    """A lockstep run through :func:`spawn_network`; one retry if it fails (e.g. under load)."""
    errors = []
    for attempt in range(attempts):
        res = _run_network_once(scn, domains, label, per_process, timeout)
        if res["ok"]:
            break
        errors.append(res["error"])
        if attempt + 1 < attempts:
            _log(f"{label}: run failed ({res['error'].splitlines()[0]}); retrying once")
            time.sleep(2.0)
    res["attempts"] = attempt + 1
    if errors:
        res["failed_attempts"] = errors
    return res


def _run_network_once(scn, domains: Domains, label: str, per_process: int | None,
                      timeout: float | None) -> dict:
    from .spawn import SpawnPlan, choose_groups, spawn_network
    domain = domains.take()
    marker = str(scn.path)
    plan = SpawnPlan(scn, mode="lockstep", per_process=per_process, domain_id=domain, quiet=True,
                     timeout=timeout)
    k = choose_groups(len(scn.ids), per_process)
    res = {"label": label, "agents": len(scn.ids), "agents_per_process": k,
           "processes": math.ceil(len(scn.ids) / k), "steps_asked": scn.steps, "domain": domain,
           "loadavg_before": os.getloadavg()[0]}
    sampler = ProcSampler(marker)
    sampler.start()
    t0 = time.monotonic()
    summary = err = None
    try:
        summary = spawn_network(plan)
    except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
        err = f"{type(exc).__name__}: {exc}"
    finally:
        sampler.stop()
        _kill_leftovers(marker)
    res.update(ok=summary is not None, wall_s=time.monotonic() - t0)
    if summary is None:
        res["error"] = err or _failure_reason(sampler.record_dir())
        res["procs"] = sampler.report(None, len(scn.ids), None)
        return res
    steps_per_s = summary["steps_per_s"]
    run_s = summary["steps"] / steps_per_s if steps_per_s else None
    res.update(steps=summary["steps"], steps_per_s=steps_per_s, run_s=run_s,
               startup_and_teardown_s=summary["wall_s"] - (run_s or 0.0),
               agent_steps_per_s=steps_per_s * len(scn.ids), converged=summary["converged"],
               max_abs_error=summary["max_abs_error"], tolerance=scn.tolerance,
               rejected=summary["rejected"])
    res["procs"] = sampler.report(run_s, len(scn.ids), steps_per_s)
    run_dir = summary.get("_run_dir")
    if run_dir and Path(run_dir).name.startswith("passcoord-"):
        shutil.rmtree(run_dir, ignore_errors=True)
    return res


def _failure_reason(record_dir: str | None, with_logs: bool = True) -> str:
    """The first agent's failure from the facts spawn leaves behind (spawn is quiet)."""
    if not record_dir or not Path(record_dir).is_dir():
        return "spawn reported a failed run"
    reasons = []
    for path in sorted(Path(record_dir).glob("agent_*.json")):
        try:
            f = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if f.get("failure"):
            reasons.append(f"agent {f.get('agent')}: {f['failure']}")
    text = "; ".join(reasons[:2]) + (f" (+{len(reasons) - 2} more)" if len(reasons) > 2 else "")
    return (text or "spawn reported a failed run") + (f" [logs: {record_dir}]" if with_logs else "")


# ---------------------------------------------------------------------------
# agent processes started by the bench itself (spawn's command line, no monitor):
# the executor A/B and the --converge run

#: Runs the agent node with EventsExecutor in place of SingleThreadedExecutor, unchanged otherwise.
EVENTS_AGENT = ("import sys, passcoord_ros.agent_node as a\n"
                "from rclpy.experimental import EventsExecutor\n"
                "assert hasattr(a, 'SingleThreadedExecutor'), 'agent_node no longer names SingleThreadedExecutor'\n"
                "a.SingleThreadedExecutor = EventsExecutor\n"
                "sys.exit(a.main())")
#: Runs the agent node with scipy replaced by stubs that raise if called: what lazy scipy imports
#: would save (an inventory scenario without disturbance never calls scipy in the agent).
NOSCIPY_AGENT = ("import sys, types\n"
                 "def _unavailable(*a, **k):\n"
                 "    raise RuntimeError('scipy is stubbed out by passcoord bench (memory what-if)')\n"
                 "for name, attrs in (('scipy', ()), ('scipy.signal', ('place_poles',)),\n"
                 "                    ('scipy.optimize', ('brentq', 'minimize_scalar')),\n"
                 "                    ('scipy.special', ('expit',)), ('scipy.integrate', ('solve_ivp',))):\n"
                 "    m = types.ModuleType(name)\n"
                 "    for attr in attrs:\n"
                 "        setattr(m, attr, _unavailable)\n"
                 "    sys.modules[name] = m\n"
                 "import passcoord_ros.agent_node as a\n"
                 "sys.exit(a.main())")
#: Runs the agent node with a longer liveliness lease (a what-if for networks spawn cannot start).
LEASE_AGENT = ("import sys, passcoord_ros.qos as q\n"
               "q.LIVELINESS_LEASE_S = {lease}\n"
               "import passcoord_ros.agent_node as a\n"
               "sys.exit(a.main())")
WHATIF_LEASE_S = 5.0
#: Runs the agent node with nodes that have no parameter services and no rosout publisher (and,
#: by a --ros-args parameter, no type-description service): fewer DDS endpoints to discover.
LEAN_AGENT = ("import sys, rclpy.node\n"
              "_init = rclpy.node.Node.__init__\n"
              "def _lean(self, *a, **k):\n"
              "    k.setdefault('start_parameter_services', False)\n"
              "    k.setdefault('enable_rosout', False)\n"
              "    _init(self, *a, **k)\n"
              "rclpy.node.Node.__init__ = _lean\n"
              "import passcoord_ros.agent_node as a\n"
              "sys.exit(a.main())")
LEAN_ARGS = ["-p", "start_type_description_service:=false"]
AGENT_VARIANTS = {"single": None, "events": EVENTS_AGENT, "noscipy": NOSCIPY_AGENT,
                  "lease": LEASE_AGENT.format(lease=WHATIF_LEASE_S), "lean": LEAN_AGENT}
VARIANT_NAMES = {"single": "SingleThreaded", "events": "EventsExecutor", "noscipy": "Single, scipy stubbed",
                 "lease": f"Single, lease {WHATIF_LEASE_S:g} s", "lean": "Single, lean nodes"}


def launch_agents(scn, k: int, env: dict[str, str], record_dir: Path, executor: str = "single",
                  extra: list[str] | None = None) -> list[subprocess.Popen]:
    common = ["-p", f"scenario:={scn.path}", "-p", "mode:=lockstep", "-p", f"t_final:={float(scn.t_final)}",
              "-p", f"record_dir:={record_dir}"] + (extra or [])
    code = AGENT_VARIANTS[executor]
    head = [sys.executable, "-m", "passcoord_ros.agent_node"] if code is None else [sys.executable, "-c", code]
    if executor == "lean":
        common = common + LEAN_ARGS
    procs = []
    try:
        for n in range(0, len(scn.ids), k):
            ids = scn.ids[n:n + k]
            cmd = head + ["--ros-args", "-p", "agent_ids:=[" + ",".join(map(str, ids)) + "]"] + common
            with open(record_dir / f"agents_{ids[0]}.log", "wb") as log:
                procs.append(_popen(cmd, env, stdout=log, stderr=subprocess.STDOUT))
    except BaseException:
        _stop(procs)
        raise
    return procs


def run_executor_ab(scn, k: int, executor: str, domains: Domains, work: Path, timeout: float) -> dict:
    """The same lockstep network with the agent node's executor swapped; steps/s from the agents' facts."""
    domain = domains.take()
    rec = work / f"ab_{executor}_k{k}_{domain}"
    rec.mkdir(parents=True)
    env = _ros_env(domain, rec / "ros_log")
    sampler = ProcSampler(str(scn.path))
    res = {"executor": executor, "agents": len(scn.ids), "agents_per_process": k, "domain": domain,
           "steps_asked": scn.steps, "loadavg_before": os.getloadavg()[0]}
    t0 = time.monotonic()
    sampler.start()
    procs: list[subprocess.Popen] = []
    try:
        procs = launch_agents(scn, k, env, rec, executor)
        deadline = t0 + timeout
        while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
            time.sleep(0.05)
        rcs = [p.poll() for p in procs]
    finally:
        _stop(procs)
        sampler.stop()
        _kill_leftovers(str(scn.path))
    res["wall_s"] = time.monotonic() - t0
    facts = []
    for path in rec.glob("agent_*.json"):
        try:
            facts.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            pass
    ok = all(rc == 0 for rc in rcs) and len(facts) == len(scn.ids) and all(f.get("done") for f in facts)
    res["ok"] = ok
    if not ok:
        reasons = "; ".join(f"agent {f.get('agent')}: {f.get('failure')}" for f in facts if f.get("failure"))
        if not reasons:  # no facts: the process did not get that far; its log says why
            for log in sorted(rec.glob("agents_*.log")):
                tail = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()][-2:]
                if tail:
                    reasons = f"{log.name}: " + " | ".join(tail)
                    break
        res["error"] = f"exit codes {rcs}; {reasons}"[:400]
        res["procs"] = sampler.report(None, len(scn.ids), None)
        return res
    run_s = max(f["run_s"] for f in facts)
    steps = min(f["steps"] for f in facts)
    res.update(steps=steps, run_s=run_s, steps_per_s=steps / run_s, agent_steps_per_s=steps * len(scn.ids) / run_s,
               startup_and_teardown_s=res["wall_s"] - run_s, processes=len(procs))
    y_star = dict(zip(scn.ids, scn.optimum.y_star))
    errs = []
    for i in scn.ids:
        last = _last_line(rec / f"agent_{i}.csv")
        if last:
            errs.append(abs(float(last.split(",")[3]) - y_star[i]))
    if len(errs) == len(scn.ids):
        res.update(max_abs_error=float(max(errs)), converged=bool(max(errs) <= scn.tolerance),
                   tolerance=scn.tolerance)
    res["procs"] = sampler.report(run_s, len(scn.ids), res["steps_per_s"])
    shutil.rmtree(rec, ignore_errors=True)
    return res


def _last_line(path: Path) -> str | None:
    """The last complete line of a record (read from the end)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - 4096))
            lines = f.read().decode(errors="replace").split("\n")
    except OSError:
        return None
    complete = [ln for ln in lines[:-1] if ln and ln[0].isdigit()]
    return complete[-1] if complete else None


class ConvergenceWatch:
    """Reads the agents' CSV records as they grow; finds the step from which all stay within tol."""

    def __init__(self, record_dir: Path, y_star: dict[int, float], tol: float) -> None:
        self.dir, self.y_star, self.tol = record_dir, y_star, tol
        self.offset = {i: 0 for i in y_star}
        self.rest = {i: "" for i in y_star}
        self.last_step = {i: -1 for i in y_star}
        self.last_bad = {i: 0 for i in y_star}
        self.last_err = {i: math.inf for i in y_star}
        self.history: list[tuple[float, int]] = []

    def poll(self) -> None:
        for i in self.y_star:
            try:
                with open(self.dir / f"agent_{i}.csv", encoding="utf-8") as f:
                    f.seek(self.offset[i])
                    chunk = f.read()
                    self.offset[i] = f.tell()
            except OSError:
                continue
            lines = (self.rest[i] + chunk).split("\n")
            self.rest[i] = lines.pop()
            for line in lines:
                fields = line.split(",", 4)
                if not fields[0].isdigit():
                    continue
                step, err = int(fields[0]), abs(float(fields[3]) - self.y_star[i])
                self.last_step[i], self.last_err[i] = step, err
                if err > self.tol:
                    self.last_bad[i] = step + 1
        self.history.append((time.monotonic(), self.min_step()))

    def min_step(self) -> int:
        return min(self.last_step.values())

    def converged_step(self) -> int:
        return max(self.last_bad.values())

    def converged(self, hold: int) -> bool:
        return self.min_step() >= self.converged_step() + hold

    def time_of_step(self, step: int) -> float | None:
        """When every agent had reached ``step`` (interpolated between polls)."""
        prev = None
        for t, s in self.history:
            if s >= step:
                if prev is None or s == prev[1]:
                    return t
                return prev[0] + (t - prev[0]) * (step - prev[1]) / (s - prev[1])
            prev = (t, s)
        return None


def run_converge(scn, domains: Domains, work: Path, cap_s: float, variant: str = "single",
                 k: int | None = None) -> dict:
    """The largest network from start to convergence, stopped as soon as the records show it.

    Started by the bench with spawn's command line and grouping (spawn runs to the horizon and
    then merges every row in memory, which a long run cannot afford).
    """
    from .spawn import choose_groups
    domain = domains.take()
    rec = work / f"converge_n{len(scn.ids)}"
    rec.mkdir(parents=True, exist_ok=True)
    env = _ros_env(domain, rec / "ros_log")
    k = k or choose_groups(len(scn.ids), None)
    watch = ConvergenceWatch(rec, dict(zip(scn.ids, scn.optimum.y_star)), scn.tolerance)
    sampler = ProcSampler(str(scn.path))
    res = {"agents": len(scn.ids), "agents_per_process": k, "processes": math.ceil(len(scn.ids) / k),
           "variant": variant, "horizon_steps": scn.steps, "tolerance": scn.tolerance, "cap_s": cap_s, "domain": domain,
           "loadavg_before": os.getloadavg()[0]}
    _log(f"converge: {len(scn.ids)} agents in {res['processes']} processes ({VARIANT_NAMES[variant]}), up to {scn.steps} steps; stops "
         f"when within {scn.tolerance:g} for {CONVERGE_HOLD_STEPS} steps, or after {cap_s:g} s")
    t0 = time.monotonic()
    sampler.start()
    procs: list[subprocess.Popen] = []
    outcome = "running"
    try:
        procs = launch_agents(scn, k, env, rec, variant)
        last_print = t0
        while True:
            time.sleep(1.0)
            watch.poll()
            now = time.monotonic()
            rcs = [p.poll() for p in procs]
            if watch.converged(CONVERGE_HOLD_STEPS):
                outcome = "converged"
            elif any(rc not in (None, 0) for rc in rcs):
                outcome = "failed: " + _failure_reason(str(rec), with_logs=False)
            elif all(rc == 0 for rc in rcs):
                watch.poll()
                outcome = "converged" if watch.converged(0) else "horizon reached, not converged"
            elif now - t0 > cap_s:
                outcome = "cap reached, not converged"
            if outcome != "running":
                break
            if now - last_print > 30:
                last_print = now
                _log(f"converge: {now - t0:5.0f} s, step {watch.min_step()}, "
                     f"max |y - y*| = {max(watch.last_err.values()):.3g}")
    finally:
        _stop(procs)
        sampler.stop()
        _kill_leftovers(str(scn.path))
    wall = time.monotonic() - t0
    err = max(watch.last_err.values())
    res.update(outcome=outcome, wall_s=wall, steps_reached=max(0, watch.min_step()),
               max_abs_error=err if math.isfinite(err) else None, converged=outcome == "converged")
    started = next((t for t, s in watch.history if s >= 1), None)
    if started is not None and watch.history[-1][0] > started:
        res["startup_s"] = started - t0
        res["steps_per_s"] = watch.min_step() / (watch.history[-1][0] - started)
    if res["converged"]:
        step = watch.converged_step()
        t_conv = watch.time_of_step(step)
        res.update(converge_step=step, converge_t_s=step * scn.dt,
                   wall_to_converge_s=(t_conv - t0) if t_conv else wall)
    res["procs"] = sampler.report(None, len(scn.ids), res.get("steps_per_s"))
    shutil.rmtree(rec, ignore_errors=True)
    return res


# ---------------------------------------------------------------------------
# where an agent process's memory goes

FOOTPRINT_CODE = r"""
import json, sys
def rss():
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024
out = [('python', rss())]
import rclpy
from std_msgs.msg import Float64MultiArray
out.append(('+ rclpy, std_msgs', rss()))
rclpy.init()
from rclpy.node import Node
node = Node('bench_footprint')
node.create_publisher(Float64MultiArray, 'x', 8)
out.append(('+ rclpy.init, 1 node (DDS participant)', rss()))
import numpy
out.append(('+ numpy', rss()))
import scipy.optimize, scipy.signal, scipy.special
out.append(('+ scipy.optimize/signal/special', rss()))
import passcoord_ros.agent_node
out.append(('+ passcoord_ros.agent_node (rest)', rss()))
out.append(('modules loaded', len(sys.modules)))
out.append(('scipy submodules', len([m for m in sys.modules if m.startswith('scipy')])))
node.destroy_node()
rclpy.shutdown()
print(json.dumps(out))
"""


def import_footprint(domains: Domains, work: Path) -> list | None:
    """RSS of a fresh process after each layer the agent node imports (MB, cumulative)."""
    env = _ros_env(domains.take(), work / "ros_log")
    proc = _popen([sys.executable, "-c", FOOTPRINT_CODE], env, stdout=subprocess.PIPE)
    try:
        out, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        _stop([proc])
        return None
    try:
        return json.loads(out.decode().strip().splitlines()[-1])
    except (ValueError, IndexError):
        return None


# ---------------------------------------------------------------------------
# hot path of one agent step, in-process

def hot_path_costs(scn, repeats: int = 3000) -> dict:
    """Microseconds per call of what the agent node does per step (no ROS traffic)."""
    from .core.record import agent_row
    from .messages import decode_coupling, encode_coupling, encode_telemetry
    a = scn.agents[1] if len(scn.agents) > 1 else scn.agents[0]
    s = scn.initial[a.id].copy()
    values = {j: (0.5, 0.25) for j, _ in a.neighbours}
    msg = encode_coupling(2, 123, 7, 0.07, 0.5, 0.25)

    def timeit(fn, batches: int = 5) -> float:
        """Best of ``batches`` (a preempted batch on a busy machine says nothing about the code)."""
        fn()
        n = max(1, repeats // batches)
        best = math.inf
        for _ in range(batches):
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best = min(best, (time.perf_counter() - t0) / n)
        return 1e6 * best

    c = a.coupling(values)
    return {
        "model.step (RK4)": timeit(lambda: a.step(0.07, s, scn.dt, c)),
        "model.coupling": timeit(lambda: a.coupling(values)),
        "encode_coupling": timeit(lambda: encode_coupling(2, 123, 7, 0.07, 0.5, 0.25)),
        "decode_coupling": timeit(lambda: decode_coupling(msg, 2)),
        "agent_row (CSV record)": timeit(lambda: agent_row(a, 7, 0.07, s)),
        "telemetry (model + encode)": timeit(lambda: (a.telemetry(0.07, s), encode_telemetry(tuple(
            float(v) for v in range(12))))),
    }


# ---------------------------------------------------------------------------
# machine

def machine_info() -> dict:
    from importlib import metadata
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for dist in ("rclpy", "ros-jazzy-rclpy", "ros-rclpy", "ros-fastrtps", "ros-rmw-fastrtps-cpp"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = os.cpu_count()
    mem_mb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_mb = int(line.split()[1]) // 1024
    except OSError:
        pass
    return {"nproc": affinity, "cpu_count": os.cpu_count(), "cpu_model": model, "mem_total_mb": mem_mb,
            "python": platform.python_version(), "kernel": platform.release(),
            "rclpy": versions.get("rclpy") or versions.get("ros-jazzy-rclpy") or versions.get("ros-rclpy"),
            "versions": versions, "rmw": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp (default)"),
            "loadavg_at_start": list(os.getloadavg())}


# ---------------------------------------------------------------------------
# the run

def _project(r: dict, ref: dict) -> None:
    """Wall time the run's configuration would need to converge: start+stop + reference steps / rate."""
    if r.get("ok") and ref.get("converged") and ref.get("steps") and r.get("steps_per_s"):
        r["projected_wall_to_converge_s"] = r.get("startup_and_teardown_s", 0.0) + ref["steps"] / r["steps_per_s"]


def _scale_steps(n: int, steps: int, prev: dict | None) -> int:
    """``steps``, or fewer when the previous size's throughput says it would not fit the budget."""
    if not prev or not prev.get("ok") or not prev.get("agent_steps_per_s"):
        return steps
    predicted = 0.8 * prev["agent_steps_per_s"] / n
    fit = int(SCALE_BUDGET_S * predicted) // 100 * 100
    return max(MIN_STEPS, min(steps, fit))


def _timeout_for(steps: int, n: int, prev: dict | None) -> float:
    if prev and prev.get("ok") and prev.get("agent_steps_per_s"):
        predicted = prev["agent_steps_per_s"] / n
        return 90.0 + 4.0 * steps / predicted
    return 120.0 + 0.05 * steps * max(1.0, n / 4)


def run_bench(args) -> int:
    sizes = [int(v) for v in str(args.sizes).split(",") if v.strip()]
    if not sizes or any(n < 2 for n in sizes):
        from .cli import UsageError
        raise UsageError(f"--sizes: need agent counts >= 2 (got {args.sizes!r})")
    steps = int(args.steps)
    converge = bool(getattr(args, "converge", False))
    cap = float(getattr(args, "converge_cap", None) or TARGET_CONVERGE_WALL_S * 1.1)
    json_out = getattr(args, "json_out", None) or "bench.json"
    import rclpy  # noqa: F401 - fail early and clearly without ROS
    from .core.scenario import load_scenario
    from .spawn import choose_groups

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    work = Path(tempfile.mkdtemp(prefix="passcoord-bench-"))
    marker = str(work)
    domains = Domains()
    t_start = time.monotonic()
    out: dict = {"machine": machine_info(), "args": {"sizes": sizes, "steps": steps, "converge": converge},
                 "targets": {"lockstep_steps_per_round_trip": TARGET_RATIO,
                             "rss_per_process_mb": TARGET_RSS_PER_PROCESS_MB,
                             "extra_mb_per_grouped_agent": TARGET_EXTRA_PER_AGENT_MB,
                             "converge_wall_s": TARGET_CONVERGE_WALL_S}}
    m = out["machine"]
    _log(f"{m['nproc']} cores, {m['cpu_model']}, Python {m['python']}, rclpy {m['rclpy']}, "
         f"load {m['loadavg_at_start'][0]:.2f}; work dir {work}")
    failed = False
    try:
        # 1. ping-pong
        pp: dict[str, list[dict]] = {"single": [], "events": []}
        for rep in range(PINGPONG_REPEATS):
            for kind in ("single", "events"):
                if rep and pp[kind] and not pp[kind][-1]["ok"]:
                    continue
                r = run_pingpong(kind, domains, work, marker)
                pp[kind].append(r)
                _log(f"ping-pong {kind:6s} #{rep + 1}: " + (
                    f"{r['round_trips_per_s']:.0f} round trips/s, median RTT {r['rtt_us_median']:.0f} us"
                    if r["ok"] else "FAILED: " + r["error"]))
        best = {}
        for kind, runs in pp.items():
            ok = [r for r in runs if r["ok"]]
            best[kind] = max(ok, key=lambda r: r["round_trips_per_s"]) if ok else None
        out["pingpong"] = {"runs": pp, "best": best}
        if best["single"] is None:
            failed = True
        if best["single"] and best["events"]:
            faster = max(("single", "events"), key=lambda k: best[k]["round_trips_per_s"])
            out["pingpong"]["faster"] = faster
            out["pingpong"]["events_over_single"] = (best["events"]["round_trips_per_s"]
                                                     / best["single"]["round_trips_per_s"])
        rt_single = best["single"]["round_trips_per_s"] if best["single"] else None

        # 2. the paper's 4-agent network, lockstep, 1, 2 and 4 agents per process
        inv = _find_inventory()
        lock = []
        for kk in (1, 2, 4):
            path = copy_scenario(inv, work / f"lockstep_k{kk}")
            scn = load_scenario(path)
            scn = scn.with_t_final(round(steps * scn.dt, 9))
            _log(f"lockstep: {scn.name}, {len(scn.ids)} agents, {kk} per process, {scn.steps} steps ...")
            r = run_network(scn, domains, f"inventory K={kk}", kk, timeout=120.0 + 0.05 * steps)
            if r["ok"] and rt_single:
                r["steps_per_round_trip"] = r["steps_per_s"] / rt_single
                if best["events"]:
                    r["steps_per_events_round_trip"] = r["steps_per_s"] / best["events"]["round_trips_per_s"]
            failed |= not r["ok"]
            lock.append(r)
            _log(f"lockstep K={kk}: " + (f"{r['steps_per_s']:.0f} steps/s, wall {r['wall_s']:.1f} s, rss "
                                        f"{r['procs']['agent']['rss_peak_mb_mean']:.1f} MB/process"
                                        if r["ok"] else "FAILED: " + r["error"]))
        out["lockstep"] = lock

        # the agent node's executor, decided by measurement: the same network, swapped executor
        ab = []
        path = copy_scenario(inv, work / "executor_ab")
        scn = load_scenario(path)
        scn = scn.with_t_final(round(steps * scn.dt, 9))
        plan = [(1, "single"), (1, "events"), (1, "single"), (1, "events"), (4, "single"), (4, "events"),
                (1, "noscipy")]
        for kk, kind in plan:
            r = run_executor_ab(scn, kk, kind, domains, work, timeout=120.0 + 0.05 * steps)
            ab.append(r)
            _log(f"agent node, K={kk}, {VARIANT_NAMES[kind]}: " + (
                f"{r['steps_per_s']:.0f} steps/s, {_f(r['procs']['agent'].get('cpu_us_per_agent_step'), '.0f')} "
                f"CPU us/agent-step, {r['procs']['agent']['rss_peak_mb_mean']:.1f} MB/process"
                if r["ok"] else "FAILED: " + r["error"]))
        best = {}
        for kk, kind in dict.fromkeys(plan):
            ok = [r for r in ab if r["executor"] == kind and r["agents_per_process"] == kk and r["ok"]]
            if ok:
                b = max(ok, key=lambda r: r["steps_per_s"])
                if rt_single:
                    b["steps_per_round_trip"] = b["steps_per_s"] / rt_single
                best[f"{kind}/k{kk}"] = b
        out["executor_ab"] = {"runs": ab, "best": best}
        for kk in (1, 4):
            e, s1 = best.get(f"events/k{kk}"), best.get(f"single/k{kk}")
            if e and s1:
                out["executor_ab"][f"events_over_single_k{kk}"] = e["steps_per_s"] / s1["steps_per_s"]
        out["import_footprint_mb"] = import_footprint(domains, work)
        out["hot_path_us"] = hot_path_costs(load_scenario(copy_scenario(inv, work / "hot_path")))

        # 3. scale
        scale = []
        prev = None
        cores = out["machine"]["nproc"] or 1
        for n in sizes:
            path = scale_scenario(n, seed=n, path=work / f"scale_n{n}" / f"bench_n{n}.yaml")
            scn0 = load_scenario(path)
            ref = reference_convergence(scn0, scn0.tolerance, scn0.t_final)
            st = _scale_steps(n, steps, prev)
            scn = scn0.with_t_final(round(st * scn0.dt, 9))
            common = dict(edges=len(scn.graph.edges), algebraic_connectivity=scn.graph.algebraic_connectivity(),
                          steps_used=st, steps_reduced=st < steps, reference=ref, seed=n)
            _log(f"scale: N={n}, {len(scn.graph.edges)} edges, {st} steps, spawn's grouping ...")
            procs = math.ceil(n / choose_groups(n, None))
            r = run_network(scn, domains, f"N={n}", None, timeout=_timeout_for(st, n, prev),
                            attempts=2 if procs <= 16 else 1)
            r.update(common, config="spawn")
            _project(r, ref)
            failed |= not r["ok"]
            scale.append(r)
            if r["ok"]:
                prev = r
            _log(f"scale N={n}: " + (f"{r['steps_per_s']:.1f} steps/s ({r['agent_steps_per_s']:.0f} agent-steps/s), "
                                     f"{r['processes']} processes x {r['agents_per_process']}, wall {r['wall_s']:.1f} s"
                                     if r["ok"] else "FAILED: " + r["error"]))
            if n >= 4 * cores:
                # info: the same network in 2 processes per core, EventsExecutor (and, when spawn's
                # grouping did not start, SingleThreadedExecutor through spawn with that grouping)
                kk = math.ceil(n / (2 * cores))
                extra = [("events", kk)] + ([("spawn", kk)] if not r["ok"] and kk != r["agents_per_process"] else [])
                for how, kk in extra:
                    _log(f"scale: N={n} with {kk} agents per process, "
                         f"{'EventsExecutor' if how == 'events' else 'spawn'} (info) ...")
                    if how == "events":
                        x = run_executor_ab(scn, kk, "events", domains, work, timeout=_timeout_for(st, n, prev))
                        x.update(label=f"N={n}", processes=math.ceil(n / kk))
                    else:
                        x = run_network(scn, domains, f"N={n}", kk, timeout=_timeout_for(st, n, prev), attempts=1)
                    x.update(common, config=how, extra=True)
                    _project(x, ref)
                    scale.append(x)
                    _log(f"scale N={n}, K={kk}, {how}: " + (f"{x['steps_per_s']:.1f} steps/s" if x["ok"] else
                                                             "FAILED: " + x["error"]))
        out["scale"] = scale

        if converge:
            n = max(sizes)
            scn = load_scenario(work / f"scale_n{n}" / f"bench_n{n}.yaml")
            how = getattr(args, "converge_with", None) or "spawn"
            if how == "events":
                r = run_converge(scn, domains, work, cap, "events", math.ceil(n / (2 * cores)))
            else:
                r = run_converge(scn, domains, work, cap)
            ref = next((s["reference"] for s in scale if s["agents"] == n), None)
            r["reference"] = ref
            out["converge"] = r
            _log(f"converge N={n}: {r['outcome']}, wall {r['wall_s']:.0f} s")
    except KeyboardInterrupt:
        _log("interrupted")
        failed = True
        out["interrupted"] = True
    finally:
        left = _kill_leftovers(marker)
        shutil.rmtree(work, ignore_errors=True)
        out["leftover_processes_killed"] = left
    out["bench_wall_s"] = time.monotonic() - t_start
    out["verdict"] = _verdict(out)
    print(format_table(out))
    Path(json_out).write_text(json.dumps(out, indent=2, default=float) + "\n", encoding="utf-8")
    _log(f"JSON written to {json_out}; total {out['bench_wall_s']:.0f} s")
    if failed:
        return 3
    return 0 if all(v["ok"] for v in out["verdict"] if v["ok"] is not None) else 1


# ---------------------------------------------------------------------------
# report

def _memory(out: dict) -> dict:
    lock = {r["label"]: r for r in out.get("lockstep", []) if r.get("ok") or r.get("procs")}
    def rss(label: str) -> float | None:
        r = lock.get(f"inventory K={label}")
        a = r and r.get("procs", {}).get("agent")
        return a["rss_peak_mb_mean"] if a else None
    k1, k2, k4 = rss("1"), rss("2"), rss("4")
    mem = {"rss_mb_k1": k1, "rss_mb_k2": k2, "rss_mb_k4": k4}
    lean = ((out.get("executor_ab") or {}).get("best") or {}).get("noscipy/k1")
    if lean and lean["procs"].get("agent"):
        mem["rss_mb_k1_scipy_stubbed"] = lean["procs"]["agent"]["rss_peak_mb_mean"]
    if k1 and k4:
        mem["extra_mb_per_agent_k4"] = (k4 - k1) / 3
    if k1 and k2:
        mem["extra_mb_per_agent_k2"] = k2 - k1
    return mem


def _verdict(out: dict) -> list[dict]:
    v = []
    lock = [r for r in out.get("lockstep", []) if r.get("ok")]
    for r in lock:
        if "steps_per_round_trip" in r:
            v.append({"figure": f"lockstep {r['label']} steps/s / round trips/s",
                      "value": r["steps_per_round_trip"], "target": f">= {TARGET_RATIO:g}",
                      "ok": r["steps_per_round_trip"] >= TARGET_RATIO})
    mem = _memory(out)
    out["memory"] = mem
    if mem.get("rss_mb_k1"):
        v.append({"figure": "RSS per process, 1 agent/process (MB)", "value": mem["rss_mb_k1"],
                  "target": f"< {TARGET_RSS_PER_PROCESS_MB:g}", "ok": mem["rss_mb_k1"] < TARGET_RSS_PER_PROCESS_MB})
    if mem.get("extra_mb_per_agent_k4") is not None:
        x = mem["extra_mb_per_agent_k4"]
        v.append({"figure": "extra RSS per grouped agent, K=4 vs K=1 (MB)", "value": x,
                  "target": f"< {TARGET_EXTRA_PER_AGENT_MB:g}", "ok": x < TARGET_EXTRA_PER_AGENT_MB})
    c = out.get("converge")
    if c:
        w = c.get("wall_to_converge_s")
        v.append({"figure": f"N={c['agents']} wall to converge ({c['tolerance']:g}) (s)",
                  "value": w if w is not None else c["wall_s"], "target": f"< {TARGET_CONVERGE_WALL_S:g}",
                  "ok": bool(c.get("converged") and w is not None and w < TARGET_CONVERGE_WALL_S)})
    scale = out.get("scale", [])
    if scale:
        n = max(r["agents"] for r in scale)
        main = next((r for r in scale if r["agents"] == n and not r.get("extra")), None)
        if main is not None:
            v.append({"figure": f"N={n} run with spawn's grouping ({main['processes']} processes) completed",
                      "value": float(bool(main["ok"])), "target": "1", "ok": bool(main["ok"])})
        proj = [r for r in scale if r["agents"] == n and r.get("projected_wall_to_converge_s")]
        if proj and not c:
            r = min(proj, key=lambda r: r["projected_wall_to_converge_s"])
            how = "spawn" if not r.get("extra") else f"K={r['agents_per_process']} {r.get('config')}"
            v.append({"figure": f"N={n} projected wall to converge, best run ({how}) (s)",
                      "value": r["projected_wall_to_converge_s"], "target": f"< {TARGET_CONVERGE_WALL_S:g}",
                      "ok": r["projected_wall_to_converge_s"] < TARGET_CONVERGE_WALL_S})
    return v


def _f(v, fmt: str = ".1f", none: str = "-") -> str:
    if v is None:
        return none
    return format(v, fmt)


def _ok(flag) -> str:
    return {True: "ok", False: "MISSED", None: "(info)"}[flag]


def format_table(out: dict) -> str:
    m = out["machine"]
    lines = ["", "passcoord bench", "=" * 15,
             f"machine: {m['nproc']} cores ({m['cpu_model']}), {m['mem_total_mb']} MB RAM, Python {m['python']}, "
             f"rclpy {m['rclpy']}, {m['rmw']}, load at start {m['loadavg_at_start'][0]:.2f}", ""]
    pp = out.get("pingpong")
    if pp:
        lines.append("1. raw rclpy ping-pong (2 processes, Float64MultiArray x6, coupling_qos(8), spin_once loop), "
                     f"{PINGPONG_ROUND_TRIPS} round trips after {PINGPONG_WARMUP} warm-up, best of "
                     f"{PINGPONG_REPEATS}")
        lines.append(f"   {'executor':30s} {'round trips/s':>14s} {'median RTT us':>14s} {'p99 RTT us':>11s} "
                     f"{'ping CPU us/RT':>15s} {'publish() us':>13s}")
        names = {"single": "SingleThreadedExecutor", "events": "EventsExecutor (experimental)"}
        for kind in ("single", "events"):
            b = pp["best"].get(kind)
            if b:
                all_runs = ", ".join(f"{r['round_trips_per_s']:.0f}" for r in pp["runs"][kind] if r["ok"])
                lines.append(f"   {names[kind]:30s} {b['round_trips_per_s']:14.0f} {b['rtt_us_median']:14.0f} "
                             f"{b['rtt_us_p99']:11.0f} {b['ping_cpu_us_per_round_trip']:15.0f} "
                             f"{_f(b.get('publish_us_mean'), '.0f'):>13s}   (runs: {all_runs})")
            else:
                err = next((r.get("error") for r in pp["runs"][kind]), "not run")
                lines.append(f"   {names[kind]:30s} FAILED: {err}")
        if pp.get("faster"):
            lines.append(f"   faster: {names[pp['faster']]} (EventsExecutor / Single = "
                         f"{pp['events_over_single']:.2f}x)")
        lines.append("")
    lock = out.get("lockstep")
    if lock:
        lines.append("2. paper's inventory network (4 agents, Fig. 1 graph), lockstep, "
                     f"{out['args']['steps']} steps")
        lines.append(f"   {'run':24s} {'procs':>5s} {'steps/s':>8s} {'/RT/s':>6s} {'target':>7s} {'':7s}"
                     f"{'wall s':>7s} {'RSS MB/proc':>12s} {'CPU cores':>10s} {'CPU us/agent-step':>18s}")
        for r in lock:
            if not r["ok"]:
                lines.append(f"   {r['label']:24s} FAILED: {r.get('error')}")
                continue
            a = r["procs"].get("agent", {})
            ratio = r.get("steps_per_round_trip")
            lines.append(f"   {r['label']:24s} {r['processes']:5d} {r['steps_per_s']:8.0f} {_f(ratio, '.2f'):>6s} "
                         f"{'>= 1':>7s} {_ok(ratio >= TARGET_RATIO if ratio else None):7s}{r['wall_s']:7.1f} "
                         f"{_f(a.get('rss_peak_mb_mean')):>12s} {_f(a.get('cpu_cores_steady'), '.2f'):>10s} "
                         f"{_f(a.get('cpu_us_per_agent_step'), '.0f'):>18s}")
        ab = out.get("executor_ab") or {}
        if ab.get("runs"):
            lines.append("   agent node variants, started by the bench with spawn's command line (no monitor), "
                         "best of the runs:")
            seen = []
            for r in ab["runs"]:
                key = f"{r['executor']}/k{r['agents_per_process']}"
                if key in seen:
                    continue
                seen.append(key)
                label = f"K={r['agents_per_process']} {VARIANT_NAMES[r['executor']]}"
                b = ab["best"].get(key)
                if not b:
                    lines.append(f"   {label:24s} FAILED: {r.get('error')}")
                    continue
                a = b["procs"].get("agent", {})
                ratio = b.get("steps_per_round_trip")
                runs = ", ".join(f"{x['steps_per_s']:.0f}" for x in ab["runs"] if x["ok"] and
                                 f"{x['executor']}/k{x['agents_per_process']}" == key)
                lines.append(f"   {label:24s} {math.ceil(b['agents'] / b['agents_per_process']):5d} "
                             f"{b['steps_per_s']:8.0f} {_f(ratio, '.2f'):>6s} {'>= 1':>7s} "
                             f"{_ok(ratio >= TARGET_RATIO if ratio else None):7s}{b['wall_s']:7.1f} "
                             f"{_f(a.get('rss_peak_mb_mean')):>12s} {_f(a.get('cpu_cores_steady'), '.2f'):>10s} "
                             f"{_f(a.get('cpu_us_per_agent_step'), '.0f'):>18s}   (runs: {runs})")
            for kk in (1, 4):
                x = ab.get(f"events_over_single_k{kk}")
                if x:
                    lines.append(f"   -> K={kk}: EventsExecutor / SingleThreadedExecutor = {x:.2f}x steps/s")
            lines.append("   (/RT/s: steps/s divided by the SingleThreadedExecutor ping-pong round trips/s)")
        mon = next((r["procs"].get("monitor") for r in lock if r.get("ok") and r["procs"].get("monitor")), None)
        if mon:
            lines.append(f"   (monitor process: {mon['rss_peak_mb_mean']:.1f} MB RSS, "
                         f"{_f(mon.get('cpu_cores_steady'), '.2f')} cores while stepping)")
        lines.append("")
    scale = out.get("scale")
    if scale:
        lines.append("3. scale: random connected graph (tree + N/2 chords), lockstep; first row per N: spawn's grouping "
                     "and the shipped agent node")
        lines.append(f"   {'N':>4s} {'edges':>5s} {'run':22s} {'K':>3s} {'procs':>5s} {'steps':>6s} {'steps/s':>8s} "
                     f"{'agent-steps/s':>13s} {'wall s':>7s} {'start+stop':>10s} {'err at end':>10s} "
                     f"{'RSS MB/proc':>11s} {'MB/agent':>8s} {'CPU us/ag-step':>14s} {'ref t_conv s':>12s} "
                     f"{'proj. wall s':>12s}")
        for r in scale:
            cfg = {"spawn": "spawn, Single", "events": "bench, EventsExecutor"}.get(r.get("config"), "?")
            cfg = ("+" if r.get("extra") else " ") + cfg
            k = r.get("agents_per_process", 0)
            procs = r.get("processes") or (math.ceil(r["agents"] / k) if k else 0)
            if not r["ok"]:
                err = (r.get("error") or "").replace("\n", " ")
                lines.append(f"   {r['agents']:4d} {r.get('edges', 0):5d} {cfg:22s} {k:3d} {procs:5d} FAILED "
                             f"after {r['wall_s']:.0f} s: {err[:150]}")
                continue
            a = r["procs"].get("agent", {})
            ref = r.get("reference") or {}
            tconv = ref.get("t_converge_s") if ref.get("converged") else None
            mb_agent = a["pss_peak_mb_total"] / r["agents"] if a.get("pss_peak_mb_total") else None
            lines.append(f"   {r['agents']:4d} {r['edges']:5d} {cfg:22s} {k:3d} {procs:5d} "
                         f"{r['steps']:6d}{'*' if r.get('steps_reduced') else ' '}{r['steps_per_s']:7.1f} "
                         f"{r['agent_steps_per_s']:13.0f} {r['wall_s']:7.1f} {r['startup_and_teardown_s']:10.1f} "
                         f"{_f(r.get('max_abs_error'), '10.2e'):>10s} {_f(a.get('rss_peak_mb_mean')):>11s} "
                         f"{_f(mb_agent):>8s} {_f(a.get('cpu_us_per_agent_step'), '.0f'):>14s} "
                         f"{_f(tconv, '.1f'):>12s} {_f(r.get('projected_wall_to_converge_s'), '.0f'):>12s}")
        if any(r.get("extra") for r in scale):
            lines.append("   + info, not spawn's grouping: 2 processes per core; 'bench, EventsExecutor' = the agent "
                         "node with EventsExecutor, started by the bench (no monitor)")
        if any(r.get("steps_reduced") for r in scale if r.get("ok")):
            lines.append(f"   * fewer steps than --steps so the run fits about {SCALE_BUDGET_S:g} s of stepping")
        lines.append("   MB/agent: total PSS (shared pages split) / N.  ref t_conv: simulated time the continuous "
                     f"closed loop needs to stay within {SCALE_TOLERANCE:g} (matrix exponential);")
        lines.append("   proj. wall: start+stop + ref steps / measured steps/s (what a run to convergence would take).")
        lines.append("")
    c = out.get("converge")
    if c:
        lines.append(f"   --converge N={c['agents']} ({c['processes']} processes x {c['agents_per_process']}, "
                     f"{VARIANT_NAMES[c['variant']]}): {c['outcome']} after {c['wall_s']:.0f} s wall, "
                     f"step {max(0, c['steps_reached'])}, max |y - y*| {_f(c['max_abs_error'], '.2e')}, "
                     f"{_f(c.get('steps_per_s'), '.1f')} steps/s" +
                     (f"; converged at step {c['converge_step']} (t = {c['converge_t_s']:g} s) after "
                      f"{c['wall_to_converge_s']:.0f} s wall" if c.get("converged") else ""))
        lines.append("")
    mem = out.get("memory", {})
    if mem:
        lines.append("4. memory (peak RSS, VmHWM) of the agent processes")
        lines.append(f"   1 agent/process: {_f(mem.get('rss_mb_k1'))} MB  (target < {TARGET_RSS_PER_PROCESS_MB:g}: "
                     f"{_ok(mem['rss_mb_k1'] < TARGET_RSS_PER_PROCESS_MB if mem.get('rss_mb_k1') else None)})")
        lines.append(f"   2 agents/process: {_f(mem.get('rss_mb_k2'))} MB, 4 agents/process: "
                     f"{_f(mem.get('rss_mb_k4'))} MB")
        x = mem.get("extra_mb_per_agent_k4")
        lines.append(f"   extra per grouped agent: {_f(x, '.2f')} MB (K=4 vs K=1), "
                     f"{_f(mem.get('extra_mb_per_agent_k2'), '.2f')} MB (K=2 vs K=1)  (target < "
                     f"{TARGET_EXTRA_PER_AGENT_MB:g}: {_ok(x < TARGET_EXTRA_PER_AGENT_MB if x is not None else None)})")
        lean = ((out.get("executor_ab") or {}).get("best") or {}).get("noscipy/k1")
        if lean and lean["procs"].get("agent"):
            lines.append(f"   agent node with scipy stubbed out (what lazy scipy imports would give): "
                         f"{lean['procs']['agent']['rss_peak_mb_mean']:.1f} MB per process")
        pp_rss = [r.get("rss_peak_mb_mean") for r in (out.get("pingpong") or {}).get("best", {}).values()
                  if r and r.get("rss_peak_mb_mean")]
        if pp_rss:
            lines.append(f"   raw rclpy ping-pong process (same message and QoS, no numpy/scipy): "
                         f"{min(pp_rss):.1f} MB peak RSS")
    fp = out.get("import_footprint_mb")
    if fp:
        lines.append("   where an agent process's RSS goes (a fresh process, VmRSS after each layer, MB):")
        prev = None
        for k, v in fp:
            if "modules" in k:
                lines.append(f"     {k:42s} {v:7d}")
            else:
                lines.append(f"     {k:42s} {v:7.1f}" + (f"   (+{v - prev:.1f})" if prev is not None else ""))
                prev = v
    if mem or fp:
        lines.append("")
    hp = out.get("hot_path_us")
    if hp:
        lines.append("5. hot path of one agent step, in-process, no ROS traffic (us per call, best of 5 batches):")
        lines.append("   " + ", ".join(f"{k} {v:.1f}" for k, v in hp.items()))
        lines.append("")
    lines.append("verdict")
    for v in out.get("verdict", []):
        lines.append(f"   {v['figure']:60s} {v['value']:10.2f}  target {v['target']:8s} {_ok(v['ok'])}")
    lines.append(f"bench wall time {out.get('bench_wall_s', 0):.0f} s; leftover processes killed: "
                 f"{len(out.get('leftover_processes_killed', []))}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# command line

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="passcoord bench", description="benchmark the network against raw rclpy")
    p.add_argument("--sizes", default="4,16,64,128", help="agent counts (default 4,16,64,128)")
    p.add_argument("--steps", type=int, default=2000, help="lockstep steps per run (default 2000)")
    p.add_argument("--json-out", metavar="FILE", default="bench.json")
    p.add_argument("--converge", action="store_true",
                   help="also run the largest N until it converges (tolerance 1e-3)")
    p.add_argument("--converge-with", choices=("spawn", "events"), default="spawn",
                   help="--converge run: spawn's grouping and the shipped agent node (default), or 2 processes "
                        "per core with the agent node on EventsExecutor")
    p.add_argument("--converge-cap", type=float, default=None, metavar="S",
                   help=f"wall-clock cap of the --converge run (default {TARGET_CONVERGE_WALL_S * 1.1:g} s)")
    return p


def _pingpong_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="passcoord_ros.bench pingpong")
    p.add_argument("--role", choices=("ping", "echo"), required=True)
    p.add_argument("--executor", choices=("single", "events"), default="single")
    p.add_argument("--count", type=int, default=PINGPONG_ROUND_TRIPS)
    p.add_argument("--warmup", type=int, default=PINGPONG_WARMUP)
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--tag", default="", help="marker in the command line (for the leftover check)")
    a = p.parse_args(argv)
    return _pingpong_child(a.role, a.executor, a.count, a.warmup, a.timeout)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] in (["pingpong"], ["pingpong-echo"]):
        rest = argv[1:] if argv[0] == "pingpong" else ["--role", "echo"] + argv[1:]
        return _pingpong_main(rest)
    args = build_parser().parse_args(argv)
    try:
        return run_bench(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
