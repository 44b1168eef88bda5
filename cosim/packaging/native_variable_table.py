"""The variable table of TendonMpcNative.fmu, written as C (``nm_fmi2_table.h``) from the Python FMU's table.

The native FMU has exactly the variables of TendonMpc.fmu (:data:`fmu_controller.controller_spec.VARIABLES`):
the same names, value references (pythonfmu numbers them in registration order from 0, and the
wrapper registers ``VARIABLES`` in order), types, causalities and start values. ``nm_fmi2.c``
keeps one array per FMI type; the table maps a value reference to its array and slot, and
``NM_<type letter>_<name>`` names the slot of each variable the FMI layer reads or writes.

The values a variable has before anyone sets or computes it are the Python wrapper's
(``tendon_mpc_fmu._initial_value``): the start, else ``OUTPUT_START_VALUES``, else 0. The fixed-step
constants and the texts ``refuse_step`` prints for them come from :mod:`plant_models.fixed_step`,
so the C messages read like the Python ones.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

from plant_models.variable_spec import VariableSpec

HEADER_NAME = "nm_fmi2_table.h"
_TYPE_CODE = {"Real": "NM_T_REAL", "Integer": "NM_T_INT", "Boolean": "NM_T_BOOL", "String": "NM_T_STRING"}
_LETTER = {"Real": "R", "Integer": "I", "Boolean": "B", "String": "S"}
_CAUSALITY = {"input": "NM_C_INPUT", "output": "NM_C_OUTPUT", "parameter": "NM_C_PARAMETER"}
_ZERO = {"Real": 0.0, "Integer": 0, "Boolean": False, "String": ""}


def _c_string(text: str) -> str:
    """A C string literal of ``text``: JSON's escapes are C's for the characters a name or path has."""
    if any(ord(ch) > 126 for ch in text):
        raise ValueError(f"C string: expected ASCII, got {text!r}")
    return json.dumps(text)


def _c_double(x: float) -> str:
    """repr round-trips a double exactly, and C reads it back to the same bits."""
    if not math.isfinite(x):
        raise ValueError(f"C double: expected a finite start value, got {x!r}")
    return repr(float(x))


def initial_values(variables: Sequence[VariableSpec]) -> dict[str, float | int | bool | str]:
    """Each variable's value before anyone sets or computes it (tendon_mpc_fmu._initial_value)."""
    from fmu_controller.controller_spec import OUTPUT_START_VALUES

    return {v.name: (v.start if v.start is not None else OUTPUT_START_VALUES.get(v.name, _ZERO[v.type]))
            for v in variables}


def _check_contiguous(slots: dict[str, int], names: Sequence[str]) -> None:
    """nm_fmi2.c writes these as one run of slots from the first (as the wrapper writes slices)."""
    first = slots[names[0]]
    wrong = [n for i, n in enumerate(names) if slots[n] != first + i]
    if wrong:
        raise ValueError(f"variable table: expected {names[0]}.. contiguous, {wrong} are not")


def table_text(variables: Sequence[VariableSpec]) -> str:
    """The C header: counts, the table in value-reference order, one slot macro per variable, constants."""
    from plant_models.contract import PLAN_POINTS, plan_theta_dot_name, plan_theta_name
    from plant_models.fixed_step import NOOP_STEP_S
    from plant_models.params import MOTOR_NAMES, STEP_S, TORQUE_NAMES

    counts = {t: 0 for t in _TYPE_CODE}
    slots: dict[str, int] = {}
    start = initial_values(variables)
    rows, macros = [], []
    for vr, v in enumerate(variables):
        if not v.name.isidentifier():
            raise ValueError(f"variable table: {v.name!r} is not a C identifier")
        slot = counts[v.type]
        counts[v.type] += 1
        slots[v.name] = slot
        value = start[v.name]
        real0 = _c_double(value) if v.type == "Real" else "0.0"
        int0 = str(int(value)) if v.type in ("Integer", "Boolean") else "0"
        string0 = _c_string(str(value)) if v.type == "String" else "NULL"
        rows.append(f"  {{{_c_string(v.name)}, {_TYPE_CODE[v.type]}, {_CAUSALITY[v.causality]}, {slot}, {real0}, "
                    f"{int0}, {string0}}},  /* vr {vr} */")
        macros.append(f"#define NM_{_LETTER[v.type]}_{v.name} {slot}")
    for run in ([f"theta_{m}" for m in MOTOR_NAMES] + [f"theta_dot_{m}" for m in MOTOR_NAMES],
                [f"tau_{m}" for m in TORQUE_NAMES],
                [f"theta_cmd_{m}" for m in MOTOR_NAMES], [f"theta_dot_cmd_{m}" for m in MOTOR_NAMES],
                [f"theta_ddot_cmd_{m}" for m in MOTOR_NAMES], [f"tau_pred_{m}" for m in TORQUE_NAMES],
                [plan_theta_name(m, j) for j in range(1, PLAN_POINTS) for m in MOTOR_NAMES],
                [plan_theta_dot_name(m, j) for j in range(1, PLAN_POINTS) for m in MOTOR_NAMES],
                [f"p_ref_{a}" for a in "xyz"], [f"p_ref_meas_{a}" for a in "xyz"]):
        _check_contiguous(slots, run)
    lines = [
        "/* The variable table of TendonMpcNative.fmu, written at build by cosim/packaging/native_variable_table.py",
        " * from fmu_controller.controller_spec.VARIABLES (the Python FMU's table): edit that, not this. */",
        "#ifndef NM_FMI2_TABLE_H", "#define NM_FMI2_TABLE_H", "", "#include <stddef.h>", "",
        "enum { NM_T_REAL, NM_T_INT, NM_T_BOOL, NM_T_STRING };",
        "enum { NM_C_INPUT, NM_C_OUTPUT, NM_C_PARAMETER };",
        "typedef struct {",
        "  const char *name;",
        "  int type, causality, slot;   /* slot: index into the instance's array of that type */",
        "  double real0;                /* the value before anyone sets or computes it */",
        "  int int0;                    /* Integer, and Boolean as 0/1 */",
        "  const char *string0;",
        "} nm_fmi2_var;", "",
        f"#define NM_VAR_COUNT {len(variables)}",
        f"#define NM_REAL_COUNT {counts['Real']}", f"#define NM_INT_COUNT {counts['Integer']}",
        f"#define NM_BOOL_COUNT {counts['Boolean']}", f"#define NM_STRING_COUNT {counts['String']}", "",
        "/* plant_models.params.STEP_S and fixed_step.NOOP_STEP_S, and their Python repr for the messages. */",
        f"#define NM_STEP_S {_c_double(STEP_S)}", f"#define NM_STEP_S_TEXT {_c_string(str(STEP_S))}",
        f"#define NM_NOOP_STEP_S {_c_double(NOOP_STEP_S)}", f"#define NM_NOOP_STEP_S_TEXT {_c_string(repr(NOOP_STEP_S))}",
        "", "static const nm_fmi2_var nm_fmi2_vars[NM_VAR_COUNT] = {", *rows, "};", "", *macros, "", "#endif", ""]
    return "\n".join(lines)


def write_table(out_dir: Path, variables: Sequence[VariableSpec] | None = None) -> Path:
    """Write ``nm_fmi2_table.h`` for ``variables`` (default: the controller's) into ``out_dir``."""
    if variables is None:
        from fmu_controller.controller_spec import VARIABLES as variables
    path = Path(out_dir) / HEADER_NAME
    path.write_text(table_text(variables))
    return path
