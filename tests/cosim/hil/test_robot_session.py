"""The robot's plan-step law and version 3's interpolator, as pure functions: exact reproduction of a
constant-acceleration plan between its points, recovery from a reference off the plan, the clamp,
and braking from the measured state."""

from __future__ import annotations

import collections
import random

import numpy as np
import pytest

from cosim.hil import protocol as P
from cosim.hil.robot_session import PlanState, decide_step, move_in_segment, segment_accels, snap_to_target

T = 0.01


def _trajectory(theta0, v0, accel, t):
    return tuple(th + v * t + 0.5 * a * t * t for th, v, a in zip(theta0, v0, accel)), \
        tuple(v + a * t for v, a in zip(v0, accel))


@pytest.mark.parametrize("pieces", [[T], [0.004, 0.004, 0.002], [0.001] * 10, [0.0025, 0.0075], [0.008, 0.002]])
def test_a_constant_acceleration_segment_is_reproduced_exactly_at_every_split(pieces):
    theta0, v0, accel = (0.5, -1.0, 2.0, 40.0, 0.0), (3.0, -2.0, 0.0, 10.0, -4.0), (50.0, -100.0, 0.0, 99.0, 7.5)
    target, v_end = _trajectory(theta0, v0, accel, T)
    first, second, clamped = segment_accels(theta0, v0, target, v_end, T, 100.0)
    assert not clamped and first == pytest.approx(accel, abs=1e-7) and second == pytest.approx(accel, abs=1e-7)
    theta, vel, t = theta0, v0, 0.0
    for tau in pieces:
        theta, vel = move_in_segment(theta, vel, (first, second), t, tau, T)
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
    ref, ref_v, accels, seg_start = (0.0,) * 5, (0.0,) * 5, ((0.0,) * 5,) * 2, 0
    t_ms, boundary, clamps = 0, 0, 0
    while boundary < len(points):
        end = t_ms + 4
        t = t_ms
        while boundary * 10 < end and boundary < len(points):  # the tick crossing a boundary is split at it
            split = max(boundary * 10, t)
            ref, ref_v = move_in_segment(ref, ref_v, accels, (t - seg_start) / 1e3, (split - t) / 1e3, T)
            t = seg_start = split
            first, second, clamped = segment_accels(ref, ref_v, points[boundary][0], points[boundary][1], T, 100.0)
            accels = (first, second)
            clamps += clamped
            assert first == pytest.approx(points[boundary][2], abs=1e-5) and second == pytest.approx(first, abs=1e-5)
            boundary += 1
        ref, ref_v = move_in_segment(ref, ref_v, accels, (t - seg_start) / 1e3, (end - t) / 1e3, T)
        t_ms = end
        if t_ms % 10 == 0:
            k = t_ms // 10 - 1
            assert ref == pytest.approx(points[k][0], abs=1e-9) and ref_v == pytest.approx(points[k][1], abs=1e-7)
    assert clamps == 0


def test_a_reference_off_the_plan_is_back_on_it_at_the_next_point_not_oscillating_about_it():
    # a new plan whose velocity differs from the reference's by 0.1 rad/s (re-planned from a measurement)
    rng = random.Random(5)
    theta, vel = 0.0, 0.0
    ref, ref_v = 0.0, 0.1
    for k in range(50):
        a = rng.uniform(-50.0, 50.0)
        (theta,), (vel,) = _trajectory((theta,), (vel,), (a,), T)
        first, second, clamped = segment_accels((ref,), (ref_v,), (theta,), (vel,), T, 100.0)
        assert not clamped and max(abs(first[0]), abs(second[0])) <= 100.0
        (ref,), (ref_v,) = move_in_segment((ref,), (ref_v,), (first, second), 0.0, T, T)
        assert ref == pytest.approx(theta, abs=1e-12) and ref_v == pytest.approx(vel, abs=1e-9), k


def test_beyond_a_max_one_clipped_acceleration_toward_the_position_and_the_clamp_is_said():
    first, second, clamped = segment_accels((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (1.0, -1.0, 0.0005), (0.0, 0.0, 0.15),
                                            T, 100.0)
    # motors 0, 1: 20000 rad/s2 needed: clipped, both halves; motor 2: the pair 5, 25 rad/s2 is within
    assert clamped and first[:2] == (100.0, -100.0) and second[:2] == (100.0, -100.0)
    assert (first[2], second[2]) == (pytest.approx(5.0), pytest.approx(25.0))
    _, _, clamped = segment_accels((0.0,), (0.0,), (0.0025,), (0.5,), T, 100.0)  # exactly a_max: not clamped
    assert not clamped


def test_a_target_running_ahead_of_a_reference_at_rest_is_caught_in_a_few_segments():
    # the reference at rest, the plan's motion (20 rad/s2) already at 1 rad/s: clamped at first,
    # then exactly on the plan (the pair alone, clipped, never catches up; the single a never settles)
    ref, ref_v, clamps = (0.0,), (0.0,), 0
    for k in range(1, 60):
        t = k * T + 0.05
        target, v_target = (10.0 * t * t - 0.025,), (20.0 * t,)
        first, second, clamped = segment_accels(ref, ref_v, target, v_target, T, 100.0)
        assert max(abs(first[0]), abs(second[0])) <= 100.0
        ref, ref_v = move_in_segment(ref, ref_v, (first, second), 0.0, T, T)
        clamps += clamped
    assert clamps <= 5 and ref == pytest.approx(target, abs=1e-9) and ref_v == pytest.approx(v_target, abs=1e-7)


def test_a_reference_behind_its_plan_catches_up_and_then_brakes_to_rest_without_oscillating():
    # 0.074 rad behind a plan at 18 rad/s (a missed tick), the plan ending and braking at 100 rad/s2
    t, targets = 0.9, []
    for _ in range(10):
        t += T
        targets.append(((10.0 * t * t,), (20.0 * t,)))
    theta, vel = targets[-1]
    for _ in range(40):
        theta, vel = P.brake_step(theta, vel, 100.0, T)
        targets.append((theta, vel))
    ref, ref_v = (10.0 * 0.81 - 0.074,), (18.0,)
    errors = []
    for target, v_target in targets:
        first, second, _ = segment_accels(ref, ref_v, target, v_target, T, 100.0)
        assert max(abs(first[0]), abs(second[0])) <= 100.0
        ref, ref_v = move_in_segment(ref, ref_v, (first, second), 0.0, T, T)
        errors.append(abs(ref[0] - target[0]))
    assert max(errors[-20:]) <= 1e-9 and abs(ref_v[0]) <= 1e-9  # at rest on the target
    assert max(errors[20:]) <= 1e-6  # no lasting swing about the hold position


def test_snapping_removes_only_a_rounding_residue():
    assert snap_to_target((1.0 + 1e-13,), (3e-12,), (1.0,), (0.0,)) == ((1.0,), (0.0,))
    assert snap_to_target((1.001,), (0.0,), (1.0,), (0.0,)) == ((1.001,), (0.0,))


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
    # a plan ends free braking; a HOLD after it brakes with the plan's brake_decel (5 rad/s2 here,
    # not the driver's own 10) to rest, never a dead stop from 1 rad/s (v3; v2 holds at once)
    s.pending = P.Command(cmd_step=3, t_s=0.03, brake_decel=5.0,
                          points=(P.Point(theta_rad=(1.5, 2.5), theta_dot_rad_s=(1.0, 1.0)),))
    decide_step(s, counters, T, 10.0)
    assert s.target_rad == (1.5, 2.5) and not s.braking_free and s.applied_step == 3
    s.pending, s.pending_hold = s.plan, True
    speeds = []
    for _ in range(25):
        decide_step(s, counters, T, 10.0)
        speeds.append(s.target_vel[0])
    assert s.plan is None and s.braking_free and counters["holds"] == 1 and s.applied_step == 3
    assert speeds[0] == pytest.approx(0.95) and np.all(np.diff(speeds) >= -0.05 - 1e-12)
    assert speeds[-1] == 0.0 and s.target_vel == (0.0, 0.0)
    held = s.target_rad
    decide_step(s, counters, T, 10.0)
    assert s.target_rad == held
