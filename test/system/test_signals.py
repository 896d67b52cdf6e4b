"""SIGINT and SIGTERM end every process cleanly (exit 0, no traceback, no rcl error), also in
the middle of a slow callback: estimator_node while it runs a 20,000-landmark tick and draws
its markers, and replay --fast while it waits for subscribers."""
from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from rclpy.node import Node

from bcmhe_ros.core.measurements import BearingFrame
from bcmhe_ros.ros import conversions as conv
from bcmhe_ros.ros import topics
from sim_ros import Simulator, load_scenario
from support import REPO, child_env, spin_until

BAD_WORDS = ('Traceback', 'RCLError', 'context is invalid', 'Failed to publish')


def _burst(y, extra=20_000):
    angles = np.random.default_rng(0).uniform(-np.pi, np.pi, extra)
    ids = np.concatenate([y.ids, 100_000 + np.arange(extra)])
    Y = np.concatenate([y.bearings, np.stack([np.cos(angles), np.sin(angles)], axis=1)])
    return conv.bearings_to_msg(BearingFrame(y.stamp_ns, ids, Y))


@pytest.mark.parametrize('sig, workers', [(signal.SIGINT, 1), (signal.SIGTERM, 1),
                                          (signal.SIGINT, 2), (signal.SIGTERM, 2)])
def test_estimator_node_stops_cleanly_during_a_slow_callback(context, sig, workers):
    """With 2 workers the burst tick runs its landmark blocks on the pool, whose thread
    spins in C: the signal must still end the process cleanly."""
    proc = subprocess.Popen(
        [sys.executable, '-m', 'bcmhe_ros.ros.estimator_node', '--ros-args',
         '-p', 'max_frame_points:=30000', '-p', f'workers:={workers}'], cwd=REPO,
        env=child_env(PYTHONFAULTHANDLER='1'),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    feeder = Node('feeder', context=context)
    pubs = {t.stream: feeder.create_publisher(t.msg_class, t.relative, t.qos)
            for t in topics.MEASUREMENTS}
    from rclpy.executors import SingleThreadedExecutor
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(feeder)
    try:
        spin_until(executor, lambda: all(p.get_subscription_count() >= 1
                                         for p in pubs.values()), 30.0, 'the estimator')
        ticks = Simulator(load_scenario('circle', {'duration': 1.0})).run()
        for t in ticks[:6]:
            for w in t.odometry:
                pubs['wheel_speeds'].publish(conv.wheel_speeds_to_msg(w))
            if t.inertial is not None:
                pubs['inertial'].publish(conv.inertial_to_msg(t.inertial))
            pubs['bearings'].publish(_burst(t.bearings) if t.k == 3
                                     else conv.bearings_to_msg(t.bearings))
        time.sleep(1.0)                 # lands inside the burst tick or its marker array
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
        executor.shutdown()
        feeder.destroy_node()
    assert proc.returncode == 0, out
    assert not any(w in out for w in BAD_WORDS), out
    assert 'stopping after' in out and 'published:' in out


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_replay_fast_without_subscribers_stops_cleanly(sim_bag, sig):
    proc = subprocess.Popen([sys.executable, '-m', 'bcmhe_ros.bag.replay', str(sim_bag),
                             '--fast'], cwd=REPO, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    time.sleep(2.0)                     # waiting for a subscriber that never comes
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert not any(w in out for w in BAD_WORDS), out
    assert 'replayed 0 messages' in out
