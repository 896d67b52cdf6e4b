"""Heading arithmetic. The estimator keeps theta unwrapped (section II: z is in R^3);
errors and published headings are wrapped."""
from __future__ import annotations

import numpy as np


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi
