"""The paper's batch MHE (P_k,ba, ``core.batch_mhe``): selectable like the other methods,
recovers trajectory and map on noise-free data, keeps its joint covariance SPD, and is at
least as accurate as the decomposition it is the baseline of (``paper``) on a noisy circle."""
import numpy as np
import pytest

from bcmhe_ros.core.batch_mhe import BatchMhe
from bcmhe_ros.core.estimator import BcdMhe
from bcmhe_ros.core.settings import profile
from bcmhe_ros.eval.evaluation import run_scenario, settings_for_scenario
from sim_ros import Simulator, load_scenario


def _settings(duration, **changes):
    cfg = load_scenario("circle", overrides={"duration": duration})
    return settings_for_scenario(cfg, "batch", **changes)


def test_profile_selects_the_batch_mhe_with_the_papers_window():
    s = profile("batch")
    assert (s.method, s.horizon, s.motion_links) == ("batch", 10, "inertial")
    with BcdMhe(s) as est:
        assert isinstance(est.engine, BatchMhe)
    with pytest.raises(ValueError, match="motion_links must be 'inertial' for method 'batch'"):
        profile("batch", motion_links="inertial+wheels")


def test_noise_free_data_gives_back_trajectory_and_map():
    # A landmark's initialisation prior at the nominal depth (sigma 0.5 m along the ray) is
    # the one wrong input on noise-free data; with the default it leaves a ~2.5 cm offset that
    # the arrival cost then keeps (as for 'paper', README). A wide prior along the ray:
    ov = {"duration": 20.0, "noise_scale": 0.0}
    r = run_scenario("circle", seed=0, overrides=ov,
                     settings=_settings(20.0, landmark_init_sigma_along=2.0))
    assert r.position_error.max() < 0.01
    assert r.heading_error.max() < 0.005
    final = np.array([np.linalg.norm(e - t) for e, t, _ in r.final_landmarks.values()])
    # the landmarks seen last have had little parallax yet (the worst is 0.2 m off)
    assert final.size > 40 and final.mean() < 0.01 and np.percentile(final, 90) < 0.01


def test_joint_covariance_stays_symmetric_positive_definite():
    s = _settings(15.0)
    cfg = load_scenario("circle", overrides={"duration": 15.0})
    est = BatchMhe(s)
    worst = np.inf
    for tick in Simulator(cfg, seed=1).ticks():
        y = tick.bearings
        if tick.k == 0:
            e = est.start(y.stamp_ns, y.ids, y.bearings)
        else:
            W = np.stack([w.omega for w in tick.odometry])
            e = est.step(y.stamp_ns, W, tick.inertial.delta, y.ids, y.bearings)
        Pi = est._Pi
        assert Pi.shape == (3 + 2 * est.n_landmarks,) * 2
        np.testing.assert_array_equal(Pi, Pi.T)
        worst = min(worst, np.linalg.eigvalsh(Pi).min())
        assert np.linalg.eigvalsh(e.pose_covariance).min() > 0
        if e.landmark_ids.size:
            assert np.linalg.eigvalsh(e.landmark_covariances).min() > 0
    assert worst > 0
    assert est.k == 150 and est.n_landmarks > 40


def test_at_least_as_accurate_as_its_decomposition_on_a_noisy_circle():
    cfg = load_scenario("circle", overrides={"duration": 20.0})
    rmse = {}
    for name in ("batch", "paper"):
        rmse[name] = [np.sqrt(np.mean(run_scenario(
            "circle", seed=seed, overrides={"duration": 20.0},
            settings=settings_for_scenario(cfg, name)).position_error ** 2))
            for seed in range(3)]
    # measured: batch 0.047 / 0.035 / 0.051 m, paper 0.165 / 0.086 / 0.070 m
    assert np.mean(rmse["batch"]) <= np.mean(rmse["paper"])
    assert np.mean(rmse["batch"]) < 0.07


def _bearing(z, l):
    d = l - z[:2]
    c, s = np.cos(z[2]), np.sin(z[2])
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]]) / np.linalg.norm(d)


def test_window_solution_is_the_optimum_of_p_k_ba_written_independently():
    """The cost of P_k,ba rebuilt from the window records (numpy bearing model, scipy's
    least-squares solver from the estimator's solution) has its optimum where ours is."""
    from scipy.optimize import least_squares

    s = _settings(4.0, window_iterations=15)
    cfg = load_scenario("circle", overrides={"duration": 4.0})
    est = BatchMhe(s)
    for tick in Simulator(cfg, seed=2).ticks():
        y = tick.bearings
        if tick.k == 0:
            est.start(y.stamp_ns, y.ids, y.bearings)
        else:
            est.step(y.stamp_ns, np.stack([w.omega for w in tick.odometry]),
                     tick.inertial.delta, y.ids, y.bearings)
    recs = list(est.window)
    assert len(recs) == s.horizon + 1 and recs[-1].k == 40
    start, lm = recs[0], est.map
    S = np.unique(np.concatenate([r.seen for r in recs]))
    n_start = (start.Pi.shape[0] - 3) // 2
    old, young = S[S < n_start], S[S >= n_start]
    a = np.concatenate([np.arange(3), (3 + 2 * old[:, None] + np.arange(2)).ravel()])
    La = np.linalg.cholesky(np.linalg.inv(start.Pi[np.ix_(a, a)]))
    xa_hat = np.concatenate([start.z_hat, start.l_hat[old].ravel()])
    Lq = np.linalg.cholesky(np.linalg.inv(s.Q_in))
    Lr = np.linalg.cholesky(np.linalg.inv(s.R_vis))
    col = {int(r): i for i, r in enumerate(S)}
    W = len(recs)

    def unpack(x):
        return x[:3 * W].reshape(W, 3), x[3 * W:].reshape(-1, 2)

    def residuals(x):
        Z, L = unpack(x)
        xa = np.concatenate([Z[0], np.concatenate([L[col[int(r)]] for r in old])
                             if old.size else np.zeros(0)])
        out = [La.T @ (xa - xa_hat)]
        for r in young:
            Li = np.linalg.cholesky(np.linalg.inv(lm.initial_covariances[r]))
            out.append(Li.T @ (L[col[int(r)]] - lm.initial_means[r]))
        for w in range(W - 1):
            out.append(Lq.T @ (Z[w + 1] - Z[w] - recs[w + 1].u_in))
        for w, rec in enumerate(recs):
            for r, yb in zip(rec.seen, rec.bearings):
                out.append(Lr.T @ (yb - _bearing(Z[w], L[col[int(r)]])))
        return np.concatenate(out)

    ours = np.concatenate([np.stack([est._solution[r.k] for r in recs]).ravel(),
                           lm.means[S].ravel()])
    ref = least_squares(residuals, ours, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    assert ref.success
    np.testing.assert_allclose(ours, ref.x, atol=1e-7)
    assert 0.5 * np.sum(residuals(ours) ** 2) <= ref.cost * (1 + 1e-9) + 1e-12
