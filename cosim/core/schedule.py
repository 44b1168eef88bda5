"""A schedule: input signals given as a table of time points, for driving FMU inputs from a file.

A schedule is a co-simulation component without an FMU: the master treats it like a unit whose
outputs after ``do_step(t_k, dt)`` are the table's values at t_{k+1} (at initialization: at
t_0), exactly like a co-simulation FMU's outputs after a step. Before the first time point the
first row holds, after the last the last row holds.

CSV layout: a header row ``time_s`` (or ``time [s]``) then one column per signal, each
``name`` or ``name [unit]``; one row per time point, strictly increasing times.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from cosim.core.errors import ConfigError

INTERPOLATIONS = ("hold", "linear")
#: Communication points within this of a time point count as on it (k·dt is inexact in binary).
_KNOT_TOLERANCE_S = 1e-9
_HEADER = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(?:\[\s*([^\]]*?)\s*\])?\s*$")


@dataclass(frozen=True, kw_only=True)
class ScheduleTable:
    """Time points and signal values.

    Attributes:
        time_s: strictly increasing time points, s, length n >= 1.
        values: ``{signal: n values}``; signal names are identifiers.
        interpolation: ``"hold"`` (value of the last time point <= t) or ``"linear"``.
        units: ``{signal: unit}`` for signals whose unit is declared (others take the unit of
            the input they are connected to).
    """

    time_s: tuple[float, ...]
    values: Mapping[str, tuple[float, ...]]
    interpolation: str
    units: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.time_s)
        if n == 0:
            raise ConfigError("schedule time_s: expected at least one time point, got none")
        if not all(math.isfinite(t) for t in self.time_s):
            raise ConfigError(f"schedule time_s: expected finite numbers, got {self.time_s!r}")
        if any(b <= a for a, b in zip(self.time_s, self.time_s[1:])):
            raise ConfigError("schedule time_s: expected strictly increasing time points, "
                              f"got {list(self.time_s)[:8]}{'...' if n > 8 else ''}")
        if self.interpolation not in INTERPOLATIONS:
            raise ConfigError(f"schedule interpolation: expected one of {INTERPOLATIONS}, "
                              f"got {self.interpolation!r}")
        if not self.values:
            raise ConfigError("schedule values: expected at least one signal, got none")
        for name, col in self.values.items():
            if not name.isidentifier():
                raise ConfigError(f"schedule signal name: expected an identifier, got {name!r}")
            if len(col) != n:
                raise ConfigError(f"schedule signal {name!r}: expected {n} values (one per "
                                  f"time point), got {len(col)}")
            if not all(math.isfinite(v) for v in col):
                raise ConfigError(f"schedule signal {name!r}: expected finite numbers")
        for name in self.units:
            if name not in self.values:
                raise ConfigError(f"schedule units: {name!r} is not a signal of the schedule "
                                  f"(signals: {', '.join(self.values)})")

    @property
    def signals(self) -> tuple[str, ...]:
        return tuple(self.values)


class Schedule:
    """Evaluates a :class:`ScheduleTable` at communication points (vectorised over signals)."""

    def __init__(self, table: ScheduleTable) -> None:
        self.table = table
        self._t = np.asarray(table.time_s, dtype=float)
        self._v = np.array([table.values[s] for s in table.signals], dtype=float).reshape(
            len(table.signals), len(self._t))

    @property
    def signals(self) -> tuple[str, ...]:
        return self.table.signals

    def at(self, t_s: float) -> list[float]:
        """Signal values at time ``t_s`` (s), in :attr:`signals` order."""
        if self.table.interpolation == "hold":
            i = int(np.searchsorted(self._t, t_s + _KNOT_TOLERANCE_S, side="right")) - 1
            return self._v[:, max(i, 0)].tolist()
        return [float(np.interp(t_s, self._t, row)) for row in self._v]


def read_schedule_csv(path: Path, interpolation: str) -> ScheduleTable:
    """Read a schedule CSV (see the module docstring).

    Raises:
        ConfigError: naming the file and the row or column that is wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"schedule file {path} does not exist")
    with path.open(newline="") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    if len(rows) < 2:
        raise ConfigError(f"{path}: expected a header row and at least one data row")
    names: list[str] = []
    units: dict[str, str] = {}
    for j, head in enumerate(rows[0]):
        m = _HEADER.match(head)
        if m is None:
            raise ConfigError(f"{path}: header column {j + 1} {head!r}: expected 'name' or 'name [unit]'")
        name, unit = m.group(1), m.group(2)
        if j == 0:
            if not (name == "time_s" and unit in (None, "s")) and not (name == "time" and unit == "s"):
                raise ConfigError(f"{path}: first column: expected 'time_s' or 'time [s]', got {head!r}")
            continue
        if name in names:
            raise ConfigError(f"{path}: signal {name!r} appears twice in the header")
        names.append(name)
        if unit:
            units[name] = unit
    data: list[list[float]] = []
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(rows[0]):
            raise ConfigError(f"{path}: row {i}: expected {len(rows[0])} columns, got {len(row)}")
        try:
            data.append([float(x) for x in row])
        except ValueError as exc:
            raise ConfigError(f"{path}: row {i}: expected numbers, got {row!r}") from exc
    cols = list(zip(*data))
    try:
        return ScheduleTable(time_s=tuple(cols[0]), values={n: tuple(c) for n, c in zip(names, cols[1:])},
                             interpolation=interpolation, units=units)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
