"""What one MPC step returns: the command, what the controller did to get it, and the plan.

A solver that does not converge is a status here, not an exception. The status is the most
severe thing that happened in the step (larger value = more severe); the command is inside the
hard bounds and viable whatever the status (see :mod:`fmu_controller.safety`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np


class MpcStatus(enum.IntEnum):
    """Outcome of one step, ordered by severity. The integer is the FMU's ``status`` output."""

    #: The solver's answer passed every check and left the shield unchanged.
    OK = 0
    #: The measured state was outside the viable set (bounds or braking constraint); the plan
    #: starts from its projection onto that set.
    STATE_PROJECTED = 1
    #: The solver's answer was used, but the shield moved the command back inside the bounds.
    BOUND_REPAIRED = 2
    #: The solver failed (status, non-finite or infeasible answer); the previous plan, shifted
    #: by one step, was still consistent with the measurement and gave the command.
    FALLBACK_SHIFTED = 3
    #: The solver failed and no consistent plan was left: brake every motor at its bound.
    FALLBACK_STOP = 4
    #: The measured state was not finite or not valid (``state_valid`` false): brake from the last
    #: commanded state, no solve; before any command, send none (``cmd_valid`` false).
    INPUT_INVALID = 5
    #: The safety supervisor has tripped (fault and reason in the result): every command from then
    #: on brakes from the last one, latched until reset (:mod:`fmu_controller.supervisor`).
    SUPERVISED_STOP = 6


@dataclass(frozen=True, kw_only=True)
class MotorCommand:
    """A command to the five motors: position (rad), velocity (rad/s), acceleration (rad/s²), each (5,)."""

    theta_rad: np.ndarray
    theta_dot_rad_s: np.ndarray
    theta_ddot_rad_s2: np.ndarray


@dataclass(frozen=True, kw_only=True)
class MpcTimings:
    """Wall-clock seconds spent in one step: linearization (torque model and QP data), the
    solver, and the whole step."""

    linearization_s: float
    solver_s: float
    total_s: float


@dataclass(frozen=True, kw_only=True)
class MpcPlan:
    """The planned trajectory over the horizon, k = 1..N for states, k = 0..N-1 for inputs.

    theta_rad, theta_dot_rad_s (N, 5); theta_ddot_rad_s2 (N, 5); s (N,); xi (N,) (xi_1..xi_N);
    sigma_mnm (N, 6) torque slacks; tau_lin_mnm (N, 6) linearized torques at the planned states.
    """

    theta_rad: np.ndarray
    theta_dot_rad_s: np.ndarray
    theta_ddot_rad_s2: np.ndarray
    s: np.ndarray
    xi: np.ndarray
    sigma_mnm: np.ndarray
    tau_lin_mnm: np.ndarray


@dataclass(frozen=True, kw_only=True)
class MpcResult:
    """One step's result.

    command: what leaves the controller (planned theta_1, theta_dot_1, theta_ddot_0), always
        inside the hard bounds and viable.
    s0: the path speed factor applied in this step; xi: the path parameter after the step.
    status: see :class:`MpcStatus`; solver_success: the raw solver verdict (False also when the
        answer failed the controller's own checks); solver_return: the solver's return string.
    iterations: solver iterations (QP iterations summed over the Gauss-Newton steps, or ipopt's).
    timings: see :class:`MpcTimings`.
    slack_max_mnm: largest torque slack of the plan; tau_pred_mnm (6,): linearized torque
        planned at k = 1; lin_err_max_mnm: max |linearized − network torque| along the plan.
    plan: the trajectory behind the command (for a fallback, the fallback's plan).
    command_valid: false only when there was no command to give (no valid measured state yet):
        the robot is to hold where it stands (the contract's ``cmd_valid``).
    cmd_step: the step the command belongs to (the contract's ``cmd_step``): the master's step k,
        or later once the robot has run ahead of the master along a streamed plan (the plan clock,
        see MpcController._finish).
    stream_theta_rad, stream_theta_dot_rad_s (PLAN_POINTS, 5): the streamed plan, point 0 = the
        command, point j = the state at the end of step cmd_step + j; inside the bounds and V.
    xi_measured: the path parameter of the plan point the step's measurement answers (the echo's;
        lock-step: the last command's): the reference the measured state is judged against.
    fault, fault_reason: the supervisor's latched fault code (supervisor.FaultCode) and its reason.
    halted: the supervised stop has brought every commanded velocity to 0.
    """

    command: MotorCommand
    s0: float
    xi: float
    status: MpcStatus
    solver_success: bool
    solver_return: str
    iterations: int
    timings: MpcTimings
    slack_max_mnm: float
    tau_pred_mnm: np.ndarray
    lin_err_max_mnm: float
    plan: MpcPlan
    command_valid: bool = True
    cmd_step: int = -1
    stream_theta_rad: np.ndarray | None = None
    stream_theta_dot_rad_s: np.ndarray | None = None
    xi_measured: float = 0.0
    fault: int = 0
    fault_reason: str = ""
    halted: bool = False
