"""The SSP export: the archive fmpy.ssp reads, its parameter set, its HIL variant, and its runs.

fmpy.ssp's ``simulate_ssp`` steps as a Jacobi master from connectors at 0.0; the project's master
does the same with ``coupling = "jacobi"``, and the tests require the two runs to be equal. The
same archive stepped Gauss–Seidel from the outputs after initialization (``replay_ssp``, with
fmpy.ssp's own reader and component functions) gives the master's default run. The zero start
is harmless: 0.0 reads as ``state_valid`` / ``cmd_valid`` false, so the robot holds and the
controller waits. Every FMU-loading run happens in a child process.

Every SSD and SSV must validate against the SSP 1.0 schemas fmpy ships, and both SSDs must meet
what OMSimulator 3's SSD reader requires, checked from its source (the reader is not installable
here, see the design notes).
"""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.core.paths import REPO_ROOT
from cosim.core.isolation import run_in_subprocess
from cosim.paper.scenarios import system_path
from cosim.tools.ssp_export import (HIL_SSD_NAME, MASTER_ANNOTATION, OMS_ANNOTATION, OMS_NS, REALTIME_ANNOTATION, SSD_NAME,
                              SspExportError, export_ssp, hil_variant)
from cosim.tools.ssp_replay import bound_parameter_set, replay_ssp, simulate_with_fmpy
from cosim.core.system_records import COUPLINGS
from cosim.core.system import load_system
from plant_models.contract import PLANT_INPUTS, PLANT_OUTPUTS
from cosim.paper.tracking_report import read_trajectory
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
    assert {SSD_NAME, HIL_SSD_NAME, "resources/test2.ssv", "resources/test2_hil.ssv", "resources/TendonMpc.fmu",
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
    # the wall-clock requirement is a system annotation naming the component (see the OMSimulator test)
    anns = {a.get("type"): a[0] for a in root.findall("ssd:System/ssd:Annotations/ssc:Annotation", namespaces=ns)}
    assert list(anns) == [OMS_ANNOTATION, REALTIME_ANNOTATION]
    realtime = anns[REALTIME_ANNOTATION]
    assert realtime.get("component") == "plant" and float(realtime.get("stepSize")) == 0.01
    read = {(f"{c.get('startElement')}.{c.get('startConnector')}", f"{c.get('endElement')}.{c.get('endConnector')}")
            for c in root.findall("ssd:System/ssd:Connections/ssd:Connection", namespaces=ns)}
    shipped = load_system(REPO_ROOT / "systems" / "test2_hil.toml", fmu_dir=project_fmus)
    assert read == _pairs(shipped)
    derived = hil_variant(system_path(2), fmu_dir=project_fmus)
    assert derived.component("plant").parameters == shipped.component("plant").parameters
    assert derived.component("controller").parameters == shipped.component("controller").parameters
    # no delay setting: the controller reads it from the echo (measurement_delay = -1, the default)
    assert "measurement_delay" not in shipped.component("controller").parameters
    assert derived.realtime and shipped.realtime


def _schema(xsd: str):
    """One of the SSP 1.0 schemas fmpy ships (they import each other by relative path)."""
    from lxml import etree
    import fmpy

    return etree.XMLSchema(file=str(Path(fmpy.__file__).parent / "ssp" / "schema" / xsd))


#: The schema of each SSP 1.0 file kind, by file name extension.
_SCHEMAS = {".ssd": "SystemStructureDescription.xsd", ".ssv": "SystemStructureParameterValues.xsd",
            ".ssm": "SystemStructureParameterMapping.xsd", ".ssb": "SystemStructureSignalDictionary.xsd"}


def test_every_ssd_and_ssv_is_valid_against_the_ssp_schemas(ssp):
    from lxml import etree

    errors, checked = [], []
    with zipfile.ZipFile(ssp.path) as zf:
        for name in zf.namelist():
            xsd = _SCHEMAS.get(Path(name).suffix)
            if xsd is None:
                continue
            schema = _schema(xsd)
            if not schema.validate(etree.fromstring(zf.read(name))):
                errors += [f"{name}:{e.line}: {e.message}" for e in schema.error_log]
            checked.append(name)
    assert sorted(checked) == sorted([SSD_NAME, HIL_SSD_NAME, "resources/test2.ssv", "resources/test2_hil.ssv"])
    assert not errors, "\n".join(errors)


def test_the_schema_check_rejects_a_misplaced_annotation(ssp):
    # the check can fail: annotations are allowed on an ssd:System only after its connections
    from lxml import etree
    from fmpy.ssp.ssd import ns

    with zipfile.ZipFile(ssp.path) as zf:
        root = etree.fromstring(zf.read(SSD_NAME))
    schema = _schema("SystemStructureDescription.xsd")
    assert schema.validate(root)
    system = root.find("ssd:System", namespaces=ns)
    anns = etree.Element(f"{{{ns['ssd']}}}Annotations")
    etree.SubElement(anns, f"{{{ns['ssc']}}}Annotation", type=MASTER_ANNOTATION)
    system.insert(0, anns)
    assert not schema.validate(root)


def _qname(el) -> str:
    from lxml import etree

    return f"{el.prefix}:{etree.QName(el).localname}"


def _only(parent, qname: str) -> list:
    return [c for c in parent if isinstance(c.tag, str) and _qname(c) == qname]


def _unexpected(parent, allowed: set[str]) -> list[str]:
    return [f"{_qname(parent)} holds {_qname(c)}" for c in parent if isinstance(c.tag, str)
            and _qname(c) not in allowed]


def _omsimulator_problems(root) -> list[str]:
    """What OMSimulator 3's SSD reader (pugixml, matching qualified names) rejects or misses, from
    its source: src/OMSimulatorLib/Model.cpp (importFromSnapshot, getSystemType), System.cpp
    (importFromSnapshot), ComponentFMUCS.cpp (NewComponent), SystemWC.cpp
    (importFromSSD_SimulationInformation)."""
    problems = []
    if root.get("version") != "1.0":
        problems.append(f"SSD version {root.get('version')!r}")
    # model, system and component names are identifiers (ComRef.cpp; "-" only since March 2026)
    named = [root, *root.iterfind("{*}System"), *root.iterfind("{*}System/{*}Elements/*")]
    problems += [f"{_qname(el)} name {el.get('name')!r}" for el in named
                 if not re.fullmatch(r"[a-zA-Z][a-zA-Z0-9_]*", el.get("name") or "")]
    # anything else is "wrong xml schema detected"
    problems += _unexpected(root, {"ssd:System", "ssd:Enumerations", "ssd:Units", "ssd:DefaultExperiment"})
    for system in _only(root, "ssd:System"):
        problems += _unexpected(system, {"ssd:Connectors", "ssd:ElementGeometry", "ssd:ParameterBindings",
                                         "ssd:Elements", "ssd:Connections", "ssd:Annotations"})
        for elements in _only(system, "ssd:Elements"):
            for comp in elements:  # anything else, ssd:Annotations too, is an "Unexpected tag"
                problems += _unexpected(comp, {"ssd:Connectors", "ssd:ElementGeometry", "ssd:ParameterBindings"})
        # the system's type and step: the *first* ssc:Annotation of its ssd:Annotations
        first = [a for anns in _only(system, "ssd:Annotations")[:1] for a in _only(anns, "ssc:Annotation")[:1]]
        masters = [m for a in first if a.get("type") == OMS_ANNOTATION for oms in _only(a, "oms:Annotations")
                   for info in _only(oms, "oms:SimulationInformation") for m in _only(info, "oms:FixedStepMaster")]
        if not masters or root.nsmap.get("oms") != OMS_NS:
            problems.append("no oms:FixedStepMaster in the first annotation of the system (type "
                            f"{[a.get('type') for a in first]}, xmlns:oms {root.nsmap.get('oms')!r})")
        for m in masters:
            if (m.get("description"), m.get("stepSize")) != ("oms-ma", "0.01") or m.get("relativeTolerance") is None:
                problems.append(f"oms:FixedStepMaster {dict(m.attrib)}")
    for default in _only(root, "ssd:DefaultExperiment"):  # without an annotation: a "deprecated content" warning
        if not [a for anns in _only(default, "ssd:Annotations")[:1] for a in _only(anns, "ssc:Annotation")]:
            problems.append("ssd:DefaultExperiment without an ssc:Annotation")
    return problems


@pytest.mark.parametrize("ssd_name", [SSD_NAME, HIL_SSD_NAME])
def test_omsimulator_finds_its_fixed_step_master_and_nothing_it_rejects(ssp, ssd_name):
    from lxml import etree

    with zipfile.ZipFile(ssp.path) as zf:
        root = etree.fromstring(zf.read(ssd_name))
    problems = _omsimulator_problems(root)
    assert not problems, "\n".join(problems)
    (experiment,) = _only(root, "ssd:DefaultExperiment")
    assert float(experiment.get("startTime")) == 0.0 and float(experiment.get("stopTime")) == ssp.stop_time_s
    # the project's own step description rides on the experiment
    (annotation,) = experiment.iterfind("{*}Annotations/{*}Annotation")
    assert annotation.get("type") == MASTER_ANNOTATION
    (master,) = annotation
    assert dict(master.attrib) == {"stepSize": "0.01", "method": "gauss-seidel", "order": "controller plant",
                                   "stopWhen": "controller.xi >= 1"}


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
