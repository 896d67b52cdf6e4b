"""The landmark map of Algorithm 1: l_hat_j and Pi_jj of every landmark seen so far.

Rows are in first-seen order. Besides the estimate, each row keeps its initialisation (the
prior of (P_k,l,j) while the landmark is younger than the window: it has no l_hat_{k-N}) and
the tick it was first seen. Arrays grow by doubling, so adding a landmark is amortised O(1).
This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np


class LandmarkMap:
    """Landmark id -> row, and per row: estimate, covariance, initialisation, first tick."""

    def __init__(self):
        self._index: dict = {}
        self._ids = np.zeros(0, dtype=np.int64)
        self._l = np.zeros((0, 2))
        self._P = np.zeros((0, 2, 2))
        self._l_init = np.zeros((0, 2))
        self._P_init = np.zeros((0, 2, 2))
        self._born = np.zeros(0, dtype=np.int64)
        self._n = 0

    def __len__(self) -> int:
        return self._n

    # -- views of the first len(self) rows (writable: the estimator updates them in place) ---
    @property
    def ids(self) -> np.ndarray:
        """(n,) landmark ids, in first-seen order."""
        return self._ids[:self._n]

    @property
    def means(self) -> np.ndarray:
        """(n, 2) l_hat."""
        return self._l[:self._n]

    @property
    def covariances(self) -> np.ndarray:
        """(n, 2, 2) Pi_jj."""
        return self._P[:self._n]

    @property
    def initial_means(self) -> np.ndarray:
        """(n, 2) the initialisation of each landmark."""
        return self._l_init[:self._n]

    @property
    def initial_covariances(self) -> np.ndarray:
        """(n, 2, 2) the covariance of that initialisation."""
        return self._P_init[:self._n]

    @property
    def born(self) -> np.ndarray:
        """(n,) the tick each landmark was first seen."""
        return self._born[:self._n]

    # -- changes ------------------------------------------------------------------------------
    def lookup(self, ids: np.ndarray) -> np.ndarray:
        """Rows of ``ids`` (M,), -1 for an id not in the map (nothing is added)."""
        return np.array([self._index.get(j, -1) for j in ids.tolist()], dtype=np.int64)

    def admit(self, ids: np.ndarray, k: int) -> tuple[np.ndarray, list]:
        """Rows of ``ids`` (M,), adding the unknown ones as first seen at tick k.

        Returns (rows (M,), positions in ``ids`` of the new ones); the new rows must then get
        their first estimate through :meth:`initialise`."""
        rows = np.empty(ids.size, dtype=np.int64)
        new = []
        for n, j in enumerate(ids.tolist()):
            i = self._index.get(j)
            if i is None:
                new.append(n)
                i = self._append(j, k)
            rows[n] = i
        return rows, new

    def initialise(self, rows: np.ndarray, means: np.ndarray, covariances: np.ndarray):
        """The first estimate of new rows, which is also their initialisation."""
        self._l[rows], self._P[rows] = means, covariances
        self._l_init[rows], self._P_init[rows] = means, covariances

    def _append(self, landmark_id: int, k: int) -> int:
        i = self._n
        if i == self._ids.shape[0]:
            cap = max(16, 2 * i)

            def grow(a):
                out = np.zeros((cap,) + a.shape[1:], dtype=a.dtype)
                out[:i] = a[:i]
                return out

            self._ids, self._born = grow(self._ids), grow(self._born)
            self._l, self._l_init = grow(self._l), grow(self._l_init)
            self._P, self._P_init = grow(self._P), grow(self._P_init)
        self._ids[i] = landmark_id
        self._born[i] = k
        self._index[landmark_id] = i
        self._n = i + 1
        return i

    # -- snapshot / restore (the estimator's guard against a poisoned tick) -------------------
    def known_rows(self, ids) -> np.ndarray:
        """Rows of the ids of ``ids`` that are already in the map."""
        get = self._index.get
        return np.fromiter((i for i in (get(j) for j in np.asarray(ids).tolist())
                            if i is not None), dtype=np.int64)

    def snapshot(self, rows: np.ndarray) -> tuple:
        """What a tick that updates only ``rows`` and appends new rows can change."""
        return self._n, rows, self._l[rows].copy(), self._P[rows].copy()

    def restore(self, snap: tuple):
        """Undo the changes since :meth:`snapshot`: rows added since are removed."""
        n, rows, l, P = snap
        for j in self._ids[n:self._n].tolist():
            del self._index[j]
        self._n = n
        self._l[rows], self._P[rows] = l, P
