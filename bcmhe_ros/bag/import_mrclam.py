"""``import_mrclam``: one robot of a UTIAS MRCLAM run -> an MCAP bag of this package's topics.

    python -m bcmhe_ros.bag.import_mrclam DIR --robot 3 -o runs/mrclam6_r3.mcap
            [--dt-odo 0.01] [--dt-vis 0.1] [--max-hold 0.25] [--max-range 0] [--duration 0]
            [--command-delay 0.2]

The UTIAS Multi-Robot Cooperative Localization and Mapping dataset (K. Y. K. Leung,
Y. Halpern, T. D. Barfoot, H. H. T. Liu, IJRR 30(8), 2011; README "Real data") stores each
run as whitespace-separated text with ``#`` comment lines: ``Robot<r>_Odometry.dat`` (time [s],
v [m/s], omega [rad/s], the velocity commands), ``Robot<r>_Measurement.dat`` (time, barcode,
range [m], bearing [rad]; the rows of one time stamp are one camera frame),
``Robot<r>_Groundtruth.dat`` (time, x, y, theta; Vicon), ``Landmark_Groundtruth.dat``
(subject, x, y, std-devs) and ``Barcodes.dat`` (subject, barcode). Each file may also be
gzip-compressed as ``X.dat.gz`` (read when there is no ``X.dat``; errors then name the ``.gz``
and the line of its text), as in the fixture ``test/data/mrclam6_r3_excerpt``, the first 150 s
of robot 3 of Dataset 6 cut by ``bag.mrclam_excerpt``. Stamps are kept as they are (Unix time)
at microsecond resolution, as integer ns.

What the bag holds (``mcap_io.McapWriter``, messages from ``ros.conversions``, log time = the
header stamp, like a recording of ``sim_node``):

* Clock grid. t_0 = the first multiple of dt_vis at or after the later of the first odometry
  and the first ground-truth sample; ticks t_k = t_0 + k dt_vis up to the last time both cover.
* ``/wheel_speeds``: the command in force (zero-order hold: the newest odometry row at or
  before the grid stamp less ``command_delay``, :data:`COMMAND_DELAY` = 0.2 s by default: the
  robots act on a command about 0.2 s after it is logged) at every t_k,i = t_k + i dt_odo,
  turned into wheel speeds with the iRobot Create's geometry (:data:`CREATE`):
  omega_r = (v + omega D/2) / R_r, omega_l = (v - omega D/2) / R_l, the inverse of
  ``eq:diff_drive``, so f_dis integrates the commanded
  (v, omega) for any D, R (they only set the units of Q_odo). A grid stamp whose command is
  older than ``max_hold`` is a gap: no sample is written, and the estimator's input holds the
  previous sample (the same zero-order hold) and counts it (``odometry_gaps``).
* ``/bearings``: one PointCloud2 per tick, empty when no camera frame fell into it. A frame at
  time t_f belongs to the nearest tick t_k (|t_f - t_k| <= dt_vis / 2); its bearings are
  motion-compensated to t_k with the command in force (the same delay) and the measured range
  (the landmark at r (cos phi, sin phi) in the body frame at t_f is moved by the robot's motion
  over t_f - t_k),
  then turned into the body-frame unit vector (cos phi_k, sin phi_k); the cloud's ``range``
  field carries the range at t_k of the same compensated point (the estimator uses it only
  with ``landmark_init_range_sigma`` > 0, to place a new landmark). Barcodes map to subject
  numbers through ``Barcodes.dat``; the landmark id is the subject number (6-20). Sightings of
  the other robots (subjects without a landmark ground truth), of unknown barcodes and, with
  ``max_range`` > 0, further than ``max_range`` are dropped and counted. When two frames fall
  into one tick, a landmark seen in both keeps the sighting nearer to t_k (counted).
* ``/ground_truth/pose`` at every t_k (linear interpolation of the Vicon poses, heading
  unwrapped; none where the two samples around t_k are more than ``max_truth_gap`` apart) and
  ``/ground_truth/landmarks`` once: **evaluation only**.
* Metadata record ``bcmhe_ros.recording`` (``bag.run_bag.RECORDING_METADATA``): its
  ``settings`` (JSON) are the facts of the recording, applied by ``run_bag``: the known initial
  pose (the ground truth at t_0), dt_odo, dt_vis and the wheel geometry; ``counts`` (JSON) the
  numbers of :class:`ImportReport`.

There is no ``/inertial_delta``: the robots have no inertial sensor, so ``run_bag`` runs the
wheel-odometry link (``motion_links: wheels``). Errors (:class:`MrclamFormatError`) name the
file and the line: a missing file (neither ``X.dat`` nor ``X.dat.gz``), a malformed line, time
going backwards, a damaged ``.gz``. ``--duration S`` keeps only the first S seconds of the grid.
"""
from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import math
import os
import sys
import zlib
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ..core.measurements import BearingFrame, PoseTruth, WheelSpeeds
from ..core.robot import RobotParams
from ..ros import conversions as conv
from ..ros import topics
from .mcap_io import McapWriter
from .run_bag import RECORDING_METADATA

CREATE = RobotParams(D=0.258, R_r=0.036, R_l=0.036)
"""The iRobot Create of the MRCLAM robots: wheel base 258 mm (Create Open Interface manual),
wheels of 72 mm diameter."""
COMMAND_DELAY = 0.2
"""[s] A velocity command of the odometry file acts this long after its stamp. Measured on
Dataset 6 against the Vicon truth (``eval.mrclam calibrate``: the true heading change over 1-s
windows against the commanded one fits best with the commands moved 0.18-0.28 s later on the
five robots; the residual falls from 0.031-0.052 to 0.022-0.026 rad, and robot 3's calibrated
Q_odo from [3.7, 3.6] to [1.6, 1.3]). The bearings and the Vicon poses agree at zero lag."""
DATASET = ('UTIAS MRCLAM dataset (Leung, Halpern, Barfoot, Liu, IJRR 30(8), 2011), '
           'http://asrl.utias.utoronto.ca/datasets/mrclam/')


class MrclamFormatError(ValueError):
    """A missing file or a line the MRCLAM format does not allow; str() names file and line."""


@dataclass
class ImportReport:
    """What the import wrote and dropped."""

    robot: int
    ticks: int = 0
    t0_ns: int = 0
    initial_pose: tuple = (0.0, 0.0, 0.0)
    odometry_rows: int = 0
    wheel_samples: int = 0
    odometry_gaps: int = 0
    camera_frames: int = 0
    frames_outside: int = 0
    bearings_written: int = 0
    landmark_sightings: int = 0
    robot_sightings: int = 0
    unknown_barcodes: int = 0
    range_gated: int = 0
    sightings_merged: int = 0
    truth_poses: int = 0
    truth_gaps: int = 0
    landmarks: int = 0
    command_delay: float = 0.0


def _time_ns(t: np.ndarray) -> np.ndarray:
    """Seconds (microsecond resolution in the files) -> integer ns."""
    return np.round(np.asarray(t, dtype=np.float64) * 1e6).astype(np.int64) * 1000


def data_file(directory: str, name: str) -> str:
    """The path of the MRCLAM file ``name`` in ``directory``: ``name`` itself, else its gzip
    form ``name.gz`` (e.g. the fixture test/data/mrclam6_r3_excerpt); MrclamFormatError when
    neither exists."""
    path = os.path.join(directory, name)
    if os.path.isfile(path):
        return path
    if os.path.isfile(path + '.gz'):
        return path + '.gz'
    raise MrclamFormatError(f'{path}: no such file (nor {name}.gz)')


def open_text(path: str):
    """A text stream of ``path``, decompressed when the name ends in ``.gz``."""
    if path.endswith('.gz'):
        return gzip.open(path, 'rt', encoding='ascii', errors='replace')
    return open(path, encoding='ascii', errors='replace')


def read_table(path: str, columns: int, timed: bool = True) -> np.ndarray:
    """The numeric rows of one MRCLAM file (plain text or ``.gz``), shape (n, columns);
    ``timed``: column 0 is a time that never decreases. Raises MrclamFormatError naming the
    file and the line (for a ``.gz``, the line of the decompressed text)."""
    if not os.path.isfile(path):
        raise MrclamFormatError(f'{path}: no such file')
    rows, last, last_line, number = [], -math.inf, 0, 0
    try:
        with open_text(path) as f:
            for number, line in enumerate(f, start=1):
                text = line.strip()
                if not text or text.startswith('#'):
                    continue
                fields = text.split()
                if len(fields) != columns:
                    raise MrclamFormatError(f'{path}:{number}: expected {columns} columns, got '
                                            f'{len(fields)}: {text!r}')
                try:
                    values = [float(x) for x in fields]
                except ValueError:
                    raise MrclamFormatError(f'{path}:{number}: not a number in '
                                            f'{text!r}') from None
                if not all(math.isfinite(v) for v in values):
                    raise MrclamFormatError(f'{path}:{number}: non-finite value in {text!r}')
                if timed:
                    if values[0] < last:
                        raise MrclamFormatError(f'{path}:{number}: time goes backwards '
                                                f'({values[0]} after {last} on line '
                                                f'{last_line})')
                    last, last_line = values[0], number
                rows.append(values)
    except (OSError, EOFError, zlib.error) as e:     # a damaged or truncated .gz
        raise MrclamFormatError(f'{path}:{number + 1}: cannot read: {e}') from None
    if not rows:
        raise MrclamFormatError(f'{path}: no data rows')
    return np.array(rows, dtype=np.float64)


@dataclass(frozen=True)
class MrclamRun:
    """One robot's data of a run, as read from the files (times in ns)."""

    odometry_t: np.ndarray      # (n,) ns
    odometry: np.ndarray        # (n, 2) v [m/s], omega [rad/s]
    truth_t: np.ndarray         # (n,) ns
    truth: np.ndarray           # (n, 3) x, y, theta (theta unwrapped)
    sightings_t: np.ndarray     # (n,) ns
    sightings: np.ndarray       # (n, 3) barcode, range, bearing
    landmarks: dict             # subject -> (x, y)
    subject_of_barcode: dict    # barcode -> subject


def robot_files(directory: str, robot: int) -> list:
    """The paths of the five files of ``robot`` in ``directory``: its odometry, measurement
    and ground-truth files, then Landmark_Groundtruth and Barcodes (each ``X.dat`` or
    ``X.dat.gz``); MrclamFormatError naming the first one missing."""
    if not os.path.isdir(directory):
        raise MrclamFormatError(f'{directory}: no such directory')
    names = [f'Robot{robot}_{kind}.dat' for kind in ('Odometry', 'Measurement', 'Groundtruth')]
    return [data_file(directory, name)
            for name in (*names, 'Landmark_Groundtruth.dat', 'Barcodes.dat')]


def load_run(directory: str, robot: int) -> MrclamRun:
    """Read the five files of ``robot`` (1-5) in ``directory`` (`robot_files`)."""
    odo_path, meas_path, gt_path, marks_path, codes_path = robot_files(directory, robot)
    odo = read_table(odo_path, 3)
    meas = read_table(meas_path, 4)
    gt = read_table(gt_path, 4)
    marks = read_table(marks_path, 5, timed=False)
    codes = read_table(codes_path, 2, timed=False)
    truth = gt[:, 1:].copy()
    truth[:, 2] = np.unwrap(truth[:, 2])
    return MrclamRun(odometry_t=_time_ns(odo[:, 0]), odometry=odo[:, 1:],
                     truth_t=_time_ns(gt[:, 0]), truth=truth,
                     sightings_t=_time_ns(meas[:, 0]), sightings=meas[:, 1:],
                     landmarks={int(s): (float(x), float(y)) for s, x, y, _sx, _sy in marks},
                     subject_of_barcode={int(b): int(s) for s, b in codes})


def wheel_speeds_of(v, omega, robot: RobotParams = CREATE) -> np.ndarray:
    """(..., 2) [right, left] wheel speeds [rad/s] whose ``eq:diff_drive`` gives (v, omega)."""
    v, omega = np.asarray(v, float), np.asarray(omega, float)
    return np.stack([(v + omega * robot.D / 2) / robot.R_r,
                     (v - omega * robot.D / 2) / robot.R_l], axis=-1)


def compensated_bearing(rng: float, phi: float, v: float, omega: float, dt: float) -> np.ndarray:
    """Body-frame unit vector at t_k of a landmark seen at range ``rng``, bearing ``phi`` at
    t_f = t_k + dt, the robot driving (v, omega) in between (exact for a constant command)."""
    return compensated_sighting(rng, phi, v, omega, dt)[0]


def compensated_sighting(rng: float, phi: float, v: float, omega: float,
                         dt: float) -> tuple[np.ndarray, float]:
    """(unit vector, range) at t_k of the sighting of ``compensated_bearing``."""
    if abs(omega) > 1e-9:
        dx, dy = v / omega * math.sin(omega * dt), v / omega * (1 - math.cos(omega * dt))
    else:
        dx, dy = v * dt, 0.0
    dth = omega * dt                    # pose at t_f in the body frame of t_k: (dx, dy, dth)
    c, s = math.cos(dth), math.sin(dth)
    px, py = rng * math.cos(phi), rng * math.sin(phi)
    q = np.array([dx + c * px - s * py, dy + s * px + c * py])
    n = float(np.linalg.norm(q))
    return q / n, n


def truth_at(run: MrclamRun, t_ns: int, max_gap_ns: int) -> Optional[np.ndarray]:
    """Linear interpolation of the ground truth at ``t_ns``; None in a gap or outside."""
    t = run.truth_t
    i = int(np.searchsorted(t, t_ns, side='right'))
    if i == 0 or i > len(t):
        return None
    if i == len(t):
        return run.truth[-1].copy() if t[-1] == t_ns else None
    t_a, t_b = t[i - 1], t[i]
    if t_b - t_a > max_gap_ns:
        return None
    w = 0.0 if t_b == t_a else (t_ns - t_a) / (t_b - t_a)
    return (1 - w) * run.truth[i - 1] + w * run.truth[i]


def import_mrclam(directory: str, robot: int, output: str, dt_odo: float = 0.01,
                  dt_vis: float = 0.1, max_hold: float = 0.25, max_range: float = 0.0,
                  max_truth_gap: float = 0.1, duration: float = 0.0,
                  command_delay: Optional[float] = None) -> ImportReport:
    """Write robot ``robot`` of the MRCLAM run in ``directory`` to ``output`` (module doc);
    ``duration`` > 0 keeps only the first ``duration`` seconds; a command logged at t acts
    from t + ``command_delay`` (None: :data:`COMMAND_DELAY`)."""
    command_delay = COMMAND_DELAY if command_delay is None else float(command_delay)
    run = load_run(directory, robot)
    dt_odo_ns = int(round(dt_odo * 1e9))
    m = int(round(dt_vis / dt_odo))
    if m < 1 or abs(m * dt_odo - dt_vis) > 1e-9 * dt_vis:
        raise ValueError(f'dt_vis ({dt_vis}) must be an integer multiple of dt_odo ({dt_odo})')
    dt_vis_ns = m * dt_odo_ns
    start = max(int(run.odometry_t[0]), int(run.truth_t[0]))
    t0 = -(-start // dt_vis_ns) * dt_vis_ns
    end = min(int(run.odometry_t[-1]), int(run.truth_t[-1]))
    if duration > 0:
        end = min(end, t0 + int(round(duration * 1e9)))
    K = (end - t0) // dt_vis_ns
    if K < 1:
        raise MrclamFormatError(f'{directory}: robot {robot}: odometry and ground truth overlap '
                                f'for less than one visual period')
    report = ImportReport(robot=robot, ticks=int(K) + 1, t0_ns=int(t0),
                          odometry_rows=len(run.odometry_t), landmarks=len(run.landmarks),
                          command_delay=float(command_delay))
    hold_ns, gap_ns = int(round(max_hold * 1e9)), int(round(max_truth_gap * 1e9))
    delay_ns = int(round(command_delay * 1e9))

    # odometry on the grid: zero-order hold of the command in force
    grid = t0 + np.arange(K * m, dtype=np.int64) * dt_odo_ns
    idx = np.searchsorted(run.odometry_t, grid - delay_ns, side='right') - 1
    fresh = (idx >= 0) & (grid - delay_ns - run.odometry_t[np.maximum(idx, 0)] <= hold_ns)
    W = wheel_speeds_of(run.odometry[np.maximum(idx, 0), 0], run.odometry[np.maximum(idx, 0), 1])

    def command(t_ns: int) -> np.ndarray:
        i = int(np.searchsorted(run.odometry_t, t_ns - delay_ns, side='right')) - 1
        return run.odometry[max(i, 0)]

    # camera frames -> ticks
    frames: dict = {}                               # k -> {id: (|t_f - t_k|, bearing)}
    stamps, first = np.unique(run.sightings_t, return_index=True)
    bounds = list(first[1:]) + [len(run.sightings_t)]
    report.camera_frames = len(stamps)
    robots = set(run.subject_of_barcode.values()) - set(run.landmarks)
    for t_f, a, b in zip(stamps.tolist(), first.tolist(), bounds):
        k = int(math.floor((t_f - t0) / dt_vis_ns + 0.5))
        if k < 0 or k > K:
            report.frames_outside += 1
            continue
        t_k = t0 + k * dt_vis_ns
        v, omega = command(t_f)
        tick = frames.setdefault(k, {})
        for code, rng, phi in run.sightings[a:b]:
            subject = run.subject_of_barcode.get(int(code))
            if subject is None:
                report.unknown_barcodes += 1
                continue
            if subject in robots or subject not in run.landmarks:
                report.robot_sightings += 1
                continue
            if max_range > 0 and rng > max_range:
                report.range_gated += 1
                continue
            report.landmark_sightings += 1
            y = compensated_sighting(rng, phi, v, omega, (t_f - t_k) * 1e-9)
            lag = abs(t_f - t_k)
            if subject in tick:
                report.sightings_merged += 1
                if tick[subject][0] <= lag:
                    continue
            tick[subject] = (lag, y)

    with McapWriter(output, flush_interval_s=None) as w:
        for t in (topics.WHEEL_SPEEDS, topics.BEARINGS, *topics.GROUND_TRUTH):
            w.add_topic(t.name, t.type, t.qos)
        ids = np.array(sorted(run.landmarks), dtype=np.int64)
        w.write(topics.GROUND_TRUTH_LANDMARKS.name, conv.landmarks_to_cloud(
            t0, ids, np.array([run.landmarks[j] for j in ids.tolist()])), t0)
        z0 = truth_at(run, t0, gap_ns)
        if z0 is None:
            raise MrclamFormatError(f'{directory}: robot {robot}: no ground truth at t_0 = '
                                    f'{t0} ns (a gap of more than {max_truth_gap} s)')
        z0[2] = math.atan2(math.sin(z0[2]), math.cos(z0[2]))
        report.initial_pose = tuple(float(x) for x in z0)
        for k in range(K + 1):
            t_k = int(t0 + k * dt_vis_ns)
            if k > 0:
                for i in range((k - 1) * m, k * m):
                    if not fresh[i]:
                        report.odometry_gaps += 1
                        continue
                    stamp = int(grid[i])
                    w.write(topics.WHEEL_SPEEDS.name,
                            conv.wheel_speeds_to_msg(WheelSpeeds(stamp, W[i])), stamp)
                    report.wheel_samples += 1
            seen = frames.get(k, {})
            frame_ids = np.array(sorted(seen), dtype=np.int64)
            Y = np.array([seen[j][1][0] for j in frame_ids.tolist()]).reshape(-1, 2)
            R = np.array([seen[j][1][1] for j in frame_ids.tolist()], dtype=np.float64)
            report.bearings_written += len(frame_ids)
            w.write(topics.BEARINGS.name,
                    conv.bearings_to_msg(BearingFrame(t_k, frame_ids, Y, R)), t_k)
            z = truth_at(run, t_k, gap_ns)
            if z is None:
                report.truth_gaps += 1
            else:
                w.write(topics.GROUND_TRUTH_POSE.name, conv.truth_to_msg(PoseTruth(t_k, z)), t_k)
                report.truth_poses += 1
        recorded = {'initial_pose': list(report.initial_pose), 'dt_odo': float(dt_odo),
                    'dt_vis': float(dt_vis), 'wheel_separation': CREATE.D,
                    'wheel_radius_right': CREATE.R_r, 'wheel_radius_left': CREATE.R_l}
        w.add_metadata(RECORDING_METADATA, {
            'producer': 'bcmhe_ros.bag.import_mrclam', 'source': DATASET,
            'input': os.path.abspath(directory), 'robot': str(robot),
            'settings': json.dumps(recorded, sort_keys=True),
            'counts': json.dumps(dataclasses.asdict(report), sort_keys=True)})
    return report


def format_report(r: ImportReport) -> str:
    return '\n'.join([
        f'robot {r.robot}: {r.ticks} ticks from t_0 = {r.t0_ns} ns, initial pose '
        f'[{r.initial_pose[0]:.4f}, {r.initial_pose[1]:.4f}, {r.initial_pose[2]:.4f}] '
        f'(ground truth at t_0)',
        f'odometry: {r.odometry_rows} rows -> {r.wheel_samples} wheel samples on the grid, '
        f'{r.odometry_gaps} gap slots (command older than max_hold, not written)',
        f'camera: {r.camera_frames} frames ({r.frames_outside} outside the grid), '
        f'{r.landmark_sightings} landmark sightings -> {r.bearings_written} bearings '
        f'({r.sightings_merged} merged into a tick already holding that landmark); dropped: '
        f'{r.robot_sightings} robot sightings, {r.unknown_barcodes} unknown barcodes, '
        f'{r.range_gated} beyond max_range',
        f'ground truth: {r.truth_poses} poses ({r.truth_gaps} ticks in a gap), '
        f'{r.landmarks} landmarks'])


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog='import_mrclam', description='Convert one robot of a UTIAS MRCLAM run (text '
        'files) into an MCAP bag of wheel_speeds, bearings and ground truth (no inertial '
        'stream); run it with run_bag.')
    parser.add_argument('directory', metavar='DIR', help='the unpacked MRCLAM_Dataset<n>/')
    parser.add_argument('--robot', type=int, required=True, choices=range(1, 6))
    parser.add_argument('-o', '--output', required=True, metavar='OUTPUT.mcap')
    parser.add_argument('--dt-odo', type=float, default=0.01, help='odometry grid [s]')
    parser.add_argument('--dt-vis', type=float, default=0.1,
                        help='visual grid [s], a multiple of --dt-odo')
    parser.add_argument('--max-hold', type=float, default=0.25,
                        help='a command older than this [s] leaves a gap in wheel_speeds')
    parser.add_argument('--max-range', type=float, default=0.0,
                        help='drop sightings further than this [m] (0 = keep all)')
    parser.add_argument('--duration', type=float, default=0.0,
                        help='keep only the first seconds (0 = all)')
    parser.add_argument('--command-delay', type=float, default=COMMAND_DELAY, metavar='S',
                        help='a velocity command logged at t acts from t + S [s] (default '
                        f'{COMMAND_DELAY}: measured on Dataset 6 against the ground truth, '
                        'eval.mrclam calibrate; 0 = as logged)')
    args = parser.parse_args(argv)
    try:
        robot_files(args.directory, args.robot)
    except MrclamFormatError as e:                  # a user error: exit 2, like the executables
        print(f'import_mrclam: {e}', file=sys.stderr)
        return 2
    try:
        report = import_mrclam(args.directory, args.robot, args.output, args.dt_odo,
                               args.dt_vis, args.max_hold, args.max_range,
                               duration=args.duration, command_delay=args.command_delay)
    except (ValueError, OSError) as e:
        print(f'import_mrclam: {e}', file=sys.stderr)
        return 1
    print(format_report(report))
    print(f'wrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
