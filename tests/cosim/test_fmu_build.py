"""FMU building: post-processed modelDescriptions validate and say what is true; bundles are safe."""

from __future__ import annotations

import dataclasses
import shutil
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "fixtures"))

from cosim_fixture_build import (FIXTURES, build_fixture_fmus, changed_fixture_root,  # noqa: E402
                                 gain_spec, integrator_spec, write_system)

from cosim import cli  # noqa: E402
from cosim.core.errors import BuildError, BundleConflictError  # noqa: E402
from cosim.packaging.fmu_build import (REGISTRY, REPO_ROOT, FmuSpec, build_all, build_fmu, outdated, read_bundle_manifest,  # noqa: E402
                             rewrite_model_description, validate)
from cosim.core.master import run_system  # noqa: E402
from cosim.core.system import load_system  # noqa: E402
from fmpy import read_model_description  # noqa: E402
from plant_models.model_structure import CONSTANT, Dependencies  # noqa: E402
from plant_models.params import MOTOR_NAMES  # noqa: E402



@pytest.fixture(scope="module")
def fmus(tmp_path_factory) -> dict[str, Path]:
    return build_fixture_fmus(tmp_path_factory.mktemp("fmus"))


@pytest.fixture(scope="module")
def stock_fmu(tmp_path_factory) -> Path:
    """The same script built by pythonfmu alone, without post-processing."""
    from pythonfmu.builder import FmuBuilder

    saved = list(sys.path)
    path = FmuBuilder.build_FMU(FIXTURES / "cosim_fixture_integrator_fmu.py",
                                dest=tmp_path_factory.mktemp("stock"),
                                project_files=[FIXTURES / "cosim_fixture_pkg"])
    sys.path[:] = saved
    for name in ("cosim_fixture_integrator_fmu", "cosim_fixture_pkg"):
        sys.modules.pop(name, None)
    return Path(path)


def _md(fmu: Path) -> ET.Element:
    with zipfile.ZipFile(fmu) as zf:
        return ET.fromstring(zf.read("modelDescription.xml"))


def test_stock_build_fails_validation_and_ours_passes(fmus, stock_fmu):
    assert len(validate(stock_fmu)) > 0  # what the post-processing exists for
    for path in fmus.values():
        assert validate(path) == []


def test_model_description_is_honest(fmus, stock_fmu):
    root = _md(fmus["CosimFixtureIntegrator"])
    stock = {sv.get("name"): sv for sv in _md(stock_fmu).iter("ScalarVariable")}
    units = {u.get("name") for u in root.iter("Unit")}
    types = {t.get("name"): t[0].get("unit") for t in root.iter("SimpleType")}
    svs = list(root.find("ModelVariables"))
    for sv in svs:
        typed = sv[0]
        assert sv.get("description") == stock[sv.get("name")].get("description")
        if typed.tag == "Real":
            assert typed.get("unit") in units
            assert types[typed.get("declaredType")] == typed.get("unit")
        elif sv.get("causality") == "output":
            assert sv.get("variability") == "discrete"
    assert {u: root.find(f".//Unit[@name='{u}']/BaseUnit").attrib for u in ("rad/s",)} == \
        {"rad/s": {"rad": "1", "s": "-1"}}
    outputs = [int(u.get("index")) for u in root.find("ModelStructure/Outputs")]
    assert [svs[i - 1].get("causality") for i in outputs] == ["output"] * 4
    assert all(u.get("dependencies") == "" for u in root.find("ModelStructure/Outputs"))
    assert [int(u.get("index")) for u in root.find("ModelStructure/InitialUnknowns")] == outputs
    assert root.find("CoSimulation").get("canHandleVariableCommunicationStepSize") == "false"
    assert float(root.find("DefaultExperiment").get("stepSize")) == 0.01


def test_torque_unit_scales_to_newton_metres():
    xml = (b'<fmiModelDescription fmiVersion="2.0" modelName="M" guid="g"><CoSimulation modelIdentifier="M"/>'
           b'<ModelVariables><ScalarVariable name="tau" valueReference="0" causality="output"><Real/>'
           b'</ScalarVariable></ModelVariables></fmiModelDescription>')
    root = ET.fromstring(rewrite_model_description(xml, {"tau": "mN.m"}))
    base = root.find(".//Unit[@name='mN.m']/BaseUnit").attrib
    assert base == {"kg": "1", "m": "2", "s": "-2", "factor": "0.001"}


def test_missing_and_unknown_units_are_all_named():
    xml = (b'<fmiModelDescription fmiVersion="2.0" modelName="M" guid="g"><CoSimulation modelIdentifier="M"/>'
           b'<ModelVariables>'
           + b"".join(f'<ScalarVariable name="{n}" valueReference="{i}" causality="output"><Real/></ScalarVariable>'
                      .encode() for i, n in enumerate(["a", "b", "c"]))
           + b'</ModelVariables></fmiModelDescription>')
    with pytest.raises(BuildError) as err:
        rewrite_model_description(xml, {"a": "furlong", "zz": "m"})
    msg = str(err.value)
    assert "'b' has no unit" in msg and "'c' has no unit" in msg
    assert "'furlong'" in msg and "'zz'" in msg


def test_bundle_manifest_and_clean_import_state(tmp_path):
    before_path, before_modules = list(sys.path), set(sys.modules)
    outcome = build_fmu(integrator_spec(), tmp_path)
    assert sys.path == before_path
    new = set(sys.modules) - before_modules
    assert "cosim_fixture_integrator_fmu" not in new and "cosim_fixture_pkg" not in new
    names = zipfile.ZipFile(outcome.path).namelist()
    assert "resources/cosim_fixture_pkg/__init__.py" in names
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc")]
    man = read_bundle_manifest(outcome.path)
    assert man.script_module == "cosim_fixture_integrator_fmu"
    assert set(man.modules) == {"cosim_fixture_integrator_fmu", "cosim_fixture_pkg"}


def test_same_package_at_two_versions_is_refused(fmus, tmp_path):
    root2 = changed_fixture_root(tmp_path, mark=2)
    other = build_fmu(gain_spec(root2), tmp_path / "v2")
    assert read_bundle_manifest(other.path).modules["cosim_fixture_pkg"] != \
        read_bundle_manifest(fmus["CosimFixtureGain"]).modules["cosim_fixture_pkg"]
    system = load_system(write_system(tmp_path, {**fmus, "CosimFixtureGain": other.path}))
    with pytest.raises(BundleConflictError) as err:
        run_system(system, tmp_path / "out")
    assert "cosim_fixture_pkg" in str(err.value) and "'ctl'" in str(err.value)
    assert not (tmp_path / "out" / "trajectory.csv").exists()  # refused before anything ran


def test_build_all_with_a_missing_script_is_a_build_error(tmp_path):
    ghost = FmuSpec(name="Ghost", script="ghost_fmu.py", units=dict, root=tmp_path)
    with pytest.raises(BuildError, match="Ghost: script .*ghost_fmu.py does not exist"):
        build_all(tmp_path / "out", specs=[ghost])


def test_check_exit_code_counts_problems(fmus, stock_fmu, tmp_path, capsys):
    assert cli.main(["check", "--dir", str(next(iter(fmus.values())).parent)]) == 0
    (tmp_path / "stock").mkdir()
    (tmp_path / "stock" / stock_fmu.name).write_bytes(stock_fmu.read_bytes())
    assert cli.main(["check", "--dir", str(tmp_path / "stock")]) == len(validate(stock_fmu))
    assert "InitialUnknowns" in capsys.readouterr().out


def test_every_registered_script_exists():
    """A renamed or moved FMU script is a failure here, not a skipped test elsewhere."""
    assert [s.name for s in REGISTRY if not s.script_path.is_file()] == []


def test_registered_plant_builds_valid(tmp_path):
    [outcome] = build_all(tmp_path, specs=REGISTRY[:1])
    assert outcome.problems == ()
    root = _md(outcome.path)
    reals = [sv for sv in root.iter("ScalarVariable") if sv[0].tag == "Real"]
    assert reals and all(sv[0].get("unit") for sv in reals)


def test_outdated_names_missing_fmus_and_fmus_built_from_other_code(project_fmus, tmp_path):
    assert outdated(project_fmus) == []  # built from this tree by the session fixture
    assert outdated(tmp_path) == [spec.name for spec in REGISTRY]
    changed = tmp_path / "src" / "plant_models"
    shutil.copytree(REPO_ROOT / "plant_models", changed, ignore=shutil.ignore_patterns("__pycache__"))
    (changed / "extra.py").write_text("EXTRA = 1\n")
    plant = dataclasses.replace(REGISTRY[0], root=tmp_path / "src")
    assert plant.name == "MicroIgesPlant" and outdated(project_fmus, specs=[plant]) == ["MicroIgesPlant"]


def test_every_project_fmu_ships_the_dependencies_its_spec_declares(project_fmus):
    """Outputs and InitialUnknowns carry exactly the spec's dependencies; the plant slot's initial
    outputs depend on no input (OMSimulator then sees no initialization loop through the loop)."""
    for spec in REGISTRY:
        md = read_model_description(str(project_fmus / f"{spec.name}.fmu"))
        declared = spec.dependencies()
        causality = {v.name: v.causality for v in md.modelVariables}
        step = {u.variable.name: {d.name for d in u.dependencies} for u in md.outputs}
        initial = {u.variable.name: {d.name for d in u.dependencies} for u in md.initialUnknowns}
        outputs = {n for n, c in causality.items() if c == "output"}
        assert set(step) == set(initial) == set(declared) == outputs, spec.name
        assert step == {n: set(d.step) for n, d in declared.items()} and not any(step.values())
        assert initial == {n: set(d.initial) for n, d in declared.items()}, spec.name
        read_inputs = {d for deps in initial.values() for d in deps if causality[d] == "input"}
        assert read_inputs == ({f"theta_{m}" for m in MOTOR_NAMES} if spec.name == "TendonMpc" else set())
        assert validate(project_fmus / f"{spec.name}.fmu") == []


def test_dependencies_that_miss_an_output_or_name_a_non_input_are_refused():
    xml = (b'<fmiModelDescription fmiVersion="2.0" modelName="m" guid="g"><CoSimulation modelIdentifier="m"/>'
           b'<ModelVariables><ScalarVariable name="u" valueReference="0" causality="input"><Real start="0"/>'
           b'</ScalarVariable><ScalarVariable name="y" valueReference="1" causality="output"><Real/></ScalarVariable>'
           b'<ScalarVariable name="z" valueReference="2" causality="output"><Real/></ScalarVariable>'
           b'</ModelVariables></fmiModelDescription>')
    units = {"u": "1", "y": "1", "z": "1"}
    root = ET.fromstring(rewrite_model_description(xml, units, {"y": Dependencies(initial=("u",)), "z": CONSTANT}))
    assert [(u.get("index"), u.get("dependencies")) for u in root.find("ModelStructure/InitialUnknowns")] == \
        [("2", "1"), ("3", "")]
    with pytest.raises(BuildError) as err:
        rewrite_model_description(xml, units, {"y": Dependencies(step=("z",), initial=("y",)), "w": CONSTANT})
    text = str(err.value)
    assert "output 'z' declares no dependencies" in text and "'w', which is not an output" in text
    assert "step dependency 'z' is not an input" in text and "initial dependency 'y' is not an input or a parameter" in text


def test_every_input_and_parameter_of_every_project_fmu_has_a_start_value(project_fmus):
    """Booleans included (``cmd_valid`` starts true, the controller's ``state_valid`` true): an
    importer that starts from the model description has a value for every known."""
    for spec in REGISTRY:
        md = read_model_description(str(project_fmus / f"{spec.name}.fmu"))
        missing = [v.name for v in md.modelVariables if v.causality in ("input", "parameter") and v.start is None]
        assert missing == [], spec.name
        flags = {v.name: v.start for v in md.modelVariables if v.causality == "input" and v.type == "Boolean"}
        assert flags == {"TendonMpc": {"state_valid": "true"}}.get(spec.name, {"cmd_valid": "true"}), spec.name
