#!/usr/bin/env bash
# Set up .venv if needed, then run the whole test suite (unit + launch-free ROS 2 integration).
# Without arguments: the tests that do not depend on wall-clock timing run two at a time
# (pytest-xdist, each in ROS domains of its own), then the `serial` ones (realtime runs,
# liveliness leases) one at a time on a quiet machine; a test that failed two at a time runs
# once more alone, and counts as failed only if it fails there too. With arguments: plain pytest "$@".
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/bootstrap.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
if [ "$#" -gt 0 ]; then
  exec python -m pytest "$@"
fi
status=0
report=$(mktemp -d)
trap 'rm -rf "$report"' EXIT
parallel=0
python -m pytest -n "${PASSCOORD_TEST_WORKERS:-2}" -m "not serial" --junitxml="$report/parallel.xml" || parallel=$?
python -m pytest -m serial || status=$?
# A test that failed two at a time runs once more, alone (the serial phase's quiet machine):
# it passes only if it passes there. More than MAX_AGAIN failures, or no report, is a failure as is.
if [ "$parallel" -eq 1 ] && [ -s "$report/parallel.xml" ]; then
  mapfile -t again < <(python scripts/failed_tests.py "$report/parallel.xml")
  if [ "${#again[@]}" -eq 0 ] || [ "${#again[@]}" -gt "${MAX_AGAIN:-5}" ]; then
    status=1
  else
    echo "test.sh: ${#again[@]} test(s) failed two at a time; each once more, alone: ${again[*]}"
    python -m pytest "${again[@]}" || status=$?
  fi
elif [ "$parallel" -ne 0 ]; then
  status=$parallel
fi
exit "$status"
