"""``passcoord bench``: the ROS 2 network against raw rclpy, on this machine, in one run.

1. raw rclpy ping-pong between two processes: SingleThreadedExecutor,
   EventsExecutor and the agents' own wait-set loop (:mod:`.pingpong`);
2. the paper's 4-agent inventory network in lockstep, 1, 2 and 4 agents per
   process, with the agent node's default (``-p executor:=waitset``) and with
   ``events`` and ``single``: steps/s against the fastest ping-pong's round
   trips/s (a step needs one hop, a round trip two: target >= 1) (:mod:`.network`);
3. N agents (default 4, 16, 64, 128) on random connected graphs with spawn's
   grouping; ``--converge`` also runs the largest N to convergence;
4. peak memory and CPU of every agent process, sampled from ``/proc``
   (:mod:`.procs`); where an agent process's memory goes and the per-step
   hot path (:mod:`.footprint`).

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

DEFAULT_SIZES = "4,16,64,128"
DEFAULT_STEPS = 2000
DEFAULT_JSON = "bench.json"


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
    converge = bool(getattr(args, "converge", False))
    json_out = Path(getattr(args, "json_out", None) or DEFAULT_JSON)
    from . import report
    cap = float(getattr(args, "converge_cap", None) or 1.1 * report.TARGET_CONVERGE_WALL_S)
    try:
        import rclpy  # noqa: F401 - fail early and clearly without ROS
    except ImportError as exc:
        raise UsageError(f"bench needs rclpy (pip install -r requirements.txt): {exc}") from None
    from ..core.scenario import load_scenario
    from . import footprint, network, pingpong
    from .procs import INTERRUPTS, Domains, kill_leftovers, log, machine_info, use_this_checkout
    from .scenarios import copy_scenario, find_inventory

    use_this_checkout()
    work = Path(tempfile.mkdtemp(prefix="passcoord-bench-"))
    domains = Domains()
    t_start = time.monotonic()
    out: dict = {"machine": machine_info(), "args": {"sizes": sizes, "steps": steps, "converge": converge,
                                                     "converge_cap_s": cap if converge else None},
                 "targets": report.TARGETS}
    m = out["machine"]
    log(f"{m['nproc']} cores, {m['cpu_model']}, Python {m['python']}, rclpy {m['rclpy']}, "
        f"load {m['loadavg_at_start'][0]:.2f}; work dir {work}")
    with INTERRUPTS:
        try:
            out["pingpong"] = pingpong.run_all(domains, work, str(work))
            inventory = find_inventory()
            out["lockstep"] = network.run_lockstep(inventory, steps, domains, work)
            own = copy_scenario(inventory, work / "footprint")
            out["import_footprint_mb"] = footprint.import_footprint(own, domains, work)
            out["hot_path_us"] = footprint.hot_path_costs(load_scenario(own))
            out["scale"] = network.run_scale(sizes, steps, domains, work)
            if converge:
                out["converge"] = network.run_converge(out["scale"], domains, cap)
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
