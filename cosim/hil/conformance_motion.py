"""The conformance checker's test motion (:mod:`cosim.hil.conformance`): small constant-acceleration
swings around where the robot stands, built and checked against the checker's safety bounds
before anything is sent, and the plans cut from them."""

from __future__ import annotations

import math
from typing import Sequence

from cosim.hil.errors import HilError
from cosim.hil.protocol import Point, brake_step
from plant_models.contract import PLAN_POINTS
from plant_models.params import MOTOR_NAMES

__all__ = ["BRAKE_DECEL_RAD_S2", "MAX_EXCURSION_RAD", "MAX_SPEED_RAD_S", "PLAN_ACCEL_RAD_S2", "PLAN_STEP_S",
           "ConformanceError", "Motion", "plan_points", "rest_of", "rest_plan", "swing", "toward"]

#: No plan moves a motor further than this from where the robot stood at the start, rad.
MAX_EXCURSION_RAD = 0.05
#: No plan is faster than this, rad/s.
MAX_SPEED_RAD_S = 1.0
#: The plans' largest acceleration, rad/s².
PLAN_ACCEL_RAD_S2 = 4.0
#: The plans' braking deceleration (COMMAND brake_decel), rad/s².
BRAKE_DECEL_RAD_S2 = 10.0
#: The plan clock's period, s (HELLO step_s).
PLAN_STEP_S = 0.01

_SWING_PERIOD_STEPS = 40   # one swing of the test motion: 0.4 s
_N = len(MOTOR_NAMES)


class ConformanceError(HilError):
    """The checker itself cannot run (its socket, or a plan that would leave the safe bounds)."""


Motion = list[tuple[tuple[float, ...], tuple[float, ...]]]


def swing(theta_start_rad: Sequence[float], direction: Sequence[float], steps: int, *,
          origin_rad: Sequence[float] | None = None) -> Motion:
    """A gentle test motion: (theta (5, rad), theta_dot (5, rad/s)) at the end of plan steps 0..steps.

    Starts at rest at ``theta_start_rad`` and swings by constant-acceleration segments
    (a_k = ±PLAN_ACCEL_RAD_S2·cos(2π(k + ½)/40): a swing that does not drift; the sign per motor
    from ``direction``), exactly as the controller's plans are built:
    θ_{k+1} = θ_k + v_k·T + ½a_k·T², v_{k+1} = v_k + a_k·T.

    Raises ConformanceError if a point, or braking to rest from one, would leave
    ±MAX_EXCURSION_RAD around ``origin_rad`` (default the start) or exceed MAX_SPEED_RAD_S.
    """
    origin = tuple(theta_start_rad if origin_rad is None else origin_rad)
    theta, v = list(map(float, theta_start_rad)), [0.0] * _N
    out: Motion = [(tuple(theta), tuple(v))]
    for k in range(steps):
        a = [PLAN_ACCEL_RAD_S2 * math.cos(2 * math.pi * (k + 0.5) / _SWING_PERIOD_STEPS) * (1.0 if d >= 0 else -1.0)
             for d in direction]
        theta = [th + vi * PLAN_STEP_S + 0.5 * ai * PLAN_STEP_S ** 2 for th, vi, ai in zip(theta, v, a)]
        v = [vi + ai * PLAN_STEP_S for vi, ai in zip(v, a)]
        out.append((tuple(theta), tuple(v)))
    for th, vel in out:
        rest = rest_of(th, vel)
        for m in range(_N):
            excursion = max(abs(th[m] - origin[m]), abs(rest[m] - origin[m]))
            if abs(vel[m]) > MAX_SPEED_RAD_S or excursion > MAX_EXCURSION_RAD:
                raise ConformanceError(f"test motion: motor {MOTOR_NAMES[m]} would reach {th[m]:.4f} rad "
                                       f"(rest {rest[m]:.4f}), {vel[m]:.3f} rad/s; expected within "
                                       f"±{MAX_EXCURSION_RAD} rad of {origin[m]:.4f} and {MAX_SPEED_RAD_S} rad/s")
    return out


def rest_of(theta: Sequence[float], v: Sequence[float]) -> tuple[float, ...]:
    """Where the braking law brings (theta, v) to rest at BRAKE_DECEL_RAD_S2."""
    th, vel = tuple(theta), tuple(v)
    for _ in range(10_000):
        if not any(vel):
            break
        th, vel = brake_step(th, vel, BRAKE_DECEL_RAD_S2, PLAN_STEP_S)
    return th


def toward(origin: Sequence[float], here: Sequence[float]) -> tuple[float, ...]:
    """Per motor +1 or -1: the swing direction that keeps the motion nearest the start."""
    return tuple(1.0 if o >= h else -1.0 for o, h in zip(origin, here))


def rest_plan(theta: Sequence[float]) -> tuple[Point, ...]:
    return tuple(Point(theta_rad=tuple(theta), theta_dot_rad_s=(0.0,) * _N) for _ in range(PLAN_POINTS))


def plan_points(motion: Motion, r: int) -> tuple[Point, ...]:
    """Points r .. r+16 of ``motion`` (the end of the motion repeated: it is at the last point)."""
    pts = [motion[min(r + j, len(motion) - 1)] for j in range(PLAN_POINTS)]
    return tuple(Point(theta_rad=th, theta_dot_rad_s=v) for th, v in pts)
