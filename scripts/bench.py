#!/usr/bin/env python3
"""Benchmark of the passcoord network against raw rclpy: ``scripts/bench.py [bench flags]``.

The same as ``passcoord bench`` (``--sizes``, ``--steps``, ``--json-out``, ``--converge``,
``--converge-cap``); kept as a script for users who run from a checkout. See docs/BENCHMARK.md.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from passcoord_ros.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
