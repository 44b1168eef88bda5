"""Injected solver failures and an exceeded solve-time budget, in a closed loop with the plant.

The real QP backend is wrapped (MpcController's ``qp_backend=``): every k-th call fails, returns
garbage, or is slow. The fallback must take those steps and only those (status
FALLBACK_SHIFTED/FALLBACK_STOP, counted), the command must stay inside the hard bounds and
viable, and the loop must keep tracking between the faults.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pytest

from fmu_controller import safety
from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc import MpcController
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_result import MpcResult, MpcStatus
from fmu_controller.mpc_solver import CasadiQp, QpSolution
from fmu_controller.solve_path import qp_data_function
from plant_models import kinematics as K
from plant_models.plant_params import PlantParams
from plant_models.transmission import TendonPlant

pytestmark = pytest.mark.reliability

STEPS = 60
FALLBACKS = (MpcStatus.FALLBACK_SHIFTED, MpcStatus.FALLBACK_STOP)


class FaultyBackend:
    """Wraps a real backend; calls k, 2k, 3k, ... (1-based) are corrupted as ``mode`` says."""

    def __init__(self, inner, k: int, mode: str) -> None:
        self.inner, self.k, self.mode = inner, k, mode
        self.calls = 0
        self.injected: list[int] = []  # 1-based call numbers that were corrupted

    def rebuild(self) -> None:
        self.inner.rebuild()

    def solve(self, data, x0, lam_x0, lam_a0) -> QpSolution:
        self.calls += 1
        sol = self.inner.solve(data, x0, lam_x0, lam_a0)
        if self.calls % self.k:
            return sol
        self.injected.append(self.calls)
        if self.mode == "fail":  # the real answer, but the solver says it failed
            return QpSolution(x=sol.x, lam_x=sol.lam_x, lam_a=sol.lam_a, success=False, return_status="injected",
                              iterations=sol.iterations)
        x = {"nan": np.full_like(sol.x, np.nan),
             "huge": sol.x * 1e6 + 1e3,  # claims success, far outside the bounds
             "wrong_shape": sol.x[:-1]}[self.mode]
        return QpSolution(x=x, lam_x=sol.lam_x, lam_a=sol.lam_a, success=True, return_status="garbage",
                          iterations=sol.iterations)


class SlowBackend:
    """Wraps a real backend; calls k, 2k, ... (or every call for k = 1) sleep ``delay_s`` first."""

    def __init__(self, inner, k: int, delay_s: float) -> None:
        self.inner, self.k, self.delay_s = inner, k, delay_s
        self.calls = 0
        self.slow: list[int] = []

    def solve(self, data, x0, lam_x0, lam_a0) -> QpSolution:
        self.calls += 1
        if self.calls % self.k == 0:
            self.slow.append(self.calls)
            time.sleep(self.delay_s)  # a stand-in for a solver that takes too long
        return self.inner.solve(data, x0, lam_x0, lam_a0)


def _real_backend(ctl: MpcController) -> CasadiQp:
    qp_data = qp_data_function(ctl.n, ctl.config.dt_s)
    h_sp, a_sp = qp_data.sparsity_out("h"), qp_data.sparsity_out("a")
    return CasadiQp(ctl.config.backend, h_sp, a_sp, max_iter=ctl.config.qp_max_iter)


@dataclass
class Loop:
    results: list[MpcResult]
    errors_m: np.ndarray  # (steps,) tip distance from P_d(xi) after each step


def closed_loop(ctl: MpcController, steps: int = STEPS) -> Loop:
    """The controller on the simulated plant (no noise), from rest at the IK posture of P_d(0)."""
    cfg = ctl.config
    theta0 = K.inverse_kinematics(K.path_point(0.0, cfg.path_radius_m, cfg.path_z_m, cfg.path_alpha_f_rad))
    plant = TendonPlant(PlantParams(tau_noise_scale=0.0), theta0)
    theta, theta_dot = plant.theta, plant.theta_dot
    results, errors = [], []
    for _ in range(steps):
        r = ctl.step(theta, theta_dot)
        c = r.command
        assert safety.violation(ctl.bounds, c.theta_rad, c.theta_dot_rad_s, c.theta_ddot_rad_s2) <= 1e-9
        out = plant.step(c.theta_rad, c.theta_dot_rad_s)
        theta, theta_dot = out.theta.copy(), out.theta_dot.copy()
        errors.append(np.linalg.norm(out.tip - K.path_point(r.xi, cfg.path_radius_m, cfg.path_z_m,
                                                             cfg.path_alpha_f_rad)))
        results.append(r)
    return Loop(results=results, errors_m=np.array(errors))


CONFIG = MpcConfig(velocity_anchor="plan")  # as the controller FMU runs it


@pytest.fixture(scope="module")
def model():
    from pathlib import Path

    import fmu_controller
    from fmu_controller.torque_model import TorqueModel

    return TorqueModel.load(Path(fmu_controller.__file__).with_name("data") / "torque_ann.npz")


@pytest.fixture(scope="module")
def clean_loop(model) -> Loop:
    loop = closed_loop(MpcController(CONFIG, model))
    assert all(r.status <= MpcStatus.BOUND_REPAIRED for r in loop.results)
    return loop


@pytest.mark.parametrize("k", [2, 3, 7])
@pytest.mark.parametrize("mode", ["fail", "nan", "huge", "wrong_shape"])
def test_a_solver_failing_every_kth_step_is_replaced_by_the_fallback(model, clean_loop, mode, k):
    ctl = MpcController(CONFIG, model)
    ctl.backend = backend = FaultyBackend(_real_backend(ctl), k, mode)
    loop = closed_loop(ctl)
    assert backend.calls == STEPS and len(backend.injected) == STEPS // k
    for step, r in enumerate(loop.results, start=1):
        if step in backend.injected:
            # Isolated failures: the previous plan is still consistent, so it is shifted.
            assert r.status == MpcStatus.FALLBACK_SHIFTED, step
            assert not r.solver_success
        else:
            assert r.status <= MpcStatus.BOUND_REPAIRED, step  # the next solve is clean again
    assert sum(r.status in FALLBACKS for r in loop.results) == len(backend.injected)
    # Tracking survives: the path keeps moving and the error stays near the fault-free run's.
    assert loop.results[-1].xi > 0.5 * clean_loop.results[-1].xi
    assert loop.errors_m.max() < max(2.0 * clean_loop.errors_m.max(), 1e-3)


def test_a_solver_failing_every_step_brakes_to_a_stop(model):
    ctl = MpcController(CONFIG, model)
    ctl.backend = FaultyBackend(_real_backend(ctl), 1, "fail")
    loop = closed_loop(ctl, steps=2 * CONFIG.horizon)
    statuses = [r.status for r in loop.results]
    # No plan before the first solve: braking from the start, the path never advances.
    assert statuses == [MpcStatus.FALLBACK_STOP] * len(statuses)
    assert all(r.xi == 0.0 and r.s0 == 0.0 for r in loop.results)


BUDGET_S = 0.03
DELAY_S = 0.04


def test_an_answer_over_the_time_budget_is_not_used(model):
    ctl = MpcController(MpcConfig(velocity_anchor="plan", solve_time_budget_s=BUDGET_S), model)
    ctl.backend = backend = SlowBackend(_real_backend(ctl), 4, DELAY_S)
    loop = closed_loop(ctl)
    assert len(backend.slow) == STEPS // 4
    for step, r in enumerate(loop.results, start=1):
        spent_s = r.timings.linearization_s + r.timings.solver_s
        # Exactly the steps over budget fall back, whatever the machine's load made of the others.
        assert (r.status in FALLBACKS) == (spent_s > BUDGET_S), (step, spent_s, r.status)
        if step in backend.slow:
            assert r.status == MpcStatus.FALLBACK_SHIFTED and not r.solver_success, step
            assert "solve_time_budget_s = 0.03 s exceeded" in r.solver_return
    assert loop.results[-1].xi > 0.0


def test_without_a_budget_the_slow_answers_are_used(model):
    ctl = MpcController(CONFIG, model)
    ctl.backend = backend = SlowBackend(_real_backend(ctl), 4, DELAY_S)
    loop = closed_loop(ctl, steps=12)
    assert len(backend.slow) == 3
    assert all(r.status <= MpcStatus.BOUND_REPAIRED and r.solver_success for r in loop.results)


def test_gauss_newton_iterations_stop_once_the_budget_is_spent(model):
    cfg = MpcConfig(velocity_anchor="plan", rti_iterations=3, solve_time_budget_s=BUDGET_S)
    ctl = MpcController(cfg, model)
    ctl.backend = backend = SlowBackend(_real_backend(ctl), 1, 0.6 * BUDGET_S)
    loop = closed_loop(ctl, steps=3)
    # Each QP sleeps 0.6 budgets, so two cross it: no step runs its third iteration (9 calls
    # without the budget). A loaded machine may make the first QP cross it already (then 1 that
    # step), so the count is bounded, not exact.
    assert 3 <= backend.calls <= 2 * 3
    assert all(r.status in FALLBACKS for r in loop.results)


@pytest.mark.parametrize("value", [0.0, -0.01, float("nan"), float("inf"), True, "0.01"])
def test_the_budget_must_be_none_or_positive(value):
    with pytest.raises(MpcConfigError, match=r"solve_time_budget_s: expected None or a finite number > 0"):
        MpcConfig(solve_time_budget_s=value)


def test_a_valid_budget_is_stored_as_seconds():
    assert MpcConfig(solve_time_budget_s=1).solve_time_budget_s == 1.0
    assert MpcConfig().solve_time_budget_s is None
