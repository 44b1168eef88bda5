"""Where the tasks run: a Dask client (a fresh ``LocalCluster`` of processes, 1 thread each, or
the cluster behind a scheduler address) and :func:`run_tasks`, which submits the tasks not yet
completed and gathers every result in order.

The workers of a remote cluster (``scheduler``, ``tcp://HOST:PORT``) need this package installed
(they import :func:`cosim.tools.sweep.tasks.run_task` by name) and nothing of the client's disk:
each file a task names is scattered once (Dask hands it to every worker that needs it, once) and
the worker keeps it in its own cache; what a run gives comes back with its result and is written
into the client's results folder.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from cosim.tools.sweep.config import positive_int
from cosim.tools.sweep.tasks import (FileStore, TaskResult, TaskSpec, completed_result, failed_result, run_task,
                                     store_output)

log = logging.getLogger(__name__)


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
    positive_int(workers, "workers")
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.WARNING) as cluster, \
            Client(cluster) as client:
        yield client


class TaskRunner:
    """Submits tasks to ``client`` and writes what comes back into ``out_dir/tasks/<key>``.

    Each file is scattered once per runner (the future is kept, so Dask keeps the bytes on the
    workers that fetched them); :meth:`submit` skips a task already completed in the results
    folder (resuming by key) and returns its result at once.
    """

    def __init__(self, client: Any, out_dir: Path, store: FileStore) -> None:
        self.client, self.out_dir, self.store = client, Path(out_dir), store
        self._scattered: dict[str, Any] = {}

    def task_dir(self, spec: TaskSpec) -> Path:
        return self.out_dir / "tasks" / spec.key

    def _contents(self, spec: TaskSpec) -> dict[str, Any]:
        for digest in spec.files.values():
            if digest not in self._scattered:
                self._scattered[digest] = self.client.scatter(self.store.read(digest), hash=False)
        return {d: self._scattered[d] for d in spec.files.values()}

    def submit(self, spec: TaskSpec) -> TaskResult | Any:
        """The cached result, or the Dask future of the task's :class:`TaskOutput`."""
        done = completed_result(spec, self.task_dir(spec))
        if done is not None:
            return done
        return self.client.submit(run_task, spec, self._contents(spec),
                                  key=f"cosim-run-{spec.key}-{time.monotonic_ns()}", pure=False)

    def collect(self, spec: TaskSpec, future: Any) -> TaskResult:
        """The result of a finished future, stored in the results folder."""
        try:
            return store_output(spec, future.result(), self.task_dir(spec))
        except Exception as exc:  # the task never reported: a lost worker, a pickling error
            return failed_result(spec, exc)


def run_tasks(specs: Sequence[TaskSpec], runner: TaskRunner, *, progress: bool = False,
              on_done: Callable[[TaskResult], None] | None = None) -> list[TaskResult]:
    """Run the tasks not already completed; the results in ``specs`` order.

    A task whose Dask future itself fails (a worker lost) is a failed result, like a failed run.
    """
    from distributed import as_completed
    from tqdm import tqdm

    results: dict[str, TaskResult] = {}
    futures = {}
    for spec in specs:
        submitted = runner.submit(spec)
        if isinstance(submitted, TaskResult):
            results[spec.key] = submitted
            if on_done is not None:
                on_done(submitted)
        else:
            futures[submitted] = spec
    bar = tqdm(total=len(specs), initial=len(results), unit="run", file=sys.stderr,
               disable=not (progress and sys.stderr.isatty()), desc="sweep")
    try:
        for future in as_completed(list(futures)):
            spec = futures[future]
            result = runner.collect(spec, future)
            results[spec.key] = result
            bar.update(1)
            if on_done is not None:
                on_done(result)
    finally:
        bar.close()
    return [results[s.key] for s in specs]
