"""What an FMU brings into the one interpreter all Python FMUs of a process share, and the check
that two FMUs do not bring different code under one module name.

Each FMU built here records a digest of every module it bundles (and the pythonfmu version) in
``resources/bundle.json`` (:class:`BundleManifest`); the master compares these across the
components of a system and against what this process has already imported, and refuses a
conflict with a :class:`~cosim.core.errors.BundleConflictError` listing every clash (the first
copy of a module imported wins silently otherwise). Identical copies are fine.
"""

from __future__ import annotations

import hashlib
import json
import sys
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Sequence

from cosim.core.errors import BundleConflictError


#: Name of the bundle manifest inside ``resources/``.
MANIFEST_NAME = "bundle.json"


@dataclass(frozen=True, kw_only=True)
class BundleManifest:
    """``resources/bundle.json``: digests of the code an FMU brings into the shared interpreter."""

    model_identifier: str
    script_module: str
    modules: Mapping[str, str]  # top-level module/package name -> sha256 of its bundled files
    pythonfmu_version: str


def skip_name(name: str) -> bool:
    """Files and folders never bundled nor digested: caches, hidden files, other FMU wrappers, and
    the native controller's C sources (``fmu_controller/native``: compiled into
    TendonMpcNative.fmu, never run by a Python FMU, so editing them leaves those FMUs current)."""
    return (name == "__pycache__" or name.startswith(".") or name.endswith(".pyc")
            or name.endswith("_fmu.py") or name == "native")


def _iter_files(path: Path) -> Iterator[Path]:
    if path.is_file():
        yield path
        return
    for entry in sorted(path.iterdir()):
        if skip_name(entry.name):
            continue
        if entry.is_dir():
            yield from _iter_files(entry)
        elif entry.is_file():
            yield entry


#: Folders a stage hook generates inside a package (compiled libraries): derived from the code,
#: so not part of its digest, neither in the manifest nor when an extracted copy is digested.
GENERATED_DIRS = frozenset({"compiled"})


def tree_digest(path: Path) -> str:
    """sha256 over the relative names and bytes of the code bundled from ``path`` (file or dir),
    generated folders (:data:`GENERATED_DIRS`) left out."""
    h = hashlib.sha256()
    base = path if path.is_dir() else path.parent
    for f in _iter_files(path):
        if GENERATED_DIRS.intersection(f.relative_to(base).parts[:-1]):
            continue
        h.update(f.relative_to(base).as_posix().encode() + b"\0")
        h.update(f.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def read_bundle_manifest(fmu: Path) -> BundleManifest | None:
    """The manifest of an FMU built here, or None for an FMU without one (built elsewhere)."""
    with zipfile.ZipFile(fmu) as zf:
        try:
            raw = json.loads(zf.read(f"resources/{MANIFEST_NAME}"))
        except KeyError:
            return None
    return BundleManifest(model_identifier=raw["model_identifier"], script_module=raw["script_module"],
                          modules=dict(raw["modules"]), pythonfmu_version=raw["pythonfmu_version"])


def _imported_digest(name: str) -> str | None:
    """Digest of module ``name`` as already imported in this process, if its files still exist."""
    mod = sys.modules.get(name)
    if mod is None:
        # A subpackage (cosim.hil) not imported yet, of a parent that is: the FMU's import of it
        # would find the parent's copy, not the bundled one, so that copy is what counts.
        parent, _, child = name.rpartition(".")
        parent_mod = sys.modules.get(parent) if parent else None
        for folder in list(getattr(parent_mod, "__path__", []) or []):
            if (Path(folder) / child / "__init__.py").is_file():
                return tree_digest(Path(folder) / child)
        return None
    paths = list(getattr(mod, "__path__", []) or [])
    src = Path(paths[0]) if paths else (Path(mod.__file__) if getattr(mod, "__file__", None) else None)
    if src is None or not src.exists():
        return None
    return tree_digest(src)


def check_bundle_conflicts(manifests: Sequence[tuple[str, BundleManifest]],
                           loaded: Mapping[str, tuple[str, str]]) -> None:
    """Refuse FMUs whose bundled code would be shadowed in the shared interpreter.

    Args:
        manifests: ``(component name, manifest)`` of every FMU about to be loaded.
        loaded: ``{module: (digest, origin)}`` of modules FMUs already brought into this process.

    Raises:
        BundleConflictError: listing every module with two different contents.
    """
    seen: dict[str, tuple[str, str]] = dict(loaded)
    problems: list[str] = []
    pfmu: dict[str, str] = {}
    for component, man in manifests:
        pfmu.setdefault(man.pythonfmu_version, component)
        for module, digest in man.modules.items():
            if module in seen:
                other_digest, origin = seen[module]
                if other_digest != digest:
                    problems.append(f"module {module!r}: component {component!r} "
                                    f"({man.model_identifier}.fmu) bundles a different version "
                                    f"than {origin}")
                continue
            imported = _imported_digest(module)
            if imported is not None and imported != digest:
                where = (getattr(sys.modules.get(module), "__file__", None)  # not imported yet: its parent's
                         or f"the folder of the imported package {module.rpartition('.')[0]!r}")
                problems.append(f"module {module!r}: component {component!r} "
                                f"({man.model_identifier}.fmu) bundles a different version than "
                                f"the one this process already imported from {where}")
            seen[module] = (digest, f"component {component!r} ({man.model_identifier}.fmu)")
    if len(pfmu) > 1:
        problems.append(f"pythonfmu versions differ between components: {pfmu}")
    if problems:
        raise BundleConflictError(
            "FMUs share one interpreter, so the first copy of a module wins and the others would "
            "silently run it; rebuild the FMUs from one tree or run them in separate processes:\n  "
            + "\n  ".join(problems))

