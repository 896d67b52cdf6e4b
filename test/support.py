"""Helpers shared by the test folders (imported as ``support``: test/conftest.py puts this
folder on sys.path). Waits poll a condition until a deadline; nothing sleeps to synchronise."""
from __future__ import annotations

import ast
import dataclasses
import os
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'bcmhe_ros'
SOURCE_DIRS = ('bcmhe_ros', 'sim_ros')


def child_env(**extra: str) -> dict:
    """The environment of a child process: this run's DDS isolation (conftest) and the repo
    on PYTHONPATH."""
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(p for p in (str(REPO), env.get('PYTHONPATH')) if p)
    env.update(extra)
    return env


def spin_until(executor, condition, timeout_s: float, what: str):
    """Spin ``executor`` until ``condition()``; fail the test after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {what}')
        executor.spin_once(timeout_sec=0.05)


def poll_until(condition, timeout_s: float, what: str, step_s: float = 0.2):
    """Poll another process's progress (files, exit codes) until ``condition()``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f'timed out after {timeout_s} s waiting for {what}')
        time.sleep(step_s)


def stream_records(ticks) -> list:
    """(stream, record) of simulator ticks in the order sim_node publishes them."""
    seq = []
    for t in ticks:
        seq += [('wheel_speeds', w) for w in t.odometry]
        if t.inertial is not None:
            seq.append(('inertial', t.inertial))
        seq.append(('bearings', t.bearings))
    return seq


def settings_parameters(settings) -> list:
    """rclpy Parameters of every EstimatorSettings field (tuples as float lists)."""
    from rclpy.parameter import Parameter

    return [Parameter(f.name, value=[float(x) for x in v] if isinstance(v, tuple) else v)
            for f in dataclasses.fields(settings) for v in [getattr(settings, f.name)]]


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec


def raw_by_stamp(path, topic) -> dict:
    """header stamp -> CDR bytes of every message of ``topic`` in a bag."""
    from bcmhe_ros.bag.mcap_io import read_messages, read_raw_messages

    return {stamp_ns(msg): data for (_t, _ty, msg, _l, _p), (_t2, _ty2, data, _l2, _p2)
            in zip(read_messages(path, [topic]), read_raw_messages(path, [topic]))}


def last_message(path, topic):
    from bcmhe_ros.bag.mcap_io import read_messages

    msgs = [m for _t, _ty, m, _l, _p in read_messages(path, [topic])]
    return msgs[-1] if msgs else None


def write_sim_bag(path, scenario: str = 'circle', duration: float = 3.0, seed: int = 0,
                  chunk_size: int = 128 * 1024, inertial: bool = True) -> Path:
    """An MCAP of a simulated run's measurement and ground-truth topics, as sim_node and record
    would produce it (log time = the header stamp), without DDS. ``inertial=False`` leaves out
    the /inertial_delta topic (a robot without an inertial source)."""
    from bcmhe_ros.bag.mcap_io import McapWriter
    from bcmhe_ros.ros import conversions as conv
    from bcmhe_ros.ros import topics
    from sim_ros import Simulator, load_scenario

    sim = Simulator(load_scenario(scenario, {'duration': duration}), seed=seed)
    with McapWriter(path, chunk_size=chunk_size, flush_interval_s=None) as w:
        for t in (*topics.MEASUREMENTS, *topics.GROUND_TRUTH):
            if inertial or t is not topics.INERTIAL_DELTA:
                w.add_topic(t.name, t.type, t.qos)
        t0 = sim.cfg.t0_ns
        w.write(topics.GROUND_TRUTH_LANDMARKS.name,
                conv.landmarks_to_cloud(t0, sim.landmark_ids, sim.landmarks), t0)
        for tick in sim.ticks():
            for sample in tick.odometry:
                w.write(topics.WHEEL_SPEEDS.name, conv.wheel_speeds_to_msg(sample),
                        sample.stamp_ns)
            stamp = tick.bearings.stamp_ns
            if inertial and tick.inertial is not None:
                w.write(topics.INERTIAL_DELTA.name, conv.inertial_to_msg(tick.inertial), stamp)
            w.write(topics.BEARINGS.name, conv.bearings_to_msg(tick.bearings), stamp)
            w.write(topics.GROUND_TRUTH_POSE.name, conv.truth_to_msg(tick.truth), stamp)
    return Path(path)


def console_scripts() -> list[tuple[str, str]]:
    """(name, 'module:function') of every console script, read from setup.py's CONSOLE_SCRIPTS.

    Parsed with ast, so setup() is never run.
    """
    tree = ast.parse((REPO / 'setup.py').read_text(), filename='setup.py')
    for node in tree.body:
        if (isinstance(node, ast.Assign)
                and any(isinstance(t, ast.Name) and t.id == 'CONSOLE_SCRIPTS'
                        for t in node.targets)):
            specs = ast.literal_eval(node.value)
            break
    else:
        raise AssertionError('setup.py defines no module-level CONSOLE_SCRIPTS list')
    scripts = []
    for spec in specs:
        name, _, target = (part.strip() for part in spec.partition('='))
        scripts.append((name, target))
    return scripts


SCRIPTS = console_scripts()
SCRIPT_NAMES = [name for name, _ in SCRIPTS]


def isolated_env(**extra: str) -> dict[str, str]:
    """The current environment with DDS on loopback in this run's domain (set by conftest)."""
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 100 + 1))
    env.setdefault('MPLBACKEND', 'Agg')
    env['PYTHONDONTWRITEBYTECODE'] = '1'
    env.update(extra)
    return env
