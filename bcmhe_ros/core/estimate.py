"""What the estimator hands out after each visual tick (every method)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .landmark_map import MapSnapshot


@dataclass(frozen=True)
class TickEstimate:
    """What the estimator knows after visual tick k.

    The map is a read-only :class:`~core.landmark_map.MapSnapshot` shared with the estimator
    (publishing it costs O(landmarks changed), not a copy of the map); ``landmark_ids``,
    ``landmarks`` and ``landmark_covariances`` assemble it into arrays on first use."""

    k: int
    stamp_ns: int
    pose: np.ndarray                 # (3,) z_hat_k [m, m, rad], map frame, theta unwrapped
    pose_covariance: np.ndarray      # (3,3) Pi_zz,k
    map: MapSnapshot                 # every known landmark, in first-seen order
    seen_ids: np.ndarray             # (M,) ids seen at k
    new_ids: np.ndarray              # ids first seen at k
    timing: dict = field(default_factory=dict)  # seconds per stage of this tick
    gated_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """ids whose bearing at k the Mahalanobis gate rejected (``bearing_gate``; anchored)."""

    @property
    def landmark_ids(self) -> np.ndarray:
        """(n,) ids of every known landmark, in first-seen order (read-only)."""
        return self.map.ids

    @property
    def landmarks(self) -> np.ndarray:
        """(n,2) l_hat_k [m] (read-only)."""
        return self.map.means

    @property
    def landmark_covariances(self) -> np.ndarray:
        """(n,2,2) Pi_jj,k (read-only)."""
        return self.map.covariances

    @classmethod
    def of_arrays(cls, *, landmark_ids, landmarks, landmark_covariances, **fields):
        """A TickEstimate from map arrays (copied), e.g. read back from messages."""
        return cls(map=MapSnapshot.of_arrays(landmark_ids, landmarks, landmark_covariances),
                   **fields)
