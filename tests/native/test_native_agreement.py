"""The controller core gives the Python reference controller's answers over a whole test.

- Table II test 2's controller for 30 s (3000 steps) through the core's Python API
  (``CoreController``) and through ``MpcController``, each in a closed loop with the plant's Python
  core: every command to 1e-9 rad (measured: about 1e-13; not 0 because numpy sums some products
  (H = R'R, the Kronecker terms, the folded network bias) through BLAS in another order than the
  C's loops, and DAQP turns 1e-16 in H into about 1e-13 in its answer), every status and step
  label exactly. Each loop feeds its differences back through its plant, so this is also the test
  that they do not grow.
- The two controller FMUs through the master (TendonMpcNative.fmu's FMI layer and TendonMpc.fmu's
  pythonfmu wrapper over the same core): every output but the wall-clock timings the same.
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


def test_30_s_of_test2_through_the_core_agree_with_the_python_reference(core_library, project_fmus):
    from fmu_controller.controller_spec import config_from_parameters, default_parameters, supervisor_from_parameters
    from fmu_controller.core_controller import CoreController
    from fmu_controller.mpc import MpcController
    from fmu_controller.tendon_mpc_fmu import _DATA
    from fmu_controller.torque_model import TorqueModel
    from plant_models import kinematics as K
    from plant_models.transmission import TendonPlant

    parameters = dict(load_system(system_path(2), fmu_dir=project_fmus).component("controller").parameters)
    values = {**default_parameters(), **parameters}
    config = config_from_parameters(values)
    start = K.inverse_kinematics(config.path.point(0.0))
    core = CoreController(parameters, library=core_library, theta0=start)
    reference = MpcController(config, TorqueModel.load(_DATA / "torque_ann.npz"),
                              supervisor=supervisor_from_parameters(values))
    plants = [TendonPlant(theta0=start), TendonPlant(theta0=start)]
    states = [(p.theta.copy(), p.theta_dot.copy()) for p in plants]
    echo, worst = [-1, -1], 0.0
    for k in range(3000):
        (th_c, v_c), (th_r, v_r) = states
        c = core.step(th_c, v_c, applied_step=echo[0])
        r = reference.step(th_r, v_r, applied_step=echo[1], applied_point=0, step_index=k)
        assert c.status == r.status and c.cmd_step == r.cmd_step, f"step {k}"
        worst = max(worst, float(np.max(np.abs(c.theta_rad - r.command.theta_rad))))
        assert worst <= AGREEMENT_RAD, f"step {k}: {worst:.3g} rad"
        outs = [plants[0].step(c.theta_rad, c.theta_dot_rad_s), plants[1].step(r.command.theta_rad,
                                                                                 r.command.theta_dot_rad_s)]
        states = [(o.theta, o.theta_dot) for o in outs]
        echo = [c.cmd_step, r.cmd_step]
    assert c.xi > 0.45 and abs(c.xi - r.xi) <= 1e-9  # half of the path in 30 s, as test 2 does


def test_both_controller_fmus_give_the_same_outputs_through_the_master(both_runs):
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
