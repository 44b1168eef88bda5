"""Where the robot holds a path: the inverse-kinematics posture along it, and where it starts.

The posture table is the redundancy resolution the controller's posture term holds: inverse
kinematics of P_d(xi) on a uniform xi grid, chained from the straight tool (theta = 0) with the
null-space pull toward the previous point, each point searched from several starts when the
previous posture alone does not reach it (:func:`plant_models.posture_search.reach_posture`:
continuation from the previous posture, then seeds turned by the roll angle of P_d). Its first
entry is the start posture, which the system loader gives a plant that has no ``theta0_*``
(:func:`start_posture`, the same call), so plant and controller start where the controller wants
to be. A grid point that no start reaches inside the motor bounds makes the path invalid:
:class:`~plant_models.paths.errors.PathReachError` names the first such xi and its point, and
says "out of reach" only when the point is farther from the tool's base than the tool is long.
"""

from __future__ import annotations

import numpy as np

from plant_models import params as P
from plant_models.paths.base import TipPath
from plant_models.paths.errors import PathError, PathReachError
from plant_models.paths.spec import PATH_PARAMETERS, PathSpec, shape_parameters
from plant_models.posture_search import TOOL_LENGTH_M, reach_posture

#: The points of the controller's posture table (np.linspace(0, 1, POSTURE_TABLE_POINTS)): the
#: grid on which a path must be reached.
POSTURE_TABLE_POINTS = 161


def reach_failure(xi: float, target: np.ndarray, starts: int, closest_m: float, beyond_tool: bool) -> str:
    """The text of a point no start reached: shown out of reach, or how close the closest start came.
    No percent sign (FMU importers read log messages as printf formats)."""
    where = f"P_d(xi = {float(xi):.6g}) = {np.round(target, 9).tolist()} m"
    if beyond_tool:
        return (f"{where} is out of reach: it is {float(np.linalg.norm(target)):.4g} m from the tool's base, "
                f"farther than the tool is long ({TOOL_LENGTH_M:.4g} m)")
    return (f"{where}: no posture found within the motor bounds after {starts} starts; the closest came within "
            f"{closest_m:.3g} m")


def _reached(path: TipPath, xi: float, previous: np.ndarray | None) -> np.ndarray:
    target = path.point(xi)
    found = reach_posture(target, previous)
    if found.theta is None:
        raise PathReachError(reach_failure(xi, target, found.starts, found.closest_m, found.beyond_tool),
                             xi=float(xi), point_m=target)
    return found.theta


def start_posture(path: TipPath) -> np.ndarray:
    """(5,) motor positions (rad) at which the nominal tip is on P_d(0): the posture table's first entry."""
    return _reached(path, 0.0, None)


def posture_table(path: TipPath, points: int) -> np.ndarray:
    """(points, 5) motor positions (rad) reaching P_d(xi) on ``np.linspace(0, 1, points)``, read only
    (module docstring). Raises PathReachError at the first point no start reaches."""
    xis = np.linspace(0.0, 1.0, points)
    out = np.empty((points, P.N_MOTORS))
    guess = None
    for i, xi in enumerate(xis):
        guess = _reached(path, xi, guess)
        out[i] = guess
    out.setflags(write=False)
    return out


def whole_path_message(spec: PathSpec, exc: PathReachError) -> str:
    """The message of a path that ``exc`` found a point of out of reach, naming the FMU parameters
    that define it with their values (as a system file names them)."""
    lead = ", ".join(p.name for p in shape_parameters(spec.path_shape, 2))
    return (f"{lead}: expected a path inside the workspace (every point reachable within the motor bounds), got "
            f"{spec.defining()}: {exc}")


def parameter_message(exc: PathError) -> str:
    """``parameter <FMU parameter>: <field>: ...`` of a path error about one field (the controller
    FMU's words for it)."""
    name = next((p.name for p in PATH_PARAMETERS if p.field == exc.field and p.index in (None, exc.index)),
                exc.field)
    text = str(exc) if str(exc).startswith(f"{exc.field}") else f"{exc.field}: {exc}"
    return f"parameter {name}: {text}"
