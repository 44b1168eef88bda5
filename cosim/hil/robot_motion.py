"""The version-3 emulated robot's motion on its own tick (:class:`RobotMotion`): the plan it follows,
the plan clock, the interpolated reference sent to the plant, missed ticks and the stalled motor.
It knows no sessions: :class:`cosim.hil.robot_driver.DriverV3` feeds it commands and sends the
STATEs of the samples it returns.

- Ticks of ``tick_ns`` on a grid from the plant's start; the plan clock's boundaries every 10 ms
  from the same instant. The decision for the segment that ends at boundary n+1 is taken at the
  first tick whose end is past boundary n (:func:`cosim.hil.robot_session.decide_step`), and the
  reference's accelerations toward its step target (:func:`cosim.hil.robot_session.segment_accels`);
  a tick that crosses a boundary is split at it (and at the segment's midpoint).
- A sample (:class:`Sample`) per plan step, at the first tick ending at or after each boundary,
  after that tick's motion, echoing the decision of the segment just ended.
- Ticks the process ran late for are run at once, in order, up to one plan step's worth (the
  robot is simulated: its lateness is the host's, not the robot's); further behind, the rest are
  skipped as a real driver skips them: the servo holds its last setpoint through them (the plant
  is stepped with it, for at most one plan step's worth of ticks: further behind, the plant's time
  falls behind the wall clock rather than the process falling further behind with a burst of plant
  steps), the boundaries that passed are decided at once, and the clamp bounds the reference's
  acceleration.
"""

from __future__ import annotations

import collections
import logging
from dataclasses import dataclass
from typing import Callable

from cosim.hil.emulated_plant import EmulatedPlant, PlantReading
from cosim.hil.errors import PlantError
from cosim.hil.protocol import Command, brake_step
from cosim.hil.robot_session import PlanState, decide_step, move_in_segment, segment_accels, snap_to_target

log = logging.getLogger("cosim.hil.emulator")

__all__ = ["Echo", "RobotMotion", "Sample"]

PLAN_STEP_S = 0.01
PLAN_STEP_NS = 10_000_000
_ECHOES_KEPT = 64  # decisions remembered for the sample of their segment's end

Vector = tuple[float, ...]


@dataclass(frozen=True)
class Echo:
    """What a decision applied (a STATE echoes it): the plan step and point, the command's seq and stamp."""

    applied_step: int
    applied_point: int
    cmd_seq: int
    cmd_stamp_ns: int


@dataclass(frozen=True)
class Sample:
    """The robot measured at the first tick ending at or after plan-clock boundary ``boundary``."""

    boundary: int
    lag_ns: int
    echo: Echo


class RobotMotion:
    """The robot's plan following and ticking (see the module docstring).

    ``stall(boundary, applied_step, theta)`` is told when the stalled motor freezes (the boundary
    of the first sample measured so). ``missed_commands``, ``interp_clamps`` and ``missed_ticks``
    count since the plant's start (a session reports its part of them).
    """

    def __init__(self, plant: EmulatedPlant, counters: collections.Counter[str], *, tick_ns: int,
                 own_brake_decel: float, stall_index: int | None = None, stall_at_s: float | None = None,
                 stall: Callable[[int, int, float], None] | None = None) -> None:
        self.plant, self.counters, self.tick_ns = plant, counters, tick_ns
        self.own_brake_decel = own_brake_decel
        self._stall_index, self._stall_at_s, self._on_stall = stall_index, stall_at_s, stall
        self.drive: PlanState | None = None   # None until the plant starts, and after it failed
        self.reading: PlantReading | None = None
        self.missed_commands = self.interp_clamps = self.missed_ticks = 0

    # --- (re)starts ----------------------------------------------------------------------------

    def restart(self, reading: PlantReading, now_ns: int) -> None:
        """The plant has just (re)started at rest: a fresh drive, tick grid and plan clock from ``now_ns``."""
        theta, vel = tuple(reading.theta_rad), tuple(reading.theta_dot_rad_s)
        self.drive = PlanState(target_rad=theta, target_vel=vel, braking_free=True)
        self.reading = reading
        self.theta_r, self.v_r = theta, vel
        zeros = (0.0,) * len(theta)
        self._seg_accels: tuple[Vector, Vector] = (zeros, zeros)
        self._seg_start_ns = now_ns
        self._servo: tuple[Vector, Vector] = (theta, zeros)
        self.next_tick_end_ns = now_ns + self.tick_ns
        self.start_ns = now_ns
        self._next_decide, self.next_sample = 0, 1
        self._echoes: dict[int, Echo] = {}
        self._stall_theta: float | None = None
        self.missed_commands = self.interp_clamps = self.missed_ticks = 0

    def forget_plan(self) -> None:
        """A new driver process: no plan, braking from the measured state with the own deceleration."""
        if self.drive is None or self.reading is None:
            return
        theta, vel = tuple(self.reading.theta_rad), tuple(self.reading.theta_dot_rad_s)
        self.drive = PlanState(target_rad=theta, target_vel=vel, braking_free=True)
        self._echoes.clear()
        self.theta_r, self.v_r = theta, vel
        target, v_target = brake_step(theta, vel, self.own_brake_decel, PLAN_STEP_S)
        first, second, _ = segment_accels(theta, vel, target, v_target, PLAN_STEP_S, self.own_brake_decel)
        self._seg_accels = (first, second)
        self._seg_start_ns = self.next_tick_end_ns - self.tick_ns  # from the next tick on

    def receive(self, command: Command, *, hold: bool, seq: int, stamp_ns: int, foreign: bool) -> None:
        """A command for the next decision (the newest received wins)."""
        d = self.drive
        assert d is not None
        d.pending, d.pending_hold = command, hold
        d.pending_seq, d.pending_stamp_ns, d.pending_foreign = seq, stamp_ns, foreign

    def current_echo(self) -> Echo:
        d = self.drive
        assert d is not None
        return Echo(d.applied_step, d.point, d.cmd_seq, d.cmd_stamp_ns)

    # --- ticks ---------------------------------------------------------------------------------

    def _boundary_ns(self, n: int) -> int:
        return self.start_ns + n * PLAN_STEP_NS

    def _move(self, t_from: int, t_to: int) -> None:
        """The reference moved from ``t_from`` to ``t_to`` (ns) within its current segment."""
        if t_to > t_from:
            self.theta_r, self.v_r = move_in_segment(self.theta_r, self.v_r, self._seg_accels,
                                                     (t_from - self._seg_start_ns) / 1e9, (t_to - t_from) / 1e9,
                                                     PLAN_STEP_S)

    def tick_if_due(self, now_ns: int, on_sample: Callable[[Sample], None] | None = None,
                    before_tick: Callable[[int], None] | None = None) -> tuple[int, Sample | None] | None:
        """Run the ticks due by ``now_ns``: their end (ns) and the newest sample, if one reached a
        boundary; None when no tick was due (or the plant failed). ``before_tick(end_ns)`` is
        called before each tick: what arrived by that tick's end is delivered then, so a tick run
        late decides its boundary only with the commands that had arrived by its time, not with
        those read when the process woke (one such plan, entered a step early, made the roll motor
        swing at 104-108 rad/s2 in a loaded 1 ms soak). ``on_sample`` is called with each tick's
        sample right after that tick, while :attr:`reading` is still its own: of ticks run late,
        every boundary's STATE is sent, in order (one STATE per plan step).

        Ticks this process was late for, up to one plan step's worth (and one late tick at least), are
        run now, in order (counted
        ``late_ticks``): the robot here is simulated, and its drive and plant run on while the process
        that computes them is late, so its lateness must not reach the motion (holding the setpoint
        for a late tick made the servo stop and catch up: a measured 114 rad/s2 against a bound of
        100 in a clean soak). Further behind, the rest are skipped (``missed_ticks``) as a real
        driver skips them."""
        if self.drive is None or now_ns < self.next_tick_end_ns:
            return None
        due = (now_ns - self.next_tick_end_ns) // self.tick_ns + 1
        catch_up = max(2, PLAN_STEP_NS // self.tick_ns)  # at a 10 ms tick: one late tick is caught up
        if due > catch_up and not self._skip_ticks(due - catch_up):
            return None
        if min(due, catch_up) > 1:
            self.counters["late_ticks"] += min(due, catch_up) - 1
        newest = None
        for _ in range(min(due, catch_up)):
            end = self.next_tick_end_ns
            if before_tick is not None:
                before_tick(end)
            self.next_tick_end_ns += self.tick_ns
            done = self._tick(end - self.tick_ns, end)
            if done is None:
                return None
            if on_sample is not None and done[1] is not None:
                on_sample(done[1])
            if newest is None or done[1] is not None:
                newest = done
        return newest

    def _skip_ticks(self, n: int) -> bool:
        """``n`` ticks the driver missed: not run; the robot's servo holds its last setpoint meanwhile."""
        self.counters["missed_ticks"] += n
        self.missed_ticks += n
        held = min(n, max(1, PLAN_STEP_NS // self.tick_ns))
        if held < n:
            self.counters["tick_overruns"] += 1  # the plant's time falls behind by n - held ticks
        theta, _ = self._servo
        zeros = (0.0,) * len(theta)
        self.next_tick_end_ns += n * self.tick_ns
        return all(self._step_plant(theta, zeros) for _ in range(held))

    def _step_plant(self, theta: Vector, vel: Vector) -> bool:
        try:
            self.reading = self.plant.step(theta, vel)
        except PlantError as exc:  # the robot stops: no more ticks; the adapter's watchdog trips
            self.counters["plant_errors"] += 1
            log.error("plant failed, the robot stops: %s", exc)
            self.drive = None
            return False
        return True

    def _tick(self, start: int, end: int) -> tuple[int, Sample | None] | None:
        """One tick [start, end] ns: decide every boundary before its end, move the reference, step the
        plant; the sample of the newest boundary it reached."""
        t = start
        while self._boundary_ns(self._next_decide) < end:
            boundary = self._boundary_ns(self._next_decide)
            split = max(boundary, t)
            self._move(t, split)
            t = split
            self._decide(self._next_decide, on_time=boundary >= start)
            self._seg_start_ns = t
            self._next_decide += 1
        self._move(t, end)
        theta, vel = self._servo_target(end)
        if not self._step_plant(theta, vel):
            return None
        self._servo = (theta, vel)
        self.counters["ticks"] += 1
        if end < self._boundary_ns(self.next_sample):
            return end, None
        n = (end - self.start_ns) // PLAN_STEP_NS
        self.next_sample = n + 1
        return end, Sample(n, end - self._boundary_ns(n), self._echoes.get(n - 1, self.current_echo()))

    def _decide(self, n: int, *, on_time: bool) -> None:
        """The decision at boundary ``n``: the step target for boundary n + 1 and the reference's
        acceleration toward it. ``on_time``: the reference has been moved to the boundary (not a
        decision caught up after missed ticks)."""
        d = self.drive
        assert d is not None
        if on_time:
            # the reference has just reached the previous step target: remove the rounding residue
            # (without it a held reference would keep a velocity of ~1e-12 rad/s for ever)
            self.theta_r, self.v_r = snap_to_target(self.theta_r, self.v_r, d.target_rad, d.target_vel)
        if d.pending is None:
            self.missed_commands += 1
        decide_step(d, self.counters, PLAN_STEP_S, self.own_brake_decel)
        a_max = (d.plan.brake_decel if d.plan is not None
                 else d.free_decel if d.free_decel is not None else self.own_brake_decel)
        first, second, clamped = segment_accels(self.theta_r, self.v_r, d.target_rad, d.target_vel, PLAN_STEP_S,
                                                a_max)
        self._seg_accels = (first, second)
        if clamped:
            self.counters["interp_clamps"] += 1
            self.interp_clamps += 1
        self._echoes[n] = self.current_echo()
        self._echoes.pop(n - _ECHOES_KEPT, None)

    def _servo_target(self, end: int) -> tuple[Vector, Vector]:
        """The reference sent to the plant, with a stalled motor frozen where it is."""
        theta, vel = self.theta_r, self.v_r
        i, at = self._stall_index, self._stall_at_s
        if i is None or at is None:
            return theta, vel
        if self._stall_theta is None:
            if end - self.start_ns < at * 1e9 - 1e-3:
                return theta, vel
            assert self.reading is not None
            self._stall_theta = self.reading.theta_rad[i]
            # the first sample measured with the motor frozen: this tick's, or the next one's
            first = max(self.next_sample, (end - self.start_ns) // PLAN_STEP_NS)
            if self._on_stall is not None:
                self._on_stall(first, self._echoes.get(first - 1, self.current_echo()).applied_step,
                               self._stall_theta)
        return theta[:i] + (self._stall_theta,) + theta[i + 1:], vel[:i] + (0.0,) + vel[i + 1:]
