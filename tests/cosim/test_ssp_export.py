"""The SSP export: the archive fmpy.ssp reads, its parameter set, its HIL variant, and its runs.

fmpy.ssp's ``simulate_ssp`` steps as a Jacobi master from connectors at 0.0; the project's master
does the same with ``coupling = "jacobi"``, and the tests require the two runs to be equal. The
same archive stepped Gauss–Seidel from the outputs after initialization (``replay_ssp``, with
fmpy.ssp's own reader and component functions) gives the master's default run. The zero start
is harmless: 0.0 reads as ``state_valid`` / ``cmd_valid`` false, so the robot holds and the
controller waits. Every FMU-loading run happens in a child process.
"""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.fmu_build import REPO_ROOT
from cosim.isolation import run_in_subprocess
from cosim.scenarios import system_path
from cosim.ssp_export import (HIL_SSD_NAME, REALTIME_ANNOTATION, SSD_NAME, SspExportError, bound_parameter_set,
                              export_ssp, hil_variant, replay_ssp, simulate_with_fmpy)
from cosim.system import COUPLINGS
from cosim.system import load_system
from plant_models.contract import PLANT_INPUTS, PLANT_OUTPUTS
from cosim.tracking_report import read_trajectory
from plant_models.params import MOTOR_NAMES

STOP_S = 1.0
THETA = [f"plant.theta_{m}" for m in MOTOR_NAMES]
COMPARED = THETA + ["plant.tip_x", "plant.tip_y", "plant.tip_z", "controller.xi", "controller.cmd_valid"]


@pytest.fixture(scope="module")
def ssp(project_fmus, tmp_path_factory):
    return export_ssp(tmp_path_factory.mktemp("ssp") / "TendonMpc.ssp", test=2, fmu_dir=project_fmus)


def _pairs(system):
    return {(str(c.source), str(c.target)) for c in system.connections}


def test_archive_holds_both_ssds_the_fmus_and_the_parameter_set(ssp):
    with zipfile.ZipFile(ssp.path) as zf:
        names = set(zf.namelist())
    assert {SSD_NAME, HIL_SSD_NAME, "resources/test2.ssv", "resources/test2-hil.ssv", "resources/TendonMpc.fmu",
            "resources/MicroIgesPlant.fmu", "resources/HilAdapter.fmu"} == names


def test_fmpy_reads_the_scenario_connections_and_parameters(ssp, project_fmus):
    from fmpy.ssp.ssd import read_ssd  # validates against the SSP 1.0 schema

    system = load_system(system_path(2), fmu_dir=project_fmus)
    ssd = read_ssd(str(ssp.path))
    comps = {c.name: c.source for c in ssd.system.elements}
    assert comps == {"controller": "resources/TendonMpc.fmu", "plant": "resources/MicroIgesPlant.fmu"}
    read = {(f"{c.startElement}.{c.startConnector}", f"{c.endElement}.{c.endConnector}")
            for c in ssd.system.connections}
    # every contract output to the controller (16 measured, the echo, state_valid) and every contract
    # input from it (the command, the streamed plan, brake_decel, cmd_step, cmd_valid)
    contract = len(PLANT_OUTPUTS) + len(PLANT_INPUTS)
    assert read == _pairs(system) and len(read) == contract == ssp.connections
    expected = {f"{c.name}.{k}": float(v) for c in system.components for k, v in c.parameters.items()}
    got = {p.name: float(p.value) for p in bound_parameter_set(ssp.path).parameters}
    assert got == expected and got["controller.theta_dot_max"] == 100.0  # test 2's bound


def test_hil_variant_is_the_shipped_hil_system(ssp, project_fmus):
    from lxml import etree
    from fmpy.ssp.ssd import ns, validate_tree

    with zipfile.ZipFile(ssp.path) as zf:
        root = etree.fromstring(zf.read(HIL_SSD_NAME))
    validate_tree(root, "SystemStructureDescription.xsd")
    plant = root.find("ssd:System/ssd:Elements/ssd:Component[@name='plant']", namespaces=ns)
    assert plant.get("source") == "resources/HilAdapter.fmu"
    types = [a.get("type") for a in plant.findall("ssd:Annotations/ssc:Annotation", namespaces=ns)]
    assert types == [REALTIME_ANNOTATION]
    read = {(f"{c.get('startElement')}.{c.get('startConnector')}", f"{c.get('endElement')}.{c.get('endConnector')}")
            for c in root.findall("ssd:System/ssd:Connections/ssd:Connection", namespaces=ns)}
    shipped = load_system(REPO_ROOT / "systems" / "test2_hil.toml", fmu_dir=project_fmus)
    assert read == _pairs(shipped)
    derived = hil_variant(system_path(2), fmu_dir=project_fmus)
    assert derived.component("plant").parameters == shipped.component("plant").parameters
    assert derived.component("controller").parameters == shipped.component("controller").parameters
    assert shipped.component("controller").parameters["measurement_delay"] == 1  # the robot's tick
    assert derived.realtime and shipped.realtime


def test_unknown_scenario_is_rejected(tmp_path, project_fmus):
    with pytest.raises(SspExportError, match="--test 99"):
        export_ssp(tmp_path / "x.ssp", test=99, fmu_dir=project_fmus)


def test_cli_export_ssp(tmp_path, project_fmus):
    from cosim.cli import main

    out = tmp_path / "cli.ssp"
    assert main(["export-ssp", "--test", "6", "--out", str(out), "--fmu-dir", str(project_fmus)]) == 0
    assert zipfile.is_zipfile(out)
    assert {p.name: float(p.value) for p in bound_parameter_set(out).parameters}["controller.T"] == 15.0


def _master_run(out: Path, project_fmus: Path, coupling: str):
    subprocess.run([sys.executable, "-m", "cosim", "run", str(system_path(2)), "--stop-time", str(STOP_S),
                    "--coupling", coupling, "--out", str(out), "--fmu-dir", str(project_fmus), "--quiet"],
                   cwd=REPO_ROOT, check=True, timeout=120)
    return read_trajectory(out / "trajectory.csv")


def test_fmpy_simulates_it_and_the_master_run_matches(ssp, project_fmus, tmp_path):
    master = {c: _master_run(tmp_path / c, project_fmus, c) for c in COUPLINGS}
    stock = run_in_subprocess(simulate_with_fmpy, ssp.path, STOP_S, names=COMPARED)
    gauss_seidel = run_in_subprocess(replay_ssp, ssp.path, STOP_S, names=COMPARED)

    n = int(round(STOP_S / 0.01))
    assert len(stock["time"]) == n == master["jacobi"].n_rows - 1 == len(gauss_seidel["time"])
    for name in COMPARED:
        # master row k+1 = after step k = fmpy row k
        np.testing.assert_allclose(stock[name], master["jacobi"].columns[name][1:], rtol=0, atol=1e-12,
                                   err_msg=f"{name}: stock simulate_ssp against the master's Jacobi run")
        np.testing.assert_allclose(gauss_seidel[name], master["gauss-seidel"].columns[name][1:], rtol=0,
                                   atol=1e-9, err_msg=f"{name}: the archive stepped Gauss-Seidel against the master")
    # fmpy applied the bound parameters, and its zero start moved nothing: in step 0 the controller
    # saw state_valid false and sent no command, the robot saw cmd_valid false and held theta0.
    theta0 = {p.name.removeprefix("plant.theta0_"): float(p.value) for p in bound_parameter_set(ssp.path).parameters
              if p.name.startswith("plant.theta0_")}
    for m in MOTOR_NAMES:
        assert abs(stock[f"plant.theta_{m}"][0] - theta0.get(m, 0.0)) < 1e-9
    assert stock["controller.cmd_valid"][:2] == [0.0, 1.0] and stock["controller.xi"][0] == 0.0
    assert stock["controller.xi"][-1] > 0.0  # and then it tracks, one step behind the Gauss-Seidel run
