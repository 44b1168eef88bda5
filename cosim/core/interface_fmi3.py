"""An FMI 3.0 modelDescription's variables as the master's scalars: the fields of one
:class:`~cosim.core.interface.Variable` each (that module builds them), types named as in FMI 2.0,
each array element a variable (see :mod:`cosim.core.interface`)."""

from __future__ import annotations

import itertools
import math
import zipfile
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from cosim.core.errors import ConfigError

#: The annotation that names an array's elements (written by cosim.packaging.native_model_description3).
ELEMENTS_ANNOTATION = "tendon-mpc-cosim.elements"
#: FMI 3.0 type -> the master's (FMI 2.0) type name.
TYPE_NAMES = {"Float64": "Real", "Float32": "Real", "Int8": "Integer", "UInt8": "Integer", "Int16": "Integer",
              "UInt16": "Integer", "Int32": "Integer", "UInt32": "Integer", "Int64": "Integer", "UInt64": "Integer",
              "Boolean": "Boolean", "String": "String", "Enumeration": "Enumeration"}


def _element_names(fmu: Path) -> dict[str, list[str]]:
    """Array name -> its elements' names, from the modelDescription's elements annotations."""
    with zipfile.ZipFile(fmu) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    names: dict[str, list[str]] = {}
    listed = root.find("ModelVariables")
    for var in (listed if listed is not None else ()):
        for note in var.iterfind("Annotations/Annotation"):
            if note.get("type") == ELEMENTS_ANNOTATION:
                names[var.get("name")] = (note.text or "").split()
    return names


def _shape(v: Any, fmu: Path) -> tuple[int, ...]:
    shape = []
    for d in v.dimensions:
        if d.start is None:
            raise ConfigError(f"{fmu}: array {v.name}: a dimension set by a structural parameter is not supported")
        shape.append(int(d.start))
    return tuple(shape)


def fmi3_variables(fmu: Path, md: Any) -> dict[str, dict[str, Any]]:
    """The scalar variables of ``md`` (fmpy's FMI 3.0 ModelDescription of ``fmu``), by name, in file
    order: each one's Variable fields.

    Raises:
        ConfigError: a type the master does not exchange (Binary, Clock), an array whose elements
            annotation does not have one name per element, or a name given twice.
    """
    elements = _element_names(fmu)
    out: dict[str, dict[str, Any]] = {}
    for v in md.modelVariables:
        if v.type not in TYPE_NAMES:
            raise ConfigError(f"{fmu}: variable {v.name} is of type {v.type}, which the master does not exchange")
        unit = v.unit if v.unit is not None else (v.declaredType.unit if v.declaredType is not None else None)
        shape = _shape(v, fmu)
        count = math.prod(shape) if shape else 1
        starts = v.start.split() if (shape and v.start is not None and v.type != "String") else [v.start] * count
        if shape:
            names = elements.get(v.name) or [f"{v.name}[{','.join(str(i + 1) for i in idx)}]"
                                             for idx in itertools.product(*(range(n) for n in shape))]
        else:
            names = [v.name]
        if len(names) != count or len(starts) != count:
            raise ConfigError(f"{fmu}: array {v.name} has {count} elements, its element names or starts "
                              f"{len(names)} and {len(starts)}")
        for i, (name, start) in enumerate(zip(names, starts)):
            if name in out:
                raise ConfigError(f"{fmu}: variable name {name} given twice (an array's elements annotation)")
            out[name] = dict(name=name, causality=v.causality, type=TYPE_NAMES[v.type], unit=unit,
                             value_reference=v.valueReference, variability=v.variability,
                             description=v.description, start=start, element=i, elements=count, fmi_type=v.type)
    return out
