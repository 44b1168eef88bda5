"""Compile native controller sources (fmu_controller/native) into a shared library for a test.

The native modules are checked against the Python controller they follow, function by function,
through ctypes: the same inputs into both, the outputs compared. Tests skip without a C compiler
(the native FMU is then not built either: ``cosim build`` says so).
"""

from __future__ import annotations

import ctypes
import functools
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

from tests.native.c_types import NATIVE_DIR



def compiler() -> str:
    """The C compiler, or skip the test."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler: the native controller cannot be built here")
    return cc


@functools.lru_cache(maxsize=None)
def generated_headers() -> Path:
    """A directory with the generated headers every native file may include (nm_constants.h,
    nm_config_table.h, nm_fmi_table.h: cosim.packaging.native_fmu.write_headers), written once."""
    from cosim.packaging.native_fmu import write_headers

    out = Path(tempfile.mkdtemp(prefix="native_headers_"))
    write_headers(out)
    return out


def build_library(out_dir: Path, sources: list[str | Path], *, name: str = "native_test",
                  include: list[Path] = (), flags: tuple[str, ...] = ("-O2",)) -> ctypes.CDLL:
    """``sources`` (names in fmu_controller/native, or paths) compiled into ``out_dir``/lib<name>.so, loaded;
    the generated headers (:func:`generated_headers`) are on the include path after ``include``."""
    paths = [s if Path(s).is_absolute() else NATIVE_DIR / s for s in sources]
    lib = Path(out_dir) / f"lib{name}.so"
    cmd = [compiler(), *flags, "-std=c99", "-D_POSIX_C_SOURCE=200809L", "-Wall", "-Werror", "-fPIC", "-shared",
           f"-I{NATIVE_DIR}", *(f"-I{p}" for p in include), f"-I{generated_headers()}", *map(str, paths), "-o",
           str(lib), "-lm"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, f"compile failed:\n{' '.join(cmd)}\n{done.stderr}"
    return ctypes.CDLL(str(lib))


def ptr(array: np.ndarray):
    """A double* into a C-contiguous float64 array (which the caller keeps alive)."""
    assert array.dtype == np.float64 and array.flags.c_contiguous
    return array.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def fill_params(params: ctypes.Structure, values: dict) -> None:
    """Set nm_params from ``native_config_table.param_values`` (strings are kept alive on ``params``)."""
    keep = []
    for field, value in values.items():
        if isinstance(value, str):
            keep.append(value.encode())
            setattr(params, field, keep[-1])
        elif isinstance(value, tuple):
            getattr(params, field)[:] = list(value)
        else:
            setattr(params, field, value)
    params._strings = keep
