"""The controller core against the Python reference controller, through the core's Python API
(``CoreController``, over the generated binding: no struct mirrored): the same FMU parameters on both sides, every path shape and
horizons 5 to 40, a closed loop with a lagging servo and the plant slot's echo. Each step's
status, command and streamed plan must agree (1e-9 rad; measured: 3e-13 on test 2 over 30 s).

The reference is ``fmu_controller.mpc.MpcController`` built from the same parameter values by
``controller_spec.config_from_parameters``; the core is TendonMpc.fmu's library. Horizons the
core was not built with (5, 40) are compiled on first use, as TendonMpc.fmu does.
"""

from __future__ import annotations

import numpy as np
import pytest

from fmu_controller.controller_spec import config_from_parameters, default_parameters, supervisor_from_parameters
from fmu_controller.core_controller import CoreController
from fmu_controller.mpc import MpcController
from fmu_controller.mpc_build import configured_posture_table
from fmu_controller.torque_model import TorqueModel
from fmu_controller.tendon_mpc_fmu import _DATA

STEPS = 40
TOL_RAD = 1e-9
ZIGZAG = [(0.015, -0.009), (0.009, -0.006), (0.015, -0.003), (0.009, 0.0), (0.015, 0.003)]


def _paths(tmp_path) -> dict[str, dict]:
    file = tmp_path / "zigzag.csv"
    file.write_text("x [m],y [m],z [m]\n" + "".join(f"{x!r},{y!r},0.0514\n" for x, y in ZIGZAG))
    return {"circle": {},
            "ellipse": dict(path_shape="ellipse", ellipse_x=0.002, ellipse_y=-0.0015, ellipse_z=0.0514,
                            ellipse_a=0.015, ellipse_b=0.011, ellipse_heading=0.5, ellipse_tilt=0.15),
            "polyline": dict(path_shape="polyline", path_file=str(file), corner_radius=0.0015),
            "waypoints": dict(path_shape="waypoints", path_file=str(file))}


CASES = [(shape, 10) for shape in ("circle", "ellipse", "polyline", "waypoints")] + [
    ("circle", n) for n in (5, 20, 30, 40)]


@pytest.mark.parametrize("shape, n", CASES, ids=[f"{s}-N{n}" for s, n in CASES])
def test_the_core_plans_as_the_python_reference_on_every_path_shape_and_horizon(core_library, tmp_path, shape, n):
    values = dict(default_parameters(), N=n, **_paths(tmp_path)[shape])
    config = config_from_parameters(values)
    reference = MpcController(config, TorqueModel.load(_DATA / "torque_ann.npz"),
                              supervisor=supervisor_from_parameters(values))
    start = configured_posture_table(config)[0]
    core = CoreController(values, library=core_library, theta0=start)
    theta, speed, echo = start.copy(), np.zeros(5), -1
    rng = np.random.default_rng(n)
    statuses = set()
    for k in range(STEPS):
        tau = rng.uniform(-0.3, 0.3, 6)
        c = core.step(theta, speed, tau_meas=tau, applied_step=echo)
        r = reference.step(theta, speed, tau_meas=tau, applied_step=echo, applied_point=0, step_index=k)
        where = f"{shape} N = {n}, step {k}"
        assert c.status == r.status and c.cmd_step == r.cmd_step, where
        statuses.add(int(r.status))
        np.testing.assert_allclose(c.theta_rad, r.command.theta_rad, rtol=0, atol=TOL_RAD, err_msg=where)
        np.testing.assert_allclose(c.theta_dot_rad_s, r.command.theta_dot_rad_s, rtol=0, atol=TOL_RAD,
                                   err_msg=where)
        np.testing.assert_allclose(c.stream_theta_rad, r.stream_theta_rad[1:], rtol=0, atol=TOL_RAD, err_msg=where)
        np.testing.assert_allclose(c.xi, r.xi, rtol=0, atol=1e-12, err_msg=where)
        # the servo lags the command a little: the next measurement is not the plan's own point
        theta = r.command.theta_rad - 0.05 * (r.command.theta_rad - theta)
        speed = 0.9 * r.command.theta_dot_rad_s
        echo = r.cmd_step
    assert statuses <= {0, 1, 2} and c.xi > 0.0
