"""The peers we compare against are themselves correct: checked on short runs."""
import functools

import numpy as np
import pytest

import gtsam
from gtsam.symbol_shorthand import L as Lsym
from gtsam.symbol_shorthand import X

from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.eval.gtsam_peers import build_graph, dead_reckoning
from bcmhe_ros.eval.peers import full_information_smoother, run_joint_ekf, score
from sim_ros import Simulator, load_scenario


def simulate(noise_scale):
    cfg = load_scenario("circle", overrides={"duration": 20.0, "noise_scale": noise_scale})
    sim = Simulator(cfg, seed=3)
    ticks = sim.run()
    truth = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    return cfg, ticks, truth


@functools.lru_cache(maxsize=None)
def run(noise_scale):
    cfg, ticks, truth = simulate(noise_scale)
    ekf, poses, _ = run_joint_ekf(ticks, settings_for_scenario(cfg))
    ekf_score = score(poses, ekf.landmarks(), ticks, truth)
    Z, L = full_information_smoother(ticks, cfg)
    return ekf_score, score(Z, L, ticks, truth), ekf


def test_peers_on_noise_free_data_are_exact():
    ekf, smoother, _ = run(0.0)
    assert smoother["mean_position_error_m"] < 1e-6 and smoother["final_landmark_error_m"] < 1e-6, smoother
    # the EKF linearises new landmarks at their nominal-depth initialisation: a cm-level transient
    assert ekf["final_position_error_m"] < 0.03, ekf


def test_smoother_beats_the_filter_and_ekf_covariance_is_spd():
    ekf, smoother, filt = run(1.0)
    assert smoother["mean_position_error_m"] < ekf["mean_position_error_m"], (smoother, ekf)
    assert smoother["final_landmark_error_m"] < 0.05, smoother  # 20 s: less than one loop
    assert np.linalg.eigvalsh(filt.P).min() > 0


def test_smoother_is_converged_from_any_reasonable_start():
    """The full-information smoother is solved to convergence (the scipy solver it replaced
    stopped ~2 mm short): started from dead reckoning and from a start 3 cm / 0.03 rad off it,
    on the same landmarks, it lands on the same solution to 0.1 mm (measured 2e-8 m), which is
    a stationary point of the cost."""
    cfg, ticks, truth = simulate(1.0)
    Z, L = full_information_smoother(ticks, cfg)
    start = dead_reckoning(ticks) + np.random.default_rng(2).normal(scale=0.03,
                                                                    size=(len(ticks), 3))
    start[0] = 0.0
    Z2, L2 = full_information_smoother(ticks, cfg, init_poses=start, keep=set(L))
    assert sorted(L) == sorted(L2) and len(L) > 30
    assert np.abs(Z - Z2).max() < 1e-4
    assert max(np.linalg.norm(L[j] - L2[j]) for j in L) < 1e-4
    graph, obs, _ = build_graph(ticks, cfg, keep=set(L))
    v = gtsam.Values()
    for k, z in enumerate(Z):
        v.insert(X(k), z)
    for j in obs:
        v.insert(Lsym(j), L[j])
    gradient = graph.linearize(v).gradientAtZero()
    assert max(np.abs(gradient.at(key)).max() for key in v.keys()) < 1e-3


def test_scores_wrap_the_heading_error_across_pi():
    """Truth headings shifted by whole turns score the same (eval.evaluation and peers.score)."""
    import dataclasses

    from bcmhe_ros.eval.evaluation import run_ticks, settings_for_scenario
    from bcmhe_ros.eval.peers import score
    from sim_ros import Simulator, load_scenario

    cfg = load_scenario("circle", {"duration": 4.0})
    sim = Simulator(cfg, seed=1)
    ticks = sim.run()
    turned = [dataclasses.replace(t, truth=dataclasses.replace(
        t.truth, pose=t.truth.pose + np.array([0.0, 0.0, 2 * np.pi * (1 + t.k % 3)])))
        for t in ticks]
    truth = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    a = run_ticks(ticks, truth, settings_for_scenario(cfg))
    b = run_ticks(turned, truth, settings_for_scenario(cfg))
    np.testing.assert_allclose(a.heading_error, b.heading_error, atol=1e-9)
    assert a.heading_error.max() < 0.2
    poses = a.estimated_poses
    some = {j: truth[j] for j in list(truth)[:3]}
    sa, sb = score(poses, some, ticks, truth), score(poses, some, turned, truth)
    assert sa["final_heading_error_rad"] == pytest.approx(sb["final_heading_error_rad"], abs=1e-9)
