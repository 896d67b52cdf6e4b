"""Heading arithmetic. The estimator keeps theta unwrapped (section II: z is in R^3);
errors and published headings are wrapped."""
from __future__ import annotations

import numpy as np


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rotate_bearings(Y, angle: float):
    """Body-frame bearing vectors (n, 2) of a camera whose rows Y are in its own frame, yawed
    by ``angle`` [rad] in the body frame (``bearing_offset``): R(angle) y per row."""
    Y = np.asarray(Y, float)
    if angle == 0.0 or Y.size == 0:
        return Y
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * Y[:, 0] - s * Y[:, 1], s * Y[:, 0] + c * Y[:, 1]], axis=1)
