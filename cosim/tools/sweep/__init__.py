"""Parameter sweeps and weight tuning: many co-simulations as Dask tasks, one table of results.

The parts, in the order a sweep uses them:

- :mod:`~cosim.tools.sweep.config`: the sweep file (its format is in that module's docstring)
  and :func:`load_sweep`, which checks every key and every parameter against the FMUs;
- :mod:`~cosim.tools.sweep.tasks`: one task per (system, parameter set), one
  ``python -m cosim run`` process each, keyed for resuming (:func:`run_task` is what a Dask
  worker runs);
- :mod:`~cosim.tools.sweep.cluster`: the Dask client (a ``LocalCluster`` of ``workers``
  processes, 1 thread each, by default, or the cluster behind ``scheduler``) and
  :func:`run_tasks`;
- :mod:`~cosim.tools.sweep.results`: ``results.csv`` (:data:`RESULT_COLUMNS` after the varied
  parameters, one row per task) and ``results.png``;
- :mod:`~cosim.tools.sweep.tuning`: the ``[tune]`` search and ``tuning.json``/``tuning.md``;
- :mod:`~cosim.tools.sweep.run`: :func:`run_sweep`, all of it for one sweep file.

The names below are re-exported lazily (:mod:`cosim.core.lazy`).
"""

from cosim.core.lazy import lazy_exports

__all__, __getattr__ = lazy_exports(__name__, {
    "SweepConfigError": "errors",
    "ParamRange": "config", "RandomSpec": "config", "TuneSpec": "config", "SweepConfig": "config",
    "load_sweep": "config",
    "TASK_JSON": "tasks", "TaskSpec": "tasks", "TaskResult": "tasks", "task_key": "tasks", "make_tasks": "tasks",
    "completed_result": "tasks", "run_task": "tasks",
    "dask_client": "cluster", "run_tasks": "cluster",
    "RESULT_COLUMNS": "results", "RESULTS_CSV": "results", "RESULTS_PNG": "results", "result_row": "results",
    "write_results_csv": "results", "plot_results": "results", "write_table": "results",
    "PAPER_WEIGHTS": "tuning", "Candidate": "tuning", "TuningResult": "tuning", "score": "tuning",
    "propose": "tuning", "write_tuning": "tuning",
    "SweepResult": "run", "run_sweep": "run",
})
