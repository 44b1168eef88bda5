"""Which path: the record of a path's parameters, its checks, the FMU parameters that set it, the build.

:class:`PathSpec` holds one value per path parameter (its fields are the controller's
``MpcConfig`` fields of the same names); :func:`build_path` turns it into a
:class:`~plant_models.paths.base.TipPath`. :data:`PATH_PARAMETERS` names the controller FMU's
parameter of each field: the controller's parameter table takes its path rows from it, and the
system loader reads a controller's path from its parameters with :func:`spec_from_parameters`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from plant_models import params as P
from plant_models.paths.base import TipPath
from plant_models.paths.errors import PathError, PathFileError
from plant_models.paths.piecewise import PiecewiseCubic
from plant_models.paths.polyline import rounded_polyline
from plant_models.paths.spline import arc_length_spline, timed_spline
from plant_models.paths.trig import Circle, Ellipse
from plant_models.paths.waypoint_file import TIME_COLUMN, read_waypoints

#: The kinds of path: eq. (4)'s circle, an ellipse, and two made from the points of ``path_file``.
PATH_SHAPES: tuple[str, ...] = ("circle", "ellipse", "polyline", "waypoints")
#: The shapes whose points come from ``path_file``.
FILE_SHAPES: tuple[str, ...] = ("polyline", "waypoints")
#: The fields that define each shape (named in a message about the whole path).
SHAPE_FIELDS: Mapping[str, tuple[str, ...]] = {
    "circle": ("path_radius_m", "path_z_m", "path_alpha_f_rad"),
    "ellipse": ("path_ellipse_centre_m", "path_ellipse_axes_m", "path_ellipse_heading_rad", "path_ellipse_tilt_rad",
                "path_alpha_f_rad"),
    "polyline": ("path_file", "path_corner_radius_m"),
    "waypoints": ("path_file",),
}


@dataclass(frozen=True, kw_only=True)
class PathSpec:
    """The parameters of a path (SI units). Every field is checked whatever the shape, so that a
    wrong value is never silently unused; vectors are stored as tuples of floats.

    path_shape: one of PATH_SHAPES.
    path_radius_m, path_z_m: the circle of eq. (4). path_alpha_f_rad: its final angle, and the
        ellipse's (4π: two loops).
    path_ellipse_centre_m (3), path_ellipse_axes_m (a, b), path_ellipse_heading_rad,
        path_ellipse_tilt_rad: the ellipse (:func:`plant_models.paths.trig.ellipse_axes`).
    path_file: the waypoint CSV of a polyline or waypoints path (:mod:`~plant_models.paths.waypoint_file`);
        empty for the other shapes. A relative name is relative to the working directory.
    path_corner_radius_m: the radius of a polyline's rounded corners.
    Raises PathError naming the field (also its ``field`` and ``index``), the value and the expectation.
    """

    path_shape: str = "circle"
    path_radius_m: float = P.PATH_RADIUS_M
    path_z_m: float = P.PATH_Z_M
    path_alpha_f_rad: float = P.PATH_ALPHA_F_RAD
    path_ellipse_centre_m: tuple[float, ...] = (0.0, 0.0, P.PATH_Z_M)
    path_ellipse_axes_m: tuple[float, ...] = (P.PATH_RADIUS_M, 0.010)
    path_ellipse_heading_rad: float = 0.0
    path_ellipse_tilt_rad: float = 0.0
    path_file: str = ""
    path_corner_radius_m: float = 0.002

    def __post_init__(self) -> None:
        if self.path_shape not in PATH_SHAPES:
            raise PathError(f"path_shape: expected one of {list(PATH_SHAPES)}, got {self.path_shape!r}",
                            field="path_shape")
        for name in ("path_radius_m", "path_corner_radius_m"):
            _positive(name, getattr(self, name))
        for name in ("path_z_m", "path_alpha_f_rad", "path_ellipse_heading_rad", "path_ellipse_tilt_rad"):
            _finite(name, getattr(self, name))
        centre = _vector("path_ellipse_centre_m", self.path_ellipse_centre_m, 3)
        object.__setattr__(self, "path_ellipse_centre_m", centre)
        axes = _vector("path_ellipse_axes_m", self.path_ellipse_axes_m, 2)
        for i, a in enumerate(axes):
            _positive("path_ellipse_axes_m", a, index=i)
        object.__setattr__(self, "path_ellipse_axes_m", axes)
        self._check_file()

    def _check_file(self) -> None:
        if not isinstance(self.path_file, str):
            raise PathError(f"path_file: expected a file name (a string), got {self.path_file!r}", field="path_file")
        if self.path_shape in FILE_SHAPES and not self.path_file:
            raise PathError(f"path_file: expected the waypoint CSV of the {self.path_shape} path, got ''",
                            field="path_file")
        if self.path_shape not in FILE_SHAPES and self.path_file:
            raise PathError(f"path_file: expected '' for path_shape {self.path_shape!r} (a file gives the points "
                            f"of a path_shape in {list(FILE_SHAPES)}), got {self.path_file!r}", field="path_file")

    def defining(self) -> str:
        """The FMU parameters that define this shape with their values, ``name = value, ...``
        (the names a system file gives them, :data:`PATH_PARAMETERS`)."""
        return ", ".join(f"{p.name} = {self.value_of(p)!r}" for p in shape_parameters(self.path_shape))

    def value_of(self, parameter: "PathParameter") -> Any:
        """The value of FMU parameter ``parameter`` (an entry of a vector field) in this spec."""
        value = getattr(self, parameter.field)
        return value if parameter.index is None else value[parameter.index]


def _finite(name: str, value: Any, index: int | None = None) -> float:
    if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)):
        where = name if index is None else f"{name}[{index}]"
        raise PathError(f"{where}: expected a finite number, got {value!r}", field=name, index=index)
    return float(value)


def _positive(name: str, value: Any, index: int | None = None) -> float:
    value = _finite(name, value, index)
    if value <= 0.0:
        where = name if index is None else f"{name}[{index}]"
        raise PathError(f"{where}: expected a finite number > 0, got {value!r}", field=name, index=index)
    return value


def _vector(name: str, value: Any, n: int) -> tuple[float, ...]:
    try:
        items = list(value)
    except TypeError:
        raise PathError(f"{name}: expected {n} numbers, got {value!r}", field=name) from None
    if len(items) != n:
        raise PathError(f"{name}: expected {n} numbers, got {len(items)} ({value!r})", field=name)
    return tuple(_finite(name, v, i) for i, v in enumerate(items))


def build_path(spec: PathSpec) -> TipPath:
    """The path ``spec`` describes; a file path reads its CSV (PathFileError naming file, row, column)."""
    if spec.path_shape == "circle":
        return Circle(spec.path_radius_m, spec.path_z_m, spec.path_alpha_f_rad)
    if spec.path_shape == "ellipse":
        return Ellipse(spec.path_ellipse_centre_m, spec.path_ellipse_axes_m, spec.path_ellipse_heading_rad,
                       spec.path_ellipse_tilt_rad, spec.path_alpha_f_rad)
    wp = read_waypoints(spec.path_file)
    if wp.closed and len(wp.points) < 4:
        raise PathFileError(f"file {wp.file}: expected at least 3 distinct points for a closed path (its last "
                            f"row repeats the first), got {len(wp.points) - 1}", file=wp.file)
    if spec.path_shape == "polyline":
        if wp.times_s is not None:
            raise PathFileError(f"file {wp.file}, column {TIME_COLUMN!r}: expected no times for a polyline (it "
                                f"runs at a constant speed; a timed path is path_shape 'waypoints')",
                                file=wp.file, column=TIME_COLUMN)
        knots, coef = rounded_polyline(wp.points, spec.path_corner_radius_m, closed=wp.closed, rows=wp.rows,
                                       source=wp.file)
    elif wp.times_s is not None:
        knots, coef = timed_spline(wp.times_s, wp.points, closed=wp.closed)
    else:
        knots, coef = arc_length_spline(wp.points, closed=wp.closed)
    return PiecewiseCubic(knots, coef, shape=spec.path_shape, closed=wp.closed, source=wp.file)


# --- the controller FMU's path parameters ---------------------------------------------------------

@dataclass(frozen=True)
class PathParameter:
    """One FMU parameter of the path: its name, unit, the PathSpec field it sets (entry ``index`` of a vector)."""

    name: str
    unit: str
    field: str
    description: str
    index: int | None = None


#: The controller FMU's path parameters, in registration order.
PATH_PARAMETERS: tuple[PathParameter, ...] = (
    PathParameter("path_shape", "", "path_shape", "the path: circle (eq. 4), ellipse, polyline or waypoints "
                  "(the last two from path_file)"),
    PathParameter("path_radius", "m", "path_radius_m", "circle radius r of the path"),
    PathParameter("path_z", "m", "path_z_m", "constant height z of the path"),
    PathParameter("alpha_f", "rad", "path_alpha_f_rad", "final path angle alpha_f of the circle or ellipse "
                  "(4*pi: two loops)"),
    *(PathParameter(f"ellipse_{a}", "m", "path_ellipse_centre_m", f"{a} of the ellipse's centre", index=i)
      for i, a in enumerate("xyz")),
    PathParameter("ellipse_a", "m", "path_ellipse_axes_m", "the ellipse's semi-axis along its heading", index=0),
    PathParameter("ellipse_b", "m", "path_ellipse_axes_m", "the ellipse's other semi-axis", index=1),
    PathParameter("ellipse_heading", "rad", "path_ellipse_heading_rad",
                  "angle of the ellipse's a axis from x, in the horizontal plane"),
    PathParameter("ellipse_tilt", "rad", "path_ellipse_tilt_rad",
                  "tilt of the ellipse's plane about its a axis (lifts the +b side)"),
    PathParameter("path_file", "", "path_file", "waypoint CSV (x [m], y [m], z [m], optional t [s]) of a "
                  "polyline or waypoints path; a relative name is relative to the system file"),
    PathParameter("corner_radius", "m", "path_corner_radius_m", "radius of a polyline's rounded corners"),
)


def shape_parameters(shape: str, fields: int | None = None) -> tuple[PathParameter, ...]:
    """The FMU parameters of the fields that define ``shape`` (SHAPE_FIELDS, the first ``fields``
    of them if given), in that order: what a message about the whole path names."""
    names = SHAPE_FIELDS[shape] if fields is None else SHAPE_FIELDS[shape][:fields]
    return tuple(p for f in names for p in PATH_PARAMETERS if p.field == f)


def spec_from_parameters(values: Mapping[str, Any]) -> PathSpec:
    """The PathSpec of FMU parameter values (name -> value); a parameter not given keeps its default.
    Raises PathError naming the field."""
    defaults = {f.name: f.default for f in dataclasses.fields(PathSpec)}
    fields: dict[str, Any] = {}
    for p in PATH_PARAMETERS:
        if p.name not in values:
            continue
        if p.index is None:
            fields[p.field] = values[p.name]
        else:
            vector = list(fields.get(p.field, defaults[p.field]))
            vector[p.index] = values[p.name]
            fields[p.field] = tuple(vector)
    return PathSpec(**fields)
