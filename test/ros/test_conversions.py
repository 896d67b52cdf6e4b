"""Round trips and layout checks of bcmhe_ros.ros.conversions (no DDS: serialisation only)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState, PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from bcmhe_ros.ros import conversions as conv
from bcmhe_ros.core.estimate import TickEstimate
from bcmhe_ros.core.measurements import BearingFrame, InertialDelta, PoseTruth, WheelSpeeds

RNG = np.random.default_rng(7)


def through_wire(msg):
    """serialize -> deserialize, as DDS and a bag do."""
    return deserialize_message(serialize_message(msg), type(msg))


def same_bits(a, b) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


def estimate(ids, landmarks, covs, pose=(0.5, -0.25, 0.3), stamp_ns=123_456_789_000):
    ids = np.asarray(ids, dtype=np.int64)
    return TickEstimate.of_arrays(k=3, stamp_ns=stamp_ns, pose=np.array(pose, float),
                        pose_covariance=np.array([[1e-4, 2e-5, 3e-6], [2e-5, 2e-4, 4e-6],
                                                  [3e-6, 4e-6, 5e-4]]),
                        landmark_ids=ids, landmarks=np.asarray(landmarks, float).reshape(-1, 2),
                        landmark_covariances=np.asarray(covs, float).reshape(-1, 2, 2),
                        seen_ids=ids, new_ids=ids)


# --- stamps and yaw ---------------------------------------------------------------------
@pytest.mark.parametrize('ns', [0, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789,
                                -1, -1_500_000_000])
def test_stamp_round_trip(ns):
    t = conv.stamp_to_time(ns)
    assert 0 <= t.nanosec < 1_000_000_000
    assert conv.time_to_ns(through_wire(PoseStamped(header=Header(stamp=t))).header.stamp) == ns


def test_yaw_round_trip_is_exact():
    yaws = np.concatenate([RNG.uniform(-3.14159, 3.14159, 3000), RNG.normal(0, 0.03, 3000),
                           10.0 ** RNG.uniform(-12, 0, 500), [0.0, 1e-300, -2.0]])
    for yaw in yaws:
        q = conv.yaw_to_quaternion(float(yaw))
        assert conv.quaternion_to_yaw(q) == yaw
        assert abs(math.hypot(q.z, q.w) - 1.0) < 1e-15


def test_quaternion_outside_the_plane_is_malformed():
    q = conv.yaw_to_quaternion(0.3)
    q.x = 0.1
    with pytest.raises(conv.MalformedMessage, match='rotation about z'):
        conv.quaternion_to_yaw(q)


# --- wheel speeds -----------------------------------------------------------------------
def test_wheel_speeds_round_trip():
    rec = WheelSpeeds(stamp_ns=1_234_567_890, omega=RNG.normal(size=2))
    msg = through_wire(conv.wheel_speeds_to_msg(rec))
    assert list(msg.name) == ['wheel_right', 'wheel_left'] and msg.header.frame_id == 'base_link'
    back = conv.wheel_speeds_from_msg(msg, 'base_link')
    assert back.stamp_ns == rec.stamp_ns and same_bits(back.omega, rec.omega)


def test_wheel_speeds_found_by_name_not_position():
    msg = JointState(name=['caster', 'wheel_left', 'wheel_right'], velocity=[9.0, 2.0, 1.0])
    assert conv.wheel_speeds_from_msg(msg).omega.tolist() == [1.0, 2.0]


@pytest.mark.parametrize('names, velocity, reason', [
    (['wheel_right'], [1.0], "'wheel_left' appears 0 times"),
    (['wheel_right', 'wheel_left'], [1.0], '2 names but 1 velocities'),
    (['wheel_right', 'wheel_left', 'wheel_left'], [1.0, 2.0, 3.0], 'appears 2 times')])
def test_malformed_wheel_speeds(names, velocity, reason):
    with pytest.raises(conv.MalformedMessage, match=reason):
        conv.wheel_speeds_from_msg(JointState(name=names, velocity=velocity))


def test_wrong_frame_is_malformed():
    msg = conv.wheel_speeds_to_msg(WheelSpeeds(0, np.zeros(2)), frame_id='odom')
    with pytest.raises(conv.MalformedMessage, match="'odom', expected 'base_link'"):
        conv.wheel_speeds_from_msg(msg, 'base_link')


# --- inertial increments ----------------------------------------------------------------
def test_inertial_round_trip():
    Q = np.array([[1e-5, 2e-7, 3e-8], [2e-7, 2e-5, 4e-8], [3e-8, 4e-8, 3e-5]])
    for _ in range(200):
        rec = InertialDelta(start_ns=900_000_000, end_ns=1_000_000_000,
                            delta=np.array([*RNG.normal(0, 0.05, 2), RNG.normal(0, 0.1)]),
                            covariance=Q)
        msg = through_wire(conv.inertial_to_msg(rec))
        assert msg.header.frame_id == 'map' and conv.time_to_ns(msg.header.stamp) == rec.end_ns
        back = conv.inertial_from_msg(msg, dt_vis_ns=100_000_000, frame_id='map')
        assert (back.start_ns, back.end_ns) == (rec.start_ns, rec.end_ns)
        assert same_bits(back.delta, rec.delta) and same_bits(back.covariance, Q)
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert cov[0, 0] == Q[0, 0] and cov[0, 5] == Q[0, 2] and cov[5, 1] == Q[2, 1]
    assert cov[2, 2] == cov[3, 3] == cov[4, 4] == conv.UNUSED_AXIS_VARIANCE
    assert msg.pose.pose.position.z == 0.0


# --- point clouds -----------------------------------------------------------------------
def test_bearing_cloud_layout_and_round_trip():
    rec = BearingFrame(stamp_ns=5_000_000_000, ids=np.array([4, 0, 2 ** 32 - 1, 17]),
                       bearings=RNG.normal(size=(4, 2)))
    msg = through_wire(conv.bearings_to_msg(rec))
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 4, 28, 112)
    assert msg.is_dense and not msg.is_bigendian and len(msg.data) == 112
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('x', 0, PointField.FLOAT64, 1), ('y', 8, PointField.FLOAT64, 1),
        ('z', 16, PointField.FLOAT64, 1), ('id', 24, PointField.UINT32, 1)]
    z = np.frombuffer(bytes(msg.data), dtype='<f8', count=1, offset=16)
    assert z[0] == 0.0
    back = conv.bearings_from_msg(msg, 'base_link')
    assert back.stamp_ns == rec.stamp_ns and back.ids.tolist() == rec.ids.tolist()
    assert back.ids.dtype == np.int64 and same_bits(back.bearings, rec.bearings)


def test_bearing_cloud_with_ranges_round_trip_and_float32_ranges():
    R = np.array([3.25, np.nan, 0.5])
    rec = BearingFrame(9, np.array([3, 1, 2]), RNG.normal(size=(3, 2)), R)
    msg = through_wire(conv.bearings_to_msg(rec))
    assert (msg.point_step, msg.row_step) == (36, 108)
    assert [(f.name, f.offset, f.datatype) for f in msg.fields][-1] == \
        ('range', 28, PointField.FLOAT64)
    back = conv.bearings_from_msg(msg)
    assert same_bits(back.bearings, rec.bearings) and same_bits(back.ranges, R)
    assert conv.bearings_from_msg(through_wire(conv.bearings_to_msg(
        BearingFrame(9, rec.ids, rec.bearings)))).ranges is None
    # a foreign cloud with a FLOAT32 range and an extra field nobody asked for
    dt = np.dtype({'names': ['x', 'y', 'id', 'range', 'intensity'],
                   'formats': ['<f8', '<f8', '<u4', '<f4', '<f4'],
                   'offsets': [0, 8, 16, 20, 24], 'itemsize': 28})
    pts = np.zeros(2, dtype=dt)
    pts['x'], pts['y'], pts['id'], pts['range'] = [1.0, 0.0], [0.0, 1.0], [8, 9], [2.5, 7.0]
    fields = [PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in (
        ('x', 0, PointField.FLOAT64), ('y', 8, PointField.FLOAT64), ('id', 16, PointField.UINT32),
        ('range', 20, PointField.FLOAT32), ('intensity', 24, PointField.FLOAT32))]
    foreign = PointCloud2(height=1, width=2, point_step=28, row_step=56, data=pts.tobytes(),
                          fields=fields)
    back = conv.bearings_from_msg(through_wire(foreign))
    assert back.ids.tolist() == [8, 9] and back.ranges.tolist() == [2.5, 7.0]
    fields[3] = PointField(name='range', offset=20, datatype=PointField.UINT32, count=1)
    with pytest.raises(conv.MalformedMessage, match="'range'"):
        conv.bearings_from_msg(PointCloud2(height=1, width=2, point_step=28, row_step=56,
                                           data=pts.tobytes(), fields=fields))


def test_empty_bearing_frame():
    msg = through_wire(conv.bearings_to_msg(BearingFrame(7, np.zeros(0, int), np.zeros((0, 2)))))
    assert msg.width == 0 and len(msg.data) == 0
    back = conv.bearings_from_msg(msg)
    assert back.ids.shape == (0,) and back.bearings.shape == (0, 2)


def test_cloud_with_other_layout_big_endian_and_padding():
    """A foreign but consistent layout (reordered fields, padding, big-endian) parses."""
    dt = np.dtype({'names': ['id', 'y', 'x'], 'formats': ['>u4', '>f8', '>f8'],
                   'offsets': [0, 8, 16], 'itemsize': 32})
    pts = np.zeros(3, dtype=dt)
    pts['id'], pts['x'], pts['y'] = [5, 6, 7], [0.1, 0.2, 0.3], [-1.0, 2.5, 1e-3]
    msg = PointCloud2(height=1, width=3, is_bigendian=True, point_step=32, row_step=32 * 3,
                      data=pts.tobytes(), fields=[
                          PointField(name='id', offset=0, datatype=PointField.UINT32, count=1),
                          PointField(name='y', offset=8, datatype=PointField.FLOAT64, count=1),
                          PointField(name='x', offset=16, datatype=PointField.FLOAT64, count=1)])
    ids, xy = conv.cloud_to_points(through_wire(msg))
    assert ids.tolist() == [5, 6, 7]
    assert same_bits(xy, np.stack([pts['x'].astype(float), pts['y'].astype(float)], axis=1))


def _cloud(n=3):
    return conv.bearings_to_msg(BearingFrame(0, np.arange(n), RNG.normal(size=(n, 2))))


def _set_field(msg, name, **changes):
    for f in msg.fields:
        if f.name == name:
            for k, v in changes.items():
                setattr(f, k, v)
    return msg


@pytest.mark.parametrize('corrupt, reason', [
    (lambda m: setattr(m, 'point_step', 24), 'does not fit point_step 24'),
    (lambda m: setattr(m, 'point_step', 32), 'row_step 84 < width 3 \\* point_step 32'),
    (lambda m: setattr(m, 'fields', [f for f in m.fields if f.name != 'id']), "missing field 'id'"),
    (lambda m: setattr(m, 'data', m.data[:-1]), 'data has 83 bytes, expected'),
    (lambda m: setattr(m, 'width', 4), 'row_step 84 < width 4'),
    (lambda m: _set_field(m, 'x', datatype=PointField.FLOAT32), "field 'x' has datatype 7"),
    (lambda m: _set_field(m, 'id', datatype=PointField.INT32), "field 'id' has datatype 5"),
    (lambda m: _set_field(m, 'y', count=2), "does not fit point_step|count 2"),
    (lambda m: _set_field(m, 'z', datatype=99), 'unknown datatype 99'),
    (lambda m: m.fields.append(PointField(name='x', offset=0, datatype=8, count=1)),
     "field 'x' appears twice"),
])
def test_malformed_clouds_are_rejected_with_a_reason(corrupt, reason):
    msg = _cloud()
    corrupt(msg)
    with pytest.raises(conv.MalformedMessage, match=reason) as info:
        conv.bearings_from_msg(msg)
    assert str(info.value).startswith('bearings: ')


def test_ground_truth_landmark_cloud():
    ids, pos = np.arange(5), RNG.uniform(-3, 3, size=(5, 2))
    msg = through_wire(conv.landmarks_to_cloud(10, ids, pos))
    assert msg.header.frame_id == 'map'
    got_ids, got = conv.cloud_to_points(msg)
    assert got_ids.tolist() == ids.tolist() and same_bits(got, pos)


# --- ground truth and estimates ---------------------------------------------------------
def test_truth_round_trip():
    rec = PoseTruth(stamp_ns=42, pose=np.array([1.5, -0.7, 2.9]))
    back = conv.truth_from_msg(through_wire(conv.truth_to_msg(rec)))
    assert back.stamp_ns == 42 and same_bits(back.pose, rec.pose)


def test_estimate_pose_message():
    est = estimate([1], [[1.0, 2.0]], [np.eye(2)], pose=(0.5, -0.25, 0.3))
    msg = through_wire(conv.estimate_to_pose_msg(est, 'map'))
    stamp, pose = conv.pose_from_msg(msg)
    assert stamp == est.stamp_ns and same_bits(pose, est.pose)
    assert same_bits(conv.pose_covariance_from_msg(msg), est.pose_covariance)
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert np.array_equal(cov, cov.T)
    unused = np.diag([0.0, 0.0, 1.0, 1.0, 1.0, 0.0]) * conv.UNUSED_AXIS_VARIANCE
    outside = np.ones((6, 6), bool)
    outside[np.ix_(conv.POSE_AXES, conv.POSE_AXES)] = False
    assert np.array_equal(cov[outside], unused[outside])


def test_unwrapped_heading_is_published_wrapped():
    est = estimate([], np.zeros((0, 2)), np.zeros((0, 2, 2)), pose=(0.0, 0.0, 2 * math.pi + 0.5))
    _, pose = conv.pose_from_msg(conv.estimate_to_pose_msg(est))
    assert pose[2] == pytest.approx(0.5, abs=1e-12)


# --- markers ----------------------------------------------------------------------------
def test_ellipse_of_an_axis_aligned_covariance():
    k = 2.0
    major, minor, yaw = conv.covariance_ellipse(np.diag([4.0, 1.0]), k)
    assert (major, minor, yaw) == (2 * k * 2.0, 2 * k * 1.0, 0.0)
    major, minor, yaw = conv.covariance_ellipse(np.diag([1.0, 9.0]), k)
    assert (major, minor) == (2 * k * 3.0, 2 * k * 1.0) and yaw == pytest.approx(math.pi / 2)


@pytest.mark.parametrize('angle', [0.3, -1.1, 1.4, 2.5])
def test_ellipse_of_a_rotated_covariance(angle):
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])
    major, minor, yaw = conv.covariance_ellipse(R @ np.diag([0.09, 0.01]) @ R.T, 1.0)
    assert major == pytest.approx(0.6) and minor == pytest.approx(0.2)
    wrapped = (angle + math.pi / 2) % math.pi - math.pi / 2     # an axis, so modulo pi
    assert yaw == pytest.approx(wrapped)


def test_landmark_markers():
    covs = np.array([np.diag([4.0, 1.0]), np.diag([0.01, 0.04])])
    est = estimate([7, 3], [[1.0, 2.0], [-1.0, 0.5]], covs)
    msg = through_wire(conv.landmark_markers(est, sigma=2.0, frame_id='map', delete_all=True))
    first, rest = msg.markers[0], msg.markers[1:]
    assert first.action == Marker.DELETEALL and first.ns == ''
    assert all(m.action == Marker.ADD and m.header.frame_id == 'map' for m in rest)
    spheres = {m.id: m for m in rest if m.ns == conv.LANDMARK_NS}
    ellipses = {m.id: m for m in rest if m.ns == conv.ELLIPSE_NS}
    assert set(spheres) == set(ellipses) == {7, 3}
    assert all(m.type == Marker.SPHERE and m.scale.x == conv.LANDMARK_DIAMETER
               for m in spheres.values())
    assert (spheres[7].pose.position.x, spheres[7].pose.position.y) == (1.0, 2.0)
    e7 = ellipses[7]
    assert e7.type == Marker.CYLINDER and (e7.scale.x, e7.scale.y) == (8.0, 4.0)
    assert conv.quaternion_to_yaw(e7.pose.orientation) == 0.0
    e3 = ellipses[3]
    assert (e3.scale.x, e3.scale.y) == pytest.approx((0.8, 0.4))
    assert conv.quaternion_to_yaw(e3.pose.orientation) == pytest.approx(math.pi / 2)


def test_marker_ids_are_stable_and_delete_all_only_when_asked():
    a = estimate([5, 1], [[0, 0], [1, 1]], [np.eye(2)] * 2)
    b = estimate([5, 1, 9], [[0.1, 0], [1, 1.1], [2, 2]], [np.eye(2) * 0.5] * 3)
    ids = [{(m.ns, m.id) for m in conv.landmark_markers(e).markers} for e in (a, b)]
    assert ids[0] <= ids[1] and ids[1] - ids[0] == {(conv.LANDMARK_NS, 9), (conv.ELLIPSE_NS, 9)}
    assert all(m.action != Marker.DELETEALL for m in conv.landmark_markers(b).markers)
    assert conv.marker_id(2 ** 31) == -2 ** 31 and conv.marker_id(2 ** 32 - 1) == -1
    assert isinstance(through_wire(conv.landmark_markers(b)), MarkerArray)


def test_diagnostics_message():
    msg = through_wire(conv.diagnostics_msg(5, 'bcmhe_estimator: x', 'WARN', 'bad',
                                            {'ticks': 3, 'p50': 1.5}))
    assert msg.status[0].level == conv.LEVELS['WARN']
    assert conv.diagnostics_values(msg, 'bcmhe_estimator') == {'ticks': '3', 'p50': '1.5'}


def test_pose_with_covariance_type():
    assert isinstance(conv.inertial_to_msg(InertialDelta(0, 1, np.zeros(3), np.eye(3))),
                      PoseWithCovarianceStamped)
