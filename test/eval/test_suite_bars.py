"""The default profile on the hard suite (config/suite), against dead reckoning on the same
measurements: the bars of the accuracy work that it meets, on fewer seeds than the study.

The full study with GTSAM is the benchmark command (README, "Results on the hard suite"):
``python -m bcmhe_ros.eval.peers --suite --seeds 10``. Here, on fewer seeds: two of the
multi-loop circle (where re-entered landmarks matter most), two of the sparse map, one of each
corridor and one of double noise. On these runs our position RMSE is 0.11-0.39x inertial dead
reckoning's and heading 0.04-0.15x, so 0.6x catches a regression of the method on these
seeds (it is not the per-seed bar, which the default misses on 3 of 180 seeds, README); the
per-quarter pose NEES, averaged over a scenario's seeds here, lies between 1.09 and 4.71, the
bar is [1, 6]. Final map error: 0.05 m,
0.10 m on the straight corridor (2x iSAM2's mean there, 0.050 m on seeds 0-3; ours on seed
0 is 0.038 m). Not asserted here: the dense map's NEES, in [1, 6] only on average over many
seeds (on seed 0 its late quarters are near 20, on seed 1 below 3), and a dense run is the
costliest of the suite.
"""
import functools

import numpy as np
import pytest

from bcmhe_ros.core.settings import DEFAULT_PROFILE
from bcmhe_ros.eval import suite

RUNS = {"circle3": (0, 1), "sparse": (0, 1), "corridor_snake": (0,), "corridor_straight": (0,),
        "double_noise": (0,)}
MAP_ERROR = {"corridor_straight": 0.10}                 # [m]; 0.05 elsewhere


@functools.lru_cache(maxsize=None)
def record(scenario, seed, method):
    job = suite.Job(scenario, str(suite.resolve_scenario(scenario)), (), seed, method)
    r = suite.run_job(job)
    assert r["ok"], r.get("error")
    return r


def ours(scenario, seed):
    return record(scenario, seed, f"bcmhe:{DEFAULT_PROFILE}")


@pytest.mark.parametrize("scenario, seed", [(s, k) for s, seeds in RUNS.items() for k in seeds])
def test_default_beats_inertial_dead_reckoning_by_far(scenario, seed):
    r, dr = ours(scenario, seed), record(scenario, seed, "dr_inertial")
    assert r["pos_rmse_m"] < 0.6 * dr["pos_rmse_m"], (r["pos_rmse_m"], dr["pos_rmse_m"])
    assert r["heading_rmse_rad"] < 0.6 * dr["heading_rmse_rad"], \
        (r["heading_rmse_rad"], dr["heading_rmse_rad"])
    assert r["n_landmarks"] == len(suite_landmarks(scenario))
    assert r["landmark_err_m"] < MAP_ERROR.get(scenario, 0.05), r["landmark_err_m"]


def suite_landmarks(scenario):
    from sim_ros import Simulator, load_scenario
    return Simulator(load_scenario(suite.resolve_scenario(scenario)), seed=0).landmark_ids


@pytest.mark.parametrize("scenario", RUNS)
def test_default_pose_covariance_is_consistent_in_every_quarter(scenario):
    q = np.mean([ours(scenario, k)["pose_nees_quarters"] for k in RUNS[scenario]], axis=0)
    assert np.all((q > 1.0) & (q < 6.0)), q
    ln = np.mean([ours(scenario, k)["landmark_nees_mean"] for k in RUNS[scenario]])
    assert 0.3 < ln < 6.0, ln
