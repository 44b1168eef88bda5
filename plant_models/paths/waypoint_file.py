"""The waypoint file of a path (the controller parameter ``path_file``): a CSV of tip points.

Columns, by header: ``x [m]``, ``y [m]``, ``z [m]`` (required) and ``t [s]`` (optional: the
nominal time of each point, strictly increasing). One point per row, at least two, consecutive
points apart; lines starting with ``#`` and blank lines are skipped. A last point equal to the
first (within :data:`CLOSED_TOL_M`) makes the path closed. Every problem is a
:class:`~plant_models.paths.errors.PathFileError` naming the file, the row (its line number) and
the column.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plant_models.paths.errors import PathFileError

POINT_COLUMNS: tuple[str, ...] = ("x [m]", "y [m]", "z [m]")
TIME_COLUMN = "t [s]"
#: A path whose last point is this close to its first (m) is closed.
CLOSED_TOL_M = 1e-9
#: Consecutive points closer than this (m) are one point: an error, the path would stop there.
MIN_STEP_M = 1e-9


@dataclass(frozen=True)
class Waypoints:
    """The points (n, 3) m of a waypoint file, their times (n,) s or None, and each one's line."""

    file: str
    points: np.ndarray
    times_s: np.ndarray | None
    rows: tuple[int, ...]

    @property
    def closed(self) -> bool:
        return bool(np.linalg.norm(self.points[-1] - self.points[0]) <= CLOSED_TOL_M)


def _lines(path: Path) -> list[tuple[int, list[str]]]:
    """(line number, cells) of every line that is not blank or a comment."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise PathFileError(f"expected a readable CSV file of waypoints, got {str(path)!r} ({exc})",
                            file=str(path)) from exc
    out = []
    for number, cells in enumerate(csv.reader(text.splitlines()), start=1):
        if cells and any(c.strip() for c in cells) and not cells[0].lstrip().startswith("#"):
            out.append((number, [c.strip() for c in cells]))
    return out


def _columns(file: str, row: int, header: list[str]) -> dict[str, int]:
    known = POINT_COLUMNS + (TIME_COLUMN,)
    for name in header:
        if name not in known:
            raise PathFileError(f"file {file}, row {row}, column {name!r}: expected one of "
                                f"{list(known)} (name [unit])", file=file, row=row, column=name)
        if header.count(name) > 1:
            raise PathFileError(f"file {file}, row {row}, column {name!r}: expected once, got "
                                f"{header.count(name)} times", file=file, row=row, column=name)
    for name in POINT_COLUMNS:
        if name not in header:
            raise PathFileError(f"file {file}, row {row}: expected a column {name!r}, got columns {header}",
                                file=file, row=row, column=name)
    return {name: header.index(name) for name in header}


def _number(file: str, row: int, column: str, cells: list[str], index: int) -> float:
    text = cells[index] if index < len(cells) else ""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise PathFileError(f"file {file}, row {row}, column {column!r}: expected a finite number, got "
                            f"{text!r}", file=file, row=row, column=column)
    return value


def read_waypoints(path: str | Path) -> Waypoints:
    """The waypoints of the CSV ``path`` (module docstring). Raises PathFileError."""
    file = str(path)
    lines = _lines(Path(path))
    if not lines:
        raise PathFileError(f"file {file}: expected a header with {list(POINT_COLUMNS)}, got an empty file",
                            file=file)
    (head_row, header), body = lines[0], lines[1:]
    columns = _columns(file, head_row, header)
    if len(body) < 2:
        raise PathFileError(f"file {file}: expected at least 2 points, got {len(body)}", file=file)
    for row, cells in body:
        if len(cells) != len(header):
            raise PathFileError(f"file {file}, row {row}: expected {len(header)} cells (one per column), got "
                                f"{len(cells)}", file=file, row=row)
    points = np.array([[_number(file, row, name, cells, columns[name]) for name in POINT_COLUMNS]
                       for row, cells in body])
    rows = tuple(row for row, _ in body)
    times = None
    if TIME_COLUMN in columns:
        times = np.array([_number(file, row, TIME_COLUMN, cells, columns[TIME_COLUMN]) for row, cells in body])
        later = np.flatnonzero(np.diff(times) <= 0.0)
        if later.size:
            i = int(later[0]) + 1
            raise PathFileError(f"file {file}, row {rows[i]}, column {TIME_COLUMN!r}: expected a time after "
                                f"the previous row's {float(times[i - 1])!r}, got {float(times[i])!r}", file=file, row=rows[i],
                                column=TIME_COLUMN)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    repeated = np.flatnonzero(steps < MIN_STEP_M)
    if repeated.size:
        i = int(repeated[0]) + 1
        raise PathFileError(f"file {file}, row {rows[i]}: expected a point apart from the previous row's, got "
                            f"the same point {points[i].tolist()}", file=file, row=rows[i])
    return Waypoints(file=file, points=points, times_s=times, rows=rows)
