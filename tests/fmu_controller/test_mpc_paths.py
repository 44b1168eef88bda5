"""The MPC on paths beyond the paper's circle: it tracks them, its exact NLP agrees with the
Gauss-Newton QPs, an unreachable point and a bad waypoint file are configuration errors that name
where they are."""

from __future__ import annotations

import numpy as np
import pytest

from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc import MpcController, posture_table
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_result import MpcStatus
from fmu_controller.torque_model import TorqueModel
from plant_models import kinematics as K
from plant_models.paths.errors import PathReachError

MODEL = TorqueModel.random(0)
# As in test_mpc: loose bounds and weak torque and posture terms for the random stand-in model.
LOOSE = dict(theta_dot_max_rad_s=100.0, theta_ddot_max_rad_s2=100.0, tau_max_mnm=4.3, w_t=1e-2, posture_weight=1e2)
ZIGZAG = [(0.015, -0.009), (0.009, -0.006), (0.015, -0.003), (0.009, 0.0), (0.015, 0.003)]


def waypoint_file(tmp_path, points, name="path.csv"):
    path = tmp_path / name
    path.write_text("x [m],y [m],z [m]\n" + "".join(f"{x!r},{y!r},{z!r}\n" for x, y, z in points))
    return str(path)


def paths(tmp_path) -> dict[str, dict]:
    file = waypoint_file(tmp_path, [(x, y, 0.0514) for x, y in ZIGZAG])
    return {"ellipse": dict(path_shape="ellipse", path_ellipse_centre_m=(0.002, -0.0015, 0.0514),
                            path_ellipse_axes_m=(0.015, 0.011), path_ellipse_heading_rad=0.5,
                            path_ellipse_tilt_rad=0.15),
            "polyline": dict(path_shape="polyline", path_file=file, path_corner_radius_m=0.0015),
            "waypoints": dict(path_shape="waypoints", path_file=file)}


@pytest.mark.parametrize("kind", ["ellipse", "polyline", "waypoints"])
def test_tracks_a_path_beyond_the_circle_within_a_millimetre_or_so_with_loose_bounds(tmp_path, kind):
    ctl = MpcController(MpcConfig(path_period_s=10.0, **LOOSE, **paths(tmp_path)[kind]), MODEL)
    theta, v = posture_table(ctl.config.path)[0].copy(), np.zeros(5)
    assert np.linalg.norm(K.tip_position_np(theta) - ctl.config.path.point(0.0)) < 1e-9
    errors = []
    for _ in range(300):  # a double-integrator plant: the command is the next state
        r = ctl.step(theta, v)
        assert r.status == MpcStatus.OK
        theta, v = r.command.theta_rad.copy(), r.command.theta_dot_rad_s.copy()
        errors.append(np.abs(K.tip_position_np(theta) - ctl.config.path.point(r.xi)).max())
    assert ctl.xi > 0.05  # it went along (measured 0.08-0.13 of the path in these 3 s), not waited
    assert max(errors) < 1.5e-3  # measured 0.7-1.1 mm, the largest while it gets up to speed


def test_gauss_newton_iterations_converge_to_the_nlp_solution_on_a_waypoint_path(tmp_path):
    kw = dict(LOOSE, w_t=1.0, **paths(tmp_path)["waypoints"])
    rti = MpcController(MpcConfig(rti_iterations=15, **kw), MODEL)
    nlp = MpcController(MpcConfig(solver_mode="nlp", **kw), MODEL)  # the path's casadi (MX) form
    theta = posture_table(rti.config.path)[0] + np.array([0.3, -0.05, 0.05, 0.1, -0.1])
    state = (theta, np.array([0.5, -0.2, 0.1, 0.3, 0.2]))
    r_rti, r_nlp = rti.step(*state), nlp.step(*state)
    assert r_nlp.status == MpcStatus.OK and r_rti.status == MpcStatus.OK
    gap = np.max(np.abs(r_rti.plan.theta_ddot_rad_s2 - r_nlp.plan.theta_ddot_rad_s2))
    assert gap < 1e-4 * max(1.0, np.max(np.abs(r_nlp.plan.theta_ddot_rad_s2)))


def test_an_unreachable_point_names_the_first_xi_and_its_point(tmp_path):
    # up the side of the workspace: the straight tool reaches z = 56 mm on its axis, not 12 mm off it
    file = waypoint_file(tmp_path, [(0.012, 0.0, 0.0514), (0.012, 0.0, 0.0530), (0.012, 0.0, 0.0580)])
    config = MpcConfig(path_shape="waypoints", path_file=file)
    with pytest.raises(MpcConfigError) as info:
        MpcController(config, MODEL)
    cause = info.value.__cause__
    assert isinstance(cause, PathReachError) and 0.0 < cause.xi < 1.0
    assert str(info.value).startswith(f"path_file: expected a path inside the workspace (every point reachable "
                                      f"within the motor bounds), got path_file = {file!r}: P_d(xi = {cause.xi:.6g}) = ")
    np.testing.assert_allclose(cause.point_m, config.path.point(cause.xi), atol=1e-12)
    assert info.value.field == "path_file"
    before = np.linspace(0.0, 1.0, 161)[np.linspace(0.0, 1.0, 161) < cause.xi][-1]
    K.inverse_kinematics(config.path.point(before))  # the grid point before it is reached


def test_a_bad_waypoint_file_is_a_configuration_error_naming_file_row_and_column(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("x [m],y [m],z [m]\n0.015,0,0.0514\n0.012,inf,0.0514\n")
    with pytest.raises(MpcConfigError, match=rf"^path_file: file {bad}, row 3, column 'y \[m\]': expected a finite "
                                             rf"number, got 'inf'$") as info:
        MpcConfig(path_shape="waypoints", path_file=str(bad))
    assert info.value.field == "path_file"


def test_a_path_field_error_keeps_the_field_and_the_entry():
    with pytest.raises(MpcConfigError, match=r"path_ellipse_axes_m\[1\]: expected a finite number > 0") as info:
        MpcConfig(path_ellipse_axes_m=(0.01, 0.0))
    assert (info.value.field, info.value.index) == ("path_ellipse_axes_m", 1)
