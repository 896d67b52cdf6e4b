"""Monte Carlo study of the paper's section VI: several seeds per scenario and profile.

Prints, per scenario and profile, the mean and worst over seeds of the final and mean
position error, heading error, mean landmark error, the dead-reckoning baselines and the pose
NEES; optionally writes the paper's error-vs-time figures as PNG.

    python -m bcmhe_ros.eval.monte_carlo --seeds 10 [--scenarios circle straight snake]
                                    [--profiles paper consistent] [--plot runs/monte_carlo.png]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from sim_ros import load_scenario

from ..core.settings import PROFILES
from .evaluation import run_scenario, settings_for_scenario

KEYS = ("final_position_error_m", "mean_position_error_m", "final_heading_error_rad",
        "final_landmark_error_m", "dr_odometry_final_position_error_m",
        "dr_inertial_final_position_error_m", "mean_pose_nees", "latency_p50_ms")


def study(scenarios, profiles, seeds, workers=1):
    """{(scenario, profile): (list of summaries, array of per-tick position errors)}."""
    out = {}
    for scenario in scenarios:
        cfg = load_scenario(scenario)
        for name in profiles:
            rows, curves, lcurves = [], [], []
            for seed in seeds:
                r = run_scenario(scenario, seed=seed,
                                 settings=settings_for_scenario(cfg, name, workers=workers))
                rows.append(r.summary())
                curves.append(r.position_error)
                lcurves.append(r.landmark_error)
            out[(scenario, name)] = (rows, np.array(curves), np.array(lcurves),
                                     r.stamps_ns * 1e-9)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(prog="monte_carlo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds 0..n-1 per scenario")
    parser.add_argument("--scenarios", nargs="+", default=["circle", "straight", "snake"])
    parser.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=list(PROFILES))
    parser.add_argument("--plot", default="", help="write error-vs-time figures to this PNG")
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    res = study(args.scenarios, args.profiles, range(args.seeds))
    print(f"Monte Carlo: {args.seeds} seeds per row ({time.perf_counter() - t0:.0f} s)\n")
    print("| scenario | profile | final pos [m] mean / worst | mean pos [m] mean / worst | "
          "final heading [rad] mean / worst | final landmark [m] mean / worst | "
          "wheel DR final [m] mean | inertial DR final [m] mean | pose NEES mean | p50 [ms] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (scenario, name), (rows, _, _, _) in res.items():
        col = {k: np.array([r[k] for r in rows]) for k in KEYS}
        cell = lambda k: f"{col[k].mean():.3f} / {col[k].max():.3f}"  # noqa: E731
        print(f"| {scenario} | {name} | {cell('final_position_error_m')} | {cell('mean_position_error_m')} | "
              f"{cell('final_heading_error_rad')} | {cell('final_landmark_error_m')} | "
              f"{col['dr_odometry_final_position_error_m'].mean():.3f} | "
              f"{col['dr_inertial_final_position_error_m'].mean():.3f} | "
              f"{col['mean_pose_nees'].mean():.1f} | {col['latency_p50_ms'].mean():.2f} |")
    if args.plot:
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
        for (scenario, name), (_, curves, lcurves, t) in res.items():
            axes[0].plot(t, curves.mean(axis=0), label=f"{scenario} / {name}")
            axes[1].plot(t, np.nanmean(lcurves, axis=0), label=f"{scenario} / {name}")
        axes[0].set(xlabel="time [s]", ylabel="position error [m]",
                    title=f"average state error, {args.seeds} runs")
        axes[1].set(xlabel="time [s]", ylabel="mean landmark error [m]",
                    title=f"average landmark error, {args.seeds} runs")
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        print(f"\nwrote {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
