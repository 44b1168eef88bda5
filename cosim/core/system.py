"""System configuration: which components, how they are wired, how long to run (a TOML file).

This module is the loader (:func:`load_system`, :func:`system_from_dict`: one parser per section);
the records it returns are in :mod:`cosim.core.system_records`, what an FMU offers in
:mod:`cosim.core.interface`, the checks against the modelDescriptions in
:mod:`cosim.core.system_checks`.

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
    title = "my path"            # optional: the run's name in the report (default: "test N" for
                                 # the paper's systems/testN.toml, else the file's stem)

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
import tomllib
from pathlib import Path
from typing import Any, Mapping, Sequence

from cosim.core.errors import ConfigError
from cosim.core.fmu_choice import with_fmus
from cosim.core.toml_file import read_toml
from cosim.core.interface import read_interface
from cosim.core.paths import DEFAULT_FMU_DIR
from cosim.core.schedule import ScheduleTable, read_schedule_csv
from cosim.core.start_posture import with_start_postures
from cosim.core.system_checks import Problems, check_connections, check_parameters, check_stop_when, near
# The records live in cosim.core.system_records; these are re-exported for their importers here
# (the master, the sweep) and because SystemConfig is what this module's loader returns.
from cosim.core.system_records import (REPORT_KINDS, Component, Connection, Experiment, FmuComponent, ParamValue,
                                       ReportSpec, ScheduleComponent, SystemConfig, outputs_of)

__all__ = ["load_system", "system_from_dict", "parse_override", "SystemConfig", "FmuComponent", "ParamValue",
           "outputs_of"]

_TOP_KEYS = ("experiment", "components", "connections", "report")
_EXPERIMENT_KEYS = ("stop_time_s", "step_s", "order", "stop_when", "overrun", "coupling", "exchange_after_init")
_REPORT_KEYS = ("kind", "test", "title")
_FMU_KEYS = ("fmu", "parameters", "realtime")
_SCHEDULE_KEYS = ("schedule", "time_s", "values", "units", "interpolation")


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


def load_system(path: Path | str, *, overrides: Sequence[str] = (), stop_time_s: float | None = None,
                coupling: str | None = None, fmu_dir: Path = DEFAULT_FMU_DIR,
                override_prefix: str = "--set ", fmus: Mapping[str, str] | None = None) -> SystemConfig:
    """Load and check a system TOML file.

    Args:
        path: the TOML file.
        overrides: ``"COMPONENT.PARAMETER=VALUE"`` strings (the CLI's ``--set``), applied after
            the file's ``parameters`` and checked the same way.
        override_prefix: how a problem names an override: this, then ``COMPONENT.PARAMETER``
            (a sweep names its own table, e.g. ``"grid."``).
        stop_time_s: replaces ``experiment.stop_time_s`` when given.
        coupling: replaces ``experiment.coupling`` when given.
        fmu_dir: where FMU names not found next to the TOML file are looked up.
        fmus: component -> FMU file replacing the file's choice (the CLI's ``--fmu``,
            :mod:`cosim.core.fmu_choice`).

    Raises:
        ConfigError: listing every problem of the file (unknown keys, missing FMUs, bad wiring,
            parameters) with the file name.
    """
    path = Path(path).resolve()
    doc = with_fmus(read_toml(path, "system file"), fmus or {}, str(path))
    return system_from_dict(doc, path=path, overrides=overrides, stop_time_s=stop_time_s, coupling=coupling,
                            fmu_dir=fmu_dir, override_prefix=override_prefix)


def system_from_dict(doc: Mapping[str, Any], *, path: Path, overrides: Sequence[str] = (),
                     stop_time_s: float | None = None, coupling: str | None = None,
                     fmu_dir: Path = DEFAULT_FMU_DIR, override_prefix: str = "--set ") -> SystemConfig:
    """Like :func:`load_system` for an already parsed document; ``path`` anchors relative files.

    One error lists every problem found: the sections on their own ([experiment],
    [components.*], [report]), the parameters and ``--set`` of every component that loaded, and,
    when every component loaded, what needs them all (stop_when, order, connections).
    Then every controller's path is checked (parameters, waypoint file, reach on the posture-table
    grid) and each plant slot it drives is given its start posture (:mod:`cosim.core.start_posture`);
    an invalid path is a ConfigError too, before any FMU starts.
    """
    p = Problems(str(path), top_keys=_TOP_KEYS)
    p.unknown_keys(doc, _TOP_KEYS, "")
    exp_doc = _experiment_table(doc, p)
    components = _parse_components(doc, path.parent, Path(fmu_dir), p)
    experiment = _parse_experiment(exp_doc, stop_time_s, coupling, p)
    report = _parse_report(doc, p)
    declared = doc.get("components") if isinstance(doc.get("components"), dict) else {}
    # Parameters need only their own component, so they are checked even when other sections
    # have problems: one error then lists every typo of the file.
    _apply_parameters(components, overrides, p, declared=declared, prefix=override_prefix)
    stop_when, order, connections = None, list(components), []
    if components and set(components) == set(declared):  # the wiring needs every component: a missing one is noise
        if "stop_when" in exp_doc:
            stop_when = check_stop_when(exp_doc["stop_when"], components, p)
        order = _parse_order(exp_doc, components, p)
        connections = check_connections(doc.get("connections", []), components, p)
    p.raise_if_any()
    assert experiment is not None  # raise_if_any above guarantees it
    experiment = dataclasses.replace(experiment, stop_when=stop_when)
    warnings: list[str] = []
    path_problems = Problems(str(path))
    components = with_start_postures(components, connections, path.parent, warnings, path_problems.items)
    path_problems.raise_if_any()  # a controller's path that cannot run: before any FMU starts
    _units_from_inputs(components, connections)
    return SystemConfig(path=path, experiment=experiment,
                        components=tuple(components[n] for n in order), connections=tuple(connections),
                        report=report, warnings=tuple(warnings))


# --- [experiment] --------------------------------------------------------------------------------

def _experiment_table(doc: Mapping[str, Any], p: Problems) -> Mapping[str, Any]:
    exp_doc = doc.get("experiment")
    if not isinstance(exp_doc, dict):
        p.add("missing table [experiment] (with stop_time_s)")
        exp_doc = {}
    p.unknown_keys(exp_doc, _EXPERIMENT_KEYS, "experiment.")
    return exp_doc


def _parse_experiment(exp_doc: Mapping[str, Any], stop_time_s: float | None, coupling: str | None,
                      p: Problems) -> Experiment | None:
    """The experiment without its ``stop_when`` (checked once the components are known)."""
    kwargs = {k: exp_doc[k] for k in ("stop_time_s", "step_s", "overrun", "coupling", "exchange_after_init")
              if k in exp_doc}
    if stop_time_s is not None:
        kwargs["stop_time_s"] = stop_time_s
    if coupling is not None:
        kwargs["coupling"] = coupling
    if "stop_time_s" not in kwargs:
        p.add("experiment.stop_time_s: required (seconds)")
        return None
    try:
        return Experiment(**kwargs)
    except ConfigError as exc:
        p.add(str(exc))
        return None


def _parse_order(exp_doc: Mapping[str, Any], components: Mapping[str, Component], p: Problems) -> list[str]:
    """``experiment.order`` if it names every component once, else the order of [components.*]."""
    order = list(components)
    if "order" not in exp_doc:
        return order
    given = exp_doc["order"]
    if not isinstance(given, list) or not all(isinstance(x, str) for x in given):
        p.add(f"experiment.order: expected a list of component names, got {given!r}")
        return order
    for x in given:
        if x not in components:
            p.add(f"experiment.order: no component {x!r} ({near(x, order)})")
    missing = [c for c in components if c not in given]
    dup = sorted({x for x in given if given.count(x) > 1})
    if missing:
        p.add(f"experiment.order: expected every component once, missing {missing}")
    if dup:
        p.add(f"experiment.order: expected every component once, repeated {dup}")
    if not missing and not dup and all(x in components for x in given):
        return list(given)
    return order


# --- [components.*] ------------------------------------------------------------------------------

def _parse_components(doc: Mapping[str, Any], base: Path, fmu_dir: Path, p: Problems) -> dict[str, Component]:
    """Every valid ``[components.NAME]`` table, in file order (a bad one adds its problems)."""
    comps_doc = doc.get("components")
    if not isinstance(comps_doc, dict) or not comps_doc:
        p.add("missing [components.NAME] tables: a system needs at least one component")
        return {}
    components: dict[str, Component] = {}
    for name, cdoc in comps_doc.items():
        where = f"components.{name}"
        if not name.isidentifier():
            p.add(f"component name {name!r}: expected an identifier (letters, digits, _)")
            continue
        if not isinstance(cdoc, dict):
            p.add(f"{where}: expected a table, got {type(cdoc).__name__}")
            continue
        comp: Component | None
        if "fmu" in cdoc:
            comp = _parse_fmu(name, cdoc, base, fmu_dir, p)
        elif "schedule" in cdoc or "time_s" in cdoc:
            comp = _parse_schedule(name, cdoc, base, p)
        else:
            p.add(f"{where}: expected 'fmu = \"X.fmu\"' or a schedule ('schedule' or 'time_s'), "
                  f"got keys {sorted(cdoc)}")
            comp = None
        if comp is not None:
            components[name] = comp
    return components


def _parse_fmu(name: str, cdoc: Mapping[str, Any], base: Path, fmu_dir: Path, p: Problems) -> FmuComponent | None:
    where = f"components.{name}"
    p.unknown_keys(cdoc, _FMU_KEYS, f"{where}.")
    fmu_name = cdoc["fmu"]
    if not isinstance(fmu_name, str):
        p.add(f"{where}.fmu: expected a file name, got {fmu_name!r}")
        return None
    fmu_path = _resolve_fmu(fmu_name, base, fmu_dir)
    if fmu_path is None:
        p.add(f"{where}.fmu: {fmu_name!r} not found: looked for {base / fmu_name} and "
              f"{fmu_dir / fmu_name} (build it with 'python -m cosim build')")
        return None
    params = cdoc.get("parameters", {})
    if not isinstance(params, dict):
        p.add(f"{where}.parameters: expected a table, got {params!r}")
        params = {}
    realtime = cdoc.get("realtime", False)
    if not isinstance(realtime, bool):
        p.add(f"{where}.realtime: expected true or false, got {realtime!r}")
        realtime = False
    return FmuComponent(name=name, fmu=fmu_path, interface=read_interface(fmu_path),
                        parameters=dict(params), realtime=realtime)


def _resolve_fmu(name: str, base: Path, fmu_dir: Path) -> Path | None:
    for candidate in (base / name, fmu_dir / name):
        if candidate.is_file():
            return candidate.resolve()
    return None


def _parse_schedule(name: str, cdoc: Mapping[str, Any], base: Path, p: Problems) -> ScheduleComponent | None:
    """A schedule from a CSV next to the file (``schedule``) or inline (``time_s``/``values``)."""
    where = f"components.{name}"
    p.unknown_keys(cdoc, _SCHEDULE_KEYS, f"{where}.")
    interp = cdoc.get("interpolation")
    if interp is None:
        p.add(f"{where}.interpolation: required, expected 'hold' or 'linear'")
        return None
    if "schedule" in cdoc and ("time_s" in cdoc or "values" in cdoc):
        p.add(f"{where}: give either 'schedule' (a CSV) or inline 'time_s'/'values', not both")
        return None
    if "schedule" not in cdoc and not isinstance(cdoc.get("values"), dict):
        p.add(f"{where}.values: expected a table of signal = [numbers], got {cdoc.get('values')!r}")
        return None
    try:
        if "schedule" in cdoc:
            source = (base / str(cdoc["schedule"])).resolve()
            table = read_schedule_csv(source, interp)
            if "units" in cdoc:
                table = ScheduleTable(time_s=table.time_s, values=table.values, interpolation=interp,
                                      units={**table.units, **dict(cdoc["units"])})
        else:
            source = None
            table = ScheduleTable(time_s=tuple(float(t) for t in cdoc["time_s"]),
                                  values={k: tuple(float(x) for x in v) for k, v in cdoc["values"].items()},
                                  interpolation=interp, units=dict(cdoc.get("units", {})))
    except (ConfigError, TypeError, ValueError) as exc:
        p.add(f"{where}: {exc}")
        return None
    return ScheduleComponent(name=name, table=table, source=source)


def _units_from_inputs(components: dict[str, Component], connections: Sequence[Connection]) -> None:
    """Schedule signals without a declared unit take the unit of the input they drive (in place)."""
    for name, comp in list(components.items()):
        if not isinstance(comp, ScheduleComponent):
            continue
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
            table=ScheduleTable(time_s=t.time_s, values=t.values, interpolation=t.interpolation, units=units))


# --- parameters and --set ------------------------------------------------------------------------

def _apply_parameters(components: dict[str, Component], overrides: Sequence[str], p: Problems, *,
                      declared: Mapping[str, Any], prefix: str) -> None:
    """Apply the ``--set`` overrides over the FMU components' ``parameters`` and check them all
    against the modelDescriptions (components replaced in place). An override of a ``declared``
    component that did not load is skipped: that component's own problem is reported. A problem
    of an override is named ``prefix + COMPONENT.PARAMETER``."""
    params: dict[str, dict[str, Any]] = {n: dict(c.parameters) for n, c in components.items()
                                         if isinstance(c, FmuComponent)}
    labels: dict[str, dict[str, str]] = {n: {} for n in params}
    for text in overrides:
        try:
            comp, name, value = parse_override(text)
        except ConfigError as exc:
            p.add(str(exc))
            continue
        if comp not in components:
            if comp not in declared:
                p.add(f"{prefix}{comp}.{name}: no component {comp!r} ({near(comp, list(declared))})")
        elif comp not in params:
            p.add(f"{prefix}{comp}.{name}: component {comp!r} is a schedule, it has no parameters")
        else:
            params[comp][name] = value
            labels[comp][name] = f"{prefix}{comp}.{name}"
    for comp, values in params.items():
        fmu = components[comp]
        assert isinstance(fmu, FmuComponent)  # params holds the FMU components only
        check_parameters(fmu, values, p, labels=labels[comp])
        components[comp] = dataclasses.replace(fmu, parameters=values)


# --- [report] ------------------------------------------------------------------------------------

def _parse_report(doc: Mapping[str, Any], p: Problems) -> ReportSpec | None:
    if "report" not in doc:
        return None
    rep_doc = doc["report"]
    if not isinstance(rep_doc, dict):
        p.add(f"report: expected a table, got {rep_doc!r}")
        return None
    p.unknown_keys(rep_doc, _REPORT_KEYS, "report.")
    if "kind" not in rep_doc:
        p.add(f"report.kind: required, expected one of {list(REPORT_KINDS)}")
        return None
    try:
        return ReportSpec(kind=rep_doc["kind"], test=rep_doc.get("test"), title=rep_doc.get("title"))
    except ConfigError as exc:
        p.add(str(exc))
        return None
