"""Injected solver failures and an exceeded solve-time budget against the native controller.

The same faults as test_reliability_solver_faults.py injects into the Python controller's QP
backend, here inside the native controller's solve (a test build with -DNM_FAULT_INJECTION,
tests/native/fault_injection.c; the shipped FMU has no such hook): every k-th solve fails, or
claims success with NaN or absurd answers, or is slow. The fallback must take those steps and
only those, every command must stay inside the hard bounds and viable, and the loop must keep
tracking between the faults. A wrong-shaped answer has no C counterpart (the buffers have one size).
"""

from __future__ import annotations

import pytest

from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_result import MpcStatus
from tests.native.controller_harness import NativeController, build_controller_library
# The same loop on the same plant as the Python controller's faults (it asserts every command
# inside the hard bounds and viable; a non-finite one counts as outside).
from tests.reliability.test_reliability_solver_faults import closed_loop

pytestmark = pytest.mark.reliability

STEPS = 60
FALLBACKS = (MpcStatus.FALLBACK_SHIFTED, MpcStatus.FALLBACK_STOP)
MODES = {"fail": 1, "nan": 2, "huge": 3, "slow": 4}
CONFIG = MpcConfig(velocity_anchor="plan")  # as the controller FMU runs it


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    from pathlib import Path

    lib = build_controller_library(tmp_path_factory.mktemp("native_faults"),
                                   extra_sources=(Path(__file__).parents[1] / "native" / "fault_injection.c",),
                                   defines=("-DNM_FAULT_INJECTION",))
    import ctypes

    lib.nm_test_inject.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_double, ctypes.c_int]
    return lib


def _inject(lib, ctl: NativeController, k: int, mode: str, delay_s: float = 0.0) -> None:
    lib.nm_test_inject(k, MODES[mode], delay_s, 12 * ctl.n)


@pytest.fixture(scope="module")
def clean_loop(lib):
    ctl = NativeController(lib, CONFIG)
    _inject(lib, ctl, 0, "fail")
    loop = closed_loop(ctl, STEPS)
    ctl.close()
    assert all(r.status <= MpcStatus.BOUND_REPAIRED for r in loop.results)
    return loop.results, loop.errors_m


@pytest.mark.parametrize("k", [2, 3, 7])
@pytest.mark.parametrize("mode", ["fail", "nan", "huge"])
def test_a_solver_failing_every_kth_step_is_replaced_by_the_fallback(lib, clean_loop, mode, k):
    ctl = NativeController(lib, CONFIG)
    _inject(lib, ctl, k, mode)
    loop = closed_loop(ctl, STEPS)
    results, errors = loop.results, loop.errors_m
    ctl.close()
    assert lib.nm_test_calls() == STEPS and lib.nm_test_injected() == STEPS // k
    for step, r in enumerate(results, start=1):
        if step % k == 0:  # isolated failures: the previous plan is still consistent, so it is shifted
            assert r.status == MpcStatus.FALLBACK_SHIFTED, step
            assert not r.solver_success
        else:
            assert r.status <= MpcStatus.BOUND_REPAIRED, step  # the next solve is clean again
    assert sum(r.status in FALLBACKS for r in results) == STEPS // k
    clean_results, clean_errors = clean_loop
    assert results[-1].xi > 0.5 * clean_results[-1].xi
    assert errors.max() < max(2.0 * clean_errors.max(), 1e-3)


def test_a_solver_failing_every_step_brakes_to_a_stop(lib):
    ctl = NativeController(lib, CONFIG)
    _inject(lib, ctl, 1, "fail")
    results = closed_loop(ctl, steps=2 * CONFIG.horizon).results
    ctl.close()
    assert [r.status for r in results] == [MpcStatus.FALLBACK_STOP] * len(results)
    assert all(r.xi == 0.0 and r.s0 == 0.0 for r in results)
    assert all("injected" in r.solver_return for r in results)


BUDGET_S = 0.03
DELAY_S = 0.04


def test_an_answer_over_the_time_budget_is_not_used(lib):
    ctl = NativeController(lib, MpcConfig(velocity_anchor="plan", solve_time_budget_s=BUDGET_S))
    _inject(lib, ctl, 4, "slow", DELAY_S)
    results = closed_loop(ctl, STEPS).results
    ctl.close()
    assert lib.nm_test_injected() == STEPS // 4
    for step, r in enumerate(results, start=1):
        spent_s = r.timings.linearization_s + r.timings.solver_s
        # Exactly the steps over budget fall back, whatever the machine's load made of the others.
        assert (r.status in FALLBACKS) == (spent_s > BUDGET_S), (step, spent_s, r.status)
        if step % 4 == 0:
            assert r.status == MpcStatus.FALLBACK_SHIFTED and not r.solver_success, step
            assert "solve_time_budget_s = 0.03 s exceeded" in r.solver_return
    assert results[-1].xi > 0.0
