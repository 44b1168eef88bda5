"""The HIL divergence of 2026-12-18, reproduced deterministically in-process (issue 11).

Through the seeded link model of :mod:`link_model` (controller core + plant core, Table II test 2
settings). On main caaee7e (measurement_delay = 1, plan anchor switching on fallback_tol_rad), the
first test diverged: one stale sample at step 65 under same-step timing sent the roll velocity
command to the 100 rad/s bound and the error to ~27 mm; with 20 % random loss 2 of 3 seeds diverged
(27 mm). This module runs against that code too (the harness drives its API): there it fails.
"""

from __future__ import annotations

import numpy as np
import pytest

from link_model import ECHO_API, run_link

#: Largest tip error of the same loop without any fault (lock-step, 300 steps): 1.44 mm. A loop
#: that runs away ends tens of millimetres off.
ERR_OK_M = 2.5e-3


def _assert_tracks(run, *, vcmd_max=30.0):
    assert run.err_max_m < ERR_OK_M, f"tip error {1e3 * run.err_max_m:.2f} mm"
    assert run.vcmd_max < vcmd_max, f"velocity command reached {run.vcmd_max:.1f} rad/s"
    assert run.cmd_violation_max <= 1e-9
    assert run.fault == 0 and 6 not in run.statuses, run.fault_reason  # no supervised stop was needed


def test_one_stale_sample_under_same_step_timing_does_not_start_a_runaway():
    run, _ = run_link(steps=300, timing="same", stale_at=(65,))
    assert run.stale == 1
    _assert_tracks(run)
    clean, _ = run_link(steps=300, timing="same")
    # The stale sample leaves no trace beyond the step it hit: the path speed is that of the clean loop.
    assert abs(run.s_mean - clean.s_mean) < 0.01


@pytest.mark.parametrize("timing", ["same", "mixed", "late"])
@pytest.mark.parametrize("seed,p", [(0, 0.05), (1, 0.1), (2, 0.2)])
def test_random_state_and_command_loss_keeps_tracking(timing, seed, p):
    run, _ = run_link(steps=500, seed=seed, p_cmd=p, p_state=p, timing=timing)
    assert run.stale > 0 and run.lost_cmd > 0  # the faults happened
    _assert_tracks(run)
    assert run.s_mean > 0.3  # and the path moved (the shipped HIL loop crawled at 0.125-0.21)


@pytest.mark.skipif(not ECHO_API, reason="the echo came with issue 11")
def test_the_echo_names_the_delay_the_timing_has():
    """Same-step, one-tick-late and lock-step with stale samples: the plan starts where the last
    command leads, so every timing runs the same path speed within 0.02."""
    speeds = [run_link(steps=300, timing=t, stale_at=s)[0].s_mean for t, s in
              (("same", ()), ("late", ()), ("same", (40, 41, 90, 150, 151, 152)))]
    assert np.ptp(speeds) < 0.02, speeds
