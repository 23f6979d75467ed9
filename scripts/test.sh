#!/usr/bin/env bash
# Set up .venv if needed, then run the whole test suite (unit + launch-free ROS 2 integration).
# With arguments: plain pytest "$@". Without:
#   1. the tests not marked `serial` run three at a time (pytest-xdist, -n ${PASSCOORD_TEST_WORKERS:-3},
#      each test in ROS domains of its own);
#   2. the `serial` ones (realtime runs, liveliness leases, silences) two at a time
#      (-n ${PASSCOORD_SERIAL_WORKERS:-2}): each needs about one core, so two share the machine without
#      a third saturating it, as phase 1 does on purpose;
#   3. a test that failed runs once more, in the conditions it failed in (below); the suite passes only
#      if each such test passes then, and each is printed at the end as `FLAKY: <test id>` and listed in
#      test-results/flaky.txt.
# test-results/ (git-ignored, kept after the run for CI) holds the JUnit XML of every pytest run
# (parallel.xml, serial.xml, rerun-parallel.xml, rerun-serial.xml) and flaky.txt (empty: no rerun).
# The last line counts the tests that passed, were flaky and failed.
#
# What a rerun may prove, and what it may not:
# - A test that failed in phase 1 failed with the cores saturated. Passing alone would show only that
#   it can pass on a quiet machine, which a test that always fails beside others also does. So it
#   runs again in phase 1's conditions: on every worker at once (`-n WORKERS --dist each`: as many
#   copies side by side, the cores as busy as they were), and it must pass on every one. It is never
#   tried alone.
# - A test that failed in phase 2 ran beside one other: it runs again the same way, on each of the
#   phase's workers at once (two copies side by side), and must pass on both.
# - A rerun that passes is not a pass: the test is FLAKY (a race in the product or the test that
#   needs a fix; the aim is that nothing is ever rerun), and it says so in the log, in the results
#   and on the last line. A rerun that fails fails the suite; the first failure stays in the log.
# - Nothing is rerun, and the suite fails, when more than MAX_AGAIN (default 5) tests failed, or when
#   pytest itself failed: exit 2 (interrupted, or a collection error), 3 (internal error), 4 (usage
#   error), 5 (no test collected), a file that failed to be collected (pytest-xdist says so with exit 1),
#   a report missing, or exit 1 with no failed test in its report (a crashed run or hook): there is then
#   nothing to rerun that would mean anything (rerunning an empty list would run the whole tree again).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/bootstrap.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# the package's bytecode, once: the suite starts hundreds of Python processes, and where
# PYTHONDONTWRITEBYTECODE is set each would compile every module it imports from source again (85 ms
# of CPU for an agent's start, measured 2026-12-22); a stale file is never used (Python checks the
# source's time); a module that does not compile is the tests' to report
if [ -d passcoord_ros ]; then
  python -m compileall -q -j 0 passcoord_ros > /dev/null || true
fi
if [ "$#" -gt 0 ]; then
  exec python -m pytest "$@"
fi
# three workers on two cores: a third of a test's time is waiting (discovery, a child's start-up,
# an event), which a third worker fills (2026-12-22: the phase took 351 s with 3 workers, 409-516 s with 2)
workers=${PASSCOORD_TEST_WORKERS:-3}
# two for the serial tests: they use about 1.1 cores (2026-12-22: 330 s one at a time, 201 s two at a time)
serial_workers=${PASSCOORD_SERIAL_WORKERS:-2}
results=test-results
rm -rf "$results"
mkdir -p "$results"
: > "$results/flaky.txt"

declare -A code=()
errors=()
# run NAME PYTEST-ARGS...: one pytest run, its report in $results/NAME.xml, its exit status in code[NAME]
run() {
  local name=$1
  shift
  code[$name]=0
  python -m pytest "$@" --junitxml="$results/$name.xml" || code[$name]=$?
}
failed_of() {
  python scripts/failed_tests.py "$results/$1.xml"
}
# outcome NAME: true when run NAME ended in test outcomes (exit 0, or 1 with its failures listed);
# else its error goes to errors[]
outcome() {
  local name=$1 c=${code[$1]} why broken=""
  if [ -s "$results/$name.xml" ]; then
    broken=$(python scripts/failed_tests.py --collection-errors "$results/$name.xml" | paste -sd " " -)
  fi
  if [ -n "$broken" ]; then
    errors+=("the $name run: exit $c, collection error in $broken")
    return 1
  fi
  if [ -s "$results/$name.xml" ] && { [ "$c" -eq 0 ] || { [ "$c" -eq 1 ] && [ -n "$(failed_of "$name")" ]; }; }; then
    return 0
  fi
  case $c in
    0) why="exit 0" ;;
    1) why="exit 1 with no failed test in its report" ;;
    2) why="exit 2: interrupted, or a collection error" ;;
    3) why="exit 3: pytest's internal error" ;;
    4) why="exit 4: pytest usage error" ;;
    5) why="exit 5: no test collected" ;;
    *) why="exit $c" ;;
  esac
  [ -s "$results/$name.xml" ] || why="$why, no report"
  errors+=("the $name run: $why")
  return 1
}

run parallel -n "$workers" -m "not serial"
run serial -n "$serial_workers" -m serial

again_parallel=()
again_serial=()
if outcome parallel; then
  mapfile -t again_parallel < <(failed_of parallel)
fi
if outcome serial; then
  mapfile -t again_serial < <(failed_of serial)
fi
failed=("${again_parallel[@]}" "${again_serial[@]}")
flaky=()
if [ "${#failed[@]}" -gt "${MAX_AGAIN:-5}" ]; then
  errors+=("${#failed[@]} tests failed, more than MAX_AGAIN=${MAX_AGAIN:-5}: none is rerun")
elif [ "${#errors[@]}" -eq 0 ] && [ "${#failed[@]}" -gt 0 ]; then
  if [ "${#again_parallel[@]}" -gt 0 ]; then
    echo "test.sh: ${#again_parallel[@]} test(s) failed in the parallel phase; once more, on each of the $workers workers" \
         "at once: ${again_parallel[*]}"
    run rerun-parallel -n "$workers" --dist each "${again_parallel[@]}"
  fi
  if [ "${#again_serial[@]}" -gt 0 ]; then
    echo "test.sh: ${#again_serial[@]} serial test(s) failed; once more, on each of the $serial_workers serial" \
         "workers at once: ${again_serial[*]}"
    run rerun-serial -n "$serial_workers" --dist each "${again_serial[@]}"
  fi
  failed=()
  for phase in parallel serial; do
    if [ "$phase" = parallel ]; then ids=("${again_parallel[@]}"); else ids=("${again_serial[@]}"); fi
    [ "${#ids[@]}" -gt 0 ] || continue
    still=("${ids[@]}")                 # a rerun that ended in pytest's own error proves nothing
    if outcome "rerun-$phase"; then
      mapfile -t still < <(failed_of "rerun-$phase")
    fi
    for id in "${ids[@]}"; do
      if printf '%s\n' "${still[@]}" | grep -qxF -- "$id"; then
        failed+=("$id")
      else
        flaky+=("$id")
      fi
    done
  done
fi

for id in "${flaky[@]}"; do
  echo "FLAKY: $id"
  echo "$id" >> "$results/flaky.txt"
done
for id in "${failed[@]}"; do
  echo "FAILED: $id"
done
for e in "${errors[@]}"; do
  echo "ERROR: $e"
done
reports=()
for phase in parallel serial; do
  [ -s "$results/$phase.xml" ] && reports+=("$results/$phase.xml")
done
read -r passed skipped < <(if [ "${#reports[@]}" -gt 0 ]; then python scripts/failed_tests.py --count "${reports[@]}"; else echo 0 0; fi)
if [ "${#errors[@]}" -eq 0 ] && [ "${#failed[@]}" -eq 0 ]; then
  verdict=passed
else
  verdict=FAILED
fi
echo "test.sh: suite $verdict: $passed passed, ${#flaky[@]} flaky (failed, then passed on the rerun), ${#failed[@]} failed," \
     "$skipped skipped, ${#errors[@]} pytest error(s); results in $results/"
[ "$verdict" = passed ]
