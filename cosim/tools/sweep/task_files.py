"""The files a sweep task carries: the FMUs, schedule CSVs and waypoint CSVs its system names, content-addressed.

A worker may run on another machine: nothing it does may refer to the client's disk. The client
reads each file its systems name once and calls it by the SHA-256 of its bytes
(:func:`system_files`); a task carries the system's TOML text and ``{name as written in the
TOML: digest}``. The bytes travel once per worker (Dask keeps a scattered file on each worker
that fetched it); the worker keeps every file it received in its own cache,
``<cache>/sweep-files/<digest>/<file name>`` (:func:`cached_file`, written once, its digest
checked), and lays a task out in a fresh folder, the system text with each file under the name
the TOML gives it (:func:`lay_out`), so the run resolves them as the client's loader did.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path, PurePosixPath
from typing import Mapping

from cosim.core.system import load_system
from cosim.core.system_records import FmuComponent, ScheduleComponent
from cosim.core.toml_file import read_toml
from cosim.tools.sweep.errors import SweepConfigError
from fmu_controller.compiled_function import default_cache_dir

#: Name of the system file in a worker's task folder.
SYSTEM_FILE = "system.toml"


def digest_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_digest(path: Path) -> str:
    """SHA-256 of the file's bytes, hex."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _portable(system: Path, where: str, name: str) -> str:
    """``name`` if it is a relative path inside the system's folder (it can be laid out anywhere)."""
    parts = PurePosixPath(name).parts
    if PurePosixPath(name).is_absolute() or ".." in parts or not parts:
        raise SweepConfigError(f"{system}: {where} = {name!r}: expected a file name or a relative path "
                               f"without '..' (a sweep task carries the file to a worker under that name)")
    return name


def system_files(system: Path, fmu_dir: Path) -> dict[str, Path]:
    """The files ``system`` names, ``{name as written in its TOML: the client's file}``.

    FMUs are resolved as :func:`cosim.core.system.load_system` does (next to the file, else in
    ``fmu_dir``); schedule CSVs and a component's ``path_file`` next to the file. Raises SweepConfigError for a name that cannot
    be laid out in a worker's folder (absolute, or leaving it with '..'), ConfigError for a
    system that does not load.
    """
    system = Path(system).resolve()
    doc = read_toml(system, "system file")
    loaded = {c.name: c for c in load_system(system, fmu_dir=fmu_dir).components}
    files: dict[str, Path] = {}
    for name, cdoc in doc.get("components", {}).items():
        comp = loaded[name]
        if isinstance(comp, FmuComponent):
            files[_portable(system, f"components.{name}.fmu", cdoc["fmu"])] = comp.fmu
        elif isinstance(comp, ScheduleComponent) and comp.source is not None:
            files[_portable(system, f"components.{name}.schedule", cdoc["schedule"])] = comp.source
        path_file = cdoc.get("parameters", {}).get("path_file")
        if isinstance(comp, FmuComponent) and isinstance(path_file, str) and path_file:
            # a waypoint path is read by the controller at initialization, relative to the system file
            files[_portable(system, f"components.{name}.parameters.path_file", path_file)] = system.parent / path_file
    return files


def worker_cache_dir() -> Path:
    """Where a worker keeps the files it received: ``<the project's cache>/sweep-files``."""
    return default_cache_dir() / "sweep-files"


def cached_file(digest: str, file_name: str, data: bytes | None) -> Path:
    """The worker's copy of the file ``digest``, written from ``data`` if it is not there yet.

    Raises ValueError if ``data`` does not hash to ``digest`` (a corrupted transfer), or if the
    file is missing and no ``data`` came with the task.
    """
    path = worker_cache_dir() / digest / PurePosixPath(file_name).name
    if path.is_file():
        return path
    if data is None:
        raise ValueError(f"file {file_name!r} ({digest[:12]}): not in the worker's cache and not sent")
    if digest_bytes(data) != digest:
        raise ValueError(f"file {file_name!r}: expected SHA-256 {digest[:12]}..., got {digest_bytes(data)[:12]}...")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".part-")
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)  # atomic: a task beside this one sees the whole file or none
    return path


def lay_out(folder: Path, system_text: str, files: Mapping[str, str], contents: Mapping[str, bytes | None]) -> Path:
    """Write the system text into ``folder`` and link each file (name -> digest) under its name;
    the path of the system file."""
    folder.mkdir(parents=True, exist_ok=True)
    system = folder / SYSTEM_FILE
    system.write_text(system_text)
    for name, digest in files.items():
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.unlink(missing_ok=True)
        target.symlink_to(cached_file(digest, name, contents.get(digest)))
    return system
