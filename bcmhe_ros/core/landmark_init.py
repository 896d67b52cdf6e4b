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

import ctypes
from typing import Optional

import numpy as np

from .c_compiler import load_once

SOURCE = r"""
#include <stdint.h>
#include <math.h>

/* initialise_from_bearings' elementwise operations, in its order (compiled without fused
   multiply-adds: the same roundings as numpy's). depth / var: n values, or one (step 0). */
void bcmhe_initialise(int64_t n, double z0, double z1, double c, double s, const double *b,
                      const double *depth, int64_t depth_step, const double *var,
                      int64_t var_step, double across2, double *means, double *cov) {
    for (int64_t i = 0; i < n; i++) {
        double b0 = b[2 * i], b1 = b[2 * i + 1];
        double norm = sqrt(b0 * b0 + b1 * b1);
        double u0 = b0 / norm, u1 = b1 / norm;
        double a0 = c * u0 - s * u1, a1 = s * u0 + c * u1;
        double d = depth[i * depth_step], v = var[i * var_step];
        means[2 * i] = z0 + d * a0;
        means[2 * i + 1] = z1 + d * a1;
        double cross = v * (a0 * a1) + across2 * -(a1 * a0);
        cov[4 * i] = v * (a0 * a0) + across2 * (a1 * a1);
        cov[4 * i + 1] = cross;
        cov[4 * i + 2] = cross;
        cov[4 * i + 3] = v * (a1 * a1) + across2 * (a0 * a0);
    }
}
"""


def _bind(lib):
    f = lib.bcmhe_initialise
    i64, dbl, ptr = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p
    f.restype = None
    f.argtypes = [i64, dbl, dbl, dbl, dbl, ptr, ptr, i64, ptr, i64, dbl, ptr, ptr]
    return f


def _kernel():
    """The compiled initialisation (one pass, ~1 us for a tick's new landmarks where numpy's
    ~15 small calls took ~20-50 us), or None without a C compiler."""
    return load_once("bcmhe_landmark_init", SOURCE, _bind)


def initialise_from_bearings(z, bearings, depth, sigma_along, sigma_across,
                             compiled: bool = False):
    """Landmark means (n,2) and covariances (n,2,2) from pose z (3,) and body bearings (n,2);
    ``depth`` and ``sigma_along`` are scalars or (n,) arrays. ``compiled``: the same
    operations in C when a compiler works (the same bits, tested)."""
    b = np.asarray(bearings, float).reshape(-1, 2)
    n = b.shape[0]
    kernel = _kernel() if compiled else None
    if kernel is not None:
        b = np.ascontiguousarray(b)
        d = np.ascontiguousarray(np.asarray(depth, float).reshape(-1))
        v = np.ascontiguousarray(np.asarray(sigma_along, float).reshape(-1) ** 2)
        if d.size not in (1, n) or v.size not in (1, n):
            raise ValueError(f"depth and sigma_along must be scalars or {n} values")
        means, cov = np.empty((n, 2)), np.empty((n, 2, 2))
        if n:
            kernel(n, float(z[0]), float(z[1]), float(np.cos(z[2])), float(np.sin(z[2])),
                   b.ctypes.data, d.ctypes.data, int(d.size > 1), v.ctypes.data,
                   int(v.size > 1), float(sigma_across ** 2), means.ctypes.data, cov.ctypes.data)
        return means, cov
    # elementwise, in the operations (and so the roundings) of the ray / outer-product form:
    # along = R(theta) b / |b|, across = along rotated by +90 deg,
    # cov = sigma_along^2 along along^T + sigma_across^2 across across^T
    norm = np.sqrt(b[:, 0] * b[:, 0] + b[:, 1] * b[:, 1])
    u0, u1 = b[:, 0] / norm, b[:, 1] / norm
    c, s = np.cos(z[2]), np.sin(z[2])
    a0, a1 = c * u0 - s * u1, s * u0 + c * u1
    depth = np.broadcast_to(np.asarray(depth, float), (n,))
    var = np.broadcast_to(np.asarray(sigma_along, float) ** 2, (n,))
    across2 = sigma_across ** 2
    means = np.empty((n, 2))
    means[:, 0] = z[0] + depth * a0
    means[:, 1] = z[1] + depth * a1
    cov = np.empty((n, 2, 2))
    cross = var * (a0 * a1) + across2 * -(a1 * a0)
    cov[:, 0, 0] = var * (a0 * a0) + across2 * (a1 * a1)
    cov[:, 0, 1] = cross
    cov[:, 1, 0] = cross
    cov[:, 1, 1] = var * (a1 * a1) + across2 * (a0 * a0)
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
    depth, sigma = float(s.landmark_init_depth), float(s.landmark_init_sigma_along)
    if ranges is not None and s.landmark_init_range_sigma > 0:
        depth, sigma = np.full(n, depth), np.full(n, sigma)
        r = np.asarray(ranges, float).reshape(-1)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(r) & (r > 0)
        depth[ok] = r[ok]
        sigma[ok] = s.landmark_init_range_sigma * r[ok]
    return initialise_from_bearings(z, bearings, depth, sigma, s.landmark_init_sigma_across,
                                    compiled=s.compile_functions)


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
