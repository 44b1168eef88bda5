"""The shield and the braking set: every command leaves inside the bounds and viable."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fmu_controller import safety
from fmu_controller.errors import MpcInputError
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_result import MotorCommand

TOL = 1e-9


@st.composite
def bound_sets(draw) -> safety.MotionBounds:
    """Random but valid bound sets (asymmetric, narrow and wide, any viability factor >= 1)."""
    def vec(lo, hi):
        return [draw(st.floats(lo, hi)) for _ in range(5)]
    theta_max = vec(0.5, 300.0)
    theta_min = [-draw(st.floats(0.0, 300.0)) - 0.1 for _ in range(5)]
    v_max, v_min = vec(0.01, 100.0), [-x for x in vec(0.01, 100.0)]
    a_max, a_min = vec(0.1, 100.0), [-x for x in vec(0.1, 100.0)]
    cfg = MpcConfig(theta_max_rad=theta_max, theta_min_rad=theta_min, theta_dot_max_rad_s=v_max,
                    theta_dot_min_rad_s=v_min, theta_ddot_max_rad_s2=a_max, theta_ddot_min_rad_s2=a_min,
                    viability_factor=draw(st.floats(1.0, 3.0)))
    return safety.MotionBounds.from_config(cfg)


wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e3, 1e3))
wild_vec = st.lists(wild, min_size=5, max_size=5).map(np.array)


def _scale(b: safety.MotionBounds) -> float:
    return TOL * max(1.0, float(np.max(np.abs(b.theta_max))), float(np.max(np.abs(b.theta_min))))


@settings(max_examples=300, deadline=None)
@given(b=bound_sets(), theta=wild_vec, v=wild_vec, a=wild_vec, ft=wild_vec, fv=wild_vec)
def test_shield_output_is_always_inside_bounds_and_viable(b, theta, v, a, ft, fv):
    # The fallback itself comes from a projected state, as the controller builds it.
    f_theta, f_v = safety.project_state(b, np.nan_to_num(ft), np.nan_to_num(fv))
    fallback = safety.stop_step(b, f_theta, f_v)
    out, change = safety.shield(b, MotorCommand(theta_rad=theta, theta_dot_rad_s=v, theta_ddot_rad_s2=a), fallback)
    assert safety.violation(b, out.theta_rad, out.theta_dot_rad_s, out.theta_ddot_rad_s2) <= _scale(b)
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(v)) and np.all(np.isfinite(a))):
        assert change == math.inf


@settings(max_examples=200, deadline=None)
@given(b=bound_sets(), theta=wild_vec, v=wild_vec)
def test_braking_from_any_projected_state_stays_viable_and_stops(b, theta, v):
    th, vel = safety.project_state(b, np.nan_to_num(theta), np.nan_to_num(v))
    assert safety.violation(b, th, vel) <= _scale(b)
    # The continuous stop point lies inside the bounds (sufficiency of the braking rows).
    stop_up = th + np.where(vel > 0, vel ** 2 / (2 * -b.theta_ddot_min), 0.0)
    stop_low = th - np.where(vel < 0, vel ** 2 / (2 * b.theta_ddot_max), 0.0)
    assert np.all(stop_up <= b.theta_max + _scale(b)) and np.all(stop_low >= b.theta_min - _scale(b))
    # Discrete braking stays in V at every sample (invariance) and reaches rest in the expected steps.
    steps = int(np.max(np.ceil(np.abs(vel) / (np.minimum(-b.theta_ddot_min, b.theta_ddot_max) * b.dt_s)))) + 1
    for _ in range(min(steps, 100)):  # long stops (weak brakes) are checked over their first 1 s
        cmd = safety.stop_step(b, th, vel)
        assert safety.violation(b, cmd.theta_rad, cmd.theta_dot_rad_s, cmd.theta_ddot_rad_s2) <= _scale(b)
        assert np.all(np.abs(cmd.theta_dot_rad_s) <= np.abs(vel) + 1e-12)
        th, vel = cmd.theta_rad, cmd.theta_dot_rad_s
    if steps <= 100:
        assert np.all(np.abs(vel) <= 1e-9)


@settings(max_examples=200, deadline=None)
@given(b=bound_sets(), theta=wild_vec, v=wild_vec)
def test_coasting_from_any_projected_state_stays_viable_and_brakes_only_where_it_must(b, theta, v):
    th, vel = safety.project_state(b, np.nan_to_num(theta), np.nan_to_num(v))
    for _ in range(30):  # a stream's coasting tail and more
        nth, nvel = safety.coast_step(b, th, vel)
        assert safety.violation(b, nth, nvel) <= _scale(b)
        kept = nvel == vel
        # a motor keeps its velocity exactly where the coast stays viable, else takes the braking step
        np.testing.assert_array_equal(nth[kept], (th + vel * b.dt_s)[kept])
        stop = safety.stop_step(b, th, vel)
        np.testing.assert_array_equal(nth[~kept], stop.theta_rad[~kept])
        th, vel = nth, nvel


def test_coasting_far_from_the_bounds_keeps_the_velocity_and_near_one_brakes():
    b = safety.MotionBounds.from_config(MpcConfig(theta_dot_max_rad_s=10.0, theta_ddot_max_rad_s2=10.0))
    theta, v = np.zeros(5), np.full(5, 5.0)
    th, w = safety.coast_step(b, theta, v)
    np.testing.assert_array_equal(w, v)
    np.testing.assert_allclose(th, theta + v * b.dt_s)
    near = b.theta_max - 5.0 * (b.c_up + 0.5 * b.dt_s)  # one coast step from leaving V (upper braking row)
    th, w = safety.coast_step(b, near, v)
    assert np.all(w < v) and safety.violation(b, th, w) <= 0.0


def test_half_chord_braking_set_is_not_invariant_which_is_why_the_factor_is_at_least_one():
    # With c = v_max/(2 a_max) the state on the braking row at v_max cannot stay on it: the row
    # value grows under full braking (the reason MpcConfig rejects viability_factor < 1).
    v_max, a_max, dt = 10.0, 10.0, 0.01
    c = v_max / (2 * a_max)
    theta, v = 100.0 - c * v_max, v_max
    theta1, v1 = theta + v * dt - 0.5 * a_max * dt * dt, v - a_max * dt
    assert theta1 + c * v1 > 100.0
    b = safety.MotionBounds.from_config(MpcConfig())
    assert np.allclose(b.c_up, v_max / a_max)


def test_projection_is_identity_inside_and_shield_reports_no_change():
    b = safety.MotionBounds.from_config(MpcConfig())
    theta, v = np.array([10.0, -3.0, 2.0, 30.0, -5.0]), np.array([1.0, -0.5, 0.2, 0.0, 2.0])
    th, vel = safety.project_state(b, theta, v)
    assert np.array_equal(th, theta) and np.array_equal(vel, v)
    cmd = MotorCommand(theta_rad=theta, theta_dot_rad_s=v, theta_ddot_rad_s2=np.ones(5))
    out, change = safety.shield(b, cmd, cmd)
    assert change == 0.0 and np.array_equal(out.theta_rad, theta)


def test_shield_repairs_a_command_heading_into_a_bound():
    b = safety.MotionBounds.from_config(MpcConfig())
    theta = np.array([279.0, 0.0, 0.0, 0.0, 0.0])  # 1 rad from the roll bound at 9 rad/s: cannot stop
    v = np.array([9.0, 0.0, 0.0, 0.0, 0.0])
    out, change = safety.shield(b, MotorCommand(theta_rad=theta, theta_dot_rad_s=v,
                                                theta_ddot_rad_s2=np.array([50.0, 0, 0, 0, 0])),
                                MotorCommand(theta_rad=theta, theta_dot_rad_s=v, theta_ddot_rad_s2=np.zeros(5)))
    assert change > 1.0
    assert out.theta_rad[0] + b.c_up[0] * out.theta_dot_rad_s[0] <= b.theta_max[0] + 1e-9
    assert out.theta_ddot_rad_s2[0] == 10.0


def test_wrong_shapes_raise_naming_the_argument():
    b = safety.MotionBounds.from_config(MpcConfig())
    with pytest.raises(MpcInputError, match="theta"):
        safety.project_state(b, np.zeros(4), np.zeros(5))
    with pytest.raises(MpcInputError, match="expected equal shapes"):
        safety.violation(b, np.zeros(5), np.zeros(6))
