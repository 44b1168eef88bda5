"""The native controller's safety supervisor as properties of its FMU outputs (tests/native/core_fmu.py):
a stalled motor, a tracking error and torques over the limit latch a fault; from the step the
fault shows, the commanded velocity reaches 0 within the braking time with consistent, safe
commands, and from then on nothing moves; and torques over the limit for fewer steps than
sup_torque_steps trip nothing. (No fault on a clean loop: test_core_properties.py.)

A robot that applies every command exactly, except where a case says otherwise; cases drawn by
hypothesis with derandomize=True and a fixed number of examples.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_models.contract import PLAN_POINTS
from plant_models.params import MOTOR_NAMES
from tests.native.core_fmu import BOUND_TOL, CASES, CLEAN_TAU, DT, START, CoreFmu, Step, assert_safe

FAULT_TRACKING, FAULT_MOTOR_GAP, FAULT_TORQUE = 1, 2, 3
STATUS_SUPERVISED_STOP = 6
TORQUE_STEPS, TORQUE_LIMIT = 5, 3.0  # sup_torque_steps, sup_torque_limit (mN.m), set below
#: Steps a halted robot is watched for.
WATCH_STEPS = 3 * PLAN_POINTS


def _run_until_fault(core: CoreFmu, measure, steps: int, tau=lambda k: CLEAN_TAU) -> tuple[int, Step, Step]:
    """Lock-step loop, the measurement ``measure(k, command)`` of the last command; returns the step
    the fault first shows, its output and the command before it. No fault in ``steps``: failure."""
    previous = core.step(START, np.zeros(5), CLEAN_TAU)
    for k in range(1, steps):
        theta, theta_dot = measure(k, previous)
        out = core.step(theta, theta_dot, tau(k))
        assert_safe(core, out, where="before the fault")
        if out.fault:
            return k, out, previous
        previous = out
    raise AssertionError(f"no fault in {steps} steps")


def _assert_brakes_to_rest_and_stays(core: CoreFmu, fault_out: Step, before: Step, measure) -> None:
    """From the fault's step: status SUPERVISED_STOP with the fault latched, every command safe and
    consistent with the one before, velocity 0 within the braking time from the last command's
    speed (one step more for the rounding), then not one bit of motion for WATCH_STEPS steps."""
    fault, k0 = fault_out.fault, core.k - 1
    speed = float(np.max(np.abs(before.theta_dot)))
    rest_within = math.ceil(speed / fault_out.brake_decel / DT) + 1
    out, previous, rest = fault_out, before, None
    for i in range(rest_within + WATCH_STEPS):
        if i:
            theta, theta_dot = measure(k0 + i, previous)
            out = core.step(theta, theta_dot, CLEAN_TAU)
        assert (out.fault, out.status) == (fault, STATUS_SUPERVISED_STOP), (i, out.fault, out.status)
        assert_safe(core, out, previous, where=f"braking after fault {fault}")
        if rest is not None:  # the step that reaches rest still decelerates; none after it does
            assert np.array_equal(out.theta, rest.theta) and np.all(out.theta_ddot == 0.0), i
        if rest is None and np.all(out.theta_dot == 0.0):
            rest = out
        if rest is not None:  # the streamed plan too, to its rollout's rounding (~1e-14)
            assert out.halted and np.max(np.abs(out.plan_theta_dot)) <= BOUND_TOL, i
            assert np.max(np.abs(out.plan_theta - rest.theta)) <= BOUND_TOL * np.max(core.theta_max), i
        previous = out
    assert rest is not None and rest.cmd_step - k0 <= rest_within, (rest_within, None if rest is None else rest.cmd_step)


def _exact(k: int, command: Step) -> tuple[np.ndarray, np.ndarray]:
    return command.theta, command.theta_dot


@settings(max_examples=20, **CASES)
@given(motor=st.sampled_from(["R", "W"]), stall_at=st.integers(1, 80))
def test_a_stalled_motor_latches_a_stop_that_brakes_to_rest(open_core, motor, stall_at):
    """From step stall_at one motor no longer moves (its measured position stays, velocity 0),
    the others follow exactly: a motor fault (the gap or the planned motion that did not arrive)."""
    core = open_core()
    i, held = MOTOR_NAMES.index(motor), {}

    def stalled(k, command):
        theta, theta_dot = command.theta.copy(), command.theta_dot.copy()
        if k >= stall_at:
            held.setdefault("theta", theta[i])
            theta[i], theta_dot[i] = held["theta"], 0.0
        return theta, theta_dot

    _, out, before = _run_until_fault(core, stalled, 400)
    assert out.fault == FAULT_MOTOR_GAP
    _assert_brakes_to_rest_and_stays(core, out, before, stalled)
    core.close()


@settings(max_examples=20, **CASES)
@given(bias=st.sampled_from([("R", 1.0), ("e1", 1.0), ("e2", -1.0)]), offset=st.floats(0.4, 0.8),
       start=st.integers(1, 80))
def test_a_tracking_error_latches_a_stop_that_brakes_to_rest(open_core, bias, offset, start):
    """From step ``start`` one motor is measured ``offset`` rad (below sup_motor_gap) off: the tip
    is then more than sup_tracking_error off the path. Each bias goes with its motor's motion over
    the first second: one against it also reads as planned motion that did not arrive, a motor
    fault, which the supervisor judges first."""
    motor, sign = bias
    core = open_core()
    i = MOTOR_NAMES.index(motor)

    def biased(k, command):
        theta = command.theta.copy()
        theta[i] += sign * offset if k >= start else 0.0
        return theta, command.theta_dot

    _, out, before = _run_until_fault(core, biased, 400)
    assert out.fault == FAULT_TRACKING
    _assert_brakes_to_rest_and_stays(core, out, before, biased)
    core.close()


_over = st.floats(TORQUE_LIMIT * 1.001, 1e6) | st.sampled_from([math.inf, -math.inf, math.nan, 1e300])


@settings(max_examples=40, **CASES)
@given(which=st.integers(0, 5), value=_over, sign=st.sampled_from([-1.0, 1.0]), start=st.integers(1, 80),
       run=st.integers(1, 2 * TORQUE_STEPS))
def test_torque_over_the_limit_for_sup_torque_steps_latches_a_stop(open_core, which, value, sign, start, run):
    """One measured torque over the limit (or not a number) for ``run`` consecutive steps: a torque
    fault exactly at the sup_torque_steps-th of them, none for a shorter run."""
    core = open_core(sup_torque_limit=TORQUE_LIMIT, sup_torque_steps=TORQUE_STEPS)

    def tau(k):
        out = CLEAN_TAU.copy()
        out[which] = sign * value if start <= k < start + run else out[which]
        return out

    if run < TORQUE_STEPS:
        previous = core.step(START, np.zeros(5), CLEAN_TAU)
        for k in range(1, start + run + 30):
            out = core.step(previous.theta, previous.theta_dot, tau(k))
            assert_safe(core, out, where="short torque run")
            assert out.fault == 0, (k, out.fault)
            previous = out
    else:
        k, out, before = _run_until_fault(core, _exact, start + run + 1, tau)
        assert (k, out.fault) == (start + TORQUE_STEPS - 1, FAULT_TORQUE)
        _assert_brakes_to_rest_and_stays(core, out, before, _exact)
    core.close()
