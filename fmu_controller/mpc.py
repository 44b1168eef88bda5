"""The MPC controller: built once, then ``step(theta_meas, theta_dot_meas) -> MpcResult`` every 10 ms.

One step (real-time iteration, :mod:`fmu_controller.mpc_problem` for the problem):

1. Check the measurement. Non-finite -> no solve: brake from the last commanded state
   (INPUT_INVALID). A finite state outside the viable set V (bounds and braking rows,
   :mod:`fmu_controller.safety`) is projected onto V and the plan starts there (STATE_PROJECTED).
   Where the plan starts (the handover point): :mod:`fmu_controller.plan_stream`.
   ``measurement_delay_steps`` 0..5 replaces the echo by a fixed delay (the old behaviour, for a
   plant slot that echoes nothing): the measurement is advanced by the increments of the last d
   commands. Before this, the supervisor (:mod:`fmu_controller.supervisor`) judges the facts
   (tracking error, motor gap, torque, echo age and rate); once it has tripped, every command is
   the braking stop from the last command (SUPERVISED_STOP), with no solve.
2. Linearize the torque model once at that state (eq. 3).
3. Build all QP data in one casadi call, linearizing P(theta_k) and P_d(xi_k) along the shifted
   previous solution (Gauss-Newton), and solve one QP, warm-started from that shifted solution
   (``rti_iterations`` > 1 repeats 3 at the same state: Gauss-Newton SQP). In NLP mode ipopt
   solves the exact problem instead. With the default backend "daqp" the call returns compact
   QP pieces (compiled C), assembled into the dense QP without slacks and solved by DAQP
   (:mod:`fmu_controller.qp_daqp`); what DAQP cannot answer goes to qpOASES on the full QP.
4. Never trust the solver's verdict alone: the answer must be finite and satisfy every
   constraint within ``feasibility_tol``. If not: the previous plan shifted by one step, if it is
   still consistent with the measurement and viable (FALLBACK_SHIFTED), else brake
   (FALLBACK_STOP). The warm start is then rebuilt from the fallback, never from the bad answer.
   A sound answer whose solve (linearization, QP data and QP) took longer than
   ``solve_time_budget_s`` is treated the same way: it arrived too late for its step.
5. The shield projects the command into the bounds and V whatever happened (BOUND_REPAIRED if
   it had to move a solver's command by more than ``feasibility_tol``), and every streamed plan
   point too (the robot follows them when commands are lost).
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import replace
from typing import Any

import numpy as np

from fmu_controller import safety
from fmu_controller.answer_check import compiled_answer_check, input_buffer, input_layout, output_layout
from fmu_controller.errors import MpcConfigError, MpcInputError
from fmu_controller.mpc_build import (POSTURE_TABLE_POINTS, TorqueLinearizer,  # noqa: F401 - public here
                                      compiled_networks, configured_posture_table, posture_table, shift_index)
from fmu_controller.mpc_config import ECHO_DELAY, MAX_MEASUREMENT_DELAY_STEPS, MpcConfig
from fmu_controller.mpc_fallback import BrakingPlans, _Plan
from fmu_controller.mpc_measurement import MeasurementIntake
from fmu_controller.mpc_problem import NM, NT, ROW_GROUPS, SIGMA_SCALE, condensing_matrices, config_parameters, \
    config_part, decision_layout, parameter_layout, row_count
from fmu_controller.mpc_result import MotorCommand, MpcPlan, MpcResult, MpcStatus, MpcTimings
from fmu_controller.mpc_solver import QpBackend, QpSolution
from fmu_controller.plan_stream import (BRAKE_LAG_TICKS, OFFSET_DECAY_PER_STEP, PLAN_STORE,  # noqa: F401 - public here
                                        STREAM_STOP_AGE, PlanStreaming, SentPlan, echo_pair)
from fmu_controller.solve_path import FullQpPath, SolvePath, make_solve_path, qp_data_function
from fmu_controller.supervisor import Supervisor, SupervisorConfig

log = logging.getLogger(__name__)

class MpcController(MeasurementIntake, BrakingPlans, PlanStreaming):
    """The paper's MPC with real-time iteration, a safety shield and fallbacks.

    ``torque_model``: a :class:`TorqueLinearizer` (e.g. ``TorqueModel.load(path)``).
    ``qp_backend``: overrides the casadi backend named in the config (tests inject failures).
    ``posture_reference``: (G, 5) posture table over a uniform xi grid; default the inverse
    kinematics of the configured path (:func:`posture_table`), which must reach every one of its
    points inside the motor bounds.
    ``supervisor``: the thresholds of the safety supervisor (default: :class:`SupervisorConfig`'s).
    Raises :class:`~fmu_controller.errors.MpcBuildError` if casadi cannot build a solver, and
    :class:`~fmu_controller.errors.MpcConfigError` if the default posture table is needed and the
    configured path leaves the workspace.
    """

    def __init__(self, config: MpcConfig, torque_model: TorqueLinearizer, *, qp_backend: QpBackend | None = None,
                 posture_reference: np.ndarray | None = None, supervisor: SupervisorConfig | None = None) -> None:
        self.config = config
        self.supervisor = Supervisor(SupervisorConfig() if supervisor is None else supervisor, config.path,
                                     config.dt_s)
        self.model = torque_model
        # The trained networks run compiled when they can (weights as data: any TorqueModel of a
        # compiled architecture); any other model, or no compiler, runs its own evaluators.
        self._networks = compiled_networks(torque_model, config.horizon)
        self.bounds = safety.MotionBounds.from_config(config)
        #: The deceleration the robot brakes with past the streamed plan (the contract's brake_decel).
        self.brake_decel = safety.brake_decel(self.bounds)
        n, dt = config.horizon, config.dt_s
        self.n = n
        self._c_theta, self._c_v, self._c_xi = condensing_matrices(n, dt)
        self._free_steps = dt * np.arange(1, n + 1)[:, None]  # theta_k = theta0 + k dt v0 + C_theta a
        self._xi_rate = dt / config.path_period_s
        self._path = config.path
        self._check = compiled_answer_check(n, dt)
        self._check.input[:] = input_buffer(config, n)
        self._check_in = self._check.input  # written in place each step: no copy into the function
        self._check_slices = dict(input_layout(n))
        self._check_views = output_layout(n).views
        self._worst = output_layout(n)["worst"]
        self._z_layout = decision_layout(n)
        layout = parameter_layout(n)
        self._p_slices = dict(layout)
        # The linearization point (a_bar, s_bar) is z_bar's (a, s).
        self._p_bar, self._z_bar = layout.span("a_bar", "s_bar"), self._z_layout.span("a", "s")
        self._p = np.zeros(layout.size)
        self._p[config_part(layout)] = config_parameters(config)
        #: How each step's QP (or NLP) is solved: chosen here, once (:mod:`fmu_controller.solve_path`).
        self.solve_path: SolvePath = make_solve_path(config, qp_backend=qp_backend)
        if posture_reference is None:
            # Built (and so every point's reach checked) whatever the weight: an unreachable path is
            # a configuration error even when no posture is held.
            table = configured_posture_table(config)
            posture_reference = table if config.posture_weight > 0.0 else np.zeros((2, NM))
        self._posture = np.asarray(posture_reference, dtype=float)
        if self._posture.ndim != 2 or self._posture.shape[1] != NM or self._posture.shape[0] < 2:
            raise MpcInputError(f"posture_reference: expected shape (G >= 2, {NM}), got {self._posture.shape}")
        self._posture_step = np.diff(self._posture, axis=0)
        self._z_shift = shift_index([(NM, n), (1, n), (NT, n)])
        self._row_shift = shift_index([(size, n) for _, size in ROW_GROUPS])
        self.reset()

    # --- lifecycle ------------------------------------------------------------------------------------

    def reset(self, xi0: float = 0.0) -> None:
        """Forget the plan, warm start and last command; restart the path at ``xi0`` in [0, 1]."""
        if not (np.isfinite(xi0) and 0.0 <= xi0 <= 1.0):
            raise MpcInputError(f"xi0: expected a number in [0, 1], got {xi0!r}")
        self._xi = float(xi0)
        self._xi_measured = self._xi
        self._plan: _Plan | None = None
        self._lam_x = np.zeros(self._z_layout.size)
        self._lam_a = np.zeros(row_count(self.n))
        self._last_command: MotorCommand | None = None
        self._shifted_fallbacks = 0
        # (delta theta, delta theta_dot) of the latest commands over their anchors, newest last
        self._increments: collections.deque = collections.deque(maxlen=MAX_MEASUREMENT_DELAY_STEPS)
        self._sent: collections.OrderedDict[int, SentPlan] = collections.OrderedDict()  # by cmd_step
        self._first_anchor: np.ndarray | None = None  # theta0 of the first plan sent
        self._first_xi = self._xi
        self._next_step = 0
        # The plan clock: the step label of the last command sent (None before the first). It is
        # the master's step count until the robot runs ahead of it along a streamed plan (a
        # stalled master); then the next label continues from the robot's point, so that the
        # labels of later plans say where on the robot's own clock their points belong.
        self._last_label: int | None = None
        # (applied_step, applied_point, plan) of the last echo that named a stored, reachable plan
        # point: the stream the robot follows, for a stop (see _robot_target)
        self._robot_stream: tuple[int, int, SentPlan] | None = None
        self._plans_sent = 0
        self._label_ahead: int | None = None
        self._reset_lead()
        self.supervisor.reset()

    @property
    def xi(self) -> float:
        """Path parameter at the start of the next step."""
        return self._xi

    @property
    def backend(self) -> QpBackend | None:
        """The QP backend of the solve path (None in NLP mode)."""
        return self.solve_path.backend

    @backend.setter
    def backend(self, backend: QpBackend) -> None:
        """Solve every later step's full QP data with ``backend`` (tests inject failures). Raises
        MpcConfigError in NLP mode, which solves no QP."""
        if self.config.solver_mode == "nlp":
            raise MpcConfigError(f"backend: expected solver_mode 'rti' to set a QP backend, got "
                                 f"{self.config.solver_mode!r}")
        # The full QP-data function is built only here: its build grows with N³ (4 s at N = 20).
        self.solve_path = FullQpPath(qp_data_function(self.n, self.config.dt_s), backend)

    # --- the step -------------------------------------------------------------------------------------

    def step(self, theta_meas: Any, theta_dot_meas: Any, *, state_valid: bool = True, tau_meas: Any = None,
             applied_step: Any = None, applied_point: Any = 0, step_index: int | None = None) -> MpcResult:
        """One control step from the measured motor state (rad, rad/s; shape (5,) each).

        ``state_valid`` false (the plant slot says the values are not a measured state) is handled
        like a non-finite measurement. ``tau_meas`` (6,) mN·m: the measured torques (watched by the
        supervisor; None: not watched). ``applied_step``/``applied_point``: the plant slot's echo
        (None: no echo; the loop is taken as lock-step). ``step_index``: this step's k, the
        ``cmd_step`` of its command (default: one more than the last). Never raises for non-finite,
        out-of-bound or absurd values (they are statuses or supervisor faults); raises
        :class:`~fmu_controller.errors.MpcInputError` only for a wrong shape of the state.
        """
        t_start = time.perf_counter()
        k = self._next_step if step_index is None else int(step_index)
        self._next_step = k + 1
        theta_m = np.array(theta_meas, dtype=float)
        v_m = np.array(theta_dot_meas, dtype=float)
        if theta_m.shape != (NM,) or v_m.shape != (NM,):
            raise MpcInputError(f"theta_meas, theta_dot_meas: expected shapes ({NM},), got {theta_m.shape}, {v_m.shape}")
        valid = bool(state_valid) and safety.all_finite(theta_m, v_m)
        # A fixed delay is for a plant slot that echoes nothing: whatever its echo inputs hold
        # (their start values) is not read, by the plan or by the supervisor.
        echo = echo_pair(applied_step, applied_point) if self.config.measurement_delay_steps == ECHO_DELAY else None
        sent = self._observe(k, theta_m, v_m, valid, tau_meas, echo)
        if self._last_command is not None and self.supervisor.tripped:  # judged once a command was sent
            return self._supervised_step(t_start, k)
        if not valid:
            return self._invalid_input_step(t_start, k)
        if self._waiting_for_rest(echo, v_m):  # a restarted driver brakes the robot to rest on its own
            return self._braking_step(t_start, k, theta_m, v_m, MpcStatus.INPUT_INVALID, command_valid=False)
        cfg = self.config
        theta_m, theta0, v0, projected = self._start_state(theta_m, v_m, k, echo, sent)
        t_lin = time.perf_counter()
        lin = self._linearize(theta0, v0)
        lin_s = time.perf_counter() - t_lin
        sol, plan, iterations, data_s, solver_s = self._solve(theta0, v0, lin, lin_s)
        lin_s += data_s
        sol, plan, status = self._judged(sol, plan, lin_s + solver_s, theta0, v0, theta_m, projected)
        ok = status <= MpcStatus.STATE_PROJECTED  # the answer is used (not a fallback)
        raw = MotorCommand(theta_rad=plan.theta[0], theta_dot_rad_s=plan.v[0], theta_ddot_rad_s2=plan.a[0])
        # The shield takes non-finite entries from its fallback; a checked answer has none, so the
        # braking step is only computed for the fallback plans.
        stop = raw if ok else safety.stop_step(self.bounds, theta0, v0)
        command, change = safety.shield(self.bounds, raw, stop)
        if ok and change > cfg.feasibility_tol:
            status = max(status, MpcStatus.BOUND_REPAIRED)
        return self._finish(plan, command, status, ok, sol, iterations, lin, lin_s, solver_s, t_start,
                            anchor=(theta0, v0), k=k)

    def _judged(self, sol: QpSolution | None, plan: _Plan | None, solve_s: float, theta0: np.ndarray,
                v0: np.ndarray, theta_m: np.ndarray,
                projected: bool) -> tuple[QpSolution | None, _Plan, MpcStatus]:
        """(answer, plan, status) of the step: the checked plan if it came within the time budget
        (``solve_s``: linearization, QP data and QP), else the fallback plan, the answer's status
        then saying why it was not used. Keeps the duals of a used answer for the next warm start."""
        budget_s = math.inf if self.config.solve_time_budget_s is None else self.config.solve_time_budget_s
        late = plan is not None and solve_s > budget_s
        if late:
            # The answer is sound but too late for its step: take the fallback path. The solve path
            # is not rebuilt (it did not fail; rebuilding would make the next step slower still).
            sol = replace(sol, return_status=(
                f"{sol.return_status}; solve_time_budget_s = {budget_s:g} s exceeded ({solve_s:.6g} s)"))
            log.debug("MPC step over its time budget: %s", sol.return_status)
        elif plan is not None:
            self._lam_x, self._lam_a = sol.lam_x, sol.lam_a
            self._shifted_fallbacks = 0
            return sol, plan, MpcStatus.STATE_PROJECTED if projected else MpcStatus.OK
        else:
            self.solve_path.after_failure()
        plan, status = self._fallback(theta0, v0, theta_m)
        self._lam_x[:] = 0.0
        self._lam_a[:] = 0.0
        return sol, plan, status

    def _solve(self, theta0: np.ndarray, v0: np.ndarray, lin: tuple,
               lin_s: float) -> tuple[QpSolution | None, _Plan | None, int, float, float]:
        """The step's solves from the shifted warm start (``rti_iterations`` Gauss-Newton steps,
        stopping at the first rejected answer or once over the time budget, the linearization's
        ``lin_s`` included). Returns (last answer, its checked plan or None, iterations, seconds
        building QP data, seconds solving); no solve (answer None) if the torque model is not finite."""
        cfg = self.config
        solver_s, data_s, iterations, sol, plan = 0.0, 0.0, 0, None, None
        if not safety.all_finite(*lin):
            return sol, plan, iterations, data_s, solver_s
        budget_s = math.inf if cfg.solve_time_budget_s is None else cfg.solve_time_budget_s
        warm = self._warm_start()
        for _ in range(cfg.rti_iterations):
            p = self._parameters(theta0, v0, warm[0], lin)
            sol, (build_s, solve_s) = self.solve_path.solve(p, warm)
            data_s += build_s
            solver_s += solve_s
            iterations += max(sol.iterations, 0)
            plan = self._checked_plan(sol, theta0, v0, lin) if sol.success else None
            if plan is None:
                break
            warm = (sol.x, sol.lam_x, sol.lam_a)
            if lin_s + data_s + solver_s > budget_s:
                break  # further Gauss-Newton iterations could only be later still
        return sol, plan, iterations, data_s, solver_s

    # --- pieces ---------------------------------------------------------------------------------------

    def _linearize(self, theta: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """tau, M_p, M_v at one state (those of the compiled networks are views of their buffers,
        valid until the next step's linearization)."""
        if self._networks is not None:
            return self._networks.linearize(theta, v)
        return tuple(np.asarray(x, float) for x in self.model.linearize(theta, v))

    def _network_torques(self, plan: _Plan) -> np.ndarray:
        if self._networks is not None:
            return self._networks.evaluate_plan(plan.theta, plan.v)
        return np.asarray(self.model.evaluate(plan.theta, plan.v), float)

    def _warm_start(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The linearization point and duals: the previous solution shifted by one stage."""
        n = self.n
        if self._plan is None:
            z = self._z_layout.pack({"a": np.zeros((n, NM)), "s": np.full(n, self.config.s_ref),
                                     "sigma": np.zeros((n, NT))})
            return z, np.zeros(self._z_layout.size), np.zeros(row_count(n))
        z = self._z_layout.pack({"a": self._plan.a, "s": self._plan.s, "sigma": self._plan.sigma / SIGMA_SCALE})
        return z[self._z_shift], self._lam_x[self._z_shift], self._lam_a[self._row_shift]

    def _parameters(self, theta0: np.ndarray, v0: np.ndarray, z_bar: np.ndarray, lin: tuple) -> np.ndarray:
        """The parameter vector (:func:`~fmu_controller.mpc_problem.parameter_layout`), written into
        one buffer; the constant tail (weights, path, bounds) is written once."""
        p, sl = self._p, self._p_slices
        s_bar = z_bar[self._z_layout["s"]]
        xi_bar = np.minimum(self._xi + self._xi_rate * (self._c_xi @ s_bar), 1.0)
        tau0, mp, mv = lin
        p[sl["theta0"]] = theta0
        p[sl["v0"]] = v0
        p[sl["xi0"]] = self._xi
        p[self._p_bar] = z_bar[self._z_bar]
        p[sl["tau0"]] = tau0
        p[sl["mp"]] = mp.ravel(order="F")
        p[sl["mv"]] = mv.ravel(order="F")
        p[sl["theta_post"]] = self._posture_at(xi_bar).ravel()
        # The path where the linearization point's stages are: their xi summed stage by stage, in
        # the order the QP's own rollout sums them (no BLAS reordering), so that P_d matches it.
        p_d, dp_d = self._path.reference(self._xi + self._xi_rate * np.cumsum(s_bar))
        p[sl["p_d"]] = p_d.ravel()
        p[sl["dp_d"]] = dp_d.ravel()
        return p

    def _posture_at(self, xi: np.ndarray) -> np.ndarray:
        """(len(xi), 5) posture reference, linear interpolation on the uniform table."""
        g = self._posture.shape[0] - 1
        u = np.minimum(np.maximum(xi, 0.0), 1.0) * g
        i = np.minimum(u.astype(int), g - 1)  # u >= 0: truncation is the floor
        w = (u - i)[:, None]
        return self._posture[i] + w * self._posture_step[i]

    def _split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a (n, 5) view, s (n,) copy, sigma (n, 6) mN·m) of a decision vector."""
        z = self._z_layout
        return z.view(x, "a"), z.view(x, "s").copy(), z.view(x, "sigma") * SIGMA_SCALE

    def _torques(self, plan: _Plan, lin: tuple) -> np.ndarray:
        tau0, mp, mv = lin
        return tau0 + (plan.theta - plan.theta0) @ mp.T + (plan.v - plan.v0) @ mv.T

    def _checked_plan(self, sol: QpSolution, theta0: np.ndarray, v0: np.ndarray, lin: tuple) -> _Plan | None:
        """The rollout of a finite answer inside every constraint within feasibility_tol, else None.

        One call of the answer-check function (:mod:`fmu_controller.answer_check`): rollout,
        linearized torques and the worst violation of the box, motion and torque constraints.
        """
        x = sol.x
        if x.shape != (self._z_layout.size,) or not np.isfinite(x).all():
            return None
        tau0, mp, mv = lin
        q, sl = self._check_in, self._check_slices
        q[sl["z"]] = x
        q[sl["theta0"]] = theta0
        q[sl["v0"]] = v0
        q[sl["xi0"]] = self._xi
        q[sl["tau0"]] = tau0
        q[sl["mp"]] = mp.ravel(order="F")
        q[sl["mv"]] = mv.ravel(order="F")
        out = self._check.call_in_place()
        # A NaN would hide from the worst values (C's fmax skips it), not from the sum.
        if out[self._worst].max() > self.config.feasibility_tol or not math.isfinite(float(out.sum())):
            return None
        out = out.copy()  # the plan outlives the function's output buffer
        v = self._check_views(out)
        a, _, sigma = self._split(x)
        return _Plan(theta0=theta0, v0=v0, a=a, s=v["s"], sigma=sigma, theta=v["theta"], v=v["v"], xi=v["xi"],
                     tau_lin=v["tau"])

    def _finish(self, plan: _Plan, command: MotorCommand, status: MpcStatus, ok: bool, sol: QpSolution | None,
                iterations: int, lin: tuple, lin_s: float, solver_s: float, t_start: float, *,
                anchor: tuple[np.ndarray, np.ndarray], k: int, command_valid: bool = True) -> MpcResult:
        tau_lin = plan.tau_lin if plan.tau_lin is not None else self._torques(plan, lin)
        tau_net = self._network_torques(plan)
        lin_err = float(np.abs(tau_lin - tau_net).max())
        # Past the horizon a solved plan coasts; a braking plan (fallback, invalid input,
        # supervised stop) goes on braking.
        stream_theta, stream_v, stream_xi = self._stream(plan, command, coast=ok)
        label = self._next_label(k)
        if command_valid:  # a command not sent is neither a plan to shift nor a state to brake from
            self._last_label = label
            if self._last_command is None:
                self._first_anchor, self._first_xi = anchor[0].copy(), self._xi
            self._plan = plan
            self._last_command = command
            self._xi = float(plan.xi[0])
            self._increments.append((command.theta_rad - anchor[0], command.theta_dot_rad_s - anchor[1]))
            self._keep_sent(label, stream_theta, stream_v, stream_xi, anchor[0],
                            braking=status in (MpcStatus.SUPERVISED_STOP, MpcStatus.INPUT_INVALID))
        sup = self.supervisor
        result_plan = MpcPlan(theta_rad=plan.theta, theta_dot_rad_s=plan.v, theta_ddot_rad_s2=plan.a, s=plan.s,
                              xi=plan.xi, sigma_mnm=plan.sigma, tau_lin_mnm=tau_lin)
        return MpcResult(
            command=command, s0=float(plan.s[0]), xi=self._xi, status=status, solver_success=ok,
            solver_return="" if sol is None else sol.return_status, iterations=iterations,
            timings=MpcTimings(linearization_s=lin_s, solver_s=solver_s, total_s=time.perf_counter() - t_start),
            slack_max_mnm=float(plan.sigma.max()), tau_pred_mnm=tau_lin[0], lin_err_max_mnm=lin_err,
            plan=result_plan, command_valid=command_valid, cmd_step=label, stream_theta_rad=stream_theta,
            stream_theta_dot_rad_s=stream_v, xi_measured=self._xi_measured, fault=int(sup.fault),
            fault_reason=sup.reason,
            halted=sup.tripped and bool(np.all(command.theta_dot_rad_s == 0.0)))
