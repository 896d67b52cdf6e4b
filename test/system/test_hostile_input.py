"""One hostile message in the middle of a valid circle stream, then 20 valid ticks, into a
running estimator_node (in-process, DDS on loopback): every tick is still published, finite
and with a positive definite covariance, and /diagnostics counts what was rejected. The bad
message is a bearing frame, or a wheel-speed sample or inertial increment of 1e155 (finite,
so only the max_speed gate catches it before the estimator)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from bcmhe_ros.core.measurements import BearingFrame, WheelSpeeds
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.ros import conversions as conv
from bcmhe_ros.ros import topics
from bcmhe_ros.ros.estimator_node import EstimatorNode
from sim_ros import Simulator, load_scenario
from support import settings_parameters, spin_until
from test_nodes import Probe

BAD_TICK = 8
GOOD_AFTER = 20


def _huge(magnitude):
    def make(y):
        Y = y.bearings.copy()
        Y[0] = (magnitude, magnitude)
        return conv.bearings_to_msg(BearingFrame(y.stamp_ns, y.ids, Y))
    return make


def _big_endian(y):
    msg = conv.bearings_to_msg(y)
    msg.is_bigendian = True            # little-endian data read as big-endian: garbage values
    return msg


def _burst(y):
    extra = 20_000
    angles = np.random.default_rng(0).uniform(-np.pi, np.pi, extra)
    ids = np.concatenate([y.ids, 100_000 + np.arange(extra)])
    Y = np.concatenate([y.bearings, np.stack([np.cos(angles), np.sin(angles)], axis=1)])
    return conv.bearings_to_msg(BearingFrame(y.stamp_ns, ids, Y))


def _huge_wheels(w):
    return conv.wheel_speeds_to_msg(WheelSpeeds(w.stamp_ns, np.array([1e155, 1e155])))


def _huge_inertial(u):
    return conv.inertial_to_msg(dataclasses.replace(u, delta=np.array([1e155, 0.0, 0.0])))


CASES = {'norm_1e155': (_huge(1e155), {'points_bad_norm': 1}),
         'norm_1e120': (_huge(1e120), {'points_bad_norm': 1}),
         'big_endian': (_big_endian, None),
         'burst_20000': (_burst, None),
         'wheels_1e155': (_huge_wheels, {'wheel_speeds_implausible': 1, 'odometry_gaps': 1,
                                         'estimator_restored': 0}),
         'inertial_1e155': (_huge_inertial, {'inertial_implausible': 1, 'inertial_missing': 1,
                                             'estimator_restored': 0})}
"""case -> (the bad message made from the tick's own record, counters it must leave)."""


@pytest.mark.parametrize('case', list(CASES))
def test_one_bad_message_then_20_good_ticks(context, case):
    make_bad, expected = CASES[case]
    cfg = load_scenario('circle', {'duration': (BAD_TICK + GOOD_AFTER) * 0.1})
    settings = settings_for_scenario(cfg)
    ticks = Simulator(cfg).run()
    n = len(ticks)
    est = EstimatorNode(context=context, parameter_overrides=[
        *settings_parameters(settings), Parameter('diagnostics_period', value=0.2)])
    probe = Probe(Node('probe', context=context))
    feeder = Node('feeder', context=context)
    pubs = {t.stream: feeder.create_publisher(t.msg_class, t.relative, t.qos)
            for t in topics.MEASUREMENTS}
    executor = SingleThreadedExecutor(context=context)
    for node in (est, probe.node, feeder):
        executor.add_node(node)
    try:
        spin_until(executor, lambda: all(p.get_subscription_count() >= 1 for p in pubs.values())
                   and est.pose_pub.get_subscription_count() >= 1
                   and est.diagnostics_pub.get_subscription_count() >= 1, 20.0, 'discovery')
        bad = case.split('_')[0]
        for t in ticks:
            for i, w in enumerate(t.odometry):
                pubs['wheel_speeds'].publish(make_bad(w) if (bad, t.k, i) == ('wheels', BAD_TICK, 4)
                                             else conv.wheel_speeds_to_msg(w))
            if t.inertial is not None:
                pubs['inertial'].publish(make_bad(t.inertial) if (bad, t.k) == ('inertial', BAD_TICK)
                                         else conv.inertial_to_msg(t.inertial))
            pubs['bearings'].publish(make_bad(t.bearings) if t.k == BAD_TICK and bad not in
                                     ('wheels', 'inertial') else conv.bearings_to_msg(t.bearings))
            executor.spin_once(timeout_sec=0.0)
        spin_until(executor, lambda: len(probe.poses) >= n
                   and probe.last_diagnostics().get('ticks') == str(n), 60.0,
                   f'{n} poses and diagnostics of {n} ticks')
        assert est.context.ok()
    finally:
        executor.shutdown()
        for node in (feeder, probe.node, est):
            node.destroy_node()
    stamps = [conv.time_to_ns(m.header.stamp) for m in probe.poses]
    assert stamps == [t.bearings.stamp_ns for t in ticks]         # every tick, in order
    for msg in probe.poses[BAD_TICK:]:
        p = msg.pose.pose
        assert all(math.isfinite(v) for v in (p.position.x, p.position.y, p.orientation.z,
                                               p.orientation.w, *msg.pose.covariance))
        np.linalg.cholesky(conv.pose_covariance_from_msg(msg))  # SPD
    err = np.linalg.norm(conv.pose_from_msg(probe.poses[-1])[1][:2] - ticks[-1].truth.pose[:2])
    assert err < 0.08
    d = probe.last_diagnostics()
    assert int(d['estimator_failed']) == 0 and int(d['callback_errors']) == 0
    assert int(d['estimates_nonfinite']) == 0
    if expected:
        assert {k: int(d[k]) for k in expected} == expected
    if case == 'big_endian':
        assert int(d['points_dropped']) >= 1
    if case == 'burst_20000':
        assert int(d['points_over_cap']) == ticks[BAD_TICK].bearings.ids.size + 20_000 - 1000
        for key in ('receive_to_publish_p50_ms', 'receive_to_publish_max_ms',
                    'queue_delay_max_ms', 'backlog_ticks', 'visualization_last_ms'):
            assert key in d
        assert float(d['receive_to_publish_max_ms']) > 0.0
