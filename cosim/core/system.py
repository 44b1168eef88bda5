"""System configuration: which components, how they are wired, how long to run (a TOML file).

Schema (every other key is an error naming the file and the key)::

    [experiment]
    stop_time_s = 4.0            # required; a whole number of steps
    step_s = 0.01                # optional; fixed at 0.01 s, any other value is rejected
    order = ["command", "plant"] # optional step order; default: the order of [components.*]
    stop_when = "controller.xi >= 1"  # optional: end the run (completed) once this holds
    overrun = "warn"             # optional, real-time runs: "warn", "skip" or "abort" (see below)
    coupling = "gauss-seidel"    # optional: or "jacobi" (every unit steps on the previous step's values)
    exchange_after_init = false  # optional, jacobi only: hand the outputs of initialization over first

    [components.plant]           # an FMU component
    fmu = "MicroIgesPlant.fmu"   # relative to this file, else build/fmus/ of the repository
    parameters = { name = 1.0 }  # optional; checked against the modelDescription
    realtime = true              # optional: this component needs wall-clock pacing (hardware)

    [components.command]         # a schedule component (no FMU)
    schedule = "command.csv"     # a CSV next to this file ...
    # time_s = [0.0, 1.0]        # ... or an inline table
    # values = { theta_cmd_R = [0.0, 1.0] }
    # units = { theta_cmd_R = "rad" }   # optional (CSV: 'name [unit]' headers)
    interpolation = "linear"     # required: "hold" or "linear"

    connections = [
        ["command.*", "plant.*"],              # every same-named output -> input
        ["plant.theta_R", "controller.theta_R"],
    ]

    [report]                     # optional: what ``python -m cosim run`` writes after the run
    kind = "tracking"            # one of REPORT_KINDS
    test = 1                     # optional: the paper's Table II test the run reproduces

``realtime = true`` on any component makes the master pace the run to the wall clock (step k
starts at t0 + k·dt); ``overrun`` says what a step that ends after its deadline does: ``warn``
(default: count it, log, and run the next steps at once until caught up), ``skip`` (count it
and move the later deadlines back by the whole periods missed, so steps stay dt apart) or
``abort`` (the run fails). See :mod:`cosim.core.master`.

``coupling``: ``gauss-seidel`` (default) steps the components in ``order``, each on the newest
outputs; ``jacobi`` steps every component on the outputs of the previous communication point,
with every connection at zero (false) before the first exchange — the scheme of fmpy.ssp's
``simulate_ssp``, so an exported SSP archive can be checked against the master (see
:mod:`cosim.core.master`).

``stop_when`` is ``"COMPONENT.OUTPUT OP NUMBER"`` with OP one of ``>= <= > < == !=``; the master
checks it on the values logged after every step (never at t_0) and ends the run there.

Everything is checked at load against the FMUs' modelDescriptions, and every problem found is
reported in one :class:`~cosim.core.errors.ConfigError`: unknown components and variables (with
close matches), outputs/inputs on the wrong side, type and unit mismatches, inputs driven
twice, unknown parameters and badly typed values (also those given with ``--set``).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import operator
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence, Union

from fmpy import read_model_description

from cosim.core.errors import ConfigError
from cosim.core.paths import DEFAULT_FMU_DIR
from plant_models.params import STEP_S
from cosim.core.schedule import ScheduleTable, read_schedule_csv

ParamValue = Union[bool, int, float, str]

_TOP_KEYS = ("experiment", "components", "connections", "report")
_EXPERIMENT_KEYS = ("stop_time_s", "step_s", "order", "stop_when", "overrun", "coupling", "exchange_after_init")
#: What a real-time run does with a step that ends after its deadline.
OVERRUN_POLICIES = ("warn", "skip", "abort")
COUPLINGS = ("gauss-seidel", "jacobi")
_REPORT_KEYS = ("kind", "test")
#: Report kinds a ``[report]`` table may ask for.
REPORT_KINDS = ("tracking",)
#: Comparison operators of ``stop_when``.
STOP_OPERATORS: Mapping[str, Any] = {">=": operator.ge, "<=": operator.le, ">": operator.gt,
                                     "<": operator.lt, "==": operator.eq, "!=": operator.ne}
_STOP_WHEN = re.compile(r"^\s*([A-Za-z_]\w*)\.([A-Za-z_]\w*)\s*(>=|<=|==|!=|>|<)\s*(\S+)\s*$")
_FMU_KEYS = ("fmu", "parameters", "realtime")
_SCHEDULE_KEYS = ("schedule", "time_s", "values", "units", "interpolation")
_STEP_TOLERANCE = 1e-9  # relative; stop_time_s must be a whole number of steps within this


def _a(word: str) -> str:
    return ("an " if word[:1] in "aeiou" else "a ") + word


def _near(name: str, candidates: Sequence[str]) -> str:
    close = difflib.get_close_matches(name, list(candidates), n=3, cutoff=0.5)
    if close:
        return "did you mean " + ", ".join(repr(c) for c in close) + "?"
    shown = ", ".join(list(candidates)[:12])
    more = ", ..." if len(candidates) > 12 else ""
    return f"it has: {shown}{more}" if candidates else "it has none"


# --- FMU interfaces ------------------------------------------------------------------------------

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


@dataclass(frozen=True, kw_only=True)
class FmuInterface:
    """What a modelDescription.xml declares: identifiers and variables by name (file order)."""

    path: Path
    model_identifier: str
    guid: str
    variables: Mapping[str, Variable]
    generation_tool: str = ""

    def names(self, causality: str) -> list[str]:
        return [v.name for v in self.variables.values() if v.causality == causality]


def read_interface(fmu: Path) -> FmuInterface:
    """Read the co-simulation interface of ``fmu`` (a .fmu file)."""
    md = read_model_description(str(fmu))
    if md.coSimulation is None:
        raise ConfigError(f"{fmu}: expected a co-simulation FMU, it has no CoSimulation element")
    variables = {}
    for v in md.modelVariables:
        unit = v.unit if v.unit is not None else (v.declaredType.unit if v.declaredType is not None else None)
        variables[v.name] = Variable(name=v.name, causality=v.causality, type=v.type, unit=unit,
                                     value_reference=v.valueReference, variability=v.variability,
                                     description=v.description, start=v.start)
    return FmuInterface(path=Path(fmu), model_identifier=md.coSimulation.modelIdentifier,
                        guid=md.guid, variables=variables, generation_tool=md.generationTool or "")


# --- configuration records -----------------------------------------------------------------------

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

    def __post_init__(self) -> None:
        if self.kind not in REPORT_KINDS:
            raise ConfigError(f"report.kind: expected one of {list(REPORT_KINDS)}, got {self.kind!r}")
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


# --- loading -------------------------------------------------------------------------------------

class _Problems:
    """Collects every problem of one phase so that one error lists them all."""

    def __init__(self, where: str) -> None:
        self.where = where
        self.items: list[str] = []

    def add(self, text: str) -> None:
        self.items.append(text)

    def unknown_keys(self, table: Mapping[str, Any], allowed: Sequence[str], prefix: str) -> None:
        for key in table:
            if key not in allowed:
                hint = _near(key, allowed)
                if prefix and key in _TOP_KEYS:  # TOML puts keys after a [table] header inside it
                    hint = f"top-level '{key}' must come before the first [table] header"
                self.add(f"unknown key '{prefix}{key}' ({hint})")

    def raise_if_any(self) -> None:
        if self.items:
            head = f"{self.where}: {len(self.items)} problem{'s' if len(self.items) > 1 else ''}"
            raise ConfigError(head + ":\n  " + "\n  ".join(self.items))


def parse_override(text: str) -> tuple[str, str, ParamValue]:
    """``"COMPONENT.PARAMETER=VALUE"`` -> (component, parameter, value); VALUE is a TOML scalar.

    Raises:
        ConfigError: on a malformed assignment or a value that is not a TOML scalar.
    """
    lhs, eq, rhs = text.partition("=")
    comp, dot, param = lhs.strip().partition(".")
    if not eq or not dot or not comp or not param:
        raise ConfigError(f"--set {text!r}: expected COMPONENT.PARAMETER=VALUE")
    try:
        value = tomllib.loads(f"v = {rhs.strip()}")["v"]
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--set {text!r}: expected a TOML scalar (a number, true/false or a "
                          f"quoted string), got {rhs.strip()!r}") from exc
    if not isinstance(value, (bool, int, float, str)):
        raise ConfigError(f"--set {text!r}: expected a scalar value, got {type(value).__name__}")
    return comp, param, value


def _resolve_fmu(name: str, base: Path, fmu_dir: Path) -> Path | None:
    for candidate in (base / name, fmu_dir / name):
        if candidate.is_file():
            return candidate.resolve()
    return None


def _check_value(var: Variable, value: Any) -> str | None:
    """None if ``value`` fits ``var``'s type, else what was expected."""
    if var.type == "Real":
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        return None if ok else "a number"
    if var.type in ("Integer", "Enumeration"):
        return None if isinstance(value, int) and not isinstance(value, bool) else "an integer"
    if var.type == "Boolean":
        return None if isinstance(value, bool) else "true or false"
    if var.type == "String":
        return None if isinstance(value, str) else "a string"
    return f"a type the master can set (not {var.type})"


def load_system(path: Path | str, *, overrides: Sequence[str] = (), stop_time_s: float | None = None,
                coupling: str | None = None, fmu_dir: Path = DEFAULT_FMU_DIR) -> SystemConfig:
    """Load and check a system TOML file.

    Args:
        path: the TOML file.
        overrides: ``"COMPONENT.PARAMETER=VALUE"`` strings (the CLI's ``--set``), applied after
            the file's ``parameters`` and checked the same way.
        stop_time_s: replaces ``experiment.stop_time_s`` when given.
        coupling: replaces ``experiment.coupling`` when given.
        fmu_dir: where FMU names not found next to the TOML file are looked up.

    Raises:
        ConfigError: listing every problem of the file (unknown keys, missing FMUs, bad wiring,
            parameters) with the file name.
    """
    path = Path(path).resolve()
    if not path.is_file():
        raise ConfigError(f"system file {path} does not exist")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    return system_from_dict(doc, path=path, overrides=overrides, stop_time_s=stop_time_s, coupling=coupling,
                            fmu_dir=fmu_dir)


def system_from_dict(doc: Mapping[str, Any], *, path: Path, overrides: Sequence[str] = (),
                     stop_time_s: float | None = None, coupling: str | None = None,
                     fmu_dir: Path = DEFAULT_FMU_DIR) -> SystemConfig:
    """Like :func:`load_system` for an already parsed document; ``path`` anchors relative files."""
    base = path.parent
    p = _Problems(str(path))
    p.unknown_keys(doc, _TOP_KEYS, "")
    exp_doc = doc.get("experiment")
    if not isinstance(exp_doc, dict):
        p.add("missing table [experiment] (with stop_time_s)")
        exp_doc = {}
    p.unknown_keys(exp_doc, _EXPERIMENT_KEYS, "experiment.")
    comps_doc = doc.get("components")
    if not isinstance(comps_doc, dict) or not comps_doc:
        p.add("missing [components.NAME] tables: a system needs at least one component")
        comps_doc = {}

    components: dict[str, Component] = {}
    for name, cdoc in comps_doc.items():
        where = f"components.{name}"
        if not name.isidentifier():
            p.add(f"component name {name!r}: expected an identifier (letters, digits, _)")
            continue
        if not isinstance(cdoc, dict):
            p.add(f"{where}: expected a table, got {type(cdoc).__name__}")
            continue
        if "fmu" in cdoc:
            p.unknown_keys(cdoc, _FMU_KEYS, f"{where}.")
            fmu_name = cdoc["fmu"]
            if not isinstance(fmu_name, str):
                p.add(f"{where}.fmu: expected a file name, got {fmu_name!r}")
                continue
            fmu_path = _resolve_fmu(fmu_name, base, Path(fmu_dir))
            if fmu_path is None:
                p.add(f"{where}.fmu: {fmu_name!r} not found: looked for {base / fmu_name} and "
                      f"{Path(fmu_dir) / fmu_name} (build it with 'python -m cosim build')")
                continue
            params = cdoc.get("parameters", {})
            if not isinstance(params, dict):
                p.add(f"{where}.parameters: expected a table, got {params!r}")
                params = {}
            realtime = cdoc.get("realtime", False)
            if not isinstance(realtime, bool):
                p.add(f"{where}.realtime: expected true or false, got {realtime!r}")
                realtime = False
            components[name] = FmuComponent(name=name, fmu=fmu_path, interface=read_interface(fmu_path),
                                            parameters=dict(params), realtime=realtime)
        elif "schedule" in cdoc or "time_s" in cdoc:
            p.unknown_keys(cdoc, _SCHEDULE_KEYS, f"{where}.")
            interp = cdoc.get("interpolation")
            if interp is None:
                p.add(f"{where}.interpolation: required, expected 'hold' or 'linear'")
                continue
            try:
                if "schedule" in cdoc:
                    if "time_s" in cdoc or "values" in cdoc:
                        p.add(f"{where}: give either 'schedule' (a CSV) or inline 'time_s'/'values', not both")
                        continue
                    source = (base / str(cdoc["schedule"])).resolve()
                    table = read_schedule_csv(source, interp)
                    if "units" in cdoc:
                        table = ScheduleTable(time_s=table.time_s, values=table.values,
                                              interpolation=interp,
                                              units={**table.units, **dict(cdoc["units"])})
                else:
                    source = None
                    values = cdoc.get("values")
                    if not isinstance(values, dict):
                        p.add(f"{where}.values: expected a table of signal = [numbers], got {values!r}")
                        continue
                    table = ScheduleTable(time_s=tuple(float(t) for t in cdoc["time_s"]),
                                          values={k: tuple(float(x) for x in v) for k, v in values.items()},
                                          interpolation=interp, units=dict(cdoc.get("units", {})))
            except (ConfigError, TypeError, ValueError) as exc:
                p.add(f"{where}: {exc}")
                continue
            components[name] = ScheduleComponent(name=name, table=table, source=source)
        else:
            p.add(f"{where}: expected 'fmu = \"X.fmu\"' or a schedule ('schedule' or 'time_s'), "
                  f"got keys {sorted(cdoc)}")

    experiment = None
    try:
        exp_kwargs = {k: exp_doc[k] for k in ("stop_time_s", "step_s", "overrun", "coupling", "exchange_after_init")
                      if k in exp_doc}
        if stop_time_s is not None:
            exp_kwargs["stop_time_s"] = stop_time_s
        if coupling is not None:
            exp_kwargs["coupling"] = coupling
        if "stop_time_s" not in exp_kwargs:
            p.add("experiment.stop_time_s: required (seconds)")
        else:
            experiment = Experiment(**exp_kwargs)
    except ConfigError as exc:
        p.add(str(exc))
    report = None
    if "report" in doc:
        rep_doc = doc["report"]
        if not isinstance(rep_doc, dict):
            p.add(f"report: expected a table, got {rep_doc!r}")
        else:
            p.unknown_keys(rep_doc, _REPORT_KEYS, "report.")
            if "kind" not in rep_doc:
                p.add(f"report.kind: required, expected one of {list(REPORT_KINDS)}")
            else:
                try:
                    report = ReportSpec(kind=rep_doc["kind"], test=rep_doc.get("test"))
                except ConfigError as exc:
                    p.add(str(exc))
    p.raise_if_any()  # wiring checks below need every component
    if "stop_when" in exp_doc and experiment is not None:
        cond = _check_stop_when(exp_doc["stop_when"], components, p)
        experiment = dataclasses.replace(experiment, stop_when=cond)

    # --- parameters -----------------------------------------------------------------------
    params: dict[str, dict[str, Any]] = {n: dict(c.parameters) for n, c in components.items()
                                         if isinstance(c, FmuComponent)}
    for text in overrides:
        try:
            comp, name, value = parse_override(text)
        except ConfigError as exc:
            p.add(str(exc))
            continue
        if comp not in components:
            p.add(f"--set {text!r}: no component {comp!r} ({_near(comp, list(components))})")
        elif comp not in params:
            p.add(f"--set {text!r}: component {comp!r} is a schedule, it has no parameters")
        else:
            params[comp][name] = value
    for comp, values in params.items():
        iface = components[comp].interface  # type: ignore[union-attr]
        param_names = iface.names("parameter")
        for name, value in values.items():
            var = iface.variables.get(name)
            if var is None:
                p.add(f"components.{comp}.parameters: {iface.model_identifier} has no variable "
                      f"{name!r} ({_near(name, param_names)})")
            elif var.causality != "parameter":
                p.add(f"components.{comp}.parameters: {name!r} is {_a(var.causality)}, not a "
                      f"parameter ({_near(name, param_names)})")
            elif (expected := _check_value(var, value)) is not None:
                p.add(f"components.{comp}.parameters.{name}: expected {expected} ({var.type}), "
                      f"got {value!r}")
        if isinstance(components[comp], FmuComponent):
            c = components[comp]
            components[comp] = dataclasses.replace(c, parameters=values)  # type: ignore[type-var]

    # --- order ----------------------------------------------------------------------------
    order = list(components)
    if "order" in exp_doc:
        given = exp_doc["order"]
        if not isinstance(given, list) or not all(isinstance(x, str) for x in given):
            p.add(f"experiment.order: expected a list of component names, got {given!r}")
        else:
            for x in given:
                if x not in components:
                    p.add(f"experiment.order: no component {x!r} ({_near(x, order)})")
            missing = [c for c in components if c not in given]
            dup = sorted({x for x in given if given.count(x) > 1})
            if missing:
                p.add(f"experiment.order: expected every component once, missing {missing}")
            if dup:
                p.add(f"experiment.order: expected every component once, repeated {dup}")
            if not missing and not dup and all(x in components for x in given):
                order = list(given)

    # --- connections ----------------------------------------------------------------------
    connections = _check_connections(doc.get("connections", []), components, p)
    p.raise_if_any()

    # Schedule signals without a declared unit take the unit of the input they drive.
    for name, comp in list(components.items()):
        if isinstance(comp, ScheduleComponent):
            units = dict(comp.table.units)
            for con in connections:
                if con.source.component == name and con.source.variable not in units:
                    tgt = components[con.target.component]
                    unit = tgt.interface.variables[con.target.variable].unit  # type: ignore[union-attr]
                    if unit is not None:
                        units[con.source.variable] = unit
            t = comp.table
            components[name] = ScheduleComponent(
                name=name, source=comp.source,
                table=ScheduleTable(time_s=t.time_s, values=t.values, interpolation=t.interpolation,
                                    units=units))
    assert experiment is not None  # raise_if_any above guarantees it
    return SystemConfig(path=path, experiment=experiment,
                        components=tuple(components[n] for n in order), connections=tuple(connections),
                        report=report)


def _check_stop_when(text: Any, components: Mapping[str, Component], p: _Problems) -> StopCondition | None:
    """The parsed ``stop_when`` if it names an existing numeric output, else None (problem added)."""
    try:
        cond = parse_stop_when(text)
    except ConfigError as exc:
        p.add(str(exc))
        return None
    comp = components.get(cond.component)
    if comp is None:
        p.add(f"experiment.stop_when: no component {cond.component!r} ({_near(cond.component, list(components))})")
        return None
    outs = {v.name: v for v in outputs_of(comp)}
    var = outs.get(cond.variable)
    if var is None:
        p.add(f"experiment.stop_when: {cond.component!r} has no output {cond.variable!r} "
              f"({_side_hint(comp, cond.variable, 'output')}{_near(cond.variable, list(outs))})")
        return None
    if var.type not in ("Real", "Integer", "Enumeration", "Boolean"):
        p.add(f"experiment.stop_when: {cond.component}.{cond.variable} is a {var.type}, expected a number")
        return None
    return cond


def _split_ref(text: Any, p: _Problems, where: str) -> tuple[str, str] | None:
    if not isinstance(text, str) or "." not in text:
        p.add(f"{where}: expected 'component.variable', got {text!r}")
        return None
    comp, _, var = text.partition(".")
    return comp, var


def _check_connections(raw: Any, components: Mapping[str, Component], p: _Problems) -> list[Connection]:
    if not isinstance(raw, list):
        p.add(f"connections: expected a list of [source, target] pairs, got {raw!r}")
        return []
    out: list[Connection] = []
    driven: dict[str, str] = {}
    for i, pair in enumerate(raw):
        where = f"connections[{i}]"
        if not (isinstance(pair, list) and len(pair) == 2):
            p.add(f"{where}: expected [\"source.output\", \"target.input\"], got {pair!r}")
            continue
        src, tgt = _split_ref(pair[0], p, where), _split_ref(pair[1], p, where)
        if src is None or tgt is None:
            continue
        ok = True
        for comp, role in ((src[0], "source"), (tgt[0], "target")):
            if comp not in components:
                p.add(f"{where}: {role} component {comp!r} does not exist ({_near(comp, list(components))})")
                ok = False
        if not ok:
            continue
        s_comp, t_comp = components[src[0]], components[tgt[0]]
        s_out = {v.name: v for v in outputs_of(s_comp)}
        t_in = {v.name: v for v in inputs_of(t_comp)}
        if (src[1] == "*") != (tgt[1] == "*"):
            p.add(f"{where}: a wildcard connects 'a.*' to 'b.*', got {pair!r}")
            continue
        if src[1] == "*":
            names = [n for n in s_out if n in t_in]
            if not names:
                p.add(f"{where}: {src[0]!r} and {tgt[0]!r} share no output->input names "
                      f"({src[0]} outputs: {', '.join(list(s_out)[:8])}; "
                      f"{tgt[0]} inputs: {', '.join(list(t_in)[:8])})")
                continue
            pairs = [(n, n) for n in names]
        else:
            pairs = [(src[1], tgt[1])]
        for s_name, t_name in pairs:
            s_var, t_var = s_out.get(s_name), t_in.get(t_name)
            label = f"{where} {src[0]}.{s_name} -> {tgt[0]}.{t_name}"
            if s_var is None:
                p.add(f"{label}: {src[0]!r} has no output {s_name!r} "
                      f"({_side_hint(s_comp, s_name, 'output')}{_near(s_name, list(s_out))})")
            if t_var is None:
                p.add(f"{label}: {tgt[0]!r} has no input {t_name!r} "
                      f"({_side_hint(t_comp, t_name, 'input')}{_near(t_name, list(t_in))})")
            if s_var is None or t_var is None:
                continue
            if s_var.type != t_var.type:
                p.add(f"{label}: type mismatch, {s_var.type} output to {t_var.type} input")
                continue
            if s_var.unit is not None and t_var.unit is not None and s_var.unit != t_var.unit:
                p.add(f"{label}: unit mismatch, {s_var.unit!r} output to {t_var.unit!r} input")
                continue
            key = f"{tgt[0]}.{t_name}"
            if key in driven:
                p.add(f"{label}: input {key} is already driven by {driven[key]}")
                continue
            driven[key] = f"{src[0]}.{s_name}"
            out.append(Connection(source=VarRef(component=src[0], variable=s_name),
                                  target=VarRef(component=tgt[0], variable=t_name)))
    return out


def _side_hint(comp: Component, name: str, wanted: str) -> str:
    if isinstance(comp, FmuComponent):
        var = comp.interface.variables.get(name)
        if var is not None:
            return f"{name!r} is {_a(var.causality)}, not {_a(wanted)}; "
    return ""
