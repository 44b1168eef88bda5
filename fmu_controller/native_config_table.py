"""The native configuration's parameter table, written as C from the Python FMU's table.

From :data:`fmu_controller.controller_spec.PARAMETERS` (every row that sets a field of MpcConfig or
SupervisorConfig) the build writes:

- ``nm_config_table.h``: ``nm_params``, one member per field the table sets (named as the field,
  an array for a per-motor field), the FMU's values as set (before the weight preset);
  ``nm_config`` holds it as ``params``, so a C use site reads ``cfg->params.<field>``;
- ``nm_config_table.c``: ``nm_params_read`` (every value by its parameter's name, then each entry
  of a per-motor field finite, as ``config_from_parameters``), ``nm_params_check_mpc`` and
  ``nm_params_check_supervisor``: each field's :class:`~fmu_controller.config_checks.Check` in the
  order ``check_fields`` runs them, with the message text of the same check, so the C rejects what
  Python rejects with Python's words.
  ``nm_params_supervisor`` copies the supervisor's fields into ``nm_supervisor_config`` (whose
  members are SupervisorConfig's fields, by name).

What relates parameters (the bound pairs, the weight preset and its vectors, the path, the
supervisor's on/off switch, what the native solver cannot run) stays in ``nm_config*.c``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from fmu_controller.config_checks import Check
from fmu_controller.controller_spec import _ZERO_IS_NONE, MPC_PARAMETERS, SUPERVISOR_PARAMETERS
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.supervisor import SupervisorConfig
from plant_models.variable_spec import VariableSpec

HEADER_NAME = "nm_config_table.h"
SOURCE_NAME = "nm_config_table.c"
_C_TYPES = {"Real": "double", "Integer": "int", "String": "const char *"}
_READ = {"Real": "nm_config_real", "Integer": "nm_config_int", "String": "nm_config_string"}


def members() -> list[tuple[str, str, int]]:
    """``nm_params``' members in order: (field, FMI type, entries; 0 for a scalar)."""
    out: dict[str, list] = {}
    for p in (*MPC_PARAMETERS, *SUPERVISOR_PARAMETERS):
        entry = out.setdefault(p.field, [p.field, p.type, 0])
        if entry[1] != p.type:
            raise ValueError(f"parameter table: field {p.field} is set by parameters of types {entry[1]} and {p.type}")
        if p.index is not None:
            entry[2] = max(entry[2], p.index + 1)
    return [tuple(m) for m in out.values()]


def _c(text: str) -> str:
    """A C string literal (JSON's escapes are C's for ASCII text)."""
    if any(ord(ch) > 126 for ch in text):
        raise ValueError(f"C string: expected ASCII, got {text!r}")
    return json.dumps(text)


def _number(x: float | int, kind: str) -> str:
    return str(int(x)) if kind == "integer" else repr(float(x))


def _condition(check: Check, value: str, zero_is_none: bool) -> str:
    """The C expression that is true when ``check`` accepts ``value``."""
    if check.kind == "choice":
        names = ", ".join(_c(c) for c in check.choices)
        return f"nm_config_one_of({value}, (const char *const[]){{{names}}}, {len(check.choices)})"
    terms = ["isfinite(" + value + ")"] if check.kind == "real" else []
    if check.low is not None:
        terms.append(f"{value} {'>' if check.low_open else '>='} {_number(check.low, check.kind)}")
    if check.high is not None:
        terms.append(f"{value} {'<' if check.high_open else '<='} {_number(check.high, check.kind)}")
    text = " && ".join(terms) or "1"
    if check.optional:
        if not zero_is_none:
            raise ValueError("an optional check needs a field the FMU writes None of as 0 (_ZERO_IS_NONE)")
        text = f"{value} == 0.0 || ({text})"
    return text


_SHOW = {"Real": "nm_text_float(t, {v});", "Integer": 'nm_text_printf(t, "%d", {v});', "String": "nm_text_str(t, {v});"}


def _check_lines(p: VariableSpec, check: Check) -> list[str]:
    value = f"p->{p.field}"
    return [f"  if (!({_condition(check, value, p.field in _ZERO_IS_NONE)})) {{",
            f"    nm_config_at(t, {_c(p.name)});",
            f"    nm_text_put(t, {_c(check.lead(p.field))});",
            f"    {_SHOW[p.type].format(v=value)}",
            "    return 0;", "  }"]


def _checks(config: type, table: tuple[VariableSpec, ...], name: str) -> list[str]:
    """``name``: the checks of ``config``'s fields that ``table`` sets, in field order."""
    rows = {p.field: p for p in table if p.index is None}
    lines = [f"int {name}(nm_text *t, const nm_params *p) {{"]
    for f in dataclasses.fields(config):
        check = f.metadata.get("check")
        if check is not None and f.name in rows:
            lines += _check_lines(rows[f.name], check)
    return lines + ["  return 1;", "}", ""]


def header_text() -> str:
    lines = ["/* The parameter table of the native configuration, written at build by",
             " * fmu_controller/native_config_table.py from fmu_controller/controller_spec.py: edit that. */",
             "#ifndef NM_CONFIG_TABLE_H", "#define NM_CONFIG_TABLE_H", "",
             "/* The FMU's values of the fields its parameters set, as set (the weights before the preset);",
             " * a String points into the FMU's values and lives as long as they do. */",
             "typedef struct {"]
    for field, typ, count in members():
        lines.append(f"  {_C_TYPES[typ]}{'' if typ == 'String' else ' '}{field}{f'[{count}]' if count else ''};")
    lines += ["} nm_params;", "", "#endif", ""]
    return "\n".join(lines)


def source_text() -> str:
    rows = (*MPC_PARAMETERS, *SUPERVISOR_PARAMETERS)
    lines = ["/* Written at build by fmu_controller/native_config_table.py from fmu_controller/controller_spec.py",
             " * and the checks of mpc_config.MpcConfig's and supervisor.SupervisorConfig's fields: edit those. */",
             "#include <math.h>", "", '#include "nm_config_internal.h"', "",
             "int nm_params_read(nm_config_reader *r, nm_params *p) {"]
    for p in rows:
        target = f"p->{p.field}" + (f"[{p.index}]" if p.index is not None else "")
        lines.append(f"  {target} = {_READ[p.type]}(r, {_c(p.name)});")
    lines.append("  if (!r->ok) return 0;")
    for p in rows:
        if p.index is not None:
            target = f"p->{p.field}[{p.index}]"
            lines += [f"  if (!({_condition(p.check, target, False)})) {{",
                      f"    nm_text_put(r->t, {_c(f'parameter {p.name}: expected {p.check.expected}, got ')});",
                      f"    nm_text_float(r->t, {target});", "    return 0;", "  }"]
    lines += ["  return 1;", "}", ""]
    lines += _checks(MpcConfig, MPC_PARAMETERS, "nm_params_check_mpc")
    lines += _checks(SupervisorConfig, SUPERVISOR_PARAMETERS, "nm_params_check_supervisor")
    lines += ["void nm_params_supervisor(const nm_params *p, nm_supervisor_config *s) {",
              *(f"  s->{p.field} = p->{p.field};" for p in SUPERVISOR_PARAMETERS), "}", ""]
    return "\n".join(lines)


def write_header(out_dir: Path) -> Path:
    path = Path(out_dir) / HEADER_NAME
    path.write_text(header_text())
    return path


def write_source(out_dir: Path) -> Path:
    """Write ``nm_config_table.c`` into ``out_dir`` (the header: :func:`write_header`)."""
    path = Path(out_dir) / SOURCE_NAME
    path.write_text(source_text())
    return path


def param_values(config: Any, supervisor: Any) -> dict[str, Any]:
    """``nm_params``' members of a checked configuration (field -> value), as the FMU would set them:
    None as 0, a bool as 1/0, a per-motor field as its tuple."""
    mpc_fields = {f.name for f in dataclasses.fields(MpcConfig)}
    out = {}
    for field, _typ, count in members():
        value = getattr(config if field in mpc_fields else supervisor, field)
        if not count and isinstance(value, tuple):  # a per-motor field the FMU sets with one scalar
            value = value[0]
        out[field] = 0.0 if value is None else int(value) if isinstance(value, bool) else value
    return out
