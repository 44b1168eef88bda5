"""Export a closed-loop scenario as an SSP 1.0 archive (System Structure and Parameterization).

``python -m cosim export-ssp --test N`` writes ``build/TendonMpc.ssp``::

    SystemStructure.ssd        the scenario: controller + simulated plant (the default SSD)
    SystemStructureHil.ssd     the HIL variant: the same system with HilAdapter.fmu in the plant slot
    resources/TendonMpc.fmu    the FMUs, copied from build/fmus (or --fmu-dir)
    resources/MicroIgesPlant.fmu
    resources/HilAdapter.fmu
    resources/testN.ssv        the scenario's parameter set, bound once at the root system
    resources/testN_hil.ssv    the HIL variant's parameter set (the same parameters)

What goes in:

- **Connections**: every connection of ``systems/testN.toml`` as the system loader expands
  it (``["plant.*", "controller.*"]`` and back become one named pair per variable of the plant
  contract, :mod:`plant_models.contract`: 19 outputs, 173 inputs, most of them the streamed
  plan), one ``ssd:Connection`` each. Each component declares a connector for every connected
  input and for every Real/Integer/Boolean output (so an importer can record them), with its
  unit; the units are declared in ``ssd:Units`` by SI base exponents (mN.m = 1e-3 kg·m²/s²).
- **Parameters**: the scenario's controller and plant parameters as an SSV parameter set
  ``resources/testN.ssv`` referenced by one ``ssd:ParameterBinding`` of the root system, so
  the names are ``controller.T``, ``plant.theta0_W``, ... (component-qualified, as SSP
  requires of a system-level binding). The HIL variant binds its own set,
  ``resources/testN_hil.ssv``: the same (the HIL adapter has the plant's ``theta0_*``
  parameters). No delay setting: the controller reads the loop's delay every step from the plant
  slot's echo (``applied_step``, ``applied_point``), whether a robot answers within the tick or a
  Jacobi master (fmpy.ssp) delivers the state one step late.
- **Variants**: SSP 1.0 puts variants of a system in further ``.ssd`` files at the archive's
  root; ``SystemStructure.ssd`` is the default one. The HIL variant, named ``testN_hil`` like
  ``systems/testN_hil.toml`` (OMSimulator takes the name for an identifier; its sources before
  March 2026, commit f10e98b, reject a ``-`` in it), differs in the plant component's source
  and in one annotation of the system.
- **Step and experiment**: a ``DefaultExperiment`` with the stop time (an upper bound: the run
  ends when ``xi`` reaches 1). SSP 1.0 has no element for the communication step, so the fixed
  10 ms step goes in annotations:

  ``org.openmodelica`` (the system's first annotation)
      ``oms:Annotations/oms:SimulationInformation/oms:FixedStepMaster`` (``description="oms-ma"``,
      ``stepSize="0.01"``): OMSimulator's fixed-step master. OMSimulator reads only the *first*
      ``ssc:Annotation`` of a system, so this one comes first.
  ``org.tendon-mpc-cosim.core.realtime`` (the system's second annotation, HIL variant only)
      ``tmc:Realtime component="plant"``: that component must be stepped on the wall clock
      (step and overrun policy), which SSP 1.0 cannot say otherwise.
  ``org.tendon-mpc-cosim.core.master`` (the ``DefaultExperiment``'s annotation)
      ``tmc:Master``: the step, the coupling (``gauss-seidel``), the step order and the stop
      condition, for :func:`cosim.tools.ssp_replay.replay_ssp` and human readers. OMSimulator
      reads the first annotation of the ``DefaultExperiment`` too, skips it if it is not its own,
      and warns ("Wrong/deprecated content detected") if there is none.

  Nothing else carries annotations: OMSimulator 3 rejects an ``ssd:Annotations`` at the
  SystemStructureDescription level ("wrong xml schema detected") and one inside an
  ``ssd:Component`` ("Unexpected tag"). Every file validates against the SSP 1.0 schemas fmpy
  ships (annotation content is ``xs:any processContents="lax"``; its namespaces are declared on
  the root). OMSimulator matches elements by their qualified names, so the prefixes ``ssd``,
  ``ssc``, ``ssv`` and ``oms`` are the ones it writes itself.

What fmpy.ssp makes of it, and how to simulate the archive with it: :mod:`cosim.tools.ssp_replay`.

What OMSimulator 3 makes of it (read in its source, ``src/OMSimulatorLib/Model.cpp``,
``System.cpp``, ``SystemWC.cpp``, ``ComponentFMUCS.cpp``, ``Scope.cpp``, ``XercesValidator.cpp``,
and seen by importing the archive with its C API): it loads ``SystemStructure.ssd``, validates it
against its copy of the SSP 1.0 schemas (a failure is only a warning), takes the system's type
from the first system annotation (a ``FixedStepMaster`` makes it a weakly coupled co-simulation
system; without it the system cannot be added at all), the step from ``stepSize``, the start and
stop time from the ``DefaultExperiment``, and the parameters from the system's ``.ssv`` binding.
Other ``.ssd`` files are variants, named by their ``name`` attribute (``test2_hil``), that
``oms_activateVariant`` loads. The ``tmc:`` annotations mean nothing to it.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
import tomllib
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from cosim.core.errors import ConfigError
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.paper.scenarios import SYSTEMS_DIR
from cosim.core.system import load_system, system_from_dict
from cosim.core.system_records import FmuComponent, SystemConfig, inputs_of, outputs_of

log = logging.getLogger(__name__)

#: The default SSD (the simulated plant) and the HIL variant, at the archive's root.
SSD_NAME = "SystemStructure.ssd"
HIL_SSD_NAME = "SystemStructureHil.ssd"
#: Where ``python -m cosim export-ssp`` writes by default.
DEFAULT_SSP = REPO_ROOT / "build" / "TendonMpc.ssp"
#: The FMU the HIL variant puts in the plant slot (same variables as the plant FMU).
HIL_FMU = "HilAdapter.fmu"
PLANT_COMPONENT = "plant"
CONTROLLER_COMPONENT = "controller"

_NS = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
}
for _prefix, _uri in _NS.items():
    ET.register_namespace(_prefix, _uri)
#: Annotation types (reverse domain notation, as SSP asks) and the namespace of their content.
MASTER_ANNOTATION = "org.tendon-mpc-cosim.core.master"
REALTIME_ANNOTATION = "org.tendon-mpc-cosim.core.realtime"
_ANNOTATION_NS = "urn:tendon-mpc-cosim:ssp-annotations:1"
ET.register_namespace("tmc", _ANNOTATION_NS)
#: OMSimulator's annotation: its type, the namespace its own SSD export declares for ``oms:``
#: (``src/OMSimulatorLib/Snapshot.cpp``), and the fixed-step master it reads
#: (``ssd/Tags.cpp``: ``oms:Annotations``, ``oms:SimulationInformation``, ``oms:FixedStepMaster``;
#: ``SystemWC.cpp``: ``importFromSSD_SimulationInformation`` reads ``description``, ``stepSize``
#: and ``relativeTolerance``, the three attributes ``schema/oms.xsd`` requires; no absolute
#: tolerance is read). OMSimulator matches qualified names, so the prefix must be ``oms``.
OMS_ANNOTATION = "org.openmodelica"
OMS_NS = "https://raw.githubusercontent.com/OpenModelica/OMSimulator/master/schema/oms.xsd"
ET.register_namespace("oms", OMS_NS)
#: OMSimulator's fixed-step master, and its own default tolerance (``System.h``; oms-ma uses it
#: only in its algebraic-loop solver), so the annotation sets nothing but the master and the step.
OMS_FIXED_STEP_MASTER = "oms-ma"
OMS_RELATIVE_TOLERANCE = 1e-4

#: The FMUs' units as SI base-unit exponents (and a factor): ssc:Unit/ssc:BaseUnit attributes.
SI_UNITS: Mapping[str, Mapping[str, str]] = {
    "1": {},
    "rad": {"rad": "1"},
    "rad/s": {"rad": "1", "s": "-1"},
    "rad/s2": {"rad": "1", "s": "-2"},
    "mN.m": {"kg": "1", "m": "2", "s": "-2", "factor": "0.001"},
    "m": {"m": "1"},
    "s": {"s": "1"},
    "ms": {"s": "1", "factor": "0.001"},
}
#: Types fmpy.ssp can read and write through connectors.
_CONNECTOR_TYPES = ("Real", "Integer", "Boolean")


class SspExportError(ConfigError):
    """The scenario cannot be exported (an FMU missing, a unit without an SI definition, ...)."""


@dataclass(frozen=True, kw_only=True)
class SspExport:
    """What :func:`export_ssp` wrote.

    Attributes:
        path: the .ssp archive.
        test: the Table II scenario.
        ssds: the SSD files in the archive, the default first.
        resources: the files under ``resources/`` (FMUs and the .ssv).
        connections: ``ssd:Connection`` elements in the default SSD.
        parameters: parameters in the bound parameter set.
        stop_time_s: the DefaultExperiment's stop time.
    """

    path: Path
    test: int
    ssds: tuple[str, ...]
    resources: tuple[str, ...]
    connections: int
    parameters: int
    stop_time_s: float


def _q(prefix: str, tag: str) -> str:
    return f"{{{_NS[prefix]}}}{tag}"


def _number(value: Any) -> str:
    return repr(float(value)) if isinstance(value, float) else str(value)


def _type_element(parent: ET.Element, prefix: str, typ: str, unit: str | None, value: Any = None) -> None:
    attrs: dict[str, str] = {}
    if value is not None:
        attrs["value"] = ("true" if value else "false") if isinstance(value, bool) else _number(value)
    if unit is not None and typ == "Real":
        attrs["unit"] = unit
    ET.SubElement(parent, _q(prefix, typ), attrs)


def _check_unit(unit: str | None, where: str) -> None:
    if unit is not None and unit not in SI_UNITS:
        raise SspExportError(f"{where}: unit {unit!r} has no SI definition here; expected one of "
                             f"{sorted(SI_UNITS)} (add it to cosim.tools.ssp_export.SI_UNITS)")


def hil_variant(system_path: Path, *, fmu_dir: Path = DEFAULT_FMU_DIR) -> SystemConfig:
    """The system of ``system_path`` with :data:`HIL_FMU` (``realtime = true``) in the plant slot.
    The controller's parameters stay as they are: it reads the robot's delay from the echo.

    Loaded through :func:`cosim.core.system.system_from_dict`, so the swapped system is checked like any
    system file (every connection must exist on the adapter too).

    Raises:
        ConfigError: the file has no plant component, or the adapter does not fit it.
    """
    system_path = Path(system_path).resolve()
    doc = tomllib.loads(system_path.read_text())
    plant = doc.get("components", {}).get(PLANT_COMPONENT)
    if not isinstance(plant, dict) or "fmu" not in plant:
        raise SspExportError(f"{system_path}: expected an FMU component {PLANT_COMPONENT!r} to swap for "
                             f"{HIL_FMU}, got {plant!r}")
    plant["fmu"] = HIL_FMU
    plant["realtime"] = True
    return system_from_dict(doc, path=system_path, fmu_dir=fmu_dir)


def parameter_set_xml(system: SystemConfig, *, name: str) -> bytes:
    """The SSV document of every FMU component's parameters, named ``component.parameter``."""
    root = ET.Element(_q("ssv", "ParameterSet"), {"version": "1.0", "name": name})
    params = ET.SubElement(root, _q("ssv", "Parameters"))
    for comp in system.components:
        if not isinstance(comp, FmuComponent):
            continue
        for pname, value in comp.parameters.items():
            var = comp.interface.variables[pname]
            _check_unit(var.unit, f"{comp.name}.{pname}")
            p = ET.SubElement(params, _q("ssv", "Parameter"), {"name": f"{comp.name}.{pname}"})
            _type_element(p, "ssv", var.type, var.unit, value)
    ET.indent(root)
    return ET.tostring(root, xml_declaration=True, encoding="UTF-8")


def _annotation(kind: str, content: ET.Element) -> ET.Element:
    """An ``ssc:Annotation`` of type ``kind``; the schema allows one element of content."""
    ann = ET.Element(_q("ssc", "Annotation"), {"type": kind})
    ann.append(content)
    return ann


def _oms_simulation_information(step_s: float) -> ET.Element:
    """OMSimulator's fixed-step master, the content of its ``org.openmodelica`` annotation.

    The layout OMSimulator writes and reads for SSP 1.0 (``src/OMSimulatorLib/System.cpp``:
    ``System::importFromSnapshot``; ``Model.cpp``: ``Model::getSystemType``): the *first*
    ``ssc:Annotation`` of the system, of type ``org.openmodelica``, holding
    ``oms:Annotations/oms:SimulationInformation/oms:FixedStepMaster``.
    """
    oms = ET.Element(f"{{{OMS_NS}}}Annotations")
    info = ET.SubElement(oms, f"{{{OMS_NS}}}SimulationInformation")
    ET.SubElement(info, f"{{{OMS_NS}}}FixedStepMaster",
                  {"description": OMS_FIXED_STEP_MASTER, "stepSize": repr(step_s),
                   "relativeTolerance": repr(OMS_RELATIVE_TOLERANCE)})
    return oms


def ssd_xml(system: SystemConfig, *, name: str, ssv_source: str, resources: Mapping[str, str]) -> bytes:
    """The SSD document of ``system``.

    Args:
        system: a loaded system (FMU components only).
        name: the SystemStructureDescription's name.
        ssv_source: the archive path of the parameter set bound at the root system.
        resources: {component name: archive path of its FMU}.

    Raises:
        SspExportError: a schedule component (SSP has no such element here), a unit without an
            SI definition.
    """
    root = ET.Element(_q("ssd", "SystemStructureDescription"),
                      {"version": "1.0", "name": name, "generationTool": "tendon-mpc-cosim"})
    sysel = ET.SubElement(root, _q("ssd", "System"), {"name": "TendonMpcLoop"})
    bindings = ET.SubElement(sysel, _q("ssd", "ParameterBindings"))
    ET.SubElement(bindings, _q("ssd", "ParameterBinding"),
                  {"source": ssv_source, "type": "application/x-ssp-parameter-set"})
    units = _add_components(ET.SubElement(sysel, _q("ssd", "Elements")), system, resources)
    cons = ET.SubElement(sysel, _q("ssd", "Connections"))
    for con in system.connections:
        ET.SubElement(cons, _q("ssd", "Connection"),
                      {"startElement": con.source.component, "startConnector": con.source.variable,
                       "endElement": con.target.component, "endConnector": con.target.variable})
    sysel.append(_system_annotations(system))  # the last child of an ssd:TSystem
    units_el = ET.SubElement(root, _q("ssd", "Units"))
    for unit in sorted(units):
        u = ET.SubElement(units_el, _q("ssc", "Unit"), {"name": unit})
        ET.SubElement(u, _q("ssc", "BaseUnit"), dict(SI_UNITS[unit]))
    # no ssd:Annotations at this level: OMSimulator's Model::importFromSnapshot accepts only System,
    # Enumerations, Units and DefaultExperiment here ("wrong xml schema detected" otherwise)
    root.append(_default_experiment(system))
    ET.indent(root)
    return ET.tostring(root, xml_declaration=True, encoding="UTF-8")


def _add_components(elements: ET.Element, system: SystemConfig, resources: Mapping[str, str]) -> set[str]:
    """One ``ssd:Component`` per component of ``system`` under ``elements``, with a connector
    for every connected input and every Real/Integer/Boolean output; returns the Real units used.

    Raises:
        SspExportError: a schedule component, a unit without an SI definition.
    """
    connected_inputs = {(c.target.component, c.target.variable) for c in system.connections}
    units: set[str] = set()
    for comp in system.components:
        if not isinstance(comp, FmuComponent):
            raise SspExportError(f"{system.path}: component {comp.name!r} is a schedule; only FMU "
                                 f"components can be exported to SSP")
        el = ET.SubElement(elements, _q("ssd", "Component"),
                           {"name": comp.name, "type": "application/x-fmu-sharedlibrary",
                            "source": resources[comp.name]})
        conns = ET.SubElement(el, _q("ssd", "Connectors"))
        chosen = [v for v in inputs_of(comp) if (comp.name, v.name) in connected_inputs]
        chosen += [v for v in outputs_of(comp) if v.type in _CONNECTOR_TYPES]
        for var in chosen:
            _check_unit(var.unit, f"{comp.name}.{var.name}")
            c = ET.SubElement(conns, _q("ssd", "Connector"), {"name": var.name, "kind": var.causality})
            _type_element(c, "ssc", var.type, var.unit)
            if var.unit is not None and var.type == "Real":
                units.add(var.unit)
    return units


def _system_annotations(system: SystemConfig) -> ET.Element:
    """The system's ``ssd:Annotations``: OMSimulator's fixed-step master first (it reads only the
    first), then one real-time annotation per real-time component."""
    exp = system.experiment
    anns = ET.Element(_q("ssd", "Annotations"))
    anns.append(_annotation(OMS_ANNOTATION, _oms_simulation_information(exp.step_s)))  # first: see above
    for comp in system.components:
        if isinstance(comp, FmuComponent) and comp.realtime:
            # on the system, naming the component: OMSimulator rejects ssd:Annotations in a Component
            anns.append(_annotation(REALTIME_ANNOTATION, ET.Element(
                f"{{{_ANNOTATION_NS}}}Realtime",
                {"component": comp.name, "stepSize": repr(exp.step_s), "overrun": exp.overrun})))
    return anns


def _default_experiment(system: SystemConfig) -> ET.Element:
    """The ``ssd:DefaultExperiment`` (stop time) with the master annotation (step, coupling,
    order, stop condition)."""
    exp = system.experiment
    default = ET.Element(_q("ssd", "DefaultExperiment"), {"startTime": "0.0", "stopTime": repr(exp.stop_time_s)})
    master = {"stepSize": repr(exp.step_s), "method": exp.coupling,
              "order": " ".join(c.name for c in system.components)}
    if exp.stop_when is not None:
        master["stopWhen"] = str(exp.stop_when)
    # OMSimulator warns of "deprecated content" when the DefaultExperiment has no annotation
    ET.SubElement(default, _q("ssd", "Annotations")).append(
        _annotation(MASTER_ANNOTATION, ET.Element(f"{{{_ANNOTATION_NS}}}Master", master)))
    return default


def export_ssp(out: Path = DEFAULT_SSP, *, test: int = 2, fmu_dir: Path = DEFAULT_FMU_DIR,
               systems_dir: Path = SYSTEMS_DIR) -> SspExport:
    """Write the SSP of Table II test ``test`` (``systems_dir/test<N>.toml``) to ``out``.

    Raises:
        ConfigError: no such system file, an FMU missing from ``fmu_dir`` (build them first), or a
            system that cannot be exported (see :func:`ssd_xml`).
    """
    system_path = Path(systems_dir) / f"test{test}.toml"
    if not system_path.is_file():
        raise SspExportError(f"--test {test!r}: expected a scenario with a system file, {system_path} "
                             f"does not exist")
    system = load_system(system_path, fmu_dir=fmu_dir)
    hil = hil_variant(system_path, fmu_dir=fmu_dir)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    files: dict[str, Path] = {}
    plans = ((SSD_NAME, system, f"test{test}"), (HIL_SSD_NAME, hil, f"test{test}_hil"))
    ssds: dict[str, bytes] = {}
    ssvs: dict[str, bytes] = {}
    for ssd_name, sysconf, title in plans:
        res = {}
        for comp in sysconf.components:
            assert isinstance(comp, FmuComponent)  # ssd_xml rejects schedules before anything is written
            arc = f"resources/{comp.fmu.name}"
            files[arc] = comp.fmu
            res[comp.name] = arc
        ssv_name = f"resources/{title}.ssv"
        ssds[ssd_name] = ssd_xml(sysconf, name=title, ssv_source=ssv_name, resources=res)
        ssvs[ssv_name] = parameter_set_xml(sysconf, name=title)
    with tempfile.NamedTemporaryFile(dir=out.parent, suffix=".ssp.tmp", delete=False) as tmp:
        tmp_path = Path(tmp.name)
    try:
        with zipfile.ZipFile(tmp_path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for ssd_name, data in ssds.items():
                zf.writestr(ssd_name, data)
            for ssv_name, data in ssvs.items():
                zf.writestr(ssv_name, data)
            for arc, src in sorted(files.items()):
                zf.write(src, arc)
        tmp_path.chmod(0o644)  # NamedTemporaryFile creates it private
        shutil.move(tmp_path, out)  # a half-written archive never carries the final name
    finally:
        tmp_path.unlink(missing_ok=True)
    log.info("wrote %s", out)
    n_params = sum(len(c.parameters) for c in system.components if isinstance(c, FmuComponent))
    return SspExport(path=out, test=test, ssds=tuple(ssds), resources=tuple(sorted([*ssvs, *files])),
                     connections=len(system.connections), parameters=n_params,
                     stop_time_s=system.experiment.stop_time_s)
