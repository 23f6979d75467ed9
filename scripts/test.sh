#!/usr/bin/env bash
# Set up .venv if needed, then run the whole test suite (unit + launch-free ROS 2 integration).
# Without arguments: the tests that do not depend on wall-clock timing run two at a time
# (pytest-xdist, each in ROS domains of its own), then the `serial` ones (realtime runs,
# liveliness leases) one at a time on a quiet machine. With arguments: plain pytest "$@".
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/bootstrap.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
if [ "$#" -gt 0 ]; then
  exec python -m pytest "$@"
fi
status=0
python -m pytest -n "${PASSCOORD_TEST_WORKERS:-2}" -m "not serial" || status=$?
python -m pytest -m serial || status=$?
exit "$status"
