"""Synthetic inputs of the landmark stage, for the speed benchmark and the solver tests."""
from __future__ import annotations

import numpy as np


def synthetic_landmark_tick(n_landmarks: int, window: int, seed: int = 0):
    """A window of W poses on a circle and L landmarks around it, with noisy bearings."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 0.5, window)
    Z = np.stack([2.0 * np.sin(s / 2.0), 2.0 - 2.0 * np.cos(s / 2.0), s / 2.0], axis=1)
    ang = rng.uniform(0, 2 * np.pi, n_landmarks)
    rad = rng.uniform(0.5, 2.0, n_landmarks)
    L = Z[-1, :2] + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    Y = np.zeros((n_landmarks, window, 2))
    for w in range(window):
        d = L - Z[w, :2]
        c, sn = np.cos(Z[w, 2]), np.sin(Z[w, 2])
        body = np.stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]], axis=1)
        Y[:, w] = body / np.linalg.norm(body, axis=1, keepdims=True) + rng.normal(0, 0.03, (n_landmarks, 2))
    A = np.ones((n_landmarks, window))
    p0 = L + rng.normal(0, 0.2, L.shape)
    prior_info = np.broadcast_to(np.eye(2) / 0.25, (n_landmarks, 2, 2)).copy()
    return p0, p0.copy(), prior_info, Z.T.copy(), Y, A, np.eye(2) / 0.001
