"""DAQP's C sources for the native controller, from the pinned source distribution of daqp 0.11.0.

The native FMU compiles DAQP in, the same version the Python controller calls through the daqp
package, so both solve the same QP with the same code. The sources are not kept in this
repository: they come from the package's source distribution, fetched with pip (whose own
configuration says where the package index is), checked against :data:`SDIST_SHA256` and
unpacked once into the cache (``~/.cache/tendon-mpc-cosim/daqp-0.11.0/`` by default).

``pip download`` of an sdist prepares its metadata, which for daqp runs its setup.py and needs
Cython: without build isolation that fails on a machine without Cython, so pip is asked with
build isolation first (it fetches the build requirements into a throwaway environment: ~5 s,
measured) and without it second (quick where Cython is installed).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "daqp"
VERSION = "0.11.0"
SDIST_NAME = f"{PACKAGE}-{VERSION}.tar.gz"
#: sha256 of daqp-0.11.0.tar.gz as the package index serves it.
SDIST_SHA256 = "2f27baf18d2acca14186498e651b34e0bed455627e777d3fd8ba655e7e40f920"
#: The C files the daqp extension module is built from (its setup.py), in csrc/src.
C_FILES: tuple[str, ...] = ("api.c", "avi.c", "auxiliary.c", "bnb.c", "daqp.c", "daqp_prox.c", "eq_elim.c",
                            "factorization.c", "hierarchical.c", "presolve.c", "utils.c")
#: The flags its setup.py compiles them with: the native build uses the same, so DAQP's
#: arithmetic (reassociated sums included) is the one the Python package runs.
DAQP_FLAGS: tuple[str, ...] = ("-O3", "-DPROFILING", "-fassociative-math", "-fno-signed-zeros",
                               "-fno-trapping-math")
PIP_TIMEOUT_S = 300.0


class DaqpSourceError(RuntimeError):
    """The sources could not be had (pip failed, wrong checksum, missing files)."""


@dataclass(frozen=True)
class DaqpSources:
    """Absolute paths of DAQP's C files and its include directory (plus the LICENSE it ships)."""

    c_files: tuple[Path, ...]
    include_dirs: tuple[Path, ...]
    license: Path


def default_cache_dir() -> Path:
    """``<the controller's cache>/daqp-0.11.0`` (see compiled_function.default_cache_dir)."""
    from fmu_controller.compiled_function import default_cache_dir as base

    return base() / f"{PACKAGE}-{VERSION}"


def daqp_sources(cache_dir: Path | None = None) -> DaqpSources:
    """The unpacked, checked sources under ``cache_dir``; fetched and unpacked the first time.

    Raises DaqpSourceError naming the package, the version and, for a bad archive, the expected
    and the found checksum.
    """
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    found = _sources_in(root / "csrc")
    if found is not None:
        return found
    root.mkdir(parents=True, exist_ok=True)
    archive = root / SDIST_NAME
    if not archive.exists() or _sha256(archive) != SDIST_SHA256:
        _download(root)
    digest = _sha256(archive)
    if digest != SDIST_SHA256:
        raise DaqpSourceError(f"{SDIST_NAME} ({PACKAGE} {VERSION}): sha256 expected {SDIST_SHA256}, "
                              f"found {digest} ({archive})")
    _unpack(archive, root)
    found = _sources_in(root / "csrc")
    if found is None:
        raise DaqpSourceError(f"{SDIST_NAME} ({PACKAGE} {VERSION}): no csrc/src and csrc/include with "
                              f"{', '.join(C_FILES)} in the archive")
    return found


def _sources_in(csrc: Path) -> DaqpSources | None:
    files = tuple(csrc / "src" / name for name in C_FILES)
    include = csrc / "include"
    if not all(f.is_file() for f in files) or not (include / "api.h").is_file():
        return None
    return DaqpSources(c_files=files, include_dirs=(include,), license=csrc / "LICENSE")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _download(root: Path) -> None:
    """``pip download`` of the sdist into ``root`` (isolated build first, see the module docstring)."""
    base = [sys.executable, "-m", "pip", "download", f"{PACKAGE}=={VERSION}", "--no-deps", "--no-binary", PACKAGE,
            "--disable-pip-version-check", "--quiet"]
    errors = []
    for extra in ([], ["--no-build-isolation"]):
        with tempfile.TemporaryDirectory(dir=root) as tmp:
            try:
                done = subprocess.run([*base, *extra, "-d", tmp], capture_output=True, text=True,
                                      timeout=PIP_TIMEOUT_S, env={**os.environ, "PIP_NO_INPUT": "1"})
            except (OSError, subprocess.TimeoutExpired) as exc:
                errors.append(f"{' '.join(extra) or 'isolated'}: {exc}")
                continue
            got = Path(tmp) / SDIST_NAME
            if done.returncode == 0 and got.is_file():
                os.replace(got, root / SDIST_NAME)
                return
            errors.append(f"{' '.join(extra) or 'isolated'}: pip exit {done.returncode}: "
                          f"{done.stderr.strip()[-400:]}")
    raise DaqpSourceError(f"pip download of {PACKAGE}=={VERSION} (sdist) failed: " + " | ".join(errors))


def _unpack(archive: Path, root: Path) -> None:
    """Only csrc/src/*.c, csrc/include/*.h and LICENSE, into ``root``/csrc (renamed into place)."""
    prefix = f"{PACKAGE}-{VERSION}/"
    wanted = {f"{prefix}csrc/src/{name}": f"src/{name}" for name in C_FILES}
    wanted[f"{prefix}LICENSE"] = "LICENSE"
    with tempfile.TemporaryDirectory(dir=root) as tmp:
        out = Path(tmp) / "csrc"
        with tarfile.open(archive, "r:gz") as tar:
            for member in tar.getmembers():
                target = wanted.get(member.name)
                if target is None and member.name.startswith(f"{prefix}csrc/include/") and member.name.endswith(".h"):
                    target = "include/" + member.name.rsplit("/", 1)[1]
                if target is None or not member.isfile():
                    continue
                dest = out / target
                dest.parent.mkdir(parents=True, exist_ok=True)
                src = tar.extractfile(member)
                assert src is not None
                dest.write_bytes(src.read())
        final = root / "csrc"
        if final.exists():
            shutil.rmtree(final)
        os.replace(out, final)
