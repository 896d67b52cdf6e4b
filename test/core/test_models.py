"""The models of section II: every CasADi derivative against central finite differences."""
import numpy as np
import pytest

from bcmhe_ros.core.models import Models
from bcmhe_ros.core.robot import RobotParams, diff_drive_numpy

ROBOT = RobotParams(D=0.043, R_r=0.1, R_l=0.1)
M = Models(ROBOT, dt_odo=0.01, m=10)
RNG = np.random.default_rng(7)


def fd_jacobian(fun, x, eps=1e-6):
    """Central differences of a numpy function at x."""
    x = np.asarray(x, float)
    f0 = np.asarray(fun(x), float).ravel()
    J = np.zeros((f0.size, x.size))
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = eps
        J[:, i] = (np.asarray(fun(x + dx)).ravel() - np.asarray(fun(x - dx)).ravel()) / (2 * eps)
    return J


def test_continuous_model_matches_paper_equation():
    z = np.array([0.3, -0.2, 0.7])
    w = np.array([4.0, 3.0])
    v = (4.0 * 0.1 + 3.0 * 0.1) / 2
    expected = [v * np.cos(0.7), v * np.sin(0.7), (4.0 * 0.1 - 3.0 * 0.1) / 0.043]
    np.testing.assert_allclose(np.asarray(M.f(z, w)).ravel(), expected, rtol=1e-14)
    np.testing.assert_allclose(diff_drive_numpy(z, w, ROBOT), expected, rtol=1e-14)


def test_f_dis_is_exact_for_constant_wheel_speeds():
    """For constant wheel speeds the robot drives an arc: closed form to compare RK4 with."""
    z0 = np.array([0.1, 0.2, 0.3])
    w = np.array([5.0, 4.0])
    W = np.tile(w, (10, 1))
    v = (w[0] * 0.1 + w[1] * 0.1) / 2
    om = (w[0] * 0.1 - w[1] * 0.1) / 0.043
    T = 0.1
    th1 = z0[2] + om * T
    exact = [z0[0] + v / om * (np.sin(th1) - np.sin(z0[2])),
             z0[1] - v / om * (np.cos(th1) - np.cos(z0[2])), th1]
    np.testing.assert_allclose(M.f_dis_np(z0, W), exact, atol=1e-9)


@pytest.mark.parametrize("trial", range(5))
def test_step_jacobians_F_G_match_finite_differences(trial):
    z = RNG.normal(size=3)
    w = RNG.normal(3.0, 2.0, size=2)
    F = np.asarray(M.F(z, w))
    G = np.asarray(M.G(z, w))
    np.testing.assert_allclose(F, fd_jacobian(lambda zz: M.step(zz, w), z), atol=1e-8)
    np.testing.assert_allclose(G, fd_jacobian(lambda ww: M.step(z, ww), w), atol=1e-8)


def test_predict_propagates_mean_and_covariance_step_by_step():
    """predict == m applications of z <- step(z), P <- F P F^T + G Q G^T (docs/design.md T2)."""
    z = np.array([0.0, 0.0, 0.4])
    P = np.diag([1e-4, 2e-4, 3e-4])
    Q = np.diag([0.009, 0.009])
    W = RNG.normal(3.0, 0.5, size=(10, 2))
    zi, Pi = z.copy(), P.copy()
    for i in range(10):
        F, G = np.asarray(M.F(zi, W[i])), np.asarray(M.G(zi, W[i]))
        Pi = F @ Pi @ F.T + G @ Q @ G.T
        zi = np.asarray(M.step(zi, W[i])).ravel()
    zm, Pm = M.predict_np(z, P, W, Q)
    np.testing.assert_allclose(zm, zi, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(Pm, Pi, rtol=1e-12, atol=1e-18)
    # the Jacobian of the whole period f_dis,m against finite differences too
    Jz = fd_jacobian(lambda zz: M.f_dis_np(zz, W), z)
    Fprod = np.eye(3)
    zi = z.copy()
    for i in range(10):
        Fprod = np.asarray(M.F(zi, W[i])) @ Fprod
        zi = np.asarray(M.step(zi, W[i])).ravel()
    np.testing.assert_allclose(Fprod, Jz, atol=1e-8)


def test_bearing_is_the_body_frame_unit_vector():
    z = np.array([1.0, 1.0, np.pi / 2])   # facing +y
    l = np.array([1.0, 3.0])              # straight ahead
    np.testing.assert_allclose(np.asarray(M.h(z, l)).ravel(), [1.0, 0.0], atol=1e-15)
    l = np.array([0.0, 1.0])              # to the robot's left is -x in the world when facing +y
    np.testing.assert_allclose(np.asarray(M.h(z, l)).ravel(), [0.0, 1.0], atol=1e-15)


@pytest.mark.parametrize("trial", range(5))
def test_bearing_jacobians_match_finite_differences(trial):
    z = RNG.normal(size=3)
    l = z[:2] + RNG.normal(size=2) * 2.0
    Hz = np.asarray(M.H_z(z, l))
    Hl = np.asarray(M.H_l(z, l))
    np.testing.assert_allclose(Hz, fd_jacobian(lambda zz: M.h(zz, l), z), atol=1e-7)
    np.testing.assert_allclose(Hl, fd_jacobian(lambda ll: M.h(z, ll), l), atol=1e-7)
    # the bearing only constrains the direction: H_l maps the ray direction to zero
    ray = (l - z[:2]) / np.linalg.norm(l - z[:2])
    np.testing.assert_allclose(Hl @ ray, 0.0, atol=1e-12)


def test_batched_bearing_jacobians_equal_single_calls():
    Z = RNG.normal(size=(37, 3))
    L = Z[:, :2] + RNG.normal(size=(37, 2)) + 0.5
    y, Hz, Hl = M.h_jac_batch(Z, L)
    for i in range(37):
        np.testing.assert_array_equal(y[i], np.asarray(M.h(Z[i], L[i])).ravel())
        np.testing.assert_array_equal(Hz[i], np.asarray(M.H_z(Z[i], L[i])))
        np.testing.assert_array_equal(Hl[i], np.asarray(M.H_l(Z[i], L[i])))


def test_bad_robot_parameters_are_rejected():
    with pytest.raises(ValueError, match="D"):
        RobotParams(D=0.0)
    with pytest.raises(ValueError, match="m"):
        Models(ROBOT, 0.01, 0)
