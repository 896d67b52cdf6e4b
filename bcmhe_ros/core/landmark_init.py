"""Initialisation of a landmark from its first sighting (the paper's "chosen" l_hat_0, Pi_0).

A bearing fixes a ray, not a depth. A new landmark is placed on the first ray at a nominal
depth, with a covariance that is wide along the ray (depth unobserved) and moderately wide
across it (the ray itself is fused afterwards by the landmark correction and subproblem, so
it is not counted here). Where the sensor also gives a range with the bearing (a camera with
a known target size, as in the MRCLAM data) and ``landmark_init_range_sigma`` > 0, the
landmark is placed at that range instead, with std-dev ``landmark_init_range_sigma`` x range
along the ray: the range is used for this prior only, never as a measurement in the window
problem. Never uses ground truth.
"""
from __future__ import annotations

from typing import Optional

import numpy as np


def initialise_from_bearings(z, bearings, depth, sigma_along, sigma_across):
    """Landmark means (n,2) and covariances (n,2,2) from pose z (3,) and body bearings (n,2);
    ``depth`` and ``sigma_along`` are scalars or (n,) arrays."""
    b = np.asarray(bearings, float).reshape(-1, 2)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    c, s = np.cos(z[2]), np.sin(z[2])
    along = np.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1]], axis=1)
    across = np.stack([-along[:, 1], along[:, 0]], axis=1)
    depth = np.broadcast_to(np.asarray(depth, float), (b.shape[0],))[:, None]
    var_along = np.broadcast_to(np.asarray(sigma_along, float) ** 2, (b.shape[0],))
    means = np.asarray(z[:2], float) + depth * along
    cov = var_along[:, None, None] * np.einsum("ni,nj->nij", along, along) \
        + (sigma_across ** 2) * np.einsum("ni,nj->nij", across, across)
    return means, cov


def checked_ranges(ids, ranges) -> Optional[np.ndarray]:
    """The frame's ranges as (M,) floats (NaN: none), or None; ValueError if misshapen."""
    if ranges is None:
        return None
    r = np.asarray(ranges, dtype=float).reshape(-1)
    if r.shape[0] != np.asarray(ids).reshape(-1).shape[0]:
        raise ValueError(f"{np.asarray(ids).size} ids but {r.shape[0]} ranges")
    return r


def initialise_landmarks(settings, z, bearings, ranges: Optional[np.ndarray] = None):
    """``initialise_from_bearings`` with the settings' nominal depth, or at the measured range
    (NaN or <= 0: none) when ``landmark_init_range_sigma`` > 0; ranges (n,) or None."""
    s = settings
    n = np.asarray(bearings).reshape(-1, 2).shape[0]
    depth = np.full(n, float(s.landmark_init_depth))
    sigma = np.full(n, float(s.landmark_init_sigma_along))
    if ranges is not None and s.landmark_init_range_sigma > 0:
        r = np.asarray(ranges, float).reshape(-1)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(r) & (r > 0)
        depth[ok] = r[ok]
        sigma[ok] = s.landmark_init_range_sigma * r[ok]
    return initialise_from_bearings(z, bearings, depth, sigma, s.landmark_init_sigma_across)


def ranges_by_id(ids, ranges) -> dict:
    """{id: range} of a frame (``checked_ranges`` first); empty without ranges. Engines keep it
    for the tick so that gating or reordering the frame's rows cannot misalign the ranges."""
    r = checked_ranges(ids, ranges)
    if r is None:
        return {}
    return dict(zip(np.asarray(ids).reshape(-1).tolist(), r.tolist()))


def ranges_of(by_id: dict, ids) -> Optional[np.ndarray]:
    """The ranges of ``ids`` from ``ranges_by_id`` (NaN where none), or None if it is empty."""
    if not by_id:
        return None
    return np.array([by_id.get(int(j), np.nan) for j in np.asarray(ids).reshape(-1)], float)
