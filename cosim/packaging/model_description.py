"""Making pythonfmu's modelDescription.xml honest: units, variabilities, model structure, fixed step.

pythonfmu's stock output fails ``fmpy validate``. :func:`rewrite_model_description` adds
UnitDefinitions and one TypeDefinition per unit, ``unit``/``declaredType`` on every Real,
``variability="discrete"`` for Integer/Boolean inputs/outputs/locals, ModelStructure with Outputs
and InitialUnknowns whose ``dependencies`` are the ones the FMU's variable spec declares
(:mod:`plant_models.model_structure`: no output feeds through from an input within a step; at
initialization each lists the inputs and parameters ``exitInitializationMode`` reads for it),
``canHandleVariableCommunicationStepSize="false"`` and DefaultExperiment stepSize 0.01 s. An FMU
that declares no dependencies gets ``dependencies=""`` on its Outputs and none on its
InitialUnknowns (FMI 2.0: every known).
:func:`postprocess_model_description` applies it inside a built FMU (zip). Used by
:mod:`cosim.packaging.fmu_build`.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Collection, Mapping, Sequence

from cosim.core.errors import BuildError
from plant_models import params as P

#: Communication step written to every DefaultExperiment (the paper's 10 ms sampling).
STEP_S = P.STEP_S


@dataclass(frozen=True, kw_only=True)
class UnitSpec:
    """One FMI unit: its SI base-unit exponents and factor, and the TypeDefinition naming it."""

    type_name: str
    quantity: str
    exponents: Mapping[str, int]
    factor: float = 1.0


#: Every unit an FMU of this project may declare (FMI 2.0 BaseUnit exponents).
UNITS: Mapping[str, UnitSpec] = {
    "rad": UnitSpec(type_name="Angle", quantity="Angle", exponents={"rad": 1}),
    "rad/s": UnitSpec(type_name="AngularVelocity", quantity="AngularVelocity",
                      exponents={"rad": 1, "s": -1}),
    "rad/s2": UnitSpec(type_name="AngularAcceleration", quantity="AngularAcceleration",
                       exponents={"rad": 1, "s": -2}),
    "m": UnitSpec(type_name="Length", quantity="Length", exponents={"m": 1}),
    "mN.m": UnitSpec(type_name="Torque", quantity="Torque", exponents={"kg": 1, "m": 2, "s": -2},
                     factor=1e-3),
    "s": UnitSpec(type_name="Time", quantity="Time", exponents={"s": 1}),
    "ms": UnitSpec(type_name="Time_ms", quantity="Time", exponents={"s": 1}, factor=1e-3),
    "us": UnitSpec(type_name="Time_us", quantity="Time", exponents={"s": 1}, factor=1e-6),
    "1": UnitSpec(type_name="Dimensionless", quantity="Dimensionless", exponents={}),
}


def model_identifier(fmu: Path) -> str:
    """The CoSimulation ``modelIdentifier`` of the FMU file ``fmu``; BuildError without one."""
    with zipfile.ZipFile(fmu) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    cs = root.find("CoSimulation")
    if cs is None:
        raise BuildError(f"{fmu}: no CoSimulation element in modelDescription.xml")
    return cs.get("modelIdentifier", "")


def _fmt(x: float) -> str:
    return repr(float(x))


def rewrite_model_description(xml_bytes: bytes, units: Mapping[str, str],
                              dependencies: Mapping[str, Any] | None = None) -> bytes:
    """The post-processed modelDescription.xml (see the module docstring for what changes).

    ``dependencies``: ``{output: Dependencies}`` (:mod:`plant_models.model_structure`), or None.

    Raises:
        BuildError: a Real variable has no unit in ``units``, a unit is not in :data:`UNITS`,
            or ``units`` names a variable the FMU does not have; ``dependencies`` misses an
            output, names a variable that is not one, or lists one that cannot be a dependency
            (within a step only inputs, at initialization inputs and parameters). All
            offenders are listed.
    """
    root = ET.fromstring(xml_bytes)
    variables = root.find("ModelVariables")
    if variables is None:
        raise BuildError("modelDescription.xml has no ModelVariables")
    svs = list(variables.findall("ScalarVariable"))
    used = _declare_units(svs, units)

    cs = root.find("CoSimulation")
    if cs is None:
        raise BuildError("modelDescription.xml has no CoSimulation element")
    cs.set("canHandleVariableCommunicationStepSize", "false")

    for tag in ("UnitDefinitions", "TypeDefinitions", "DefaultExperiment", "ModelStructure"):
        for old in root.findall(tag):
            root.remove(old)
    unit_defs, type_defs = _unit_and_type_definitions(used)
    default_exp = ET.Element("DefaultExperiment", startTime="0.0", stepSize=_fmt(STEP_S))
    if dependencies is not None:
        _check_dependencies(svs, dependencies)
    structure = _model_structure(svs, dependencies)
    _reorder_children(root, [unit_defs, type_defs] if used else [], default_exp, structure)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def _declare_units(svs: Sequence[ET.Element], units: Mapping[str, str]) -> dict[str, UnitSpec]:
    """Set ``unit``/``declaredType`` on every Real and ``variability="discrete"`` on the
    Integer/Boolean/String inputs, outputs and locals (in place); returns the units used.
    Raises BuildError listing every unit problem."""
    names = {sv.get("name") for sv in svs}
    problems = [f"units name {n!r}, which is not a variable of the FMU" for n in units if n not in names]
    used: dict[str, UnitSpec] = {}
    for sv in svs:
        name = sv.get("name")
        typed = sv[0]
        if typed.tag == "Real":
            unit = units.get(name)
            if unit is None:
                problems.append(f"Real variable {name!r} has no unit")
                continue
            if unit not in UNITS:
                problems.append(f"variable {name!r}: unit {unit!r} is not one of {sorted(UNITS)}")
                continue
            used[unit] = UNITS[unit]
            typed.set("declaredType", UNITS[unit].type_name)
            typed.set("unit", unit)
        elif typed.tag in ("Integer", "Boolean", "String"):
            if sv.get("causality", "local") in ("input", "output", "local") \
                    and sv.get("variability", "continuous") == "continuous":
                sv.set("variability", "discrete")
    if problems:
        raise BuildError("modelDescription units: " + "; ".join(problems))
    return used


def _unit_and_type_definitions(used: Mapping[str, UnitSpec]) -> tuple[ET.Element, ET.Element]:
    """``UnitDefinitions`` and ``TypeDefinitions`` (one SimpleType per unit), sorted by unit."""
    unit_defs = ET.Element("UnitDefinitions")
    type_defs = ET.Element("TypeDefinitions")
    for unit_name in sorted(used):
        spec = used[unit_name]
        u = ET.SubElement(unit_defs, "Unit", name=unit_name)
        base = {k: str(v) for k, v in spec.exponents.items()}
        if spec.factor != 1.0:
            base["factor"] = _fmt(spec.factor)
        ET.SubElement(u, "BaseUnit", base)
        st = ET.SubElement(type_defs, "SimpleType", name=spec.type_name)
        ET.SubElement(st, "Real", quantity=spec.quantity, unit=unit_name)
    return unit_defs, type_defs


def _model_structure(svs: Sequence[ET.Element], dependencies: Mapping[str, Any] | None) -> ET.Element:
    """``ModelStructure``: every output under Outputs, the calculated ones under InitialUnknowns,
    with the declared dependencies (or the FMI defaults when ``dependencies`` is None)."""
    structure = ET.Element("ModelStructure")
    outputs = ET.SubElement(structure, "Outputs")
    initial = ET.Element("InitialUnknowns")
    index_of = {sv.get("name"): i for i, sv in enumerate(svs, start=1)}
    for index, sv in enumerate(svs, start=1):
        if sv.get("causality") != "output":
            continue
        declared = dependencies[sv.get("name")] if dependencies is not None else None
        step = "" if declared is None else _indices(declared.step, index_of)
        ET.SubElement(outputs, "Unknown", index=str(index), dependencies=step)
        if sv.get("initial", "calculated") in ("calculated", "approx"):
            if declared is None:
                ET.SubElement(initial, "Unknown", index=str(index))  # FMI 2.0: depends on every known
            else:
                ET.SubElement(initial, "Unknown", index=str(index),
                              dependencies=_indices(declared.initial, index_of))
    if len(initial):
        structure.append(initial)
    return structure


def _reorder_children(root: ET.Element, definitions: list[ET.Element], default_exp: ET.Element,
                      structure: ET.Element) -> None:
    """Put ``root``'s children, with the new elements, in the schema's order (in place):
    CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories, DefaultExperiment,
    VendorAnnotations, ModelVariables, ModelStructure."""
    children = list(root)
    for c in children:
        root.remove(c)
    order = ["ModelExchange", "CoSimulation"]
    head = [c for c in children if c.tag in order]
    rest = {c.tag: c for c in children if c.tag not in order}
    new = head + definitions
    if "LogCategories" in rest:
        new.append(rest.pop("LogCategories"))
    new.append(default_exp)
    if "VendorAnnotations" in rest:
        new.append(rest.pop("VendorAnnotations"))
    new.append(rest.pop("ModelVariables"))
    new.append(structure)
    new.extend(rest.values())
    root.extend(new)


def _indices(names: Sequence[str], index_of: Mapping[str, int]) -> str:
    """A ``dependencies`` attribute: the 1-based ScalarVariable indices of ``names``, ascending."""
    return " ".join(str(i) for i in sorted({index_of[n] for n in names}))


def _is_known(sv: ET.Element) -> bool:
    """An input or a parameter set before initialization (FMI 2.0: initial="exact")."""
    causality = sv.get("causality", "local")
    return causality == "input" or (causality == "parameter" and sv.get("initial", "exact") == "exact")


def _check_dependencies(svs: Sequence[ET.Element], dependencies: Mapping[str, Any]) -> None:
    by_name = {sv.get("name"): sv for sv in svs}
    outputs = [sv.get("name") for sv in svs if sv.get("causality") == "output"]
    problems = [f"output {n!r} declares no dependencies" for n in outputs if n not in dependencies]
    problems += [f"dependencies name {n!r}, which is not an output of the FMU" for n in dependencies
                 if n not in outputs]
    for name, declared in dependencies.items():
        for known in declared.step:
            if known not in by_name or by_name[known].get("causality") != "input":
                problems.append(f"output {name!r}: step dependency {known!r} is not an input")
        for known in declared.initial:
            if known not in by_name or not _is_known(by_name[known]):
                problems.append(f"output {name!r}: initial dependency {known!r} is not an input or a parameter")
    if problems:
        raise BuildError("modelDescription dependencies: " + "; ".join(problems))


def postprocess_model_description(fmu: Path, units: Mapping[str, str],
                                  dependencies: Mapping[str, Any] | None = None, *,
                                  replace: Mapping[str, bytes] | None = None,
                                  binaries: Collection[str] | None = None) -> None:
    """Rewrite ``modelDescription.xml`` inside the zip ``fmu`` in place (via a temp file), and
    replace the members named in ``replace`` (each must exist) with the bytes given.
    ``binaries``: the ``binaries/`` folders to keep (every other one is left out; None: all)."""
    fmu = Path(fmu)
    tmp = fmu.with_suffix(".fmu.tmp")
    pending = dict(replace or {})
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            parts = item.filename.split("/")
            if binaries is not None and parts[0] == "binaries" and len(parts) > 2 and parts[1] not in binaries:
                continue
            data = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = rewrite_model_description(data, units, dependencies)
            elif item.filename in pending:
                data = pending.pop(item.filename)
            dst.writestr(item, data)
    if pending:
        tmp.unlink()
        raise BuildError(f"{fmu}: no member {sorted(pending)} to replace")
    os.replace(tmp, fmu)
