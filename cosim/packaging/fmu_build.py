"""Building the project's FMUs with pythonfmu and making their modelDescription.xml honest.

Each FMU is one :class:`FmuSpec` in :data:`REGISTRY`: its model identifier, the wrapper script,
callables returning the unit of every Real variable and what every output depends on, and the
packages to bundle. Adding an FMU is one entry::

    FmuSpec(name="TendonMpc", script="fmu_controller/tendon_mpc_fmu.py",
            units=from_spec("fmu_controller.controller_spec", "variable_units"),
            dependencies=from_spec("fmu_controller.controller_spec", "output_dependencies"),
            packages=("plant_models", "fmu_controller"))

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

Post-processing (pythonfmu's stock output fails ``fmpy validate``): UnitDefinitions and one
TypeDefinition per unit, ``unit``/``declaredType`` on every Real, ``variability="discrete"`` for
Integer/Boolean inputs/outputs/locals, ModelStructure with Outputs and InitialUnknowns whose
``dependencies`` are the ones the FMU's variable spec declares (:mod:`plant_models.model_structure`:
no output feeds through from an input within a step; at initialization each lists the inputs and
parameters ``exitInitializationMode`` reads for it), ``canHandleVariableCommunicationStepSize="false"``
and DefaultExperiment stepSize 0.01 s. An FMU that declares no dependencies gets ``dependencies=""``
on its Outputs and none on its InitialUnknowns (FMI 2.0: every known).

Native library: pythonfmu's is replaced by :mod:`cosim.packaging.fmu_binary`'s (compiled here; pythonfmu's
crashes importers at unload and exit). ``bundle.json`` says which one an FMU carries.

Non-Python hosts: the FMU's native library does not link libpython; a C importer needs
``LD_PRELOAD=<libpython3.11.so>`` and ``PYTHONPATH`` pointing at numpy/casadi/pythonfmu.
"""

from __future__ import annotations

import contextlib
import datetime
import importlib
import json
import logging
import os
import shutil
import sys
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

from cosim.core.bundles import MANIFEST_NAME, read_bundle_manifest, skip_name, tree_digest
from cosim.core.errors import BuildError
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from plant_models import params as P
from cosim.packaging.fmu_binary import PLATFORM

log = logging.getLogger(__name__)

#: Communication step written to every DefaultExperiment (the paper's 10 ms sampling).
STEP_S = P.STEP_S


@dataclass(frozen=True, kw_only=True)
class UnitSpec:
    """One FMI unit: its SI base-unit exponents and factor, and the TypeDefinition naming it."""

    type_name: str
    quantity: str
    exponents: Mapping[str, int]
    factor: float = 1.0


#: Every unit an FMU of this project may declare (FMI 2.0 BaseUnit exponents).
UNITS: Mapping[str, UnitSpec] = {
    "rad": UnitSpec(type_name="Angle", quantity="Angle", exponents={"rad": 1}),
    "rad/s": UnitSpec(type_name="AngularVelocity", quantity="AngularVelocity",
                      exponents={"rad": 1, "s": -1}),
    "rad/s2": UnitSpec(type_name="AngularAcceleration", quantity="AngularAcceleration",
                       exponents={"rad": 1, "s": -2}),
    "m": UnitSpec(type_name="Length", quantity="Length", exponents={"m": 1}),
    "mN.m": UnitSpec(type_name="Torque", quantity="Torque", exponents={"kg": 1, "m": 2, "s": -2},
                     factor=1e-3),
    "s": UnitSpec(type_name="Time", quantity="Time", exponents={"s": 1}),
    "ms": UnitSpec(type_name="Time_ms", quantity="Time", exponents={"s": 1}, factor=1e-3),
    "us": UnitSpec(type_name="Time_us", quantity="Time", exponents={"s": 1}, factor=1e-6),
    "1": UnitSpec(type_name="Dimensionless", quantity="Dimensionless", exponents={}),
}


def from_spec(module: str, function: str) -> Callable[[], Mapping[str, Any]]:
    """A callable that imports ``module`` only when called (``cosim run`` never needs it) and
    returns ``function()``: ``{variable name: unit}`` for at least every Real variable
    (``FmuSpec.units``), or ``{output name: Dependencies}`` for every output (``FmuSpec.dependencies``).
    """

    def load() -> Mapping[str, Any]:
        return getattr(importlib.import_module(module), function)()

    load.__qualname__ = f"from_spec({module}:{function})"
    return load


def hook_from(module: str, function: str) -> Callable[[Path], None]:
    """A staging hook that imports ``module`` only when called: ``function(staged_package_dir)``."""

    def run(staged: Path) -> None:
        getattr(importlib.import_module(module), function)(staged)

    run.__qualname__ = f"hook_from({module}:{function})"
    return run


@dataclass(frozen=True, kw_only=True)
class FmuSpec:
    """A registered FMU.

    Attributes:
        name: model identifier = FMU file stem = the pythonfmu class's ``modelName``.
        script: the wrapper script (path relative to ``root``); its file name must be unique
            across all FMUs (it becomes a top-level module of the shared interpreter).
        units: callable returning ``{variable: unit}``; every Real needs one from :data:`UNITS`.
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
        root: the directory relative paths start from (the repository by default).
    """

    name: str
    script: Path | str
    units: Callable[[], Mapping[str, str]]
    dependencies: Callable[[], Mapping[str, Any]] | None = None
    packages: tuple[Path | str, ...] = ()
    resources: tuple[Path | str, ...] = ()
    stage_hooks: Mapping[str, Callable[[Path], None]] = field(default_factory=dict)
    root: Path = field(default=REPO_ROOT)

    def __post_init__(self) -> None:
        if not self.name.isidentifier():
            raise ValueError(f"FmuSpec.name: expected an identifier, got {self.name!r}")
        if not str(self.script).endswith("_fmu.py"):
            raise ValueError(f"FmuSpec.script: expected a '*_fmu.py' wrapper, got {self.script!r}")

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
            units=from_spec("plant_models.plant_spec", "variable_units"),
            dependencies=from_spec("plant_models.plant_spec", "output_dependencies"),
            packages=("plant_models",)),
    FmuSpec(name="TendonMpc", script="fmu_controller/tendon_mpc_fmu.py",
            units=from_spec("fmu_controller.controller_spec", "variable_units"),
            dependencies=from_spec("fmu_controller.controller_spec", "output_dependencies"),
            packages=("plant_models", "fmu_controller"),
            # the compiled per-step functions ride along: the FMU runs compiled without a compiler
            stage_hooks={"fmu_controller": hook_from("fmu_controller.mpc", "bundle_compiled")}),
    # cosim.hil alone (with an empty cosim/__init__.py around it): editing the rest of cosim
    # leaves this FMU's digests, and so the master's shared-module check, unchanged.
    FmuSpec(name="HilAdapter", script="cosim/hil/adapter_fmu.py",
            units=from_spec("cosim.hil.spec", "variable_units"),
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
    from pythonfmu.builder import FmuBuilder

    script = spec.script_path
    if not script.is_file():
        raise BuildError(f"{spec.name}: script {script} does not exist")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    units = dict(spec.units())
    dependencies = dict(spec.dependencies()) if spec.dependencies is not None else None
    with tempfile.TemporaryDirectory(prefix=f"cosim_build_{spec.name}_") as tmp:
        stage = Path(tmp) / "stage"
        stage.mkdir()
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
        native = _native_library(spec.name)
        manifest = {"model_identifier": spec.name, "script_module": script.stem,
                    "native_library": native.name if native is not None else "pythonfmu",
                    "modules": modules, "pythonfmu_version": _pythonfmu_version(),
                    "built_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        (stage / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1, sort_keys=True))
        project_files.append(stage / MANIFEST_NAME)

        tmp_fmu = Path(tmp) / f"{spec.name}.fmu"
        with _import_state_restored(script.stem, [name for name, _ in spec.package_modules]):
            built = FmuBuilder.build_FMU(script, dest=tmp_fmu, project_files=project_files,
                                         canHandleVariableCommunicationStepSize=False)
        md_name = _model_identifier(Path(built))
        if md_name != spec.name:
            raise BuildError(f"{spec.name}: the script's class has modelName {md_name!r}, "
                             f"expected {spec.name!r} (FMU file stem and binary name must agree)")
        replace = {f"binaries/{PLATFORM}/{spec.name}.so": native.read_bytes()} if native is not None else {}
        postprocess_model_description(Path(built), units, dependencies, replace=replace)
        target = out_dir / f"{spec.name}.fmu"
        shutil.move(str(built), str(target))  # whole file at once: no half-written FMU in out_dir
    problems = tuple(validate(target))
    log.info("built %s (%d validation problems)", target, len(problems))
    return BuildOutcome(name=spec.name, path=target, problems=problems)


def build_all(out_dir: Path = DEFAULT_FMU_DIR, specs: Sequence[FmuSpec] = REGISTRY) -> list[BuildOutcome]:
    """Build every FMU of ``specs``, in order. Raises :class:`BuildError` as :func:`build_fmu`
    does, a missing script included."""
    return [build_fmu(spec, out_dir) for spec in specs]


# --- modelDescription post-processing --------------------------------------------------------------

def _model_identifier(fmu: Path) -> str:
    with zipfile.ZipFile(fmu) as zf:
        root = ET.fromstring(zf.read("modelDescription.xml"))
    cs = root.find("CoSimulation")
    if cs is None:
        raise BuildError(f"{fmu}: no CoSimulation element in modelDescription.xml")
    return cs.get("modelIdentifier", "")


def _fmt(x: float) -> str:
    return repr(float(x))


def rewrite_model_description(xml_bytes: bytes, units: Mapping[str, str],
                              dependencies: Mapping[str, Any] | None = None) -> bytes:
    """The post-processed modelDescription.xml (see the module docstring for what changes).

    ``dependencies``: ``{output: Dependencies}`` (:mod:`plant_models.model_structure`), or None.

    Raises:
        BuildError: a Real variable has no unit in ``units``, a unit is not in :data:`UNITS`,
            or ``units`` names a variable the FMU does not have; ``dependencies`` misses an
            output, names a variable that is not one, or lists one that cannot be a dependency
            (within a step only inputs, at initialization inputs and parameters). All
            offenders are listed.
    """
    root = ET.fromstring(xml_bytes)
    variables = root.find("ModelVariables")
    if variables is None:
        raise BuildError("modelDescription.xml has no ModelVariables")
    svs = list(variables.findall("ScalarVariable"))
    names = {sv.get("name") for sv in svs}
    problems = [f"units name {n!r}, which is not a variable of the FMU" for n in units if n not in names]
    used: dict[str, UnitSpec] = {}
    for sv in svs:
        name = sv.get("name")
        typed = sv[0]
        if typed.tag == "Real":
            unit = units.get(name)
            if unit is None:
                problems.append(f"Real variable {name!r} has no unit")
                continue
            if unit not in UNITS:
                problems.append(f"variable {name!r}: unit {unit!r} is not one of {sorted(UNITS)}")
                continue
            used[unit] = UNITS[unit]
            typed.set("declaredType", UNITS[unit].type_name)
            typed.set("unit", unit)
        elif typed.tag in ("Integer", "Boolean", "String"):
            if sv.get("causality", "local") in ("input", "output", "local") \
                    and sv.get("variability", "continuous") == "continuous":
                sv.set("variability", "discrete")
    if problems:
        raise BuildError("modelDescription units: " + "; ".join(problems))

    cs = root.find("CoSimulation")
    if cs is None:
        raise BuildError("modelDescription.xml has no CoSimulation element")
    cs.set("canHandleVariableCommunicationStepSize", "false")

    for tag in ("UnitDefinitions", "TypeDefinitions", "DefaultExperiment", "ModelStructure"):
        for old in root.findall(tag):
            root.remove(old)
    unit_defs = ET.Element("UnitDefinitions")
    type_defs = ET.Element("TypeDefinitions")
    for unit_name in sorted(used):
        spec = used[unit_name]
        u = ET.SubElement(unit_defs, "Unit", name=unit_name)
        base = {k: str(v) for k, v in spec.exponents.items()}
        if spec.factor != 1.0:
            base["factor"] = _fmt(spec.factor)
        ET.SubElement(u, "BaseUnit", base)
        st = ET.SubElement(type_defs, "SimpleType", name=spec.type_name)
        ET.SubElement(st, "Real", quantity=spec.quantity, unit=unit_name)
    default_exp = ET.Element("DefaultExperiment", startTime="0.0", stepSize=_fmt(STEP_S))

    structure = ET.Element("ModelStructure")
    outputs = ET.SubElement(structure, "Outputs")
    initial = ET.Element("InitialUnknowns")
    index_of = {sv.get("name"): i for i, sv in enumerate(svs, start=1)}
    if dependencies is not None:
        _check_dependencies(svs, dependencies)
    for index, sv in enumerate(svs, start=1):
        if sv.get("causality") != "output":
            continue
        declared = dependencies[sv.get("name")] if dependencies is not None else None
        step = "" if declared is None else _indices(declared.step, index_of)
        ET.SubElement(outputs, "Unknown", index=str(index), dependencies=step)
        if sv.get("initial", "calculated") in ("calculated", "approx"):
            if declared is None:
                ET.SubElement(initial, "Unknown", index=str(index))  # FMI 2.0: depends on every known
            else:
                ET.SubElement(initial, "Unknown", index=str(index),
                              dependencies=_indices(declared.initial, index_of))
    if len(initial):
        structure.append(initial)

    # Schema order: CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories,
    # DefaultExperiment, VendorAnnotations, ModelVariables, ModelStructure.
    children = list(root)
    for c in children:
        root.remove(c)
    order = ["ModelExchange", "CoSimulation"]
    head = [c for c in children if c.tag in order]
    rest = {c.tag: c for c in children if c.tag not in order}
    new = head + ([unit_defs, type_defs] if used else [])
    if "LogCategories" in rest:
        new.append(rest.pop("LogCategories"))
    new.append(default_exp)
    if "VendorAnnotations" in rest:
        new.append(rest.pop("VendorAnnotations"))
    new.append(rest.pop("ModelVariables"))
    new.append(structure)
    new.extend(rest.values())
    root.extend(new)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="UTF-8", xml_declaration=True)


def _indices(names: Sequence[str], index_of: Mapping[str, int]) -> str:
    """A ``dependencies`` attribute: the 1-based ScalarVariable indices of ``names``, ascending."""
    return " ".join(str(i) for i in sorted({index_of[n] for n in names}))


def _is_known(sv: ET.Element) -> bool:
    """An input or a parameter set before initialization (FMI 2.0: initial="exact")."""
    causality = sv.get("causality", "local")
    return causality == "input" or (causality == "parameter" and sv.get("initial", "exact") == "exact")


def _check_dependencies(svs: Sequence[ET.Element], dependencies: Mapping[str, Any]) -> None:
    by_name = {sv.get("name"): sv for sv in svs}
    outputs = [sv.get("name") for sv in svs if sv.get("causality") == "output"]
    problems = [f"output {n!r} declares no dependencies" for n in outputs if n not in dependencies]
    problems += [f"dependencies name {n!r}, which is not an output of the FMU" for n in dependencies
                 if n not in outputs]
    for name, declared in dependencies.items():
        for known in declared.step:
            if known not in by_name or by_name[known].get("causality") != "input":
                problems.append(f"output {name!r}: step dependency {known!r} is not an input")
        for known in declared.initial:
            if known not in by_name or not _is_known(by_name[known]):
                problems.append(f"output {name!r}: initial dependency {known!r} is not an input or a parameter")
    if problems:
        raise BuildError("modelDescription dependencies: " + "; ".join(problems))


def postprocess_model_description(fmu: Path, units: Mapping[str, str],
                                  dependencies: Mapping[str, Any] | None = None, *,
                                  replace: Mapping[str, bytes] | None = None) -> None:
    """Rewrite ``modelDescription.xml`` inside the zip ``fmu`` in place (via a temp file), and
    replace the members named in ``replace`` (each must exist) with the bytes given."""
    fmu = Path(fmu)
    tmp = fmu.with_suffix(".fmu.tmp")
    pending = dict(replace or {})
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = rewrite_model_description(data, units, dependencies)
            elif item.filename in pending:
                data = pending.pop(item.filename)
            dst.writestr(item, data)
    if pending:
        tmp.unlink()
        raise BuildError(f"{fmu}: no member {sorted(pending)} to replace")
    os.replace(tmp, fmu)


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
        if manifest is None or dict(manifest.modules) != sources:
            out.append(spec.name)
    return out


