#!/usr/bin/env bash
# Set up .venv if needed, then run the whole test suite (unit + launch-free ROS 2 integration).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/bootstrap.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
exec python -m pytest "$@"
