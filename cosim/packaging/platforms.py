"""The platforms our C is built for: compiler, library suffix, FMU folders and how to run it here.

One table (:data:`PLATFORMS`) read by the native FMU's build, the C host's build and the platform
tests, so a platform is named in one place. The build machine is x86-64 Linux; the other two
are cross-compiled (mingw-w64, the aarch64 GNU toolchain) and run here under ``wine`` and
``qemu-aarch64``.

Binary folders. FMI 2.0 names only ``win32``/``win64``/``linux32``/``linux64``/``darwin32``/
``darwin64``, so it has no name for ARM. fmpy 0.3.32's FMI 2.0 loader (``fmpy/fmi1.py``, used by
``fmi2``) loads ``binaries/<fmpy.platform>/``, and on an aarch64 Linux host ``fmpy.platform`` is
``"linux64"`` too (``fmpy/__init__.py`` appends ``64`` for aarch64 as for x86-64); FMI Library
maps every LP64 Linux to ``linux64`` as well. ``linux64`` already holds the x86-64 library, so no
FMI 2.0 folder name exists that those importers look for on ARM. The aarch64 library goes where
FMI 3.0 puts it, ``binaries/aarch64-linux`` (the platform tuple; ``fmpy.supported_platforms``
does not list it, it knows x86 Linux folders only). On an ARM host an FMI 2.0 importer is pointed
at it (fmpy: ``FMU2Slave(libraryPath=...)``; our C host: the library path in its plan).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True, kw_only=True)
class Platform:
    """One target platform of our C."""

    name: str  #: our key for it
    compiler: str  #: the C compiler (a program name on PATH); ``$CC`` overrides the host's
    library_suffix: str  #: shared library suffix: ".so" or ".dll"
    executable_suffix: str  #: "" or ".exe"
    fmi2_folder: str  #: ``binaries/<fmi2_folder>`` in an FMI 2.0 FMU
    fmi3_tuple: str  #: ``binaries/<fmi3_tuple>`` in an FMI 3.0 FMU
    flags: tuple[str, ...] = ()  #: added to every compile and link for this platform
    #: The programs that run its executables here, first found wins (none: natively), and their arguments.
    runners: tuple[str, ...] = ()
    runner_args: tuple[str, ...] = ()
    dl_libraries: tuple[str, ...] = ("-ldl",)  #: what an importer links to load a shared library
    windows: bool = False
    debian_compiler: str = ""  #: the Debian package of :attr:`compiler`
    debian_runner: str = ""  #: the Debian package of :attr:`runners`

    @property
    def native(self) -> bool:
        return not self.runners

    def tool(self, name: str) -> str:
        """The binutils program ``name`` (objdump, nm) for this platform: the cross toolchain's prefix + name."""
        return name if self.native else self.compiler.removesuffix("gcc") + name

    def compiler_path(self) -> str | None:
        """The compiler's path, or None if it is not installed."""
        if self.native:
            return shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
        return shutil.which(self.compiler)

    def missing_tools(self) -> list[str]:
        """The tools this machine lacks to build and run this platform's executables (empty: all present)."""
        missing = [] if self.compiler_path() else [self.compiler]
        if self.runners and self.runner_path() is None:
            missing.append(self.runners[0])
        return missing

    def runner_path(self) -> str | None:
        """The first of :attr:`runners` installed here (None: none is, or a native platform)."""
        return next((path for path in map(shutil.which, self.runners) if path), None)

    def run_command(self, exe: Path, *args: str) -> list[str]:
        """The command line that runs ``exe`` of this platform here (RuntimeError without its runner)."""
        if self.native:
            return [str(exe), *args]
        runner = self.runner_path()
        if runner is None:
            raise RuntimeError(f"{self.name}: none of {list(self.runners)} is installed, {exe.name} cannot run here")
        return [runner, *self.runner_args, str(exe), *args]


LINUX64 = Platform(name="linux64", compiler="cc", library_suffix=".so", executable_suffix="", fmi2_folder="linux64",
                   fmi3_tuple="x86_64-linux", debian_compiler="gcc")
#: Debian's wine64 package installs only /usr/lib/wine/wine64; the ``wine`` package adds the wrapper.
WINE = ("wine", "wine64", "/usr/lib/wine/wine64")
#: -static-libgcc: no libgcc_s_seh-1.dll beside the DLL (a Windows host does not have one).
#: __USE_MINGW_ANSI_STDIO: mingw's own C99 printf family, compiled in: msvcrt.dll's knows no %zu
#: and writes three exponent digits (1e-005), so messages and numbers in text would differ from Linux.
WIN64 = Platform(name="win64", compiler="x86_64-w64-mingw32-gcc", library_suffix=".dll", executable_suffix=".exe",
                 fmi2_folder="win64", fmi3_tuple="x86_64-windows", flags=("-static-libgcc", "-D__USE_MINGW_ANSI_STDIO=1"),
                 runners=WINE, dl_libraries=(), windows=True, debian_compiler="gcc-mingw-w64-x86-64",
                 debian_runner="wine64")
#: Folder: see the module docstring. qemu's -L: where the aarch64 loader and libc are (Debian's
#: cross libc, libc6-arm64-cross, installs them there).
AARCH64 = Platform(name="aarch64", compiler="aarch64-linux-gnu-gcc", library_suffix=".so", executable_suffix="",
                   fmi2_folder="aarch64-linux", fmi3_tuple="aarch64-linux",
                   runners=("qemu-aarch64",), runner_args=("-L", "/usr/aarch64-linux-gnu"),
                   debian_compiler="gcc-aarch64-linux-gnu", debian_runner="qemu-user")

PLATFORMS: dict[str, Platform] = {p.name: p for p in (LINUX64, WIN64, AARCH64)}
#: The Debian packages that provide the cross compilers and runners (``python -m cosim platform-check`` names them).
DEBIAN_PACKAGES = tuple(n for p in PLATFORMS.values() if not p.native for n in (p.debian_compiler, p.debian_runner))


def platform(name: str) -> Platform:
    """The platform called ``name`` (ValueError naming the known ones otherwise)."""
    try:
        return PLATFORMS[name]
    except KeyError:
        raise ValueError(f"platform: expected one of {sorted(PLATFORMS)}, got {name!r}") from None


def has_compiler(name: str) -> bool:
    """Whether the compiler of platform ``name`` is installed here."""
    return platform(name).compiler_path() is not None
