#!/usr/bin/env python3
"""Benchmark of the passcoord network against raw rclpy: ``scripts/bench.py [--sizes ...] [--steps N]
[--json-out FILE] [--converge]``.

The same as ``passcoord bench`` (plus ``--converge``); kept as a script for users who run from a checkout.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from passcoord_ros.bench import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
