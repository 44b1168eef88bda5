"""One BLAS thread for the calling thread while the controller's dense QP is built and solved.

numpy's OpenBLAS splits a matrix product over every core once it is large enough (m·n·k above
about 262 000: H = R'R from N = 13 on). In a 10 ms loop on a machine whose cores are busy with
other work, the helper threads wait for a core: measured at N = 20 on the shared 2-core machine
(load 1.8), assembling the QP took 220 µs at the median and 2.9 ms on average, against 102 µs
and 119 µs on one thread; at N = 10 every product is below the threshold and runs on one
thread anyway, so its arithmetic is the same either way.

OpenBLAS (0.3.27 and later, as numpy's wheels ship it) has a per-thread setting,
``openblas_set_num_threads_local``, which leaves other threads of the process (an importer's own
numpy work) alone; :class:`SingleThreadedBlas` sets it for the block and restores it after. A
numpy on another BLAS (MKL, Accelerate) or an OpenBLAS without that call is left as it is
(:attr:`SingleThreadedBlas.active` says which).
"""

from __future__ import annotations

import ctypes
import functools
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

_SETTER = "openblas_set_num_threads_local"


@functools.lru_cache(maxsize=1)
def _thread_local_setters() -> tuple[Any, ...]:
    """``openblas_set_num_threads_local`` of every OpenBLAS loaded in this process (numpy's among
    them once numpy is imported); empty when there is none or it lacks the call."""
    import numpy  # noqa: F401 - loads numpy's BLAS, so the maps below list it

    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return ()
    paths = sorted({line.split()[-1] for line in maps.splitlines()
                    if "openblas" in line.rsplit("/", 1)[-1].lower() and line.split()[-1].startswith("/")})
    setters = []
    for path in paths:
        try:
            fn = getattr(ctypes.CDLL(path), _SETTER)
        except (OSError, AttributeError):
            continue
        fn.restype, fn.argtypes = ctypes.c_int, [ctypes.c_int]
        setters.append(fn)
    if not setters:
        log.debug("no OpenBLAS with %s loaded: BLAS threading left as it is", _SETTER)
    return tuple(setters)


class SingleThreadedBlas:
    """Context manager: BLAS calls of the calling thread run on one thread inside the block."""

    def __init__(self) -> None:
        self._setters = _thread_local_setters()
        self._saved: list[int] = []

    @property
    def active(self) -> bool:
        """Whether a per-thread BLAS setting was found (else the block changes nothing)."""
        return bool(self._setters)

    def __enter__(self) -> SingleThreadedBlas:
        self._saved = [fn(1) for fn in self._setters]  # each returns the thread's previous setting
        return self

    def __exit__(self, *exc: object) -> None:
        for fn, previous in zip(self._setters, self._saved):
            fn(previous)
