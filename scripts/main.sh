#!/usr/bin/env bash
# Run the demo (extra arguments go to it):  bash scripts/main.sh [args...]
# DDS stays on loopback in a domain of its own per run; override by exporting
# ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_DOMAIN_ID before calling.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/venv.sh

export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(($$ % 100 + 1))}"
export MPLBACKEND="${MPLBACKEND:-Agg}"

exec .venv/bin/python -m bcmhe_ros.demo "$@"
