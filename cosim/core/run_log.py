"""What a run leaves on disk: the per-step CSV, the run status file, and a progress bar.

All three are :class:`~cosim.core.master.Observer` s that the master attaches to every run.

- ``trajectory.csv``: header ``time [s]`` then ``component.variable [unit]`` for every output of every
  component; one row at t_0 and one per step. Each row is formatted in full and handed to the
  kernel in one unbuffered ``write(2)`` (no Python buffer to flush), so a run killed at any moment
  leaves every row but the last whole. SIGKILL can cut the row being written: Linux ends a write
  between pages once the process has a fatal signal (measured: a run killed on a loaded machine
  left a last line of 21 of its 43 cells). Only a whole row ends in a newline, so a reader drops
  a last line without one (:func:`cosim.paper.trajectory.read_trajectory` does). Reals are written with ``repr`` (round-trip exact),
  Integers as integers, Booleans as 0/1, Strings as text (in double quotes, with ``""`` for a
  quote, when they hold a comma, quote or line break: RFC 4180, what :mod:`csv` reads).
- ``run.json``: ``"status": "running"`` at start, ``"completed"`` or ``"failed: ..."`` at the end
  (a file still saying "running" marks a run that was killed), with steps, wall time, paths and,
  for a completed run, ``stop_reason`` (stop time reached, or the ``stop_when`` condition met).
  The master adds after the end (:class:`cosim.core.master.PacingStats`, ``RunResult``): ``realtime``
  (paced runs: overruns, lateness p50/p99/max in ms, gc, priority), ``supervised_stop``
  (``component, code, reason, t_fault_s, t_halted_s``) and ``injected_stalls``
  (``duration_s, period_s, count, slept_s``) and ``link`` (a HIL link's final counters, from a
  ``link_counters`` output: :mod:`cosim.core.link_report`), each only when the run has it.
"""

from __future__ import annotations

import datetime
import json
import os
import sys
from pathlib import Path
from typing import Any, Sequence

from tqdm import tqdm

from cosim.core.records import TRAJECTORY_CSV, RunInfo, RunResult


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


#: printf conversion per FMI type; "%r" of a float is its repr, "%d" of a bool is 1 / 0.
_CONVERSION = {"Real": "%r", "Integer": "%d", "Enumeration": "%d", "Boolean": "%d", "String": "%s"}


def _text_cell(v: Any) -> str:
    """A String value as one CSV cell (quoted only when needed, as csv.QUOTE_MINIMAL does)."""
    text = v.decode("utf-8", "replace") if isinstance(v, bytes) else ("" if v is None else str(v))
    if any(c in text for c in ',"\r\n'):
        return '"' + text.replace('"', '""') + '"'
    return text


def row_format(types: Sequence[str]) -> str:
    """The printf format of one CSV row: the time (``%r``) then one conversion per column type."""
    try:
        return ",".join(["%r"] + [_CONVERSION[t] for t in types]) + "\n"
    except KeyError as exc:
        raise ValueError(f"CSV column type: expected one of {sorted(_CONVERSION)}, got {exc.args[0]!r}") from None


class CsvLog:
    """Writes ``trajectory.csv``; see the module docstring.

    Hot path (153 columns, 140 Real, on the shared 2-core machine: best 81-88 us per row before,
    70-73 us now; the master calls it after the step's lateness is taken, in its slack):
    one precompiled printf format applied to the row tuple (no per-cell isinstance dispatch, no
    per-cell function call), encoded once and written with ``os.write`` on an unbuffered
    descriptor. The repr of the Reals is most of what is left, and it is the format.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd: int | None = None
        self._format = ""
        self._text: tuple[int, ...] = ()  # String columns, quoted before formatting

    def on_start(self, run: RunInfo) -> None:
        types = [c.type for c in run.columns]
        self._format = row_format(types)
        self._text = tuple(i for i, t in enumerate(types) if t == "String")
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._write(",".join(["time [s]"] + [c.header for c in run.columns]) + "\n")

    def _write(self, line: str) -> None:
        assert self._fd is not None, "on_step before on_start"
        data = line.encode("utf-8")
        written = os.write(self._fd, data)
        if written != len(data):  # only a full disk or a file size limit cuts a regular-file write
            raise OSError(f"{self.path}: wrote {written} of {len(data)} bytes of a row (disk full?)")

    def on_step(self, step: int, t_s: float, values: Sequence[Any]) -> None:
        if self._text:
            values = list(values)
            for i in self._text:
                values[i] = _text_cell(values[i])
        self._write(self._format % (t_s, *values))

    def on_end(self, result: RunResult) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


class RunStatusFile:
    """Writes ``run.json`` at start ("running") and at the end (final status); atomic replace."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._doc: dict[str, Any] = {}

    def _write(self) -> None:
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self._doc, indent=2) + "\n")
        os.replace(tmp, self.path)

    def on_start(self, run: RunInfo) -> None:
        self._doc = {"status": "running", "system": str(run.system.path), "started_at": _now(),
                     "step_s": run.step_s, "n_steps": run.n_steps,
                     "stop_time_s": run.system.experiment.stop_time_s,
                     "components": [c.name for c in run.system.components],
                     "stop_when": (str(run.system.experiment.stop_when)
                                   if run.system.experiment.stop_when is not None else None),
                     "csv": str(run.out_dir / TRAJECTORY_CSV)}
        if run.system.warnings:  # what the loader warned about stays with the run, not only in a log
            self._doc["warnings"] = list(run.system.warnings)
        self._write()

    def on_step(self, step: int, t_s: float, values: Sequence[Any]) -> None:
        pass

    def on_end(self, result: RunResult) -> None:
        self._doc.update({"status": result.status, "finished_at": _now(), "steps": result.steps,
                          "n_steps": result.n_steps, "wall_time_s": round(result.wall_time_s, 6),
                          "csv": str(result.csv_path)})
        if result.error is not None:
            self._doc["error"] = result.error
        if result.stop_reason is not None:
            self._doc["stop_reason"] = result.stop_reason
        self._write()


class ProgressBar:
    """tqdm on stderr, shown only when stderr is a terminal."""

    def __init__(self) -> None:
        self._bar: tqdm | None = None

    def on_start(self, run: RunInfo) -> None:
        self._bar = tqdm(total=run.n_steps, file=sys.stderr, unit="step", mininterval=0.25,
                         disable=not sys.stderr.isatty(), desc=Path(str(run.system.path)).stem)

    def on_step(self, step: int, t_s: float, values: Sequence[Any]) -> None:
        if self._bar is not None and step > 0:
            self._bar.update(1)

    def on_end(self, result: RunResult) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
