"""The Python API on the controller core (fmu_controller/core_controller.py): the core's step with
the FMU's parameters, checked against the Python reference controller and on bad input."""

from __future__ import annotations

import numpy as np
import pytest

from fmu_controller.controller_spec import config_from_parameters, default_parameters
from fmu_controller.core_controller import CoreController
from fmu_controller.errors import MpcConfigError, MpcInputError
from fmu_controller.mpc import MpcController
from fmu_controller.mpc_build import configured_posture_table
from fmu_controller.mpc_result import MpcStatus
from fmu_controller.torque_model import TorqueModel
from fmu_controller.tendon_mpc_fmu import _DATA


def test_it_plans_as_the_python_reference_step_for_step(core_library):
    parameters = {"T": 20.0, "tau_max": 0.8}
    config = config_from_parameters({**default_parameters(), **parameters})
    start = configured_posture_table(config)[0]
    core = CoreController(parameters, library=core_library, theta0=start)
    reference = MpcController(config, TorqueModel.load(_DATA / "torque_ann.npz"))
    theta, speed, echo = start.copy(), np.zeros(5), -1
    for k in range(25):
        c = core.step(theta, speed, applied_step=echo)
        r = reference.step(theta, speed, applied_step=echo, applied_point=0, step_index=k)
        assert c.status == r.status and c.cmd_step == r.cmd_step == k and c.command_valid
        np.testing.assert_allclose(c.theta_rad, r.command.theta_rad, rtol=0, atol=1e-9, err_msg=f"step {k}")
        np.testing.assert_allclose(c.stream_theta_rad, r.stream_theta_rad[1:], rtol=0, atol=1e-9)
        assert abs(c.xi - r.xi) <= 1e-12 and c.solve_time_s > 0.0
        theta, speed, echo = c.theta_rad, c.theta_dot_rad_s, c.cmd_step
    assert core.brake_decel == reference.brake_decel and core.fault_reason == ""


def test_a_rejected_parameter_and_an_unknown_name_are_configuration_errors(core_library):
    with pytest.raises(MpcConfigError, match=r"^parameter tau_max: .*-1\.0"):
        CoreController({"tau_max": -1.0}, library=core_library)
    with pytest.raises(MpcConfigError, match=r"expected names of the controller's parameters, got \['tau_maxx'\]"):
        CoreController({"tau_maxx": 1.0}, library=core_library)


def test_garbage_is_a_status_and_a_wrong_shape_an_error(core_library):
    core = CoreController(library=core_library, theta0=np.zeros(5))
    first = core.step(np.zeros(5), np.zeros(5))
    bad = core.step(np.full(5, np.nan), np.zeros(5), applied_step=first.cmd_step)
    assert bad.status == MpcStatus.INPUT_INVALID and np.all(np.isfinite(bad.theta_rad))
    with pytest.raises(MpcInputError, match=r"expected shape \(5,\), got \(4,\)"):
        core.step(np.zeros(4), np.zeros(5))
