"""Scenario settings of the paper's simulation study (section VI) and their YAML loader.

A scenario is one frozen :class:`ScenarioConfig` (clocks, robot, noise, trajectory, landmark
layout). Every field is checked in ``__post_init__`` with a message naming the key as it is
spelled in the YAML (``dt_vis``, ``trajectory.radius``, ...), so a bad file fails at load time.
Nested keys map one-to-one onto dotted ROS parameter names.
This module never imports rclpy.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from bcmhe_ros.core.robot import RobotParams

TRAJECTORY_KINDS = ("circle", "straight", "snake")
LANDMARK_LAYOUTS = ("double_ring", "corridor")
PACKAGE_NAME = "bcmhe_ros"


# --- field checks (shared by the three dataclasses below) ---------------------------------
def _real(obj, attr: str, key: str, *, low: float | None = None, strict: bool = True,
          high: float | None = None) -> float:
    """Coerce ``obj.attr`` to float and check its range; errors name ``key``."""
    v = getattr(obj, attr)
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
        raise ValueError(f"{key} must be a finite real number, got {v!r}")
    v = float(v)
    if low is not None and (v <= low if strict else v < low):
        raise ValueError(f"{key} must be {'>' if strict else '>='} {low}, got {v!r}")
    if high is not None and v > high:
        raise ValueError(f"{key} must be <= {high}, got {v!r}")
    object.__setattr__(obj, attr, v)
    return v


def _integer(obj, attr: str, key: str, *, low: int | None = None) -> int:
    """Check that ``obj.attr`` is an integer (not a float, not a bool) >= ``low``."""
    v = getattr(obj, attr)
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise ValueError(f"{key} must be an integer, got {v!r}")
    v = int(v)
    if low is not None and v < low:
        raise ValueError(f"{key} must be >= {low}, got {v!r}")
    object.__setattr__(obj, attr, v)
    return v


def _choice(obj, attr: str, key: str, choices: tuple[str, ...]) -> str:
    v = getattr(obj, attr)
    if v not in choices:
        raise ValueError(f"{key} must be one of {choices}, got {v!r}")
    return v


def _covariance(obj, attr: str, key: str, n: int) -> np.ndarray:
    """Coerce to a read-only symmetric positive definite (n, n) array.

    Accepts a scalar s (meaning s * I), a length-n diagonal or a full n x n nested list.
    """
    v = getattr(obj, attr)
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{key} must be a number or a list of numbers, got {v!r}") from None
    if a.ndim == 0:
        a = float(a) * np.eye(n)
    elif a.shape == (n,):
        a = np.diag(a)
    if a.shape != (n, n):
        raise ValueError(f"{key} must be a scalar, a length-{n} diagonal or a {n}x{n} matrix, "
                         f"got shape {a.shape}")
    if not np.all(np.isfinite(a)) or not np.allclose(a, a.T, rtol=0.0, atol=1e-15):
        raise ValueError(f"{key} must be finite and symmetric, got {a.tolist()}")
    if np.linalg.eigvalsh(a).min() <= 0.0:
        raise ValueError(f"{key} must be positive definite, got {a.tolist()}")
    a.setflags(write=False)
    object.__setattr__(obj, attr, a)
    return a


# --- settings -----------------------------------------------------------------------------
@dataclass(frozen=True)
class TrajectoryConfig:
    """Reference motion omega_ref(t) of the robot (section VI); see ``sim_ros.trajectories``."""

    kind: str = "circle"
    """'circle', 'straight' (back and forth in a corridor) or 'snake' (same, wiggling)."""
    speed: float = 0.5
    """Cruise speed [m/s]: along the circle, or along the corridor axis (x) for the legs."""
    accel_time: float = 1.0
    """Duration of the smooth (raised-cosine) ramp from rest to cruise speed and back [s]."""
    radius: float = 2.0
    """circle: radius [m]; the circle starts at the origin heading +x, centre (0, radius)."""
    leg_length: float = 8.0
    """straight/snake: length of one leg along the x axis, from x=0 to x=leg_length [m]."""
    legs: int = 4
    """straight/snake: number of legs (4 = two round trips); a turn in place between legs."""
    turn_time: float = 4.0
    """straight/snake: duration of each smooth turn in place by pi [s]."""
    wiggle_amplitude: float = 0.0
    """snake: lateral amplitude A [m] of y = A sin(2 pi n s / L) sin(pi s / L); 0 for straight."""
    wiggle_periods: int = 2
    """snake: number n of full wiggle periods per leg."""

    def __post_init__(self):
        p = "trajectory."
        kind = _choice(self, "kind", p + "kind", TRAJECTORY_KINDS)
        _real(self, "speed", p + "speed", low=0.0)
        _real(self, "accel_time", p + "accel_time", low=0.0)
        _real(self, "radius", p + "radius", low=0.0)
        _real(self, "leg_length", p + "leg_length", low=0.0)
        _integer(self, "legs", p + "legs", low=1)
        _real(self, "turn_time", p + "turn_time", low=0.0)
        amp = _real(self, "wiggle_amplitude", p + "wiggle_amplitude", low=0.0, strict=False)
        _integer(self, "wiggle_periods", p + "wiggle_periods", low=1)
        if kind != "circle" and self.accel_time * self.speed > self.leg_length:
            raise ValueError(f"{p}accel_time too long: accelerating and braking take "
                             f"{self.accel_time * self.speed} m > {p}leg_length {self.leg_length}")
        if kind == "snake" and amp == 0.0:
            raise ValueError(f"{p}wiggle_amplitude must be > 0 for kind 'snake'")
        if kind == "straight" and amp != 0.0:
            raise ValueError(f"{p}wiggle_amplitude must be 0.0 for kind 'straight', got {amp!r}")


@dataclass(frozen=True)
class LandmarkConfig:
    """Ground-truth landmark layout (section VI); see ``sim_ros.landmarks``."""

    layout: str = "double_ring"
    """'double_ring' (around the circle's centre) or 'corridor' (both sides of the corridor)."""
    count: int = 100
    """Number J of landmarks (paper: 100); ids are 0..J-1."""
    seed: int = 0
    """Seed of the layout's own generator: the map stays fixed across Monte Carlo runs."""
    ring_offset: float = 0.7
    """double_ring: ring radii are trajectory.radius -/+ ring_offset [m]."""
    radial_jitter: float = 0.05
    """double_ring: uniform radial jitter +/- [m] of each landmark."""
    side_min: float = 1.2
    """corridor: smallest lateral distance |y| of a landmark from the corridor axis [m]."""
    side_max: float = 1.8
    """corridor: largest lateral distance |y| [m]."""
    x_margin: float = 1.0
    """corridor: landmarks span x in [-x_margin, leg_length + x_margin] [m]."""

    def __post_init__(self):
        p = "landmarks."
        _choice(self, "layout", p + "layout", LANDMARK_LAYOUTS)
        _integer(self, "count", p + "count", low=1)
        _integer(self, "seed", p + "seed", low=0)
        off = _real(self, "ring_offset", p + "ring_offset", low=0.0)
        _real(self, "radial_jitter", p + "radial_jitter", low=0.0, strict=False, high=off)
        lo = _real(self, "side_min", p + "side_min", low=0.0)
        _real(self, "side_max", p + "side_max", low=lo, strict=False)
        _real(self, "x_margin", p + "x_margin", low=0.0, strict=False)


@dataclass(frozen=True, eq=False)
class ScenarioConfig:
    """One simulation scenario: clocks, robot, noise, trajectory and landmarks (section VI).

    Noise matrices are stored as read-only numpy arrays. Derived values: :attr:`m`,
    :attr:`dt_odo_ns`, :attr:`dt_vis_ns`, :attr:`n_ticks`.
    """

    name: str = "circle"
    """Scenario name (the YAML file's stem unless given)."""
    seed: int = 0
    """Seed of the measurement noise generator (numpy PCG64); Simulator(seed=) overrides it."""
    t0_ns: int = 0
    """Reference initial time t_0 [ns] (stamps are t_{k,i} = t0 + k dt_vis + i dt_odo)."""
    dt_odo: float = 0.01
    """Odometry period Delta_odo [s] (not given in the paper); a whole number of ns."""
    dt_vis: float = 0.1
    """Visual period Delta_vis [s]; an integer multiple m of dt_odo (section II)."""
    duration: float = 76.0
    """Simulated time [s]; n_ticks = floor(duration / dt_vis) visual periods."""
    fine_substeps: int = 20
    """RK4 sub-steps of the true trajectory per odometry step."""
    noise_scale: float = 1.0
    """Multiplies every noise standard deviation (0.0 = noise-free data); the covariances
    reported in the measurements stay the nominal ones."""
    bearing_range: float = 2.0
    """Maximal bearing-sensor range [m] (paper: 2 for circle, 3.6 for the corridors)."""
    robot: RobotParams = field(default_factory=RobotParams)
    """Differential-drive geometry, eq:diff_drive (paper: D = 0.043, R_r = R_l = 0.1)."""
    R_vis: Any = 0.001
    """(2, 2) bearing noise covariance, eq:bearing (paper: 0.001 I2)."""
    Q_in: Any = 1e-5
    """(3, 3) inertial increment covariance, eq:inertial_meas_1 (paper: 1e-4 dt_vis I3)."""
    Q_odo: Any = 0.009
    """(2, 2) wheel-speed noise covariance [rad^2/s^2], eq:odo_meas (paper: 0.009 I2)."""
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    """Reference motion."""
    landmarks: LandmarkConfig = field(default_factory=LandmarkConfig)
    """Landmark layout."""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty string, got {self.name!r}")
        _integer(self, "seed", "seed", low=0)
        _integer(self, "t0_ns", "t0_ns", low=0)
        dt_odo = _real(self, "dt_odo", "dt_odo", low=0.0)
        dt_vis = _real(self, "dt_vis", "dt_vis", low=0.0)
        if abs(dt_odo * 1e9 - round(dt_odo * 1e9)) > 1e-6 * max(1.0, dt_odo * 1e9):
            raise ValueError(f"dt_odo must be a whole number of nanoseconds, got {dt_odo!r}")
        ratio = dt_vis / dt_odo
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            raise ValueError(f"dt_vis must be an integer multiple m >= 1 of dt_odo "
                             f"({dt_odo!r}), got {dt_vis!r} (ratio {ratio!r})")
        duration = _real(self, "duration", "duration", low=0.0)
        if math.floor(duration / dt_vis + 1e-9) < 1:
            raise ValueError(f"duration must cover at least one visual period dt_vis={dt_vis!r}, "
                             f"got {duration!r}")
        _integer(self, "fine_substeps", "fine_substeps", low=1)
        _real(self, "noise_scale", "noise_scale", low=0.0, strict=False)
        _real(self, "bearing_range", "bearing_range", low=0.0)
        if not isinstance(self.robot, RobotParams):
            raise ValueError(f"robot must be RobotParams, got {type(self.robot).__name__}")
        _covariance(self, "R_vis", "R_vis", 2)
        _covariance(self, "Q_in", "Q_in", 3)
        _covariance(self, "Q_odo", "Q_odo", 2)
        if not isinstance(self.trajectory, TrajectoryConfig):
            raise ValueError("trajectory must be a TrajectoryConfig")
        if not isinstance(self.landmarks, LandmarkConfig):
            raise ValueError("landmarks must be a LandmarkConfig")
        tr, lm = self.trajectory, self.landmarks
        needed = "double_ring" if tr.kind == "circle" else "corridor"
        if lm.layout != needed:
            raise ValueError(f"landmarks.layout must be '{needed}' for trajectory.kind "
                             f"'{tr.kind}', got {lm.layout!r}")
        if lm.layout == "double_ring" and lm.ring_offset + lm.radial_jitter >= tr.radius:
            raise ValueError(f"landmarks.ring_offset + landmarks.radial_jitter must be < "
                             f"trajectory.radius ({tr.radius}), got {lm.ring_offset} + "
                             f"{lm.radial_jitter}")
        if lm.layout == "corridor" and lm.side_min <= tr.wiggle_amplitude:
            raise ValueError(f"landmarks.side_min must be > trajectory.wiggle_amplitude "
                             f"({tr.wiggle_amplitude}) so no landmark lies on the path, "
                             f"got {lm.side_min}")

    @property
    def dt_odo_ns(self) -> int:
        """Odometry period [ns]."""
        return int(round(self.dt_odo * 1e9))

    @property
    def m(self) -> int:
        """Odometry steps per visual period, m = dt_vis / dt_odo (section II)."""
        return int(round(self.dt_vis / self.dt_odo))

    @property
    def dt_vis_ns(self) -> int:
        """Visual period [ns], exactly m * dt_odo_ns."""
        return self.m * self.dt_odo_ns

    @property
    def n_ticks(self) -> int:
        """Number of visual periods simulated; the ticks are k = 0..n_ticks."""
        return int(math.floor(self.duration / self.dt_vis + 1e-9))


# --- loading ------------------------------------------------------------------------------
_SECTIONS = {"robot": RobotParams, "trajectory": TrajectoryConfig, "landmarks": LandmarkConfig}


def _merge(base: Mapping, overrides: Mapping) -> dict:
    """Recursive merge; an override key 'a.b' means {'a': {'b': ...}}."""
    out = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for key, value in overrides.items():
        if not isinstance(key, str):
            raise ValueError(f"override keys must be strings, got {key!r}")
        head, _, rest = key.partition(".")
        if rest:
            value, key = {rest: value}, head
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value)
        else:
            out[key] = dict(value) if isinstance(value, Mapping) else value
    return out


def scenario_from_dict(data: Mapping) -> ScenarioConfig:
    """Build a :class:`ScenarioConfig` from a (YAML-like) mapping; unknown keys are errors."""
    top = {f.name for f in fields(ScenarioConfig)}
    kwargs = {}
    for key, value in data.items():
        if key not in top:
            raise ValueError(f"unknown scenario key {key!r} (known: {sorted(top)})")
        cls = _SECTIONS.get(key)
        if cls is None:
            kwargs[key] = value
            continue
        if not isinstance(value, Mapping):
            raise ValueError(f"{key} must be a mapping, got {value!r}")
        known = {f.name for f in fields(cls)}
        for sub in value:
            if sub not in known:
                raise ValueError(f"unknown key {key}.{sub} (known: {sorted(known)})")
        if cls is RobotParams:
            for sub, v in value.items():
                if isinstance(v, bool) or not isinstance(v, numbers.Real):
                    raise ValueError(f"robot.{sub} must be a real number, got {v!r}")
            try:
                kwargs[key] = RobotParams(**{k: float(v) for k, v in value.items()})
            except ValueError as e:  # RobotParams names the field; add the section
                raise ValueError(f"robot: {e}") from None
        else:
            kwargs[key] = cls(**value)
    return ScenarioConfig(**kwargs)


def _config_dirs() -> list[Path]:
    """Where bare scenario names are looked up: the installed share dir, then the repo."""
    dirs = []
    try:
        from ament_index_python.packages import get_package_share_directory
        dirs.append(Path(get_package_share_directory(PACKAGE_NAME)) / "config")
    except (ImportError, LookupError, ValueError, OSError):
        pass
    dirs.append(Path(__file__).resolve().parent.parent / "config")
    return dirs


def config_file(rel: str | Path) -> Path:
    """``config/<rel>``: the installed share directory's if it has the file, else this
    repository's (which may not exist: the caller reports it)."""
    dirs = _config_dirs()
    for d in dirs:
        if (d / rel).is_file():
            return d / rel
    return dirs[-1] / rel


def scenario_path(name_or_path: str | Path) -> Path:
    """Resolve "circle" to ``config/circle.yaml``; a path (or a *.yaml name) is used as is."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or len(p.parts) > 1:
        if not p.is_file():
            raise FileNotFoundError(f"scenario file not found: {p}")
        return p
    tried = [d / f"{p.name}.yaml" for d in _config_dirs()]
    for candidate in tried:
        if candidate.is_file():
            return candidate
    raise FileNotFoundError(f"scenario {str(name_or_path)!r} not found; tried "
                            f"{', '.join(map(str, tried))}")


def load_scenario(name_or_path: str | Path,
                  overrides: Mapping[str, Any] | None = None) -> ScenarioConfig:
    """Load a scenario YAML by bare name ("circle") or path, then apply ``overrides``.

    ``overrides`` is merged over the file, nested or dotted:
    ``{'seed': 3, 'trajectory': {'radius': 3.0}}`` or ``{'trajectory.radius': 3.0}``.
    Raises ValueError naming the key for any bad value.
    """
    path = scenario_path(name_or_path)
    with open(path, encoding="utf-8") as f:
        data = yaml.safe_load(f)
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ValueError(f"{path}: the top level must be a mapping of keys")
    data = _merge(data, overrides or {})
    data.setdefault("name", path.stem)
    return scenario_from_dict(data)
