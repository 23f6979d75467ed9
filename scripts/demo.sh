#!/usr/bin/env bash
# Set up .venv if needed, then run the paper's inventory example over ROS 2:
# four agent processes and a monitor in lockstep, the record, a plot, the summary.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/bootstrap.sh
passcoord check config/inventory.yaml
passcoord spawn config/inventory.yaml --mode lockstep --record inventory.csv --plot inventory.png "$@"
