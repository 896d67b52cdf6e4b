"""The differential-drive robot of section II-A (``eq:diff_drive``), in plain numpy.

Shared by the simulator (which integrates it finely) and the estimator's CasADi models
(``core.models``), so both use one geometry and one set of equations. No CasADi here, so the
simulator does not need it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RobotParams:
    """Differential-drive geometry (``eq:diff_drive``)."""

    D: float = 0.043
    """Distance between the two sets of wheels [m] (paper value; a Jackal is ~0.43)."""
    R_r: float = 0.1
    """Right wheel radius [m]."""
    R_l: float = 0.1
    """Left wheel radius [m]."""

    def __post_init__(self):
        for name in ("D", "R_r", "R_l"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0.0):
                raise ValueError(f"RobotParams.{name} must be a finite positive number, got {v!r}")


def diff_drive_numpy(z: np.ndarray, omega: np.ndarray, robot: RobotParams) -> np.ndarray:
    """``eq:diff_drive`` in numpy, vectorised over leading axes (used by the fine simulator)."""
    z = np.asarray(z, dtype=float)
    omega = np.asarray(omega, dtype=float)
    v = (omega[..., 0] * robot.R_r + omega[..., 1] * robot.R_l) / 2.0
    w = (omega[..., 0] * robot.R_r - omega[..., 1] * robot.R_l) / robot.D
    return np.stack([v * np.cos(z[..., 2]), v * np.sin(z[..., 2]), w], axis=-1)

