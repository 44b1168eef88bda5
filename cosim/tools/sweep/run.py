"""One sweep end to end: :func:`run_sweep` makes the tasks (grid, random) or runs the tuning
search (tune) on a Dask client and writes the table; :class:`SweepResult` is what it found."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from cosim.core.paths import DEFAULT_FMU_DIR
from cosim.tools.sweep.cluster import TaskRunner, dask_client, run_tasks
from cosim.tools.sweep.config import SweepConfig
from cosim.tools.sweep.results import write_table
from cosim.tools.sweep.tasks import FileStore, TaskResult, make_tasks
from cosim.tools.sweep.tuning import tune
from cosim.tools.sweep.tuning_report import TuningResult


@dataclass(frozen=True, kw_only=True)
class SweepResult:
    """What :func:`run_sweep` wrote and found."""

    results: tuple[TaskResult, ...]
    rows: tuple[dict[str, Any], ...]
    csv_path: Path
    png_path: Path
    tuning: TuningResult | None = None

    @property
    def n_failed(self) -> int:
        return sum(not r.completed for r in self.results)


def run_sweep(cfg: SweepConfig, out_dir: Path, *, client: Any = None, scheduler: str | None = None,
              workers: int = 2, fmu_dir: Path = DEFAULT_FMU_DIR, progress: bool = False,
              on_done: Callable[[TaskResult], None] | None = None,
              on_progress: Callable[[dict], None] | None = None) -> SweepResult:
    """Run the sweep (grid, random or tune) on Dask and write results.csv/.png (and the tuning report).

    Args:
        client: an existing ``distributed.Client``; else one is made by
            :func:`cosim.tools.sweep.cluster.dask_client` (``scheduler`` or a LocalCluster of
            ``workers`` processes) and closed at the end.
        on_progress: called with the counts and the best so far after every tuning trial.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        if client is None:
            client = stack.enter_context(dask_client(scheduler, workers=workers))
        runner = TaskRunner(client, out_dir, FileStore())
        if cfg.tune is not None:
            results, tuning = tune(cfg, runner, fmu_dir, on_done, on_progress)
        else:
            specs = make_tasks(cfg, cfg.parameter_sets(), fmu_dir, runner.store)
            results, tuning = run_tasks(specs, runner, progress=progress, on_done=on_done), None
    rows, csv_path, png_path = write_table(cfg, results, out_dir)
    return SweepResult(results=tuple(results), rows=tuple(rows), csv_path=csv_path, png_path=png_path, tuning=tuning)
