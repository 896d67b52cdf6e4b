"""Initialisation of a landmark from its first bearing only (the paper's "chosen" l_hat_0, Pi_0).

A bearing fixes a ray, not a depth. A new landmark is placed on the first ray at a nominal
depth, with a covariance that is wide along the ray (depth unobserved) and moderately wide
across it (the ray itself is fused afterwards by the landmark correction and subproblem, so
it is not counted here). Never uses ground truth.
"""
from __future__ import annotations

import numpy as np


def initialise_from_bearings(z, bearings, depth, sigma_along, sigma_across):
    """Landmark means (n,2) and covariances (n,2,2) from pose z (3,) and body bearings (n,2)."""
    b = np.asarray(bearings, float).reshape(-1, 2)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    c, s = np.cos(z[2]), np.sin(z[2])
    along = np.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1]], axis=1)
    across = np.stack([-along[:, 1], along[:, 0]], axis=1)
    means = np.asarray(z[:2], float) + depth * along
    cov = (sigma_along ** 2) * np.einsum("ni,nj->nij", along, along) \
        + (sigma_across ** 2) * np.einsum("ni,nj->nij", across, across)
    return means, cov
