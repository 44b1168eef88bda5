"""modelDescription.xml of TendonMpcNative3.fmu: TendonMpcNative.fmu's, in FMI 3.0.

Written from the FMI 2.0 description (:func:`cosim.packaging.native_model_description.model_description`,
itself written from :data:`fmu_controller.controller_spec.VARIABLES`), so both carry the same variables,
units, starts, descriptions and dependencies. What FMI 3.0 changes:

- each run of :func:`cosim.packaging.native_variable_table.array_runs` is one array variable with its
  ``<Dimension>`` elements and the value reference of its first element (every scalar keeps its FMI 2.0
  reference); an ``<Annotation type="tendon-mpc-cosim.elements">`` lists its elements' FMI 2.0 names, in
  order, which is how the master shows an array as the scalars a system file connects;
- the types: Real is Float64, Integer Int32; a String's start is a ``<Start>`` element; typed
  ``<Float64Type>`` definitions;
- the independent variable ``time`` (FMI 3.0 requires one), after the last;
- ModelStructure names value references, an array's dependencies the union of its elements';
- the instantiation token is the FMI 2.0 GUID's digest with ``-fmi3`` (a rebuild of the same
  sources gives the same token), and the co-simulation attributes are FMI 3.0's (no event mode).
"""

from __future__ import annotations

import hashlib
import uuid
import xml.etree.ElementTree as ET
from typing import Sequence

from plant_models.variable_spec import VariableSpec

#: The annotation type listing an array's elements by their FMI 2.0 names (read by cosim.core.interface).
ELEMENTS_ANNOTATION = "tendon-mpc-cosim.elements"
_TYPE = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean", "String": "String"}
_ATTRIBUTES = ("name", "valueReference", "description", "causality", "variability")


def _root(fmi2: ET.Element, model_identifier: str, token: str) -> ET.Element:
    keep = {k: v for k, v in fmi2.attrib.items() if k not in ("fmiVersion", "guid", "modelName")}
    root = ET.Element("fmiModelDescription", {"fmiVersion": "3.0", "modelName": model_identifier,
                                              "instantiationToken": token, **keep})
    cs2 = fmi2.find("CoSimulation")
    ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": model_identifier, "needsExecutionTool": cs2.get("needsExecutionTool"),
        "canBeInstantiatedOnlyOncePerProcess": "false", "canGetAndSetFMUState": "false",
        "canSerializeFMUState": "false", "canHandleVariableCommunicationStepSize": "false",
        "fixedInternalStepSize": fmi2.find("DefaultExperiment").get("stepSize"), "hasEventMode": "false"})
    root.append(fmi2.find("UnitDefinitions"))
    types = ET.SubElement(root, "TypeDefinitions")
    for simple in fmi2.find("TypeDefinitions"):
        ET.SubElement(types, "Float64Type", {"name": simple.get("name"), **simple.find("Real").attrib})
    categories = ET.SubElement(root, "LogCategories")
    for cat in fmi2.find("LogCategories"):
        ET.SubElement(categories, "Category", {"name": cat.get("name"),
                                               "description": cat.get("description").replace("fmi2", "fmi3")})
    root.append(fmi2.find("DefaultExperiment"))
    return root


def _array_description(descriptions: Sequence[str]) -> str:
    """What the elements' descriptions share, up to its last ", " (the part naming one motor or
    axis), then "(one per element)"."""
    import os

    common = os.path.commonprefix(list(descriptions))
    cut = common.rfind(", ")
    if cut > 0:
        return f"{common[:cut]} (one per element)"
    return f"{common.rstrip(' +')} (one per element, in the order the elements annotation lists them)"


def _variable(parent: ET.Element, elements: Sequence[ET.Element], name: str, shape: tuple[int, ...]) -> None:
    first = elements[0]
    typed2 = first[0]
    attrs = {k: first.get(k) for k in _ATTRIBUTES if first.get(k) is not None}
    attrs["name"] = name
    attrs.update({k: v for k, v in typed2.attrib.items() if k != "start"})
    starts = [e[0].get("start") for e in elements]
    var = ET.SubElement(parent, _TYPE[typed2.tag], attrs)
    if shape:
        var.set("description", _array_description([e.get("description") or "" for e in elements]))
        notes = ET.SubElement(var, "Annotations")
        ET.SubElement(notes, "Annotation", {"type": ELEMENTS_ANNOTATION}).text = " ".join(e.get("name")
                                                                                          for e in elements)
        for n in shape:
            ET.SubElement(var, "Dimension", {"start": str(n)})
    if starts[0] is not None:
        if typed2.tag == "String":
            for s in starts:
                ET.SubElement(var, "Start", {"value": s})
        else:
            var.set("start", " ".join(starts))


def _structure(root: ET.Element, fmi2: ET.Element, vr_of_index: dict[str, int], order: Sequence[int]) -> None:
    """Outputs and InitialUnknowns by value reference; an array's dependencies: its elements' union."""
    structure = ET.SubElement(root, "ModelStructure")
    for tag2, tag3 in (("Outputs", "Output"), ("InitialUnknowns", "InitialUnknown")):
        deps: dict[int, list[int]] = {}
        listed = fmi2.find("ModelStructure").find(tag2)
        for unknown in (listed if listed is not None else ()):
            vr = vr_of_index[unknown.get("index")]
            seen = deps.setdefault(vr, [])
            for d in (unknown.get("dependencies") or "").split():
                if vr_of_index[d] not in seen:
                    seen.append(vr_of_index[d])
            if unknown.get("dependenciesKind"):
                raise ValueError(f"FMI 3.0 description: {tag2} of index {unknown.get('index')} has dependenciesKind, "
                                 f"which the conversion does not merge")
        for vr in (v for v in order if v in deps):
            ET.SubElement(structure, tag3, {"valueReference": str(vr),
                                            "dependencies": " ".join(map(str, sorted(deps[vr])))})


def model_description3(fmi2_xml: bytes, variables: Sequence[VariableSpec], *,
                       model_identifier: str) -> tuple[bytes, str]:
    """``(modelDescription.xml, instantiation token)`` of the FMI 3.0 FMU from the FMI 2.0 one's
    description ``fmi2_xml`` of ``variables`` (see the module docstring)."""
    from cosim.packaging.native_variable_table import TIME_NAME, fmi3_layout

    fmi2 = ET.fromstring(fmi2_xml)
    token = "{" + str(uuid.UUID(bytes=hashlib.sha256(fmi2.get("guid").encode() + b"-fmi3").digest()[:16],
                                version=5)) + "}"
    root = _root(fmi2, model_identifier, token)
    scalars = list(fmi2.find("ModelVariables"))
    if [s.get("name") for s in scalars] != [v.name for v in variables]:
        raise ValueError("FMI 3.0 description: the FMI 2.0 description's variables are not the table's")
    model_variables = ET.SubElement(root, "ModelVariables")
    vr_of_index: dict[str, int] = {}
    order = []
    for vr, name, elements, shape in fmi3_layout(variables):
        members = scalars[vr:vr + len(elements)]
        _variable(model_variables, members, name, shape)
        vr_of_index.update({str(vr + i + 1): vr for i in range(len(members))})  # FMI 2.0 indices are 1-based
        order.append(vr)
    ET.SubElement(model_variables, "Float64", {"name": TIME_NAME, "valueReference": str(len(variables)),
                                               "causality": "independent", "variability": "continuous",
                                               "description": "simulation time", "declaredType": "Time"})
    _structure(root, fmi2, vr_of_index, order)
    ET.indent(root, "  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True), token
