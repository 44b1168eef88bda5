"""What the MPC controller is built from, once: its compiled step functions (and their bundling
into TendonMpc.fmu), the posture table of the path, the compiled torque networks, and the index
arrays that shift a warm start by one stage. Nothing here runs in the 10 ms step.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np

from fmu_controller.answer_check import compiled_answer_check
from fmu_controller.compiled_function import CompiledVectorFunction, bundle_libraries
from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.mpc_problem import NM
from fmu_controller.solve_path import compiled_qp_parts
from fmu_controller.torque_model import DEFAULT_HIDDEN, TorqueModel
from fmu_controller.torque_networks_compiled import CompiledTorqueNetworks, linearization_compiled, \
    plan_torque_compiled
from plant_models import params as P
from plant_models.paths import reach
from plant_models.paths.base import TipPath
from plant_models.paths.errors import PathReachError
from plant_models.paths.spec import SHAPE_FIELDS

#: Points of the inverse-kinematics posture table along the path (xi in [0, 1]); the system loader
#: checks a path on the same grid.
POSTURE_TABLE_POINTS = reach.POSTURE_TABLE_POINTS
#: Horizons whose compiled step functions ``cosim build`` ships in TendonMpc.fmu; any other
#: horizon compiles on first use into the cache (with a message). Measured on the shared 2-core
#: machine (load 0.7-0.9): the QP pieces of N = 20, 30, 40 compile in 3.5, 9.1 and 20 s and add
#: 0.5, 1.0 and 1.6 MB to the FMU (stored uncompressed), their answer checks 1-3 s and 0.2-0.35 MB.
#: N = 40 would double a cold build (49 s with it, 6.6 s with N = 10 alone) for the largest
#: horizon of the range, which then compiles on its first use instead.
BUNDLED_HORIZONS: tuple[int, ...] = (10, 20, 30)


class TorqueLinearizer(Protocol):
    """The part of :class:`~fmu_controller.torque_model.TorqueModel` the MPC uses (mN·m)."""

    def evaluate(self, theta: Any, theta_dot: Any) -> np.ndarray: ...

    def linearize(self, theta: Any, theta_dot: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def precompile(horizons: Sequence[int] = BUNDLED_HORIZONS, dt: float = P.STEP_S) -> list[CompiledVectorFunction]:
    """Compile the controller's per-step functions for ``horizons`` into the on-disk cache (those
    already there or bundled are loaded), so no controller of these horizons waits for the
    compiler. Returns them: the linearization (one for every horizon), then per horizon the QP
    pieces, the answer check and the plan's torques (``.compiled``/``.reason`` tell whether a
    compiler was found)."""
    functions = [linearization_compiled(*DEFAULT_HIDDEN)]
    for n in horizons:
        functions += [compiled_qp_parts(n, dt), compiled_answer_check(n, dt), plan_torque_compiled(n, *DEFAULT_HIDDEN)]
    return functions


def bundle_compiled(staged_package: Path) -> None:
    """Build hook of TendonMpc.fmu: ship the compiled step functions of BUNDLED_HORIZONS inside the
    staged ``fmu_controller`` package (:func:`~fmu_controller.compiled_function.bundle_libraries`)."""
    bundle_libraries(precompile(), staged_package)


@functools.lru_cache(maxsize=8)
def posture_table(path: TipPath, points: int = POSTURE_TABLE_POINTS) -> np.ndarray:
    """(points, 5) motor positions reaching P_d(xi) of ``path`` on a uniform xi grid over [0, 1], rad
    (:func:`plant_models.paths.reach.posture_table`: the redundancy resolution the posture term
    holds). Raises PathReachError at the first point out of reach."""
    return reach.posture_table(path, points)


def configured_posture_table(config: MpcConfig) -> np.ndarray:
    """:func:`posture_table` of the configured path; MpcConfigError naming the fields that define
    the path, the first xi out of reach and its point, if one is."""
    try:
        return posture_table(config.path)
    except PathReachError as exc:
        spec = config.path_spec()
        raise MpcConfigError(reach.whole_path_message(spec, exc), field=SHAPE_FIELDS[spec.path_shape][0]) from exc


def compiled_networks(model: Any, n: int) -> CompiledTorqueNetworks | None:
    """The compiled evaluators of ``model`` if it is a plain TorqueModel (a subclass may evaluate
    differently) and a compiler or a shipped library was found, else None."""
    if type(model) is not TorqueModel:
        return None
    networks = CompiledTorqueNetworks(model, n)
    return networks if networks.compiled else None


def shift_index(groups: list[tuple[int, int]]) -> np.ndarray:
    """Index array that shifts stage-major groups (size per stage, stages) by one stage, repeating the last."""
    out, start = [], 0
    for size, stages in groups:
        for k in range(stages):
            src = min(k + 1, stages - 1)
            out.extend(range(start + src * size, start + (src + 1) * size))
        start += size * stages
    return np.array(out, dtype=int)
