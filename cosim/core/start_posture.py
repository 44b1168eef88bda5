"""Where a plant starts: at the posture the controller holds at the start of its path.

For every controller component (an FMU with path parameters, :data:`plant_models.paths.spec.PATH_PARAMETERS`)
the loader reads its path from its parameters (the modelDescription's start values, then the
system's values) and, for each plant slot its command drives (``theta_cmd_<m>`` wired to the
plant's input of the same name):

- a plant that is given no ``theta0_<m>`` starts at the inverse-kinematics posture of P_d(0),
  the first entry of the controller's own posture table (:func:`plant_models.paths.reach.start_posture`),
  so the run has no start transient;
- a plant that is given one whose nominal tip is more than :data:`START_TOLERANCE_M` from P_d(0)
  starts there, with a warning giving the distance.

A relative ``path_file`` is taken relative to the system file, and handed to the controller as an
absolute name; a ``path_file`` given without ``path_shape`` is a ``waypoints`` path. The loader
checks the whole path before any FMU starts, as the controller would at initialization: its
parameters, the waypoint file (columns, cells) and that every point of the controller's
posture-table grid is reached inside the motor bounds. A path that fails is a problem of the
system file (:func:`path_problems`), in the controller's words.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.core.interface import Variable
from cosim.core.system_records import Component, Connection, FmuComponent
from plant_models.kinematics import tip_position_np
from plant_models.params import MOTOR_NAMES
from plant_models.paths.errors import PathError, PathReachError
from plant_models.paths.reach import (POSTURE_TABLE_POINTS, parameter_message, posture_table,
                                      whole_path_message)
from plant_models.paths.spec import FILE_SHAPES, PATH_PARAMETERS, build_path, spec_from_parameters

log = logging.getLogger(__name__)

#: Largest distance (m) of a given start posture's tip from P_d(0) that starts without a warning.
START_TOLERANCE_M = 1e-4
_PATH_NAMES = {p.name for p in PATH_PARAMETERS}
_COMMAND = tuple(f"theta_cmd_{m}" for m in MOTOR_NAMES)
_START = tuple(f"theta0_{m}" for m in MOTOR_NAMES)


def _start_value(var: Variable) -> Any:
    """A parameter's start value as the master would set it (the modelDescription holds text)."""
    if var.type == "String":
        return var.start or ""
    if var.type in ("Integer", "Enumeration"):
        return int(var.start) if var.start is not None else 0
    return float(var.start) if var.start is not None else 0.0


def _is_controller(comp: Component) -> bool:
    return (isinstance(comp, FmuComponent) and _PATH_NAMES & set(comp.interface.names("parameter"))
            and set(_COMMAND) <= set(comp.interface.names("output")))


def _driven_plants(controller: str, components: Mapping[str, Component],
                   connections: Sequence[Connection]) -> list[str]:
    """The components with ``theta0_*`` parameters whose ``theta_cmd_*`` inputs ``controller`` drives."""
    names = {c.target.component for c in connections if c.source.component == controller
             and c.source.variable in _COMMAND and c.target.variable == c.source.variable}
    return [n for n in sorted(names) if isinstance(components[n], FmuComponent)
            and set(_START) <= set(components[n].interface.names("parameter"))]  # type: ignore[union-attr]


def _resolved(comp: FmuComponent, base: Path) -> FmuComponent:
    """``comp`` with a relative ``path_file`` made absolute against ``base`` (the system file's
    folder), and ``path_shape = "waypoints"`` when a file is given without a shape."""
    name = comp.parameters.get("path_file")
    if not isinstance(name, str) or not name:
        return comp
    parameters = dict(comp.parameters)
    if not Path(name).is_absolute():
        parameters["path_file"] = str((base / name).resolve())
    parameters.setdefault("path_shape", "waypoints")
    return dataclasses.replace(comp, parameters=parameters)


class _PathProblem(Exception):
    """The controller's path is invalid: the message names the parameters as the system file does."""


def _controller_start(comp: FmuComponent, given: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(P_d(0) (3,) m, the start posture (5,) rad) of the controller's path, once the whole path
    is checked on the posture-table grid; ``given``: its parameters as the system file wrote them
    (before :func:`_resolved`). Raises _PathProblem."""
    iface = comp.interface
    values = {n: _start_value(iface.variables[n]) for n in _PATH_NAMES if n in iface.variables}
    values.update({n: v for n, v in comp.parameters.items() if n in _PATH_NAMES})
    shape, file = given.get("path_shape"), given.get("path_file")
    if file and shape is not None and shape not in FILE_SHAPES:
        raise _PathProblem(f"parameter path_file: path_file = {file!r} is given with path_shape = {shape!r}: a file "
                           f"gives the points of a path_shape in {list(FILE_SHAPES)}; set path_shape to one of "
                           f"them, or leave path_shape out (a path_file alone is 'waypoints')")
    try:
        spec = spec_from_parameters(values)
        path = build_path(spec)
    except PathError as exc:
        raise _PathProblem(parameter_message(exc)) from exc
    try:
        table = posture_table(path, POSTURE_TABLE_POINTS)
    except PathReachError as exc:
        raise _PathProblem(whole_path_message(spec, exc)) from exc
    return path.point(0.0), table[0].copy()


def _placed(plant: FmuComponent, controller: str, p0: np.ndarray, theta: np.ndarray,
            warnings: list[str]) -> FmuComponent:
    """``plant`` started at ``theta`` if it is given no theta0_*, else as given (with a warning,
    logged and appended to ``warnings``, when its tip is more than START_TOLERANCE_M from ``p0``)."""
    given = {n: plant.parameters[n] for n in _START if n in plant.parameters}
    if not given:
        start = {n: float(v) for n, v in zip(_START, theta)}
        log.info("%s: starting at the posture of %s's path start, %s", plant.name, controller, start)
        return dataclasses.replace(plant, parameters={**plant.parameters, **start})
    theta0 = np.array([float(given.get(n, _start_value(plant.interface.variables[n]))) for n in _START])
    distance = float(np.linalg.norm(tip_position_np(theta0) - p0))
    if distance > START_TOLERANCE_M:
        warning = (f"{plant.name}: theta0_* puts the tip {1e3 * distance:.3g} mm from the start of {controller}'s "
                   f"path, P_d(0) = {np.round(p0, 6).tolist()} m (more than {1e3 * START_TOLERANCE_M:.3g} mm): the "
                   f"run starts with that error; leave theta0_* out to start on the path")
        log.warning("%s", warning)
        warnings.append(warning)
    return plant


def with_start_postures(components: dict[str, Component], connections: Sequence[Connection],
                        base: Path, warnings: list[str] | None = None,
                        problems: list[str] | None = None) -> dict[str, Component]:
    """``components`` with every controller's ``path_file`` resolved against ``base`` and every
    plant slot it drives placed at its path's start (module docstring); a start off the path is
    warned about in the log and in ``warnings`` (the system keeps them for run.json). A
    controller whose path is invalid is appended to ``problems`` (``components.<name>: ...``)
    and its plants keep their own start; without ``problems`` it is logged and skipped."""
    warnings = [] if warnings is None else warnings
    out = dict(components)
    for name, comp in components.items():
        if not _is_controller(comp):
            continue
        controller = _resolved(comp, base)  # type: ignore[arg-type]
        out[name] = controller
        try:
            start = _controller_start(controller, comp.parameters)  # type: ignore[union-attr]
        except _PathProblem as exc:
            if problems is None:
                log.debug("%s: no start posture from its path (%s)", name, exc)
                continue
            problems.append(f"components.{name}: {exc}")
            continue
        for plant in _driven_plants(name, out, connections):
            out[plant] = _placed(out[plant], name, *start, warnings)  # type: ignore[arg-type]
    return out
