"""Offline evaluation: run the estimator over a simulated scenario, score it against truth.

Ground truth enters only here, after the estimator has produced its estimate of a tick, never
before: the estimator is fed the measurement records of each tick and nothing else.
Dead-reckoning baselines (wheel odometry alone; inertial increments alone) are computed from
the same measurements, to say what the landmarks buy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Optional

import numpy as np

from ..core.angles import wrap_angle
from ..core.models import Models
from ..core.settings import DEFAULT_PROFILE, EstimatorSettings, profile
from sim_ros import Simulator, load_scenario

from .feed import feed_ticks


@dataclass
class RunResult:
    """Per-tick errors of one run (arrays over ticks k = 0..K)."""

    stamps_ns: np.ndarray
    position_error: np.ndarray        # ||x_hat - x|| [m]
    heading_error: np.ndarray         # |wrap(theta_hat - theta)| [rad]
    landmark_error: np.ndarray        # mean over known landmarks of ||l_hat - l|| [m] (NaN if none)
    known_landmarks: np.ndarray       # number of landmarks in the map
    nees_pose: np.ndarray             # e^T Pi_zz^-1 e of the pose error
    latency_s: np.ndarray             # wall time of each tick's estimator call
    dr_odometry_position_error: np.ndarray
    dr_inertial_position_error: np.ndarray
    truth_poses: np.ndarray
    estimated_poses: np.ndarray
    final_landmarks: dict = field(default_factory=dict)   # id -> (estimate (2,), truth (2,), cov)
    landmark_nees: np.ndarray = field(default_factory=lambda: np.zeros(0))  # final, per landmark

    def summary(self, tail: float = 0.1) -> dict:
        """Numbers that describe the run; `tail` is the final fraction of ticks averaged."""
        n = max(1, int(round(tail * self.position_error.size)))
        lat = self.latency_s[1:] * 1e3 if self.latency_s.size > 1 else self.latency_s * 1e3
        return {
            "ticks": int(self.position_error.size),
            "final_position_error_m": float(np.mean(self.position_error[-n:])),
            "final_heading_error_rad": float(np.mean(self.heading_error[-n:])),
            "final_landmark_error_m": float(np.nanmean(self.landmark_error[-n:])),
            "mean_position_error_m": float(np.mean(self.position_error)),
            "max_position_error_m": float(np.max(self.position_error)),
            "landmarks_known": int(self.known_landmarks[-1]),
            "dr_odometry_final_position_error_m": float(np.mean(self.dr_odometry_position_error[-n:])),
            "dr_inertial_final_position_error_m": float(np.mean(self.dr_inertial_position_error[-n:])),
            "mean_pose_nees": float(np.mean(self.nees_pose[1:])) if self.nees_pose.size > 1 else float("nan"),
            "latency_p50_ms": float(np.percentile(lat, 50)),
            "latency_p99_ms": float(np.percentile(lat, 99)),
            "latency_max_ms": float(np.max(lat)),
        }


def run_ticks(ticks: Iterable, truth_landmarks: dict, settings: Optional[EstimatorSettings] = None,
              on_estimate=None) -> RunResult:
    """Feed simulator ticks (``sim_ros.SimTick``-like) to a fresh estimator (``eval.feed``) and
    score it.

    `truth_landmarks` maps id -> (2,) true position; used for scoring only.
    `on_estimate(tick, estimate)` is called after every tick (e.g. to record or plot).
    Latency is the estimator's own wall time of each tick (``TickEstimate.timing['total']``).
    """
    settings = settings or EstimatorSettings()
    models = Models(settings.robot, settings.dt_odo, settings.m)
    rows = []
    z_odo = z_in = None
    for tick, e in feed_ticks(ticks, settings):
        y = tick.bearings
        if tick.k == 0:
            z_odo = e.pose.copy()
            z_in = e.pose.copy()
        else:
            W = np.stack([w.omega for w in tick.odometry])
            z_odo = models.f_dis_np(z_odo, W)
            z_in = z_in + tick.inertial.delta
        latency = e.timing['total']
        truth = tick.truth.pose
        err = e.pose - truth
        err[2] = wrap_angle(err[2])
        if e.landmark_ids.size:
            true_l = np.stack([truth_landmarks[int(j)] for j in e.landmark_ids])
            lerr = float(np.mean(np.linalg.norm(e.landmarks - true_l, axis=1)))
        else:
            lerr = np.nan
        nees = float(err @ np.linalg.solve(e.pose_covariance, err))
        rows.append((y.stamp_ns, np.linalg.norm(err[:2]), abs(err[2]), lerr, e.landmark_ids.size,
                     nees, latency, np.linalg.norm(z_odo[:2] - truth[:2]),
                     np.linalg.norm(z_in[:2] - truth[:2]), truth, e.pose))
        if on_estimate is not None:
            on_estimate(tick, e)
    cols = list(zip(*rows))
    final = {}
    lnees = []
    for j, l, P in zip(e.landmark_ids, e.landmarks, e.landmark_covariances):
        tl = np.asarray(truth_landmarks[int(j)], float)
        final[int(j)] = (l.copy(), tl, P.copy())
        d = l - tl
        lnees.append(float(d @ np.linalg.solve(P, d)))
    return RunResult(
        stamps_ns=np.array(cols[0], dtype=np.int64), position_error=np.array(cols[1]),
        heading_error=np.array(cols[2]), landmark_error=np.array(cols[3]),
        known_landmarks=np.array(cols[4]), nees_pose=np.array(cols[5]), latency_s=np.array(cols[6]),
        dr_odometry_position_error=np.array(cols[7]), dr_inertial_position_error=np.array(cols[8]),
        truth_poses=np.array(cols[9]), estimated_poses=np.array(cols[10]),
        final_landmarks=final, landmark_nees=np.array(lnees))


def run_scenario(scenario: str = "circle", seed: Optional[int] = None,
                 settings: Optional[EstimatorSettings] = None, overrides: Optional[dict] = None,
                 on_estimate=None) -> RunResult:
    """Simulate `scenario` (a config/ name or a YAML path) and run the estimator over it."""
    cfg = load_scenario(scenario, overrides=overrides)
    sim = Simulator(cfg, seed=seed)
    truth = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    if settings is None:
        settings = settings_for_scenario(cfg)
    return run_ticks(sim.ticks(), truth, settings, on_estimate=on_estimate)


def settings_for_scenario(cfg, profile_name: str = DEFAULT_PROFILE, **changes) -> EstimatorSettings:
    """Estimator settings whose robot, clocks, noise model and landmark initialisation match a
    scenario's config (the init depth follows the sensor's range, a sensor spec, not truth)."""
    base = profile(profile_name)
    values = dict(
        landmark_init_depth=0.95 * cfg.bearing_range, landmark_init_sigma_along=0.25 * cfg.bearing_range,
        wheel_separation=cfg.robot.D, wheel_radius_right=cfg.robot.R_r,
        wheel_radius_left=cfg.robot.R_l, dt_odo=cfg.dt_odo, dt_vis=cfg.dt_vis,
        r_vis=tuple(np.diag(cfg.R_vis)), q_in=tuple(np.diag(cfg.Q_in)), q_odo=tuple(np.diag(cfg.Q_odo)))
    values.update(changes)
    return base.replace(**values)
