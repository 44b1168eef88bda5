"""docs/variables.md is the variable tables, and the FMU reference page's controller table
(docs/pages/reference/fmus.md) names every parameter."""

from __future__ import annotations

import dataclasses
import re

from cosim.core.paths import REPO_ROOT
from cosim.packaging.fmu_build import REGISTRY
from cosim.packaging.variable_docs import DOCS_PATH, fmu_section, variables_markdown
from fmu_controller import controller_spec
from fmu_controller.mpc_config import MpcConfig
from plant_models.params import MOTOR_NAMES, TORQUE_NAMES


def test_the_committed_page_is_the_tables():
    assert DOCS_PATH.read_text(encoding="utf-8") == variables_markdown(), \
        "docs/variables.md is stale: run python -m cosim variables --out docs/variables.md"


def test_every_variable_has_one_row_with_its_start():
    for spec in REGISTRY:
        section = fmu_section(spec)
        rows = [line for line in section.splitlines() if line.startswith("| `")]
        variables = spec.variables()
        assert [r.split("`")[1] for r in rows] == ([v.name for v in variables if v.causality == "parameter"]
                                                   + [v.name for v in variables if v.causality != "parameter"])
    tendon = fmu_section(next(s for s in REGISTRY if s.name == "TendonMpc"))
    horizon = next(line for line in tendon.splitlines() if line.startswith("| `N` |"))
    assert f"| {MpcConfig().horizon} |" in horizon  # the core's default, not a number of its own


def test_a_changed_default_changes_the_page():
    spec = next(s for s in REGISTRY if s.name == "TendonMpc")
    table = spec.variables()
    changed = tuple(dataclasses.replace(v, start=v.start + 1.0) if v.name == "tau_max" else v for v in table)
    spec_changed = type("Changed", (), {"name": spec.name, "table": spec.table, "variables": lambda self: changed})()
    row = next(line for line in fmu_section(spec_changed).splitlines() if line.startswith("| `tau_max` |"))
    tau_max = next(v for v in table if v.name == "tau_max")
    assert f"| {tau_max.start + 1.0!r} |" in row


#: The page whose TendonMpc table says what each controller variable means.
FMU_REFERENCE = REPO_ROOT / "docs" / "pages" / "reference" / "fmus.md"


def _reference_controller_names() -> set[str]:
    """Every backticked name in the FMU reference's TendonMpc variable table, `<m>`/`<t>` expanded."""
    text = FMU_REFERENCE.read_text(encoding="utf-8")
    start = text.index("**`TendonMpc.fmu`**")
    table = text[text.index("| name |", start):text.index("\n\n", text.index("| name |", start))]
    names: set[str] = set()
    for line in table.splitlines()[2:]:
        first_cell = line.split("|")[1]
        for name in re.findall(r"`([^`]+)`", first_cell):
            if "<m>" in name:
                names |= {name.replace("<m>", m) for m in MOTOR_NAMES}
            elif "<t>" in name:
                names |= {name.replace("<t>", t) for t in TORQUE_NAMES}
            elif name.endswith("_x/y/z"):
                names |= {name[:-len("x/y/z")] + a for a in "xyz"}
            else:
                names.add(name)
    return names


def test_the_reference_names_every_controller_parameter():
    documented = _reference_controller_names()
    missing = [p.name for p in controller_spec.PARAMETERS if p.name not in documented]
    assert missing == [], f"{FMU_REFERENCE.name}'s TendonMpc table lacks {missing}"
    unknown = sorted(n for n in documented if n not in {v.name for v in controller_spec.VARIABLES}
                     and not n.startswith("plan_"))
    assert unknown == [], f"{FMU_REFERENCE.name}'s TendonMpc table names {unknown}, which TendonMpc.fmu does not have"
