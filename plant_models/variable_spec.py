"""The record of one scalar FMI variable, the only one: every FMU's variable table is made of it.

The plant contract (:mod:`plant_models.contract`), the plant (:mod:`plant_models.plant_spec`),
the HIL adapter (:mod:`cosim.hil.spec`) and the controller (:mod:`fmu_controller.controller_spec`)
each declare their variables as a tuple of :class:`VariableSpec`; the wrappers register exactly
these, and the build writes the modelDescription's units from them (:func:`units_of`).
A parameter may name the core configuration field it sets (``field``, and ``index`` for one
entry of a per-motor field), so that the FMU's start value can be taken from the core's
default and an error of the core mapped back to the parameter, both by lookup.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

_CAUSALITIES = ("input", "output", "parameter")
_VARIABILITIES = ("continuous", "discrete", "fixed")
_TYPES = ("Real", "Integer", "Boolean", "String")


@dataclass(frozen=True, kw_only=True)
class VariableSpec:
    """One scalar FMI variable of an FMU.

    ``causality``: input, output or parameter. ``variability``: continuous (Real inputs and
    outputs), discrete (Integer outputs, Boolean inputs and outputs), fixed (parameters, set before
    initialisation). ``unit``: FMI unit of a Real ("1" = dimensionless); None otherwise (FMI 2.0
    gives them no unit). ``start``: the start value of inputs and parameters; None for outputs, which
    are calculated (a String output excepted: pythonfmu writes its start, the value it has before
    the first step). ``field``: for a parameter, the field of the core's configuration it sets
    (None: the wrapper handles it); ``index``: the entry of a per-motor ``field`` (None: the whole
    field); ``check``: what the parameter accepts, as data (the controller's
    :class:`fmu_controller.config_checks.Check`; None: checked elsewhere, or not at all).
    """

    name: str
    causality: str
    variability: str
    type: str
    unit: str | None
    description: str
    start: float | int | str | None
    field: str | None = None
    index: int | None = None
    check: Any = None

    def __post_init__(self) -> None:
        if self.causality not in _CAUSALITIES:
            raise ValueError(f"{self.name}.causality: expected one of {_CAUSALITIES}, got {self.causality!r}")
        if self.variability not in _VARIABILITIES:
            raise ValueError(f"{self.name}.variability: expected one of {_VARIABILITIES}, got {self.variability!r}")
        if self.type not in _TYPES:
            raise ValueError(f"{self.name}.type: expected one of {_TYPES}, got {self.type!r}")
        if (self.unit is None) != (self.type != "Real"):
            raise ValueError(f"{self.name}.unit: expected a unit for a Real and none otherwise, "
                             f"got {self.unit!r} for a {self.type}")
        if (self.field is not None or self.index is not None) and self.causality != "parameter":
            raise ValueError(f"{self.name}.field: expected only on a parameter, got {self.field!r} on an "
                             f"{self.causality}")
        if self.causality == "output" and self.start is not None and self.type != "String":
            raise ValueError(f"{self.name}.start: expected none on a calculated {self.type} output, got "
                             f"{self.start!r}")
        if self.index is not None and self.field is None:
            raise ValueError(f"{self.name}.index: expected a field to index, got index {self.index!r} alone")


def _variability(typ: str) -> str:
    """FMI 2.0: Real inputs and outputs are continuous, the other types discrete."""
    return "continuous" if typ == "Real" else "discrete"


def input_var(name: str, unit: str | None, description: str, *, start: float | int | bool | str = 0.0,
              type: str = "Real") -> VariableSpec:  # noqa: A002 (the FMI word)
    """An input; a Real starts at 0.0 unless ``start`` says otherwise."""
    return VariableSpec(name=name, causality="input", variability=_variability(type), type=type,
                        unit=unit, description=description, start=start)


def output_var(name: str, unit: str | None, description: str, *, type: str = "Real",  # noqa: A002
               start: str | None = None) -> VariableSpec:
    """A calculated output (``start`` only for a String, see :class:`VariableSpec`)."""
    return VariableSpec(name=name, causality="output", variability=_variability(type), type=type,
                        unit=unit, description=description, start=start)


def as_input(output: VariableSpec, *, start: float | int | bool, description: str | None = None) -> VariableSpec:
    """The input that receives ``output`` (same name, type and unit) in the unit across the connection."""
    return dataclasses.replace(output, causality="input", start=start,
                               description=output.description if description is None else description)


def as_output(input_: VariableSpec, *, description: str | None = None) -> VariableSpec:
    """The output that feeds ``input_`` (same name, type and unit) from the unit across the connection."""
    return dataclasses.replace(input_, causality="output", start=None,
                               description=input_.description if description is None else description)


def names(variables: tuple[VariableSpec, ...]) -> list[str]:
    return [v.name for v in variables]


def of_type(variables: tuple[VariableSpec, ...], typ: str) -> tuple[VariableSpec, ...]:
    """The variables of one FMI type ("Real", "Integer", "Boolean" or "String")."""
    return tuple(v for v in variables if v.type == typ)


def reals(variables: tuple[VariableSpec, ...]) -> tuple[VariableSpec, ...]:
    """The Real variables (the ones that travel as numbers, not as handshakes or counters)."""
    return of_type(variables, "Real")


def units_of(variables: tuple[VariableSpec, ...]) -> dict[str, str]:
    """``{name: unit}`` of every Real variable: what the build writes into the modelDescription."""
    return {v.name: v.unit for v in variables if v.type == "Real"}
