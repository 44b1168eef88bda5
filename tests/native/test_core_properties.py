"""The native controller's safety as properties of its FMU outputs (tests/native/core_fmu.py), under
garbage measurements and echoes, solver failures provoked through parameters, and random closed
loops with a lagging servo and delayed echoes. No comparison with another implementation: each
property follows from the FMU's contract alone.

hypothesis draws the cases with derandomize=True and a fixed number of examples, so every run
tries the same cases (CI is reproducible) at a bounded cost (~1 ms per 5 controller steps).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cosim.packaging.native_fmu import MODEL_FILE
from tests.native.core_fmu import CASES, CLEAN_TAU, DT, START, assert_safe, torque_model_file

STATUS_OK, STATUS_REPAIRED, STATUS_FALLBACK_SHIFTED = 0, 2, 3
GARBAGE = [math.nan, math.inf, -math.inf, 1e300, -1e300, -0.0, 1e3, -1e3]


@pytest.fixture(scope="module")
def heavy_model(tmp_path_factory):
    """``heavy_model(tau_max_mnm)``: a torque model file whose networks reach ``tau_max_mnm``."""
    made = {}

    def _model(tau_max_mnm: float) -> str:
        if tau_max_mnm not in made:
            path = tmp_path_factory.mktemp("model") / "heavy.npz"
            made[tau_max_mnm] = str(torque_model_file(path, MODEL_FILE, tau_max_mnm))
        return made[tau_max_mnm]

    return _model


# --- (a) garbage ----------------------------------------------------------------------------------

#: One step's inputs: which of the 16 measured reals are replaced by what, state_valid, the echo
#: (None: the lock-step echo; ("rel", dk, j): step k - 1 + dk, point j; ("abs", ks, j)).
_reals = st.dictionaries(st.integers(0, 15), st.sampled_from(GARBAGE) | st.floats(-1e4, 1e4), max_size=4)
_echo = st.one_of(st.none(), st.none(), st.tuples(st.just("rel"), st.integers(-20, 3), st.integers(-3, 40)),
                  st.tuples(st.just("abs"), st.integers(-2**31, 2**31 - 1), st.integers(-2**31, 2**31 - 1)))
_step = st.tuples(_reals, st.sampled_from([True, True, True, False]), _echo)


@settings(max_examples=150, **CASES)
@given(steps=st.lists(st.one_of(st.just(None), _step), min_size=10, max_size=60),
       supervisor=st.booleans(), anchor=st.sampled_from(["plan", "measured"]))
def test_garbage_measurements_and_echoes_never_leave_the_bounds_or_the_viable_set(open_core, steps, supervisor,
                                                                                anchor):
    """Each step a clean lock-step measurement (None) or one with garbage; the robot then applies
    the command exactly. Every command and plan point keeps every property of core_fmu."""
    core = open_core(supervisor=int(supervisor), velocity_anchor=anchor)
    theta, theta_dot = START.copy(), np.zeros(5)
    for drawn in [None, None, *steps]:
        measured = np.concatenate([theta, theta_dot, CLEAN_TAU])
        valid, echo = True, None
        if drawn is not None:
            replaced, valid, how = drawn
            for index, value in replaced.items():
                measured[index] = value
            if how is not None:
                echo = (core.k - 1 + how[1], how[2]) if how[0] == "rel" else (how[1], how[2])
        out = core.step(measured[:5], measured[5:10], measured[10:], valid=valid, echo=echo)
        assert_safe(core, out, where="garbage")
        theta, theta_dot = out.theta, out.theta_dot
    core.close()


@settings(max_examples=100, **CASES)
@given(motor=st.integers(0, 4), side=st.sampled_from([-1.0, 1.0]), at=st.floats(0.9, 1.1),
       speed=st.floats(-2.0, 2.0), supervisor=st.booleans())
def test_a_state_at_or_over_a_bound_is_brought_back_inside(open_core, motor, side, at, speed, supervisor):
    """One measurement puts a motor near, at or past its position bound with up to twice the
    velocity bound (either sign); then the robot follows exactly again."""
    core = open_core(supervisor=int(supervisor))
    theta, theta_dot = START.copy(), np.zeros(5)
    for k in range(60):
        measured_t, measured_v = theta.copy(), theta_dot.copy()
        if k == 3:
            measured_t[motor] = side * at * core.theta_max[motor]
            measured_v[motor] = speed * core.theta_dot_max
        out = core.step(measured_t, measured_v, CLEAN_TAU)
        assert_safe(core, out, where="at the bound")
        theta, theta_dot = out.theta, out.theta_dot
    core.close()


# --- (b) solver failures --------------------------------------------------------------------------

_start_speed = st.lists(st.floats(-1.0, 1.0), min_size=5, max_size=5)


@settings(max_examples=25, **CASES)
@given(speed=_start_speed)
def test_answers_always_too_late_brake_to_rest_and_hold(open_core, speed):
    """solve_time_budget = 1 ns: every answer comes too late. The controller brakes from the
    measured state (drawn velocities, up to the bound) with consistent commands, comes to rest
    within the braking time and holds there, and the path does not advance."""
    core = open_core(solve_time_budget=1e-9)
    theta, theta_dot = START.copy(), np.array(speed) * core.theta_dot_max
    previous, rest_from = None, None
    for k in range(160):
        out = core.step(theta, theta_dot, CLEAN_TAU)
        assert_safe(core, out, previous, where="too late")
        assert out.status > STATUS_FALLBACK_SHIFTED and out.xi == 0.0, (k, out.status, out.xi)
        if k == 0:  # the braking time from the measured state, with a step for the rounding
            rest_from = math.ceil(float(np.max(np.abs(theta_dot))) / out.brake_decel / DT) + 1
        if k >= rest_from:
            assert np.all(out.theta_dot == 0.0) and np.array_equal(out.theta, previous.theta), k
        theta, theta_dot, previous = out.theta, out.theta_dot, out
    core.close()


@settings(max_examples=30, **CASES)
@given(tau_max_mnm=st.sampled_from([1e6, 1e9, 1e12, 1e100, 1e300]), speed=_start_speed)
def test_a_torque_model_beyond_the_solver_falls_back_inside_the_bounds(open_core, heavy_model, tau_max_mnm,
                                                                       speed):
    """A model file whose torques reach tau_max_mnm (accepted: finite): the QP's torque rows are
    then too large for the solver, whose answers fail or break the constraints. Every command is
    still safe and, where the shield did not repair it, consistent with the previous one."""
    core = open_core(model_file=heavy_model(tau_max_mnm), supervisor=0)
    theta, theta_dot = START.copy(), np.array(speed) * 0.5 * core.theta_dot_max
    previous, statuses = None, []
    for _ in range(120):
        out = core.step(theta, theta_dot, CLEAN_TAU)
        statuses.append(out.status)
        # a command the shield repaired may have been clipped away from the step before it
        judged = None if out.status == STATUS_REPAIRED else previous
        assert_safe(core, out, judged, where=f"tau_max_mnm {tau_max_mnm:g}")
        theta, theta_dot, previous = out.theta, out.theta_dot, out
    assert max(statuses) >= STATUS_FALLBACK_SHIFTED, "no solver failure was provoked"
    core.close()


# --- (c) random closed loops ----------------------------------------------------------------------


class LaggingRobot:
    """A robot on its own clock behind a link with latency: the command the controller sent at step
    i reaches it ``delays[i % len]`` ticks later. Each tick it follows the newest command that has
    reached it, at the point for the ticks since that command was sent (past the stream: the
    stream's last position, at rest), through a servo whose position and velocity close ``gain``
    of their gap to that point per tick (1: exact). Its echo names that command and point."""

    def __init__(self, gain: float, delays: list[int]) -> None:
        self.gain, self.delays = gain, delays
        self.sent: list[tuple[int, int, np.ndarray, np.ndarray]] = []  # (step sent, cmd_step, plan)
        self.theta, self.theta_dot = START.copy(), np.zeros(5)
        self.echo, self.following = (-1, 0), -1

    def receive(self, step: int, out) -> None:
        if out.cmd_valid:
            self.sent.append((step, out.cmd_step, out.plan_theta, out.plan_theta_dot))

    def advance(self, tick: int) -> None:
        """Move to where the robot is at the start of controller step ``tick``."""
        arrived = [i for i, (sent, *_) in enumerate(self.sent)
                   if sent + self.delays[sent % len(self.delays)] <= tick - 1]
        if not arrived:
            return
        self.following = max(self.following, max(arrived))  # never back to an older command
        sent, label, plan_t, plan_v = self.sent[self.following]
        j = tick - 1 - sent
        last = len(plan_t) - 1
        target_t, target_v = (plan_t[j], plan_v[j]) if j <= last else (plan_t[last], 0.0 * plan_v[last])
        self.theta = self.theta + self.gain * (target_t - self.theta)
        self.theta_dot = self.theta_dot + self.gain * (target_v - self.theta_dot)
        self.echo = (label, j)


@settings(max_examples=40, **CASES)
@given(gain=st.floats(0.2, 1.0), delays=st.lists(st.integers(0, 3), min_size=1, max_size=30),
       supervisor=st.booleans(), anchor=st.sampled_from(["plan", "measured"]))
def test_random_closed_loops_keep_every_plan_point_in_bounds(open_core, gain, delays, supervisor, anchor):
    """3 s of a lagging robot behind a link with drawn latencies (LaggingRobot), either velocity
    anchor, supervisor on or off (on, a lagging servo may trip it: the stop must be as safe)."""
    core = open_core(supervisor=int(supervisor), velocity_anchor=anchor)
    robot = LaggingRobot(gain, delays)
    for k in range(300):
        out = core.step(robot.theta, robot.theta_dot, CLEAN_TAU, echo=robot.echo)
        assert_safe(core, out, where=f"closed loop gain {gain:.2f}")
        robot.receive(k, out)
        robot.advance(k + 1)
    core.close()


@settings(max_examples=12, **CASES)
@given(delays=st.lists(st.integers(0, 3), min_size=1, max_size=30))
def test_a_clean_loop_is_solved_without_repair_or_fault(open_core, delays):
    """A robot that applies the plan exactly (echo delays drawn): every step after the first is
    solved and used as it is (status OK: no shield repair, no fallback), and nothing trips."""
    core = open_core()
    robot = LaggingRobot(1.0, delays)
    for k in range(300):
        out = core.step(robot.theta, robot.theta_dot, CLEAN_TAU, echo=robot.echo)
        assert_safe(core, out, where="clean loop")
        assert out.fault == 0 and (k == 0 or out.status == STATUS_OK), (k, out.status, out.fault)
        robot.receive(k, out)
        robot.advance(k + 1)
    assert out.xi > 0.0
    core.close()
