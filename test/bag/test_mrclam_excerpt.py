"""Real data end to end: the first 150 s of robot 3 of UTIAS MRCLAM Dataset 6, the fixture
test/data/mrclam6_r3_excerpt (gzip text, cut by ``bcmhe_ros.bag.mrclam_excerpt``; its README.md
has the citation and the command).

* import_mrclam reads the .dat.gz files; what the bag holds is checked against numbers worked
  out here straight from the text (integer microseconds, no code of the importer);
* run_bag with config/mrclam.yaml: more accurate than wheel dead reckoning of the same wheel
  samples, every pose covariance symmetric positive definite, nothing forced or failed;
* live: the bag replayed over DDS into estimator_node (in this process) gives the same
  /bcmhe/pose messages as run_bag, byte for byte.
"""
from __future__ import annotations

import collections
import dataclasses
import gzip
import json
import math
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

from bcmhe_ros.bag import run_bag
from bcmhe_ros.bag.evaluate import evaluate_bag
from bcmhe_ros.bag import mrclam_excerpt
from bcmhe_ros.bag.import_mrclam import (MrclamFormatError, import_mrclam, load_run, main,
                                         read_table)
from bcmhe_ros.bag.mcap_io import read_messages, read_metadata, topics_and_types
from bcmhe_ros.core.angles import wrap_angle
from bcmhe_ros.core.models import Models
from bcmhe_ros.eval import mrclam
from bcmhe_ros.ros import conversions as conv
from bcmhe_ros.ros.parameters import build_settings, ros_literal
from support import REPO, child_env, raw_by_stamp, settings_parameters, spin_until, stamp_ns

FIXTURE = REPO / 'test' / 'data' / 'mrclam6_r3_excerpt'
PARAMS = REPO / 'config' / 'mrclam.yaml'
ROBOT = 3

# What the fixture holds (its README.md); test_counts_from_the_text derives them from the text.
T0_NS = 1248444187900000000     # first multiple of 0.1 s at or after the first odometry row
TICKS = 1500                    # 150 s at dt_vis 0.1 s
ODOMETRY_ROWS = 10732
WHEEL_SAMPLES = 14748           # of 1499 x 10 grid slots ...
ODOMETRY_GAPS = 242             # ... the rest: the command in force is older than 0.25 s (or,
                                # in the first 0.2 s, none acts yet: the command delay)
CAMERA_FRAMES = 471
LANDMARK_TICKS = 317            # ticks whose bearing cloud holds at least one landmark
LANDMARK_SIGHTINGS = 777        # all written as bearings
ROBOT_SIGHTINGS = 286           # the other robots' barcodes: dropped
LANDMARKS = 15

DT_VIS_US, DT_ODO_US, MAX_HOLD_US, MAX_TRUTH_GAP_US = 100_000, 10_000, 250_000, 100_000
COMMAND_DELAY_US = 200_000      # the importer's default: a command acts 0.2 s after its stamp


# --- the text, read independently of the importer -------------------------------------------
def text_rows(name: str) -> list:
    with gzip.open(FIXTURE / f'{name}.dat.gz', 'rt', encoding='ascii') as f:
        return [line.split() for line in f if line.strip() and not line.startswith('#')]


def micros(text: str) -> int:
    """'1248444187.886' -> 1248444187886000 (exact: the decimal digits, no float)."""
    whole, _, frac = text.partition('.')
    return int(whole) * 10 ** 6 + int((frac + '000000')[:6])


@pytest.fixture(scope='module')
def text():
    """The five files as the counts the importer's rules give (module doc of import_mrclam)."""
    odo = text_rows(f'Robot{ROBOT}_Odometry')
    meas = text_rows(f'Robot{ROBOT}_Measurement')
    gt = text_rows(f'Robot{ROBOT}_Groundtruth')
    landmarks = {int(r[0]): (float(r[1]), float(r[2])) for r in text_rows('Landmark_Groundtruth')}
    subject = {int(b): int(s) for s, b in text_rows('Barcodes')}
    odo_t, gt_t = [micros(r[0]) for r in odo], [micros(r[0]) for r in gt]
    start = max(odo_t[0], gt_t[0])
    t0 = -(-start // DT_VIS_US) * DT_VIS_US
    K = (min(odo_t[-1], gt_t[-1]) - t0) // DT_VIS_US

    fresh, j = 0, -1                      # zero-order hold of the commands on the 10 ms grid
    for i in range(K * DT_VIS_US // DT_ODO_US):
        g = t0 + i * DT_ODO_US - COMMAND_DELAY_US       # the command acting at the slot
        while j + 1 < len(odo_t) and odo_t[j + 1] <= g:
            j += 1
        fresh += j >= 0 and g - odo_t[j] <= MAX_HOLD_US

    frames = collections.defaultdict(list)
    for r in meas:
        frames[micros(r[0])].append(r)
    per_tick = collections.defaultdict(set)          # tick stamp [us] -> landmark ids
    sightings = collections.Counter()
    bearings = []                                     # (tick stamp, id, phi, |t_f - t_k|)
    for t_f, rows in frames.items():
        k = (2 * (t_f - t0) + DT_VIS_US) // (2 * DT_VIS_US)         # nearest tick
        assert 0 <= k <= K
        for _t, code, rng, phi in rows:
            s = subject.get(int(code))
            kind = 'unknown' if s is None else 'landmark' if s in landmarks else 'robot'
            sightings[kind] += 1
            if kind == 'landmark':
                per_tick[t0 + k * DT_VIS_US].add(s)
                bearings.append((t0 + k * DT_VIS_US, s, float(phi), abs(t_f - t0 - k * DT_VIS_US),
                                 float(rng)))

    truth = {}                                        # tick stamp [us] -> interpolated pose
    theta = np.unwrap([float(r[3]) for r in gt])
    xy = np.array([[float(r[1]), float(r[2])] for r in gt])
    for k in range(K + 1):
        t = t0 + k * DT_VIS_US
        i = int(np.searchsorted(gt_t, t, side='right'))
        if 0 < i < len(gt_t) and gt_t[i] - gt_t[i - 1] <= MAX_TRUTH_GAP_US:
            w = (t - gt_t[i - 1]) / (gt_t[i] - gt_t[i - 1])
            truth[t] = np.array([*((1 - w) * xy[i - 1] + w * xy[i]),
                                 (1 - w) * theta[i - 1] + w * theta[i]])
    return {'t0_us': t0, 'ticks': K + 1, 'odometry_rows': len(odo), 'wheel_samples': fresh,
            'gaps': K * DT_VIS_US // DT_ODO_US - fresh, 'frames': len(frames),
            'per_tick': dict(per_tick), 'sightings': sightings, 'bearings': bearings,
            'truth': truth, 'landmarks': landmarks}


# --- the bag and run_bag's estimates, once per module ---------------------------------------
@pytest.fixture(scope='module')
def imported(tmp_path_factory):
    out = tmp_path_factory.mktemp('mrclam') / 'mrclam6_r3_excerpt.mcap'
    t = time.monotonic()
    report = import_mrclam(str(FIXTURE), ROBOT, str(out))
    print(f'import {time.monotonic() - t:.1f} s')
    return out, report


def run_bag_settings(bag):
    """The settings run_bag builds for ``bag``: config/mrclam.yaml, then what the bag records."""
    recorded = run_bag.recorded_settings(str(bag))
    settings, node, unknown = build_settings(
        str(PARAMS), None, [f'{k}:={ros_literal(v)}' for k, v in recorded.items()])
    assert not unknown
    return settings, node


@pytest.fixture(scope='module')
def estimates(imported):
    bag, _report = imported
    out = bag.with_name('mrclam6_r3_excerpt.estimates.mcap')
    t = time.monotonic()
    assert run_bag.main([str(bag), '--params-file', str(PARAMS), '-o', str(out)]) == 0
    print(f'run_bag {time.monotonic() - t:.1f} s')
    return out


def read_bag(bag):
    wheels, frames, truth = {}, {}, {}
    for topic, _t, msg, _l, _p in read_messages(
            bag, ['/wheel_speeds', '/bearings', '/ground_truth/pose']):
        if topic == '/wheel_speeds':
            rec = conv.wheel_speeds_from_msg(msg)
            wheels[rec.stamp_ns] = rec.omega
        elif topic == '/bearings':
            rec = conv.bearings_from_msg(msg)
            frames[rec.stamp_ns] = rec
        else:
            truth[stamp_ns(msg)] = conv.pose_from_msg(msg)[1]
    return wheels, frames, truth


def wheel_dead_reckoning(wheels, stamps, settings) -> np.ndarray:
    """z_0, then f_dis of each period's wheel samples (a missing slot holds the previous
    sample, as the estimator's input does): odometry alone, from the known initial pose."""
    models = Models(settings.robot, settings.dt_odo, settings.m, settings.compile_functions)
    dt_odo_ns = int(round(settings.dt_odo * 1e9))
    Z, hold = [np.asarray(settings.initial_pose, float)], np.zeros(2)
    for t_prev in stamps[:-1]:
        period = []
        for i in range(settings.m):
            hold = wheels.get(t_prev + i * dt_odo_ns, hold)
            period.append(hold)
        Z.append(models.f_dis_np(Z[-1], np.array(period)))
    return np.array(Z)


def position_rmse(A, T) -> float:
    return float(np.sqrt(np.mean(np.sum((A[:, :2] - T[:, :2]) ** 2, axis=1))))


def heading_rmse(A, T) -> float:
    return float(np.sqrt(np.mean(wrap_angle(A[:, 2] - T[:, 2]) ** 2)))


# --- the fixture and the import --------------------------------------------------------------
def test_counts_from_the_text(text):
    assert text['t0_us'] * 1000 == T0_NS and text['ticks'] == TICKS
    assert text['odometry_rows'] == ODOMETRY_ROWS
    assert (text['wheel_samples'], text['gaps']) == (WHEEL_SAMPLES, ODOMETRY_GAPS)
    assert WHEEL_SAMPLES + ODOMETRY_GAPS == (TICKS - 1) * 10
    assert text['frames'] == CAMERA_FRAMES and len(text["per_tick"]) == LANDMARK_TICKS
    assert text['sightings'] == {'landmark': LANDMARK_SIGHTINGS, 'robot': ROBOT_SIGHTINGS}
    assert len(text['truth']) == TICKS and len(text['landmarks']) == LANDMARKS


def test_import_of_the_excerpt_matches_the_text(imported, text):
    bag, rep = imported
    assert topics_and_types(bag) == {
        '/wheel_speeds': 'sensor_msgs/msg/JointState',
        '/bearings': 'sensor_msgs/msg/PointCloud2',
        '/ground_truth/pose': 'geometry_msgs/msg/PoseStamped',
        '/ground_truth/landmarks': 'sensor_msgs/msg/PointCloud2'}      # no /inertial_delta
    assert (rep.t0_ns, rep.ticks, rep.odometry_rows) == (T0_NS, TICKS, ODOMETRY_ROWS)
    assert (rep.wheel_samples, rep.odometry_gaps) == (WHEEL_SAMPLES, ODOMETRY_GAPS)
    assert (rep.camera_frames, rep.frames_outside) == (CAMERA_FRAMES, 0)
    assert rep.landmark_sightings == rep.bearings_written == LANDMARK_SIGHTINGS
    assert rep.sightings_merged == 0 and rep.range_gated == 0
    assert (rep.robot_sightings, rep.unknown_barcodes) == (ROBOT_SIGHTINGS, 0)
    assert (rep.truth_poses, rep.truth_gaps, rep.landmarks) == (TICKS, 0, LANDMARKS)
    counts = json.loads(read_metadata(bag)[run_bag.RECORDING_METADATA]['counts'])
    assert counts == json.loads(json.dumps(dataclasses.asdict(rep)))

    wheels, frames, truth = read_bag(bag)
    # wheel samples: on the 10 ms grid, within the ticks, as many as the text gives
    assert len(wheels) == WHEEL_SAMPLES
    assert all((s - T0_NS) % 10_000_000 == 0 and T0_NS <= s < T0_NS + (TICKS - 1) * 10 ** 8
               for s in wheels)
    # bearings: one cloud per tick; per tick exactly the landmarks the text has there
    assert sorted(frames) == [T0_NS + k * 10 ** 8 for k in range(TICKS)]
    got = {s: set(f.ids.tolist()) for s, f in frames.items() if f.ids.size}
    assert got == {t * 1000: ids for t, ids in text['per_tick'].items()}
    assert sum(f.ids.size for f in frames.values()) == LANDMARK_SIGHTINGS
    # each bearing is the measured one moved to t_k (|t_f - t_k| <= 50 ms of driving)
    worst = 0.0
    worst_range = 0.0
    for t_k, j, phi, _lag, rng in text['bearings']:
        f = frames[t_k * 1000]
        i = f.ids.tolist().index(j)
        y = f.bearings[i]
        assert abs(math.hypot(*y) - 1.0) < 1e-12
        worst = max(worst, abs(float(wrap_angle(math.atan2(y[1], y[0]) - phi))))
        worst_range = max(worst_range, abs(f.ranges[i] - rng))   # the range, moved to t_k too
    print(f'largest motion compensation of a bearing: {worst:.4f} rad, of a range: '
          f'{worst_range:.4f} m')
    assert worst < 0.05 and worst_range < 0.02
    # ground truth: the Vicon poses interpolated at every tick; the known initial pose is t_0's
    assert len(truth) == TICKS
    for t, z in text['truth'].items():
        np.testing.assert_allclose(truth[t * 1000][:2], z[:2], atol=1e-9)
        assert abs(float(wrap_angle(truth[t * 1000][2] - z[2]))) < 1e-9
    recorded = run_bag.recorded_settings(str(bag))
    np.testing.assert_allclose(recorded['initial_pose'][:2], text['truth'][T0_NS // 1000][:2],
                               atol=1e-12)
    ids, xy = conv.cloud_to_points(next(iter(read_messages(bag, ['/ground_truth/landmarks'])))[2])
    assert {int(j): tuple(p) for j, p in zip(ids.tolist(), xy.tolist())} == text['landmarks']


def test_calibrate_recovers_the_noise_of_the_excerpt(imported, capsys):
    """``eval.mrclam calibrate`` (ground truth, calibration only) on the excerpt: the bearing
    and range noise measured independently from the text (true bearing and range from the
    Vicon poses) agree with what it prints."""
    bag, _rep = imported
    assert mrclam.main(['calibrate', str(bag)]) == 0
    printed = capsys.readouterr().out
    values = yaml.safe_load(printed)['bcmhe_estimator']['ros__parameters']
    sd_bearing = math.sqrt(values['r_vis'][0])
    assert 0.004 < sd_bearing < 0.012, printed          # measured 0.0065 rad
    assert 0.015 < values['landmark_init_range_sigma'] < 0.04, printed   # measured 0.0245
    assert all(q > 0 for q in values['q_odo'])
    assert '777 ranges' in printed and 'GROUND TRUTH' in printed


def test_calibrate_finds_the_command_delay(imported, tmp_path, capsys):
    """``calibrate`` fits the delay of the commands against the truth's heading changes: on
    the bag imported as logged (``--command-delay 0``) about 0.2 s, and on the default import
    (0.2 s already applied) about none, with a smaller residual than as logged."""
    bag, _rep = imported
    logged = tmp_path / 'as_logged.mcap'
    import_mrclam(str(FIXTURE), ROBOT, str(logged), command_delay=0.0)
    fits = [mrclam.fit_command_delay(mrclam.read_bag(str(b), run_bag_settings(b)[0]),
                                     run_bag_settings(b)[0]) for b in (logged, bag)]
    assert 0.12 <= fits[0]['command_delay'] <= 0.3         # measured 0.17 s (full run: 0.18)
    assert abs(fits[1]['command_delay']) <= 0.05            # measured -0.03 s
    assert fits[1]['turn_residual'] < 0.8 * fits[0]['turn_residual_at_zero']  # 0.017, 0.023 rad
    assert mrclam.main(['calibrate', str(logged)]) == 0
    assert 're-import with that much more --command-delay' in capsys.readouterr().out


def test_run_with_calibrate_each_uses_the_robots_own_calibration(tmp_path, capsys):
    """``mrclam run --calibrate-each`` (30 s of the excerpt): the values ``calibrate`` finds
    on the robot's own bag are the ones the estimator ran with (its recorded settings)."""
    out = tmp_path / 'run'
    assert mrclam.main(['run', str(FIXTURE), '--robots', '3', '--out', str(out), '--params-file',
                        str(PARAMS), '--calibrate-each', '--duration', '30']) == 0
    printed = capsys.readouterr()
    assert 'calibrated against its ground truth' in printed.err
    bag = out / 'mrclam_r3.mcap'
    settings, _node = run_bag_settings(bag)
    values = mrclam.calibrate(str(bag), settings)
    used = json.loads(read_metadata(out / 'mrclam_r3.estimates.mcap')['bcmhe_ros']['settings'])
    assert used['r_vis'] == list(values['r_vis']) != list(settings.r_vis)
    assert used['q_odo'] == list(values['q_odo'])
    assert used['landmark_init_range_sigma'] == values['landmark_init_range_sigma']
    row = [line for line in printed.out.splitlines() if line.startswith('| 3 |')]
    assert len(row) == 1 and float(row[0].split('|')[-2]) < 1.0     # measured 0.83x
    kept = json.loads((out / 'mrclam_r3.json').read_text())         # the row, kept on disk
    assert kept['robot'] == 3 and kept['calibrated'][0].startswith('r_vis:=')
    assert float(row[0].split('|')[3]) == pytest.approx(kept['position_rmse_m'], abs=5e-4)
    assert row[0] in (out / 'mrclam_table.md').read_text().splitlines()


def copy_fixture(d):
    d.mkdir()
    for f in FIXTURE.glob('*.dat.gz'):
        shutil.copyfile(f, d / f.name)
    return d


def test_excerpt_tool_reproduces_the_fixture_byte_for_byte(tmp_path, capsys):
    # The fixture is the first 150 s of the full run; cut again at 150 s it is unchanged
    # (stamps in integer us, gzip without name or mtime), so this is the command of its README.
    out = tmp_path / 'again'
    assert mrclam_excerpt.main([str(FIXTURE), '--robot', '3', '--seconds', '150',
                                '-o', str(out)]) == 0
    printed = capsys.readouterr().out
    assert f'Robot3_Odometry.dat.gz: {ODOMETRY_ROWS} of {ODOMETRY_ROWS} rows' in printed
    names = sorted(p.name for p in FIXTURE.glob('*.dat.gz'))
    assert names == sorted(p.name for p in out.iterdir()) and len(names) == 5
    for name in names:
        assert (out / name).read_bytes() == (FIXTURE / name).read_bytes(), name
    # a shorter cut: a prefix of each timed file, ending at the last row within T_s + 10 s
    short = mrclam_excerpt.write_excerpt(str(FIXTURE), ROBOT, 10.0, str(tmp_path / 'short'))
    end_us = max(micros(text_rows('Robot3_Odometry')[0][0]),
                 micros(text_rows('Robot3_Groundtruth')[0][0])) + 10 ** 7
    for f in short[:3]:
        with gzip.open(FIXTURE / f.name, 'rt') as a, gzip.open(tmp_path / 'short' / f.name,
                                                              'rt') as b:
            full, cut = a.read().splitlines(), b.read().splitlines()
        assert cut == full[:len(cut)]
        data = [line for line in full if not line.startswith('#')]
        assert micros(data[f.rows - 1].split()[0]) <= end_us < micros(data[f.rows].split()[0])
    assert [f.rows for f in short[3:]] == [LANDMARKS, 20]        # copied whole
    rep = import_mrclam(str(tmp_path / 'short'), ROBOT, str(tmp_path / 'short.mcap'))
    assert rep.t0_ns == T0_NS and rep.ticks == 100       # 187.9 .. 197.8 s (data to 197.886)


def test_gzip_files_give_the_same_errors_with_file_and_line(tmp_path):
    d = copy_fixture(tmp_path / 'run')
    plain = tmp_path / 'plain'
    plain.mkdir()
    name = 'Robot3_Odometry.dat'
    with gzip.open(d / f'{name}.gz', 'rt') as f:
        lines = f.read().splitlines(keepends=True)
    lines[9] = '1248444188.050 \t  0.086 \t abc\n'     # line 10: 4 comment lines, data 5..
    with gzip.open(d / f'{name}.gz', 'wt') as f:
        f.write(''.join(lines))
    (plain / name).write_text(''.join(lines))
    with pytest.raises(MrclamFormatError) as gz_error:
        import_mrclam(str(d), ROBOT, str(tmp_path / 'x.mcap'))
    assert str(gz_error.value).startswith(f'{d / name}.gz:10: not a number in ')
    with pytest.raises(MrclamFormatError) as text_error:
        read_table(str(plain / name), 3)
    assert str(text_error.value) == str(gz_error.value).replace(f'{d / name}.gz',
                                                                 str(plain / name))
    # X.dat wins over X.dat.gz
    shutil.copyfile(FIXTURE / f'{name}.gz', tmp_path / 'good.gz')
    with gzip.open(tmp_path / 'good.gz', 'rt') as f:
        (d / name).write_text(f.read())
    assert import_mrclam(str(d), ROBOT, str(tmp_path / 'x.mcap')).odometry_rows == ODOMETRY_ROWS
    # a truncated .gz, and neither form of a file
    data = (FIXTURE / 'Robot3_Measurement.dat.gz').read_bytes()
    (d / 'Robot3_Measurement.dat.gz').write_bytes(data[:len(data) // 2])
    with pytest.raises(MrclamFormatError, match=r'Robot3_Measurement\.dat\.gz:\d+: cannot read'):
        import_mrclam(str(d), ROBOT, str(tmp_path / 'x.mcap'))
    assert main([str(d), '--robot', '3', '-o', str(tmp_path / 'x.mcap')]) == 1   # bad data
    (d / 'Barcodes.dat.gz').unlink()
    with pytest.raises(MrclamFormatError,
                       match=r'Barcodes\.dat: no such file \(nor Barcodes\.dat\.gz\)'):
        load_run(str(d), ROBOT)
    assert main([str(d), '--robot', '3', '-o', str(tmp_path / 'x.mcap')]) == 2   # user error


# --- run_bag ----------------------------------------------------------------------------------
def test_run_bag_beats_dead_reckoning_with_spd_covariances(imported, estimates, text):
    bag, _rep = imported
    settings, _node = run_bag_settings(bag)
    assert settings.motion_links == 'wheels'
    assert json.loads(read_metadata(estimates)['bcmhe_ros']['settings']) == json.loads(
        run_bag._settings_json(settings))          # the settings the node gets below

    wheels, frames, truth = read_bag(bag)
    stamps = sorted(frames)
    est, cov = {}, {}
    for _t, _ty, msg, _l, _p in read_messages(estimates, ['/bcmhe/pose']):
        stamp, pose = conv.pose_from_msg(msg)
        est[stamp], cov[stamp] = pose, conv.pose_covariance_from_msg(msg)
    assert sorted(est) == stamps                    # one estimate per tick, none forced
    E = np.array([est[s] for s in stamps])
    P = np.array([cov[s] for s in stamps])
    T = np.array([truth[s] for s in stamps])
    D = wheel_dead_reckoning(wheels, stamps, settings)
    ours, dr = position_rmse(E, T), position_rmse(D, T)
    ours_h, dr_h = heading_rmse(E, T), heading_rmse(D, T)
    err, dr_err = (np.linalg.norm(A[:, :2] - T[:, :2], axis=1) for A in (E, D))
    d = E - T
    d[:, 2] = wrap_angle(d[:, 2])
    nees = np.einsum('ni,ni->n', d, np.linalg.solve(P, d[..., None])[..., 0])
    summary = evaluate_bag(estimates)
    print(f'MRCLAM 6 robot 3, first {TICKS} ticks: position RMSE {ours:.3f} m '
          f'(wheel dead reckoning {dr:.3f} m, ratio {ours / dr:.2f}); heading RMSE '
          f'{ours_h:.3f} rad (dead reckoning {dr_h:.3f}); final position error '
          f'{err[-1]:.3f} m (dead reckoning {dr_err[-1]:.3f}); max {err.max():.3f} m '
          f'(dead reckoning {dr_err.max():.3f}); final map error '
          f'{summary["final_landmark_error_m"]:.2f} m over {summary["landmarks_scored"]} '
          f'landmarks; ANEES {nees.mean():.1f} (3 = consistent)')

    assert ours < 0.5 * dr                          # measured 0.203 m against 0.664 m
    assert err[-1] < dr_err[-1]                     # 0.297 m against 1.115 m
    assert err.max() < dr_err.max()                 # 0.303 m against 1.115 m
    assert ours_h < 0.5 * dr_h                      # 0.053 rad against 0.174 rad
    assert summary['final_landmark_error_m'] < 1.0  # 0.27 m (1.62 m without the ranges)
    # every covariance symmetric positive definite
    assert np.all(np.isfinite(P))
    np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
    assert np.linalg.eigvalsh(P)[:, 0].min() > 0
    # the estimator's own account: every tick by its data, no failed solve, the gaps filled
    diag = conv.diagnostics_values(
        next(iter(read_messages(estimates, ['/diagnostics'])))[2], 'bcmhe_estimator')
    assert int(diag['ticks']) == int(diag['estimates_published']) == TICKS
    assert int(diag['forced_ticks']) == int(diag['estimator_failed']) == 0
    assert int(diag['estimates_nonfinite']) == int(diag['estimator_restored']) == 0
    assert int(diag['wheel_speeds_received']) == WHEEL_SAMPLES
    assert int(diag['odometry_gaps']) == ODOMETRY_GAPS       # each missing slot held once
    assert int(diag['points_dropped']) == 0
    # every landmark sighted is mapped
    assert summary['landmarks_known'] == summary['landmarks_scored'] == LANDMARKS


# --- live: replay -> estimator_node over DDS ------------------------------------------------
@pytest.mark.system
def test_isam2_peer_on_the_same_measurements(imported, estimates):
    """GTSAM iSAM2 on the excerpt's measurements (``gtsam_peers.run_isam2_wheels``) runs
    every tick, beats dead reckoning, and ours stays within 1.5x of it."""
    bag, _rep = imported
    settings, _node = run_bag_settings(bag)
    data = mrclam.read_bag(str(bag), settings)
    poses = {stamp: pc[0] for stamp, pc in mrclam.estimated_poses(str(estimates)).items()}
    peer = mrclam.score_isam2(data, settings, ours=poses)
    ours, _tracks = mrclam.score(str(estimates), data, settings)
    print(f"iSAM2 {peer['isam2_position_rmse_m']:.3f} m (ANEES {peer['isam2_anees']:.1f}), "
          f"ours {ours['position_rmse_m']:.3f} m, dead reckoning {ours['dr_position_rmse_m']:.3f} m")
    assert peer['isam2_failed'] is None and peer['isam2_ticks'] == TICKS
    assert peer['isam2_relinearize'] == [0.1, 10]          # GTSAM's own ISAM2Params defaults
    # the stretches of 50 s add up to the whole run's RMSE, ours and iSAM2's
    seg = np.array(peer['isam2_segments'])
    assert seg[:, 7].sum() == ours['ticks']
    for col, whole in ((2, ours['position_rmse_m']), (3, peer['isam2_position_rmse_m']),
                       (4, ours['heading_rmse_rad']), (5, peer['isam2_heading_rmse_rad'])):
        assert np.sqrt(np.sum(seg[:, col] ** 2 * seg[:, 7]) / seg[:, 7].sum()) == \
            pytest.approx(whole, rel=1e-9)
    assert peer['isam2_position_rmse_m'] < 0.5 * ours['dr_position_rmse_m']
    assert ours['position_rmse_m'] < 1.5 * peer['isam2_position_rmse_m']


@pytest.mark.parametrize('values, message', [
    (['0', '10'], '--isam2-relinearize: THRESHOLD must be > 0, got 0'),
    (['nan', '10'], '--isam2-relinearize: THRESHOLD must be > 0, got nan'),
    (['0.1', '0'], '--isam2-relinearize: SKIP must be an integer >= 1, got 0'),
    (['0.1', '2.5'], '--isam2-relinearize: SKIP must be an integer >= 1, got 2.5')])
def test_a_bad_relinearisation_policy_is_one_line_before_any_work(tmp_path, capsys, values,
                                                                   message):
    out = tmp_path / 'run'
    with pytest.raises(SystemExit) as stop:
        mrclam.main(['run', str(FIXTURE), '--robots', '3', '--out', str(out), '--isam2',
                     '--isam2-relinearize', *values])
    assert stop.value.code == 2
    assert capsys.readouterr().err == f'mrclam run: {message}\n'
    assert not out.exists()                              # stopped before any work


def test_replay_into_estimator_node_equals_run_bag(imported, estimates, context, tmp_path):
    """``replay --fast --ack-window 2000`` as a child process (DDS on loopback in this run's
    domain: conftest) into an estimator_node in this process; /bcmhe/pose equals run_bag's,
    byte for byte. Both choices are needed with 16,267 messages (the simulated bags of the
    other tests are ~350): with a Replayer on a thread of this process, once its keep-all writer
    was full, the executor got ~10 messages/s (its publish-retry loop waits in rclpy calls);
    and without an ack window more samples were in flight than the node's keep-all reader
    holds (5,000: Fast DDS's bound, ``ros.qos``): one run stalled with 954 wheel samples
    undelivered for 30 s."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message

    from bcmhe_ros.ros import topics
    from bcmhe_ros.ros.estimator_node import EstimatorNode

    bag, _rep = imported
    expected = raw_by_stamp(estimates, '/bcmhe/pose')
    assert len(expected) == TICKS
    settings, _node = run_bag_settings(bag)
    # stall_timeout 0: on a busy machine a pause of the replay must not flush (force) ticks
    est = EstimatorNode(context=context, parameter_overrides=[
        *settings_parameters(settings), Parameter('stall_timeout', value=0.0)])
    assert est.settings == settings
    probe = Node('probe', context=context)
    got = []
    t = topics.ESTIMATE_POSE
    probe.create_subscription(t.msg_class, t.relative, got.append, t.qos)
    executor = SingleThreadedExecutor(context=context)
    for node in (est, probe):
        executor.add_node(node)
    start = time.monotonic()
    replay = subprocess.Popen(
        [sys.executable, '-m', 'bcmhe_ros.bag.replay', str(bag), '--fast',
         '--ack-window', '2000', '--wait-timeout', '60'], cwd=str(tmp_path), env=child_env(),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        spin_until(executor, lambda: len(got) >= TICKS and replay.poll() is not None, 120.0,
                   f'{TICKS} poses and the end of the replay')
        counters = dict(est.assembler.counters)
    finally:
        if replay.poll() is None:
            replay.terminate()                       # our own child, by its handle
        out, err = replay.communicate(timeout=30)
        executor.shutdown()
        for node in (probe, est):
            node.destroy_node()
    print(f'live: {len(got)} poses in {time.monotonic() - start:.1f} s; replay: {out.strip()}')
    assert replay.returncode == 0, err
    assert f'replayed {WHEEL_SAMPLES + TICKS} messages' in out
    assert counters['forced_ticks'] == 0 and counters['odometry_gaps'] == ODOMETRY_GAPS
    assert len(got) == TICKS
    for msg, (stamp, data) in zip(got, expected.items()):
        assert stamp_ns(msg) == stamp
        assert serialize_message(msg) == data, f'/bcmhe/pose at {stamp} ns differs'
