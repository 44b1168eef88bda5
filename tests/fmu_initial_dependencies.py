"""Do an FMU's initial outputs depend on exactly the inputs its ModelStructure says?

Test helper (imported by the FMU tests of every package; ``tests/`` is on ``sys.path`` through
its ``conftest.py``). :func:`check` runs the FMU in a spawned child (pythonfmu FMUs are never
loaded into the test process, see :mod:`cosim.core.isolation`): one instance, re-initialized with
``fmi2Reset`` for each case. A case sets every input to a base value, then its perturbed inputs,
all between ``enterInitializationMode`` and ``exitInitializationMode``, and reads every output.

Compared with the base case, an output that changes must list a perturbed input among its
``InitialUnknowns`` dependencies (equivalently: an output declared independent of the perturbed
inputs keeps its value), and every input an output lists must change it in some case. Each Real
input is perturbed twice, by +0.37 and to NaN (a non-finite value is where "read" shows even
when the value is only checked); an Integer by +3, a Boolean flipped. Outputs that differ
between two identical base runs (a round-trip time) are reported apart and not judged.
"""

from __future__ import annotations

import math
import tempfile
from typing import Any, Mapping, Sequence

_TYPES = ("Real", "Integer", "Boolean", "String")


def _base_value(var: Any) -> Any:
    start = var.start
    if var.type == "Real":
        return float(start or 0.0) + 0.11
    if var.type == "Integer":
        return int(start or 0)
    if var.type == "Boolean":
        return str(start).lower() in ("true", "1")
    return start or ""


def _perturbations(var: Any) -> list[Any]:
    base = _base_value(var)
    if var.type == "Real":
        return [base + 0.37, math.nan]
    if var.type == "Integer":
        return [base + 3]
    if var.type == "Boolean":
        return [not base]
    return [base + "x"]


def _set(fmu: Any, var: Any, value: Any) -> None:
    setter = {"Real": fmu.setReal, "Integer": fmu.setInteger, "Boolean": fmu.setBoolean,
              "String": fmu.setString}[var.type]
    setter([var.valueReference], [value])


def _get_all(fmu: Any, outputs: Sequence[Any]) -> dict[str, Any]:
    values: dict[str, Any] = {}
    for typ in _TYPES:
        group = [v for v in outputs if v.type == typ]
        if not group:
            continue
        getter = {"Real": fmu.getReal, "Integer": fmu.getInteger, "Boolean": fmu.getBoolean,
                  "String": fmu.getString}[typ]
        values.update(zip([v.name for v in group], getter([v.valueReference for v in group])))
    return values


def initial_outputs(fmu_path: str, parameters: Mapping[str, Any],
                    cases: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """In the child: every output after initialization, for the base inputs overridden by each case."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(fmu_path)
    by_name = {v.name: v for v in md.modelVariables}
    inputs = [v for v in md.modelVariables if v.causality == "input"]
    outputs = [v for v in md.modelVariables if v.causality == "output"]
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmu_path, tempfile.mkdtemp(prefix="deps_")),
                    modelIdentifier=md.coSimulation.modelIdentifier, instanceName="probe")
    fmu.instantiate(loggingOn=False)
    results = []
    for k, case in enumerate(cases):
        if k:
            fmu.terminate()
            fmu.reset()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        for name, value in parameters.items():
            _set(fmu, by_name[name], value)
        for var in inputs:
            _set(fmu, var, case.get(var.name, _base_value(var)))
        fmu.exitInitializationMode()
        results.append(_get_all(fmu, outputs))
    return results  # the child ends with os._exit: the instance is never freed


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def check(fmu_path: str, *, parameters: Mapping[str, Any] | None = None,
          wall_clock: Sequence[str] = ()) -> tuple[list[str], set[str]]:
    """``(problems, noisy outputs)`` for the FMU at ``fmu_path``, ``parameters`` set in every case.

    ``wall_clock``: outputs that count what the wall clock did (a link's drops, round trips), which
    no perturbation can tell from an input's effect; they are left out like the noisy ones."""
    from fmpy import read_model_description

    from cosim.core.isolation import run_in_subprocess

    md = read_model_description(fmu_path)
    inputs = [v for v in md.modelVariables if v.causality == "input"]
    initial = {u.variable.name: {d.name for d in (u.dependencies or [])} for u in md.initialUnknowns}
    missing = [u.variable.name for u in md.initialUnknowns if u.dependencies is None]
    problems = [f"{n}: InitialUnknown without a dependencies attribute (FMI 2.0: every known)" for n in missing]
    cases = [{v.name: value} for v in inputs for value in _perturbations(v)]
    results = run_in_subprocess(initial_outputs, fmu_path, dict(parameters or {}), [{}, {}] + cases)
    base, again = results[0], results[1]
    noisy = {n for n in base if not _same(base[n], again[n])} | set(wall_clock)
    observed: dict[str, set[str]] = {n: set() for n in base}
    for case, outputs in zip(cases, results[2:]):
        for name, value in outputs.items():
            if name in noisy or _same(value, base[name]):
                continue
            if not set(case) & initial.get(name, set()):
                problems.append(f"{name} changed ({base[name]!r} -> {value!r}) when {sorted(case)} were "
                                f"perturbed, but its initial dependencies list none of them")
            observed[name] |= set(case)
    input_names = {v.name for v in inputs}
    for name, listed in initial.items():
        if name in noisy:
            continue
        for unseen in sorted((listed & input_names) - observed[name]):
            problems.append(f"{name} lists input {unseen} but no perturbation of it changed the output")
    return problems, noisy
