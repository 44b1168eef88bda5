"""Parameter sweeps and weight tuning: many co-simulations as Dask tasks, one table of results.

A sweep file (TOML; every other key is an error naming the file and the key)::

    name = "small"                     # optional; default: the file's stem
    system = "../systems/test2.toml"   # the base system, relative to this file ...
    # systems = ["../systems/test1.toml", "../systems/test6.toml"]   # ... or several scenarios
    stop_time_s = 3.0                  # optional: replaces experiment.stop_time_s of every run
    timeout_s = 600.0                  # optional: a run taking longer is killed and reported failed

    [grid]                             # the Cartesian product of the lists ...
    "controller.w_t" = [10.0, 100.0]
    "plant.friction_scale" = [0.5, 1.5]

    [random]                           # ... or `count` seeded draws from ranges ...
    count = 8
    seed = 1
    "controller.w_t" = { low = 1.0, high = 1000.0, log = true }

    [tune]                             # ... or a seeded search for the best weights (see below)
    rounds = 3
    batch = 4
    seed = 0
    tau_excess_cap_mnm = 0.1           # measured torque above tau_max allowed, mN.m
    s_mean_min = 0.0                   # optional: the mean path speed a run must keep
    "controller.w_t" = { low = 1.0, high = 1000.0, log = true }

Exactly one of ``[grid]``, ``[random]`` and ``[tune]``. Parameters are ``COMPONENT.PARAMETER``
(quoted, or as TOML dotted keys) and are checked against each system's FMUs by
:func:`cosim.core.system.load_system` (unknown names, wrong types: every value of a grid, the bounds
of a range), before any task runs.

Tasks: one per (system, parameter set). Each runs ONE co-simulation as a
``python -m cosim run SYSTEM --out DIR --set ...`` child process (FMUs share one interpreter per
process and a process that loaded pythonfmu FMUs may abort at exit, see :mod:`cosim.cli`), so a
Dask worker only starts processes and reads their ``summary.json``. The runs go to Dask: a
``LocalCluster`` (processes, ``workers`` of them, 1 thread each) by default, or the cluster
behind ``scheduler`` (``tcp://HOST:PORT``; its workers need this package installed and the FMUs
and system files at the same paths). A task's folder is ``OUT/tasks/<key>``, ``key`` a hash of
the system file, the stop time and the parameter set. A task whose folder already holds a
completed run with its summary is not run again (resume by running the same command); a failed
task is rerun. A failed task is a row with its error: it never sinks the sweep.

Outputs in ``OUT``: ``results.csv`` (:data:`RESULT_COLUMNS` after the varied parameters, one row
per task) and ``results.png`` (the largest tracking error against each varied parameter).

Tuning (``[tune]``): round 0 runs the controller's defaults (the paper's weights) and ``batch``
log-uniform draws from the ranges; each later round draws ``batch`` candidates around the best
so far (Gaussian in log space, the spread halving every round). Every candidate runs on every
system. A candidate is feasible when all its runs completed with 0 hard-bound violations
(commanded θ, θ̇, θ̈), a measured torque excess of at most ``tau_excess_cap_mnm`` and a mean
path speed of at least ``s_mean_min`` (a controller that stands still tracks perfectly); the
best feasible candidate has the smallest largest error over axes and systems. Written to
``tuning.json`` and ``tuning.md``, beside the sweep's table.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import itertools
import json
import logging
import math
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from cosim.core.errors import ConfigError
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.core.system import ParamValue
from fmu_controller import controller_spec
from cosim.paper.summary import SUMMARY_JSON, Summary, SummaryError

log = logging.getLogger(__name__)

_TOP_KEYS = ("name", "system", "systems", "stop_time_s", "timeout_s", "grid", "random", "tune")
_RANDOM_KEYS = ("count", "seed")
_TUNE_KEYS = ("rounds", "batch", "seed", "tau_excess_cap_mnm", "s_mean_min")
_RANGE_KEYS = ("low", "high", "log")
#: Columns of results.csv after ``task``, ``system`` and the varied parameters.
RESULT_COLUMNS = ("status", "err_x_max_mm", "err_y_max_mm", "err_z_max_mm", "err_max_mm", "s_mean", "T_act_s",
                  "tau_abs_max_mNm", "viol_theta", "viol_theta_dot", "viol_theta_ddot", "tau_excess_max_mNm",
                  "steps", "wall_time_s", "cached", "error")
RESULTS_CSV = "results.csv"
RESULTS_PNG = "results.png"
TASK_JSON = "task.json"
_RUN_JSON = "run.json"  # cosim.core.master.RUN_JSON
#: The controller FMU's defaults of the paper's weights: its parameters' start values.
PAPER_WEIGHTS: Mapping[str, float] = {f"controller.{p.name}": p.start for p in controller_spec.PARAMETERS
                                      if p.name in ("w_p", "w_s", "w_t", "w_a")}


class SweepConfigError(ConfigError):
    """A sweep file is invalid; the message names the file, the key, the value and what was expected."""


# --- configuration -------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class ParamRange:
    """A range to draw a parameter from: uniform in [low, high], or log-uniform when ``log``."""

    low: float
    high: float
    log: bool = False

    def __post_init__(self) -> None:
        for name in ("low", "high"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SweepConfigError(f"{name}: expected a finite number, got {v!r}")
        if not self.low < self.high:
            raise SweepConfigError(f"low, high: expected low < high, got {self.low!r}, {self.high!r}")
        if not isinstance(self.log, bool):
            raise SweepConfigError(f"log: expected true or false, got {self.log!r}")
        if self.log and self.low <= 0:
            raise SweepConfigError(f"low: expected > 0 for a log range, got {self.low!r}")

    def draw(self, rng: np.random.Generator) -> float:
        return self.from_unit(float(rng.uniform(0.0, 1.0)))

    def to_unit(self, value: float) -> float:
        """``value`` as a position in [0, 1] of the (log) range."""
        if self.log:
            return (math.log(value) - math.log(self.low)) / (math.log(self.high) - math.log(self.low))
        return (value - self.low) / (self.high - self.low)

    def from_unit(self, u: float) -> float:
        u = min(max(u, 0.0), 1.0)
        if self.log:
            value = math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
        else:
            value = self.low + u * (self.high - self.low)
        return float(min(max(value, self.low), self.high))  # exp(log(x)) may round past a bound


def _positive_int(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise SweepConfigError(f"{where}: expected a positive integer, got {value!r}")
    return value


def _seed(value: Any, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise SweepConfigError(f"{where}: expected a non-negative integer seed, got {value!r}")
    return value


@dataclass(frozen=True, kw_only=True)
class RandomSpec:
    """``count`` parameter sets drawn from ``ranges`` with ``numpy.random.default_rng(seed)``."""

    count: int
    seed: int
    ranges: Mapping[str, ParamRange]

    def __post_init__(self) -> None:
        _positive_int(self.count, "random.count")
        _seed(self.seed, "random.seed")
        if not self.ranges:
            raise SweepConfigError("random: expected at least one 'COMPONENT.PARAMETER' = { low, high } range")

    def parameter_sets(self) -> list[dict[str, ParamValue]]:
        rng = np.random.default_rng(self.seed)
        return [{k: r.draw(rng) for k, r in self.ranges.items()} for _ in range(self.count)]


@dataclass(frozen=True, kw_only=True)
class TuneSpec:
    """The ``[tune]`` table (see the module docstring)."""

    rounds: int
    batch: int
    seed: int
    ranges: Mapping[str, ParamRange]
    tau_excess_cap_mnm: float
    s_mean_min: float = 0.0

    def __post_init__(self) -> None:
        _positive_int(self.rounds, "tune.rounds")
        _positive_int(self.batch, "tune.batch")
        _seed(self.seed, "tune.seed")
        if not self.ranges:
            raise SweepConfigError("tune: expected at least one 'COMPONENT.PARAMETER' = { low, high } range")
        for name in ("tau_excess_cap_mnm", "s_mean_min"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise SweepConfigError(f"tune.{name}: expected a finite number >= 0, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class SweepConfig:
    """A loaded, checked sweep file: the systems and exactly one of grid, random, tune."""

    path: Path
    name: str
    systems: tuple[Path, ...]
    stop_time_s: float | None = None
    timeout_s: float | None = None
    grid: Mapping[str, tuple[ParamValue, ...]] = field(default_factory=dict)
    random: RandomSpec | None = None
    tune: TuneSpec | None = None

    def __post_init__(self) -> None:
        given = [k for k, v in (("grid", self.grid), ("random", self.random), ("tune", self.tune)) if v]
        if len(given) != 1:
            raise SweepConfigError(f"{self.path}: expected exactly one of [grid], [random], [tune], got "
                                   f"{given or 'none'}")
        if not self.systems:
            raise SweepConfigError(f"{self.path}: expected 'system' or 'systems'")
        for name in ("stop_time_s", "timeout_s"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)
                                  or v <= 0):
                raise SweepConfigError(f"{self.path}: {name}: expected a positive number of seconds, got {v!r}")

    @property
    def varied(self) -> tuple[str, ...]:
        """The varied parameter names, in file order."""
        if self.grid:
            return tuple(self.grid)
        spec = self.random or self.tune
        assert spec is not None  # __post_init__: exactly one is given
        return tuple(spec.ranges)

    def parameter_sets(self) -> list[dict[str, ParamValue]]:
        """The grid's product or the random draws (for ``[tune]``, round 0's draws come from
        :func:`propose`)."""
        if self.grid:
            keys = list(self.grid)
            return [dict(zip(keys, combo)) for combo in itertools.product(*self.grid.values())]
        if self.random is not None:
            return self.random.parameter_sets()
        raise SweepConfigError(f"{self.path}: a [tune] sweep proposes its parameter sets round by round")


def _flatten(table: Mapping[str, Any], reserved: Sequence[str], is_leaf: Callable[[Any], bool]) -> dict[str, Any]:
    """``{"controller.w_t": v}`` or the dotted-key form ``{"controller": {"w_t": v}}`` -> flat keys."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if key in reserved:
            continue
        if "." not in key and isinstance(value, dict) and not is_leaf(value):
            for sub, v in value.items():
                out[f"{key}.{sub}"] = v
        else:
            out[key] = value
    return out


def _parse_range(value: Any, where: str) -> ParamRange:
    if not isinstance(value, dict):
        raise SweepConfigError(f"{where}: expected {{ low = ..., high = ..., log = true|false }}, got {value!r}")
    unknown = [k for k in value if k not in _RANGE_KEYS]
    if unknown:
        raise SweepConfigError(f"{where}: unknown key {unknown[0]!r} (expected {list(_RANGE_KEYS)})")
    missing = [k for k in ("low", "high") if k not in value]
    if missing:
        raise SweepConfigError(f"{where}: missing {missing}")
    try:
        return ParamRange(low=value["low"], high=value["high"], log=value.get("log", False))
    except SweepConfigError as exc:
        raise SweepConfigError(f"{where}: {exc}") from None


def _override(name: str, value: ParamValue) -> str:
    """``"COMPONENT.PARAMETER=VALUE"`` with VALUE a TOML scalar (for load_system and ``--set``)."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, float):
        text = repr(value) if math.isfinite(value) else ("nan" if math.isnan(value) else
                                                         ("inf" if value > 0 else "-inf"))
    elif isinstance(value, int):
        text = str(value)
    else:
        text = json.dumps(value)
    return f"{name}={text}"


def _check_parameters(cfg: SweepConfig, fmu_dir: Path) -> None:
    """Every varied value (grid) or range bound against every system's FMUs, via load_system."""
    from cosim.core.system import load_system

    if cfg.grid:
        probes = [{k: v[0] for k, v in cfg.grid.items()}]
        for k, values in cfg.grid.items():
            probes += [{k: v} for v in values[1:]]
    else:
        spec = cfg.random or cfg.tune
        assert spec is not None
        probes = [{k: r.low for k, r in spec.ranges.items()}, {k: r.high for k, r in spec.ranges.items()}]
    for system in cfg.systems:
        for probe in probes:
            try:
                load_system(system, overrides=[_override(k, v) for k, v in probe.items()],
                            stop_time_s=cfg.stop_time_s, fmu_dir=fmu_dir)
            except ConfigError as exc:
                raise SweepConfigError(f"{cfg.path}: the parameters do not fit {system}: {exc}") from exc


def load_sweep(path: Path | str, *, fmu_dir: Path = DEFAULT_FMU_DIR) -> SweepConfig:
    """Load a sweep file and check its parameters against the base systems' FMUs.

    Raises:
        SweepConfigError: an unknown key, a missing or bad value, a parameter the base system does
            not have (the message names the file and the key).
    """
    path = Path(path).resolve()
    if not path.is_file():
        raise SweepConfigError(f"sweep file {path} does not exist")
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SweepConfigError(f"{path}: not valid TOML: {exc}") from exc
    for key in doc:
        if key not in _TOP_KEYS:
            raise SweepConfigError(f"{path}: unknown key {key!r} (expected one of {list(_TOP_KEYS)})")
    if ("system" in doc) == ("systems" in doc):
        raise SweepConfigError(f"{path}: expected exactly one of 'system' (a path) or 'systems' (a list)")
    raw = [doc["system"]] if "system" in doc else doc["systems"]
    if not isinstance(raw, list) or not raw or not all(isinstance(s, str) for s in raw):
        raise SweepConfigError(f"{path}: {'system' if 'system' in doc else 'systems'}: expected a path or a "
                               f"list of paths (relative to the sweep file), got {raw!r}")
    systems = tuple((path.parent / s).resolve() for s in raw)
    for s in systems:
        if not s.is_file():
            raise SweepConfigError(f"{path}: system {s} does not exist")
    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not name or "/" in name:
        raise SweepConfigError(f"{path}: name: expected a non-empty name without '/', got {name!r}")

    grid: dict[str, tuple[ParamValue, ...]] = {}
    random = tune = None
    if "grid" in doc:
        table = doc["grid"]
        if not isinstance(table, dict):
            raise SweepConfigError(f"{path}: grid: expected a table, got {table!r}")
        for key, values in _flatten(table, (), lambda v: False).items():
            where = f"{path}: grid.{key}"
            if "." not in key:
                raise SweepConfigError(f"{path}: unknown key 'grid.{key}' (expected 'COMPONENT.PARAMETER')")
            if not isinstance(values, list) or not values:
                raise SweepConfigError(f"{where}: expected a non-empty list of values, got {values!r}")
            if not all(isinstance(v, (bool, int, float, str)) for v in values):
                raise SweepConfigError(f"{where}: expected scalar values, got {values!r}")
            grid[key] = tuple(values)
    for kind, reserved in (("random", _RANDOM_KEYS), ("tune", _TUNE_KEYS)):
        if kind not in doc:
            continue
        table = doc[kind]
        if not isinstance(table, dict):
            raise SweepConfigError(f"{path}: {kind}: expected a table, got {table!r}")
        ranges = {}
        for key, value in _flatten(table, reserved, lambda v: "low" in v or "high" in v).items():
            if "." not in key:
                raise SweepConfigError(f"{path}: unknown key '{kind}.{key}' (expected one of {list(reserved)} "
                                       f"or 'COMPONENT.PARAMETER' = {{ low, high }})")
            ranges[key] = _parse_range(value, f"{path}: {kind}.{key}")
        try:
            if kind == "random":
                for k in ("count", "seed"):
                    if k not in table:
                        raise SweepConfigError(f"random.{k}: required")
                random = RandomSpec(count=table["count"], seed=table["seed"], ranges=ranges)
            else:
                for k in ("rounds", "batch", "seed", "tau_excess_cap_mnm"):
                    if k not in table:
                        raise SweepConfigError(f"tune.{k}: required")
                tune = TuneSpec(rounds=table["rounds"], batch=table["batch"], seed=table["seed"], ranges=ranges,
                                tau_excess_cap_mnm=table["tau_excess_cap_mnm"],
                                s_mean_min=table.get("s_mean_min", 0.0))
        except SweepConfigError as exc:
            raise SweepConfigError(f"{path}: {exc}") from None
    cfg = SweepConfig(path=path, name=name, systems=systems, stop_time_s=doc.get("stop_time_s"),
                      timeout_s=doc.get("timeout_s"), grid=grid, random=random, tune=tune)
    _check_parameters(cfg, Path(fmu_dir))
    return cfg


# --- tasks ---------------------------------------------------------------------------------------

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
            argv += ["--set", _override(k, v)]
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
    run = _read_json(spec.out_dir / _RUN_JSON)
    summary = _read_summary(spec.out_dir / SUMMARY_JSON)
    if not (isinstance(task, dict) and task.get("key") == spec.key and isinstance(run, dict)
            and run.get("status") == "completed" and summary is not None):
        return None
    return TaskResult(key=spec.key, system=spec.system, parameters=dict(spec.parameters), status="completed",
                      summary=summary, wall_time_s=float(task.get("wall_time_s", 0.0)), cached=True)


def _failure_text(out_dir: Path, console: str) -> str:
    run = _read_json(out_dir / _RUN_JSON)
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
    run = _read_json(out_dir / _RUN_JSON)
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


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, *, workers: int = 2) -> Iterator[Any]:
    """A ``distributed.Client``: to ``scheduler`` if given, else to a fresh LocalCluster of
    ``workers`` processes with 1 thread each (closed on exit)."""
    from distributed import Client, LocalCluster

    if not log.isEnabledFor(logging.INFO):
        # distributed installs its own INFO handler on import; keep a quiet run quiet
        logging.getLogger("distributed").setLevel(logging.WARNING)
    if scheduler is not None:
        with Client(scheduler) as client:
            yield client
        return
    _positive_int(workers, "workers")
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.WARNING) as cluster, \
            Client(cluster) as client:
        yield client


def run_tasks(specs: Sequence[TaskSpec], client: Any, *, progress: bool = False,
              on_done: Callable[[TaskResult], None] | None = None) -> list[TaskResult]:
    """Run the tasks not already completed on ``client``; the results in ``specs`` order.

    A task whose Dask future itself fails (a worker lost) is a failed result, like a failed run.
    """
    from distributed import as_completed
    from tqdm import tqdm

    results: dict[str, TaskResult] = {}
    todo = []
    for spec in specs:
        done = completed_result(spec)
        if done is not None:
            results[spec.key] = done
            if on_done is not None:
                on_done(done)
        else:
            todo.append(spec)
    bar = tqdm(total=len(specs), initial=len(results), unit="run", file=sys.stderr,
               disable=not (progress and sys.stderr.isatty()), desc="sweep")
    futures = {client.submit(run_task, spec, key=f"cosim-run-{spec.key}-{time.monotonic_ns()}", pure=False): spec
               for spec in todo}
    try:
        for future in as_completed(list(futures)):
            spec = futures[future]
            try:
                result = future.result()
            except Exception as exc:  # the task never reported: a lost worker, a pickling error
                result = TaskResult(key=spec.key, system=spec.system, parameters=dict(spec.parameters),
                                    status=f"failed: {type(exc).__name__}: {exc}", summary=None, wall_time_s=0.0,
                                    error=f"{type(exc).__name__}: {exc}")
            results[spec.key] = result
            bar.update(1)
            if on_done is not None:
                on_done(result)
    finally:
        bar.close()
    return [results[s.key] for s in specs]


# --- the table -----------------------------------------------------------------------------------

def result_row(result: TaskResult, varied: Sequence[str]) -> dict[str, Any]:
    """One results.csv row: task, system, the varied parameters, then :data:`RESULT_COLUMNS`."""
    s = result.summary if result.completed else None
    errs = list(s.err_max_mm or (None, None, None)) if s is not None else [None, None, None]
    v = s.violations if s is not None else None
    row: dict[str, Any] = {"task": result.key, "system": result.system.stem}
    row.update({k: result.parameters.get(k) for k in varied})
    row.update({
        "status": "completed" if result.completed else result.status,
        "err_x_max_mm": errs[0], "err_y_max_mm": errs[1], "err_z_max_mm": errs[2],
        "err_max_mm": max(errs) if all(e is not None for e in errs) else None,
        "s_mean": s and s.s_mean, "T_act_s": s and s.T_act_s, "tau_abs_max_mNm": s and s.tau_abs_max_mNm,
        "viol_theta": v and v.theta, "viol_theta_dot": v and v.theta_dot, "viol_theta_ddot": v and v.theta_ddot,
        "tau_excess_max_mNm": v and v.tau_excess_max_mNm, "steps": s and s.steps,
        "wall_time_s": round(result.wall_time_s, 3), "cached": result.cached, "error": result.error,
    })
    return row


def write_results_csv(rows: Sequence[Mapping[str, Any]], varied: Sequence[str], path: Path) -> Path:
    header = ["task", "system", *varied, *RESULT_COLUMNS]
    with Path(path).open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow(["" if r.get(c) is None else (repr(r[c]) if isinstance(r[c], float) else r[c])
                        for c in header])
    return Path(path)


def plot_results(rows: Sequence[Mapping[str, Any]], varied: Sequence[str], path: Path, *, title: str = "") -> Path:
    """One panel per varied parameter: the largest tracking error (mm) of each run against it,
    one marker colour per system; failed runs as red crosses on the axis."""
    from matplotlib.figure import Figure

    n = max(len(varied), 1)
    fig = Figure(figsize=(4.5 * n, 3.8), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, n, squeeze=False)[0])
    systems = sorted({r["system"] for r in rows})
    for ax, name in zip(axes, varied):
        numeric = [r for r in rows if isinstance(r.get(name), (int, float)) and not isinstance(r.get(name), bool)]
        for system in systems:
            pts = [(r[name], r["err_max_mm"]) for r in numeric
                   if r["system"] == system and r["err_max_mm"] is not None]
            if pts:
                ax.plot(*zip(*pts), "o", label=system)
        failed = [r[name] for r in numeric if r["err_max_mm"] is None]
        if failed:
            ax.plot(failed, [0.0] * len(failed), "x", color="red", label="failed")
        values = [float(r[name]) for r in numeric]
        if values and min(values) > 0 and max(values) / min(values) > 20:
            ax.set_xscale("log")
        ax.set_xlabel(name)
        ax.set_ylabel("max |tracking error| (mm)")
        ax.legend(fontsize=7)
    fig.suptitle(title or "sweep: largest tracking error per run")
    fig.savefig(path, dpi=90)
    return Path(path)


@dataclass(frozen=True, kw_only=True)
class SweepResult:
    """What :func:`run_sweep` wrote and found."""

    results: tuple[TaskResult, ...]
    rows: tuple[dict[str, Any], ...]
    csv_path: Path
    png_path: Path
    tuning: "TuningResult | None" = None

    @property
    def n_failed(self) -> int:
        return sum(not r.completed for r in self.results)


def write_table(cfg: SweepConfig, results: Sequence[TaskResult], out_dir: Path) -> tuple[list[dict], Path, Path]:
    rows = [result_row(r, cfg.varied) for r in results]
    csv_path = write_results_csv(rows, cfg.varied, Path(out_dir) / RESULTS_CSV)
    png_path = plot_results(rows, cfg.varied, Path(out_dir) / RESULTS_PNG, title=f"sweep {cfg.name}")
    return rows, csv_path, png_path


def run_sweep(cfg: SweepConfig, out_dir: Path, *, client: Any = None, scheduler: str | None = None,
              workers: int = 2, fmu_dir: Path = DEFAULT_FMU_DIR, progress: bool = False,
              on_done: Callable[[TaskResult], None] | None = None) -> SweepResult:
    """Run the sweep (grid, random or tune) on Dask and write results.csv/.png (and tuning.*).

    Args:
        client: an existing ``distributed.Client``; else one is made by :func:`dask_client`
            (``scheduler`` or a LocalCluster of ``workers`` processes) and closed at the end.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        if client is None:
            client = stack.enter_context(dask_client(scheduler, workers=workers))
        if cfg.tune is not None:
            results, tuning = _tune(cfg, out_dir, client, fmu_dir, progress, on_done)
        else:
            specs = make_tasks(cfg, cfg.parameter_sets(), out_dir, fmu_dir)
            results, tuning = run_tasks(specs, client, progress=progress, on_done=on_done), None
    rows, csv_path, png_path = write_table(cfg, results, out_dir)
    return SweepResult(results=tuple(results), rows=tuple(rows), csv_path=csv_path, png_path=png_path, tuning=tuning)


# --- tuning --------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class Candidate:
    """One tuned parameter set and how it did on every system.

    Attributes:
        objective_mm: the largest tracking error over axes and systems (None if a run failed).
        feasible: every run completed within the constraints (see the module docstring).
        reason: why not, when not.
        per_system: {system stem: results.csv row} of its runs.
    """

    index: int
    round: int
    parameters: Mapping[str, float]
    objective_mm: float | None
    feasible: bool
    reason: str
    per_system: Mapping[str, Mapping[str, Any]]


@dataclass(frozen=True, kw_only=True)
class TuningResult:
    paper: Candidate
    best: Candidate | None
    candidates: tuple[Candidate, ...]
    json_path: Path
    md_path: Path


def score(index: int, round_: int, params: Mapping[str, float], results: Sequence[TaskResult],
          spec: TuneSpec, varied: Sequence[str]) -> Candidate:
    """A :class:`Candidate` from its runs (one per system): objective and feasibility."""
    rows = {r.system.stem: result_row(r, varied) for r in results}
    reasons = []
    errs = []
    for system, row in rows.items():
        if row["status"] != "completed":
            reasons.append(f"{system}: {row['status']}")
            continue
        errs.append(row["err_max_mm"])
        hard = [row[k] for k in ("viol_theta", "viol_theta_dot", "viol_theta_ddot")]
        if any(v is None or v > 0 for v in hard):
            reasons.append(f"{system}: hard-bound violations {hard}")
        excess = row["tau_excess_max_mNm"]
        if excess is None or excess > spec.tau_excess_cap_mnm:
            reasons.append(f"{system}: torque excess {excess} mN.m > cap {spec.tau_excess_cap_mnm}")
        s_mean = row["s_mean"]
        if s_mean is None or s_mean < spec.s_mean_min:
            reasons.append(f"{system}: s_mean {s_mean} < {spec.s_mean_min}")
    ok = len(errs) == len(rows) and all(e is not None for e in errs)
    objective = max(errs) if ok and errs else None
    return Candidate(index=index, round=round_, parameters=dict(params), objective_mm=objective,
                     feasible=not reasons and objective is not None, reason="; ".join(reasons), per_system=rows)


def _rank(c: Candidate) -> tuple:
    return (not c.feasible, c.objective_mm is None, c.objective_mm if c.objective_mm is not None else 0.0, c.index)


def propose(spec: TuneSpec, round_: int, center: Mapping[str, float] | None) -> list[dict[str, float]]:
    """Round ``round_``'s ``batch`` candidates: log-uniform draws in round 0 (or without a
    center), else Gaussian around ``center`` in the ranges' unit (log) coordinates with a spread
    of 0.25 / 2**(round - 1), clipped to the ranges. Seeded by (seed, round)."""
    rng = np.random.default_rng([spec.seed, round_])
    if round_ == 0 or center is None:
        return [{k: r.draw(rng) for k, r in spec.ranges.items()} for _ in range(spec.batch)]
    sigma = 0.25 / 2 ** (round_ - 1)
    out = []
    for _ in range(spec.batch):
        out.append({k: r.from_unit(r.to_unit(min(max(center[k], r.low), r.high)) + rng.normal(0.0, sigma))
                    for k, r in spec.ranges.items()})
    return out


def _tune(cfg: SweepConfig, out_dir: Path, client: Any, fmu_dir: Path, progress: bool,
          on_done: Callable[[TaskResult], None] | None) -> tuple[list[TaskResult], TuningResult]:
    spec = cfg.tune
    assert spec is not None
    paper = {k: PAPER_WEIGHTS.get(k, spec.ranges[k].from_unit(0.5)) for k in spec.ranges}
    candidates: list[Candidate] = []
    all_results: list[TaskResult] = []
    best: Candidate | None = None
    for round_ in range(spec.rounds):
        center = best.parameters if best is not None and best.objective_mm is not None else None
        batch = ([paper] if round_ == 0 else []) + propose(spec, round_, center)
        specs = make_tasks(cfg, batch, out_dir, fmu_dir)
        results = {r.key: r for r in run_tasks(specs, client, progress=progress, on_done=on_done)}
        all_results += [results[s.key] for s in specs]
        for params in batch:
            runs = [results[task_key(system, params, cfg.stop_time_s)] for system in cfg.systems]
            candidates.append(score(len(candidates), round_, params, runs, spec, cfg.varied))
        best = min(candidates, key=_rank)
        log.info("tuning round %d: best %s (%s mm)", round_, best.parameters, best.objective_mm)
    paper_candidate = candidates[0]
    winner = best if best is not None and best.feasible else None
    json_path, md_path = write_tuning(cfg, paper_candidate, winner, candidates, out_dir)
    return all_results, TuningResult(paper=paper_candidate, best=winner, candidates=tuple(candidates),
                                     json_path=json_path, md_path=md_path)


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def write_tuning(cfg: SweepConfig, paper: Candidate, best: Candidate | None, candidates: Sequence[Candidate],
                 out_dir: Path) -> tuple[Path, Path]:
    """tuning.json (everything) and tuning.md (the best weights against the paper's)."""
    spec = cfg.tune
    assert spec is not None
    doc = {"sweep": str(cfg.path), "systems": [str(s) for s in cfg.systems], "stop_time_s": cfg.stop_time_s,
           "objective": "min over candidates of the largest |tracking error| over x/y/z and systems (mm)",
           "constraints": {"hard_bound_violations": 0, "tau_excess_cap_mnm": spec.tau_excess_cap_mnm,
                           "s_mean_min": spec.s_mean_min},
           "search": {"rounds": spec.rounds, "batch": spec.batch, "seed": spec.seed,
                      "ranges": {k: asdict(r) for k, r in spec.ranges.items()}},
           "paper": asdict(paper), "best": asdict(best) if best is not None else None,
           "candidates": [asdict(c) for c in candidates]}
    json_path = Path(out_dir) / "tuning.json"
    json_path.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    lines = [f"# Weight tuning: {cfg.name}", "",
             f"Systems: {', '.join(s.stem for s in cfg.systems)}; stop time {_fmt(cfg.stop_time_s)} s; "
             f"{len(candidates)} candidates in {spec.rounds} rounds of {spec.batch} (seed {spec.seed}), plus the "
             f"paper's weights. Objective: the largest |tracking error| over x/y/z and systems. Feasible: 0 "
             f"hard-bound violations, measured torque excess <= {spec.tau_excess_cap_mnm:g} mN·m, "
             f"s̄ >= {spec.s_mean_min:g} on every system.", "",
             "| weight | paper | best |", "|---|---|---|"]
    for k in cfg.varied:
        lines.append(f"| {k} | {_fmt(paper.parameters.get(k))} | "
                     f"{_fmt(best.parameters.get(k)) if best is not None else '–'} |")
    lines += ["", "| candidate | system | max err (mm) | s̄ | τ excess (mN·m) | hard violations |",
              "|---|---|---|---|---|---|"]
    for label, cand in (("paper", paper), ("best", best)):
        if cand is None:
            lines.append(f"| {label} | – | no feasible candidate | | | |")
            continue
        for system, row in cand.per_system.items():
            viol = "/".join(_fmt(row.get(k)) for k in ("viol_theta", "viol_theta_dot", "viol_theta_ddot"))
            lines.append(f"| {label} (#{cand.index}) | {system} | {_fmt(row.get('err_max_mm'))} | "
                         f"{_fmt(row.get('s_mean'))} | {_fmt(row.get('tau_excess_max_mNm'))} | {viol} |")
    if not paper.feasible:
        lines += ["", f"The paper's weights are not feasible here: {paper.reason}."]
    md_path = Path(out_dir) / "tuning.md"
    md_path.write_text("\n".join(lines) + "\n")
    return json_path, md_path
