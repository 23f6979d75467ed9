#!/usr/bin/env bash
# Set up .venv if needed, then run the whole test suite (unit + launch-free ROS 2 integration).
# Without arguments: the tests that do not depend on wall-clock timing run two at a time
# (pytest-xdist, each in ROS domains of its own), then the `serial` ones (realtime runs,
# liveliness leases) one at a time on a quiet machine; a test that failed runs once more alone
# and counts as failed only if it fails then too. With arguments: plain pytest "$@".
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
serial=0
python -m pytest -n "${PASSCOORD_TEST_WORKERS:-2}" -m "not serial" --junitxml="$report/parallel.xml" || parallel=$?
python -m pytest -m serial --junitxml="$report/serial.xml" || serial=$?
# A test that failed runs once more, alone: it passes only if it passes then. More than
# MAX_AGAIN failures, a phase without a report, or pytest's own errors fail the suite as they are.
again=()
for phase in parallel serial; do
  code=${!phase}
  if [ "$code" -eq 1 ] && [ -s "$report/$phase.xml" ]; then
    mapfile -t -O "${#again[@]}" again < <(python scripts/failed_tests.py "$report/$phase.xml")
  elif [ "$code" -ne 0 ]; then
    status=$code
  fi
done
if [ "${#again[@]}" -gt "${MAX_AGAIN:-5}" ] || { [ "${#again[@]}" -eq 0 ] && [ "$parallel$serial" != "00" ] && [ "$status" -eq 0 ]; }; then
  status=1
elif [ "${#again[@]}" -gt 0 ]; then
  echo "test.sh: ${#again[@]} test(s) failed; each once more, alone: ${again[*]}"
  python -m pytest "${again[@]}" || status=$?
fi
exit "$status"
