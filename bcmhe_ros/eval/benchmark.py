"""Speed benchmark: prints the numbers of the README's speed table.

1. Per-tick latency of Algorithm 1 on the circle scenario (N = 10): the wall time of each
   ``BcdMhe.step`` call alone (its ``timing['total']``; simulation, the tick assembler and
   scoring are outside the timed region).
2. The landmark stage alone, (P_k,l,j) for L landmarks seen at once in one synthetic tick,
   at 1 and 2 worker threads, with a check that both give bit-identical estimates.
3. The solver choice: CasADi's IPOPT and sqpmethod against our Gauss-Newton on one problem.

    python -m bcmhe_ros.eval.benchmark [--scenario circle] [--landmarks 1000] [--repeats 30]
"""
from __future__ import annotations

import argparse
import os
import platform
import time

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
    args = parser.parse_args(argv)

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}")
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
