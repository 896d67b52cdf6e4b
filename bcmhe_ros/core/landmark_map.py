"""The landmark map of Algorithm 1: l_hat_j and Pi_jj of every landmark seen so far.

Rows are in first-seen order. Besides the estimate, each row keeps its initialisation (the
prior of (P_k,l,j) while the landmark is younger than the window: it has no l_hat_{k-N}) and
the tick it was first seen. Arrays grow by doubling, so adding a landmark is amortised O(1).

What the estimator hands out after a tick is a :class:`MapSnapshot` (``published``): the map
in chunks of ``CHUNK`` rows that are never written after they are made. A tick rebuilds only
the chunks holding rows it changed (``touch``, or the methods below, mark them) and shares the
others with the snapshots before it, so publishing costs O(rows changed + rows / CHUNK), not a
copy of the map, and a snapshot stays valid however the map changes after it.
This module never imports rclpy.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .id_index import IdIndex

CHUNK = 256
"""Rows per chunk of a :class:`MapSnapshot`."""


class MapSnapshot:
    """The landmark map (ids, l_hat, Pi_jj) as it was when it was published: read-only.

    ``ids``, ``means`` and ``covariances`` are the whole map as arrays, assembled on first
    use (O(map), cached); ``gather(rows)`` reads rows without assembling it."""

    __slots__ = ("n", "_chunks", "_full", "fresh", "chunk_addresses")

    def __init__(self, n: int, chunks: tuple, fresh: np.ndarray,
                 chunk_addresses: Optional[np.ndarray] = None):
        self.n = n
        self._chunks = chunks                 # per chunk: (ids, means, covariances), never written
        self._full = None
        self.fresh = fresh                    # rows whose chunk was rebuilt for this snapshot
        if chunk_addresses is None:
            chunk_addresses = np.array([[c[1].ctypes.data, c[2].ctypes.data] for c in chunks],
                                       dtype=np.int64).reshape(-1, 2)
        self.chunk_addresses = chunk_addresses
        """(chunks, 2) int64: the addresses of each chunk's means and covariances, for C
        readers (``core.layout_kernels``); valid while the snapshot lives."""

    @classmethod
    def of_arrays(cls, ids, means, covariances) -> "MapSnapshot":
        """A snapshot of given arrays (copied), e.g. for messages read back or tests."""
        ids = np.array(ids, dtype=np.int64).reshape(-1)
        means = np.array(means, dtype=float).reshape(-1, 2)
        covs = np.array(covariances, dtype=float).reshape(-1, 2, 2)
        chunks = tuple(_frozen(ids[a:a + CHUNK], means[a:a + CHUNK], covs[a:a + CHUNK])
                       for a in range(0, ids.size, CHUNK))
        return cls(ids.size, chunks, np.arange(ids.size))

    def __len__(self) -> int:
        return self.n

    def _arrays(self):
        if self._full is None:
            parts = list(zip(*self._chunks)) if self._chunks else ([], [], [])
            full = (np.concatenate(parts[0]) if parts[0] else np.zeros(0, np.int64),
                    np.concatenate(parts[1]) if parts[1] else np.zeros((0, 2)),
                    np.concatenate(parts[2]) if parts[2] else np.zeros((0, 2, 2)))
            for a in full:
                a.flags.writeable = False
            self._full = full
        return self._full

    @property
    def ids(self) -> np.ndarray:
        return self._arrays()[0]

    @property
    def means(self) -> np.ndarray:
        return self._arrays()[1]

    @property
    def covariances(self) -> np.ndarray:
        return self._arrays()[2]

    def gather(self, rows) -> tuple:
        """(means (r,2), covariances (r,2,2)) of map rows ``rows``, O(len(rows)): the chunks
        holding them are joined (at most CHUNK rows each) and indexed once."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if self._full is not None:
            return self._full[1][rows], self._full[2][rows]
        if rows.size == 0:
            return np.empty((0, 2)), np.empty((0, 2, 2))
        c, r = np.divmod(rows, CHUNK)
        used, slot = np.unique(c, return_inverse=True)
        used = used.tolist()          # sorted: only the map's last chunk can be short, and
        at = slot * CHUNK + r         # it comes last, so every slot starts at slot * CHUNK
        means = np.concatenate([self._chunks[i][1] for i in used])
        covs = np.concatenate([self._chunks[i][2] for i in used])
        return means[at], covs[at]


def _frozen(*arrays):
    """Copies that nothing writes: a snapshot's chunks never leave it (``ids``, ``means``
    and ``covariances`` are read-only concatenations, ``gather`` returns copies), so they are
    not flagged read-only one by one (the flag costs ~0.5 us per array, 30 us a tick at
    1,000 seen)."""
    return tuple(a.copy() for a in arrays)


class LandmarkMap:
    """Landmark id -> row, and per row: estimate, covariance, initialisation, first tick."""

    def __init__(self, compiled: bool = True):
        self._index = IdIndex(compiled)          # landmark id -> row (C hash table, or a dict)
        self._ids = np.zeros(0, dtype=np.int64)
        self._l = np.zeros((0, 2))
        self._P = np.zeros((0, 2, 2))
        self._l_init = np.zeros((0, 2))
        self._P_init = np.zeros((0, 2, 2))
        self._born = np.zeros(0, dtype=np.int64)
        self._n = 0
        self._chunks: list = []               # the published chunks (MapSnapshot)
        self._addresses = np.zeros((0, 2), np.int64)    # their means / covariances addresses
        self._dirty = np.zeros(0, bool)       # per chunk: rows changed since publishing
        self._stamp = np.zeros(0, np.int64)   # scratch of ``union``: all -1 between calls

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
    def touch(self, rows):
        """Rows the caller changed in place (through ``means`` / ``covariances``): their
        chunks are rebuilt at the next :meth:`published`."""
        self._mark(np.asarray(rows, dtype=np.int64) // CHUNK)

    def _mark(self, chunks):
        """Mark chunks (indices) as changed: O(len(chunks)), not a set of Python ints."""
        n = self._ids.shape[0] // CHUNK + 1             # chunks of the capacity (and one)
        if self._dirty.size < n:
            self._dirty = np.concatenate([self._dirty, np.zeros(n - self._dirty.size, bool)])
        self._dirty[chunks] = True

    def update(self, rows, means, covariances):
        """l_hat and Pi_jj of ``rows``."""
        self._l[rows], self._P[rows] = means, covariances
        self.touch(rows)

    def published(self) -> MapSnapshot:
        """The map as it is now, read-only: the chunks with changed rows are rebuilt, the
        others shared with earlier snapshots."""
        n, n_chunks = self._n, -(-self._n // CHUNK)
        chunks = self._chunks
        del chunks[n_chunks:]
        self._mark(np.arange(len(chunks), n_chunks))   # chunks never published
        chunks.extend([None] * (n_chunks - len(chunks)))
        if self._addresses.shape[0] < n_chunks:
            grown = np.zeros((max(n_chunks, 2 * self._addresses.shape[0]), 2), np.int64)
            grown[:self._addresses.shape[0]] = self._addresses
            self._addresses = grown
        dirty = np.flatnonzero(self._dirty[:n_chunks])
        ids, means, covs, at = self._ids, self._l, self._P, []
        for c in dirty.tolist():
            a, b = c * CHUNK, min(n, (c + 1) * CHUNK)
            chunks[c] = chunk = (ids[a:b].copy(), means[a:b].copy(), covs[a:b].copy())
            at.append((chunk[1].ctypes.data, chunk[2].ctypes.data))
        if at:
            self._addresses[dirty] = at
        self._dirty[:] = False
        fresh = (dirty[:, None] * CHUNK + np.arange(CHUNK)).reshape(-1)
        return MapSnapshot(n, tuple(chunks), fresh[fresh < n],
                           self._addresses[:n_chunks].copy())

    def lookup(self, ids: np.ndarray) -> np.ndarray:
        """Rows of ``ids`` (M,), -1 for an id not in the map (nothing is added)."""
        return self._index.lookup(ids)

    def admit(self, ids: np.ndarray, k: int) -> tuple[np.ndarray, list]:
        """Rows of ``ids`` (M,), adding the unknown ones as first seen at tick k.

        Returns (rows (M,), positions in ``ids`` of the new ones); the new rows must then get
        their first estimate through :meth:`initialise`."""
        rows, new = self._index.admit(ids)
        if new.size:
            self._append(np.asarray(ids).reshape(-1)[new], k)
        return rows, new.tolist()

    def initialise(self, rows: np.ndarray, means: np.ndarray, covariances: np.ndarray):
        """The first estimate of new rows, which is also their initialisation."""
        self._l[rows], self._P[rows] = means, covariances
        self._l_init[rows], self._P_init[rows] = means, covariances
        self.touch(rows)

    def _append(self, new_ids: np.ndarray, k: int):
        """Rows len(self) .. for ``new_ids``, first seen at tick k (the index has them)."""
        i, m = self._n, new_ids.size
        if i + m > self._ids.shape[0]:
            cap = max(16, self._ids.shape[0])
            while cap < i + m:                     # doubling: amortised O(1) per row
                cap *= 2

            def grow(a):
                out = np.zeros((cap,) + a.shape[1:], dtype=a.dtype)
                out[:i] = a[:i]
                return out

            self._ids, self._born = grow(self._ids), grow(self._born)
            self._l, self._l_init = grow(self._l), grow(self._l_init)
            self._P, self._P_init = grow(self._P), grow(self._P_init)
        self._ids[i:i + m] = new_ids
        self._born[i:i + m] = k
        self._n = i + m
        self._mark(np.arange(i // CHUNK, (i + m - 1) // CHUNK + 1))

    # -- snapshot / restore (the estimator's guard against a poisoned tick) -------------------
    def known_rows(self, ids) -> np.ndarray:
        """Rows of the ids of ``ids`` that are already in the map."""
        rows = self._index.lookup(ids)
        return rows[rows >= 0]

    def union(self, parts) -> np.ndarray:
        """The distinct rows in ``parts`` (arrays of rows), sorted, as ``np.unique`` of their
        concatenation gives them, but in O(total size): a scratch array the size of the map
        marks each row's position, and only the distinct rows are sorted."""
        cat = np.concatenate([np.asarray(p, dtype=np.int64).reshape(-1) for p in parts]) \
            if len(parts) else np.zeros(0, np.int64)
        if cat.size == 0:
            return cat
        if self._stamp.size < self._n:
            self._stamp = np.full(self._ids.shape[0], -1, np.int64)
        stamp, pos = self._stamp, np.arange(cat.size)
        stamp[cat] = pos
        try:
            keep = cat[stamp[cat] == pos]      # one position per distinct row, whichever won
        finally:
            stamp[cat] = -1
        keep.sort()
        return keep

    def places(self, rows, query) -> np.ndarray:
        """The position in ``rows`` (distinct map rows) of each row of ``query`` (all of them
        in ``rows``), as ``np.searchsorted(rows, query)`` gives it for sorted ``rows``, in
        O(len(rows) + len(query)) with the scratch array of :meth:`union` (1.2 ms -> 17 us for
        21,000 queries into 1,000 rows)."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        query = np.asarray(query, dtype=np.int64).reshape(-1)
        if self._stamp.size < self._n:
            self._stamp = np.full(self._ids.shape[0], -1, np.int64)
        stamp = self._stamp
        stamp[rows] = np.arange(rows.size)
        try:
            out = stamp[query]
        finally:
            stamp[rows] = -1
        if out.size and out.min() < 0:
            raise ValueError("a queried row is not among the rows")
        return out

    def snapshot(self, rows: np.ndarray) -> tuple:
        """What a tick that updates only ``rows`` and appends new rows can change."""
        return self._n, rows, self._l[rows].copy(), self._P[rows].copy()

    def restore(self, snap: tuple):
        """Undo the changes since :meth:`snapshot`: rows added since are removed."""
        n, rows, l, P = snap
        self._index.remove_last(self._ids[n:self._n])
        if self._n > n:
            self._mark(n // CHUNK)
        self._n = n
        self._l[rows], self._P[rows] = l, P
        self.touch(rows)
