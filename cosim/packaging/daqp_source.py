"""DAQP's C sources for the native controller: the pinned version 0.11.0, vendored in the tree.

The native FMU compiles DAQP in, the same version the Python controller calls through the daqp
package, so both solve the same QP with the same code. The sources live in
``fmu_controller/native/vendor/daqp`` (its README says where they come from): a build needs no
network and no package index, and a clean clone builds what CI tests. They are vendored rather
than fetched and checked because the fetch was the build's only use of the network (an sdist
download whose metadata step pulls Cython into a throwaway environment), while the files
compiled are 290 kB of text (76 kB compressed). ``SHA256SUMS`` beside them records every file's
digest; :func:`daqp_sources` checks them, so an edited copy is an error, not a different solver.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

PACKAGE = "daqp"
VERSION = "0.11.0"
#: The vendored copy (sources, headers, LICENSE, SHA256SUMS).
VENDOR_DIR = Path(__file__).resolve().parents[2] / "fmu_controller" / "native" / "vendor" / PACKAGE
DIGESTS_FILE = "SHA256SUMS"
#: The C files the daqp extension module is built from (its setup.py), in src.
C_FILES: tuple[str, ...] = ("api.c", "avi.c", "auxiliary.c", "bnb.c", "daqp.c", "daqp_prox.c", "eq_elim.c",
                            "factorization.c", "hierarchical.c", "presolve.c", "utils.c")
#: The flags its setup.py compiles them with: the native build uses the same, so DAQP's
#: arithmetic (reassociated sums included) is the one the Python package runs.
DAQP_FLAGS: tuple[str, ...] = ("-O3", "-DPROFILING", "-fassociative-math", "-fno-signed-zeros",
                               "-fno-trapping-math")


class DaqpSourceError(RuntimeError):
    """The vendored sources are incomplete or differ from their recorded digests."""


@dataclass(frozen=True)
class DaqpSources:
    """Absolute paths of DAQP's C files and its include directory (plus the LICENSE it ships)."""

    c_files: tuple[Path, ...]
    include_dirs: tuple[Path, ...]
    license: Path


def recorded_digests(root: Path = VENDOR_DIR) -> dict[str, str]:
    """``relative path -> sha256`` as ``root``/SHA256SUMS records them (``sha256sum``'s format)."""
    listing = Path(root) / DIGESTS_FILE
    try:
        lines = listing.read_text().splitlines()
    except OSError as exc:
        raise DaqpSourceError(f"{PACKAGE} {VERSION}: the digest list {listing} cannot be read: {exc}") from exc
    digests = {}
    for number, line in enumerate(lines, 1):
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64 or not name:
            raise DaqpSourceError(f"{listing} line {number}: expected '<sha256>  <path>', got {line!r}")
        digests[name] = digest
    return digests


def daqp_sources(root: Path = VENDOR_DIR) -> DaqpSources:
    """The vendored sources under ``root``, every file checked against ``root``/SHA256SUMS.

    Raises DaqpSourceError naming the file: a C file of :data:`C_FILES`, a header or the LICENSE
    missing, not in the digest list, or with another digest than the recorded one.
    """
    root = Path(root)
    digests = recorded_digests(root)
    files = tuple(root / "src" / name for name in C_FILES)
    license_file = root / "LICENSE"
    wanted = [*files, license_file, *sorted((root / "include").glob("*.h"))]
    if not (root / "include" / "api.h").is_file():
        raise DaqpSourceError(f"{PACKAGE} {VERSION}: no include/api.h in {root}")
    for path in wanted:
        name = path.relative_to(root).as_posix()
        if name not in digests:
            raise DaqpSourceError(f"{PACKAGE} {VERSION}: {name} is not listed in {root / DIGESTS_FILE}")
        if not path.is_file():
            raise DaqpSourceError(f"{PACKAGE} {VERSION}: {name} is missing from {root}")
        found = hashlib.sha256(path.read_bytes()).hexdigest()
        if found != digests[name]:
            raise DaqpSourceError(f"{PACKAGE} {VERSION}: {name}: sha256 expected {digests[name]}, found {found} "
                                  f"(the vendored copy was edited; see {root / 'README.md'})")
    return DaqpSources(c_files=files, include_dirs=(root / "include",), license=license_file)
