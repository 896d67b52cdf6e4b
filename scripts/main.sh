#!/usr/bin/env bash
# The main job (extra arguments go to it, see --help): bash scripts/main.sh [args...]
# sim_node, estimator_node and record run as three processes over DDS on loopback; the run is
# recorded to runs/<scenario>.mcap and scored against the ground truth.
# DDS stays on loopback in a domain of its own per run; override by exporting
# ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_DOMAIN_ID before calling.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/venv.sh

source scripts/env.sh

exec .venv/bin/python -m bcmhe_ros.eval.main_job "$@"
