"""A small C importer for FMI 2.0 co-simulation FMUs (``fmi2_host.c``), built and driven from here.

fmpy loads FMUs into a Python process; a C host is what most co-simulation tools are. This one
is ours, small enough to read (``fmi2_host.c``): dlopen the FMU's binary, the FMI 2.0
co-simulation calls, inputs from a CSV, outputs to a CSV, exit code = the first status other than
fmi2OK (10 for a host error). It steps FMUs exactly as :mod:`cosim.core.master` does (Gauss–Seidel or
Jacobi, optionally handing the outputs of initialization over before the first Jacobi step), so
its rows can be compared with the master's to rounding.

It is compiled with the system C compiler (``cc``, or ``$CC``) against the FMI 2.0 headers fmpy
ships, once per source version, into the compiled-function cache. Our FMUs' native library does
not link libpython: :func:`host_environment` gives the ``LD_PRELOAD`` and ``PYTHONPATH`` a C host
needs for them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from cosim.core.errors import HostError

SOURCE = Path(__file__).with_name("fmi2_host.c")
#: Exit code of the host for its own errors (bad plan, library or function missing, NULL instance).
HOST_ERROR = 10
_TYPE_CODE = {"Real": "R", "Integer": "I", "Enumeration": "I", "Boolean": "B", "String": "S"}
COUPLINGS = ("gauss-seidel", "jacobi")


def _fmi_headers() -> Path:
    import fmpy

    path = Path(fmpy.__file__).with_name("c-code")
    if not (path / "fmi2Functions.h").is_file():
        raise HostError(f"fmpy's FMI 2.0 headers not found in {path}")
    return path


def build_host(cache_dir: Path | None = None, *, target_platform: str = "linux64") -> Path:
    """The compiled host for ``target_platform`` (a key of
    :data:`cosim.packaging.platforms.PLATFORMS`; built on first use into the cache, keyed by the
    source's digest and the platform). Another platform's host runs here through
    :func:`run_host`'s ``target_platform`` (wine, qemu).

    Raises:
        HostError: no C compiler for the platform, or the compile failed (its message included).
    """
    from cosim.packaging.c_compile import CompileError, compile_cached
    from cosim.packaging.platforms import platform

    target = platform(target_platform)
    try:
        return compile_cached(SOURCE, f"fmi2_host_{target.name}",
                              ["-std=c11", "-O1", "-Wall", "-I", str(_fmi_headers()), *target.dl_libraries],
                              suffix=target.executable_suffix, cache_dir=cache_dir, target_platform=target.name)
    except CompileError as exc:
        raise HostError(f"the C host cannot be built: {exc}") from exc


def libpython() -> Path:
    """The shared libpython of this interpreter (what a C host must preload for pythonfmu FMUs)."""
    name = sysconfig.get_config_var("LDLIBRARY") or f"libpython{sys.version_info.major}.{sys.version_info.minor}.so"
    for folder in (sysconfig.get_config_var("LIBDIR"), sysconfig.get_config_var("LIBPL"), "/usr/lib/x86_64-linux-gnu",
                   "/usr/local/lib"):
        if folder and (Path(folder) / name).is_file():
            return Path(folder) / name
    raise HostError(f"{name} not found: a C host needs it preloaded (LD_PRELOAD) to run pythonfmu FMUs")


def host_environment(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default ``os.environ``) with ``LD_PRELOAD`` = libpython and ``PYTHONPATH`` = the
    site-packages this interpreter imports numpy, casadi and pythonfmu from."""
    import numpy

    env = dict(os.environ if base is None else base)
    env["LD_PRELOAD"] = str(libpython())
    site = str(Path(numpy.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([site] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep)
                                                  if p and p != site])
    return env


@dataclass(frozen=True, kw_only=True)
class HostFmu:
    """An FMU for the host: extracted into ``unzip_dir`` (see :func:`extract_fmu`)."""

    name: str
    unzip_dir: Path
    model_identifier: str
    guid: str
    variables: Mapping[str, tuple[str, int]]  # name -> (FMI type, value reference)
    platform: str = "linux64"  # whose binary the host loads (a key of cosim.packaging.platforms.PLATFORMS)

    @property
    def library(self) -> Path:
        from cosim.packaging.platforms import platform

        target = platform(self.platform)
        return self.unzip_dir / "binaries" / target.fmi2_folder / f"{self.model_identifier}{target.library_suffix}"

    def ref(self, name: str) -> tuple[str, int]:
        try:
            return self.variables[name]
        except KeyError:
            raise HostError(f"{self.name}: no variable {name!r}") from None


def extract_fmu(fmu: Path, name: str, into: Path, *, target_platform: str = "linux64") -> HostFmu:
    """Unzip ``fmu`` into ``into/name`` and read what the host needs from its modelDescription
    (``target_platform``: whose binary a host loads; HostError if the FMU has none)."""
    from fmpy import read_model_description

    target = Path(into) / name
    with zipfile.ZipFile(fmu) as zf:
        zf.extractall(target)
    md = read_model_description(str(fmu))
    if md.coSimulation is None:
        raise HostError(f"{fmu}: not a co-simulation FMU")
    found = HostFmu(name=name, unzip_dir=target, model_identifier=md.coSimulation.modelIdentifier, guid=md.guid,
                    variables={v.name: (v.type, v.valueReference) for v in md.modelVariables},
                    platform=target_platform)
    if not found.library.is_file():
        raise HostError(f"{fmu}: no {target_platform} binary ({found.library.relative_to(target)} missing)")
    return found


@dataclass(frozen=True, kw_only=True)
class HostPlan:
    """One run of the host: FMUs in step order, start values, connections, CSV inputs, outputs.

    ``starts``: ``(fmu, variable, value)`` set after instantiation (parameters, input starts).
    ``connections``: ``(source fmu, output, target fmu, input)``.
    ``inputs``: ``(fmu, input, column name of inputs_csv)``; the CSV's row 0 is set before
    exitInitializationMode, row k+1 before step k.
    ``outputs``: ``(fmu, variable)`` logged as column ``fmu.variable``.
    ``final_step_s``: one more step of this size after the last (an importer's rounding).
    ``realtime``: step k starts no earlier than k·step_s after the first step (wall clock).
    ``init_outputs_csv``: where the host writes the outputs it read after enterInitializationMode
    (what the first exitInitializationMode's inputs are set from).
    """

    fmus: Sequence[HostFmu]
    steps: int
    step_s: float = 0.01
    stop_time_s: float | None = None
    coupling: str = "gauss-seidel"
    exchange_after_init: bool = False
    starts: Sequence[tuple[str, str, object]] = ()
    connections: Sequence[tuple[str, str, str, str]] = ()
    inputs: Sequence[tuple[str, str, str]] = ()
    inputs_csv: Path | None = None
    outputs: Sequence[tuple[str, str]] = ()
    final_step_s: float = 0.0
    realtime: bool = False
    init_outputs_csv: Path | None = None

    def __post_init__(self) -> None:
        if self.coupling not in COUPLINGS:
            raise HostError(f"coupling: expected one of {list(COUPLINGS)}, got {self.coupling!r}")
        if self.exchange_after_init and self.coupling != "jacobi":
            raise HostError("exchange_after_init: expected only with coupling 'jacobi' (Gauss-Seidel "
                            "initialization already exchanges in step order)")

    def text(self) -> str:
        """The plan file (tab-separated lines, see fmi2_host.c)."""
        index = {f.name: i for i, f in enumerate(self.fmus)}

        def at(fmu: str) -> tuple[int, HostFmu]:
            if fmu not in index:
                raise HostError(f"plan: no FMU named {fmu!r} (have {sorted(index)})")
            return index[fmu], self.fmus[index[fmu]]

        lines = [f"fmu\t{f.name}\t{f.library}\t{f.model_identifier}\t{f.guid}\t{f.unzip_dir.as_uri()}/resources"
                 for f in self.fmus]
        for fmu, var, value in self.starts:
            i, f = at(fmu)
            typ, vr = f.ref(var)
            if isinstance(value, bool):
                value = int(value)
            lines.append(f"start\t{i}\t{_TYPE_CODE[typ]}\t{vr}\t{value!r}" if isinstance(value, float)
                         else f"start\t{i}\t{_TYPE_CODE[typ]}\t{vr}\t{value}")
        for src, out, dst, inp in self.connections:
            i, fs = at(src)
            j, fd = at(dst)
            (t_out, vr_out), (t_in, vr_in) = fs.ref(out), fd.ref(inp)
            if _TYPE_CODE[t_out] != _TYPE_CODE[t_in]:
                raise HostError(f"connection {src}.{out} -> {dst}.{inp}: types {t_out} and {t_in} differ")
            lines.append(f"connect\t{i}\t{_TYPE_CODE[t_out]}\t{vr_out}\t{j}\t{vr_in}")
        if self.inputs:
            if self.inputs_csv is None:
                raise HostError("plan: inputs given without inputs_csv")
            header = Path(self.inputs_csv).read_text().splitlines()[0].split(",")
            for fmu, var, column in self.inputs:
                i, f = at(fmu)
                typ, vr = f.ref(var)
                if column not in header:
                    raise HostError(f"inputs CSV {self.inputs_csv}: no column {column!r}")
                lines.append(f"input\t{i}\t{_TYPE_CODE[typ]}\t{vr}\t{header.index(column)}")
            lines.append(f"inputs\t{self.inputs_csv}")
        for fmu, var in self.outputs:
            i, f = at(fmu)
            typ, vr = f.ref(var)
            lines.append(f"output\t{i}\t{_TYPE_CODE[typ]}\t{vr}\t{fmu}.{var}")
        lines += [f"step\t{self.step_s!r}", f"steps\t{self.steps}", f"coupling\t{self.coupling}",
                  f"exchange_after_init\t{int(self.exchange_after_init)}", f"final_step\t{self.final_step_s!r}",
                  f"realtime\t{int(self.realtime)}"]
        if self.stop_time_s is not None:
            lines.append(f"stop_time\t{self.stop_time_s!r}")
        if self.init_outputs_csv is not None:
            lines.append(f"init_outputs\t{self.init_outputs_csv}")
        return "\n".join(lines) + "\n"


@dataclass(frozen=True, kw_only=True)
class HostRun:
    """What one run of the host gave: its exit code, the outputs CSV and what it logged."""

    returncode: int
    outputs_csv: Path
    log: str = field(repr=False)

    @property
    def crashed(self) -> bool:
        """Killed by a signal (e.g. a segfault at unload: -11), not an FMI status."""
        return self.returncode < 0


def run_host(plan: HostPlan, work_dir: Path, *, exe: Path | None = None, timeout_s: float = 600.0,
             env: Mapping[str, str] | None = None, target_platform: str = "linux64") -> HostRun:
    """Write the plan into ``work_dir`` and run the host on it (environment: :func:`host_environment`).

    ``target_platform``: the host of that platform (``exe`` or :func:`build_host`'s), run here
    through the platform's runner (wine, qemu-aarch64); its FMUs are extracted for it too."""
    from cosim.packaging.platforms import platform

    target = platform(target_platform)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    out_csv = work_dir / "outputs.csv"
    plan_file = work_dir / "plan.tsv"
    plan_file.write_text(plan.text() + f"outputs\t{out_csv}\n")
    exe = exe or build_host(target_platform=target.name)
    try:
        command = target.run_command(Path(exe), str(plan_file))
    except RuntimeError as exc:
        raise HostError(str(exc)) from exc
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s,
                          env=dict(env) if env is not None else host_environment(), cwd=work_dir)
    (work_dir / "host.log").write_text(done.stdout + done.stderr)
    return HostRun(returncode=done.returncode, outputs_csv=out_csv, log=done.stdout + done.stderr)
