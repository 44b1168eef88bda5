"""``python -m cosim demo``: the whole job on embedded defaults, from source tree to Table II.

Steps: build every registered FMU (:func:`cosim.packaging.fmu_build.build_all`, one FMU at a time so one
that fails to build does not hide the others), validate the folder, then

- if both the controller (``TendonMpc.fmu``) and the plant (``MicroIgesPlant.fmu``) were built:
  run the seven Table II tests (:func:`cosim.paper.table2.run_table2`) and show the table;
- otherwise, while the controller cannot be built: run ``systems/plant_demo.toml`` (the plant on
  a scripted command) in a child process, plot commanded vs measured motor positions, and say
  that the closed loop is unavailable and why.

Nothing here decides which branch by configuration: once ``TendonMpc`` is registered and builds,
the demo is the full job. Messages go to ``say`` (the CLI passes ``print``; default: logging).
"""

from __future__ import annotations

import logging
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from cosim.core.errors import BuildError
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.packaging.fmu_build import REGISTRY, BuildOutcome, build_all, check_dir
from cosim.paper.scenarios import CONTROLLER_FMU, PLANT_FMU
from plant_models.params import MOTOR_NAMES

log = logging.getLogger(__name__)

PLANT_DEMO = REPO_ROOT / "systems" / "plant_demo.toml"


@dataclass(frozen=True, kw_only=True)
class DemoResult:
    """What the demo did: ``closed_loop`` (Table II ran) or the plant-only fallback, exit code."""

    exit_code: int
    closed_loop: bool
    builds: tuple[BuildOutcome, ...]
    validation_problems: int
    table_md: Path | None = None
    plant_run_dir: Path | None = None


def _build_each(fmu_dir: Path, say: Callable[[str], None]) -> list[BuildOutcome]:
    outcomes = []
    for spec in REGISTRY:
        try:
            (outcome,) = build_all(fmu_dir, specs=[spec])
        except BuildError as exc:
            outcome = BuildOutcome(name=spec.name, path=None, skipped=f"build failed: {exc}")
        if outcome.path is not None:
            say(f"built {outcome.path} ({len(outcome.problems)} validation problems)")
        else:
            say(f"not built {spec.name}: {outcome.skipped}")
        outcomes.append(outcome)
    return outcomes


def plot_servo_tracking(run_dir: Path, path: Path, *, command: str = "command", plant: str = "plant") -> Path:
    """Commanded vs measured motor positions of a plant-only run (its trajectory.csv), one panel per motor."""
    from matplotlib.figure import Figure

    from cosim.paper.tracking_report import read_trajectory

    traj = read_trajectory(Path(run_dir) / "trajectory.csv")
    fig = Figure(figsize=(14, 3.5), layout="constrained")
    axes = fig.subplots(1, len(MOTOR_NAMES), sharex=True)
    for ax, m in zip(axes, MOTOR_NAMES):
        cmd, meas = traj.get(f"{command}.theta_cmd_{m}"), traj.get(f"{plant}.theta_{m}")
        if cmd is not None:
            ax.plot(traj.time_s, cmd, linewidth=1.0, label="commanded")
        if meas is not None:
            ax.plot(traj.time_s, meas, linewidth=0.8, linestyle="--", label="measured")
        ax.set_title(f"motor {m}")
        ax.set_xlabel("t [s]")
    axes[0].set_ylabel("theta [rad]")
    axes[0].legend(fontsize=7)
    fig.suptitle("Plant on a scripted motor command")
    fig.savefig(path, dpi=90)
    return Path(path)


def _servo_error_rad(run_dir: Path, command: str = "command", plant: str = "plant") -> dict[str, float]:
    from cosim.paper.tracking_report import read_trajectory

    traj = read_trajectory(Path(run_dir) / "trajectory.csv")
    out = {}
    for m in MOTOR_NAMES:
        cmd, meas = traj.get(f"{command}.theta_cmd_{m}"), traj.get(f"{plant}.theta_{m}")
        if cmd is not None and meas is not None:
            out[m] = float(np.max(np.abs(cmd - meas)))
    return out


def run_demo(out_dir: Path = Path("results"), *, fmu_dir: Path = DEFAULT_FMU_DIR, jobs: int = 2,
             say: Callable[[str], None] = log.info) -> DemoResult:
    """Build, check and run what can run (see the module docstring); never raises for a failed test.

    Exit code: 0 when every test completed (or, without the controller, when the plant demo ran),
    1 when a test or the plant demo failed or nothing could be built.
    """
    out_dir, fmu_dir = Path(out_dir), Path(fmu_dir)
    builds = _build_each(fmu_dir, say)
    problems = 0
    if fmu_dir.is_dir():
        for path, found in check_dir(fmu_dir).items():
            problems += len(found)
            say(f"check {path.name}: {len(found)} problems" + "".join(f"\n  {p}" for p in found))
    built = {o.name for o in builds if o.path is not None}
    ctl_name, plant_name = Path(CONTROLLER_FMU).stem, Path(PLANT_FMU).stem
    if ctl_name in built and plant_name in built:
        from cosim.paper.table2 import run_table2

        say(f"running the Table II tests ({jobs} at a time) into {out_dir} ...")
        result = run_table2(out_dir, jobs=jobs, fmu_dir=fmu_dir, progress=True,
                            on_done=lambda o: say(f"test {o.test}: {o.error or 'done'} in {o.wall_time_s:.0f} s"))
        say(result.md_path.read_text())
        say(f"wrote {result.csv_path}, {result.md_path}, {result.png_path}")
        return DemoResult(exit_code=0 if result.all_completed else 1, closed_loop=True, builds=tuple(builds),
                          validation_problems=problems, table_md=result.md_path)

    why = next((o.skipped for o in builds if o.name == ctl_name), None) or \
        f"{ctl_name} is not registered in cosim.packaging.fmu_build.REGISTRY yet"
    say(f"closed loop unavailable: {CONTROLLER_FMU} cannot be built ({why}); Table II needs it")
    if plant_name not in built:
        say(f"{PLANT_FMU} cannot be built either: nothing to run")
        return DemoResult(exit_code=1, closed_loop=False, builds=tuple(builds), validation_problems=problems)
    run_dir = out_dir / "plant_demo"
    say(f"running {PLANT_DEMO.relative_to(REPO_ROOT)} instead -> {run_dir}")
    done = subprocess.run([sys.executable, "-m", "cosim", "run", str(PLANT_DEMO), "--out", str(run_dir),
                           "--fmu-dir", str(fmu_dir), "--quiet"], cwd=REPO_ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        say(f"plant demo failed (exit {done.returncode}):\n{done.stderr[-2000:]}")
        return DemoResult(exit_code=1, closed_loop=False, builds=tuple(builds), validation_problems=problems,
                          plant_run_dir=run_dir)
    png = plot_servo_tracking(run_dir, run_dir / "motors.png")
    errors = _servo_error_rad(run_dir)
    say("plant demo completed; largest |commanded - measured| motor position per motor [rad]: "
        + ", ".join(f"{m} {v:.3g}" for m, v in errors.items()))
    say(f"wrote {run_dir / 'trajectory.csv'} and {png}")
    return DemoResult(exit_code=0, closed_loop=False, builds=tuple(builds), validation_problems=problems,
                      plant_run_dir=run_dir)
