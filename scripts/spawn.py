#!/usr/bin/env python3
"""Launch-free start of a passcoord network: ``scripts/spawn.py SCENARIO [spawn flags]``.

The same as ``passcoord spawn``; kept as a script for users who run from a checkout.
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from passcoord_ros.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(["spawn", *sys.argv[1:]]))
