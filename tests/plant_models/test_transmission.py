"""The tendon-transmission plant: physical properties, numerics, command handling, parameters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from plant_models import kinematics as K
from plant_models import params as P
from plant_models.plant_params import (PAPER_TABLE1_TEST_RMSE_MNM, TENDON_NAMES, PlantConfigError,
                                       PlantParams)
from plant_models.tip_position import tip_from_joints
from plant_models.transmission import OUTPUT_LAYOUT, TendonPlant

DT = P.STEP_S
W = P.MOTOR_NAMES.index("W")
W_TENDON = TENDON_NAMES.index("W")
QUIET = dict(tau_noise_scale=0.0)


def _run(plant: TendonPlant, theta_cmd: np.ndarray, theta_dot_cmd: np.ndarray) -> dict[str, np.ndarray]:
    """Step through (n, 5) commands; collect measured outputs, applied torque and joint travel."""
    rows = {"theta": [], "tau": [], "tau_applied": [], "x": [], "q": [], "tip": []}
    for cmd, vel in zip(theta_cmd, theta_dot_cmd):
        out = plant.step(cmd, vel)
        rows["theta"].append(out.theta.copy())
        rows["tau"].append(out.tau_mnm.copy())
        rows["tau_applied"].append(plant.tau_applied_mnm)
        rows["x"].append(plant.joint_travel)
        rows["q"].append(out.q.copy())
        rows["tip"].append(out.tip.copy())
    return {k: np.asarray(v) for k, v in rows.items()}


def _single_motor(motor: int, positions: np.ndarray, base: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Commands moving one motor along ``positions`` (desired at each step's end), others held."""
    base = np.zeros(P.N_MOTORS) if base is None else base
    cmd = np.tile(base, (len(positions), 1))
    cmd[:, motor] = positions
    vel = np.zeros_like(cmd)
    vel[:, motor] = np.gradient(positions, DT)
    return cmd, vel


# --- start, equilibrium, nominal limit -----------------------------------------------------------

def test_starts_at_rest_with_the_elastic_load_already_carried():
    theta0 = np.array([0.0, 20.0, -15.0, 40.0, 10.0])
    plant = TendonPlant(PlantParams(**QUIET), theta0)
    hold = plant.tau_applied_mnm
    run = _run(plant, np.tile(theta0, (100, 1)), np.zeros((100, 5)))
    np.testing.assert_allclose(run["theta"], np.tile(theta0, (100, 1)), atol=1e-9)
    np.testing.assert_allclose(run["tau_applied"], np.tile(hold, (100, 1)), atol=1e-9)
    # The bent joints hold a load that pulls toward straight: same sign as the bend, roll none.
    assert hold[0] == 0.0 and np.all(np.sign(hold[1:5]) == np.sign(theta0[1:]))


def test_rigid_backlash_free_tendons_give_the_nominal_kinematics():
    params = PlantParams(backlash_scale=0.0, tendon_stiffness_nm_per_rad=(10.0,) * 7, **QUIET)
    rng = np.random.default_rng(4)
    theta0 = rng.uniform(-0.6, 0.6, P.N_MOTORS) * np.asarray(P.THETA_MAX_RAD)
    plant = TendonPlant(params, theta0)
    target = theta0 + rng.uniform(-3.0, 3.0, P.N_MOTORS)
    cmd = theta0 + (target - theta0) * np.linspace(0.0, 1.0, 200)[:, None]
    _run(plant, np.vstack([cmd, np.tile(target, (100, 1))]), np.zeros((300, 5)))
    np.testing.assert_allclose(plant.q, K.joint_angles_np(plant.theta), atol=2e-5)
    np.testing.assert_allclose(plant.tip, K.tip_position_np(plant.theta), atol=1e-6)


def test_fast_forward_kinematics_matches_the_generic_chain():
    rng = np.random.default_rng(0)
    for q in rng.uniform(-1.2, 1.2, (50, P.N_JOINTS)):
        np.testing.assert_allclose(tip_from_joints(q.tolist()), K.tip_position_from_joints(list(q)),
                                   rtol=0, atol=1e-15)


def test_output_vector_layout_matches_the_accessors():
    plant = TendonPlant(PlantParams(), [1.0, 2.0, 3.0, 4.0, 5.0])
    out = plant.step([1.5, 2.5, 3.5, 4.5, 5.5], [0.0] * 5)
    for name, where in OUTPUT_LAYOUT.items():
        np.testing.assert_array_equal(out.vector[where], getattr(plant, name))
    assert not out.vector.flags.writeable  # outputs cannot corrupt the plant


# --- servo ---------------------------------------------------------------------------------------

def test_servo_tracks_a_slow_command_within_30_mrad():
    """5 rad sinusoids, 3 s period (10.5 rad/s peak), with velocity feed-forward, every motor."""
    t = DT * np.arange(1, 601)
    w = 2 * np.pi / 3.0
    cmd = np.outer(5.0 * np.sin(w * t), np.ones(P.N_MOTORS))
    vel = np.outer(5.0 * w * np.cos(w * t), np.ones(P.N_MOTORS))
    run = _run(TendonPlant(PlantParams(**QUIET)), cmd, vel)
    err = np.abs(run["theta"] - cmd)[100:]  # after the first second
    assert err.max() < 0.03  # measured 0.020 rad: the friction reversals the integral takes up


def test_torque_saturates_at_the_limit_even_for_a_huge_step():
    plant = TendonPlant(PlantParams(**QUIET))
    target = np.array(P.THETA_MAX_RAD) * np.array([1, 1, -1, 1, -1])
    run = _run(plant, np.tile(target, (300, 1)), np.full((300, 5), 1e6))
    peak = np.abs(run["tau_applied"]).max()
    assert peak <= 1e3 * P.TAU_MOTOR_MAX_NM + 1e-12
    assert peak >= 1e3 * P.TAU_MOTOR_MAX_NM - 1e-12  # it did saturate
    assert np.all(np.isfinite(run["theta"]))
    np.testing.assert_allclose(plant.theta, target, atol=0.1)  # and still arrives


def test_integral_action_removes_the_static_error_under_load():
    theta0 = np.array([0.0, 0.0, 0.0, 20.0, 0.0])
    plant = TendonPlant(PlantParams(**QUIET), theta0)
    cmd, vel = _single_motor(W, np.linspace(20.0, 40.0, 200), theta0)
    _run(plant, np.vstack([cmd, np.tile(cmd[-1], (300, 1))]), np.vstack([vel, np.zeros((300, 5))]))
    assert abs(plant.theta[W] - 40.0) < 1e-4
    assert plant.tau_applied_mnm[W] > 0.5  # while holding a real elastic load


# --- tendon physics ------------------------------------------------------------------------------

def test_backlash_dead_zone_joint_still_while_motor_reverses_inside_the_gap():
    """Centred in the play, the motor reverses twice across 80 % of the gap: the joint stays.

    Beyond the gap the tendon engages and the joint follows, half a gap (plus stretch) behind;
    without backlash the same motor motion moves the joint all along.
    """
    params = PlantParams(**QUIET)
    half_gap = 0.5 * params.backlash_rad[W_TENDON]
    a = 0.8 * half_gap
    inside = np.concatenate([np.linspace(0, a, 40), np.linspace(a, -a, 80), np.linspace(-a, 0, 40)])
    outside = np.concatenate([np.linspace(0, 1.0, 200), np.ones(100)])
    cmd, vel = _single_motor(W, np.concatenate([inside, outside]))
    for backlash_scale in (1.0, 0.0):
        plant = TendonPlant(dataclasses.replace(params, backlash_scale=backlash_scale))
        run = _run(plant, cmd, vel)
        x_inside = run["x"][: len(inside), W_TENDON]
        motor_travel = np.abs(run["theta"][: len(inside), W]).max()
        lag = plant.motor_positions[W] - plant.joint_travel[W_TENDON]
        if backlash_scale:
            assert motor_travel > 0.7 * half_gap  # the motor did cross most of the gap
            assert np.abs(x_inside).max() < 1e-9  # the joint did not move
            assert half_gap < lag < half_gap + 0.05  # half a gap behind, plus tendon stretch
        else:
            assert np.abs(x_inside).max() > 0.5 * motor_travel
            assert lag < 0.05


def test_torque_hysteresis_loop_has_area_from_friction():
    """A slow sinusoid about a bent posture: the torque-position loop encloses friction work."""
    theta0 = np.array([0.0, 0.0, 0.0, 20.0, 0.0])
    t = DT * np.arange(1, 1201)
    w = 2 * np.pi / 4.0
    cmd, _ = _single_motor(W, 20.0 + 2.0 * np.sin(w * t), theta0)
    vel = np.zeros_like(cmd)
    vel[:, W] = 2.0 * w * np.cos(w * t)
    areas = {}
    for friction_scale in (1.0, 0.0):
        params = PlantParams(friction_scale=friction_scale, **QUIET)
        run = _run(TendonPlant(params, theta0), cmd, vel)
        theta, tau = run["theta"][-400:, W], run["tau_applied"][-400:, W]  # last full period
        theta, tau = np.append(theta, theta[0]), np.append(tau, tau[0])
        areas[friction_scale] = np.sum(0.5 * (tau[1:] + tau[:-1]) * np.diff(theta))  # ∮ tau dtheta
    coulomb_mnm = 1e3 * PlantParams().coulomb_friction_nm[W]
    assert areas[0.0] > 0.0  # the flexible section's damping alone dissipates a little
    # Dahl friction adds at least its Coulomb floor around the loop: 4 · amplitude · level.
    assert areas[1.0] - areas[0.0] > 0.9 * 4 * 2.0 * coulomb_mnm


def test_elbow_drives_both_coupled_joints_the_second_at_half_travel():
    plant = TendonPlant(PlantParams(**QUIET), [0.0, 10.0, -5.0, 0.0, 0.0])
    cmd = np.outer(np.linspace(0.0, 1.0, 200), [0.0, 20.0, -15.0, 0.0, 0.0]) + [0.0, 10.0, -5.0, 0.0, 0.0]
    _run(plant, np.vstack([cmd, np.tile(cmd[-1], (100, 1))]), np.zeros((300, 5)))  # moved, then held
    np.testing.assert_allclose(plant.theta[1:3], [30.0, -20.0], atol=0.01)
    q = dict(zip(P.JOINT_NAMES, plant.q))
    nominal = dict(zip(P.JOINT_NAMES, K.joint_angles_np(plant.theta)))
    for a, b in (("e1a", "e1b"), ("e2a", "e2b")):
        assert np.sign(q[a]) == np.sign(q[b]) != 0
        assert 0.4 < q[b] / q[a] < 0.6  # about half (exactly half of the travel, asin nearly linear)
        assert abs(q[a]) < abs(nominal[a])  # stretch and play keep the true joint short of nominal


# --- the paper's torque scale --------------------------------------------------------------------

@pytest.fixture(scope="module")
def circle_ik() -> tuple[np.ndarray, np.ndarray]:
    """The eq. (4) circle by continuation IK, 161 points over xi in [0, 1]."""
    xi = np.linspace(0.0, 1.0, 161)
    theta, out = None, []
    for point in K.path_point(xi):
        theta = K.inverse_kinematics(point, theta)
        out.append(theta)
    return xi, np.asarray(out)


def _circle_torques(circle_ik, period_s: float) -> np.ndarray:
    xi_ik, theta_ik = circle_ik
    n = int(round(period_s / DT))
    xi = DT * np.arange(1, n + 1) / period_s
    cmd = np.stack([np.interp(xi, xi_ik, theta_ik[:, i]) for i in range(P.N_MOTORS)], axis=1)
    vel = np.gradient(cmd, DT, axis=0)
    return _run(TendonPlant(PlantParams(**QUIET), theta_ik[0]), cmd, vel)["tau_applied"]


def test_circle_at_30_s_needs_half_to_one_and_a_half_mnm_on_the_busiest_motor(circle_ik):
    tau30 = np.abs(_circle_torques(circle_ik, 30.0))
    busiest = tau30.max(axis=0).max()
    assert 0.5 <= busiest <= 1.5
    assert np.all(tau30.max(axis=0) < 1.5)  # not "3 mN.m everywhere"
    # The roll, which makes the circle, carries mostly Coulomb friction: twice the speed adds only
    # its small viscous part (~0.03 mN.m), so slowing down barely lowers the torque (the paper's
    # s-bar of 0.93-0.95 at T = 30 s needs that; see plant_params).
    tau15 = np.abs(_circle_torques(circle_ik, 15.0))
    steady = slice(100, None)
    roll30, roll15 = np.median(tau30[steady, 0]), np.median(tau15[steady, 0])
    assert roll30 > 0.08
    assert 0.01 < roll15 - roll30 < 0.1


def test_another_posture_for_the_same_tip_holds_less_torque():
    """The IK posture bends the wrist; sharing the bend over elbows and jaws lowers the peak torque."""
    start = K.path_point(0.0)
    wrist_heavy = K.inverse_kinematics(start)
    shared = K.inverse_kinematics(start, [-42.0, -8.8, -7.3, 17.0, -32.9])
    for posture in (wrist_heavy, shared):
        np.testing.assert_allclose(K.tip_position_np(posture), start, atol=1e-8)
    peak = {name: np.abs(TendonPlant(PlantParams(**QUIET), posture).tau_applied_mnm).max()
            for name, posture in (("wrist", wrist_heavy), ("shared", shared))}
    assert peak["wrist"] > 0.5
    assert peak["shared"] < 0.6 * peak["wrist"]


# --- noise and determinism -----------------------------------------------------------------------

def _noisy_run(seed: int, steps: int = 300) -> dict[str, np.ndarray]:
    t = DT * np.arange(1, steps + 1)
    cmd = np.outer(np.sin(t), np.full(P.N_MOTORS, 3.0))
    vel = np.outer(np.cos(t), np.full(P.N_MOTORS, 3.0))
    return _run(TendonPlant(PlantParams(noise_seed=seed)), cmd, vel)


def test_same_seed_same_outputs_other_seed_other_noise_only():
    a, b, c = _noisy_run(7), _noisy_run(7), _noisy_run(8)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])
    np.testing.assert_array_equal(a["tau_applied"], c["tau_applied"])  # the physics is the same
    np.testing.assert_array_equal(a["theta"], c["theta"])
    assert np.all(np.abs(a["tau"] - c["tau"]).max(axis=0) > 0)


def test_sensor_noise_has_the_paper_table_1_spread():
    run = _noisy_run(3, steps=2000)
    std = (run["tau"] - run["tau_applied"]).std(axis=0)
    np.testing.assert_allclose(std, PAPER_TABLE1_TEST_RMSE_MNM, rtol=0.1)  # 2000 samples: ~2 % s.e.


def test_reset_replays_the_same_run():
    plant = TendonPlant(PlantParams(noise_seed=5), [0.0, 5.0, 0.0, 10.0, 0.0])
    cmd, vel = _single_motor(1, np.linspace(5.0, 8.0, 50), np.array([0.0, 5.0, 0.0, 10.0, 0.0]))
    first = _run(plant, cmd, vel)
    plant.reset()
    assert plant.steps == 0
    second = _run(plant, cmd, vel)
    for key in first:
        np.testing.assert_array_equal(first[key], second[key])


# --- bad commands --------------------------------------------------------------------------------

def test_non_finite_commands_are_rejected_held_counted_and_warned_once_per_burst():
    """A rejected step is exactly a step holding the last valid position without feed-forward."""
    warnings: list[str] = []
    plant = TendonPlant(PlantParams(**QUIET), warn=warnings.append)
    reference = TendonPlant(PlantParams(**QUIET))
    good = np.array([1.0, 2.0, -2.0, 3.0, 1.0])
    ramp = np.linspace(0.0, 1.0, 50)[:, None] * good
    ramp_vel = np.tile(good / (50 * DT), (50, 1))
    bad_values = [np.nan, np.inf, -np.inf]
    for burst in range(2):
        for cmd, vel in zip(ramp, ramp_vel):  # moving when the burst starts
            plant.step(cmd, vel)
            reference.step(cmd, vel)
        for k in range(10):
            cmd, vel = good + 5.0, np.zeros(5)
            if k % 2:
                cmd[k % 5] = bad_values[k % 3]
            else:
                vel[k % 5] = bad_values[k % 3]
            out = plant.step(cmd, vel)
            expected = reference.step(ramp[-1], np.zeros(5))  # the last valid position
            np.testing.assert_array_equal(out.vector, expected.vector)
        ramp = ramp[::-1]
        ramp_vel = -ramp_vel
    assert plant.rejected_commands == 20
    assert len(warnings) == 2 and all("expected finite values" in w for w in warnings)
    assert "holding the last valid position [1.0, 2.0, -2.0, 3.0, 1.0]" in warnings[0]


def test_a_step_without_a_valid_command_holds_the_last_valid_one_uncounted():
    warnings: list[str] = []
    theta0 = np.array([0.0, 1.0, 0.0, 20.0, 0.0])
    plant = TendonPlant(PlantParams(**QUIET), theta0, warn=warnings.append)
    reference = TendonPlant(PlantParams(**QUIET), theta0)
    far = np.array([0.0, -3.0, 0.0, 0.0, 0.0])  # what a master's zero-initialised connection delivers
    for _ in range(20):  # no command yet: hold theta0
        np.testing.assert_array_equal(plant.step(far, far, valid=False).vector,
                                      reference.step(theta0, np.zeros(5)).vector)
    good = np.array([0.5, 1.5, -0.5, 20.5, 0.2])
    plant.step(good, np.zeros(5))
    reference.step(good, np.zeros(5))
    for _ in range(20):  # after a command: hold that one
        np.testing.assert_array_equal(plant.step(far * np.nan, far, valid=False).vector,
                                      reference.step(good, np.zeros(5)).vector)
    assert plant.rejected_commands == 0 and plant.clamped_commands == 0 and warnings == []


def test_out_of_range_commands_are_clamped_to_the_bounds_and_counted():
    warnings: list[str] = []
    plant = TendonPlant(PlantParams(**QUIET), warn=warnings.append)
    cmd = np.array([0.0, 80.0, 0.0, 0.0, 0.0])
    for _ in range(300):
        plant.step(cmd, [0.0, 1e9, 0.0, 0.0, 0.0])
    assert plant.clamped_commands == 300
    assert len(warnings) == 1
    assert "theta_cmd_e1: expected within ±55 rad, got 80" in warnings[0]
    assert "theta_dot_cmd_e1: expected within ±200 rad/s, got 1e+09" in warnings[0]
    assert abs(plant.theta[1] - 55.0) < 0.01  # at the bound, not beyond
    assert plant.rejected_commands == 0


def test_wrong_command_shape_is_a_programming_error():
    plant = TendonPlant()
    with pytest.raises(ValueError, match="theta_cmd"):
        plant.step(np.zeros(4), np.zeros(5))


# --- parameters ----------------------------------------------------------------------------------

@pytest.mark.parametrize("name, value, expected", [
    ("friction_scale", -0.1, ">= 0"),
    ("backlash_scale", float("nan"), "finite"),
    ("tau_noise_scale", "1", "finite number"),
    ("noise_seed", -1, "integer >= 0"),
    ("noise_seed", 1.5, "integer >= 0"),
    ("noise_seed", True, "integer >= 0"),
    ("substeps", 0, "integer >= 1"),
    ("motor_inertia_kgm2", (1e-7,) * 5, "tuple of 6"),
    ("joint_damping_nms_per_rad", (0.0,) * 7, "> 0"),
    ("servo_bandwidth_rad_s", 0.0, "> 0"),
])
def test_invalid_parameters_are_rejected_naming_parameter_value_and_expectation(name, value, expected):
    with pytest.raises(PlantConfigError) as info:
        PlantParams(**{name: value})
    message = str(info.value)
    assert message.startswith(f"{name}: expected") and expected in message and repr(value) in message


def test_parameters_are_frozen_keyword_only_and_reject_unknown_keys():
    params = PlantParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.friction_scale = 2.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        PlantParams(1.0)  # type: ignore[misc]
    with pytest.raises(TypeError, match="frction_scale"):
        PlantParams(frction_scale=1.0)  # type: ignore[call-arg]


def test_initial_position_outside_the_bounds_is_rejected():
    with pytest.raises(PlantConfigError, match="theta0: expected 5 finite motor positions"):
        TendonPlant(theta0=[0.0, 60.0, 0.0, 0.0, 0.0])
