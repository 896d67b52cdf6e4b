"""``eval.mrclam.aligned_rmse``: the position error left after the best rigid 2-D motion of
the whole track (the gauge taken out), checked on tracks whose answer is known;
``segment_errors``: two estimates compared stretch by stretch."""
import numpy as np
import pytest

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


def test_segment_errors_compare_two_estimates_stretch_by_stretch():
    """``segment_errors``: per stretch of the run, each estimate's position / heading RMSE
    against the truth over the ticks both have, and the frames with a bearing."""
    from bcmhe_ros.eval.mrclam import segment_errors
    s = 10 ** 9
    stamps = [k * s // 2 for k in range(8)]                      # 0, 0.5, ..., 3.5 s
    truth = {t: np.array([0.1 * k, 0.0, 3.1]) for k, t in enumerate(stamps)}
    ours = {t: truth[t] + [0.3, 0.4, 0.0] for t in stamps}      # 0.5 m off, heading exact
    peer = {t: truth[t] + [0.0, 0.0, 0.2] for t in stamps[:6]}  # no estimate after 2.5 s
    peer[stamps[0]] = truth[stamps[0]] + [0.0, 0.0, 6.2832 - 0.2]  # -0.2 rad, wrapped
    del truth[stamps[1]]                                        # a tick without truth
    frames = {stamps[0]: (np.array([3]), np.zeros((1, 2))),
              stamps[3]: (np.array([], int), np.zeros((0, 2))),  # an empty frame
              stamps[4]: (np.array([1, 2]), np.zeros((2, 2)))}
    rows = segment_errors({'stamps': stamps, 'truth': truth, 'frames': frames}, ours, peer,
                          seconds=2.0)
    assert len(rows) == 2                                       # [0, 2) and [2, 4)
    (a0, b0, o0, p0, oh0, ph0, f0, n0), (a1, b1, o1, p1, oh1, ph1, f1, n1) = rows
    assert (a0, b0, a1, b1) == (0.0, 2.0, 2.0, 4.0)
    assert o0 == pytest.approx(0.5) and p0 == pytest.approx(0.0, abs=1e-12)
    assert oh0 == pytest.approx(0.0) and ph0 == pytest.approx(0.2, abs=1e-4)
    assert o1 == pytest.approx(0.5) and ph1 == pytest.approx(0.2)
    assert (f0, f1) == (1, 1) and (n0, n1) == (3, 2)
