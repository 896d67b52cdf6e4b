"""Ground-truth landmark layouts of the simulation study (section VI), J = 100 by default.

* double ring: two concentric rings around the circle's centre, radii r -/+ offset, with a
  small radial jitter; the rings are staggered by half an angular step.
* corridor: landmarks on both sides of the corridor only (|y| in [side_min, side_max]),
  stratified along x over the legs plus a margin.

Each layout draws from its own seeded generator, so the map does not change with the
measurement-noise seed. Ids are 0..J-1 (int64). This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np

from sim_ros.scenario import ScenarioConfig


def double_ring(centre, radius: float, offset: float, count: int, radial_jitter: float,
                rng: np.random.Generator) -> np.ndarray:
    """(count, 2) landmarks: count//2 on the inner ring, the rest on the outer one."""
    n_in = count // 2
    n_out = count - n_in
    ang = np.concatenate([2.0 * np.pi * (np.arange(n_in) + 0.5) / max(n_in, 1),
                          2.0 * np.pi * np.arange(n_out) / n_out])
    rad = np.concatenate([np.full(n_in, radius - offset), np.full(n_out, radius + offset)])
    rad = rad + rng.uniform(-radial_jitter, radial_jitter, size=count)
    return np.asarray(centre, dtype=float) + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)],
                                                                     axis=1)


def corridor(x_min: float, x_max: float, side_min: float, side_max: float, count: int,
             rng: np.random.Generator) -> np.ndarray:
    """(count, 2) landmarks: count//2 at y > 0 (left side), the rest at y < 0.

    Along x each side is split into equal cells with one landmark drawn uniformly per cell,
    so there is no long gap; |y| is uniform in [side_min, side_max].
    """
    out = []
    for n, sign in ((count // 2, 1.0), (count - count // 2, -1.0)):
        width = (x_max - x_min) / max(n, 1)
        x = x_min + (np.arange(n) + rng.uniform(0.0, 1.0, size=n)) * width
        y = sign * rng.uniform(side_min, side_max, size=n)
        out.append(np.stack([x, y], axis=1))
    return np.concatenate(out, axis=0)


def layout_landmarks(cfg: ScenarioConfig) -> tuple[np.ndarray, np.ndarray]:
    """Landmark positions (J, 2) and ids (J,) int64 of a scenario."""
    lm, tr = cfg.landmarks, cfg.trajectory
    rng = np.random.Generator(np.random.PCG64(lm.seed))
    if lm.layout == "double_ring":
        pos = double_ring((0.0, tr.radius), tr.radius, lm.ring_offset, lm.count,
                          lm.radial_jitter, rng)
    else:
        pos = corridor(-lm.x_margin, tr.leg_length + lm.x_margin, lm.side_min, lm.side_max,
                       lm.count, rng)
    ids = np.arange(lm.count, dtype=np.int64)
    pos.setflags(write=False)
    ids.setflags(write=False)
    return pos, ids
