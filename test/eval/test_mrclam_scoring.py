"""``eval.mrclam.aligned_rmse``: the position error left after the best rigid 2-D motion of
the whole track (the gauge taken out), checked on tracks whose answer is known."""
import numpy as np

from bcmhe_ros.eval.mrclam import aligned_rmse


def rotated(T, angle, shift):
    c, s = np.cos(angle), np.sin(angle)
    A = T.copy()
    A[:, :2] = T[:, :2] @ np.array([[c, -s], [s, c]]).T + shift
    return A


def test_a_rigidly_moved_track_has_no_aligned_error():
    T = np.random.default_rng(0).normal(size=(200, 3))
    A = rotated(T, 0.4, [3.0, -1.0])
    assert np.sqrt(np.mean(np.sum((A[:, :2] - T[:, :2]) ** 2, axis=1))) > 1.0
    assert aligned_rmse(A, T) < 1e-12


def test_noise_is_what_is_left():
    rng = np.random.default_rng(1)
    T = rng.uniform(-5, 5, size=(5000, 3))
    noise = rng.normal(scale=0.1, size=(5000, 2))
    A = rotated(T, -1.2, [0.5, 0.5])
    A[:, :2] += noise
    # the alignment fits 3 parameters to 10,000 numbers: it removes almost nothing of the noise
    assert abs(aligned_rmse(A, T) - np.sqrt(np.mean(np.sum(noise ** 2, axis=1)))) < 1e-3


def test_a_mirror_image_is_not_aligned_away():
    T = np.random.default_rng(2).normal(size=(300, 3))
    A = T.copy()
    A[:, 1] *= -1.0                               # a reflection is not a rigid motion
    assert aligned_rmse(A, T) > 0.5


def test_fit_command_delay_finds_a_known_delay():
    """A heading that follows the commanded turn rate 0.15 s late and 8 % weaker: the fit
    returns that delay and gain, with a residual far below the one at zero delay."""
    from bcmhe_ros.core.settings import EstimatorSettings
    from bcmhe_ros.eval.mrclam import fit_command_delay
    settings = EstimatorSettings()
    rob, m, dt = settings.robot, settings.m, settings.dt_odo
    K = 3000
    rng = np.random.default_rng(3)
    omega_cmd = np.repeat(rng.uniform(-1.0, 1.0, K * m // 50), 50)   # a new command every 0.5 s
    wheels = np.stack([omega_cmd * rob.D / 2 / rob.R_r, -omega_cmd * rob.D / 2 / rob.R_l], 1)
    delay = 15                                                          # samples: 0.15 s
    acting = np.concatenate([np.zeros(delay), omega_cmd[:-delay]])
    theta = np.concatenate([[0.0], np.cumsum(0.92 * acting * dt)])[::m]
    stamps = [k * 10 ** 8 for k in range(K + 1)]
    data = {'stamps': stamps, 'W': wheels.reshape(K, m, 2),
            'truth': {t: np.array([0.0, 0.0, th]) for t, th in zip(stamps, theta)}}
    fit = fit_command_delay(data, settings)
    assert fit['command_delay'] == 0.15
    assert abs(fit['turn_gain'] - 0.92) < 1e-9 and fit['turn_residual'] < 1e-9
    assert fit['turn_residual_at_zero'] > 0.01
