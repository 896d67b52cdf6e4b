#!/usr/bin/env bash
# Run the whole test suite (extra arguments go to pytest):
#   bash scripts/test.sh [pytest args...]
# DDS stays on loopback in a domain of its own per run; override by exporting
# ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_DOMAIN_ID before calling.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/venv.sh

source scripts/env.sh

rc=0
.venv/bin/python -m pytest "$@" || rc=$?
if [[ $rc -eq 5 ]]; then
    echo "test.sh: pytest collected no tests; treating that as a failure" >&2
    rc=1
fi
exit "$rc"
