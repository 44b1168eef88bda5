"""The records of a loaded system configuration (see :mod:`cosim.core.system` for the TOML schema
and the loader): the experiment and its stop condition, the components (FMU or schedule), the
connections, the report, and what a component offers (:func:`outputs_of`, :func:`inputs_of`).

Each record checks its own values in ``__post_init__`` and raises :class:`ConfigError` naming the
key; checks that need several records (names, wiring, parameters against a modelDescription)
belong to the loader."""

from __future__ import annotations

import math
import operator
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Union

from cosim.core.errors import ConfigError
from cosim.core.interface import FmuInterface, Variable
from cosim.core.schedule import ScheduleTable
from plant_models.params import STEP_S

ParamValue = Union[bool, int, float, str]

#: What a real-time run does with a step that ends after its deadline.
OVERRUN_POLICIES = ("warn", "skip", "abort")
COUPLINGS = ("gauss-seidel", "jacobi")
#: Report kinds a ``[report]`` table may ask for.
REPORT_KINDS = ("tracking",)
#: Comparison operators of ``stop_when``.
STOP_OPERATORS: Mapping[str, Any] = {">=": operator.ge, "<=": operator.le, ">": operator.gt,
                                     "<": operator.lt, "==": operator.eq, "!=": operator.ne}
_STOP_WHEN = re.compile(r"^\s*([A-Za-z_]\w*)\.([A-Za-z_]\w*)\s*(>=|<=|==|!=|>|<)\s*(\S+)\s*$")
_STEP_TOLERANCE = 1e-9  # relative; stop_time_s must be a whole number of steps within this


@dataclass(frozen=True, kw_only=True)
class VarRef:
    component: str
    variable: str

    def __str__(self) -> str:
        return f"{self.component}.{self.variable}"


@dataclass(frozen=True, kw_only=True)
class Connection:
    """``source`` (an output) drives ``target`` (an input) at every communication point."""

    source: VarRef
    target: VarRef


@dataclass(frozen=True, kw_only=True)
class StopCondition:
    """``component.variable op threshold``: a run ends after the first step at which it holds."""

    component: str
    variable: str
    op: str
    threshold: float

    def __post_init__(self) -> None:
        if self.op not in STOP_OPERATORS:
            raise ConfigError(f"experiment.stop_when: expected an operator in {list(STOP_OPERATORS)}, "
                              f"got {self.op!r}")
        if not (isinstance(self.threshold, (int, float)) and math.isfinite(self.threshold)):
            raise ConfigError(f"experiment.stop_when: expected a finite threshold, got {self.threshold!r}")

    def holds(self, value: Any) -> bool:
        return bool(STOP_OPERATORS[self.op](value, self.threshold))

    def __str__(self) -> str:
        return f"{self.component}.{self.variable} {self.op} {self.threshold:g}"


def parse_stop_when(text: Any) -> StopCondition:
    """``"controller.xi >= 1"`` -> :class:`StopCondition` (names are checked by the loader).

    Raises:
        ConfigError: the text is not ``COMPONENT.OUTPUT OP NUMBER``.
    """
    m = _STOP_WHEN.match(text) if isinstance(text, str) else None
    if m is None:
        raise ConfigError(f"experiment.stop_when: expected 'COMPONENT.OUTPUT OP NUMBER' with OP one of "
                          f"{' '.join(STOP_OPERATORS)}, got {text!r}")
    try:
        threshold = float(m.group(4))
    except ValueError:
        raise ConfigError(f"experiment.stop_when: expected a number after {m.group(3)!r}, "
                          f"got {m.group(4)!r}") from None
    return StopCondition(component=m.group(1), variable=m.group(2), op=m.group(3), threshold=threshold)


@dataclass(frozen=True, kw_only=True)
class ReportSpec:
    """The ``[report]`` table: which report ``python -m cosim run`` writes after the run."""

    kind: str
    test: int | None = None
    title: str | None = None  # what the report and its plots call the run

    def __post_init__(self) -> None:
        if self.kind not in REPORT_KINDS:
            raise ConfigError(f"report.kind: expected one of {list(REPORT_KINDS)}, got {self.kind!r}")
        if self.title is not None and not (isinstance(self.title, str) and self.title.strip()):
            raise ConfigError(f"report.title: expected a non-empty string, got {self.title!r}")
        if self.test is not None and (isinstance(self.test, bool) or not isinstance(self.test, int)
                                      or self.test < 1):
            raise ConfigError(f"report.test: expected a positive integer (a Table II test), got {self.test!r}")


@dataclass(frozen=True, kw_only=True)
class Experiment:
    """Run length and step: n_steps = stop_time_s / step_s steps of t_k = k·step_s.

    ``stop_when`` (optional) ends the run earlier, after the first step at which it holds.
    ``overrun``: the real-time overrun policy, one of :data:`OVERRUN_POLICIES` (used only when a
    component has ``realtime = true``). ``coupling``: one of :data:`COUPLINGS` (module docstring).
    """

    stop_time_s: float
    step_s: float = STEP_S
    stop_when: StopCondition | None = None
    overrun: str = "warn"
    coupling: str = "gauss-seidel"
    exchange_after_init: bool = False

    def __post_init__(self) -> None:
        if self.coupling not in COUPLINGS:
            raise ConfigError(f"experiment.coupling: expected one of {list(COUPLINGS)}, got {self.coupling!r}")
        if not isinstance(self.exchange_after_init, bool):
            raise ConfigError(f"experiment.exchange_after_init: expected true or false, got {self.exchange_after_init!r}")
        if self.exchange_after_init and self.coupling != "jacobi":
            raise ConfigError(f"experiment.exchange_after_init: expected only with coupling = \"jacobi\" (a "
                              f"{self.coupling} initialization already exchanges in step order), got true")
        if self.overrun not in OVERRUN_POLICIES:
            raise ConfigError(f"experiment.overrun: expected one of {list(OVERRUN_POLICIES)}, got {self.overrun!r}")
        if self.step_s != STEP_S:
            raise ConfigError(f"experiment.step_s: expected {STEP_S} (the fixed communication step "
                              f"of every FMU here), got {self.step_s!r}")
        if not (isinstance(self.stop_time_s, (int, float)) and math.isfinite(self.stop_time_s)
                and self.stop_time_s > 0):
            raise ConfigError(f"experiment.stop_time_s: expected a positive number of seconds, "
                              f"got {self.stop_time_s!r}")
        n = self.stop_time_s / self.step_s
        if abs(n - round(n)) > _STEP_TOLERANCE * max(1.0, n):
            raise ConfigError(f"experiment.stop_time_s: expected a whole number of {self.step_s} s "
                              f"steps, got {self.stop_time_s!r}")

    @property
    def n_steps(self) -> int:
        return int(round(self.stop_time_s / self.step_s))


@dataclass(frozen=True, kw_only=True)
class FmuComponent:
    name: str
    fmu: Path
    interface: FmuInterface
    parameters: Mapping[str, ParamValue] = field(default_factory=dict)
    realtime: bool = False  # the component must be stepped in real time (e.g. hardware behind it)


@dataclass(frozen=True, kw_only=True)
class ScheduleComponent:
    name: str
    table: ScheduleTable
    source: Path | None = None  # the CSV, if the table came from one


Component = Union[FmuComponent, ScheduleComponent]


@dataclass(frozen=True, kw_only=True)
class SystemConfig:
    """A loaded, checked system: components in step order and resolved connections."""

    path: Path | None
    experiment: Experiment
    components: tuple[Component, ...]  # in step (Gauss–Seidel) order
    connections: tuple[Connection, ...]
    report: ReportSpec | None = None
    #: What the loader warned about (e.g. a start posture off the path); run.json keeps them.
    warnings: tuple[str, ...] = ()

    @property
    def realtime(self) -> bool:
        """True when a component asks for wall-clock pacing (``realtime = true``)."""
        return any(isinstance(c, FmuComponent) and c.realtime for c in self.components)

    def component(self, name: str) -> Component:
        for c in self.components:
            if c.name == name:
                return c
        raise KeyError(name)


def outputs_of(component: Component) -> list[Variable]:
    """The outputs a component offers (for a schedule: its signals, all Real)."""
    if isinstance(component, FmuComponent):
        return [v for v in component.interface.variables.values() if v.causality == "output"]
    return [Variable(name=s, causality="output", type="Real", unit=component.table.units.get(s),
                     value_reference=i) for i, s in enumerate(component.table.signals)]


def inputs_of(component: Component) -> list[Variable]:
    if isinstance(component, FmuComponent):
        return [v for v in component.interface.variables.values() if v.causality == "input"]
    return []
