"""The variable tables of TendonMpcNative.fmu and TendonMpcNative3.fmu, written as C (``nm_fmi_table.h``) from the Python FMU's table.

The native FMU has exactly the variables of TendonMpc.fmu (:data:`fmu_controller.controller_spec.VARIABLES`):
the same names, value references (pythonfmu numbers them in registration order from 0, and the
wrapper registers ``VARIABLES`` in order), types, causalities and start values. ``nm_fmi2.c``
keeps one array per FMI type; the table maps a value reference to its array and slot, and
``NM_<type letter>_<name>`` names the slot of each variable the FMI layer reads or writes.

The FMI 3.0 table (``nm_fmi3_vars``) has the same values and slots, grouped: each run of
:func:`array_runs` (the per-motor inputs and commands, the streamed plan, the reference point) is one
array variable, named and numbered by its first element, so every other variable keeps its FMI 2.0
value reference; the independent variable ``time`` follows the last.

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

HEADER_NAME = "nm_fmi_table.h"
_TYPE_CODE = {"Real": "NM_T_REAL", "Integer": "NM_T_INT", "Boolean": "NM_T_BOOL", "String": "NM_T_STRING"}
_LETTER = {"Real": "R", "Integer": "I", "Boolean": "B", "String": "S"}
_CAUSALITY = {"input": "NM_C_INPUT", "output": "NM_C_OUTPUT", "parameter": "NM_C_PARAMETER"}
#: The FMI 3.0 independent variable (value reference: the FMI 2.0 table's length).
TIME_NAME = "time"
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


def array_runs() -> tuple[tuple[str, tuple[str, ...], tuple[int, ...]], ...]:
    """The FMI 3.0 arrays: ``(name, element names in order, shape)``; the plan's are row-major
    ``[plan point j = 1..][motor]``, as the wrapper writes them."""
    from plant_models.contract import PLAN_POINTS, plan_theta_dot_name, plan_theta_name
    from plant_models.params import MOTOR_NAMES, TORQUE_NAMES

    motors, torques, plan = (len(MOTOR_NAMES),), (len(TORQUE_NAMES),), (PLAN_POINTS - 1, len(MOTOR_NAMES))
    per_motor = [(f"{stem}_{{}}", motors, MOTOR_NAMES) for stem in ("theta", "theta_dot", "theta_cmd",
                                                                      "theta_dot_cmd", "theta_ddot_cmd")]
    runs = [(name.format("")[:-1], tuple(name.format(m) for m in names), shape) for name, shape, names in
            per_motor + [(f"{stem}_{{}}", torques, TORQUE_NAMES) for stem in ("tau", "tau_pred")]
            + [(f"{stem}_{{}}", (3,), tuple("xyz")) for stem in ("p_ref", "p_ref_meas")]]
    runs += [(stem, tuple(f(m, j) for j in range(1, PLAN_POINTS) for m in MOTOR_NAMES), plan)
             for stem, f in (("plan_theta", plan_theta_name), ("plan_theta_dot", plan_theta_dot_name))]
    return tuple(runs)


def fmi3_layout(variables: Sequence[VariableSpec]) -> list[tuple[int, str, list[VariableSpec], tuple[int, ...]]]:
    """The FMI 3.0 variables in FMI 2.0 order: ``(value reference, name, elements, shape)``, shape
    ``()`` for a scalar; an array stands at its first element's place and takes its reference.
    ValueError when a run's elements are not consecutive in ``variables`` or differ in type or causality."""
    index = {v.name: i for i, v in enumerate(variables)}
    first: dict[int, tuple[str, tuple[str, ...], tuple[int, ...]]] = {}
    covered: set[int] = set()
    for name, elements, shape in array_runs():
        at = [index.get(e, -1) for e in elements]
        if at != list(range(at[0], at[0] + len(at))) or at[0] < 0:
            raise ValueError(f"FMI 3.0 array {name}: expected {elements[0]}.. consecutive in the table")
        kinds = {(variables[i].type, variables[i].causality, variables[i].variability) for i in at}
        if len(kinds) != 1:
            raise ValueError(f"FMI 3.0 array {name}: its elements differ in type, causality or variability: {kinds}")
        first[at[0]] = (name, elements, shape)
        covered.update(at[1:])
    out = []
    for vr, v in enumerate(variables):
        if vr in first:
            name, elements, shape = first[vr]
            out.append((vr, name, [variables[index[e]] for e in elements], shape))
        elif vr not in covered:
            out.append((vr, v.name, [v], ()))
    return out


def _fmi3_rows(variables: Sequence[VariableSpec], slots: dict[str, int]) -> list[str]:
    """``nm_fmi3_vars``, indexed by value reference: a row per FMI 3.0 variable, count 0 for the
    references an array's later elements had in FMI 2.0."""
    rows = ["  {NULL, 0, 0, 0, 0, 0.0, 0, NULL}," for _ in range(len(variables))]
    for vr, name, elements, _shape in fmi3_layout(variables):
        v = elements[0]
        rows[vr] = (f"  {{{_c_string(name)}, {_TYPE_CODE[v.type]}, {_CAUSALITY[v.causality]}, {slots[v.name]}, "
                    f"{len(elements)}, 0.0, 0, NULL}},  /* vr {vr} */")
    rows.append(f"  {{{_c_string(TIME_NAME)}, NM_T_REAL, NM_C_INDEPENDENT, -1, 1, 0.0, 0, NULL}},  /* vr {len(variables)} */")
    return rows


def table_text(variables: Sequence[VariableSpec]) -> str:
    """The C header: counts, both tables in value-reference order, one slot macro per variable, constants."""
    from plant_models.fixed_step import NOOP_STEP_S
    from plant_models.params import MOTOR_NAMES, STEP_S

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
        rows.append(f"  {{{_c_string(v.name)}, {_TYPE_CODE[v.type]}, {_CAUSALITY[v.causality]}, {slot}, 1, {real0}, "
                    f"{int0}, {string0}}},  /* vr {vr} */")
        macros.append(f"#define NM_{_LETTER[v.type]}_{v.name} {slot}")
    # the FMI 3.0 arrays are runs of slots too (their values are copied as one block)
    for run in ([f"theta_{m}" for m in MOTOR_NAMES] + [f"theta_dot_{m}" for m in MOTOR_NAMES],
                *(list(elements) for _name, elements, _shape in array_runs())):
        _check_contiguous(slots, run)
    fmi3_rows = _fmi3_rows(variables, slots)
    lines = [
        "/* The variable tables of TendonMpcNative.fmu (FMI 2.0) and TendonMpcNative3.fmu (FMI 3.0), written at build by cosim/packaging/native_variable_table.py",
        " * from fmu_controller.controller_spec.VARIABLES (the Python FMU's table): edit that, not this. */",
        "#ifndef NM_FMI_TABLE_H", "#define NM_FMI_TABLE_H", "", "#include <stddef.h>", "",
        '#include "nm_constants.h"', "",
        "enum { NM_T_REAL, NM_T_INT, NM_T_BOOL, NM_T_STRING };",
        "enum { NM_C_INPUT, NM_C_OUTPUT, NM_C_PARAMETER, NM_C_INDEPENDENT };",
        "typedef struct {",
        "  const char *name;",
        "  int type, causality, slot;   /* slot: index into the instance's array of that type */",
        "  int count;                   /* elements from slot on: 1, an FMI 3.0 array's length, 0 no variable */",
        "  double real0;                /* the value before anyone sets or computes it */",
        "  int int0;                    /* Integer, and Boolean as 0/1 */",
        "  const char *string0;",
        "} nm_fmi_var;", "",
        f"#define NM_VAR_COUNT {len(variables)}",
        f"#define NM_REAL_COUNT {counts['Real']}", f"#define NM_INT_COUNT {counts['Integer']}",
        f"#define NM_BOOL_COUNT {counts['Boolean']}", f"#define NM_STRING_COUNT {counts['String']}", "",
        "/* plant_models.params.STEP_S (NM_STEP_S, nm_constants.h) and fixed_step.NOOP_STEP_S, and their",
        " * Python repr for the messages. */",
        f"#define NM_STEP_S_TEXT {_c_string(str(STEP_S))}",
        f"#define NM_NOOP_STEP_S {_c_double(NOOP_STEP_S)}", f"#define NM_NOOP_STEP_S_TEXT {_c_string(repr(NOOP_STEP_S))}",
        "", "static const nm_fmi_var nm_fmi2_vars[NM_VAR_COUNT] = {", *rows, "};", "",
        f"/* FMI 3.0: indexed by value reference; the last is {TIME_NAME}. */",
        f"#define NM_FMI3_VR_COUNT {len(fmi3_rows)}",
        "static const nm_fmi_var nm_fmi3_vars[NM_FMI3_VR_COUNT] = {", *fmi3_rows, "};", "",
        *macros, "", "#endif", ""]
    return "\n".join(lines)


def write_table(out_dir: Path, variables: Sequence[VariableSpec] | None = None) -> Path:
    """Write ``nm_fmi_table.h`` for ``variables`` (default: the controller's) into ``out_dir``."""
    if variables is None:
        from fmu_controller.controller_spec import VARIABLES as variables
    path = Path(out_dir) / HEADER_NAME
    path.write_text(table_text(variables))
    return path
