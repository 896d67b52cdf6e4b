"""What the estimator hands out after each visual tick (both methods)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class TickEstimate:
    """What the estimator knows after visual tick k."""

    k: int
    stamp_ns: int
    pose: np.ndarray                 # (3,) z_hat_k [m, m, rad], map frame, theta unwrapped
    pose_covariance: np.ndarray      # (3,3) Pi_zz,k
    landmark_ids: np.ndarray         # (n,) ids of every known landmark, in first-seen order
    landmarks: np.ndarray            # (n,2) l_hat_k [m]
    landmark_covariances: np.ndarray  # (n,2,2) Pi_jj,k
    seen_ids: np.ndarray             # (M,) ids seen at k
    new_ids: np.ndarray              # ids first seen at k
    timing: dict = field(default_factory=dict)  # seconds per stage of this tick
    gated_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """ids whose bearing at k the Mahalanobis gate rejected (``bearing_gate``; anchored)."""
