"""import_mrclam on small synthetic runs in the MRCLAM text format (built here, in tmp dirs):
what the bag holds, read back; the errors for bad files; run_bag picking up the recording."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from bcmhe_ros.bag import run_bag
from bcmhe_ros.bag.import_mrclam import (COMMAND_DELAY, CREATE, MrclamFormatError,
                                         compensated_bearing, import_mrclam, main,
                                         wheel_speeds_of)
from bcmhe_ros.bag.mcap_io import read_messages, read_metadata, topics_and_types
from bcmhe_ros.core.robot import diff_drive_numpy
from bcmhe_ros.ros import conversions as conv

HEADER = '# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n# synthetic\n'
T0 = 1248444000.0            # s; t_0 of the bag is the first multiple of 0.1 s at or after it
V, W = 0.2, 0.1              # the commanded (v, omega) of the synthetic robot
LANDMARKS = {6: (3.0, 1.0), 7: (2.0, -2.0)}
BARCODES = {1: 5, 2: 14, 6: 63, 7: 81}        # subjects 1, 2: robots; 6, 7: landmarks


def true_pose(t):
    """The synthetic robot drives the arc of (V, W) from (1, 0.5, 0.3) at T0."""
    dt = t - T0
    th = 0.3 + W * dt
    return np.array([1.0 + V / W * (math.sin(th) - math.sin(0.3)),
                     0.5 - V / W * (math.cos(th) - math.cos(0.3)), th])


def write_run(d, odometry_times=None, extra_measurements=(), robot=1):
    d.mkdir(exist_ok=True)
    (d / 'Barcodes.dat').write_text(HEADER + ''.join(f'{s}\t{b}\n' for s, b in BARCODES.items()))
    (d / 'Landmark_Groundtruth.dat').write_text(HEADER + ''.join(
        f'{s}\t{x}\t{y}\t0.0001\t0.0001\n' for s, (x, y) in LANDMARKS.items()))
    if odometry_times is None:            # 10 ms steps, a 0.5 s gap from 2.0 to 2.5 s
        odometry_times = [T0 + 0.01 * i for i in range(301) if not 200 < i < 250]
    (d / f'Robot{robot}_Odometry.dat').write_text(HEADER + ''.join(
        f'{t:.3f}\t{V}\t{W}\n' for t in odometry_times))
    (d / f'Robot{robot}_Groundtruth.dat').write_text(HEADER + ''.join(
        '{:.3f}\t{:.8f}\t{:.8f}\t{:.8f}\n'.format(t, *true_pose(t))
        for t in [T0 + 0.01 * i for i in range(301)]))
    rows = []
    for t in (T0 + 0.5, T0 + 1.03, T0 + 1.5):         # one camera frame each
        z = true_pose(t)
        for s, (x, y) in LANDMARKS.items():
            dx, dy = x - z[0], y - z[1]
            rows.append((t, BARCODES[s], math.hypot(dx, dy), math.atan2(dy, dx) - z[2]))
        rows.append((t, 14, 2.0, 0.1))                 # robot 2 in view
    rows.append((T0 + 1.5, 99, 2.0, 0.1))              # a barcode Barcodes.dat does not list
    rows = sorted(rows + list(extra_measurements), key=lambda row: row[0])
    (d / f'Robot{robot}_Measurement.dat').write_text(HEADER + ''.join(
        f'{t:.3f}\t{b}\t{r:.6f}\t{phi:.6f}\n' for t, b, r, phi in rows))
    return d


def messages(path, topic):
    return [m for _t, _ty, m, _l, _p in read_messages(path, [topic])]


def test_import_writes_the_topics_counts_and_values(tmp_path):
    out = tmp_path / 'r1.mcap'
    rep = import_mrclam(str(write_run(tmp_path / 'run')), 1, str(out), command_delay=0.0)
    assert topics_and_types(out) == {
        '/wheel_speeds': 'sensor_msgs/msg/JointState',
        '/bearings': 'sensor_msgs/msg/PointCloud2',
        '/ground_truth/pose': 'geometry_msgs/msg/PoseStamped',
        '/ground_truth/landmarks': 'sensor_msgs/msg/PointCloud2'}      # no /inertial_delta
    # grid: t_0 = T0, ticks 0..30 (3.0 s of odometry and truth), 10 wheel slots per period
    assert rep.t0_ns == int(T0 * 1e9) and rep.ticks == 31
    # the gap: commands at 2.00 s and 2.50 s; slots 2.26 ... 2.49 s are older than 0.25 s
    assert rep.odometry_gaps == 24 and rep.wheel_samples == 300 - 24
    assert rep.camera_frames == 3 and rep.landmark_sightings == 6
    assert rep.robot_sightings == 3 and rep.unknown_barcodes == 1
    assert rep.truth_poses == 31 and rep.landmarks == 2

    wheels = [conv.wheel_speeds_from_msg(m) for m in messages(out, '/wheel_speeds')]
    assert len(wheels) == 276
    stamps = [w.stamp_ns for w in wheels]
    assert stamps[0] == rep.t0_ns and all(b > a for a, b in zip(stamps, stamps[1:]))
    assert not any(int((T0 + 2.26) * 1e9) <= s < int((T0 + 2.5) * 1e9) for s in stamps)
    omega = wheels[0].omega
    np.testing.assert_allclose(omega, [(V + W * 0.129) / 0.036, (V - W * 0.129) / 0.036])
    v_w = diff_drive_numpy(np.zeros(3), omega, CREATE)     # eq:diff_drive gives (V, W) back
    np.testing.assert_allclose([v_w[0], v_w[2]], [V, W], rtol=1e-12)

    frames = [conv.bearings_from_msg(m) for m in messages(out, '/bearings')]
    assert len(frames) == 31
    seen = {(f.stamp_ns - rep.t0_ns) // 10 ** 8: f for f in frames if f.ids.size}
    assert sorted(seen) == [5, 10, 15]          # the frame at 1.03 s falls into tick 10
    for k, f in seen.items():
        assert f.ids.tolist() == [6, 7]
        z = true_pose(T0 + 0.1 * k)             # compensated to t_k: the true bearing at t_k
        for j, y in zip(f.ids.tolist(), f.bearings):
            x, yy = LANDMARKS[j]
            phi = math.atan2(yy - z[1], x - z[0]) - z[2]
            np.testing.assert_allclose(y, [math.cos(phi), math.sin(phi)], atol=2e-5)
        # the range field: the compensated point's distance at t_k (the true range here)
        np.testing.assert_allclose(f.ranges, [math.hypot(LANDMARKS[j][0] - z[0],
                                                         LANDMARKS[j][1] - z[1])
                                              for j in f.ids.tolist()], atol=2e-5)

    truth = [conv.truth_from_msg(m) for m in messages(out, '/ground_truth/pose')]
    np.testing.assert_allclose(truth[17].pose[:2], true_pose(T0 + 1.7)[:2], atol=1e-6)
    ids, xy = conv.cloud_to_points(messages(out, '/ground_truth/landmarks')[0])
    assert ids.tolist() == [6, 7] and xy.tolist() == [[3.0, 1.0], [2.0, -2.0]]

    meta = read_metadata(out)[run_bag.RECORDING_METADATA]
    assert json.loads(meta['counts'])['robot_sightings'] == 3
    recorded = run_bag.recorded_settings(str(out))
    np.testing.assert_allclose(recorded['initial_pose'], true_pose(T0), atol=1e-8)
    assert recorded['wheel_separation'] == 0.258 and recorded['dt_vis'] == 0.1


def test_command_delay_moves_the_commands_later(tmp_path):
    """A command logged at t acts from t + command_delay (default COMMAND_DELAY = 0.2 s): the
    wheel samples are those of no delay moved by 0.2 s on the grid, the gap too, and the
    first 0.2 s (no command acts yet) are gaps."""
    run = write_run(tmp_path / 'run')
    rep0 = import_mrclam(str(run), 1, str(tmp_path / 'r0.mcap'), command_delay=0.0)
    rep = import_mrclam(str(run), 1, str(tmp_path / 'r1.mcap'))
    assert COMMAND_DELAY == 0.2 and rep.command_delay == 0.2 and rep0.command_delay == 0.0
    s0, s1 = ([conv.wheel_speeds_from_msg(m).stamp_ns for m in messages(p, '/wheel_speeds')]
              for p in (tmp_path / 'r0.mcap', tmp_path / 'r1.mcap'))
    end = rep.t0_ns + 300 * 10 ** 7
    assert s1 == [s + 2 * 10 ** 8 for s in s0 if s + 2 * 10 ** 8 < end]
    assert s1[0] == rep.t0_ns + 2 * 10 ** 8 and rep.odometry_gaps == 20 + 24
    assert not any(int((T0 + 2.46) * 1e9) <= s < int((T0 + 2.7) * 1e9) for s in s1)
    assert json.loads(read_metadata(tmp_path / 'r1.mcap')[run_bag.RECORDING_METADATA]
                      ['counts'])['command_delay'] == 0.2


def test_two_frames_in_one_tick_keep_the_sighting_nearer_to_it(tmp_path):
    extra = [(T0 + 0.96, 63, 3.0, 0.2)]          # landmark 6 again, 0.04 s before tick 10
    rep = import_mrclam(str(write_run(tmp_path / 'run', extra_measurements=extra)), 1,
                        str(tmp_path / 'r1.mcap'))
    assert rep.sightings_merged == 1 and rep.bearings_written == 6
    f = [conv.bearings_from_msg(m) for m in messages(tmp_path / 'r1.mcap', '/bearings')][10]
    # 1.03 s is 0.03 s from tick 10, nearer than 0.96 s: the arc's sighting stays
    z = true_pose(T0 + 1.0)
    phi = math.atan2(1.0 - z[1], 3.0 - z[0]) - z[2]
    np.testing.assert_allclose(f.bearings[0], [math.cos(phi), math.sin(phi)], atol=2e-5)


def test_compensated_bearing_is_exact_for_a_constant_command():
    z_k = true_pose(T0)
    z_f = true_pose(T0 + 0.05)
    l = np.array([3.0, 1.0])
    rng = np.linalg.norm(l - z_f[:2])
    phi_f = math.atan2(l[1] - z_f[1], l[0] - z_f[0]) - z_f[2]
    y = compensated_bearing(rng, phi_f, V, W, 0.05)
    phi_k = math.atan2(l[1] - z_k[1], l[0] - z_k[0]) - z_k[2]
    np.testing.assert_allclose(y, [math.cos(phi_k), math.sin(phi_k)], atol=1e-12)
    np.testing.assert_allclose(wheel_speeds_of(V, 0.0), [V / 0.036, V / 0.036])


def test_max_range_gates_sightings(tmp_path):
    rep = import_mrclam(str(write_run(tmp_path / 'run')), 1, str(tmp_path / 'r1.mcap'),
                        max_range=2.5)
    ranges = [np.hypot(x - true_pose(T0 + t)[0], y - true_pose(T0 + t)[1])
              for t in (0.5, 1.03, 1.5) for x, y in LANDMARKS.values()]
    assert rep.range_gated == sum(r > 2.5 for r in ranges) > 0
    assert rep.landmark_sightings == 6 - rep.range_gated


def test_missing_file_is_named(tmp_path):
    d = write_run(tmp_path / 'run')
    (d / 'Barcodes.dat').unlink()
    with pytest.raises(MrclamFormatError, match=r'Barcodes\.dat: no such file'):
        import_mrclam(str(d), 1, str(tmp_path / 'x.mcap'))
    with pytest.raises(MrclamFormatError, match=r'Robot2_Odometry\.dat: no such file'):
        import_mrclam(str(write_run(tmp_path / 'run2')), 2, str(tmp_path / 'x.mcap'))


@pytest.mark.parametrize('line, message', [
    ('1248444000.500\t0.2\n', r'Robot1_Odometry\.dat:8: expected 3 columns, got 2'),
    ('1248444000.500\t0.2\tabc\n', r'Robot1_Odometry\.dat:8: not a number'),
    ('1248444000.500\t0.2\tnan\n', r'Robot1_Odometry\.dat:8: non-finite value'),
    ('1248443999.000\t0.2\t0.1\n', r'Robot1_Odometry\.dat:8: time goes backwards '
                                   r'\(1248443999\.0 after 1248444000\.04 on line 7\)'),
])
def test_bad_line_is_named_by_file_and_line(tmp_path, line, message):
    d = write_run(tmp_path / 'run')
    path = d / 'Robot1_Odometry.dat'
    lines = path.read_text().splitlines(keepends=True)
    lines.insert(7, line)                    # 2 comment lines, then data lines 3..7, this 8
    path.write_text(''.join(lines))
    with pytest.raises(MrclamFormatError, match=message):
        import_mrclam(str(d), 1, str(tmp_path / 'x.mcap'))
    assert main([str(d), '--robot', '1', '-o', str(tmp_path / 'x.mcap')]) == 1


def test_run_bag_runs_the_imported_bag_with_its_recorded_settings(tmp_path, capsys):
    out = tmp_path / 'r1.mcap'
    assert main([str(write_run(tmp_path / 'run')), '--robot', '1', '-o', str(out),
                 '--command-delay', '0']) == 0          # the synthetic robot acts at once
    est = tmp_path / 'r1.est.mcap'
    assert run_bag.main([str(out), '-o', str(est), '-p', 'landmark_init_depth:=2.5']) == 0
    captured = capsys.readouterr()
    assert 'settings recorded in the bag: ' in captured.err
    assert 'motion_links wheels' in captured.err
    poses = [conv.pose_from_msg(m) for m in messages(est, '/bcmhe/pose')]
    assert len(poses) == 31
    np.testing.assert_allclose(poses[0][1], true_pose(T0), atol=1e-8)   # the recorded z_0
    settings = json.loads(read_metadata(est)['bcmhe_ros']['settings'])
    assert settings['motion_links'] == 'wheels' and settings['wheel_radius_left'] == 0.036
    assert settings['landmark_init_depth'] == 2.5                          # -p still wins
    # exact commands, exact bearings: the estimate stays on the true arc
    final = poses[-1][1]
    assert np.linalg.norm(final[:2] - true_pose(T0 + 3.0)[:2]) < 0.01
    assert 'odometry_gaps=24' in captured.out
