"""The record of one scalar FMI variable, shared by every FMU's variable table.

The plant (:mod:`plant_models.plant_spec`), the HIL adapter (:mod:`cosim.hil.spec`) and the
controller (:mod:`fmu_controller.controller_spec`) each declare their variables as a tuple of
:class:`VariableSpec`; the wrappers register exactly these, and the build reads their units.
A parameter may name the core configuration field it sets (``field``, and ``index`` for one
entry of a per-motor field), so that the FMU's start value can be taken from the core's
default and an error of the core mapped back to the parameter, both by lookup.
"""

from __future__ import annotations

from dataclasses import dataclass

from plant_models.contract import Signal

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
    are calculated. ``field``: for a parameter, the field of the core's configuration it sets
    (None: the wrapper handles it); ``index``: the entry of a per-motor ``field`` (None: the whole
    field).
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
        if self.index is not None and self.field is None:
            raise ValueError(f"{self.name}.index: expected a field to index, got index {self.index!r} alone")


def from_signal(signal: Signal) -> VariableSpec:
    """The variable of a contract signal: its start kept for an input, None for an output."""
    is_input = signal.causality == "input"
    return VariableSpec(name=signal.name, causality=signal.causality,
                        variability="continuous" if signal.type == "Real" else "discrete", type=signal.type,
                        unit=signal.unit, description=signal.description,
                        start=signal.start if is_input else None)
