"""The SSP export: the archive fmpy.ssp reads, its parameter set, its HIL variant, and its runs.

fmpy.ssp's ``simulate_ssp`` steps as a Jacobi master from connectors at 0.0, the project's master
as Gauss–Seidel from the outputs after initialization, so the two runs differ (measured: up to
6 rad on the wrist motor within 1 s). The tests pin the difference down to that alone:
``replay_ssp`` drives the same archive with fmpy.ssp's own reader and component functions and
reproduces ``simulate_ssp`` exactly with the Jacobi scheme, and the master's run exactly with
the Gauss–Seidel one. Every FMU-loading run happens in a child process.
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
from cosim.system import load_system
from cosim.tracking_report import read_trajectory
from plant_models.params import MOTOR_NAMES

STOP_S = 1.0
THETA = [f"plant.theta_{m}" for m in MOTOR_NAMES]


@pytest.fixture(scope="module")
def ssp(project_fmus, tmp_path_factory):
    return export_ssp(tmp_path_factory.mktemp("ssp") / "TendonMpc.ssp", test=2, fmu_dir=project_fmus)


def _pairs(system):
    return {(str(c.source), str(c.target)) for c in system.connections}


def test_archive_holds_both_ssds_the_fmus_and_the_parameter_set(ssp):
    with zipfile.ZipFile(ssp.path) as zf:
        names = set(zf.namelist())
    assert {SSD_NAME, HIL_SSD_NAME, "resources/test2.ssv", "resources/TendonMpc.fmu",
            "resources/MicroIgesPlant.fmu", "resources/HilAdapter.fmu"} == names


def test_fmpy_reads_the_scenario_connections_and_parameters(ssp, project_fmus):
    from fmpy.ssp.ssd import read_ssd  # validates against the SSP 1.0 schema

    system = load_system(system_path(2), fmu_dir=project_fmus)
    ssd = read_ssd(str(ssp.path))
    comps = {c.name: c.source for c in ssd.system.elements}
    assert comps == {"controller": "resources/TendonMpc.fmu", "plant": "resources/MicroIgesPlant.fmu"}
    read = {(f"{c.startElement}.{c.startConnector}", f"{c.endElement}.{c.endConnector}")
            for c in ssd.system.connections}
    assert read == _pairs(system) and len(read) == 26 == ssp.connections  # 16 measured, 10 commanded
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


def test_fmpy_simulates_it_and_the_master_run_matches(ssp, project_fmus, tmp_path):
    run_dir = tmp_path / "master"
    subprocess.run([sys.executable, "-m", "cosim", "run", str(system_path(2)), "--stop-time", str(STOP_S),
                    "--out", str(run_dir), "--fmu-dir", str(project_fmus), "--quiet"], cwd=REPO_ROOT, check=True,
                   timeout=120)
    master = read_trajectory(run_dir / "trajectory.csv")
    stock = run_in_subprocess(simulate_with_fmpy, ssp.path, STOP_S, names=THETA)
    jacobi = run_in_subprocess(replay_ssp, ssp.path, STOP_S, names=THETA, method="jacobi", start="zero")
    gauss_seidel = run_in_subprocess(replay_ssp, ssp.path, STOP_S, names=THETA)

    n = int(round(STOP_S / 0.01))
    assert len(stock["time"]) == n == master.n_rows - 1
    for name in THETA:
        ours = master.columns[name][1:]  # master row k+1 = after step k = fmpy row k
        # the archive is the scenario: stepped as the master steps, it gives the master's run
        np.testing.assert_allclose(gauss_seidel[name], ours, rtol=0, atol=1e-9)
        # and replay_ssp steps it as simulate_ssp does: the difference is the stepping alone
        np.testing.assert_allclose(stock[name], jacobi[name], rtol=0, atol=1e-12)
    # fmpy applied the bound parameters: the wrist starts at theta0_W = 40.55 rad, not 0
    assert min(stock["plant.theta_W"]) > 20.0
    # the zero start: in step 0 the plant servoes toward theta_cmd = 0, which pulls the motors
    # that start away from 0 (e1, W) and leaves those that start at 0 (R, e2, j1) where the master has them
    for m in ("R", "e2", "j1"):
        assert abs(stock[f"plant.theta_{m}"][0] - master.columns[f"plant.theta_{m}"][1]) < 1e-3
    for m in ("e1", "W"):
        assert master.columns[f"plant.theta_{m}"][1] - stock[f"plant.theta_{m}"][0] > 0.1
