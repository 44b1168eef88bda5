"""The tasks of a sweep: one co-simulation each, in its own process.

One task per (system, parameter set). Each runs ONE co-simulation as a
``python -m cosim run SYSTEM --out DIR --set ...`` child process (FMUs share one interpreter per
process and a process that loaded pythonfmu FMUs may abort at exit, see :mod:`cosim.cli`), so a
Dask worker only starts processes and reads their ``summary.json``; :func:`run_task` is what
the workers run (pickled by reference to this module). A task's folder is ``OUT/tasks/<key>``,
``key`` a hash of the system file, the stop time and the parameter set. A task whose folder
already holds a completed run with its summary is not run again (:func:`completed_result`); a
failed task is rerun. A failed run is a :class:`TaskResult` with its error, never an exception.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from cosim.core.errors import ConfigError
from cosim.core.paths import REPO_ROOT
from cosim.core.records import RUN_JSON
from cosim.core.system import ParamValue
from cosim.paper.summary import SUMMARY_JSON, Summary, SummaryError
from cosim.tools.sweep.config import SweepConfig, override

TASK_JSON = "task.json"


@dataclass(frozen=True, kw_only=True)
class TaskSpec:
    """One co-simulation: ``system`` with ``parameters`` applied, written into ``out_dir``."""

    key: str
    system: Path
    parameters: Mapping[str, ParamValue]
    stop_time_s: float | None
    out_dir: Path
    fmu_dir: Path
    timeout_s: float | None = None

    def argv(self) -> list[str]:
        argv = [sys.executable, "-m", "cosim", "run", str(self.system), "--out", str(self.out_dir),
                "--fmu-dir", str(self.fmu_dir), "--quiet"]
        if self.stop_time_s is not None:
            argv += ["--stop-time", repr(float(self.stop_time_s))]
        for k, v in self.parameters.items():
            argv += ["--set", override(k, v)]
        return argv


@dataclass(frozen=True, kw_only=True)
class TaskResult:
    """What one task gave: its status (``completed`` or ``failed: ...``) and summary.json."""

    key: str
    system: Path
    parameters: Mapping[str, ParamValue]
    status: str
    summary: Summary | None
    wall_time_s: float
    cached: bool = False
    error: str | None = None

    @property
    def completed(self) -> bool:
        return self.status == "completed"


def task_key(system: Path, parameters: Mapping[str, ParamValue], stop_time_s: float | None) -> str:
    """A 12-hex-digit hash of the system file's path and text, the stop time and the parameter set."""
    system = Path(system)
    doc = {"system": str(system), "system_text": system.read_text(),
           "stop_time_s": None if stop_time_s is None else float(stop_time_s),
           "parameters": sorted((k, repr(v)) for k, v in parameters.items())}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]


def make_tasks(cfg: SweepConfig, parameter_sets: Sequence[Mapping[str, ParamValue]], out_dir: Path,
               fmu_dir: Path) -> list[TaskSpec]:
    """One task per (system, parameter set), system-major; duplicates (same key) once."""
    specs: dict[str, TaskSpec] = {}
    for params in parameter_sets:
        for system in cfg.systems:
            key = task_key(system, params, cfg.stop_time_s)
            specs.setdefault(key, TaskSpec(key=key, system=system, parameters=dict(params),
                                           stop_time_s=cfg.stop_time_s, out_dir=Path(out_dir) / "tasks" / key,
                                           fmu_dir=Path(fmu_dir).resolve(), timeout_s=cfg.timeout_s))
    return list(specs.values())


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _read_summary(path: Path) -> Summary | None:
    try:
        return Summary.read(path)
    except (OSError, SummaryError, ConfigError):
        return None


def completed_result(spec: TaskSpec) -> TaskResult | None:
    """The result of an earlier completed run in ``spec.out_dir`` (same key), else None."""
    task = _read_json(spec.out_dir / TASK_JSON)
    run = _read_json(spec.out_dir / RUN_JSON)
    summary = _read_summary(spec.out_dir / SUMMARY_JSON)
    if not (isinstance(task, dict) and task.get("key") == spec.key and isinstance(run, dict)
            and run.get("status") == "completed" and summary is not None):
        return None
    return TaskResult(key=spec.key, system=spec.system, parameters=dict(spec.parameters), status="completed",
                      summary=summary, wall_time_s=float(task.get("wall_time_s", 0.0)), cached=True)


def _failure_text(out_dir: Path, console: str) -> str:
    run = _read_json(out_dir / RUN_JSON)
    status = run.get("status", "") if isinstance(run, dict) else ""
    if isinstance(status, str) and status.startswith("failed"):
        # the FMU's own message (e.g. the parameter it rejected) is on the lines after the first
        lines = [ln.strip() for ln in status.removeprefix("failed:").splitlines() if ln.strip()]
        return " ".join(dict.fromkeys(lines))[:400]
    lines = [ln.strip() for ln in console.splitlines() if ln.strip()]
    flagged = [ln for ln in lines if "error" in ln.lower() or "failed" in ln.lower()]
    return (flagged or lines or ["no output"])[0][:300]


def run_task(spec: TaskSpec) -> TaskResult:
    """Run one co-simulation in a fresh ``python -m cosim run`` process; never raises for a failed run.

    Writes ``out_dir/task.json`` (key, system, parameters, argv, status) and the child's
    ``console.log``; the run itself writes trajectory.csv, run.json, summary.json and plots.
    """
    out_dir = Path(spec.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / SUMMARY_JSON).unlink(missing_ok=True)  # a stale summary must not pass for this run's
    argv = spec.argv()
    started = time.monotonic()
    error = None
    try:
        proc = subprocess.run(argv, cwd=REPO_ROOT, capture_output=True, text=True, timeout=spec.timeout_s)
        console, code = proc.stdout + proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as exc:
        console, code = f"{exc.stdout or ''}{exc.stderr or ''}", None
        error = f"killed after {spec.timeout_s:g} s"
    wall = time.monotonic() - started
    (out_dir / "console.log").write_text(console if isinstance(console, str) else str(console))
    summary = _read_summary(out_dir / SUMMARY_JSON)
    run = _read_json(out_dir / RUN_JSON)
    if error is None and code == 0 and isinstance(run, dict) and run.get("status") == "completed" \
            and summary is not None:
        status = "completed"
    else:
        error = error or f"exit {code}: {_failure_text(out_dir, console)}"
        status = f"failed: {error}"
    task = {"key": spec.key, "system": str(spec.system), "parameters": dict(spec.parameters),  # for resuming
            "stop_time_s": spec.stop_time_s, "argv": argv, "status": status, "wall_time_s": round(wall, 3)}
    (out_dir / TASK_JSON).write_text(json.dumps(task, indent=2) + "\n")
    return TaskResult(key=spec.key, system=spec.system, parameters=dict(spec.parameters), status=status,
                      summary=summary, wall_time_s=wall, error=error)


def failed_result(spec: TaskSpec, exc: BaseException) -> TaskResult:
    """The result of a task that never reported (a lost worker, a pickling error)."""
    return TaskResult(key=spec.key, system=spec.system, parameters=dict(spec.parameters),
                      status=f"failed: {type(exc).__name__}: {exc}", summary=None, wall_time_s=0.0,
                      error=f"{type(exc).__name__}: {exc}")
