"""True wheel-speed references omega_ref(t) of the three scenarios (section VI).

Each reference is a body speed v(t) and yaw rate w(t), continuous in time (raised-cosine
ramps, no jumps), so that the estimator's zero-order hold of the sampled wheel speeds
(``eq:odo_meas``) is a genuine approximation. They are turned into wheel speeds by inverting
``eq:diff_drive``: omega_r = (v + w D/2) / R_r, omega_l = (v - w D/2) / R_l.
Times t are seconds since t_0; everything is vectorised over t. This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np

from bcmhe_ros.core.robot import RobotParams
from sim_ros.scenario import TrajectoryConfig


def body_to_wheel(v: np.ndarray, w: np.ndarray, robot: RobotParams) -> np.ndarray:
    """Invert ``eq:diff_drive``: (v, w) -> (..., 2) wheel speeds [right, left] in rad/s."""
    v, w = np.asarray(v, dtype=float), np.asarray(w, dtype=float)
    half = 0.5 * w * robot.D
    return np.stack([(v + half) / robot.R_r, (v - half) / robot.R_l], axis=-1)


def _ramp(tau: np.ndarray) -> np.ndarray:
    """Raised-cosine ramp 0 -> 1 on tau in [0, 1], C1 at both ends."""
    return 0.5 * (1.0 - np.cos(np.pi * np.clip(tau, 0.0, 1.0)))


def _ramp_integral(t: np.ndarray, T: float) -> np.ndarray:
    """Integral of _ramp(s / T) over s in [0, t], for t in [0, T]."""
    return 0.5 * (t - T / np.pi * np.sin(np.pi * t / T))


class Trajectory:
    """A smooth reference: subclasses give ``body_rates(t) -> (v, w)``."""

    end_time: float = np.inf
    """Time [s] after which the robot rests (inf: it never stops)."""

    def __init__(self, robot: RobotParams):
        self.robot = robot

    def body_rates(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body speed v [m/s] and yaw rate w [rad/s] at times t [s]."""
        raise NotImplementedError

    def wheel_speeds(self, t) -> np.ndarray:
        """omega_ref(t): (..., 2) true wheel speeds [right, left] in rad/s."""
        v, w = self.body_rates(np.asarray(t, dtype=float))
        return body_to_wheel(v, w, self.robot)


class CircleTrajectory(Trajectory):
    """Counter-clockwise circle of centre (0, radius) from the origin heading +x.

    The speed ramps up smoothly over ``accel_time`` then stays at ``speed``; the yaw rate is
    always v / radius, so the path is exactly the circle whatever the speed profile.
    """

    def __init__(self, robot: RobotParams, radius: float, speed: float, accel_time: float):
        super().__init__(robot)
        self.radius, self.speed, self.accel_time = radius, speed, accel_time
        self.centre = np.array([0.0, radius])

    def body_rates(self, t):
        v = self.speed * _ramp(t / self.accel_time)
        return v, v / self.radius

    def arc_length(self, t) -> np.ndarray:
        """Distance travelled along the circle at time t [m]."""
        t = np.asarray(t, dtype=float)
        Ta = self.accel_time
        return np.where(t < Ta, self.speed * _ramp_integral(np.clip(t, 0.0, Ta), Ta),
                        self.speed * (0.5 * Ta + (t - Ta)))


class CorridorTrajectory(Trajectory):
    """Back and forth along the x axis: ``legs`` legs of ``leg_length``, turns in place by pi.

    On a leg the progress s(t) along the leg accelerates (raised cosine over ``accel_time``),
    cruises at ``speed`` and brakes to rest at s = leg_length. Between legs the robot turns in
    place by +pi with w = (pi / T)(1 - cos(2 pi t / T)). With ``wiggle_amplitude`` A > 0
    (snake) the robot follows, in the leg's frame, y(s) = A sin(2 pi n s / L) sin(pi s / L):
    it starts and ends every leg on the axis, heading along it, so the turns and the timing
    are those of the straight case; v = s' sqrt(1 + y'^2), w = y'' s' / (1 + y'^2).
    """

    def __init__(self, robot: RobotParams, leg_length: float, legs: int, speed: float,
                 accel_time: float, turn_time: float, wiggle_amplitude: float = 0.0,
                 wiggle_periods: int = 2):
        super().__init__(robot)
        self.leg_length, self.legs, self.speed = leg_length, legs, speed
        self.accel_time, self.turn_time = accel_time, turn_time
        self.wiggle_amplitude, self.wiggle_periods = wiggle_amplitude, wiggle_periods
        self.leg_time = leg_length / speed + accel_time  # accelerate, cruise, brake [s]
        self.end_time = legs * self.leg_time + (legs - 1) * turn_time

    def _progress(self, tau):
        """Progress s [m] and its rate s' [m/s] along a leg at leg time tau."""
        V, Ta, T = self.speed, self.accel_time, self.leg_time
        back = T - tau
        s = np.where(tau < Ta, V * _ramp_integral(np.clip(tau, 0.0, Ta), Ta),
                     np.where(back < Ta,
                              self.leg_length - V * _ramp_integral(np.clip(back, 0.0, Ta), Ta),
                              V * (0.5 * Ta + (tau - Ta))))
        sd = V * np.minimum(_ramp(tau / Ta), _ramp(back / Ta))
        return s, sd

    def lateral(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Leg-frame lateral offset y(s) and its derivatives y'(s), y''(s)."""
        A, L = self.wiggle_amplitude, self.leg_length
        k, c = 2.0 * np.pi * self.wiggle_periods / L, np.pi / L
        sk, ck, sc, cc = np.sin(k * s), np.cos(k * s), np.sin(c * s), np.cos(c * s)
        y = A * sk * sc
        yd = A * (k * ck * sc + c * sk * cc)
        ydd = A * (-(k * k + c * c) * sk * sc + 2.0 * k * c * ck * cc)
        return y, yd, ydd

    def body_rates(self, t):
        t = np.asarray(t, dtype=float)
        period = self.leg_time + self.turn_time
        j = np.floor(t / period)
        tau = t - j * period
        on_leg = (t >= 0.0) & (j < self.legs) & (tau < self.leg_time)
        turning = (j < self.legs - 1) & (tau >= self.leg_time)
        s, sd = self._progress(np.clip(tau, 0.0, self.leg_time))
        _, yd, ydd = self.lateral(s)
        g = 1.0 + yd * yd
        v_leg, w_leg = sd * np.sqrt(g), ydd * sd / g
        tt = tau - self.leg_time
        w_turn = np.pi / self.turn_time * (1.0 - np.cos(2.0 * np.pi * tt / self.turn_time))
        v = np.where(on_leg, v_leg, 0.0)
        w = np.where(on_leg, w_leg, np.where(turning, w_turn, 0.0))
        return v, w


def make_trajectory(cfg: TrajectoryConfig, robot: RobotParams) -> Trajectory:
    """The reference of a scenario's ``trajectory`` section."""
    if cfg.kind == "circle":
        return CircleTrajectory(robot, cfg.radius, cfg.speed, cfg.accel_time)
    return CorridorTrajectory(robot, cfg.leg_length, cfg.legs, cfg.speed, cfg.accel_time,
                              cfg.turn_time, cfg.wiggle_amplitude, cfg.wiggle_periods)
