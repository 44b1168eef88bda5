"""Held-out paths: seeded random ellipses and waypoint paths inside the workspace, each reachable.

A weight preset tuned on the paper's circle may only have learnt the circle. These paths are
never seen by the tuning: :func:`held_out_paths` draws them from ``numpy.random.default_rng(seed)``
in a fixed order (ellipse, rounded polyline, spline, ellipse, ...), so a seed names one set.

The workspace (:data:`WORKSPACE`) is the cylinder about the shaft axis the paper's circle sits in
(r <= 20 mm, 47 <= z <= 56 mm: the circle is r = 15 mm at z = 51.4 mm, the straight tool's tip is
at 56 mm). A draw is kept only if every point of it lies in that cylinder and the posture table
the controller builds along it (the same 161 points, :func:`plant_models.paths.reach.posture_table`)
reaches every point inside the motor bounds; otherwise it is drawn again (the redraws come from
the same generator, so the set stays reproducible).

A path is judged built exactly as the controller builds it: a waypoint path is written to its CSV
and read back through :func:`plant_models.paths.spec.build_path`.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from cosim.core.system import ParamValue
from cosim.tools.sweep.errors import SweepConfigError
from fmu_controller.mpc_build import POSTURE_TABLE_POINTS
from plant_models.paths.base import TipPath
from plant_models.paths.errors import PathError
from plant_models.paths.reach import posture_table
from plant_models.paths.spec import build_path, spec_from_parameters
from plant_models.paths.waypoint_file import POINT_COLUMNS


@dataclass(frozen=True)
class Workspace:
    """A cylinder about the shaft axis (m): radius, lowest and highest z."""

    radius_m: float = 0.020
    z_low_m: float = 0.047
    z_high_m: float = 0.056

    def contains(self, points: np.ndarray) -> bool:
        r = np.hypot(points[:, 0], points[:, 1])
        return bool(np.all(r <= self.radius_m) and np.all(points[:, 2] >= self.z_low_m)
                    and np.all(points[:, 2] <= self.z_high_m))


WORKSPACE = Workspace()
#: Points at which a drawn path is checked to lie inside the workspace.
CHECK_POINTS = 1001
#: Draws per path before giving up (a sane range never needs more than a few).
MAX_DRAWS = 200
#: Nominal tip speeds (m/s) that set T: the paper's circle runs 188 mm in 30 s (6.3 mm/s); paths with
#: corners run slower, as the suture zig-zag does, so that its corners stay inside the θ̈ bound.
ELLIPSE_SPEED_M_S = 0.006
WAYPOINT_SPEED_M_S = 0.0015
#: A polyline's corner radius (the zig-zag's).
CORNER_RADIUS_M = 0.0015
#: The kinds, in drawing order.
KINDS = ("ellipse", "polyline", "waypoints")


@dataclass(frozen=True)
class HeldOutPath:
    """One held-out path: ``parameters`` are the controller's (its path and ``T``); a waypoint path
    has ``points`` (n, 3) m and its ``path_file`` is ``<name>.csv`` beside the system file."""

    name: str
    kind: str
    parameters: Mapping[str, ParamValue]
    points: np.ndarray | None = None
    description: str = ""

    def csv_text(self) -> str:
        assert self.points is not None
        rows = [",".join(POINT_COLUMNS)] + [",".join(repr(float(c)) for c in p) for p in self.points]
        return "\n".join(rows) + "\n"

    def write_files(self, folder: Path) -> None:
        """The waypoint CSV (if any) into ``folder``, under the name ``path_file`` gives."""
        if self.points is not None:
            (Path(folder) / str(self.parameters["path_file"])).write_text(self.csv_text())

    def build(self, folder: Path) -> TipPath:
        """The path as the controller builds it, its CSV written into ``folder``."""
        self.write_files(folder)
        values = dict(self.parameters)
        if self.points is not None:
            values["path_file"] = str(Path(folder) / str(values["path_file"]))
        return build_path(spec_from_parameters(values))


def path_length_m(path: TipPath, points: int = CHECK_POINTS) -> float:
    return float(np.sum(np.linalg.norm(np.diff(sampled_points(path, points), axis=0), axis=1)))


def sampled_points(path: TipPath, points: int = CHECK_POINTS) -> np.ndarray:
    """(points, 3) m along the path, xi uniform in [0, 1]."""
    return path.point(np.linspace(0.0, 1.0, points))


def _duration_s(length_m: float, speed_m_s: float) -> float:
    return float(max(10.0, math.ceil(length_m / speed_m_s)))


def draw_ellipse(rng: np.random.Generator, name: str) -> HeldOutPath:
    """One loop of an ellipse: centre within 3 mm of the axis at 50-53 mm, semi-axes 8-15 mm (b at
    least 0.6 a), any heading, tilt up to 0.15 rad."""
    a = rng.uniform(0.008, 0.015)
    params: dict[str, ParamValue] = {
        "path_shape": "ellipse", "ellipse_x": rng.uniform(-0.003, 0.003), "ellipse_y": rng.uniform(-0.003, 0.003),
        "ellipse_z": rng.uniform(0.050, 0.053), "ellipse_a": a, "ellipse_b": rng.uniform(0.6, 1.0) * a,
        "ellipse_heading": rng.uniform(0.0, math.pi), "ellipse_tilt": rng.uniform(-0.15, 0.15),
        "alpha_f": 2.0 * math.pi}
    params = {k: round(v, 6) if isinstance(v, float) and k != "alpha_f" else v for k, v in params.items()}
    desc = (f"ellipse {2e3 * a:.1f} x {2e3 * float(params['ellipse_b']):.1f} mm about "
            f"({1e3 * float(params['ellipse_x']):.1f}, {1e3 * float(params['ellipse_y']):.1f}, "
            f"{1e3 * float(params['ellipse_z']):.1f}) mm, heading {float(params['ellipse_heading']):.2f}, "
            f"tilt {float(params['ellipse_tilt']):.2f} rad, one loop")
    return HeldOutPath(name=name, kind="ellipse", parameters=params, description=desc)


def draw_waypoints(rng: np.random.Generator, name: str, kind: str) -> HeldOutPath:
    """4-6 points, each 6-10 mm from the last and turning by at most 100 degrees, rising or falling
    by at most 1 mm a step; a rounded polyline (``kind`` polyline) or a spline (waypoints)."""
    n = int(rng.integers(4, 7))
    r0, phi = rng.uniform(0.0, 0.010), rng.uniform(-math.pi, math.pi)
    point = np.array([r0 * math.cos(phi), r0 * math.sin(phi), rng.uniform(0.050, 0.053)])
    heading = rng.uniform(-math.pi, math.pi)
    points = [point]
    for _ in range(n - 1):
        heading += rng.uniform(-1.0, 1.0) * math.radians(100.0)
        step = rng.uniform(0.006, 0.010)
        point = points[-1] + np.array([step * math.cos(heading), step * math.sin(heading), rng.uniform(-1e-3, 1e-3)])
        points.append(point)
    pts = np.round(np.array(points), 6)
    params: dict[str, ParamValue] = {"path_shape": kind, "path_file": f"{name}.csv"}
    if kind == "polyline":
        params["corner_radius"] = CORNER_RADIUS_M
    what = f"rounded polyline ({1e3 * CORNER_RADIUS_M:g} mm corners)" if kind == "polyline" else "C2 spline"
    return HeldOutPath(name=name, kind=kind, parameters=params, points=pts, description=f"{what} through {n} points")


def _with_duration(path: HeldOutPath, tip: TipPath) -> HeldOutPath:
    speed = ELLIPSE_SPEED_M_S if path.kind == "ellipse" else WAYPOINT_SPEED_M_S
    length = path_length_m(tip)
    params = {**path.parameters, "T": _duration_s(length, speed)}
    return HeldOutPath(name=path.name, kind=path.kind, parameters=params, points=path.points,
                       description=f"{path.description}, {1e3 * length:.0f} mm")


def usable(path: HeldOutPath, folder: Path, workspace: Workspace = WORKSPACE) -> TipPath | None:
    """The built path if it lies in the workspace and its posture table reaches every point, else None."""
    try:
        tip = path.build(folder)
    except PathError:  # a corner rounding that does not fit its segments
        return None
    if not workspace.contains(sampled_points(tip)):
        return None
    try:
        posture_table(tip, POSTURE_TABLE_POINTS)
    except PathError:
        return None
    return tip


def _draw(rng: np.random.Generator, kind: str, name: str) -> HeldOutPath:
    if kind == "ellipse":
        return draw_ellipse(rng, name)
    return draw_waypoints(rng, name, kind)


def held_out_paths(count: int, seed: int, *, on_redraw: Callable[[str], None] | None = None) -> list[HeldOutPath]:
    """``count`` reachable paths inside the workspace, reproducible by ``seed`` (module docstring)."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise SweepConfigError(f"--paths: expected a whole number >= 0, got {count!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SweepConfigError(f"--seed: expected a whole number >= 0, got {seed!r}")
    rng = np.random.default_rng(seed)
    out: list[HeldOutPath] = []
    with tempfile.TemporaryDirectory(prefix="held-out-") as tmp:
        for i in range(count):
            kind, name = KINDS[i % len(KINDS)], f"held_out_{i:02d}_{KINDS[i % len(KINDS)]}"
            for _ in range(MAX_DRAWS):
                path = _draw(rng, kind, name)
                tip = usable(path, Path(tmp))
                if tip is not None:
                    out.append(_with_duration(path, tip))
                    break
                if on_redraw is not None:
                    on_redraw(name)
            else:
                raise SweepConfigError(f"{name}: no reachable {kind} inside the workspace in {MAX_DRAWS} draws")
    return out

