"""Parameter sweeps and weight tuning: many co-simulations as Dask tasks, one table of results.

The parts, in the order a sweep uses them:

- :mod:`~cosim.tools.sweep.config`: the sweep file (its format is in that module's docstring)
  and :func:`load_sweep`, which checks every key and every parameter against the FMUs;
- :mod:`~cosim.tools.sweep.tasks`: one self-contained task per (system, parameter set) — the
  system text, its files by digest (:mod:`~cosim.tools.sweep.task_files`) — one
  ``python -m cosim run`` process each on a worker, keyed for resuming (:func:`run_task` is what
  a Dask worker runs; what it sends back is written into the client's results folder);
- :mod:`~cosim.tools.sweep.cluster`: the Dask client (a ``LocalCluster`` of ``workers``
  processes, 1 thread each, by default, or the cluster behind ``scheduler``), the
  :class:`TaskRunner` and :func:`run_tasks`;
- :mod:`~cosim.tools.sweep.results`: ``results.csv`` (:data:`RESULT_COLUMNS` after the varied
  parameters, one row per task) and ``results.png``;
- :mod:`~cosim.tools.sweep.objectives`: what a tuning trial is judged by (the paper's tests);
- :mod:`~cosim.tools.sweep.tuning`: the ``[tune]`` search (optuna, resumable) and
  :mod:`~cosim.tools.sweep.tuning_report`: its front, chosen point and report;
- :mod:`~cosim.tools.sweep.run`: :func:`run_sweep`, all of it for one sweep file;
- :mod:`~cosim.tools.sweep.held_out_paths`, :mod:`~cosim.tools.sweep.held_out` and
  :mod:`~cosim.tools.sweep.held_out_report`: a weight set on seeded paths the tuning never saw.

The names below are re-exported lazily (:mod:`cosim.core.lazy`).
"""

from cosim.core.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    "SweepConfigError": "errors",
    "ParamRange": "config", "RandomSpec": "config", "TuneSpec": "config", "SweepConfig": "config",
    "load_sweep": "config",
    "TASK_JSON": "tasks", "TaskSpec": "tasks", "TaskOutput": "tasks", "TaskResult": "tasks", "task_key": "tasks",
    "make_tasks": "tasks", "FileStore": "tasks", "completed_result": "tasks", "run_task": "tasks",
    "store_output": "tasks", "system_files": "task_files", "worker_cache_dir": "task_files",
    "dask_client": "cluster", "TaskRunner": "cluster", "run_tasks": "cluster",
    "RESULT_COLUMNS": "results", "RESULTS_CSV": "results", "RESULTS_PNG": "results", "result_row": "results",
    "write_results_csv": "results", "plot_results": "results", "write_table": "results",
    "PaperTarget": "objectives", "Evaluation": "objectives", "paper_target": "objectives", "evaluate": "objectives",
    "pareto_front": "objectives", "target_distance": "objectives",
    "PAPER_WEIGHTS": "tuning", "open_study": "tuning", "tune": "tuning", "PROGRESS_JSON": "tuning",
    "STUDY_JOURNAL": "tuning", "TrialRecord": "tuning_report", "TuningResult": "tuning_report",
    "choose": "tuning_report", "records_of": "tuning_report", "write_tuning": "tuning_report",
    "SweepResult": "run", "run_sweep": "run",
})
