"""``Engine``: what the three estimators share (``Algorithm1``, ``AnchoredMhe``, ``BatchMhe``).

The surface ``BcdMhe`` drives and the checks of one tick's inputs, written once: the tick
counter, the map size, the last estimate, the wheels' prediction of u_{k-1}, and the
validation of wheel_speeds omega_{k-1,0:m-1}, u_{k-1} and the frame y_k. Each engine sets
``settings``, ``models``, ``window``, ``map``, ``k`` and ``_last`` and says where its latest
pose is (``_latest_pose``). This module never imports rclpy.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .estimate import TickEstimate
from .landmark_init import ranges_by_id
from .measurements import checked_frame


class Engine:
    """Base of the estimator engines; ``start`` / ``step`` are theirs."""

    @property
    def started(self) -> bool:
        return self.k >= 0

    @property
    def n_landmarks(self) -> int:
        return len(self.map)

    def estimate(self) -> Optional[TickEstimate]:
        """The estimate of the last tick (None before ``start``)."""
        return self._last

    def _latest_pose(self) -> np.ndarray:
        """z_hat_{k-1}, the pose the next tick predicts from."""
        raise NotImplementedError

    def odometry_increment(self, wheel_speeds) -> np.ndarray:
        """f_dis(z_hat_{k-1}, omega_{k-1,0:m-1}) - z_hat_{k-1}: the increment the wheels
        predict over the next period, from the latest estimate (a stand-in for a lost u_{k-1})."""
        z = self._latest_pose()
        return self.models.f_dis_np(z, np.asarray(wheel_speeds, float)) - z

    def close(self):
        """Release the engine's worker threads (none by default)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- the checks of a tick's inputs --------------------------------------------------------
    def _check_start(self):
        if self.started:
            raise RuntimeError("start called twice")

    def _checked_motion(self, wheel_speeds, inertial, inertial_optional=False):
        """(W, u): wheel speeds (m, 2) and u_{k-1} (3,) as floats, or ValueError naming what
        is wrong; u is None where ``inertial`` is None and ``inertial_optional``."""
        if not self.started:
            raise RuntimeError("step before start")
        m = self.settings.m
        W = np.asarray(wheel_speeds, float)
        if W.shape != (m, 2):
            raise ValueError(f"wheel_speeds must be ({m}, 2), got {W.shape}")
        if not np.all(np.isfinite(W)):
            raise ValueError("wheel_speeds contain non-finite values")
        if inertial is None and inertial_optional:
            return W, None
        u = np.asarray(inertial, float).reshape(-1)
        if u.shape != (3,) or not np.all(np.isfinite(u)):
            raise ValueError(f"inertial increment must be 3 finite numbers, got {inertial!r}")
        return W, u

    def _checked_frame(self, ids, bearings, ranges):
        """(ids, Y) of y_k, checked; this frame's ranges (if any) kept by id."""
        ids, Y = checked_frame(ids, bearings)
        self._ranges = ranges_by_id(ids, ranges)
        return ids, Y
