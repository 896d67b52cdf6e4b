"""The estimators end to end on the paper's scenarios: accuracy against ground truth,
determinism, SPD. 'anchored' is the default (core.anchored_mhe); 'paper' and 'consistent' are
the paper's Algorithm 1 (core.algorithm). The harder suite's bars are in test_suite_bars.py.

Unit-level behaviour of BcdMhe (wiring, bad input, settings) is in test/core/test_algorithm.py.

Thresholds come from the Monte Carlo in the README (`python -m bcmhe_ros.eval.monte_carlo`): each is
the worst value seen over its seeds with a margin, and far from what a broken estimator gives.
"""
import functools

import numpy as np
import pytest

from bcmhe_ros.core.window_landmarks import BLOCK, PARALLEL_MIN_BLOCKS
from bcmhe_ros.eval.evaluation import run_scenario, run_ticks, settings_for_scenario
from bcmhe_ros.eval.feed import feed_ticks
from bcmhe_ros.eval.suite import resolve_scenario
from sim_ros import Simulator, load_scenario


def simulate(scenario, seed=0, **overrides):
    cfg = load_scenario(scenario, overrides=overrides or None)
    sim = Simulator(cfg, seed=seed)
    truth = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    return cfg, sim.run(), truth


@pytest.mark.parametrize("profile_name", ["anchored", "paper", "consistent"])
def test_noise_free_data_recovers_trajectory_and_map(profile_name):
    cfg, ticks, truth = simulate("circle", noise_scale=0.0, duration=40.0)
    r = run_ticks(ticks, truth, settings_for_scenario(cfg, profile_name))
    s = r.summary()
    # Increments and bearings are exact, odometry exact up to the zero-order hold. What is
    # left is the error of the first seconds (landmarks initialised at a nominal depth) that
    # the arrival-cost priors carry on: small with the parallax gate, ~2 cm without (README).
    tol = NOISE_FREE_TOLERANCE[profile_name]
    assert s["max_position_error_m"] < 2 * tol, s
    assert s["final_position_error_m"] < tol, s
    assert s["final_heading_error_rad"] < tol, s
    assert s["final_landmark_error_m"] < tol, s
    assert s["landmarks_known"] == len(truth)


NOISE_FREE_TOLERANCE = {"anchored": 0.005, "paper": 0.04, "consistent": 0.005}
"""anchored measured: max 2.6 mm, final 2.0 mm position / 2.7e-5 rad / 2.0 mm landmarks."""


def test_noise_free_paper_profile_with_parallax_gate_is_tight():
    cfg, ticks, truth = simulate("circle", noise_scale=0.0, duration=40.0)
    s = run_ticks(ticks, truth, settings_for_scenario(cfg, "paper", state_landmark_min_age=20)).summary()
    assert s["final_position_error_m"] < 0.005 and s["final_landmark_error_m"] < 0.005, s


@functools.lru_cache(maxsize=None)
def circle_runs(profile_name):
    cfg = load_scenario("circle")
    return [run_scenario("circle", seed=seed, settings=settings_for_scenario(cfg, profile_name)).summary()
            for seed in CIRCLE_SEEDS]


CIRCLE_SEEDS = (0, 1, 2)
# Monte Carlo, 10 seeds (README): worst final position error 0.179 m (paper) / 0.115 m
# (consistent); worst final mean landmark error 0.160 / 0.094 m; wheel dead reckoning ends
# 0.675 m off on average. A broken arrival cost or subproblem gives errors of metres.
# anchored, seeds 0-2: final position 4.3 / 9.1 / 6.0 mm, final landmark error 10 / 11 / 14 mm.
POSITION_BOUND = {"anchored": 0.03, "paper": 0.3, "consistent": 0.2}
LANDMARK_BOUND = {"anchored": 0.04, "paper": 0.3, "consistent": 0.15}


@pytest.mark.parametrize("profile_name", ["anchored", "paper", "consistent"])
def test_circle_converges_well_below_wheel_dead_reckoning(profile_name):
    runs = circle_runs(profile_name)
    for s in runs:
        assert s["final_landmark_error_m"] < LANDMARK_BOUND[profile_name], s
        assert s["final_position_error_m"] < POSITION_BOUND[profile_name], s
        assert s["final_heading_error_rad"] < 0.1, s
        assert s["final_position_error_m"] < s["dr_odometry_final_position_error_m"], s
    final = np.mean([s["final_position_error_m"] for s in runs])
    dead_reckoning = np.mean([s["dr_odometry_final_position_error_m"] for s in runs])
    assert final < 0.4 * dead_reckoning, (final, dead_reckoning)


def test_landmark_error_converges_from_its_initialisation():
    cfg, ticks, truth = simulate("circle", seed=4)
    r = run_ticks(ticks, truth, settings_for_scenario(cfg))
    n = r.landmark_error.size
    early = np.nanmean(r.landmark_error[5:n // 20])
    late = r.landmark_error[n // 2:]
    assert np.nanmax(late) < 0.3 * early, (early, np.nanmax(late))


def test_pose_covariance_is_consistent_for_anchored_and_consistent_and_paper_is_not():
    """Mean NEES of the pose (3 dof) is of order 3 for 'anchored' (seeds 0-2: 1.5 / 2.5 / 4.1)
    and 'consistent', and >> 3 for 'paper'."""
    nees = {p: np.mean([s["mean_pose_nees"] for s in circle_runs(p)])
            for p in ("anchored", "paper", "consistent")}
    assert all(1.0 < s["mean_pose_nees"] < 6.0 for s in circle_runs("anchored")), nees
    assert 0.5 < nees["consistent"] < 30.0, nees
    assert nees["paper"] > 100.0, nees


def test_snake_mean_state_error_below_straight():
    """The paper's claim (paper profile): wiggling excites the bearings, lowering the state error.

    Monte Carlo, 10 seeds: mean position error 0.062 m (snake) vs 0.074 m (straight)."""
    errs = {}
    for scenario in ("straight", "snake"):
        cfg = load_scenario(scenario)
        errs[scenario] = np.mean([run_scenario(scenario, seed=seed,
                                               settings=settings_for_scenario(cfg, "paper"))
                                  .summary()["mean_position_error_m"] for seed in range(SNAKE_SEEDS)])
    assert errs["snake"] < errs["straight"], errs


SNAKE_SEEDS = 6


@pytest.mark.parametrize("profile_name", ["anchored", "paper"])
def test_results_are_bit_identical_for_any_worker_count_and_repeated_runs(profile_name):
    cfg, ticks, truth = simulate("circle", duration=15.0)

    def run(workers):
        out = []
        run_ticks(ticks, truth, settings_for_scenario(cfg, profile_name, workers=workers,
                                                      chunk_size=8),
                  on_estimate=lambda t, e: out.append((e.pose, e.pose_covariance, e.landmarks,
                                                       e.landmark_covariances)))
        return out

    a, b, c = run(1), run(2), run(1)
    assert len(a) == len(ticks)
    for x, y, z in zip(a, b, c):
        for u, v, w in zip(x, y, z):
            assert np.array_equal(u, v) and np.array_equal(u, w)


def test_arrival_cost_covariances_stay_symmetric_positive_definite_over_a_long_run():
    cfg, ticks, truth = simulate("circle", duration=300.0, **{"trajectory.radius": 2.0})
    worst = {"pose": np.inf, "landmark": np.inf, "asym": 0.0}

    def check(tick, e):
        worst["pose"] = min(worst["pose"], np.linalg.eigvalsh(e.pose_covariance).min())
        if e.landmark_covariances.size:
            worst["landmark"] = min(worst["landmark"], np.linalg.eigvalsh(e.landmark_covariances).min())
        worst["asym"] = max(worst["asym"], np.abs(e.pose_covariance - e.pose_covariance.T).max(),
                            np.abs(e.landmark_covariances - np.swapaxes(e.landmark_covariances, 1, 2)).max())

    run_ticks(ticks, truth, settings_for_scenario(cfg), on_estimate=check)
    assert len(ticks) == 3001
    assert worst["pose"] > 0 and worst["landmark"] > 0, worst
    assert worst["asym"] == 0.0, worst


def test_smoothed_window_variant_changes_the_landmark_inputs_and_stays_accurate():
    cfg, ticks, truth = simulate("circle", seed=1, duration=30.0)
    runs = {mode: run_ticks(ticks, truth, settings_for_scenario(cfg, "paper", window_states=mode))
            for mode in ("filtered", "smoothed")}
    assert not np.array_equal(runs["filtered"].estimated_poses, runs["smoothed"].estimated_poses)
    for r in runs.values():
        s = r.summary()
        assert s["final_position_error_m"] < 0.3 and s["final_landmark_error_m"] < 0.3, s


def test_dense_run_is_bit_identical_for_1_2_3_workers():
    """~1100 landmarks seen per tick (the landmark work runs over the workers from
    PARALLEL_MIN_BLOCKS blocks): every estimate of a whole run equal bit for bit whatever the
    number of workers."""
    cfg = load_scenario(resolve_scenario("dense"),
                        overrides={"landmarks.count": 5800, "duration": 2.5})
    ticks = Simulator(cfg, seed=2).run()
    assert np.mean([t.bearings.ids.size for t in ticks]) > BLOCK * PARALLEL_MIN_BLOCKS
    runs = []
    for workers in (1, 2, 3):
        runs.append([(e.pose, e.pose_covariance, e.landmarks, e.landmark_covariances)
                     for _, e in feed_ticks(ticks, settings_for_scenario(
                         cfg, workers=workers, max_frame_points=10 ** 6))])
    assert len(runs[0]) == len(ticks)
    for other in runs[1:]:
        for x, y in zip(runs[0], other):
            assert all(np.array_equal(u, v) for u, v in zip(x, y))


@pytest.mark.parametrize("profile_name", ["paper", "consistent"])
def test_algorithm1_dense_run_is_bit_identical_for_1_2_3_workers(profile_name):
    """Algorithm 1 with ~1100 landmarks seen per tick: the landmark subproblems, the state
    subproblem's bearing chunks (~12,000 window bearings) and the arrival cost's corrections
    (from 2 chunks) all run over the workers; every estimate equal bit for bit whatever their
    number (``consistent`` adds the landmark-inflated bearing weights)."""
    from bcmhe_ros.core import arrival_cost, state_subproblem
    cfg = load_scenario(resolve_scenario("dense"),
                        overrides={"landmarks.count": 5800, "duration": 2.5})
    ticks = Simulator(cfg, seed=2).run()
    seen = np.mean([t.bearings.ids.size for t in ticks])
    assert seen > arrival_cost.CHUNK * arrival_cost.PARALLEL_MIN_CHUNKS
    assert seen > state_subproblem.BIG_MIN and 11 * seen >= state_subproblem.PARALLEL_MIN_ROWS
    runs = []
    for workers in (1, 2, 3):
        runs.append([(e.pose, e.pose_covariance, e.landmarks, e.landmark_covariances)
                     for _, e in feed_ticks(ticks, settings_for_scenario(
                         cfg, profile_name, workers=workers, max_frame_points=10 ** 6))])
    assert len(runs[0]) == len(ticks)
    for other in runs[1:]:
        for x, y in zip(runs[0], other):
            assert all(np.array_equal(u, v) for u, v in zip(x, y))
    truth = np.array([t.truth.pose for t in ticks])
    err = np.linalg.norm(np.array([r[0][:2] for r in runs[0]]) - truth[:, :2], axis=1)
    assert err.max() < 0.05, err.max()                 # and the run is a real estimate


def test_inflation_grows_with_the_window_landmarks_only_above_inflation_landmarks():
    """dense (~118 landmarks in the window): with inflation_landmarks above that count the
    run is bit-identical to a fixed conditional_inflation (0); with the default (40) the
    conditionals are widened by sqrt(L / 40), so once they are handed on (every N ticks) the
    pose covariance is larger than with the fixed beta (measured: 1.24x the trace over the second
    half), and the run stays accurate (max error 1.1 cm)."""
    cfg = load_scenario(resolve_scenario("dense"), overrides={"duration": 8.0})
    sim = Simulator(cfg, seed=0)
    ticks = sim.run()
    truth = np.array([t.truth.pose for t in ticks])

    def run(**changes):
        return [(e.pose.copy(), np.array(e.pose_covariance)) for _, e in
                feed_ticks(ticks, settings_for_scenario(cfg, **changes))]

    fixed, above, default = run(inflation_landmarks=0.0), run(inflation_landmarks=1e6), run()
    assert settings_for_scenario(cfg).inflation_landmarks == 40.0
    assert all(np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
               for a, b in zip(fixed, above))
    late = slice(len(ticks) // 2, None)
    tr = lambda r: np.mean([np.trace(P[:2, :2]) for _, P in r[late]])   # noqa: E731
    assert tr(default) > 1.1 * tr(fixed), (tr(default), tr(fixed))
    err = np.linalg.norm(np.array([p for p, _ in default])[:, :2] - truth[:, :2], axis=1)
    assert err.max() < 0.05, err.max()
