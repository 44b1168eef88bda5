"""The safety supervisor: watches the loop from facts and latches a supervised stop on a breach.

Independent of the optimizer: it never looks at the QP, its status or its plan quality. Every
step it gets what the robot reports (measured motor positions, measured torques, the echo of the
plan point it had applied) and the plan point that echo names (from the controller's own store of
the plans it sent), and checks five things, each against a threshold of :class:`SupervisorConfig`:

1. tracking error: largest axis of |P(theta_meas) - P_d(xi of the applied point)| (m);
2. motor gap: largest |theta_meas - theta of the applied point| over the motors (rad), and the
   motion a motor did not deliver: over the last ``MOTION_WINDOW`` fresh echoes, the sum of the
   planned increments of the applied points against how far the motor really moved meanwhile.
   The plan restarts from the measured position every step, so a stalled motor never shows a
   large gap (the MPC re-anchors and slows the path down around it: the gap stays one step's
   increment, or a few under link delay, as large as a working servo's lag); it shows as planned
   motion that never arrives. A motor planned to move less than MOTION_FLOOR_RAD per window is
   not judged: its stall cannot be told from servo error, and the MPC reaches the path around it;
3. torque: largest measured |tau| above a servo limit for some consecutive steps (mN·m);
4. echo age: steps since the echo last advanced (a dead link, or an echo naming a plan that is not
   stored any more or never was);
5. stale rate: share of the last ``STALE_WINDOW`` steps whose echo did not advance.

The first breach latches (:attr:`Supervisor.fault` stays set until :meth:`Supervisor.reset`); the
controller then commands only the braking stop from its last command (see
:meth:`fmu_controller.mpc.MpcController.step`). The supervisor counts in steps, never in wall time.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass

import numpy as np

from fmu_controller.config_checks import POSITIVE, check_fields, checked, integer, real
from fmu_controller.errors import MpcConfigError
from plant_models import kinematics as K
from plant_models.params import MOTOR_NAMES
from plant_models.paths.base import TipPath

#: Steps over which the stale rate is taken (1 s at 10 ms).
STALE_WINDOW = 100
#: Fresh echoes over which the undelivered motion is judged (0.2 s in lock-step).
MOTION_WINDOW = 20
#: Planned motion (rad, one motor, over the window) below which the undelivered share is not judged:
#: a motor planned to stand (nearly) still cannot show a stall, and its servo noise is no evidence.
MOTION_FLOOR_RAD = 0.2
#: A share of steps or of motion: in (0, 1].
_SHARE = real(low=0, high=1, low_open=True)
#: A count of steps.
_STEPS = integer(low=1, high=1000, note="steps")


class FaultCode(enum.IntEnum):
    """The FMU's ``fault`` output."""

    NONE = 0
    TRACKING = 1
    MOTOR_GAP = 2
    TORQUE = 3
    ECHO_AGE = 4
    STALE_RATE = 5


@dataclass(frozen=True, kw_only=True)
class SupervisorConfig:
    """Thresholds of the supervisor (defaults: docs/pages/explanation/design.md, chosen from measured normal runs).

    enabled: False turns every check off (nothing ever trips).
    tracking_error_m: largest tip error per axis, m. Normal Table II runs (7 settings) and the link
        model with 20 % loss stay below 1.6 mm against the applied plan point.
    motor_gap_rad: largest |measured - applied plan point| motor position, rad.
    motion_share: largest share of a motor's planned motion (over MOTION_WINDOW fresh echoes, at
        least MOTION_FLOOR_RAD of it) that may fail to arrive.
    torque_limit_mnm, torque_steps: |measured torque| above the limit for this many consecutive steps.
    echo_age_steps: most steps the echo may stay unchanged (the robot follows a 10-point plan).
    stale_rate: largest share of the last STALE_WINDOW steps without a new echo, in (0, 1].
    Raises MpcConfigError naming the field (also as its ``field``), the value and the expectation.
    """

    enabled: bool = True
    tracking_error_m: float = checked(0.002, POSITIVE)
    motor_gap_rad: float = checked(1.0, POSITIVE)
    motion_share: float = checked(0.9, _SHARE)
    torque_limit_mnm: float = checked(3.0, POSITIVE)
    torque_steps: int = checked(5, _STEPS)
    echo_age_steps: int = checked(10, _STEPS)
    stale_rate: float = checked(0.5, _SHARE)

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise MpcConfigError(f"supervisor enabled: expected True or False, got {self.enabled!r}", field="enabled")
        check_fields(self)


@dataclass(frozen=True)
class PlanPoint:
    """The plan point an echo names: motor positions (5,) rad, the path parameter it aims at, and
    its planned increment over the plan's previous point (its start for point 0), rad (5,)."""

    theta: np.ndarray
    xi: float
    increment: np.ndarray | None = None


class Supervisor:
    """Latching watchdog of one control loop (module docstring). ``path``: the path P_d(xi) the loop follows."""

    def __init__(self, config: SupervisorConfig, path: TipPath, dt_s: float) -> None:
        self.config = config
        self._path = path
        self._dt = dt_s
        self.reset()

    def reset(self) -> None:
        self.fault = FaultCode.NONE
        self.reason = ""
        self.fault_step: int | None = None
        self._last_echo: tuple[int, int] | None = None
        self._age = 0
        self._torque_run = 0
        self._stale = collections.deque(maxlen=STALE_WINDOW)
        # (theta_meas, planned increment of the applied point) of the last fresh echoes
        self._motion = collections.deque(maxlen=MOTION_WINDOW + 1)

    def restart(self) -> None:
        """The robot's driver restarted (its echo went back to "no plan applied"): the echo and
        motion history of the old session say nothing of the new one. A latched fault stays."""
        self._last_echo = None
        self._age = 0
        self._stale.clear()
        self._motion.clear()

    @property
    def tripped(self) -> bool:
        return self.fault != FaultCode.NONE

    def observe(self, k: int, *, theta_meas: np.ndarray | None, tau_meas: np.ndarray | None,
                echo: tuple[int, int] | None, point: PlanPoint | None, point_known: bool,
                unreachable: bool = False, plan_age: int | None = None) -> FaultCode:
        """Check step ``k`` (a controller step after the first command). Returns the (latched) fault.

        theta_meas: (5,) measured motor positions, None if the measurement is not valid: then
            only the torques are judged, and the echo neither ages nor counts as stale (no sample
            arrived: the controller brakes on it, e.g. while a HIL link reconnects to a restarted
            driver). tau_meas: (6,) measured torques, mN·m, or None (not watched).
        echo: (applied_step, applied_point) of the measurement, None if the caller gives none
            (every step then counts as a fresh echo: a lock-step plant). point: the plan point that
            echo names (or the last command, without an echo); point_known false: the echo names a
            plan the controller does not have (too old, never sent, garbage): a link fault.
        unreachable: the echo names a point no robot can be at (past the stream's end, braking,
            while the measured speed says it is not: a driver's garbage): a link fault.
        plan_age: plans sent after the one the echo names; more than sup_echo_age means the
            plans no longer reach the robot (it follows an old stream).
        Never raises for non-finite inputs: a non-finite measurement is not judged here (the
        controller brakes on it), a non-finite torque counts as over the limit.
        """
        if not self.config.enabled or self.tripped:
            return self.fault
        if theta_meas is None:
            if tau_meas is not None:
                self._judge_torque(k, tau_meas)
            return self.fault
        fresh = echo is None or self._last_echo is None or echo > self._last_echo
        if echo is not None and fresh:
            self._last_echo = echo
        self._age = 0 if fresh else self._age + 1
        self._stale.append(0 if fresh else 1)
        if (self._judge_echo(k, echo, fresh, point_known, unreachable, plan_age)
                or (tau_meas is not None and self._judge_torque(k, tau_meas))):
            return self.fault
        if theta_meas is None or point is None or not np.all(np.isfinite(theta_meas)):
            return self.fault
        if self._judge_motion(k, theta_meas, point, fresh):
            return self.fault
        return self._judge_tracking(k, theta_meas, point)

    def _judge_echo(self, k: int, echo: tuple[int, int] | None, fresh: bool, point_known: bool, unreachable: bool,
                    plan_age: int | None) -> FaultCode:
        """The link: an unknown or unreachable point, an old plan, the echo's age and stale rate."""
        cfg = self.config
        if not point_known:
            return self._trip(k, FaultCode.ECHO_AGE, f"echo names plan step {echo[0]} point {echo[1]}, "
                                                     f"which this controller has not stored")
        if unreachable:
            return self._trip(k, FaultCode.ECHO_AGE, f"echo names plan step {echo[0]} point {echo[1]}, past the "
                                                     f"plan's end, while the measured speed says the robot is not "
                                                     f"braking there")
        # judged on fresh echoes only: a held (stale) echo ages by the steps it is held, which the
        # echo age above judges; a fresh one naming an old plan means the newer plans did not arrive
        if fresh and plan_age is not None and plan_age > cfg.echo_age_steps:
            return self._trip(k, FaultCode.ECHO_AGE, f"the robot has applied none of the {plan_age} plans sent "
                                                     f"after step {echo[0]} > {cfg.echo_age_steps} (sup_echo_age): "
                                                     f"commands do not reach it")
        if self._age > cfg.echo_age_steps:
            return self._trip(k, FaultCode.ECHO_AGE, f"echo age {self._age} steps > {cfg.echo_age_steps} "
                                                     f"(sup_echo_age)")
        if len(self._stale) == STALE_WINDOW:
            rate = sum(self._stale) / STALE_WINDOW
            if rate > cfg.stale_rate:
                return self._trip(k, FaultCode.STALE_RATE, f"stale rate {rate:.2f} > {cfg.stale_rate:g} "
                                                           f"(sup_stale_rate)")
        return FaultCode.NONE

    def _judge_torque(self, k: int, tau_meas: np.ndarray) -> FaultCode:
        """The measured torques: over the limit (or not finite) for torque_steps steps in a row."""
        cfg = self.config
        tau = np.asarray(tau_meas, dtype=float)
        worst = float(np.max(np.abs(tau))) if tau.size else 0.0
        over = not math.isfinite(worst) or worst > cfg.torque_limit_mnm
        self._torque_run = self._torque_run + 1 if over else 0
        if self._torque_run >= cfg.torque_steps:
            return self._trip(k, FaultCode.TORQUE, f"torque {worst:.3g} mN.m > {cfg.torque_limit_mnm:g} mN.m "
                                                   f"(sup_torque_limit) for {self._torque_run} steps")
        return FaultCode.NONE

    def _judge_motion(self, k: int, theta_meas: np.ndarray, point: PlanPoint, fresh: bool) -> FaultCode:
        """The motors: the gap to the plan point, and the share of the planned motion that did not
        arrive over the last MOTION_WINDOW fresh echoes."""
        cfg = self.config
        signed = theta_meas - point.theta
        gap = float(np.max(np.abs(signed)))
        if gap > cfg.motor_gap_rad:
            return self._trip(k, FaultCode.MOTOR_GAP, f"motor gap {gap:.3g} rad > {cfg.motor_gap_rad:g} rad "
                                                      f"(sup_motor_gap)")
        if fresh and point.increment is not None:
            self._motion.append((theta_meas.copy(), point.increment))
            if len(self._motion) == MOTION_WINDOW + 1:
                # planned: the increments of the applied points after the window's first sample;
                # delivered: how far the motor really went meanwhile, along the planned direction.
                planned = sum(inc for _, inc in list(self._motion)[1:])
                moved = self._motion[-1][0] - self._motion[0][0]
                size = np.abs(planned)
                judged = size >= MOTION_FLOOR_RAD
                share = np.where(judged, (planned - moved) * np.sign(planned) / np.maximum(size, MOTION_FLOOR_RAD),
                                 0.0)
                m = int(np.argmax(share))
                if share[m] > cfg.motion_share:
                    return self._trip(k, FaultCode.MOTOR_GAP,
                                      f"motor {MOTOR_NAMES[m]}: {share[m]:.3f} of its planned motion "
                                      f"({size[m]:.3g} rad) did not arrive > {cfg.motion_share:g} "
                                      f"(sup_motion_share)")
        return FaultCode.NONE

    def _judge_tracking(self, k: int, theta_meas: np.ndarray, point: PlanPoint) -> FaultCode:
        """The tool tip against the path point the plan point aims at. Returns the (latched) fault."""
        cfg = self.config
        tip = np.asarray(K.tip_position_np(theta_meas))
        ref = self._path.point(point.xi)
        err = float(np.max(np.abs(tip - ref)))
        if not err <= cfg.tracking_error_m:  # NaN from a far-off state counts as a breach too
            return self._trip(k, FaultCode.TRACKING, f"tracking error {1e3 * err:.3g} mm > "
                                                     f"{1e3 * cfg.tracking_error_m:g} mm (sup_tracking_error)")
        return self.fault

    def _trip(self, k: int, code: FaultCode, what: str) -> FaultCode:
        self.fault, self.fault_step = code, k
        self.reason = f"{what} at t = {k * self._dt:.2f} s"
        return code
