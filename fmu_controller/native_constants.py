"""The constants the native controller shares with the Python one, written as one C header
(``nm_constants.h``) from their Python source, so that the C and the Python read one number and
never drift: the sizes (motors, torques, plan points), the robot's kinematics
(plant_models.params, posture_search), the inverse kinematics' defaults, the supervisor's windows, the plan stream's and the measurement's constants, the QP's slack scale,
the configuration's step, delays, posture table size, weight defaults and the defaults of the
fields no FMU parameter sets.

The native build and the tests write :func:`header_text` as :data:`HEADER_NAME` into an include
directory of the compiler. No native C file defines one of these names itself
(tests/native/test_constants.py holds both to it).
"""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

from fmu_controller import mpc_config, mpc_measurement, mpc_problem, plan_stream, supervisor
from plant_models import contract, kinematics
from plant_models import params as P
from plant_models import posture_search
from plant_models.paths import reach

HEADER_NAME = "nm_constants.h"
#: The weights a preset may set, whose defaults the native configuration compares against.
_WEIGHT_DEFAULTS = ("w_p", "w_s", "w_t", "w_a", "w_sigma", "posture_weight")
#: MpcConfig fields no FMU parameter sets: the native configuration holds their defaults.
_FIXED_DEFAULTS = ("feasibility_tol", "fallback_tol_rad", "viability_factor", "rti_iterations", "qp_max_iter")
#: C macro -> keyword of kinematics.inverse_kinematics whose default it is.
_IK_DEFAULTS = {"NM_IK_POSTURE_GAIN": "posture_gain", "NM_IK_DAMPING": "damping", "NM_IK_TOL_M": "tol_m",
                "NM_IK_MAX_ITER": "max_iter", "NM_IK_BOUND_FRACTION": "bound_fraction"}


def kinematics_constants() -> dict[str, float]:
    """The robot's numbers nm_kinematics.c reads (C macro names)."""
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


def controller_constants() -> dict[str, float | int]:
    """The controller's and the configuration's constants (C macro names), ints kept ints."""
    ik = inspect.signature(kinematics.inverse_kinematics).parameters
    defaults = {f.name: f.default for f in dataclasses.fields(mpc_config.MpcConfig)}
    values: dict[str, float | int] = {"NM": P.N_MOTORS, "NT": P.N_TORQUES, "PLAN_POINTS": contract.PLAN_POINTS}
    values.update({name: ik[keyword].default for name, keyword in _IK_DEFAULTS.items()})
    values.update({
        "NM_PLAN_STORE": plan_stream.PLAN_STORE,
        "NM_BRAKE_LAG_TICKS": plan_stream.BRAKE_LAG_TICKS,
        "NM_STREAM_STOP_AGE": plan_stream.STREAM_STOP_AGE,
        "NM_OFFSET_DECAY_PER_STEP": plan_stream.OFFSET_DECAY_PER_STEP,
        "NM_LEAD_WINDOW": plan_stream.LEAD_WINDOW,
        "NM_LEAD_MIN": plan_stream.LEAD_MIN,
        "NM_RESTART_REST_TICKS": mpc_measurement.RESTART_REST_TICKS,
        "NM_MAX_DELAY": mpc_config.MAX_MEASUREMENT_DELAY_STEPS,
        "NM_ECHO_DELAY": mpc_config.ECHO_DELAY,
        "NM_SIGMA_SCALE": mpc_problem.SIGMA_SCALE,
        "NM_STEP_S": P.STEP_S,
        "NM_POSTURE_TABLE_POINTS": reach.POSTURE_TABLE_POINTS,
        "NM_STALE_WINDOW": supervisor.STALE_WINDOW,
        "NM_MOTION_WINDOW": supervisor.MOTION_WINDOW,
        "NM_MOTION_FLOOR_RAD": supervisor.MOTION_FLOOR_RAD,
    })
    values.update({f"NM_{name.upper()}_DEFAULT": float(defaults[name]) for name in _WEIGHT_DEFAULTS})
    values.update({f"NM_{name.upper()}_DEFAULT": defaults[name] for name in _FIXED_DEFAULTS})
    return values


def constants() -> dict[str, float | int]:
    """Name -> value of every constant of the header."""
    return {**kinematics_constants(), **controller_constants()}


def _literal(value: float | int) -> str:
    # repr is the shortest text that reads back as the same double; C parses it to that double too.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"C constant: expected a number, got {value!r}")
    if isinstance(value, int):
        return str(value)
    text = repr(float(value))
    return text if any(c in text for c in ".en") else text + ".0"


def header_text() -> str:
    """The header's text: one ``#define`` per constant (a double literal that reads back exactly)."""
    lines = ["/* Written from the Python controller's modules by fmu_controller/native_constants.py: edit those. */",
             "#ifndef NM_CONSTANTS_H", "#define NM_CONSTANTS_H"]
    lines += [f"#define {name} ({_literal(value)})" for name, value in constants().items()]
    lines += ["#endif", ""]
    return "\n".join(lines)


def write_type_headers(out_dir: Path) -> list[Path]:
    """Write the generated headers ``nm_types.h`` includes into ``out_dir``: this one and the
    configuration's parameter table (:mod:`fmu_controller.native_config_table`)."""
    from fmu_controller import native_config_table

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    constants_header = out_dir / HEADER_NAME
    constants_header.write_text(header_text())
    return [constants_header, native_config_table.write_header(out_dir)]
