"""The peers we compare against are themselves correct: checked on short runs."""
import numpy as np

from bcmhe_ros.evaluation import settings_for_scenario
from bcmhe_ros.peers import full_information_smoother, run_joint_ekf, score
from sim_ros import Simulator, load_scenario


def run(noise_scale):
    cfg = load_scenario("circle", overrides={"duration": 20.0, "noise_scale": noise_scale})
    sim = Simulator(cfg, seed=3)
    ticks = sim.run()
    truth = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    settings = settings_for_scenario(cfg)
    ekf, poses, _ = run_joint_ekf(ticks, settings)
    ekf_score = score(poses, ekf.landmarks(), ticks, truth)
    Z, L = full_information_smoother(ticks, settings)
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
