"""The controller's plans without a usable solve: the rollout of inputs from the step's initial
state, the braking plan, the shifted previous plan (FALLBACK_SHIFTED / FALLBACK_STOP), and the
steps that brake with no solve at all (INPUT_INVALID, SUPERVISED_STOP). A mixin of
:class:`~fmu_controller.mpc.MpcController`, whose state it reads (bounds, horizon, the condensing
matrices, the previous plan) and whose ``_linearize`` and ``_finish`` it calls.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from fmu_controller import safety
from fmu_controller.mpc_problem import NM, NT
from fmu_controller.mpc_result import MpcResult, MpcStatus


@dataclass
class _Plan:
    """Internal plan: inputs and their rollout from the step's initial state."""

    theta0: np.ndarray
    v0: np.ndarray
    a: np.ndarray  # (N, 5)
    s: np.ndarray  # (N,)
    sigma: np.ndarray  # (N, 6) mN·m
    theta: np.ndarray  # (N, 5), k = 1..N
    v: np.ndarray  # (N, 5)
    xi: np.ndarray  # (N,)
    tau_lin: np.ndarray | None = None  # (N, 6) linearized torques, once computed


class BrakingPlans:
    """Rollout, braking and fallback plans of :class:`~fmu_controller.mpc.MpcController` (module docstring)."""

    def _rollout(self, theta0: np.ndarray, v0: np.ndarray, a: np.ndarray, s: np.ndarray, sigma: np.ndarray) -> _Plan:
        theta = self._free_steps * v0 + theta0 + self._c_theta @ a
        v = v0 + self._c_v @ a
        s = np.minimum(np.maximum(s, 0.0), 1.0)
        xi = np.minimum(self._xi + self._xi_rate * (self._c_xi @ s), 1.0)
        return _Plan(theta0=theta0, v0=v0, a=a, s=s, sigma=sigma, theta=theta, v=v, xi=xi)

    def _stop_plan(self, theta0: np.ndarray, v0: np.ndarray) -> _Plan:
        """Brake at the bounds for the whole horizon, path halted."""
        a = np.empty((self.n, NM))
        th, v = theta0, v0
        for k in range(self.n):
            cmd = safety.stop_step(self.bounds, th, v)
            a[k], th, v = cmd.theta_ddot_rad_s2, cmd.theta_rad, cmd.theta_dot_rad_s
        return self._rollout(theta0, v0, a, np.zeros(self.n), np.zeros((self.n, NT)))

    def _fallback(self, theta0: np.ndarray, v0: np.ndarray, theta_m: np.ndarray) -> tuple[_Plan, MpcStatus]:
        prev, tol = self._plan, self.config.feasibility_tol
        if (prev is not None and self._shifted_fallbacks < self.n - 1
                and np.max(np.abs(theta_m - prev.theta[0])) <= self.config.fallback_tol_rad):
            a = np.vstack([prev.a[1:], np.zeros((1, NM))])
            s = np.append(prev.s[1:], 0.0)
            sigma = np.vstack([prev.sigma[1:], prev.sigma[-1:]])
            plan = self._rollout(theta0, v0, a, s, sigma)
            # The last stage brakes (a zero input could leave V); only the remaining stages must be viable.
            last = safety.stop_step(self.bounds, plan.theta[-2] if self.n > 1 else theta0,
                                    plan.v[-2] if self.n > 1 else v0)
            a[-1] = last.theta_ddot_rad_s2
            plan = self._rollout(theta0, v0, a, s, sigma)
            if safety.violation(self.bounds, plan.theta, plan.v, plan.a) <= tol:
                self._shifted_fallbacks += 1
                return plan, MpcStatus.FALLBACK_SHIFTED
        self._shifted_fallbacks = self.n  # no plan to shift from until a solve succeeds
        return self._stop_plan(theta0, v0), MpcStatus.FALLBACK_STOP

    def _supervised_step(self, t_start: float, k: int) -> MpcResult:
        """The supervisor has tripped: brake, no solve, from where the robot's target is (see
        :meth:`_robot_target`). The plan (and so the streamed points) is the rest of that braking
        sequence."""
        theta, v = self._robot_target()
        return self._braking_step(t_start, k, theta, v, MpcStatus.SUPERVISED_STOP)

    def _invalid_input_step(self, t_start: float, k: int) -> MpcResult:
        """No usable measurement: brake from the last command. Before any command there is nothing
        to brake from and no position to go to: the result is marked ``command_valid`` false (the
        robot holds where it stands) and the controller stays as reset."""
        if self._last_command is None:
            return self._braking_step(t_start, k, np.zeros(NM), np.zeros(NM), MpcStatus.INPUT_INVALID,
                                      command_valid=False)
        theta, v = self._robot_target()
        return self._braking_step(t_start, k, theta, v, MpcStatus.INPUT_INVALID)

    def _braking_step(self, t_start: float, k: int, theta: np.ndarray, v: np.ndarray, status: MpcStatus, *,
                      command_valid: bool = True) -> MpcResult:
        """Brake from (theta, v), projected into V, with no solve: the braking plan and its first step."""
        theta0, v0 = safety.project_state(self.bounds, theta, v)
        plan = self._stop_plan(theta0, v0)
        stop = safety.stop_step(self.bounds, theta0, v0)
        command, _ = safety.shield(self.bounds, stop, stop)
        t_lin = time.perf_counter()
        lin = self._linearize(theta0, v0)
        lin_s = time.perf_counter() - t_lin
        self._shifted_fallbacks = self.n
        return self._finish(plan, command, status, False, None, 0, lin, lin_s, 0.0, t_start,
                            anchor=(theta0, v0), k=k, command_valid=command_valid)
