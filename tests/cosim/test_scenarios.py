"""The seven system TOMLs encode the paper's Table II and start the plant on the path."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from cosim.core.errors import ConfigError
from cosim.paper.scenarios import (CONTROLLER_FMU, PLANT_FMU, paper_table2, paper_test, read_table2, start_posture_error_m,
                             system_path, system_toml)
from plant_models.kinematics import path_point, tip_position_np
from plant_models.params import MOTOR_NAMES, THETA_MAX_RAD

TESTS = [1, 2, 3, 4, 5, 6, 7]


def _doc(test: int) -> dict:
    return tomllib.loads(system_path(test).read_text())


def test_the_table_is_the_papers():
    rows = paper_table2()
    assert [r.test for r in rows] == TESTS
    assert [r.T_s for r in rows] == [30, 30, 30, 30, 30, 15, 15]
    assert [r.tau_bound_mNm for r in rows] == [1.0, 1.0, 0.5, 0.5, 0.5, 0.5, 0.5]
    assert [r.vel_bound_rad_s for r in rows] == [10, 100, 100, 10, 10, 10, 10]
    assert [r.s_ref for r in rows] == [1.0, 1.0, 1.0, 1.0, 0.85, 0.85, 1.0]
    assert paper_test(6).T_act_s == 20.9 and paper_test(2).tau_abs_max_mNm == 1.0004
    with pytest.raises(ConfigError, match="expected one of"):
        paper_test(8)


@pytest.mark.parametrize("test", TESTS)
def test_toml_encodes_the_table_row_exactly(test):
    doc, row = _doc(test), paper_test(test)
    assert set(doc["components"]) == {"controller", "plant"}
    assert doc["components"]["controller"]["fmu"] == CONTROLLER_FMU
    assert doc["components"]["plant"]["fmu"] == PLANT_FMU
    ctl = doc["components"]["controller"]["parameters"]
    assert ctl == {"T": row.T_s, "s_ref": row.s_ref, "tau_max": row.tau_bound_mNm,
                   "theta_dot_max": row.vel_bound_rad_s, "theta_ddot_max": row.acc_bound_rad_s2}
    assert all(isinstance(v, float) for v in ctl.values())  # Real parameters, never TOML integers
    assert doc["connections"] == [["plant.*", "controller.*"], ["controller.*", "plant.*"]]
    exp = doc["experiment"]
    assert exp["order"] == ["controller", "plant"] and exp["stop_when"] == "controller.xi >= 1"
    # long enough for xi to reach 1 at the slowest expected speed, with room beyond the paper's T_act
    assert exp["stop_time_s"] >= 1.6 * row.T_s / row.s_ref and exp["stop_time_s"] > 1.15 * row.T_act_s
    assert doc["report"] == {"kind": "tracking", "test": test}
    assert system_path(test).read_text() == system_toml(test)  # generated, not edited by hand


@pytest.mark.parametrize("test", TESTS)
def test_start_posture_puts_the_tip_on_the_first_path_point(test):
    plant = _doc(test)["components"]["plant"]["parameters"]
    theta0 = np.array([plant[f"theta0_{m}"] for m in MOTOR_NAMES])
    assert set(plant) == {f"theta0_{m}" for m in MOTOR_NAMES}
    assert np.linalg.norm(tip_position_np(theta0) - path_point(0.0)) < 1e-6
    assert start_posture_error_m(theta0) < 1e-6
    assert np.all(np.abs(theta0) < np.array(THETA_MAX_RAD))


def test_a_bad_table_file_is_rejected(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("test,T_s\n1,30\n")
    with pytest.raises(ConfigError, match="expected columns"):
        read_table2(path)
    good = system_path(1).parent.parent / "cosim" / "paper" / "data" / "paper_table2.csv"
    lines = good.read_text().splitlines()
    path.write_text("\n".join(lines[:2] + [lines[1]]) + "\n")
    with pytest.raises(ConfigError, match="each test once"):
        read_table2(path)
    path.write_text("\n".join(lines[:1] + [lines[1].replace(",30,", ",-30,", 1)]) + "\n")
    with pytest.raises(ConfigError, match="T_s"):
        read_table2(path)


@pytest.mark.parametrize("test", TESTS)
def test_systems_load_against_the_built_fmus(test, project_fmus):
    from cosim.core.system import load_system

    system = load_system(system_path(test), fmu_dir=project_fmus)
    assert system.experiment.stop_when is not None and system.report.test == test
    names = {str(c.target) for c in system.connections}
    assert {f"plant.theta_cmd_{m}" for m in MOTOR_NAMES} <= names
    assert {f"controller.theta_{m}" for m in MOTOR_NAMES} <= names
