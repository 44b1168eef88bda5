"""Running a co-simulation in a child process, for tests and sweeps.

A process that has loaded pythonfmu FMUs keeps their instances until it ends and may abort at
exit (see :mod:`cosim.cli` and :mod:`cosim.core.master`). :func:`run_in_subprocess` runs a function in
a fresh ("spawn") child that ends with ``os._exit`` after sending its result back, so the parent
never loads an FMU and only judges the child's results.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import sys
from typing import Any, Callable, Iterator

from cosim.core.errors import CosimError


def _child(conn: Any, fn: Callable[..., Any], args: tuple, kwargs: dict) -> None:
    try:
        message: tuple[str, Any] = ("ok", fn(*args, **kwargs))
    except Exception as exc:  # sent to the parent, which raises it there
        message = ("error", exc)
    try:
        conn.send(message)
    except Exception as exc:  # an unpicklable result or exception
        conn.send(("error", CosimError(f"{fn.__qualname__}: could not send the result back: {exc!r}")))
    conn.close()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


@contextlib.contextmanager
def _without_fmu_resources() -> Iterator[None]:
    """``sys.path`` without the resource folders of FMUs this process loaded, while a child is
    started: a spawned child starts from the parent's ``sys.path``, and an FMU's folder (first on
    it, put there at instantiation) holds partial copies of the project's packages (HilAdapter's
    ``cosim`` is only ``cosim.hil``), which the child would import instead of the project."""
    saved = list(sys.path)
    sys.path[:] = [p for p in saved if not (p and os.path.isfile(os.path.join(p, "slavemodule.txt")))]
    try:
        yield
    finally:
        sys.path[:] = saved


def run_in_subprocess(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` in a spawned child; its return value, or its exception re-raised.

    ``fn``, the arguments and the result must be picklable (``fn`` a module-level function).

    Raises:
        CosimError: the child died without sending a result (e.g. killed by a signal).
        Exception: whatever ``fn`` raised in the child.
    """
    ctx = multiprocessing.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, fn, args, kwargs))
    with _without_fmu_resources():
        proc.start()
    send.close()
    try:
        kind, value = recv.recv()
    except EOFError:
        proc.join()
        raise CosimError(f"{getattr(fn, '__qualname__', fn)} in a child process died with exit code "
                         f"{proc.exitcode} before sending a result") from None
    finally:
        recv.close()
    proc.join()
    if kind == "error":
        raise value
    return value
