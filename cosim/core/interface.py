"""What an FMU offers the master: its co-simulation interface read from the modelDescription.xml
(identifiers and variables by name, in file order), as plain typed records.

FMI 3.0: the types are named as FMI 2.0 names them (Float64 and Float32 are Real, the integer
types Integer; :attr:`Variable.fmi_type` keeps FMI 3.0's name), and an array is shown as one scalar
:class:`Variable` per element (its value reference the array's, :attr:`Variable.element` its
place in it, row-major), named as the FMU's ``tendon-mpc-cosim.elements`` annotation lists them
(our FMI 3.0 FMUs name them so: the FMI 2.0 FMU's scalars), else ``name[i,j]`` (1-based). A
system file therefore connects an FMI 3.0 unit element by element, like an FMI 2.0 one."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

from fmpy import read_model_description

from cosim.core.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class Variable:
    """One scalar variable of a component as the master sees it."""

    name: str
    causality: str  # "input", "output", "parameter", "local", ...
    type: str  # "Real", "Integer", "Boolean", "String", "Enumeration"
    unit: str | None
    value_reference: int
    variability: str | None = None
    description: str | None = None
    start: str | None = None  # the modelDescription's start attribute, as written there
    element: int = 0  # FMI 3.0: the place in its array (row-major; 0 for a scalar)
    elements: int = 1  # FMI 3.0: the number of elements of its array (1: a scalar)
    fmi_type: str = ""  # FMI 3.0: the type's own name (Float64, Int32, ...); "" in FMI 2.0


@dataclass(frozen=True, kw_only=True)
class FmuInterface:
    """What a modelDescription.xml declares: identifiers and variables by name (file order)."""

    path: Path
    model_identifier: str
    guid: str
    variables: Mapping[str, Variable]
    generation_tool: str = ""
    fmi_version: str = "2.0"

    def names(self, causality: str) -> list[str]:
        return [v.name for v in self.variables.values() if v.causality == causality]


def read_interface(fmu: Path) -> FmuInterface:
    """Read the co-simulation interface of ``fmu`` (a .fmu file).

    Raises:
        ConfigError: the FMU has no CoSimulation element.
    """
    md = read_model_description(str(fmu))
    if md.coSimulation is None:
        raise ConfigError(f"{fmu}: expected a co-simulation FMU, it has no CoSimulation element")
    if md.fmiVersion.startswith("3"):
        from cosim.core.interface_fmi3 import fmi3_variables

        return FmuInterface(path=Path(fmu), model_identifier=md.coSimulation.modelIdentifier,
                            guid=md.instantiationToken,
                            variables={k: Variable(**v) for k, v in fmi3_variables(fmu, md).items()},
                            generation_tool=md.generationTool or "", fmi_version=md.fmiVersion)
    variables = {}
    for v in md.modelVariables:
        unit = v.unit if v.unit is not None else (v.declaredType.unit if v.declaredType is not None else None)
        variables[v.name] = Variable(name=v.name, causality=v.causality, type=v.type, unit=unit,
                                     value_reference=v.valueReference, variability=v.variability,
                                     description=v.description, start=v.start)
    return FmuInterface(path=Path(fmu), model_identifier=md.coSimulation.modelIdentifier,
                        guid=md.guid, variables=variables, generation_tool=md.generationTool or "")
