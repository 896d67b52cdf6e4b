"""Golden regression: a short fixed-seed run of each profile against stored estimates.

Any change that moves an estimate by more than rounding fails here. An intended change of the
estimator regenerates the file on purpose, and says why in its commit:

    .venv/bin/python test/core/test_golden.py --regenerate
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
GOLDEN = HERE.parent / 'data' / 'golden.npz'
RUNS = {'anchored': dict(), 'paper': dict(), 'consistent': dict()}
SCENARIO, SEED, DURATION = 'circle', 5, 6.0
TOLERANCE = dict(rtol=1e-7, atol=1e-7)
"""Rounding differs between CPUs (OpenBLAS picks its kernels by CPU) and grows through the
nonlinear solves: the stored run, made on another machine, differs here by up to 1.5e-9 (m,
consistent's landmarks), 1.8e-11 for the default's poses; 1e-12 failed on a new machine. 1e-7
is 60x that and far below what a change of the estimator moves (conditional_inflation 2.01
instead of 2: poses 2.5e-5 m, landmarks 8.5e-4 m)."""


def run(profile_name: str) -> dict:
    from bcmhe_ros.eval.evaluation import settings_for_scenario
    from bcmhe_ros.eval.feed import feed_ticks
    from sim_ros import Simulator, load_scenario

    cfg = load_scenario(SCENARIO, {'duration': DURATION})
    poses, covs = [], []
    for _, e in feed_ticks(Simulator(cfg, seed=SEED).ticks(),
                           settings_for_scenario(cfg, profile_name, **RUNS[profile_name])):
        poses.append(e.pose)
        covs.append(e.pose_covariance)
    return {f'{profile_name}/poses': np.array(poses),
            f'{profile_name}/pose_covariances': np.array(covs),
            f'{profile_name}/landmark_ids': e.landmark_ids,
            f'{profile_name}/landmarks': e.landmarks,
            f'{profile_name}/landmark_covariances': e.landmark_covariances}


@pytest.mark.parametrize('profile_name', list(RUNS))
def test_estimates_equal_the_stored_golden_run(profile_name):
    stored = np.load(GOLDEN)
    for key, value in run(profile_name).items():
        np.testing.assert_allclose(value, stored[key], err_msg=key, **TOLERANCE)


if __name__ == '__main__':
    if sys.argv[1:] != ['--regenerate']:
        sys.exit('usage: test_golden.py --regenerate   (rewrites ' + str(GOLDEN) + ')')
    sys.path.insert(0, str(HERE.parents[1]))
    data = {}
    for name in RUNS:
        data.update(run(name))
    np.savez_compressed(GOLDEN, **data)
    print(f'wrote {GOLDEN}: ' + ', '.join(f'{k} {v.shape}' for k, v in data.items()))
