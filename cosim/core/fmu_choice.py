"""Choosing a component's FMU from the command line: ``cosim run --fmu controller=TendonMpcNative.fmu``.

A system file names one FMU per component; the same system run with another FMU in a slot (the
native controller in place of the Python one, a robot adapter in place of the plant) is the same
experiment, so it is an option of the run, not a copy of the file. The choice replaces the
component's ``fmu`` key before the file is checked, so every check (the FMU found, its
parameters, the wiring) applies to the FMU actually run.
"""

from __future__ import annotations

import copy
from typing import Any, Mapping, Sequence

from cosim.core.errors import ConfigError


def parse_fmu_choices(items: Sequence[str]) -> dict[str, str]:
    """``["controller=X.fmu", ...]`` -> {"controller": "X.fmu"}; ConfigError naming a malformed item."""
    out: dict[str, str] = {}
    for item in items:
        name, sep, fmu = item.partition("=")
        if not sep or not name.strip() or not fmu.strip().endswith(".fmu"):
            raise ConfigError(f"--fmu: expected COMPONENT=FILE.fmu, got {item!r}")
        out[name.strip()] = fmu.strip()
    return out


def with_fmus(doc: Mapping[str, Any], choices: Mapping[str, str], source: str) -> Mapping[str, Any]:
    """``doc`` with the ``fmu`` of each component in ``choices`` replaced (a copy; ``doc`` is kept).
    ConfigError naming the option and the components that can take one, for a component that is
    not an FMU component of ``source``."""
    if not choices:
        return doc
    components = doc.get("components") if isinstance(doc.get("components"), dict) else {}
    slots = sorted(name for name, table in components.items() if isinstance(table, dict) and "fmu" in table)
    out = copy.deepcopy(dict(doc))
    for name, fmu in choices.items():
        if name not in slots:
            raise ConfigError(f"--fmu {name}={fmu}: {source} has no FMU component {name!r} "
                              f"(its FMU components: {', '.join(slots) or 'none'})")
        out["components"][name]["fmu"] = fmu
    return out
