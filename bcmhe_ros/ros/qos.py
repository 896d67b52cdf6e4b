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
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10,
    durability=DurabilityPolicy.VOLATILE)
"""/clock: only the newest time matters, so keep_last. Reliable because a reliable writer
matches every reader: rclpy's TimeSource subscribes best_effort depth 1, rclcpp's ClockQoS is
best_effort too, and `ros2 topic echo` / tools may subscribe reliable. Depth 10 (the ROS
default) so a short stall of a reliable reader never blocks the simulator."""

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
    durability=DurabilityPolicy.VOLATILE)
"""/bcmhe/path, /bcmhe/landmarks: each message supersedes the previous one (the whole path,
the whole map), so only the newest matters; reliable so large messages arrive whole."""

DIAGNOSTICS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST, depth=10,
    durability=DurabilityPolicy.VOLATILE)
"""/diagnostics: the diagnostic_aggregator / rqt_robot_monitor convention (reliable, depth 10)."""
