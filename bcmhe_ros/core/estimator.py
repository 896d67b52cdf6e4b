"""``BcdMhe``: the estimator you construct; the method is a setting.

``method: anchored`` (the default, ``core.anchored_mhe``) or ``method: bcd`` (the paper's
Algorithm 1 as written, ``core.algorithm``; profiles ``paper`` and ``consistent``) or
``method: batch`` (the paper's batch MHE P_k,ba that Algorithm 1 decomposes, ``core.batch_mhe``;
profile ``batch``). All take the same inputs and hand out the same ``TickEstimate``:

    est = BcdMhe(settings)
    est.start(stamp_ns, ids, bearings)                                   # tick 0
    est.step(stamp_ns, wheel_speeds, inertial, ids, bearings)            # every tick k >= 1

This module never imports rclpy.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
from threadpoolctl import threadpool_limits

from .algorithm import Algorithm1
from .anchored_mhe import AnchoredMhe
from .batch_mhe import BatchMhe
from .casadi_eval import SYMBOLIC_LOCK
from .estimate import TickEstimate
from .guard import EstimatorFault, estimate_is_sound, restore, snapshot
from .measurements import has_duplicates
from .settings import EstimatorSettings

METHODS = {"anchored": AnchoredMhe, "bcd": Algorithm1, "batch": BatchMhe}


class BcdMhe:
    """The block-coordinate MHE of the settings' ``method``.

    A tick that raises or gives a non-finite estimate (or a covariance that is not positive
    definite) is undone and run again without its bearings; if that fails too the state stays
    as before the tick and ``EstimatorFault`` is raised (``core.guard``). ``faults`` lists
    (tick stamp, reason, 'restored' or 'skipped') of each such tick."""

    def __init__(self, settings: Optional[EstimatorSettings] = None):
        self.settings = settings or EstimatorSettings()
        if self.settings.blas_threads > 0:
            threadpool_limits(limits=self.settings.blas_threads, user_api="blas")
        with SYMBOLIC_LOCK:           # its CasADi functions are built and generated here
            self.engine = METHODS[self.settings.method](self.settings)
        self.models = self.engine.models
        self.faults: list = []

    @property
    def started(self) -> bool:
        return self.engine.started

    @property
    def k(self) -> int:
        return self.engine.k

    @property
    def n_landmarks(self) -> int:
        return self.engine.n_landmarks

    def start(self, stamp_ns: int, ids, bearings, ranges=None) -> TickEstimate:
        """Tick 0: z_hat_0 = z_0 (known); y_0 initialises the first landmarks."""
        return self._guarded(self.engine.start, (stamp_ns,), ids, bearings, ranges)

    def step(self, stamp_ns: int, wheel_speeds, inertial, ids, bearings,
             ranges=None) -> TickEstimate:
        """Visual tick k = previous + 1: wheel_speeds (m, 2) [right, left] rad/s at t_{k-1,i};
        inertial (3,) u_{k-1} (map frame); ids (M,), bearings (M, 2) y_k (body frame);
        ranges (M,) [m] or None, measured ranges where the sensor gives them (NaN where not),
        used only to place new landmarks (``landmark_init_range_sigma``)."""
        return self._guarded(self.engine.step, (stamp_ns, wheel_speeds, inertial), ids, bearings,
                             ranges)

    def _guarded(self, call, args, ids, bearings, ranges=None) -> TickEstimate:
        error = self._malformed(ids, bearings, ranges)
        if error is not None:             # a caller's error: nothing is changed, it is told
            raise ValueError(error)
        snap = snapshot(self.engine, ids)
        reason = self._implausible(bearings)
        frames = [(ids, bearings, ranges)] if reason is None else []   # implausible: left out
        for frame in frames + [(np.zeros(0, np.int64), np.zeros((0, 2)), None)]:
            try:
                est = call(*args, *frame)
            except ValueError as e:
                if not isinstance(e, np.linalg.LinAlgError):
                    restore(self.engine, snap)      # bad arguments (checked before any change)
                    raise
                reason = reason or f'{type(e).__name__}: {e}'
            except Exception as e:  # noqa: BLE001 - any failure of the numerics: undo the tick
                reason = reason or f'{type(e).__name__}: {e}'
            else:
                if estimate_is_sound(est):
                    if reason is not None:
                        self.faults.append((int(args[0]), reason, 'restored'))
                    return est
                reason = reason or 'non-finite estimate or covariance not positive definite'
            restore(self.engine, snap)
        self.faults.append((int(args[0]), reason, 'skipped'))
        raise EstimatorFault(f'tick at {int(args[0])} ns failed ({reason}), also without its '
                             f'bearings; skipped, the state is that of the tick before')

    @staticmethod
    def _malformed(ids, bearings, ranges=None) -> Optional[str]:
        """A frame no caller should pass (``start``/``step`` raise ValueError, nothing changes):
        mismatched shapes, duplicate ids, non-finite values."""
        ids = np.asarray(ids).reshape(-1)
        Y = np.asarray(bearings, dtype=float)
        if Y.size % 2 or Y.reshape(-1, 2).shape[0] != ids.shape[0]:
            return f'{ids.shape[0]} ids but bearings of shape {Y.shape}'
        if ranges is not None and np.asarray(ranges).reshape(-1).shape[0] != ids.shape[0]:
            return f'{ids.shape[0]} ids but {np.asarray(ranges).size} ranges'
        if has_duplicates(ids):
            return 'duplicate landmark ids in one bearing frame'
        if not np.all(np.isfinite(Y)):
            return 'bearings must be finite'
        return None

    def _implausible(self, bearings) -> Optional[str]:
        """Why a well-formed frame cannot be used (None: it can): bearing norms outside the
        band. Such a frame is left out whole and the fault recorded; the TickAssembler drops
        such points one by one before they get here."""
        Y = np.asarray(bearings, dtype=float).reshape(-1, 2)
        s = self.settings
        norm = np.hypot(Y[:, 0], Y[:, 1])
        if np.any((norm < s.bearing_norm_min) | (norm > s.bearing_norm_max)):
            return (f'bearing norms outside [bearing_norm_min, bearing_norm_max] = '
                    f'[{s.bearing_norm_min:g}, {s.bearing_norm_max:g}]')
        return None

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
