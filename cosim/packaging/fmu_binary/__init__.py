"""The native library of the project's Python FMUs (``fmi2_pyslave.c``), compiled for each FMU.

pythonfmu builds the FMU (the Python slave, its resources and the modelDescription); its native
library is replaced by ours, compiled here with the system C compiler against this Python's
headers and the FMI 2.0 headers fmpy ships. Why: pythonfmu 0.7.0's library crashes importers at
unload and exit (measured; see ``fmi2_pyslave.c`` for the three causes), ours never finalizes
the interpreter and releases only what it owns. The library does not link libpython, like
pythonfmu's: a C importer preloads it (``LD_PRELOAD``), a Python importer already has it.

One library per model identifier (its class name is compiled in), cached by the source's digest,
the identifier and the Python version, so ``cosim build`` compiles each once per machine (~1 s).
"""

from __future__ import annotations

import sys
import sysconfig
from pathlib import Path

SOURCE = Path(__file__).with_name("fmi2_pyslave.c")
#: What SOURCE shares with the native controller's binary (included by SOURCE, compiled into the other).
COMMON = Path(__file__).with_name("fmi2_common.c")
COMMON_HEADER = COMMON.with_suffix(".h")
#: The platform folder of ``binaries/`` the library is built for.
PLATFORM = "linux64"
#: The member holding the modelDescription.xml guid, which both of our FMI binaries compare with
#: the importer's fmuGUID in fmi2Instantiate (fmi2_common.h FMI2_GUID_FILE).
GUID_FILE = "resources/fmu_guid.txt"


class NativeBuildError(RuntimeError):
    """No C compiler, or compiling the slave library failed (the message says which)."""


def build_slave_library(model_identifier: str, cache_dir: Path | None = None) -> Path:
    """The compiled library for ``model_identifier`` (built on first use into the cache).

    Raises:
        NativeBuildError: not on Linux, no C compiler, missing headers, or the compile failed.
    """
    if not model_identifier.isidentifier():
        raise ValueError(f"model_identifier: expected a Python identifier, got {model_identifier!r}")
    if not sys.platform.startswith("linux"):
        raise NativeBuildError(f"the slave library is built for {PLATFORM} only, this is {sys.platform}")
    import fmpy

    fmi_headers = Path(fmpy.__file__).with_name("c-code")
    include = Path(sysconfig.get_paths()["include"])
    if not (include / "Python.h").is_file():
        raise NativeBuildError(f"Python.h not found in {include} (install the Python development headers)")
    from cosim.packaging.c_compile import CompileError, compile_cached

    flags = ["-std=c11", "-O2", "-fPIC", "-shared", "-Wall", f"-DMODEL_IDENTIFIER={model_identifier}",
             "-I", str(include), "-I", str(fmi_headers), "-lpthread"]
    try:
        return compile_cached(SOURCE, f"fmi2_pyslave_{model_identifier}", flags, suffix=".so",
                              depends_on=sys.version.encode() + COMMON.read_bytes() + COMMON_HEADER.read_bytes(),
                              cache_dir=cache_dir)
    except CompileError as exc:
        raise NativeBuildError(str(exc)) from exc
