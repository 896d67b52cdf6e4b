"""Settings of the BCD-MHE estimator: one typed dataclass, checked in one place.

Each field maps one-to-one onto a ROS parameter of ``estimator_node`` (same name, same
type) and onto a key of ``config/estimator.yaml``. Values the paper gives are the
defaults; the choices it leaves open (PAPER-NOTES.md) are fields too, documented in the
README. This module never imports rclpy.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any, Mapping

import numpy as np

from .models import RobotParams

WINDOW_STATE_MODES = ("filtered", "smoothed")
BEARING_WEIGHTS = ("paper", "landmark_inflated")


@dataclass(frozen=True)
class EstimatorSettings:
    """Parameters of Algorithm 1. Covariances are given as diagonals (variances)."""

    # -- robot, eq:diff_drive ---------------------------------------------------------------
    wheel_separation: float = 0.043
    """D [m], distance between the wheel sets (paper: 0.043; a real Jackal is ~0.43)."""
    wheel_radius_right: float = 0.1
    """R_r [m], right wheel radius."""
    wheel_radius_left: float = 0.1
    """R_l [m], left wheel radius."""
    # -- clocks -----------------------------------------------------------------------------
    dt_odo: float = 0.01
    """Odometry period Delta_odo [s] (not given by the paper)."""
    dt_vis: float = 0.1
    """Visual period Delta_vis [s]; must be an integer multiple m of dt_odo."""
    # -- noise (paper section VI) -----------------------------------------------------------
    r_vis: tuple = (0.001, 0.001)
    """diag(R_vis), variance of each bearing-vector component [-]."""
    q_in: tuple = (1e-5, 1e-5, 1e-5)
    """diag(Q_in), variance of the inertial increment [m^2, m^2, rad^2] (paper 1e-4 dt_vis)."""
    q_odo: tuple = (0.009, 0.009)
    """diag(Q_odo), variance of the measured wheel speeds [(rad/s)^2]."""
    # -- MHE --------------------------------------------------------------------------------
    horizon: int = 10
    """N, number of visual periods in the window (window holds N+1 states)."""
    landmark_iterations: int = 3
    """Gauss-Newton iterations of each landmark subproblem (P_k,l,j) per tick."""
    state_iterations: int = 2
    """Gauss-Newton iterations of the state subproblem (P_k,z) per tick."""
    bcd_sweeps: int = 1
    """Block-coordinate sweeps per tick (landmarks, then state); the paper does 1."""
    max_landmark_step: float = 1.0
    """Largest landmark move of one Gauss-Newton iteration [m] (step is scaled down past it)."""
    window_states: str = "filtered"
    """States fed to (P_k,l,j): 'filtered' = z_hat_l as Algorithm 1 stores them (paper);
    'smoothed' = the last state-subproblem solution zeta* over the window (variant)."""
    state_bearing_weight: str = "paper"
    """Weight of a bearing in (P_k,z): 'paper' = R_vis^-1 as written; 'landmark_inflated' =
    (R_vis + H_l Pi_jj H_l^T)^-1, which discounts landmarks that are still uncertain."""
    state_landmark_min_age: int = 0
    """A landmark's bearings enter (P_k,z) once it has been tracked this many ticks (0 = at
    once, the paper). A parallax gate: a young landmark's depth is still poor."""
    arrival_state_correction: bool = True
    """Correct Pi_zz with the bearings in the arrival-cost EKF (paper). False keeps the
    predicted Pi+_zz: the block-diagonal EKF then cannot grow overconfident in the pose."""
    # -- initialisation ---------------------------------------------------------------------
    initial_pose: tuple = (0.0, 0.0, 0.0)
    """z_0 [m, m, rad]: the known initial pose, origin of the map frame."""
    initial_pose_variance: tuple = (1e-6, 1e-6, 1e-6)
    """diag(Pi_zz,0): the pose is known, so tiny (must stay > 0: Pi must be SPD)."""
    landmark_init_depth: float = 1.9
    """Depth along the first bearing ray at which a new landmark is placed [m]. A landmark
    usually enters the view at the sensor's range, so ~0.95 x range (circle: 2 m)."""
    landmark_init_sigma_along: float = 0.5
    """Std-dev of a new landmark along its first ray [m] (~0.25 x range: depth unobserved)."""
    landmark_init_sigma_across: float = 0.1
    """Std-dev of a new landmark across its first ray [m], before that ray is fused."""
    # -- execution --------------------------------------------------------------------------
    workers: int = 1
    """Threads that solve landmark subproblems; results are identical for any count."""
    chunk_size: int = 256
    """Most landmarks per compiled call: 8, 16, ..., 256 (each worker takes one share)."""
    compile_functions: bool = True
    """Compile the CasADi functions to C with the system compiler (cached in
    ~/.cache/bcmhe_ros); false, or no compiler, runs CasADi's virtual machine (~5x slower)."""

    def __post_init__(self):
        errors = []

        def positive(name, allow_zero=False):
            v = getattr(self, name)
            ok = np.all(np.isfinite(v)) and (np.all(np.asarray(v) >= 0) if allow_zero
                                             else np.all(np.asarray(v) > 0))
            if not ok:
                errors.append(f"{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {v!r}")

        for name in ("wheel_separation", "wheel_radius_right", "wheel_radius_left", "dt_odo",
                     "dt_vis", "max_landmark_step", "landmark_init_depth",
                     "landmark_init_sigma_along", "landmark_init_sigma_across"):
            positive(name)
        for name, n in (("r_vis", 2), ("q_in", 3), ("q_odo", 2), ("initial_pose", 3),
                        ("initial_pose_variance", 3)):
            v = getattr(self, name)
            try:
                arr = np.asarray(v, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                errors.append(f"{name} must be a list of {n} numbers, got {v!r}")
                continue
            if arr.size != n:
                errors.append(f"{name} must have {n} entries, got {arr.size}")
                continue
            object.__setattr__(self, name, tuple(float(x) for x in arr))
            if name != "initial_pose":
                positive(name, allow_zero=(name == "q_odo"))
            elif not np.all(np.isfinite(arr)):
                errors.append(f"initial_pose must be finite, got {v!r}")
        for name, lo in (("horizon", 1), ("landmark_iterations", 1), ("state_iterations", 1),
                         ("workers", 1), ("chunk_size", 1), ("bcd_sweeps", 1),
                         ("state_landmark_min_age", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                errors.append(f"{name} must be an integer >= {lo}, got {v!r}")
        if self.window_states not in WINDOW_STATE_MODES:
            errors.append(f"window_states must be one of {WINDOW_STATE_MODES}, got {self.window_states!r}")
        if not errors and self.dt_odo > 0 and self.dt_vis > 0:
            ratio = self.dt_vis / self.dt_odo
            if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
                errors.append(f"dt_vis ({self.dt_vis}) must be an integer multiple of dt_odo ({self.dt_odo})")
        for name in ("arrival_state_correction", "compile_functions"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                errors.append(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.state_bearing_weight not in BEARING_WEIGHTS:
            errors.append(f"state_bearing_weight must be one of {BEARING_WEIGHTS}, got {self.state_bearing_weight!r}")
        if errors:
            raise ValueError("invalid estimator settings: " + "; ".join(errors))

    # -- derived ----------------------------------------------------------------------------
    @property
    def m(self) -> int:
        """Odometry sub-steps per visual period."""
        return int(round(self.dt_vis / self.dt_odo))

    @property
    def robot(self) -> RobotParams:
        return RobotParams(D=self.wheel_separation, R_r=self.wheel_radius_right,
                           R_l=self.wheel_radius_left)

    @property
    def R_vis(self) -> np.ndarray:
        return np.diag(self.r_vis)

    @property
    def Q_in(self) -> np.ndarray:
        return np.diag(self.q_in)

    @property
    def Q_odo(self) -> np.ndarray:
        return np.diag(self.q_odo)

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "EstimatorSettings":
        """Build from a dict (e.g. a YAML's ``ros__parameters``); unknown keys are an error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown estimator setting(s): {', '.join(unknown)}")
        kwargs = {}
        for key, value in values.items():
            kwargs[key] = tuple(value) if isinstance(value, (list, np.ndarray)) else value
        return cls(**kwargs)

    def replace(self, **changes) -> "EstimatorSettings":
        return dataclasses.replace(self, **changes)


PROFILES = {
    "paper": {},
    "consistent": {"state_bearing_weight": "landmark_inflated",
                   "arrival_state_correction": False, "bcd_sweeps": 3,
                   "state_landmark_min_age": 20},
}
"""Named setting sets. 'paper' is the paper's equations (the defaults). 'consistent' weighs
bearings in (P_k,z) by the landmark uncertainty, lets only landmarks tracked for 2 s into
(P_k,z), keeps the block-diagonal EKF from growing overconfident in the pose, and does 3
block-coordinate sweeps per tick (README: why)."""


def profile(name: str, **changes) -> "EstimatorSettings":
    """EstimatorSettings of a named profile, with `changes` on top."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return EstimatorSettings(**{**PROFILES[name], **changes})


def field_docs() -> dict:
    """Field name -> docstring, read from this module's source (for ParameterDescriptors)."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(EstimatorSettings))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and \
                isinstance(getattr(nxt, "value", None), ast.Constant):
            docs[node.target.id] = " ".join(str(nxt.value.value).split())
    return docs
