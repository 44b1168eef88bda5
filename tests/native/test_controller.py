"""The native controller step (nm_controller*.c, nm_plan_stream.c, nm_intake.c, nm_fallback.c)
against the Python MpcController it follows.

Both controllers run side by side on the same inputs, step by step, in closed loops that reach
every branch of a step: lock-step and delayed echoes, a stalled echo, a robot ahead of the plan
and past the stream's end, an echo naming no stored plan, invalid and out-of-bound states, a
tripped supervisor, fixed measurement delays, Gauss-Newton iterations, a time budget, and
solver failures (DAQP out of iterations, a torque model that gives NaN). Every field of the C
result is compared with the MpcResult: codes, labels and texts exactly, numbers to 1e-9.

The Python controller runs with DAQP only: its qpOASES rescue of a failed DAQP solve is turned
off, as the native solve path has none.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import replace

import numpy as np
import pytest

from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_result import MpcStatus
from fmu_controller.solve_path import DenseDaqpPath
from fmu_controller.supervisor import SupervisorConfig
from plant_models.contract import PLAN_POINTS
from tests.native.controller_harness import (NM, NO_RESCUE, NT, NmTorqueModel, Pair,
                                             build_controller_library, native_config, run_loop)


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return build_controller_library(tmp_path_factory.mktemp("controller"))


@pytest.fixture(autouse=True)
def _daqp_only(monkeypatch):
    """The native solve path is DAQP alone: a failed DAQP solve is the answer (no qpOASES rescue)."""
    monkeypatch.setattr(DenseDaqpPath, "_rescue_solve", lambda self, qp, warm, failed: replace(
        failed, return_status=f"{failed.return_status}; {NO_RESCUE}"))


@pytest.fixture
def pairs(lib):
    made = []

    def make(config=None, supervisor=SupervisorConfig(), **kw):
        p = Pair(lib, MpcConfig() if config is None else config, supervisor, **kw)
        made.append(p)
        return p

    yield make
    worst = max((p.worst for p in made), default=0.0)
    print(f"\nlargest difference C - Python over the run(s): {worst:.3e}")
    for p in made:
        print("vector pieces not bit-equal:", p.vector_diffs)
    for p in made:
        p.close()


def test_lock_step_loop(pairs):
    pair = pairs()
    run_loop(pair, 300)
    assert MpcStatus.OK in pair.statuses
    assert pair.results[-1].xi > 0.03  # the tip moved along the path


def test_thirty_second_loop(pairs):
    """The whole path period (30 s, 3000 steps) in lock-step: the numbers stay within 1e-9."""
    pair = pairs()
    run_loop(pair, 3000, seed=40)
    assert pair.results[-1].fault == 0, pair.results[-1].fault_reason
    assert pair.results[-1].xi > 0.4


def mixed_echo(k, labels):
    """Lock-step, then 25 steps each: an echo 1-3 plans old naming that plan's point 0 (d > 0),
    the same delay naming the point the robot reached on it (d = 0), an echo held for 4 steps
    at a time (stalled), and the robot ahead of the controller along the last plan (d < 0)."""
    if not labels:
        return -1, 0
    phase = (k // 25) % 6
    back = 1 + k % 3
    i = max(len(labels) - 1 - back, 0)
    if phase == 1:
        return labels[i], 0
    if phase == 2:
        return labels[i], len(labels) - 1 - i
    if phase == 3:
        return labels[max(len(labels) - 1 - k % 4, 0)], 0
    if phase == 4:
        return labels[-1], 1 + k % 2
    return labels[-1], 0


def test_delayed_stalled_and_ahead_echoes(pairs):
    pair = pairs()
    run_loop(pair, 300, echo=mixed_echo, seed=1)
    assert pair.results[-1].fault == 0, pair.results[-1].fault_reason


def leading_echo(k, labels, *, delay=3, lead_at=40, lead=4):
    """A robot that leads the plan clock: from step ``lead_at`` on it enters every plan ``lead``
    points further in than it was labelled (a late master left it ahead), seen ``delay`` plans
    late; once the controller has relabelled (labels jump past k + lead), it enters them at 0."""
    if len(labels) <= delay:
        return -1, 0
    ks = labels[-1 - delay]
    if k < lead_at or labels[-1] - (len(labels) - 1) >= lead:  # before the lead, or taken back
        return ks, 0
    return ks, lead


def test_a_robot_leading_the_plan_clock_is_relabelled_alike(pairs):
    pair = pairs()
    labels = run_loop(pair, 160, echo=leading_echo, seed=5)
    assert pair.results[-1].fault == 0, pair.results[-1].fault_reason
    # both took the lead back: the labels jumped by it once, past the lock-step count
    assert labels[-1] - (len(labels) - 1) >= 4


def test_a_restarted_driver_is_planned_through_alike(pairs):
    """The link reconnecting (invalid states), then a new driver's echo "no plan applied" while the
    robot still moves (no plan until it stands), then at rest (plans again), then lock-step."""
    pair = pairs()

    def echo(k, labels):
        if not labels:
            return -1, 0
        return (-1, 0) if 60 <= k < 75 else (labels[-1], 0)

    def measure(k, theta, v):
        if 55 <= k < 60:
            return theta, v, False
        if 60 <= k < 66:
            return theta, v, True  # moving: the controller waits
        if 66 <= k < 75:
            return theta, np.zeros(NM), True  # at rest: it plans again
        return theta, v, True

    run_loop(pair, 140, echo=echo, measure=measure, seed=6)
    statuses = [r.status for r in pair.results]
    assert pair.results[-1].fault == 0, pair.results[-1].fault_reason
    assert MpcStatus.INPUT_INVALID in statuses[60:66] and MpcStatus.OK in statuses[66:75]


def test_past_the_stream_and_unknown_plan(pairs):
    pair = pairs()

    def echo(k, labels):
        if not labels:
            return -1, 0
        if k == 40:  # past the stream's end while moving: no robot can be there
            return labels[-1], PLAN_POINTS + 5
        return labels[-1], 0

    def moving(k, theta, v):
        return theta, (v + 1.0 if k == 40 else v), True

    run_loop(pair, 80, echo=echo, measure=moving, seed=2)
    assert pair.results[40].fault != 0 and MpcStatus.SUPERVISED_STOP in pair.statuses
    assert pair.results[-1].halted

    pair = pairs()
    run_loop(pair, 60, echo=lambda k, labels: (99999, 0) if k >= 30 else (labels[-1], 0) if labels else (-1, 0),
             seed=3)
    assert pair.results[30].fault != 0

    pair = pairs()  # an echo of plans never applied (-1) for a while, then lock-step
    run_loop(pair, 60, echo=lambda k, labels: (labels[-1], 0) if labels and k > 5 else (-1, 0), seed=4)


def test_robot_past_the_stream_end(pairs):
    """A master that stalled: the robot ran through an older plan's stream and braked past its end;
    the plan starts where it is, and the labels jump ahead of the step count."""
    pair = pairs()

    def echo(k, labels):
        if not labels:
            return -1, 0
        if k in (40, 70):
            return labels[-8], PLAN_POINTS + 3
        return labels[-1], 0

    def trailing(k, theta, v):  # a servo lagging its braking target by two ticks: still there
        if k == 70:
            v[0] += 2.0 * pair.py.brake_decel * pair.py.config.dt_s
        return theta, v, True

    run_loop(pair, 100, echo=echo, measure=trailing, seed=21)
    assert any(r.cmd_step > k for k, r in enumerate(pair.results))
    assert pair.results[-1].fault == 0, pair.results[-1].fault_reason


def test_stops_from_an_old_stream(pairs):
    """The echo names plans 6 steps old (the later ones did not arrive): a stop starts from the
    stream the robot follows, not from the last command."""
    pair = pairs()

    def echo(k, labels):
        if len(labels) < 8 or k < 30:
            return (labels[-1], 0) if labels else (-1, 0)
        return labels[-7], 6 if k < 80 else 0

    def measure(k, theta, v):
        if 60 <= k < 63:
            return theta, v, False
        if k == 90:
            theta = theta + 0.3
        return theta, v, True

    run_loop(pair, 250, echo=echo, measure=measure, seed=22)
    assert MpcStatus.INPUT_INVALID in pair.statuses and pair.results[-1].status == MpcStatus.SUPERVISED_STOP
    assert pair.results[-1].halted


def test_invalid_and_out_of_bound_states(pairs):
    pair = pairs()
    bounds = pair.py.bounds

    def measure(k, theta, v):
        if k in (0, 1):  # before any command: no command at all
            return theta, v, False
        if k in (20, 21, 50):
            return theta, v, False
        if k == 30:
            theta[2] = math.nan
            return theta, v, True
        if k == 31:
            v[0] = math.inf
            return theta, v, True
        if 60 <= k < 64:  # an impossible measured velocity (the plan's replaces it)
            v[3] = bounds.theta_dot_max[3] * 2.0
        return theta, v, True

    run_loop(pair, 120, measure=measure, seed=5)
    assert not pair.results[0].command_valid and pair.results[2].command_valid
    assert {MpcStatus.INPUT_INVALID, MpcStatus.STATE_PROJECTED} <= pair.statuses
    assert pair.results[-1].fault == 0, pair.results[-1].fault_reason

    # positions outside the bounds, unsupervised (a tip that far off would trip the supervisor)
    pair = pairs(supervisor=SupervisorConfig(enabled=False))

    def outside(k, theta, v):
        if 30 <= k < 40:
            theta[1] = bounds.theta_max[1] + 0.05 * (k - 29)
            theta[4] = bounds.theta_min[4] - 1.0
        if 70 <= k < 72:
            theta[0], v[2] = -math.inf, math.nan
        return theta, v, True

    def unknown(k, labels):  # an echo naming no stored plan, not judged: taken as lock-step
        if 50 <= k < 55:
            return 99999, 0
        return (labels[-1], 0) if labels else (-1, 0)

    run_loop(pair, 100, echo=unknown, measure=outside, seed=6)
    assert MpcStatus.STATE_PROJECTED in pair.statuses


def test_tripped_supervisor_brakes_to_a_halt(pairs):
    pair = pairs()

    def measure(k, theta, v):
        if k == 40:
            theta = theta + 0.3  # a tip far off the path
        return theta, v, True

    run_loop(pair, 200, measure=measure, seed=6)
    assert pair.results[40].fault != 0, pair.results[40]
    assert MpcStatus.SUPERVISED_STOP in pair.statuses and pair.results[-1].halted


def test_fixed_delay_and_measured_velocity(pairs):
    def measure(k, theta, v):  # no echo: a stop brakes from the last command
        return theta, v, k not in (50, 51)

    for delay, anchor in ((2, "plan"), (0, "measured"), (5, "measured")):
        pair = pairs(MpcConfig(measurement_delay_steps=delay, velocity_anchor=anchor))
        run_loop(pair, 120, measure=measure, seed=7 + delay)
        assert MpcStatus.INPUT_INVALID in pair.statuses
    pair = pairs(MpcConfig(velocity_anchor="measured"))  # the handover's velocity rules too
    run_loop(pair, 150, echo=mixed_echo, seed=11)


def test_horizon_longer_than_the_stream(pairs):
    """N = 20 > PLAN_POINTS: the stream is the plan's first points alone, nothing coasts."""
    pair = pairs(MpcConfig(horizon=20))
    run_loop(pair, 100, echo=mixed_echo, seed=25)
    assert MpcStatus.OK in pair.statuses


def test_gauss_newton_iterations(pairs):
    pair = pairs(MpcConfig(rti_iterations=3))
    run_loop(pair, 150, seed=12)
    assert any(r.iterations > 0 for r in pair.results)


def test_time_budget(pairs):
    pair = pairs(MpcConfig(solve_time_budget_s=1e-9, rti_iterations=2))  # every answer too late
    run_loop(pair, 60, seed=13)
    assert all(r.status >= MpcStatus.FALLBACK_SHIFTED for r in pair.results)
    assert "solve_time_budget_s = 1e-09 s exceeded" in pair.results[-1].solver_return
    pair = pairs(MpcConfig(solve_time_budget_s=10.0, rti_iterations=2))  # never late
    run_loop(pair, 60, seed=14)


def test_solver_failures(pairs):
    for max_iter in (1, 3, 6):
        pair = pairs(MpcConfig(qp_max_iter=max_iter))
        run_loop(pair, 150, seed=15 + max_iter)
    assert MpcStatus.FALLBACK_STOP in pair.statuses or MpcStatus.FALLBACK_SHIFTED in pair.statuses
    pair = pairs()

    def poisoned(k, theta, v):  # the torque model gives NaN for a while: no solve, fallbacks
        if k in (0, 40, 80):
            pair.poison()
        if k in (1, 45, 95):
            pair.poison(None)
        return theta, v, True

    run_loop(pair, 120, measure=poisoned, seed=20)
    assert {MpcStatus.FALLBACK_SHIFTED, MpcStatus.FALLBACK_STOP} <= pair.statuses
    assert pair.results[0].status == MpcStatus.FALLBACK_STOP and pair.results[-1].status == MpcStatus.OK

    # torque bounds the plan must soften (slacks > 0), so that the shifted plans carry them on
    pair = pairs(MpcConfig(tau_max_mnm=0.3))

    def early(k, theta, v):  # while the start's torque is still above the bound
        if k == 10:
            pair.poison()
        if k == 14:
            pair.poison(None)
        return theta, v, True

    run_loop(pair, 60, measure=early, seed=24)
    assert MpcStatus.FALLBACK_SHIFTED in pair.statuses
    assert max(r.slack_max_mnm for r in pair.results if r.status == MpcStatus.FALLBACK_SHIFTED) > 0.0


def test_controllers_side_by_side_keep_their_own_state(pairs):
    """Two native controllers in one process, stepped in turn: neither sees the other's state."""
    a, b = pairs(), pairs(MpcConfig(velocity_anchor="measured"))
    state = {id(p): (p.table[0].copy(), np.zeros(NM), -1) for p in (a, b)}
    for k in range(80):
        for p, lag in ((a, 0.05), (b, 0.2)):
            theta, v, label = state[id(p)]
            r = p.step(k, theta, v, np.zeros(NT), applied_step=label, applied_point=0)
            cmd = r.command.theta_rad
            state[id(p)] = (cmd - lag * (cmd - theta), 0.8 * r.command.theta_dot_rad_s, r.cmd_step)
    assert not np.array_equal(a.results[-1].command.theta_rad, b.results[-1].command.theta_rad)


def test_unknown_horizon_is_refused(lib):
    config = MpcConfig(horizon=7)
    cfg = native_config(config, SupervisorConfig(), np.zeros((2, NM)))
    model = NmTorqueModel()
    err = ctypes.create_string_buffer(512)
    assert not lib.nm_controller_create(ctypes.byref(cfg), ctypes.byref(model), err, 512)
    assert err.value.decode() == "horizon: expected one of the horizons this FMU was built for (10, 20), got 7"


def test_first_step_vectors(pairs):
    """From the same state, the first step's parameter vector and answer-check input are bit for
    bit Python's (measured: all but the answer z, where DAQP's and numpy's sums differ in order)."""
    rng = np.random.default_rng(30)
    for _ in range(6):
        pair = pairs()
        row = pair.table[rng.integers(0, len(pair.table))]
        pair.step(0, row + rng.normal(0.0, 1e-3, NM), rng.normal(0.0, 0.1, NM), np.zeros(NT))
        assert set(pair.vector_diffs) <= {"z"}, pair.vector_diffs
        assert pair.results[0].status == MpcStatus.OK


def test_steps_without_a_solve_are_exact(pairs):
    """No QP (the torque model gives NaN throughout): braking fallbacks, streams, labels, the
    handover of delayed, ahead and stalled echoes and invalid states give Python's numbers exactly."""
    pair = pairs()
    pair.poison()

    def echo(k, labels):
        if not labels:
            return -1, 0
        if k % 7 == 3:
            return labels[max(len(labels) - 3, 0)], 1
        if k % 11 == 5:
            return labels[-1], 2
        return labels[max(len(labels) - 1 - k % 3, 0)], 0

    def measure(k, theta, v):
        return theta, v, k % 13 != 9

    run_loop(pair, 120, echo=echo, measure=measure, seed=31)
    assert {MpcStatus.FALLBACK_STOP, MpcStatus.INPUT_INVALID} <= pair.statuses
    assert pair.worst == 0.0 and not pair.vector_diffs, (pair.worst, pair.vector_diffs)
