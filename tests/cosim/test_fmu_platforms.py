"""Every FMU ships binaries only for platforms it runs on, judged from what it contains.

- each file in ``binaries/<folder>/`` is compiled code for that folder's platform (read from its
  ELF or PE header: :func:`cosim.packaging.binary_check.binary_platform`);
- compiled code in ``resources/`` (the controller's casadi and network .so files) runs only on
  its own platform: every binary folder must be that platform;
- a Python FMU's binaries are our slave library (the one we run and test), not pythonfmu's stock
  one (which has pythonfmu's ``PyState`` class): pythonfmu's win64 DLL is not shipped.
"""

from __future__ import annotations

import json
import zipfile

from cosim.packaging.binary_check import binary_platform
from cosim.packaging.platforms import PLATFORMS

#: binaries/<folder> -> its platform: FMI 2.0 folder names, and FMI 3.0's platform tuples (TendonMpcNative3.fmu)
FOLDER_PLATFORM = {**{p.fmi3_tuple: p.fmi3_tuple for p in PLATFORMS.values()},
                   **{p.fmi2_folder: p.fmi3_tuple for p in PLATFORMS.values()}}


def _contents(fmu):
    with zipfile.ZipFile(fmu) as zf:
        return {name: zf.read(name) for name in zf.namelist() if not name.endswith("/")}


def test_every_binary_is_for_its_folders_platform_and_runs_with_its_resources(project_fmus):
    fmus = sorted(project_fmus.glob("*.fmu"))
    assert {f.stem for f in fmus} >= {"TendonMpc", "MicroIgesPlant", "HilAdapter"}
    for fmu in fmus:
        files = _contents(fmu)
        binaries = {name: data for name, data in files.items() if name.startswith("binaries/")}
        folders = {name.split("/")[1] for name in binaries}
        assert folders, f"{fmu.name}: no binaries"
        for name, data in binaries.items():
            folder = name.split("/")[1]
            assert folder in FOLDER_PLATFORM, f"{fmu.name}: {name}: a folder of no known platform"
            assert binary_platform(data) == FOLDER_PLATFORM[folder], (fmu.name, name, binary_platform(data))
        compiled = {binary_platform(data) for name, data in files.items() if name.startswith("resources/")} - {None}
        for folder in folders:
            assert compiled <= {FOLDER_PLATFORM[folder]}, \
                f"{fmu.name}: binaries/{folder} ships, but its resources hold code for {sorted(compiled)}"


def test_python_fmus_ship_only_our_library_so_linux64_only(project_fmus):
    for stem in ("TendonMpc", "MicroIgesPlant", "HilAdapter"):
        files = _contents(project_fmus / f"{stem}.fmu")
        manifest = json.loads(files["resources/bundle.json"])
        assert manifest["native_library"].startswith(f"fmi2_pyslave_{stem}_"), stem
        binaries = {name: data for name, data in files.items() if name.startswith("binaries/")}
        assert sorted(binaries) == [f"binaries/linux64/{stem}.so"], (stem, sorted(binaries))
        assert all(b"pythonfmu::PyState" not in data for data in binaries.values()), stem
