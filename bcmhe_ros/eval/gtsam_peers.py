"""GTSAM peers of the BCD-MHE on exactly the simulator's measurements (the paper's section II).

The factor graph is the paper's least-squares problem, nothing more:

* prior on z_0: e = z_0 - z0, isotropic sigma ``PRIOR_SIGMA`` (the known initial pose defines
  the map frame);
* inertial, ``eq:inertial_meas_1``: e = z_{k+1} - z_k - u_k, covariance Q_in (a map-frame
  increment of all three components, the MHE's link zeta_{l+1} = zeta_l + u_l + d_l);
* wheels (optional), ``eq:odo_meas``: e = z_{k+1} - f_dis(z_k, W_k), W_k the m wheel-speed
  samples of the period, covariance Sigma_k = the EKF prediction of ``Models.predict_np`` from
  P = 0 (sum of F.. G_i Q_odo G_i^T F..^T over the m sub-steps) at the estimate of z_k when
  the factor is created, plus ``WHEEL_COV_FLOOR`` I;
* bearings, ``eq:bearing``: e = y - h(z_k, l_j), h = R(-theta)(l - x)/||l - x||, on the
  2-vector with R_vis; the bearings of one tick on already mapped landmarks are stacked into
  one factor (block-diagonal noise: the same cost as one factor per bearing, one Python call
  per tick).

Variables: X(k) is z_k as a plain gtsam vector in R^3 (theta unwrapped, as in the estimator):
the inertial factor is additive in the map frame, so Pose2 would only change the retraction
and wrap theta. L(j) is l_j as a Point2. Every factor is a ``gtsam.CustomFactor`` with exact
analytic Jacobians (the wheel factor's d f_dis / d z from CasADi's AD of ``Models.f_dis``);
``test/eval/test_gtsam_peers.py`` checks them against numerical differentiation.

* ``run_isam2`` — causal: one ``ISAM2.update`` per visual tick, the estimate of z_k read right
  after the update of tick k (its wall time recorded). A landmark is held back, its bearings
  buffered, until a ``Gate`` passes (parallax between its first and latest ray, spread and
  reprojection chi2 of its triangulation from the current pose estimates, depth, range);
  with neither the gate nor a prior iSAM2 linearises bearing-only landmarks at a guessed
  depth and fails or drifts. Optionally the marginal covariance of z_k every n-th tick (for
  the NEES). With ``entry_prior`` a landmark enters at once with an initialisation prior
  (``birth_factor``, relative to the pose that saw it) instead; with ``lag_ticks`` N it is
  GTSAM's fixed-lag smoother over the last N+1 poses (the MHE with the exact arrival cost).
* ``run_batch_lm`` — offline: Levenberg-Marquardt over the whole run (uses future data, so it
  bounds every causal estimator), started from inertial dead reckoning and triangulated
  landmarks; landmarks that are practically unobservable are left out.

Only this module (and what calls it) needs ``gtsam``; the rest of the package does not.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable, Optional

import casadi as ca
import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from scipy.stats import chi2 as _chi2

from ..core.angles import rotate_bearings
from ..core.models import Models

PRIOR_SIGMA = 1e-3
"""Std-dev of the prior on z_0 [m, m, rad]: tight, the initial pose is known."""
WHEEL_COV_FLOOR = 1e-9
"""Added to Sigma_k (x I3). G Q_odo G^T through the m sub-steps is rank-deficient when the
robot barely moves (the lateral direction gets variance only through the heading noise times
the speed), which would make the factor's information matrix blow up. 1e-9 (std 3e-5 per
0.1 s tick) is far below every real noise (Q_in std 3e-3)."""
BAG_WHEEL_COV_FLOOR = 1e-6
"""The same floor for ``run_isam2_wheels`` on recorded bags, where the robot stands still
for seconds on a zero command (G Q_odo G^T = 0 exactly): with 1e-9 iSAM2 stopped with an
indeterminate linear system at tick 1389 of MRCLAM robot 1; 1e-6 (std 1 mm per tick) runs."""
BAG_HUBER = 1.345
"""Huber kernel [whitened sigmas] on each bearing of ``run_isam2_wheels`` (real data): MRCLAM
robot 3 holds misread markers 3 rad off (landmark 20 at ticks 2550-2557); with plain Gaussian
bearings iSAM2's Gauss-Newton then left the basin (a 3 m jump in 5 ticks), relinearised all
~2,500 poses every tick from there on (2 s per tick) and had not finished after 82 min.
1.345 is the usual Huber constant (95 % efficiency on Gaussian residuals)."""


# --- measurement model: values and analytic Jacobians ------------------------------------------
def bearing_single(z, l):
    """h(z, l) (2,), dh/dz (2,3), dh/dl (2,2) of ``eq:bearing`` for one pose and landmark."""
    dx, dy = l[0] - z[0], l[1] - z[1]
    r = math.sqrt(dx * dx + dy * dy)
    ux, uy = dx / r, dy / r
    c, s = math.cos(z[2]), math.sin(z[2])
    y0, y1 = c * ux + s * uy, -s * ux + c * uy
    # du/dl = (I - u u^T) / r ; dy/dl = R(-theta) du/dl ; dy/dx = -dy/dl ; dy/dtheta = (y1, -y0)
    p00, p01, p11 = (1.0 - ux * ux) / r, -ux * uy / r, (1.0 - uy * uy) / r
    h00, h01 = c * p00 + s * p01, c * p01 + s * p11
    h10, h11 = -s * p00 + c * p01, -s * p01 + c * p11
    return (np.array([y0, y1]), np.array([[-h00, -h01, y1], [-h10, -h11, -y0]]),
            np.array([[h00, h01], [h10, h11]]))


def bearing_batch(Z, Lm):
    """Vectorised ``bearing_single``: Z (n,3) or (3,), Lm (n,2) -> (n,2), (n,2,3), (n,2,2)."""
    Lm = np.asarray(Lm, float).reshape(-1, 2)
    Z = np.broadcast_to(np.asarray(Z, float), (Lm.shape[0], 3))
    d = Lm - Z[:, :2]
    r = np.linalg.norm(d, axis=1)
    u = d / r[:, None]
    c, s = np.cos(Z[:, 2]), np.sin(Z[:, 2])
    Rm = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], 1)      # R(-theta) (n,2,2)
    y = np.einsum("nab,nb->na", Rm, u)
    P = (np.eye(2)[None] - u[:, :, None] * u[:, None, :]) / r[:, None, None]
    Hl = Rm @ P
    Hz = np.concatenate([-Hl, np.stack([y[:, 1], -y[:, 0]], 1)[:, :, None]], axis=2)
    return y, Hz, Hl


class WheelModel:
    """f_dis (m RK4 sub-steps, wheel speeds held, ``eq:odo_meas``) with d f_dis / d z, and the
    wheel factor's covariance Sigma_k (``Models.predict_np`` from P = 0, plus the floor)."""

    def __init__(self, cfg):
        self.models = Models(cfg.robot, cfg.dt_odo, cfg.m)
        z = ca.SX.sym("z", 3)
        W = ca.SX.sym("W", 2, cfg.m)
        zm = self.models.f_dis(z, W)
        self._fj = ca.Function("f_dis_jac", [z, W], [zm, ca.jacobian(zm, z)])
        self.Q_odo = np.asarray(cfg.Q_odo, float)

    def f_and_jac(self, z, W):
        """f_dis(z, W) (3,) and d f_dis / d z (3,3); W is (m, 2)."""
        zm, F = self._fj(np.asarray(z, float), np.asarray(W, float).T)
        return np.asarray(zm).ravel(), np.asarray(F)

    def covariance(self, z, W, floor: float = None):
        _, S = self.models.predict_np(np.asarray(z, float), np.zeros((3, 3)), W, self.Q_odo)
        return 0.5 * (S + S.T) + (WHEEL_COV_FLOOR if floor is None else floor) * np.eye(3)


def wheel_matrix(tick) -> np.ndarray:
    """The m wheel-speed samples of a simulator tick as (m, 2)."""
    return np.stack([w.omega for w in tick.odometry])


# --- factors -------------------------------------------------------------------------------------
def prior_factor(key, z0, sigma=PRIOR_SIGMA):
    """e = z_0 - z0 (the known initial pose)."""
    z0 = np.asarray(z0, float).copy()
    eye = np.eye(z0.size)

    def err(this, v, H):
        if H is not None:
            H[0] = eye
        return v.atVector(key) - z0

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(z0.size, sigma), [key], err)


def inertial_factor(k0, k1, u, Q_in):
    """``eq:inertial_meas_1``: e = z_{k+1} - z_k - u_k, covariance Q_in."""
    u = np.asarray(u, float).copy()
    eye = np.eye(3)

    def err(this, v, H):
        if H is not None:
            H[0] = -eye
            H[1] = eye
        return v.atVector(k1) - v.atVector(k0) - u

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(np.asarray(Q_in, float)),
                              [k0, k1], err)


def wheel_factor(k0, k1, W, Sigma, wheel: WheelModel):
    """``eq:odo_meas``: e = z_{k+1} - f_dis(z_k, W), covariance Sigma."""
    W = np.asarray(W, float).copy()
    eye = np.eye(3)

    def err(this, v, H):
        zm, F = wheel.f_and_jac(v.atVector(k0), W)
        if H is not None:
            H[0] = -F
            H[1] = eye
        return v.atVector(k1) - zm

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(np.asarray(Sigma, float)),
                              [k0, k1], err)


def bearing_factor(kz, kl, y, R_vis, huber: Optional[float] = None):
    """``eq:bearing``: e = y - h(z_k, l_j), covariance R_vis; with ``huber`` = k the Huber
    kernel on the whitened residual (quadratic up to k sigma, linear beyond: a misread marker
    pulls with a bounded force)."""
    y = np.asarray(y, float).copy()
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(R_vis, float))
    if huber is not None:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber),
                                               noise)

    def err(this, v, H):
        h, Hz, Hl = bearing_single(v.atVector(kz), v.atPoint2(kl))
        if H is not None:
            H[0] = -Hz
            H[1] = -Hl
        return y - h

    return gtsam.CustomFactor(noise, [kz, kl], err)


def birth_factor(kz, kl, z_birth, mean, cov):
    """A landmark's initialisation prior relative to the pose it was initialised from:
    e = R(-theta_k)(l_j - x_k) - m, m = R(-theta_b)(mean - x_b) at the birth estimate z_b,
    covariance R(-theta_b) cov R(-theta_b)^T. It moves with z_k, as the BCD-MHE's birth
    conditional does (G = G_rigid, ``core.anchored_mhe``); a prior on l_j in the map frame
    would claim the drifting pose estimate of that tick as known."""
    z_b = np.asarray(z_birth, float)
    c, s = math.cos(z_b[2]), math.sin(z_b[2])
    Rb = np.array([[c, s], [-s, c]])
    m = Rb @ (np.asarray(mean, float) - z_b[:2])
    noise = gtsam.noiseModel.Gaussian.Covariance(Rb @ np.asarray(cov, float) @ Rb.T)

    def err(this, v, H):
        z, l = v.atVector(kz), v.atPoint2(kl)
        c, s = math.cos(z[2]), math.sin(z[2])
        Rt = np.array([[c, s], [-s, c]])
        d = l - z[:2]
        if H is not None:
            dRt = np.array([[-s, c], [-c, -s]])
            H[0] = np.hstack([-Rt, (dRt @ d)[:, None]])
            H[1] = Rt
        return Rt @ d - m

    return gtsam.CustomFactor(noise, [kz, kl], err)


def add_motion_factors(graph, tick, z_prev, Q_in, wheel: Optional[WheelModel] = None,
                       z0=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Add tick k's motion factors to ``graph``: the prior on z_0 at k = 0, else the inertial
    link and (with ``wheel``) the wheel link from z_{k-1}, whose covariance is taken at
    ``z_prev``, the latest estimate of z_{k-1}. Returns the prediction of z_k (z0, or
    z_prev + u_k)."""
    k = tick.k
    if k == 0:
        z_pred = np.asarray(z0, float).copy()
        graph.add(prior_factor(X(0), z_pred))
        return z_pred
    u = np.asarray(tick.inertial.delta, float)
    graph.add(inertial_factor(X(k - 1), X(k), u, Q_in))
    if wheel is not None:
        W = wheel_matrix(tick)
        graph.add(wheel_factor(X(k - 1), X(k), W, wheel.covariance(z_prev, W), wheel))
    return z_prev + u


def stacked_bearing_factor(kz, lkeys, Y, R_vis):
    """All bearings of one tick: e = [y_j - h(z_k, l_j)]_j (2M,), blockdiag(R_vis, ...): the
    cost of M ``bearing_factor``s, evaluated in one vectorised call."""
    Y = np.asarray(Y, float).copy()
    lkeys = list(lkeys)
    M = len(lkeys)
    noise = gtsam.noiseModel.Gaussian.Covariance(np.kron(np.eye(M), np.asarray(R_vis, float)))

    def err(this, v, H):
        Lm = np.stack([v.atPoint2(kl) for kl in lkeys])
        h, Hz, Hl = bearing_batch(v.atVector(kz), Lm)
        if H is not None:
            H[0] = -Hz.reshape(2 * M, 3)
            for i in range(M):
                B = np.zeros((2 * M, 2))
                B[2 * i:2 * i + 2] = -Hl[i]
                H[i + 1] = B
        return (Y - h).ravel()

    return gtsam.CustomFactor(noise, [kz] + lkeys, err)


# --- landmark triangulation and the iSAM2 gate ------------------------------------------------------
def world_rays(Z, Y):
    """Map-frame unit rays (n,2) of body bearings Y (n,2) seen from poses Z (n,3)."""
    b = Y / np.linalg.norm(Y, axis=1, keepdims=True)
    c, s = np.cos(Z[:, 2]), np.sin(Z[:, 2])
    return np.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1]], axis=1)


def triangulate(Z, Y, R_inv, iters=8):
    """Least-squares landmark from bearings Y (n,2) at poses Z (n,3) held fixed: linear ray
    intersection, then Gauss-Newton on sum ||y - h(z, l)||^2_{R^-1}.

    Returns (l (2,), cov (2,2), chi2, least depth along the rays) or None if degenerate.
    """
    Z, Y = np.asarray(Z, float), np.asarray(Y, float)
    d = world_rays(Z, Y)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1)
    A = n.T @ n
    if np.linalg.cond(A) > 1e8:
        return None
    l = np.linalg.solve(A, np.einsum("ni,nj,nj->i", n, n, Z[:, :2]))
    for _ in range(iters):
        if np.min(np.linalg.norm(l - Z[:, :2], axis=1)) < 1e-6:
            return None
        y, _, Hl = bearing_batch(Z, np.broadcast_to(l, (len(Z), 2)))
        JtJ = np.einsum("nai,ab,nbj->ij", Hl, R_inv, Hl)
        Jte = np.einsum("nai,ab,nb->i", Hl, R_inv, Y - y)
        try:
            dl = np.linalg.solve(JtJ, Jte)
        except np.linalg.LinAlgError:
            return None
        step = np.linalg.norm(dl)
        if step > 1.0:
            dl *= 1.0 / step
        l = l + dl
        if step < 1e-10:
            break
    y, _, Hl = bearing_batch(Z, np.broadcast_to(l, (len(Z), 2)))
    e = Y - y
    JtJ = np.einsum("nai,ab,nbj->ij", Hl, R_inv, Hl)
    try:
        cov = np.linalg.inv(JtJ)
    except np.linalg.LinAlgError:
        return None
    return (l, cov, float(np.einsum("na,ab,nb->", e, R_inv, e)),
            float(np.min(np.einsum("ni,ni->n", d, l - Z[:, :2]))))


@dataclass(frozen=True)
class Gate:
    """When a held-back landmark may enter iSAM2 (all must hold)."""

    min_parallax_deg: float = 5.0
    """Angle between the map-frame rays of its first and latest bearing [deg]."""
    max_sigma: float = 0.1
    """Largest std-dev of the triangulated point, poses fixed: sqrt(max eig cov) [m]."""
    chi2_quantile: float = 0.999
    """Reprojection chi2 (2n - 2 dof, R_vis) below this quantile."""
    min_depth: float = 0.2
    """Triangulated point at least this far in front of every ray [m] ..."""
    max_range_factor: float = 1.5
    """... and no farther than this times the sensor range from the latest pose."""


def parallax_deg(d_first, d_last) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, float(d_first @ d_last)))))


class PeerFailure(RuntimeError):
    """A GTSAM solve failed (IndeterminantLinearSystem and the like), with where."""


# --- iSAM2 (causal) ----------------------------------------------------------------------------------
class _Smoother:
    """One interface over ``gtsam.ISAM2`` (everything kept) and ``IncrementalFixedLagSmoother``
    (poses z_{k-n}..z_k kept; the timestamps are tick indices, so no float rounding decides
    what leaves; landmarks get the current tick's stamp at every update and never leave)."""

    def __init__(self, params, lag_ticks: Optional[int]):
        self.lag_ticks = lag_ticks
        if lag_ticks is None:
            self.isam = gtsam.ISAM2(params)
        else:
            self.isam = gtsam.IncrementalFixedLagSmoother(float(lag_ticks) + 0.5, params)
        self.landmarks = []

    def update(self, k, graph, values, new_landmarks):
        if self.lag_ticks is None:
            self.isam.update(graph, values)
            return
        self.landmarks.extend(new_landmarks)
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        stamps.insert((X(k), float(k)))
        for j in self.landmarks:
            stamps.insert((L(j), float(k)))
        self.isam.update(graph, values, stamps)

    def vector(self, key):
        return np.asarray(self.isam.calculateEstimateVector(key), float)

    def point2(self, key):
        return np.asarray(self.isam.calculateEstimatePoint2(key), float)

    def covariance(self, key):
        return np.asarray(self.isam.marginalCovariance(key), float)


def run_isam2(ticks, cfg, *, use_wheels: bool = False, gate: Gate = Gate(),
              lag_ticks: Optional[int] = None, entry_prior: Optional[Callable] = None,
              entry_frame: str = "pose",
              relinearize_threshold: float = 0.05, relinearize_skip: int = 1,
              cov_every: int = 0, landmark_covariances: bool = False,
              z0=(0.0, 0.0, 0.0)) -> dict:
    """Causal iSAM2 over simulator ticks of scenario ``cfg`` (noise model, robot, sensor range).

    ``lag_ticks`` n: a fixed-lag smoother instead (GTSAM's ``IncrementalFixedLagSmoother``):
    after the update of tick k only z_{k-n}..z_k are variables, older poses are marginalised
    exactly (their dense Gaussian, linearised where they left) and the landmarks are kept for
    ever. With n = the BCD-MHE's horizon N it is the moving horizon estimator with the exact
    arrival cost: the same window, no block-diagonal approximation. A held-back landmark then
    keeps only its rays from poses still in the window.

    ``entry_prior(z, y) -> (mean (2,), cov (2, 2))``: each landmark enters at its first bearing
    y from the predicted pose z with that prior (``core.landmark_init``'s initialisation, as the
    BCD-MHE does) and no gate; None: it is held back until ``gate`` passes. ``entry_frame``
    "pose": the prior is a ``birth_factor`` on (z_k, l_j), relative to the pose that saw it,
    as the BCD-MHE's; "map": a prior on l_j alone (``landmark_prior_factor``), which claims
    that tick's pose estimate as exact (2-3x worse in the corridors: README, "Two more
    GTSAM peers").

    ``cov_every`` n > 0: the marginal covariance of z_k at every tick k with k % n == 0
    (computed after the tick's timer stopped). ``landmark_covariances``: the final marginals
    of the mapped landmarks. Raises ``PeerFailure`` (naming the tick) if an update fails.

    Returns a dict: poses (K,3) causal estimates; tick_s (K,) wall time of each tick (factor
    construction, gate, update, estimate); update_s (K,) the ``update`` alone; landmarks
    {id: (2,)} and smoothed_poses (K,3) after the last update (with a lag: each pose as the
    last update that held it left it); pose_covariances {k: (3,3)}; landmark_covariances
    {id: (2,2)}; n_mapped, n_never_mapped, held_ticks_mean / _max (ticks a landmark waited at
    the gate), rejections (gate counters), gate.
    """
    if entry_frame not in ("pose", "map"):
        raise ValueError(f"entry_frame must be 'pose' or 'map', not {entry_frame!r}")
    if lag_ticks is not None and int(lag_ticks) < 1:
        raise ValueError(f"lag_ticks must be >= 1 (or None), not {lag_ticks!r}")
    R_vis = np.asarray(cfg.R_vis, float)
    R_inv = np.linalg.inv(R_vis)
    Q_in = np.asarray(cfg.Q_in, float)
    wheel = WheelModel(cfg) if use_wheels else None
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = relinearize_skip
    isam = _Smoother(params, lag_ticks)
    chi2_limit = {}

    poses, tick_s, update_s, pose_cov, smoothed = [], [], [], {}, {}
    causal = {}                       # k -> causal estimate of z_k (the gate's cheap checks)
    mapped, held, waited = set(), {}, []
    rejections = {"residual": 0, "sigma": 0, "depth": 0, "range": 0, "degenerate": 0}
    z_prev = None
    for tick in ticks:
        k = tick.k
        t0 = time.perf_counter()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        z_pred = add_motion_factors(graph, tick, z_prev, Q_in, wheel, z0)
        values.insert(X(k), z_pred)
        causal[k] = z_pred
        new, seen_keys, seen_y = [], [], []
        for j, y in zip(tick.bearings.ids.tolist(), tick.bearings.bearings):
            if j in mapped:
                seen_keys.append(L(j))
                seen_y.append(y)
                continue
            if entry_prior is not None:
                mean, cov = entry_prior(z_pred, np.asarray(y, float))
                new.append(j)
                values.insert(L(j), np.asarray(mean, float))
                graph.add(birth_factor(X(k), L(j), z_pred, mean, cov) if entry_frame == "pose"
                          else landmark_prior_factor(L(j), mean, cov))
                seen_keys.append(L(j))
                seen_y.append(y)
                waited.append(0)
                continue
            obs = held.setdefault(j, [])
            obs.append((k, np.asarray(y, float)))
            if lag_ticks is not None:         # only rays from poses still in the window
                obs[:] = [(kk, yy) for kk, yy in obs if kk >= k - lag_ticks]
            if len(obs) < 3:
                continue
            k_first, y_first = obs[0]
            d = world_rays(np.stack([causal[k_first], z_pred]), np.stack([y_first, y]))
            if parallax_deg(d[0], d[1]) < gate.min_parallax_deg:
                continue
            # triangulated from the CURRENT estimates of the poses that saw it
            Zs = np.stack([z_pred if kk == k else isam.vector(X(kk)) for kk, _ in obs])
            tri = triangulate(Zs, np.stack([yy for _, yy in obs]), R_inv)
            if tri is None:
                rejections["degenerate"] += 1
                continue
            l, cov, c2, depth = tri
            dof = 2 * len(obs) - 2
            if dof not in chi2_limit:
                chi2_limit[dof] = _chi2.ppf(gate.chi2_quantile, dof)
            if c2 > chi2_limit[dof]:
                rejections["residual"] += 1
            elif math.sqrt(np.linalg.eigvalsh(cov)[-1]) > gate.max_sigma:
                rejections["sigma"] += 1
            elif depth < gate.min_depth:
                rejections["depth"] += 1
            elif np.linalg.norm(l - z_pred[:2]) > gate.max_range_factor * cfg.bearing_range:
                rejections["range"] += 1
            else:
                new.append(j)
                values.insert(L(j), l)
                for kk, yy in obs:
                    graph.add(bearing_factor(X(kk), L(j), yy, R_vis))
                waited.append(k - k_first)
        if seen_keys:
            graph.add(stacked_bearing_factor(X(k), seen_keys, np.stack(seen_y), R_vis))
        ta = time.perf_counter()
        try:
            isam.update(k, graph, values, new)
            z_prev = isam.vector(X(k))
        except RuntimeError as e:         # IndeterminantLinearSystemException and friends
            raise PeerFailure(f"iSAM2 update at tick {k}: {' '.join(str(e).split())[:300]}") from e
        tb = time.perf_counter()
        for j in new:
            mapped.add(j)
            held.pop(j, None)
        causal[k] = z_prev
        poses.append(z_prev.copy())
        tick_s.append(tb - t0)
        update_s.append(tb - ta)
        if lag_ticks is not None and k >= lag_ticks:     # the oldest pose, leaving next tick
            smoothed[k - lag_ticks] = isam.vector(X(k - lag_ticks))
        if cov_every and k % cov_every == 0:
            pose_cov[k] = isam.covariance(X(k))
    for kk in range(len(poses)):
        if kk not in smoothed:
            smoothed[kk] = isam.vector(X(kk))
    lcov = ({j: isam.covariance(L(j)) for j in sorted(mapped)} if landmark_covariances else {})
    return {
        "poses": np.array(poses), "tick_s": np.array(tick_s), "update_s": np.array(update_s),
        "landmarks": {j: isam.point2(L(j)) for j in sorted(mapped)},
        "smoothed_poses": np.stack([smoothed[kk] for kk in range(len(poses))]),
        "pose_covariances": pose_cov, "landmark_covariances": lcov,
        "n_mapped": len(mapped), "n_never_mapped": len(held),
        "held_ticks_mean": float(np.mean(waited)) if waited else float("nan"),
        "held_ticks_max": int(max(waited)) if waited else 0,
        "rejections": rejections, "gate": asdict(gate),
    }


# --- batch Levenberg-Marquardt (offline bound) ---------------------------------------------------------
def dead_reckoning(ticks, z0=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Inertial dead reckoning: z_0 + cumulative sum of the increments u_k, (K, 3)."""
    z0 = np.asarray(z0, float)
    u = np.array([t.inertial.delta for t in ticks[1:]], float).reshape(-1, 3)
    return np.vstack([z0, z0 + np.cumsum(u, axis=0)])


def observations(ticks) -> dict:
    """{landmark id: [(k, y (2,)), ...]} in tick order."""
    obs = {}
    for t in ticks:
        for j, y in zip(t.bearings.ids.tolist(), t.bearings.bearings):
            obs.setdefault(j, []).append((t.k, np.asarray(y, float)))
    return obs


def chi2_at_infinity(Z, Y, R_inv, iters=10) -> float:
    """Least chi2 of bearings Y (n,2) seen from poses Z (n,3) by a landmark at infinity: one
    map-frame direction phi, h_k = u(phi - theta_k) (Gauss-Newton on phi from the mean ray)."""
    d = world_rays(Z, Y)
    phi = math.atan2(d[:, 1].sum(), d[:, 0].sum())
    for _ in range(iters):
        a = phi - Z[:, 2]
        r = Y - np.stack([np.cos(a), np.sin(a)], 1)
        du = np.stack([-np.sin(a), np.cos(a)], 1)
        phi += np.einsum("na,ab,nb->", du, R_inv, r) / np.einsum("na,ab,nb->", du, R_inv, du)
    a = phi - Z[:, 2]
    r = Y - np.stack([np.cos(a), np.sin(a)], 1)
    return float(np.einsum("na,ab,nb->", r, R_inv, r))


def observable_landmarks(ticks, Z0, R_vis, max_sigma=0.5, min_rays=3, min_depth_chi2=9.0):
    """(kept, dropped) landmark ids. Kept if the triangulation from ALL its bearings, seen from
    the pose guess Z0 (never the truth), has sqrt(max eig cov) <= max_sigma [m], lies in front
    of its rays, and explains the bearings better than the best point at infinity by at least
    ``min_depth_chi2`` (a likelihood-ratio test of a finite depth; 9 = 3 sigma). The others
    are practically unobservable (e.g. seen only while the robot creeps off at the start: 2 deg
    of parallax against 1.8 deg of noise per ray): their cost falls towards infinity along the
    ray and LM walks them off without converging (measured: 100 iterations on 3 s runs,
    landmarks 10 km out; 5 iterations once they are left out)."""
    R_inv = np.linalg.inv(np.asarray(R_vis, float))
    keep = set()
    obs = observations(ticks)
    for j, o in obs.items():
        if len(o) < min_rays:
            continue
        Zs, Ys = Z0[[k for k, _ in o]], np.stack([y for _, y in o])
        tri = triangulate(Zs, Ys, R_inv)
        if tri is not None and tri[3] > 0.05 and \
                math.sqrt(np.linalg.eigvalsh(tri[1])[-1]) <= max_sigma and \
                chi2_at_infinity(Zs, Ys, R_inv) - tri[2] >= min_depth_chi2:
            keep.add(j)
    return keep, set(obs) - keep


def build_graph(ticks, cfg, *, use_wheels=False, init_poses=None, keep=None, z0=(0.0, 0.0, 0.0)):
    """The factor graph of a whole run (bearings of landmarks in ``keep`` only, all if None),
    the observations it holds and the pose guess (inertial dead reckoning unless given)."""
    R_vis = np.asarray(cfg.R_vis, float)
    wheel = WheelModel(cfg) if use_wheels else None
    Z0 = dead_reckoning(ticks, z0) if init_poses is None else np.asarray(init_poses, float)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(prior_factor(X(0), z0))
    obs = {}
    for t in ticks:
        k = t.k
        if k > 0:
            graph.add(inertial_factor(X(k - 1), X(k), t.inertial.delta, cfg.Q_in))
            if use_wheels:
                W = wheel_matrix(t)
                graph.add(wheel_factor(X(k - 1), X(k), W, wheel.covariance(Z0[k - 1], W), wheel))
        lk, ly = [], []
        for j, y in zip(t.bearings.ids.tolist(), t.bearings.bearings):
            if keep is not None and j not in keep:
                continue
            lk.append(L(j))
            ly.append(y)
            obs.setdefault(j, []).append((k, np.asarray(y, float)))
        if lk:
            graph.add(stacked_bearing_factor(X(k), lk, np.stack(ly), R_vis))
    return graph, obs, Z0


def initial_landmarks(obs, Z0, cfg) -> dict:
    """Every landmark triangulated from poses Z0 (fallback: its first ray at 0.95 x range)."""
    R_inv = np.linalg.inv(np.asarray(cfg.R_vis, float))
    out = {}
    for j, o in obs.items():
        ks = [k for k, _ in o]
        Ys = np.stack([y for _, y in o])
        tri = triangulate(Z0[ks], Ys, R_inv) if len(o) >= 2 else None
        if tri is not None and tri[3] > 0.05 and \
                np.linalg.norm(tri[0] - Z0[ks[-1], :2]) < 3.0 * cfg.bearing_range:
            out[j] = tri[0]
        else:
            out[j] = Z0[ks[0], :2] + 0.95 * cfg.bearing_range * world_rays(Z0[ks[:1]], Ys[:1])[0]
    return out


def run_batch_lm(ticks, cfg, *, use_wheels: bool = False, init_poses=None, keep="observable",
                 max_sigma: float = 0.5, max_iterations: int = 100,
                 landmark_covariances: bool = False, z0=(0.0, 0.0, 0.0)) -> dict:
    """Levenberg-Marquardt over the whole run, to convergence (relative and absolute error
    decrease 1e-12).

    ``init_poses`` (K,3): the start (default inertial dead reckoning; landmarks triangulated
    from it). ``keep``: landmark ids, None (all) or "observable" (``observable_landmarks``).
    Raises ``PeerFailure`` if the solve fails. Returns a dict: poses (K,3), landmarks
    {id: (2,)}, landmark_covariances {id: (2,2)} (if asked and the information at the optimum
    is not singular; else marginals_error says why), total_s (the solve, without the
    marginals), iterations, converged (stopped before max_iterations), initial_error,
    final_error, dropped (ids left out).
    """
    ticks = list(ticks)
    t0 = time.perf_counter()
    Zi = dead_reckoning(ticks, z0) if init_poses is None else np.asarray(init_poses, float)
    dropped = set()
    if isinstance(keep, str):
        keep, dropped = observable_landmarks(ticks, Zi, cfg.R_vis, max_sigma)
    graph, obs, Z0 = build_graph(ticks, cfg, use_wheels=use_wheels, init_poses=Zi, keep=keep,
                                 z0=z0)
    values = gtsam.Values()
    for k in range(len(ticks)):
        values.insert(X(k), Z0[k])
    for j, l in initial_landmarks(obs, Z0, cfg).items():
        values.insert(L(j), l)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    params.setErrorTol(0.0)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    try:
        res = opt.optimize()
    except RuntimeError as e:             # IndeterminantLinearSystemException and friends
        raise PeerFailure(f"batch LM: {' '.join(str(e).split())[:300]}") from e
    total_s = time.perf_counter() - t0
    lcov, marginals_error = {}, None
    if landmark_covariances and obs:
        # undamped: a landmark barely observed (short runs) makes the information singular
        # even where LM converged; then there are no covariances, but the solve stands
        try:
            marg = gtsam.Marginals(graph, res)
            lcov = {j: np.asarray(marg.marginalCovariance(L(j)), float) for j in sorted(obs)}
        except RuntimeError as e:
            marginals_error = " ".join(str(e).split())[:200]
    return {"poses": np.stack([res.atVector(X(k)) for k in range(len(ticks))]),
            "landmarks": {j: np.asarray(res.atPoint2(L(j)), float) for j in sorted(obs)},
            "landmark_covariances": lcov, "marginals_error": marginals_error,
            "total_s": total_s, "iterations": int(opt.iterations()),
            "converged": int(opt.iterations()) < max_iterations,
            "initial_error": float(graph.error(values)), "final_error": float(graph.error(res)),
            "dropped": sorted(dropped)}


__all__ = ["Gate", "PRIOR_SIGMA", "PeerFailure", "WHEEL_COV_FLOOR", "WheelModel",
           "add_motion_factors", "bearing_batch", "bearing_factor", "bearing_single",
           "build_graph", "chi2_at_infinity", "dead_reckoning", "inertial_factor",
           "initial_landmarks", "observable_landmarks", "observations", "prior_factor",
           "run_batch_lm", "run_isam2", "stacked_bearing_factor", "triangulate", "wheel_factor",
           "wheel_matrix", "world_rays"]


# --- iSAM2 on a recorded bag without inertial increments (MRCLAM) ----------------------------------
def landmark_prior_factor(kl, mean, cov):
    """e = l_j - mean, covariance cov: a landmark's initialisation prior, counted once."""
    mean = np.asarray(mean, float).copy()
    eye = np.eye(2)

    def err(this, v, H):
        if H is not None:
            H[0] = eye
        return v.atPoint2(kl) - mean

    return gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float)),
                              [kl], err)


def run_isam2_wheels(stamps, W, frames, settings, ranges=None, *,
                     relinearize_threshold: float = 0.1, relinearize_skip: int = 10,
                     wheel_cov_floor: float = BAG_WHEEL_COV_FLOOR,
                     huber: Optional[float] = BAG_HUBER, cov_every: int = 0,
                     progress: Optional[Callable[[int, float], None]] = None) -> dict:
    """Causal iSAM2 on the measurements of an imported bag with no inertial stream.

    stamps (K+1,) ticks; W (K, m, 2) the wheel samples of each period (gaps held, as the
    estimator's input holds them); frames {stamp: (ids, bearings)}; ranges {stamp: (M,) or
    None}. Factors: the prior on z_0 (``settings.initial_pose``), one wheel factor per tick
    (``eq:odo_meas`` with G Q_odo G^T plus ``wheel_cov_floor`` I, as the estimator's wheel
    link), every bearing with R_vis, and each landmark entering at its first sighting with
    exactly the estimator's initialisation prior (``core.landmark_init.initialise_landmarks``:
    the measured range when ``landmark_init_range_sigma`` > 0), relative to the pose that saw
    it (``birth_factor``), so no parallax gate is needed and both see the same information. The bearing gates of the estimator (field of view, then
    ``bearing_offset``) are applied alike. ``huber``: each bearing its own factor with that
    Huber kernel (None: the plain Gaussian bearings, one stacked factor per tick).
    ``relinearize_threshold`` / ``relinearize_skip``: GTSAM's own ``ISAM2Params`` defaults
    (0.1, 10); with the suite's 0.05 / 1 (``run_isam2``) robots 4 and 5 of MRCLAM slowed to
    about a tick a minute after 7,000-8,000 ticks and never finished.
    ``progress(k, seconds of tick k)`` is called after each tick. ``cov_every`` n > 0: the
    marginal covariance of z_k right after the update at k, for k % n == 0 (outside tick_s).
    Returns poses (K+1, 3) causal, tick_s (K+1,), landmarks {id: (2,)} after the last update,
    pose_cov {k: (3, 3)}, failed (None or the reason, with the tick) — on a failure the poses
    stop there."""
    from ..core.landmark_init import initialise_landmarks
    cfg = settings
    wheel = WheelModel(cfg)
    R_vis = np.asarray(cfg.R_vis, float)
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(relinearize_threshold)
    params.relinearizeSkip = relinearize_skip
    isam = gtsam.ISAM2(params)
    fov = float(settings.bearing_max_angle)
    poses, tick_s, mapped, failed, pose_cov = [], [], set(), None, {}
    z_prev = None
    for k, t in enumerate(stamps):
        t0 = time.perf_counter()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            z_pred = np.asarray(settings.initial_pose, float).copy()
            graph.add(prior_factor(X(0), z_pred))
        else:
            Wk = np.asarray(W[k - 1], float)
            z_pred, _ = wheel.f_and_jac(z_prev, Wk)
            graph.add(wheel_factor(X(k - 1), X(k), Wk,
                                   wheel.covariance(z_prev, Wk, wheel_cov_floor), wheel))
        values.insert(X(k), z_pred)
        ids, Y = frames.get(t, (np.zeros(0, np.int64), np.zeros((0, 2))))
        R = None if ranges is None else ranges.get(t)
        keep = np.abs(np.arctan2(Y[:, 1], Y[:, 0])) <= fov if len(ids) else np.zeros(0, bool)
        Y = rotate_bearings(Y, float(settings.bearing_offset))
        seen_keys, seen_y = [], []
        for i in np.flatnonzero(keep):
            j, y = int(ids[i]), Y[i]
            if j not in mapped:
                r = None if R is None else R[i:i + 1]
                lm, Pm = initialise_landmarks(settings, z_pred, y[None], r)
                values.insert(L(j), lm[0])
                graph.add(birth_factor(X(k), L(j), z_pred, lm[0], Pm[0]))
                mapped.add(j)
            seen_keys.append(L(j))
            seen_y.append(y)
        if seen_keys and huber is None:
            graph.add(stacked_bearing_factor(X(k), seen_keys, np.stack(seen_y), R_vis))
        for kl, y in zip(seen_keys if huber is not None else (), seen_y):
            graph.add(bearing_factor(X(k), kl, y, R_vis, huber))
        try:
            isam.update(graph, values)
            z_prev = np.asarray(isam.calculateEstimateVector(X(k)), float)
        except RuntimeError as e:         # IndeterminantLinearSystemException and friends
            failed = f"iSAM2 update at tick {k}: {' '.join(str(e).split())[:200]}"
            break
        poses.append(z_prev.copy())
        tick_s.append(time.perf_counter() - t0)
        if cov_every and k % cov_every == 0:
            pose_cov[k] = np.asarray(isam.marginalCovariance(X(k)), float)
        if progress is not None:
            progress(k, tick_s[-1])
    est = isam.calculateEstimate() if failed is None else None
    landmarks = {j: np.asarray(est.atPoint2(L(j)), float) for j in sorted(mapped)} \
        if est is not None else {}
    return {"poses": np.array(poses), "tick_s": np.array(tick_s), "landmarks": landmarks,
            "pose_cov": pose_cov, "failed": failed}
