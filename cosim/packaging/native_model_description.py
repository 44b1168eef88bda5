"""modelDescription.xml of TendonMpcNative.fmu: TendonMpc.fmu's, written without pythonfmu.

The variables are written as pythonfmu writes the Python FMU's (``Fmi2Slave.to_xml``: attribute
order, value references in registration order, starts of inputs and parameters, Reals with 16
significant digits, a String output's start) from the same table
(:data:`fmu_controller.controller_spec.VARIABLES`); then :func:`cosim.packaging.model_description.rewrite_model_description`
adds units, variabilities, ModelStructure and DefaultExperiment exactly as for the Python FMU. What
differs: the model identifier and name, ``needsExecutionTool="false"`` (no Python needed), no
generation date, and the GUID, a digest of this description and of the sources compiled into the
binary, so a rebuild of the same sources gives the same FMU.
"""

from __future__ import annotations

import hashlib
import uuid
import xml.etree.ElementTree as ET
from typing import Any, Mapping, Sequence

from plant_models.variable_spec import VariableSpec

#: pythonfmu's log categories (Fmi2Slave.log_categories), which the FMI layer's messages use.
LOG_CATEGORIES = {
    "logStatusWarning": "Log messages with fmi2Warning status.",
    "logStatusDiscard": "Log messages with fmi2Discard status.",
    "logStatusError": "Log messages with fmi2Error status.",
    "logStatusFatal": "Log messages with fmi2Fatal status.",
    "logAll": "Log all messages.",
}
_GUID_PLACEHOLDER = "{00000000-0000-0000-0000-000000000000}"


def _start_text(v: VariableSpec, value: Any) -> str:
    """pythonfmu's start attribute: Real f"{x:.16g}", Boolean lower-case, else str."""
    if v.type == "Real":
        return f"{float(value):.16g}"
    if v.type == "Boolean":
        return str(bool(value)).lower()
    if v.type == "Integer":
        return str(int(value))
    return str(value)


def _stock_xml(variables: Sequence[VariableSpec], model_identifier: str, description: str,
               author: str) -> bytes:
    """What pythonfmu's to_xml would write for a slave registering ``variables`` (before post-processing)."""
    from cosim.packaging.native_variable_table import initial_values

    root = ET.Element("fmiModelDescription", dict(
        fmiVersion="2.0", modelName=model_identifier, guid=_GUID_PLACEHOLDER,
        generationTool="tendon-mpc-cosim (native)", variableNamingConvention="structured",
        description=description, author=author))
    ET.SubElement(root, "CoSimulation", dict(
        needsExecutionTool="false", canHandleVariableCommunicationStepSize="false", canInterpolateInputs="false",
        canBeInstantiatedOnlyOncePerProcess="false", canGetAndSetFMUstate="false", canSerializeFMUstate="false",
        modelIdentifier=model_identifier, canNotUseMemoryManagementFunctions="true"))
    categories = ET.SubElement(root, "LogCategories")
    for name, text in LOG_CATEGORIES.items():
        ET.SubElement(categories, "Category", {"name": name, "description": text})
    model_variables = ET.SubElement(root, "ModelVariables")
    start = initial_values(variables)
    for vr, v in enumerate(variables):
        sv = ET.SubElement(model_variables, "ScalarVariable", dict(
            name=v.name, valueReference=str(vr), description=v.description, causality=v.causality,
            variability=v.variability))
        typed = ET.SubElement(sv, v.type)
        # pythonfmu writes a start for inputs and parameters, and a String output's (its spec's start)
        if v.causality in ("input", "parameter"):
            typed.set("start", _start_text(v, start[v.name]))
        elif v.type == "String" and v.start is not None:
            typed.set("start", _start_text(v, v.start))
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def model_description(variables: Sequence[VariableSpec], units: Mapping[str, str],
                      dependencies: Mapping[str, Any], *, model_identifier: str, description: str, author: str,
                      sources_digest: str) -> tuple[bytes, str]:
    """``(modelDescription.xml, guid)``: the post-processed description, its GUID derived from it
    and from ``sources_digest`` (the digest of what was compiled into the binary)."""
    from cosim.packaging.model_description import rewrite_model_description

    xml = rewrite_model_description(_stock_xml(variables, model_identifier, description, author), units,
                                    dependencies)
    digest = hashlib.sha256(xml + b"\0" + sources_digest.encode()).digest()
    guid = str(uuid.UUID(bytes=digest[:16], version=5))
    return xml.replace(_GUID_PLACEHOLDER.encode(), guid.encode()), guid
