"""The paper's study at full size: scenarios x seeds x estimators, figures, claims checked.

    python -m bcmhe_ros.eval.study [--scenarios paper] [--seeds 50] [--profiles ...]
           [--baselines dr_inertial] [--suite] [--gtsam] [--duration S] [--jobs N]
           [--scheduler tcp://host:8786] [--no-figures] [--out runs/study]
    python -m bcmhe_ros.eval.study --scaling 50 100 200      # per-tick cost against J

Defaults: the paper's three scenarios (circle, straight, snake), seeds 0..49, the estimators
``bcmhe:<profile>`` for the package's default profile, ``paper`` (Algorithm 1 as written) and
``batch`` (the batch MHE P_k,ba it decomposes), and inertial dead reckoning (the baseline of the
claims). ``--suite`` runs the hard suite (``config/suite/``) instead, ``--gtsam`` adds the GTSAM
peers (iSAM2, iSAM2+wheels, batch LM with and without wheels).

The runs are ``eval.suite``'s: one ``suite.Job`` per (scenario, seed, estimator), run by
``suite.run_job`` in a process pool (``--jobs``, default the number of CPUs, each run
single-threaded; ``suite.run_jobs``), or on a Dask cluster (``--scheduler ADDR``: the
``dask.distributed`` scheduler's address; workers need this package importable, the same
commit). A run that fails is recorded with its seed and error and the study goes on. The
numbers do not depend on ``--jobs`` or on the cluster (only wall times do). Under ``--out``:

* ``runs.json`` and ``runs.csv`` — every run's metrics (``suite.score``, plus the paper's
  "final" = mean over the last 10 % of the ticks and the mean over the run of the position,
  heading and mean landmark error);
* ``series.npz`` — per scenario and estimator, the per-tick position / heading / mean landmark
  errors of every seed (float32, (seeds, ticks); failed runs NaN), the time axis, and the
  sample run's (seed 0) true and estimated trajectory and final map with covariances;
* ``summary.json`` and ``summary.md`` — per scenario x estimator mean, median, worst and the
  10-90 % spread over seeds, per-tick wall time p50 / p99; the claims with their verdicts;
* ``figures/<scenario>.png`` and ``.svg`` — the paper's figures (``plot_scenario``).

Files are written under temporary names and renamed at the end (``runs.jsonl.partial`` grows as
runs finish); bad arguments print one line and exit 2. A progress bar (runs done, failures,
ETA) is drawn on a terminal only. This module never imports rclpy.
"""
from __future__ import annotations

import csv
import io
import json
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sim_ros import Simulator, load_scenario

from ..core.settings import PROFILES
from . import suite
from .evaluation import settings_for_scenario
from .feed import feed_ticks

GTSAM = ("isam2", "isam2_wheels", "lm", "lm_wheels")
BASELINES = ("dr_inertial", "dr_wheels") + GTSAM
TAIL = 0.1
"""The paper's "final": the mean over the last 10 % of the ticks."""
BAND = (10, 90)
"""Percentiles of the spread over seeds (tables and figure bands)."""
SAMPLE_SEED = 0
METRICS = ("pos_rmse_m", "mean_pos_err_m", "final_pos_m", "heading_rmse_rad",
           "final_heading_rad", "final_landmark_m", "landmark_err_m")
METRIC_LABELS = {"pos_rmse_m": "position RMSE [m]", "mean_pos_err_m": "mean position error [m]",
                 "final_pos_m": "final position error [m]",
                 "heading_rmse_rad": "heading RMSE [rad]",
                 "final_heading_rad": "final heading error [rad]",
                 "final_landmark_m": "final mean landmark error [m]",
                 "landmark_err_m": "landmark error at the end [m]"}
SERIES = ("pos", "heading", "landmark")


def default_estimators() -> list:
    """The package's default profile, 'paper' and 'batch' (those that exist)."""
    names = suite.default_profiles() + ["batch"]
    return [p for p in dict.fromkeys(names) if p in PROFILES]


# --- per-run numbers from the per-tick series --------------------------------------------------
def _tail_mean(x) -> float | None:
    x = np.asarray(x, float)
    n = max(1, int(round(TAIL * x.size)))
    tail = x[-n:]
    tail = tail[np.isfinite(tail)]
    return suite._num(np.mean(tail)) if tail.size else None


def series_metrics(series: dict) -> dict:
    """The paper's numbers of one run from its per-tick errors."""
    lm = np.asarray(series["landmark"], float)
    return {"mean_pos_err_m": suite._num(np.mean(series["pos"].astype(float))),
            "final_pos_m": _tail_mean(series["pos"]),
            "final_heading_rad": _tail_mean(series["heading"]),
            "final_landmark_m": _tail_mean(lm) if np.isfinite(lm).any() else None}


# --- statistics ------------------------------------------------------------------------------------
def stats(values) -> dict | None:
    """mean, median, worst (max), p10, p90 and std of a list of numbers (None if empty)."""
    v = np.asarray([x for x in values if x is not None], float)
    if v.size == 0:
        return None
    lo, hi = np.percentile(v, BAND)
    return {"n": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)),
            "worst": float(v.max()), "p10": float(lo), "p90": float(hi), "std": float(v.std())}


def summarize(records, scenarios, methods) -> dict:
    out = {}
    for s in scenarios:
        rows = {}
        for m in methods:
            rs = [r for r in records if r["scenario"] == s and r["method"] == m]
            if not rs:
                continue
            ok = [r for r in rs if r["ok"]]
            row = {"label": suite.label(m), "runs": len(rs), "ok": len(ok),
                   "failures": len(rs) - len(ok),
                   "failed": [{"seed": r["seed"], "error": r["error"]} for r in rs if not r["ok"]]}
            for key in METRICS:
                row[key] = stats(r.get(key) for r in ok)
            nees = [r.get("pose_nees_mean") for r in ok if r.get("pose_nees_mean") is not None]
            row["pose_nees_mean"] = float(np.mean(nees)) if nees else None
            for key in ("p50_ms", "p99_ms"):
                v = [r[key] for r in ok if r.get(key) is not None]
                row[f"{key}_mean"] = float(np.mean(v)) if v else None
            rows[m] = row
        out[s] = rows
    return out


# --- claims -------------------------------------------------------------------------------------------
def sign_test(a, b) -> dict:
    """Paired by seed: how often a < b, and the two-sided sign test's p-value (ties dropped)."""
    from scipy.stats import binomtest

    pairs = [(x, y) for x, y in zip(a, b) if x is not None and y is not None]
    wins = sum(x < y for x, y in pairs)
    losses = sum(x > y for x, y in pairs)
    n = wins + losses
    p = float(binomtest(wins, n, 0.5).pvalue) if n else None
    ratio = float(np.mean([x for x, _ in pairs]) / np.mean([y for _, y in pairs])) \
        if pairs and np.mean([y for _, y in pairs]) > 0 else None
    return {"pairs": len(pairs), "wins": wins, "losses": losses, "p": p, "mean_ratio": ratio,
            "mean_a": float(np.mean([x for x, _ in pairs])) if pairs else None,
            "mean_b": float(np.mean([y for _, y in pairs])) if pairs else None}


def _by_seed(records, scenario, method, key, seeds):
    got = {r["seed"]: r.get(key) for r in records
           if r["scenario"] == scenario and r["method"] == method and r["ok"]}
    return [got.get(s) for s in seeds]


def _verdict(t, better: str, worse: str, alpha=0.05) -> str:
    if t["p"] is None:
        return "no pairs"
    if t["p"] < alpha:
        return better if t["wins"] > t["losses"] else worse
    return f"no significant difference (p >= {alpha})"


def first_loop_end(truth_poses) -> int | None:
    """The first tick at which the true heading has turned by 2 pi (one loop), else None."""
    turned = np.abs(np.asarray(truth_poses)[:, 2] - truth_poses[0, 2])
    hit = np.flatnonzero(turned >= 2 * np.pi)
    return int(hit[0]) if hit.size else None


def check_claims(records, series, scenarios, methods, seeds) -> list:
    """The paper's claims as dicts with the numbers and a verdict line each."""
    claims = []
    estimators = [m for m in methods if m.startswith("bcmhe:")]
    # 1. circle: state and mean landmark errors converge (final 10 % below the first loop's
    #    peak) and stay bounded (never again above that peak after the first loop)
    if "circle" in scenarios:
        for m in estimators:
            sample = series.get(("circle", m), {})
            if "truth_poses" not in sample:
                continue
            end = first_loop_end(sample["truth_poses"])
            for what, key in (("position error", "pos"), ("mean landmark error", "landmark")):
                curves = sample.get(key)
                if curves is None or end is None or end >= curves.shape[1] - 1:
                    continue
                with np.errstate(all="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mean = np.nanmean(curves.astype(float), axis=0)
                peak = float(np.nanmax(mean[:end + 1]))
                n = max(1, int(round(TAIL * mean.size)))
                final = float(np.nanmean(mean[-n:]))
                after = float(np.nanmax(mean[end + 1:]))
                converged, bounded = final < peak, after <= peak
                verdict = "holds" if converged and bounded else "does not hold"
                claims.append({
                    "claim": f"circle: the {what} converges", "method": m,
                    "first_loop_peak": peak, "final": final, "max_after_first_loop": after,
                    "first_loop_ticks": end, "verdict": verdict,
                    "line": f"circle, {suite.label(m)}: {what} converges — {verdict}: final 10 % "
                            f"{final:.4f} m {'<' if converged else '>='} first loop's peak "
                            f"{peak:.4f} m; max after the first loop {after:.4f} m "
                            f"({'bounded' if bounded else 'NOT bounded'} by that peak)"})
    # 2. snake vs straight, paired by seed, position RMSE
    if "snake" in scenarios and "straight" in scenarios:
        for m in estimators + [b for b in methods if not b.startswith("bcmhe:")]:
            t = sign_test(_by_seed(records, "snake", m, "pos_rmse_m", seeds),
                          _by_seed(records, "straight", m, "pos_rmse_m", seeds))
            if not t["pairs"]:
                continue
            verdict = _verdict(t, "snake better: the paper's claim holds",
                               "straight better: the paper's claim is contradicted")
            claims.append({"claim": "snake has a smaller state error than straight", "method": m,
                           **t, "verdict": verdict,
                           "line": f"snake vs straight, {suite.label(m)}: snake better in "
                                   f"{t['wins']} of {t['pairs']} paired seeds (worse in "
                                   f"{t['losses']}), position RMSE mean {t['mean_a']:.4f} vs "
                                   f"{t['mean_b']:.4f} m, sign test p = {t['p']:.2g} — {verdict}"})
    # 3. each estimator vs inertial dead reckoning; 4. the batch MHE vs its decomposition
    pairs = []
    if "dr_inertial" in methods:
        pairs += [(m, "dr_inertial") for m in estimators]
    if "bcmhe:batch" in methods and "bcmhe:paper" in methods:
        pairs.append(("bcmhe:batch", "bcmhe:paper"))
    for s in scenarios:
        for a, b in pairs:
            t = sign_test(_by_seed(records, s, a, "pos_rmse_m", seeds),
                          _by_seed(records, s, b, "pos_rmse_m", seeds))
            if not t["pairs"]:
                continue
            verdict = _verdict(t, f"{suite.label(a)} better", f"{suite.label(b)} better")
            claims.append({"claim": f"{a} more accurate than {b}", "scenario": s, "method": a,
                           "against": b, **t, "verdict": verdict,
                           "line": f"{s}, {suite.label(a)} vs {suite.label(b)}: better in "
                                   f"{t['wins']} of {t['pairs']} seeds (worse in {t['losses']}), "
                                   f"position RMSE ratio of means {t['mean_ratio']:.2f} "
                                   f"({t['mean_a']:.4f} vs {t['mean_b']:.4f} m), sign test "
                                   f"p = {t['p']:.2g} — {verdict}"})
    return claims


# --- figures ---------------------------------------------------------------------------------------------
def plot_scenario(scenario, methods, series, dt_vis, path_stem, n_seeds):
    """One figure per scenario, as the paper's: position and heading error against time and
    the mean landmark error against time (mean over seeds, 10-90 % band, one line per
    estimator; dead reckoning dashed), and the sample run (seed 0) of the first estimator:
    true and estimated trajectory, true and estimated landmarks with 2-sigma ellipses."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, axes = plt.subplots(2, 2, figsize=(10, 7.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    panels = (("pos", axes[0, 0], "position error [m]"),
              ("heading", axes[0, 1], "heading error [rad]"),
              ("landmark", axes[1, 0], "mean landmark error [m]"))
    shown = {key: [] for key, _, _ in panels}
    for i, m in enumerate(methods):
        data = series.get((scenario, m))
        if not data:
            continue
        dr = not m.startswith("bcmhe:")
        for key, ax, _ in panels:
            c = data[key].astype(float)
            if not np.isfinite(c).any():
                continue
            t = np.arange(c.shape[1]) * dt_vis
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(c, axis=0)
                lo, hi = np.nanpercentile(c, BAND, axis=0)
            color = "0.45" if dr else colors[i % len(colors)]
            ax.plot(t, mean, color=color, lw=1.3, ls="--" if dr else "-", label=suite.label(m))
            ax.fill_between(t, lo, hi, color=color, alpha=0.15 if not dr else 0.08, lw=0)
            shown[key].append(mean[np.isfinite(mean) & (mean > 0)])
    for key, ax, ylabel in panels:
        ax.set(xlabel="time [s]", ylabel=ylabel, yscale="log")
        values = np.concatenate(shown[key]) if shown[key] else np.zeros(0)
        if values.size:       # the errors start at 0 (known z_0): don't let that set the scale
            ax.set_ylim(bottom=0.5 * np.percentile(values, 2))
        ax.grid(True, which="both", alpha=0.25)
    axes[0, 0].set_title(f"{scenario}: mean over {n_seeds} seeds, 10-90 % band", fontsize=10)
    axes[0, 0].legend(fontsize=7, loc="lower right")
    ax = axes[1, 1]
    first = next((m for m in methods if m.startswith("bcmhe:")
                  and "truth_poses" in series.get((scenario, m), {})), None)
    if first is not None:
        d = series[(scenario, first)]
        ax.plot(d["true_landmarks"][:, 0], d["true_landmarks"][:, 1], "k+", ms=5,
                label="true landmarks")
        ax.plot(d["landmarks"][:, 0], d["landmarks"][:, 1], ".", color=colors[0], ms=3,
                label="estimated landmarks (2-sigma)")
        for l, P in zip(d["landmarks"], d["landmark_covariances"]):
            if not np.all(np.isfinite(P)):
                continue
            w, V = np.linalg.eigh(0.5 * (P + P.T))
            w = np.maximum(w, 0.0)
            ax.add_patch(Ellipse(l, 4 * np.sqrt(w[1]), 4 * np.sqrt(w[0]),
                                 angle=np.degrees(np.arctan2(V[1, 1], V[0, 1])), fill=False,
                                 lw=0.6, color=colors[0]))
        ax.plot(d["truth_poses"][:, 0], d["truth_poses"][:, 1], "k-", lw=1.0,
                label="true trajectory")
        ax.plot(d["poses"][:, 0], d["poses"][:, 1], "-", color=colors[1], lw=0.9,
                label=f"estimate, {suite.label(first)}")
        ax.set_title(f"sample run (seed {SAMPLE_SEED}), final map", fontsize=10)
    ax.set(xlabel="x1 [m]", ylabel="x2 [m]", aspect="equal")
    ax.grid(True, alpha=0.25)
    ax.legend(fontsize=6, loc="upper left", framealpha=0.8)
    fig.tight_layout()
    for ext in ("png", "svg"):
        tmp = Path(f"{path_stem}.tmp.{ext}")
        fig.savefig(tmp, dpi=90, metadata=None if ext == "png" else {"Date": None})
        os.replace(tmp, f"{path_stem}.{ext}")
    plt.close(fig)


# --- output ------------------------------------------------------------------------------------------------
def _cell(st, fmt="{:.4f}"):
    if st is None:
        return "-"
    return (f"{fmt.format(st['mean'])} / {fmt.format(st['median'])} / {fmt.format(st['worst'])} "
            f"({fmt.format(st['p10'])}-{fmt.format(st['p90'])})")


def format_markdown(summary, claims, config) -> str:
    lines = [f"# Study: {config['seeds']} seeds per row (0..{config['seeds'] - 1})", "",
             f"Command: `{config['command']}`", "",
             "Each cell: mean / median / worst over seeds (10-90 % spread); failed runs left "
             "out. Position / heading errors against the truth of every tick, no alignment; "
             f"final = mean over the last {TAIL:.0%} of the ticks; landmark = mean over the "
             "landmarks in the map. p50 / p99: mean over seeds of each run's per-tick wall "
             "time percentiles.", "",
             "| scenario | estimator | ok / runs | position RMSE [m] | final position [m] | "
             "heading RMSE [rad] | final landmark [m] | pose NEES | p50 / p99 [ms] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s, rows in summary.items():
        for m, r in rows.items():
            timing = "-" if r["p50_ms_mean"] is None else \
                f"{r['p50_ms_mean']:.2f} / {r['p99_ms_mean']:.2f}"
            nees = "-" if r["pose_nees_mean"] is None else suite._nees(r["pose_nees_mean"])
            lines.append(f"| {s} | {r['label']} | {r['ok']} / {r['runs']} | "
                         f"{_cell(r['pos_rmse_m'])} | {_cell(r['final_pos_m'])} | "
                         f"{_cell(r['heading_rmse_rad'])} | {_cell(r['final_landmark_m'])} | "
                         f"{nees} | {timing} |")
    if claims:
        lines += ["", "## The paper's claims, checked", ""]
        lines += [f"- {c['line']}" for c in claims]
    failed = [(s, m, f) for s, rows in summary.items() for m, r in rows.items()
              for f in r["failed"]]
    if failed:
        lines += ["", "## Failed runs", ""]
        lines += [f"- {s} seed {f['seed']} {suite.label(m)}: {f['error']}" for s, m, f in failed]
    return "\n".join(lines) + "\n"


CSV_FIELDS = ("scenario", "seed", "method", "label", "ok", "error", "ticks") + METRICS + (
    "n_landmarks", "pose_nees_mean", "landmark_nees_mean", "p50_ms", "p99_ms", "max_ms",
    "total_s", "wall_s")


def _csv(records) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in records:
        w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_FIELDS})
    return buf.getvalue()


def _series_arrays(series, scenarios, methods, seeds, dt_vis) -> dict:
    arrays = {}
    for s in scenarios:
        arrays[f"{s}/time_s"] = None
        for m in methods:
            d = series.get((s, m))
            if not d:
                continue
            for key, v in d.items():
                arrays[f"{s}/{m}/{key}"] = v
            K = d["pos"].shape[1]
            arrays[f"{s}/time_s"] = np.arange(K) * dt_vis[s]
        if arrays[f"{s}/time_s"] is None:
            del arrays[f"{s}/time_s"]
    return arrays


def _collect(series, rec, seeds_index, n_seeds):
    """Move a record's per-tick series into the study's (seeds, K) arrays; returns them."""
    data = rec.pop("series", None)
    if data is None:
        return None
    d = series.setdefault((rec["scenario"], rec["method"]), {})
    for key in SERIES:
        v = np.asarray(data[key], np.float32)
        if key not in d:
            d[key] = np.full((n_seeds, v.size), np.nan, np.float32)
        d[key][seeds_index[rec["seed"]]] = v
    for key, v in data.items():
        if key not in SERIES:
            d[key] = v
    return data


# --- running ----------------------------------------------------------------------------------------------
def run_jobs_dask(jobs, address: str):
    """Yield the record of every job as it finishes, on the Dask cluster at ``address``."""
    from dask.distributed import Client, as_completed

    with Client(address) as client:
        futures = {}
        for i, job in enumerate(jobs):
            futures[client.submit(suite.run_job, job, pure=False,
                                  key=f"study-{i}-{job.scenario}-{job.seed}-{job.method}")] = job
        for f in as_completed(futures):
            try:
                yield f.result()
            except Exception as e:  # noqa: BLE001  (a lost worker: the run fails, the study goes on)
                yield suite._failed(futures[f], f"{type(e).__name__}: {e}"[:500])


def scaling(counts, duration=20.0, profiles=None, seed=0) -> list:
    """Per-tick wall time of each estimator on circle maps of J landmarks (one process)."""
    rows = []
    for J in counts:
        cfg = load_scenario("circle", overrides={"duration": duration, "landmarks.count": int(J)})
        ticks = Simulator(cfg, seed=seed).run()
        seen = float(np.mean([t.bearings.ids.size for t in ticks]))
        for p in profiles or default_estimators():
            times = []
            for _, e in feed_ticks(ticks, settings_for_scenario(cfg, p, workers=1)):
                times.append(e.timing["total"])
            ms = np.asarray(times[1:]) * 1e3
            rows.append({"J": int(J), "profile": p, "seen": seen, "known": int(len(e.landmark_ids)),
                         "p50_ms": float(np.percentile(ms, 50)),
                         "p99_ms": float(np.percentile(ms, 99))})
    return rows


def _parser(prog):
    p = suite._Parser(prog=prog, description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", nargs="+", default=None, metavar="NAME",
                   help="paper or suite scenario names, 'paper', 'suite', or YAML paths "
                        "(default: paper)")
    p.add_argument("--suite", action="store_true", help="the hard suite (config/suite/)")
    p.add_argument("--seeds", type=int, default=50, help="seeds 0..n-1 (default 50)")
    p.add_argument("--profiles", nargs="+", default=None, metavar="PROFILE",
                   help=f"estimators, of {', '.join(PROFILES)} (default: "
                        f"{' '.join(default_estimators())})")
    p.add_argument("--baselines", nargs="*", default=["dr_inertial"], metavar="METHOD",
                   help=f"of {', '.join(BASELINES)} (default: dr_inertial)")
    p.add_argument("--gtsam", action="store_true", help=f"add {', '.join(GTSAM)}")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated time [s] of every scenario (default: each YAML's)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="worker processes (default: the number of CPUs; 1 = in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDR",
                   help="run on the Dask cluster of this scheduler (tcp://host:8786)")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--out", default="runs/study", help="output directory (default runs/study)")
    p.add_argument("--scaling", type=int, nargs="+", default=None, metavar="J",
                   help="instead: per-tick cost of the estimators on circle maps of J landmarks")
    return p


def main(argv=None, prog: str = "study") -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _parser(prog)
    args = parser.parse_args(argv)
    profiles = list(dict.fromkeys(args.profiles or default_estimators()))
    bad = [p for p in profiles if p not in PROFILES]
    if bad:
        parser.error(f"unknown estimator {bad[0]!r} (profiles: {', '.join(PROFILES)})")
    if args.scaling:
        if min(args.scaling) <= 0:
            parser.error(f"--scaling needs J > 0, got {min(args.scaling)}")
        dur = 20.0 if args.duration is None else args.duration
        print("| J | seen per tick | in the map at the end | estimator | p50 [ms] | p99 [ms] |")
        print("|---|---|---|---|---|---|")
        for r in scaling(args.scaling, dur, profiles):
            print(f"| {r['J']} | {r['seen']:.0f} | {r['known']} | {suite.label('bcmhe:' + r['profile'])}"
                  f" | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} |")
        print(f"\nper-tick wall time of the estimator's step, circle {dur:g} s, seed 0, one process")
        return 0
    if args.seeds <= 0:
        parser.error(f"--seeds must be > 0, got {args.seeds}")
    if args.jobs <= 0:
        parser.error(f"--jobs must be > 0, got {args.jobs}")
    if args.duration is not None and not args.duration > 0:
        parser.error(f"--duration must be > 0, got {args.duration}")
    groups = args.scenarios or (["suite"] if args.suite else ["paper"])
    names = list(dict.fromkeys(n for a in groups for n in suite.GROUPS.get(a, (a,))))
    overrides = () if args.duration is None else (("duration", args.duration),)
    paths, cfgs = {}, {}
    for name in names:
        try:
            paths[name] = suite.resolve_scenario(name)
            cfgs[name] = load_scenario(paths[name], overrides=dict(overrides))
        except (FileNotFoundError, ValueError) as e:
            parser.error(f"scenario {name!r}: {e}")
    baselines = list(dict.fromkeys(args.baselines + (list(GTSAM) if args.gtsam else [])))
    bad = [b for b in baselines if b not in BASELINES]
    if bad:
        parser.error(f"unknown baseline {bad[0]!r} (known: {', '.join(BASELINES)})")
    if args.scheduler is not None:
        try:
            from dask.distributed import Client
        except ImportError:
            parser.error("--scheduler needs dask.distributed (pip install 'dask[distributed]')")
        try:
            Client(args.scheduler, timeout="10s").close()
        except (OSError, TimeoutError, ValueError) as e:
            parser.error(f"--scheduler {args.scheduler!r}: cannot connect: {e}")
    methods = [f"bcmhe:{p}" for p in profiles] + baselines
    out = Path(args.out)
    try:
        suite._check_out(out)
        if not args.no_figures:
            suite._check_out(out / "figures")
    except OSError as e:
        parser.error(f"--out {str(out)!r} is not a writable directory: {e.strerror or e}")

    seeds = list(range(args.seeds))
    jobs = [suite.Job(n, str(paths[n]), overrides, seed, m, series=True,
                      sample=seed == SAMPLE_SEED)
            for n in names for seed in seeds for m in methods]
    cost = {n: c.n_ticks * (1 + c.landmarks.count / 50) for n, c in cfgs.items()}
    weight = {"bcmhe:batch": 2.0}
    order = sorted(jobs, key=lambda j: -cost[j.scenario] * weight.get(
        j.method, suite._COST.get(j.method.split(":")[0], 1.0)))
    rank = {(j.scenario, j.seed, j.method): i for i, j in enumerate(jobs)}
    runner = suite.run_jobs(order, args.jobs) if args.scheduler is None else \
        run_jobs_dask(order, args.scheduler)

    partial = out / "runs.jsonl.partial"
    records, series, n_failed = [], {}, 0
    index = {s: i for i, s in enumerate(seeds)}
    t0 = time.perf_counter()
    with open(partial, "w", encoding="utf-8") as log, \
            tqdm(total=len(jobs), unit="run", disable=not sys.stderr.isatty(),
                 dynamic_ncols=True) as bar:
        for rec in runner:
            data = _collect(series, rec, index, len(seeds))
            if rec["ok"] and data is not None:
                rec.update(series_metrics(data))
            elif not rec["ok"]:
                n_failed += 1
                bar.write(f"FAILED {rec['scenario']} seed {rec['seed']} {rec['method']}: "
                          f"{rec['error']}")
            records.append(suite._clean(rec))
            log.write(json.dumps(records[-1]) + "\n")
            log.flush()
            bar.set_postfix_str(f"failed {n_failed}", refresh=False)
            bar.update()
    records.sort(key=lambda r: rank[(r["scenario"], r["seed"], r["method"])])
    config = {"scenarios": names, "seeds": args.seeds, "methods": methods,
              "profiles": profiles, "duration": args.duration,
              "command": " ".join([f"python -m bcmhe_ros.eval.{prog}"] + argv)}
    summary = summarize(records, names, methods)
    claims = check_claims(records, series, names, methods, seeds)
    md = format_markdown(summary, claims, config)
    dt_vis = {n: cfgs[n].dt_vis for n in names}
    arrays = _series_arrays(series, names, methods, seeds, dt_vis)
    tmp = out / "series.npz.tmp"
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    if not args.no_figures:
        for n in names:
            plot_scenario(n, methods, series, dt_vis[n], out / "figures" / n, args.seeds)
    suite._write(out / "runs.json", json.dumps({"config": config, "runs": records}, indent=1)
                 + "\n")
    suite._write(out / "runs.csv", _csv(records))
    suite._write(out / "summary.json", json.dumps(
        suite._clean({"config": config, "summary": summary, "claims": claims}), indent=1) + "\n")
    suite._write(out / "summary.md", md)
    os.replace(tmp, out / "series.npz")
    partial.unlink()
    print(md)
    print(f"{len(records)} runs, {n_failed} failed, {time.perf_counter() - t0:.0f} s; {out}/"
          f"runs.json, runs.csv, series.npz, summary.json, summary.md"
          f"{'' if args.no_figures else ', figures/'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
