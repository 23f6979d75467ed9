"""``python -m passcoord_ros.bench [flags]``: the same as ``passcoord bench [flags]``."""
import sys

from passcoord_ros.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
