"""One session of the emulated robot (:class:`Session`) and the law that chooses each tick's
servo target from the commands received (:func:`advance`): a newer plan, the next point of the
current one, braking past its end (:func:`cosim.hil.protocol.brake_step`), or hold."""

from __future__ import annotations

import collections
from dataclasses import dataclass

from cosim.hil.emulated_plant import PlantReading
from cosim.hil.protocol import Command, brake_step

__all__ = ["Session", "advance"]


@dataclass
class Session:
    """One session of the robot with an adapter: its keys, the plan it follows and its echo."""

    session: int
    peer: tuple[str, int]
    nonce_a: bytes
    nonce_r: bytes
    key: bytes
    opened_ns: int
    reading: PlantReading
    target_rad: tuple[float, ...]
    target_vel: tuple[float, ...]
    tick: int = 0
    newest_rx_seq: int = 0         # newest COMMAND/BYE seq received (duplicates and older ones are dropped)
    newest_step: int = -1          # cmd_step of the newest command received (HOLD included)
    cmd_seq: int = 0               # seq and stamp of the newest command applied (the echo)
    cmd_stamp_ns: int = 0
    pending: Command | None = None
    pending_hold: bool = False
    pending_seq: int = 0
    pending_stamp_ns: int = 0
    pending_foreign: bool = False
    plan: Command | None = None    # the plan being followed; None: hold
    point: int = 0                 # the index applied at the last tick (>= n_points: braking)
    applied_step: int = -1
    last_cmd_ns: int = 0
    out_seq: int = 0
    open: bool = True


def advance(s: Session, counters: collections.Counter[str], step_s: float) -> None:
    """Choose this tick's target in ``s``: a newer plan's point for this tick, the next point, braking,
    or hold; count what was done in ``counters`` (``step_s``: the tick, s, for braking).

    A newer plan is entered at the point of its own that belongs to this tick on the plan
    clock: the tick after the point last applied (applied_step + point + 1), counted from the
    new plan's cmd_step. Normally that is point 0; a plan that arrives after the robot has run
    ahead along the old one (a late datagram, a stalled master) is entered further on, so the
    robot never steps back along the path."""
    zeros = (0.0,) * len(s.target_rad)
    if s.pending is not None:
        command, hold = s.pending, s.pending_hold
        s.cmd_seq, s.cmd_stamp_ns = s.pending_seq, s.pending_stamp_ns
        s.pending = None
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
