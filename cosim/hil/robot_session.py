"""The emulated robot's plan following: what it follows (:class:`PlanState`), one session with an
adapter (:class:`Session`, version 2), the law that chooses each plan step's target from the
commands received (:func:`advance`, and :func:`decide_step` with version 3's braking from the
measured state), and version 3's interpolator between plan points (:func:`segment_accel`,
:func:`move_reference`).

The plan-step decision: a newer plan, the next point of the current one, braking past its end
(:func:`cosim.hil.protocol.brake_step`), or hold. In version 2 it is taken every 10 ms tick and
its target goes to the servo as it is. In version 3 it gives the *step target* for the next
plan-clock boundary; a driver ticking faster than the plan clock moves a double-integrator
reference toward it (``docs/hil-protocol.md``, "Driver tick"):

    a = clip(2·(θ* − θr − vr·T)/T², −a_max, a_max)      at the start of a segment of T = 10 ms
    θr ← θr + vr·τ + ½·a·τ²,  vr ← vr + a·τ               for each piece τ of a tick in it

For a plan of constant-acceleration segments (the controller's) this reproduces the plan's
motion exactly between its points; for an inconsistent one the clamp keeps the reference's
acceleration within a_max.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Sequence

from cosim.hil.emulated_plant import PlantReading
from cosim.hil.protocol import Command, brake_step

__all__ = ["PlanState", "Session", "advance", "decide_step", "move_reference", "segment_accel", "snap_to_target"]

Vector = tuple[float, ...]


@dataclass(kw_only=True)
class PlanState:
    """What the robot follows: its target, the plan and the command waiting for the next decision."""

    target_rad: Vector
    target_vel: Vector
    cmd_seq: int = 0               # seq and stamp of the newest command applied (the echo)
    cmd_stamp_ns: int = 0
    pending: Command | None = None
    pending_hold: bool = False
    pending_seq: int = 0
    pending_stamp_ns: int = 0
    pending_foreign: bool = False
    plan: Command | None = None    # the plan being followed; None: hold (or brake freely, below)
    point: int = 0                 # the index applied at the last decision (>= n_points: braking)
    applied_step: int = -1
    #: Version 3, no plan and no HOLD (a new or restarted driver): brake from the target (first the
    #: measured state) to rest with the driver's own deceleration, then hold.
    braking_free: bool = False


@dataclass(kw_only=True)
class Session(PlanState):
    """One version-2 session of the robot with an adapter: its keys, the plan it follows and its echo."""

    session: int
    peer: tuple[str, int]
    nonce_a: bytes
    nonce_r: bytes
    key: bytes
    opened_ns: int
    reading: PlantReading
    tick: int = 0
    newest_rx_seq: int = 0         # newest COMMAND/BYE seq received (duplicates and older ones are dropped)
    newest_step: int = -1          # cmd_step of the newest command received (HOLD included)
    last_cmd_ns: int = 0
    out_seq: int = 0
    open: bool = True


def advance(s: PlanState, counters: collections.Counter[str], step_s: float) -> None:
    """Choose this step's target in ``s``: a newer plan's point for this step, the next point, braking,
    or hold; count what was done in ``counters`` (``step_s``: the plan step, s, for braking).

    A newer plan is entered at the point of its own that belongs to this step on the plan
    clock: the step after the point last applied (applied_step + point + 1), counted from the
    new plan's cmd_step. Normally that is point 0; a plan that arrives after the robot has run
    ahead along the old one (a late datagram, a stalled master) is entered further on, so the
    robot never steps back along the path."""
    zeros = (0.0,) * len(s.target_rad)
    if s.pending is not None:
        command, hold = s.pending, s.pending_hold
        s.cmd_seq, s.cmd_stamp_ns = s.pending_seq, s.pending_stamp_ns
        s.pending = None
        s.braking_free = False
        if hold:  # hold the last target, forget the plan; the echo keeps the point last applied
            s.plan, s.target_vel = None, zeros
            return
        following = s.plan is not None
        entry = max(0, s.applied_step + s.point + 1 - command.cmd_step) if following else 0
        s.plan, s.point, s.applied_step = command, entry, command.cmd_step
        if entry < len(command.points):
            p = command.points[entry]
            s.target_rad, s.target_vel = p.theta_rad, p.theta_dot_rad_s
        else:  # the whole plan lies behind the robot's clock: brake on from where it is
            s.target_rad, s.target_vel = brake_step(s.target_rad, s.target_vel, command.brake_decel,
                                                    step_s)
            counters["braking_ticks"] += 1
        if entry:
            counters["plans_entered_late"] += 1
        counters["commands_applied"] += 1
        if s.pending_foreign:
            counters["foreign_applied"] += 1
        return
    counters["missed_commands"] += 1
    if s.plan is None:  # before the first command, or after HOLD: hold
        s.target_vel = zeros
        return
    s.point += 1
    if s.point < len(s.plan.points):
        p = s.plan.points[s.point]
        s.target_rad, s.target_vel = p.theta_rad, p.theta_dot_rad_s
        counters["plan_points_followed"] += 1
    else:
        s.target_rad, s.target_vel = brake_step(s.target_rad, s.target_vel, s.plan.brake_decel,
                                                step_s)
        counters["braking_ticks"] += 1


def decide_step(s: PlanState, counters: collections.Counter[str], step_s: float,
                own_brake_decel: float) -> None:
    """Version 3's plan-step decision: :func:`advance`, except that a driver with no plan that was
    not told to HOLD (``s.braking_free``) brakes its target to rest with ``own_brake_decel``
    (rad/s²) instead of holding it."""
    if s.pending is None and s.plan is None and s.braking_free:
        counters["missed_commands"] += 1
        if any(v != 0.0 for v in s.target_vel):
            counters["braking_ticks"] += 1
        s.target_rad, s.target_vel = brake_step(s.target_rad, s.target_vel, own_brake_decel, step_s)
        return
    advance(s, counters, step_s)


def segment_accel(theta_r: Sequence[float], v_r: Sequence[float], theta_target: Sequence[float],
                  segment_s: float, a_max: float) -> tuple[Vector, bool]:
    """The reference's acceleration (rad/s², per motor) for a segment of ``segment_s`` from
    (``theta_r``, ``v_r``) toward ``theta_target``: the one that reaches it at the segment's end,
    clipped to ±``a_max``; and whether any motor was clipped."""
    inv = 2.0 / (segment_s * segment_s)
    out, clamped = [], False
    for th, v, target in zip(theta_r, v_r, theta_target):
        a = (target - th - v * segment_s) * inv
        if a > a_max:
            a, clamped = a_max, True
        elif a < -a_max:
            a, clamped = -a_max, True
        out.append(a)
    return tuple(out), clamped


def move_reference(theta_r: Sequence[float], v_r: Sequence[float], accel: Sequence[float],
                   tau_s: float) -> tuple[Vector, Vector]:
    """The reference after ``tau_s`` of constant acceleration ``accel``: (θ + v·τ + ½·a·τ², v + a·τ)."""
    half = 0.5 * tau_s * tau_s
    theta = tuple(th + v * tau_s + a * half for th, v, a in zip(theta_r, v_r, accel))
    vel = tuple(v + a * tau_s for v, a in zip(v_r, accel))
    return theta, vel


#: How close the reference must be to a step target to be set onto it (rounding only, rad and rad/s).
SNAP_THETA_RAD = 1e-9
SNAP_VEL_RAD_S = 1e-6


def snap_to_target(theta_r: Sequence[float], v_r: Sequence[float], theta_target: Sequence[float],
                   v_target: Sequence[float]) -> tuple[Vector, Vector]:
    """The reference at a segment's end, set exactly onto the step target (θ*, v*) when it is
    within rounding of it (:data:`SNAP_THETA_RAD`, :data:`SNAP_VEL_RAD_S`), per motor; else as it is.

    The law reaches θ* exactly only up to rounding; without this a reference brought to rest
    would keep a residual velocity that the next segments flip in sign for ever."""
    theta, vel = [], []
    for th, v, th_t, v_t in zip(theta_r, v_r, theta_target, v_target):
        if abs(th - th_t) <= SNAP_THETA_RAD and abs(v - v_t) <= SNAP_VEL_RAD_S:
            th, v = th_t, v_t
        theta.append(th)
        vel.append(v)
    return tuple(theta), tuple(vel)
