"""Test support: an in-process, seeded model of the HIL link around the controller and plant cores.

Controller: :class:`fmu_controller.mpc.MpcController` with ``cosim.tools.bench.bench_config`` (Table II
test 2 bounds, the trained torque model). Robot: :class:`plant_models.transmission.TendonPlant`
started at rest in the inverse-kinematics posture of P_d(xi0). Per step k (one
``numpy.random.default_rng(seed)``, three uniforms a step drawn whatever the settings, so a seed
gives the same fault pattern for every probability; a fault occurs iff its uniform is below its
probability):

1. the controller steps on the newest published state (theta, theta_dot, tau and its echo);
2. the command (its whole streamed plan) is lost with probability ``p_cmd``, else it reaches the
   robot at tick k + L: L = 0 ("same": the robot answers within the step, the usual loopback case),
   1 ("late": one tick later, a Jacobi-like timing), or 0 / 1 at random ("mixed");
3. robot tick k: a plan newer than the current one starts at its point 0; else the robot follows
   the current plan to its next point, and past its end brakes (the contract's law at
   ``brake_decel``); before any plan it holds where it stands. The servo target goes to the plant
   core; a stalled motor keeps the target it had at the injection (frozen where the motor is);
4. the state after tick k is lost with probability ``p_state`` (or at the steps ``stale_at``): the
   published state stays the held one, with its old echo.

The harness also drives the controller of main caaee7e (no echo, no streamed plan, no
supervisor), configured as that code shipped for HIL (``measurement_delay_steps = 1``), so the
reproduction test can be run against it (see tests/fmu_controller/test_link_divergence.py).
"""

from __future__ import annotations

import functools
import inspect
import math
from dataclasses import dataclass, field, replace

import numpy as np

from cosim.tools.bench import _load_model, bench_config
from fmu_controller.mpc import MpcController
from plant_models import kinematics as K
from plant_models.transmission import TendonPlant

#: Whether the controller under test reads the echo (False: the code before issue 11).
ECHO_API = "applied_step" in inspect.signature(MpcController.step).parameters
try:  # the contract's stream length; the code before issue 11 streamed nothing (10: its horizon)
    from plant_models.contract import PLAN_POINTS
except ImportError:
    PLAN_POINTS = 10


@functools.lru_cache(maxsize=1)
def torque_model():
    return _load_model(None)[0]


def link_config(**overrides):
    """Table II test 2 settings, as shipped for HIL: the echo when the code has one, else the old
    fixed ``measurement_delay_steps = 1`` and the plan velocity anchor."""
    fields = dict(velocity_anchor="plan")
    if not ECHO_API:
        fields["measurement_delay_steps"] = 1
    fields.update(overrides)
    return bench_config(**fields)


@dataclass
class LinkRun:
    """What one run of :func:`run_link` saw (errors in m against P_d(xi) of the controller)."""

    steps: int = 0
    err_max_m: float = 0.0  # largest axis of |true tip - P_d(xi_k)| over the run
    err_track_max_m: float = 0.0  # largest axis of |P(theta) - P_d(xi of the applied point)|
    gap_max_rad: float = 0.0  # largest |theta - applied point's theta|
    tau_max_mnm: float = 0.0  # largest measured |tau|
    vcmd_max: float = 0.0  # largest commanded |theta_dot|
    cmd_violation_max: float = 0.0  # largest violation of the hard bounds / V by any streamed point
    s_sum: float = 0.0
    xi_end: float = 0.0
    statuses: list = field(default_factory=list)
    fault: int = 0
    fault_reason: str = ""
    fault_step: int | None = None
    halted_step: int | None = None
    lost_cmd: int = 0
    stale: int = 0
    master_stalled: int = 0  # ticks the controller missed (master_stall)
    entries: list = field(default_factory=list)  # (tick, point) each newer plan was entered at (0: on time)
    acc_max: float = 0.0  # largest measured |theta_ddot| (finite difference of the measured velocity)
    acc_step: int = 0  # the tick it was reached at
    restarts: int = 0  # driver restarts (driver_restart)

    @property
    def s_mean(self) -> float:
        return self.s_sum / max(self.steps, 1)


def _brake(theta, v, decel, dt):
    """One tick of the contract's braking law, per motor."""
    a = np.clip(-v / dt, -decel, decel)
    v1 = v + a * dt
    v1 = np.where(np.abs(v1) <= 1e-12 * np.maximum(1.0, np.abs(v)), 0.0, v1)
    return theta + v * dt + 0.5 * a * dt * dt, v1


def _stream(result, ctl) -> tuple[np.ndarray, np.ndarray]:
    """The streamed plan of a result (the old code streams nothing: its plan rows)."""
    if getattr(result, "stream_theta_rad", None) is not None:
        return result.stream_theta_rad, result.stream_theta_dot_rad_s
    return result.plan.theta_rad[:PLAN_POINTS], result.plan.theta_dot_rad_s[:PLAN_POINTS]


def _send(r, ctl, k, run, bounds, applied_xi, inbox, p_cmd, u_cmd, u_lag, lag, timing) -> None:
    """Record what step result ``r`` (at tick k) commands and put its plan on the way to the robot."""
    from fmu_controller import safety

    run.statuses.append(int(r.status))
    st_t, st_v = _stream(r, ctl)
    for jj in range(len(st_t)):
        run.cmd_violation_max = max(run.cmd_violation_max, safety.violation(bounds, st_t[jj], st_v[jj]))
    run.vcmd_max = max(run.vcmd_max, float(np.max(np.abs(r.command.theta_dot_rad_s))))
    run.s_sum += r.s0
    label = getattr(r, "cmd_step", k)  # the plan clock (the old code: the step)
    applied_xi[label] = np.append(r.plan.xi[:PLAN_POINTS],
                                  np.full(max(0, PLAN_POINTS - len(r.plan.xi)), r.plan.xi[-1]))
    if getattr(r, "fault", 0) and run.fault == 0:
        run.fault, run.fault_reason, run.fault_step = r.fault, r.fault_reason, k
    if getattr(r, "halted", False) and run.halted_step is None:
        run.halted_step = k
    if not r.command_valid:
        return
    if u_cmd < p_cmd:
        run.lost_cmd += 1
        return
    if lag is not None:
        delay = lag[0] + min(int(u_lag * (lag[1] - lag[0] + 1)), lag[1] - lag[0])
    else:
        delay = 0 if timing == "same" else 1 if timing == "late" else int(u_lag >= 0.5)
    inbox.setdefault(k + delay, []).append((label, st_t.copy(), st_v.copy()))


def run_link(*, steps: int, seed: int = 0, p_cmd: float = 0.0, p_state: float = 0.0, timing: str = "same",
             stale_at: tuple = (), stale_from: int | None = None, stale_len: int = 0,
             stall_motor: int | None = None, stall_at: int | None = None,
             friction_motor: int | None = None, friction_at: int | None = None, friction_nm: float = 0.05,
             controller: MpcController | None = None, config=None, xi0: float = 0.0,
             after_fault_steps: int = 0, supervisor=None, lag: tuple[int, int] | None = None,
             state_lag: int = 0, master_stall: tuple[int, int] | None = None,
             driver_restart: tuple[int, int] | None = None) -> tuple[LinkRun, MpcController]:
    """Run the loop for ``steps`` steps (see the module docstring); returns what it saw and the controller.

    stale_from/stale_len: a burst of lost states. stall_motor/stall_at: that motor's servo target
    frozen from step stall_at on. friction_motor/friction_at: that motor's Coulomb friction raised
    to ``friction_nm`` (N·m) from friction_at on (a seized joint: far beyond the servo's torque).
    The run ends ``after_fault_steps`` steps after the controller reports a fault.
    lag=(lo, hi): commands take lo..hi ticks (uniform; replaces ``timing``); state_lag: the published
    state is the one of state_lag ticks before (a link delay in the state direction too).
    master_stall=(length, period): from tick ``period`` on, every ``period`` ticks the controller
    misses ``length`` ticks (a late master under the ``skip`` overrun policy: no command is sent
    then, and its step count, the ``step_index`` of later steps, falls behind the robot's ticks
    for good); the robot goes on ticking along the plan it has.
    driver_restart=(tick, gap): the robot's driver dies at that tick and a new one answers ``gap``
    ticks later. Meanwhile no command reaches the robot, which follows its plan and brakes past its
    end (its drive, not the driver), and the controller steps on ``state_valid`` false (the adapter
    reconnecting); the new driver has no plan: it brakes on from its target to rest, echoing
    (-1, 0) until a plan arrives.
    """
    cfg = link_config() if config is None else config
    kw = {} if supervisor is None else {"supervisor": supervisor}
    ctl = MpcController(cfg, torque_model(), **kw) if controller is None else controller
    ctl.reset(xi0)
    path = (cfg.path_radius_m, cfg.path_z_m, cfg.path_alpha_f_rad)
    theta_start = K.inverse_kinematics(K.path_point(xi0, *path))
    plant = TendonPlant(theta0=theta_start)
    rng = np.random.default_rng(seed)
    stale_at = set(stale_at)
    if stale_from is not None:
        stale_at |= set(range(stale_from, stale_from + stale_len))
    decel = getattr(ctl, "brake_decel", float(max(cfg.theta_ddot_max_rad_s2)))
    dt = cfg.dt_s
    bounds = ctl.bounds
    from fmu_controller import safety

    out = plant.outputs()
    meas = (out.theta.copy(), out.theta_dot.copy(), out.tau_mnm.copy(), -1, 0)
    inbox: dict[int, list] = {}
    current = None  # (seq, theta (P,5), v (P,5))
    point = 0
    target_t, target_v = theta_start.copy(), np.zeros(5)
    frozen = None
    history = []  # states after each tick (for state_lag)
    run = LinkRun()
    applied_xi = {}  # cmd_step -> xi per point (for the tracking error against the applied point)
    k_ctl = 0  # the controller's own step count (behind k after master stalls)
    fresh_driver = awaiting = False
    for k in range(steps):
        u_cmd, u_state, u_lag = rng.random(3)
        th, v, tau, ks, j = meas
        stalled = master_stall is not None and k >= master_stall[1] and k % master_stall[1] < master_stall[0]
        down = driver_restart is not None and driver_restart[0] <= k < driver_restart[0] + driver_restart[1]
        if driver_restart is not None and k == driver_restart[0] + driver_restart[1]:
            current, fresh_driver = None, True  # the new driver: no plan, no session
            awaiting = True  # until its first state is published, the adapter has none to give
            run.restarts += 1
        if stalled:
            run.master_stalled += 1
            r = None
        elif ECHO_API:
            r = ctl.step(th, v, state_valid=not (down or awaiting), tau_meas=tau, applied_step=ks, applied_point=j,
                         step_index=k_ctl)
            k_ctl += 1
        else:
            r = ctl.step(th, v)
            k_ctl += 1
        if r is not None:
            _send(r, ctl, k, run, bounds, applied_xi, inbox, p_cmd, u_cmd, u_lag, lag, timing)
        if down or awaiting:
            # Nothing reaches a dead driver; and the adapter gives the new one HOLD, not the commands
            # of steps that had not seen its first state (docs/hil-protocol.md, restart).
            inbox.clear()
        # robot tick k: a newer plan is entered at its point for this tick on the plan clock
        newest = max(inbox.pop(k, []), key=lambda x: x[0], default=None)
        if newest is not None and (current is None or newest[0] > current[0]):
            entry = max(0, current[0] + point + 1 - newest[0]) if current is not None else 0
            current, point = newest, entry
            run.entries.append((k, entry))
            if point < len(current[1]):
                target_t, target_v = current[1][point], current[2][point]
            else:
                target_t, target_v = _brake(target_t, target_v, decel, dt)
        elif current is not None:
            point += 1
            if point < PLAN_POINTS:
                target_t, target_v = current[1][point], current[2][point]
            else:
                target_t, target_v = _brake(target_t, target_v, decel, dt)
        elif fresh_driver:  # a restarted driver without a plan brakes to rest
            target_t, target_v = _brake(target_t, target_v, decel, dt)
        cmd_t = target_t.copy()
        cmd_v = target_v.copy()
        if stall_motor is not None and k >= stall_at:
            if frozen is None:
                frozen = plant.theta[stall_motor]
            cmd_t[stall_motor], cmd_v[stall_motor] = frozen, 0.0
        if friction_motor is not None and k == friction_at:
            coulomb = list(plant.params.coulomb_friction_nm)
            coulomb[friction_motor] = friction_nm
            plant.params = replace(plant.params, coulomb_friction_nm=tuple(coulomb))
            plant._set_constants()  # test support: the fault is a changed plant, mid-run
        v_before = plant.outputs().theta_dot.copy() if k == 0 else v_prev
        out = plant.step(cmd_t, cmd_v, valid=current is not None or fresh_driver)
        v_prev = out.theta_dot.copy()
        if run.fault == 0:
            acc = float(np.max(np.abs(out.theta_dot - v_before))) / dt
            if acc > run.acc_max:
                run.acc_max, run.acc_step = acc, k
        echo = (current[0], point) if current is not None else (-1, 0)
        history.append((out.theta.copy(), out.theta_dot.copy(), out.tau_mnm.copy(), *echo))
        if down:  # a dead driver sends nothing; the new one starts its own history
            history.clear()
        elif u_state < p_state or k in stale_at:
            run.stale += 1
        elif len(history) > state_lag:
            meas = history[-1 - state_lag]
            awaiting = False
        if len(history) > state_lag + 1:
            history.pop(0)
        # facts of this tick, against the point the robot applied
        p_ref = np.asarray(K.path_point(ctl.xi, *path))
        run.err_max_m = max(run.err_max_m, float(np.max(np.abs(np.asarray(out.tip) - p_ref))))
        if current is not None and run.fault == 0:
            xi_pt = applied_xi[current[0]][min(point, PLAN_POINTS - 1)]
            tip = np.asarray(K.tip_position_np(out.theta))
            run.err_track_max_m = max(run.err_track_max_m,
                                      float(np.max(np.abs(tip - np.asarray(K.path_point(xi_pt, *path))))))
            run.gap_max_rad = max(run.gap_max_rad, float(np.max(np.abs(out.theta - target_t))))
            run.tau_max_mnm = max(run.tau_max_mnm, float(np.max(np.abs(out.tau_mnm))))
        run.steps = k + 1
        run.xi_end = ctl.xi
        if run.fault_step is not None and k - run.fault_step >= after_fault_steps:
            break
        if not math.isfinite(run.err_max_m) or run.err_max_m > 1.0:  # the loop is gone
            break
        if ctl.xi >= 1.0:  # the path is done
            break
    return run, ctl
