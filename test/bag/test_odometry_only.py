"""The odometry-only motion link (``motion_links: wheels``) end to end, on the simulator with the
inertial topic switched off: through the TickAssembler tick by tick, and through run_bag on a
bag without /inertial_delta; more accurate than wheel dead reckoning of the same samples."""
from __future__ import annotations

import numpy as np

from bcmhe_ros.bag import run_bag
from bcmhe_ros.bag.mcap_io import read_messages
from bcmhe_ros.core.models import Models
from bcmhe_ros.core.settings import EstimatorSettings
from bcmhe_ros.core.tick_assembler import TickAssembler
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.ros import conversions as conv
from bcmhe_ros.ros.parameters import build_settings
from sim_ros import Simulator, load_scenario
from support import write_sim_bag

DURATION = 20.0                         # s of the circle: 200 ticks


def sim_ticks():
    cfg = load_scenario('circle', {'duration': DURATION})
    return cfg, list(Simulator(cfg, seed=0).ticks())


def wheel_dead_reckoning(ticks, settings: EstimatorSettings) -> np.ndarray:
    models = Models(settings.robot, settings.dt_odo, settings.m, settings.compile_functions)
    Z = [np.asarray(settings.initial_pose, float)]
    for t in ticks[1:]:
        Z.append(models.f_dis_np(Z[-1], np.array([w.omega for w in t.odometry])))
    return np.array(Z)


def rmse(est, truth) -> float:
    return float(np.sqrt(np.mean(np.sum((est[:, :2] - truth[:, :2]) ** 2, axis=1))))


def test_wheel_link_runs_tick_by_tick_without_inertial_data():
    cfg, ticks = sim_ticks()
    settings = settings_for_scenario(cfg).replace(motion_links='wheels')
    poses = []
    with TickAssembler(settings) as a:
        assert not a.uses_inertial
        for t in ticks:
            done = []
            for w in t.odometry:
                done += a.add_wheel_speeds(w)
            done += a.add_bearings(t.bearings)
            assert [e.stamp_ns for e in done] == [t.bearings.stamp_ns]   # no waiting
            poses.append(done[0].pose)
        # an increment that does arrive is set aside, not an error
        assert a.add_inertial(ticks[-1].inertial) == []
        assert a.counters['inertial_unused'] == 1
        assert a.counters['forced_ticks'] == 0 and a.counters['inertial_missing'] == 0
        assert not a.problems()
    truth = np.array([t.truth.pose for t in ticks])
    ours = rmse(np.array(poses), truth)
    dr = rmse(wheel_dead_reckoning(ticks, settings), truth)
    print(f'wheels only, circle {DURATION} s: RMSE {ours:.4f} m, wheel dead reckoning {dr:.4f} m')
    assert ours < 0.5 * dr


def test_run_bag_without_inertial_topic_uses_the_wheel_link(tmp_path):
    cfg, ticks = sim_ticks()
    bag = write_sim_bag(tmp_path / 'no_imu.mcap', duration=DURATION, inertial=False)
    settings, node, _ = build_settings()
    assert settings.motion_links == 'inertial+wheels'
    lines = []
    result = run_bag.run(str(bag), str(tmp_path / 'out.mcap'), settings, node,
                         log=lines.append)
    assert result['motion_links'] == 'wheels'
    assert any('no /inertial_delta in the bag: motion_links wheels' in x for x in lines)
    assert result['received']['/inertial_delta'] == 0
    assert result['counters']['ticks'] == len(ticks)
    assert result['counters']['forced_ticks'] == 0 and not result['problems']
    est = {}
    for _t, _ty, msg, _l, _p in read_messages(tmp_path / 'out.mcap', ['/bcmhe/pose']):
        stamp, pose = conv.pose_from_msg(msg)
        est[stamp] = pose
    truth = np.array([t.truth.pose for t in ticks])
    poses = np.array([est[t.bearings.stamp_ns] for t in ticks])
    ours = rmse(poses, truth)
    dr = rmse(wheel_dead_reckoning(ticks, settings_for_scenario(cfg)), truth)
    assert ours < 0.5 * dr


def test_fov_gate_drops_bearings_outside_the_field_of_view():
    cfg, ticks = sim_ticks()
    settings = settings_for_scenario(cfg).replace(motion_links='wheels', bearing_max_angle=0.5)
    kept = dropped = 0
    with TickAssembler(settings) as a:
        for t in ticks[:30]:
            for w in t.odometry:
                a.add_wheel_speeds(w)
            angles = np.abs(np.arctan2(t.bearings.bearings[:, 1], t.bearings.bearings[:, 0]))
            kept += int(np.count_nonzero(angles <= 0.5))
            dropped += int(np.count_nonzero(angles > 0.5))
            for e in a.add_bearings(t.bearings):
                assert set(e.seen_ids.tolist()) <= set(
                    t.bearings.ids[angles <= 0.5].tolist())
        assert dropped > 0 and kept > 0
        assert a.counters['points_outside_fov'] == dropped
        assert a.counters['points_dropped'] == dropped
