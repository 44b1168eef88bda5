"""Building TendonMpcNative.fmu: the controller compiled to C, an FMU that needs no Python on the host.

The build generates the C that depends on Python tables (the shipped horizons' casadi code,
the weight presets, the shared constants, the configuration's parameter table and checks, the
variable table), takes DAQP's C sources (the
pinned version, vendored: :mod:`cosim.packaging.daqp_source`), compiles them with every
``fmu_controller/native/*.c`` for each platform of :mod:`cosim.packaging.platforms` whose compiler
is here: ``binaries/linux64/TendonMpcNative.so``, ``binaries/win64/TendonMpcNative.dll`` (mingw-w64),
``binaries/aarch64-linux/TendonMpcNative.so`` (why that folder: the platforms module). Each binary
exports only the fmi2 functions and needs only libc and libm (Windows: kernel32 and msvcrt),
checked with binutils after the build (:mod:`cosim.packaging.binary_check`). They are zipped with
the shipped torque model in ``resources/`` and a modelDescription equal to TendonMpc.fmu's in
every variable and in ModelStructure (:mod:`cosim.packaging.native_model_description`).

``TendonMpcNative3.fmu`` (``fmi_version=3``) is the same build with the FMI 3.0 layer
(``nm_fmi3*.c`` in place of ``nm_fmi2*.c``): its binaries in the platform tuples' folders
(``binaries/x86_64-linux``, ``x86_64-windows``, ``aarch64-linux``), exporting only fmi3 functions,
and the FMI 3.0 description of :mod:`cosim.packaging.native_model_description3`.

A retrained torque model or weight preset file needs a rebuild: both are read at build time.
Without a C compiler there is no native FMU (:class:`NoCompilerError`; ``cosim build`` says so and
builds the Python FMUs).
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Mapping, Sequence

from cosim.core.errors import BuildError
from cosim.core.paths import DEFAULT_FMU_DIR, REPO_ROOT
from cosim.packaging.binary_check import check_binary
from cosim.packaging.fmu_binary import GUID_FILE
from cosim.packaging.platforms import LINUX64, PLATFORMS, Platform, platform

log = logging.getLogger(__name__)

NAME = "TendonMpcNative"
#: The FMI 3.0 variant's model identifier (the same controller, ``build_native_fmu(fmi_version=3)``).
NAME3 = "TendonMpcNative3"
NATIVE_DIR = REPO_ROOT / "fmu_controller" / "native"
DAQP_ARENA = NATIVE_DIR / "nm_daqp_arena.c"  # compiled in every build: DAQP calls it (DAQP_ALLOCATOR)
MODEL_FILE = REPO_ROOT / "fmu_controller" / "data" / "torque_ann.npz"
C_SOURCES_DIR = REPO_ROOT / "fmu_controller" / "c_sources"  # the torque networks' C nm_torque.c includes
#: Every part; our C also -Wall -Werror, DAQP's with its own flags and no warnings.
#: -O3 vectorises element-wise loops only: without -ffast-math GCC reorders no sum, so the numbers
#: are -O2's (the agreement test holds either way); -std=c99 (not gnu99) keeps multiply-adds unfused.
C_FLAGS = ("-std=c99", "-D_POSIX_C_SOURCE=200809L", "-O3", "-fPIC", "-fvisibility=hidden")
#: DAQP's malloc, calloc and free, renamed to the arena of nm_daqp_arena.h (why: there).
DAQP_ALLOCATOR = ("-Dmalloc=nm_daqp_malloc", "-Dcalloc=nm_daqp_calloc", "-Dfree=nm_daqp_free")
#: Messages are cut at their buffer's end on purpose (snprintf): -O3's truncation warning is no error.
STRICT_FLAGS = ("-Wall", "-Werror", "-Wno-format-truncation")
COMPILE_TIMEOUT_S = 600.0
#: A test build's instrumentation (``sanitize=True``): AddressSanitizer and UndefinedBehaviorSanitizer,
#: every report fatal. Every part is instrumented, the generated code and DAQP included, at -O0:
#: instrumented, -O1 takes 2.7x the compile (measured, CPU: 9 s at -O0, 23 s at -O1; our C and
#: DAQP alone 32 s at -O3), and nothing is optimized away before the sanitizers see it.
SANITIZE_FLAGS = ("-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-fno-sanitize-recover=all", "-O0")
#: ... and the runtimes such a build needs besides (shipped with the compiler, not with every host).
SANITIZER_LIBRARIES = ("libasan.so", "libubsan.so", "libstdc++.so", "libgcc_s.so")


#: The error a failed native build raises (the bench catches it to say why it measured nothing).
NativeBuildError = BuildError


class NoCompilerError(BuildError):
    """No C compiler here: the native FMU cannot be built."""


def compiler(target: Platform = LINUX64) -> str:
    """The C compiler for ``target`` (native: ``$CC``, ``cc`` or ``gcc``); NoCompilerError without one."""
    cc = target.compiler_path()
    if cc is None:
        raise NoCompilerError(f"no C compiler found (cc, gcc; or set CC): {NAME}.fmu is not built" if target.native
                              else f"no {target.compiler}: {NAME}.fmu has no {target.name} binary")
    return cc


def available_platforms(names: Sequence[str] | None = None) -> list[Platform]:
    """The platforms of ``names`` (default: every one of the table) whose compiler is here.

    Each cross platform left out is said in one log line (which compiler is missing, which Debian
    package has it); the host's own compiler missing is NoCompilerError: no FMU at all then.
    """
    wanted = [platform(n) for n in (names if names is not None else PLATFORMS)]
    found = []
    for target in wanted:
        if target.compiler_path() is not None:
            found.append(target)
        elif target.native:
            compiler(target)  # raises
        else:
            log.warning("%s.fmu: no %s binary, %s not found (Debian: apt-get install %s)", NAME, target.name,
                        target.compiler, target.debian_compiler)
    return found


def generate_sources(out_dir: Path, horizons: Sequence[int] | None = None) -> list[Path]:
    """Write the generated C and headers into ``out_dir``; returns the .c files to compile.
    ``horizons``: the horizons compiled in (default: the bundled ones)."""
    from fmu_controller.native_config_table import write_source
    from fmu_controller.native_presets import write_presets_source
    from fmu_controller.native_sources import write_horizon_sources

    out_dir = Path(out_dir)
    write_headers(out_dir)
    shipped = write_horizon_sources(out_dir) if horizons is None else write_horizon_sources(out_dir, horizons)
    return [*shipped, write_presets_source(out_dir), write_source(out_dir)]


def write_headers(out_dir: Path) -> list[Path]:
    """Write the generated headers every native C file may include into ``out_dir``: the constants
    (nm_constants.h), the configuration's parameter table (nm_config_table.h), the variable table."""
    from cosim.packaging.native_variable_table import write_table
    from fmu_controller.native_constants import write_type_headers

    return [*write_type_headers(out_dir), write_table(out_dir)]


def _fmi_headers() -> Path:
    import fmpy

    return Path(fmpy.__file__).with_name("c-code")


def _compile(target: Platform, source: Path, includes: Sequence[Path], group: Sequence[str],
             defines: Sequence[str], compiler_id: bytes) -> Path:
    """The object of ``source`` for ``target``, from the cache when its inputs were compiled before
    (the source, every file in ``includes``, the flags, the compiler: :func:`compile_cached`)."""
    from cosim.packaging.c_compile import CompileError, compile_cached
    from fmu_controller.compiled_function import default_cache_dir

    try:
        return compile_cached(source, f"{NAME}_{source.stem}", [*C_FLAGS, *group, *defines, "-c"], suffix=".o",
                              depends_on=compiler_id, cache_dir=default_cache_dir() / "native_objects",
                              target_platform=target.name, include_dirs=includes, timeout_s=COMPILE_TIMEOUT_S)
    except CompileError as exc:
        raise BuildError(f"{NAME}: {exc}") from exc


def _compiler_id(cc: str) -> bytes:
    """Which compiler ``cc`` is (its resolved path, size and time): an upgraded one compiles anew."""
    real = Path(cc).resolve()
    st = real.stat()
    return f"{real}\0{st.st_size}\0{st.st_mtime_ns}".encode()


def _flags_of(source: Path) -> tuple[str, ...]:
    """Our C's flags; the networks (nm_torque.c, with fmu_controller/c_sources) add their Python
    twin's -fno-trapping-math (torque_networks_compiled.PLAN_FLAGS), so their loops vectorise alike."""
    return (*STRICT_FLAGS, "-fno-trapping-math") if source.name == "nm_torque.c" else STRICT_FLAGS


#: ``fmi_version`` of the core library: no FMI layer, the API of ``nm_core.h`` (TendonMpc.fmu's
#: wrapper and the Python API load it: :mod:`cosim.packaging.core_library`).
CORE = 0
#: What each build exports (the FMI layer's functions, or the core API's), and its own C files.
_EXPORTS = {2: "fmi2", 3: "fmi3", CORE: "nm_core_"}
_LAYER_FILES = {2: "nm_fmi2", 3: "nm_fmi3", CORE: "nm_core."}


def layer_sources(fmi_version: int) -> list[Path]:
    """Our C files of the library for FMI ``fmi_version`` (2 or 3; :data:`CORE`: the core API):
    every ``fmu_controller/native/*.c`` but the other layers (``nm_fmi2*.c``, ``nm_fmi3*.c``,
    ``nm_core.c``; ``nm_fmi_*.c``, the instance, is every build's)."""
    if fmi_version not in _EXPORTS:
        raise ValueError(f"fmi_version: expected 2, 3 or {CORE} (the core library), got {fmi_version!r}")
    others = tuple(stem for v, stem in _LAYER_FILES.items() if v != fmi_version)
    return [p for p in sorted(NATIVE_DIR.glob("*.c")) if not p.name.startswith(others)]


def _link_flags(target: Platform) -> tuple[str, ...]:
    # -z defs (ELF): a function no module defines fails here, not in the importer's dlopen; a PE
    # DLL is always linked with every symbol resolved.
    if target.windows:
        return ("-shared", "-static-libgcc", *target.flags)
    return ("-shared", "-fPIC", "-static-libgcc", "-Wl,-z,defs", *target.flags)


def build_libraries(outs: Mapping[str, Path], work: Path, *, sources: Sequence[Path] | None = None,
                    extra_sources: Sequence[Path] = (), defines: Sequence[str] = (), sanitize: bool = False,
                    horizons: Sequence[int] | None = None, fmi_version: int = 2) -> list[Path]:
    """Compile the native controller into one shared library per platform (``outs``: platform
    name -> library path) for FMI ``fmi_version`` (2 or 3); returns every source compiled. Each
    library is checked after linking: only libc and libm (Windows: the kernel and msvcrt) needed,
    only fmi2* (fmi3*) exported.

    ``sources``: our C files (default: :func:`layer_sources` of ``fmi_version``); ``extra_sources`` and
    ``defines`` are compiled with them (a test's stand-ins for the modules it leaves out).
    ``sanitize``: every part built with :data:`SANITIZE_FLAGS` (a test build for this host only: it
    needs the compiler's sanitizer runtimes, and an importer built with them, to load).
    ``horizons``: see :func:`generate_sources`.
    """
    from cosim.packaging.daqp_source import DAQP_FLAGS, daqp_sources
    from cosim.packaging.fmu_binary import COMMON
    from fmu_controller.compiled_function import COMPILE_FLAGS

    targets = {name: (platform(name), compiler(platform(name))) for name in outs}
    if sanitize and any(not target.native for target, _ in targets.values()):
        raise BuildError(f"{NAME}: a sanitized build is for this host only, not for {sorted(outs)}")
    work = Path(work)
    generated = generate_sources(work / "generated", horizons)
    daqp = daqp_sources()
    # the FMI 2.0 functions no FMU of ours supports are fmi2_common.c's (FMI 3.0's: nm_fmi3_unsupported.c)
    ours = (list(sources if sources is not None else layer_sources(fmi_version))
            + ([COMMON] if fmi_version == 2 else [])
            + list(extra_sources))
    if DAQP_ARENA not in ours:
        ours.append(DAQP_ARENA)
    includes = [NATIVE_DIR, work / "generated", C_SOURCES_DIR, _fmi_headers(), COMMON.parent, *daqp.include_dirs]
    # Each part with the optimization its Python twin is compiled with: the casadi code as the
    # Python controller's compiled functions (fmu_controller.compiled_function), DAQP as its
    # package's setup.py, so both do the same arithmetic.
    gen_flags = (*STRICT_FLAGS, *(f for f in COMPILE_FLAGS if f.startswith("-O") or f.startswith("-fno-tree")))
    jobs = ([(s, _flags_of(Path(s))) for s in ours] + [(s, gen_flags) for s in generated]
            + [(s, ("-w", *DAQP_FLAGS, *DAQP_ALLOCATOR)) for s in daqp.c_files])
    instrument = SANITIZE_FLAGS if sanitize else ()
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 2) as pool:
        futures = {name: [pool.submit(_compile, target, Path(s), includes, (*group, *instrument), defines,
                                      _compiler_id(cc))
                          for s, group in jobs] for name, (target, cc) in targets.items()}
        objs = {name: [f.result() for f in fs] for name, fs in futures.items()}
    for name, (target, cc) in targets.items():
        cmd = [cc, *_link_flags(target), *instrument, *map(str, objs[name]), "-o", str(outs[name]), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
        if done.returncode != 0:
            raise BuildError(f"{NAME}: linking for {name} failed ({done.returncode}):\n{done.stderr.strip()[:3000]}")
        check_binary(outs[name], target, label={2: NAME, 3: NAME3}.get(fmi_version, f"{NAME} core"),
                     export_prefix=_EXPORTS[fmi_version],
                     also_allowed=SANITIZER_LIBRARIES if sanitize else ())
    return [Path(s) for s, _ in jobs]


#: The tree's files a native build reads, for :func:`native_outdated`: its C, the Python that
#: generates C from tables (and those tables), the model, the presets and this build.
_INPUT_GLOBS = ("fmu_controller/native/*", "fmu_controller/native/vendor/daqp/*",
                "fmu_controller/native/vendor/daqp/*/*", "fmu_controller/c_sources/*", "fmu_controller/native_*.py",
                "fmu_controller/controller_spec.py", "fmu_controller/mpc_problem.py", "fmu_controller/answer_check.py",
                "fmu_controller/mpc_build.py", "fmu_controller/mpc_config.py", "fmu_controller/supervisor.py",
                "fmu_controller/config_checks.py", "fmu_controller/plan_stream.py", "fmu_controller/mpc_measurement.py",
                "fmu_controller/data/*", "plant_models/params.py", "plant_models/kinematics.py",
                "plant_models/posture_search.py", "plant_models/paths/reach.py", "plant_models/variable_spec.py",
                "plant_models/contract.py", "cosim/packaging/native_*.py", "cosim/packaging/daqp_source.py",
                "cosim/packaging/platforms.py", "cosim/packaging/fmu_binary/fmi2_common.*")
INPUTS_DIGEST = "resources/build_inputs.sha256"


def inputs_digest() -> str:
    """Digest of every file of this tree a native build reads (:data:`_INPUT_GLOBS`)."""
    files = sorted({f for g in _INPUT_GLOBS for f in REPO_ROOT.glob(g) if f.is_file()})
    return _digest(files, b"native-build-inputs")


def native_outdated(directory: Path = DEFAULT_FMU_DIR) -> bool:
    """Whether ``directory``'s TendonMpcNative.fmu is missing or was built from other files than this tree's."""
    fmu = Path(directory) / f"{NAME}.fmu"
    try:
        with zipfile.ZipFile(fmu) as zf:
            return zf.read(INPUTS_DIGEST).decode().strip() != inputs_digest()
    except (OSError, KeyError, zipfile.BadZipFile):
        return True


def _digest(paths: Sequence[Path], extra: bytes) -> str:
    h = hashlib.sha256(extra)
    for p in paths:
        h.update(Path(p).name.encode() + b"\0" + Path(p).read_bytes() + b"\0")
    return h.hexdigest()


def build_native_fmu(out_dir: Path = DEFAULT_FMU_DIR, *, sources: Sequence[Path] | None = None,
                     extra_sources: Sequence[Path] = (), defines: Sequence[str] = (),
                     platforms: Sequence[str] | None = None, fmi_version: int = 2, sanitize: bool = False,
                     horizons: Sequence[int] | None = None):
    """Build ``out_dir/TendonMpcNative.fmu`` (``fmi_version`` 3: ``TendonMpcNative3.fmu``, the FMI 3.0
    layer and description, :mod:`cosim.packaging.native_model_description3`, its binaries in the
    platform tuples' folders) and validate it; returns the BuildOutcome.

    ``platforms``: names of :data:`~cosim.packaging.platforms.PLATFORMS` to ship (default all);
    one whose cross compiler is missing is left out with a log line (:func:`available_platforms`).
    ``sanitize`` and ``horizons``: a test build's (see :func:`build_libraries`; this host only).

    Raises NoCompilerError without a C compiler, BuildError when a piece fails (compile, link,
    a library other than libc/libm, an export other than fmi2*).
    """
    from cosim.packaging.fmu_build import BuildOutcome, validate
    from cosim.packaging.native_model_description import model_description
    from fmu_controller import controller_spec as spec
    from fmu_controller.tendon_mpc_fmu import TendonMpc
    from plant_models.variable_spec import units_of

    name = NAME if fmi_version == 2 else NAME3
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=f"cosim_build_{name}_") as tmp:
        targets = available_platforms([LINUX64.name] if sanitize else platforms)
        libraries = {t.name: Path(tmp) / t.name / f"{name}{t.library_suffix}" for t in targets}
        for path in libraries.values():
            path.parent.mkdir()
        compiled = build_libraries(libraries, Path(tmp), sources=sources, extra_sources=extra_sources,
                                   defines=defines, sanitize=sanitize, horizons=horizons, fmi_version=fmi_version)
        xml, guid = model_description(
            spec.VARIABLES, units_of(spec.VARIABLES), spec.output_dependencies(), model_identifier=name,
            description=TendonMpc.description + " (native)", author=TendonMpc.author,
            sources_digest=_digest([*compiled, MODEL_FILE],
                                   "\0".join((*defines, *(SANITIZE_FLAGS if sanitize else ()))).encode()))
        if fmi_version == 3:
            from cosim.packaging.native_model_description3 import model_description3

            xml, guid = model_description3(xml, spec.VARIABLES, model_identifier=name)  # its instantiationToken
        staged = Path(tmp) / f"{name}.fmu"
        with zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as zf:
            zf.writestr("modelDescription.xml", xml)
            for target in targets:
                folder = target.fmi2_folder if fmi_version == 2 else target.fmi3_tuple
                zf.write(libraries[target.name], f"binaries/{folder}/{name}{target.library_suffix}")
            zf.write(MODEL_FILE, f"resources/{MODEL_FILE.name}")
            zf.writestr(GUID_FILE, guid + "\n")  # what fmi2Instantiate checks fmuGUID against
            zf.writestr(INPUTS_DIGEST, inputs_digest() + "\n")
            daqp_license = _daqp_license()
            if daqp_license is not None:
                zf.write(daqp_license, "documentation/licenses/daqp-LICENSE")
            zf.writestr("documentation/licenses/fmi-headers-LICENSE.txt", fmi_headers_license(fmi_version))
        target = out_dir / f"{name}.fmu"
        shutil.move(str(staged), str(target))  # whole file at once: no half-written FMU in out_dir
    return BuildOutcome(name=name, path=target, problems=tuple(validate(target)))


def fmi_headers_license(fmi_version: int) -> str:
    """The copyright and licence text of the FMI headers the binary is compiled against (BSD-2-Clause,
    whose binary redistribution must reproduce it): the opening comment of fmpy's ``fmi<N>Functions.h``
    from its copyright line on."""
    import re

    text = (_fmi_headers() / f"fmi{fmi_version}Functions.h").read_text()
    comment = next((c for c in re.finditer(r"/\*(.*?)\*/", text, re.S) if "Copyright" in c.group(1)), None)
    if comment is None:
        raise BuildError(f"{NAME}: no copyright notice found in fmi{fmi_version}Functions.h")
    body = comment.group(1)
    return (f"The FMI {fmi_version}.0 headers (fmi{fmi_version}Functions.h and the headers it includes, as fmpy "
            f"ships them) this binary is compiled against:\n\n" + body[body.find("Copyright"):].strip() + "\n")


def _daqp_license() -> Path | None:
    from cosim.packaging.daqp_source import daqp_sources

    path = daqp_sources().license
    return path if path.is_file() else None
