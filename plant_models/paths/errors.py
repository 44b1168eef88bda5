"""The errors of the path package: a path parameter, a waypoint file or a point out of reach."""

from __future__ import annotations

from typing import Sequence


class PathError(ValueError):
    """A path parameter is invalid. ``field``: the :class:`~plant_models.paths.spec.PathSpec` field
    (``index``: the entry of a vector field)."""

    def __init__(self, message: str, *, field: str | None = None, index: int | None = None) -> None:
        super().__init__(message)
        self.field, self.index = field, index


class PathFileError(PathError):
    """A waypoint file cannot be read as a path; the message names the file, the row and the column.

    ``row`` is the file's line number (1 = the header), None for a problem of the whole file;
    ``column`` the column's header, None for a problem of a whole row.
    """

    def __init__(self, message: str, *, file: str, row: int | None = None, column: str | None = None) -> None:
        super().__init__(message, field="path_file")
        self.file, self.row, self.column = file, row, column


class PathReachError(PathError):
    """A point of the path is not reached inside the motor bounds: the first such ``xi`` and its point (m)."""

    def __init__(self, message: str, *, xi: float, point_m: Sequence[float], field: str | None = None) -> None:
        super().__init__(message, field=field)
        self.xi = float(xi)
        self.point_m = tuple(float(v) for v in point_m)
