"""Peers to measure the BCD-MHE against, on exactly the same measurements.

* ``JointEkfSlam`` — the classic causal baseline: one EKF over the pose and every landmark
  with the full covariance (the correlations the BCD-MHE drops), predicted with the inertial
  increments (the more accurate motion input: Q_in vs the wheels' G Q_odo G^T), corrected with
  every bearing, landmarks initialised exactly as the BCD-MHE initialises them.
* ``full_information_smoother`` — the batch problem (P_k,ba) over the WHOLE run (N = k, the
  full-information estimator), solved to convergence with scipy's sparse least squares. It uses
  future data, so it is a lower bound for any causal estimator, not a competitor.

Jacobians are CasADi's (``Models.h_jac_batch``). The BCD-MHE runs through ``eval.feed``.
This module never imports rclpy.

    python -m bcmhe_ros.eval.peers [--scenario circle] [--seeds 5]
    python -m bcmhe_ros.eval.peers --scaling 100 300 1000      # time per tick as the map grows
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from sim_ros import Simulator, load_scenario

from ..core.angles import wrap_angle
from ..core.landmark_init import initialise_from_bearings
from ..core.models import Models
from ..core.settings import EstimatorSettings
from .evaluation import settings_for_scenario
from .feed import feed_ticks


class JointEkfSlam:
    """Full-covariance EKF-SLAM over x = (z, l_1, ..., l_n); landmarks appended on first sight."""

    def __init__(self, settings: EstimatorSettings):
        self.s = settings
        self.models = Models(settings.robot, settings.dt_odo, settings.m, settings.compile_functions)
        self.x = np.asarray(settings.initial_pose, float).copy()
        self.P = np.diag(settings.initial_pose_variance)
        self.index = {}

    def _add(self, ids, Y):
        new = [n for n, j in enumerate(ids) if int(j) not in self.index]
        if not new:
            return
        lm, Pl = initialise_from_bearings(self.x[:3], Y[new], self.s.landmark_init_depth,
                                          self.s.landmark_init_sigma_along,
                                          self.s.landmark_init_sigma_across)
        n0 = self.x.size
        self.x = np.concatenate([self.x, lm.ravel()])
        P = np.zeros((self.x.size, self.x.size))
        P[:n0, :n0] = self.P
        for a, n in enumerate(new):
            self.index[int(ids[n])] = n0 + 2 * a
            P[n0 + 2 * a:n0 + 2 * a + 2, n0 + 2 * a:n0 + 2 * a + 2] = Pl[a]
        self.P = P

    def start(self, ids, bearings):
        self._correct(np.asarray(ids), np.asarray(bearings, float))

    def step(self, inertial, ids, bearings):
        self.x[:3] += np.asarray(inertial, float)             # z_{k+1} = z_k + u_k + d_k
        self.P[:3, :3] += self.s.Q_in
        self._correct(np.asarray(ids), np.asarray(bearings, float))

    def _correct(self, ids, Y):
        self._add(ids, Y)
        if ids.size == 0:
            return
        cols = np.array([self.index[int(j)] for j in ids])
        L = np.stack([self.x[c:c + 2] for c in cols])
        h, Hz, Hl = self.models.h_jac_batch(self.x[:3], L)
        M = ids.size
        H = np.zeros((2 * M, self.x.size))
        H[:, :3] = Hz.reshape(2 * M, 3)
        for a, c in enumerate(cols):
            H[2 * a:2 * a + 2, c:c + 2] = Hl[a]
        R = np.kron(np.eye(M), self.s.R_vis)
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ (Y - h).ravel()
        IKH = np.eye(self.x.size) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T

    @property
    def pose(self):
        return self.x[:3].copy()

    def landmarks(self):
        return {j: self.x[c:c + 2].copy() for j, c in self.index.items()}


def run_joint_ekf(ticks, settings: EstimatorSettings):
    """Run JointEkfSlam over simulator ticks; returns it, the poses (K, 3) and per-tick seconds."""
    ekf = JointEkfSlam(settings)
    poses, times = [], []
    for t in ticks:
        t0 = time.perf_counter()
        if t.k == 0:
            ekf.start(t.bearings.ids, t.bearings.bearings)
        else:
            ekf.step(t.inertial.delta, t.bearings.ids, t.bearings.bearings)
        times.append(time.perf_counter() - t0)
        poses.append(ekf.pose)
    return ekf, np.array(poses), np.array(times)


def full_information_smoother(ticks, settings: EstimatorSettings, init_poses=None):
    """Batch least squares over every pose and landmark of a run (P_k,ba with N = k).

    Returns poses (K, 3) and {id: (2,)}. Started from inertial dead reckoning and each
    landmark's first-bearing initialisation; pose 0 held at z_0 by a stiff prior.
    """
    s = settings
    models = Models(s.robot, s.dt_odo, s.m, s.compile_functions)
    K = len(ticks)
    u = np.array([t.inertial.delta for t in ticks[1:]])
    obs_k = np.concatenate([np.full(t.bearings.ids.size, t.k) for t in ticks]).astype(int)
    obs_id = np.concatenate([t.bearings.ids for t in ticks]).astype(int)
    obs_y = np.concatenate([t.bearings.bearings for t in ticks])
    ids = np.unique(obs_id)
    col = {int(j): i for i, j in enumerate(ids)}
    obs_j = np.array([col[int(j)] for j in obs_id])
    J = ids.size
    Z0 = np.vstack([np.asarray(s.initial_pose, float), np.asarray(s.initial_pose, float) + np.cumsum(u, 0)]) \
        if init_poses is None else np.asarray(init_poses, float)
    L0 = np.zeros((J, 2))
    for j in range(J):
        i = np.flatnonzero(obs_j == j)[0]
        L0[j] = initialise_from_bearings(Z0[obs_k[i]], obs_y[i:i + 1], s.landmark_init_depth,
                                         s.landmark_init_sigma_along, s.landmark_init_sigma_across)[0][0]
    sR = np.linalg.cholesky(np.linalg.inv(s.R_vis)).T
    sQ = np.linalg.cholesky(np.linalg.inv(s.Q_in)).T
    s0 = np.linalg.cholesky(np.linalg.inv(np.diag(s.initial_pose_variance))).T
    nz = 3 * K
    z_init = np.asarray(s.initial_pose, float)

    def unpack(x):
        return x[:nz].reshape(K, 3), x[nz:].reshape(J, 2)

    def residuals(x):
        Z, L = unpack(x)
        y, _, _ = models.h_jac_batch(Z[obs_k], L[obs_j])
        return np.concatenate([s0 @ (Z[0] - z_init), ((Z[1:] - Z[:-1] - u) @ sQ.T).ravel(),
                               ((obs_y - y) @ sR.T).ravel()])

    def jacobian(x):
        Z, L = unpack(x)
        _, Hz, Hl = models.h_jac_batch(Z[obs_k], L[obs_j])
        rows, cols, vals = [], [], []

        def block(r0, c0, B):                       # B: (n, a, b) blocks at rows r0+a*i, cols c0
            n, a, b = B.shape
            rr = (r0[:, None, None] + np.arange(a)[None, :, None]).repeat(b, 2)
            cc = (c0[:, None, None] + np.arange(b)[None, None, :]).repeat(a, 1)
            rows.append(rr.ravel()), cols.append(cc.ravel()), vals.append(B.ravel())

        block(np.array([0]), np.array([0]), s0[None])
        r = 3 + 3 * np.arange(K - 1)
        block(r, 3 * np.arange(1, K), np.broadcast_to(sQ, (K - 1, 3, 3)))
        block(r, 3 * np.arange(K - 1), np.broadcast_to(-sQ, (K - 1, 3, 3)))
        rb = 3 * K + 2 * np.arange(obs_k.size)
        block(rb, 3 * obs_k, -np.einsum("ab,nbc->nac", sR, Hz))
        block(rb, nz + 2 * obs_j, -np.einsum("ab,nbc->nac", sR, Hl))
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(3 * K + 2 * obs_k.size, nz + 2 * J))

    sol = least_squares(residuals, np.concatenate([Z0.ravel(), L0.ravel()]), jac=jacobian,
                        method="trf", x_scale="jac", tr_solver="lsmr", max_nfev=100)
    Z, L = unpack(sol.x)
    return Z, {int(j): L[i] for i, j in enumerate(ids)}


def score(poses, landmarks, ticks, truth_landmarks, tail=0.1):
    truth = np.array([t.truth.pose for t in ticks])
    pe = np.linalg.norm(poses[:, :2] - truth[:, :2], axis=1)
    he = np.abs(wrap_angle(poses[:, 2] - truth[:, 2]))
    n = max(1, int(round(tail * len(ticks))))
    le = np.mean([np.linalg.norm(landmarks[j] - truth_landmarks[j]) for j in landmarks])
    return {"final_position_error_m": float(pe[-n:].mean()), "mean_position_error_m": float(pe.mean()),
            "final_heading_error_rad": float(he[-n:].mean()), "final_landmark_error_m": float(le)}


def compare(scenario: str, seed: int):
    """{method: (scores, seconds)} for BCD-MHE (both profiles), joint EKF-SLAM and the smoother."""
    cfg = load_scenario(scenario)
    sim = Simulator(cfg, seed=seed)
    ticks = sim.run()
    truth = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    out = {}
    for name in ("paper", "consistent"):
        poses, dt = [], 0.0
        for _, e in feed_ticks(ticks, settings_for_scenario(cfg, name)):
            poses.append(e.pose)
            dt += e.timing["total"]
        out[f"BCD-MHE ({name})"] = (score(np.array(poses), dict(zip(e.landmark_ids.tolist(), e.landmarks)),
                                          ticks, truth), dt)
    settings = settings_for_scenario(cfg)
    ekf, poses, times = run_joint_ekf(ticks, settings)
    out["joint EKF-SLAM (full covariance)"] = (score(poses, ekf.landmarks(), ticks, truth), times.sum())
    t0 = time.perf_counter()
    Z, L = full_information_smoother(ticks, settings)
    out["full-information smoother (offline bound)"] = (score(Z, L, ticks, truth), time.perf_counter() - t0)
    return out, len(ticks)


def scaling(counts, duration: float = 10.0, seed: int = 0):
    """Per-tick wall time [ms] (median) of BCD-MHE and joint EKF-SLAM on denser circle maps."""
    rows = []
    for J in counts:
        cfg = load_scenario("circle", overrides={"duration": duration, "landmarks.count": int(J)})
        ticks = Simulator(cfg, seed=seed).run()
        seen = np.mean([t.bearings.ids.size for t in ticks])
        lat = {}
        for workers in (1, 2):
            times = [e.timing["total"] for _, e in
                     feed_ticks(ticks, settings_for_scenario(cfg, workers=workers))]
            lat[workers] = np.median(times[1:]) * 1e3
        ekf, _, times = run_joint_ekf(ticks, settings_for_scenario(cfg))
        rows.append((int(J), seen, len(ekf.index), lat[1], lat[2], np.median(times[1:]) * 1e3))
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(prog="peers", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", nargs="+", default=["circle", "straight", "snake"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--scaling", type=int, nargs="*", default=None, metavar="J",
                        help="instead: per-tick time on circle maps of J landmarks (10 s runs)")
    args = parser.parse_args(argv)
    if args.scaling:
        print("| landmarks J | seen per tick | in the map at the end | BCD-MHE 1 worker [ms] | "
              "BCD-MHE 2 workers [ms] | joint EKF-SLAM [ms] |")
        print("|---|---|---|---|---|---|")
        for J, seen, known, a, b, e in scaling(args.scaling):
            print(f"| {J} | {seen:.0f} | {known} | {a:.2f} | {b:.2f} | {e:.2f} |")
        print("\nmedian wall time per tick over a 10 s circle run, seed 0")
        return 0
    print("| scenario | method | final pos [m] | mean pos [m] | final heading [rad] | "
          "final landmark [m] | wall time per tick [ms] |")
    print("|---|---|---|---|---|---|---|")
    for scenario in args.scenario:
        acc = {}
        for seed in range(args.seeds):
            res, n_ticks = compare(scenario, seed)
            for method, (sc, dt) in res.items():
                acc.setdefault(method, []).append((sc, dt / n_ticks))
        for method, rows in acc.items():
            m = {k: np.mean([r[0][k] for r in rows]) for k in rows[0][0]}
            print(f"| {scenario} | {method} | {m['final_position_error_m']:.3f} | {m['mean_position_error_m']:.3f} | "
                  f"{m['final_heading_error_rad']:.4f} | {m['final_landmark_error_m']:.3f} | "
                  f"{np.mean([r[1] for r in rows]) * 1e3:.2f} |")
    print(f"\nmeans over seeds 0..{args.seeds - 1}; the smoother's time is its whole batch solve per tick")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
