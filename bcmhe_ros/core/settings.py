"""Settings of the BCD-MHE estimator: one typed dataclass, checked in one place.

Each field maps one-to-one onto a ROS parameter of ``estimator_node`` (same name, same type)
and onto a key of ``config/estimator.yaml``; its description and its valid range live in the
field's metadata (``setting(...)``), which the parameter schema (``ros.parameters``), the
README table and the checks below all read. Values the paper gives are the defaults; the
choices it leaves open (``docs/design.md``) are fields too. This module never imports rclpy.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field, fields
from typing import Any, Mapping, Optional

import numpy as np

from .robot import RobotParams

WINDOW_STATE_MODES = ("filtered", "smoothed")
BEARING_WEIGHTS = ("paper", "landmark_inflated")
METHODS = ("anchored", "bcd", "batch")
MOTION_LINKS = ("inertial+wheels", "inertial", "wheels")


def setting(default, doc: str, *, low: Optional[float] = None, strict: bool = True,
            size: Optional[int] = None, choices: Optional[tuple] = None,
            high: Optional[float] = None):
    """A settings field: ``doc`` (one line per README row), and its valid values: numbers (or
    every entry of a ``size``-long list) ``> low`` (``>= low`` if not ``strict``) and ``<= high``,
    or one of ``choices``."""
    return field(default=default, metadata={"doc": " ".join(doc.split()), "low": low,
                                            "strict": strict, "size": size,
                                            "choices": choices, "high": high})


def describe(f: dataclasses.Field) -> str:
    """The valid values of a settings field in words (for ParameterDescriptors and errors)."""
    m = f.metadata
    if m["choices"]:
        return "one of " + ", ".join(repr(c) for c in m["choices"])
    if f.type in ("bool", bool):
        return "true or false"
    what = f"{m['size']} numbers, each" if m["size"] else ("an integer" if f.type in ("int", int)
                                                            else "a number")
    if m["low"] is None:
        return f"{what} finite"
    high = "" if m.get("high") is None else f" and <= {m['high']:g}"
    return f"{what} {'>' if m['strict'] else '>='} {m['low']:g}{high}"


@dataclass(frozen=True)
class EstimatorSettings:
    """Parameters of the estimator. Covariances are given as diagonals (variances).

    ``method`` picks the estimator; the fields under "bcd" apply to the paper's Algorithm 1
    only, those under "anchored" to the anchored MHE only, the others to both."""

    method: str = setting(
        "anchored", "'anchored' = the anchored block-coordinate MHE (default: conditional "
                    "arrival cost, landmarks eliminated in the state subproblem, README 'The "
                    "method'); 'bcd' = the paper's Algorithm 1 as written (profiles 'paper', "
                    "'consistent'); 'batch' = the paper's batch MHE P_k,ba with the full "
                    "joint EKF arrival cost (profile 'batch').", choices=METHODS)
    # -- robot, eq:diff_drive ---------------------------------------------------------------
    wheel_separation: float = setting(
        0.043, "D [m], distance between the wheel sets (paper: 0.043; a real Jackal is ~0.43).",
        low=0.0)
    wheel_radius_right: float = setting(0.1, "R_r [m], right wheel radius.", low=0.0)
    wheel_radius_left: float = setting(0.1, "R_l [m], left wheel radius.", low=0.0)
    # -- clocks -----------------------------------------------------------------------------
    dt_odo: float = setting(0.01, "Odometry period Delta_odo [s] (not given by the paper).",
                            low=0.0)
    dt_vis: float = setting(
        0.1, "Visual period Delta_vis [s]; must be an integer multiple m of dt_odo.", low=0.0)
    # -- noise (paper section VI) -----------------------------------------------------------
    r_vis: tuple = setting((0.001, 0.001),
                           "diag(R_vis), variance of each bearing-vector component [-].",
                           low=0.0, size=2)
    q_in: tuple = setting(
        (1e-5, 1e-5, 1e-5),
        "diag(Q_in), variance of the inertial increment [m^2, m^2, rad^2] (paper 1e-4 dt_vis).",
        low=0.0, size=3)
    q_odo: tuple = setting((0.009, 0.009),
                           "diag(Q_odo), variance of the measured wheel speeds [(rad/s)^2].",
                           low=0.0, strict=False, size=2)
    # -- MHE --------------------------------------------------------------------------------
    horizon: int = setting(
        20, "N, number of visual periods in the window (window holds N+1 states).",
        low=1, strict=False)
    motion_links: str = setting(
        "inertial+wheels", "What links consecutive window states: 'inertial' = zeta_{l+1} = "
                           "zeta_l + u_l + d_l (the paper), 'wheels' = the wheel odometry "
                           "f_dis with G Q_odo G^T, 'inertial+wheels' = both ('bcd': "
                           "'inertial' only).", choices=MOTION_LINKS)
    max_landmark_step: float = setting(
        1.0, "Largest landmark move of one Gauss-Newton iteration [m] (step is scaled down "
             "past it).", low=0.0)
    # -- anchored ---------------------------------------------------------------------------
    window_iterations: int = setting(
        2, "anchored, batch: Gauss-Newton iterations of the window problem per tick (each "
           "step halved until the cost decreases).", low=1, strict=False)
    window_tolerance: float = setting(
        1e-3, "anchored: the Gauss-Newton iterations stop early when a step's predicted cost "
              "decrease (chi-square units: 1 = one standard deviation squared) is below this; "
              "0 = always run window_iterations.", low=0.0, strict=False)
    reentry_inflation: float = setting(
        3.0, "anchored: factor >= 1 on the conditional covariance a landmark seen again after "
             "leaving the window re-enters with, on top of conditional_inflation (its "
             "correlations with the rest of the old map are not kept; README).", low=1.0,
        strict=False)
    reentry_drift: str = setting(
        "shared", "anchored: how the old anchors of the landmarks re-entering the window may "
                  "deviate from their estimates: 'rigid' (one SE(2) motion of the old map about "
                  "the anchors' centroid: an old heading error moves far anchors more) | "
                  "'shared' (every old anchor displaced by the same 3-vector).",
        choices=("rigid", "shared"))
    reentry_drift_gap: int = setting(
        0, "anchored: re-entering landmarks whose old anchors lie more than this many visual "
           "ticks apart get separate drift states (at most 4, split at the largest gaps), "
           "correlated as a random walk in time; 0 = one drift shared by all re-entering "
           "landmarks of the tick.", low=0, strict=False)
    bearing_gate: float = setting(
        0.0, "anchored: Mahalanobis gate on the bearings of known landmarks: a bearing whose "
             "squared innovation distance (2 dof; innovation covariance from the predicted pose, "
             "the landmark and R_vis) exceeds this is left out and reported in gated_ids; 0 = "
             "no gate. Real data with misread markers: ~25 (p = 4e-6 for a good bearing).",
        low=0.0, strict=False)
    conditional_inflation: float = setting(
        1.5, "anchored: factor >= 1 on each landmark's covariance conditional on the newest "
             "pose, for the correlations the star-shaped arrival cost drops (README).",
        low=1.0, strict=False)
    arrival_frame: str = setting(
        "anchor", "anchored: the frame of each landmark's arrival-cost conditional: 'anchor' "
                  "(it moves rigidly with its anchor pose, so a rigid motion of both costs "
                  "nothing whatever the linearisation point) | 'map' (linear in the map frame, "
                  "as read off the window covariance).", choices=("anchor", "map"))
    prior_gate: float = setting(
        25.0, "anchored: robust arrival cost: a landmark whose conditional disagrees with the "
             "tick's warm start by a chi-square above this has the conditional's information "
             "scaled by prior_gate / chi-square (once per tick; the initialisation prior's "
             "information is kept); 0 = off.", low=0.0, strict=False)
    inflation_landmarks: float = setting(
        40.0, "anchored: above this many landmarks in the window, conditional_inflation grows "
              "with the square root of their number (the correlations the star drops are "
              "shared by all of them); 0 = a fixed conditional_inflation.",
        low=0.0, strict=False)
    # -- bcd (the paper's Algorithm 1) ------------------------------------------------------
    landmark_iterations: int = setting(
        3, "bcd: Gauss-Newton iterations of each landmark subproblem (P_k,l,j) per tick.",
        low=1, strict=False)
    state_iterations: int = setting(
        2, "bcd: Gauss-Newton iterations of the state subproblem (P_k,z) per tick.",
        low=1, strict=False)
    bcd_sweeps: int = setting(
        1, "bcd: block-coordinate sweeps per tick (landmarks, then state); the paper does 1.",
        low=1, strict=False)
    window_states: str = setting(
        "filtered", "bcd: states fed to (P_k,l,j): 'filtered' = z_hat_l as Algorithm 1 stores them "
                    "(paper); 'smoothed' = the last state-subproblem solution zeta* over the "
                    "window (variant).", choices=WINDOW_STATE_MODES)
    state_bearing_weight: str = setting(
        "paper", "bcd: weight of a bearing in (P_k,z): 'paper' = R_vis^-1 as written; "
                 "'landmark_inflated' = (R_vis + H_l Pi_jj H_l^T)^-1, which discounts landmarks "
                 "that are still uncertain.", choices=BEARING_WEIGHTS)
    state_landmark_min_age: int = setting(
        0, "bcd: a landmark's bearings enter (P_k,z) once it has been tracked this many ticks (0 = at "
           "once, the paper). A parallax gate: a young landmark's depth is still poor.",
        low=0, strict=False)
    arrival_state_correction: bool = setting(
        True, "bcd: correct Pi_zz with the bearings in the arrival-cost EKF (paper). False keeps the "
              "predicted Pi+_zz: the block-diagonal EKF then cannot grow overconfident in the "
              "pose.")
    # -- measurement input (TickAssembler) -------------------------------------------------
    bearing_max_angle: float = setting(
        float(np.pi), "Field-of-view gate [rad]: bearing points more than this angle off the "
                      "body x axis are dropped and counted (points_outside_fov); pi = no gate "
                      "(MRCLAM's camera: ~0.55).", low=0.0, high=float(np.pi))
    bearing_offset: float = setting(
        0.0, "[rad] The camera's yaw in the body frame: each bearing point is rotated by it "
             "before use, after the field-of-view gate (which is about the camera's axis). "
             "A calibration (eval.mrclam calibrate prints the median bearing error against "
             "ground truth; MRCLAM robot 4: 0.014).", low=-float(np.pi), high=float(np.pi),
        strict=False)
    bearing_norm_min: float = setting(
        0.5, "Bearing points shorter than this are dropped and counted (points_bad_norm): a "
             "bearing is a unit vector plus noise (eq:bearing), so a norm far from 1 is a "
             "corrupted value (e.g. a big-endian cloud read as little-endian).", low=0.0)
    bearing_norm_max: float = setting(
        1.5, "Bearing points longer than this are dropped and counted (points_bad_norm); "
             "must be > bearing_norm_min.", low=0.0)
    max_frame_points: int = setting(
        1000, "Most points of one bearing frame used; the excess (after the other checks, "
              "last points of the frame first) is dropped and counted (points_over_cap), so "
              "one burst frame cannot stall the estimator (a 20,000-point frame took 164 ms).",
        low=1, strict=False)
    time_jump: float = setting(
        10.0, "[s] A stamp more than this ahead of its stream's previous one is held as "
              "suspect: if the stream's next message continues the old timeline it was a "
              "glitch (dropped, time_glitches); if it continues the new one the clock jumped "
              "and the estimator restarts (map and window, time_jumps). 0 = no check.",
        low=0.0, strict=False)
    reset_on_backward_jump: bool = setting(
        False, "A stamp more than time_jump behind its stream's previous one (a looping bag) "
               "restarts the estimator instead of being rejected as backwards.")
    max_speed: float = setting(
        20.0, "[m/s] Plausibility of the motion input: a wheel-speed sample whose rim speed "
              "R omega exceeds this in magnitude, or an inertial increment whose translation "
              "over dt_vis is faster, is rejected and counted (<stream>_implausible) and then "
              "treated as missing (a finite 1e155 would otherwise reach the estimator). "
              "0 = no check.",
        low=0.0, strict=False)
    max_turn_rate: float = setting(
        60.0, "[rad/s] Likewise for turning: the wheels' (R_r omega_r - R_l omega_l) / D, or "
              "an inertial increment's rotation over dt_vis. 0 = no check.",
        low=0.0, strict=False)
    # -- initialisation ---------------------------------------------------------------------
    initial_pose: tuple = setting(
        (0.0, 0.0, 0.0), "z_0 [m, m, rad]: the known initial pose, origin of the map frame.",
        size=3)
    initial_pose_variance: tuple = setting(
        (1e-6, 1e-6, 1e-6),
        "diag(Pi_zz,0): the pose is known, so tiny (must stay > 0: Pi must be SPD).",
        low=0.0, size=3)
    landmark_init_depth: float = setting(
        1.9, "Depth along the first bearing ray at which a new landmark is placed [m]. A landmark "
             "usually enters the view at the sensor's range, so ~0.95 x range (circle: 2 m).",
        low=0.0)
    landmark_init_sigma_along: float = setting(
        0.5, "Std-dev of a new landmark along its first ray [m] (~0.25 x range: depth "
             "unobserved).", low=0.0)
    landmark_init_range_sigma: float = setting(
        0.0, "Relative std-dev of a range reading given with a bearing (the bearings cloud's "
             "optional 'range' field): > 0 places a new landmark at its first measured range, "
             "std-dev this x range along the ray; 0 ignores ranges. Ranges are never a "
             "measurement of the window problem.", low=0.0, strict=False)
    landmark_init_sigma_across: float = setting(
        0.1, "Std-dev of a new landmark across its first ray [m], before that ray is fused.",
        low=0.0)
    # -- execution --------------------------------------------------------------------------
    workers: int = setting(
        1, "Threads a tick's per-landmark and per-bearing work runs on (the landmark "
        "subproblems or blocks; bcd: also the state subproblem's bearings and the arrival cost), "
        "each stage from a measured size on; results are identical for any count. With 2 or "
        "more, a pool thread spins up to 2 ms after each parallel stage instead of sleeping.",
        low=1, strict=False)
    chunk_size: int = setting(
        256, "bcd: most landmarks per compiled call: 8, 16, ..., 256 (each worker takes one share).",
        choices=(8, 16, 32, 64, 128, 256))
    blas_threads: int = setting(
        1, "Threads of the BLAS/LAPACK library (process-wide, set when the estimator is built; "
           "0 leaves it alone). Its matrices are small: on 2 busy cores a multi-threaded "
           "OpenBLAS made eigh/svd of a 69 x 69 matrix 20x slower (10 ms against 0.45 ms).",
        low=0, strict=False)
    compile_functions: bool = setting(
        True, "Compile the CasADi functions to C with the system compiler (cached in "
              "~/.cache/bcmhe_ros); false, or no compiler, runs CasADi's virtual machine (~5x "
              "slower).")

    def __post_init__(self):
        errors = [e for f in fields(self) for e in self._check(f)]
        if not errors and self.dt_odo > 0 and self.dt_vis > 0:
            ratio = self.dt_vis / self.dt_odo
            if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
                errors.append(f"dt_vis ({self.dt_vis}) must be an integer multiple of dt_odo "
                              f"({self.dt_odo})")
        if not errors and self.bearing_norm_max <= self.bearing_norm_min:
            errors.append(f"bearing_norm_max ({self.bearing_norm_max}) must be > "
                          f"bearing_norm_min ({self.bearing_norm_min})")
        if self.method in ("bcd", "batch") and self.motion_links != "inertial":
            errors.append(f"motion_links must be 'inertial' for method {self.method!r}, got "
                          f"{self.motion_links!r}")
        if errors:
            raise ValueError("invalid estimator settings: " + "; ".join(errors))

    def _check(self, f: dataclasses.Field) -> list:
        """The errors of one field against its metadata (lists are normalised to tuples)."""
        m, v, name = f.metadata, getattr(self, f.name), f.name
        if m["choices"]:
            return [] if v in m["choices"] else [f"{name} must be {describe(f)}, got {v!r}"]
        if f.type == "bool":
            return [] if isinstance(v, (bool, np.bool_)) else \
                [f"{name} must be true or false, got {v!r}"]
        if f.type == "int":
            ok = not isinstance(v, bool) and isinstance(v, (int, np.integer)) and v >= m["low"]
            return [] if ok else [f"{name} must be an integer >= {m['low']}, got {v!r}"]
        if m["size"]:
            try:
                arr = np.asarray(v, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                return [f"{name} must be a list of {m['size']} numbers, got {v!r}"]
            if arr.size != m["size"]:
                return [f"{name} must have {m['size']} entries, got {arr.size}"]
            object.__setattr__(self, name, tuple(float(x) for x in arr))
        arr = np.asarray(v)
        ok = bool(np.all(np.isfinite(v)))
        if ok and m["low"] is not None:
            ok = bool(np.all(arr > m["low"]) if m["strict"] else np.all(arr >= m["low"]))
        if ok and m.get("high") is not None:
            ok = bool(np.all(arr <= m["high"]))
        if not ok:
            bound = "" if m["low"] is None else f" and {'>' if m['strict'] else '>='} {m['low']:g}"
            bound += "" if m.get("high") is None else f" and <= {m['high']:g}"
            return [f"{name} must be finite{bound}, got {v!r}"]
        return []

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


_PAPER = {"method": "bcd", "horizon": 10, "motion_links": "inertial"}
PROFILES = {
    "anchored": {},
    "anchored_inertial": {"motion_links": "inertial", "conditional_inflation": 2.0,
                          "reentry_inflation": 1.0},
    "paper": dict(_PAPER),
    "consistent": {**_PAPER, "state_bearing_weight": "landmark_inflated",
                   "arrival_state_correction": False, "bcd_sweeps": 3,
                   "state_landmark_min_age": 20},
    "batch": {"method": "batch", "horizon": 10, "motion_links": "inertial",
              "window_iterations": 3},
}
"""Named setting sets. 'anchored' is the default (the field defaults). 'anchored_inertial' is
the same estimator without the wheel-odometry links (the information of the paper's MHE),
with the default's previous inflation pair, 2 / 1 (README, method item 8: without the wheel
links the default's 1.5 / 3 was 5-10 % worse on five of the six suite scenarios).
'paper' is the paper's Algorithm 1 and equations as written. 'consistent' is 'paper' with
bearings in (P_k,z) weighted by the landmark uncertainty, only landmarks tracked for 2 s in
(P_k,z), no EKF state correction and 3 sweeps per tick (README: why). 'batch' is the
paper's batch MHE P_k,ba (section III, ``core.batch_mhe``) on the same window, models and
inputs as 'paper' (N = 10, inertial links), states and landmarks solved jointly with the full
joint EKF arrival cost: the baseline the decomposition is measured against."""
DEFAULT_PROFILE = "anchored"


def profile(name: str, **changes) -> "EstimatorSettings":
    """EstimatorSettings of a named profile, with `changes` on top."""
    if name not in PROFILES:
        raise ValueError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}")
    return EstimatorSettings(**{**PROFILES[name], **changes})


def field_docs() -> dict:
    """Field name -> description (the field metadata)."""
    return {f.name: f.metadata["doc"] for f in fields(EstimatorSettings)}
