"""ROS messages <-> bcmhe_ros records (numpy), for every topic of the package.

Which topic carries which type with which QoS is ``ros.topics`` (and the README's table);
this module is the content contract of each message:

* ``wheel_speeds`` (JointState, ``base_link``): ``name=['wheel_right', 'wheel_left']`` (found
  by name, not position), ``velocity`` [rad/s]; stamp t_{k,i}.
* ``inertial_delta`` (PoseWithCovarianceStamped, ``map``): u_k = z(t_{k+1}) - z(t_k) in map
  axes: position.x/y = dx1, dx2 [m], position.z = 0, orientation = yaw quaternion of dtheta
  (abs(dtheta) < pi per period); covariance 6x6 row-major (x y z roll pitch yaw) with Q_in in
  the x, y, yaw rows/cols, z/roll/pitch 0; stamp = END time t_{k+1}, start = previous tick.
* ``bearings`` and ``ground_truth/landmarks`` (PointCloud2): height 1, width M; fields ``x``
  (0), ``y`` (8), ``z`` (16) FLOAT64 (bearing vector or landmark position, z = 0), ``id`` (24)
  UINT32; little-endian, point_step 28, row_step 28 M, is_dense true; stamp t_k. A
  ``bearings`` cloud may carry a fifth field ``range`` (28) FLOAT64 [m], the measured range of
  each bearing (NaN where none; point_step 36), used only to place new landmarks; readers
  accept it as FLOAT32 too and ignore any other extra field.
* ``ground_truth/pose`` (PoseStamped) and ``bcmhe/pose`` (PoseWithCovarianceStamped, Pi_zz in
  the x, y, yaw rows/cols, z/roll/pitch 0, see ``UNUSED_AXIS_VARIANCE``); stamp t_k.
* ``bcmhe/path`` (Path): the poses so far; ``bcmhe/landmarks`` (MarkerArray): per landmark a
  SPHERE (ns ``landmarks``) and a flat CYLINDER covariance ellipse (ns
  ``landmark_covariance``), marker id = landmark id, a DELETEALL first in the first array
  after start; ``/diagnostics``: status ``bcmhe_estimator: inputs and ticks``.

Frames follow REP-103/105: ``map`` is the known initial pose, ``base_link`` has x forward,
y left. Stamps are integer nanoseconds everywhere (``stamp_to_time`` / ``time_to_ns``).

Floats survive every round trip bit for bit: positions, velocities, covariances and bearing
components are copied, and ``yaw_to_quaternion`` picks, among the quaternions within one ulp
of (0, 0, sin(yaw/2), cos(yaw/2)), one that ``quaternion_to_yaw`` maps back to exactly ``yaw``
(for abs(yaw) < pi; the estimate's unwrapped heading is published wrapped).

Parsers raise :class:`MalformedMessage` (a ValueError) with the reason. They check structure
only; non-finite values are left to ``TickAssembler``, which counts them.
"""
from __future__ import annotations

import array
import math
from typing import Iterable, Mapping

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (Point, Pose, PoseStamped, PoseWithCovarianceStamped,
                               Quaternion, Vector3)
from nav_msgs.msg import Path
from sensor_msgs.msg import JointState, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from ..core.measurements import BearingFrame, InertialDelta, PoseTruth, WheelSpeeds

WHEEL_NAMES = ('wheel_right', 'wheel_left')
"""JointState names of the two wheel sets, in the order of WheelSpeeds.omega."""
UNUSED_AXIS_VARIANCE = 0.0
"""Variance written for z, roll and pitch in published 6x6 covariances. The model is planar,
so these are fixed by assumption, not unknown: 0 as nav2's AMCL does, consistent with
/inertial_delta, and RViz draws a flat ellipse. Consumers that invert the 6x6 matrix must
use the (x, y, yaw) block."""
POSE_AXES = (0, 1, 5)
"""Rows/cols of x, y, yaw in a 6x6 ROS pose covariance (x y z roll pitch yaw)."""
LANDMARK_NS = 'landmarks'
ELLIPSE_NS = 'landmark_covariance'
LANDMARK_DIAMETER = 0.05
"""Sphere diameter of a landmark marker [m]."""
ELLIPSE_HEIGHT = 0.005
"""Thickness of the flat covariance cylinder [m]."""
_NS_PER_S = 1_000_000_000
_QUAT_TOL = 1e-6


class MalformedMessage(ValueError):
    """A message that does not follow the topic contract; str() is the reason."""


# --- stamps -----------------------------------------------------------------------------
def stamp_to_time(stamp_ns: int) -> Time:
    """Integer ns -> builtin_interfaces/Time (sec may be negative, nanosec in [0, 1e9))."""
    sec, nanosec = divmod(int(stamp_ns), _NS_PER_S)
    if not -2 ** 31 <= sec < 2 ** 31:
        raise ValueError(f'stamp {stamp_ns} ns does not fit builtin_interfaces/Time')
    return Time(sec=sec, nanosec=nanosec)


def time_to_ns(stamp: Time) -> int:
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


def _header(stamp_ns: int, frame_id: str) -> Header:
    return Header(stamp=stamp_to_time(stamp_ns), frame_id=frame_id)


def _check_frame(msg, frame_id, what: str):
    if frame_id is not None and msg.header.frame_id != frame_id:
        raise MalformedMessage(f'{what}: header.frame_id is {msg.header.frame_id!r}, '
                               f'expected {frame_id!r}')


# --- yaw <-> quaternion -----------------------------------------------------------------
def quaternion_to_yaw(q: Quaternion) -> float:
    """Yaw of a rotation about z, in (-pi, pi]; MalformedMessage if it is not one."""
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    if not all(math.isfinite(v) for v in (x, y, z, w)):
        raise MalformedMessage(f'quaternion is not finite: {(x, y, z, w)}')
    if abs(x) > _QUAT_TOL or abs(y) > _QUAT_TOL:
        raise MalformedMessage(f'quaternion is not a rotation about z: x={x}, y={y}')
    if abs(math.hypot(z, w) - 1.0) > _QUAT_TOL:
        raise MalformedMessage(f'quaternion is not unit: norm {math.hypot(z, w)}')
    if w < 0.0:                               # q and -q are the same rotation
        z, w = -z, -w
    return 2.0 * math.atan2(z, w)


def yaw_to_quaternion(yaw: float) -> Quaternion:
    """Rotation about z by ``yaw``; ``quaternion_to_yaw`` returns ``yaw`` exactly if abs < pi."""
    yaw = float(yaw)
    z0, w0 = math.sin(0.5 * yaw), math.cos(0.5 * yaw)
    if w0 < 0.0:
        z0, w0 = -z0, -w0
    if abs(yaw) < math.pi and math.isfinite(yaw):
        for w in (w0, math.nextafter(w0, 0.0)):
            for z in (z0, math.nextafter(z0, math.inf), math.nextafter(z0, -math.inf)):
                if 2.0 * math.atan2(z, w) == yaw:
                    return Quaternion(x=0.0, y=0.0, z=z, w=w)
    return Quaternion(x=0.0, y=0.0, z=z0, w=w0)


def _embed_covariance(cov3: np.ndarray) -> np.ndarray:
    """(3, 3) covariance of (x, y, yaw) -> (36,) row-major 6x6 ROS pose covariance."""
    out = np.zeros((6, 6))
    out[np.diag_indices(6)] = UNUSED_AXIS_VARIANCE
    idx = np.array(POSE_AXES)
    out[np.ix_(idx, idx)] = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    return out.reshape(36)


def _extract_covariance(cov36) -> np.ndarray:
    a = np.asarray(cov36, dtype=np.float64).reshape(6, 6)
    idx = np.array(POSE_AXES)
    return a[np.ix_(idx, idx)].copy()


def _pose(x: float, y: float, yaw: float) -> Pose:
    return Pose(position=Point(x=float(x), y=float(y), z=0.0), orientation=yaw_to_quaternion(yaw))


# --- /wheel_speeds ----------------------------------------------------------------------
def wheel_speeds_to_msg(rec: WheelSpeeds, frame_id: str = 'base_link') -> JointState:
    omega = np.asarray(rec.omega, dtype=np.float64).reshape(2)
    return JointState(header=_header(rec.stamp_ns, frame_id), name=list(WHEEL_NAMES),
                      velocity=array.array('d', omega.tobytes()))


def wheel_speeds_from_msg(msg: JointState, frame_id: str | None = None) -> WheelSpeeds:
    """Velocities of 'wheel_right' and 'wheel_left', found by name."""
    _check_frame(msg, frame_id, 'wheel_speeds')
    names = list(msg.name)
    if len(msg.velocity) != len(names):
        raise MalformedMessage(f'wheel_speeds: {len(names)} names but {len(msg.velocity)} '
                               f'velocities')
    omega = np.empty(2)
    for i, wheel in enumerate(WHEEL_NAMES):
        if names.count(wheel) != 1:
            raise MalformedMessage(f'wheel_speeds: joint {wheel!r} appears {names.count(wheel)} '
                                   f'times in name={names}')
        omega[i] = msg.velocity[names.index(wheel)]
    return WheelSpeeds(stamp_ns=time_to_ns(msg.header.stamp), omega=omega)


# --- /inertial_delta --------------------------------------------------------------------
def inertial_to_msg(rec: InertialDelta, frame_id: str = 'map') -> PoseWithCovarianceStamped:
    """u_k as a map-frame pose increment stamped at its END time."""
    d = np.asarray(rec.delta, dtype=np.float64).reshape(3)
    msg = PoseWithCovarianceStamped(header=_header(rec.end_ns, frame_id))
    msg.pose.pose = _pose(d[0], d[1], d[2])
    msg.pose.covariance = _embed_covariance(rec.covariance)
    return msg


def inertial_from_msg(msg: PoseWithCovarianceStamped, dt_vis_ns: int,
                      frame_id: str | None = None) -> InertialDelta:
    """The increment over [stamp - dt_vis, stamp]."""
    _check_frame(msg, frame_id, 'inertial_delta')
    p = msg.pose.pose.position
    try:
        yaw = quaternion_to_yaw(msg.pose.pose.orientation)
    except MalformedMessage as e:
        raise MalformedMessage(f'inertial_delta: {e}') from None
    end = time_to_ns(msg.header.stamp)
    return InertialDelta(start_ns=end - int(dt_vis_ns), end_ns=end,
                         delta=np.array([p.x, p.y, yaw], dtype=np.float64),
                         covariance=_extract_covariance(msg.pose.covariance))


# --- point clouds (/bearings, /ground_truth/landmarks) ----------------------------------
_POINT_DTYPE = np.dtype({'names': ['x', 'y', 'z', 'id'], 'formats': ['<f8', '<f8', '<f8', '<u4'],
                         'offsets': [0, 8, 16, 24], 'itemsize': 28})
_POINT_FIELDS = (('x', 0, PointField.FLOAT64), ('y', 8, PointField.FLOAT64),
                 ('z', 16, PointField.FLOAT64), ('id', 24, PointField.UINT32))
_DATATYPE_SIZE = {PointField.INT8: 1, PointField.UINT8: 1, PointField.INT16: 2,
                  PointField.UINT16: 2, PointField.INT32: 4, PointField.UINT32: 4,
                  PointField.FLOAT32: 4, PointField.FLOAT64: 8}
_REQUIRED = (('x', PointField.FLOAT64, 'f8'), ('y', PointField.FLOAT64, 'f8'),
             ('id', PointField.UINT32, 'u4'))


_RANGE_DTYPE = np.dtype({'names': ['x', 'y', 'z', 'id', 'range'],
                         'formats': ['<f8', '<f8', '<f8', '<u4', '<f8'],
                         'offsets': [0, 8, 16, 24, 28], 'itemsize': 36})
_RANGE_FIELDS = _POINT_FIELDS + (('range', 28, PointField.FLOAT64),)


def points_to_cloud(stamp_ns: int, frame_id: str, ids, xy, ranges=None) -> PointCloud2:
    """Points (x, y, z=0) with uint32 ids in the contract's 28-byte little-endian layout; with
    ``ranges`` (M,) a fifth FLOAT64 field ``range`` (36 bytes per point)."""
    ids = np.asarray(ids).reshape(-1)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if ids.shape[0] != xy.shape[0]:
        raise ValueError(f'{ids.shape[0]} ids but {xy.shape[0]} points')
    if ids.size and (not np.issubdtype(ids.dtype, np.integer) or ids.min() < 0
                     or ids.max() > 2 ** 32 - 1):
        raise ValueError('point ids must be integers in [0, 2^32)')
    dtype, fields = _POINT_DTYPE, _POINT_FIELDS
    if ranges is not None:
        ranges = np.asarray(ranges, dtype=np.float64).reshape(-1)
        if ranges.shape[0] != ids.shape[0]:
            raise ValueError(f'{ids.shape[0]} ids but {ranges.shape[0]} ranges')
        dtype, fields = _RANGE_DTYPE, _RANGE_FIELDS
    pts = np.zeros(ids.size, dtype=dtype)
    pts['x'], pts['y'], pts['id'] = xy[:, 0], xy[:, 1], ids
    if ranges is not None:
        pts['range'] = ranges
    n = int(ids.size)
    return PointCloud2(
        header=_header(stamp_ns, frame_id), height=1, width=n,
        fields=[PointField(name=name, offset=off, datatype=dt, count=1)
                for name, off, dt in fields],
        is_bigendian=False, point_step=dtype.itemsize,
        row_step=dtype.itemsize * n, data=array.array('B', pts.tobytes()),
        is_dense=True)


def cloud_to_points(msg: PointCloud2) -> tuple[np.ndarray, np.ndarray]:
    """(ids (M,) int64, xy (M, 2) float64) of a cloud with fields x, y (FLOAT64), id (UINT32).

    Any field order, offsets, padding and byte order are accepted if they are consistent;
    every inconsistency raises MalformedMessage naming it.
    """
    ids, xy, _ = _read_cloud(msg, ())
    return ids, xy


_RANGE_TYPES = {PointField.FLOAT64: 'f8', PointField.FLOAT32: 'f4'}


def _read_cloud(msg: PointCloud2, optional) -> tuple:
    """``cloud_to_points`` plus the float fields named in ``optional`` that the cloud has
    (FLOAT64 or FLOAT32, count 1), as {name: (M,) float64}."""
    height, width = int(msg.height), int(msg.width)
    step, row_step = int(msg.point_step), int(msg.row_step)
    by_name = {}
    for f in msg.fields:
        if f.name in by_name:
            raise MalformedMessage(f'field {f.name!r} appears twice')
        by_name[f.name] = f
    for f in msg.fields:
        size = _DATATYPE_SIZE.get(f.datatype)
        if size is None:
            raise MalformedMessage(f'field {f.name!r} has unknown datatype {f.datatype}')
        if f.offset + size * max(1, f.count) > step:
            raise MalformedMessage(f'field {f.name!r} (offset {f.offset}, {size * f.count} bytes)'
                                   f' does not fit point_step {step}')
    order = '>' if msg.is_bigendian else '<'
    names, formats, offsets = [], [], []
    for name, datatype, fmt in _REQUIRED:
        f = by_name.get(name)
        if f is None:
            raise MalformedMessage(f'missing field {name!r} (fields: {sorted(by_name)})')
        if f.datatype != datatype:
            raise MalformedMessage(f'field {name!r} has datatype {f.datatype}, expected '
                                   f'{datatype}')
        if f.count != 1:
            raise MalformedMessage(f'field {name!r} has count {f.count}, expected 1')
        names.append(name)
        formats.append(order + fmt)
        offsets.append(int(f.offset))
    extra = []
    for name in optional:
        f = by_name.get(name)
        if f is None:
            continue
        if f.datatype not in _RANGE_TYPES or f.count != 1:
            raise MalformedMessage(f'field {name!r} has datatype {f.datatype} and count '
                                   f'{f.count}, expected FLOAT64 or FLOAT32 and 1')
        extra.append(name)
        names.append(name)
        formats.append(order + _RANGE_TYPES[f.datatype])
        offsets.append(int(f.offset))
    n = height * width
    if row_step < width * step:
        raise MalformedMessage(f'row_step {row_step} < width {width} * point_step {step}')
    if len(msg.data) != height * row_step:
        raise MalformedMessage(f'data has {len(msg.data)} bytes, expected height {height} * '
                               f'row_step {row_step} = {height * row_step}')
    if n == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), {e: np.zeros(0) for e in extra}
    raw = np.frombuffer(msg.data, dtype=np.uint8).reshape(height, row_step)[:, :width * step]
    dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': step})
    pts = np.frombuffer(np.ascontiguousarray(raw).tobytes(), dtype=dtype)
    xy = np.stack([pts['x'].astype(np.float64), pts['y'].astype(np.float64)], axis=1)
    return pts['id'].astype(np.int64), xy, {e: pts[e].astype(np.float64) for e in extra}


def bearings_to_msg(rec: BearingFrame, frame_id: str = 'base_link') -> PointCloud2:
    return points_to_cloud(rec.stamp_ns, frame_id, rec.ids, rec.bearings,
                           getattr(rec, 'ranges', None))


def bearings_from_msg(msg: PointCloud2, frame_id: str | None = None) -> BearingFrame:
    _check_frame(msg, frame_id, 'bearings')
    try:
        ids, xy, extra = _read_cloud(msg, ('range',))
    except MalformedMessage as e:
        raise MalformedMessage(f'bearings: {e}') from None
    return BearingFrame(stamp_ns=time_to_ns(msg.header.stamp), ids=ids, bearings=xy,
                        ranges=extra.get('range'))


def landmarks_to_cloud(stamp_ns: int, ids, positions, frame_id: str = 'map') -> PointCloud2:
    """Ground-truth landmark map (J, 2) as a cloud in the map frame."""
    return points_to_cloud(stamp_ns, frame_id, ids, positions)


# --- ground truth -----------------------------------------------------------------------
def truth_to_msg(rec: PoseTruth, frame_id: str = 'map') -> PoseStamped:
    p = np.asarray(rec.pose, dtype=np.float64)
    return PoseStamped(header=_header(rec.stamp_ns, frame_id), pose=_pose(p[0], p[1], p[2]))


def pose_from_msg(msg) -> tuple[int, np.ndarray]:
    """(stamp ns, [x, y, yaw]) of a PoseStamped or PoseWithCovarianceStamped; yaw wrapped."""
    pose = msg.pose.pose if isinstance(msg, PoseWithCovarianceStamped) else msg.pose
    yaw = quaternion_to_yaw(pose.orientation)
    return time_to_ns(msg.header.stamp), np.array([pose.position.x, pose.position.y, yaw])


def truth_from_msg(msg: PoseStamped) -> PoseTruth:
    stamp, pose = pose_from_msg(msg)
    return PoseTruth(stamp_ns=stamp, pose=pose)


# --- estimates --------------------------------------------------------------------------
def estimate_to_pose_msg(est, frame_id: str = 'map') -> PoseWithCovarianceStamped:
    """z_hat_k with Pi_zz embedded in the 6x6 covariance; the heading is published wrapped."""
    z = np.asarray(est.pose, dtype=np.float64)
    msg = PoseWithCovarianceStamped(header=_header(est.stamp_ns, frame_id))
    msg.pose.pose = _pose(z[0], z[1], z[2])
    msg.pose.covariance = _embed_covariance(est.pose_covariance)
    return msg


def pose_covariance_from_msg(msg: PoseWithCovarianceStamped) -> np.ndarray:
    """The (x, y, yaw) block of a 6x6 pose covariance."""
    return _extract_covariance(msg.pose.covariance)


def estimate_to_pose_stamped(est, frame_id: str = 'map') -> PoseStamped:
    z = np.asarray(est.pose, dtype=np.float64)
    return PoseStamped(header=_header(est.stamp_ns, frame_id), pose=_pose(z[0], z[1], z[2]))


def path_msg(poses: Iterable[PoseStamped], stamp_ns: int, frame_id: str = 'map') -> Path:
    return Path(header=_header(stamp_ns, frame_id), poses=list(poses))


def covariance_ellipses(covs: np.ndarray, sigma: float) -> np.ndarray:
    """(n, 3) [major diameter, minor diameter, yaw of the major axis] of the sigma-ellipses of
    (n, 2, 2) covariances: diameters 2 sigma sqrt(eig), yaw from the principal eigenvector,
    in (-pi/2, pi/2]. In 2D the k-sigma ellipse holds 1 - exp(-k^2 / 2) of the probability
    mass (k = 2: 86.5%, k = 3: 98.9%)."""
    c = np.asarray(covs, dtype=np.float64).reshape(-1, 2, 2)
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    lam, vec = np.linalg.eigh(c)                      # ascending eigenvalues
    lam = np.clip(lam, 0.0, None)
    yaw = np.arctan2(vec[:, 1, 1], vec[:, 0, 1])
    yaw = np.where(yaw <= -np.pi / 2, yaw + np.pi, np.where(yaw > np.pi / 2, yaw - np.pi, yaw))
    return np.stack([2.0 * sigma * np.sqrt(lam[:, 1]), 2.0 * sigma * np.sqrt(lam[:, 0]), yaw],
                    axis=1)


def covariance_ellipse(cov: np.ndarray, sigma: float) -> tuple[float, float, float]:
    """(major diameter, minor diameter, yaw) of one 2x2 covariance (see covariance_ellipses)."""
    major, minor, yaw = covariance_ellipses(cov, sigma)[0]
    return float(major), float(minor), float(yaw)


def marker_id(landmark_id: int) -> int:
    """Marker id (int32) of a landmark id (uint32): equal below 2^31, two's complement above
    (a bijection, so ids stay unique and stable)."""
    j = int(landmark_id)
    if not 0 <= j < 2 ** 32:
        raise ValueError(f'landmark id {j} is not a uint32')
    return j - 2 ** 32 if j >= 2 ** 31 else j


_SPHERE_COLOR = ColorRGBA(r=0.1, g=0.4, b=1.0, a=1.0)
_ELLIPSE_COLOR = ColorRGBA(r=1.0, g=0.55, b=0.0, a=0.35)
_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def landmark_markers(est, sigma: float = 2.0, frame_id: str = 'map',
                     delete_all: bool = False) -> MarkerArray:
    """SPHERE + covariance CYLINDER per known landmark (ADD, which is MODIFY for an existing
    ns/id); ``delete_all`` prepends one DELETEALL (empty ns: clears every namespace)."""
    header = _header(est.stamp_ns, frame_id)
    markers = []
    if delete_all:
        markers.append(Marker(header=header, ns='', id=0, action=Marker.DELETEALL))
    ellipses = covariance_ellipses(est.landmark_covariances, sigma)
    for j, l, (major, minor, yaw) in zip(est.landmark_ids.tolist(), est.landmarks.tolist(),
                                         ellipses.tolist()):
        mid = marker_id(j)
        for ns, kind, color, q, scale in (
                (LANDMARK_NS, Marker.SPHERE, _SPHERE_COLOR, _IDENTITY,
                 (LANDMARK_DIAMETER, LANDMARK_DIAMETER, LANDMARK_DIAMETER)),
                (ELLIPSE_NS, Marker.CYLINDER, _ELLIPSE_COLOR, yaw_to_quaternion(yaw),
                 (major, minor, ELLIPSE_HEIGHT))):
            mk = Marker(header=header, ns=ns, id=mid, type=kind, action=Marker.ADD, color=color)
            mk.pose = Pose(position=Point(x=l[0], y=l[1], z=0.0), orientation=q)
            mk.scale = Vector3(x=scale[0], y=scale[1], z=scale[2])
            markers.append(mk)
    return MarkerArray(markers=markers)


# --- diagnostics ------------------------------------------------------------------------
LEVELS = {'OK': DiagnosticStatus.OK, 'WARN': DiagnosticStatus.WARN,
          'ERROR': DiagnosticStatus.ERROR, 'STALE': DiagnosticStatus.STALE}


def diagnostics_msg(stamp_ns: int, name: str, level: str, message: str,
                    values: Mapping[str, object], hardware_id: str = '') -> DiagnosticArray:
    """One DiagnosticStatus; values are formatted with str() (floats with repr precision)."""
    status = DiagnosticStatus(level=LEVELS[level], name=name, message=message,
                              hardware_id=hardware_id,
                              values=[KeyValue(key=str(k), value=str(v))
                                      for k, v in values.items()])
    return DiagnosticArray(header=Header(stamp=stamp_to_time(stamp_ns)), status=[status])


def diagnostics_values(msg: DiagnosticArray, name_prefix: str = '') -> dict[str, str]:
    """Key -> value of the first status whose name starts with ``name_prefix``."""
    for status in msg.status:
        if status.name.startswith(name_prefix):
            return {kv.key: kv.value for kv in status.values}
    return {}

