"""Where the tasks run: a Dask client (a fresh ``LocalCluster`` of processes, 1 thread each, or
the cluster behind a scheduler address) and :func:`run_tasks`, which submits the tasks not yet
completed and gathers every result in order.

The workers of a remote cluster (``scheduler``, ``tcp://HOST:PORT``) need this package installed
and the FMUs and system files at the same paths: they import :func:`cosim.tools.sweep.tasks.run_task`
by name.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import time
from typing import Any, Callable, Iterator, Sequence

from cosim.tools.sweep.config import positive_int
from cosim.tools.sweep.tasks import TaskResult, TaskSpec, completed_result, failed_result, run_task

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
                result = failed_result(spec, exc)
            results[spec.key] = result
            bar.update(1)
            if on_done is not None:
                on_done(result)
    finally:
        bar.close()
    return [results[s.key] for s in specs]
