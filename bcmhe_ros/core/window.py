"""The MHE window: a ring buffer of the last N+1 ticks.

Each record keeps what the arrival cost at window start and the subproblems need later,
exactly as it was at that tick (docs/design.md C4: keep the history, don't recompute it):
z_hat_k, Pi_zz,k, the inertial increment u_{k-1} that ends at k, the bearing frame y_k
(as landmark indices), and the map l_hat_k, Pi_jj,k as published at k (a read-only
``MapSnapshot`` that shares its unchanged chunks with the ticks before: O(changed rows) per
tick, not a copy of the map).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .landmark_map import MapSnapshot


@dataclass
class TickRecord:
    k: int
    stamp_ns: int
    z_hat: np.ndarray            # (3,)
    P_zz: np.ndarray             # (3,3)
    u_in: Optional[np.ndarray]   # (3,) u_{k-1}, None at k = 0
    seen: np.ndarray             # (M,) landmark indices seen at k
    bearings: np.ndarray         # (M,2)
    landmarks: Optional[MapSnapshot]  # l_hat_k and Pi_jj,k of every known landmark
    frame_row: Optional[np.ndarray] = None   # (count, seen address, bearings address) for
    #                                          the C layouts (core.layout_kernels.frame_row)


class Window:
    """Ring buffer of TickRecords holding ticks k-N .. k."""

    def __init__(self, horizon: int):
        self.horizon = int(horizon)
        self._records: deque = deque(maxlen=self.horizon + 1)

    def push(self, record: TickRecord) -> None:
        if self._records and record.k != self._records[-1].k + 1:
            raise ValueError(f"window expects tick {self._records[-1].k + 1}, got {record.k}")
        self._records.append(record)

    def __len__(self):
        return len(self._records)

    def __getitem__(self, i) -> TickRecord:
        return self._records[i]

    def __iter__(self):
        return iter(self._records)

    def last(self, n: int):
        """The last n records, oldest first."""
        n = min(n, len(self._records))
        return [self._records[i] for i in range(len(self._records) - n, len(self._records))]
