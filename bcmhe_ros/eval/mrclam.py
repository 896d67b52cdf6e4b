"""Real data: the UTIAS MRCLAM runs through ``import_mrclam`` and ``run_bag``, scored.

    python -m bcmhe_ros.eval.mrclam calibrate BAG.mcap            # USES GROUND TRUTH
    python -m bcmhe_ros.eval.mrclam run DIR --robots 1 2 3 4 5 [--params-file YAML] [-p k:=v]

``calibrate`` is **calibration only and uses the ground truth** (never part of the estimator):
from an imported bag it estimates

* R_vis: the mean square of the angle between y and h(z_true, l_true) (``core.models.bearing``
  through ``Models.h_jac_batch``) over every bearing whose tick has a true pose, leaving out
  the gross outliers (more than :data:`OUTLIER_SIGMAS` robust standard deviations, 1.4826 x
  the median absolute angle; counted and printed): a small angle error delta moves the unit
  vector by delta across the ray, so both components get that variance;
* Q_odo: the wheel-speed variances q whose increment covariance Sigma(q) = sum_i G_i diag(q)
  G_i^T (``Models.wheel_links``, CasADi AD; linear in q) best matches, in least squares over
  the 3 x 3 entries, the outer products r r^T of the residuals r = z_true,k+1 - f_dis(z_true,k,
  omega_k) of every period with truth at both ends,
* landmark_init_range_sigma (when the bearings carry ranges): the robust std-dev (1.4826 x
  the median absolute deviation) of range / true range - 1,

and prints them as a params-file snippet for ``run_bag --params-file``. As comments it adds the
median bearing error (a camera yawed in the body frame; ``bearing_offset`` undoes it) and the
fit of :func:`fit_command_delay` (the true heading change over 1-s windows against the
commanded one, with the wheel samples moved -0.1 ... +0.4 s): a delay of
:data:`DELAY_NOTICE` or more means the bag should be re-imported with that much more
``--command-delay``.

``run`` imports each robot (``import_mrclam``), runs ``run_bag`` and scores the estimates against
the ground truth of the bag: position RMSE, heading RMSE, final landmark error (mean over the
mapped landmarks), ANEES of the pose (3-dof NEES averaged over the ticks), per-tick latency
p50 / p99, and, as a diagnostic, the position RMSE after the best rigid alignment of the whole
track (:func:`aligned_rmse`: the error once the map's frame is taken out); beside wheel dead
reckoning (the bag's wheel speeds through f_dis from the known initial pose, gaps held as the
estimator holds them). It draws one figure per robot
(``<out>/mrclam_r<r>.png``: true, estimated and dead-reckoned trajectories, true and
estimated landmarks), keeps each robot's row in ``<out>/mrclam_r<r>.json`` as it finishes,
and prints the table (also ``<out>/mrclam_table.md``). With ``--isam2`` it also runs GTSAM
iSAM2 on the same measurements (``gtsam_peers.run_isam2_wheels``: wheel factors, bearings
under a Huber kernel, each landmark entering with the estimator's own initialisation prior;
``--isam2-relinearize THRESHOLD SKIP``, GTSAM's 0.1 10 by default) and prints its table, with
the ANEES of iSAM2's own pose covariance. With
``--calibrate-each`` each robot's r_vis, q_odo and range noise come from ``calibrate`` on its
own bag (its ground truth: calibration only, as a user calibrates their robot) instead of the
params file.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from typing import Optional, Sequence

import numpy as np

from ..bag import run_bag
from ..bag.evaluate import evaluate_bag, final_landmarks
from ..bag.import_mrclam import MrclamFormatError, format_report, import_mrclam, robot_files
from ..bag.mcap_io import BagError, check_input_bag, read_messages
from ..core.angles import wrap_angle
from ..core.models import Models
from ..core.settings import EstimatorSettings
from ..ros import conversions as conv
from ..ros import topics
from ..ros.parameters import ParameterError, build_settings, ros_literal

OUTLIER_SIGMAS = 6.0
ISAM2_COV_EVERY = 10
"""``score_isam2`` reads iSAM2's pose covariance every this many ticks (1 s)."""
SEGMENT_S = 50.0
"""[s] ``segment_errors``: the length of the stretches in which ours and iSAM2 are compared."""
DELAY_NOTICE = 0.05
"""[s] ``calibrate`` suggests re-importing when the fitted command delay is at least this."""


def read_bag(path: str, settings: EstimatorSettings) -> dict:
    """Per tick of an imported bag: stamps, wheel speeds (m, 2) (gaps held), bearings, truth."""
    dt_odo_ns = int(round(settings.dt_odo * 1e9))
    m = settings.m
    wheels, frames, ranges, truth, landmarks = {}, {}, {}, {}, None
    for topic, _t, msg, _l, _p in read_messages(path, [
            topics.WHEEL_SPEEDS.name, topics.BEARINGS.name, *topics.names(topics.GROUND_TRUTH)]):
        if topic == topics.WHEEL_SPEEDS.name:
            rec = conv.wheel_speeds_from_msg(msg)
            wheels[rec.stamp_ns] = rec.omega
        elif topic == topics.BEARINGS.name:
            rec = conv.bearings_from_msg(msg)
            frames[rec.stamp_ns] = (rec.ids, rec.bearings)
            ranges[rec.stamp_ns] = rec.ranges
        elif topic == topics.GROUND_TRUTH_POSE.name:
            truth[conv.time_to_ns(msg.header.stamp)] = conv.pose_from_msg(msg)[1]
        else:
            landmarks = dict(zip(*(a.tolist() for a in conv.cloud_to_points(msg))))
    stamps = sorted(frames)
    W, hold = [], np.zeros(2)
    for t_prev in stamps[:-1]:
        period = np.empty((m, 2))
        for i in range(m):
            hold = wheels.get(t_prev + i * dt_odo_ns, hold)
            period[i] = hold
        W.append(period)
    return {'stamps': stamps, 'W': np.array(W).reshape(-1, m, 2), 'frames': frames,
            'ranges': ranges,
            'truth': truth, 'landmarks': landmarks or {}}


def dead_reckoning(data: dict, settings: EstimatorSettings) -> np.ndarray:
    """(K+1, 3) poses of the wheel odometry alone through f_dis from z_0."""
    models = Models(settings.robot, settings.dt_odo, settings.m, settings.compile_functions)
    Z = [np.asarray(settings.initial_pose, float)]
    for W in data['W']:
        Z.append(models.f_dis_np(Z[-1], W))
    return np.array(Z)


def calibrate(path: str, settings: EstimatorSettings) -> dict:
    """R_vis, Q_odo and the relative range noise (``landmark_init_range_sigma``, if the
    bag's bearings carry ranges) from a bag and ITS GROUND TRUTH."""
    data = read_bag(path, settings)
    models = Models(settings.robot, settings.dt_odo, settings.m, settings.compile_functions)
    stamps, truth, lm = data['stamps'], data['truth'], data['landmarks']
    Zs, Ls, Ys, rel = [], [], [], []
    for t in stamps:
        ids, Y = data['frames'][t]
        R = data['ranges'].get(t)
        if t not in truth:
            continue
        for i, (j, y) in enumerate(zip(ids.tolist(), Y)):
            if j in lm:
                Zs.append(truth[t]), Ls.append(lm[j]), Ys.append(y)
                if R is not None and np.isfinite(R[i]):
                    d = float(np.hypot(*(np.asarray(lm[j]) - truth[t][:2])))
                    rel.append((R[i] - d) / d)
    h = np.asarray(models.h_jac_batch(np.array(Zs), np.array(Ls))[0]).reshape(-1, 2)
    Y = np.array(Ys)
    angle = wrap_angle(np.arctan2(Y[:, 1], Y[:, 0]) - np.arctan2(h[:, 1], h[:, 0]))
    robust = 1.4826 * np.median(np.abs(angle))
    inlier = np.abs(angle) <= OUTLIER_SIGMAS * robust
    var = float(np.mean(angle[inlier] ** 2))
    pairs = [k for k in range(len(stamps) - 1) if stamps[k] in truth and stamps[k + 1] in truth]
    Z0 = np.array([truth[stamps[k]] for k in pairs])
    Z1 = np.array([truth[stamps[k + 1]] for k in pairs])
    Ws = data['W'][pairs]
    zm, _F, S_r = models.wheel_links(Z0, Ws, np.diag([1.0, 0.0]))
    _zm, _F, S_l = models.wheel_links(Z0, Ws, np.diag([0.0, 1.0]))
    r = Z1 - zm
    r[:, 2] = wrap_angle(r[:, 2])
    outer = np.einsum('ni,nj->nij', r, r).reshape(len(r), -1)
    basis = np.stack([S_r.reshape(len(r), -1), S_l.reshape(len(r), -1)], axis=-1)
    A = basis.reshape(-1, 2)
    q_odo, *_ = np.linalg.lstsq(A, outer.reshape(-1), rcond=None)
    rel = np.array(rel)
    # ranges: the relative error's robust std-dev (1.4826 x MAD about the median)
    range_sigma = float(1.4826 * np.median(np.abs(rel - np.median(rel)))) if rel.size else 0.0
    return {'r_vis': (var, var), 'q_odo': tuple(float(max(x, 1e-6)) for x in q_odo),
            'landmark_init_range_sigma': range_sigma, 'ranges': int(rel.size),
            'range_bias': float(np.median(rel)) if rel.size else 0.0,
            'bearings': int(angle.size), 'outliers': int(np.count_nonzero(~inlier)),
            'bearing_median': float(np.median(angle[inlier])),
            'worst_outlier_rad': float(np.max(np.abs(angle))), 'periods': len(r)}


def fit_command_delay(data: dict, settings: EstimatorSettings, window: int = 10,
                      shifts: Sequence[int] = range(-10, 41)) -> dict:
    """The delay between the wheel samples and the motion they cause, against the GROUND
    TRUTH: over windows of ``window`` ticks, the true heading change against the commanded
    one (``eq:diff_drive``'s omega summed over the window's samples, each sample moved
    ``shift`` dt_odo later; least-squares gain per shift); the shift with the smallest
    residual. A positive ``command_delay`` [s] is still to be added at import
    (``import_mrclam --command-delay``: velocity commands act after they are logged)."""
    stamps, truth, m = data['stamps'], data['truth'], settings.m
    rob = settings.robot
    W = data['W'].reshape(-1, 2)
    omega = (rob.R_r * W[:, 0] - rob.R_l * W[:, 1]) / rob.D * settings.dt_odo
    starts = [k for k in range(0, len(stamps) - window, window)
              if stamps[k] in truth and stamps[k + window] in truth]
    if len(starts) < 10:
        return {'command_delay': 0.0, 'windows': len(starts)}
    d_true = wrap_angle(np.array([truth[stamps[k + window]][2] - truth[stamps[k]][2]
                                  for k in starts]))
    rows = []
    for s in shifts:
        src = np.arange(window * m)[None, :] + np.array(starts)[:, None] * m - s
        ok = np.all((src >= 0) & (src < omega.size), axis=1)
        d_cmd = omega[np.clip(src, 0, omega.size - 1)].sum(axis=1)
        x, y = d_cmd[ok], d_true[ok]
        gain = float(x @ y / (x @ x)) if x @ x > 0 else 1.0
        rows.append((float(np.sqrt(np.mean((y - gain * x) ** 2))), s, gain, int(ok.sum())))
    best = min(rows)
    zero = next(r for r in rows if r[1] == 0)
    return {'command_delay': best[1] * settings.dt_odo, 'turn_gain': best[2],
            'turn_residual': best[0], 'turn_residual_at_zero': zero[0],
            'turn_gain_at_zero': zero[2], 'windows': best[3]}


def params_snippet(values: dict) -> str:
    lines = ['# from bcmhe_ros.eval.mrclam calibrate: estimated against the GROUND TRUTH',
             '# (calibration only; the estimator never sees ground truth)',
             'bcmhe_estimator:', '  ros__parameters:']
    for k in ('r_vis', 'q_odo'):
        lines.append(f'    {k}: {ros_literal(values[k])}')
    if values.get('ranges'):
        lines.append(f'    landmark_init_range_sigma: {values["landmark_init_range_sigma"]:.3g}'
                     f'    # robust std-dev of range / true range - 1 over {values["ranges"]} '
                     f'ranges (median {values["range_bias"]:+.3f})')
    return '\n'.join(lines)


def aligned_rmse(A: np.ndarray, T: np.ndarray) -> float:
    """Position RMSE of the track A (n, >=2) against T after the rigid 2-D motion (rotation and
    translation, no scale; closed-form least squares) that best maps A onto T: the error left
    once the gauge (the map's frame, unobservable to SLAM beyond the initial pose) is taken
    out. An offline diagnostic: the estimator is scored causally by ``position_rmse_m``."""
    a, t = A[:, :2] - A[:, :2].mean(0), T[:, :2] - T[:, :2].mean(0)
    U, _s, Vt = np.linalg.svd(a.T @ t)
    R = (U @ np.diag([1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt).T
    return float(np.sqrt(np.mean(np.sum((a @ R.T - t) ** 2, axis=1))))


def estimated_poses(estimates_path: str) -> dict:
    """{stamp: (pose (3,), covariance (3, 3))} of an estimates bag's ``/bcmhe/pose``."""
    est = {}
    for _topic, _t, msg, _l, _p in read_messages(estimates_path, [topics.ESTIMATE_POSE.name]):
        stamp, pose = conv.pose_from_msg(msg)
        est[stamp] = (pose, conv.pose_covariance_from_msg(msg))
    return est


def score(estimates_path: str, bag_data: dict, settings: EstimatorSettings) -> tuple:
    """RMSE, heading RMSE, final landmark error, ANEES of the estimates; dead reckoning.
    Returns (those numbers, (truth, estimate, dead reckoning) poses (n, 3) of the ticks with
    truth, the true landmarks, the final estimated ones) for ``plot_robot``."""
    est = estimated_poses(estimates_path)
    truth = bag_data['truth']
    paired = [t for t in sorted(est) if t in truth]
    E = np.array([est[t][0] for t in paired])
    T = np.array([truth[t] for t in paired])
    d = E - T
    d[:, 2] = wrap_angle(d[:, 2])
    P = np.array([est[t][1] for t in paired])
    nees = np.einsum('ni,ni->n', d, np.linalg.solve(P, d[..., None])[..., 0])
    spd = bool(np.all(np.linalg.eigvalsh(0.5 * (P + np.swapaxes(P, 1, 2)))[:, 0] > 0))
    dr = dead_reckoning(bag_data, settings)
    index = {t: k for k, t in enumerate(bag_data['stamps'])}
    D = np.array([dr[index[t]] for t in paired]) - T
    D[:, 2] = wrap_angle(D[:, 2])
    summary = evaluate_bag(estimates_path)
    tracks = (T, E, D + T, bag_data['landmarks'], final_landmarks(estimates_path))
    return {'ticks': len(paired),
            'position_rmse_m': float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1)))),
            'heading_rmse_rad': float(np.sqrt(np.mean(d[:, 2] ** 2))),
            'final_landmark_error_m': summary['final_landmark_error_m'],
            'landmarks_scored': summary['landmarks_scored'],
            'anees': float(np.mean(nees)), 'spd': spd,
            'dr_position_rmse_m': float(np.sqrt(np.mean(np.sum(D[:, :2] ** 2, axis=1)))),
            'dr_heading_rmse_rad': float(np.sqrt(np.mean(D[:, 2] ** 2))),
            'position_rmse_aligned_m': aligned_rmse(E, T),
            'dr_position_rmse_aligned_m': aligned_rmse(D + T, T)}, tracks


def segment_errors(data: dict, ours: dict, peer: dict, seconds: float = SEGMENT_S) -> list:
    """Where two estimates part: per ``seconds`` of the run from its first tick, the position
    and heading RMSE of ``ours`` and ``peer`` ({stamp: (3,) pose}) over the ticks with truth
    that both have, and the frames with at least one bearing. Rows [t_from, t_to [s], ours pos,
    peer pos [m], ours heading, peer heading [rad], frames, ticks scored]; stretches with no
    such tick left out."""
    stamps, truth = data['stamps'], data['truth']
    t0 = stamps[0]
    width = int(round(seconds * 1e9))
    err = {}
    for t in stamps:
        if t in truth and t in ours and t in peer:
            e = np.array([np.asarray(ours[t], float) - truth[t],
                          np.asarray(peer[t], float) - truth[t]])
            e[:, 2] = wrap_angle(e[:, 2])
            err.setdefault((t - t0) // width, []).append(e)
    frames = {}
    for t, (ids, _y) in data['frames'].items():
        if len(ids):
            frames[(t - t0) // width] = frames.get((t - t0) // width, 0) + 1
    rows = []
    for i in sorted(err):
        E = np.array(err[i])                                   # (n, 2, 3)
        pos = np.sqrt(np.mean(np.sum(E[:, :, :2] ** 2, axis=2), axis=0))
        hdg = np.sqrt(np.mean(E[:, :, 2] ** 2, axis=0))
        rows.append([i * seconds, (i + 1) * seconds, float(pos[0]), float(pos[1]),
                     float(hdg[0]), float(hdg[1]), frames.get(i, 0), len(E)])
    return rows


def score_isam2(data: dict, settings: EstimatorSettings, relinearize_threshold: float = 0.1,
                relinearize_skip: int = 10, ours: Optional[dict] = None) -> dict:
    """GTSAM iSAM2 on the same measurements of the bag (``gtsam_peers.run_isam2_wheels``),
    scored like ``score``: position / heading RMSE over the ticks with truth, final landmark
    error (mean over its mapped landmarks), per-tick wall time p50 / p99, and ANEES of its
    causal pose covariance (the marginal of z_k after the update at k, every ``ISAM2_COV_EVERY``
    ticks): iSAM2 keeps every cross-covariance, so its ANEES says how far the noise model itself
    (R_vis, Q_odo) is from the data. ``relinearize_threshold`` / ``relinearize_skip``: its
    ``ISAM2Params`` (GTSAM's defaults; ``run_isam2_wheels``). ``ours`` ({stamp: pose}): also
    ``isam2_segments``, the two compared per ``SEGMENT_S`` (``segment_errors``)."""
    from .gtsam_peers import run_isam2_wheels
    out = run_isam2_wheels(data['stamps'], data['W'], data['frames'], settings, data['ranges'],
                           cov_every=ISAM2_COV_EVERY,
                           relinearize_threshold=relinearize_threshold,
                           relinearize_skip=relinearize_skip)
    P = out['poses']
    idx = [k for k, t in enumerate(data['stamps'][:len(P)]) if t in data['truth']]
    T = np.array([data['truth'][data['stamps'][k]] for k in idx])
    d = P[idx] - T
    d[:, 2] = wrap_angle(d[:, 2])
    lm = [np.linalg.norm(xy - np.asarray(data['landmarks'][j]))
          for j, xy in out['landmarks'].items() if j in data['landmarks']]
    ms = out['tick_s'] * 1e3
    nees = []
    for k, C in out['pose_cov'].items():
        if data['stamps'][k] in data['truth']:
            e = P[k] - data['truth'][data['stamps'][k]]
            e[2] = wrap_angle(e[2])
            nees.append(float(e @ np.linalg.solve(C, e)))
    return {'isam2_anees': float(np.mean(nees)) if nees else float('nan'),
            'isam2_position_rmse_m': float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1)))),
            'isam2_heading_rmse_rad': float(np.sqrt(np.mean(d[:, 2] ** 2))),
            'isam2_final_landmark_error_m': float(np.mean(lm)) if lm else float('nan'),
            'isam2_p50_ms': float(np.median(ms)), 'isam2_p99_ms': float(np.percentile(ms, 99)),
            'isam2_ticks': len(P), 'isam2_failed': out['failed'],
            'isam2_relinearize': [float(relinearize_threshold), int(relinearize_skip)],
            **({'isam2_segments': segment_errors(data, ours, dict(zip(data['stamps'], P)))}
               if ours is not None else {})}


def calibrated_overrides(bag: str, params_file: Optional[str]) -> list:
    """``-p`` overrides r_vis, q_odo and landmark_init_range_sigma from ``calibrate`` on this
    bag (ITS GROUND TRUTH: calibration only, as a user calibrates their own robot)."""
    recorded = run_bag.recorded_settings(bag)
    settings, _node, _u = build_settings(
        params_file, None, [f'{k}:={ros_literal(v)}' for k, v in recorded.items()])
    values = calibrate(bag, settings)
    out = [f'r_vis:={ros_literal(list(values["r_vis"]))}',
           f'q_odo:={ros_literal(list(values["q_odo"]))}']
    if values['ranges'] and settings.landmark_init_range_sigma > 0:
        sigma = float(values['landmark_init_range_sigma'])
        out.append(f'landmark_init_range_sigma:={ros_literal(sigma)}')
    return out


def run_robot(directory: str, robot: int, out_dir: str, params_file: Optional[str],
              overrides: Sequence[str], duration: float = 0.0, isam2: bool = False,
              calibrate_each: bool = False, command_delay: Optional[float] = None,
              isam2_relinearize: tuple = (0.1, 10)) -> dict:
    bag = os.path.join(out_dir, f'mrclam_r{robot}.mcap')
    report = import_mrclam(directory, robot, bag, duration=duration, command_delay=command_delay)
    print(format_report(report), file=sys.stderr)
    recorded = run_bag.recorded_settings(bag)
    calibrated = calibrated_overrides(bag, params_file) if calibrate_each else []
    if calibrated:
        print(f'robot {robot}: calibrated against its ground truth: {" ".join(calibrated)}',
              file=sys.stderr)
    settings, node, _unknown = build_settings(
        params_file, None, [*(f'{k}:={ros_literal(v)}' for k, v in recorded.items()),
                            *calibrated, *overrides])
    estimates = run_bag.default_output(bag)
    result = run_bag.run(bag, estimates, settings, node, with_latency=True)
    data = read_bag(bag, settings)
    out, tracks = score(estimates, data, settings)
    if isam2:
        ours = {stamp: pc[0] for stamp, pc in estimated_poses(estimates).items()}
        out.update(score_isam2(data, settings, *isam2_relinearize, ours=ours))
    out.update(calibrated=calibrated)
    out.update(robot=robot, latency_p50_ms=result['latency_p50_ms'],
               latency_p99_ms=result['latency_p99_ms'], motion_links=result['motion_links'])
    out['figure'] = plot_robot(os.path.join(out_dir, f'mrclam_r{robot}.png'), robot, out,
                               *tracks)
    with open(os.path.join(out_dir, f'mrclam_r{robot}.json'), 'w') as f:
        json.dump(out, f, indent=1, default=_plain)     # kept as each robot finishes
    print(f'robot {robot}: ' + format_table([out]).split('\n')[2], file=sys.stderr)
    return out


def _plain(value):
    return value.item() if isinstance(value, np.generic) else str(value)


def plot_robot(path: str, robot: int, row: dict, truth, estimate, dead_reckoning,
               true_landmarks: dict, landmarks: dict) -> str:
    """One robot's figure: true, estimated and dead-reckoned trajectories, the true landmarks
    and the final estimated map, with the RMSEs in the title (PNG at ``path``)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8.0, 4.6), dpi=110)
    ax.plot(truth[:, 0], truth[:, 1], color='k', lw=1.0, label='ground truth (Vicon)')
    ax.plot(dead_reckoning[:, 0], dead_reckoning[:, 1], color='0.6', lw=0.8, ls='--',
            label=f'wheel dead reckoning ({row["dr_position_rmse_m"]:.2f} m RMSE)')
    ax.plot(estimate[:, 0], estimate[:, 1], color='tab:blue', lw=0.9,
            label=f'BCD-MHE estimate ({row["position_rmse_m"]:.2f} m RMSE)')
    if true_landmarks:
        xy = np.array(list(true_landmarks.values()))
        ax.plot(xy[:, 0], xy[:, 1], 'k+', ms=9, mew=1.5, label='landmarks, true')
    for j, (x, y) in sorted(landmarks.items()):
        ax.plot(x, y, 'o', color='tab:red', ms=4)
        ax.annotate(str(j), (x, y), fontsize=7, color='tab:red', xytext=(3, 3),
                    textcoords='offset points')
    if landmarks:
        ax.plot([], [], 'o', color='tab:red', ms=4, label='landmarks, estimated (final)')
    ax.set_aspect('equal')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.set_title(f'MRCLAM Dataset 6, robot {robot}')
    ax.legend(fontsize=7, loc='upper left', bbox_to_anchor=(1.02, 1.0))   # off the map
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def format_table(rows: list) -> str:
    nan = float('nan')
    lines = ['| robot | ticks | pos RMSE [m] | heading RMSE [rad] | final landmark [m] | ANEES | '
             'SPD | p50 / p99 [ms] | wheel DR pos RMSE [m] | wheel DR heading RMSE [rad] | '
             'aligned pos RMSE [m], ours / DR | ours / DR |', '|' + '---|' * 12]
    for r in rows:
        lines.append(f'| {r["robot"]} | {r["ticks"]} | {r["position_rmse_m"]:.3f} | '
                     f'{r["heading_rmse_rad"]:.3f} | {r["final_landmark_error_m"]:.3f} | '
                     f'{r["anees"]:.3g} | {"yes" if r["spd"] else "no"} | '
                     f'{r["latency_p50_ms"]:.2f} / {r["latency_p99_ms"]:.2f} | '
                     f'{r["dr_position_rmse_m"]:.3f} | {r["dr_heading_rmse_rad"]:.3f} | '
                     f'{r.get("position_rmse_aligned_m", nan):.3f} / '
                     f'{r.get("dr_position_rmse_aligned_m", nan):.3f} | '
                     f'{r["position_rmse_m"] / r["dr_position_rmse_m"]:.2f} |')
    if any('isam2_position_rmse_m' in r for r in rows):
        lines += ['', '| robot | iSAM2 pos RMSE [m] | iSAM2 heading RMSE [rad] | iSAM2 final '
                  'landmark [m] | iSAM2 ANEES | iSAM2 p50 / p99 [ms] | iSAM2 ticks | '
                  'ours / iSAM2 |',
                  '|' + '---|' * 8]
        for r in rows:
            if 'isam2_position_rmse_m' not in r:
                continue
            note = f' (failed: {r["isam2_failed"]})' if r['isam2_failed'] else ''
            lines.append(f'| {r["robot"]} | {r["isam2_position_rmse_m"]:.3f} | '
                         f'{r["isam2_heading_rmse_rad"]:.3f} | '
                         f'{r["isam2_final_landmark_error_m"]:.3f} | '
                         f'{r.get("isam2_anees", nan):.3g} | '
                         f'{r["isam2_p50_ms"]:.2f} / {r["isam2_p99_ms"]:.2f} | '
                         f'{r["isam2_ticks"]}{note} | '
                         f'{r["position_rmse_m"] / r["isam2_position_rmse_m"]:.2f} |')
    return '\n'.join(lines)


def _check_relinearize(values: Sequence[float]) -> None:
    """``--isam2-relinearize THRESHOLD SKIP``: a positive finite threshold, an integer skip >= 1."""
    threshold, skip = values
    if not (np.isfinite(threshold) and threshold > 0):
        raise ParameterError(f'--isam2-relinearize: THRESHOLD must be > 0, got {threshold:g}')
    if not (np.isfinite(skip) and skip >= 1 and skip == int(skip)):
        raise ParameterError(f'--isam2-relinearize: SKIP must be an integer >= 1, got {skip:g}')


def _check_out(out: str) -> None:
    """Create ``out`` if needed and check that a file can be written in it (OSError if not)."""
    os.makedirs(out, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out, prefix='.write-test-'):
        pass


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog='mrclam', description=__doc__.split('\n\n')[0])
    sub = parser.add_subparsers(dest='command', required=True)
    cal = sub.add_parser('calibrate', help='R_vis, Q_odo from a bag AGAINST ITS GROUND TRUTH '
                                           '(calibration only)')
    cal.add_argument('bag')
    run = sub.add_parser('run', help='import, run_bag and score robots of a run')
    run.add_argument('directory')
    run.add_argument('--robots', type=int, nargs='+', default=[1, 2, 3, 4, 5])
    run.add_argument('--out', default='runs/mrclam')
    run.add_argument('--params-file', default=None)
    run.add_argument('--duration', type=float, default=0.0)
    run.add_argument('-p', '--param', action='append', default=[])
    run.add_argument('--isam2', action='store_true',
                     help='also run GTSAM iSAM2 on the same measurements (the peer)')
    run.add_argument('--isam2-relinearize', type=float, nargs=2, default=[0.1, 10],
                     metavar=('THRESHOLD', 'SKIP'),
                     help="the peer's ISAM2Params relinearizeThreshold and relinearizeSkip "
                          "(default GTSAM's own: 0.1 10)")
    run.add_argument('--calibrate-each', action='store_true',
                     help='calibrate r_vis, q_odo and the range noise on each robot against '
                          'ITS GROUND TRUTH first (calibration only), then run with them')
    run.add_argument('--command-delay', type=float, default=None, metavar='S',
                     help='import_mrclam --command-delay: a command logged at t acts from t + S '
                          '(default: the importer\'s)')
    args = parser.parse_args(argv)
    try:                                  # plain user errors: one line, exit 2, before any work
        if args.command == 'calibrate':
            check_input_bag(args.bag)
        else:
            for robot in args.robots:
                robot_files(args.directory, robot)
            build_settings(args.params_file, None, args.param)
            _check_relinearize(args.isam2_relinearize)
            _check_out(args.out)
    except (BagError, MrclamFormatError, ParameterError) as e:
        parser.exit(2, f'mrclam {args.command}: {e}\n')
    except OSError as e:
        parser.exit(2, f'mrclam {args.command}: --out {args.out}: not a writable directory: '
                       f'{e.strerror or e}\n')
    if args.command == 'calibrate':
        recorded = run_bag.recorded_settings(args.bag)
        settings, _node, _u = build_settings(
            None, None, [f'{k}:={ros_literal(v)}' for k, v in recorded.items()])
        values = calibrate(args.bag, settings)
        print(f'# {values["bearings"]} bearings ({values["outliers"]} gross outliers left out, '
              f'worst {values["worst_outlier_rad"]:.3f} rad), {values["periods"]} odometry '
              f'periods')
        print(params_snippet(values))
        print(f'# median bearing error {values["bearing_median"]:+.4f} rad: a camera yawed in '
              f'the body frame (bearing_offset: {-values["bearing_median"]:.4f} would undo it)')
        fit = fit_command_delay(read_bag(args.bag, settings), settings)
        if 'turn_gain' in fit:
            print(f'# odometry against the truth, {fit["windows"]} windows of 1 s: heading '
                  f'change = {fit["turn_gain"]:.3f} x commanded, residual '
                  f'{fit["turn_residual"]:.4f} rad with the samples moved '
                  f'{fit["command_delay"]:+.2f} s later ({fit["turn_residual_at_zero"]:.4f} '
                  f'rad, gain {fit["turn_gain_at_zero"]:.3f} as recorded)')
            if abs(fit['command_delay']) >= DELAY_NOTICE:
                print(f'# the commands act {fit["command_delay"]:+.2f} s after the bag says: '
                      f're-import with that much more --command-delay')
        return 0
    rows = [run_robot(args.directory, r, args.out, args.params_file, args.param,
                      args.duration, args.isam2, args.calibrate_each, args.command_delay,
                      (args.isam2_relinearize[0], int(args.isam2_relinearize[1])))
            for r in args.robots]
    table = format_table(rows)
    with open(os.path.join(args.out, 'mrclam_table.md'), 'w') as f:
        f.write(table + '\n')
    print(table)
    return 0


if __name__ == '__main__':
    sys.exit(main())
