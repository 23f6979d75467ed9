#!/usr/bin/env python3
"""Lockstep steps/s of two checkouts, in interleaved pairs: whether a change made the network slower.

    scripts/compare_checkouts.py BEFORE_DIR AFTER_DIR [--pairs 5] [--steps 3000] [--per-process 1,4]

Each directory is a checkout of this repository (``git worktree add /tmp/before <commit>``). Every
run is the bench's lockstep run (``passcoord_ros.bench.network.run_network``: the paper's 4-agent
inventory network through ``spawn_network``, signed, with the monitor) imported from that checkout:
a child Python with the checkout first on ``PYTHONPATH``, so the agents it spawns run its code too.
The runs alternate BEFORE, AFTER, AFTER, BEFORE, ... (ABBA: a drift of the machine's speed over the
pairs weighs on both sides alike), each in its own ROS domain. Printed: each run's steps/s, and per
grouping the median of each side and their ratio with its spread over the pairs. Run it on a quiet
machine; it measures, it does not judge.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

#: The child's program: one bench lockstep run of the checkout on its PYTHONPATH, one JSON line.
CHILD = r"""
import json, sys
from pathlib import Path
import passcoord_ros
from passcoord_ros.bench.network import run_network
from passcoord_ros.bench.procs import Domains
from passcoord_ros.bench.scenarios import copy_scenario
from passcoord_ros.core.scenario import load_scenario
tree, steps, k, work, monitor = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), Path(sys.argv[4]), sys.argv[5] == "1"
assert Path(passcoord_ros.__file__).resolve().is_relative_to(Path(tree).resolve()), passcoord_ros.__file__
scn = load_scenario(copy_scenario(Path(tree) / "config" / "inventory.yaml", work))
scn = scn.with_t_final(round(steps * scn.dt, 9))
r = run_network(scn, Domains(), f"K={k}", k, None, timeout=120.0 + 0.05 * steps, monitor=monitor)
print(json.dumps({"ok": r["ok"], "steps_per_s": r.get("steps_per_s"), "error": r.get("error")}))
"""


def one_run(tree: Path, steps: int, k: int, work: Path, monitor: bool = True) -> float | None:
    """Steps/s of one lockstep run of ``tree``'s code (None: the run failed, said on stderr)."""
    env = dict(os.environ, PYTHONPATH=f"{tree}{os.pathsep}{os.environ.get('PYTHONPATH', '')}".rstrip(os.pathsep))
    # cwd: the checkout too (``python -c`` and ``-m`` put the working directory first on sys.path)
    argv = [sys.executable, "-c", CHILD, str(tree), str(steps), str(k), str(work), str(int(monitor))]
    out = subprocess.run(argv, env=env,
                         cwd=tree, capture_output=True, text=True, check=False)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if out.returncode != 0 or not lines:
        print(f"  {tree}: K={k}: the run did not report (exit {out.returncode}): {out.stderr.strip()[-300:]}",
              file=sys.stderr)
        return None
    r = json.loads(lines[-1])
    if not r["ok"]:
        print(f"  {tree}: K={k}: FAILED: {r['error']}", file=sys.stderr)
        return None
    return float(r["steps_per_s"])


def main(argv: list[str] | None = None) -> int:
    """Interleave the two checkouts' runs, then print each grouping's medians and ratio."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--per-process", default="1,4", help="agents per process of each grouping (default 1,4)")
    ap.add_argument("--no-monitor", action="store_true", help="the runs without the monitor")
    args = ap.parse_args(argv)
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    for name, tree in trees.items():
        if not (tree / "passcoord_ros" / "__init__.py").is_file() or not (tree / "config" / "inventory.yaml").is_file():
            print(f"compare_checkouts: {tree}: not a passcoord_ros checkout", file=sys.stderr)
            return 2
    groupings = [int(k) for k in args.per_process.split(",")]
    rates: dict[tuple[str, int], list[float | None]] = {}
    with tempfile.TemporaryDirectory(prefix="passcoord-compare-") as tmp:
        for p in range(args.pairs):
            order = ("before", "after") if p % 2 == 0 else ("after", "before")
            for k in groupings:
                for name in order:
                    r = one_run(trees[name], args.steps, k, Path(tmp) / f"{name}_k{k}_{p}", not args.no_monitor)
                    rates.setdefault((name, k), []).append(r)
                    print(f"pair {p + 1}/{args.pairs} K={k} {name:6s}: "
                          + (f"{r:.0f} steps/s" if r else "failed"), flush=True)
    for k in groupings:
        pairs = [(b, a) for b, a in zip(rates[("before", k)], rates[("after", k)]) if a and b]
        if not pairs:
            print(f"K={k}: no complete pair")
            continue
        ratios = [a / b for b, a in pairs]
        before = statistics.median(b for b, _ in pairs)
        after = statistics.median(a for _, a in pairs)
        print(f"K={k} agents/process: before {before:.0f}, after {after:.0f} steps/s (medians of {len(pairs)} "
              f"pairs); after/before {statistics.median(ratios):.3f} (pairs {min(ratios):.3f}-{max(ratios):.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
