"""The system-level half of ``python -m cosim bench``: the closed loop through the FMUs, the cost
of the FMU layer, and the torque model's training time.

- **Closed loop**: ``systems/test2.toml`` for 30 s of simulated time (3000 steps), controller and
  plant FMUs stepped by the master with its CSV log, as ``python -m cosim run`` does it. Wall time
  is the stepping, from the row at t_0 (both FMUs initialized) to the last row;
  ``wall_with_setup_s`` adds instantiation and initialization (the controller builds its solver
  and loads its model there). It runs in a child process: pythonfmu instances must not outlive a run in a
  process that goes on (see :mod:`cosim.core.master`).
- **FMU overhead per step**: what the loop costs beyond the two models' own work, i.e. wall time
  minus the controller's solve time (its ``solve_time`` output, measured inside the FMU around
  the MPC step) minus the plant's physics (the logged commands replayed through
  :class:`~plant_models.transmission.TendonPlant` in the child, timed), per step. It is the FMI
  calls, pythonfmu's marshalling, the master's exchange and the CSV row.
- **Training**: :func:`cosim.paper.torque_report.train_and_report` on ``data/excitation.npz`` with the
  model written to a temporary file (the shipped model is never overwritten). A missing data set
  is collected first through the plant FMU (about 3 minutes; its time is reported apart). Needs
  torch (the ``train`` extra); without it the time is None and the reason is printed.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

log = logging.getLogger(__name__)

#: Simulated time of the closed loop (the issue's "30 s simulated").
CLOSED_LOOP_S = 30.0
#: The loop benchmarked: Table II test 2.
CLOSED_LOOP_TEST = 2
#: The controller FMU parameters of the benchmark: Table II test 2 (systems/test2.toml).
BENCH_PARAMETERS: dict[str, float] = {"T": 30.0, "s_ref": 1.0, "tau_max": 1.0, "theta_dot_max": 100.0,
                                      "theta_ddot_max": 100.0}


def fmu_closed_loop(fmu_dir: Path, stop_time_s: float = CLOSED_LOOP_S, *, controller_fmu: str | None = None,
                    keep_csv: Path | None = None) -> dict[str, Any]:
    """Run the test-2 loop through the FMUs in ``fmu_dir`` in a child process; its timings.
    ``controller_fmu``: another controller FMU than the system's (e.g. the native one);
    ``keep_csv``: copy the run's trajectory.csv there.

    Returns {"wall_s", "wall_with_setup_s", "steps", "simulated_s", "real_time_factor" (wall / simulated),
    "controller_solve_s", "plant_core_s", "fmu_overhead_us_per_step", "violations"}.
    Raises whatever the run raises (a missing FMU: ConfigError; a failed run: RunFailed).
    """
    from cosim.core.isolation import run_in_subprocess

    return run_in_subprocess(_closed_loop_child, str(fmu_dir), float(stop_time_s), controller_fmu,
                             None if keep_csv is None else str(keep_csv))


def _closed_loop_child(fmu_dir: str, stop_time_s: float, controller_fmu: str | None = None,
                       keep_csv: str | None = None) -> dict[str, Any]:
    import shutil

    from cosim.core.master import run_system
    from cosim.paper.scenarios import system_path
    from cosim.core.system import load_system
    from cosim.paper.tracking_report import bounds_from_system, read_trajectory, summarize

    fmus = {} if controller_fmu is None else {"controller": controller_fmu}
    system = load_system(system_path(CLOSED_LOOP_TEST), fmu_dir=Path(fmu_dir), stop_time_s=stop_time_s, fmus=fmus)
    clock = _SteppingClock()
    with tempfile.TemporaryDirectory(prefix="cosim_bench_") as out:
        t0 = time.perf_counter()
        result = run_system(system, Path(out), observers=[clock])
        total = time.perf_counter() - t0
        wall = clock.end - clock.start  # from the row at t_0 (initialized) to the last row
        traj = read_trajectory(result.csv_path)
        if keep_csv is not None:
            shutil.copyfile(result.csv_path, keep_csv)
        summary = summarize(traj, bounds=bounds_from_system(system), test=CLOSED_LOOP_TEST)
    steps = result.steps
    solve_s = float(np.sum(np.asarray(traj.columns["controller.solve_time"][1:steps + 1], float))) / 1e3
    plant_s = _plant_core_s(system.component("plant").parameters, traj, steps)
    simulated = steps * system.experiment.step_s
    return {"wall_s": wall, "wall_with_setup_s": total, "steps": steps, "simulated_s": simulated,
            "real_time_factor": wall / simulated,
            "controller_solve_s": solve_s, "plant_core_s": plant_s,
            "fmu_overhead_us_per_step": 1e6 * (wall - solve_s - plant_s) / steps,
            "violations": summary.get("violations")}


class _SteppingClock:
    """Master observer: the times of the first row (t_0, after initialization) and of the last."""

    start = end = 0.0

    def on_start(self, run: Any) -> None:
        pass

    def on_step(self, step: int, t_s: float, values: Any) -> None:
        self.end = time.perf_counter()
        if step == 0:
            self.start = self.end

    def on_end(self, result: Any) -> None:
        pass


def _plant_core_s(parameters: dict[str, Any], traj: Any, steps: int) -> float:
    """Seconds the plant's physics took for the run's commands, replayed outside the FMU."""
    from plant_models import plant_spec
    from plant_models.params import MOTOR_NAMES

    values = plant_spec.start_values() | dict(parameters)
    plant = plant_spec.plant_from_parameters(values)
    col = traj.columns
    cmd = np.column_stack([np.asarray(col[f"controller.theta_cmd_{m}"], float) for m in MOTOR_NAMES])
    vel = np.column_stack([np.asarray(col[f"controller.theta_dot_cmd_{m}"], float) for m in MOTOR_NAMES])
    valid = np.asarray(col["controller.cmd_valid"], float) != 0.0
    total = 0.0
    for k in range(1, steps + 1):  # controller first: the plant's step k takes row k+1's command
        c, v, ok = cmd[k], vel[k], bool(valid[k])
        t0 = time.perf_counter()
        plant.step(c, v, valid=ok)
        total += time.perf_counter() - t0
    return total


def training_time(data_path: Path, *, plant_fmu: Path, echo: Callable[[str], None] = print) -> dict[str, Any]:
    """Train the torque model on ``data_path`` (collected first if missing); the wall times.

    Returns {"train_wall_s", "collect_wall_s" (None unless collected here), "epochs", "reason"
    (why training was not measured, else None)}.
    """
    out: dict[str, Any] = {"train_wall_s": None, "collect_wall_s": None, "epochs": None, "reason": None}
    try:
        import torch  # noqa: F401  (training needs it; the controller does not)
    except ImportError:
        out["reason"] = "torch is not installed (pip install -e '.[train]')"
        return out
    data_path = Path(data_path)
    if not data_path.is_file():
        from cosim.paper.collect import collect

        echo(f"collecting the training data set {data_path} through {plant_fmu} (about 3 minutes) ...")
        collected = collect(data_path, plant_fmu=plant_fmu, progress=True)
        out["collect_wall_s"] = collected.wall_time_s
    from cosim.paper.torque_report import train_and_report

    echo(f"training the torque model on {data_path} ...")
    with tempfile.TemporaryDirectory(prefix="cosim_bench_train_") as tmp:
        trained, _ = train_and_report(data_path, Path(tmp) / "torque_ann.npz", Path(tmp))
    out["train_wall_s"], out["epochs"] = trained.wall_time_s, trained.epochs
    return out
