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
import functools
import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from fmu_controller import safety
from fmu_controller.answer_check import answer_check_function, input_buffer, input_layout, output_layout
from fmu_controller.compiled_function import CompiledVectorFunction, bundle_libraries
from fmu_controller.errors import MpcConfigError, MpcInputError
from fmu_controller.mpc_config import ECHO_DELAY, MAX_MEASUREMENT_DELAY_STEPS, MpcConfig
from fmu_controller.mpc_problem import NM, NT, ROW_GROUPS, SIGMA_SCALE, condensing_matrices, config_parameters, \
    config_part, decision_layout, parameter_layout, row_count
from fmu_controller.mpc_result import MotorCommand, MpcPlan, MpcResult, MpcStatus, MpcTimings
from fmu_controller.mpc_solver import QpBackend, QpSolution
from fmu_controller.plan_stream import (BRAKE_LAG_TICKS, OFFSET_DECAY_PER_STEP, PLAN_STORE,  # noqa: F401 - public here
                                        STREAM_STOP_AGE, PlanStreaming, SentPlan, echo_pair)
from fmu_controller.solve_path import FullQpPath, SolvePath, make_solve_path, qp_data_function, qp_parts_function
from fmu_controller.supervisor import PlanPoint, Supervisor, SupervisorConfig
from fmu_controller.torque_model import DEFAULT_HIDDEN, TorqueModel
from fmu_controller.torque_networks_compiled import CompiledTorqueNetworks, linearization_compiled, \
    plan_torque_compiled
from plant_models import kinematics as K
from plant_models import params as P

log = logging.getLogger(__name__)

#: Points of the inverse-kinematics posture table along the path (xi in [0, 1]).
POSTURE_TABLE_POINTS = 161


class TorqueLinearizer(Protocol):
    """The part of :class:`~fmu_controller.torque_model.TorqueModel` the MPC uses (mN·m)."""

    def evaluate(self, theta: Any, theta_dot: Any) -> np.ndarray: ...

    def linearize(self, theta: Any, theta_dot: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def precompile(horizon: int = 10, dt: float = P.STEP_S) -> list[CompiledVectorFunction]:
    """Compile the controller's per-step functions for ``horizon`` into the on-disk cache, so the
    first controller built on this machine does not wait for the compiler (~6 s). Returns them
    (``.compiled``/``.reason`` tell whether a compiler was found)."""
    return [CompiledVectorFunction(qp_parts_function(horizon, dt)), CompiledVectorFunction(answer_check_function(horizon, dt)),
            linearization_compiled(*DEFAULT_HIDDEN),
            plan_torque_compiled(horizon, *DEFAULT_HIDDEN)]


def bundle_compiled(staged_package: Path) -> None:
    """Build hook of TendonMpc.fmu: ship the default horizon's compiled step functions inside the
    staged ``fmu_controller`` package (:func:`~fmu_controller.compiled_function.bundle_libraries`)."""
    bundle_libraries(precompile(), staged_package)


@functools.lru_cache(maxsize=8)
def posture_table(radius_m: float, z_m: float, alpha_f_rad: float, points: int = POSTURE_TABLE_POINTS) -> np.ndarray:
    """(points, 5) motor positions reaching P_d(xi) on a uniform xi grid over [0, 1], rad.

    Inverse kinematics chained from the straight tool (theta = 0) along the path, with its
    null-space pull toward the previous point: the redundancy resolution the posture term holds.
    """
    xis = np.linspace(0.0, 1.0, points)
    out = np.empty((points, NM))
    guess = None
    for i, xi in enumerate(xis):
        guess = K.inverse_kinematics(K.path_point(xi, radius_m, z_m, alpha_f_rad), guess)
        out[i] = guess
    out.setflags(write=False)
    return out


def _configured_posture_table(config: MpcConfig) -> np.ndarray:
    """:func:`posture_table` of the configured path; MpcConfigError naming the path fields if unreachable."""
    try:
        return posture_table(config.path_radius_m, config.path_z_m, config.path_alpha_f_rad)
    except K.InverseKinematicsError as exc:
        # The message goes to FMU logs, whose importers treat it as a printf format: no percent sign.
        raise MpcConfigError(
            f"path_radius_m, path_z_m: expected a path inside the workspace (every point reachable within "
            f"the motor bounds), got path_radius_m = {config.path_radius_m!r}, path_z_m = {config.path_z_m!r}"
        ) from exc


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


class MpcController(PlanStreaming):
    """The paper's MPC with real-time iteration, a safety shield and fallbacks.

    ``torque_model``: a :class:`TorqueLinearizer` (e.g. ``TorqueModel.load(path)``).
    ``qp_backend``: overrides the casadi backend named in the config (tests inject failures).
    ``posture_reference``: (G, 5) posture table over a uniform xi grid; default the inverse
    kinematics of the configured path (:func:`posture_table`).
    ``supervisor``: the thresholds of the safety supervisor (default: :class:`SupervisorConfig`'s).
    Raises :class:`~fmu_controller.errors.MpcBuildError` if casadi cannot build a solver, and
    :class:`~fmu_controller.errors.MpcConfigError` if the default posture table is needed and the
    configured path leaves the workspace.
    """

    def __init__(self, config: MpcConfig, torque_model: TorqueLinearizer, *, qp_backend: QpBackend | None = None,
                 posture_reference: np.ndarray | None = None, supervisor: SupervisorConfig | None = None) -> None:
        self.config = config
        self.supervisor = Supervisor(SupervisorConfig() if supervisor is None else supervisor,
                                     (config.path_radius_m, config.path_z_m, config.path_alpha_f_rad), config.dt_s)
        self.model = torque_model
        # The trained networks run compiled when they can (weights as data: any TorqueModel of a
        # compiled architecture); any other model, or no compiler, runs its own evaluators.
        self._networks = _compiled_networks(torque_model, config.horizon)
        self.bounds = safety.MotionBounds.from_config(config)
        #: The deceleration the robot brakes with past the streamed plan (the contract's brake_decel).
        self.brake_decel = safety.brake_decel(self.bounds)
        n, dt = config.horizon, config.dt_s
        self.n = n
        self._c_theta, self._c_v, self._c_xi = condensing_matrices(n, dt)
        self._free_steps = dt * np.arange(1, n + 1)[:, None]  # theta_k = theta0 + k dt v0 + C_theta a
        self._xi_rate = dt / config.path_period_s
        self._check = CompiledVectorFunction(answer_check_function(n, dt))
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
        self._qp_data = qp_data_function(n, dt)
        #: How each step's QP (or NLP) is solved: chosen here, once (:mod:`fmu_controller.solve_path`).
        self.solve_path: SolvePath = make_solve_path(config, qp_backend=qp_backend)
        if posture_reference is None:
            posture_reference = (_configured_posture_table(config) if config.posture_weight > 0.0
                                 else np.zeros((2, NM)))
        self._posture = np.asarray(posture_reference, dtype=float)
        if self._posture.ndim != 2 or self._posture.shape[1] != NM or self._posture.shape[0] < 2:
            raise MpcInputError(f"posture_reference: expected shape (G >= 2, {NM}), got {self._posture.shape}")
        self._posture_step = np.diff(self._posture, axis=0)
        self._z_shift = _shift_index([(NM, n), (1, n), (NT, n)])
        self._row_shift = _shift_index([(size, n) for _, size in ROW_GROUPS])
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
        self.solve_path = FullQpPath(self._qp_data, backend)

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
        cfg = self.config
        theta_m, theta0, v0, projected = self._start_state(theta_m, v_m, k, echo, sent)
        t_lin = time.perf_counter()
        lin = self._linearize(theta0, v0)
        lin_s = time.perf_counter() - t_lin
        sol, plan, iterations, data_s, solver_s = self._solve(theta0, v0, lin, lin_s)
        lin_s += data_s
        ok = plan is not None
        budget_s = math.inf if cfg.solve_time_budget_s is None else cfg.solve_time_budget_s
        late = ok and lin_s + solver_s > budget_s
        if late:
            # The answer is sound but too late for its step: take the fallback path. The solve path
            # is not rebuilt (it did not fail; rebuilding would make the next step slower still).
            ok = False
            sol = replace(sol, return_status=(
                f"{sol.return_status}; solve_time_budget_s = {budget_s:g} s exceeded "
                f"({lin_s + solver_s:.6g} s)"))
            log.debug("MPC step over its time budget: %s", sol.return_status)
        if ok:
            status = MpcStatus.STATE_PROJECTED if projected else MpcStatus.OK
            self._lam_x, self._lam_a = sol.lam_x, sol.lam_a
            self._shifted_fallbacks = 0
        else:
            if not late:
                self.solve_path.after_failure()
            plan, status = self._fallback(theta0, v0, theta_m)
            self._lam_x[:] = 0.0
            self._lam_a[:] = 0.0
        raw = MotorCommand(theta_rad=plan.theta[0], theta_dot_rad_s=plan.v[0], theta_ddot_rad_s2=plan.a[0])
        # The shield takes non-finite entries from its fallback; a checked answer has none, so the
        # braking step is only computed for the fallback plans.
        stop = raw if ok else safety.stop_step(self.bounds, theta0, v0)
        command, change = safety.shield(self.bounds, raw, stop)
        if ok and change > cfg.feasibility_tol:
            status = max(status, MpcStatus.BOUND_REPAIRED)
        return self._finish(plan, command, status, ok, sol, iterations, lin, lin_s, solver_s, t_start,
                            anchor=(theta0, v0), k=k)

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

    def _observe(self, k: int, theta_m: np.ndarray, v_m: np.ndarray, valid: bool, tau_meas: Any,
                 echo: tuple[int, int] | None) -> tuple | None:
        """Look up the echoed plan point and let the supervisor judge the measurement (before the
        first command there is nothing to supervise). Returns the echoed point (theta, v, xi,
        increment), None if the echo names no reachable stored point."""
        sent = self._lookup(echo) if valid else None
        unreachable = sent is not None and not self._plausible(echo, sent, v_m)
        if unreachable:
            sent = None  # no robot following that plan can be there: not a point to plan from
        plan_age = None  # plans sent after the one the echo names (not label steps: labels jump after a stall)
        if sent is not None:
            self._robot_stream = (echo[0], echo[1], self._sent[echo[0]])
            plan_age = self._plans_sent - 1 - self._sent[echo[0]].seq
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

    def _rollout(self, theta0: np.ndarray, v0: np.ndarray, a: np.ndarray, s: np.ndarray, sigma: np.ndarray) -> _Plan:
        theta = self._free_steps * v0 + theta0 + self._c_theta @ a
        v = v0 + self._c_v @ a
        s = np.minimum(np.maximum(s, 0.0), 1.0)
        xi = np.minimum(self._xi + self._xi_rate * (self._c_xi @ s), 1.0)
        return _Plan(theta0=theta0, v0=v0, a=a, s=s, sigma=sigma, theta=theta, v=v, xi=xi)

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

def _compiled_networks(model: Any, n: int) -> CompiledTorqueNetworks | None:
    """The compiled evaluators of ``model`` if it is a plain TorqueModel (a subclass may evaluate
    differently) and a compiler or a shipped library was found, else None."""
    if type(model) is not TorqueModel:
        return None
    networks = CompiledTorqueNetworks(model, n)
    return networks if networks.compiled else None


def _shift_index(groups: list[tuple[int, int]]) -> np.ndarray:
    """Index array that shifts stage-major groups (size per stage, stages) by one stage, repeating the last."""
    out, start = [], 0
    for size, stages in groups:
        for k in range(stages):
            src = min(k + 1, stages - 1)
            out.extend(range(start + src * size, start + (src + 1) * size))
        start += size * stages
    return np.array(out, dtype=int)
