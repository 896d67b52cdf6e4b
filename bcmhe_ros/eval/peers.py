"""Peers to measure the BCD-MHE against, on exactly the same measurements.

* ``JointEkfSlam`` — the classic causal baseline: one EKF over the pose and every landmark
  with the full covariance (the correlations the BCD-MHE drops), predicted with the inertial
  increments (the more accurate motion input: Q_in vs the wheels' G Q_odo G^T), corrected with
  every bearing, landmarks initialised exactly as the BCD-MHE initialises them.
* ``full_information_smoother`` — the batch problem (P_k,ba) over the WHOLE run (N = k, the
  full-information estimator), solved to convergence by GTSAM's Levenberg-Marquardt
  (``eval.gtsam_peers``). It uses future data, so it is a lower bound for any causal
  estimator, not a competitor.

The EKF's Jacobians are CasADi's (``Models.h_jac_batch``); the BCD-MHE runs through
``eval.feed``. This module never imports rclpy.

    python -m bcmhe_ros.eval.peers [--scenario circle] [--seeds 5]
    python -m bcmhe_ros.eval.peers --scaling 100 300 1000      # time per tick as the map grows
    python -m bcmhe_ros.eval.peers --suite [--seeds 4] [--out runs/suite]   # eval.suite: the
        hard scenario suite against GTSAM iSAM2 / batch LM and dead reckoning
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from sim_ros import Simulator, load_scenario

from ..core.angles import wrap_angle
from ..core.landmark_init import initialise_from_bearings
from ..core.models import Models
from ..core.settings import EstimatorSettings
from .evaluation import settings_for_scenario
from .feed import feed_ticks
from .gtsam_peers import run_batch_lm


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


def full_information_smoother(ticks, cfg, *, use_wheels: bool = False, init_poses=None,
                              keep="observable"):
    """The batch problem (P_k,ba with N = k) over every pose and landmark of a run, solved to
    convergence by GTSAM's Levenberg-Marquardt (``gtsam_peers.run_batch_lm``: prior on z_0,
    inertial links, bearings; wheel factors if ``use_wheels``).

    ``cfg`` is the scenario (noise model, robot, sensor range). Started from inertial dead
    reckoning (or ``init_poses``) and triangulated landmarks; landmarks that are practically
    unobservable (judged from that start) are left out unless ``keep`` names the landmarks.
    Returns poses (K, 3) and {id: (2,)}; raises ``gtsam_peers.PeerFailure`` if the solve fails.
    """
    r = run_batch_lm(ticks, cfg, use_wheels=use_wheels, init_poses=init_poses, keep=keep)
    return r["poses"], r["landmarks"]


def score(poses, landmarks, ticks, truth_landmarks, tail=0.1):
    truth = np.array([t.truth.pose for t in ticks])
    pe = np.linalg.norm(poses[:, :2] - truth[:, :2], axis=1)
    he = np.abs(wrap_angle(poses[:, 2] - truth[:, 2]))
    n = max(1, int(round(tail * len(ticks))))
    le = np.mean([np.linalg.norm(landmarks[j] - truth_landmarks[j]) for j in landmarks])
    return {"final_position_error_m": float(pe[-n:].mean()), "mean_position_error_m": float(pe.mean()),
            "final_heading_error_rad": float(he[-n:].mean()), "final_landmark_error_m": float(le)}


def compare(scenario: str, seed: int):
    """{method: (scores, seconds)} for BCD-MHE (three profiles), joint EKF-SLAM and the smoother."""
    cfg = load_scenario(scenario)
    sim = Simulator(cfg, seed=seed)
    ticks = sim.run()
    truth = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    out = {}
    for name in ("anchored", "paper", "consistent"):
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
    Z, L = full_information_smoother(ticks, cfg)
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
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--suite" in argv:                   # the suite study has its own options (eval.suite)
        from .suite import main as suite_main
        return suite_main([a for a in argv if a != "--suite"], prog="peers --suite")
    parser = argparse.ArgumentParser(prog="peers", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", nargs="+", default=["circle", "straight", "snake"])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--scaling", type=int, nargs="*", default=None, metavar="J",
                        help="instead: per-tick time on circle maps of J landmarks (10 s runs)")
    parser.add_argument("--suite", action="store_true",
                        help="instead: the scenario-suite study (python -m bcmhe_ros.eval.suite "
                             "--help for its options)")
    args = parser.parse_args(argv)
    for scenario in args.scenario:
        try:
            load_scenario(scenario)
        except (OSError, ValueError) as e:
            parser.exit(2, f"peers: --scenario {scenario}: {' '.join(str(e).split())}\n")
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
