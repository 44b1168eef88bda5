"""Horizons the controller core was not built with, compiled on their first use on a machine.

The core library carries the generated maths of the shipped horizons (``mpc_build.BUNDLED_HORIZONS``,
compiled in by ``cosim build``). Any other horizon up to the core's largest
(``nm_core_max_horizon``) gets a small library of its own: the casadi C of its QP pieces and its
answer check (:func:`fmu_controller.native_sources.horizon_source`, the code the build compiles
for a shipped horizon, with the same optimization flags, so the same arithmetic) and its table
entry (``table_source``), whose ``nm_horizon_find`` the core is given through
``nm_core_set_horizon``.

Compiled once per machine into the cache of :mod:`fmu_controller.compiled_function`
(``$TENDON_MPC_CACHE_DIR``, else ``~/.cache/tendon-mpc-cosim``), keyed by a digest of the source,
the flags and the compiler; the wait is announced before and after, as a warning (``cosim run``
prints it on stderr, the FMU wrapper forwards it to the FMU log). Written under a temporary name
and renamed into place: concurrent builders never load a half-written file.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from fmu_controller.compiled_function import COMPILE_TIMEOUT_S, default_cache_dir
from fmu_controller.core_binding import HEADER, CoreInstance, CoreLibrary

log = logging.getLogger(__name__)

#: The flags the build compiles a shipped horizon's generated C with (cosim.packaging.native_fmu:
#: its C_FLAGS, then the generated code's -O1 and tree passes), without -fvisibility=hidden: this
#: library exports nm_horizon_find.
FLAGS: tuple[str, ...] = ("-std=c99", "-D_POSIX_C_SOURCE=200809L", "-fPIC", "-O1", "-fno-tree-dominator-opts",
                          "-fno-tree-fre", "-fno-tree-pre", "-shared")
#: The declarations nm_types.h gives the generated code: next to the core library (the build
#: copies it there), else in the source tree.
TYPES_HEADER = "nm_types.h"


class HorizonUnavailable(RuntimeError):
    """The horizon could not be compiled here (no compiler, or the compile failed)."""


def _types_dir(library: CoreLibrary) -> Path:
    bundled = library.path.parent
    return bundled if (bundled / TYPES_HEADER).is_file() else HEADER.parent


@functools.lru_cache(maxsize=None)
def _loaded(path: str, n: int) -> tuple[object, object]:
    """The horizon library at ``path`` loaded once per process (it must outlive every instance
    that runs it), and its table entry of ``n``."""
    import cffi

    ffi = cffi.FFI()
    ffi.cdef("const void *nm_horizon_find(int n);")
    lib = ffi.dlopen(path)
    entry = lib.nm_horizon_find(n)
    if entry == ffi.NULL:
        raise HorizonUnavailable(f"horizon N = {n}: the library {path} has no entry for it")
    return lib, entry


def horizon_entry(library: CoreLibrary, n: int, cache_dir: Path | None = None) -> object:
    """The table entry of horizon ``n`` for ``nm_core_set_horizon``, compiled first if this machine
    has not compiled it before.

    Raises:
        HorizonUnavailable: no C compiler, or the compile failed (the reason in the message).
    """
    from fmu_controller.native_constants import header_text
    from fmu_controller.native_config_table import header_text as table_header
    from fmu_controller.native_sources import horizon_source, table_source

    source = horizon_source(n) + "\n" + table_source((n,))
    compiler = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if compiler is None:
        raise HorizonUnavailable(f"horizon N = {n} is not compiled into the controller core, and this machine has "
                                 f"no C compiler to compile it (cc, gcc; or set CC)")
    types_dir = _types_dir(library)
    key = hashlib.sha256("\0".join((source, *FLAGS, (types_dir / TYPES_HEADER).read_text(), header_text(),
                                    table_header(),
                                    os.path.realpath(compiler))).encode()).hexdigest()[:16]
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    lib_path = cache_dir / f"nm_horizon_{n}_{key}.so"
    if not lib_path.is_file():
        log.warning("compiling the controller core's horizon N = %d to C, once for this machine (cache: %s) ...",
                    n, cache_dir)
        t0 = time.perf_counter()
        _compile(compiler, source, types_dir, lib_path)
        log.warning("compiled the controller core's horizon N = %d in %.1f s (cache: %s)", n,
                    time.perf_counter() - t0, cache_dir)
    return _loaded(str(lib_path), n)[1]


def ensure_horizon(core: CoreInstance, n: int, cache_dir: Path | None = None) -> None:
    """Give ``core`` horizon ``n`` if the library lacks it and its buffers fit it (compiled first
    if this machine has not compiled it before); a horizon out of range is left for the core's
    initialization to reject, naming the horizons there are.

    Raises:
        HorizonUnavailable: as :func:`horizon_entry`.
    """
    if not core.has_horizon(n) and 1 <= n <= core.max_horizon():
        core.set_horizon(horizon_entry(core.library, n, cache_dir))


def _compile(compiler: str, source: str, types_dir: Path, lib_path: Path) -> None:
    lib_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib_path.parent) as tmp:
        src = Path(tmp) / "horizon.c"
        src.write_text(source)
        out = Path(tmp) / lib_path.name
        from fmu_controller.native_constants import write_type_headers

        write_type_headers(Path(tmp))  # the generated headers nm_types.h includes (the bundled ones first)
        try:
            done = subprocess.run([compiler, *FLAGS, f"-I{types_dir}", f"-I{tmp}", str(src), "-o", str(out), "-lm"],
                                  capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise HorizonUnavailable(f"compiling {lib_path.name}: {exc}") from exc
        if done.returncode != 0:
            raise HorizonUnavailable(f"compiling {lib_path.name}: {compiler} failed ({done.returncode}): "
                                     f"{done.stderr.strip()[:500]}")
        os.replace(out, lib_path)  # atomic: another process sees no file or the whole library
