"""Compile native controller sources (fmu_controller/native) into a shared library for a test.

The native modules are checked against the Python controller they follow, function by function,
through ctypes: the same inputs into both, the outputs compared. Tests skip without a C compiler
(the native FMU is then not built either: ``cosim build`` says so).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

NATIVE_DIR = Path(__file__).resolve().parents[2] / "fmu_controller" / "native"


def compiler() -> str:
    """The C compiler, or skip the test."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler: the native controller cannot be built here")
    return cc


def build_library(out_dir: Path, sources: list[str | Path], *, name: str = "native_test",
                  include: list[Path] = (), flags: tuple[str, ...] = ("-O2",)) -> ctypes.CDLL:
    """``sources`` (names in fmu_controller/native, or paths) compiled into ``out_dir``/lib<name>.so, loaded."""
    paths = [s if Path(s).is_absolute() else NATIVE_DIR / s for s in sources]
    lib = Path(out_dir) / f"lib{name}.so"
    cmd = [compiler(), *flags, "-std=c99", "-D_POSIX_C_SOURCE=200809L", "-Wall", "-Werror", "-fPIC", "-shared",
           f"-I{NATIVE_DIR}", *(f"-I{p}" for p in include), *map(str, paths), "-o", str(lib), "-lm"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, f"compile failed:\n{' '.join(cmd)}\n{done.stderr}"
    return ctypes.CDLL(str(lib))


def ptr(array: np.ndarray):
    """A double* into a C-contiguous float64 array (which the caller keeps alive)."""
    assert array.dtype == np.float64 and array.flags.c_contiguous
    return array.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
