"""Where a step of the MPC starts from: the echoed plan point looked up and judged by the
supervisor, then the measured state anchored at the handover point (or advanced over a fixed
delay) and projected into the viable set. A mixin of :class:`~fmu_controller.mpc.MpcController`
(module docstring there, step 1), next to :class:`~fmu_controller.plan_stream.PlanStreaming`,
whose plan store and handover it uses.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fmu_controller import safety
from fmu_controller.mpc_config import ECHO_DELAY
from fmu_controller.supervisor import PlanPoint
from plant_models.contract import PLAN_POINTS


#: After a driver restart the robot is taken to stand once every measured speed is at most this
#: many ticks of braking (brake_decel·dt): from there it stops within a quarter tick, so a plan
#: from its measured state starts where it will be.
RESTART_REST_TICKS = 0.25


class MeasurementIntake:
    """The measurement side of :class:`~fmu_controller.mpc.MpcController` (module docstring)."""

    def _start_state(self, theta_m: np.ndarray, v_m: np.ndarray, k: int, echo: tuple[int, int] | None,
                     sent: tuple | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """(anchored measured position, theta0, v0 projected into V, whether a state was outside V):
        the handover point of the echo, or the fixed-delay advance (module docstring)."""
        cfg = self.config
        # Judged on the measurement itself, before any anchoring: an impossible measured velocity
        # is reported (STATE_PROJECTED) even when the plan's velocity replaces it below.
        projected = safety.violation(self.bounds, theta_m, v_m) > cfg.feasibility_tol
        if cfg.measurement_delay_steps == ECHO_DELAY:
            theta_m, v_m = self._handover(theta_m, v_m, k, echo, sent)
        else:
            anchored = self._ahead(theta_m, v_m)
            if anchored is not None:
                theta_m, v_m = anchored
            if cfg.velocity_anchor == "plan" and self._last_command is not None:
                v_m = self._last_command.theta_dot_rad_s.copy()
        # the state the command will act on: judged again
        projected = projected or safety.violation(self.bounds, theta_m, v_m) > cfg.feasibility_tol
        theta0, v0 = safety.project_state(self.bounds, theta_m, v_m)
        return theta_m, theta0, v0, projected

    def _robot_restarted(self, theta_m: np.ndarray) -> None:
        """The echo says no plan applied after plans were: the robot's driver restarted (a HIL
        link resumed with a new driver process), and the robot, left without plans, braked to
        rest on its own. Once it stands (``_restart_wait``, :meth:`_waiting_for_rest`: a plan from a
        moving robot's stale measurement would start behind it), plan again from the measured
        state, as for the first plan: no command of
        the old session is an anchor any more (the warm start and the increments go too), the
        supervisor forgets the old session's echoes, and the plan clock goes on. The path
        parameter moves up to the point of the stream the robot followed that is nearest to where
        it stands (it went on along that stream, then braked), so the reference is not behind it."""
        if self._robot_stream is not None:
            _, j, plan = self._robot_stream
            start = min(j, PLAN_POINTS - 1)
            gaps = [float(np.max(np.abs(plan.theta[i] - theta_m))) for i in range(start, PLAN_POINTS)]
            self._xi = max(self._xi, float(plan.xi[start + int(np.argmin(gaps))]))
        self._last_command = None
        self._plan = None
        self._lam_x[:] = 0.0
        self._lam_a[:] = 0.0
        self._increments.clear()
        self._robot_stream = None
        self._echo_seen = False
        self._lead_js.clear()
        self._lead_clock = None
        self._restart_wait = True
        self.supervisor.restart()

    def _waiting_for_rest(self, echo: tuple[int, int] | None, v_m: np.ndarray) -> bool:
        """After a restart (``_robot_restarted``): whether the robot still moves, braking on its own
        with no plan applied (echo (-1, .)): no plan from its moving, stale measurement until every
        measured speed (5,) rad/s is within RESTART_REST_TICKS ticks of braking. False ends the wait."""
        if self._restart_wait and echo is not None and echo[0] == -1:
            if not np.all(np.abs(v_m) <= RESTART_REST_TICKS * self.brake_decel * self.config.dt_s):
                return True
        self._restart_wait = False
        return False

    def _observe(self, k: int, theta_m: np.ndarray, v_m: np.ndarray, valid: bool, tau_meas: Any,
                 echo: tuple[int, int] | None) -> tuple | None:
        """Look up the echoed plan point and let the supervisor judge the measurement (before the
        first command there is nothing to supervise). Returns the echoed point (theta, v, xi,
        increment), None if the echo names no reachable stored point."""
        if valid and echo is not None and echo[0] == -1 and self._echo_seen:
            self._robot_restarted(theta_m)
        sent = self._lookup(echo) if valid else None
        unreachable = sent is not None and not self._plausible(echo, sent, v_m)
        if unreachable:
            sent = None  # no robot following that plan can be there: not a point to plan from
        plan_age = None  # plans sent after the one the echo names (not label steps: labels jump after a stall)
        if sent is not None:
            self._echo_seen = True
            self._robot_stream = (echo[0], echo[1], self._sent[echo[0]])
            plan_age = self._plans_sent - 1 - self._sent[echo[0]].seq
            self._read_lead(echo)
        # The path parameter the measurement answers: of the plan point the echo names (lock-step:
        # the last command's), so the measured state is judged against the reference it was
        # commanded toward, not against a newer one it could not yet have reached.
        self._xi_measured = sent[2] if sent is not None else self._xi
        if self._last_command is not None:
            known = sent is not None or unreachable or not valid or echo is None or echo[0] == -1
            point = None
            if sent is not None:
                point = PlanPoint(sent[0], sent[2], sent[3])
            elif valid and (echo is None or echo[0] == -1):
                point = (PlanPoint(self._last_command.theta_rad, self._xi, self._increments[-1][0]) if echo is None
                         else PlanPoint(self._first_anchor, self._first_xi))
            self.supervisor.observe(k, theta_meas=theta_m if valid else None,
                                    tau_meas=None if tau_meas is None else np.asarray(tau_meas, dtype=float).ravel(),
                                    echo=echo, point=point, point_known=known, unreachable=unreachable,
                                    plan_age=plan_age)
        return sent
