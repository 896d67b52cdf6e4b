# Sourced by scripts/test.sh and scripts/main.sh: DDS stays on loopback in a domain of its own
# per run (a caller's exported ROS_AUTOMATIC_DISCOVERY_RANGE / ROS_DOMAIN_ID win), and
# matplotlib draws off-screen.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(($$ % 100 + 1))}"
export MPLBACKEND="${MPLBACKEND:-Agg}"
