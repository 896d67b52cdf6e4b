"""Score the estimates in a bag against the ground truth in the same bag.

Works on any MCAP holding the estimator's outputs and the simulator's truth: a live recording
(``main_job``, ``record``) or the output of ``run_bag`` (which copies the truth topics in).
A bag tool (it reads only the bag), so ``run_bag`` can print it; the simulation studies that
score in-process runs are ``eval``.

* Poses: ``/bcmhe/pose`` and ``/ground_truth/pose`` are paired by header stamp (exactly; the
  estimator stamps z_hat_k with t_k, the simulator the truth with t_k). Position error is the
  planar distance, heading error ``|wrap(theta_hat - theta)|``. "final" is the newest paired
  tick (not a tail average, unlike ``RunResult.summary``).
* Landmarks: the last ``/bcmhe/landmarks`` array in log-time order (the map after the last
  drawn tick: the topic is keep_last 1 reliable, so the newest arrives last); its SPHERE markers of ns ``landmarks`` (marker id = landmark id) against the
  ``/ground_truth/landmarks`` cloud; the mean distance over the landmarks in both.
* Latency: the estimator publishes no per-tick latency list, only ``tick_latency_p50_ms`` and
  ``tick_latency_max_ms`` over its recent ticks (``ros.estimate_messages.LATENCY_WINDOW``) in
  ``/diagnostics``; the last status named ``bcmhe_estimator...`` with finite values is used.

Never imports rclpy's node layer; reading uses ``mcap_io.read_messages`` (no DDS).
"""
from __future__ import annotations

import math
import os
from typing import Optional

import numpy as np
from rclpy.serialization import deserialize_message
from visualization_msgs.msg import Marker

from ..core.angles import wrap_angle
from ..ros import conversions as conv
from ..ros import topics
from .mcap_io import get_message_class, read_messages, read_raw_messages

POSE_TOPIC, LANDMARKS_TOPIC, DIAGNOSTICS_TOPIC = (
    topics.ESTIMATE_POSE.name, topics.ESTIMATE_LANDMARKS.name, topics.DIAGNOSTICS.name)
TRUTH_POSE_TOPIC = topics.GROUND_TRUTH_POSE.name
TRUTH_LANDMARKS_TOPIC = topics.GROUND_TRUTH_LANDMARKS.name
ESTIMATOR_STATUS_PREFIX = topics.ESTIMATOR_NODE


def _landmark_id(marker_id: int) -> int:
    """Inverse of ``conversions.marker_id`` (int32 two's complement -> uint32)."""
    return int(marker_id) + 2 ** 32 if marker_id < 0 else int(marker_id)


def _float(text: Optional[str]) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def evaluate_bag(path) -> dict:
    """Errors of the bag's estimates against its ground truth (keys: see format_summary).

    Values that cannot be computed (no truth, no landmarks, no diagnostics) are NaN / None.
    """
    path = os.fspath(path)
    estimates, truth = {}, {}
    truth_map = None
    last_status = None
    for topic, _type, msg, _log, _pub in read_messages(
            path, [POSE_TOPIC, TRUTH_POSE_TOPIC, TRUTH_LANDMARKS_TOPIC, DIAGNOSTICS_TOPIC]):
        if topic == POSE_TOPIC:
            stamp, pose = conv.pose_from_msg(msg)
            estimates[stamp] = pose
        elif topic == TRUTH_POSE_TOPIC:
            stamp, pose = conv.pose_from_msg(msg)
            truth[stamp] = pose
        elif topic == TRUTH_LANDMARKS_TOPIC:
            truth_map = msg
        elif topic == DIAGNOSTICS_TOPIC:
            for status in msg.status:
                if status.name.startswith(ESTIMATOR_STATUS_PREFIX):
                    last_status = status

    # Only the last marker array is deserialized (a run has one per tick, each the whole map).
    last_markers = None
    for _topic, type_name, data, _log, _pub in read_raw_messages(path, [LANDMARKS_TOPIC]):
        last_markers = (type_name, data)
    if last_markers is not None:
        last_markers = deserialize_message(last_markers[1], get_message_class(last_markers[0]))

    paired = sorted(set(estimates) & set(truth))
    out = {'bag': path, 'ticks': len(estimates), 'paired_ticks': len(paired),
           'has_ground_truth': bool(truth)}
    if paired:
        est = np.stack([estimates[s] for s in paired])
        tru = np.stack([truth[s] for s in paired])
        pos = np.linalg.norm(est[:, :2] - tru[:, :2], axis=1)
        heading = np.abs(wrap_angle(est[:, 2] - tru[:, 2]))
        out.update(final_stamp_ns=int(paired[-1]), final_position_error_m=float(pos[-1]),
                   mean_position_error_m=float(pos.mean()),
                   max_position_error_m=float(pos.max()),
                   final_heading_error_rad=float(heading[-1]))
    else:
        out.update(final_stamp_ns=None, final_position_error_m=math.nan,
                   mean_position_error_m=math.nan, max_position_error_m=math.nan,
                   final_heading_error_rad=math.nan)

    spheres = _spheres(last_markers)
    out['landmarks_known'] = len(spheres)
    errors = []
    if truth_map is not None and spheres:
        ids, xy = conv.cloud_to_points(truth_map)
        true_xy = {int(j): p for j, p in zip(ids.tolist(), xy)}
        errors = [math.hypot(l[0] - true_xy[j][0], l[1] - true_xy[j][1])
                  for j, l in spheres.items() if j in true_xy]
    out['landmarks_scored'] = len(errors)
    out['final_landmark_error_m'] = float(np.mean(errors)) if errors else math.nan

    values = {kv.key: kv.value for kv in last_status.values} if last_status else {}
    out['diagnostics_ticks'] = int(values['ticks']) if 'ticks' in values else None
    out['latency_p50_ms'] = _float(values.get('tick_latency_p50_ms'))
    out['latency_max_ms'] = _float(values.get('tick_latency_max_ms'))
    out['diagnostics_message'] = last_status.message if last_status else None
    return out


def _spheres(markers) -> dict:
    """Landmark id -> (x, y) of the landmark spheres of a MarkerArray (None: {})."""
    if markers is None:
        return {}
    return {_landmark_id(m.id): (m.pose.position.x, m.pose.position.y) for m in markers.markers
            if m.ns == conv.LANDMARK_NS and m.type == Marker.SPHERE and m.action == Marker.ADD}


def final_landmarks(path) -> dict:
    """Landmark id -> (x, y) of the last landmark marker array in a bag of estimates."""
    last = None
    for _topic, type_name, data, _log, _pub in read_raw_messages(os.fspath(path),
                                                                 [LANDMARKS_TOPIC]):
        last = (type_name, data)
    return _spheres(deserialize_message(last[1], get_message_class(last[0]))) if last else {}


def _fmt(value: float, digits: int = 4) -> str:
    return 'n/a' if value is None or not math.isfinite(value) else f'{value:.{digits}f}'


def format_summary(result: dict) -> str:
    """A few lines for a terminal."""
    r = result
    lines = [f'bag: {r["bag"]}',
             f'ticks: {r["ticks"]} estimates, {r["paired_ticks"]} paired with ground truth']
    if r['paired_ticks']:
        lines += [f'position error [m]: final {_fmt(r["final_position_error_m"])}, '
                  f'mean {_fmt(r["mean_position_error_m"])}, '
                  f'max {_fmt(r["max_position_error_m"])}',
                  f'heading error [rad]: final {_fmt(r["final_heading_error_rad"])}']
    elif not r['has_ground_truth']:
        lines.append('position/heading error: n/a (no /ground_truth/pose in the bag)')
    lines.append(f'landmark error [m]: final mean {_fmt(r["final_landmark_error_m"])} over '
                 f'{r["landmarks_scored"]} of {r["landmarks_known"]} mapped landmarks')
    if math.isfinite(r['latency_p50_ms']):
        lines.append(f'tick latency [ms]: p50 {_fmt(r["latency_p50_ms"], 2)}, '
                     f'max {_fmt(r["latency_max_ms"], 2)} (estimator /diagnostics, '
                     f'{r["diagnostics_ticks"]} ticks)')
    elif r['diagnostics_ticks'] is not None:
        lines.append('tick latency: n/a (the estimator /diagnostics in the bag carry none)')
    else:
        lines.append('tick latency: n/a (no estimator /diagnostics in the bag)')
    if r.get('diagnostics_message') not in (None, 'ok'):
        lines.append(f'estimator status: {r["diagnostics_message"]}')
    return '\n'.join(lines)
