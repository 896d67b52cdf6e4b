"""The hard scenario suite: our estimator against GTSAM and dead reckoning, over many seeds.

    python -m bcmhe_ros.eval.peers --suite [--scenarios NAME ...] [--seeds 4] [--first-seed 0]
           [--methods ...] [--profiles ...] [--duration S] [--jobs N] [--cov-every 5]
           [--out runs/suite]
    (the same as python -m bcmhe_ros.eval.suite ...)

Scenarios (``--scenarios``, default ``suite``): the suite's ``config/suite/<name>.yaml``
(circle3, corridor_straight, corridor_snake, sparse, dense, double_noise; ``suite`` = all six)
and the paper's ``config/<name>.yaml`` (circle, straight, snake; ``paper`` = the three). Each
layout is fixed by its ``landmarks.seed``; seed i draws the measurement noise. The seeds are
``--first-seed`` .. ``--first-seed + --seeds - 1`` (default 0..3): a run of seed i is the same
whichever study it is part of, so a study can be extended without rerunning it.

Methods (``--methods``, default all but the ``*_init`` and fixed-lag peers), on exactly the
same measurements of each (scenario, seed):

* ``dr_inertial`` — inertial dead reckoning, z_0 + sum of the increments u_k;
* ``dr_wheels`` — wheel dead reckoning through f_dis (``Models.f_dis_np``);
* ``isam2`` / ``isam2_wheels`` — GTSAM iSAM2, causal: the estimate of z_k right after the
  update of tick k (``gtsam_peers.run_isam2``), inertial factors only / plus wheel factors;
  its marginal covariance of z_k every ``--cov-every`` ticks gives its NEES;
* ``isam2_wheels_init`` — iSAM2+wheels with no gate: each landmark enters at its first
  bearing with our estimator's initialisation prior (``core.landmark_init``), relative to
  the pose that saw it (``gtsam_peers.birth_factor``), as the BCD-MHE sees it — the
  full-information causal estimator on exactly our information;
* ``fls_wheels`` / ``fls_wheels_init`` — GTSAM's ``IncrementalFixedLagSmoother`` over our
  window (poses z_{k-N}..z_k, N our ``horizon``; older poses marginalised exactly, landmarks
  kept), with the gate / with our initialisation: a moving horizon estimator with the exact
  arrival cost, linearised where each pose left the window;
* ``lm`` / ``lm_wheels`` — GTSAM batch Levenberg-Marquardt over the whole run (offline bound,
  ``gtsam_peers.run_batch_lm``), without / with wheel factors;
* ``bcmhe`` — our estimator (``eval.feed.feed_ticks``) once per ``--profiles`` name
  (``core.settings.PROFILES``; default: the package's default profile and ``paper``), with
  the settings of ``eval.evaluation.settings_for_scenario``.

Every (scenario, seed, method) is one run, in a process pool (``--jobs``, default the number of
CPUs; ``--jobs 1`` runs in this process), each run single-threaded. A run that raises (GTSAM's
IndeterminantLinearSystem included) is recorded as failed with its error and the study goes
on. The numbers do not depend on ``--jobs`` (only the timings do). Under ``--out``:

* ``runs.jsonl`` — one line per run: position RMSE, heading RMSE (wrapped), final position
  error, mean error of the landmarks mapped at the end, pose NEES mean per quarter of the run
  and landmark NEES (where the method has covariances), per-tick p50/p99 wall time, failure;
* ``summary.json`` and ``summary.md`` — per scenario x method: position RMSE mean / median /
  worst over seeds, heading RMSE mean, landmark error mean, NEES, timings, failures; per
  scenario the ratios of our default profile's mean position RMSE to inertial dead reckoning's,
  iSAM2's and iSAM2+wheels'; and, when ``dr_inertial`` ran, every method paired with it seed
  by seed (``vs_dr``: the seeds where its position RMSE is above dead reckoning's, the worst
  ratio and its seed).

Files are written under temporary names and renamed at the end (``runs.jsonl.partial`` grows
as runs finish). Bad arguments print one line and exit with status 2. This module never
imports rclpy.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import multiprocessing
import os
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from tqdm import tqdm

from sim_ros import Simulator, load_scenario
from sim_ros.scenario import config_file, scenario_path

from ..core import settings as settings_module
from ..core.angles import wrap_angle
from ..core.landmark_init import initialise_landmarks
from ..core.models import Models
from ..core.settings import PROFILES, EstimatorSettings, profile
from . import gtsam_peers
from .evaluation import settings_for_scenario
from .feed import feed_ticks

SUITE = ("circle3", "corridor_straight", "corridor_snake", "sparse", "dense", "double_noise")
"""The suite's scenarios, ``config/suite/<name>.yaml``."""
PAPER = ("circle", "straight", "snake")
"""The paper's scenarios, ``config/<name>.yaml``."""
GROUPS = {"suite": SUITE, "paper": PAPER}
Z0 = (0.0, 0.0, 0.0)
"""The known initial pose: the map frame (every scenario starts at the origin)."""
DEFAULT_COV_EVERY = 5
TIMING_KEYS = frozenset({"p50_ms", "p99_ms", "max_ms", "total_s", "wall_s", "update_p50_ms",
                         "p50_ms_mean", "p99_ms_mean", "total_s_mean"})
"""Fields of runs.jsonl and summary.json that are wall times: the only numbers that may differ
between two studies of the same arguments (``--jobs`` included)."""
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                    "NUMEXPR_NUM_THREADS")


# --- scenarios -------------------------------------------------------------------------------------
def suite_file(name: str) -> Path:
    """``config/suite/<name>.yaml``: the installed share directory first, then this repository."""
    return config_file(Path("suite") / f"{name}.yaml")


def resolve_scenario(name: str) -> Path:
    """A suite name, a paper name or a scenario YAML path -> its file (FileNotFoundError)."""
    if name in SUITE:
        path = suite_file(name)
        if not path.is_file():
            raise FileNotFoundError(f"suite scenario {name!r}: {path} not found")
        return path
    if name in PAPER or name.endswith((".yaml", ".yml")):
        return scenario_path(name)
    raise FileNotFoundError(f"unknown scenario {name!r} (suite: {', '.join(SUITE)}; paper: "
                            f"{', '.join(PAPER)}; groups: {', '.join(GROUPS)}; or a .yaml path)")


def default_profile() -> str:
    """The package's default profile: ``core.settings.DEFAULT_PROFILE`` if it defines one, else
    the profile whose settings are the ``EstimatorSettings()`` defaults."""
    name = getattr(settings_module, "DEFAULT_PROFILE", None)
    if name in PROFILES:
        return name
    base = EstimatorSettings()
    for name in PROFILES:
        if profile(name) == base:
            return name
    return next(iter(PROFILES))


def default_profiles() -> list:
    return list(dict.fromkeys([default_profile()] + (["paper"] if "paper" in PROFILES else [])))


# --- methods -----------------------------------------------------------------------------------------
@dataclass
class Estimate:
    """What a method produced on one run."""

    poses: np.ndarray                                          # (K, 3), theta unwrapped
    landmarks: dict = field(default_factory=dict)              # id -> (2,), mapped at the end
    pose_covariances: dict = field(default_factory=dict)       # k -> (3, 3)
    landmark_covariances: dict = field(default_factory=dict)   # id -> (2, 2), at the end
    tick_s: Optional[np.ndarray] = None                        # (K,) wall time per tick
    total_s: float = 0.0                                       # wall time of the whole method
    extra: dict = field(default_factory=dict)                  # method-specific numbers
    landmark_track: Optional[list] = None                      # per tick (ids, (n, 2)), if kept


@dataclass(frozen=True)
class Job:
    """One run: a method on one scenario and seed."""

    scenario: str
    path: str
    overrides: tuple          # ((key, value), ...) for load_scenario
    seed: int
    method: str               # a METHODS key, or "bcmhe:<profile>"
    cov_every: int = DEFAULT_COV_EVERY
    series: bool = False      # also return the per-tick errors (``per_tick_series``)
    sample: bool = False      # ... and the trajectories and final map (a figure's sample run)
    settings: tuple = ()      # ((name, value), ...) estimator settings changed (``--set``)


def _dr_inertial(ticks, cfg, job):
    t0 = time.perf_counter()
    poses = gtsam_peers.dead_reckoning(ticks, Z0)
    return Estimate(poses, total_s=time.perf_counter() - t0)


def _dr_wheels(ticks, cfg, job):
    t0 = time.perf_counter()
    models = Models(cfg.robot, cfg.dt_odo, cfg.m)
    poses = [np.asarray(Z0, float)]
    for t in ticks[1:]:
        poses.append(models.f_dis_np(poses[-1], gtsam_peers.wheel_matrix(t)))
    return Estimate(np.array(poses), total_s=time.perf_counter() - t0)


def _isam2(use_wheels, lag: bool = False, init: bool = False):
    """iSAM2 (``lag`` False) or the fixed-lag smoother over the BCD-MHE's window (``lag``:
    z_{k-N}..z_k, N the ``horizon`` of our settings for the run); landmarks held back at the
    gate, or (``init``) entering at first sighting with our initialisation prior."""
    def run(ticks, cfg, job):
        st = settings_for_scenario(cfg, **dict(job.settings))

        def entry_prior(z, y):
            mean, cov = initialise_landmarks(st, z, y[None])
            return mean[0], cov[0]

        r = gtsam_peers.run_isam2(ticks, cfg, use_wheels=use_wheels, cov_every=job.cov_every,
                                  lag_ticks=int(st.horizon) if lag else None,
                                  entry_prior=entry_prior if init else None,
                                  landmark_covariances=True, z0=Z0)
        return Estimate(r["poses"], r["landmarks"], r["pose_covariances"],
                        r["landmark_covariances"], r["tick_s"], float(np.sum(r["tick_s"])),
                        {"n_mapped": r["n_mapped"], "n_never_mapped": r["n_never_mapped"],
                         "held_ticks_mean": r["held_ticks_mean"],
                         "held_ticks_max": r["held_ticks_max"], "rejections": r["rejections"],
                         "update_p50_ms": float(np.percentile(r["update_s"][1:], 50) * 1e3)
                         if len(r["update_s"]) > 1 else None,
                         "smoothed_poses": r["smoothed_poses"]})
    return run


def _batch_lm(use_wheels):
    def run(ticks, cfg, job):
        r = gtsam_peers.run_batch_lm(ticks, cfg, use_wheels=use_wheels,
                                     landmark_covariances=True, z0=Z0)
        return Estimate(r["poses"], r["landmarks"], {}, r["landmark_covariances"], None,
                        r["total_s"], {"iterations": r["iterations"],
                                       "converged": r["converged"],
                                       "dropped_landmarks": len(r["dropped"]),
                                       "final_error": r["final_error"],
                                       "marginals_error": r["marginals_error"]})
    return run


def _bcmhe(ticks, cfg, job):
    name = job.method.split(":", 1)[1]
    poses, covs, times, track = [], {}, [], [] if job.series else None
    t0 = time.perf_counter()
    for tick, e in feed_ticks(ticks, settings_for_scenario(cfg, name, workers=1,
                                                           **dict(job.settings))):
        poses.append(e.pose.copy())
        covs[tick.k] = np.array(e.pose_covariance, float)
        times.append(e.timing["total"])
        if track is not None:
            track.append((e.landmark_ids.copy(), e.landmarks.copy()))
    total = time.perf_counter() - t0
    ids = [int(j) for j in e.landmark_ids]
    return Estimate(np.array(poses), {j: np.array(l, float) for j, l in zip(ids, e.landmarks)},
                    covs, {j: np.array(P, float) for j, P in zip(ids, e.landmark_covariances)},
                    np.array(times), total, {"profile": name}, track)


@dataclass(frozen=True)
class Method:
    label: str
    run: Callable


METHODS = {
    "dr_inertial": Method("inertial DR", _dr_inertial),
    "dr_wheels": Method("wheel DR", _dr_wheels),
    "isam2": Method("iSAM2", _isam2(False)),
    "isam2_wheels": Method("iSAM2+wheels", _isam2(True)),
    "isam2_wheels_init": Method("iSAM2+wheels, our init", _isam2(True, init=True)),
    "fls_wheels": Method("fixed-lag N+wheels", _isam2(True, lag=True)),
    "fls_wheels_init": Method("fixed-lag N+wheels, our init", _isam2(True, lag=True, init=True)),
    "lm": Method("batch LM (offline)", _batch_lm(False)),
    "lm_wheels": Method("batch LM+wheels (offline)", _batch_lm(True)),
}
"""Method name -> how it runs; ``bcmhe`` (one run per profile, "bcmhe:<profile>") is apart."""
METHOD_NAMES = tuple(METHODS) + ("bcmhe",)
USES_SETTINGS = ("isam2_wheels_init", "fls_wheels", "fls_wheels_init")
"""The peers that read our settings (``--set``): the window N and the landmark initialisation."""
DEFAULT_METHODS = ("dr_inertial", "dr_wheels", "isam2", "isam2_wheels", "lm", "lm_wheels", "bcmhe")
"""What ``--methods`` runs unless told: the ``*_init`` and fixed-lag peers only when named."""
_COST = {"isam2": 12.0, "isam2_wheels": 10.0, "isam2_wheels_init": 8.0, "fls_wheels": 8.0,
         "fls_wheels_init": 8.0, "lm": 4.0, "lm_wheels": 5.0, "bcmhe": 1.0,
         "dr_inertial": 0.01, "dr_wheels": 0.05}
"""Rough relative cost, to start the longest runs first (the order of results is fixed)."""


def label(method: str) -> str:
    if method.startswith("bcmhe:"):
        name = method.split(":", 1)[1]
        return "batch MHE (P_k,ba)" if name == "batch" else f"BCD-MHE ({name})"
    return METHODS[method].label


def _method(method: str) -> Method:
    if method.startswith("bcmhe:"):
        return Method(label(method), _bcmhe)
    return METHODS[method]


# --- scoring --------------------------------------------------------------------------------------------
def _num(v):
    """A JSON-safe number: NaN and inf become None."""
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _clean(v):
    """JSON-safe copy: numpy scalars to Python numbers, non-finite floats to None."""
    if isinstance(v, dict):
        return {str(k): _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return _num(v)
    return v


def score(est: Estimate, truth_poses, truth_landmarks) -> dict:
    """The numbers of one run (no alignment: the map frame is the known initial pose)."""
    truth_poses = np.asarray(truth_poses, float)
    K = len(truth_poses)
    if est.poses.shape != truth_poses.shape:
        raise ValueError(f"{est.poses.shape[0]} poses for {K} ticks")
    pe = np.linalg.norm(est.poses[:, :2] - truth_poses[:, :2], axis=1)
    he = wrap_angle(est.poses[:, 2] - truth_poses[:, 2])
    le = [float(np.linalg.norm(np.asarray(l) - truth_landmarks[j]))
          for j, l in est.landmarks.items()]
    out = {"ticks": K, "pos_rmse_m": _num(np.sqrt(np.mean(pe ** 2))),
           "heading_rmse_rad": _num(np.sqrt(np.mean(he ** 2))),
           "final_pos_err_m": _num(pe[-1]), "landmark_err_m": _num(np.mean(le)) if le else None,
           "n_landmarks": len(le)}
    # pose NEES per quarter of the run (k = 0 left out: the pose is known there)
    quarters = [[] for _ in range(4)]
    for k, P in est.pose_covariances.items():
        if k == 0:
            continue
        e = est.poses[k] - truth_poses[k]
        e[2] = wrap_angle(e[2])
        quarters[min(3, 4 * k // K)].append(float(e @ np.linalg.solve(P, e)))
    flat = [v for q in quarters for v in q]
    out["pose_nees_quarters"] = [_num(np.mean(q)) if q else None for q in quarters]
    out["pose_nees_mean"] = _num(np.mean(flat)) if flat else None
    out["n_pose_nees"] = len(flat)
    ln = []
    for j, P in est.landmark_covariances.items():
        d = np.asarray(est.landmarks[j]) - truth_landmarks[j]
        ln.append(float(d @ np.linalg.solve(P, d)))
    out["landmark_nees_mean"] = _num(np.mean(ln)) if ln else None
    if est.tick_s is not None and len(est.tick_s) > 1:
        ms = np.asarray(est.tick_s[1:], float) * 1e3
        out.update(p50_ms=_num(np.percentile(ms, 50)), p99_ms=_num(np.percentile(ms, 99)),
                   max_ms=_num(ms.max()))
    else:
        out.update(p50_ms=None, p99_ms=None, max_ms=None)
    out["total_s"] = _num(est.total_s)
    extra = dict(est.extra)
    smoothed = extra.pop("smoothed_poses", None)
    if smoothed is not None:
        extra["smoothed_pos_rmse_m"] = _num(np.sqrt(np.mean(np.sum(
            (smoothed[:, :2] - truth_poses[:, :2]) ** 2, axis=1))))
    out["extra"] = extra
    return out


def per_tick_series(est: Estimate, truth_poses, truth_landmarks, sample: bool = False) -> dict:
    """Per-tick errors of one run as float32 arrays (K,): ``pos`` ||x_hat - x|| [m],
    ``heading`` |wrap(theta_hat - theta)| [rad], ``landmark`` mean ||l_hat - l|| over the
    landmarks in the map at that tick [m] (NaN without a map); with ``sample`` also the true
    and estimated poses (K, 3), the pose covariances (the ticks that have one, 3x3) and the
    final map: ids, estimates, 2x2 covariances, truth."""
    truth_poses = np.asarray(truth_poses, float)
    out = {"pos": np.linalg.norm(est.poses[:, :2] - truth_poses[:, :2], axis=1),
           "heading": np.abs(wrap_angle(est.poses[:, 2] - truth_poses[:, 2])),
           "landmark": np.full(len(truth_poses), np.nan)}
    for k, (ids, L) in enumerate(est.landmark_track or ()):
        if len(ids):
            true_l = np.stack([truth_landmarks[int(j)] for j in ids])
            out["landmark"][k] = np.mean(np.linalg.norm(L - true_l, axis=1))
    out = {k: v.astype(np.float32) for k, v in out.items()}
    if sample:
        ids = sorted(est.landmarks)
        out.update(truth_poses=truth_poses, poses=np.asarray(est.poses, float),
                   landmark_ids=np.array(ids, dtype=np.int64),
                   landmarks=np.array([est.landmarks[j] for j in ids]).reshape(-1, 2),
                   landmark_covariances=np.array(
                       [est.landmark_covariances.get(j, np.full((2, 2), np.nan))
                        for j in ids]).reshape(-1, 2, 2),
                   true_landmarks=np.array([truth_landmarks[j] for j in sorted(truth_landmarks)]))
        ks = sorted(est.pose_covariances)
        out.update(pose_covariance_ticks=np.array(ks, dtype=np.int64),
                   pose_covariances=np.array([est.pose_covariances[k] for k in ks]).reshape(-1, 3, 3))
    return out


def run_job(job: Job) -> dict:
    """One run, scored; never raises (a failure is a record with ok False and its error)."""
    t0 = time.perf_counter()
    rec = {"scenario": job.scenario, "seed": job.seed, "method": job.method,
           "label": label(job.method)}
    try:
        cfg = load_scenario(job.path, overrides=dict(job.overrides))
        sim = Simulator(cfg, seed=job.seed)
        ticks = sim.run()
        truth = np.array([t.truth.pose for t in ticks])
        truth_landmarks = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
        est = _method(job.method).run(ticks, cfg, job)
        rec.update(score(est, truth, truth_landmarks), ok=True, error=None)
        if job.series:
            rec["series"] = per_tick_series(est, truth, truth_landmarks, job.sample)
    except Exception as e:  # noqa: BLE001  (any failure of one run is recorded, the study goes on)
        rec.update(ok=False, error=f"{type(e).__name__}: {' '.join(str(e).split())}"[:500],
                   traceback=traceback.format_exc()[-2000:])
    rec["wall_s"] = time.perf_counter() - t0
    return _clean(rec)


def _failed(job: Job, error: str) -> dict:
    return {"scenario": job.scenario, "seed": job.seed, "method": job.method,
            "label": label(job.method), "ok": False, "error": error, "wall_s": None}


@contextlib.contextmanager
def _single_threaded_children():
    """Thread-count variables = 1 while worker processes are started (they inherit them)."""
    saved = {k: os.environ.get(k) for k in THREAD_VARIABLES}
    os.environ.update({k: "1" for k in THREAD_VARIABLES})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_jobs(jobs, n_jobs: int):
    """Yield the record of every job as it finishes: in this process for n_jobs == 1, else in
    a pool of fresh (spawned) processes. Jobs caught in a pool whose worker died are rerun
    one at a time, each in a process of its own, so only the culprit fails."""
    if n_jobs == 1:
        for job in jobs:
            yield run_job(job)
        return
    ctx = multiprocessing.get_context("spawn")
    lost = []
    with _single_threaded_children():
        with ProcessPoolExecutor(max_workers=n_jobs, mp_context=ctx) as pool:
            futures = {pool.submit(run_job, job): job for job in jobs}
            for f in as_completed(futures):
                try:
                    yield f.result()
                except BrokenProcessPool:
                    lost.append(futures[f])
        for job in lost:
            with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                try:
                    yield pool.submit(run_job, job).result()
                except BrokenProcessPool as e:
                    yield _failed(job, f"worker process died: {type(e).__name__}: {e}")


# --- summary ----------------------------------------------------------------------------------------------
def summarize(records, scenarios, methods, ours: Optional[str]) -> dict:
    """Per scenario x method aggregates over seeds, and per scenario our ratios."""
    out = {"methods": {}, "ratios": {}, "ours": ours}
    for s in scenarios:
        rows = {}
        for m in methods:
            rs = [r for r in records if r["scenario"] == s and r["method"] == m]
            if not rs:
                continue
            ok = [r for r in rs if r["ok"]]

            def col(key, src=ok):
                return [r[key] for r in src if r.get(key) is not None]

            def mean(key):
                v = col(key)
                return float(np.mean(v)) if v else None

            pos = col("pos_rmse_m")
            quarters = []
            for q in range(4):
                v = [r["pose_nees_quarters"][q] for r in ok
                     if r.get("pose_nees_quarters") and r["pose_nees_quarters"][q] is not None]
                quarters.append(float(np.mean(v)) if v else None)
            rows[m] = {
                "label": label(m), "runs": len(rs), "ok": len(ok), "failures": len(rs) - len(ok),
                "failed": [{"seed": r["seed"], "error": r["error"]} for r in rs if not r["ok"]],
                "seeds": sorted(r["seed"] for r in rs),
                "pos_rmse_mean": float(np.mean(pos)) if pos else None,
                "pos_rmse_median": float(np.median(pos)) if pos else None,
                "pos_rmse_worst": float(np.max(pos)) if pos else None,
                "heading_rmse_mean": mean("heading_rmse_rad"),
                "final_pos_err_mean": mean("final_pos_err_m"),
                "landmark_err_mean": mean("landmark_err_m"),
                "n_landmarks_mean": mean("n_landmarks"),
                "pose_nees_quarters_mean": quarters if any(q is not None for q in quarters)
                else None,
                "pose_nees_mean": mean("pose_nees_mean"),
                "landmark_nees_mean": mean("landmark_nees_mean"),
                "p50_ms_mean": mean("p50_ms"), "p99_ms_mean": mean("p99_ms"),
                "total_s_mean": mean("total_s"),
            }
        out["methods"][s] = rows
        _pair_with_dead_reckoning(records, s, rows)

        def ratio(other):
            a, b = rows.get(ours, {}), rows.get(other, {})
            if a.get("pos_rmse_mean") is None or not b.get("pos_rmse_mean"):
                return None
            return a["pos_rmse_mean"] / b["pos_rmse_mean"]

        if ours in rows:
            out["ratios"][s] = {"vs_dr_inertial": ratio("dr_inertial"),
                                "vs_isam2": ratio("isam2"), "vs_isam2_wheels": ratio("isam2_wheels")}
    return out


def _pair_with_dead_reckoning(records, scenario, rows):
    """Per method, its position RMSE over inertial dead reckoning's on the same seed (the
    per-seed bar "never above dead reckoning"): ``vs_dr`` {paired, above (seeds), worst ratio,
    worst seed}; only where both runs of a seed succeeded."""
    def ok(m):
        return {r["seed"]: r["pos_rmse_m"] for r in records
                if r["scenario"] == scenario and r["method"] == m and r["ok"]
                and r.get("pos_rmse_m") is not None}
    dr = ok("dr_inertial")
    if not dr:
        return
    for m, row in rows.items():
        if m == "dr_inertial":
            continue
        mine = ok(m)
        ratios = {seed: mine[seed] / dr[seed] for seed in sorted(mine)
                  if seed in dr and dr[seed] > 0}
        if not ratios:
            continue
        worst = max(ratios, key=ratios.get)
        row["vs_dr"] = {"paired": len(ratios), "above": [s for s, v in ratios.items() if v > 1.0],
                        "worst_ratio": ratios[worst], "worst_seed": worst}


def _f(v, fmt="{:.4f}"):
    return "-" if v is None else fmt.format(v)


def _nees(v):
    return "-" if v is None else (f"{v:.1f}" if v < 100 else f"{v:.0f}")


def format_markdown(summary: dict, config: dict) -> str:
    first = config.get("first_seed", 0)
    lines = [f"# Scenario suite: {config['seeds']} seeds ({first}..{first + config['seeds'] - 1})",
             "",
             f"Command: `{config['command']}`", "",
             "Position / heading RMSE over all ticks (heading wrapped), no alignment; landmark "
             "error = mean over the landmarks mapped at the end; statistics over seeds (failed "
             "runs left out). NEES: pose (3 dof) mean per quarter of the run where the method "
             "has a covariance (iSAM2: its marginals every "
             f"{config['cov_every']} ticks), landmark (2 dof) at the end. Per-tick wall times: "
             "mean over seeds of each run's p50 / p99; batch LM: its whole solve.", "",
             "| scenario | method | ok / runs | pos RMSE [m] mean / median / worst | "
             "heading RMSE [rad] | landmark [m] (mapped) | pose NEES Q1 / Q2 / Q3 / Q4 | "
             "landmark NEES | p50 / p99 [ms] | failures |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s, rows in summary["methods"].items():
        for m, r in rows.items():
            q = r["pose_nees_quarters_mean"]
            nees = "-" if q is None else " / ".join(_nees(v) for v in q)
            if r["p50_ms_mean"] is not None:
                timing = f"{r['p50_ms_mean']:.2f} / {r['p99_ms_mean']:.2f}"
            elif r["total_s_mean"] is not None and m.startswith("lm"):
                timing = f"batch {r['total_s_mean']:.1f} s"
            else:
                timing = "-"
            lm = "-" if r["landmark_err_mean"] is None else \
                f"{r['landmark_err_mean']:.4f} ({r['n_landmarks_mean']:.0f})"
            lines.append(
                f"| {s} | {r['label']} | {r['ok']} / {r['runs']} | {_f(r['pos_rmse_mean'])} / "
                f"{_f(r['pos_rmse_median'])} / {_f(r['pos_rmse_worst'])} | "
                f"{_f(r['heading_rmse_mean'])} | {lm} | {nees} | "
                f"{_nees(r['landmark_nees_mean'])} | {timing} | {r['failures']} |")
    if summary["ratios"]:
        ours = label(summary["ours"])
        lines += ["", f"Mean position RMSE of {ours} divided by that of:", "",
                  "| scenario | inertial DR | iSAM2 | iSAM2+wheels |", "|---|---|---|---|"]
        for s, r in summary["ratios"].items():
            lines.append(f"| {s} | {_f(r['vs_dr_inertial'], '{:.2f}')} | "
                         f"{_f(r['vs_isam2'], '{:.2f}')} | {_f(r['vs_isam2_wheels'], '{:.2f}')} |")
    paired = [(s, m, r["vs_dr"]) for s, rows in summary["methods"].items()
              for m, r in rows.items() if r.get("vs_dr")]
    if paired:
        lines += ["", "Paired by seed with inertial dead reckoning (position RMSE):", "",
                  "| scenario | method | seeds above DR / paired | worst ratio (seed) |",
                  "|---|---|---|---|"]
        for s, m, v in paired:
            above = ", ".join(str(x) for x in v["above"])
            lines.append(f"| {s} | {label(m)} | {len(v['above'])} / {v['paired']}"
                         f"{f' ({above})' if above else ''} | "
                         f"{v['worst_ratio']:.2f} ({v['worst_seed']}) |")
    failed = [(s, m, f) for s, rows in summary["methods"].items() for m, r in rows.items()
              for f in r["failed"]]
    if failed:
        lines += ["", "Failed runs:", ""]
        lines += [f"- {s} seed {f['seed']} {label(m)}: {f['error']}" for s, m, f in failed]
    return "\n".join(lines) + "\n"


# --- command line -------------------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    """Errors in one line (no usage block), exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")


def _parser(prog: str) -> _Parser:
    p = _Parser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", nargs="+", default=["suite"], metavar="NAME",
                   help="suite or paper scenario names, 'suite', 'paper', or YAML paths "
                        "(default: suite)")
    p.add_argument("--seeds", type=int, default=4,
                   help="number of seeds: first..first+n-1 (default 4)")
    p.add_argument("--first-seed", type=int, default=0,
                   help="the first seed (default 0), to extend a study without rerunning it")
    p.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), metavar="METHOD",
                   help=f"of {', '.join(METHOD_NAMES)} (default: {' '.join(DEFAULT_METHODS)})")
    p.add_argument("--profiles", nargs="+", default=None, metavar="PROFILE",
                   help=f"profiles of bcmhe, of {', '.join(PROFILES)} (default: "
                        f"{' '.join(default_profiles())})")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time [s] of every scenario (default: each YAML's)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="worker processes (default: the number of CPUs; 1 = in this process)")
    p.add_argument("--cov-every", type=int, default=DEFAULT_COV_EVERY,
                   help="iSAM2 pose marginals (NEES) every n-th tick; 0 = none (default 5)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="change an estimator setting for every bcmhe run (repeatable), e.g. "
                        "--set arrival_frame=map --set inflation_landmarks=0; the *_init and "
                        "fixed-lag peers take their horizon and landmark initialisation "
                        "from the same settings")
    p.add_argument("--out", default="runs/suite", help="output directory (default runs/suite)")
    p.add_argument("--trajectories", action="store_true",
                   help="also write every run's poses, truth, pose covariances and final map to "
                        "OUT/trajectories/<scenario>_seed<seed>_<method>.npz")
    return p


def parse_settings(items) -> tuple:
    """``--set NAME=VALUE`` items as ((name, value), ...), each value of its setting's type
    (``EstimatorSettings``); ValueError names the bad item."""
    defaults = EstimatorSettings()
    known = {f.name for f in dataclasses.fields(EstimatorSettings)}
    out = []
    for item in items:
        name, eq, text = item.partition("=")
        name, text = name.strip(), text.strip()
        if not eq or name not in known:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE with NAME a setting")
        kind = type(getattr(defaults, name))
        try:
            if kind is bool:
                if text.lower() not in ("true", "false"):
                    raise ValueError
                value = text.lower() == "true"
            elif kind in (int, float, str):
                value = kind(text)
            else:
                raise ValueError
        except ValueError:
            raise ValueError(f"--set {item!r}: {name} takes a {kind.__name__}") from None
        out.append((name, value))
    return tuple(out)


def _check_out(out: Path):
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
        pass


def _write(path: Path, text: str):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def _write_trajectory(directory: Path, rec: dict, series: dict):
    """One run's per-tick errors, poses, truth, pose covariances and final map (``np.load``)."""
    directory.mkdir(parents=True, exist_ok=True)
    name = f"{rec['scenario']}_seed{rec['seed']}_{rec['method'].replace(':', '_')}.npz"
    np.savez_compressed(directory / name, **{k: np.asarray(v) for k, v in series.items()})


def main(argv=None, prog: str = "suite") -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser(prog)
    args = parser.parse_args(argv)
    if args.seeds <= 0:
        parser.error(f"--seeds must be > 0, got {args.seeds}")
    if args.first_seed < 0:
        parser.error(f"--first-seed must be >= 0, got {args.first_seed}")
    if args.jobs <= 0:
        parser.error(f"--jobs must be > 0, got {args.jobs}")
    if args.cov_every < 0:
        parser.error(f"--cov-every must be >= 0, got {args.cov_every}")
    names = list(dict.fromkeys(n for a in args.scenarios for n in GROUPS.get(a, (a,))))
    overrides = () if args.duration is None else (("duration", args.duration),)
    paths = {}
    for name in names:
        try:
            paths[name] = resolve_scenario(name)
            load_scenario(paths[name], overrides=dict(overrides))
        except (FileNotFoundError, ValueError) as e:
            parser.error(f"scenario {name!r}: {e}")
    bad = [m for m in args.methods if m not in METHOD_NAMES]
    if bad:
        parser.error(f"unknown method {bad[0]!r} (known: {', '.join(METHOD_NAMES)})")
    profiles = list(dict.fromkeys(args.profiles or default_profiles()))
    bad = [p for p in profiles if p not in PROFILES]
    if bad:
        parser.error(f"unknown profile {bad[0]!r} (known: {', '.join(PROFILES)})")
    try:
        changes = parse_settings(args.set)
        for prof in profiles:                       # valid for every profile it is used with
            settings_for_scenario(load_scenario(paths[names[0]], dict(overrides)), prof,
                                  **dict(changes))
    except (ValueError, TypeError) as e:
        parser.error(str(e))
    methods = []
    for m in dict.fromkeys(args.methods):
        methods += [f"bcmhe:{p}" for p in profiles] if m == "bcmhe" else [m]
    out = Path(args.out)
    try:
        _check_out(out)
    except OSError as e:
        parser.error(f"--out {str(out)!r} is not a writable directory: {e.strerror or e}")

    seeds = range(args.first_seed, args.first_seed + args.seeds)
    jobs = [Job(name, str(paths[name]), overrides, seed, m, args.cov_every,
                series=args.trajectories, sample=args.trajectories,
                settings=changes if m.startswith("bcmhe:") or m in USES_SETTINGS else ())
            for name in names for seed in seeds for m in methods]
    size = {n: load_scenario(paths[n], dict(overrides)) for n in names}
    cost = {n: c.n_ticks * (1 + c.landmarks.count / 50) for n, c in size.items()}
    order = sorted(jobs, key=lambda j: -cost[j.scenario] * _COST[j.method.split(":")[0]])
    rank = {(n, s, m): i for i, (n, s, m) in enumerate(
        (n, s, m) for n in names for s in seeds for m in methods)}

    partial = out / "runs.jsonl.partial"
    records = []
    t0 = time.perf_counter()
    with open(partial, "w", encoding="utf-8") as log, \
            tqdm(total=len(jobs), unit="run", disable=not sys.stderr.isatty()) as bar:
        for rec in run_jobs(order, args.jobs):
            series = rec.pop("series", None)
            if series is not None:
                _write_trajectory(out / "trajectories", rec, series)
            records.append(rec)
            log.write(json.dumps(rec) + "\n")
            log.flush()
            bar.set_postfix_str(f"{rec['scenario']} {rec['seed']} {rec['method']}"
                                f"{'' if rec['ok'] else ' FAILED'}", refresh=False)
            bar.update()
    records.sort(key=lambda r: rank[(r["scenario"], r["seed"], r["method"])])
    ours = default_profile() if default_profile() in profiles else profiles[0]
    ours = f"bcmhe:{ours}" if "bcmhe" in args.methods else None
    config = {"scenarios": names, "seeds": args.seeds, "first_seed": args.first_seed,
              "methods": methods,
              "profiles": profiles, "duration": args.duration, "cov_every": args.cov_every,
              "settings": dict(changes),
              "command": " ".join(["python -m bcmhe_ros.eval.peers --suite"] + argv)}
    summary = summarize(records, names, methods, ours)
    md = format_markdown(summary, config)
    _write(out / "runs.jsonl", "".join(json.dumps(r) + "\n" for r in records))
    _write(out / "summary.json", json.dumps({"config": config, **summary}, indent=1) + "\n")
    _write(out / "summary.md", md)
    partial.unlink()
    print(md)
    n_failed = sum(not r["ok"] for r in records)
    print(f"{len(records)} runs, {n_failed} failed, {time.perf_counter() - t0:.0f} s; "
          f"{out}/runs.jsonl, summary.json, summary.md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
