"""The causal MAP: what the best causal estimator could reach on exactly our information.

At checkpoint ticks c (every ``every`` ticks, and the last one), Levenberg-Marquardt to
convergence over every measurement up to c: the prior on z_0, the inertial increments
(``eq:inertial_meas_1``), the wheel links through f_dis (``eq:odo_meas``), the bearings
(``eq:bearing``) and each landmark's initialisation prior relative to the pose that first saw
it (``gtsam_peers.birth_factor`` with ``core.landmark_init``'s mean and covariance). These are
the factors of the ``isam2_wheels_init`` peer, i.e. the information the BCD-MHE uses. The
solution's z_c is the posterior mode given the data up to c (for a linear-Gaussian problem,
the minimum mean-square-error estimate): no causal estimator is more accurate on average, so
on one seed it shows what the information allows. iSAM2 tracks the same mode with one
relinearisation step per tick; this re-solves it from scratch at each checkpoint, so it is
slow (Python factors: ~5 s per checkpoint, ~3 min per run of a 1,660-tick corridor) and scored
only at the checkpoints.

The start of each solve is the previous checkpoint's solution, new poses predicted by the
inertial increments and new landmarks at their initialisation mean (``start="warm"``, causal),
or, as a check that the mode found is the one near the truth, the ground truth of the
simulator (``start="truth"``; simulation only).

    python -m bcmhe_ros.eval.causal_map [--scenarios corridor_snake ...] [--seeds 10]
           [--first-seed 0] [--every 50] [--start warm|truth] [--jobs N] [--out DIR]

prints one row per (scenario, seed): the position RMSE over the checkpoints of inertial dead
reckoning, of our default profile (``eval.feed``, the suite's settings) and of the causal
MAP, and their ratios; then per scenario the means and how many seeds each is above dead
reckoning; a line per finished run goes to stderr. A run that fails (GTSAM's
IndeterminantLinearSystem, say) is a row marked failed and the others go on. ``--out`` writes
``runs.jsonl`` (with every run's position errors at each checkpoint) and ``summary.md``. Bad arguments print one line and exit with status 2. This
module never imports rclpy.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Optional

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from sim_ros import Simulator, load_scenario

from ..core.landmark_init import initialise_landmarks
from . import gtsam_peers as gp
from .evaluation import settings_for_scenario
from .feed import feed_ticks
from .suite import resolve_scenario

Z0 = (0.0, 0.0, 0.0)


def checkpoints(n_ticks: int, every: int) -> np.ndarray:
    """Ticks every-1, 2 every-1, ... and the last one."""
    if every < 1:
        raise ValueError(f"every must be >= 1, not {every!r}")
    return np.array(sorted(set(range(every - 1, n_ticks, every)) | {n_ticks - 1}), int)


def run_causal_map(ticks, cfg, settings, *, every: int = 50, start: str = "warm",
                   truth_poses=None, truth_landmarks: Optional[dict] = None,
                   max_iterations: int = 100, z0=Z0) -> dict:
    """The causal MAP of scenario ``cfg``'s simulator ``ticks`` at every checkpoint.

    ``settings``: the estimator settings whose landmark initialisation gives the birth priors.
    The wheel factor's covariance is taken at the latest estimate of z_{k-1} (the last
    solution, propagated by the inertial increments), as iSAM2's at its own estimate.
    Raises ``gp.PeerFailure`` if a solve fails. Returns a dict: ticks (C,) the checkpoints,
    poses (C, 3) the estimate of z_c from the solve at c, iterations (C,), converged (C,)
    (stopped before ``max_iterations``), final_error (C,) the cost at the solution,
    solve_s (C,), and graph / values: the last solve's factors and solution.
    """
    if start not in ("warm", "truth"):
        raise ValueError(f"start must be 'warm' or 'truth', not {start!r}")
    ticks = list(ticks)
    if start == "truth" and (truth_poses is None or truth_landmarks is None):
        raise ValueError("start='truth' needs truth_poses and truth_landmarks")
    checks = checkpoints(len(ticks), every)
    check_set = set(checks.tolist())
    R_vis = np.asarray(cfg.R_vis, float)
    wheel = gp.WheelModel(cfg)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations)
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-10)
    params.setErrorTol(0.0)
    out = {"poses": [], "iterations": [], "final_error": [], "solve_s": []}
    z_prev, result = None, None
    for tick in ticks:
        k = tick.k
        z_pred = gp.add_motion_factors(graph, tick, z_prev, cfg.Q_in, wheel, z0)
        values.insert(X(k), np.asarray(truth_poses[k], float) if start == "truth" else z_pred)
        keys, ys = [], []
        for j, y in zip(tick.bearings.ids.tolist(), tick.bearings.bearings):
            if not values.exists(L(j)):
                mean, cov = initialise_landmarks(settings, z_pred, np.asarray(y, float)[None])
                values.insert(L(j), np.asarray(truth_landmarks[j], float) if start == "truth"
                              else mean[0])
                graph.add(gp.birth_factor(X(k), L(j), z_pred, mean[0], cov[0]))
            keys.append(L(j))
            ys.append(y)
        if keys:
            graph.add(gp.stacked_bearing_factor(X(k), keys, np.stack(ys), R_vis))
        if k not in check_set:
            z_prev = z_pred
            continue
        t0 = time.perf_counter()
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        try:
            result = opt.optimize()
        except RuntimeError as e:             # IndeterminantLinearSystemException and friends
            raise gp.PeerFailure(f"causal MAP at tick {k}: {' '.join(str(e).split())[:300]}") from e
        out["solve_s"].append(time.perf_counter() - t0)
        out["iterations"].append(int(opt.iterations()))
        out["final_error"].append(float(graph.error(result)))
        z_prev = np.asarray(result.atVector(X(k)), float)
        out["poses"].append(z_prev.copy())
        if start == "warm":
            values = gtsam.Values(result)
    out = {key: np.array(v) for key, v in out.items()}
    out["converged"] = out["iterations"] < max_iterations
    out.update(ticks=checks, graph=graph, values=result)
    return out


def _rmse(P, T) -> float:
    return float(np.sqrt(np.mean(np.sum((np.asarray(P)[:, :2] - np.asarray(T)[:, :2]) ** 2, 1))))


def run_one(scenario: str, seed: int, every: int = 50, start: str = "warm",
            duration: Optional[float] = None) -> dict:
    """One (scenario, seed): dead reckoning, our default profile and the causal MAP, scored
    over the checkpoints (and, for the first two, over every tick); ``per_checkpoint`` holds
    each one's position error [m] at every checkpoint."""
    cfg = load_scenario(resolve_scenario(scenario),
                        overrides={} if duration is None else {"duration": duration})
    sim = Simulator(cfg, seed=seed)
    ticks = sim.run()
    truth = np.array([t.truth.pose for t in ticks])
    truth_l = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    st = settings_for_scenario(cfg)
    dr = gp.dead_reckoning(ticks, Z0)
    ours = np.array([e.pose for _, e in feed_ticks(ticks, st.replace(workers=1))])
    t0 = time.perf_counter()
    r = run_causal_map(ticks, cfg, st, every=every, start=start, truth_poses=truth,
                       truth_landmarks=truth_l)
    ks = r["ticks"]
    rec = {"scenario": scenario, "seed": seed, "every": every, "start": start,
           "checkpoints": int(len(ks)), "dr": _rmse(dr[ks], truth[ks]),
           "ours": _rmse(ours[ks], truth[ks]), "causal_map": _rmse(r["poses"], truth[ks]),
           "dr_all_ticks": _rmse(dr, truth), "ours_all_ticks": _rmse(ours, truth),
           "lm_iterations_max": int(r["iterations"].max()),
           "all_converged": bool(r["converged"].all()), "causal_map_s": time.perf_counter() - t0}
    def err(P):
        return np.linalg.norm(np.asarray(P)[:, :2] - truth[ks, :2], axis=1).tolist()

    rec["per_checkpoint"] = {"ticks": ks.tolist(), "dr": err(dr[ks]), "ours": err(ours[ks]),
                             "causal_map": err(r["poses"])}
    rec["ours_over_dr"] = rec["ours"] / rec["dr"]
    rec["causal_map_over_dr"] = rec["causal_map"] / rec["dr"]
    rec["ours_over_causal_map"] = rec["ours"] / rec["causal_map"]
    return rec


def _run_one(args) -> dict:
    """``run_one`` that never raises: a failed run is a record with ok False and its error."""
    try:
        return dict(run_one(*args), ok=True, error=None)
    except Exception as e:                # GTSAM's IndeterminantLinearSystem and friends
        return {"scenario": args[0], "seed": args[1], "every": args[2], "start": args[3],
                "ok": False, "error": f"{type(e).__name__}: {' '.join(str(e).split())[:300]}"}


def _progress_line(r: dict) -> str:
    if not r["ok"]:
        return f"{r['scenario']} seed {r['seed']}: FAILED {r['error']}"
    return (f"{r['scenario']} seed {r['seed']}: ours {r['ours_over_dr']:.2f}x dead reckoning, "
            f"causal MAP {r['causal_map_over_dr']:.2f}x ({r['causal_map_s']:.0f} s)")


def summary_markdown(recs) -> str:
    """One row per run, then per scenario the means and the seeds above dead reckoning."""
    lines = ["| scenario | seed | inertial DR [m] | ours [m] | causal MAP [m] | ours / DR | "
             "causal MAP / DR | ours / causal MAP |", "|---|---|---|---|---|---|---|---|"]
    for r in recs:
        if not r.get("ok", True):
            lines.append(f"| {r['scenario']} | {r['seed']} | failed: {r['error']} | | | | | |")
            continue
        lines.append(f"| {r['scenario']} | {r['seed']} | {r['dr']:.4f} | {r['ours']:.4f} | "
                     f"{r['causal_map']:.4f} | {r['ours_over_dr']:.2f} | "
                     f"{r['causal_map_over_dr']:.2f} | {r['ours_over_causal_map']:.2f} |")
    lines += ["", "| scenario | seeds | mean DR [m] | mean ours [m] | mean causal MAP [m] | "
              "ours above DR | causal MAP above DR |", "|---|---|---|---|---|---|---|"]
    for name in dict.fromkeys(r["scenario"] for r in recs):
        rs = [r for r in recs if r["scenario"] == name and r.get("ok", True)]
        failed = sum(1 for r in recs if r["scenario"] == name and not r.get("ok", True))
        if not rs:
            lines.append(f"| {name} | 0 ({failed} failed) | | | | | |")
            continue
        m = {key: float(np.mean([r[key] for r in rs])) for key in ("dr", "ours", "causal_map")}
        lines.append(f"| {name} | {len(rs)}{f' ({failed} failed)' if failed else ''} | "
                     f"{m['dr']:.4f} | {m['ours']:.4f} | {m['causal_map']:.4f} | "
                     f"{sum(r['ours'] > r['dr'] for r in rs)} | "
                     f"{sum(r['causal_map'] > r['dr'] for r in rs)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m bcmhe_ros.eval.causal_map",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", nargs="+", default=["corridor_straight", "corridor_snake"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--every", type=int, default=50, help="ticks between checkpoints (default 50)")
    p.add_argument("--start", choices=("warm", "truth"), default="warm")
    p.add_argument("--duration", type=float, default=None, help="simulated time [s]")
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    if a.seeds < 1 or a.every < 1 or a.jobs < 1:
        p.error("--seeds, --every and --jobs must be >= 1")
    try:
        for name in a.scenarios:
            resolve_scenario(name)
    except FileNotFoundError as e:
        p.error(str(e))
    work = [(name, s, a.every, a.start, a.duration) for name in a.scenarios
            for s in range(a.first_seed, a.first_seed + a.seeds)]
    recs = [None] * len(work)
    if a.jobs == 1:
        for i, w in enumerate(work):
            recs[i] = _run_one(w)
            print(_progress_line(recs[i]), file=sys.stderr, flush=True)
    else:
        with ProcessPoolExecutor(a.jobs) as ex:
            futures = {ex.submit(_run_one, w): i for i, w in enumerate(work)}
            for f in as_completed(futures):
                recs[futures[f]] = f.result()
                print(_progress_line(recs[futures[f]]), file=sys.stderr, flush=True)
    md = summary_markdown(recs)
    print(md, end="")
    if a.out is not None:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "runs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
        (a.out / "summary.md").write_text(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
