"""Timestamped measurement records shared by the simulator, the estimator and the nodes.

Stamps are integer nanoseconds (ROS time), so tick alignment never suffers float drift.
Frames follow REP-103/105: the map frame is the known initial pose (paper section II-D);
bearings are unit vectors in the robot body frame (base_link, x forward, y left).
This module never imports rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


@dataclass(frozen=True)
class WheelSpeeds:
    """One odometry sample omega_{k,i} (``eq:odo_meas``), held constant until the next one."""

    stamp_ns: int
    omega: np.ndarray
    """(2,) measured wheel angular velocities [right, left] in rad/s."""


@dataclass(frozen=True)
class InertialDelta:
    """Integrated inertial increment u_k = z(t_{k+1}) - z(t_k) + d_in (``eq:inertial_meas_1``).

    A map-frame increment of (x1, x2, theta); theta is not wrapped.
    """

    start_ns: int
    end_ns: int
    delta: np.ndarray
    """(3,) [dx1 m, dx2 m, dtheta rad] in the map frame."""
    covariance: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    """(3, 3) covariance of the increment (Q_in); NaN when the source does not say."""


@dataclass(frozen=True)
class BearingFrame:
    """The bearing array y_k of one visual tick (``eq:bearing``) with known data association."""

    stamp_ns: int
    ids: np.ndarray
    """(M,) int64 landmark ids, unique within the frame."""
    bearings: np.ndarray
    """(M, 2) body-frame bearing vectors (unit vector plus noise, not renormalised)."""
    ranges: Optional[np.ndarray] = None
    """(M,) measured ranges [m] where the sensor gives them (NaN where it does not), else None.
    Used only to place a new landmark (``landmark_init_range_sigma``)."""


@dataclass(frozen=True)
class PoseTruth:
    """Ground-truth pose for evaluation only; never given to the estimator."""

    stamp_ns: int
    pose: np.ndarray
    """(3,) [x1 m, x2 m, theta rad] in the map frame, theta unwrapped."""


def has_duplicates(ids) -> bool:
    """Whether an id appears more than once in ``ids`` (one sort: ``np.unique``'s hash table
    took ~78 us on 1,000 ids, this ~8 us)."""
    s = np.sort(np.asarray(ids).reshape(-1))
    return bool(s.size > 1 and np.any(s[1:] == s[:-1]))


def checked_frame(ids, bearings) -> tuple:
    """(ids (M,) int64, y_k (M, 2)) of a bearing frame for an estimator; ValueError if the
    counts differ, an id repeats, or a bearing is not a finite vector of norm >= 1e-9."""
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    Y = np.asarray(bearings, float).reshape(-1, 2)
    if Y.shape[0] != ids.shape[0]:
        raise ValueError(f"{ids.shape[0]} ids but {Y.shape[0]} bearings")
    if has_duplicates(ids):
        raise ValueError("duplicate landmark ids in one bearing frame")
    # the norm as np.linalg.norm computes it (sqrt of y0^2 + y1^2): the same decisions
    with np.errstate(over="ignore"):                 # a huge finite bearing is not zero
        short = np.sqrt(Y[:, 0] * Y[:, 0] + Y[:, 1] * Y[:, 1]) < 1e-9
    if not np.all(np.isfinite(Y)) or np.any(short):
        raise ValueError("bearings must be finite, non-zero vectors")
    return ids, Y
