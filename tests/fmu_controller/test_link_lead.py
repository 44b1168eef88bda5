"""A link delay together with a late master: the robot's lead on the plan clock (issue "HIL ready for
a real robot").

Under the ``skip`` overrun policy a late master leaves the robot ahead along its streamed plan: it
enters every later plan L points in (the entry rule never steps back). The controller reads the
echo's distance d = D - L, where D is the measurement's real age; once L reaches D it plans each
step from a stale measurement at full gain, and the motors oscillate: in the link model, 20-30 ms
each way plus 3-5 ticks of stall every 0.5-1 s gave measured accelerations of 930-2540 rad/s²
against a 100 rad/s² bound, while the commanded plans stayed inside every bound. These tests judge
the robot's measured motion and the plan clock, not the commands alone.
"""

from __future__ import annotations

import numpy as np
import pytest

from link_model import run_link

THETA_DDOT_MAX = 100.0  # Table II test 2, the link model's bounds


def _entries_between_stalls(run, period: int, settle: int) -> int:
    """Largest point a plan was entered at from ``settle`` ticks after each stall to the next one."""
    return max((e for k, e in run.entries if k >= period and k % period >= settle), default=0)


@pytest.mark.parametrize("lag, state_lag, stall", [((2, 2), 1, (5, 100)), ((3, 3), 2, (5, 100)),
                                                   ((2, 2), 2, (3, 50)), ((1, 2), 1, (5, 100)),
                                                   ((1, 2), 2, (5, 50)), ((1, 3), 2, (5, 100))])
def test_delay_with_master_stalls_keeps_the_measured_motion_inside_its_bounds(lag, state_lag, stall):
    run, _ = run_link(steps=800, lag=lag, state_lag=state_lag, master_stall=stall, seed=3)
    assert run.master_stalled > 0 and run.fault == 0, run.fault_reason
    # Commands 1-3 ticks late at random (20 ms of jitter) switch between plans a tick apart: the
    # same loop without stalls measures 114 rad/s2 there; the stalls must add nothing to it (before
    # the fix they took it to 2540 rad/s2).
    bound = 1.2 * THETA_DDOT_MAX if lag == (1, 3) else THETA_DDOT_MAX
    assert run.acc_max <= bound, f"measured |theta_ddot| reached {run.acc_max:.0f} rad/s2"
    assert run.err_max_m < 2.0e-3 and run.cmd_violation_max <= 1e-9
    # The plan clock is the robot's again: some plans after a stall the robot enters them where it
    # does without stalls (at point 0, or later by jitter), or one point later (a lead of 1 is left
    # on purpose: plan_stream.LEAD_MIN); before the fix every later plan was entered 3-4 points in.
    clean, _ = run_link(steps=800, lag=lag, state_lag=state_lag, seed=3)
    jitter = max(e for _, e in clean.entries)
    assert _entries_between_stalls(run, stall[1], settle=30) <= max(jitter, 1), run.entries[-40:]


def test_the_stalled_loop_runs_the_path_as_fast_as_the_delayed_loop_without_stalls():
    stalled, _ = run_link(steps=800, lag=(2, 2), state_lag=2, master_stall=(3, 50), seed=3)
    clean, _ = run_link(steps=800, lag=(2, 2), state_lag=2, seed=3)
    # 6 % of the controller's steps are missed; the path parameter keeps pace with the robot.
    assert stalled.xi_end >= 0.97 * clean.xi_end


@pytest.mark.parametrize("gap", [5, 15, 30])
def test_a_driver_restart_is_planned_through_from_the_measured_state(gap):
    """The driver dies mid-path and a new one answers ``gap`` ticks later (the adapter reconnecting
    meanwhile: state_valid false). The robot braked to rest along its last plan; the new driver
    echoes "no plan applied". The controller plans again from where the robot is, and the run
    goes on: no supervised stop, the measured motion inside its bounds, the path followed at the
    pace of the same loop without the restart, less the time it stood. (The commands of steps that
    had not yet seen the new driver's first state do not reach it: the adapter sends HOLD.)"""
    run, ctl = run_link(steps=800, lag=(1, 1), state_lag=1, driver_restart=(300, gap), seed=3)
    clean, _ = run_link(steps=800, lag=(1, 1), state_lag=1, seed=3)
    assert run.restarts == 1
    assert run.fault == 0 and 6 not in run.statuses, run.fault_reason  # no supervised stop
    assert run.acc_max <= THETA_DDOT_MAX, f"measured |theta_ddot| reached {run.acc_max:.0f} rad/s2"
    assert run.cmd_violation_max <= 1e-9
    assert run.err_max_m < 2.5e-3, f"tip error {1e3 * run.err_max_m:.2f} mm"
    # Braking, standing and setting off again from rest cost 70-130 steps of path progress here
    # (measured); a loop stuck after the restart would lose the whole remaining 500.
    assert run.xi_end >= clean.xi_end - (gap + 150) * (clean.xi_end / 800)
