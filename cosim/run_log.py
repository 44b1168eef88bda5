"""What a run leaves on disk: the per-step CSV, the run status file, and a progress bar.

All three are :class:`~cosim.master.Observer` s that the master attaches to every run.

- ``trajectory.csv``: header ``time [s]`` then ``component.variable [unit]`` for every output of every
  component; one row at t_0 and one per step; every row is flushed as it is written, so an
  interrupted run keeps its rows. Reals are written with ``repr`` (round-trip exact), Integers
  as integers, Booleans as 0/1.
- ``run.json``: ``"status": "running"`` at start, ``"completed"`` or ``"failed: ..."`` at the end
  (a file still saying "running" marks a run that was killed), with steps, wall time, paths and,
  for a completed run, ``stop_reason`` (stop time reached, or the ``stop_when`` condition met).
"""

from __future__ import annotations

import datetime
import json
import os
import sys
from pathlib import Path
from typing import IO, Any, Sequence

from tqdm import tqdm

from cosim.master import TRAJECTORY_CSV, RunInfo, RunResult


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _cell(v: Any) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v)
    return str(v)


class CsvLog:
    """Writes ``trajectory.csv``; see the module docstring."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._file: IO[str] | None = None

    def on_start(self, run: RunInfo) -> None:
        self._file = self.path.open("w", newline="")
        self._file.write(",".join(["time [s]"] + [c.header for c in run.columns]) + "\n")
        self._file.flush()

    def on_step(self, step: int, t_s: float, values: Sequence[Any]) -> None:
        assert self._file is not None, "on_step before on_start"
        self._file.write(repr(t_s) + "," + ",".join(map(_cell, values)) + "\n")
        self._file.flush()

    def on_end(self, result: RunResult) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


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
