"""What the Python reference controller is built from, once: the horizons compiled into the C core,
the posture table of the path, the compiled torque networks, and the index arrays that shift a
warm start by one stage. Nothing here runs in the 10 ms step.
"""

from __future__ import annotations

import functools
from typing import Any, Protocol

import numpy as np

from fmu_controller.errors import MpcConfigError
from fmu_controller.mpc_config import MpcConfig
from fmu_controller.torque_model import TorqueModel
from fmu_controller.torque_networks_compiled import CompiledTorqueNetworks
from plant_models.paths import reach
from plant_models.paths.base import TipPath
from plant_models.paths.errors import PathReachError
from plant_models.paths.spec import SHAPE_FIELDS

#: Points of the inverse-kinematics posture table along the path (xi in [0, 1]); the system loader
#: checks a path on the same grid.
POSTURE_TABLE_POINTS = reach.POSTURE_TABLE_POINTS
#: Horizons whose generated maths ``cosim build`` compiles into the C controller core (both
#: controller FMUs); TendonMpc.fmu compiles any other up to the core's largest on its first use
#: (fmu_controller.core_horizons). The Python reference compiles its own on first use.
BUNDLED_HORIZONS: tuple[int, ...] = (10, 20, 30)


class TorqueLinearizer(Protocol):
    """The part of :class:`~fmu_controller.torque_model.TorqueModel` the MPC uses (mN·m)."""

    def evaluate(self, theta: Any, theta_dot: Any) -> np.ndarray: ...

    def linearize(self, theta: Any, theta_dot: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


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
