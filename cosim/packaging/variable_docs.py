"""``docs/variables.md``: every variable of every FMU, written from the variable tables.

The tables (:data:`cosim.packaging.fmu_build.REGISTRY`'s ``table`` modules) are the one place a
variable, its unit and its start value are declared; the wrappers register them and the build
writes the modelDescription from them. This page is the same tables in Markdown, so the
documented defaults cannot drift from the shipped ones: ``python -m cosim variables --out
docs/variables.md`` rewrites it, and a test fails while the committed page differs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

from cosim.core.paths import REPO_ROOT
from cosim.packaging.fmu_build import REGISTRY, FmuSpec
from plant_models.variable_spec import VariableSpec

#: Where the page lives in the repository.
DOCS_PATH = REPO_ROOT / "docs" / "variables.md"

_HEADER = ("# FMU variables\n\n"
           "Written by `python -m cosim variables --out docs/variables.md` from the variable tables "
           "(`plant_models/plant_spec.py`, `fmu_controller/controller_spec.py`, `cosim/hil/spec.py`); "
           "do not edit by hand. Start values of parameters are the defaults a system gets when it sets none. "
           "A controller parameter's default is its `MpcConfig` (or `SupervisorConfig`) field's default.\n")


def _cell(text: object) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _start(variable: VariableSpec) -> str:
    if variable.start is None:
        return ""
    if variable.type == "String":
        return f'"{variable.start}"'
    return repr(variable.start)


def variable_rows(variables: Iterable[VariableSpec]) -> list[str]:
    """One Markdown table row per variable: name, causality, type, unit, start, description."""
    rows = ["| name | causality | type | unit | start | description |", "|---|---|---|---|---|---|"]
    for v in variables:
        rows.append(f"| `{v.name}` | {v.causality} | {v.type} | {v.unit or ''} | {_cell(_start(v))} "
                    f"| {_cell(v.description)} |")
    return rows


def fmu_section(spec: FmuSpec) -> str:
    """The page's section of one FMU: its parameters first (what a user sets), then the rest."""
    variables = spec.variables()
    parameters = [v for v in variables if v.causality == "parameter"]
    signals = [v for v in variables if v.causality != "parameter"]
    return "\n".join([f"## {spec.name}.fmu", "", f"From `{spec.table}`.", "", "### Parameters", "",
                      *variable_rows(parameters), "", "### Inputs and outputs", "", *variable_rows(signals), ""])


def variables_markdown(registry: Iterable[FmuSpec] = REGISTRY) -> str:
    """The whole page: every registered FMU that has a variable table."""
    sections = [fmu_section(spec) for spec in registry if spec.table is not None]
    return _HEADER + "\n" + "\n".join(sections)


def write_variables_markdown(out: Path = DOCS_PATH) -> Path:
    """Write the page to ``out``; returns it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(variables_markdown(), encoding="utf-8")
    return out
