"""The robot numbers the native kinematics (fmu_controller/native/nm_kinematics.c) uses, written as
a C header from plant_models.params, so that the C and the Python read one source and never drift.

The native build and the tests write :func:`header_text` as ``nm_kinematics_constants.h`` into an
include directory of the compiler.
"""

from __future__ import annotations

from plant_models import params as P
from plant_models import posture_search

HEADER_NAME = "nm_kinematics_constants.h"


def constants() -> dict[str, float]:
    """Name -> value of every constant nm_kinematics.c reads (C macro names)."""
    values = {
        "NM_KIN_ROLL_REDUCTION": P.ROLL_REDUCTION,
        "NM_KIN_KAPPA_E1": P.KAPPA_E1,
        "NM_KIN_KAPPA_E2": P.KAPPA_E2,
        "NM_KIN_KAPPA_W": P.KAPPA_W,
        "NM_KIN_KAPPA_J": P.KAPPA_J,
        "NM_KIN_ELBOW_COUPLING": P.ELBOW_COUPLING,
        "NM_KIN_ELBOW_LINK_M": P.ELBOW_LINK_M,
        "NM_KIN_WRIST_LINK_M": P.WRIST_LINK_M,
        "NM_KIN_JAW_LENGTH_M": P.JAW_LENGTH_M,
        "NM_TOOL_LENGTH_M": posture_search.TOOL_LENGTH_M,
    }
    for i, value in enumerate(posture_search.PULL_FRACTIONS):
        values[f"NM_KIN_PULL_{i}"] = value
    for s, row in enumerate(posture_search.SEED_BENDS):
        for m, value in enumerate(row):
            values[f"NM_KIN_SEED_{s}_{m}"] = value
    for i, value in enumerate(P.THETA_MAX_RAD):
        values[f"NM_KIN_THETA_MAX_{i}"] = value
    return {name: float(value) for name, value in values.items()}


def _literal(value: float) -> str:
    # repr is the shortest text that reads back as the same double; C parses it to that double too.
    text = repr(value)
    return text if any(c in text for c in ".en") else text + ".0"


def header_text() -> str:
    """The header's text: one ``#define`` per constant (a double literal that reads back exactly)."""
    lines = ["/* Written from plant_models/params.py by fmu_controller/native_kinematics_constants.py. */",
             "#ifndef NM_KINEMATICS_CONSTANTS_H", "#define NM_KINEMATICS_CONSTANTS_H"]
    lines += [f"#define {name} ({_literal(value)})" for name, value in constants().items()]
    lines += ["#endif", ""]
    return "\n".join(lines)
