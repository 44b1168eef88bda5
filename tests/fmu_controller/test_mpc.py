"""The MPC core: configuration checks, bounds held whatever the solver does, agreement of the
solvers, tracking on a perfect double-integrator plant, path slow-down and torque slacks."""

from __future__ import annotations

import numpy as np
import pytest

from fmu_controller import safety
from fmu_controller.errors import MpcConfigError, MpcInputError
from fmu_controller.mpc import MpcController, posture_table
from fmu_controller.mpc_config import QP_BACKENDS, MpcConfig
from fmu_controller.mpc_result import MpcStatus
from fmu_controller.mpc_solver import QpSolution
from fmu_controller.torque_model import TorqueModel
from plant_models import kinematics as K

MODEL = TorqueModel.random(0)
# The random stand-in's torques react strongly to velocity; with the paper's Wt the torque term
# dwarfs tracking (s -> 0, see paper-settings.md), so tracking tests weight it down.
# Loose bounds and weak torque and posture terms: the path is up to speed within ~1 s of a standing start.
LOOSE = dict(theta_dot_max_rad_s=100.0, theta_ddot_max_rad_s2=100.0, tau_max_mnm=4.3, w_t=1e-2, posture_weight=1e2)


def start_state(cfg: MpcConfig) -> tuple[np.ndarray, np.ndarray]:
    return posture_table(cfg.path)[0].copy(), np.zeros(5)


def run_double_integrator(ctl: MpcController, steps: int):
    theta, v = start_state(ctl.config)
    results, errors = [], []
    for _ in range(steps):
        r = ctl.step(theta, v)
        theta, v = r.command.theta_rad.copy(), r.command.theta_dot_rad_s.copy()
        results.append(r)
        errors.append(np.abs(K.tip_position_np(theta) - K.path_point(r.xi, ctl.config.path_radius_m,
                                                                      ctl.config.path_z_m, ctl.config.path_alpha_f_rad)))
    return results, np.array(errors)


def assert_command_safe(ctl: MpcController, r) -> None:
    c = r.command
    assert safety.violation(ctl.bounds, c.theta_rad, c.theta_dot_rad_s, c.theta_ddot_rad_s2) <= 1e-9 * 300


# --- configuration ----------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    (dict(horizon=0), "horizon: expected an integer >= 1, got 0"),
    (dict(dt_s=0.02), "dt_s: expected 0.01"),
    (dict(theta_max_rad=1.0, theta_min_rad=2.0), r"theta_min_rad\[0\]: expected below theta_max_rad\[0\]"),
    (dict(w_a=-1.0), "w_a: expected weights >= 0"),
    (dict(backend="hpipm"), r"backend: expected one of \['qpoases', 'osqp', 'daqp', 'qrqp', 'proxqp'\], got 'hpipm'"),
    (dict(tau_max_mnm=[1.0] * 5), "tau_max_mnm: expected 6 values, got 5"),
    (dict(s_ref=1.5), "s_ref: expected a number in"),
    (dict(theta_ddot_min_rad_s2=1.0), "every motor must brake"),
    (dict(viability_factor=0.5), "viability_factor: expected a finite number >= 1"),
    (dict(solver_mode="sqp"), "solver_mode: expected one of"),
    (dict(measurement_delay_steps=6), "measurement_delay_steps: expected -1 \\(from the echo\\) or an integer from 0 to 5, got 6"),
    (dict(measurement_delay_steps=-2), "measurement_delay_steps: expected -1 .* got -2"),
])
def test_config_rejects_bad_values_naming_field_value_and_expectation(kwargs, match):
    with pytest.raises(MpcConfigError, match=match):
        MpcConfig(**kwargs)


def test_config_broadcasts_scalars_and_mirrors_lower_bounds():
    cfg = MpcConfig(theta_dot_max_rad_s=3.0)
    assert cfg.theta_dot_min_rad_s == (-3.0,) * 5 and cfg.tau_min_mnm == (-1.0,) * 6


# --- bounds held whatever the solver returns -----------------------------------------------------------

class GarbageBackend:
    """Returns NaN, huge or random answers, claiming success at random."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def solve(self, data, x0, lam_x0, lam_a0):
        kind = self.rng.integers(4)
        x = {0: np.full(x0.shape, np.nan), 1: self.rng.normal(0, 1e6, x0.shape),
             2: self.rng.normal(0, 10, x0.shape), 3: x0 + self.rng.normal(0, 1e-3, x0.shape)}[int(kind)]
        return QpSolution(x=x, lam_x=np.zeros_like(x0), lam_a=np.zeros_like(lam_a0),
                          success=bool(self.rng.integers(2)), return_status="garbage", iterations=1)


def test_property_every_command_inside_bounds_and_viable_with_garbage_solver_and_states():
    rng = np.random.default_rng(7)
    for trial in range(5):
        hi = rng.uniform(1.0, 60.0, 5)
        cfg = MpcConfig(theta_max_rad=hi, theta_min_rad=-rng.uniform(1.0, 60.0, 5),
                        theta_dot_max_rad_s=rng.uniform(0.5, 20.0, 5), theta_ddot_max_rad_s2=rng.uniform(0.5, 20.0, 5),
                        tau_max_mnm=rng.uniform(0.1, 2.0), posture_weight=0.0)
        ctl = MpcController(cfg, MODEL, qp_backend=GarbageBackend(trial))
        for _ in range(50):
            kind = rng.integers(3)
            theta = rng.normal(0, 80, 5) if kind else rng.uniform(-1, 1, 5) * hi
            v = rng.normal(0, 30, 5)
            if rng.random() < 0.2:
                theta[rng.integers(5)] = rng.choice([np.nan, np.inf, -np.inf])
            r = ctl.step(theta, v)
            assert_command_safe(ctl, r)
            assert np.all(np.isfinite(r.plan.theta_rad))


def test_real_solver_commands_safe_from_random_out_of_bound_states():
    rng = np.random.default_rng(3)
    cfg = MpcConfig(theta_dot_max_rad_s=5.0, theta_ddot_max_rad_s2=5.0, posture_weight=0.0)
    ctl = MpcController(cfg, MODEL)
    statuses = set()
    for _ in range(40):
        theta = rng.uniform(-1.2, 1.2, 5) * np.array(cfg.theta_max_rad)
        r = ctl.step(theta, rng.normal(0, 8, 5))
        assert_command_safe(ctl, r)
        statuses.add(r.status)
    assert MpcStatus.STATE_PROJECTED in statuses


def test_non_finite_input_brakes_and_does_not_poison_the_next_solve():
    cfg = MpcConfig(**LOOSE)
    ctl = MpcController(cfg, MODEL)
    theta, v = start_state(cfg)
    r = ctl.step(theta, v)
    assert r.status == MpcStatus.OK
    bad = ctl.step(np.full(5, np.nan), v)
    assert bad.status == MpcStatus.INPUT_INVALID and bad.s0 == 0.0
    assert_command_safe(ctl, bad)
    again = ctl.step(r.command.theta_rad, r.command.theta_dot_rad_s)
    assert again.status == MpcStatus.OK and again.solver_success
    with pytest.raises(MpcInputError, match="expected shapes"):
        ctl.step(np.zeros(4), np.zeros(5))


def test_before_any_valid_state_there_is_no_command_and_no_progress():
    cfg = MpcConfig(**LOOSE)
    ctl = MpcController(cfg, MODEL)
    theta, v = start_state(cfg)
    for _ in range(3):  # e.g. a master that steps before it has exchanged any value
        wait = ctl.step(np.zeros(5), np.zeros(5), state_valid=False)
        assert not wait.command_valid and wait.status == MpcStatus.INPUT_INVALID and wait.xi == 0.0
    first, fresh = ctl.step(theta, v), MpcController(cfg, MODEL).step(theta, v)
    assert first.command_valid and first.status == MpcStatus.OK
    np.testing.assert_array_equal(first.command.theta_rad, fresh.command.theta_rad)  # the wait left no trace
    lost = ctl.step(theta, v, state_valid=False)  # a state that is not valid, after a command: brake from it
    assert lost.command_valid and lost.status == MpcStatus.INPUT_INVALID and lost.s0 == 0.0
    assert_command_safe(ctl, lost)


def test_a_delayed_measurement_is_advanced_over_the_command_on_its_way():
    """A robot one tick behind reports, after the first command, the state that command started
    from; advanced by it, the delayed controller plans as the prompt one does from where the
    command leads."""
    prompt = MpcController(MpcConfig(**LOOSE, velocity_anchor="plan"), MODEL)
    delayed = MpcController(MpcConfig(**LOOSE, velocity_anchor="plan", measurement_delay_steps=1), MODEL)
    theta, v = start_state(prompt.config)
    first, first_d = prompt.step(theta, v), delayed.step(theta, v)
    np.testing.assert_array_equal(first.command.theta_rad, first_d.command.theta_rad)  # nothing on its way yet
    reached = (first.command.theta_rad, first.command.theta_dot_rad_s)
    second, second_d = prompt.step(*reached), delayed.step(theta, v)  # the robot has not moved yet
    np.testing.assert_allclose(second_d.command.theta_rad, second.command.theta_rad, rtol=0, atol=1e-9)
    assert second_d.xi == pytest.approx(second.xi, abs=1e-12) and second_d.status == MpcStatus.OK
    undelayed = MpcController(MpcConfig(**LOOSE, velocity_anchor="plan"), MODEL)
    undelayed.step(theta, v)
    assert np.max(np.abs(undelayed.step(theta, v).command.theta_rad - second.command.theta_rad)) > 1e-6


class FailingBackend:
    def solve(self, data, x0, lam_x0, lam_a0):
        return QpSolution(x=x0, lam_x=lam_x0, lam_a=lam_a0, success=False, return_status="failed", iterations=0)


def test_solver_failure_shifts_the_previous_plan_then_stops():
    cfg = MpcConfig(**LOOSE)
    good = MpcController(cfg, MODEL)
    theta, v = start_state(cfg)
    for _ in range(5):
        r = good.step(theta, v)
        theta, v = r.command.theta_rad, r.command.theta_dot_rad_s
    good.backend = FailingBackend()
    statuses = []
    for _ in range(cfg.horizon + 2):
        r = good.step(theta, v)
        assert_command_safe(good, r)
        statuses.append(r.status)
        theta, v = r.command.theta_rad, r.command.theta_dot_rad_s
    assert statuses[: cfg.horizon - 1] == [MpcStatus.FALLBACK_SHIFTED] * (cfg.horizon - 1)
    assert statuses[-1] == MpcStatus.FALLBACK_STOP
    assert np.all(np.abs(v) < 1e-9)  # braked to rest within the remaining steps


# --- solutions -------------------------------------------------------------------------------------------

def _off_path_state(cfg: MpcConfig) -> tuple[np.ndarray, np.ndarray]:
    theta, _ = start_state(cfg)
    return theta + np.array([0.5, 0.3, -0.4, 0.6, 0.2]), np.array([0.5, -0.2, 0.1, 0.0, 0.3])


def test_backends_give_the_same_solution():
    plans = {}
    for backend in ("qpoases", "osqp", "daqp", "proxqp"):
        cfg = MpcConfig(backend=backend, **LOOSE)
        ctl = MpcController(cfg, MODEL)
        r = ctl.step(*_off_path_state(cfg))
        assert r.status == MpcStatus.OK, backend
        plans[backend] = r.plan
    ref = plans["qpoases"]
    for backend, plan in plans.items():
        assert np.allclose(plan.theta_ddot_rad_s2, ref.theta_ddot_rad_s2, atol=1e-4, rtol=1e-4), backend
        assert np.allclose(plan.s, ref.s, atol=1e-5), backend


def test_gauss_newton_iterations_converge_to_the_nlp_solution():
    kw = dict(LOOSE, w_t=1.0)
    rti = MpcController(MpcConfig(rti_iterations=15, **kw), MODEL)
    nlp = MpcController(MpcConfig(solver_mode="nlp", **kw), MODEL)
    one = MpcController(MpcConfig(**kw), MODEL)
    state = _off_path_state(rti.config)
    r_rti, r_nlp, r_one = rti.step(*state), nlp.step(*state), one.step(*state)
    assert r_nlp.status == MpcStatus.OK and r_rti.status == MpcStatus.OK
    gap = np.max(np.abs(r_rti.plan.theta_ddot_rad_s2 - r_nlp.plan.theta_ddot_rad_s2))
    gap_one = np.max(np.abs(r_one.plan.theta_ddot_rad_s2 - r_nlp.plan.theta_ddot_rad_s2))
    assert gap < 1e-4 * max(1.0, np.max(np.abs(r_nlp.plan.theta_ddot_rad_s2)))
    assert gap < gap_one  # the single RTI step is an approximation that the iterations remove


def test_tracks_the_circle_below_a_millimetre_with_loose_bounds():
    ctl = MpcController(MpcConfig(**LOOSE), MODEL)
    results, errors = run_double_integrator(ctl, 150)
    assert errors.max() < 1e-3
    # From rest the acceleration term (Wa) makes the path start slowly; then s approaches s_ref.
    assert np.mean([r.s0 for r in results[120:]]) > 0.9
    assert all(r.status == MpcStatus.OK for r in results)


def test_tight_velocity_bound_slows_the_path_and_holds_the_bound():
    cfg = MpcConfig(**dict(LOOSE, theta_dot_max_rad_s=2.0))  # the roll needs ~8 rad/s at s = 1
    ctl = MpcController(cfg, MODEL)
    results, _ = run_double_integrator(ctl, 120)
    assert np.mean([r.s0 for r in results[40:]]) < 0.8  # loose bounds reach > 0.9 (test above)
    assert max(np.max(np.abs(r.command.theta_dot_rad_s)) for r in results) <= 2.0 + 1e-9


def test_torque_bound_below_the_model_torque_opens_penalised_slacks():
    theta, v = start_state(MpcConfig())
    tau = MODEL.evaluate(theta, v)
    bound = 0.5 * float(np.max(np.abs(tau)))
    slacks = {}
    for w_sigma in (1e6, 1e-3):
        ctl = MpcController(MpcConfig(**dict(LOOSE, tau_max_mnm=bound, w_sigma=w_sigma)), MODEL)
        r = ctl.step(theta, v)
        assert r.status == MpcStatus.OK
        plan = r.plan
        need = np.maximum(0.0, np.abs(plan.tau_lin_mnm) - bound)
        assert np.all(plan.sigma_mnm >= need - 1e-6)  # the softened rows (2f) hold
        slacks[w_sigma] = float(np.sum(plan.sigma_mnm))
        assert r.slack_max_mnm > 0.05  # the planned states cannot leave the bound's violation in 0.1 s
    assert slacks[1e6] < slacks[1e-3]  # the penalty pulls the planned torques toward the bound


def test_plan_velocity_anchor_keeps_the_path_moving_on_a_lagging_servo():
    progress = {}
    for anchor in ("measured", "plan"):
        cfg = MpcConfig(**dict(LOOSE, velocity_anchor=anchor))
        ctl = MpcController(cfg, MODEL)
        theta, v = start_state(cfg)
        keep = np.exp(-cfg.dt_s / 0.02)  # first-order position servo, 20 ms time constant
        for _ in range(100):
            r = ctl.step(theta, v)
            assert_command_safe(ctl, r)
            new = keep * theta + (1.0 - keep) * r.command.theta_rad
            theta, v = new, (new - theta) / cfg.dt_s  # velocity measured by differencing
        progress[anchor] = ctl.xi
    assert progress["plan"] > 3.0 * progress["measured"]


