"""In-process demo: simulate a scenario, run Algorithm 1 on it, print the error summary and the
per-tick latency, and plot truth against estimate (no DDS involved).

    python -m bcmhe_ros.eval.demo [--scenario circle] [--profile paper] [--seed 0] [--plot runs/circle.png]
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from sim_ros import Simulator, load_scenario

from ..bag.mcap_io import check_output_path
from ..core.settings import DEFAULT_PROFILE, PROFILES
from .evaluation import run_scenario, settings_for_scenario


def format_summary(name: str, s: dict) -> str:
    rows = [
        ("ticks", f"{s['ticks']}"),
        ("final position error (last 10%)", f"{s['final_position_error_m']:.3f} m"),
        ("mean position error", f"{s['mean_position_error_m']:.3f} m"),
        ("max position error", f"{s['max_position_error_m']:.3f} m"),
        ("final heading error", f"{s['final_heading_error_rad']:.4f} rad"),
        ("final mean landmark error", f"{s['final_landmark_error_m']:.3f} m"),
        ("landmarks in the map", f"{s['landmarks_known']}"),
        ("wheel-odometry dead reckoning, final", f"{s['dr_odometry_final_position_error_m']:.3f} m"),
        ("inertial dead reckoning, final", f"{s['dr_inertial_final_position_error_m']:.3f} m"),
        ("mean pose NEES (3 dof, 3 = consistent)", f"{s['mean_pose_nees']:.1f}"),
        ("tick latency p50 / p99 / max", f"{s['latency_p50_ms']:.2f} / {s['latency_p99_ms']:.2f} / "
                                         f"{s['latency_max_ms']:.2f} ms"),
    ]
    width = max(len(r[0]) for r in rows)
    return "\n".join([f"== {name} =="] + [f"  {a:<{width}}  {b}" for a, b in rows])


def plot_run(result, landmarks_truth: dict, path: str, title: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 5.5))
    tp, ep = result.truth_poses, result.estimated_poses
    ax.plot(tp[:, 0], tp[:, 1], "k-", lw=1.0, label="true trajectory")
    ax.plot(ep[:, 0], ep[:, 1], "C0-", lw=1.0, label="estimate")
    lt = np.array(list(landmarks_truth.values()))
    ax.plot(lt[:, 0], lt[:, 1], "k+", ms=6, label="true landmarks")
    le = np.array([v[0] for v in result.final_landmarks.values()])
    if le.size:
        ax.plot(le[:, 0], le[:, 1], "C3.", ms=5, label="estimated landmarks")
    ax.set_aspect("equal")
    ax.set(xlabel="x [m] (map)", ylabel="y [m] (map)", title=title)
    ax.legend(fontsize=8, loc="best")
    ax.grid(True, alpha=0.3)
    t = result.stamps_ns * 1e-9
    ax2.plot(t, result.position_error, label="position error [m]")
    ax2.plot(t, result.landmark_error, label="mean landmark error [m]")
    ax2.plot(t, result.dr_odometry_position_error, "--", label="wheel dead reckoning [m]")
    ax2.plot(t, result.dr_inertial_position_error, ":", label="inertial dead reckoning [m]")
    ax2.set(xlabel="time [s]", ylabel="error [m]", title="errors against ground truth")
    ax2.set_ylim(0, max(0.3, 1.1 * float(np.nanmax(result.position_error))))
    ax2.grid(True, alpha=0.3)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="circle", help="config/<name>.yaml or a YAML path")
    parser.add_argument("--profile", default=DEFAULT_PROFILE, choices=list(PROFILES))
    parser.add_argument("--seed", type=int, default=None, help="noise seed (default: the YAML's)")
    parser.add_argument("--workers", type=int, default=1, help="landmark-solve threads")
    parser.add_argument("--plot", default=None, help="PNG path (default runs/<scenario>.png)")
    args = parser.parse_args(argv)

    path = None
    try:
        cfg = load_scenario(args.scenario)
        path = args.plot or os.path.join("runs", f"{cfg.name}.png")
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        check_output_path(path)
        settings = settings_for_scenario(cfg, args.profile, workers=args.workers)
    except OSError as e:                             # a user error: one line, exit 2
        print(f"demo: {e.filename or path}: {e.strerror}" if e.strerror else f"demo: {e}",
              file=sys.stderr)
        return 2
    except ValueError as e:                          # incl. BagError, FileNotFoundError above
        print(f"demo: {e}", file=sys.stderr)
        return 2
    result = run_scenario(args.scenario, seed=args.seed, settings=settings)
    sim = Simulator(cfg, seed=args.seed)
    truth = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    print(format_summary(f"{cfg.name} / {args.profile} profile / seed {sim.seed}", result.summary()))
    plot_run(result, truth, path, f"{cfg.name}, {args.profile} profile, seed {sim.seed}")
    print(f"  plot: {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
