"""``BcdMhe``: the estimator you construct; the method is a setting.

``method: anchored`` (the default, ``core.anchored_mhe``) or ``method: bcd`` (the paper's
Algorithm 1 as written, ``core.algorithm``; profiles ``paper`` and ``consistent``). Both take
the same inputs and hand out the same ``TickEstimate``:

    est = BcdMhe(settings)
    est.start(stamp_ns, ids, bearings)                                   # tick 0
    est.step(stamp_ns, wheel_speeds, inertial, ids, bearings)            # every tick k >= 1

This module never imports rclpy.
"""
from __future__ import annotations

from typing import Optional

from threadpoolctl import threadpool_limits

from .algorithm import Algorithm1
from .anchored_mhe import AnchoredMhe
from .estimate import TickEstimate
from .settings import EstimatorSettings

METHODS = {"anchored": AnchoredMhe, "bcd": Algorithm1}


class BcdMhe:
    """The block-coordinate MHE of the settings' ``method``."""

    def __init__(self, settings: Optional[EstimatorSettings] = None):
        self.settings = settings or EstimatorSettings()
        if self.settings.blas_threads > 0:
            threadpool_limits(limits=self.settings.blas_threads, user_api="blas")
        self.engine = METHODS[self.settings.method](self.settings)
        self.models = self.engine.models

    @property
    def started(self) -> bool:
        return self.engine.started

    @property
    def k(self) -> int:
        return self.engine.k

    @property
    def n_landmarks(self) -> int:
        return self.engine.n_landmarks

    def start(self, stamp_ns: int, ids, bearings) -> TickEstimate:
        """Tick 0: z_hat_0 = z_0 (known); y_0 initialises the first landmarks."""
        return self.engine.start(stamp_ns, ids, bearings)

    def step(self, stamp_ns: int, wheel_speeds, inertial, ids, bearings) -> TickEstimate:
        """Visual tick k = previous + 1: wheel_speeds (m, 2) [right, left] rad/s at t_{k-1,i};
        inertial (3,) u_{k-1} (map frame); ids (M,), bearings (M, 2) y_k (body frame)."""
        return self.engine.step(stamp_ns, wheel_speeds, inertial, ids, bearings)

    def odometry_increment(self, wheel_speeds):
        """f_dis(z_hat_{k-1}, omega) - z_hat_{k-1}: what the wheels predict for u_{k-1}."""
        return self.engine.odometry_increment(wheel_speeds)

    def estimate(self) -> Optional[TickEstimate]:
        """The estimate of the last tick (None before ``start``)."""
        return self.engine.estimate()

    def close(self):
        self.engine.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
