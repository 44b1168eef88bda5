"""nm_constants.h against the Python: the C compiler sees the Python's numbers, and no native file
keeps a copy of its own.

The expectations name each constant's Python source here, apart from the generator's mapping
(fmu_controller/native_constants.py), so a wrong mapping or a value written by hand fails.
"""

from __future__ import annotations

import ctypes
import dataclasses
import inspect
import re

from fmu_controller import mpc_config, mpc_measurement, mpc_problem, plan_stream, supervisor
from fmu_controller.native_constants import constants
from plant_models import contract, kinematics
from plant_models import params as P
from plant_models.paths import reach
from tests.native.native_lib import NATIVE_DIR, build_library


def _expected() -> dict[str, float | int]:
    ik = inspect.signature(kinematics.inverse_kinematics).parameters
    defaults = {f.name: f.default for f in dataclasses.fields(mpc_config.MpcConfig)}
    return {
        "NM": P.N_MOTORS, "NT": P.N_TORQUES, "PLAN_POINTS": contract.PLAN_POINTS,
        "NM_IK_POSTURE_GAIN": ik["posture_gain"].default, "NM_IK_DAMPING": ik["damping"].default,
        "NM_IK_TOL_M": ik["tol_m"].default, "NM_IK_MAX_ITER": ik["max_iter"].default,
        "NM_IK_BOUND_FRACTION": ik["bound_fraction"].default,
        "NM_PLAN_STORE": plan_stream.PLAN_STORE, "NM_BRAKE_LAG_TICKS": plan_stream.BRAKE_LAG_TICKS,
        "NM_STREAM_STOP_AGE": plan_stream.STREAM_STOP_AGE, "NM_OFFSET_DECAY_PER_STEP": plan_stream.OFFSET_DECAY_PER_STEP,
        "NM_LEAD_WINDOW": plan_stream.LEAD_WINDOW, "NM_LEAD_MIN": plan_stream.LEAD_MIN,
        "NM_RESTART_REST_TICKS": mpc_measurement.RESTART_REST_TICKS,
        "NM_MAX_DELAY": mpc_config.MAX_MEASUREMENT_DELAY_STEPS, "NM_ECHO_DELAY": mpc_config.ECHO_DELAY,
        "NM_SIGMA_SCALE": mpc_problem.SIGMA_SCALE, "NM_STEP_S": P.STEP_S,
        "NM_POSTURE_TABLE_POINTS": reach.POSTURE_TABLE_POINTS,
        "NM_STALE_WINDOW": supervisor.STALE_WINDOW, "NM_MOTION_WINDOW": supervisor.MOTION_WINDOW,
        "NM_MOTION_FLOOR_RAD": supervisor.MOTION_FLOOR_RAD,
        **{f"NM_{w.upper()}_DEFAULT": defaults[w] for w in ("w_p", "w_s", "w_t", "w_a", "w_sigma", "posture_weight",
                                                            "feasibility_tol", "fallback_tol_rad", "viability_factor",
                                                            "rti_iterations", "qp_max_iter")},
        "NM_KIN_ELBOW_LINK_M": P.ELBOW_LINK_M, "NM_KIN_THETA_MAX_4": P.THETA_MAX_RAD[4],
    }


def test_the_compiler_sees_the_python_values(tmp_path):
    names = list(constants())
    probe = tmp_path / "constants_probe.c"
    rows = ",\n".join(f"  (double)({n})" for n in names)
    probe.write_text(f'#include "nm_constants.h"\nconst double nm_probe_constants[] = {{\n{rows}\n}};\n'
                     f"const int nm_probe_ints[] = {{{', '.join(f'_Generic(({n}), int: 1, default: 0)' for n in names)}}};\n")
    lib = build_library(tmp_path, [probe], name="constants_probe")
    seen = dict(zip(names, (ctypes.c_double * len(names)).in_dll(lib, "nm_probe_constants")))
    is_int = dict(zip(names, (ctypes.c_int * len(names)).in_dll(lib, "nm_probe_ints")))
    expected = _expected()
    assert set(expected) <= set(seen), set(expected) - set(seen)
    for name, value in expected.items():
        assert seen[name] == value, name
        # an int stays an int in C (a size or a count), a float a double
        assert is_int[name] == isinstance(value, int), name


def test_no_native_file_defines_a_shared_constant_itself():
    """A generated name, or the same name without the NM_ prefix, #defined in a native file is a copy."""
    generated = set(constants())
    copies = []
    for path in sorted([*NATIVE_DIR.glob("*.c"), *NATIVE_DIR.glob("*.h")]):
        for name in re.findall(r"^\s*#\s*define\s+(\w+)", path.read_text(), flags=re.M):
            if name in generated or f"NM_{name}" in generated or f"NM_KIN_{name}" in generated:
                copies.append(f"{path.name}: {name}")
    assert not copies, copies
