"""The GTSAM peers are right: analytic Jacobians against numerical differentiation, the wheel
factor's model against the package's, exact recovery on noise-free data (short runs)."""
import functools

import gtsam
import numpy as np
import pytest

from bcmhe_ros.eval import gtsam_peers as gp
from bcmhe_ros.eval.suite import resolve_scenario
from sim_ros import Simulator, load_scenario

RNG = np.random.default_rng(0)


def num_jac(f, x, eps=1e-6):
    """Central differences of f at x, one column per component of x."""
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = eps
        cols.append((np.asarray(f(x + dx)) - np.asarray(f(x - dx))) / (2 * eps))
    return np.stack(cols, axis=-1)


def random_pair():
    z = np.array([RNG.uniform(-3, 3), RNG.uniform(-3, 3), RNG.uniform(-20, 20)])  # unwrapped
    a, r = RNG.uniform(-np.pi, np.pi), RNG.uniform(0.3, 4.0)
    return z, z[:2] + r * np.array([np.cos(a), np.sin(a)])


@functools.lru_cache(maxsize=None)
def suite_cfg(name="circle3", **overrides):
    return load_scenario(resolve_scenario(name), overrides=overrides)


def test_bearing_model_and_its_jacobians():
    for _ in range(50):
        z, l = random_pair()
        y, Hz, Hl = gp.bearing_single(z, l)
        d = l - z[:2]
        c, s = np.cos(z[2]), np.sin(z[2])
        np.testing.assert_allclose(y, np.array([[c, s], [-s, c]]) @ d / np.linalg.norm(d),
                                   atol=1e-14)                              # eq:bearing
        np.testing.assert_allclose(Hz, num_jac(lambda zz: gp.bearing_single(zz, l)[0], z),
                                   atol=1e-7)
        np.testing.assert_allclose(Hl, num_jac(lambda ll: gp.bearing_single(z, ll)[0], l),
                                   atol=1e-7)
        yb, Hzb, Hlb = gp.bearing_batch(z, l[None])
        np.testing.assert_allclose(yb[0], y, atol=1e-14)
        np.testing.assert_allclose(Hzb[0], Hz, atol=1e-14)
        np.testing.assert_allclose(Hlb[0], Hl, atol=1e-14)


def test_wheel_model_jacobian_and_covariance():
    cfg = suite_cfg()
    wm = gp.WheelModel(cfg)
    for _ in range(10):
        z = np.array([RNG.normal(), RNG.normal(), RNG.uniform(-10, 10)])
        W = RNG.uniform(-3, 6, size=(cfg.m, 2))
        zm, F = wm.f_and_jac(z, W)
        np.testing.assert_allclose(zm, wm.models.f_dis_np(z, W), atol=1e-13)
        np.testing.assert_allclose(F, num_jac(lambda zz: wm.models.f_dis_np(zz, W), z), atol=1e-7)
        S = wm.covariance(z, W)
        _, P = wm.models.predict_np(z, np.zeros((3, 3)), W, cfg.Q_odo)
        np.testing.assert_allclose(S, P + gp.WHEEL_COV_FLOOR * np.eye(3), atol=1e-15)
        assert np.linalg.eigvalsh(S).min() > 0


def factor_jacobians_match(factor, values, keys):
    """The factor's linearised (whitened) Jacobian blocks against central differences of its
    whitened error."""
    A, b = factor.linearize(values).jacobian()
    np.testing.assert_allclose(-b, factor.whitenedError(values), atol=1e-9)
    col = 0
    for key in keys:
        point = gtsam.Symbol(key).chr() == ord("l")
        x0 = values.atPoint2(key) if point else values.atVector(key)

        def f(x):
            v = gtsam.Values(values)
            v.update(key, np.asarray(x))
            return factor.whitenedError(v)

        J = num_jac(f, x0)
        np.testing.assert_allclose(A[:, col:col + x0.size], J, atol=1e-6 * max(1, np.abs(J).max()))
        col += x0.size
    assert col == A.shape[1]


def test_factor_jacobians_vs_numerical_differentiation():
    cfg = suite_cfg()
    wm = gp.WheelModel(cfg)
    for _ in range(5):
        z0, l1 = random_pair()
        z1 = z0 + RNG.normal(scale=0.05, size=3)
        _, l2 = random_pair()
        v = gtsam.Values()
        v.insert(gp.X(0), z0)
        v.insert(gp.X(1), z1)
        v.insert(gp.L(1), l1)
        v.insert(gp.L(2), l2)
        W = RNG.uniform(0, 5, size=(cfg.m, 2))
        factor_jacobians_match(gp.prior_factor(gp.X(0), np.zeros(3)), v, [gp.X(0)])
        factor_jacobians_match(gp.inertial_factor(gp.X(0), gp.X(1), RNG.normal(size=3), cfg.Q_in),
                               v, [gp.X(0), gp.X(1)])
        factor_jacobians_match(gp.wheel_factor(gp.X(0), gp.X(1), W, wm.covariance(z0, W), wm),
                               v, [gp.X(0), gp.X(1)])
        factor_jacobians_match(gp.bearing_factor(gp.X(0), gp.L(1), RNG.normal(size=2), cfg.R_vis),
                               v, [gp.X(0), gp.L(1)])
        A = RNG.normal(size=(2, 2))
        factor_jacobians_match(gp.birth_factor(gp.X(0), gp.L(1), z0 + RNG.normal(size=3),
                                               RNG.normal(size=2), A @ A.T + 0.1 * np.eye(2)),
                               v, [gp.X(0), gp.L(1)])
        Y = RNG.normal(size=(2, 2))
        stacked = gp.stacked_bearing_factor(gp.X(1), [gp.L(1), gp.L(2)], Y, cfg.R_vis)
        factor_jacobians_match(stacked, v, [gp.X(1), gp.L(1), gp.L(2)])
        single = sum(gp.bearing_factor(gp.X(1), gp.L(i + 1), Y[i], cfg.R_vis).error(v)
                     for i in range(2))
        assert stacked.error(v) == pytest.approx(single, rel=1e-12)


def test_birth_factor_is_the_map_prior_at_birth_and_moves_with_its_pose():
    """At the birth pose the relative prior costs what the map-frame prior costs, and a rigid
    motion of pose and landmark together leaves its cost unchanged."""
    for _ in range(5):
        z_b, _ = random_pair()
        mean = z_b[:2] + RNG.uniform(0.5, 3.0) * np.array([1.0, 0.3])
        A = RNG.normal(size=(2, 2))
        cov = A @ A.T + 0.05 * np.eye(2)
        birth = gp.birth_factor(gp.X(0), gp.L(1), z_b, mean, cov)
        unary = gp.landmark_prior_factor(gp.L(1), mean, cov)
        l = mean + RNG.normal(scale=0.3, size=2)
        v = gtsam.Values()
        v.insert(gp.X(0), z_b)
        v.insert(gp.L(1), l)
        assert birth.error(v) == pytest.approx(unary.error(v), rel=1e-10)
        # a rigid motion: rotate both about the origin by a, shift by t
        a, t = RNG.uniform(-1, 1), RNG.normal(size=2)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        w = gtsam.Values()
        w.insert(gp.X(0), np.r_[R @ z_b[:2] + t, z_b[2] + a])
        w.insert(gp.L(1), R @ l + t)
        assert birth.error(w) == pytest.approx(birth.error(v), rel=1e-9)


@functools.lru_cache(maxsize=None)
def noise_free(duration=25.0):
    cfg = suite_cfg("circle3", noise_scale=0.0, duration=duration)
    sim = Simulator(cfg, seed=0)
    ticks = sim.run()
    truth = np.array([t.truth.pose for t in ticks])
    tl = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    return cfg, ticks, truth, tl


@pytest.mark.parametrize("use_wheels", [False, True])
def test_noise_free_recovery_isam2_and_batch_lm(use_wheels):
    cfg, ticks, truth, tl = noise_free()
    # Without wheels every factor is exact at the truth: < 1 mm. With wheels the data are
    # noise-free but the wheel MODEL is not exact: f_dis holds each wheel-speed sample over
    # dt_odo while the truth integrates the continuous reference, so during the 1 s speed ramp
    # f_dis(z_k, W_k) misses z_{k+1} by up to ~2.5e-4 m per tick, about 1 sigma of the wheel
    # factor along the track; that bias is what the looser bound absorbs (measured 1.6 mm).
    tol, ltol = (3e-3, 1e-2) if use_wheels else (1e-3, 1e-3)
    if use_wheels:
        wm = gp.WheelModel(cfg)
        miss = max(np.linalg.norm(wm.f_and_jac(truth[t.k - 1], gp.wheel_matrix(t))[0] - truth[t.k])
                   for t in ticks[1:])
        assert 1e-5 < miss < 1e-3
    r = gp.run_isam2(ticks, cfg, use_wheels=use_wheels, cov_every=10)
    assert r["n_mapped"] > 20
    assert np.abs(r["poses"] - truth).max() < tol
    assert max(np.linalg.norm(r["landmarks"][j] - tl[j]) for j in r["landmarks"]) < ltol
    assert sorted(r["pose_covariances"]) == list(range(0, len(ticks), 10))
    np.testing.assert_allclose(r["pose_covariances"][0], gp.PRIOR_SIGMA ** 2 * np.eye(3),
                               rtol=1e-6)
    assert all(np.linalg.eigvalsh(P).min() > 0 for P in r["pose_covariances"].values())
    # LM from a start 5 cm / 0.05 rad off the truth (so there is something to recover)
    init = truth + np.random.default_rng(1).normal(scale=0.05, size=truth.shape)
    init[0] = truth[0]
    b = gp.run_batch_lm(ticks, cfg, use_wheels=use_wheels, init_poses=init)
    assert b["converged"] and b["iterations"] >= 2
    assert np.abs(b["poses"] - truth).max() < tol
    assert max(np.linalg.norm(b["landmarks"][j] - tl[j]) for j in b["landmarks"]) < ltol
    assert len(b["landmarks"]) > 20



def test_huber_bearing_factor_bounds_a_misread_marker():
    """``bearing_factor(..., huber=k)``: the cost equals the Gaussian one for a residual inside
    k sigma and grows linearly beyond it (k |r| - k^2 / 2 in whitened units), so a misread
    marker 3 rad off (the MRCLAM case of ``BAG_HUBER``) pulls with a bounded force."""
    from gtsam.symbol_shorthand import L, X
    sigma = 0.01
    R = np.eye(2) * sigma ** 2
    z, l = np.array([0.3, -0.2, 0.4]), np.array([2.0, 1.0])
    values = gtsam.Values()
    values.insert(X(0), z)
    values.insert(L(0), l)
    h = np.asarray(gp.bearing_single(z, l)[0], float)
    perp = np.array([-h[1], h[0]])
    k = gp.BAG_HUBER
    for angle in (0.5 * k * sigma, 3.0):              # inside the kernel, and a misread marker
        y = np.cos(angle) * h + np.sin(angle) * perp   # the bearing rotated by `angle`
        r = np.linalg.norm(y - h) / sigma              # whitened residual norm
        plain = gp.bearing_factor(X(0), L(0), y, R).error(values)
        robust = gp.bearing_factor(X(0), L(0), y, R, huber=k).error(values)
        assert plain == pytest.approx(0.5 * r ** 2, rel=1e-9)
        expected = 0.5 * r ** 2 if r <= k else k * r - 0.5 * k ** 2
        assert robust == pytest.approx(expected, rel=1e-6)
    assert robust < 0.02 * plain                       # 3 rad: r ~ 200 sigma, 1.3 %


@functools.lru_cache(maxsize=None)
def noisy(name="corridor_snake", duration=30.0, seed=0):
    cfg = suite_cfg(name, duration=duration)
    sim = Simulator(cfg, seed=seed)
    ticks = sim.run()
    return cfg, ticks, np.array([t.truth.pose for t in ticks])


def our_init(cfg):
    """The BCD-MHE's landmark initialisation prior for this scenario, as ``entry_prior``."""
    from bcmhe_ros.core.landmark_init import initialise_landmarks
    from bcmhe_ros.eval.evaluation import settings_for_scenario
    st = settings_for_scenario(cfg)

    def entry_prior(z, y):
        mean, cov = initialise_landmarks(st, z, y[None])
        return mean[0], cov[0]
    return entry_prior


@pytest.mark.parametrize("init", [False, True])
def test_a_fixed_lag_longer_than_the_run_is_isam2(init):
    """``lag_ticks`` past the run's length marginalises nothing: the same estimates as iSAM2
    to 1e-12 (measured: bit-identical); a lag of 5 ticks marginalises and so differs."""
    cfg, ticks, truth = noisy()
    entry = our_init(cfg) if init else None
    full = gp.run_isam2(ticks, cfg, use_wheels=True, entry_prior=entry, cov_every=50)
    long = gp.run_isam2(ticks, cfg, use_wheels=True, entry_prior=entry, cov_every=50,
                        lag_ticks=len(ticks) + 10)
    short = gp.run_isam2(ticks, cfg, use_wheels=True, entry_prior=entry, lag_ticks=5)
    assert full["n_mapped"] > 10 and long["n_mapped"] == full["n_mapped"]
    np.testing.assert_allclose(long["poses"], full["poses"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(long["smoothed_poses"], full["smoothed_poses"], rtol=0, atol=1e-12)
    for k, P in full["pose_covariances"].items():
        np.testing.assert_allclose(long["pose_covariances"][k], P, rtol=1e-9, atol=1e-15)
    assert np.abs(short["poses"] - full["poses"]).max() > 1e-4
    # the causal estimate of the last tick is both methods' best: they never disagree wildly
    assert np.linalg.norm(full["poses"][-1, :2] - truth[-1, :2]) < 0.2


def test_the_fixed_lag_window_holds_the_last_n_plus_one_poses_and_every_landmark():
    """``_Smoother`` with lag n: after the update of tick k, z_{k-n}..z_k are variables and
    z_{k-n-1} is gone; a landmark added at tick 1 is still there at the end."""
    params = gtsam.ISAM2Params()
    sm = gp._Smoother(params, 3)
    for k in range(10):
        g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            g.add(gp.prior_factor(gp.X(0), np.zeros(3)))
        else:
            g.add(gp.inertial_factor(gp.X(k - 1), gp.X(k), np.array([0.1, 0.0, 0.0]),
                                     0.01 * np.eye(3)))
        v.insert(gp.X(k), np.array([0.1 * k, 0.0, 0.0]))
        new = []
        if k == 1:
            v.insert(gp.L(7), np.array([1.0, 1.0]))
            g.add(gp.landmark_prior_factor(gp.L(7), np.array([1.0, 1.0]), 0.01 * np.eye(2)))
            new = [7]
        sm.update(k, g, v, new)
        kept = {int(gtsam.Symbol(key).index()) for key in sm.isam.getLinearizationPoint().keys()
                if gtsam.Symbol(key).chr() == ord("x")}
        assert kept == set(range(max(0, k - 3), k + 1)), (k, kept)
    assert np.allclose(sm.point2(gp.L(7)), [1.0, 1.0])
    np.testing.assert_allclose(sm.vector(gp.X(9)), [0.9, 0.0, 0.0], atol=1e-9)


def test_landmarks_enter_at_first_sighting_with_the_entry_prior():
    """``entry_prior``: no gate (nothing held back), every landmark seen is mapped. On
    noise-free data the prior at the nominal depth is wrong information counted once, so the
    poses are near the truth but not exact (measured 1.6 cm at worst, against < 1 mm gated)."""
    cfg, ticks, truth, tl = noise_free()
    seen = {int(j) for t in ticks for j in t.bearings.ids}
    r = gp.run_isam2(ticks, cfg, use_wheels=False, entry_prior=our_init(cfg))
    g = gp.run_isam2(ticks, cfg, use_wheels=False)
    assert r["n_mapped"] == len(seen) > g["n_mapped"] and r["n_never_mapped"] == 0
    assert r["held_ticks_max"] == 0 and g["held_ticks_max"] > 0
    assert 1e-3 < np.abs(r["poses"] - truth).max() < 0.03
    # the map-frame variant: the same landmarks from the same priors, other estimates
    m = gp.run_isam2(ticks, cfg, use_wheels=False, entry_prior=our_init(cfg), entry_frame="map")
    assert m["n_mapped"] == r["n_mapped"] and np.abs(m["poses"] - r["poses"]).max() > 1e-6
