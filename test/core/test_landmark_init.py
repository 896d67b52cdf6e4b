"""Landmark initialisation (``core.landmark_init``): at the nominal depth, or at a measured
range; and the anchored MHE's information floor, which keeps the initialisation prior when
the bearings give no depth (a landmark driven straight at)."""
import numpy as np
import pytest

from bcmhe_ros.core.anchored_mhe import AnchoredMhe, _information_floor, _loading_scale
from bcmhe_ros.core.estimator import BcdMhe
from bcmhe_ros.core.landmark_init import initialise_landmarks, ranges_by_id, ranges_of
from bcmhe_ros.core.settings import EstimatorSettings, profile

Z = np.array([1.0, -2.0, 0.5])


def along(z, b):
    phi = z[2] + np.arctan2(b[1], b[0])
    return np.array([np.cos(phi), np.sin(phi)])


def test_nominal_depth_without_ranges_or_when_ranges_are_off():
    Y = np.array([[1.0, 0.0], [0.6, 0.8]])
    s = EstimatorSettings(landmark_init_depth=3.0, landmark_init_sigma_along=1.5,
                          landmark_init_sigma_across=0.2)
    for settings, ranges in ((s, None), (s, np.array([5.0, 7.0])), 
                             (EstimatorSettings(landmark_init_depth=3.0,
                                                landmark_init_sigma_along=1.5,
                                                landmark_init_sigma_across=0.2,
                                                landmark_init_range_sigma=0.1),
                              np.array([np.nan, -1.0]))):
        means, covs = initialise_landmarks(settings, Z, Y, ranges)
        for b, m, P in zip(Y, means, covs):
            a = along(Z, b)
            np.testing.assert_allclose(m, Z[:2] + 3.0 * a, atol=1e-12)
            np.testing.assert_allclose(a @ P @ a, 1.5 ** 2, rtol=1e-12)
            across = np.array([-a[1], a[0]])
            np.testing.assert_allclose(across @ P @ across, 0.2 ** 2, rtol=1e-12)


def test_a_measured_range_places_the_landmark_with_a_relative_std_dev():
    s = EstimatorSettings(landmark_init_depth=3.0, landmark_init_sigma_along=1.5,
                          landmark_init_range_sigma=0.05)
    Y = np.array([[1.0, 0.0], [0.6, 0.8], [0.0, 1.0]])
    means, covs = initialise_landmarks(s, Z, Y, np.array([6.0, np.nan, 2.0]))
    for b, m, P, depth, sd in zip(Y, means, covs, (6.0, 3.0, 2.0), (0.3, 1.5, 0.1)):
        a = along(Z, b)
        np.testing.assert_allclose(m, Z[:2] + depth * a, atol=1e-12)
        np.testing.assert_allclose(a @ P @ a, sd ** 2, rtol=1e-12)


def test_ranges_follow_their_ids_and_a_misshapen_range_array_is_refused():
    by_id = ranges_by_id(np.array([7, 3, 9]), [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(ranges_of(by_id, [9, 4, 7]), [3.0, np.nan, 1.0])
    assert ranges_of(ranges_by_id([1], None), [1]) is None
    with pytest.raises(ValueError, match="ranges"):
        ranges_by_id(np.array([1, 2]), [1.0])
    est = BcdMhe(profile("anchored"))
    with pytest.raises(ValueError, match="ranges"):
        est.start(0, [1, 2], [[1.0, 0.0], [0.0, 1.0]], ranges=[1.0])
    assert not est.started
    est.close()


@pytest.mark.parametrize("method", ["anchored", "bcd", "batch"])
def test_every_method_places_a_new_landmark_at_its_range(method):
    s = profile({"anchored": "anchored", "bcd": "paper", "batch": "batch"}[method],
                landmark_init_range_sigma=0.05, landmark_init_depth=1.0,
                initial_pose=(0.0, 0.0, 0.0))
    with BcdMhe(s) as est:
        e = est.start(0, [4, 5], [[1.0, 0.0], [0.0, 1.0]], ranges=[6.0, np.nan])
        got = dict(zip(e.landmark_ids.tolist(), e.landmarks))
    np.testing.assert_allclose(got[4], [6.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(got[5], [0.0, 1.0], atol=1e-6)


def test_information_floor_raises_the_information_to_the_prior_and_keeps_more():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(200, 2, 2))
    C = A @ np.swapaxes(A, 1, 2) + 1e-3 * np.eye(2)
    B = rng.normal(size=(200, 2, 2))
    I0 = B @ np.swapaxes(B, 1, 2)
    F = _information_floor(C, I0)
    IF, IC = np.linalg.inv(F), np.linalg.inv(C)
    assert np.all(np.linalg.eigvalsh(IF - I0) > -1e-8 * np.abs(IF).max())
    assert np.all(np.linalg.eigvalsh(IF - IC) > -1e-8 * np.abs(IF).max())
    # where C already holds more than the prior, nothing changes
    small = np.linalg.inv(IC + I0)
    np.testing.assert_allclose(_information_floor(small, I0), small, rtol=1e-9, atol=1e-15)


def _loading_scale_by_bisection(C, B, I0, iterations=60):
    """The definition of _loading_scale, solved the slow way (largest gamma in [0, 1] with
    lambda_max(I0^1/2 (C + gamma^2 B B^T) I0^1/2) <= 1 + 1e-9)."""
    w, V = np.linalg.eigh(I0)
    Wh = (V * np.sqrt(w)[:, None, :]) @ np.swapaxes(V, 1, 2)
    c, k = Wh @ C @ Wh, Wh @ (B @ np.swapaxes(B, 1, 2)) @ Wh
    lo, hi = np.zeros(C.shape[0]), np.ones(C.shape[0])
    full = np.linalg.eigvalsh(c + k)[:, -1] <= 1.0 + 1e-9
    for _ in range(iterations):
        t = 0.5 * (lo + hi)
        ok = np.linalg.eigvalsh(c + t[:, None, None] * k)[:, -1] <= 1.0 + 1e-9
        lo, hi = np.where(ok, t, lo), np.where(ok, hi, t)
    return np.where(full, 1.0, np.sqrt(lo))


def test_loading_scale_is_the_largest_gamma_that_keeps_the_prior():
    rng = np.random.default_rng(5)
    n = 400
    A = rng.normal(size=(n, 2, 2))
    I0 = A @ np.swapaxes(A, 1, 2) + 1e-2 * np.eye(2)
    # C with C^-1 >= I0 (the floor holds), some far inside it, some on it
    extra = rng.normal(size=(n, 2, 2))
    extra = extra @ np.swapaxes(extra, 1, 2) * rng.choice([0.0, 0.1, 10.0], size=n)[:, None, None]
    C = np.linalg.inv(I0 + extra)
    B = rng.normal(size=(n, 2, 3)) * rng.choice([1e-3, 0.3, 3.0], size=n)[:, None, None] \
        * np.sqrt(np.linalg.eigvalsh(C)[:, -1])[:, None, None]
    B[:20, 1] = 0.0                                      # rank-one loadings too
    g = _loading_scale(C, B, I0)
    ref = _loading_scale_by_bisection(C, B, I0)
    assert 0.2 < np.mean(g < 1.0) < 0.9                  # both cases are exercised
    np.testing.assert_allclose(g, ref, atol=1e-7)
    # the result keeps the prior: C + g^2 B B^T holds at least I0 (to rounding)
    Cg = C + (g ** 2)[:, None, None] * (B @ np.swapaxes(B, 1, 2))
    assert np.all(np.linalg.eigvalsh(np.linalg.inv(Cg) - I0) > -1e-6 * np.abs(I0).max())


def test_a_landmark_driven_straight_at_keeps_its_initial_depth_uncertainty():
    """No parallax: the bearings say nothing about the depth, so its std-dev must neither
    collapse nor grow. Without the floor, conditional_inflation (2 then) halved the depth
    information every N ticks: 2 m became 2048 m after 400 ticks; with the floor on C alone
    the loadings B still grew it to 18 m by tick 600 (both measured before the fix)."""
    s = profile("anchored", motion_links="wheels", initial_pose=(0.0, 0.0, 0.0),
                landmark_init_depth=20.0, landmark_init_sigma_along=2.0)
    est = AnchoredMhe(s)
    w = 1.0                                               # both wheels: straight at R w m/s
    v = s.robot.R_r * w
    est.start(0, [1], [[1.0, 0.0]])
    dt = s.dt_vis
    for k in range(1, 601):
        e = est.step(int(k * dt * 1e9), np.full((s.m, 2), w), None, [1], [[1.0, 0.0]])
    sd_along = np.sqrt(e.landmark_covariances[0][0, 0])
    assert 600 * dt * v < 10.0                            # still far from the landmark
    assert 1.9 < sd_along <= 2.0 * 1.001, sd_along
    assert abs(e.landmarks[0][1]) < 1e-6                  # on the ray
    est.close()


def test_robust_priors_down_weight_only_conditionals_far_from_the_warm_start():
    """prior_gate: chi-square 4 stands; 100 with gate 25 keeps a quarter of its information;
    where that would fall below the initialisation prior, the floor keeps the latter."""
    est = AnchoredMhe(profile("anchored", motion_links="wheels", prior_gate=25.0))
    C = np.diag([0.01, 0.04])
    SC = np.swapaxes(np.linalg.cholesky(np.linalg.inv(C)), 0, 1)
    L = np.array([[0.2, 0.0], [1.0, 0.0], [1.0, 0.0]])    # chi-square 4, 100, 100
    n = L.shape[0]
    p = dict(E=np.eye(1)[np.zeros(n, int)], F=np.eye(1)[np.zeros(n, int)], l0=np.zeros((n, 2)),
             G=np.zeros((n, 2, 3)), za=np.zeros((n, 3)), B=np.zeros((n, 2, 3)),
             SC=np.repeat(SC[None], n, 0), Ci=np.repeat(np.linalg.inv(C)[None], n, 0),
             rows=np.arange(n), cross=[], attached=np.zeros(n, bool))
    weak, strong = np.diag([1.0, 1.0]), np.diag([90.0, 1.0])   # row 2: floor at 90 along x
    est._birth_info = np.stack([weak, weak, strong])
    est._robust_priors(p, np.zeros((1, 3)), L, 25.0)
    info = p["Ci"]
    np.testing.assert_allclose(info[0], np.linalg.inv(C), rtol=1e-12)
    np.testing.assert_allclose(info[1], 0.25 * np.linalg.inv(C), rtol=1e-9)
    np.testing.assert_allclose(info[2], np.diag([90.0, 0.25 * 25.0]), rtol=1e-9)
    assert est.priors_gated == 2
    est.close()


def _ray_outer_product(z, bearings, depth, sigma_along, sigma_across):
    """The initialisation written as its formula: along = R(theta) b / |b|, across = along
    turned by +90 deg, cov = sigma_along^2 along along^T + sigma_across^2 across across^T."""
    b = np.asarray(bearings, float).reshape(-1, 2)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    c, s = np.cos(z[2]), np.sin(z[2])
    along = np.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1]], axis=1)
    across = np.stack([-along[:, 1], along[:, 0]], axis=1)
    depth = np.broadcast_to(np.asarray(depth, float), (b.shape[0],))[:, None]
    var_along = np.broadcast_to(np.asarray(sigma_along, float) ** 2, (b.shape[0],))
    means = np.asarray(z[:2], float) + depth * along
    cov = var_along[:, None, None] * np.einsum("ni,nj->nij", along, along) \
        + (sigma_across ** 2) * np.einsum("ni,nj->nij", across, across)
    return means, cov


@pytest.mark.parametrize("compiled", [False, True])
def test_the_initialisation_is_its_formula_bit_for_bit(compiled):
    """numpy's elementwise form and its C twin against the ray / outer-product formula on
    3,000 random cases (bearings from 1e-5 to 1e5 long, scalar and per-landmark depth and
    std-dev): the same means and covariances, zeros' signs included."""
    from bcmhe_ros.core.landmark_init import _kernel, initialise_from_bearings
    assert not compiled or _kernel() is not None
    rng = np.random.default_rng(0)
    bad = 0
    for t in range(3000):
        n = int(rng.integers(0, 40))
        b = rng.standard_normal((n, 2)) * 10.0 ** rng.uniform(-5, 5, (n, 1))
        z = rng.standard_normal(3) * [10, 10, 4]
        d = rng.uniform(0.1, 5, n) if t % 2 else 1.3
        sa = rng.uniform(0.01, 3, n) if t % 3 else 0.7
        want = _ray_outer_product(z, b, d, sa, 0.05)
        got = initialise_from_bearings(z, b, d, sa, 0.05, compiled=compiled)
        bad += not all(np.array_equal(x, y) and np.array_equal(np.signbit(x), np.signbit(y))
                       for x, y in zip(want, got))
    assert bad == 0
