"""Data collection: play the excitation protocol on the plant FMU through the master, keep a data set.

:func:`collect` builds the protocol's schedule (:mod:`cosim.paper.excitation`), wires it to the plant
slot (every ``theta_cmd_<m>`` / ``theta_dot_cmd_<m>`` output to the same-named plant input), runs
the fmpy master over the whole record and keeps the seeded random subset of rows the protocol
asks for (17442 by default): measured theta, theta_dot and the six torques at t_k, with the
command sent at t_k. The result is the ``.npz`` data set :func:`fmu_controller.torque_training.train`
reads, with its provenance (plant FMU and parameters, seed, protocol, code version) as JSON
metadata.

The master always writes its full ``run.csv``; for the ~446 000-step protocol that is a few
hundred MB, so by default it goes to a temporary directory that is removed afterwards.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import logging
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from cosim.core.errors import ConfigError
from cosim.paper.excitation import CMD_COLUMNS, CMD_DOT_COLUMNS, Excitation, ExcitationConfig, build_excitation
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.core.bundles import read_bundle_manifest
from plant_models import params as P

log = logging.getLogger(__name__)

DEFAULT_PLANT_FMU = DEFAULT_FMU_DIR / "MicroIgesPlant.fmu"
DEFAULT_DATA_PATH = REPO_ROOT / "data" / "excitation.npz"

THETA_COLUMNS = tuple(f"theta_{m}" for m in P.MOTOR_NAMES)
THETA_DOT_COLUMNS = tuple(f"theta_dot_{m}" for m in P.MOTOR_NAMES)
TAU_COLUMNS = tuple(f"tau_{m}" for m in P.TORQUE_NAMES)


@dataclass(frozen=True, kw_only=True)
class CollectResult:
    """Where the data set went, how many rows it holds of how many simulated, and the wall time."""

    data_path: Path
    n_samples: int
    n_steps: int
    wall_time_s: float


class _Recorder:
    """Master observer that keeps the rows whose step index is in ``keep`` (a sorted index array)."""

    def __init__(self, keep: np.ndarray, n_rows: int) -> None:
        self._mask = np.zeros(n_rows, dtype=bool)
        self._mask[keep] = True
        self._slots: list[int] = []
        self.rows: list[list[float]] = []
        self.steps: list[int] = []

    def on_start(self, run: Any) -> None:
        where = {(c.component, c.variable): i for i, c in enumerate(run.columns)}
        wanted = ([("plant", n) for n in THETA_COLUMNS + THETA_DOT_COLUMNS + TAU_COLUMNS]
                  + [("command", n) for n in CMD_COLUMNS + CMD_DOT_COLUMNS])
        missing = [f"{c}.{v}" for c, v in wanted if (c, v) not in where]
        if missing:
            raise ConfigError(f"collect: the system lacks outputs {missing}")
        self._slots = [where[w] for w in wanted]

    def on_step(self, step: int, t_s: float, values: Sequence[Any]) -> None:
        if step < self._mask.shape[0] and self._mask[step]:
            self.rows.append([float(values[s]) for s in self._slots])
            self.steps.append(step)

    def on_end(self, result: Any) -> None:
        pass


def _code_version() -> dict[str, Any]:
    """Package version, git commit (if any) and whether the tree had uncommitted changes."""
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, Any] = {}
    try:
        out["package"] = version("tendon-mpc-cosim")
    except PackageNotFoundError:
        out["package"] = None
    for key, cmd in (("git_commit", ["git", "rev-parse", "HEAD"]),
                     ("git_dirty", ["git", "status", "--porcelain", "--untracked-files=no"])):
        try:
            res = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=10, check=False)
        except (OSError, subprocess.SubprocessError):
            out[key] = None
            continue
        if res.returncode != 0:
            out[key] = None
        elif key == "git_commit":
            out[key] = res.stdout.strip()
        else:
            out[key] = bool(res.stdout.strip())
    return out


def _plant_parameters(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """The plant's full parameter set with the FMU overrides applied (for the metadata)."""
    from plant_models.plant_params import PlantParams

    known = {f.name for f in dataclasses.fields(PlantParams)}
    return dataclasses.asdict(PlantParams(**{k: v for k, v in overrides.items() if k in known}))


def system_document(excitation: Excitation, plant_fmu: Path, parameters: Mapping[str, Any]) -> dict[str, Any]:
    """The master's system document: the schedule (inline, linear) driving the plant FMU."""
    values = {c: excitation.theta_cmd[:, i].tolist() for i, c in enumerate(CMD_COLUMNS)}
    values.update({c: excitation.theta_dot_cmd[:, i].tolist() for i, c in enumerate(CMD_DOT_COLUMNS)})
    units = {c: "rad" for c in CMD_COLUMNS} | {c: "rad/s" for c in CMD_DOT_COLUMNS}
    n_steps = excitation.time_s.shape[0] - 1
    return {
        "experiment": {"stop_time_s": n_steps * excitation.config.step_s, "order": ["command", "plant"]},
        "components": {
            "command": {"time_s": excitation.time_s.tolist(), "values": values, "units": units,
                        "interpolation": "linear"},
            "plant": {"fmu": str(plant_fmu), "parameters": dict(parameters)},
        },
        "connections": [["command.*", "plant.*"]],
    }


def collect(out_path: str | Path = DEFAULT_DATA_PATH, *, plant_fmu: str | Path = DEFAULT_PLANT_FMU,
            config: ExcitationConfig = ExcitationConfig(), seed: int = 0,
            plant_parameters: Mapping[str, Any] | None = None, work_dir: str | Path | None = None,
            schedule_csv: str | Path | None = None, plot_path: str | Path | None = None,
            progress: bool = False) -> CollectResult:
    """Run the excitation protocol on the plant FMU and save the data set to ``out_path`` (.npz).

    seed: picks the kept rows and, unless ``plant_parameters`` sets it, the plant's
    ``noise_seed``. work_dir: where the master writes run.csv/run.json (default: a temporary
    directory, removed). schedule_csv / plot_path: also write the schedule CSV / the Fig. 3-style
    plot there. Keys written: theta (N, 5) rad, theta_dot (N, 5) rad/s, tau_mnm (N, 6) mN·m,
    theta_cmd (N, 5), theta_dot_cmd (N, 5), time_s (N,), step (N,), point (N,), combination (N,),
    metadata_json.

    Raises ConfigError if the plant FMU is missing or lacks a contract variable, and
    :class:`~cosim.core.errors.RunFailed` if the run stops early.
    """
    plant_fmu = Path(plant_fmu).resolve()
    if not plant_fmu.is_file():
        raise ConfigError(f"plant_fmu: expected an FMU file, {plant_fmu} does not exist "
                          "(build it with 'python -m cosim build')")
    out_path = Path(out_path)
    params = dict(plant_parameters or {})
    params.setdefault("noise_seed", int(seed))
    excitation = build_excitation(config)
    _write_schedule_views(excitation, schedule_csv, plot_path)
    recorder, result = _record(excitation, plant_fmu, params, seed=seed, work_dir=work_dir, progress=progress)
    n_cols = 3 * P.N_MOTORS + P.N_TORQUES + P.N_MOTORS
    rows = np.asarray(recorder.rows, dtype=float).reshape(-1, n_cols)
    steps = np.asarray(recorder.steps, dtype=int)
    metadata = _metadata(config, plant_fmu, params, seed=seed, n_steps=int(result.steps))
    _save_dataset(out_path, rows, steps, excitation, metadata, step_s=config.step_s)
    log.info("collected %d of %d rows in %.1f s into %s", rows.shape[0], result.steps + 1,
             result.wall_time_s, out_path)
    return CollectResult(data_path=out_path, n_samples=int(rows.shape[0]), n_steps=int(result.steps),
                         wall_time_s=float(result.wall_time_s))


def _write_schedule_views(excitation: Excitation, schedule_csv: str | Path | None,
                          plot_path: str | Path | None) -> None:
    """The schedule CSV and the Fig. 3-style plot, each only if asked for."""
    if schedule_csv is not None:
        from cosim.paper.excitation import write_schedule_csv

        write_schedule_csv(excitation, schedule_csv)
    if plot_path is not None:
        from cosim.paper.excitation import plot_excitation

        plot_excitation(excitation, plot_path)


def _record(excitation: Excitation, plant_fmu: Path, params: Mapping[str, Any], *, seed: int,
            work_dir: str | Path | None, progress: bool) -> tuple[_Recorder, Any]:
    """Run the protocol through the master; the recorder holding the seeded subset of rows, and the
    master's result. run.csv/run.json go to ``work_dir`` (default: a temporary directory, removed)."""
    from cosim.core.master import run_system
    from cosim.core.system import system_from_dict

    keep = excitation.subsample_indices(seed)
    recorder = _Recorder(keep, excitation.time_s.shape[0])
    with tempfile.TemporaryDirectory(prefix="collect-") as tmp:
        run_dir = Path(work_dir) if work_dir is not None else Path(tmp)
        system = system_from_dict(system_document(excitation, plant_fmu, params),
                                  path=run_dir / "excitation_system.toml")
        result = run_system(system, run_dir / "run", observers=[recorder], progress=progress)
    return recorder, result


def _metadata(config: ExcitationConfig, plant_fmu: Path, params: Mapping[str, Any], *, seed: int,
              n_steps: int) -> dict[str, Any]:
    """The data set's provenance: when, seed, plant FMU and parameters, protocol, code version."""
    return {
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "seed": int(seed),
        "plant_fmu": str(plant_fmu),
        "plant_fmu_parameters": params,
        "plant_parameters": _plant_parameters(params),
        "plant_bundle": (dataclasses.asdict(m) if (m := read_bundle_manifest(plant_fmu)) is not None else None),
        "excitation": dataclasses.asdict(config),
        "n_steps_simulated": n_steps,
        "code_version": _code_version(),
        "torque_names": list(P.TORQUE_NAMES),
        "motor_names": list(P.MOTOR_NAMES),
    }


def _save_dataset(out_path: Path, rows: np.ndarray, steps: np.ndarray, excitation: Excitation,
                  metadata: Mapping[str, Any], *, step_s: float) -> None:
    """Write the .npz: ``rows`` (N, 21) in the recorder's column order split into its arrays;
    ``steps`` (N,) the kept step indices, ``step_s`` the step in s."""
    n5, n6 = P.N_MOTORS, P.N_TORQUES
    out_path.parent.mkdir(parents=True, exist_ok=True)
    with open(out_path, "wb") as fh:
        np.savez(fh, theta=rows[:, :n5], theta_dot=rows[:, n5:2 * n5], tau_mnm=rows[:, 2 * n5:2 * n5 + n6],
                 theta_cmd=rows[:, 2 * n5 + n6:3 * n5 + n6], theta_dot_cmd=rows[:, 3 * n5 + n6:],
                 time_s=steps * step_s, step=steps, point=excitation.point[steps],
                 combination=excitation.combination[steps],
                 metadata_json=np.array(json.dumps(metadata, sort_keys=True, default=str)))
