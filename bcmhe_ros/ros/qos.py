"""QoS profiles of every bcmhe_ros topic, defined once and shared by all nodes and tools.

Rule of thumb (``docs/design.md`` S6): when losing a message would change the estimate, the stream is
reliable + keep_all, so a slow subscriber applies back-pressure instead of dropping data.
Reliable publishers match both reliable and best-effort subscribers; a best-effort publisher
does NOT match a reliable subscriber, so nothing here publishes best-effort.

Note on keep_all: Fast DDS bounds a keep_all history by its resource limits (5000 samples by
default); a reliable keep_all writer whose readers fall that far behind blocks in publish.
"""
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Depth is ignored under keep_all; it is set to the Fast DDS keep_all bound for readability.
_KEEP_ALL_DEPTH = 5000

MEASUREMENTS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL,
    depth=_KEEP_ALL_DEPTH, durability=DurabilityPolicy.VOLATILE)
"""/wheel_speeds, /inertial_delta, /bearings: every sample enters the estimate (a lost wheel
sample is a gap that must be filled, a lost inertial delta or bearing frame degrades the tick),
so reliable + keep_all; volatile because an estimator that joins late cannot use old data."""

CLOCK = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL,
    depth=_KEEP_ALL_DEPTH, durability=DurabilityPolicy.VOLATILE)
"""/clock: reliable because a reliable writer matches every reader (rclpy's TimeSource and
rclcpp's ClockQoS subscribe best_effort depth 1; `ros2 topic echo` and recorders subscribe
reliable). Keep_all so a recorder gets every tick of the clock (a keep_last writer overwrote
unacknowledged ticks when the simulator ran ahead); best-effort readers never hold it back."""

GROUND_TRUTH_POSE = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL,
    depth=_KEEP_ALL_DEPTH, durability=DurabilityPolicy.VOLATILE)
"""/ground_truth/pose: evaluation compares every estimate with the truth of the same tick,
so none may be lost."""

GROUND_TRUTH_MAP = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=1,
    durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""/ground_truth/landmarks: published once; transient_local + keep_last 1 so a subscriber that
starts later (RViz, evaluation) still gets it (it must ask for transient_local itself)."""

ESTIMATE_POSE = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL,
    depth=_KEEP_ALL_DEPTH, durability=DurabilityPolicy.VOLATILE)
"""/bcmhe/pose: one message per tick, the estimator's main output (recorded and scored tick by
tick), so reliable + keep_all."""

LATEST_STATE = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=1,
    durability=DurabilityPolicy.TRANSIENT_LOCAL)
"""/bcmhe/path, /bcmhe/landmarks: each message supersedes the previous one (the whole path,
the whole map), so only the newest matters; reliable so large messages arrive whole;
transient_local ("latched", like nav2's /map) so RViz or Foxglove started after the run still
gets the last map and path. Volatile subscribers match it too."""

DIAGNOSTICS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10,
    durability=DurabilityPolicy.VOLATILE)
"""/diagnostics: the diagnostic_aggregator / rqt_robot_monitor convention (reliable, depth 10)."""

TF = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_ALL,
    depth=_KEEP_ALL_DEPTH, durability=DurabilityPolicy.VOLATILE)
"""/tf: tf2_ros listeners subscribe reliable, volatile, depth 100; one transform per tick, so
keep_all costs nothing and a recorder gets every one."""
