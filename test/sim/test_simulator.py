"""Tests of the ROS-free simulator (sim_ros): physics, noise statistics, config handling."""

import casadi as ca
import numpy as np
import pytest

from bcmhe_ros.core.models import Models
from sim_ros import Simulator, load_scenario
from sim_ros.scenario import scenario_path

SCENARIOS = ("circle", "straight", "snake")


@pytest.fixture(scope="module")
def runs():
    """One default run of each scenario: (cfg, sim, ticks)."""
    out = {}
    for name in SCENARIOS:
        cfg = load_scenario(name)
        sim = Simulator(cfg)
        out[name] = (cfg, sim, sim.run())
    return out


@pytest.fixture(scope="module")
def noise_free():
    out = {}
    for name in SCENARIOS:
        sim = Simulator(load_scenario(name, overrides={"noise_scale": 0.0}))
        out[name] = (sim, sim.run())
    return out


# --- configuration ------------------------------------------------------------------------
def test_paper_values_and_derived_quantities():
    cfg = load_scenario("circle")
    assert cfg.m == 10 and cfg.dt_odo_ns == 10_000_000 and cfg.dt_vis_ns == 100_000_000
    assert cfg.n_ticks == 760
    np.testing.assert_array_equal(cfg.R_vis, 0.001 * np.eye(2))
    np.testing.assert_allclose(cfg.Q_in, 1e-4 * cfg.dt_vis * np.eye(3), rtol=1e-12)
    np.testing.assert_array_equal(cfg.Q_odo, 0.009 * np.eye(2))
    assert (cfg.robot.D, cfg.robot.R_r, cfg.robot.R_l) == (0.043, 0.1, 0.1)
    assert cfg.bearing_range == 2.0 and cfg.landmarks.count == 100
    for name in ("straight", "snake"):
        c = load_scenario(name)
        assert c.bearing_range == 3.6 and c.n_ticks == 840


def test_load_by_path_and_overrides():
    path = scenario_path("circle")
    cfg = load_scenario(str(path), overrides={"seed": 3, "duration": 20.0,
                                              "trajectory.radius": 3.0,
                                              "landmarks": {"count": 10}})
    assert cfg.name == "circle" and cfg.seed == 3 and cfg.n_ticks == 200
    assert cfg.trajectory.radius == 3.0 and cfg.trajectory.speed == 0.5
    assert cfg.landmarks.count == 10 and cfg.landmarks.ring_offset == 0.7
    # a full matrix is accepted too
    q = [[2e-5, 1e-6, 0.0], [1e-6, 1e-5, 0.0], [0.0, 0.0, 1e-5]]
    np.testing.assert_array_equal(load_scenario("circle", overrides={"Q_in": q}).Q_in, q)


@pytest.mark.parametrize("overrides, key", [
    ({"dt_vis": 0.105}, "dt_vis"),
    ({"dt_odo": 0.0}, "dt_odo"),
    ({"duration": 0.05}, "duration"),
    ({"seed": 1.5}, "seed"),
    ({"fine_substeps": 0}, "fine_substeps"),
    ({"noise_scale": -1.0}, "noise_scale"),
    ({"Q_odo": [[1.0, 2.0], [3.0, 4.0]]}, "Q_odo"),
    ({"R_vis": [1.0, 2.0, 3.0]}, "R_vis"),
    ({"Q_in": -1.0}, "Q_in"),
    ({"trajectory.radius": -1.0}, "trajectory.radius"),
    ({"trajectory.kind": "square"}, "trajectory.kind"),
    ({"trajectory.radus": 1.0}, "trajectory.radus"),
    ({"landmarks.count": "many"}, "landmarks.count"),
    ({"landmarks.layout": "corridor"}, "landmarks.layout"),
    ({"robot.D": 0.0}, "D"),
    ({"bearing_rang": 2.0}, "bearing_rang"),
])
def test_bad_values_name_the_key(overrides, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        load_scenario("circle", overrides=overrides)


def test_bad_yaml_file_names_the_key(tmp_path):
    text = scenario_path("snake").read_text().replace("wiggle_amplitude: 0.5",
                                                      "wiggle_amplitude: 0.0")
    bad = tmp_path / "bad.yaml"
    bad.write_text(text)
    with pytest.raises(ValueError, match=r"trajectory\.wiggle_amplitude"):
        load_scenario(bad)


# --- stamps and structure -----------------------------------------------------------------
def test_stamps_are_exact_multiples():
    t0 = 1_700_000_000_123_456_789
    cfg = load_scenario("straight", overrides={"t0_ns": t0, "duration": 5.0})
    ticks = Simulator(cfg).run()
    assert [t.k for t in ticks] == list(range(cfg.n_ticks + 1))
    assert ticks[0].odometry == () and ticks[0].inertial is None
    for t in ticks:
        assert type(t.bearings.stamp_ns) is int
        assert t.bearings.stamp_ns == t.truth.stamp_ns == t0 + t.k * 100_000_000
        if t.k == 0:
            continue
        assert len(t.odometry) == cfg.m
        assert [w.stamp_ns for w in t.odometry] == [
            t0 + (t.k - 1) * 100_000_000 + i * 10_000_000 for i in range(cfg.m)]
        assert all(type(w.stamp_ns) is int for w in t.odometry)
        assert (t.inertial.start_ns, t.inertial.end_ns) == (t0 + (t.k - 1) * 100_000_000,
                                                            t.bearings.stamp_ns)
        np.testing.assert_array_equal(t.inertial.covariance, cfg.Q_in)


@pytest.mark.parametrize("name", SCENARIOS)
def test_bearing_frames_are_range_gated_and_sorted(runs, name):
    cfg, sim, ticks = runs[name]
    for t in ticks:
        d = np.linalg.norm(sim.landmarks - t.truth.pose[:2], axis=1)
        np.testing.assert_array_equal(t.bearings.ids, np.flatnonzero(d <= cfg.bearing_range))
        assert t.bearings.ids.dtype == np.int64
        assert t.bearings.bearings.shape == (t.bearings.ids.size, 2)


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_landmark_is_seen(runs, name):
    cfg, sim, ticks = runs[name]
    seen = np.zeros(cfg.landmarks.count, dtype=bool)
    for t in ticks:
        seen[t.bearings.ids] = True
    assert seen.all()
    np.testing.assert_array_equal(sim.landmark_ids, np.arange(100))


# --- physics ------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SCENARIOS)
def test_noise_free_inertial_is_true_increment(noise_free, name):
    _, ticks = noise_free[name]
    for prev, t in zip(ticks[:-1], ticks[1:]):
        np.testing.assert_array_equal(t.inertial.delta, t.truth.pose - prev.truth.pose)
    total = sum(t.inertial.delta for t in ticks[1:])
    np.testing.assert_allclose(total, ticks[-1].truth.pose, atol=1e-9)  # theta unwrapped


@pytest.mark.parametrize("name", SCENARIOS)
def test_held_wheel_speeds_match_truth_within_zoh_error(noise_free, name):
    """f_dis,m of the noise-free held samples from z(t_k) lands within 1e-3 of z(t_{k+1}).

    Observed maxima: 4e-4 m (circle ramp-up), 6.2e-4 rad (corridor turns); the error is the
    zero-order hold of eq:odo_meas, so it is zero where omega_ref is constant.
    """
    sim, ticks = noise_free[name]
    cfg = sim.cfg
    models = Models(cfg.robot, cfg.dt_odo, cfg.m)
    err = np.array([models.f_dis_np(prev.truth.pose, [w.omega for w in t.odometry])
                    - t.truth.pose for prev, t in zip(ticks[:-1], ticks[1:])])
    assert np.abs(err[:, :2]).max() < 1e-3
    assert np.abs(err[:, 2]).max() < 1e-3
    assert np.abs(err).max() > 1e-5  # the hold is a real approximation
    if name == "circle":  # constant wheel speeds after the 1 s ramp: only RK4 error is left
        assert np.abs(err[20:]).max() < 1e-9


@pytest.mark.parametrize("name", SCENARIOS)
def test_reference_is_continuous(runs, name):
    _, sim, _ = runs[name]
    _, omega = sim.reference_wheel_speeds()
    np.testing.assert_array_equal(omega[0], [0.0, 0.0])  # starts at rest
    assert np.abs(np.diff(omega, axis=0)).max() < 0.1  # rad/s per 10 ms: no jumps


def test_truth_converged_in_substeps():
    z20 = Simulator(load_scenario("snake")).truth_trajectory()[1]
    z80 = Simulator(load_scenario("snake", overrides={"fine_substeps": 80})).truth_trajectory()[1]
    assert np.abs(z20 - z80).max() < 1e-9


def test_circle_stays_on_its_circle(runs):
    cfg, sim, _ = runs["circle"]
    _, z = sim.truth_trajectory()
    r = cfg.trajectory.radius
    np.testing.assert_array_equal(z[0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(np.linalg.norm(z[:, :2] - [0.0, r], axis=1), r, atol=1e-9)
    np.testing.assert_allclose(z[:, 2], sim.trajectory.arc_length(
        np.arange(len(z)) * cfg.dt_odo) / r, atol=1e-9)
    assert z[-1, 2] >= 3 * 2 * np.pi  # at least three loops


def test_corridor_paths(runs):
    _, sim_s, _ = runs["straight"]
    _, sim_w, _ = runs["snake"]
    zs, zw = sim_s.truth_trajectory()[1], sim_w.truth_trajectory()[1]
    assert np.abs(zs[:, 1]).max() < 1e-9  # straight: on the axis
    assert 0.4 < np.abs(zw[:, 1]).max() < 0.55  # snake: ~0.5 m wiggles
    for z in (zs, zw):
        assert z[:, 0].min() > -1e-9 and z[:, 0].max() < 8.0 + 1e-9
        np.testing.assert_allclose(z[-1], [0.0, 0.0, 3 * np.pi], atol=1e-9)  # back home
    # the snake leaves the axis only between the turn-arounds, which it shares with straight
    turn_ends = [int(round(((j + 1) * 18.0 + j * 4.0) / 0.01)) for j in range(3)]
    for i in turn_ends:
        np.testing.assert_allclose(zw[i], zs[i], atol=1e-9)


def test_landmark_layouts(runs):
    cfg, sim, _ = runs["circle"]
    r, off, jit = cfg.trajectory.radius, cfg.landmarks.ring_offset, cfg.landmarks.radial_jitter
    rho = np.linalg.norm(sim.landmarks - [0.0, r], axis=1)
    assert np.all((np.abs(rho - (r - off)) <= jit) | (np.abs(rho - (r + off)) <= jit))
    assert np.sum(rho < r) == 50
    for name in ("straight", "snake"):
        _, sim, _ = runs[name]
        y = np.abs(sim.landmarks[:, 1])
        assert y.min() >= 1.2 and y.max() <= 1.8  # only on the two sides
        assert np.sum(sim.landmarks[:, 1] > 0) == 50
        assert sim.landmarks[:, 0].min() >= -1.0 and sim.landmarks[:, 0].max() <= 9.0
    np.testing.assert_array_equal(runs["straight"][1].landmarks, runs["snake"][1].landmarks)


# --- noise --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def long_run():
    """A 2000 s circle (20 000 ticks); the truth resolution does not matter here."""
    cfg = load_scenario("circle", overrides={"duration": 2000.0, "fine_substeps": 1})
    sim = Simulator(cfg, seed=7)
    return cfg, sim, sim.run()


def _check_cov(residuals, Q, rel):
    """Sample covariance within rel * diag of Q (elementwise), mean within 4 std errors."""
    n = len(residuals)
    S = np.cov(residuals, rowvar=False)
    scale = np.sqrt(np.outer(np.diag(Q), np.diag(Q)))
    assert np.all(np.abs(S - Q) <= rel * scale), (S, Q)
    assert np.all(np.abs(residuals.mean(axis=0)) <= 4.0 * np.sqrt(np.diag(Q) / n))


def test_inertial_noise_statistics(long_run):
    cfg, sim, ticks = long_run
    e = np.array([t.inertial.delta - (t.truth.pose - p.truth.pose)
                  for p, t in zip(ticks[:-1], ticks[1:])])
    assert len(e) == 20_000
    _check_cov(e, cfg.Q_in, 0.04)


def test_wheel_speed_noise_statistics(long_run):
    cfg, sim, ticks = long_run
    _, omega_ref = sim.reference_wheel_speeds()
    meas = np.array([w.omega for t in ticks[1:] for w in t.odometry])
    assert meas.shape == (200_000, 2)
    _check_cov(meas - omega_ref, cfg.Q_odo, 0.02)


def test_bearing_noise_statistics(long_run):
    """Residuals against the estimator's own bearing model h (CasADi) over 3000 ticks."""
    cfg, sim, ticks = long_run
    poses, lms, ys = [], [], []
    for t in ticks[:3000]:
        poses.append(np.repeat(t.truth.pose[None, :], t.bearings.ids.size, axis=0))
        lms.append(sim.landmarks[t.bearings.ids])
        ys.append(t.bearings.bearings)
    poses, lms, ys = np.concatenate(poses), np.concatenate(lms), np.concatenate(ys)
    h = Models(cfg.robot, cfg.dt_odo, cfg.m).h.map(len(ys))
    y_true = np.asarray(h(ca.DM(poses.T), ca.DM(lms.T))).T
    assert len(ys) > 90_000
    _check_cov(ys - y_true, cfg.R_vis, 0.03)


def test_noise_scale_zero_is_noise_free(noise_free):
    sim, ticks = noise_free["circle"]
    _, omega_ref = sim.reference_wheel_speeds()
    meas = np.array([w.omega for t in ticks[1:] for w in t.odometry])
    np.testing.assert_array_equal(meas, omega_ref)
    for t in ticks:
        np.testing.assert_allclose(np.linalg.norm(t.bearings.bearings, axis=1), 1.0, atol=1e-12)


# --- reproducibility ----------------------------------------------------------------------
def _arrays(ticks):
    odo = np.array([w.omega for t in ticks[1:] for w in t.odometry])
    u = np.array([t.inertial.delta for t in ticks[1:]])
    y = np.concatenate([t.bearings.bearings for t in ticks])
    return odo, u, y


def test_seeds():
    cfg = load_scenario("snake", overrides={"duration": 10.0})
    a = _arrays(Simulator(cfg).run())
    sim = Simulator(cfg)
    b, b_again = _arrays(sim.run()), _arrays(sim.run())
    c_sim = Simulator(cfg, seed=1)
    c = _arrays(c_sim.run())
    for x, y, y2, z in zip(a, b, b_again, c):
        np.testing.assert_array_equal(x, y)  # same seed: bit-identical
        np.testing.assert_array_equal(y, y2)  # ticks() restarts its generator
        assert not np.any(x == z)  # different seed: different everywhere
    np.testing.assert_array_equal(sim.landmarks, c_sim.landmarks)  # the map has its own seed
    moved = Simulator(load_scenario("snake", overrides={"duration": 10.0, "landmarks.seed": 1}))
    assert not np.allclose(moved.landmarks, sim.landmarks)
