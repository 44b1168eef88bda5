"""The controller core as a library for Python hosts: TendonMpc.fmu's wrapper (and tests).

It is the C of TendonMpcNative.fmu with ``nm_core.c`` (the API of ``nm_core.h``) in place of an
FMI layer: :func:`cosim.packaging.native_fmu.build_libraries` with ``fmi_version=CORE``, so it is
checked the same way (only libc and libm needed, only ``nm_core_*`` exported). Built for this
host's platform only: the Python FMUs ship ``binaries/linux64`` only.

TendonMpc.fmu carries it in its copy of ``fmu_controller``, in ``compiled/core/`` (a generated
folder: not part of the package's code digest), with the header the binding is generated from,
``nm_types.h`` and the generated headers it includes (what a horizon compiled on first use
needs: :mod:`fmu_controller.core_horizons`), and the digest of the build's inputs (:func:`~cosim.packaging.native_fmu.inputs_digest`):
:func:`core_outdated` reads it, so a C edit makes the FMU outdated as it does the native FMU.
"""

from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path

from cosim.core.errors import BuildError
from cosim.packaging.native_fmu import CORE, NoCompilerError, build_libraries, inputs_digest
from cosim.packaging.platforms import LINUX64
from fmu_controller.core_binding import HEADER, LIBRARY_DIR, LIBRARY_NAME
from fmu_controller.core_horizons import TYPES_HEADER
from fmu_controller.native_constants import write_type_headers

#: Next to the library: the digest of what it was built from.
DIGEST_NAME = "build_inputs.sha256"
#: Where the library lies inside a Python FMU's zip (its staged fmu_controller is in resources/).
ZIP_DIR = "resources/fmu_controller/" + LIBRARY_DIR.relative_to(LIBRARY_DIR.parents[1]).as_posix()


def build_core_library(directory: Path) -> Path:
    """Build the core library into ``directory`` (with its header and inputs digest); returns its path.

    Raises:
        BuildError: no C compiler here (the controller's step is this library), or the build failed.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="cosim_build_core_") as tmp:
        built = Path(tmp) / LIBRARY_NAME
        try:
            build_libraries({LINUX64.name: built}, Path(tmp), fmi_version=CORE)
        except NoCompilerError as exc:
            raise BuildError("TendonMpc.fmu: its step is the C controller core, which needs a C compiler; none "
                             "found here (cc, gcc; or set CC)") from exc
        for header in (HEADER, HEADER.with_name(TYPES_HEADER)):  # the binding's, and a horizon compile's
            shutil.copy2(header, directory / header.name)
        write_type_headers(directory)  # the generated headers nm_types.h includes
        (directory / DIGEST_NAME).write_text(inputs_digest() + "\n")
        shutil.move(str(built), str(directory / LIBRARY_NAME))  # last: a library is never half-written
    return directory / LIBRARY_NAME


def bundle_core(staged_package: Path) -> None:
    """Build hook of TendonMpc.fmu: the core library into the staged ``fmu_controller``'s ``compiled/core``."""
    build_core_library(Path(staged_package) / LIBRARY_DIR.parent.name / LIBRARY_DIR.name)


def core_outdated(fmu: Path) -> bool:
    """Whether the core library in the Python FMU ``fmu`` is missing or was built from other C than this tree's."""
    try:
        with zipfile.ZipFile(fmu) as zf:
            return zf.read(f"{ZIP_DIR}/{DIGEST_NAME}").decode().strip() != inputs_digest()
    except (OSError, KeyError, zipfile.BadZipFile):
        return True


def library_of_fmu(fmu: Path, directory: Path):
    """The core library inside the Python FMU ``fmu``, extracted into ``directory`` and loaded
    (:func:`fmu_controller.core_binding.load_library`)."""
    from fmu_controller.core_binding import load_library

    with zipfile.ZipFile(fmu) as zf:
        names = [n for n in zf.namelist() if n.startswith(ZIP_DIR + "/")]
        if not names:
            raise BuildError(f"{fmu}: no controller core in it (expected {ZIP_DIR}/; rebuild: python -m cosim build)")
        zf.extractall(directory, names)
    return load_library(Path(directory) / ZIP_DIR / LIBRARY_NAME)
