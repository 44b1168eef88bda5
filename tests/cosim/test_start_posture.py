"""The start posture the system loader gives a plant from its controller's path, the warning for a
given one that is off the path, the relative path_file, and short closed loops on the two
scenarios beyond the paper (through the FMUs): no start transient, every command inside its bounds."""

from __future__ import annotations

import json
import logging
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from cosim.core.errors import ConfigError, RunFailed
from cosim.core.master import run_system
from cosim.core.paths import REPO_ROOT
from cosim.core.system import load_system
from cosim.paper.trajectory import read_trajectory
from plant_models.kinematics import tip_position_np
from plant_models.params import MOTOR_NAMES, THETA_MAX_RAD
from plant_models.paths.reach import start_posture
from plant_models.paths.spec import build_path, spec_from_parameters
from plant_models.paths.trig import Circle

SYSTEMS = REPO_ROOT / "systems"
START = [f"theta0_{m}" for m in MOTOR_NAMES]


def _copy(tmp_path, name: str, *, keep_theta0: bool = True, extra: str = "") -> object:
    """systems/<name> in ``tmp_path`` (with its waypoint file), optionally without theta0_* lines,
    ``extra`` appended to the controller's parameters."""
    text = (SYSTEMS / name).read_text()
    if not keep_theta0:
        text = "\n".join(line for line in text.splitlines() if not line.startswith("theta0_")) + "\n"
    if extra:
        text = text.replace("[components.controller.parameters]\n", "[components.controller.parameters]\n" + extra)
    path = tmp_path / name
    path.write_text(text)
    for csv in SYSTEMS.glob("*.csv"):
        shutil.copy(csv, tmp_path / csv.name)
    return path


def _plant_start(system) -> np.ndarray:
    params = system.component("plant").parameters
    return np.array([params[n] for n in START])


def test_a_plant_without_theta0_starts_at_the_controllers_posture_of_the_path_start(project_fmus, tmp_path):
    system = load_system(_copy(tmp_path, "test1.toml", keep_theta0=False, extra="path_radius = 0.010\n"),
                         fmu_dir=project_fmus)
    theta0 = _plant_start(system)
    circle = Circle(0.010, 0.0514, 4 * np.pi)
    np.testing.assert_array_equal(theta0, start_posture(circle))  # the controller's table's first entry
    assert np.linalg.norm(tip_position_np(theta0) - circle.point(0.0)) < 1e-9


def test_a_given_theta0_off_the_path_start_is_kept_with_a_warning_giving_the_distance(project_fmus, tmp_path,
                                                                                      caplog):
    # test 1's posture is the 15 mm circle's: on a 10 mm circle it starts 5 mm off
    path = _copy(tmp_path, "test1.toml", extra="path_radius = 0.010\n")
    with caplog.at_level(logging.WARNING, logger="cosim.core.start_posture"):
        system = load_system(path, fmu_dir=project_fmus)
    assert _plant_start(system)[1] == 3.646162975  # as given
    [record] = caplog.records
    assert "plant: theta0_* puts the tip 5 mm from the start of controller's path" in record.getMessage()
    assert system.warnings == (record.getMessage(),)  # kept with the system, for run.json
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="cosim.core.start_posture"):
        load_system(_copy(tmp_path, "test1.toml"), fmu_dir=project_fmus)  # on its own path: silent
    assert caplog.records == []


def test_the_start_warning_is_kept_in_run_json(project_fmus, tmp_path):
    system = load_system(_copy(tmp_path, "test1.toml", extra="path_radius = 0.010\n"), fmu_dir=project_fmus,
                         stop_time_s=0.05)
    with pytest.raises(RunFailed, match="supervised stop: tracking error 5 mm"):  # 5 mm off: stopped, not followed
        run_system(system, tmp_path / "out")
    doc = json.loads((tmp_path / "out" / "run.json").read_text())
    assert doc["status"] != "running" and len(doc["warnings"]) == 1 and "5 mm" in doc["warnings"][0]
    on_path = load_system(_copy(tmp_path, "test1.toml"), fmu_dir=project_fmus, stop_time_s=0.05)
    run_system(on_path, tmp_path / "out2")
    assert "warnings" not in json.loads((tmp_path / "out2" / "run.json").read_text())


def test_a_relative_path_file_is_relative_to_the_system_file(project_fmus, tmp_path, monkeypatch):
    monkeypatch.chdir(REPO_ROOT)  # not where the system file is
    system = load_system(_copy(tmp_path, "suture_zigzag.toml"), fmu_dir=project_fmus)
    assert system.component("controller").parameters["path_file"] == str(tmp_path / "suture_zigzag.csv")
    theta0 = _plant_start(system)
    assert np.linalg.norm(tip_position_np(theta0) - (0.015, -0.009, 0.0514)) < 1e-9  # the file's first point


def test_a_path_the_loader_cannot_build_is_a_problem_of_the_system_file(project_fmus, tmp_path):
    # 1 cm corners do not fit on the zig-zag's 6.7 mm segments: refused at load, naming the parameter
    with pytest.raises(ConfigError, match=r"components\.controller: parameter corner_radius: path_corner_radius_m: "
                                          r"expected at most "):
        load_system(_copy(tmp_path, "suture_zigzag.toml"), fmu_dir=project_fmus,
                    overrides=["controller.corner_radius=0.01"])


def _square(tmp_path, start, name="square.csv") -> object:
    """The 12 mm square of corner radius 2 mm about (1, 2) mm at z = 51 mm, its file starting at corner ``start`` (mm)."""
    loop = [(-5, -4), (7, -4), (7, 8), (-5, 8)]
    i = loop.index(start)
    rows = loop[i:] + loop[:i] + [start]
    (tmp_path / name).write_text("x [m],y [m],z [m]\n" + "".join(f"{x / 1000},{y / 1000},0.051\n" for x, y in rows))
    return tmp_path / name


def _square_system(tmp_path, csv_name: str, shape_line: str = 'path_shape = "polyline"\n') -> object:
    text = (SYSTEMS / "test1.toml").read_text()
    text = "\n".join(line for line in text.splitlines() if not line.startswith("theta0_")) + "\n"
    text = text.replace("[components.controller.parameters]\n",
                        f"[components.controller.parameters]\n{shape_line}path_file = \"{csv_name}\"\n")
    path = tmp_path / "square.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("corner", [(-5, -4), (7, -4), (7, 8), (-5, 8)])
def test_the_rounded_square_starts_on_its_path_from_every_corner(project_fmus, tmp_path, corner):
    _square(tmp_path, corner)
    system = load_system(_square_system(tmp_path, "square.csv"), fmu_dir=project_fmus)
    theta0 = _plant_start(system)
    params = system.component("controller").parameters
    path = build_path(spec_from_parameters({**params, "path_shape": "polyline"}))
    assert np.linalg.norm(tip_position_np(theta0) - path.point(0.0)) < 1e-9
    assert np.all(np.abs(theta0) <= 0.95 * np.array(THETA_MAX_RAD) + 1e-12)


def test_a_path_file_without_path_shape_is_a_waypoints_path(project_fmus, tmp_path):
    _square(tmp_path, (-5, -4))
    system = load_system(_square_system(tmp_path, "square.csv", shape_line=""), fmu_dir=project_fmus)
    params = system.component("controller").parameters
    assert params["path_shape"] == "waypoints" and params["path_file"] == str((tmp_path / "square.csv").resolve())
    path = build_path(spec_from_parameters(params))
    assert np.linalg.norm(tip_position_np(_plant_start(system)) - path.point(0.0)) < 1e-9


def test_a_path_file_with_a_circle_is_refused_saying_so(project_fmus, tmp_path):
    _square(tmp_path, (-5, -4))
    with pytest.raises(ConfigError) as info:
        load_system(_square_system(tmp_path, "square.csv", shape_line='path_shape = "circle"\n'), fmu_dir=project_fmus)
    assert ("components.controller: parameter path_file: path_file = 'square.csv' is given with path_shape = "
            "'circle': a file gives the points of a path_shape in ['polyline', 'waypoints']") in str(info.value)


@pytest.mark.parametrize("text, words", [
    ("x [m],y [m]\n0.015,0\n0.012,0.003\n", "row 1: expected a column 'z [m]'"),
    ("x [m],y [m],z [m]\n0.015,0,0.0514\n0.012,nan,0.0514\n", "row 3, column 'y [m]': expected a finite number"),
    ("x [m],y [m],z [m]\n0.012,0,0.0514\n0.012,0,0.053\n0.012,0,0.058\n", "expected a path inside the workspace"),
])
def test_a_bad_path_file_is_refused_at_load_with_exit_2_and_no_report(project_fmus, tmp_path, text, words):
    (tmp_path / "bad.csv").write_text(text)
    system = _square_system(tmp_path, "bad.csv", shape_line="")
    with pytest.raises(ConfigError, match=re.escape(words)):
        load_system(system, fmu_dir=project_fmus)
    done = subprocess.run([sys.executable, "-m", "cosim", "run", str(system), "--fmu-dir", str(project_fmus),
                           "--out", str(tmp_path / "out"), "--quiet"], capture_output=True, text=True,
                          cwd=REPO_ROOT, timeout=600)
    assert done.returncode == 2, done.stderr
    assert words in done.stderr and "tracking report" not in done.stdout + done.stderr
    assert not (tmp_path / "out").exists()  # no run started


@pytest.mark.parametrize("name", ["ellipse_offcentre.toml", "suture_zigzag.toml"])
def test_a_short_closed_loop_on_a_path_beyond_the_paper_starts_on_it_inside_every_bound(project_fmus, tmp_path,
                                                                                     name):
    system = load_system(_copy(tmp_path, name), fmu_dir=project_fmus, stop_time_s=3.0)
    result = run_system(system, tmp_path / "out")
    assert result.status.startswith("completed")
    traj = read_trajectory(tmp_path / "out" / "trajectory.csv")
    theta = traj.stack([f"plant.theta_{m}" for m in MOTOR_NAMES])
    p_ref = traj.stack([f"controller.p_ref_{a}" for a in "xyz"])
    assert np.linalg.norm(tip_position_np(theta[0]) - p_ref[0]) < 1e-4  # t = 0: no start transient
    cmd = traj.stack([f"controller.theta_cmd_{m}" for m in MOTOR_NAMES])
    vel = traj.stack([f"controller.theta_dot_cmd_{m}" for m in MOTOR_NAMES])
    acc = traj.stack([f"controller.theta_ddot_cmd_{m}" for m in MOTOR_NAMES])
    tol = 1e-9
    assert np.all(np.abs(cmd) <= np.array(THETA_MAX_RAD) + tol)
    assert np.all(np.abs(vel) <= 10.0 + tol) and np.all(np.abs(acc) <= 10.0 + tol)
    status = traj.stack(["controller.status"])
    assert np.all(status[1:] == 0)  # every step solved: the bounds held by the plan, not by a fallback
    assert traj.stack(["controller.xi"])[-1, 0] > 0.03  # it moved along the path
    assert np.abs(tip_position_np(theta) - p_ref).max() < 2e-3  # the supervisor's limit
