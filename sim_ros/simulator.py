"""Measurement simulator of the paper's section II models, tick by visual tick.

The true pose is integrated with RK4 from the continuous reference omega_ref(t) (not the held
samples) at ``fine_substeps`` per odometry step, from z0 = (0, 0, 0) at t_0, using the shared
continuous model ``bcmhe_ros.core.robot.diff_drive_numpy`` (``eq:diff_drive``). Measurements:

* wheel speeds omega_{k,i} = omega_ref(t_{k,i}) + N(0, Q_odo)          (``eq:odo_meas``)
* inertial increments u_k = z(t_{k+1}) - z(t_k) + N(0, Q_in), map frame (``eq:inertial_meas_1``)
* bearings y_k^j = R(-theta) (l_j - x) / ||l_j - x|| + N(0, R_vis) for every landmark with
  ||l_j - x|| <= bearing_range                                          (``eq:bearing``)

All noise comes from one ``numpy.random.Generator(PCG64(seed))`` drawn in a fixed order
(per tick: odometry (m, 2), inertial (3,), bearings (M_k, 2)), so a seed gives bit-identical
output on every run. This module never imports rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from bcmhe_ros.core.measurements import BearingFrame, InertialDelta, PoseTruth, WheelSpeeds
from bcmhe_ros.core.robot import RobotParams, diff_drive_numpy
from sim_ros.landmarks import layout_landmarks
from sim_ros.scenario import ScenarioConfig
from sim_ros.trajectories import make_trajectory


@dataclass(frozen=True)
class SimTick:
    """Everything that arrives at visual tick k; it carries the period that ENDS at t_k."""

    k: int
    odometry: tuple[WheelSpeeds, ...]
    """The m samples omega_{k-1,i} stamped t_{k-1,i}, i = 0..m-1 (empty for k = 0)."""
    inertial: InertialDelta | None
    """u_{k-1} over [t_{k-1}, t_k], covariance Q_in (None for k = 0)."""
    bearings: BearingFrame
    """y_k at t_k: landmarks within bearing_range of the TRUE position, ids ascending."""
    truth: PoseTruth
    """z(t_k), for evaluation only."""


def integrate_truth(omega_ref: Callable[[np.ndarray], np.ndarray], robot: RobotParams,
                    dt_odo: float, n_steps: int, substeps: int, z0=(0.0, 0.0, 0.0),
                    chunk: int = 1000) -> np.ndarray:
    """Classical RK4 of ``eq:diff_drive`` under the continuous input omega_ref(t).

    Returns the (n_steps + 1, 3) poses at t = n dt_odo. The right-hand side does not depend
    on the position and its yaw rate not on the state at all, so the headings of all RK4
    stages follow from a cumulative sum; the stages are then evaluated for a whole chunk at
    once and summed in order. This is the same sequential RK4, vectorised.
    """
    h = dt_odo / substeps
    out = np.empty((n_steps + 1, 3))
    z = np.asarray(z0, dtype=float).copy()
    out[0] = z
    for start in range(0, n_steps, chunk):
        stop = min(n_steps, start + chunk)
        n = (stop - start) * substeps
        t = (start * substeps + np.arange(n)) * h
        om1, om2, om4 = omega_ref(t), omega_ref(t + 0.5 * h), omega_ref(t + h)
        stage = np.zeros((n, 3))
        k1 = diff_drive_numpy(stage, om1, robot)
        k2w = diff_drive_numpy(stage, om2, robot)[:, 2]
        k4w = diff_drive_numpy(stage, om4, robot)[:, 2]
        theta = np.cumsum(np.concatenate([[z[2]], h / 6.0 * (k1[:, 2] + 4.0 * k2w + k4w)]))[:-1]
        stage[:, 2] = theta
        k1 = diff_drive_numpy(stage, om1, robot)
        stage[:, 2] = theta + 0.5 * h * k1[:, 2]
        k2 = diff_drive_numpy(stage, om2, robot)
        stage[:, 2] = theta + 0.5 * h * k2[:, 2]
        k3 = diff_drive_numpy(stage, om2, robot)
        stage[:, 2] = theta + h * k3[:, 2]
        k4 = diff_drive_numpy(stage, om4, robot)
        dz = h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        path = np.cumsum(np.concatenate([z[None, :], dz], axis=0), axis=0)
        out[start + 1:stop + 1] = path[substeps::substeps]
        z = path[-1]
    return out


def true_bearings(pose: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Noise-free ``eq:bearing``: (M, 2) body-frame unit vectors R(-theta) (l - x)/||l - x||."""
    d = landmarks - pose[:2]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


class Simulator:
    """Simulated measurements of one scenario; ``seed`` overrides ``cfg.seed``.

    ``landmarks`` (J, 2) and ``landmark_ids`` (J,) are ground truth, for evaluation only.
    The truth is computed at construction; noise is drawn while iterating :meth:`ticks`,
    and every call of :meth:`ticks` restarts the generator, so it yields the same data.
    """

    def __init__(self, cfg: ScenarioConfig, seed: int | None = None):
        self.cfg = cfg
        self.seed = cfg.seed if seed is None else int(seed)
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        self.trajectory = make_trajectory(cfg.trajectory, cfg.robot)
        self.landmarks, self.landmark_ids = layout_landmarks(cfg)
        n_odo = cfg.n_ticks * cfg.m
        self._odo_stamps = _frozen(cfg.t0_ns + np.arange(n_odo + 1, dtype=np.int64)
                                   * np.int64(cfg.dt_odo_ns))
        t = np.arange(n_odo) * (cfg.dt_odo_ns * 1e-9)
        self._omega_ref = _frozen(self.trajectory.wheel_speeds(t))
        self._truth = _frozen(integrate_truth(self.trajectory.wheel_speeds, cfg.robot,
                                              cfg.dt_odo_ns * 1e-9, n_odo, cfg.fine_substeps))

    # ground truth and references (evaluation only) --------------------------------------
    def truth_trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """Stamps (n_ticks m + 1,) int64 ns and true poses (n_ticks m + 1, 3) at odometry rate."""
        return self._odo_stamps, self._truth

    def reference_wheel_speeds(self) -> tuple[np.ndarray, np.ndarray]:
        """Stamps t_{k,i} (n_ticks m,) and noise-free omega_ref(t_{k,i}) (n_ticks m, 2)."""
        return self._odo_stamps[:-1], self._omega_ref

    def true_pose(self, k: int) -> np.ndarray:
        """z(t_k) (3,)."""
        return self._truth[k * self.cfg.m]

    # measurements ------------------------------------------------------------------------
    def ticks(self) -> Iterator[SimTick]:
        """Yield :class:`SimTick` for k = 0..n_ticks, in order."""
        cfg, m = self.cfg, self.cfg.m
        rng = np.random.Generator(np.random.PCG64(self.seed))
        scale = cfg.noise_scale
        L_odo = scale * np.linalg.cholesky(cfg.Q_odo)
        L_in = scale * np.linalg.cholesky(cfg.Q_in)
        L_vis = scale * np.linalg.cholesky(cfg.R_vis)
        r2 = cfg.bearing_range ** 2
        for k in range(cfg.n_ticks + 1):
            odometry: tuple[WheelSpeeds, ...] = ()
            inertial = None
            if k > 0:
                base = (k - 1) * m
                omega = self._omega_ref[base:base + m] + rng.standard_normal((m, 2)) @ L_odo.T
                odometry = tuple(WheelSpeeds(int(self._odo_stamps[base + i]), _frozen(omega[i]))
                                 for i in range(m))
                delta = self._truth[base + m] - self._truth[base] + L_in @ rng.standard_normal(3)
                inertial = InertialDelta(int(self._odo_stamps[base]),
                                         int(self._odo_stamps[base + m]), _frozen(delta),
                                         cfg.Q_in)
            stamp = int(self._odo_stamps[k * m])
            pose = self._truth[k * m]
            seen = np.flatnonzero(np.sum((self.landmarks - pose[:2]) ** 2, axis=1) <= r2)
            y = true_bearings(pose, self.landmarks[seen])
            y = y + rng.standard_normal((seen.size, 2)) @ L_vis.T
            yield SimTick(k=k, odometry=odometry, inertial=inertial,
                          bearings=BearingFrame(stamp, _frozen(self.landmark_ids[seen].copy()),
                                                _frozen(y)),
                          truth=PoseTruth(stamp, _frozen(pose.copy())))

    def run(self) -> list[SimTick]:
        """All ticks as a list."""
        return list(self.ticks())
