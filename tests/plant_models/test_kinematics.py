"""Nominal kinematics: home pose, numpy == casadi, analytic Jacobian, the paper's path reachable."""

import casadi as ca
import numpy as np
import pytest

from plant_models import kinematics as K
from plant_models import params as P

BOUNDS = np.asarray(P.THETA_MAX_RAD)


def _random_thetas(n: int, seed: int = 0, fraction: float = 0.9) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-fraction, fraction, (n, P.N_MOTORS)) * BOUNDS


def test_home_pose_is_straight_along_z():
    tip = K.tip_position_np(np.zeros(P.N_MOTORS))
    np.testing.assert_allclose(tip, [0.0, 0.0, P.HOME_TIP_Z_M], atol=1e-15)
    np.testing.assert_allclose(K.joint_angles_np(np.zeros(P.N_MOTORS)), 0.0, atol=1e-15)


def test_motor_bounds_reach_the_joint_limits_after_more_than_one_turn():
    q = K.joint_angles_np(BOUNDS)
    assert q[1] == pytest.approx(P.JOINT_LIMIT_ELBOW_RAD)
    assert q[2] == pytest.approx(2 * np.arcsin(P.ELBOW_COUPLING * np.sin(P.JOINT_LIMIT_ELBOW_RAD / 2)))
    assert q[5] == pytest.approx(P.JOINT_LIMIT_WRIST_RAD)
    assert np.all(BOUNDS[1:] > 2 * np.pi)  # "more than one full turn"


def test_numpy_and_casadi_forms_agree():
    f = K.tip_position_function()
    for theta in _random_thetas(20):
        np.testing.assert_allclose(np.asarray(f(theta)).ravel(), K.tip_position_np(theta), rtol=0, atol=1e-15)


def test_batched_evaluation_matches_pointwise():
    thetas = _random_thetas(7, seed=3).reshape(7, 1, 5)
    batched = K.tip_position_np(thetas)
    assert batched.shape == (7, 1, 3)
    for i in range(7):
        np.testing.assert_allclose(batched[i, 0], K.tip_position_np(thetas[i, 0]), atol=0)


def test_analytic_jacobian_matches_central_differences_and_casadi_ad():
    thetas = _random_thetas(10, seed=1)
    jac = K.tip_jacobian_np(thetas)
    h = 1e-5
    eye = np.eye(P.N_MOTORS)
    fd = np.stack([(K.tip_position_np(thetas + h * eye[i]) - K.tip_position_np(thetas - h * eye[i])) / (2 * h)
                   for i in range(P.N_MOTORS)], axis=-1)
    # Central differences: O(h^2) truncation (~1e-13 here) plus rounding ~1e-16/h.
    np.testing.assert_allclose(jac, fd, atol=1e-10)
    sym = ca.SX.sym("t", P.N_MOTORS)
    ad = ca.Function("j", [sym], [ca.jacobian(K.tip_position_casadi(sym), sym)])
    for theta, j in zip(thetas, jac):
        np.testing.assert_allclose(np.asarray(ad(theta)), j, atol=1e-14)


def test_joint_map_inverse_roundtrip():
    thetas = _random_thetas(10, seed=2)
    q = K.joint_angles_np(thetas)
    main = q[:, [0, 1, 3, 5, 6]]
    np.testing.assert_allclose(K.motor_positions_from_joints(main), thetas, rtol=1e-12, atol=1e-12)


def test_paper_path_is_reachable_inside_the_motor_bounds_with_margin():
    """Two loops of eq. (4), followed by continuation IK: every point reached within 95 % bounds."""
    xi = np.linspace(0.0, 1.0, 201)
    targets = K.path_point(xi)
    theta = None
    worst = np.zeros(P.N_MOTORS)
    for target in targets:
        theta = K.inverse_kinematics(target, theta)
        np.testing.assert_allclose(K.tip_position_np(theta), target, atol=1e-8)
        worst = np.maximum(worst, np.abs(theta) / BOUNDS)
    assert np.all(worst < 0.95)


def test_unreachable_target_is_an_error_naming_the_target():
    with pytest.raises(K.InverseKinematicsError, match="target_m"):
        K.inverse_kinematics([0.0, 0.0, 0.2])


def test_wrong_shape_is_rejected():
    with pytest.raises(ValueError, match="theta"):
        K.tip_position_np(np.zeros(4))
