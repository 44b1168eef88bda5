"""The emulated robot's plan following: what it follows (:class:`PlanState`), one session with an
adapter (:class:`Session`, version 2), the law that chooses each plan step's target from the
commands received (:func:`advance`, and :func:`decide_step` with version 3's braking from the
measured state), and version 3's interpolator between plan points (:func:`segment_accels`,
:func:`move_in_segment`).

The plan-step decision: a newer plan, the next point of the current one, braking past its end
(:func:`cosim.hil.protocol.brake_step`), or hold. In version 2 it is taken every 10 ms tick and
its target goes to the servo as it is. In version 3 it gives the *step target* (θ*, v*) for the
next plan-clock boundary; a driver ticking faster than the plan clock moves a double-integrator
reference (θr, vr) toward it, per motor, over the segment of T = 10 ms (h = T/2):

- a constant acceleration in each half of the segment, the pair that reaches θ* *and* v* at its
  end, when both are within ±a_max:
  S = (v* − vr)/h,  P = 2·(θ* − θr − vr·T)/h²,  a1 = (P − S)/2,  a2 = (3S − P)/2;
- else (a clamp, counted) one acceleration for the whole segment, the one that minimises
  (θ_end − θ*)² + (T·(v_end − v*))², clipped to ±a_max:
  a = clip(−(e_θ + 2·T·e_v)/(2.5·T²), −a_max, a_max),  e_θ = θr + vr·T − θ*,  e_v = vr − v*;
- each piece τ of a tick: θr ← θr + vr·τ + ½·a·τ²,  vr ← vr + a·τ.

For a plan of constant-acceleration segments (the controller's: θ_{k+1} = θ_k + v_k·T + ½a_k·T²,
v_{k+1} = v_k + a_k·T) both give a = a_k: the plan's motion is reproduced exactly between its
points. A reference a little off the plan (a new plan from a measured state) is back on it at the
next point; one further off (behind after missed ticks, a jump) converges to it with bounded
acceleration. The acceleration that reaches θ* only, a = 2·(θ* − θr − vr·T)/T² (the law of the
design note), would carry a velocity error on, its sign flipped, from segment to segment for ever,
and clipped it falls into a lasting oscillation about a target at rest.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Sequence

from cosim.hil.emulated_plant import PlantReading
from cosim.hil.protocol import Command, brake_step

__all__ = ["PlanState", "Session", "advance", "decide_step", "move_in_segment", "move_reference", "segment_accels",
           "snap_to_target"]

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
    #: Version 3, no plan (a new or restarted driver, or after HOLD): brake from the target (for a
    #: new driver first the measured state) to rest, then hold; at ``free_decel`` (rad/s²: the
    #: last plan's brake_decel after a HOLD), or, when None, the driver's own deceleration.
    braking_free: bool = False
    free_decel: float | None = None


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
    """Version 3's plan-step decision: :func:`advance`, except that a driver with no plan
    (``s.braking_free``: new, restarted, or told to HOLD) brakes its target to rest instead of
    holding it where it is with zero velocity, which is a dead stop for a robot still moving (a
    HOLD can reach one: a controller that lost its measurement, a restarted driver still braking).
    After a HOLD it brakes with the last plan's brake_decel, else with ``own_brake_decel`` (rad/s²)."""
    if s.pending is not None and s.pending_hold:
        s.cmd_seq, s.cmd_stamp_ns = s.pending_seq, s.pending_stamp_ns
        s.pending = None
        s.free_decel = s.plan.brake_decel if s.plan is not None else s.free_decel
        s.plan, s.braking_free = None, True  # the echo keeps the point last applied
        counters["holds"] += 1
    elif s.pending is None and s.plan is None and s.braking_free:
        counters["missed_commands"] += 1
    else:
        advance(s, counters, step_s)
        return
    if any(v != 0.0 for v in s.target_vel):
        counters["braking_ticks"] += 1
    decel = own_brake_decel if s.free_decel is None else s.free_decel
    s.target_rad, s.target_vel = brake_step(s.target_rad, s.target_vel, decel, step_s)


#: Relative excess over a_max below which a clipped acceleration is rounding, not a clamp.
_CLAMP_REL_TOL = 1e-6


def segment_accels(theta_r: Sequence[float], v_r: Sequence[float], theta_target: Sequence[float],
                   v_target: Sequence[float], segment_s: float, a_max: float) -> tuple[Vector, Vector, bool]:
    """The reference's accelerations (rad/s², per motor) in the first and second half of a segment of
    ``segment_s`` from (``theta_r``, ``v_r``): the pair that reaches (``theta_target``,
    ``v_target``) at its end when both are within ±``a_max``, else (a clamp) the least-squares
    single acceleration (module docstring), clipped to ±``a_max``, for both halves; and whether
    any motor was clamped."""
    h = 0.5 * segment_s
    counted = a_max * (1.0 + _CLAMP_REL_TOL)  # a plan at exactly a_max is no clamp, whatever the rounding
    first, second, clamped = [], [], False
    for th, v, target, v_t in zip(theta_r, v_r, theta_target, v_target):
        s_term = (v_t - v) / h
        p_term = 2.0 * (target - th - v * segment_s) / (h * h)
        a1, a2 = (p_term - s_term) / 2.0, (3.0 * s_term - p_term) / 2.0
        if abs(a1) > counted or abs(a2) > counted:  # beyond a_max: the least-squares single acceleration
            clamped = True
            e_theta, e_v = th + v * segment_s - target, v - v_t
            a1 = a2 = -(e_theta + 2.0 * segment_s * e_v) / (2.5 * segment_s * segment_s)
        first.append(min(max(a1, -a_max), a_max))
        second.append(min(max(a2, -a_max), a_max))
    return tuple(first), tuple(second), clamped


def move_in_segment(theta_r: Sequence[float], v_r: Sequence[float], accels: tuple[Vector, Vector],
                    elapsed_s: float, tau_s: float, segment_s: float) -> tuple[Vector, Vector]:
    """The reference moved on by ``tau_s`` from ``elapsed_s`` into its segment of ``segment_s``, with
    the first half's acceleration before the midpoint and the second half's after it."""
    theta, vel = tuple(theta_r), tuple(v_r)
    mid = 0.5 * segment_s
    if elapsed_s < mid:
        first = min(tau_s, mid - elapsed_s)
        theta, vel = move_reference(theta, vel, accels[0], first)
        tau_s -= first
    if tau_s > 0.0:
        theta, vel = move_reference(theta, vel, accels[1], tau_s)
    return theta, vel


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
