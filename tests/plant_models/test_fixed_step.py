"""The one step rule of the three wrappers: 10 ms taken, a rounding remainder a no-op, the rest refused."""

from __future__ import annotations

import pytest

from plant_models.fixed_step import NOOP_STEP_S, refuse_step
from plant_models.params import STEP_S


def _verdict(step_size: float, ready: bool = True):
    return refuse_step(ready=ready, reason="invalid parameter: x" if not ready else None, current_time=2.99,
                       step_size=step_size, step_name="the test's fixed step")


@pytest.mark.parametrize("step_size", [STEP_S, STEP_S * (1 + 0.9e-9), STEP_S * (1 - 0.9e-9)])
def test_the_fixed_step_within_a_relative_1e9_runs(step_size):
    assert _verdict(step_size) is None


@pytest.mark.parametrize("step_size", [0.0, 6.2e-14, 1e-13, NOOP_STEP_S])
def test_a_rounding_remainder_is_taken_as_a_no_op_logged_at_status_ok(step_size):
    verdict = _verdict(step_size)
    assert verdict.taken and verdict.status == "ok" and "no-op" in verdict.message
    assert NOOP_STEP_S == pytest.approx(1e-11)


@pytest.mark.parametrize("step_size", [NOOP_STEP_S * 1.5, 1e-6, 0.005, STEP_S * (1 + 2e-9), 0.02, -1e-14, -STEP_S])
def test_any_other_step_fails_with_error_naming_both_sizes(step_size):
    # fmi2Error, not fmi2Discard (FMI 2.0.4 fmi2DoStep: discard is "computed successfully only a
    # subinterval of the communication step"; a refused step computes nothing)
    verdict = _verdict(step_size)
    assert not verdict.taken and verdict.status == "error" and verdict.message.endswith("refused")
    assert "expected 0.01 s (the test's fixed step)" in verdict.message and repr(step_size) in verdict.message


@pytest.mark.parametrize("step_size", [STEP_S, 6.2e-14])
def test_an_instance_whose_initialization_was_rejected_refuses_every_step(step_size):
    verdict = _verdict(step_size, ready=False)
    assert not verdict.taken and verdict.status == "error" and "invalid parameter: x" in verdict.message
