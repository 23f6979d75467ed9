"""``passcoord bench``: the ROS 2 network against raw rclpy, on this machine, in one run.

1. the floor: the raw rclpy exchange of a lockstep run (4 processes, Fig. 1 graph,
   7 doubles per round, coupling QoS, own wait set, unsigned) against the network through
   spawn (signed, its default), and the same network ``--insecure``, in interleaved pairs:
   network / floor and signed / insecure per pair and their medians (:mod:`.floor`, :mod:`.pairs`);
2. (secondary) raw rclpy ping-pong between two processes (:mod:`.pingpong`);
3. the paper's 4-agent network in lockstep, 1, 2 and 4 agents per process, with
   the agent node's default (``-p executor:=waitset``) and ``events``, ``single``;
4. N agents (default 4, 16, 64, 128) on random connected graphs with spawn's
   grouping and others; the largest N then runs to convergence (:mod:`.network`);
5. realtime: 4 agents at 100 Hz to 2 kHz, max age, convergence, step period
   jitter (:mod:`.realtime`);
6. peak memory and CPU of every agent process, sampled from ``/proc``
   (:mod:`.procs`); where an agent process's memory goes and the per-step
   hot path (:mod:`.footprint`);
8. large (``--large N``, default 1024, the scenario limit; 0 skips it): N agents on a
   random connected graph (average degree about 10) through spawn in its default grouping
   to t = 45 s, where it converges (or ``--large-steps``): start-up, stepping and teardown,
   peak memory, steps/s and convergence, against ``simulate`` of the same scenario.

Prints a table on stdout (:mod:`.report`), progress on stderr, and writes
everything as JSON. ``python -m passcoord_ros.bench`` and ``scripts/bench.py``
are ``passcoord bench``.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from ..core.errors import UsageError

__all__ = ["DEFAULT_JSON", "DEFAULT_PAIRS", "DEFAULT_SIZES", "DEFAULT_STEPS", "run_bench"]

DEFAULT_SIZES = "4,16,64,128"
DEFAULT_STEPS = 2000
DEFAULT_JSON = "bench.json"
DEFAULT_PAIRS = 5


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        sizes = []
    if not sizes or any(n < 2 for n in sizes):
        raise UsageError(f"--sizes: need agent counts >= 2 separated by commas (got {text!r})")
    return sizes


def run_bench(args) -> int:
    """Run everything; 0 all targets met, 1 a target missed, 3 a run failed (details in the JSON)."""
    sizes = _sizes(getattr(args, "sizes", DEFAULT_SIZES))
    steps = int(getattr(args, "steps", DEFAULT_STEPS))
    pairs = int(getattr(args, "pairs", None) or DEFAULT_PAIRS)
    converge = not getattr(args, "no_converge", False)
    realtime = not getattr(args, "no_realtime", False)
    large = getattr(args, "large", None)
    large_steps = getattr(args, "large_steps", None)
    json_out = Path(getattr(args, "json_out", None) or DEFAULT_JSON)
    from . import report
    cap = float(getattr(args, "converge_cap", None) or 5 * report.TARGET_CONVERGE_WALL_S)
    try:
        import rclpy  # noqa: F401 - fail early and clearly without ROS
    except ImportError as exc:
        raise UsageError(f"bench needs rclpy (pip install -r requirements.txt): {exc}") from None
    from ..core.scenario import load_scenario
    from . import footprint, network, pingpong
    from . import pairs as floor_pairs
    from . import realtime as rt
    from .procs import INTERRUPTS, Domains, kill_leftovers, log, machine_info, use_this_checkout
    from .scenarios import copy_scenario, find_inventory

    use_this_checkout()
    work = Path(tempfile.mkdtemp(prefix="passcoord-bench-"))
    domains = Domains()
    t_start = time.monotonic()
    out: dict = {"machine": machine_info(), "args": {"sizes": sizes, "steps": steps, "pairs": pairs,
                                                     "converge": converge, "realtime": realtime,
                                                     "converge_cap_s": cap if converge else None,
                                                     "large": large, "large_steps": large_steps},
                 "targets": report.TARGETS}
    m = out["machine"]
    log(f"{m['nproc']} cores, {m['cpu_model']}, Python {m['python']}, rclpy {m['rclpy']}, "
        f"load {m['loadavg_at_start'][0]:.2f}; work dir {work}")
    with INTERRUPTS:
        try:
            inventory = find_inventory()
            out["floor"] = floor_pairs.run_pairs(inventory, domains, work, pairs)
            out["factors"] = floor_pairs.run_factors(inventory, domains, work)
            out["pingpong"] = pingpong.run_all(domains, work, str(work))
            out["lockstep"] = network.run_lockstep(inventory, steps, domains, work)
            own = copy_scenario(inventory, work / "footprint")
            out["import_footprint_mb"] = footprint.import_footprint(own, domains, work)
            out["hot_path_us"] = footprint.hot_path_costs(load_scenario(own))
            out["scale"] = network.run_scale(sizes, steps, domains, work)
            if converge:
                out["converge"] = network.run_converge(out["scale"], domains, cap)
            if realtime:
                out["realtime"] = rt.run_rates(domains, work)
            n_large = network.LARGE_N if large is None else int(large)
            if n_large:
                out["large"] = network.run_large(domains, work, n_large, large_steps)
        except KeyboardInterrupt:
            log("interrupted; the table shows what finished")
            out["interrupted"] = True
        finally:
            out["leftover_processes_killed"] = kill_leftovers(str(work))
            shutil.rmtree(work, ignore_errors=True)
    out["bench_wall_s"] = time.monotonic() - t_start
    out["machine"]["loadavg_at_end"] = list(os.getloadavg())
    report.summarize(out)
    print(report.format_table(out), flush=True)
    json_out.write_text(json.dumps(out, indent=2, default=float) + "\n", encoding="utf-8")
    log(f"JSON written to {json_out}; total {out['bench_wall_s']:.0f} s")
    if out.get("interrupted") or out["failed_runs"]:
        return 3
    return 0 if all(v["ok"] for v in out["verdict"] if v["ok"] is not None) else 1
