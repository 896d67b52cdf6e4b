"""The anchored arrival cost: each landmark's prior conditional on one window pose.

The block-diagonal arrival cost of the paper (section IV-C) treats the window-start pose and
the landmarks as independent, although the landmarks were mapped from that very trajectory: a
bearing then counts the same information twice, and the covariances collapse (pose NEES of
thousands, ``docs/design.md`` A1). Here the arrival cost keeps what links them, in a form that
still leaves the landmarks independent of each other given the states (so every landmark
subproblem stays separate and parallel):

    zeta_k0 ~ N(z_hat_k0, Pi_k0),    l_j | zeta_k0 ~ N(l_j + G_j (zeta_k0 - z_hat_k0), C_j)

(a star: landmarks conditionally independent given the anchor pose). After the window problem
of tick k is solved, the conditionals of its landmarks given the newest pose zeta_k are read
off the window's covariance (``AnchoredMhe``) and stored with tick k; N ticks later, when k is
the window start, they are its arrival cost. The star drops what the landmarks share beyond
the newest pose (the older window states); ``conditional_inflation`` >= 1 widens C_j to cover
it (measured in the README).

A landmark re-observed after leaving the window has no conditional on the current window
start. Its last conditional was on the pose zeta_a of tick a: l = l_a + G_a (zeta_a - z_hat_a)
+ e. The deviation zeta_a - z_hat_a of the old trajectory is the drift delta: one extra
3-dof state of the window problem, shared by every landmark re-entering at that tick (the old
map's error is one error, not a fresh one per landmark), with mean zero, covariance the mean of
the old anchors' Pi_a, and cross-covariance with the window start the random-walk rule: the
smaller of Pi_a and Pi_k0 (``cross_covariance``). The drift lives for one window problem only;
carrying it from tick to tick as a persistent state was measured worse (README, method).
A landmark seen for the first time is anchored to the pose it was first seen from
(``core.landmark_init``), rigidly: l = x_b + d R(theta_b) b.
This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np


def _sym(P):
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def cross_covariance(Pa: np.ndarray, Pb: np.ndarray) -> np.ndarray:
    """Cov(zeta_a, zeta_b) for poses whose error is a random walk between them: in the basis
    where Pa^-1/2 Pb Pa^-1/2 is diagonal, the smaller of the two (so Pa if Pb >= Pa, Pb if
    Pb <= Pa). Works on stacks (..., 3, 3)."""
    w, V = np.linalg.eigh(_sym(Pa))
    w = np.maximum(w, 1e-300)
    half = V @ (np.sqrt(w)[..., :, None] * np.swapaxes(V, -1, -2))
    inv_half = V @ ((1.0 / np.sqrt(w))[..., :, None] * np.swapaxes(V, -1, -2))
    lam, U = np.linalg.eigh(_sym(inv_half @ Pb @ inv_half))
    core = U @ (np.minimum(lam, 1.0)[..., :, None] * np.swapaxes(U, -1, -2))
    return half @ core @ half


class Attachments:
    """Per landmark row, its latest conditional (tick, l, G, C, pose marginal of that tick)
    and the one before its current visit (a visit: consecutive ticks in the window).

    Rows grow with the landmark map; memory is O(map), per-tick work O(window landmarks)."""

    FIELDS = (("tick", (), np.int64), ("l", (2,), float), ("G", (2, 3), float),
              ("C", (2, 2), float), ("P", (3, 3), float), ("z", (3,), float))

    def __init__(self):
        self.last = {name: np.zeros((0,) + shape, dtype) for name, shape, dtype in self.FIELDS}
        self.prev = {name: np.zeros((0,) + shape, dtype) for name, shape, dtype in self.FIELDS}
        self.n = 0

    def grow(self, n: int):
        """Make room for rows < n (new rows have no conditional: tick -1)."""
        if n <= self.n:
            return
        cap = self.last["tick"].shape[0]
        if n > cap:
            cap = max(16, 2 * cap, n)
            for slots in (self.last, self.prev):
                for name, shape, dtype in self.FIELDS:
                    a = np.zeros((cap,) + shape, dtype)
                    a[:self.n] = slots[name][:self.n]
                    slots[name] = a
        for slots in (self.last, self.prev):
            slots["tick"][self.n:n] = -1
        self.n = n

    def record(self, rows: np.ndarray, k: int, l, G, C, P, z=None):
        """The conditionals of ``rows`` given the pose of tick k (estimate z, marginal P)."""
        gap = self.last["tick"][rows] < k - 1             # a new visit: keep the previous one
        for name in self.prev:
            self.prev[name][rows[gap]] = self.last[name][rows[gap]]
        self.last["tick"][rows] = k
        self.last["l"][rows], self.last["G"][rows], self.last["C"][rows] = l, G, C
        self.last["P"][rows] = P
        if z is not None:
            self.last["z"][rows] = z

    def snapshot(self, rows: np.ndarray) -> tuple:
        """What ``grow`` and ``record`` of ``rows`` can change (restored by :meth:`restore`)."""
        return self.n, rows, {k: v[rows].copy() for k, v in self.last.items()}, \
            {k: v[rows].copy() for k, v in self.prev.items()}

    def restore(self, snap: tuple):
        n, rows, last, prev = snap
        self.n = n
        for slots, saved in ((self.last, last), (self.prev, prev)):
            for name, values in saved.items():
                slots[name][rows] = values

    def before(self, rows: np.ndarray, k0: int) -> dict:
        """The latest conditional of each row with tick <= k0 (tick -1: none)."""
        use_last = self.last["tick"][rows] <= k0
        out = {}
        for name in self.last:
            a, b = self.last[name][rows], self.prev[name][rows]
            mask = use_last.reshape((-1,) + (1,) * (a.ndim - 1))
            out[name] = np.where(mask, a, b)
        out["tick"] = np.where(use_last, self.last["tick"][rows],
                               np.where(self.prev["tick"][rows] <= k0, self.prev["tick"][rows], -1))
        return out
