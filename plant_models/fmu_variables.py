"""The pythonfmu variable for one :class:`~plant_models.variable_spec.VariableSpec`, backed by a dict.

Shared by the plant-slot wrappers (``MicroIgesPlant``, ``HilAdapter``), whose variables are the
same records: the getter reads ``values[name]``, the setter (inputs and parameters only) stores
the value cast to the variable's Python type.
"""

from __future__ import annotations

from typing import Any

from pythonfmu import Boolean, Fmi2Causality, Fmi2Variability, Integer, Real, String

from plant_models.variable_spec import VariableSpec

_KINDS = {"Real": (Real, float), "Integer": (Integer, int), "Boolean": (Boolean, bool), "String": (String, str)}


def pythonfmu_variable(spec: VariableSpec, values: dict[str, Any]) -> Real | Integer | Boolean | String:
    """The variable to register for ``spec``, reading and writing ``values[spec.name]``."""
    kind, cast = _KINDS[spec.type]
    name = spec.name
    options: dict[str, Any] = dict(causality=Fmi2Causality[spec.causality],
                                   variability=Fmi2Variability[spec.variability],
                                   description=spec.description, getter=lambda: values[name])
    if spec.causality != "output":
        options["setter"] = lambda value: values.__setitem__(name, cast(value))
    if spec.type == "String":  # pythonfmu takes a String's start from here, not from the getter
        options["start"] = spec.start
    return kind(name, **options)
