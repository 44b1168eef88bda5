"""The robot's plan-step law and version 3's interpolator, as pure functions: exact reproduction of a
constant-acceleration plan between its points, the clamp, and braking from the measured state."""

from __future__ import annotations

import collections
import random

import pytest

from cosim.hil import protocol as P
from cosim.hil.robot_session import PlanState, decide_step, move_reference, segment_accel

T = 0.01


def _trajectory(theta0, v0, accel, t):
    return tuple(th + v * t + 0.5 * a * t * t for th, v, a in zip(theta0, v0, accel)), \
        tuple(v + a * t for v, a in zip(v0, accel))


@pytest.mark.parametrize("pieces", [[T], [0.004, 0.004, 0.002], [0.001] * 10, [0.0025, 0.0075], [0.008, 0.002]])
def test_a_constant_acceleration_segment_is_reproduced_exactly_at_every_split(pieces):
    theta0, v0, accel = (0.5, -1.0, 2.0, 40.0, 0.0), (3.0, -2.0, 0.0, 10.0, -4.0), (50.0, -100.0, 0.0, 99.0, 7.5)
    target, v_end = _trajectory(theta0, v0, accel, T)
    a, clamped = segment_accel(theta0, v0, target, T, 100.0)
    assert not clamped and a == pytest.approx(accel, abs=1e-9)
    theta, vel, t = theta0, v0, 0.0
    for tau in pieces:
        theta, vel = move_reference(theta, vel, a, tau)
        t += tau
        want_theta, want_vel = _trajectory(theta0, v0, accel, t)  # on the plan's parabola in between too
        assert theta == pytest.approx(want_theta, abs=1e-12) and vel == pytest.approx(want_vel, abs=1e-9)
    assert theta == pytest.approx(target, abs=1e-12) and vel == pytest.approx(v_end, abs=1e-9)


def test_a_plan_of_many_segments_is_followed_exactly_with_a_4_ms_tick():
    # a controller's plan: theta_{k+1} = theta_k + v_k T + a_k T^2 / 2, |a_k| <= 100, a changing per step
    rng = random.Random(3)
    theta, vel = (0.0,) * 5, (0.0,) * 5
    points = []
    for _ in range(30):
        accel = tuple(rng.uniform(-100.0, 100.0) for _ in range(5))
        theta, vel = _trajectory(theta, vel, accel, T)
        points.append((theta, vel, accel))
    ref, ref_v, a = (0.0,) * 5, (0.0,) * 5, (0.0,) * 5
    t_ms, boundary, clamps = 0, 0, 0
    while boundary < len(points):
        end = t_ms + 4
        t = t_ms
        while boundary * 10 < end and boundary < len(points):  # the tick crossing a boundary is split at it
            split = max(boundary * 10, t)
            ref, ref_v = move_reference(ref, ref_v, a, (split - t) / 1e3)
            t = split
            a, clamped = segment_accel(ref, ref_v, points[boundary][0], T, 100.0)
            clamps += clamped
            assert a == pytest.approx(points[boundary][2], abs=1e-6)
            boundary += 1
        ref, ref_v = move_reference(ref, ref_v, a, (end - t) / 1e3)
        t_ms = end
        if t_ms % 10 == 0:
            k = t_ms // 10 - 1
            assert ref == pytest.approx(points[k][0], abs=1e-9) and ref_v == pytest.approx(points[k][1], abs=1e-7)
    assert clamps == 0


def test_the_clamp_bounds_the_acceleration_and_says_so():
    a, clamped = segment_accel((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, -1.0, 0.001), T, 100.0)
    assert clamped and a == (100.0, -100.0, 20.0)
    _, clamped = segment_accel((0.0,), (0.0,), (0.005,), T, 100.0)  # exactly a_max: not clamped
    assert not clamped


def test_with_no_plan_the_v3_decision_brakes_the_measured_state_to_rest_then_holds():
    s = PlanState(target_rad=(1.0, 2.0), target_vel=(0.35, -0.2), braking_free=True)
    counters: collections.Counter[str] = collections.Counter()
    velocities = []
    for _ in range(6):
        decide_step(s, counters, T, 10.0)
        velocities.append(s.target_vel)
    assert velocities[:4] == [pytest.approx((0.25, -0.1)), pytest.approx((0.15, 0.0)), pytest.approx((0.05, 0.0)),
                              (0.0, 0.0)]
    assert velocities[4:] == [(0.0, 0.0)] * 2 and counters["missed_commands"] == 6
    held = s.target_rad
    decide_step(s, counters, T, 10.0)
    assert s.target_rad == held  # at rest: held
    # a plan ends free braking; HOLD after it holds (the v2 law) rather than brakes freely
    s.pending = P.Command(cmd_step=3, t_s=0.03, brake_decel=5.0,
                          points=(P.Point(theta_rad=(1.5, 2.5), theta_dot_rad_s=(1.0, 1.0)),))
    decide_step(s, counters, T, 10.0)
    assert s.target_rad == (1.5, 2.5) and not s.braking_free and s.applied_step == 3
    s.pending, s.pending_hold = s.plan, True
    decide_step(s, counters, T, 10.0)
    decide_step(s, counters, T, 10.0)
    assert s.target_rad == (1.5, 2.5) and s.target_vel == (0.0, 0.0)
