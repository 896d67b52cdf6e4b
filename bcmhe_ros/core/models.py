"""Models of the paper's section II, built once in CasADi and callable with numpy.

* ``f``: differential-drive dynamics, ``eq:diff_drive`` / ``eq:diff_drive_short``.
* ``step``: one odometry sub-step of length dt_odo with the wheel speeds held constant
  (``eq:odo_meas``), integrated with classical RK4. Composing it m times is f_dis,m.
* ``F``/``G``: d step / d z and d step / d omega (the block-coordinate prediction step).
* ``predict``: the EKF prediction through the m sub-steps of one visual period
  (Pi+_{i+1} = F Pi+_i F^T + G Q_odo G^T, docs/design.md T2).
* ``h``: the bearing model ``eq:bearing`` (body-frame unit vector), with
  ``H_z = dh/dz`` and ``H_l = dh/dl``.

Every derivative comes from CasADi's automatic differentiation; the tests compare them with
finite differences. The robot geometry is ``core.robot`` (numpy only, shared with the
simulator). This module never imports rclpy.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .casadi_eval import BufferedFunction, built_under_lock, compiled
from .robot import RobotParams

BATCH_BUCKET = 16
"""Batched model evaluations are padded to a multiple of this many columns."""


def diff_drive(z, omega, robot: RobotParams):
    """Right-hand side f(z, omega) of ``eq:diff_drive``; works on CasADi symbols."""
    v = (omega[0] * robot.R_r + omega[1] * robot.R_l) / 2.0
    w = (omega[0] * robot.R_r - omega[1] * robot.R_l) / robot.D
    return ca.vertcat(v * ca.cos(z[2]), v * ca.sin(z[2]), w)


def rk4(fun, z, omega, dt):
    """One classical Runge-Kutta step of dz/dt = fun(z, omega) with omega held constant."""
    k1 = fun(z, omega)
    k2 = fun(z + dt / 2 * k1, omega)
    k3 = fun(z + dt / 2 * k2, omega)
    k4 = fun(z + dt * k3, omega)
    return z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def bearing(z, l):
    """``eq:bearing`` without noise: R(-theta) (l - x) / ||l - x||, a body-frame unit vector."""
    d = l - z[0:2]
    c, s = ca.cos(z[2]), ca.sin(z[2])
    body = ca.vertcat(c * d[0] + s * d[1], -s * d[0] + c * d[1])
    return body / ca.sqrt(d[0] ** 2 + d[1] ** 2)


class Models:
    """The paper's models for one robot, one odometry step and m sub-steps per visual period.

    All CasADi functions are built once here; the estimator reuses them every tick.
    """

    @built_under_lock
    def __init__(self, robot: RobotParams, dt_odo: float, m: int, compile_functions: bool = False):
        if not (dt_odo > 0.0):
            raise ValueError(f"dt_odo must be > 0, got {dt_odo!r}")
        if int(m) != m or m < 1:
            raise ValueError(f"m (odometry steps per visual period) must be a positive integer, got {m!r}")
        self.robot, self.dt_odo, self.m = robot, float(dt_odo), int(m)
        z = ca.SX.sym("z", 3)
        w = ca.SX.sym("omega", 2)
        l = ca.SX.sym("l", 2)
        P = ca.SX.sym("P", 3, 3)
        Q = ca.SX.sym("Q", 2, 2)
        W = ca.SX.sym("W", 2, self.m)

        def fz(zz, ww):
            return diff_drive(zz, ww, robot)

        self.f = ca.Function("f", [z, w], [fz(z, w)], ["z", "omega"], ["zdot"])
        z1 = rk4(fz, z, w, self.dt_odo)
        self.step = ca.Function("step", [z, w], [z1], ["z", "omega"], ["z_next"])
        Fs, Gs = ca.jacobian(z1, z), ca.jacobian(z1, w)
        self.F = ca.Function("F", [z, w], [Fs], ["z", "omega"], ["F"])
        self.G = ca.Function("G", [z, w], [Gs], ["z", "omega"], ["G"])

        # f_dis,m and the EKF prediction over one visual period, unrolled (m is small).
        zi, Pi = z, P
        for i in range(self.m):
            wi = W[:, i]
            Fi = ca.substitute(Fs, ca.vertcat(z, w), ca.vertcat(zi, wi))
            Gi = ca.substitute(Gs, ca.vertcat(z, w), ca.vertcat(zi, wi))
            Pi = Fi @ Pi @ Fi.T + Gi @ Q @ Gi.T
            zi = ca.substitute(z1, ca.vertcat(z, w), ca.vertcat(zi, wi))
        self.f_dis = ca.Function("f_dis", [z, W], [zi], ["z", "W"], ["z_m"])
        self.predict = ca.Function("predict", [z, P, W, Q], [zi, Pi],
                                   ["z", "P", "W", "Q_odo"], ["z_m", "P_m"])
        # The wheel-odometry link of one visual period: z_m = f_dis(z, W), its Jacobian
        # F = d z_m / d z, and the covariance the wheel noise gives it, the prediction above
        # from P = 0 (sum of F.. G_i Q_odo G_i^T F..^T over the m sub-steps).
        self.wheel_link = ca.Function(
            "wheel_link", [z, W, Q], [zi, ca.densify(ca.jacobian(zi, z)),
                                      ca.densify(ca.substitute(Pi, P, ca.SX.zeros(3, 3)))],
            ["z", "W", "Q_odo"], ["z_m", "F", "Sigma"])

        y = bearing(z, l)
        self.h = ca.Function("h", [z, l], [y], ["z", "l"], ["y"])
        self.H_z = ca.Function("H_z", [z, l], [ca.jacobian(y, z)], ["z", "l"], ["H_z"])
        self.H_l = ca.Function("H_l", [z, l], [ca.jacobian(y, l)], ["z", "l"], ["H_l"])
        self.h_jac = ca.Function("h_jac", [z, l], [y, ca.jacobian(y, z), ca.jacobian(y, l)],
                                 ["z", "l"], ["y", "H_z", "H_l"])

        # numpy fast paths, compiled to C when asked (casadi_eval.compiled)
        self._predict_fast = BufferedFunction(compiled(self.predict, compile_functions))
        self._f_dis_fast = BufferedFunction(self.f_dis)
        self._h_jac_fast = compiled(self.h_jac, compile_functions)
        self._h_jac_maps = {}
        self._wheel_link = compiled(self.wheel_link, compile_functions)
        self._wheel_link_maps = {}

    # numpy conveniences -------------------------------------------------------------------
    def predict_np(self, z, P, W, Q_odo):
        """EKF prediction through one visual period; W is (m, 2) wheel speeds [rad/s]."""
        zm, Pm = self._predict_fast(z, P, np.asarray(W, float).T, Q_odo)
        return zm.ravel(), Pm

    def f_dis_np(self, z, W):
        """f_dis,m(z, omega_{k,0:m-1}); W is (m, 2)."""
        return self._f_dis_fast(z, np.asarray(W, float).T)[0].ravel()

    def wheel_links(self, Z, Ws, Q_odo):
        """The wheel links of n periods: Z (n, 3) start states, Ws (n, m, 2) wheel speeds.

        Returns z_m (n, 3), F (n, 3, 3), Sigma (n, 3, 3) (see ``wheel_link``)."""
        Z = np.asarray(Z, float).reshape(-1, 3)
        n, m = Z.shape[0], self.m
        f = self._wheel_link_maps.get(n)
        if f is None:
            f = self._wheel_link_maps[n] = BufferedFunction(self._wheel_link.map(n, "serial"))
        W = np.asarray(Ws, float).reshape(n, m, 2)
        zm, F, S = f(Z.T, W.transpose(2, 0, 1).reshape(2, n * m),
                     np.tile(np.asarray(Q_odo, float), (1, n)))
        return zm.T, F.reshape(3, n, 3).transpose(1, 0, 2), S.reshape(3, n, 3).transpose(1, 0, 2)

    def h_jac_batch(self, Z, L):
        """h, H_z, H_l for n pairs: Z (n,3) poses (or one (3,) pose), L (n,2) landmarks.

        Returns y (n,2), H_z (n,2,3), H_l (n,2,2).
        """
        L = np.asarray(L, float).reshape(-1, 2)
        n = L.shape[0]
        Z = np.broadcast_to(np.asarray(Z, float), (n, 3)) if np.ndim(Z) == 1 else np.asarray(Z, float)
        cap = max(BATCH_BUCKET, -(-n // BATCH_BUCKET) * BATCH_BUCKET)
        f = self._h_jac_maps.get(cap)
        if f is None:
            f = self._h_jac_maps[cap] = BufferedFunction(self._h_jac_fast.map(cap, "serial"))
        Zp = np.zeros((cap, 3))
        Lp = np.zeros((cap, 2))
        Lp[:, 0] = 1.0                      # padding: a landmark 1 m ahead, far from singular
        Zp[:n], Lp[:n] = Z, L
        y, Hz, Hl = f(Zp.T, Lp.T)
        return (y.T[:n], Hz.reshape(2, cap, 3).transpose(1, 0, 2)[:n],
                Hl.reshape(2, cap, 2).transpose(1, 0, 2)[:n])
