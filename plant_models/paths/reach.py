"""Where the robot holds a path: the inverse-kinematics posture along it, and where it starts.

The posture table is the redundancy resolution the controller's posture term holds: inverse
kinematics of P_d(xi) on a uniform xi grid, chained from the straight tool (theta = 0) with the
null-space pull toward the previous point. Its first entry is the start posture, which the
system loader gives a plant that has no ``theta0_*`` (:func:`start_posture`, the same call), so
plant and controller start where the controller wants to be. A grid point that the inverse
kinematics does not reach inside the motor bounds makes the path invalid:
:class:`~plant_models.paths.errors.PathReachError` names the first such xi and its point.
"""

from __future__ import annotations

import numpy as np

from plant_models import kinematics as K
from plant_models import params as P
from plant_models.paths.base import TipPath
from plant_models.paths.errors import PathReachError


def _reached(path: TipPath, xi: float, guess: np.ndarray | None) -> np.ndarray:
    target = path.point(xi)
    try:
        return K.inverse_kinematics(target, guess)
    except K.InverseKinematicsError as exc:
        # No percent sign in the message (the IK's has one): FMU importers read log messages as printf formats.
        raise PathReachError(f"P_d(xi = {float(xi):.6g}) = {np.round(target, 9).tolist()} m is out of reach within "
                             f"the motor bounds (the inverse kinematics ends {exc.residual_m:.3g} m from it)",
                             xi=float(xi), point_m=target) from exc


def start_posture(path: TipPath) -> np.ndarray:
    """(5,) motor positions (rad) at which the nominal tip is on P_d(0): the posture table's first entry."""
    return _reached(path, 0.0, None)


def posture_table(path: TipPath, points: int) -> np.ndarray:
    """(points, 5) motor positions (rad) reaching P_d(xi) on ``np.linspace(0, 1, points)``, read only
    (module docstring). Raises PathReachError at the first point out of reach."""
    xis = np.linspace(0.0, 1.0, points)
    out = np.empty((points, P.N_MOTORS))
    guess = None
    for i, xi in enumerate(xis):
        guess = _reached(path, xi, guess)
        out[i] = guess
    out.setflags(write=False)
    return out
