"""A closed-loop run's log as arrays: :func:`read_trajectory` reads ``trajectory.csv``.

Columns are ``component.variable`` (see :mod:`cosim.core.run_log`). Also the row pairing the
tracking report and its plots share (:func:`measurement_reference`; the reasoning is in
:mod:`cosim.paper.tracking_report`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from cosim.core.errors import CosimError

log = logging.getLogger(__name__)

_HEADER = re.compile(r"^(\S+) \[(.*)\]$")


class ReportError(CosimError):
    """The trajectory cannot be reported on (no such file, no header, a required column missing)."""


@dataclass(frozen=True, kw_only=True)
class Trajectory:
    """A run's log: ``time_s`` (n,) and ``columns`` {``component.variable``: (n,) float}."""

    time_s: np.ndarray
    columns: Mapping[str, np.ndarray]
    units: Mapping[str, str]
    source: Path | None = None
    text: Mapping[str, tuple[str, ...]] = dataclasses.field(default_factory=dict)  # String columns

    @property
    def n_rows(self) -> int:
        return int(self.time_s.shape[0])

    def get(self, name: str) -> np.ndarray | None:
        return self.columns.get(name)

    def stack(self, names: Sequence[str]) -> np.ndarray | None:
        """(n, len(names)) of the named columns, or None if any is missing."""
        cols = [self.columns.get(n) for n in names]
        if any(c is None for c in cols):
            return None
        return np.stack(cols, axis=-1) if cols else None  # type: ignore[arg-type]


def _ends_inside_quotes(content: str) -> bool:
    """Whether the text ends inside a quoted cell. The writer quotes a text cell whole and doubles
    a quote inside it (RFC 4180), so every whole row holds an even number of quotes."""
    return content.count('"') % 2 == 1


def read_trajectory(path: Path) -> Trajectory:
    """Read a ``trajectory.csv``; a cut last line (a killed run) is dropped.

    A row is written whole with its newline (:class:`cosim.core.run_log.CsvLog`), but a SIGKILL
    can cut the write in progress, so a file that does not end in a newline, or ends inside a
    quoted text cell (cut after a line break the text holds), ends in a cut row, whatever its
    cells look like (a number cut short still parses). Every other row must be whole.

    Text columns (String outputs such as a supervisor's ``fault_reason``; their first cell, at
    t_0, is not a number) go to :attr:`Trajectory.text`; every other cell must be a number.

    Raises:
        ReportError: no such file, no valid header, a row that is not whole, or a cell of a
            numeric column that is no number.
    """
    path = Path(path)
    if not path.is_file():
        raise ReportError(f"trajectory {path} does not exist")
    with path.open(newline="") as f:
        content = f.read()
    lines = list(csv.reader(io.StringIO(content, newline="")))
    cut = bool(lines) and len(lines) > 1 and (not content.endswith("\n") or _ends_inside_quotes(content))
    if not lines or not lines[0] or lines[0][0] != "time [s]":
        raise ReportError(f"{path}: expected a header starting with 'time [s]', got {lines[:1]}")
    names, units = [], {}
    for head in lines[0][1:]:
        m = _HEADER.match(head)
        if m is None:
            raise ReportError(f"{path}: header column {head!r}: expected 'component.variable [unit]'")
        names.append(m.group(1))
        units[m.group(1)] = m.group(2)
    width = len(names) + 1
    body = lines[1:]
    if body and cut:  # the last row of a killed run, cut while written
        log.warning("%s: dropping the cut last row %d (%d cells, no line end)", path, len(lines), len(body[-1]))
        body = body[:-1]
    for i, row in enumerate(body, start=2):
        if len(row) != width:
            raise ReportError(f"{path}: row {i}: expected {width} cells, got {len(row)}")

    def is_number(cell: str) -> bool:
        try:
            float(cell)
        except ValueError:
            return False
        return True

    text_cols = {j for j in range(1, width) if body and not is_number(body[0][j])}
    numeric = [j for j in range(width) if j not in text_cols]
    rows: list[list[float]] = []
    for i, row in enumerate(body, start=2):
        try:
            rows.append([float(row[j]) for j in numeric])
        except ValueError as exc:
            raise ReportError(f"{path}: row {i}: expected a number in every numeric column ({exc})") from exc
    data = np.array(rows, dtype=float).reshape(len(rows), len(numeric))
    cols = {names[j - 1]: data[:, c].copy() for c, j in enumerate(numeric) if j > 0}
    text = {names[j - 1]: tuple(row[j] for row in body[:len(rows)]) for j in sorted(text_cols)}
    return Trajectory(time_s=data[:, 0].copy(), columns=cols, units=units, source=path, text=text)


def measurement_reference(p_ref: np.ndarray | None, p_meas: np.ndarray | None) -> np.ndarray | None:
    """(rows, 3) the reference each row's measured state is judged against (see cosim.paper.tracking_report):
    ``p_ref_meas`` of the next row; the last row, which no step read, keeps its own ``p_ref``."""
    if p_ref is None or p_meas is None:
        return p_ref
    out = p_ref.copy()
    out[:-1] = p_meas[1:]
    return out
