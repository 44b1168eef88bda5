"""The bench's controller-core rows (cosim/tools/bench_native.py) on a short loop: the replay
through TendonMpcNative.fmu (C host and fmpy) and through TendonMpc.fmu gives the loop's commands,
since both FMUs run the same core; the keys and the table lines are there (no timing aims)."""

from __future__ import annotations

import numpy as np
import pytest

from cosim.tools.bench import _stats_us
from cosim.tools.bench_native import REPLAY_TOL_RAD, bench_native, format_native, native_aims


def test_both_controller_fmus_replay_the_native_loops_commands(project_fmus):
    if not (project_fmus / "TendonMpcNative.fmu").is_file():
        pytest.skip("no C compiler: TendonMpcNative.fmu is not built here")
    lines: list[str] = []
    native = bench_native(project_fmus, stop_time_s=0.3, warmup_steps=2, stats_of=_stats_us, echo=lines.append)
    assert native["replay_max_diff_rad"] <= REPLAY_TOL_RAD  # bench_native raises above it, for each replay
    for key in ("c_host_step_us", "fmpy_do_step_us", "python_fmu_do_step_us", "core_api_step_us"):
        stats = native[key]
        assert 0 < stats["median"] <= stats["p99"] <= stats["max"] and np.isfinite(stats["max"]), key
    assert any("TendonMpc.fmu (the same core)" in line for line in lines)
    table = format_native(native)
    assert any(line.startswith("TendonMpc (doStep, fmpy)") for line in table)
    assert any(line.startswith("core (Python API)") for line in table)
    result = {"mpc_step_us": {"native": native["c_host_step_us"], "native_do_step_fmpy": native["fmpy_do_step_us"],
                              "python_fmu_do_step_fmpy": native["python_fmu_do_step_us"],
                              "core_api": native["core_api_step_us"]},
              "native_closed_loop": native["closed_loop"]}
    aim = native_aims(result)["python_fmu_do_step_median_us"]
    assert aim["aim"] == 120.0 and aim["value"] == native["python_fmu_do_step_us"]["median"]
    api = native_aims(result)["core_api_step_median_us"]
    assert api["aim"] == 60.0 and api["value"] == native["core_api_step_us"]["median"]
