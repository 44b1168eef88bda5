"""The tasks of a sweep: one co-simulation each, self-contained, in its own process on a worker.

One task per (system, parameter set). A :class:`TaskSpec` carries everything a run needs and
nothing of the client's disk: the system's TOML text, the files it names by content digest
(:mod:`~cosim.tools.sweep.task_files`), the parameter set and the stop time. A worker
(:func:`run_task`, pickled by reference to this module) lays the task out in a fresh folder of
its own, runs ONE ``python -m cosim run`` child there (FMUs share one interpreter per process and
a process that loaded pythonfmu FMUs may abort at exit, see :mod:`cosim.cli`) and sends back a
:class:`TaskOutput`: the run's status, ``run.json``, ``summary.json``, its console and, when
asked, the trajectory gzip-compressed. The client writes them into ``OUT/tasks/<key>``
(:func:`store_output`); ``key`` is a hash of the system text, the files' digests, the stop time
and the parameter set. A task whose folder already holds a completed run with its summary is not
run again (:func:`completed_result`); a failed task is rerun. A failed run is a result with its
error, never an exception.
"""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from cosim.core.errors import ConfigError
from cosim.core.records import RUN_JSON
from cosim.core.system import ParamValue
from cosim.paper.summary import SUMMARY_JSON, Summary, SummaryError
from cosim.tools.sweep.config import SweepConfig, override
from cosim.tools.sweep.task_files import file_digest, lay_out, system_files, worker_cache_dir

TASK_JSON = "task.json"
TRAJECTORY_GZ = "trajectory.csv.gz"


@dataclass(frozen=True, kw_only=True)
class TaskSpec:
    """One co-simulation, self-contained: ``system_text`` with ``parameters`` applied.

    ``system`` is the client's file, kept for naming rows only (a worker never opens it);
    ``files`` maps each file the system names (as written in its TOML) to its SHA-256.
    """

    key: str
    system: Path
    system_text: str
    files: Mapping[str, str]
    parameters: Mapping[str, ParamValue]
    stop_time_s: float | None
    timeout_s: float | None = None
    keep_trajectory: bool = True

    def argv(self, system_file: Path, out_dir: Path) -> list[str]:
        """The child's command for the task laid out at ``system_file``, writing into ``out_dir``."""
        argv = [sys.executable, "-m", "cosim", "run", str(system_file), "--out", str(out_dir),
                "--fmu-dir", str(system_file.parent), "--quiet"]
        if self.stop_time_s is not None:
            argv += ["--stop-time", repr(float(self.stop_time_s))]
        for k, v in self.parameters.items():
            argv += ["--set", override(k, v)]
        return argv


@dataclass(frozen=True, kw_only=True)
class TaskOutput:
    """What a worker sends back: the run's status and the files the client keeps (text, or gzip
    bytes for the trajectory); ``worker`` says where it ran (host, the cosim package it used)."""

    key: str
    status: str
    error: str | None
    wall_time_s: float
    run_json: str | None
    summary_json: str | None
    console: str
    trajectory_gz: bytes | None
    worker: Mapping[str, str] = field(default_factory=dict)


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
    worker: Mapping[str, str] = field(default_factory=dict)

    @property
    def completed(self) -> bool:
        return self.status == "completed"


def task_key(system_text: str, files: Mapping[str, str], parameters: Mapping[str, ParamValue],
             stop_time_s: float | None) -> str:
    """A 12-hex-digit hash of the system text, its files' digests, the stop time and the parameter set."""
    doc = {"system_text": system_text, "files": sorted(files.items()),
           "stop_time_s": None if stop_time_s is None else float(stop_time_s),
           "parameters": sorted((k, repr(v)) for k, v in parameters.items())}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:12]


class FileStore:
    """The client's side of the content store: digest -> the client's file, each hashed once."""

    def __init__(self) -> None:
        self.paths: dict[str, Path] = {}
        self._digests: dict[Path, str] = {}

    def add(self, path: Path) -> str:
        path = Path(path).resolve()
        if path not in self._digests:
            self._digests[path] = file_digest(path)
            self.paths[self._digests[path]] = path
        return self._digests[path]

    def read(self, digest: str) -> bytes:
        return self.paths[digest].read_bytes()


def make_tasks(cfg: SweepConfig, parameter_sets: Sequence[Mapping[str, ParamValue]], fmu_dir: Path,
               store: FileStore, *, keep_trajectory: bool = True) -> list[TaskSpec]:
    """One task per (system, parameter set) of the sweep ``cfg`` (:func:`tasks_for`)."""
    return tasks_for(cfg.systems, parameter_sets, fmu_dir, store, stop_time_s=cfg.stop_time_s,
                     timeout_s=cfg.timeout_s, keep_trajectory=keep_trajectory)


def tasks_for(systems: Sequence[Path], parameter_sets: Sequence[Mapping[str, ParamValue]], fmu_dir: Path,
              store: FileStore, *, stop_time_s: float | None = None, timeout_s: float | None = None,
              keep_trajectory: bool = True) -> list[TaskSpec]:
    """One task per (system, parameter set), parameter-set-major; duplicates (same key) once. The
    files the systems name are hashed into ``store``."""
    layouts = {}
    for system in systems:
        files = {name: store.add(path) for name, path in system_files(system, Path(fmu_dir)).items()}
        layouts[system] = (Path(system).read_text(), files)
    specs: dict[str, TaskSpec] = {}
    for params in parameter_sets:
        for system in systems:
            text, files = layouts[system]
            key = task_key(text, files, params, stop_time_s)
            specs.setdefault(key, TaskSpec(key=key, system=Path(system), system_text=text, files=files,
                                           parameters=dict(params), stop_time_s=stop_time_s,
                                           timeout_s=timeout_s, keep_trajectory=keep_trajectory))
    return list(specs.values())


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _parse_summary(text: str | None, source: str) -> Summary | None:
    if text is None:
        return None
    try:
        return Summary.from_json(text, source=source)
    except (SummaryError, ConfigError):
        return None


def _read_text(path: Path) -> str | None:
    try:
        return path.read_text()
    except OSError:
        return None


def _has_every_summary_key(text: str | None) -> bool:
    """Whether a summary.json names every field of today's Summary: one written before a field
    existed still loads (with None there), but judging it would take the missing number for a
    failed measurement, so its run is made again."""
    try:
        doc = json.loads(text) if text is not None else None
    except json.JSONDecodeError:
        return False
    return isinstance(doc, dict) and all(f.name in doc for f in dataclasses.fields(Summary))


def completed_result(spec: TaskSpec, task_dir: Path) -> TaskResult | None:
    """The result of an earlier completed run kept in ``task_dir`` (same key), else None (also
    for a summary.json written before one of today's summary fields existed)."""
    task = _read_json(task_dir / TASK_JSON)
    run = _read_json(task_dir / RUN_JSON)
    text = _read_text(task_dir / SUMMARY_JSON)
    summary = _parse_summary(text, str(task_dir / SUMMARY_JSON))
    if not (isinstance(task, dict) and task.get("key") == spec.key and isinstance(run, dict)
            and run.get("status") == "completed" and summary is not None and _has_every_summary_key(text)):
        return None
    return TaskResult(key=spec.key, system=spec.system, parameters=dict(spec.parameters), status="completed",
                      summary=summary, wall_time_s=float(task.get("wall_time_s", 0.0)), cached=True,
                      worker=task.get("worker") or {})


def _failure_text(run: Any, console: str) -> str:
    status = run.get("status", "") if isinstance(run, dict) else ""
    if isinstance(status, str) and status.startswith("failed"):
        # the FMU's own message (e.g. the parameter it rejected) is on the lines after the first
        lines = [ln.strip() for ln in status.removeprefix("failed:").splitlines() if ln.strip()]
        return " ".join(dict.fromkeys(lines))[:400]
    lines = [ln.strip() for ln in console.splitlines() if ln.strip()]
    flagged = [ln for ln in lines if "error" in ln.lower() or "failed" in ln.lower()]
    return (flagged or lines or ["no output"])[0][:300]


def _worker_info() -> dict[str, str]:
    import cosim

    return {"host": socket.gethostname(), "cosim": str(Path(cosim.__file__).parent)}


def _run_child(argv: list[str], cwd: Path, timeout_s: float | None) -> tuple[str, int | None, str | None]:
    """(console, exit code or None, error if killed) of one child run."""
    try:
        proc = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, timeout=timeout_s)
        return proc.stdout + proc.stderr, proc.returncode, None
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout or b""
        err = exc.stderr or b""
        text = (out.decode(errors="replace") if isinstance(out, bytes) else out) + \
               (err.decode(errors="replace") if isinstance(err, bytes) else err)
        return text, None, f"killed after {timeout_s:g} s"


def run_task(spec: TaskSpec, contents: Mapping[str, bytes | None]) -> TaskOutput:
    """Run one task on this machine; never raises for a failed run.

    ``contents``: digest -> the file's bytes (None: take it from this worker's cache). The task
    is laid out and run in a temporary folder of the worker's own, removed afterwards.
    """
    root = worker_cache_dir().parent / "sweep-tasks"
    root.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix=f"{spec.key}-", dir=root))
    started = time.monotonic()
    try:
        system_file = lay_out(folder / "system", spec.system_text, spec.files, contents)
        out_dir = folder / "run"
        console, code, error = _run_child(spec.argv(system_file, out_dir), folder, spec.timeout_s)
        wall = time.monotonic() - started
        run_text = _read_text(out_dir / RUN_JSON)
        summary_text = _read_text(out_dir / SUMMARY_JSON)
        run = json.loads(run_text) if run_text else None
        ok = (error is None and code == 0 and isinstance(run, dict) and run.get("status") == "completed"
              and _parse_summary(summary_text, "summary") is not None)
        if not ok:
            error = error or f"exit {code}: {_failure_text(run, console)}"
        trajectory = out_dir / "trajectory.csv"
        traj = gzip.compress(trajectory.read_bytes()) if spec.keep_trajectory and trajectory.is_file() else None
        return TaskOutput(key=spec.key, status="completed" if ok else f"failed: {error}", error=None if ok else error,
                          wall_time_s=wall, run_json=run_text, summary_json=summary_text, console=console,
                          trajectory_gz=traj, worker=_worker_info())
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def store_output(spec: TaskSpec, output: TaskOutput, task_dir: Path) -> TaskResult:
    """Write what a worker sent into ``task_dir`` (task.json, run.json, summary.json,
    console.log, trajectory.csv.gz) and return the task's result."""
    task_dir.mkdir(parents=True, exist_ok=True)
    for name, text in ((RUN_JSON, output.run_json), (SUMMARY_JSON, output.summary_json)):
        if text is None:
            (task_dir / name).unlink(missing_ok=True)  # a stale file must not pass for this run's
        else:
            (task_dir / name).write_text(text)
    (task_dir / "console.log").write_text(output.console)
    (task_dir / TRAJECTORY_GZ).unlink(missing_ok=True)
    if output.trajectory_gz is not None:
        (task_dir / TRAJECTORY_GZ).write_bytes(output.trajectory_gz)
    task = {"key": spec.key, "system": str(spec.system), "files": dict(spec.files),  # for resuming
            "parameters": dict(spec.parameters), "stop_time_s": spec.stop_time_s, "status": output.status,
            "wall_time_s": round(output.wall_time_s, 3), "worker": dict(output.worker)}
    (task_dir / TASK_JSON).write_text(json.dumps(task, indent=2) + "\n")
    return TaskResult(key=spec.key, system=spec.system, parameters=dict(spec.parameters), status=output.status,
                      summary=_parse_summary(output.summary_json, str(task_dir / SUMMARY_JSON)),
                      wall_time_s=output.wall_time_s, error=output.error, worker=dict(output.worker))


def failed_result(spec: TaskSpec, exc: BaseException) -> TaskResult:
    """The result of a task that never reported (a lost worker, a pickling error)."""
    return TaskResult(key=spec.key, system=spec.system, parameters=dict(spec.parameters),
                      status=f"failed: {type(exc).__name__}: {exc}", summary=None, wall_time_s=0.0,
                      error=f"{type(exc).__name__}: {exc}")
