"""The weight presets of TendonMpcNative.fmu: ``data/weight_presets.toml`` written as a C table.

The native controller reads no TOML; the build writes the presets file into ``nm_presets.c``
(the table ``nm_presets`` of ``native/nm_config_internal.h``), so a changed or retrained presets file
takes effect in the native FMU only when it is built again. A value is written with ``repr``,
which reads back as the same double. Presets the native configuration could not report on as
Python does (a value that is not a finite number, a negative weight, a zero slack weight, a vector
of the wrong length) are refused here, at build time, naming the preset and the field.
"""

from __future__ import annotations

import math
from pathlib import Path

from fmu_controller.errors import MpcConfigError
from fmu_controller.weight_presets import PRESET_FIELDS, load_presets

#: Entries of each preset field (a scalar sets them all).
FIELD_SIZES: dict[str, int] = {"w_p": 3, "w_s": 1, "w_t": 6, "w_a": 5, "w_sigma": 6, "posture_weight": 1}
assert tuple(FIELD_SIZES) == PRESET_FIELDS
SOURCE_NAME = "nm_presets.c"


def _entries(name: str, field: str, value: object) -> list[float]:
    """The preset's value as a list (one entry: a scalar), checked as the native table needs it."""
    size = FIELD_SIZES[field]
    items = value if isinstance(value, list) else [value]
    if size == 1 and isinstance(value, list) or len(items) not in (1, size):
        raise MpcConfigError(f"weight preset [{name}] {field}: expected a number{'' if size == 1 else f' or {size}'}"
                             f" for the native controller, got {value!r}", field="weights")
    out = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0.0:
            raise MpcConfigError(f"weight preset [{name}] {field}: expected finite weights >= 0, got {value!r}",
                                 field="weights")
        out.append(float(v))
    if field == "w_sigma" and min(out) <= 0.0:
        raise MpcConfigError(f"weight preset [{name}] w_sigma: expected weights > 0, got {value!r}", field="weights")
    return out


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def presets_source(path: Path | None = None) -> str:
    """The C text of the presets table for the presets file ``path`` (default: the shipped one)."""
    lines = ["/* Written by fmu_controller/native_presets.py from weight_presets.toml: edit that file, then rebuild. */",
             '#include "nm_config_internal.h"', "", "const nm_preset nm_presets[] = {"]
    presets = load_presets(path)
    for name, table in presets.items():
        parts = [f".name = {_c_string(name)}"]
        for field in PRESET_FIELDS:
            if field not in table:
                continue
            values = _entries(name, field, table[field])
            parts.append(f".{field}_n = {len(values)}")
            if FIELD_SIZES[field] == 1:
                parts.append(f".{field} = {values[0]!r}")
            else:
                parts.append(f".{field} = {{{', '.join(repr(v) for v in values)}}}")
        lines.append("    {" + ", ".join(parts) + "},")
    if not presets:  # C99 has no empty initializer list: a placeholder the count leaves out
        lines.append('    {.name = ""},')
    lines += ["};", f"const int nm_preset_count = {len(presets)};", ""]
    return "\n".join(lines)


def write_presets_source(out_dir: Path, path: Path | None = None) -> Path:
    """Write ``nm_presets.c`` for the presets file ``path`` (default: the shipped one) into ``out_dir``."""
    out = Path(out_dir) / SOURCE_NAME
    out.write_text(presets_source(path))
    return out
