"""TendonMpcNative3.fmu, the FMI 3.0 variant: valid for fmpy, the FMI 2.0 FMU's variables as arrays
(one table), only fmi3 functions exported, its licence texts, and the FMI 2.0 FMU's answers through
the master (a short window of test 2; the full 30 s is measured in docs/pages/explanation/measurements.md).

Cost: one FMI 3.0 build in the session (conftest, ~20 s on 2 cores) and two 1 s runs (~3 s).
"""

from __future__ import annotations

import subprocess
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.core.interface import read_interface
from cosim.core.master import run_system
from cosim.core.system import load_system
from cosim.paper.scenarios import system_path
from cosim.paper.trajectory import read_trajectory

AGREEMENT_RAD = 1e-9
TIMED = ("controller.solve_time", "controller.qp_time")


def _md(fmu: Path) -> ET.Element:
    with zipfile.ZipFile(fmu) as zf:
        return ET.fromstring(zf.read("modelDescription.xml"))


def test_fmpy_validates_it(native3_fmu):
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(native3_fmu)) == []
    assert _md(native3_fmu).get("fmiVersion") == "3.0"


def test_arrays_carry_the_fmi2_scalars(native3_fmu, native_fmu):
    md = _md(native3_fmu)
    dims = {v.get("name"): [int(d.get("start")) for d in v.iterfind("Dimension")] for v in md.find("ModelVariables")}
    assert dims["theta"] == [5] and dims["tau"] == [6] and dims["theta_cmd"] == [5] and dims["p_ref"] == [3]
    assert dims["plan_theta"] == [16, 5] and dims["plan_theta_dot"] == [16, 5]
    assert dims["tau_max"] == [] and dims["model_file"] == []
    three, two = read_interface(native3_fmu), read_interface(native_fmu)
    assert set(three.variables) - set(two.variables) == {"time"}
    assert set(two.variables) <= set(three.variables)
    for name, v2 in two.variables.items():
        v3 = three.variables[name]
        assert (v3.type, v3.causality, v3.variability, v3.unit, v3.start) == (
            v2.type, v2.causality, v2.variability, v2.unit, v2.start), name
    # a plan point's element: row j - 1, column the motor (row-major, as the FMI 2.0 references run)
    assert three.variables["plan_theta_e1_2"].element == 5 + 1
    assert three.variables["plan_theta_e1_2"].value_reference == two.variables["plan_theta_R_1"].value_reference
    assert three.variables["tau_max"].value_reference == two.variables["tau_max"].value_reference


def test_exports_only_fmi3_and_ships_the_licences(native3_fmu, tmp_path):
    with zipfile.ZipFile(native3_fmu) as zf:
        zf.extractall(tmp_path)
        names = zf.namelist()
    assert "binaries/x86_64-linux/TendonMpcNative3.so" in names
    licence = (tmp_path / "documentation" / "licenses" / "fmi-headers-LICENSE.txt").read_text()
    assert "Modelica Association" in licence and "Redistributions in binary form" in licence
    lib = tmp_path / "binaries" / "x86_64-linux" / "TendonMpcNative3.so"
    done = subprocess.run(["nm", "-D", "--defined-only", str(lib)], capture_output=True, text=True)
    exported = [line.split()[-1] for line in done.stdout.splitlines()]
    assert "fmi3DoStep" in exported and all(n.startswith("fmi3") for n in exported), exported


def _run(fmu_dir: Path, out: Path, fmu: str, stop_time_s: float):
    system = load_system(system_path(2), fmu_dir=fmu_dir, stop_time_s=stop_time_s, fmus={"controller": fmu})
    result = run_system(system, out)
    assert result.status == "completed"
    return read_trajectory(result.csv_path)


@pytest.fixture(scope="module")
def both_runs(native_fmu, native3_fmu, project_fmus, tmp_path_factory):
    out = tmp_path_factory.mktemp("fmi3_agreement")
    return (_run(project_fmus, out / "fmi2", "TendonMpcNative.fmu", 1.0),
            _run(project_fmus, out / "fmi3", "TendonMpcNative3.fmu", 1.0))


def test_the_master_runs_it_with_the_fmi2_fmus_answers(both_runs):
    fmi2, fmi3 = both_runs
    assert len(fmi2.columns["controller.xi"]) == len(fmi3.columns["controller.xi"]) == 101
    assert set(fmi2.columns) == set(fmi3.columns)
    worst = {k: float(np.max(np.abs(np.asarray(fmi2.columns[k], float) - np.asarray(fmi3.columns[k], float))))
             for k in fmi2.columns if k not in TIMED}
    angles = {k: v for k, v in worst.items() if "theta" in k}
    assert len(angles) > 150 and max(angles.values()) <= AGREEMENT_RAD, max(angles.items(), key=lambda kv: kv[1])
    assert max(worst.values()) <= AGREEMENT_RAD, max(worst.items(), key=lambda kv: kv[1])
    assert fmi2.text == fmi3.text
    # the window did something: the tool moved and the controller planned every step
    assert float(np.ptp(np.asarray(fmi3.columns["plant.theta_W"], float))) > 0.01
    assert bool(np.all(np.asarray(fmi3.columns["controller.cmd_valid"], float)[1:] == 1))
