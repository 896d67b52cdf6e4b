"""Landmark id -> map row: a hash table whose lookups and insertions run in C, one call per
frame.

Why: a tick looks up every landmark id it sees, twice (the fault guard's rows, then the map's
admission). A Python dict costs ~0.1 ms per lookup of 1,000 ids on this project's VM, a
tenth of Algorithm 1's serial time at 1,000 seen (``README.md``, Speed); one C pass over the
frame costs a few microseconds.

The table is open addressing with linear probing over two int64 arrays (key, row; row -1 is
an empty slot), at most half full, grown by doubling (the rows are re-inserted in row order).
Removing the most recently added ids in reverse order (:meth:`IdIndex.remove_last`, the fault
guard's undo) empties their slots and gives back exactly the table before they were added:
an insertion writes only its own slot, which was empty when every earlier key was placed, so
no earlier key's probe path runs through it.

Without a C compiler :class:`IdIndex` keeps a dict (same answers, tested against each other).
This module never imports rclpy.
"""
from __future__ import annotations

import ctypes
from typing import Optional

import numpy as np

from .c_compiler import load_once

SOURCE = r"""
#include <stdint.h>

static inline int64_t slot_of(int64_t key, int64_t bits) {
    return (int64_t) (((uint64_t) key * 0x9E3779B97F4A7C15ULL) >> (64 - bits));
}

/* rows of ids[0..n) (-1 where absent) into out */
void bcmhe_id_lookup(const int64_t *keys, const int64_t *rows, int64_t bits,
                     const int64_t *ids, int64_t n, int64_t *out) {
    int64_t mask = ((int64_t) 1 << bits) - 1;
    for (int64_t i = 0; i < n; i++) {
        int64_t s = slot_of(ids[i], bits);
        while (rows[s] != -1 && keys[s] != ids[i])
            s = (s + 1) & mask;
        out[i] = rows[s];
    }
}

/* rows of ids[0..n) into out; an absent id is added with row next_row, next_row + 1, ... in
   order of appearance and its position in ids written to new_pos. Returns how many were
   added. The caller leaves room: the table stays at most half full. */
int64_t bcmhe_id_admit(int64_t *keys, int64_t *rows, int64_t bits, const int64_t *ids,
                       int64_t n, int64_t next_row, int64_t *out, int64_t *new_pos) {
    int64_t mask = ((int64_t) 1 << bits) - 1, added = 0;
    for (int64_t i = 0; i < n; i++) {
        int64_t s = slot_of(ids[i], bits);
        while (rows[s] != -1 && keys[s] != ids[i])
            s = (s + 1) & mask;
        if (rows[s] == -1) {
            keys[s] = ids[i];
            rows[s] = next_row + added;
            new_pos[added++] = i;
        }
        out[i] = rows[s];
    }
    return added;
}

/* remove ids[0..n), present and the last added, in reverse order */
void bcmhe_id_remove_last(const int64_t *keys, int64_t *rows, int64_t bits,
                          const int64_t *ids, int64_t n) {
    int64_t mask = ((int64_t) 1 << bits) - 1;
    for (int64_t i = n - 1; i >= 0; i--) {
        int64_t s = slot_of(ids[i], bits);
        while (rows[s] != -1 && keys[s] != ids[i])
            s = (s + 1) & mask;
        rows[s] = -1;
    }
}
"""

MIN_BITS = 6
"""The smallest table: 64 slots."""

def _bind(lib):
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    for name, restype, argtypes in (
            ("bcmhe_id_lookup", None, [ptr, ptr, i64, ptr, i64, ptr]),
            ("bcmhe_id_admit", i64, [ptr, ptr, i64, ptr, i64, i64, ptr, ptr]),
            ("bcmhe_id_remove_last", None, [ptr, ptr, i64, ptr, i64])):
        f = getattr(lib, name)
        f.restype, f.argtypes = restype, argtypes
    return lib


def library():
    """The compiled functions (ctypes), or None when no C compiler works. Built once."""
    return load_once("bcmhe_id_index", SOURCE, _bind)


def _ids_of(ids) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(ids).reshape(-1), dtype=np.int64)


class IdIndex:
    """Landmark id -> row, rows 0, 1, 2, ... in the order the ids were first added."""

    def __init__(self, compiled: bool = True):
        self._lib = library() if compiled else None
        self._n = 0
        if self._lib is None:
            self._dict: Optional[dict] = {}
        else:
            self._dict = None
            self._bits = MIN_BITS
            self._keys = np.zeros(1 << MIN_BITS, np.int64)
            self._rows = np.full(1 << MIN_BITS, -1, np.int64)

    def __len__(self) -> int:
        return self._n

    @property
    def compiled(self) -> bool:
        return self._dict is None

    def lookup(self, ids) -> np.ndarray:
        """Rows of ``ids`` (M,), -1 for an id not in the index."""
        ids = _ids_of(ids)
        if self._dict is not None:
            get = self._dict.get
            return np.array([get(j, -1) for j in ids.tolist()], dtype=np.int64)
        out = np.empty(ids.size, np.int64)
        self._lib.bcmhe_id_lookup(self._keys.ctypes.data, self._rows.ctypes.data, self._bits,
                                  ids.ctypes.data, ids.size, out.ctypes.data)
        return out

    def admit(self, ids) -> tuple[np.ndarray, np.ndarray]:
        """Rows of ``ids`` (M,), adding the absent ones (rows len(self), len(self) + 1, ... in
        order of appearance). Returns (rows, positions in ``ids`` of the added ones)."""
        ids = _ids_of(ids)
        if self._dict is not None:
            rows, new, d = np.empty(ids.size, np.int64), [], self._dict
            for n, j in enumerate(ids.tolist()):
                i = d.get(j)
                if i is None:
                    i = d[j] = self._n + len(new)
                    new.append(n)
                rows[n] = i
            self._n += len(new)
            return rows, np.array(new, dtype=np.int64)
        self._reserve(self._n + ids.size)
        rows, new = np.empty(ids.size, np.int64), np.empty(ids.size, np.int64)
        added = self._lib.bcmhe_id_admit(self._keys.ctypes.data, self._rows.ctypes.data,
                                         self._bits, ids.ctypes.data, ids.size, self._n,
                                         rows.ctypes.data, new.ctypes.data)
        self._n += added
        return rows, new[:added]

    def remove_last(self, ids):
        """Undo the addition of ``ids``, the last ones added, in that order (rows
        len(self) - M .. len(self) - 1)."""
        ids = _ids_of(ids)
        if ids.size > self._n:
            raise ValueError(f"{ids.size} ids to remove, the index holds {self._n}")
        if self._dict is not None:
            for j in ids.tolist():
                del self._dict[j]
        else:
            self._lib.bcmhe_id_remove_last(self._keys.ctypes.data, self._rows.ctypes.data,
                                           self._bits, ids.ctypes.data, ids.size)
        self._n -= ids.size

    def _reserve(self, n: int):
        """Room for n ids at most half full: grow by doubling and re-insert in row order."""
        bits = self._bits
        while (1 << bits) < 2 * n:
            bits += 1
        if bits == self._bits:
            return
        occupied = self._rows >= 0
        order = np.argsort(self._rows[occupied], kind="stable")
        keys = self._keys[occupied][order]
        self._bits = bits
        self._keys = np.zeros(1 << bits, np.int64)
        self._rows = np.full(1 << bits, -1, np.int64)
        out, new = np.empty(keys.size, np.int64), np.empty(keys.size, np.int64)
        self._lib.bcmhe_id_admit(self._keys.ctypes.data, self._rows.ctypes.data, bits,
                                 keys.ctypes.data, keys.size, 0, out.ctypes.data,
                                 new.ctypes.data)
