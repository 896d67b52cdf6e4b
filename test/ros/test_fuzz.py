"""Property-based fuzzing (hypothesis) of the message conversions and the TickAssembler.

Random PointCloud2 / JointState / PoseWithCovarianceStamped field values, random stamps and
random orders, through the same path the node uses (``ros.measurement_input``): no exception
other than the documented MalformedMessage ever comes out, every estimate is finite with a
positive definite covariance, and the counters add up.

Budget: ``BCMHE_FUZZ_EXAMPLES`` examples per property (default 25, derandomised, so CI is
repeatable); the long run is

    BCMHE_FUZZ_EXAMPLES=2000 BCMHE_FUZZ_RANDOM=1 .venv/bin/python -m pytest -q test/ros/test_fuzz.py
"""
from __future__ import annotations

import array
import dataclasses
import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sensor_msgs.msg import JointState, PointCloud2, PointField

from bcmhe_ros.core.guard import estimate_is_sound
from bcmhe_ros.core.tick_assembler import STREAMS, TickAssembler
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.ros import conversions as conv
from bcmhe_ros.ros.measurement_input import MeasurementInput
from sim_ros import Simulator, load_scenario
from support import stream_records

EXAMPLES = int(os.environ.get('BCMHE_FUZZ_EXAMPLES', '25'))
FUZZ = settings(max_examples=EXAMPLES, deadline=None,
                derandomize=not os.environ.get('BCMHE_FUZZ_RANDOM'),
                report_multiple_bugs=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
WILD = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                 st.sampled_from([0.0, 1e-300, 1e155, -1e155, 1e300, np.nan, np.inf]))
HOUR_NS = 3600 * 10 ** 9

CFG = load_scenario('circle', {'duration': 1.5})
SETTINGS = settings_for_scenario(CFG, horizon=3)
RECORDS = stream_records(Simulator(CFG).run())


# --- conversions -------------------------------------------------------------------------
@FUZZ
@given(data=st.binary(max_size=400), width=st.integers(0, 20), height=st.integers(0, 3),
       step=st.integers(0, 64), row_step=st.integers(0, 600), big=st.booleans(),
       fields=st.lists(st.tuples(st.sampled_from(['x', 'y', 'z', 'id', 'rgb', 'x']),
                                 st.integers(0, 70), st.integers(0, 10), st.integers(0, 3)),
                       max_size=6))
def test_any_point_cloud_converts_or_is_malformed(data, width, height, step, row_step, big,
                                                  fields):
    msg = PointCloud2(height=height, width=width, point_step=step, row_step=row_step,
                      is_bigendian=big, data=array.array('B', data),
                      fields=[PointField(name=n, offset=o, datatype=d, count=c)
                              for n, o, d, c in fields])
    msg.header.frame_id = 'base_link'
    try:
        rec = conv.bearings_from_msg(msg, 'base_link')
    except conv.MalformedMessage:
        return
    assert rec.ids.shape == (rec.bearings.shape[0],) and rec.bearings.shape[1:] == (2,)


@FUZZ
@given(names=st.lists(st.sampled_from(['wheel_right', 'wheel_left', 'x', '']), max_size=4),
       velocity=st.lists(WILD, max_size=4), sec=st.integers(-2 ** 31, 2 ** 31 - 1),
       nanosec=st.integers(0, 10 ** 9 - 1))
def test_any_joint_state_converts_or_is_malformed(names, velocity, sec, nanosec):
    msg = JointState(name=names, velocity=velocity)
    msg.header.frame_id = 'base_link'
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    try:
        rec = conv.wheel_speeds_from_msg(msg, 'base_link')
    except conv.MalformedMessage:
        return
    assert rec.omega.shape == (2,)


@FUZZ
@given(q=st.tuples(WILD, WILD, WILD, WILD), p=st.tuples(WILD, WILD, WILD),
       cov=st.lists(WILD, min_size=36, max_size=36))
def test_any_pose_with_covariance_converts_or_is_malformed(q, p, cov):
    msg = conv.inertial_to_msg(next(r for s, r in RECORDS if s == 'inertial'))
    o, pos = msg.pose.pose.orientation, msg.pose.pose.position
    o.x, o.y, o.z, o.w = q
    pos.x, pos.y, pos.z = p
    msg.pose.covariance = array.array('d', cov)
    try:
        rec = conv.inertial_from_msg(msg, 10 ** 8, 'map')
    except conv.MalformedMessage:
        return
    assert rec.delta.shape == (3,) and abs(rec.delta[2]) <= np.pi


# --- the assembler, fed messages in random orders --------------------------------------------
ACTIONS = st.sampled_from(['keep'] * 6 + ['drop', 'twice', 'shift', 'back', 'value', 'frame',
                                          'big_endian', 'hour'])
# 'hour': +1 h on one message, a glitch the time-jump check drops (core.tick_assembler).


def _mutate(stream, rec, action, value, shift):
    """(message) of ``rec`` after ``action``."""
    to_msg = {'wheel_speeds': conv.wheel_speeds_to_msg, 'inertial': conv.inertial_to_msg,
              'bearings': conv.bearings_to_msg}[stream]
    stamp_field = 'end_ns' if stream == 'inertial' else 'stamp_ns'
    if action in ('shift', 'hour', 'back'):
        delta = {'shift': shift, 'hour': HOUR_NS, 'back': -abs(shift) - 10 ** 8}[action]
        changes = {stamp_field: getattr(rec, stamp_field) + delta}
        if stream == 'inertial':
            changes['start_ns'] = rec.start_ns + delta
        rec = dataclasses.replace(rec, **changes)
    if action == 'value':
        if stream == 'wheel_speeds':
            rec = dataclasses.replace(rec, omega=np.array([value, rec.omega[1]]))
        elif stream == 'inertial':
            rec = dataclasses.replace(rec, delta=np.array([value, rec.delta[1], rec.delta[2]]))
        elif rec.ids.size:
            Y = rec.bearings.copy()
            Y[0, 0] = value
            rec = dataclasses.replace(rec, bearings=Y)
    msg = to_msg(rec)
    if action == 'frame':
        msg.header.frame_id = 'elsewhere'
    if action == 'big_endian' and stream == 'bearings':
        msg.is_bigendian = True
    return msg


@FUZZ
@given(actions=st.lists(ACTIONS, min_size=len(RECORDS), max_size=len(RECORDS)),
       values=st.lists(WILD, min_size=len(RECORDS), max_size=len(RECORDS)),
       shifts=st.lists(st.integers(-3 * 10 ** 8, 3 * 10 ** 8), min_size=len(RECORDS),
                       max_size=len(RECORDS)),
       swaps=st.lists(st.integers(0, len(RECORDS) - 2), max_size=40))
def test_assembler_survives_random_streams(actions, values, shifts, swaps):
    msgs = []
    for (stream, rec), action, value, shift in zip(RECORDS, actions, values, shifts):
        if action == 'drop':
            continue
        msg = _mutate(stream, rec, action, value, shift)
        msgs += [(stream, msg)] * (2 if action == 'twice' else 1)
    for i in swaps:                                  # reorder, across and within streams
        if i + 1 < len(msgs):
            msgs[i], msgs[i + 1] = msgs[i + 1], msgs[i]
    with TickAssembler(SETTINGS) as a:
        feed = MeasurementInput(a)
        out = []
        for stream, msg in msgs:
            out += feed.add(stream, msg)
        out += a.flush()
        c = a.counters
    assert all(estimate_is_sound(e) for e in out)
    stamps = [e.stamp_ns for e in out]
    assert stamps == sorted(set(stamps))             # one estimate per tick, in order
    assert c['ticks'] == len(out)        # a tick the guard had to skip is not counted
    for s in STREAMS:
        assert c[f'{s}_received'] == sum(1 for stream, _ in msgs if stream == s)
        kinds = [k for k in c if k.startswith(s + '_') and k not in
                 (f'{s}_received', f'{s}_rejected', f'{s}_before_start', 'inertial_unused',
                  'inertial_missing', 'bearings_missing')]
        assert c[f'{s}_rejected'] == sum(c[k] for k in kinds), (s, c)
    assert c['stamp_backwards'] == sum(c[f'{s}_backwards'] for s in STREAMS)
    assert c['points_dropped'] == sum(c[k] for k in (
        'points_nonfinite', 'points_zero', 'points_duplicate_id', 'points_outside_fov',
        'points_bad_norm', 'points_over_cap'))
