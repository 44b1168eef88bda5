"""Building the project's FMUs with pythonfmu and making their modelDescription.xml honest.

Each FMU is one :class:`FmuSpec` in :data:`REGISTRY`: its model identifier, the wrapper script,
callables returning the unit of every Real variable and what every output depends on, and the
packages to bundle. Adding an FMU is one entry::

    FmuSpec(name="TendonMpc", script="fmu_controller/tendon_mpc_fmu.py",
            table="fmu_controller.controller_spec",
            dependencies=from_spec("fmu_controller.controller_spec", "output_dependencies"),
            packages=("plant_models", "fmu_controller"))

``table`` names the module whose ``VARIABLES`` (a tuple of
:class:`~plant_models.variable_spec.VariableSpec`, the wrapper registers exactly these) gives every
Real variable's unit; ``docs/variables.md`` is written from the same tables.

Bundling: every package listed is copied (without ``__pycache__`` and ``*_fmu.py`` wrappers) into
the FMU's ``resources/`` folder, which pythonfmu puts first on ``sys.path`` when it instantiates
the FMU, so the FMU runs on a host that has only numpy/casadi/pythonfmu installed.

One interpreter, one ``sys.modules``: all pythonfmu FMUs in a process share them, so two FMUs
that bundle ``plant_models`` at different versions cannot both run their own copy; the first one
imported wins silently. Decision: each FMU records a digest of every module it bundles (and the
pythonfmu version) in ``resources/bundle.json``; the master compares these across the components
of a system and against what this process has already imported, and refuses a conflict with a
:class:`~cosim.core.errors.BundleConflictError` listing every clash. Identical copies are fine (the
plant and the controller both bundle the same ``plant_models`` when built from one tree).

Post-processing: the modelDescription is made to pass ``fmpy validate`` (units, variabilities,
model structure, fixed step) by :mod:`cosim.packaging.model_description`.

Native library: pythonfmu's is replaced by :mod:`cosim.packaging.fmu_binary`'s (compiled here; pythonfmu's
crashes importers at unload and exit). ``bundle.json`` says which one an FMU carries. Only
``binaries/linux64`` ships: pythonfmu's stock win64 DLL is left out (no binary for a platform
the FMU was never run on, and the controller's resources hold Linux-only compiled code).

Non-Python hosts: the FMU's native library does not link libpython; a C importer needs
``LD_PRELOAD=<libpython3.11.so>`` and ``PYTHONPATH`` pointing at numpy/casadi/pythonfmu.
"""

from __future__ import annotations

import contextlib
import datetime
import importlib
import json
import logging
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

from cosim.core.bundles import MANIFEST_NAME, read_bundle_manifest, skip_name, tree_digest
from cosim.core.errors import BuildError
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.packaging.fmu_binary import PLATFORM
# STEP_S, UNITS, UnitSpec and rewrite_model_description stay importable from here (this module's API)
from cosim.packaging.model_description import (STEP_S, UNITS, UnitSpec, model_identifier,  # noqa: F401
                                               postprocess_model_description, rewrite_model_description)
from plant_models.variable_spec import VariableSpec, units_of

log = logging.getLogger(__name__)


def from_spec(module: str, function: str) -> Callable[[], Mapping[str, Any]]:
    """A callable that imports ``module`` only when called (``cosim run`` never needs it) and
    returns ``function()``: ``{variable name: unit}`` for at least every Real variable
    (``FmuSpec.units``), or ``{output name: Dependencies}`` for every output (``FmuSpec.dependencies``).
    """

    def load() -> Mapping[str, Any]:
        return getattr(importlib.import_module(module), function)()

    load.__qualname__ = f"from_spec({module}:{function})"
    return load


def hook_from(module: str, function: str) -> Callable[[Path], Any]:
    """A hook that imports ``module`` only when called: ``function(path)`` (a staging hook gets the
    staged package's folder, ``generated_outdated`` the built FMU), its result returned."""

    def run(staged: Path) -> Any:
        return getattr(importlib.import_module(module), function)(staged)

    run.__qualname__ = f"hook_from({module}:{function})"
    return run


@dataclass(frozen=True, kw_only=True)
class FmuSpec:
    """A registered FMU.

    Attributes:
        name: model identifier = FMU file stem = the pythonfmu class's ``modelName``.
        script: the wrapper script (path relative to ``root``); its file name must be unique
            across all FMUs (it becomes a top-level module of the shared interpreter).
        table: the module whose ``VARIABLES`` the wrapper registers; the units come from it.
        units: instead of ``table`` (an FMU without a variable table, e.g. a test fixture): callable
            returning ``{variable: unit}``. Every Real needs a unit from :data:`UNITS`.
        dependencies: callable returning ``{output: Dependencies}`` for every output (see
            :mod:`plant_models.model_structure`); None: the FMI defaults described in the module
            docstring.
        packages: package directories (relative to ``root``) bundled as resource folders. A
            subpackage (``"cosim/hil"``) is bundled at the same place with only its parents'
            ``__init__.py`` around it, and recorded in the manifest under its dotted name
            (``cosim.hil``): the parents' other modules are neither bundled nor digested.
        resources: extra files or directories bundled next to them.
        stage_hooks: ``{package name: hook}``; each hook gets the staged copy of that package and
            may add files generated from its code (not part of the package's digest).
        generated_outdated: callable taking the built FMU: whether what a hook generated from
            files outside the bundled code (the controller core, from its C) is outdated.
        root: the directory relative paths start from (the repository by default).
    """

    name: str
    script: Path | str
    table: str | None = None
    units: Callable[[], Mapping[str, str]] | None = None
    dependencies: Callable[[], Mapping[str, Any]] | None = None
    packages: tuple[Path | str, ...] = ()
    resources: tuple[Path | str, ...] = ()
    stage_hooks: Mapping[str, Callable[[Path], None]] = field(default_factory=dict)
    generated_outdated: Callable[[Path], bool] | None = None
    root: Path = field(default=REPO_ROOT)

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"FmuSpec.name: expected an identifier, got {self.name!r}")
        if not str(self.script).endswith("_fmu.py"):
            raise ValueError(f"FmuSpec.script: expected a '*_fmu.py' wrapper, got {self.script!r}")
        if (self.table is None) == (self.units is None):
            raise ValueError(f"FmuSpec {self.name}: expected exactly one of table and units, got "
                             f"table={self.table!r}, units={self.units!r}")

    def variables(self) -> tuple[VariableSpec, ...]:
        """The FMU's variable table (imported only when asked: ``cosim run`` never needs it)."""
        if self.table is None:
            raise ValueError(f"FmuSpec {self.name}: has no variable table, only units")
        return tuple(importlib.import_module(self.table).VARIABLES)

    def unit_map(self) -> dict[str, str]:
        """``{variable: unit}`` for at least every Real variable."""
        return dict(self.units()) if self.units is not None else units_of(self.variables())

    @property
    def script_path(self) -> Path:
        return (self.root / self.script).resolve()

    @property
    def package_paths(self) -> tuple[Path, ...]:
        return tuple((self.root / p).resolve() for p in self.packages)

    @property
    def package_modules(self) -> tuple[tuple[str, Path], ...]:
        """``(dotted module name, source directory)`` of every bundled package."""
        return tuple((Path(p).as_posix().strip("/").replace("/", "."), (self.root / p).resolve())
                     for p in self.packages)

    @property
    def resource_paths(self) -> tuple[Path, ...]:
        return tuple((self.root / p).resolve() for p in self.resources)


#: Every FMU ``python -m cosim build`` knows. One entry per FMU; a missing script is a BuildError.
REGISTRY: tuple[FmuSpec, ...] = (
    FmuSpec(name="MicroIgesPlant", script="plant_models/micro_iges_plant_fmu.py",
            table="plant_models.plant_spec",
            dependencies=from_spec("plant_models.plant_spec", "output_dependencies"),
            packages=("plant_models",)),
    FmuSpec(name="TendonMpc", script="fmu_controller/tendon_mpc_fmu.py",
            table="fmu_controller.controller_spec",
            dependencies=from_spec("fmu_controller.controller_spec", "output_dependencies"),
            packages=("plant_models", "fmu_controller"),
            # its step is the C controller core, built from fmu_controller/native into the package
            stage_hooks={"fmu_controller": hook_from("cosim.packaging.core_library", "bundle_core")},
            generated_outdated=hook_from("cosim.packaging.core_library", "core_outdated")),
    # cosim.hil alone (with an empty cosim/__init__.py around it): editing the rest of cosim
    # leaves this FMU's digests, and so the master's shared-module check, unchanged.
    FmuSpec(name="HilAdapter", script="cosim/hil/adapter_fmu.py",
            table="cosim.hil.spec",
            dependencies=from_spec("cosim.hil.spec", "output_dependencies"),
            packages=("plant_models", "cosim/hil")),
)


@dataclass(frozen=True, kw_only=True)
class BuildOutcome:
    """What building one registered FMU gave: the file and its validation problems. ``skipped``:
    set (with ``path`` None) only by a caller that carries on after a BuildError (cosim.paper.demo), why
    the FMU was not built."""

    name: str
    path: Path | None
    problems: tuple[str, ...] = ()
    skipped: str | None = None


# --- bundling -------------------------------------------------------------------------------------


def _copy_filtered(src: Path, dst: Path) -> None:
    if src.is_file():
        shutil.copy2(src, dst)
        return
    shutil.copytree(src, dst, ignore=lambda _d, names: [n for n in names if skip_name(n)])


def _pythonfmu_version() -> str:
    from pythonfmu import __version__

    return str(__version__)


@contextlib.contextmanager
def _import_state_restored(script_module: str, package_names: Sequence[str]) -> Iterator[None]:
    """Undo what pythonfmu's builder leaves behind: its sys.path entry and the script's import.

    The builder inserts the script's folder into ``sys.path`` and imports the script (and so the
    packages it imports) into this process. Left there, a later FMU load in the same process
    would reuse these modules instead of the bundled copies. Only modules new since entry are
    removed, so nothing another part of the process holds is replaced.
    """
    saved_path = list(sys.path)
    before = set(sys.modules)
    try:
        yield
    finally:
        sys.path[:] = saved_path
        prefixes = tuple(package_names)
        for name in set(sys.modules) - before:
            top = name.split(".")[0]
            if top == script_module or any(name == p or name.startswith(p + ".") for p in prefixes):
                del sys.modules[name]


def build_fmu(spec: FmuSpec, out_dir: Path) -> BuildOutcome:
    """Build ``spec`` into ``out_dir/<name>.fmu``, post-process and validate it.

    Returns the outcome with fmpy's validation problems (empty when valid). Raises
    :class:`BuildError` when the script is missing, the class's modelName differs from
    ``spec.name``, or a Real variable lacks a known unit.
    """
    script = spec.script_path
    if not script.is_file():
        raise BuildError(f"{spec.name}: script {script} does not exist")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    units = spec.unit_map()
    dependencies = dict(spec.dependencies()) if spec.dependencies is not None else None
    with tempfile.TemporaryDirectory(prefix=f"cosim_build_{spec.name}_") as tmp:
        stage = Path(tmp) / "stage"
        stage.mkdir()
        modules, project_files = _stage_bundle(spec, stage)
        native = _native_library(spec.name)
        project_files.append(_write_manifest(spec, stage, modules, native))
        built = _pythonfmu_build(spec, Path(tmp) / f"{spec.name}.fmu", project_files)
        replace = {f"binaries/{PLATFORM}/{spec.name}.so": native.read_bytes()} if native is not None else {}
        # Only the platform the FMU runs on: pythonfmu also ships its own win64 DLL, but the
        # resources hold Linux-only code (the controller's compiled .so files) and the FMU is run
        # and tested with our library on linux64 only (tests/cosim/test_fmu_platforms.py).
        postprocess_model_description(built, units, dependencies, replace=replace, binaries=(PLATFORM,))
        target = out_dir / f"{spec.name}.fmu"
        shutil.move(str(built), str(target))  # whole file at once: no half-written FMU in out_dir
    problems = tuple(validate(target))
    log.info("built %s (%d validation problems)", target, len(problems))
    return BuildOutcome(name=spec.name, path=target, problems=problems)


def _stage_bundle(spec: FmuSpec, stage: Path) -> tuple[dict[str, str], list[Path]]:
    """Copy the packages (run their stage hooks) and resources of ``spec`` into ``stage``.

    Returns ``({module name: digest}`` of the script and every bundled package, the staged top
    folders and files to hand pythonfmu as project files). Raises BuildError for a package
    without ``__init__.py`` (a subpackage's parents included) or a missing resource.
    """
    script = spec.script_path
    project_files: list[Path] = []
    modules: dict[str, str] = {script.stem: tree_digest(script)}
    for dotted, pkg in spec.package_modules:
        if not (pkg / "__init__.py").is_file():
            raise BuildError(f"{spec.name}: package {pkg} is not a package (no __init__.py)")
        parts = dotted.split(".")
        staged = stage.joinpath(*parts)
        for depth in range(1, len(parts)):  # a subpackage: its parents' __init__.py only
            parent_src = spec.root.joinpath(*parts[:depth]) / "__init__.py"
            if not parent_src.is_file():
                raise BuildError(f"{spec.name}: {parent_src.parent} is not a package (no __init__.py)")
            stage.joinpath(*parts[:depth]).mkdir(exist_ok=True)
            shutil.copy2(parent_src, stage.joinpath(*parts[:depth]) / "__init__.py")
        _copy_filtered(pkg, staged)
        if pkg.name in spec.stage_hooks:
            spec.stage_hooks[pkg.name](staged)
        modules[dotted] = tree_digest(staged)  # the code: GENERATED_DIRS left out
        if stage / parts[0] not in project_files:
            project_files.append(stage / parts[0])
    for res in spec.resource_paths:
        if not res.exists():
            raise BuildError(f"{spec.name}: resource {res} does not exist")
        _copy_filtered(res, stage / res.name)
        project_files.append(stage / res.name)
    return modules, project_files


def _write_manifest(spec: FmuSpec, stage: Path, modules: Mapping[str, str], native: Path | None) -> Path:
    """Write ``bundle.json`` (digests, native library, pythonfmu version, build time) into
    ``stage``; returns its path."""
    manifest = {"model_identifier": spec.name, "script_module": spec.script_path.stem,
                "native_library": native.name if native is not None else "pythonfmu",
                "modules": modules, "pythonfmu_version": _pythonfmu_version(),
                "built_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    path = stage / MANIFEST_NAME
    path.write_text(json.dumps(manifest, indent=1, sort_keys=True))
    return path


def _pythonfmu_build(spec: FmuSpec, dest: Path, project_files: Sequence[Path]) -> Path:
    """pythonfmu's build of ``spec``'s script into ``dest`` (this process's import state restored
    afterwards); raises BuildError when the script's modelName is not ``spec.name``."""
    from pythonfmu.builder import FmuBuilder

    script = spec.script_path
    with _import_state_restored(script.stem, [name for name, _ in spec.package_modules]):
        built = FmuBuilder.build_FMU(script, dest=dest, project_files=project_files,
                                     canHandleVariableCommunicationStepSize=False)
    md_name = model_identifier(Path(built))
    if md_name != spec.name:
        raise BuildError(f"{spec.name}: the script's class has modelName {md_name!r}, "
                         f"expected {spec.name!r} (FMU file stem and binary name must agree)")
    return Path(built)


def build_all(out_dir: Path = DEFAULT_FMU_DIR, specs: Sequence[FmuSpec] = REGISTRY) -> list[BuildOutcome]:
    """Build every FMU of ``specs``, in order. Raises :class:`BuildError` as :func:`build_fmu`
    does, a missing script included."""
    return [build_fmu(spec, out_dir) for spec in specs]


# --- native library and validation ---------------------------------------------------------------


def _native_library(model_identifier: str) -> Path | None:
    """Our slave library for ``model_identifier`` (:mod:`cosim.packaging.fmu_binary`), or None when it cannot
    be compiled here: the FMU then keeps pythonfmu's library, with a warning (it crashes C hosts
    at exit, see cosim/packaging/fmu_binary/fmi2_pyslave.c)."""
    from cosim.packaging.fmu_binary import NativeBuildError, build_slave_library

    try:
        return build_slave_library(model_identifier)
    except NativeBuildError as exc:
        log.warning("%s keeps pythonfmu's native library (it crashes C importers at exit): %s",
                    model_identifier, exc)
        return None


def validate(fmu: Path) -> list[str]:
    """fmpy's validation problems for ``fmu`` (schema, model structure, units); empty = valid."""
    from fmpy.validation import validate_fmu

    return list(validate_fmu(str(fmu)))


def check_dir(directory: Path = DEFAULT_FMU_DIR) -> dict[Path, list[str]]:
    """Validate every ``*.fmu`` in ``directory``: ``{path: problems}``, sorted by name."""
    directory = Path(directory)
    if not directory.is_dir():
        raise BuildError(f"FMU directory {directory} does not exist (run 'python -m cosim build')")
    return {p: validate(p) for p in sorted(directory.glob("*.fmu"))}


# --- bundle manifests and conflicts --------------------------------------------------------------


def outdated(directory: Path = DEFAULT_FMU_DIR, specs: Sequence[FmuSpec] = REGISTRY) -> list[str]:
    """Names of the registered FMUs in ``directory`` that are missing or were built from other code
    than this tree's (their manifest's digests differ from the sources')."""
    out = []
    for spec in specs:
        fmu = Path(directory) / f"{spec.name}.fmu"
        manifest = read_bundle_manifest(fmu) if fmu.is_file() else None
        sources = {spec.script_path.stem: tree_digest(spec.script_path)}
        sources.update({name: tree_digest(pkg) for name, pkg in spec.package_modules})
        if manifest is None or dict(manifest.modules) != sources or (
                spec.generated_outdated is not None and spec.generated_outdated(fmu)):
            out.append(spec.name)
    return out


