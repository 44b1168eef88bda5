"""The native controller gives the Python controller's answers: Table II test 2, 30 s through the
master, TendonMpcNative.fmu + the plant FMU against TendonMpc.fmu + the plant FMU.

Every step's command, streamed plan, path state and supervisor output must agree: the commands
and plan points to 1e-9 rad (measured: about 1e-13; not 0 because numpy sums some products (H =
R'R, the Kronecker terms, the folded network bias) through BLAS in another order than the C's
loops, and DAQP turns 1e-16 in H into about 1e-13 in its answer), every integer and text output
exactly. The closed loop feeds each difference back through the plant, so this is also the test
that the differences do not grow over 3000 steps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cosim.core.master import run_system
from cosim.core.system import load_system
from cosim.paper.scenarios import CONTROLLER_FMUS, system_path
from cosim.paper.trajectory import read_trajectory

AGREEMENT_RAD = 1e-9
#: Outputs timed on the wall clock: the only ones allowed to differ.
TIMED = ("controller.solve_time", "controller.qp_time")


def _run(fmu_dir: Path, out: Path, controller: str):
    system = load_system(system_path(2), fmu_dir=fmu_dir, stop_time_s=30.0,
                         fmus={"controller": CONTROLLER_FMUS[controller]})
    result = run_system(system, out)
    assert result.status == "completed"
    return read_trajectory(result.csv_path)


@pytest.fixture(scope="module")
def both_runs(native_fmu, project_fmus, tmp_path_factory):
    out = tmp_path_factory.mktemp("agreement")
    return _run(project_fmus, out / "python", "python"), _run(project_fmus, out / "native", "native")


def test_every_step_of_test2_agrees_with_the_python_controller(both_runs):
    python, native = both_runs
    rows = len(python.columns["controller.xi"])
    assert rows == len(native.columns["controller.xi"]) == 3001
    real = [k for k in python.columns if k.startswith("controller.") and k not in TIMED]
    worst = {k: float(np.max(np.abs(np.asarray(python.columns[k], float) - np.asarray(native.columns[k], float))))
             for k in real}
    angles = {k: v for k, v in worst.items() if "theta" in k}
    assert max(angles.values()) <= AGREEMENT_RAD, sorted(angles.items(), key=lambda kv: -kv[1])[:5]
    # Integers and flags (status, cmd_step, fault, iterations, fallback_count, cmd_valid, halted) exactly.
    for name in ("status", "cmd_step", "fault", "iterations", "fallback_count", "cmd_valid", "halted"):
        assert worst[f"controller.{name}"] == 0.0, name
    assert max(worst.values()) <= 1e-6, sorted(worst.items(), key=lambda kv: -kv[1])[:5]  # s, xi, torques, mm
    assert python.text["controller.fault_reason"] == native.text["controller.fault_reason"]
    # The run did what test 2 does: half of its path in 30 s (xi 0.51 measured), never stopped.
    assert float(native.columns["controller.xi"][-1]) > 0.45
    assert set(np.asarray(native.columns["controller.status"], int)) <= {0, 1, 2}


def test_the_plants_saw_the_same_commands(both_runs):
    python, native = both_runs
    for name in python.columns:
        if name.startswith("plant.theta_") and not name.startswith("plant.theta_dot"):
            diff = np.max(np.abs(np.asarray(python.columns[name], float) - np.asarray(native.columns[name], float)))
            assert diff <= AGREEMENT_RAD, name
