"""The command shield: every command that leaves the controller is inside the hard bounds and viable.

Viable means the motor can still stop inside its position bounds with its acceleration bounds. A
10-step horizon (0.1 s) cannot see the braking distance by itself (at 10 rad/s and 10 rad/s² it is
5 rad), so the MPC constrains every planned state, and this module every command, to the set

    V = { theta_min <= theta <= theta_max,  v_min <= theta_dot <= v_max,
          theta + c_up  * theta_dot <= theta_max,
          theta + c_low * theta_dot >= theta_min }          (per motor)

with c_up = f·v_max/|a_min|, c_low = f·|v_min|/a_max, f >= 1, and both c >= dt/2.

Why V is sufficient (a state in V can stop inside the bounds): for 0 <= v <= v_max the
continuous braking distance at |a_min| is v²/(2|a_min|) <= v·v_max/(2|a_min|) <= c_up·v / 2, so
theta + c_up·v <= theta_max puts the stop point inside the bound (the negative side is the mirror).

Why V is control-invariant (the next QP stays feasible): apply the braking input
a = −min(|a_min|, v/dt) for v > 0 (mirror for v < 0). The exact discretisation gives
theta' + c_up·v' − (theta + c_up·v) = dt·(v − |a|(c_up + dt/2)), which is <= 0 because either
|a| = |a_min| and v <= v_max <= |a_min|·c_up, or |a| = v/dt and c_up >= dt/2. The velocity
shrinks toward 0 without changing sign, so theta' <= theta_max (from the upper row) and the lower
row holds because theta only grew. Hence from any state in V the stopping sequence stays in V
at every sample, and the position moves monotonically between samples. With f = 1/2 the first
argument still holds but the second fails for v > v_max/2: that is why f >= 1.

All functions are numpy, per motor (arrays of shape (5,)), and never raise on non-finite values:
they replace them (see each function). They run several times per 10 ms step, and each numpy
call costs 1-5 µs on the shared machine whatever the array size: the common case (finite values)
takes a short path of few calls, and only non-finite input takes the longer exact one. For one
state (the controller's case) the short path is plain Python floats: 5 motors × a few rows cost
less than one numpy call each. Both paths compute the same IEEE operations in the same order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from fmu_controller.errors import MpcInputError
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_result import MotorCommand
from plant_models import params as P


@dataclass(frozen=True, kw_only=True)
class MotionBounds:
    """Hard bounds of the five motors and the viability gains, each a (5,) float array.

    theta (rad), theta_dot (rad/s), theta_ddot (rad/s²), c_up and c_low (s); dt_s the step.
    """

    theta_min: np.ndarray
    theta_max: np.ndarray
    theta_dot_min: np.ndarray
    theta_dot_max: np.ndarray
    theta_ddot_min: np.ndarray
    theta_ddot_max: np.ndarray
    c_up: np.ndarray
    c_low: np.ndarray
    dt_s: float
    # Derived once (read-only): the viable velocity range, see viable_velocity_range.
    _v_lo: np.ndarray = field(init=False, repr=False, compare=False)
    _v_hi: np.ndarray = field(init=False, repr=False, compare=False)
    # Per-motor rows of (theta_min, theta_max, v_min, v_max, a_min, a_max, c_up, c_low, v_lo, v_hi)
    # as Python floats, for the single-state paths.
    _motors: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        span = self.theta_max - self.theta_min
        v_lo = np.maximum(self.theta_dot_min, -span / self.c_low)
        v_hi = np.minimum(self.theta_dot_max, span / self.c_up)
        for name, value in (("_v_lo", v_lo), ("_v_hi", v_hi)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        columns = (self.theta_min, self.theta_max, self.theta_dot_min, self.theta_dot_max, self.theta_ddot_min,
                   self.theta_ddot_max, self.c_up, self.c_low, v_lo, v_hi)
        object.__setattr__(self, "_motors", tuple(zip(*(np.asarray(c, dtype=float).tolist() for c in columns))))

    @classmethod
    def from_config(cls, config: MpcConfig) -> "MotionBounds":
        c_up, c_low = config.braking_gains_s()
        arr = lambda v: np.array(v, dtype=float)  # noqa: E731 - local shorthand
        return cls(theta_min=arr(config.theta_min_rad), theta_max=arr(config.theta_max_rad),
                   theta_dot_min=arr(config.theta_dot_min_rad_s), theta_dot_max=arr(config.theta_dot_max_rad_s),
                   theta_ddot_min=arr(config.theta_ddot_min_rad_s2),
                   theta_ddot_max=arr(config.theta_ddot_max_rad_s2),
                   c_up=arr(c_up), c_low=arr(c_low), dt_s=config.dt_s)

    def viable_velocity_range(self) -> tuple[np.ndarray, np.ndarray]:
        """Velocities for which some position satisfies both braking rows (and the bounds); read-only arrays."""
        return self._v_lo, self._v_hi

    def position_range(self, theta_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (lo, hi) that make (theta, theta_dot) viable, for a velocity in the viable range."""
        hi = np.minimum(self.theta_max, self.theta_max - self.c_up * theta_dot)
        lo = np.maximum(self.theta_min, self.theta_min - self.c_low * theta_dot)
        return lo, hi


def all_finite(*arrays: np.ndarray) -> bool:
    """True if no entry of the arrays is NaN or infinite."""
    if len(arrays) == 1:
        return bool(np.isfinite(arrays[0]).all())
    return bool(np.isfinite(np.concatenate([a.ravel() for a in arrays])).all())


def _vec(name: str, value: np.ndarray) -> np.ndarray:
    out = np.asarray(value, dtype=float)
    if out.shape != (P.N_MOTORS,):
        raise MpcInputError(f"{name}: expected shape ({P.N_MOTORS},), got {out.shape}")
    return out


def violation(bounds: MotionBounds, theta: np.ndarray, theta_dot: np.ndarray,
              theta_ddot: np.ndarray | None = None) -> float:
    """Largest violation of V (and of the acceleration bounds if given), in the rows' units.

    Arrays of shape (..., 5) (a whole plan at once). 0 inside; inf if any value is not finite.
    Raises MpcInputError unless the last axis is 5 and the shapes agree.
    """
    theta, theta_dot = np.asarray(theta, dtype=float), np.asarray(theta_dot, dtype=float)
    parts = [theta, theta_dot] + ([] if theta_ddot is None else [np.asarray(theta_ddot, dtype=float)])
    if any(p.shape[-1:] != (P.N_MOTORS,) or p.shape != theta.shape for p in parts):
        raise MpcInputError(f"theta, theta_dot, theta_ddot: expected equal shapes (..., {P.N_MOTORS}), "
                            f"got {[p.shape for p in parts]}")
    if theta.shape == (P.N_MOTORS,):
        return _violation_one(bounds, theta.tolist(), theta_dot.tolist(),
                              None if theta_ddot is None else parts[2].tolist())
    b = bounds
    rows = [b.theta_min - theta, theta - b.theta_max, b.theta_dot_min - theta_dot, theta_dot - b.theta_dot_max,
            theta + b.c_up * theta_dot - b.theta_max, b.theta_min - (theta + b.c_low * theta_dot)]
    if theta_ddot is not None:
        rows += [b.theta_ddot_min - parts[2], parts[2] - b.theta_ddot_max]
    # Every value sits in a lower and an upper row, so +-inf makes some row +inf and NaN makes the
    # (NaN-propagating) numpy max NaN: both are "not finite".
    worst = float(np.concatenate([r.ravel() for r in rows]).max())
    if not math.isfinite(worst):
        return float("inf")
    return max(0.0, worst)


def _finite(*values: list[float]) -> bool:
    return all(math.isfinite(x) for vals in values for x in vals)


def _violation_one(b: MotionBounds, theta: list[float], v: list[float], acc: list[float] | None) -> float:
    """:func:`violation` of one state, in Python floats (same rows, same operation order)."""
    if not _finite(theta, v, acc or ()):
        return float("inf")
    worst = 0.0
    for i, (t_min, t_max, v_min, v_max, a_min, a_max, c_up, c_low, _, _) in enumerate(b._motors):
        t, w = theta[i], v[i]
        worst = max(worst, t_min - t, t - t_max, v_min - w, w - v_max, t + c_up * w - t_max, t_min - (t + c_low * w))
        if acc is not None:
            worst = max(worst, a_min - acc[i], acc[i] - a_max)
    return worst


def _clip_state(b: MotionBounds, theta: list[float], v: list[float]) -> tuple[list[float], list[float]]:
    """Velocity into the viable range, then position into the range that keeps the braking rows."""
    out_t, out_v = [], []
    for i, (t_min, t_max, _, _, _, _, c_up, c_low, v_lo, v_hi) in enumerate(b._motors):
        w = min(max(v[i], v_lo), v_hi)
        hi = min(t_max, t_max - c_up * w)
        lo = max(t_min, t_min - c_low * w)
        out_t.append(min(max(theta[i], lo), hi))
        out_v.append(w)
    return out_t, out_v


def project_state(bounds: MotionBounds, theta: np.ndarray, theta_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A state in V near (theta, theta_dot): clip the velocity to the viable range, then the position.

    Not the Euclidean projection, but the identity inside V and cheap. Non-finite entries must
    be replaced by the caller (here they become the nearest bound, NaN becomes 0 first).
    """
    theta, theta_dot = _vec("theta", theta), _vec("theta_dot", theta_dot)
    t, w = theta.tolist(), theta_dot.tolist()
    if _finite(t, w):
        t, w = _clip_state(bounds, t, w)
        return np.array(t), np.array(w)
    if not all_finite(theta, theta_dot):  # replace NaN (infinities stay and are clipped)
        theta = np.nan_to_num(theta, nan=0.0, posinf=np.inf, neginf=-np.inf)
        theta_dot = np.nan_to_num(theta_dot, nan=0.0, posinf=np.inf, neginf=-np.inf)
    # minimum(maximum(.)) is np.clip's definition, at a third of its call overhead.
    v = np.minimum(np.maximum(theta_dot, bounds._v_lo), bounds._v_hi)
    lo, hi = bounds.position_range(v)
    return np.minimum(np.maximum(theta, lo), hi), v


def stop_step(bounds: MotionBounds, theta: np.ndarray, theta_dot: np.ndarray) -> MotorCommand:
    """One braking step from a viable state: a = −min(|a_brake|, |v|/dt)·sign(v), exact discretisation.

    Returns the next state as a command (theta_1, theta_dot_1, a_0). From a state in V the result
    is in V (module docstring); callers project the state first.
    """
    theta, v = _vec("theta", theta), _vec("theta_dot", theta_dot)
    dt = bounds.dt_s
    vs = v.tolist()
    if _finite(vs):
        ts, t1, v1, acc = theta.tolist(), [], [], []
        for i, (_, _, _, _, a_min, a_max, *_rest) in enumerate(bounds._motors):
            w = vs[i]
            a = min(max(-w / dt, a_min), a_max)
            w1 = w + a * dt
            v1.append(0.0 if abs(a * dt + w) <= 1e-12 * max(1.0, abs(w)) else w1)
            t1.append(ts[i] + w * dt + 0.5 * a * dt * dt)
            acc.append(a)
        return MotorCommand(theta_rad=np.array(t1), theta_dot_rad_s=np.array(v1), theta_ddot_rad_s2=np.array(acc))
    if not all_finite(v):  # NaN velocities brake with a = 0, as the sign tests below give
        a = np.where(v > 0.0, -np.minimum(-bounds.theta_ddot_min, v / dt),
                     np.where(v < 0.0, np.minimum(bounds.theta_ddot_max, -v / dt), 0.0))
    else:
        # -v/dt clipped to [a_min, a_max]: -min(|a_min|, v/dt) for v > 0, min(a_max, -v/dt) for v < 0.
        a = np.minimum(np.maximum(-v / dt, bounds.theta_ddot_min), bounds.theta_ddot_max)
    v1 = v + a * dt
    # Full stop in this step: write zero exactly, not v + (−v/dt)·dt's rounding residue.
    v1 = np.where(np.abs(a * dt + v) <= 1e-12 * np.maximum(1.0, np.abs(v)), 0.0, v1)
    return MotorCommand(theta_rad=theta + v * dt + 0.5 * a * dt * dt, theta_dot_rad_s=v1, theta_ddot_rad_s2=a)


def coast_step(bounds: MotionBounds, theta: np.ndarray, theta_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The next state of a viable state coasting: the same velocity while that stays in V, per motor;
    a motor whose coast would leave V takes its braking step (:func:`stop_step`) instead.

    Used past the horizon of a streamed plan: a robot that misses commands (a stalled master)
    keeps the plan's last velocity for a few ticks rather than braking at once, and every point
    is still viable, so braking from any of them stops inside the position bounds. Arrays (5,).
    """
    theta, v = np.asarray(theta, dtype=float), np.asarray(theta_dot, dtype=float)
    coast = theta + v * bounds.dt_s
    lo, hi = bounds.position_range(v)
    keep = (coast >= lo) & (coast <= hi)
    if keep.all():
        return coast, v.copy()
    stop = stop_step(bounds, theta, v)
    return np.where(keep, coast, stop.theta_rad), np.where(keep, v, stop.theta_dot_rad_s)


def shield(bounds: MotionBounds, command: MotorCommand, fallback: MotorCommand) -> tuple[MotorCommand, float]:
    """Return a command inside the bounds and V, and the largest change made to ``command``.

    Non-finite entries of ``command`` are taken from ``fallback`` (which the caller builds from
    :func:`stop_step`; it is shielded the same way); the change is then inf. Otherwise: the
    acceleration is clipped to its bounds, the velocity to the viable range, and the position to
    the range that keeps the braking rows. The result always satisfies
    ``violation(bounds, ...) == 0`` up to rounding of the clip arithmetic (< 1e-12 relative).
    """
    parts = [_vec("theta_cmd", command.theta_rad), _vec("theta_dot_cmd", command.theta_dot_rad_s),
             _vec("theta_ddot_cmd", command.theta_ddot_rad_s2)]
    # The controller passes a checked answer as its own fallback: already converted and checked.
    spare = parts if fallback is command else [
        _vec("fallback theta", fallback.theta_rad), _vec("fallback theta_dot", fallback.theta_dot_rad_s),
        _vec("fallback theta_ddot", fallback.theta_ddot_rad_s2)]
    lists = [p.tolist() for p in parts]
    if _finite(*lists):
        a = [min(max(x, m[4]), m[5]) for x, m in zip(lists[2], bounds._motors)]
        theta, v = _clip_state(bounds, lists[0], lists[1])
        change = max(max(abs(x - y) for x, y in zip(new, old)) for new, old in zip((theta, v, a), lists))
        return MotorCommand(theta_rad=np.array(theta), theta_dot_rad_s=np.array(v), theta_ddot_rad_s2=np.array(a)), change
    bad = not all_finite(*parts)
    if bad:
        theta, v, a = (np.where(np.isfinite(p), p, np.nan_to_num(s, nan=0.0)) for p, s in zip(parts, spare))
    else:
        theta, v, a = parts
    a = np.minimum(np.maximum(a, bounds.theta_ddot_min), bounds.theta_ddot_max)
    v = np.minimum(np.maximum(v, bounds._v_lo), bounds._v_hi)
    lo, hi = bounds.position_range(v)
    theta = np.minimum(np.maximum(theta, lo), hi)
    if bad:
        change = float("inf")
    else:
        change = float(np.abs(np.concatenate([theta - parts[0], v - parts[1], a - parts[2]])).max())
    return MotorCommand(theta_rad=theta, theta_dot_rad_s=v, theta_ddot_rad_s2=a), change


def brake_decel(bounds: MotionBounds) -> float:
    """The deceleration (rad/s², > 0) a robot brakes with when the streamed plan runs out.

    The viability rows assume braking at |theta_ddot_min| (positive velocities, c_up) and at
    theta_ddot_max (negative ones, c_low). One number serves every motor (the contract's
    ``brake_decel``): the largest of them, because braking harder than a row assumes only shortens
    the stop, while braking softer could carry a motor past its position bound. With the FMU's
    symmetric, common ``theta_ddot_max`` all of them are that value.
    """
    return float(max(np.max(-bounds.theta_ddot_min), np.max(bounds.theta_ddot_max)))


def brake_ticks(theta: np.ndarray, theta_dot: np.ndarray, decel: float, dt: float,
                ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """Where the contract's braking law leaves a robot after ``ticks`` ticks from (theta, theta_dot).

    The law (per motor, per tick): a = clip(-v/dt, -decel, decel), v' = v + a·dt,
    theta' = theta + v·dt + a·dt²/2. In closed form, so an absurd tick count costs nothing: while
    |v| > decel·dt a full-deceleration tick, then one tick that stops (a = -v/dt, theta += v·dt/2),
    then rest. Arrays (5,); ticks >= 0. Non-finite velocities give non-finite results (callers
    pass viable states).
    """
    theta, v = np.asarray(theta, dtype=float), np.asarray(theta_dot, dtype=float)
    n = max(int(ticks), 0)
    step = decel * dt
    speed = np.abs(v)
    sign = np.sign(v)
    # Full ticks: the k-th (k = 0, 1, ...) runs at full deceleration while speed - k·step > step.
    full = np.maximum(np.ceil(speed / step) - 1.0, 0.0)
    f = np.minimum(full, float(n))
    theta_f = theta + f * v * dt - sign * decel * dt * dt * 0.5 * f * f
    v_f = v - sign * step * f
    stopping = n > full  # one more tick: the stopping one, then rest
    theta_out = np.where(stopping, theta_f + 0.5 * v_f * dt, theta_f)
    v_out = np.where(stopping, 0.0, v_f)
    return theta_out, v_out


def viable_stream(bounds: MotionBounds, theta: np.ndarray, theta_dot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P, 5) plan points moved inside the bounds and V (the shield's clip, for every point at once).

    Non-finite entries become the nearest bound (NaN: 0 first), so the result is always finite.
    """
    theta = np.nan_to_num(np.asarray(theta, dtype=float), nan=0.0, posinf=np.inf, neginf=-np.inf)
    v = np.nan_to_num(np.asarray(theta_dot, dtype=float), nan=0.0, posinf=np.inf, neginf=-np.inf)
    v = np.minimum(np.maximum(v, bounds._v_lo), bounds._v_hi)
    lo, hi = bounds.position_range(v)
    return np.minimum(np.maximum(theta, lo), hi), v
