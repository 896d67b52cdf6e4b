"""Speed benchmark: prints the numbers of the README's speed table.

1. Per-tick latency of Algorithm 1 on the circle scenario (N = 10): the wall time of each
   ``BcdMhe.step`` call alone (its ``timing['total']``; simulation, the tick assembler and
   scoring are outside the timed region).
2. The landmark stage alone, (P_k,l,j) for L landmarks seen at once in one synthetic tick,
   at 1 and 2 worker threads, with a check that both give bit-identical estimates.
3. The solver choice: CasADi's IPOPT and sqpmethod against our Gauss-Newton on one problem.

``--dense``: the whole tick of the default estimator and of Algorithm 1 (``paper``, N = 10)
with 100, 300, 1000 and 3000 landmarks seen per tick (the suite's dense map made denser), at
1 and 2 workers: p50/p99 of the tick, the per-stage medians, the speed-up, a check that
the estimates are bit-identical, and this machine's own two-thread speed-up measured between
the runs (``two_thread_scaling``).
``--map-size``: the per-tick cost with 1,000, 10,000 and 100,000 landmarks in the map at the
same ~33 seen per tick (the circle, its map padded at tick 0 with landmarks never seen again),
default profile and ``paper``, and the estimator's memory per mapped landmark.

    python -m bcmhe_ros.eval.benchmark [--scenario circle] [--landmarks 1000] [--repeats 30]
    python -m bcmhe_ros.eval.benchmark --dense [--seen 100 300 1000 3000] [--duration 6]
                                       [--dense-profiles anchored paper] [--rounds 4]
    python -m bcmhe_ros.eval.benchmark --map-size
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import platform
import threading
import time
from typing import Optional

import numpy as np

from sim_ros import Simulator, load_scenario

from ..core.landmark_subproblem import LandmarkStage
from ..core.models import bearing as h
from ..core.settings import DEFAULT_PROFILE, EstimatorSettings, profile
from .evaluation import settings_for_scenario
from .feed import feed_ticks
from .synthetic import synthetic_landmark_tick


def tick_latency(scenario: str, workers: int, seed: int = 0, horizon: int = 10,
                 profile_name: str = DEFAULT_PROFILE):
    """Latency [s] of every BcdMhe.step (its own ``timing['total']``) over one run of
    `scenario` after tick 0, and the landmarks seen per tick."""
    cfg = load_scenario(scenario)
    settings = settings_for_scenario(cfg, profile_name, workers=workers, horizon=horizon)
    ticks = Simulator(cfg, seed=seed).run()     # simulate first: only the estimator is timed
    lat, seen = [], []
    for tick, e in feed_ticks(ticks, settings):
        if tick.k > 0:
            lat.append(e.timing["total"])
            seen.append(tick.bearings.ids.size)
    return np.array(lat), np.array(seen)


STAGES = ("bookkeeping", "solve", "covariance", "landmark_blocks")
"""The default estimator's stages (``TickEstimate.timing``; landmark_blocks is the part of
solve + covariance spread over the workers)."""
ALGORITHM1_STAGES = ("bookkeeping", "landmarks", "state", "arrival_cost")
"""Algorithm 1's stages (``paper``): the landmark subproblems, the state subproblem, the
arrival cost's EKF step; all three spread their per-landmark / per-bearing work over the
workers."""


def _timed_run(ticks, settings, skip: int, keep: bool = True, stages=STAGES):
    """Per-tick stage times [ms] (ticks after the first ``skip``) and the estimates (with
    ``keep``; else the last only). ``step``: the wall time of the whole tick through the
    TickAssembler (its checks, ``BcdMhe``'s fault guard, the estimator)."""
    times, estimates = {k: [] for k in tuple(stages) + ("total", "step")}, []
    feed = iter(feed_ticks(ticks, settings))
    while True:
        t0 = time.perf_counter()
        try:
            tick, e = next(feed)
        except StopIteration:
            break
        wall = time.perf_counter() - t0
        if keep or tick.k == len(ticks) - 1:
            estimates.append((e.pose, e.pose_covariance, e.landmarks, e.landmark_covariances))
        if tick.k > skip:
            for key in times:
                times[key].append((wall if key == "step" else e.timing.get(key, np.nan)) * 1e3)
    return {k: np.array(v) for k, v in times.items()}, estimates


def _identical(a, b) -> bool:
    return len(a) == len(b) and all(np.array_equal(x, y) for ea, eb in zip(a, b)
                                    for x, y in zip(ea, eb))


def dense_ticks(seen: int, duration: float, seed: int = 0):
    """The suite's dense map with ~``seen`` landmarks in view per tick (5.2 x seen in the map)."""
    from .suite import resolve_scenario
    cfg = load_scenario(resolve_scenario("dense"),
                        overrides={"landmarks.count": int(round(5.2 * seen)), "duration": duration})
    return cfg, Simulator(cfg, seed=seed).run()


def two_thread_scaling(work: int = 24, size: int = 1 << 20) -> float:
    """This machine's own two-thread speed-up right now: ``work`` SHA-256 hashes of ``size``
    bytes (hashlib releases the GIL, no memory traffic to speak of) on the calling thread, then
    split between it and one other thread, as ``core.worker_pool`` splits a stage. About 30 ms.
    A 2-core VM whose second core is busy elsewhere, or not scheduled, shows it here: the
    ceiling of any worker speed-up measured at the same time."""
    buf = bytes(size)

    def hashes(n):
        for _ in range(n):
            hashlib.sha256(buf).digest()

    t0 = time.perf_counter()
    hashes(work)
    one = time.perf_counter() - t0
    other = threading.Thread(target=hashes, args=(work - work // 2,))
    t0 = time.perf_counter()
    other.start()
    hashes(work // 2)
    other.join()
    return one / (time.perf_counter() - t0)


def dense_tick_table(seen_counts, duration: float, repeats: int = 2,
                     profile_name: str = DEFAULT_PROFILE, horizon: Optional[int] = None,
                     stages=STAGES):
    """Rows of the --dense table. Each configuration runs ``repeats`` times, interleaved
    (1, 2, 1, 2 workers), and each tick's time is the smallest over the repeats (the VM's
    speed drifts between runs). Each row also carries :func:`two_thread_scaling` measured
    before and after every run (the machine's own ceiling meanwhile)."""
    rows = []
    for seen in seen_counts:
        cfg, ticks = dense_ticks(seen, duration)
        n_seen = np.mean([t.bearings.ids.size for t in ticks[1:]])
        skip = horizon or profile(profile_name).horizon       # after the window has filled
        runs = {1: [], 2: []}
        probes = [two_thread_scaling()]
        for _ in range(repeats):
            for workers in (1, 2):
                runs[workers].append(_timed_run(
                    ticks, settings_for_scenario(cfg, profile_name, workers=workers,
                                                 max_frame_points=10 ** 6,
                                                 **({"horizon": horizon} if horizon else {})),
                    skip, stages=stages))
                probes.append(two_thread_scaling())
        out = {}
        for workers, rs in runs.items():
            best = {k: np.min([r[0][k] for r in rs], axis=0) for k in rs[0][0]}
            out[workers] = best
        identical = all(_identical(runs[1][0][1], r[1]) for w in (1, 2) for r in runs[w])
        rows.append((n_seen, out, identical, np.array(probes)))
    return rows


def map_size_table(sizes=(1000, 10000, 100000), profiles=(DEFAULT_PROFILE, "paper"),
                   duration: float = 30.0, repeats: int = 3):
    """Per-tick cost [ms] (p50, p99) at the same landmarks seen, with ``size`` landmarks in the
    map: the circle's tick 0 also 'sees' size - 100 extra landmarks (unit bearings spread over
    the circle) that are never seen again; ticks after 2N are timed (``timing['total']``, which
    includes handing out the map with the estimate, and the whole step through the
    TickAssembler and the fault guard). The sizes run interleaved, ``repeats`` rounds, each
    tick's best over them, so the VM's drift falls on every size alike. Also the estimator's
    memory per mapped landmark: traced allocations (``tracemalloc``, an untimed run) after
    2N + 5 ticks, the difference between the largest and the smallest map over their
    difference in size."""
    cfg = load_scenario("circle", overrides={"duration": duration})
    ticks = Simulator(cfg, seed=0).run()
    rows = []
    for name in profiles:
        settings = settings_for_scenario(cfg, name, max_frame_points=10 ** 6)  # tick 0: the pad
        skip = 2 * settings.horizon + 1
        feeds = {}
        for size in sizes:
            t0 = ticks[0]
            extra = size - cfg.landmarks.count
            ang = np.linspace(-np.pi, np.pi, extra, endpoint=False)
            ids = np.concatenate([t0.bearings.ids, 10 ** 6 + np.arange(extra)])
            Y = np.concatenate([t0.bearings.bearings, np.stack([np.cos(ang), np.sin(ang)], 1)])
            first = dataclasses.replace(t0, bearings=dataclasses.replace(t0.bearings, ids=ids,
                                                                         bearings=Y))
            feeds[size] = [first] + list(ticks[1:])
        best, step, n_map = {}, {}, {}
        for _ in range(repeats):
            for size in sizes:
                times, est = _timed_run(feeds[size], settings, skip, keep=False)
                best[size] = np.minimum(best.get(size, np.inf), times["total"])
                step[size] = np.minimum(step.get(size, np.inf), times["step"])
                n_map[size] = est[-1][2].shape[0]
                del est
        memory = {size: _traced_bytes(feeds[size][:skip + 5], settings) for size in sizes}
        seen = np.mean([t.bearings.ids.size for t in ticks[skip + 1:]])
        for size in sizes:
            rows.append((name, size, n_map[size], seen, np.percentile(best[size], 50),
                         np.percentile(best[size], 99), np.percentile(step[size], 50),
                         np.percentile(step[size], 99)))
        lo, hi = min(sizes), max(sizes)
        rows.append((name, "bytes per landmark", (memory[hi] - memory[lo]) / (hi - lo)))
    return rows


def _traced_bytes(ticks, settings) -> int:
    """Bytes allocated and still held while the estimator is at the last of ``ticks``."""
    import gc
    import tracemalloc
    gc.collect()
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        held = 0
        for i, (_, e) in enumerate(feed_ticks(ticks, settings)):
            if i == len(ticks) - 1:
                gc.collect()
                held = tracemalloc.get_traced_memory()[0] - base
        return held
    finally:
        tracemalloc.stop()


def landmark_stage_time(n_landmarks: int, workers: int, repeats: int, settings: EstimatorSettings,
                        rounds: int = 7):
    """Best over `rounds` of the mean wall time [s] of LandmarkStage.solve over `repeats` calls
    for one synthetic tick (best-of: this shared VM's speed varies), and its result."""
    args = synthetic_landmark_tick(n_landmarks, settings.horizon + 1)
    stage = LandmarkStage(settings.landmark_iterations, settings.max_landmark_step,
                          settings.chunk_size, workers, settings.horizon + 1,
                          settings.compile_functions)
    try:
        out = stage.solve(*args)           # first call outside the timing
        best = np.inf
        for _ in range(rounds):
            t = time.perf_counter()
            for _ in range(repeats):
                stage.solve(*args)
            best = min(best, (time.perf_counter() - t) / repeats)
    finally:
        stage.close()
    return best, out


def solver_choice(n_landmarks: int = 30, window: int = 11, iterations: int = 3):
    """Wall time per landmark subproblem [us] of CasADi's NLP solvers and of ours, same problem.

    IPOPT and sqpmethod (qrqp) are given the same (P_k,l,j) cost with exact derivatives and
    `iterations` iterations (IPOPT also to convergence); ours is the unrolled Gauss-Newton of
    landmark_subproblem, compiled and batched as the estimator runs it.
    """
    import casadi as ca

    p0, pm, pi, Z, Y, A, Rinv = synthetic_landmark_tick(n_landmarks, window, seed=1)
    p = ca.SX.sym("p", 2)
    par = ca.SX.sym("par", 6 + 5 * window)
    Pi = ca.reshape(par[2:6], 2, 2)
    Zs = ca.reshape(par[6:6 + 3 * window], 3, window)
    Ys = ca.reshape(par[6 + 3 * window:], 2, window)
    cost = (p - par[0:2]).T @ Pi @ (p - par[0:2])
    for w in range(window):
        r = Ys[:, w] - h(Zs[:, w], p)
        cost += r.T @ Rinv @ r
    nlp = {"x": p, "p": par, "f": cost}
    quiet = {"print_time": False}
    candidates = {
        f"IPOPT, {iterations} iterations": ("ipopt", {**quiet, "ipopt.print_level": 0, "ipopt.sb": "yes",
                                                      "ipopt.max_iter": iterations}),
        "IPOPT, to convergence": ("ipopt", {**quiet, "ipopt.print_level": 0, "ipopt.sb": "yes"}),
        f"sqpmethod + qrqp, {iterations} iterations": (
            "sqpmethod", {**quiet, "qpsol": "qrqp", "print_header": False, "print_iteration": False,
                          "print_status": False, "max_iter": iterations,
                          "qpsol_options": {"print_iter": False, "print_header": False}}),
    }
    out = {}
    for label, (plugin, opts) in candidates.items():
        solver = ca.nlpsol("landmark_nlp", plugin, nlp, opts)
        t = time.perf_counter()
        for i in range(n_landmarks):
            solver(x0=p0[i], p=np.concatenate([pm[i], pi[i].ravel(order="F"), Z.ravel(order="F"),
                                               Y[i].T.ravel(order="F")]))
        out[label] = (time.perf_counter() - t) / n_landmarks * 1e6
    stage = LandmarkStage(iterations, 1.0, 64, 1, window, True)
    stage.solve(p0, pm, pi, Z, Y, A, Rinv)
    t = time.perf_counter()
    for _ in range(50):
        stage.solve(p0, pm, pi, Z, Y, A, Rinv)
    out[f"ours: unrolled Gauss-Newton, {iterations} iterations, compiled, batched"] = \
        (time.perf_counter() - t) / 50 / n_landmarks * 1e6
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(prog="benchmark", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default="circle", help="scenario for the tick latency")
    parser.add_argument("--landmarks", type=int, default=1000, help="landmarks seen at once")
    parser.add_argument("--repeats", type=int, default=30, help="repetitions of the landmark stage")
    parser.add_argument("--horizon", type=int, default=10, help="N of the tick-latency rows "
                        "(the default profile also runs at its own N) and the landmark stage")
    parser.add_argument("--dense", action="store_true",
                        help="whole-tick cost of the default estimator and of Algorithm 1 at "
                             "many landmarks seen")
    parser.add_argument("--dense-profiles", nargs="+", default=[DEFAULT_PROFILE, "paper"],
                        choices=[DEFAULT_PROFILE, "paper"],
                        help="which --dense tables: the default estimator, Algorithm 1 (paper)")
    parser.add_argument("--seen", type=int, nargs="+", default=[100, 300, 1000, 3000],
                        help="landmarks seen per tick for --dense")
    parser.add_argument("--duration", type=float, default=6.0,
                        help="simulated seconds per --dense run")
    parser.add_argument("--rounds", type=int, default=4,
                        help="--dense: interleaved rounds (1, 2, 1, 2, ... workers); each tick "
                             "is timed at its best over them (the VM's speed drifts)")
    parser.add_argument("--map-size", action="store_true",
                        help="per-tick cost with 1,000 and 10,000 landmarks in the map")
    args = parser.parse_args(argv)
    try:
        load_scenario(args.scenario)
    except (OSError, ValueError) as e:
        parser.exit(2, f"benchmark: --scenario {args.scenario}: {' '.join(str(e).split())}\n")

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}")
    if args.dense:
        n = profile(DEFAULT_PROFILE).horizon
        tables = [(f"default profile ({DEFAULT_PROFILE}, N = {n})", DEFAULT_PROFILE, None,
                   STAGES, "bookkeeping | solve | covariance | of which landmark blocks"),
                  (f"Algorithm 1 (paper, N = {args.horizon})", "paper", args.horizon,
                   ALGORITHM1_STAGES, "bookkeeping | landmark subproblems | state subproblem | "
                   "arrival cost")]
        for title, name, horizon, stages, header in tables:
            if name not in args.dense_profiles:
                continue
            print(f"\n## Whole tick, {title}, dense map, {args.duration:g} s runs (ticks "
                  f"after the window filled; each tick's best of {args.rounds} interleaved "
                  f"rounds; stages are medians [ms])\n")
            print(f"| seen per tick | workers | p50 [ms] | p99 [ms] | {header} | "
                  "speed-up (p50) | bit-identical | machine's own 2-thread speed-up "
                  "meanwhile, min / median / max |")
            print("|---|---|---|---|---|---|---|---|---|---|---|")
            for n_seen, out, identical, probes in dense_tick_table(args.seen, args.duration,
                                                           repeats=args.rounds,
                                                           profile_name=name, horizon=horizon,
                                                           stages=stages):
                p1 = np.percentile(out[1]["total"], 50)
                probe = (f"{probes.min():.2f} / {np.median(probes):.2f} / "
                         f"{probes.max():.2f}x")
                for workers in (1, 2):
                    t = out[workers]
                    p50 = np.percentile(t["total"], 50)
                    med = " | ".join(f"{np.median(t[k]):.2f}" for k in stages)
                    print(f"| {n_seen:.0f} | {workers} | {p50:.2f} | "
                          f"{np.percentile(t['total'], 99):.2f} | {med} | {p1 / p50:.2f}x | "
                          f"{identical} | {probe} |", flush=True)
        return 0
    if args.map_size:
        print("\n## Map size: the same landmarks seen, more in the map (circle, 1 worker; sizes "
              "interleaved, each tick's best of 3 rounds; per-tick time including the "
              "estimate's hand-out)\n",
              flush=True)
        print("| profile | landmarks in the map | seen per tick | p50 [ms] | p99 [ms] | "
              "p50 / p99 vs the smallest map | whole step p50 / p99 [ms] | whole step p50 vs "
              "the smallest map |")
        print("|---|---|---|---|---|---|---|---|")
        rows = map_size_table()
        first, memory = {}, {}
        for row in rows:
            if row[1] == "bytes per landmark":
                memory[row[0]] = row[2]
                continue
            name, size, n_map, seen, p50, p99, s50, s99 = row
            base = first.setdefault(name, (p50, p99, s50))
            print(f"| {name} | {n_map} | {seen:.1f} | {p50:.2f} | {p99:.2f} | "
                  f"{p50 / base[0]:.2f}x / {p99 / base[1]:.2f}x | {s50:.2f} / {s99:.2f} | "
                  f"{s50 / base[2]:.2f}x |", flush=True)
        print("\n(p50 / p99: the estimator's own time, TickEstimate.timing['total']; whole "
              "step: the tick through the TickAssembler, with BcdMhe's fault guard.)")
        print()
        for name, b in memory.items():
            print(f"{name}: estimator memory per mapped landmark {b:.0f} bytes (tracemalloc)")
        return 0
    print(f"\n## Per visual tick, {args.scenario} (BcdMhe.step wall time)\n")
    print("| profile | N | workers | ticks | landmarks seen per tick (mean) | p50 [ms] | p99 [ms] "
          "| max [ms] |")
    print("|---|---|---|---|---|---|---|---|")
    own_n = profile(DEFAULT_PROFILE).horizon
    rows = [(DEFAULT_PROFILE, args.horizon, 1), (DEFAULT_PROFILE, args.horizon, 2)]
    rows += [(DEFAULT_PROFILE, own_n, 1)] if own_n != args.horizon else []
    rows += [("paper", args.horizon, 1), ("paper", args.horizon, 2)]
    for name, n, workers in rows:
        lat, seen = tick_latency(args.scenario, workers, horizon=n, profile_name=name)
        ms = lat * 1e3
        print(f"| {name} | {n} | {workers} | {ms.size} | {seen.mean():.1f} | "
              f"{np.percentile(ms, 50):.2f} | {np.percentile(ms, 99):.2f} | {ms.max():.2f} |")

    settings = EstimatorSettings(horizon=args.horizon)
    print(f"\n## Landmark stage alone: {args.landmarks} landmarks seen in one tick, "
          f"window {args.horizon + 1}, {settings.landmark_iterations} Gauss-Newton iterations, "
          f"chunks of {settings.chunk_size}, compiled: {settings.compile_functions}\n")
    print("| workers | best-of-7 mean [ms] | per landmark [us] | speed-up |")
    print("|---|---|---|---|")
    base = None
    ref = None
    for workers in (1, 2):
        t, out = landmark_stage_time(args.landmarks, workers, args.repeats, settings)
        base = base or t
        if ref is None:
            ref = out
        identical = np.array_equal(ref, out)
        print(f"| {workers} | {t * 1e3:.2f} | {t / args.landmarks * 1e6:.1f} | {base / t:.2f}x |"
              + ("" if identical else "  <- NOT bit-identical to 1 worker!"))
    print(f"\nestimates bit-identical across worker counts: {identical}")

    print("\n## Solver choice for (P_k,l,j): wall time per landmark subproblem\n")
    print("| solver | us per subproblem |")
    print("|---|---|")
    for label, us in solver_choice(window=args.horizon + 1).items():
        print(f"| {label} | {us:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
